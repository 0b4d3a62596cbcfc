"""Expected noise of the virtual gyro before building the array: steady-state Riccati -> Allan curve.

The array is N synchronous sensors at the reference sensor's rate (1/T). The steady-state filter
(discrete Riccati, prior P⁻, posterior P⁺, gain K, F = I - K·H) is an LTI filter of the sensors'
noises, and the prediction treats the output ν̂ that way:

- **white part** (angle random walk N): ν̂_k = C x_k, x_k = F x_{k-1} + K v_k. Its autocovariance is
  R(l) = C F^l Σ Cᵀ with Σ = F Σ Fᵀ + K R Kᵀ; F = P⁺(P⁻)⁻¹ is diagonalizable with real eigenvalues
  λ_j in (0, 1), so R(l) = Σ_j a_j λ_j^l and the overlapping Allan variance of m-sample averages is
  exact in closed form: AVAR(m) = (1/m²) Σ_j a_j [D(m, λ_j) - X(m, λ_j)],
  D = m(1+λ)/(1-λ) - 2λ(1-λ^m)/(1-λ)², X = λ(1-λ^m)²/(1-λ)².
- **drift part** (B, K, R of IEEE Std 952) through the DC gain of the filter, which is the
  common-mode weights W (model.py): (2 ln2/π)·B_c² + K_c²·τ/3 + R_c²·τ²/2.

With the angular-acceleration state (``rate_model='acceleration'``) Φ = I + T·E and
F = (I - K·H)Φ is decomposed with a general (complex) eigen-decomposition; the sums are the same.

The paper's "bias stability" over a window w on a record of length D adds the drift seen about the
record mean: K_c²·D/6 + R_c²·D²/12 + (B_c²/π)·ln(D/w). The last is the flicker part: 1/f noise of
one-sided PSD B²/(π f) (IEEE Std 952) has Var(ȳ_w) − Var(ȳ_D) = (B²/π)·ln(D/w) exactly (Frullani's
integral of sinc²), several times its Allan floor (2 ln2/π)·B² for D/w = 3600.

On the calibration's own record (the same sensors and record length, a static record whose
array mean the calibration measured: :mod:`virtual_gyro.core.array_mean`) the drift about the record
mean is the one that record had, not its expectation: over an hour the ramps' signs and the random
walks' excursions move it by tens of percent between records, and fusion on the record achieves the
realized value. The record's drift is that of the equal-weight mean; the filter weights by W, so
it is scaled by the ratio of the drift the two weightings give in expectation (1 for identical
sensors; on an unequal 4-gyro array it took the miss from −21..−6 % to −14..+8 %, 3 seeds).
``bias_stability_model`` keeps the expectation.

The filter runs on :func:`~virtual_gyro.core.calibration.conservative_calibration` (unresolved terms
at their 95 % bound, as the engine does); the sensors' noise it filters is the calibration's best
estimates. The prediction takes the filter's gain from the first and the noise from the second.

Bandwidth and lag, from the same steady-state filter: G(z) = C (I - F z⁻¹)⁻¹ K H_ω is the transfer
from the true rate to ν̂; its -3 dB frequency is the output bandwidth, and its impulse response's
first moment T·Σ k g_k is the lag behind a ramp (ramp error = angular acceleration × lag). A small
``omega_noise_density`` (the paper's choice) gives a narrow bandwidth and a long lag in motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg

from virtual_gyro.core import array_mean
from virtual_gyro.core.calibration import (
    Calibration,
    SensorCalibration,
    conservative_calibration,
    pool_noise_estimates,
)
from virtual_gyro.core.model import FLICKER, Model, build_model, common_mode_drift, epoch_noise

DEFAULT_TAUS = np.logspace(-2, 3, 26)


@dataclass
class Prediction:
    """Predicted behaviour of the virtual gyro (SI; per body axis where shaped (…, 3))."""

    n_sensors: int
    rate_hz: float
    omega_noise_density: float
    tau: np.ndarray                 # (T,) s
    adev: np.ndarray                # (T, 3) rad/s
    adev_white: np.ndarray          # (T, 3) rad/s
    bias_stability: dict[float, np.ndarray]   # window s -> (3,) rad/s
    duration_s: float
    bandwidth_hz: np.ndarray        # (3,) -3 dB frequency (inf: beyond Nyquist)
    lag_s: np.ndarray               # (3,)
    white_density: np.ndarray       # (3,) rad/s/√Hz: the fused N at long τ (DC gain)
    drift: dict[str, np.ndarray]    # common-mode B_c, K_c, R_c
    omega_stddev: np.ndarray        # (3,) rad/s: steady-state posterior σ of ν
    #: the bias stability the drift terms give in expectation over records; ``bias_stability`` is
    #: the same with the calibration record's measured common-mode drift where ``drift_measured``
    bias_stability_model: dict[float, np.ndarray] = field(default_factory=dict)
    drift_measured: bool = False


def array_calibration(cal: Calibration, n: int | None) -> Calibration:
    """An array of ``n`` sensors like the calibration's (cycled); both ρ: per axis the mean off-diagonal.

    With n equal to the calibration's count, the calibration itself. All sensors take the reference
    (first) sensor's rate and zero time offset: the prediction is for a synchronous array.
    """
    if n is None or n == cal.n:
        base = cal
        sensors = list(cal.sensors)
        rho = cal.gyro_random_walk_correlation.copy()
        rho_w = cal.gyro_white_correlation.copy()
    else:
        if n < 2:
            raise ValueError('an array needs at least 2 sensors')
        sensors = [replace(cal.sensors[i % cal.n], name=f'imu{i}', topic=f'/imu{i}/data') for i in range(n)]
        def uniform(mats: np.ndarray) -> np.ndarray:
            out = np.empty((3, n, n))
            for a in range(3):
                off = mats[a][~np.eye(cal.n, dtype=bool)]
                r = float(np.clip(off.mean(), 0.0, 1.0)) if off.size else 0.0
                out[a] = np.full((n, n), r) + (1 - r) * np.eye(n)
            return out
        rho = uniform(cal.gyro_random_walk_correlation)
        rho_w = uniform(cal.gyro_white_correlation)
        base = cal
    rate = sensors[0].rate_hz
    sensors = [SensorCalibration(name=s.name, topic=s.topic, rate_hz=rate, rotation=s.rotation,
                                 time_offset_s=0.0, gyro=s.gyro, accel=s.accel) for s in sensors]
    return Calibration(sensors=sensors, gyro_random_walk_correlation=rho,
                       gyro_white_correlation=rho_w,
                       source=dict(base.source))


def steady_state(model: Model, T: float, cal: Calibration | None = None, correlated: bool = True
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Synchronous steady state: prior P⁻ (DARE), posterior P⁺, gain K, stacked H and R.

    With ``cal``, R includes the white cross-correlation as in the engine's stacked update.
    """
    n = model.n
    H = np.vstack([model.H[i] for i in range(n)])
    R = epoch_noise(model, cal, tuple(range(n)), correlated) if cal is not None \
        else scipy.linalg.block_diag(*model.R)
    Phi, Qd = model.transition(T)
    Phi = np.eye(model.dim) if Phi is None else Phi
    Pm = scipy.linalg.solve_discrete_are(Phi.T, H.T, Qd, R)
    Pm = 0.5 * (Pm + Pm.T)
    S = H @ Pm @ H.T + R
    K = np.linalg.solve(S, H @ Pm).T
    Pp = Pm - K @ S @ K.T
    return Pm, 0.5 * (Pp + Pp.T), K, H, R


