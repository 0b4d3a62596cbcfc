"""Datasheet units <-> SI, in one place (REP 103: SI inside).

Every datasheet unit the package accepts or prints is in :data:`UNITS`, as the factor
that turns one of it into SI. Config keys carry their unit as a suffix, e.g.
``noise_density_deg_per_sqrt_h``; :func:`split_unit_key` reads such a key.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

DEG = math.pi / 180.0
HOUR = 3600.0

#: factor from the named unit to SI. Key suffix spelling -> (SI unit, factor).
UNITS: dict[str, tuple[str, float]] = {
    # rate, bias instability B, turn-on bias, LSB
    'deg_per_s': ('rad/s', DEG),
    'deg_per_h': ('rad/s', DEG / HOUR),
    'rad_per_s': ('rad/s', 1.0),
    # angle random walk N
    'deg_per_sqrt_h': ('rad/s/sqrt(Hz)', DEG / math.sqrt(HOUR)),
    'deg_per_s_per_sqrt_hz': ('rad/s/sqrt(Hz)', DEG),
    'rad_per_s_per_sqrt_hz': ('rad/s/sqrt(Hz)', 1.0),
    # rate random walk K
    'deg_per_h_per_sqrt_h': ('rad/s^2/sqrt(Hz)', DEG / HOUR / math.sqrt(HOUR)),
    'rad_per_s2_per_sqrt_hz': ('rad/s^2/sqrt(Hz)', 1.0),
    # rate ramp R
    'deg_per_h2': ('rad/s^2', DEG / HOUR**2),
    'rad_per_s2': ('rad/s^2', 1.0),
    # quantization Q
    'deg': ('rad', DEG),
    'rad': ('rad', 1.0),
    'arcsec': ('rad', DEG / 3600.0),
    # accelerometer
    'm_per_s2': ('m/s^2', 1.0),
    'mg': ('m/s^2', 9.80665e-3),
    'ug': ('m/s^2', 9.80665e-6),
    'm_per_s2_per_sqrt_hz': ('m/s^2/sqrt(Hz)', 1.0),
    'ug_per_sqrt_hz': ('m/s^2/sqrt(Hz)', 9.80665e-6),
    'm_per_s_per_sqrt_h': ('m/s^2/sqrt(Hz)', 1.0 / math.sqrt(HOUR)),
    'm_per_s3_per_sqrt_hz': ('m/s^3/sqrt(Hz)', 1.0),
    # scale-factor error (dimensionless), gyro g-sensitivity
    'ppm': ('1', 1e-6),
    'percent': ('1', 1e-2),
    'deg_per_s_per_g': ('rad/s/(m/s^2)', DEG / 9.80665),
    'rad_per_s_per_m_per_s2': ('rad/s/(m/s^2)', 1.0),
    # time
    's': ('s', 1.0),
    'ms': ('s', 1e-3),
    'hz': ('Hz', 1.0),
}

#: the datasheet unit each gyro term is reported in (the paper's tables)
GYRO_REPORT_UNITS = {
    'quantization': 'deg',  # placeholder; Q is rarely reported
    'noise_density': 'deg_per_sqrt_h',
    'bias_instability': 'deg_per_h',
    'random_walk': 'deg_per_h_per_sqrt_h',
    'rate_ramp': 'deg_per_h2',
    'bias': 'deg_per_h',
}


def to_si(value: ArrayLike, unit: str) -> np.ndarray | float:
    """Convert ``value`` given in ``unit`` (a key of :data:`UNITS`) to SI."""
    try:
        factor = UNITS[unit][1]
    except KeyError:
        raise ValueError(f'unknown unit {unit!r}; known: {", ".join(sorted(UNITS))}') from None
    out = np.asarray(value, dtype=float) * factor
    return float(out) if out.ndim == 0 else out


def from_si(value: ArrayLike, unit: str) -> np.ndarray | float:
    """Convert an SI ``value`` to ``unit`` (a key of :data:`UNITS`)."""
    try:
        factor = UNITS[unit][1]
    except KeyError:
        raise ValueError(f'unknown unit {unit!r}; known: {", ".join(sorted(UNITS))}') from None
    out = np.asarray(value, dtype=float) / factor
    return float(out) if out.ndim == 0 else out


def split_unit_key(key: str) -> tuple[str, str | None]:
    """Split ``'noise_density_deg_per_sqrt_h'`` into ``('noise_density', 'deg_per_sqrt_h')``.

    Returns ``(key, None)`` when the key carries no known unit suffix (SI assumed).
    The longest matching suffix wins.
    """
    for unit in sorted(UNITS, key=len, reverse=True):
        suffix = '_' + unit
        if key.endswith(suffix) and len(key) > len(suffix):
            return key[: -len(suffix)], unit
    return key, None
