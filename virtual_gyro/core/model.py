"""Calibration + parameters -> the matrices of the virtual-gyro Kalman filter.

**The paper's model** (Zhang et al. 2022, eqs. 9-13), per axis: state [b_1 … b_N, ω], Φ = I,
Γ = T·I, H = [I_N 1_N], Q (eq. 13) = K_i K_j ρ_ij T, R (eq. 12) = diag(N_i²/T).

**Generalized** to 3 axes and mountings. Sensor i reads, in its own frame,

    y_i = R_iᵀ ω_body + b_i + n_i,        R_i = R(q_i) (TF body -> sensor: ω_body = R_i y_i),

with b_i (3,) in the sensor frame. The paper's state is x = [b_1 … b_N, ω] (3N+3). Bias drift per
second: Cov(ḃ_ia, ḃ_ja) = ρ^a_ij K_ia K_ja (``gyro_random_walk_correlation[a]``); ω is a random
walk of density ``omega_noise_density`` (rad/s²/√Hz). The measurement of sensor i at its own
stamp is H_i = [0 … I_3 … 0, R_iᵀ] with noise R_i = diag(N_w,ia²/dt_i), dt_i = 1/rate_hz
(the nominal sample period), N_w² = N² + 2Q²/dt (:func:`white_noise_density`: quantization adds
to the per-sample variance; with Q = 0 this is the paper's eq. 12). Continuous process noise
``Qc``: ``P += Qc·Δt`` between stamps.

**Common-mode bias.** With H = [I 1] the direction (b_i += R_iᵀc, ω -= c) is unobservable: in
``mode='paper'`` P grows without bound along it (kept only for comparison). ``mode='reduced'``
(the default) reparametrizes into the observable subspace. With body-frame biases β_i = R_i b_i,
the minimum-variance combination of their drift (Vaccaro & Zaki 2017, 3-axis form of w ∝ Q⁻¹1)

    W = (Eᵀ Q_β⁻¹ E)⁻¹ Eᵀ Q_β⁻¹,   E = [I_3; …; I_3],   c = W β  (the virtual gyro's own bias)

and the filter state is z = T x = [U ᵀ(β - E c) (3N-3 deviations), ν = ω + c]. T is full rank on
the observable part, Qc' = T Qc Tᵀ and H' with H = H' T. The filter estimates ν, the virtual
gyro's rate including its minimum-variance common-mode bias; P stays bounded, and the long-τ drift
of ν is the optimum (Eᵀ Q_β⁻¹ E)⁻¹ per second. If Q_β is singular (no or degenerate drift terms) W
falls back to the inverse-variance weights of the white noise, W ∝ Σ(R_i N_i⁻² R_iᵀ).

**Residual gain error in motion.** With relative gains (calibration v2, core/array_gains.py) the
engine undoes G_i before the filter; what the 3×3 gain model does not hold (κ_i per sensor axis,
``gain_residual``: its rms misfit per rad/s of rate) and the gain's own uncertainty (σ_G,ab, from
``gain_interval_95``) remain, an error e_i = ΔG_i ω. Its variance, per sensor axis a,

    Σ_g,ia |ω|²,    Σ_g,ia = κ_ia² + Σ_b σ_G,ab²,

is added to R_i at every sample (core/gain_residual.py; the engine takes |ω|² = |ν̂|² + tr P_νν at
the prior). At rest it vanishes; in hand-held motion (κ ≈ 0.7 % on the MIMU4444 board, |ω| of
hundreds of °/s) it is ~50× the white noise and nearly the same for every sensor, so the weights
go from inverse white variance to nearly equal, and the bias states stop taking up the motion's
misfit (the innovation's share they receive scales with R⁻¹).

**Bias instability.** The state has no flicker state. With ``fold_bias_instability`` (default) the
calibrated B and rate ramp R are folded into each sensor's bias random walk so that its Allan
variance matches at the filter's own bias time constant τ_c = N/K_eff (IEEE Std 952 terms):
K_eff² = K² + 3·(2 ln2/π)·B²/τ_c + (3/2)·R²·τ_c (the extra part is uncorrelated across sensors).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.ieee952 import FLICKER
from virtual_gyro.core.motion import ORDERS, drive_cov, taylor_phi
from virtual_gyro.core.quaternion import rotation_matrix

MODES = ('reduced', 'paper')
RATE_MODELS = tuple(ORDERS)


@dataclass(frozen=True)
class Model:
    """The filter's matrices. ``dim`` = 3N (reduced) or 3N+3 (paper); ν (or ω) is the last 3."""

    n: int
    mode: str
    dim: int
    rot: np.ndarray          # (N, 3, 3) R_i: sensor -> body
    Qc: np.ndarray           # (dim, dim) process noise per second: P += Qc·Δt
    H: np.ndarray            # (N, 3, dim) measurement matrix of each sensor (sensor-frame reading)
    R: np.ndarray            # (N, 3, 3) measurement noise of one sample of each sensor
    T: np.ndarray            # (dim, 3N+3) paper state x = [b (sensor frames); ω] -> filter state
    bias_map: np.ndarray     # (3N, dim) filter state -> per-sensor biases, sensor frames
    W: np.ndarray            # (3, 3N) common-mode weights on the body-frame biases β
    common_mode_rrw: np.ndarray  # (3, 3) drift of c per second (rad²/s³): (Eᵀ Q_β⁻¹ E)⁻¹
    weights_from: str        # 'random_walk' or 'white' (the fallback)
    P0: np.ndarray           # (dim, dim) initial covariance
    K_eff: np.ndarray        # (N, 3) the bias random walk used in Q (rad/s/√s)
    rate_model: str = 'random_walk'   # 'acceleration' (α after ν) or 'jerk' (α, j after ν): core/motion.py
    drive_density: float = 0.0        # the white noise driving the highest motion state (core/motion.py)

    @property
    def order(self) -> int:
        """Derivative states after ν: 0 (random walk), 1 (α), 2 (α, j)."""
        return ORDERS[self.rate_model]

    @property
    def accel_state(self) -> bool:
        """The model has an angular-acceleration state α (rate models 'acceleration' and 'jerk')."""
        return self.order > 0

    @property
    def omega(self) -> slice:
        """ν (or the paper's ω): the 3 rows after the biases."""
        k = self.dim - 3 * (1 + self.order)
        return slice(k, k + 3)

    @property
    def alpha(self) -> slice:
        """α, the 3 rows after ν (with a motion state)."""
        k = self.omega.stop
        return slice(k, k + 3)

    @property
    def out(self) -> slice:
        """The rows the outputs need: ν and its derivative states."""
        return slice(self.omega.start, self.dim)

    @cached_property
    def _motion_index(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns (k+1, k+1, 3) of the per-axis motion blocks in the state: 3i+a, 3j+a."""
        d = self.order + 1
        r = (self.out.start + 3 * np.arange(d)[:, None, None] + np.arange(3)).repeat(d, axis=1)
        return r, r.transpose(1, 0, 2)

    def transition(self, dt: float, drive_density: float | None = None
                   ) -> tuple[np.ndarray | None, np.ndarray]:
        """(Φ, Q_d) over dt seconds. Φ = I (returned as None) for the random-walk rate model.

        With motion states (core/motion.py): Φ = I + the Taylor block on (ν, α[, j]),
        Q_d = Qc·dt + the drive noise's Q on them (density q, default the model's; the adaptive
        bandwidth passes its own).
        """
        Qd = self.Qc * dt
        if not self.accel_state:
            return None, Qd
        r, c = self._motion_index
        Phi = np.eye(self.dim)
        Phi[r, c] = taylor_phi(dt, self.order)[:, :, None]
        q = self.drive_density if drive_density is None else drive_density
        Qd[r, c] += drive_cov(dt, self.order, q)[:, :, None]
        return Phi, Qd


def effective_random_walk(N: np.ndarray, K: np.ndarray, B: np.ndarray, Rr: np.ndarray,
                          iterations: int = 20) -> np.ndarray:
    """K_eff² = K² + 3·(2 ln2/π)·B²/τ_c + 1.5·R²·τ_c, τ_c = N/K_eff (B, R folded into RRW)."""
    N, K, B, Rr = (np.asarray(a, dtype=float) for a in (N, K, B, Rr))
    keff = np.maximum(K, 1e-30)
    if not (np.any(B > 0) or np.any(Rr > 0)):
        return K.copy()
    for _ in range(iterations):
        tau = N / np.maximum(keff, 1e-30)
        tau = np.minimum(tau, 1e7)
        keff = np.sqrt(K ** 2 + 3.0 * FLICKER * B ** 2 / tau + 1.5 * Rr ** 2 * tau)
    return np.where((K > 0) | (B > 0) | (Rr > 0), keff, 0.0)


def white_noise_density(N: np.ndarray, Q: np.ndarray, rate_hz: np.ndarray | float) -> np.ndarray:
    """N_w = √(N² + 2·Q²·f): the white density with the per-sample variance N_w²·f of angle random
    walk N plus quantization Q (IEEE Std 952; Q's rate noise (e_k − e_{k−1})/T has variance 2Q²f²)."""
    f = np.asarray(rate_hz, dtype=float)
    if f.ndim == 1:
        f = f[:, None]
    return np.sqrt(np.asarray(N, float) ** 2 + 2.0 * np.asarray(Q, float) ** 2 * f)


def with_tones(Nd: np.ndarray, cal: Calibration) -> np.ndarray:
    """(N, 3) white density with each gyro's tones as white power: √(N_w² + Σ Ω₀²/(2f)). The
    calibration's tones (0.25 Hz and up, :mod:`virtual_gyro.core.tones`) lie far above the bias
    states' bandwidth (K/N), so to the filter they are sample-to-sample noise of variance Ω₀²/2."""
    power = np.array([s.gyro.tone_power() / s.rate_hz for s in cal.sensors]).reshape(np.shape(Nd))
    return np.sqrt(Nd**2 + power) if power.any() else Nd


def block_diag(*blocks: np.ndarray) -> np.ndarray:
    """The block-diagonal matrix of 2-D ``blocks`` (as ``scipy.linalg.block_diag``, no scipy import)."""
    mats = [np.atleast_2d(np.asarray(b, dtype=float)) for b in blocks]
    rows = sum(m.shape[0] for m in mats)
    cols = sum(m.shape[1] for m in mats)
    out = np.zeros((rows, cols))
    r = c = 0
    for m in mats:
        out[r:r + m.shape[0], c:c + m.shape[1]] = m
        r, c = r + m.shape[0], c + m.shape[1]
    return out


def null_space(A: np.ndarray) -> np.ndarray:
    """Orthonormal basis of {x : A x = 0}, from the SVD (as ``scipy.linalg.null_space``)."""
    _u, s, vh = np.linalg.svd(A, full_matrices=True)
    tol = max(A.shape) * np.finfo(float).eps * (s.max() if s.size else 0.0)
    rank = int(np.sum(s > tol))
    return vh[rank:].T.copy()


def _min_variance_weights(info: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """W = (Eᵀ A E)⁻¹ Eᵀ A and (Eᵀ A E)⁻¹ for an information matrix A (3N×3N)."""
    E = np.tile(np.eye(3), (n, 1))
    S = E.T @ info @ E
    S = 0.5 * (S + S.T)
    W = np.linalg.solve(S, E.T @ info)
    return W, np.linalg.inv(S)


def build_model(cal: Calibration, omega_noise_density: float, *, mode: str = 'reduced',
                initial_bias_stddev: float = 0.01, initial_rate_stddev: float = 1.0,
                fold_bias_instability: bool = True, rate_model: str = 'random_walk',
                drive_density: float = 1.0, initial_accel_stddev: float = 10.0) -> Model:
    """Build the paper's (``mode='paper'``) or the observable reduced (default) filter model.

    ``rate_model='acceleration'`` appends an angular-acceleration state α (3) after ν, ``'jerk'``
    α and the jerk j (6), the highest driven by white noise of ``drive_density`` (core/motion.py);
    ν then also keeps its ``omega_noise_density`` random walk.
    """
    if mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    if rate_model not in RATE_MODELS:
        raise ValueError(f'rate_model must be one of {RATE_MODELS}, got {rate_model!r}')
    n = cal.n
    rot = np.array([rotation_matrix(s.rotation) for s in cal.sensors])
    Nd = white_noise_density(np.array([s.gyro.noise_density for s in cal.sensors]),
                             np.array([s.gyro.quantization for s in cal.sensors]),
                             np.array([s.rate_hz for s in cal.sensors], float))   # (N, 3)
    Nd = with_tones(Nd, cal)
    K = np.array([s.gyro.random_walk for s in cal.sensors])
    if fold_bias_instability:
        B = np.array([s.gyro.bias_instability for s in cal.sensors])
        Rr = np.array([s.gyro.rate_ramp for s in cal.sensors])
        Keff = effective_random_walk(Nd, K, B, Rr)
    else:
        Keff = K.copy()
    rho = cal.gyro_random_walk_correlation                              # (3, N, N)
    nb = 3 * n
    # Q_b in the sensor frames, index 3i+a: ρ^a_ij K_ia K_ja + (K_eff² - K²) on the diagonal
    Qb = np.zeros((nb, nb))
    for a in range(3):
        idx = np.arange(n) * 3 + a
        Qb[np.ix_(idx, idx)] = rho[a] * np.outer(K[:, a], K[:, a])
    Qb[np.diag_indices(nb)] += (Keff ** 2 - K ** 2).reshape(-1)
    Rblk = block_diag(*rot)                                 # b -> β (body frame)
    Qbeta = Rblk @ Qb @ Rblk.T
    Qbeta = 0.5 * (Qbeta + Qbeta.T)
    Qx = block_diag(Qb, float(omega_noise_density) ** 2 * np.eye(3))
    Rm = np.array([np.diag(Nd[i] ** 2 * cal.sensors[i].rate_hz) for i in range(n)])
    # the common-mode weights: minimum-variance drift, or inverse-variance white noise
    lam = np.linalg.eigvalsh(Qbeta) if nb else np.zeros(1)
    if lam.max() > 0 and lam.min() > 1e-10 * lam.max():
        W, cm = _min_variance_weights(np.linalg.inv(Qbeta), n)
        weights_from = 'random_walk'
    else:
        info = block_diag(*[rot[i] @ np.diag(1.0 / Nd[i] ** 2) @ rot[i].T for i in range(n)])
        W, _ = _min_variance_weights(info, n)
        cm = W @ Qbeta @ W.T
        weights_from = 'white'
    Hx = np.zeros((n, 3, nb + 3))
    for i in range(n):
        Hx[i, :, 3 * i:3 * i + 3] = np.eye(3)
        Hx[i, :, nb:] = rot[i].T
    P0x = block_diag(initial_bias_stddev ** 2 * np.eye(nb), initial_rate_stddev ** 2 * np.eye(3))
    if mode == 'paper':
        T = np.eye(nb + 3)
        H = Hx
        bias_map = np.hstack([np.eye(nb), np.zeros((nb, 3))])
    else:
        # U: orthonormal basis of {δ : W δ = 0} (3N-3 dims); D = I - E W maps β to deviations
        E = np.tile(np.eye(3), (n, 1))
        U = null_space(W)
        D = np.eye(nb) - E @ W
        T = np.zeros((nb, nb + 3))
        T[:nb - 3, :nb] = U.T @ D @ Rblk
        T[nb - 3:, :nb] = W @ Rblk
        T[nb - 3:, nb:] = np.eye(3)
        H = np.zeros((n, 3, nb))
        for i in range(n):
            H[i, :, :nb - 3] = rot[i].T @ U[3 * i:3 * i + 3]
            H[i, :, nb - 3:] = rot[i].T
        bias_map = np.zeros((nb, nb))
        bias_map[:, :nb - 3] = Rblk.T @ U
    Qc = T @ Qx @ T.T
    P0 = T @ P0x @ T.T
    k = 3 * ORDERS[rate_model]
    if k:
        # α (and j): appended to both the paper state and the filter state, mapped by the identity
        T = block_diag(T, np.eye(k))
        Qc = block_diag(Qc, np.zeros((k, k)))
        prior = np.full(k, initial_accel_stddev ** 2)
        prior[3:] *= (2 * np.pi * 10.0) ** 2        # j: α's prior at up to 10 Hz
        P0 = block_diag(P0, np.diag(prior))
        H = np.concatenate([H, np.zeros((n, 3, k))], axis=2)
        bias_map = np.hstack([bias_map, np.zeros((nb, k))])
    return Model(n=n, mode=mode, dim=T.shape[0], rot=rot, Qc=0.5 * (Qc + Qc.T), H=H, R=Rm, T=T,
                 bias_map=bias_map, W=W, common_mode_rrw=0.5 * (cm + cm.T), weights_from=weights_from,
                 P0=0.5 * (P0 + P0.T), K_eff=Keff, rate_model=rate_model,
                 drive_density=float(drive_density) if k else 0.0)


def common_mode_drift(cal: Calibration, model: Model) -> dict[str, np.ndarray]:
    """The virtual gyro's own drift terms per body axis (IEEE Std 952): B_c, K_c, R_c.

    B_c and R_c combine the sensors' B and R with the weights W (independent across sensors);
    K_c² = diag((Eᵀ Q_β⁻¹ E)⁻¹) with the calibrated K only (not the folded K_eff).
    """
    n = cal.n
    W = model.W.reshape(3, n, 3)
    B = np.zeros(3)
    Rr = np.zeros(3)
    for i, s in enumerate(cal.sensors):
        Wi = W[:, i, :] @ model.rot[i]          # sensor-frame term -> c
        B = B + (Wi ** 2) @ (s.gyro.bias_instability ** 2)
        Rr = Rr + (Wi ** 2) @ (s.gyro.rate_ramp ** 2)
    # K_c with the calibrated K only
    K = np.array([s.gyro.random_walk for s in cal.sensors])
    rho = cal.gyro_random_walk_correlation
    Qb = np.zeros((3 * n, 3 * n))
    for a in range(3):
        idx = np.arange(n) * 3 + a
        Qb[np.ix_(idx, idx)] = rho[a] * np.outer(K[:, a], K[:, a])
    Rblk = block_diag(*model.rot)
    Kc2 = np.diag(model.W @ Rblk @ Qb @ Rblk.T @ model.W.T)
    return {'bias_instability': np.sqrt(B), 'random_walk': np.sqrt(np.maximum(Kc2, 0.0)),
            'rate_ramp': np.sqrt(Rr)}


def default_common_mode_bias_stddev(cal: Calibration, model: Model) -> float:
    """The virtual gyro's predicted bias instability: min over τ of its drift's Allan deviation.

    σ²(τ) = (2 ln2/π) B_c² + K_c² τ/3 + R_c² τ²/2 (IEEE Std 952), largest over the 3 axes.
    With no drift terms in the calibration this is 0.
    """
    d = common_mode_drift(cal, model)
    tau = np.logspace(-2, 6, 801)[:, None]
    var = (FLICKER * d['bias_instability'] ** 2 + d['random_walk'] ** 2 * tau / 3
           + d['rate_ramp'] ** 2 * tau ** 2 / 2)
    return float(np.sqrt(var.min(axis=0)).max())


def calibration_from_simulation(sim) -> Calibration:
    """A calibration document from a :class:`~virtual_gyro.core.simulator.SimulatedArray`'s truth.

    Uses the exact drawn parameters (noise terms, mounting, time offset, turn-on biases) and the
    configured rate-random-walk correlation; the white-noise correlation is the identity.
    """
    from virtual_gyro.core.calibration import NoiseTerms, SensorCalibration
    sensors = []
    for p in sim.params:
        c = p.config
        g = c.gyro
        sensors.append(SensorCalibration(
            name=p.name, topic=p.topic, rate_hz=float(c.rate_hz), rotation=np.asarray(c.rotation, float),
            time_offset_s=float(c.time_offset_s),
            gyro=NoiseTerms(bias=np.asarray(p.gyro_turn_on_bias, float), quantization=g.quantization.copy(),
                            noise_density=g.noise_density.copy(), bias_instability=g.bias_instability.copy(),
                            random_walk=g.random_walk.copy(), rate_ramp=g.rate_ramp.copy()),
            accel=NoiseTerms(bias=np.asarray(p.accel_turn_on_bias, float),
                             noise_density=c.accel.noise_density.copy(),
                             random_walk=c.accel.random_walk.copy())))
    n = len(sensors)
    return Calibration(sensors=sensors,
                       gyro_random_walk_correlation=np.array(sim.config.random_walk_correlation, float),
                       gyro_white_correlation=Calibration.identity_correlation(n),
                       source={'simulation_seed': int(sim.seed)})


def epoch_noise(model: Model, cal: Calibration, sensors: tuple[int, ...],
                correlated: bool = True) -> np.ndarray:
    """Measurement noise of one stacked epoch (samples at one stamp): blocks R_i on the diagonal and,
    with ``correlated``, the white cross-correlation ``gyro_white_correlation``:
    Cov(n_ia, n_ja) = ρ^a_ij N_ia N_ja · min(rate_i, rate_j) (the overlap of the sample windows)."""
    k = len(sensors)
    R = np.zeros((3 * k, 3 * k))
    for p, i in enumerate(sensors):
        R[3 * p:3 * p + 3, 3 * p:3 * p + 3] = model.R[i]
    if correlated and k > 1:
        rho = cal.gyro_white_correlation
        for p, i in enumerate(sensors):
            si = cal.sensors[i]
            for q in range(p + 1, k):
                j = sensors[q]
                sj = cal.sensors[j]
                c = rho[:, i, j] * np.sqrt(model.R[i].diagonal() * model.R[j].diagonal()
                                           / (si.rate_hz * sj.rate_hz)) * min(si.rate_hz, sj.rate_hz)
                R[3 * p:3 * p + 3, 3 * q:3 * q + 3] = np.diag(c)
                R[3 * q:3 * q + 3, 3 * p:3 * p + 3] = np.diag(c)
    return R