def _modal(F_sym_half: np.ndarray, Pm: np.ndarray, Pp: np.ndarray):
    """F = P⁺ (P⁻)⁻¹ = L M L⁻¹ with M = L⁻¹ P⁺ L⁻ᵀ symmetric (L = chol(P⁻)): eigen-decomposition."""
    L = np.linalg.cholesky(Pm)
    Linv = np.linalg.inv(L)
    M = Linv @ Pp @ Linv.T
    lam, U = np.linalg.eigh(0.5 * (M + M.T))
    V = L @ U            # F = V diag(lam) V⁻¹, V⁻¹ = Uᵀ L⁻¹
    Vinv = U.T @ Linv
    return np.clip(lam, 0.0, 1.0 - 1e-15), V, Vinv


def _log(lam: np.ndarray) -> np.ndarray:
    if np.iscomplexobj(lam):
        return np.log(np.where(lam == 0, 1e-300, lam))
    return np.log(np.maximum(lam, 1e-300))


def _sums(m: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """D(m, λ) = Σ_{i,j<m} λ^|i-j| and X(m, λ) = Σ_{i,j<m} λ^(m+j-i), for (M, 1) m and (1, J) λ."""
    eps = 1.0 - lam
    one_m = -np.expm1(m * _log(lam))            # 1 - λ^m, accurate for λ near 1
    D = m * (1 + lam) / eps - 2 * lam * one_m / eps ** 2
    X = lam * one_m ** 2 / eps ** 2
    return D, X


def _avar_white(m: np.ndarray, lam: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(1/m²) Σ_j a_j [D(m, λ_j) - X(m, λ_j)] for cluster sizes m (M,), weights a (J, 3)."""
    m = np.asarray(m, dtype=float)[:, None]
    D, X = _sums(m, lam[None, :])
    return np.real((D - X) @ a) / m ** 2


def _drift_about_mean(drift: dict[str, np.ndarray], duration_s: float, window_s: float) -> np.ndarray:
    """(3,) the drift's variance of w-averages about the record mean: K_c²·D/6 + R_c²·D²/12 +
    (B_c²/π)·ln(D/w)."""
    return (drift['random_walk'] ** 2 * duration_s / 6 + drift['rate_ramp'] ** 2 * duration_s ** 2 / 12
            + drift['bias_instability'] ** 2 / math.pi * math.log(max(duration_s / window_s, 1.0)))


def predict(cal: Calibration, omega_noise_density: float = 0.1, n_sensors: int | None = None,
            tau: np.ndarray | None = None, duration_s: float = 3600.0, use_white_correlation: bool = True,
            pool: bool = True, record_drift: bool = True, **model_kw) -> Prediction:
    """Expected Allan deviation, bias stability, bandwidth and lag of the virtual gyro (``pool``:
    the noise terms pooled as the filter pools them, FusionParams.pool_noise_estimates;
    ``record_drift``: the calibration record's measured drift where the prediction is for it)."""
    best = pool_noise_estimates(cal) if pool else cal
    arr = array_calibration(best, n_sensors)                       # the sensors' noise
    arr_f = array_calibration(conservative_calibration(best), n_sensors)   # the filter's model
    model = build_model(arr_f, omega_noise_density, **model_kw)
    T = 1.0 / arr.sensors[0].rate_hz
    Pm, Pp, K, H, _ = steady_state(model, T, arr_f, use_white_correlation)
    R = epoch_noise(build_model(arr, omega_noise_density, **model_kw), arr, tuple(range(arr.n)),
                    use_white_correlation)
    Phi, _ = model.transition(T)
    F = np.eye(model.dim) - K @ H
    if Phi is not None:
        F = F @ Phi
    om = model.omega
    C = np.zeros((3, model.dim))
    C[:, om] = np.eye(3)
    Sigma = scipy.linalg.solve_discrete_lyapunov(F, K @ R @ K.T)
    if Phi is None:
        lam, V, Vinv = _modal(F, Pm, Pp)
    else:   # F = (I - KH)Φ is not similar to a symmetric matrix: general eigen-decomposition
        lam, V = np.linalg.eig(F)
        Vinv = np.linalg.inv(V)
    CV = C @ V                                 # (3, d)
    B = Vinv @ Sigma @ C.T                     # (d, 3)
    a = (CV.T * B)                             # (d, 3): a_j per axis (diagonal of R(l))
    tau = DEFAULT_TAUS if tau is None else np.asarray(tau, dtype=float)
    m = np.unique(np.maximum(1, np.round(tau / T)))  # τ = m·T: one row per cluster size
    tau = m * T
    av_w = np.maximum(_avar_white(m, lam, a), 0.0)
    drift = common_mode_drift(arr, model)
    t = tau[:, None]
    av_d = FLICKER * drift['bias_instability'] ** 2 + drift['random_walk'] ** 2 * t / 3 \
        + drift['rate_ramp'] ** 2 * t ** 2 / 2
    # bias stability: std of w-averages = Var(ȳ_m) (white) + drift about the record mean
    am = array_mean.from_extra(cal.extra)
    record = record_drift and am is not None and array_mean.same_record(am, arr.n, duration_s)
    # the record's drift is the equal-weight mean's; the filter weights by W: scaled by the ratio
    # of the two weightings' expected drift (1 for identical sensors)
    drift_eq = common_mode_drift(arr, replace(model, W=np.tile(np.eye(3), arr.n) / arr.n)) if record else None
    bs, bs_model = {}, {}
    for w in (0.01, 1.0):
        mw = max(1.0, round(w / T))
        D, _ = _sums(np.array([[mw]]), lam[None, :])
        var_w = np.maximum(np.real(D @ a)[0] / mw ** 2, 0.0)
        var_d = _drift_about_mean(drift, duration_s, mw * T)
        bs_model[w] = np.sqrt(var_w + var_d)
        realized = am.drift_variance(w) if record else None
        if realized is not None:
            var_eq = _drift_about_mean(drift_eq, duration_s, mw * T)
            realized = realized * np.where(var_eq > 0, var_d / np.where(var_eq > 0, var_eq, 1.0), 1.0)
        bs[w] = bs_model[w] if realized is None else np.sqrt(var_w + realized)
    # transfer from the true rate: G(z) = C (I - F z⁻¹)⁻¹ K H_ω
    Hw = H[:, om]
    KHw = Vinv @ K @ Hw                         # modal input (d, 3)
    dc = np.real(np.einsum('aj,ja->a', CV, KHw / (1 - lam)[:, None]))
    first = np.real(np.einsum('aj,ja->a', CV, KHw * (lam / (1 - lam) ** 2)[:, None]))
    lag = T * first / dc
    f = np.logspace(-3, math.log10(0.5 / T), 400)
    z1 = np.exp(-2j * np.pi * f * T)            # z⁻¹
    G = np.einsum('aj,fj,ja->fa', CV, 1.0 / (1 - lam[None, :] * z1[:, None]), KHw)
    mag = np.abs(G) / np.abs(dc)[None, :]
    bw = np.full(3, np.inf)
    for ax in range(3):
        below = np.flatnonzero(mag[:, ax] < 1 / math.sqrt(2))
        if below.size:
            bw[ax] = f[below[0]]
    # fused white density at DC: N_c² = W diag(N²) Wᵀ (body axes)
    Wm = model.W.reshape(3, arr.n, 3)
    Nc2 = np.zeros(3)
    for i, s in enumerate(arr.sensors):
        Wi = Wm[:, i, :] @ model.rot[i]
        Nc2 += (Wi ** 2) @ (s.gyro.noise_density ** 2)
    return Prediction(n_sensors=arr.n, rate_hz=1.0 / T, omega_noise_density=omega_noise_density, tau=tau,
                      adev=np.sqrt(av_w + av_d), adev_white=np.sqrt(av_w), bias_stability=bs,
                      duration_s=duration_s, bandwidth_hz=bw, lag_s=lag, white_density=np.sqrt(Nc2),
                      drift=drift, omega_stddev=np.sqrt(np.diag(Pp[om, om])), bias_stability_model=bs_model,
                      drift_measured=record)
