"""What a hand-written calibration leaves out, filled in conservatively: the turn-on bias prior and
the drift terms. Pure numpy.

- **Turn-on bias prior** σ₀ (``initial_bias_stddev``, rad/s; a config key in °/s:
  ``initial_bias_stddev_deg_per_s``): the 1σ of each sensor's offset that the calibration's
  ``gyro.bias`` does not remove (a new power-up, a calibration of another day, no bias at all).
  Unset, it comes from the calibration: the spread of its calibrated biases over the array (the
  part-to-part spread of the turn-on bias, the repeatability a datasheet quotes), or, where every
  bias is 0 (a datasheet calibration), :data:`DEFAULT_TURN_ON_BIAS_STDDEV` (3 °/s, the MEMS
  datasheets' ±1–5 °/s). The filter's bias prior and the fault screening's baseline prior.
- **Drift** (IEEE Std 952): a sensor whose calibration has none of K, B, R gets the rate random
  walk K = N/τ_c, τ_c = :data:`DEFAULT_BIAS_TIME_CONSTANT_S` (the filter's bias time constant
  N/K: 10 s, a drift larger than MEMS datasheets give for N, so the bias states keep tracking),
  and the fault screening a drift allowance of one sample's white variance (engine.py).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.units import to_si

#: rad/s: the turn-on bias prior of a calibration without biases (3 °/s)
DEFAULT_TURN_ON_BIAS_STDDEV = float(to_si(3.0, 'deg_per_s'))
#: s: the bias time constant N/K of the default rate random walk
DEFAULT_BIAS_TIME_CONSTANT_S = 10.0


def turn_on_bias_stddev(cal: Calibration, given: float | None = None) -> np.ndarray:
    """(N,) rad/s: σ₀ of each sensor's uncalibrated offset: ``given``, else the RMS spread of the
    calibrated biases about the array's mean (per axis in the body frame's sense: the raw vectors),
    else :data:`DEFAULT_TURN_ON_BIAS_STDDEV` when the calibration has no bias."""
    if given is not None:
        return np.full(cal.n, float(given))
    b = np.array([s.gyro.bias for s in cal.sensors])
    if not np.any(b) or cal.n < 2:
        return np.full(cal.n, DEFAULT_TURN_ON_BIAS_STDDEV)
    spread = float(np.sqrt(np.mean((b - b.mean(axis=0)) ** 2)))
    return np.full(cal.n, spread if spread > 0 else DEFAULT_TURN_ON_BIAS_STDDEV)


def without_drift(cal: Calibration) -> list[int]:
    """The sensors whose gyro calibration has no drift term (K, B and R all 0 on every axis)."""
    return [i for i, s in enumerate(cal.sensors)
            if not (np.any(s.gyro.random_walk) or np.any(s.gyro.bias_instability)
                    or np.any(s.gyro.rate_ramp))]


def with_default_drift(cal: Calibration) -> tuple[Calibration, list[int]]:
    """The calibration with K = N/τ_c for the sensors of :func:`without_drift`, and those sensors."""
    missing = without_drift(cal)
    if not missing:
        return cal, []
    sensors = list(cal.sensors)
    for i in missing:
        g = sensors[i].gyro
        sensors[i] = replace(sensors[i], gyro=replace(
            g, random_walk=g.noise_density / DEFAULT_BIAS_TIME_CONSTANT_S))
    return replace(cal, sensors=sensors), missing


def default_drift_warning(cal: Calibration, missing: list[int]) -> str:
    """The warning of :func:`with_default_drift`, naming the sensors."""
    who = 'every sensor' if len(missing) == cal.n else ', '.join(cal.sensors[i].name for i in missing)
    return (f'calibration: no drift terms (K, B, R) for {who}: using K = '
            f'N/{DEFAULT_BIAS_TIME_CONSTANT_S:g} s (a conservative default)')
