"""The calibration document (``format: virtual_gyro/calibration``, version 2; version 1 is read too).

The schema lives here and only here: the calibration node writes it, fusion reads it.
SI units, lists per axis [x, y, z]. See docs/calibration_file.md.

Version 2 adds, per sensor (``sensors[i]``), the gyro's gain relative to the array
(:mod:`core.array_gains`):

- ``gain``: 3×3, row-major (a list of 3 rows), dimensionless, in the sensor's frame:
  y = gain·R(q)ᵀ·ω_body + bias + noise, so ω_body = R(q)·gain⁻¹·(y − bias). The diagonal minus 1 is
  the relative scale-factor error of each sensor axis, the off-diagonal elements its misalignment
  (small angles, rad). Relative: the array's mean body-frame gain (1/n) Σ R_i·gain_i·R_iᵀ is the
  identity, and the gain holds with the ``rotation`` written next to it. Absent: the identity.
- ``gain_interval_95``: 3×3 [lo, hi] pairs (shape 3, 3, 2), the 95 % interval of each element.
- ``gain_residual``: 3 numbers ≥ 0, dimensionless, per sensor axis: κ, the rms misfit of the gain
  model in motion per rad/s of rate (lag, nonlinearity, what no 3×3 gain holds). Fusion adds
  κ²·|ω|² to the sample's measurement noise and derives the fault screening's motion allowance from
  it (core/model.py, :func:`gain_noise`). Absent: no such term, the fixed allowance.

Optional per gyro (``sensors[i].gyro.tones``, any version): the sinusoidal noise the calibration
found (IEEE Std 952 Annex C; :mod:`core.tones`), a list per axis [x, y, z] of
``{frequency_hz, amplitude_deg_per_s}`` (the frequency the samples hold, the amplitude Ω₀ of
Ω₀·sin(2πf₀t + φ) in °/s). Absent: no tones.

A version-1 document reads as version 2 with identity gains and no intervals. A document whose
gains are all the identity and have no interval is written as version 1, as before version 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from virtual_gyro.atomic import write_text_atomic
from virtual_gyro.core.ieee952 import TERM_NAMES
from virtual_gyro.core.tones import Tone, tone_power
from virtual_gyro.core.units import from_si, to_si
from virtual_gyro.errors import UserError
from virtual_gyro.yaml_io import read_yaml

FORMAT = 'virtual_gyro/calibration'
VERSION = 2
#: the versions :func:`calibration_from_dict` reads
READABLE_VERSIONS = (1, 2)
AXES = ('x', 'y', 'z')
#: the IEEE Std 952 terms, in the order of the Allan model (plus the mean bias)
TERMS = TERM_NAMES


@dataclass
class NoiseTerms:
    """Per-axis noise terms of one sensor (gyro: rad, rad/s, ...; accel: m/s-based).

    Each term's value is its best estimate. ``interval_95[term]`` is a (3, 2) array of [lo, hi];
    ``resolved[term]`` (3,) bool says where the data resolve the term (the interval excludes 0).
    Without ``resolved`` (documents written before it, hand-written ones) lo == 0 marks a term not
    resolved, whose value was then written as the upper bound hi. ``tones``: per axis, the
    sinusoidal terms (:class:`virtual_gyro.core.tones.Tone`, SI), empty lists when none.
    """

    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quantization: np.ndarray = field(default_factory=lambda: np.zeros(3))
    noise_density: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bias_instability: np.ndarray = field(default_factory=lambda: np.zeros(3))
    random_walk: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rate_ramp: np.ndarray = field(default_factory=lambda: np.zeros(3))
    interval_95: dict[str, np.ndarray] = field(default_factory=dict)
    resolved: dict[str, np.ndarray] = field(default_factory=dict)
    tones: list[list[Tone]] = field(default_factory=lambda: [[], [], []])

    def tone_power(self) -> np.ndarray:
        """(3,) the tones' variance Σ Ω₀²/2 per axis (rad²/s²)."""
        return np.array([tone_power(t) for t in self.tones])

    def upper_bound(self, term: str) -> np.ndarray:
        """Boolean per axis: True where ``term`` is not resolved (known only up to a bound)."""
        if term in self.resolved:
            return ~np.asarray(self.resolved[term], dtype=bool)
        iv = self.interval_95.get(term)
        if iv is None:
            return np.zeros(3, dtype=bool)
        return iv[:, 0] <= 0.0

    def conservative(self) -> NoiseTerms:
        """These terms with each unresolved one at the top of its 95 % interval (the bound, for a
        filter that must not under-model the drift); resolved terms keep their best estimate."""
        out = replace(self, interval_95=dict(self.interval_95), resolved=dict(self.resolved))
        for term, iv in self.interval_95.items():
            ub = self.upper_bound(term)
            if ub.any():
                setattr(out, term, np.where(ub, np.maximum(getattr(self, term), iv[:, 1]),
                                            getattr(self, term)))
        return out


