"""Adaptive bandwidth of the motion model: the jerk noise density chosen from the data. Pure numpy.

The angular-acceleration state α is driven by jerk white noise of density q_j (rad/s³/√Hz); q_j
sets the filter's bandwidth, f_c ≈ (q_j / N_a)^(1/2) / 2π for an array white-noise density N_a
(the steady-state filter of ν̇ = α, α̇ = w, y = ν + v has its poles on |s|² = q_j/N_a). A still
array wants a small q_j (heavy smoothing), a moving one a large q_j (no lag).

**Multiple-model adaptive estimation** (Magill 1965; Bar-Shalom, Li & Kirubarajan 2001, §11.6): a
bank of steady-state Kalman filters of (ν, α) per body axis, one per level of a ladder
q_l = q_min·STEP^l, runs on each of up to ``BANK_SENSORS`` sensors' own accepted samples (body
frame, calibrated bias removed), at the sensor's nominal period: no interpolation between sensors,
so asynchronous sampling is not mistaken for motion. Each level scores its innovations e with the
Gaussian log-likelihood ℓ_l = −½(e²/S_l + ln S_l). The scores are summed into bins of a fixed grid
of the body clock (``step_s``) and averaged over ``time_constant_s`` (an exponential window). The
level in force moves to the best-scoring one when the window's likelihood ratio exceeds
``SWITCH_RATIO`` (hysteresis: q_j is constant between changes, so the main filter's frozen gains
hold).

q_j is a property of the motion, not of the sensors, so the level that explains the sensors best is
the one for the full filter too. The bank is a function of the accepted samples only (not of the
main filter's state) and runs sample by sample in order, and a grid bin is decided once a later
sample is in: live and offline, and any batching of the same samples, choose alike (to the bit).
No scipy: its import would cost the node seconds of start-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from virtual_gyro.core.motion import drive_cov, taylor_phi

#: a level is this factor in density above the one below
STEP = 2.0
#: the window's likelihood ratio of the best level over the one in force that moves the level
SWITCH_RATIO = 100.0
#: the bank runs on at most this many sensors (the first ones; their evidence adds up)
BANK_SENSORS = 2


@dataclass(frozen=True)
class SensorBank:
    """One bank sensor's level filters: the steady-state gains and innovation variances."""

    sensor: int
    phi_t: np.ndarray         # (d, d) Φᵀ over the sensor's nominal period (d = order + 1)
    gain: np.ndarray          # (L, 3, d) per level and body axis
    S: np.ndarray             # (L, 3) innovation variances


@dataclass
class SelectorState:
    """What carries over from one call to the next."""

    level: int
    x: dict[int, np.ndarray]                # bank sensor -> (L, 3, d) its level filters' states
    next_bin: int | None = None             # the grid bin being filled
    pending: np.ndarray | None = None       # (L,) its log-likelihood so far
    score: np.ndarray | None = None         # (L,) the windowed mean per bin
    filled: float = 0.0                     # the window's filled share
    changes: int = 0


def steady_state(h: float, order: int, q: float, q_nu: float, r: float) -> tuple[np.ndarray, float]:
    """The steady-state gain (k+1,) and innovation variance of one axis of the motion chain of
    ``order`` k (core/motion.py; drive density q, ν's own random walk q_nu), sampled every h with
    white noise variance r. The prior covariance solves the discrete algebraic Riccati equation
    P = ΦPΦᵀ − ΦPHᵀ(HPHᵀ + r)⁻¹HPΦᵀ + Q, by the structure-preserving doubling algorithm
    (Chu, Fan & Lin 2005: quadratic convergence)."""
    Phi = taylor_phi(h, order)
    Q = drive_cov(h, order, q)
    Q[0, 0] += q_nu * q_nu * h
    d = order + 1
    A, G, X = Phi.T.copy(), np.zeros((d, d)), Q.copy()
    G[0, 0] = 1.0 / r
    eye = np.eye(d)
    for _ in range(200):
        W = eye + G @ X
        AW = np.linalg.solve(W.T, A.T).T                 # A W⁻¹
        X_new = X + A.T @ X @ np.linalg.solve(W, A)
        G = G + AW @ G @ A.T
        A = AW @ A
        X_new = 0.5 * (X_new + X_new.T)
        done = np.max(np.abs(X_new - X)) <= 1e-15 * np.max(np.abs(X_new))
        X = X_new
        if done:
            break
    S = float(X[0, 0] + r)
    return X[:, 0] / S, S


