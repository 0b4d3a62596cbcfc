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
main filter's state) and runs sample by sample (``lfilter``), and a grid bin is decided once a
later sample is in: live and offline, and any batching of the same samples, choose alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are
from scipy.signal import lfilter, lfilter_zi, ss2tf

from virtual_gyro.core.motion import drive_cov, taylor_phi

#: a level is this factor in density above the one below
STEP = 2.0
#: the window's likelihood ratio of the best level over the one in force that moves the level
SWITCH_RATIO = 100.0
#: the bank runs on at most this many sensors (the first ones; their evidence adds up)
BANK_SENSORS = 2


@dataclass(frozen=True)
class LevelFilter:
    """One level's steady-state (ν, α) filter per axis as a transfer function z → prediction of z."""

    density: float            # q_j, rad/s³/√Hz
    b: np.ndarray             # (3, k+2) numerator per axis (lfilter form)
    a: np.ndarray             # (3, k+2) denominator per axis
    S: np.ndarray             # (3,) innovation variance per axis


@dataclass
class SelectorState:
    """What carries over from one call to the next."""

    level: int
    zi: dict[int, np.ndarray]               # bank sensor -> (L, 3, k+1) lfilter states (from its 1st sample)
    next_bin: int | None = None             # the grid bin being filled
    pending: np.ndarray | None = None       # (L,) its log-likelihood so far
    score: np.ndarray | None = None         # (L,) the windowed mean per bin
    filled: float = 0.0                     # the window's filled share
    changes: int = 0


def steady_state(h: float, order: int, q: float, q_nu: float, r: float) -> tuple[np.ndarray, float]:
    """The steady-state gain (k+1,) and innovation variance of one axis of the motion chain of
    ``order`` k (core/motion.py; drive density q, ν's own random walk q_nu), sampled every h with
    white noise variance r: the discrete algebraic Riccati equation of the prior covariance."""
    Phi = taylor_phi(h, order)
    Q = drive_cov(h, order, q)
    Q[0, 0] += q_nu * q_nu * h
    Hc = np.zeros((order + 1, 1))
    Hc[0, 0] = 1.0
    Pp = solve_discrete_are(Phi.T, Hc, Q, np.array([[r]]))
    S = float(Pp[0, 0] + r)
    return Pp[:, 0] / S, S


