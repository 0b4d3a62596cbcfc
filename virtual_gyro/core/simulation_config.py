"""The simulator's configuration: typed records for the array, its sensors and the motion profile,
parsed and validated from YAML mappings with unit-named keys (``noise_density_deg_per_sqrt_h``: SI inside).
"""

from __future__ import annotations

import copy
import csv
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from virtual_gyro.core import portable_math
from virtual_gyro.core.calibration import check_correlation
from virtual_gyro.core.units import UNITS, split_unit_key, to_si
from virtual_gyro.errors import UserError

STANDARD_GRAVITY = 9.80665
AXES = ('x', 'y', 'z')


#: key -> SI unit (as in units.UNITS) of every numeric config key; None = dimensionless
_GYRO_KEYS = {
    'quantization': 'rad', 'noise_density': 'rad/s/sqrt(Hz)', 'bias_instability': 'rad/s',
    'random_walk': 'rad/s^2/sqrt(Hz)', 'rate_ramp': 'rad/s^2', 'turn_on_bias': 'rad/s', 'lsb': 'rad/s',
    'scale_factor': '1', 'misalignment': 'rad', 'g_sensitivity': 'rad/s/(m/s^2)',
}
#: the gyro's gain errors: 1-sigma per sensor axis of values drawn per sensor (see GyroErrors)
GAIN_TERMS = ('scale_factor', 'misalignment', 'g_sensitivity')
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
    'lsb': 'deg_per_s', 'scale_factor': 'ppm', 'misalignment': 'deg', 'g_sensitivity': 'deg_per_s_per_g',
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
    """Per-axis gyro error terms in SI (rad, rad/s/√Hz, rad/s, rad/s²/√Hz, rad/s², rad/s, rad/s).

    The gain errors (IEEE Std 952 scale factor and input-axis misalignment, and the
    g-sensitivity) are, like ``turn_on_bias``, the 1-sigma of values drawn once per sensor, for
    sensor axis a (row a of the matrices): ``scale_factor`` (relative, e.g. 0.01 = 1 %) of the
    diagonal error s_a; ``misalignment`` (rad) of the two off-diagonal elements M_ab, b ≠ a (a
    small angle: axis a senses ω_b by M_ab); ``g_sensitivity`` (rad/s per m/s²) of the three
    elements S_ab (the rate axis a reads per unit specific force along b).
    """

    quantization: np.ndarray = field(default_factory=lambda: np.zeros(3))
    noise_density: np.ndarray = field(default_factory=lambda: np.full(3, to_si(0.36, 'deg_per_sqrt_h')))
    bias_instability: np.ndarray = field(default_factory=lambda: np.full(3, to_si(7.5, 'deg_per_h')))
    random_walk: np.ndarray = field(
        default_factory=lambda: np.full(3, to_si(27.0, 'deg_per_h_per_sqrt_h')))
    rate_ramp: np.ndarray = field(default_factory=lambda: np.full(3, to_si(34.0, 'deg_per_h2')))
    turn_on_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lsb: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale_factor: np.ndarray = field(default_factory=lambda: np.zeros(3))
    misalignment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    g_sensitivity: np.ndarray = field(default_factory=lambda: np.zeros(3))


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
        out['sensors'] = [sensor_config_to_dict(s) for s in self.sensors]
        return out


def sensor_config_to_dict(s: SensorConfig) -> dict[str, Any]:
    """A sensor's config in SI; a gain error term only when set (so older sidecars stay as they were)."""
    return {
        'rate_hz': float(s.rate_hz), 'rotation': np.asarray(s.rotation, dtype=float).tolist(),
        'time_offset_s': float(s.time_offset_s), 'phase_s': float(s.phase_s),
        'jitter_s': float(s.jitter_s), 'latency_s': float(s.latency_s),
        'drop_probability': float(s.drop_probability),
        'gyro': {f.name: getattr(s.gyro, f.name).tolist() for f in fields(GyroErrors)
                 if f.name not in GAIN_TERMS or np.any(getattr(s.gyro, f.name))},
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
