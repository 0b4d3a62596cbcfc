"""The simulated gyro array behind ``simulate``: the IEEE Std 952 error model of each sensor, its sampling.

Everything inside is SI and per axis [x, y, z]. The model of one gyro axis, in its sensor frame:

    y(t_k) = (I + diag(s) + M) R(q)ᵀ ω_body(t_k)     (mounting, TF body -> sensor: ω_body = R(q)·y;
                                                      scale factor s, misalignment M, zero diagonal)
           + S f(t_k)                                 g-sensitivity S, f the specific force (sensor frame)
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
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from virtual_gyro.core import portable_math
from virtual_gyro.core.noise_processes import (
    brownian_motion,
    flicker_rate_noise,
    quantization_noise,
    white_rate_noise,
)
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.simulation_config import (
    ACCEL_DATASHEET_UNITS,
    GAIN_TERMS,
    GYRO_DATASHEET_UNITS,
    ProfileConfig,
    SensorConfig,
    SimulationConfig,
    sensor_config_to_dict,
)
from virtual_gyro.core.units import from_si

__all__ = ['SensorTruth', 'SimulatedArray', 'SimulationConfig', 'sensor_truth_to_dict', 'simulate_array']

#: REP 145: the sensors report no orientation. Series carry these rows as read-only broadcast views.
_NO_ORIENTATION = np.array([0.0, 0.0, 0.0, 1.0])
_NO_ORIENTATION_COV = np.array([-1.0, 0, 0, 0, 0, 0, 0, 0, 0])
#: union instants per piece of the correlated rate random walk (bounds its memory to ~N·8 MB)
_RRW_PIECE = 1 << 20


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
    #: the drawn gain errors: y = (I + diag(scale_factor) + misalignment) R(q)ᵀ ω + g_sensitivity f + ...
    scale_factor: np.ndarray = field(default_factory=lambda: np.zeros(3))
    misalignment: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))   # rad, zero diagonal
    g_sensitivity: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # rad/s per m/s²

    @property
    def gain(self) -> np.ndarray:
        """The gyro's 3×3 gain matrix in the sensor frame, I + diag(s) + M."""
        return np.eye(3) + np.diag(self.scale_factor) + self.misalignment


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


def _sampling_instants(cfg: SimulationConfig) -> list[np.ndarray]:
    """True sampling instants of every sensor, integer ns from the run start: phase + k/rate."""
    out = []
    for sc in cfg.sensors:
        k = np.arange(sc.duration_samples(cfg.duration_s), dtype=np.float64)
        out.append(np.round(sc.phase_s * 1e9 + k * (1e9 / sc.rate_hz)).astype(np.int64))
    return out


def _spread_sensors(cfg: SimulationConfig, streams: list[np.random.Generator]) -> list[SensorConfig]:
    """Each sensor's config with its noise terms spread (log-normal), drawn first from its own stream."""
    configs = []
    for sc, rng in zip(cfg.sensors, streams, strict=True):
        sc = copy.deepcopy(sc)
        for grp, flds in ((sc.gyro, ('quantization', 'noise_density', 'bias_instability', 'random_walk',
                                     'rate_ramp')), (sc.accel, ('noise_density', 'random_walk'))):
            for f in flds:
                setattr(grp, f, _spread(getattr(grp, f), cfg.parameter_spread, rng))
        configs.append(sc)
    return configs


def _correlated_random_walk(cfg: SimulationConfig, configs: list[SensorConfig], t_ns: list[np.ndarray],
                            shared: np.random.Generator) -> list[np.ndarray]:
    """Rate random walk of every sensor (M_i, 3): one correlated Brownian motion per axis (eq. 13).

    It is drawn at the union of all sampling instants, in pieces of ``_RRW_PIECE`` instants, so sensors
    of different rates stay exactly correlated.
    """
    n = cfg.n
    K = np.array([sc.gyro.random_walk for sc in configs])  # (n, 3)
    rrw = [np.zeros((t.size, 3)) for t in t_ns]
    if not np.any(K > 0):
        return rrw
    same = all(t.size == t_ns[0].size and np.array_equal(t, t_ns[0]) for t in t_ns)
    union = t_ns[0] if same else np.unique(np.concatenate(t_ns))
    idx = [np.searchsorted(union, t) for t in t_ns] if not same else []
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
    return rrw


