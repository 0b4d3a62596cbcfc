"""Gyro-array error model (IEEE Std 952 terms) and the simulated array behind ``simulate``.

Everything inside is SI and per axis [x, y, z]. The model of one gyro axis, in its sensor frame:

    y(t_k) = R(q)ᵀ ω_body(t_k)                       (mounting, TF body -> sensor: ω_body = R(q)·y)
           + (e_{k} - e_{k-1}) / T,  e ~ N(0, Q²)     quantization Q      (σ = √3·Q/τ)
           + w_k,  w ~ N(0, N²/T)                     angle random walk N (σ = N/√τ)
           + f(t_k), 1/f PSD B²/(π f) (one-sided)     bias instability B  (σ = 0.664·B floor)
           + b(t_k), Brownian motion of intensity K²  rate random walk K  (σ = K·√(τ/3))
           + s·t_k,  |s| = R, random sign             rate ramp R         (σ = R·τ/√2)
           + b0,     b0 ~ N(0, turn_on_bias²)         turn-on bias
    rounded to the output LSB.

The rate-random-walk drivers of the N sensors are correlated per axis by an N×N correlation
matrix (the paper's eq. 13 Q). They are one Brownian motion sampled at the union of all sensors'
sampling instants, so sensors with different rates stay exactly correlated.

Time: sensor i samples at the true instants ``t_k = phase_s + k / rate_hz`` (body clock, from the
start of the run). Its header stamp is a stamping of that instant by a clock that is
``time_offset_s`` behind the body clock, plus a zero-mean Gaussian stamping error of std
``jitter_s``: ``stamp = start + t_k - time_offset_s + jitter``. So, as in the calibration
document, ``header stamp + time_offset_s`` is the body time of the sample (up to jitter). The
receive (log) stamp is ``start + t_k + latency_s``. A dropped message is removed, independently
with probability ``drop_probability``. With jitter 0 and equal rates all sensors share identical
stamps.
"""

from __future__ import annotations

import copy
import csv
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from virtual_gyro.core import portable_math
from virtual_gyro.core.calibration import check_correlation
from virtual_gyro.core.portable_math import psd_cholesky, times_transpose
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.units import UNITS, from_si, split_unit_key, to_si
from virtual_gyro.errors import UserError

STANDARD_GRAVITY = 9.80665
AXES = ('x', 'y', 'z')
#: the Allan-variance coefficient of flicker (bias-instability) noise: (2 ln 2 / π)
FLICKER_ALLAN_COEFF = 2.0 * math.log(2.0) / math.pi
#: REP 145: the sensors report no orientation. Series carry these rows as read-only broadcast views.
_NO_ORIENTATION = np.array([0.0, 0.0, 0.0, 1.0])
_NO_ORIENTATION_COV = np.array([-1.0, 0, 0, 0, 0, 0, 0, 0, 0])


# ---------------------------------------------------------------------------- the Allan model

def allan_variance_model(tau: ArrayLike, Q: ArrayLike = 0.0, N: ArrayLike = 0.0, B: ArrayLike = 0.0,
                         K: ArrayLike = 0.0, R: ArrayLike = 0.0) -> np.ndarray:
    """IEEE Std 952 Allan variance: σ²(τ) = 3Q²/τ² + N²/τ + (2 ln2/π)B² + K²τ/3 + R²τ²/2 (SI)."""
    tau = np.asarray(tau, dtype=float)
    return (3.0 * np.square(Q) / tau**2 + np.square(N) / tau + FLICKER_ALLAN_COEFF * np.square(B)
            + np.square(K) * tau / 3.0 + np.square(R) * tau**2 / 2.0)


def allan_deviation_model(tau: ArrayLike, Q: ArrayLike = 0.0, N: ArrayLike = 0.0, B: ArrayLike = 0.0,
                          K: ArrayLike = 0.0, R: ArrayLike = 0.0) -> np.ndarray:
    """Square root of :func:`allan_variance_model`."""
    return np.sqrt(allan_variance_model(tau, Q, N, B, K, R))


# ---------------------------------------------------------------------------- generators

