"""The methods the Results compare the virtual gyro with, each built on the same core pieces.

Every method takes a calibration (the same one for all) and the N sensors' ``ImuSeries`` and
returns a :class:`MethodOutput` in the body frame (calibrated turn-on bias removed, mounting undone):

- ``best single``: the sensor with the lowest per-sample variance (white noise N and tones), at
  its own samples;
- ``plain mean``: the mean of the latest sample of each sensor, at the reference sensor's samples
  (what most users do live; with synchronous sensors, the per-epoch mean);
- ``inverse-variance mean``: the same, weighted by the per-sample information R_i σ_i⁻² R_iᵀ
  (N²f and the tones);
- ``robot_localization-style``: a Kalman filter whose state is ω alone; each IMU is an independent
  measurement of ω, no per-sensor bias states. It is our filter core (``FusionEngine``) with every
  drift term of the calibration set to 0 and the bias prior pinned to 1e-9 rad/s, so the bias
  states carry nothing;
- ``paper``: the paper's filter (eqs. 9-13): ``model_mode: paper``, Q from K and ρ only, diagonal R,
  a low ω process noise (``PAPER_OMEGA_NOISE``, our reading of the paper's static tuning);
- ``ours``: ``FusionEngine`` with the default ``FusionParams`` (fault detection on, issue 6);
- ``ours, no fault detection``: the same with ``fault_detection: false``;
- ``ours + RTS``: the offline Rauch-Tung-Striebel smoother (``smooth_all``);
- ``ours, α state``: ``rate_model: acceleration`` with ``omega_noise_density: 1e-3`` (config/fusion.yaml's
  suggestion), which extrapolates the older samples of asynchronous sensors;
- ``limits``: the theoretical floors per body axis, (1ᵀR⁻¹1)⁻¹ for the white noise and (1ᵀQ⁻¹1)⁻¹
  for the rate random walk (Vaccaro & Zaki 2017), both as noise densities.

Only ``ours`` (and ``ours + RTS``, ``ours, α state``) screen the sensors for faults; the other methods
have no fault detection, as their users have none.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from virtual_gyro.core.calibration import Calibration, NoiseTerms
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import build_model
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.quaternion import rotation_matrix
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.smoother import smooth_all

#: rad/s²/√Hz: the paper-style filter's ω process noise (smooths hard; tens of ms of lag)
PAPER_OMEGA_NOISE = 1e-3
#: rad/s²/√Hz: the ω process noise beside the angular-acceleration state (``ours, α state``)
ALPHA_OMEGA_NOISE = 1e-3
#: rad/s³/√Hz: its fixed jerk noise (the former default; the default model now adapts its own)
ALPHA_JERK_NOISE = 1.0
#: rad/s: the robot_localization-style filter's bias prior (pins the bias states to 0)
RL_BIAS_PRIOR = 1e-9

METHODS = ('best single', 'plain mean', 'inverse-variance mean', 'robot_localization-style',
           'paper', 'ours', 'ours + RTS')


@dataclass
class MethodOutput:
    """A method's rate estimate: body-clock stamps (K,) int64 ns and ω (K, 3) rad/s, body frame."""

    name: str
    stamp_ns: np.ndarray
    omega: np.ndarray
    rate_hz: float
    note: str = ''
    #: the engine's fault events [(body stamp ns, sensor, what)] (engine methods only)
    fault_events: list = field(default_factory=list)


def subset_calibration(cal: Calibration, idx: Sequence[int]) -> Calibration:
    """The calibration of the sensors ``idx`` only (their correlation sub-matrices)."""
    idx = list(idx)
    ix = np.ix_(range(3), idx, idx)
    return Calibration(sensors=[cal.sensors[i] for i in idx],
                       gyro_random_walk_correlation=cal.gyro_random_walk_correlation[ix].copy(),
                       gyro_white_correlation=cal.gyro_white_correlation[ix].copy(),
                       source=dict(cal.source))