def _gyro_error_terms(gy, m: int, dt: float, t_s: np.ndarray, rrw: np.ndarray | None,
                      g_rng: list[np.random.Generator]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The gyro's IEEE Std 952 terms by name (each (m, 3)), and its signed rate-ramp slope."""
    parts: dict[str, np.ndarray] = {}
    if np.any(gy.quantization):
        parts['quantization'] = quantization_noise(m, dt, gy.quantization, g_rng[0])
    if np.any(gy.noise_density):
        parts['white'] = white_rate_noise(m, dt, gy.noise_density, g_rng[1])
    if np.any(gy.bias_instability):
        parts['flicker'] = flicker_rate_noise(m, dt, gy.bias_instability, g_rng[2])
    if rrw is not None:
        parts['random_walk'] = rrw
    slope = gy.rate_ramp * np.where(g_rng[3].random(3) < 0.5, -1.0, 1.0)
    if np.any(slope):
        parts['ramp'] = t_s[:, None] * slope[None, :]
    return parts, slope


def _accelerometer(sc: SensorConfig, rot_t: np.ndarray, gravity_b: np.ndarray | None, g: float, m: int,
                   g_rng: list[np.random.Generator]) -> tuple[np.ndarray, np.ndarray]:
    """Specific force in the sensor frame (m, 3), rounded to the LSB, and its drawn turn-on bias."""
    ac = sc.accel
    dt = 1.0 / sc.rate_hz
    a0 = g_rng[5].standard_normal(3) * ac.turn_on_bias
    if gravity_b is None:   # static: gravity is constant
        accel = np.empty((m, 3))
        accel[:] = portable_math.times_transpose(np.array([[0.0, 0.0, g]]), rot_t)[0] + a0
    else:
        accel = portable_math.times_transpose(gravity_b, rot_t) + a0
    if np.any(ac.noise_density):
        accel += white_rate_noise(m, dt, ac.noise_density, g_rng[6])
    if np.any(ac.random_walk):
        accel += np.cumsum(g_rng[9].standard_normal((m, 3)) * (ac.random_walk * math.sqrt(dt)), axis=0)
    return _round_lsb(accel, ac.lsb), a0


def _constant_covariance(density: np.ndarray, lsb: np.ndarray, dt: float) -> np.ndarray:
    """Row-major 3×3 covariance diag(N²/T + lsb²/12) of a white-noise density N at period T."""
    cov = np.zeros(9)
    cov[[0, 4, 8]] = np.square(density) / dt + np.square(lsb) / 12.0
    return cov


def _constant_rows(row: np.ndarray, m: int) -> np.ndarray:
    return np.broadcast_to(row, (m, row.size))


class _GainErrors(NamedTuple):
    """One sensor's drawn gain errors (see :class:`SensorTruth`)."""

    scale_factor: np.ndarray
    misalignment: np.ndarray
    g_sensitivity: np.ndarray


def _draw_gain_errors(gy, rng: np.random.Generator) -> _GainErrors:
    """s_a ~ N(0, σ_s,a²), M_ab ~ N(0, σ_M,a²) (b ≠ a), S_ab ~ N(0, σ_S,a²), in this order from ``rng``."""
    s = rng.standard_normal(3) * gy.scale_factor
    m = rng.standard_normal((3, 3)) * gy.misalignment[:, None] * (1.0 - np.eye(3))
    g = rng.standard_normal((3, 3)) * gy.g_sensitivity[:, None]
    return _GainErrors(s, m, g)


def _apply_gain_errors(rate: np.ndarray, err: _GainErrors, force: np.ndarray | None) -> np.ndarray:
    """(I + diag(s) + M)·y + S·f for rows y of ``rate`` (sensor frame), only the terms that are set."""
    e = np.diag(err.scale_factor) + err.misalignment
    if np.any(e):
        rate = rate + portable_math.times_transpose(rate, e)
    if np.any(err.g_sensitivity):
        rate = rate + portable_math.times_transpose(force, err.g_sensitivity)
    return rate


def _specific_force(rot_t: np.ndarray, gravity_b: np.ndarray | None, g: float, m: int) -> np.ndarray:
    """The true specific force of gravity in the sensor frame, (m, 3)."""
    if gravity_b is None:
        return np.broadcast_to(portable_math.times_transpose(np.array([[0.0, 0.0, g]]), rot_t)[0], (m, 3))
    return portable_math.times_transpose(gravity_b, rot_t)


class _Simulated(NamedTuple):
    """One simulated sensor: its delivered series, the true instants of those samples, its truth."""

    series: ImuSeries
    sample_time_ns: np.ndarray
    truth: SensorTruth
    components: dict[str, np.ndarray] | None


def _simulate_sensor(cfg: SimulationConfig, i: int, sc: SensorConfig, tk: np.ndarray, rrw: np.ndarray | None,
                     g_rng: list[np.random.Generator], gravity_at, keep_components: bool) -> _Simulated:
    """Sensor i from its error terms: gyro, accelerometer, stamps, drops (in this stream order)."""
    start_ns = int(round(cfg.start_time_s * 1e9))
    m, dt, t_s = tk.size, 1.0 / sc.rate_hz, tk * 1e-9
    # y_sensor = R(q)ᵀ·ω_body for the TF rotation body -> sensor
    rot_t = portable_math.quaternion_matrix(sc.rotation).T
    gy = sc.gyro
    gyro = portable_math.times_transpose(cfg.profile.omega(t_s), rot_t)
    gravity_b = gravity_at(tk)
    gains = _draw_gain_errors(gy, g_rng[10])
    force = _specific_force(rot_t, gravity_b, cfg.gravity, m) if np.any(gains.g_sensitivity) else None
    gyro = _apply_gain_errors(gyro, gains, force)
    parts, slope = _gyro_error_terms(gy, m, dt, t_s, rrw, g_rng)
    b0 = g_rng[4].standard_normal(3) * gy.turn_on_bias
    gyro += b0
    for v in parts.values():
        gyro += v
    gyro = _round_lsb(gyro, gy.lsb)
    accel, a0 = _accelerometer(sc, rot_t, gravity_b, cfg.gravity, m, g_rng)

    stamp = start_ns + tk - int(round(sc.time_offset_s * 1e9))
    if sc.jitter_s > 0:
        stamp = stamp + np.round(g_rng[7].standard_normal(m) * (sc.jitter_s * 1e9)).astype(np.int64)
    recv = start_ns + tk + int(round(sc.latency_s * 1e9))
    sel: slice | np.ndarray = slice(None)
    if sc.drop_probability > 0:
        sel = g_rng[8].random(m) >= sc.drop_probability
    m_out = m if isinstance(sel, slice) else int(sel.sum())
    name = f'imu{i}'
    series = ImuSeries(
        topic=f'/{name}/data', frame_id=name, stamp_ns=stamp[sel], gyro=gyro[sel], accel=accel[sel],
        recv_ns=recv[sel], orientation=_constant_rows(_NO_ORIENTATION, m_out),
        orientation_cov=_constant_rows(_NO_ORIENTATION_COV, m_out),
        gyro_cov=_constant_rows(_constant_covariance(gy.noise_density, gy.lsb, dt), m_out),
        accel_cov=_constant_rows(_constant_covariance(sc.accel.noise_density, sc.accel.lsb, dt), m_out))
    truth = SensorTruth(name=name, topic=series.topic, config=sc, rate_ramp_slope=slope,
                        gyro_turn_on_bias=b0, accel_turn_on_bias=a0, samples=m, dropped=int(m - m_out),
                        **gains._asdict())
    comps = {k: parts[k][sel] if k in parts else np.zeros((m_out, 3)) for k in
             ('quantization', 'white', 'flicker', 'random_walk', 'ramp')} if keep_components else None
    return _Simulated(series, start_ns + tk[sel], truth, comps)


def _truth_series(cfg: SimulationConfig, truth_t_ns: np.ndarray, grav_grid: np.ndarray, m: int) -> ImuSeries:
    """The body truth on ``/truth/imu``: ω and the specific force of gravity on the truth grid."""
    tt = truth_t_ns[:m]
    start_ns = int(round(cfg.start_time_s * 1e9))
    return ImuSeries(topic='/truth/imu', frame_id='base_link', stamp_ns=start_ns + tt,
                     gyro=cfg.profile.omega(tt * 1e-9), accel=grav_grid[:m],
                     orientation=_constant_rows(_NO_ORIENTATION, m),
                     orientation_cov=_constant_rows(_NO_ORIENTATION_COV, m),
                     gyro_cov=_constant_rows(np.zeros(9), m), accel_cov=_constant_rows(np.zeros(9), m))


def simulate_array(cfg: SimulationConfig, seed: int | None = None, *,
                   keep_components: bool = False) -> SimulatedArray:
    """Simulate the array. ``seed`` (default ``cfg.seed``) fixes every random draw.

    Each sensor draws from its own spawned random stream (so sensor i is the same whatever the
    others do), except the correlated rate-random-walk drivers, which share one stream.
    """
    seed = cfg.seed if seed is None else int(seed)
    shared_ss, *sensor_ss = np.random.SeedSequence(seed).spawn(cfg.n + 1)
    t_ns = _sampling_instants(cfg)

    # the truth grid, and gravity interpolated to any time
    truth_rate = cfg.truth_rate_hz or max(sc.rate_hz for sc in cfg.sensors)
    m_truth = int(math.ceil(cfg.duration_s * truth_rate - 1e-9))
    truth_t_ns = np.round(np.arange(m_truth + 2, dtype=np.float64) * (1e9 / truth_rate)).astype(np.int64)
    grav_grid = _attitude_gravity(cfg.profile, truth_t_ns * 1e-9, cfg.gravity)
    static = cfg.profile.kind == 'static' and not np.any(cfg.profile.rate)

    def gravity_at(tns: np.ndarray) -> np.ndarray | None:
        if static:
            return None
        ts = tns * 1e-9
        return np.stack([np.interp(ts, truth_t_ns * 1e-9, grav_grid[:, a]) for a in range(3)], axis=1)

    streams = [np.random.default_rng(ss) for ss in sensor_ss]
    sub = [ss.spawn(11) for ss in sensor_ss]   # stream 10: the gain errors (0-9 as before it)
    configs = _spread_sensors(cfg, streams)
    rrw = _correlated_random_walk(cfg, configs, t_ns, np.random.default_rng(shared_ss))
    has_rrw = any(np.any(sc.gyro.random_walk > 0) for sc in configs)
    sims = [_simulate_sensor(cfg, i, sc, t_ns[i], rrw[i] if has_rrw else None,
                             [np.random.default_rng(s) for s in sub[i]], gravity_at, keep_components)
            for i, sc in enumerate(configs)]
    return SimulatedArray(config=cfg, seed=seed, sensors=[s.series for s in sims],
                          truth=_truth_series(cfg, truth_t_ns, grav_grid, m_truth),
                          params=[s.truth for s in sims], sample_time_ns=[s.sample_time_ns for s in sims],
                          components=[s.components for s in sims] if keep_components else None)


def _round_lsb(x: np.ndarray, lsb: np.ndarray) -> np.ndarray:
    """Output LSB: round each axis to a multiple of its step (0 = no rounding)."""
    if not np.any(lsb):
        return x
    step = np.where(lsb > 0, lsb, 1.0)
    return np.where(lsb > 0, np.round(x / step) * step, x)


def sensor_truth_to_dict(p: SensorTruth) -> dict[str, Any]:
    """The exact parameters of one sensor, SI plus the paper's datasheet units (sidecar YAML)."""
    d = sensor_config_to_dict(p.config)
    d = {'name': p.name, 'topic': p.topic, **d}
    d['gyro']['rate_ramp_slope'] = p.rate_ramp_slope.tolist()
    d['gyro']['turn_on_bias_value'] = p.gyro_turn_on_bias.tolist()
    d['accel']['turn_on_bias_value'] = p.accel_turn_on_bias.tolist()
    for term in GAIN_TERMS:   # the drawn values, only when drawn (older sidecars stay as they were)
        if term in d['gyro']:
            d['gyro'][f'{term}_value'] = getattr(p, term).tolist()
    units = dict(GYRO_DATASHEET_UNITS, rate_ramp_slope='deg_per_h2', turn_on_bias_value='deg_per_h',
                 **{f'{t}_value': GYRO_DATASHEET_UNITS[t] for t in GAIN_TERMS})
    d['gyro_datasheet'] = {f'{k}_{units[k]}': np.asarray(from_si(v, units[k])).tolist()
                           for k, v in d['gyro'].items()}
    aunits = dict(ACCEL_DATASHEET_UNITS, turn_on_bias_value='mg')
    d['accel_datasheet'] = {f'{k}_{aunits[k]}': np.asarray(from_si(v, aunits[k])).tolist()
                            for k, v in d['accel'].items()}
    d['samples'] = p.samples
    d['dropped'] = p.dropped
    return d
