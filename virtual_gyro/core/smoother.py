"""Offline Rauch-Tung-Striebel smoothing of a whole record (``fuse_bag --smooth``). Pure numpy.

The causal filter runs with a recorder (:class:`~virtual_gyro.core.engine.EpochRecord` per
call), then the backward pass runs over its epochs (:func:`smooth_all`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.engine import EpochRecord, FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.offline import fuse_all


def smooth_all(cal: Calibration, params: FusionParams, series: Sequence) -> EstimateBatch:
    """Offline Rauch-Tung-Striebel smoothing of the whole record; same output times.

    The smoother uses the filter's motion model: with the angular-acceleration state (the default)
    the same model and, epoch by epoch, the same adaptive bandwidth level as the causal pass; with
    the random-walk rate model ``params.smooth_omega_noise_density`` for ω (it has no lag to fear).

    Runs the causal filter with a recorder, then the backward pass over the epochs:
    P⁻_{k+1} = Φ P_k Φᵀ + Q_d, C_k = P_k Φᵀ (P⁻_{k+1})⁻¹, x̂_k = x_k + C_k (x̂_{k+1} - Φ x_k),
    P̂_k = P_k + C_k (P̂_{k+1} - P⁻_{k+1}) C_kᵀ (Φ = I for the random-walk rate model).
    In the steady state P_k repeats per phase, so C_k is computed once per (phase, Δ). Output
    between epochs (rate mode) uses the same formula for the intermediate time.
    """
    eng = smoothing_engine(cal, params)
    causal = fuse_all(eng, series)
    if not eng.recorder or len(causal) == 0:
        return causal
    stamps = np.concatenate([r.stamp_ns for r in eng.recorder])
    levels = np.concatenate([r.level for r in eng.recorder])
    X = np.concatenate([r.x for r in eng.recorder])
    Ps = [P for r in eng.recorder for P in r.P]
    return smoothed_batch(eng, causal, EpochRecord(stamps, levels, X, Ps))


def smoothing_engine(cal: Calibration, params: FusionParams) -> FusionEngine:
    """The engine of the smoother's forward pass, with a recorder: no fixed lag (the smoother
    sees the whole record); with ``random_walk`` the smoother's ω noise density."""
    if params.rate_model == 'random_walk':
        params = replace(params, omega_noise_density=params.smooth_omega_noise_density)
    eng = FusionEngine(cal, replace(params, output_delay_s=0.0))
    eng.recorder = []
    return eng


def smoothed_batch(eng: FusionEngine, causal: EstimateBatch, ep: EpochRecord) -> EstimateBatch:
    """The smoothed estimates at the output times of ``causal`` (the forward pass's) from the
    backward pass over the epochs ``ep``, the last one's posterior taken as its smoothed state."""
    Xs, Pss = backward_pass(eng, ep.stamp_ns, ep.level, ep.x, ep.P)
    e = np.searchsorted(ep.stamp_ns, causal.stamp_ns, side='right') - 1
    omega, cov = between_epochs(eng, causal.stamp_ns, e, ep.stamp_ns, ep.level, ep.x, ep.P, Xs, Pss)
    cov = cov + (eng.sigma_c ** 2) * np.eye(3)[None]
    biases = (Xs[e] @ eng.bias_full.reshape(3 * eng.n, -1).T).reshape(len(e), eng.n, 3) + eng.gyro_bias[None]
    return EstimateBatch(stamp_ns=causal.stamp_ns, omega=omega, omega_cov=cov, accel=causal.accel,
                         accel_cov=causal.accel_cov, biases=biases, bandwidth_hz=causal.bandwidth_hz)


def backward_pass(eng: FusionEngine, stamps: np.ndarray, levels: np.ndarray, X: np.ndarray,
                   Ps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The smoothed states x̂_k and out-blocks (ν and its derivatives) of P̂_k at the epochs, from
    the last one back (the transition into epoch k+1 at the bandwidth level the filter used there)."""
    E = stamps.size
    m = eng.model
    om = m.out
    eye = np.eye(m.dim)
    Xs = X.copy()
    no = om.stop - om.start
    Pss = np.empty((E, no, no))
    Pcur = Ps[-1]
    Pss[-1] = Pcur[om, om]
    cache: dict = {}
    for k in range(E - 2, -1, -1):
        dt_ns = int(stamps[k + 1] - stamps[k])
        lv = int(levels[k + 1])
        key = (id(Ps[k]), dt_ns, lv)
        cp = cache.get(key)
        if cp is None:
            Phi, Qd = eng.transition_ns(dt_ns, lv) if dt_ns else (None, np.zeros_like(m.Qc))
            Phi = eye if Phi is None else Phi
            Pp = Phi @ Ps[k] @ Phi.T + Qd
            C = np.linalg.solve(Pp, Phi @ Ps[k]).T          # P_k Φᵀ (P⁻_{k+1})⁻¹
            cp = (C, Pp, Phi)
            if len(cache) > 4096:
                cache.clear()
            cache[key] = cp
        C, Pp, Phi = cp
        Xs[k] = X[k] + C @ (Xs[k + 1] - Phi @ X[k])
        Pcur = Ps[k] + C @ (Pcur - Pp) @ C.T
        Pss[k] = Pcur[om, om]
    return Xs, Pss


def between_epochs(eng: FusionEngine, out_t: np.ndarray, e: np.ndarray, stamps: np.ndarray,
                     levels: np.ndarray, X: np.ndarray, Ps: list[np.ndarray], Xs: np.ndarray,
                     Pss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed ν and its covariance at the output times (``e``: each one's epoch); between two
    epochs the smoother's formula for the intermediate time."""
    E = stamps.size
    m = eng.model
    eye = np.eye(m.dim)
    om = m.omega
    omega = Xs[e][:, om].copy()
    Pss = Pss[:, :3, :3]
    cov = Pss[e].copy()
    d1 = (out_t - stamps[e]) * 1e-9
    for k in np.flatnonzero((d1 > 0) & (e < E - 1)):
        j = e[k]
        t1 = int(out_t[k] - stamps[j])
        t2 = int(stamps[j + 1] - out_t[k])
        lv = int(levels[j + 1])
        P1, Q1 = eng.transition_ns(t1, lv)
        P2, Q2 = eng.transition_ns(t2, lv)
        P1 = eye if P1 is None else P1
        P2 = eye if P2 is None else P2
        xt_prior = P1 @ X[j]
        Pt = P1 @ Ps[j] @ P1.T + Q1
        C = np.linalg.solve(P2 @ Pt @ P2.T + Q2, P2 @ Pt).T
        xt = xt_prior + C @ (Xs[j + 1] - P2 @ xt_prior)
        omega[k] = xt[om]
        # bounded by the larger neighbouring smoothed covariance plus the random walk of ν meanwhile
        cov[k] = np.maximum(Pss[j], Pss[j + 1]) + Q1[om, om] if t1 <= t2 else \
            np.maximum(Pss[j], Pss[j + 1]) + Q2[om, om]
    return omega, cov