def transfer(h: float, order: int, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z → the one-step prediction ẑ_k = c·x_{k-1} (c = HΦ), x_k = A x_{k-1} + K z_k, A = (I − KH)Φ,
    as lfilter's (b, a) (state space s_{k+1} = A s_k + K z_k, ẑ_k = c s_k)."""
    Phi = taylor_phi(h, order)
    Hr = np.zeros((1, order + 1))
    Hr[0, 0] = 1.0
    A = (np.eye(order + 1) - np.outer(K, Hr[0])) @ Phi
    b, a = ss2tf(A, K[:, None], Hr @ Phi, np.zeros((1, 1)))
    return np.asarray(b[0], float), np.asarray(a, float)


class BandwidthSelector:
    """The jerk-density ladder and its bank of level filters (see the module docstring)."""

    def __init__(self, white_var: np.ndarray, rot: np.ndarray, rate_hz: np.ndarray, order: int,
                 q_min: float, q_max: float, q_start: float, q_nu: float, step_s: float,
                 time_constant_s: float) -> None:
        """``white_var`` (N, 3): each sensor's per-sample white variance per sensor axis;
        ``rot`` (N, 3, 3): sensor → body; ``rate_hz`` (N,) nominal rates; ``order`` of the motion
        chain (core/motion.py) whose drive density q ∈ [q_min, q_max] is chosen."""
        self.step_ns = int(round(step_s * 1e9))
        self.sensors = list(range(min(BANK_SENSORS, rot.shape[0])))
        body_var = np.einsum('nab,nb,nab->na', rot, white_var, rot)            # diag(R V Rᵀ)
        n_levels = max(1, int(math.floor(math.log(q_max / q_min) / math.log(STEP) + 1e-9)) + 1)
        self.q = [q_min * STEP ** k for k in range(n_levels)]
        #: per bank sensor, per level, its filter
        self.bank = {i: [_level(1.0 / float(rate_hz[i]), order, q, q_nu, body_var[i]) for q in self.q]
                     for i in self.sensors}
        self.decay = math.exp(-step_s / float(time_constant_s))
        #: the window's effective number of bins, (1 + λ)/(1 − λ)
        self.n_eff = (1 + self.decay) / (1 - self.decay)
        self.start = self.level_of(q_start)
        self.reset()

    @property
    def levels(self) -> int:
        return len(self.q)

    def level_of(self, q: float) -> int:
        k = round(math.log(max(q, 1e-300) / self.q[0]) / math.log(STEP))
        return min(max(int(k), 0), self.levels - 1)

    def density(self, level: int) -> float:
        return self.q[level]

    def reset(self) -> None:
        self.state = SelectorState(self.start, zi={})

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
        return bins * self.step_ns, self._decide(self._smooth(per_bin))

    def _loglik(self, sensor: np.ndarray, body: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each bank sensor's samples through every level: (stamps, (M, L) log-likelihoods)."""
        st = self.state
        ts, lls = [], []
        for i in self.sensors:
            sel = np.flatnonzero(sensor == i)
            if not sel.size:
                continue
            zi_all = st.zi.get(i)
            if zi_all is None:
                zi_all = np.array([[lfilter_zi(f.b[k], f.a[k]) * z[sel[0], k] for k in range(3)]
                                   for f in self.bank[i]])
            ll = np.zeros((sel.size, self.levels))
            for lv, f in enumerate(self.bank[i]):
                for k in range(3):
                    x = z[sel, k]
                    pred, zi_all[lv, k] = lfilter(f.b[k], f.a[k], x, zi=zi_all[lv, k])
                    e = x - pred
                    ll[:, lv] -= 0.5 * (e * e / f.S[k] + math.log(f.S[k]))
            st.zi[i] = zi_all
            ts.append(body[sel])
            lls.append(ll)
        if not ts:
            return np.zeros(0, np.int64), np.zeros((0, self.levels))
        return np.concatenate(ts), np.concatenate(lls)

    def _smooth(self, per_bin: np.ndarray) -> np.ndarray:
        """The exponential window over the bins: s_b = λ s_{b-1} + (1 − λ) ℓ_b."""
        st = self.state
        if st.score is None:
            st.score = np.zeros(self.levels)
        sm, zf = lfilter([1.0 - self.decay], [1.0, -self.decay], per_bin, axis=0,
                         zi=(self.decay * st.score)[None, :])
        st.score = zf[0] / self.decay
        return sm

    def _decide(self, sm: np.ndarray) -> np.ndarray:
        """The level after each bin: move to the best when its window likelihood ratio over the
        level in force exceeds SWITCH_RATIO, once the window has filled (1 − 1/e)."""
        st = self.state
        threshold = math.log(SWITCH_RATIO) / self.n_eff
        out = np.empty(sm.shape[0], np.int64)
        best = np.argmax(sm, axis=1).tolist()
        fill_per = 1.0 - self.decay
        level, filled = st.level, st.filled
        for j, b in enumerate(best):
            filled += fill_per * (1.0 - filled)
            if b != level and filled > 0.63 and sm[j, b] - sm[j, level] > threshold:
                level = b
                st.changes += 1
            out[j] = level
        st.level, st.filled = level, filled
        return out


def _level(h: float, order: int, q: float, q_nu: float, var: np.ndarray) -> LevelFilter:
    """A level's filter per axis for a sensor of period h and per-sample variance ``var`` (3,)."""
    bs, as_, S = [], [], []
    for r in var:
        K, s = steady_state(h, order, q, q_nu, float(r))
        b, a = transfer(h, order, K)
        bs.append(b)
        as_.append(a)
        S.append(s)
    return LevelFilter(q, np.array(bs), np.array(as_), np.array(S))