@dataclass
class SensorCalibration:
    """One IMU of the array. ``rotation`` [w, x, y, z]: body -> sensor, ω_body = R(q)·y_sensor.

    ``time_offset_s``: add it to the header stamp to get the stamp on the body clock.
    ``gain`` (3, 3): the gyro's relative gain, y = gain·R(q)ᵀ·ω_body + bias (see the module
    docstring); ``gain_interval_95`` (3, 3, 2) [lo, hi] per element, or None; ``gain_residual`` (3,)
    κ per sensor axis, the gain model's rms misfit per rad/s of rate, or None.
    """

    name: str
    topic: str
    rate_hz: float
    rotation: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    time_offset_s: float = 0.0
    gyro: NoiseTerms = field(default_factory=NoiseTerms)
    accel: NoiseTerms = field(default_factory=NoiseTerms)
    gain: np.ndarray = field(default_factory=lambda: np.eye(3))
    gain_interval_95: np.ndarray | None = None
    gain_residual: np.ndarray | None = None

    @property
    def has_gain(self) -> bool:
        """True when the gain is not exactly the identity or has an interval or a residual (a
        version-2 sensor)."""
        return (self.gain_interval_95 is not None or self.gain_residual is not None
                or not np.array_equal(self.gain, np.eye(3)))


@dataclass
class Calibration:
    """The whole document. Correlations are (3, N, N): one N×N matrix per axis."""

    sensors: list[SensorCalibration]
    gyro_random_walk_correlation: np.ndarray
    gyro_white_correlation: np.ndarray
    source: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.sensors)

    def topics(self) -> list[str]:
        return [s.topic for s in self.sensors]

    @staticmethod
    def identity_correlation(n: int) -> np.ndarray:
        return np.broadcast_to(np.eye(n), (3, n, n)).copy()


# ---------------------------------------------------------------------------- validation

def _where(path: str | Path | None, key: str) -> str:
    return f'{path}: key {key}' if path else f'key {key}'