def body_rates(cal: Calibration, series: Sequence[ImuSeries]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per sensor: (body stamps ns, R_i·(y_i - bias_i)), the sensor's samples in the body frame."""
    out = []
    for s, c in zip(series, cal.sensors, strict=True):
        rot = rotation_matrix(c.rotation)
        body = s.stamp_ns + int(round(c.time_offset_s * 1e9))
        out.append((body, (s.gyro - c.gyro.bias) @ rot.T))
    return out


def sample_variance(c) -> np.ndarray:
    """(3,) a sensor's per-sample gyro variance: the white noise N² f and the tones' power Σ Ω₀²/2."""
    return c.gyro.noise_density ** 2 * c.rate_hz + c.gyro.tone_power()


def sample_information(cal: Calibration) -> np.ndarray:
    """(N, 3, 3) information of one sample in the body frame: R_i diag(1/σ_i²) R_iᵀ
    (:func:`sample_variance`)."""
    info = []
    for c in cal.sensors:
        rot = rotation_matrix(c.rotation)
        info.append(rot @ np.diag(1.0 / sample_variance(c)) @ rot.T)
    return np.array(info)


def latest_sample_mean(cal: Calibration, series: Sequence[ImuSeries], out_ns: np.ndarray,
                       info: np.ndarray | None = None) -> np.ndarray:
    """Causal mean of each sensor's latest sample at or before each ``out_ns`` (body clock).

    ``info`` (N, 3, 3): weights (Σ A_i)⁻¹ Σ A_i y_i; None = the plain mean. A sensor with no
    sample yet is left out.
    """
    rates = body_rates(cal, series)
    n = len(rates)
    A = np.broadcast_to(np.eye(3), (n, 3, 3)) if info is None else info
    num = np.zeros((out_ns.size, 3))
    den = np.zeros((out_ns.size, 3, 3))
    for (body, yb), Ai in zip(rates, A, strict=True):
        k = np.searchsorted(body, out_ns, side='right') - 1
        have = k >= 0
        num[have] += yb[k[have]] @ Ai.T
        den[have] += Ai
    return np.linalg.solve(den, num[..., None])[..., 0]


def _reference_stamps(cal: Calibration, series: Sequence[ImuSeries], ref: int = 0) -> np.ndarray:
    return series[ref].stamp_ns + int(round(cal.sensors[ref].time_offset_s * 1e9))


def best_single(cal: Calibration, series: Sequence[ImuSeries]) -> MethodOutput:
    """The sensor with the lowest mean per-sample variance (:func:`sample_variance`), at its own samples."""
    k = int(np.argmin([np.mean(sample_variance(c)) for c in cal.sensors]))
    body, yb = body_rates(cal, series)[k]
    return MethodOutput('best single', body, yb, cal.sensors[k].rate_hz, f'sensor {cal.sensors[k].name}')


def plain_mean(cal: Calibration, series: Sequence[ImuSeries], ref: int = 0) -> MethodOutput:
    t = _reference_stamps(cal, series, ref)
    return MethodOutput('plain mean', t, latest_sample_mean(cal, series, t), cal.sensors[ref].rate_hz)


def inverse_variance_mean(cal: Calibration, series: Sequence[ImuSeries], ref: int = 0) -> MethodOutput:
    t = _reference_stamps(cal, series, ref)
    return MethodOutput('inverse-variance mean', t,
                        latest_sample_mean(cal, series, t, sample_information(cal)), cal.sensors[ref].rate_hz)


def _engine_output(name: str, cal: Calibration, params: FusionParams, series: Sequence[ImuSeries],
                   smooth: bool = False) -> MethodOutput:
    events: list = []
    if smooth:
        est = smooth_all(cal, params, series)
    else:
        eng = FusionEngine(cal, params)
        est = fuse_all(eng, series)
        events = list(eng.faults.events)
    return MethodOutput(name, est.stamp_ns, est.omega, cal.sensors[params.reference_sensor].rate_hz,
                        fault_events=events)


def without_drift(cal: Calibration) -> Calibration:
    """The calibration with B and R set to 0 and K to N·1e-12 /s (white noise only: a bias time
    constant of 1e12 s; declared, so the engine's default drift (core/calibration_defaults.py)
    stays out, and the common-mode weights are the white noise's)."""
    sensors = []
    for s in cal.sensors:
        g = s.gyro
        z = np.zeros(3)
        sensors.append(replace(s, gyro=NoiseTerms(bias=g.bias, quantization=g.quantization,
                                                  noise_density=g.noise_density, bias_instability=z,
                                                  random_walk=g.noise_density * 1e-12, rate_ramp=z)))
    return replace(cal, sensors=sensors)


def rl_style(cal: Calibration, series: Sequence[ImuSeries], params: FusionParams | None = None
             ) -> MethodOutput:
    """State ω only; each IMU an independent measurement (no bias states, no white correlation)."""
    p = replace(params or FusionParams(), rate_model='random_walk', initial_bias_stddev=RL_BIAS_PRIOR,
                fold_bias_instability=False,
                use_white_correlation=False, fault_detection=False)
    return _engine_output('robot_localization-style', without_drift(cal), p, series)


def paper_params(params: FusionParams | None = None) -> FusionParams:
    return replace(params or FusionParams(), model_mode='paper', rate_model='random_walk',
                   omega_noise_density=PAPER_OMEGA_NOISE,
                   fold_bias_instability=False, use_white_correlation=False, fault_detection=False)


def paper_filter(cal: Calibration, series: Sequence[ImuSeries], params: FusionParams | None = None
                 ) -> MethodOutput:
    return _engine_output('paper', cal, paper_params(params), series)


def ours(cal: Calibration, series: Sequence[ImuSeries], params: FusionParams | None = None) -> MethodOutput:
    return _engine_output('ours', cal, params or FusionParams(), series)


def ours_no_fdi(cal: Calibration, series: Sequence[ImuSeries], params: FusionParams | None = None
                ) -> MethodOutput:
    p = replace(params or FusionParams(), fault_detection=False)
    return _engine_output('ours, no fault detection', cal, p, series)


def ours_alpha(cal: Calibration, series: Sequence[ImuSeries], params: FusionParams | None = None
               ) -> MethodOutput:
    p = replace(params or FusionParams(), rate_model='acceleration', omega_noise_density=ALPHA_OMEGA_NOISE,
                jerk_noise_density=ALPHA_JERK_NOISE)
    return _engine_output('ours, α state', cal, p, series)


def ours_smoothed(cal: Calibration, series: Sequence[ImuSeries], params: FusionParams | None = None
                  ) -> MethodOutput:
    return _engine_output('ours + RTS', cal, params or FusionParams(), series, smooth=True)


def limits(cal: Calibration) -> dict[str, np.ndarray]:
    """Per body axis: ``noise_density`` (1ᵀR⁻¹1)^-½ (rad/s/√Hz) and ``random_walk`` (1ᵀQ⁻¹1)^-½
    (rad/s²/√Hz), Q from the calibrated K and ρ (B and R not folded in)."""
    info = sample_information(cal).sum(axis=0)
    rate = cal.sensors[0].rate_hz
    white = np.sqrt(np.diag(np.linalg.inv(info)) / rate)
    kk = np.array([s.gyro.random_walk for s in cal.sensors])
    if np.all(kk > 0):
        m = build_model(cal, FusionParams().omega_density(), fold_bias_instability=False)
        rrw = np.sqrt(np.diag(m.common_mode_rrw))
    else:
        rrw = np.full(3, np.nan)
    return {'noise_density': white, 'random_walk': rrw}


def weighted_random_walk(cal: Calibration, w: np.ndarray) -> float:
    """(wᵀQw)^½ on the x axis for fixed weights w (Σw = 1) of aligned sensors, Q_ij = ρ_ij K_i K_j:
    the rate random walk of a weighted mean (rad/s²/√Hz)."""
    k = np.array([s.gyro.random_walk[0] for s in cal.sensors])
    q = cal.gyro_random_walk_correlation[0] * np.outer(k, k)
    w = np.asarray(w, float) / np.sum(w)
    return float(np.sqrt(w @ q @ w))


_RUNNERS = {'best single': best_single, 'plain mean': plain_mean,
            'inverse-variance mean': inverse_variance_mean, 'robot_localization-style': rl_style,
            'paper': paper_filter, 'ours': ours, 'ours + RTS': ours_smoothed, 'ours, α state': ours_alpha,
            'ours, no fault detection': ours_no_fdi}


def run_methods(cal: Calibration, series: Sequence[ImuSeries], which: Sequence[str] = METHODS,
                params: FusionParams | None = None) -> list[MethodOutput]:
    """Every method in ``which`` on the same data, in that order."""
    out = []
    for name in which:
        fn = _RUNNERS[name]
        if name not in ('best single', 'plain mean', 'inverse-variance mean'):
            out.append(fn(cal, series, params))
        else:
            out.append(fn(cal, series))
    return out