class BandwidthSelector:
    """The drive-density ladder and its bank of level filters (see the module docstring)."""

    def __init__(self, white_var: np.ndarray, rot: np.ndarray, rate_hz: np.ndarray, order: int,
                 q_min: float, q_max: float, q_start: float, q_nu: float, step_s: float,
                 time_constant_s: float) -> None:
        """``white_var`` (N, 3): each sensor's per-sample white variance per sensor axis;
        ``rot`` (N, 3, 3): sensor → body; ``rate_hz`` (N,) nominal rates; ``order`` of the motion
        chain (core/motion.py) whose drive density q ∈ [q_min, q_max] is chosen."""
        self.step_ns = int(round(step_s * 1e9))
        body_var = np.einsum('nab,nb,nab->na', rot, white_var, rot)            # diag(R V Rᵀ)
        # the sensors with the most information per second (1/(var·period)), first ones on ties
        info = (1.0 / (body_var / rate_hz[:, None])).sum(axis=1)
        self.sensors = sorted(np.argsort(-info, kind='stable')[:BANK_SENSORS].tolist())
        n_levels = max(1, int(math.floor(math.log(q_max / q_min) / math.log(STEP) + 1e-9)) + 1)
        self.q = [q_min * STEP ** k for k in range(n_levels)]
        self.order = order
        self.bank = {i: self._sensor_bank(i, 1.0 / float(rate_hz[i]), q_nu, body_var[i])
                     for i in self.sensors}
        self.decay = math.exp(-step_s / float(time_constant_s))
        #: the window's effective number of bins, (1 + λ)/(1 − λ)
        self.n_eff = (1 + self.decay) / (1 - self.decay)
        self.start = self.level_of(q_start)
        self.reset()

    def _sensor_bank(self, i: int, h: float, q_nu: float, var: np.ndarray) -> SensorBank:
        d = self.order + 1
        gain = np.empty((len(self.q), 3, d))
        S = np.empty((len(self.q), 3))
        for lv, q in enumerate(self.q):
            for a in range(3):
                gain[lv, a], S[lv, a] = steady_state(h, self.order, q, q_nu, float(var[a]))
        return SensorBank(i, taylor_phi(h, self.order).T.copy(), gain, S)

    @property
    def levels(self) -> int:
        return len(self.q)

    def level_of(self, q: float) -> int:
        k = round(math.log(max(q, 1e-300) / self.q[0]) / math.log(STEP))
        return min(max(int(k), 0), self.levels - 1)

    def density(self, level: int) -> float:
        return self.q[level]

    def reset(self) -> None:
        self.state = SelectorState(self.start, x={})

    def levels_at(self, sensor: np.ndarray, body: np.ndarray, z: np.ndarray,
                  stamps: np.ndarray) -> np.ndarray:
        """Feed the call's accepted samples (body stamps sorted, ``z`` body-frame rates); return the
        level in force at each of ``stamps`` (the call's epoch stamps): the decision of the last
        grid bin that ended before it."""
        before = self.state.level
        ends, after = self._advance(sensor, body, z)
        if not ends.size:
            return np.full(stamps.shape, before, dtype=np.int64)
        k = np.searchsorted(ends, stamps, side='left') - 1        # bins ending strictly before
        return np.where(k >= 0, after[np.maximum(k, 0)], before).astype(np.int64)

    def _advance(self, sensor: np.ndarray, body: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Score the bank sensors' samples; decide every bin that a later sample has closed.
        Returns the closed bins' end times and the level after each."""
        st = self.state
        L = self.levels
        if not body.size:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        ll_t, ll = self._loglik(sensor, body, z)
        if st.next_bin is None:
            st.next_bin = -(-int(body[0]) // self.step_ns)
            st.pending = np.zeros(L)
        # bin b collects samples with (b-1)·step < t ≤ b·step; it closes when a sample is past b·step
        last_closed = -(-int(body[-1]) // self.step_ns) - 1
        if last_closed < st.next_bin:
            st.pending = st.pending + ll.sum(axis=0)
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        bins = np.arange(st.next_bin, last_closed + 1, dtype=np.int64)
        b_of = -(-ll_t // self.step_ns)
        per_bin = np.zeros((bins.size, L))
        closed = b_of <= last_closed
        np.add.at(per_bin, np.maximum(b_of[closed] - st.next_bin, 0), ll[closed])
        per_bin[0] += st.pending
        st.pending = ll[~closed].sum(axis=0)
        st.next_bin = last_closed + 1
        return bins * self.step_ns, self._decide(per_bin)

    def _loglik(self, sensor: np.ndarray, body: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each bank sensor's samples through every level: (stamps, (M, L) log-likelihoods)."""
        ts, lls = [], []
        for i in self.sensors:
            sel = np.flatnonzero(sensor == i)
            if sel.size:
                e = self._innovations(self.bank[i], z[sel])               # (M, L, 3)
                S = self.bank[i].S
                lls.append(-0.5 * (e * e / S[None] + np.log(S)[None]).sum(axis=2))
                ts.append(body[sel])
        if not ts:
            return np.zeros(0, np.int64), np.zeros((0, self.levels))
        return np.concatenate(ts), np.concatenate(lls)

    def _innovations(self, bank: SensorBank, z: np.ndarray) -> np.ndarray:
        """The level filters' one-step innovations on a sensor's samples, in order: x⁻ = Φx,
        e = z − x⁻_ν, x = x⁻ + K e (each level and axis at once)."""
        st = self.state
        x = st.x.get(bank.sensor)
        if x is None:                       # start every level at the first sample, at rest
            x = np.zeros(bank.gain.shape)
            x[..., 0] = z[0]
        out = np.empty((z.shape[0],) + bank.S.shape)
        phi_t, gain = bank.phi_t, bank.gain
        for k in range(z.shape[0]):
            xp = x @ phi_t
            e = z[k] - xp[..., 0]
            out[k] = e
            x = xp + gain * e[..., None]
        st.x[bank.sensor] = x
        return out

    def _decide(self, per_bin: np.ndarray) -> np.ndarray:
        """The windowed score s_b = λ s_{b-1} + (1 − λ) ℓ_b per level, and the level after each
        bin: move to the best when its window likelihood ratio over the level in force exceeds
        SWITCH_RATIO, once the window has filled (1 − 1/e)."""
        st = self.state
        threshold = math.log(SWITCH_RATIO) / self.n_eff
        out = np.empty(per_bin.shape[0], np.int64)
        lam, w = self.decay, 1.0 - self.decay
        score = np.zeros(self.levels) if st.score is None else st.score
        level, filled = st.level, st.filled
        for j in range(per_bin.shape[0]):
            score = lam * score + w * per_bin[j]
            filled += w * (1.0 - filled)
            b = int(np.argmax(score))
            if b != level and filled > 0.63 and score[b] - score[level] > threshold:
                level = b
                st.changes += 1
            out[j] = level
        st.score, st.level, st.filled = score, level, filled
        return out