def _vector(value: Any, key: str, path: str | Path | None, size: int = 3,
            nonneg: bool = False) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f'{_where(path, key)}: expected {size} numbers, got {value!r}') from None
    if arr.ndim == 0 and size == 3:
        arr = np.full(3, float(arr))
    if arr.shape != (size,):
        raise UserError(f'{_where(path, key)}: expected {size} numbers, got shape {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise UserError(f'{_where(path, key)}: values must be finite, got {arr.tolist()}')
    if nonneg and np.any(arr < 0):
        raise UserError(f'{_where(path, key)}: values must be >= 0, got {arr.tolist()}')
    return arr


def check_correlation(mat: np.ndarray, key: str, path: str | Path | None = None,
                      tol: float = 1e-9) -> np.ndarray:
    """Raise unless ``mat`` is a valid correlation matrix: symmetric, unit diagonal, PSD."""
    if mat.ndim != 2 or mat.shape[0] != mat.shape[1]:
        raise UserError(f'{_where(path, key)}: expected a square matrix, got shape {mat.shape}')
    if not np.all(np.isfinite(mat)):
        raise UserError(f'{_where(path, key)}: values must be finite')
    if not np.allclose(mat, mat.T, atol=1e-9):
        raise UserError(f'{_where(path, key)}: matrix is not symmetric')
    if not np.allclose(np.diag(mat), 1.0, atol=1e-9):
        raise UserError(f'{_where(path, key)}: diagonal must be 1')
    if np.any(np.abs(mat) > 1.0 + 1e-9):
        raise UserError(f'{_where(path, key)}: |rho| must be <= 1')
    lam_min = float(np.linalg.eigvalsh(mat).min())
    if lam_min < -tol:
        raise UserError(f'{_where(path, key)}: matrix is not positive semidefinite '
                        f'(smallest eigenvalue {lam_min:.3g})')
    return mat


def _gain(s: dict, key: str, path: str | Path | None) -> tuple[np.ndarray, np.ndarray | None]:
    """A sensor's ``gain`` (3×3, invertible, default identity) and ``gain_interval_95`` (3, 3, 2)."""
    gain = _matrix(s.get('gain', np.eye(3).tolist()), f'{key}.gain', path, (3, 3))
    if not np.linalg.det(gain) > 0:
        raise UserError(f'{_where(path, f"{key}.gain")}: must have a positive determinant (a gain '
                        f'near the identity), got {gain.tolist()}')
    iv = s.get('gain_interval_95')
    if iv is None:
        return gain, None
    iv = _matrix(iv, f'{key}.gain_interval_95', path, (3, 3, 2))
    if np.any(iv[..., 0] > iv[..., 1]):
        raise UserError(f'{_where(path, f"{key}.gain_interval_95")}: every [lo, hi] needs lo <= hi')
    return gain, iv


def _gain_residual(s: dict, key: str, path: str | Path | None) -> np.ndarray | None:
    """A sensor's ``gain_residual`` (3,) ≥ 0, or None when absent."""
    if s.get('gain_residual') is None:
        return None
    return _vector(s['gain_residual'], f'{key}.gain_residual', path, nonneg=True)


def _matrix(value: Any, key: str, path: str | Path | None, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f'{_where(path, key)}: expected an array of shape {shape}, got {value!r}') from None
    if arr.shape != shape:
        raise UserError(f'{_where(path, key)}: expected shape {shape}, got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise UserError(f'{_where(path, key)}: values must be finite')
    return arr


def _noise_terms(d: Any, key: str, path: str | Path | None) -> NoiseTerms:
    if d is None:
        return NoiseTerms()
    if not isinstance(d, dict):
        raise UserError(f'{_where(path, key)}: expected a mapping')
    out = NoiseTerms()
    out.bias = _vector(d.get('bias', [0.0] * 3), f'{key}.bias', path)
    for term in TERMS:
        if term in d:
            setattr(out, term, _vector(d[term], f'{key}.{term}', path, nonneg=True))
    for term, iv in (d.get('interval_95') or {}).items():
        if term not in TERMS:
            raise UserError(f'{_where(path, f"{key}.interval_95.{term}")}: unknown term')
        arr = np.asarray(iv, dtype=float)
        if arr.shape != (3, 2):
            raise UserError(f'{_where(path, f"{key}.interval_95.{term}")}: '
                            f'expected 3 [lo, hi] pairs, got shape {arr.shape}')
        out.interval_95[term] = arr
    for term, flags in (d.get('resolved') or {}).items():
        if term not in TERMS:
            raise UserError(f'{_where(path, f"{key}.resolved.{term}")}: unknown term')
        if not (isinstance(flags, list) and len(flags) == 3 and all(isinstance(f, bool) for f in flags)):
            raise UserError(f'{_where(path, f"{key}.resolved.{term}")}: expected 3 booleans '
                            f'[x, y, z], got {flags!r}')
        out.resolved[term] = np.array(flags, dtype=bool)
    if d.get('tones') is not None:
        out.tones = _tones(d['tones'], f'{key}.tones', path)
    return out


def _tones(value: Any, key: str, path: str | Path | None) -> list[list[Tone]]:
    """Per axis, a list of ``{frequency_hz, amplitude_deg_per_s}`` (both finite, ≥ 0)."""
    if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, list) for v in value)):
        raise UserError(f'{_where(path, key)}: expected 3 lists [x, y, z] of tones')
    out: list[list[Tone]] = []
    for a, axis in enumerate(value):
        tones = []
        for j, t in enumerate(axis):
            k = f'{key}[{a}][{j}]'
            if not (isinstance(t, dict) and set(t) == {'frequency_hz', 'amplitude_deg_per_s'}):
                raise UserError(f'{_where(path, k)}: expected {{frequency_hz, amplitude_deg_per_s}}')
            f, amp = (t['frequency_hz'], t['amplitude_deg_per_s'])
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
                       for v in (f, amp)):
                raise UserError(f'{_where(path, k)}: frequency_hz and amplitude_deg_per_s must be '
                                'numbers >= 0')
            tones.append(Tone(float(f), float(to_si(amp, 'deg_per_s'))))
        out.append(tones)
    return out