def white_rate_noise(n: int, dt: float, N: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Angle random walk: white rate noise of density N (rad/s/√Hz), std N/√T. Shape (n, len(N))."""
    N = np.atleast_1d(np.asarray(N, dtype=float))
    return rng.standard_normal((n, N.size)) * (N / math.sqrt(dt))


def quantization_noise(n: int, dt: float, Q: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Quantization noise Q (rad): the rate of a white angle error of std Q, (e_k - e_{k-1})/T."""
    Q = np.atleast_1d(np.asarray(Q, dtype=float))
    e = rng.standard_normal((n + 1, Q.size)) * Q
    return np.diff(e, axis=0) / dt


def _regular_length(n: int) -> int:
    """The smallest 2^a·3^b·5^c ≥ n (a fast FFT length)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35 << max(0, (-(-n // p35) - 1).bit_length())  # p35 times the power of 2 ≥ n/p35
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def flicker_rate_noise(n: int, dt: float, B: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Bias instability B (rad/s): 1/f rate noise with one-sided PSD B²/(π f), Allan floor 0.664·B.

    White Gaussian noise is shaped by 1/√f in the frequency domain over a record twice as long
    as needed (so the circular wrap-around falls outside the kept samples); the DC bin is zero.
    The white noise is drawn directly as its spectrum (independent complex Gaussian bins).
    """
    B = np.atleast_1d(np.asarray(B, dtype=float))
    length = _regular_length(2 * n)
    nf = length // 2 + 1
    # the rfft of `length` unit-variance white samples: E|X_k|² = length, real DC and Nyquist bins
    spec = rng.standard_normal((B.size, nf, 2)).view(np.complex128)[..., 0]
    spec *= math.sqrt(length / 2.0)
    if length % 2 == 0:
        spec[:, -1] = spec[:, -1].real * math.sqrt(2.0)
    f = np.fft.rfftfreq(length, dt)
    gain = np.zeros_like(f)
    # white noise of unit variance has one-sided PSD 2T; the gain turns it into 1/(π f)
    gain[1:] = np.sqrt(1.0 / (math.pi * f[1:] * 2.0 * dt))
    spec *= gain
    x = np.fft.irfft(spec, n=length, axis=-1)[:, :n] * B[:, None]
    return np.ascontiguousarray(x.T)


def brownian_motion(t: np.ndarray, K: np.ndarray, corr: np.ndarray, rng: np.random.Generator, *,
                    t0: float | None = None, b0: np.ndarray | None = None) -> np.ndarray:
    """Rate random walk: N correlated Brownian motions of intensities K (rad/s²/√Hz) at times t (s).

    ``corr`` is the N×N correlation matrix of the drivers (the paper's eq. 13). The motion starts
    at ``b0`` (default 0) at time ``t0`` (default ``t[0]``), so a long record can be drawn in
    consecutive pieces. Returns (len(t), N).
    """
    inc = rng.standard_normal((t.size, K.size))
    if not np.array_equal(corr, np.eye(K.size)):
        # the unique Cholesky factor (an eigenbasis is arbitrary within a repeated eigenvalue, and
        # LAPACK kernels pick different ones), applied without BLAS: the same bits on every CPU
        inc = times_transpose(inc, psd_cholesky(corr))
    sdt = np.sqrt(np.diff(t, prepend=t[0] if t0 is None else t0))
    if sdt.size > 2 and np.all(sdt[2:] == sdt[1]):  # a uniform grid: one scale for all rows
        inc[1:] *= sdt[1] * K
        inc[0] *= sdt[0] * K
    else:
        inc *= sdt[:, None] * K[None, :]
    b = np.cumsum(inc, axis=0, out=inc)
    if b0 is not None:
        b += b0
    return b


#: union instants per piece of the correlated rate random walk (bounds its memory to ~N·8 MB)
_RRW_PIECE = 1 << 20


# ---------------------------------------------------------------------------- configuration

#: key -> SI unit (as in units.UNITS) of every numeric config key; None = dimensionless
_GYRO_KEYS = {
    'quantization': 'rad', 'noise_density': 'rad/s/sqrt(Hz)', 'bias_instability': 'rad/s',
    'random_walk': 'rad/s^2/sqrt(Hz)', 'rate_ramp': 'rad/s^2', 'turn_on_bias': 'rad/s', 'lsb': 'rad/s',
}
_ACCEL_KEYS = {
    'noise_density': 'm/s^2/sqrt(Hz)', 'random_walk': 'm/s^3/sqrt(Hz)', 'turn_on_bias': 'm/s^2',
    'lsb': 'm/s^2',
}
_SENSOR_KEYS = {
    'rate': 'Hz', 'time_offset': 's', 'phase': 's', 'jitter': 's', 'latency': 's',
    'drop_probability': None, 'rotation': None, 'gyro': 'map', 'accel': 'map',
}
_TOP_KEYS = {
    'sensor_count': None, 'duration': 's', 'start_time': 's', 'truth_rate': 'Hz', 'gravity': 'm/s^2',
    'random_walk_correlation': None, 'parameter_spread': None, 'seed': None,
    'profile': 'map', 'defaults': 'map', 'sensors': 'list',
}
_PROFILE_KEYS = {'type': None, 'components': 'list', 'file': None, 'rate': 'rad/s'}
_COMPONENT_KEYS = {'axis': None, 'amplitude': 'rad/s', 'frequency': 'Hz', 'phase': 'rad'}
#: datasheet units written next to the SI values in the sidecar (the paper's units)
GYRO_DATASHEET_UNITS = {
    'quantization': 'arcsec', 'noise_density': 'deg_per_sqrt_h', 'bias_instability': 'deg_per_h',
    'random_walk': 'deg_per_h_per_sqrt_h', 'rate_ramp': 'deg_per_h2', 'turn_on_bias': 'deg_per_h',
    'lsb': 'deg_per_s',
}
ACCEL_DATASHEET_UNITS = {'noise_density': 'ug_per_sqrt_hz', 'random_walk': 'm_per_s3_per_sqrt_hz',
                         'turn_on_bias': 'mg', 'lsb': 'mg'}

_SI_UNIT_SPELLING = {'rad': 'rad', 'rad/s': 'rad_per_s', 'Hz': 'hz', 's': 's', 'm/s^2': 'm_per_s2'}


def _where(path: str | Path | None, key: str) -> str:
    return f'{path}: key {key}' if path else f'key {key}'


def _read_keys(d: Any, spec: dict[str, str | None], prefix: str,
               path: str | Path | None) -> dict[str, Any]:
    """Check a mapping against ``spec`` and convert unit-named keys to SI (base name -> value)."""
    if d is None:
        return {}
    if not isinstance(d, dict):
        raise UserError(f'{_where(path, prefix.rstrip("."))}: expected a mapping')
    out: dict[str, Any] = {}
    for key, value in d.items():
        base, unit = split_unit_key(str(key))
        if base not in spec and str(key) in spec:  # a key that merely ends like a unit
            base, unit = str(key), None
        if base not in spec:
            raise UserError(f'{_where(path, prefix + str(key))}: unknown key '
                            f'(known: {", ".join(sorted(spec))})')
        if base in out:
            raise UserError(f'{_where(path, prefix + str(key))}: {base} is given twice')
        si = spec[base]
        if unit is not None:
            if si in (None, 'map', 'list') or UNITS[unit][0] != si:
                raise UserError(f'{_where(path, prefix + str(key))}: unit {unit} does not fit '
                                f'{base} (expected {si or "no unit"})')
            value = _number(value, prefix + str(key), path, allow_list=True)
            value = to_si(value, unit)
        out[base] = value
    return out


def _number(value: Any, key: str, path: str | Path | None, allow_list: bool = False) -> Any:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise UserError(f'{_where(path, key)}: expected a number, got {value!r}') from None
    if arr.ndim > (1 if allow_list else 0):
        raise UserError(f'{_where(path, key)}: expected a number or a list [x, y, z], got {value!r}')
    if not np.all(np.isfinite(arr)):
        raise UserError(f'{_where(path, key)}: must be finite, got {value!r}')
    return arr


def _scalar(value: Any, key: str, path: str | Path | None, lo: float | None = None,
            lo_open: bool = False, hi: float | None = None) -> float:
    v = float(_number(value, key, path))
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise UserError(f'{_where(path, key)}: must be {">" if lo_open else ">="} {lo:g}, got {v:g}')
    if hi is not None and v > hi:
        raise UserError(f'{_where(path, key)}: must be <= {hi:g}, got {v:g}')
    return v


def _axes(value: Any, key: str, path: str | Path | None, nonneg: bool = True) -> np.ndarray:
    arr = np.asarray(_number(value, key, path, allow_list=True), dtype=float)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise UserError(f'{_where(path, key)}: expected a number or 3 numbers [x, y, z], got {value!r}')
    if nonneg and np.any(arr < 0):
        raise UserError(f'{_where(path, key)}: must be >= 0, got {arr.tolist()}')
    return arr


@dataclass
class GyroErrors:
    """Per-axis gyro error terms in SI (rad, rad/s/√Hz, rad/s, rad/s²/√Hz, rad/s², rad/s, rad/s)."""

    quantization: np.ndarray = field(default_factory=lambda: np.zeros(3))
    noise_density: np.ndarray = field(default_factory=lambda: np.full(3, to_si(0.36, 'deg_per_sqrt_h')))
    bias_instability: np.ndarray = field(default_factory=lambda: np.full(3, to_si(7.5, 'deg_per_h')))
    random_walk: np.ndarray = field(
        default_factory=lambda: np.full(3, to_si(27.0, 'deg_per_h_per_sqrt_h')))
    rate_ramp: np.ndarray = field(default_factory=lambda: np.full(3, to_si(34.0, 'deg_per_h2')))
    turn_on_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lsb: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class AccelErrors:
    """Per-axis accelerometer error terms in SI (m/s²/√Hz, m/s³/√Hz, m/s², m/s²)."""

    noise_density: np.ndarray = field(default_factory=lambda: np.full(3, to_si(100.0, 'ug_per_sqrt_hz')))
    random_walk: np.ndarray = field(default_factory=lambda: np.full(3, 1e-4))
    turn_on_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lsb: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class SensorConfig:
    """One simulated IMU. ``rotation`` [w, x, y, z]: TF body -> sensor, ω_body = R(q)·y_sensor."""

    rate_hz: float = 100.0
    rotation: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    time_offset_s: float = 0.0
    phase_s: float = 0.0
    jitter_s: float = 0.0
    latency_s: float = 0.0
    drop_probability: float = 0.0
    gyro: GyroErrors = field(default_factory=GyroErrors)
    accel: AccelErrors = field(default_factory=AccelErrors)

    def duration_samples(self, duration_s: float) -> int:
        """Number of true sampling instants phase + k/rate in [0, duration)."""
        return int(math.ceil((duration_s - self.phase_s) * self.rate_hz - 1e-9))


@dataclass
class SinusoidComponent:
    """One term A·sin(2π f t + φ) of the dynamic profile on one body axis (0, 1, 2)."""

    axis: int
    amplitude: float   # rad/s
    frequency: float   # Hz
    phase: float = 0.0  # rad


def default_dynamic_components() -> list[SinusoidComponent]:
    """A few °/s to tens of °/s at 0.05-2 Hz on each axis, like the paper's dynamic (swing) test."""
    d = math.radians
    return [SinusoidComponent(0, d(20.0), 0.1), SinusoidComponent(0, d(5.0), 1.0, d(30.0)),
            SinusoidComponent(1, d(15.0), 0.2, d(60.0)), SinusoidComponent(1, d(3.0), 2.0),
            SinusoidComponent(2, d(30.0), 0.05, d(90.0)), SinusoidComponent(2, d(8.0), 0.5, d(45.0))]


@dataclass
class ProfileConfig:
    """Truth angular velocity: ``static`` (constant ``rate``), ``dynamic`` (sinusoids) or ``file``."""

    kind: str = 'static'
    rate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    components: list[SinusoidComponent] = field(default_factory=list)
    file: str | None = None
    #: the file's samples: t (M,) s and omega (M, 3) rad/s
    file_t: np.ndarray | None = field(default=None, repr=False)
    file_omega: np.ndarray | None = field(default=None, repr=False)

    def omega(self, t: np.ndarray) -> np.ndarray:
        """Body angular velocity (rad/s), shape (len(t), 3), at run times t (s)."""
        t = np.asarray(t, dtype=float)
        out = np.broadcast_to(self.rate, (t.size, 3)).copy()
        if self.kind == 'dynamic':
            for c in self.components:
                out[:, c.axis] += c.amplitude * portable_math.sin(2.0 * math.pi * c.frequency * t + c.phase)
        elif self.kind == 'file':
            for a in range(3):
                out[:, a] = np.interp(t, self.file_t, self.file_omega[:, a])
        return out


def load_profile_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a truth profile CSV: header ``t, wx, wy, wz`` (s, rad/s; or ``wx_deg_per_s`` ...)."""
    p = Path(path)
    try:
        with p.open(newline='') as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise UserError(f'{p}: cannot read profile ({exc.strerror})') from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith('#')]
    if len(rows) < 3:
        raise UserError(f'{p}: profile needs a header row t, wx, wy, wz and at least 2 rows')
    header = [h.strip() for h in rows[0]]
    scale = {}
    for h in header:
        base, unit = split_unit_key(h)
        if base in ('t', 'wx', 'wy', 'wz'):
            want = 's' if base == 't' else 'rad/s'
            if unit is not None and UNITS[unit][0] != want:
                raise UserError(f'{p}: column {h}: unit {unit} does not fit {base} ({want})')
            scale[base] = (header.index(h), 1.0 if unit is None else UNITS[unit][1])
    missing = [c for c in ('t', 'wx', 'wy', 'wz') if c not in scale]
    if missing:
        raise UserError(f'{p}: missing column(s) {", ".join(missing)} (header: {", ".join(header)})')
    try:
        data = np.array([[float(r[i]) for i in range(len(header))] for r in rows[1:]])
    except (ValueError, IndexError):
        raise UserError(f'{p}: every row needs {len(header)} numbers') from None
    if not np.all(np.isfinite(data)):
        raise UserError(f'{p}: values must be finite')
    t = data[:, scale['t'][0]] * scale['t'][1]
    if np.any(np.diff(t) <= 0):
        raise UserError(f'{p}: column t must be strictly increasing')
    omega = np.stack([data[:, scale[c][0]] * scale[c][1] for c in ('wx', 'wy', 'wz')], axis=1)
    return t, omega


def _correlation_matrices(value: Any, n: int, path: str | Path | None) -> np.ndarray:
    key = 'random_walk_correlation'
    if value is None:
        return np.broadcast_to(np.eye(n), (3, n, n)).copy()
    if isinstance(value, dict):
        unknown = set(value) - set(AXES)
        if unknown or set(value) != set(AXES):
            raise UserError(f'{_where(path, key)}: expected a number, an {n}x{n} matrix, '
                            f'or a mapping with keys x, y, z')
        mats = [value[a] for a in AXES]
    else:
        mats = [value] * 3
    out = np.empty((3, n, n))
    for a, m in enumerate(mats):
        k = f'{key}.{AXES[a]}' if isinstance(value, dict) else key
        try:
            arr = np.asarray(m, dtype=float)
        except (TypeError, ValueError):
            raise UserError(f'{_where(path, k)}: expected a number or an {n}x{n} matrix') from None
        if arr.ndim == 0:
            rho = float(arr)
            if not -1.0 <= rho <= 1.0:
                raise UserError(f'{_where(path, k)}: rho must be in [-1, 1], got {rho:g}')
            arr = np.full((n, n), rho)
            np.fill_diagonal(arr, 1.0)
        elif arr.shape != (n, n):
            raise UserError(f'{_where(path, k)}: expected an {n}x{n} matrix (one row per sensor), '
                            f'got shape {arr.shape}')
        try:
            out[a] = check_correlation(arr, k, path)
        except UserError as exc:
            if arr.ndim == 2 and n > 1 and np.allclose(arr, arr[0, 1] + (1 - arr[0, 1]) * np.eye(n)):
                raise UserError(f'{exc} (a common rho must be >= {-1.0 / (n - 1):.4g} for {n} sensors)'
                                ) from None
            raise
    return out


def _apply_sensor(sc: SensorConfig, d: Any, prefix: str, path: str | Path | None) -> SensorConfig:
    vals = _read_keys(d, _SENSOR_KEYS, prefix, path)
    sc = copy.deepcopy(sc)
    if 'rate' in vals:
        sc.rate_hz = _scalar(vals['rate'], prefix + 'rate_hz', path, lo=0.0, lo_open=True)
    for name in ('time_offset', 'phase', 'jitter', 'latency'):
        if name in vals:
            v = _scalar(vals[name], f'{prefix}{name}_s', path,
                        lo=None if name == 'time_offset' else 0.0)
            setattr(sc, f'{name}_s', v)
    if 'drop_probability' in vals:
        sc.drop_probability = _scalar(vals['drop_probability'], prefix + 'drop_probability', path,
                                      lo=0.0, hi=0.5)
    if 'rotation' in vals:
        q = np.asarray(_number(vals['rotation'], prefix + 'rotation', path, allow_list=True), dtype=float)
        if q.shape != (4,):
            raise UserError(f'{_where(path, prefix + "rotation")}: expected a quaternion [w, x, y, z]')
        norm = portable_math.sqrt_sum_squares(q)
        if abs(norm - 1.0) > 1e-3:
            raise UserError(f'{_where(path, prefix + "rotation")}: quaternion [w, x, y, z] must have '
                            f'unit norm, got {norm:.6g}')
        sc.rotation = q / norm
    for group, spec in (('gyro', _GYRO_KEYS), ('accel', _ACCEL_KEYS)):
        g = _read_keys(vals.get(group), spec, f'{prefix}{group}.', path)
        target = getattr(sc, group)
        for name, v in g.items():
            setattr(target, name, _axes(v, f'{prefix}{group}.{name}', path))
    return sc


@dataclass
class SimulationConfig:
    """Everything ``simulate`` needs, in SI. Defaults: the paper's Table 1 array (16 static gyros)."""

    sensors: list[SensorConfig] = field(default_factory=lambda: [SensorConfig() for _ in range(16)])
    duration_s: float = 3600.0
    start_time_s: float = 1.7e9
    truth_rate_hz: float | None = None
    gravity: float = STANDARD_GRAVITY
    #: (3, N, N): per axis, the correlation of the rate-random-walk drivers (paper eq. 13)
    random_walk_correlation: np.ndarray | None = None
    #: relative (log-normal) sensor-to-sensor spread of the noise terms; 0 = all equal
    parameter_spread: float = 0.0
    profile: ProfileConfig = field(default_factory=ProfileConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.random_walk_correlation is None:
            self.random_walk_correlation = np.broadcast_to(np.eye(self.n), (3, self.n, self.n)).copy()

    @property
    def n(self) -> int:
        return len(self.sensors)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, path: str | Path | None = None, *,
                  sensor_count: int | None = None, duration_s: float | None = None,
                  rate_hz: float | None = None, profile: str | None = None,
                  seed: int | None = None) -> SimulationConfig:
        """Validate a config mapping (SI or unit-named keys); keyword overrides win (the CLI's flags).

        ``sensors`` is a list of per-sensor overrides of ``defaults``; the count is
        ``sensor_count`` (or the list's length, or 16). ``rate_hz`` overrides every sensor's rate.
        """
        vals = _read_keys(d or {}, _TOP_KEYS, '', path)
        defaults = _apply_sensor(SensorConfig(), vals.get('defaults'), 'defaults.', path)
        per = vals.get('sensors') or []
        if not isinstance(per, list):
            raise UserError(f'{_where(path, "sensors")}: expected a list of per-sensor mappings')
        n = sensor_count
        if n is None and 'sensor_count' in vals:
            n = vals['sensor_count']
            if isinstance(n, bool) or not isinstance(n, int):
                raise UserError(f'{_where(path, "sensor_count")}: expected an integer, got {n!r}')
        if n is None:
            n = len(per) or 16
        if n < 1:
            raise UserError(f'{_where(path, "sensor_count")}: need at least 1 sensor, got {n}')
        if len(per) > n:
            raise UserError(f'{_where(path, "sensors")}: {len(per)} per-sensor entries for {n} sensors')
        sensors = [_apply_sensor(defaults, per[i] if i < len(per) else None, f'sensors[{i}].', path)
                   for i in range(n)]
        if rate_hz is not None:
            if not rate_hz > 0:
                raise UserError(f'--rate must be > 0, got {rate_hz:g}')
            for s in sensors:
                s.rate_hz = float(rate_hz)
        cfg = cls(sensors=sensors)
        cfg.duration_s = _scalar(vals['duration'], 'duration_s', path, lo=0.0, lo_open=True) \
            if 'duration' in vals else cfg.duration_s
        if duration_s is not None:
            if not duration_s > 0:
                raise UserError(f'--duration must be > 0, got {duration_s:g}')
            cfg.duration_s = float(duration_s)
        if 'start_time' in vals:
            cfg.start_time_s = _scalar(vals['start_time'], 'start_time_s', path, lo=1.0)
        if vals.get('truth_rate') is not None:
            cfg.truth_rate_hz = _scalar(vals['truth_rate'], 'truth_rate_hz', path, lo=0.0, lo_open=True)
        if 'gravity' in vals:
            cfg.gravity = _scalar(vals['gravity'], 'gravity', path)
        if 'parameter_spread' in vals:
            cfg.parameter_spread = _scalar(vals['parameter_spread'], 'parameter_spread', path,
                                           lo=0.0, hi=2.0)
        s = seed if seed is not None else vals.get('seed', 0)
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise UserError(f'{_where(path, "seed")}: expected a non-negative integer, got {s!r}')
        cfg.seed = s
        cfg.random_walk_correlation = _correlation_matrices(vals.get('random_walk_correlation'), n, path)
        cfg.profile = _profile(vals.get('profile'), path, profile)
        for i, sc in enumerate(cfg.sensors):
            if sc.phase_s * sc.rate_hz >= 1.0:
                raise UserError(f'{_where(path, f"sensors[{i}].phase_s")}: must be < one sample period '
                                f'({1.0 / sc.rate_hz:g} s)')
            if sc.duration_samples(cfg.duration_s) < 2:
                raise UserError(f'{_where(path, "duration_s")}: shorter than 2 samples of sensor {i}')
        if cfg.profile.kind == 'file':
            t0, t1 = cfg.profile.file_t[0], cfg.profile.file_t[-1]
            if t0 > 0.0 or t1 < cfg.duration_s:
                raise UserError(f'{cfg.profile.file}: profile covers {t0:g}..{t1:g} s, the run needs '
                                f'0..{cfg.duration_s:g} s (use --duration)')
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """Canonical SI mapping; ``from_dict(cfg.to_dict())`` gives this config back."""
        out: dict[str, Any] = {
            'sensor_count': self.n, 'duration_s': float(self.duration_s),
            'start_time_s': float(self.start_time_s), 'gravity': float(self.gravity),
            'parameter_spread': float(self.parameter_spread), 'seed': int(self.seed),
        }
        if self.truth_rate_hz is not None:
            out['truth_rate_hz'] = float(self.truth_rate_hz)
        out['random_walk_correlation'] = {a: self.random_walk_correlation[i].tolist()
                                          for i, a in enumerate(AXES)}
        p: dict[str, Any] = {'type': self.profile.kind, 'rate': self.profile.rate.tolist()}
        if self.profile.kind == 'dynamic':
            p['components'] = [{'axis': AXES[c.axis], 'amplitude': c.amplitude, 'frequency_hz': c.frequency,
                                'phase': c.phase} for c in self.profile.components]
        if self.profile.kind == 'file':
            p['file'] = str(self.profile.file)
        out['profile'] = p
        out['sensors'] = [_sensor_to_dict(s) for s in self.sensors]
        return out


def _sensor_to_dict(s: SensorConfig) -> dict[str, Any]:
    return {
        'rate_hz': float(s.rate_hz), 'rotation': np.asarray(s.rotation, dtype=float).tolist(),
        'time_offset_s': float(s.time_offset_s), 'phase_s': float(s.phase_s),
        'jitter_s': float(s.jitter_s), 'latency_s': float(s.latency_s),
        'drop_probability': float(s.drop_probability),
        'gyro': {f.name: getattr(s.gyro, f.name).tolist() for f in fields(GyroErrors)},
        'accel': {f.name: getattr(s.accel, f.name).tolist() for f in fields(AccelErrors)},
    }


def _profile(value: Any, path: str | Path | None, override: str | None) -> ProfileConfig:
    if override is not None:
        value = override
    if value is None:
        return ProfileConfig()
    if isinstance(value, str):
        value = {'type': value} if value in ('static', 'dynamic') else {'type': 'file', 'file': value}
    vals = _read_keys(value, _PROFILE_KEYS, 'profile.', path)
    kind = vals.get('type', 'static')
    if kind not in ('static', 'dynamic', 'file'):
        raise UserError(f'{_where(path, "profile.type")}: expected static, dynamic or file, got {kind!r}')
    prof = ProfileConfig(kind=kind)
    if 'rate' in vals:
        prof.rate = _axes(vals['rate'], 'profile.rate', path, nonneg=False)
    if kind == 'dynamic':
        comps = vals.get('components')
        if comps is None:
            prof.components = default_dynamic_components()
        else:
            if not isinstance(comps, list):
                raise UserError(f'{_where(path, "profile.components")}: expected a list')
            for i, c in enumerate(comps):
                k = f'profile.components[{i}].'
                cv = _read_keys(c, _COMPONENT_KEYS, k, path)
                for req in ('axis', 'amplitude', 'frequency'):
                    if req not in cv:
                        raise UserError(f'{_where(path, k + req)}: missing')
                if cv['axis'] not in AXES:
                    raise UserError(f'{_where(path, k + "axis")}: expected x, y or z, got {cv["axis"]!r}')
                prof.components.append(SinusoidComponent(
                    AXES.index(cv['axis']), _scalar(cv['amplitude'], k + 'amplitude', path),
                    _scalar(cv['frequency'], k + 'frequency_hz', path, lo=0.0),
                    _scalar(cv.get('phase', 0.0), k + 'phase', path)))
    elif kind == 'file':
        if 'file' not in vals:
            raise UserError(f'{_where(path, "profile.file")}: missing (the CSV with t, wx, wy, wz)')
        f = Path(str(vals['file']))
        if not f.is_absolute() and path is not None and not f.exists():
            f = Path(path).parent / f
        prof.file = str(f)
        prof.file_t, prof.file_omega = load_profile_csv(f)
    return prof


# ---------------------------------------------------------------------------- the simulation

@dataclass
class SensorTruth:
    """The exact parameters one simulated sensor was drawn with (SI, per axis)."""

    name: str
    topic: str
    config: SensorConfig          # after the per-sensor spread is applied
    rate_ramp_slope: np.ndarray   # signed ramp (rad/s²), |slope| = config.gyro.rate_ramp
    gyro_turn_on_bias: np.ndarray  # the drawn constant bias (rad/s)
    accel_turn_on_bias: np.ndarray  # (m/s²)
    samples: int                  # true sampling instants in the run
    dropped: int                  # messages removed


@dataclass
class SimulatedArray:
    """Output of :func:`simulate_array`: ``sensors[i]`` on ``/imu{i}/data``, ``truth`` on ``/truth/imu``.

    ``sample_time_ns[i]``: the true (body-clock) sampling instant of each delivered message of
    sensor i. ``components[i]`` (only with ``keep_components``): each gyro error term alone,
    (M_i, 3) in the sensor frame, aligned with the delivered messages. The series' constant
    fields (orientation, its covariance, gyro/accel covariances: diag N²/T + lsb²/12 per axis)
    are read-only broadcast views, to keep a long run's memory to the varying data.
    """

    config: SimulationConfig
    seed: int
    sensors: list[ImuSeries]
    truth: ImuSeries
    params: list[SensorTruth]
    sample_time_ns: list[np.ndarray]
    components: list[dict[str, np.ndarray]] | None = None


def _spread(x: np.ndarray, spread: float, rng: np.random.Generator) -> np.ndarray:
    if spread <= 0.0:
        return x.copy()
    return x * portable_math.exp(spread * rng.standard_normal(3))


def _attitude_gravity(prof: ProfileConfig, t_grid: np.ndarray, g: float) -> np.ndarray:
    """Specific force of gravity in the body frame, R_nbᵀ·[0, 0, g], on ``t_grid``; level at t = 0.

    The attitude is integrated exactly for ω held at its mid-step value (a cumulative quaternion
    product, done as a parallel prefix scan), in :mod:`portable_math` operations only.
    """
    if prof.kind == 'static' and not np.any(prof.rate):
        return np.broadcast_to([0.0, 0.0, g], (t_grid.size, 3)).copy()
    dt = np.diff(t_grid)
    w_mid = prof.omega(t_grid[:-1] + 0.5 * dt)
    quats = np.empty((t_grid.size, 4))
    quats[0] = [1.0, 0.0, 0.0, 0.0]
    quats[1:] = portable_math.quaternion_from_rotvec(w_mid * dt[:, None])
    # Hillis-Steele scan: quats[k] = d_0 d_1 ... d_k (body-frame increments on the right)
    s = 1
    while s < t_grid.size:
        quats[s:] = portable_math.normalized(portable_math.quaternion_product(quats[:-s], quats[s:]))
        s *= 2
    w, x, y, z = quats.T
    # R_nbᵀ·[0, 0, g] is g times the last row of R_nb
    return np.stack([g * (2.0 * (x * z - w * y)), g * (2.0 * (y * z + w * x)),
                     g * (1.0 - 2.0 * (x * x + y * y))], axis=1)


def simulate_array(cfg: SimulationConfig, seed: int | None = None, *,
                   keep_components: bool = False) -> SimulatedArray:
    """Simulate the array. ``seed`` (default ``cfg.seed``) fixes every random draw.

    Each sensor draws from its own spawned random stream (so sensor i is the same whatever the
    others do), except the correlated rate-random-walk drivers, which share one stream.
    """
    seed = cfg.seed if seed is None else int(seed)
    root = np.random.SeedSequence(seed)
    shared_ss, *sensor_ss = root.spawn(cfg.n + 1)
    start_ns = int(round(cfg.start_time_s * 1e9))
    n = cfg.n

    # true sampling instants of every sensor, integer ns from the run start
    t_ns = []
    for sc in cfg.sensors:
        k = np.arange(sc.duration_samples(cfg.duration_s), dtype=np.float64)
        t_ns.append(np.round(sc.phase_s * 1e9 + k * (1e9 / sc.rate_hz)).astype(np.int64))

    # the truth grid, and gravity interpolated to any time
    truth_rate = cfg.truth_rate_hz or max(sc.rate_hz for sc in cfg.sensors)
    m_truth = int(math.ceil(cfg.duration_s * truth_rate - 1e-9))
    truth_t_ns = np.round(np.arange(m_truth + 2, dtype=np.float64) * (1e9 / truth_rate)).astype(np.int64)
    grav_grid = _attitude_gravity(cfg.profile, truth_t_ns * 1e-9, cfg.gravity)

    static = cfg.profile.kind == 'static' and not np.any(cfg.profile.rate)

    def gravity_at(tns: np.ndarray) -> np.ndarray:
        ts = tns * 1e-9
        return np.stack([np.interp(ts, truth_t_ns * 1e-9, grav_grid[:, a]) for a in range(3)], axis=1)

    # per-sensor parameters (spread), drawn first from each sensor's stream
    streams = [np.random.default_rng(ss) for ss in sensor_ss]
    sub = [ss.spawn(10) for ss in sensor_ss]
    configs = []
    for i, sc in enumerate(cfg.sensors):
        sc = copy.deepcopy(sc)
        rng = streams[i]
        for grp, flds in ((sc.gyro, ('quantization', 'noise_density', 'bias_instability', 'random_walk',
                                     'rate_ramp')), (sc.accel, ('noise_density', 'random_walk'))):
            for f in flds:
                setattr(grp, f, _spread(getattr(grp, f), cfg.parameter_spread, rng))
        configs.append(sc)

    # the correlated rate random walk, one Brownian motion per axis at the union of instants
    K = np.array([sc.gyro.random_walk for sc in configs])  # (n, 3)
    rrw = [np.zeros((t.size, 3)) for t in t_ns]
    if np.any(K > 0):
        same = all(t.size == t_ns[0].size and np.array_equal(t, t_ns[0]) for t in t_ns)
        union = t_ns[0] if same else np.unique(np.concatenate(t_ns))
        idx = [np.searchsorted(union, t) for t in t_ns] if not same else []
        shared = np.random.default_rng(shared_ss)
        union_s = union * 1e-9
        for a in range(3):
            b = None
            for lo in range(0, union.size, _RRW_PIECE):
                hi = min(lo + _RRW_PIECE, union.size)
                b = brownian_motion(union_s[lo:hi], K[:, a], cfg.random_walk_correlation[a], shared,
                                    t0=None if lo == 0 else union_s[lo - 1],
                                    b0=None if b is None else b[-1])
                for i in range(n):
                    if same:
                        rrw[i][lo:hi, a] = b[:, i]
                    else:
                        j0, j1 = np.searchsorted(idx[i], [lo, hi])
                        rrw[i][j0:j1, a] = b[idx[i][j0:j1] - lo, i]

    series, params, times, comps = [], [], [], []
    for i, sc in enumerate(configs):
        g_rng = [np.random.default_rng(s) for s in sub[i]]
        tk = t_ns[i]
        m = tk.size
        dt = 1.0 / sc.rate_hz
        t_s = tk * 1e-9
        # y_sensor = R(q)ᵀ·ω_body for the TF rotation body -> sensor
        rot_t = portable_math.quaternion_matrix(sc.rotation).T
        omega_b = cfg.profile.omega(t_s)
        gy = sc.gyro
        gyro = portable_math.times_transpose(omega_b, rot_t)
        parts: dict[str, np.ndarray] = {}
        if np.any(gy.quantization):
            parts['quantization'] = quantization_noise(m, dt, gy.quantization, g_rng[0])
        if np.any(gy.noise_density):
            parts['white'] = white_rate_noise(m, dt, gy.noise_density, g_rng[1])
        if np.any(gy.bias_instability):
            parts['flicker'] = flicker_rate_noise(m, dt, gy.bias_instability, g_rng[2])
        if np.any(K > 0):
            parts['random_walk'] = rrw[i]
        slope = gy.rate_ramp * np.where(g_rng[3].random(3) < 0.5, -1.0, 1.0)
        if np.any(slope):
            parts['ramp'] = t_s[:, None] * slope[None, :]
        b0 = g_rng[4].standard_normal(3) * gy.turn_on_bias
        gyro += b0
        for v in parts.values():
            gyro += v
        gyro = _round_lsb(gyro, gy.lsb)

        ac = sc.accel
        a0 = g_rng[5].standard_normal(3) * ac.turn_on_bias
        if static:
            accel = np.empty((m, 3))
            accel[:] = portable_math.times_transpose(np.array([[0.0, 0.0, cfg.gravity]]), rot_t)[0] + a0
        else:
            accel = portable_math.times_transpose(gravity_at(tk), rot_t) + a0
        if np.any(ac.noise_density):
            accel += white_rate_noise(m, dt, ac.noise_density, g_rng[6])
        if np.any(ac.random_walk):
            accel += np.cumsum(g_rng[9].standard_normal((m, 3)) * (ac.random_walk * math.sqrt(dt)), axis=0)
        accel = _round_lsb(accel, ac.lsb)

        stamp = start_ns + tk - int(round(sc.time_offset_s * 1e9))
        if sc.jitter_s > 0:
            stamp = stamp + np.round(g_rng[7].standard_normal(m) * (sc.jitter_s * 1e9)).astype(np.int64)
        recv = start_ns + tk + int(round(sc.latency_s * 1e9))
        sel: slice | np.ndarray = slice(None)
        if sc.drop_probability > 0:
            sel = g_rng[8].random(m) >= sc.drop_probability
        m_out = m if isinstance(sel, slice) else int(sel.sum())
        gyro_cov = np.zeros(9)
        gyro_cov[[0, 4, 8]] = np.square(gy.noise_density) / dt + np.square(gy.lsb) / 12.0
        accel_cov = np.zeros(9)
        accel_cov[[0, 4, 8]] = np.square(ac.noise_density) / dt + np.square(ac.lsb) / 12.0
        name = f'imu{i}'
        s = ImuSeries(topic=f'/{name}/data', frame_id=name, stamp_ns=stamp[sel], gyro=gyro[sel],
                      accel=accel[sel], recv_ns=recv[sel],
                      orientation=np.broadcast_to(_NO_ORIENTATION, (m_out, 4)),
                      orientation_cov=np.broadcast_to(_NO_ORIENTATION_COV, (m_out, 9)),
                      gyro_cov=np.broadcast_to(gyro_cov, (m_out, 9)),
                      accel_cov=np.broadcast_to(accel_cov, (m_out, 9)))
        series.append(s)
        times.append(start_ns + tk[sel])
        params.append(SensorTruth(name=name, topic=s.topic, config=sc, rate_ramp_slope=slope,
                                  gyro_turn_on_bias=b0, accel_turn_on_bias=a0, samples=m,
                                  dropped=int(m - m_out)))
        if keep_components:
            comps.append({k: parts[k][sel] if k in parts else np.zeros((m_out, 3)) for k in
                          ('quantization', 'white', 'flicker', 'random_walk', 'ramp')})

    tt = truth_t_ns[:m_truth]
    truth = ImuSeries(topic='/truth/imu', frame_id='base_link', stamp_ns=start_ns + tt,
                      gyro=cfg.profile.omega(tt * 1e-9), accel=grav_grid[:m_truth],
                      orientation=np.broadcast_to(_NO_ORIENTATION, (m_truth, 4)),
                      orientation_cov=np.broadcast_to(_NO_ORIENTATION_COV, (m_truth, 9)),
                      gyro_cov=np.broadcast_to(np.zeros(9), (m_truth, 9)),
                      accel_cov=np.broadcast_to(np.zeros(9), (m_truth, 9)))
    return SimulatedArray(config=cfg, seed=seed, sensors=series, truth=truth, params=params,
                          sample_time_ns=times, components=comps if keep_components else None)


def _round_lsb(x: np.ndarray, lsb: np.ndarray) -> np.ndarray:
    """Output LSB: round each axis to a multiple of its step (0 = no rounding)."""
    if not np.any(lsb):
        return x
    step = np.where(lsb > 0, lsb, 1.0)
    return np.where(lsb > 0, np.round(x / step) * step, x)


# ---------------------------------------------------------------------------- reporting helpers

def sensor_truth_to_dict(p: SensorTruth) -> dict[str, Any]:
    """The exact parameters of one sensor, SI plus the paper's datasheet units (sidecar YAML)."""
    d = _sensor_to_dict(p.config)
    d = {'name': p.name, 'topic': p.topic, **d}
    d['gyro']['rate_ramp_slope'] = p.rate_ramp_slope.tolist()
    d['gyro']['turn_on_bias_value'] = p.gyro_turn_on_bias.tolist()
    d['accel']['turn_on_bias_value'] = p.accel_turn_on_bias.tolist()
    units = dict(GYRO_DATASHEET_UNITS, rate_ramp_slope='deg_per_h2', turn_on_bias_value='deg_per_h')
    d['gyro_datasheet'] = {f'{k}_{units[k]}': np.asarray(from_si(v, units[k])).tolist()
                           for k, v in d['gyro'].items()}
    aunits = dict(ACCEL_DATASHEET_UNITS, turn_on_bias_value='mg')
    d['accel_datasheet'] = {f'{k}_{aunits[k]}': np.asarray(from_si(v, aunits[k])).tolist()
                            for k, v in d['accel'].items()}
    d['samples'] = p.samples
    d['dropped'] = p.dropped
    return d