def _correlation(d: Any, key: str, n: int, path: str | Path | None) -> np.ndarray:
    if d is None:
        return Calibration.identity_correlation(n)
    if not isinstance(d, dict):
        raise UserError(f'{_where(path, key)}: expected a mapping with keys x, y, z')
    out = np.empty((3, n, n))
    for a, axis in enumerate(AXES):
        if axis not in d:
            raise UserError(f'{_where(path, f"{key}.{axis}")}: missing')
        try:
            mat = np.asarray(d[axis], dtype=float)
        except (TypeError, ValueError):
            raise UserError(f'{_where(path, f"{key}.{axis}")}: expected an {n}x{n} matrix') from None
        if mat.shape != (n, n):
            raise UserError(f'{_where(path, f"{key}.{axis}")}: expected a {n}x{n} matrix '
                            f'(one row per sensor), got shape {mat.shape}')
        out[a] = check_correlation(mat, f'{key}.{axis}', path)
    return out


def calibration_from_dict(doc: Any, path: str | Path | None = None) -> Calibration:
    """Validate a parsed document and build a :class:`Calibration`. Errors name the key."""
    if not isinstance(doc, dict):
        raise UserError(f'{path}: not a calibration document (expected a YAML mapping)')
    if doc.get('format') != FORMAT:
        raise UserError(f'{_where(path, "format")}: expected {FORMAT!r}, got {doc.get("format")!r}')
    version = doc.get('version')
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise UserError(f'{_where(path, "version")}: expected one of '
                        f'{", ".join(map(str, READABLE_VERSIONS))}, got {version!r}')
    sensors_doc = doc.get('sensors')
    if not isinstance(sensors_doc, list) or not sensors_doc:
        raise UserError(f'{_where(path, "sensors")}: missing or empty list')
    sensors = []
    for i, s in enumerate(sensors_doc):
        key = f'sensors[{i}]'
        if not isinstance(s, dict):
            raise UserError(f'{_where(path, key)}: expected a mapping')
        for req in ('name', 'topic', 'rate_hz', 'gyro'):
            if req not in s:
                raise UserError(f'{_where(path, f"{key}.{req}")}: missing')
        rate = float(s['rate_hz'])
        if not (math.isfinite(rate) and rate > 0):
            raise UserError(f'{_where(path, f"{key}.rate_hz")}: must be > 0, got {s["rate_hz"]!r}')
        q = _vector(s.get('rotation', [1, 0, 0, 0]), f'{key}.rotation', path, size=4)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:
            raise UserError(f'{_where(path, f"{key}.rotation")}: quaternion [w, x, y, z] '
                            f'must have unit norm, got {norm:.6g}')
        gyro = _noise_terms(s['gyro'], f'{key}.gyro', path)
        gain, gain_iv = _gain(s, key, path) if version >= 2 else (np.eye(3), None)
        kappa = _gain_residual(s, key, path) if version >= 2 else None
        if np.any(gyro.conservative().noise_density <= 0):   # an unresolved N: its bound counts
            raise UserError(f'{_where(path, f"{key}.gyro.noise_density")}: must be > 0 on every axis')
        sensors.append(SensorCalibration(
            name=str(s['name']), topic=str(s['topic']), rate_hz=rate, rotation=q / norm,
            time_offset_s=float(s.get('time_offset_s', 0.0)),
            gyro=gyro, accel=_noise_terms(s.get('accel'), f'{key}.accel', path),
            gain=gain, gain_interval_95=gain_iv, gain_residual=kappa))
    topics = [s.topic for s in sensors]
    if len(set(topics)) != len(topics):
        raise UserError(f'{_where(path, "sensors")}: duplicate topic in {topics}')
    n = len(sensors)
    corr = doc.get('correlation') or {}
    if not isinstance(corr, dict):
        raise UserError(f'{_where(path, "correlation")}: expected a mapping')
    known = {'format', 'version', 'source', 'sensors', 'correlation', 'notes'}
    return Calibration(
        sensors=sensors,
        gyro_random_walk_correlation=_correlation(
            corr.get('gyro_random_walk'), 'correlation.gyro_random_walk', n, path),
        gyro_white_correlation=_correlation(corr.get('gyro_white'), 'correlation.gyro_white', n, path),
        source=dict(doc.get('source') or {}),
        notes=list(doc.get('notes') or []),
        extra={k: v for k, v in doc.items() if k not in known})


def load_calibration(path: str | Path) -> Calibration:
    """Read and validate a calibration YAML; a problem is a one-line :class:`UserError`."""
    return calibration_from_dict(read_yaml(path, 'calibration file'), Path(path))


# ---------------------------------------------------------------------------- writing

def _list(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


def _terms_to_dict(t: NoiseTerms) -> dict[str, Any]:
    d: dict[str, Any] = {'bias': _list(t.bias)}
    for term in TERMS:
        d[term] = _list(getattr(t, term))
    if t.interval_95:
        d['interval_95'] = {k: _list(v) for k, v in t.interval_95.items()}
    if t.resolved:
        d['resolved'] = {k: [bool(x) for x in v] for k, v in t.resolved.items()}
    if any(t.tones):
        d['tones'] = [[{'frequency_hz': float(x.frequency_hz),
                        'amplitude_deg_per_s': float(from_si(x.amplitude, 'deg_per_s'))} for x in axis]
                      for axis in t.tones]
    return d


def _sensor_to_dict(s: SensorCalibration, with_gain: bool) -> dict[str, Any]:
    d: dict[str, Any] = {'name': s.name, 'topic': s.topic, 'rate_hz': float(s.rate_hz),
                         'rotation': _list(s.rotation), 'time_offset_s': float(s.time_offset_s)}
    if with_gain:
        d['gain'] = _list(s.gain)
        if s.gain_interval_95 is not None:
            d['gain_interval_95'] = _list(s.gain_interval_95)
        if s.gain_residual is not None:
            d['gain_residual'] = _list(s.gain_residual)
    d['gyro'] = _terms_to_dict(s.gyro)
    d['accel'] = _terms_to_dict(s.accel)
    return d


def calibration_to_dict(cal: Calibration) -> dict[str, Any]:
    """The document: version 2 when some sensor has a gain (see the module docstring), else 1."""
    with_gain = any(s.has_gain for s in cal.sensors)
    doc: dict[str, Any] = {'format': FORMAT, 'version': VERSION if with_gain else 1,
                           'source': dict(cal.source)}
    doc['sensors'] = [_sensor_to_dict(s, with_gain) for s in cal.sensors]
    doc['correlation'] = {
        'gyro_random_walk': {ax: _list(cal.gyro_random_walk_correlation[a]) for a, ax in enumerate(AXES)},
        'gyro_white': {ax: _list(cal.gyro_white_correlation[a]) for a, ax in enumerate(AXES)},
    }
    if cal.notes:
        doc['notes'] = list(cal.notes)
    doc.update(cal.extra)
    return doc


def save_calibration(cal: Calibration, path: str | Path) -> None:
    """Write ``cal`` atomically (temp file, then rename)."""
    text = yaml.safe_dump(calibration_to_dict(cal), sort_keys=False, default_flow_style=None, width=120)
    write_text_atomic(path, text)


def conservative_calibration(cal: Calibration) -> Calibration:
    """The calibration the filter runs on: every gyro term the data did not resolve at the top of
    its 95 % interval (:meth:`NoiseTerms.conservative`). A filter whose drift model Q bounds the
    true drift keeps a covariance that bounds its error; an unresolved K or R taken at its best
    estimate (often 0) would make the bias estimates overconfident and the fault screening's
    drift allowance too tight. Predictions of the noise use the best estimates (core/predict.py)."""
    if not any(s.gyro.upper_bound(t).any() for s in cal.sensors for t in TERMS):
        return cal
    return replace(cal, sensors=[replace(s, gyro=s.gyro.conservative()) for s in cal.sensors])


#: the noise terms that :func:`pool_noise_estimates` pools across the sensors
POOLED_TERMS = ('noise_density', 'bias_instability', 'random_walk', 'rate_ramp')


def pool_noise_estimates(cal: Calibration) -> Calibration:
    """Shrink each sensor's identified noise terms toward the array's common value, as far as the
    fits' own errors explain their spread (positive-part James–Stein / Efron–Morris, per term and
    axis, on log values): log v_i → m + λ (log v_i − m), m the mean of log v_i,
    λ = max(0, 1 − (n−3)/(n−1) · σ̄²/s²), s² the spread of log v_i between the sensors and σ̄² the
    mean squared error of one fit (from its 95 % interval). Identical sensors get the common value
    (their fitted scatter is estimation noise, and unequal weights from it cost precision); truly
    different sensors keep theirs (λ → 1). Left alone: fewer than 4 sensors, and a term or axis
    where some sensor has no interval or only an upper bound."""
    n = cal.n
    if n < 4:
        return cal
    new: dict[str, np.ndarray] = {}
    for term in POOLED_TERMS:
        v = np.array([getattr(s.gyro, term) for s in cal.sensors], dtype=float)       # (n, 3)
        ivs = [s.gyro.interval_95.get(term) for s in cal.sensors]
        if any(iv is None for iv in ivs):
            continue
        iv = np.array(ivs, dtype=float)                                               # (n, 3, 2)
        out = v.copy()
        for a in range(3):
            lo, hi = iv[:, a, 0], iv[:, a, 1]
            if not ((lo > 0).all() and (v[:, a] > 0).all() and (hi > lo).all()):
                continue
            lv = np.log(v[:, a])
            err2 = float(np.mean(((np.log(hi) - np.log(lo)) / (2 * 1.959964)) ** 2))
            s2 = float(np.var(lv, ddof=1))
            lam = max(0.0, 1.0 - (n - 3) / (n - 1) * err2 / s2) if s2 > 0 else 0.0
            m = float(lv.mean())
            out[:, a] = np.exp(m + lam * (lv - m))
        new[term] = out
    if not new:
        return cal
    sensors = [replace(s, gyro=replace(s.gyro, **{t: new[t][i] for t in new}))
               for i, s in enumerate(cal.sensors)]
    return replace(cal, sensors=sensors)
