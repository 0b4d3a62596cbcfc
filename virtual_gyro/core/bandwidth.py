"""Adaptive bandwidth of the motion model: the drive density chosen from the data. Pure numpy.

The highest state of the motion chain (core/motion.py: α, or the jerk j) is driven by white noise
of density q; q sets the filter's bandwidth, f_c ≈ (q / N_a)^(1/(k+1)) / 2π for a chain of order k
and an array white-noise density N_a (the steady-state filter's poles lie near |s| = (q/N_a)^(1/(k+1))).
A still array wants a small q (heavy smoothing), a moving one a large q (no lag).

**Multiple-model adaptive estimation** (Magill 1965; Bar-Shalom, Li & Kirubarajan 2001, §11.6): a
bank of steady-state Kalman filters of the chain per body axis, one per level of a ladder
q_l = q_min·STEP^l, runs on each of up to ``BANK_SENSORS`` sensors' own accepted samples (body
frame, calibrated bias removed), at the sensor's nominal period: no interpolation between sensors,
so asynchronous sampling is not mistaken for motion. Each level scores its innovations e with the
Gaussian log-likelihood ℓ_l = −½(e²/S_l + ln S_l). The scores are summed into bins of a fixed grid
of the body clock (``step_s``) and averaged over ``time_constant_s`` (an exponential window). The
level in force moves to the best-scoring one when the window's likelihood ratio exceeds
``SWITCH_RATIO`` (hysteresis: q is constant between changes, so the main filter's frozen gains
hold).

q is a property of the motion, not of the sensors, so the level that explains the sensors best is
the one for the full filter too. The bank is a function of the accepted samples only (not of the
main filter's state) and runs over the samples in order (BLOCK samples at a time, the same to
rounding, ~1e-16, as one by one), and a grid bin is decided once a later sample is in: live and
offline, and any batching of the same samples, choose alike (a decision could differ only if a
score difference fell within rounding of the threshold). No scipy: its import would cost the node
seconds of start-up.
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
#: the bank runs on at most this many sensors (the most informative; their evidence adds up)
BANK_SENSORS = 2
#: samples per block of the bank's vectorized recursion, bins per block of the score window
BLOCK = 32
WINDOW_BLOCK = 64
#: blocks scored at a time (their arrays in cache)
SCORE_GROUP = 16


@dataclass(frozen=True)
class SensorBank:
    """One bank sensor's level filters (steady-state, per level L and body axis) as block maps.

    With A = (I − KH)Φ and c = HΦ, over a block of m ≤ B samples from the state x before it:
    the predictions ẑ_k = c A^k x + Σ_{j<k} c A^{k−1−j} K z_j and the state after it
    A^m x + Σ_j A^{m−1−j} K z_j: the recursion x = A x + K z evaluated B samples at a time.
    """

    sensor: int
    gain: np.ndarray          # (L, 3, d) K per level and body axis (d = order + 1)
    S: np.ndarray             # (L, 3) innovation variances
    pred_x: np.ndarray        # (B, L, 3, d) c A^k
    pred_z: np.ndarray        # (B, B, L, 3) c A^(k−1−j) K for j < k, else 0
    power: np.ndarray         # (B + 1, L, 3, d, d) A^m
    carry: np.ndarray         # (B + 1, B, L, 3, d) A^(m−1−j) K for j < m, else 0
    log_S: np.ndarray         # (L, 3) ln S
    z_map: np.ndarray         # (3, B, B·L) pred_z per axis as a matrix: [a, j, k·L + l]
    x_map: np.ndarray         # (3, L, d, B) pred_x per axis and level as a matrix: [a, l, :, k]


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
        #: the ladder as an array (the drive density of many levels at once)
        self.q_array = np.array(self.q)
        self.order = order
        self.bank = {i: self._sensor_bank(i, 1.0 / float(rate_hz[i]), q_nu, body_var[i])
                     for i in self.sensors}
        self.decay = math.exp(-step_s / float(time_constant_s))
        #: the window's effective number of bins, (1 + λ)/(1 − λ)
        self.n_eff = (1 + self.decay) / (1 - self.decay)
        self.start = self.level_of(q_start)
        k = np.arange(WINDOW_BLOCK)
        lam, w = self.decay, 1.0 - self.decay
        tri = np.where(k[:, None] >= k[None, :], w * lam ** np.maximum(k[:, None] - k[None, :], 0), 0.0)
        #: the window over a block: s_{b0+i} = λ^(i+1) s_{b0-1} + Σ_{j≤i} (1 − λ) λ^(i−j) ℓ_{b0+j}
        self._window_maps = (tri, lam ** (k + 1.0))
        self.reset()

    def _sensor_bank(self, i: int, h: float, q_nu: float, var: np.ndarray) -> SensorBank:
        d = self.order + 1
        gain = np.empty((len(self.q), 3, d))
        S = np.empty((len(self.q), 3))
        for lv, q in enumerate(self.q):
            for a in range(3):
                gain[lv, a], S[lv, a] = steady_state(h, self.order, q, q_nu, float(var[a]))
        return _block_maps(i, taylor_phi(h, self.order), gain, S)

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

    def fork(self) -> BandwidthSelector:
        """A copy that goes on alone (the banks shared, the state copied): the publish-ahead
        replay's, from a checkpoint (core/ahead.py)."""
        twin = object.__new__(BandwidthSelector)
        twin.__dict__.update(self.__dict__)
        st = self.state
        twin.state = SelectorState(st.level, dict(st.x), st.next_bin, st.pending, st.score, st.filled,
                                   st.changes)
        return twin

    def feed(self, sensor: np.ndarray, body: np.ndarray, z: np.ndarray) -> None:
        """Score accepted samples (body stamps sorted) and decide the bins they close."""
        self._advance(sensor, body, z)

    def level_before(self, t_ns: int) -> int:
        """The level in force at ``t_ns``, every sample before it fed: the bins that end before it
        decided (a later sample would close them; none can still fall in them)."""
        st = self.state
        if st.next_bin is None:
            return st.level
        last_closed = -(-int(t_ns) // self.step_ns) - 1
        if last_closed >= st.next_bin:
            per_bin = np.zeros((last_closed + 1 - st.next_bin, self.levels))
            per_bin[0] += st.pending
            st.pending = np.zeros(self.levels)
            st.next_bin = last_closed + 1
            self._decide(per_bin)
        return st.level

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
        closed = b_of <= last_closed
        at, llc = np.maximum(b_of[closed] - st.next_bin, 0), ll[closed]
        if at.size > 8 * L:     # per level, the sums per bin in the samples' order (np.add.at's sums)
            per_bin = np.stack([np.bincount(at, llc[:, lv], bins.size) for lv in range(L)], axis=1)
        else:
            per_bin = np.zeros((bins.size, L))
            np.add.at(per_bin, at, llc)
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
                lls.append(self._scores(self.bank[i], z[sel]))
                ts.append(body[sel])
        if not ts:
            return np.zeros(0, np.int64), np.zeros((0, self.levels))
        return np.concatenate(ts), np.concatenate(lls)

    def _scores(self, bank: SensorBank, z: np.ndarray) -> np.ndarray:
        """The level filters' scores ℓ = −½ Σ_axes (e²/S + ln S) (M, L) of their one-step innovations
        e = z − ẑ on a sensor's samples, in order, BLOCK samples at a time (SensorBank); the state
        carries over to the next call."""
        st = self.state
        x = st.x.get(bank.sensor)
        if x is None:                       # start every level at the first sample, at rest
            x = np.zeros(bank.gain.shape)
            x[..., 0] = z[0]
        M = z.shape[0]
        out = np.empty((M, bank.S.shape[0]))
        full = M // BLOCK
        if full:
            Zb = z[:full * BLOCK].reshape(full, BLOCK, 3)
            U = _per_axis(Zb, bank.carry[BLOCK])                   # (full, L, 3, d)
            X0 = np.empty((full,) + x.shape)
            AB = bank.power[BLOCK]
            for b in range(full):           # the block-start states, one block after the other
                X0[b] = x
                x = np.einsum('Lade,Lae->Lad', AB, x) + U[b]
            for g in range(0, full, SCORE_GROUP):
                h = min(g + SCORE_GROUP, full)
                out[g * BLOCK:h * BLOCK] = _block_scores(bank, Zb[g:h], X0[g:h])
        m = M - full * BLOCK
        if m:
            zr = z[full * BLOCK:]
            pred = (np.einsum('kLad,Lad->kLa', bank.pred_x[:m], x)
                    + np.einsum('kjLa,ja->kLa', bank.pred_z[:m, :m], zr))
            e = zr[:, None, :] - pred
            t = e * e / bank.S[None] + bank.log_S[None]
            out[full * BLOCK:] = -0.5 * (t[..., 0] + t[..., 1] + t[..., 2])
            x = (np.einsum('Lade,Lae->Lad', bank.power[m], x)
                 + np.einsum('jLad,ja->Lad', bank.carry[m, :m], zr))
        st.x[bank.sensor] = x
        return out

    def _decide(self, per_bin: np.ndarray) -> np.ndarray:
        """The windowed score s_b = λ s_{b-1} + (1 − λ) ℓ_b per level, and the level after each
        bin: move to the best when its window likelihood ratio over the level in force exceeds
        SWITCH_RATIO, once the window has filled (1 − 1/e). Vectorized between switches."""
        st = self.state
        n = per_bin.shape[0]
        score0 = np.zeros(self.levels) if st.score is None else st.score
        if n == 1:
            return self._decide_one(score0, per_bin[0])
        S = self._window(score0, per_bin)
        filled = 1.0 - (1.0 - st.filled) * self.decay ** np.arange(1, n + 1)
        best = np.argmax(S, axis=1)
        threshold = math.log(SWITCH_RATIO) / self.n_eff
        rows = np.arange(n)
        out = np.empty(n, np.int64)
        level, p = st.level, 0
        while p < n:
            margin = S[p:][rows[:n - p], best[p:]] - S[p:, level]
            cond = (best[p:] != level) & (filled[p:] > 0.63) & (margin > threshold)
            hit = np.flatnonzero(cond)
            if not hit.size:
                out[p:] = level
                break
            k = p + int(hit[0])
            out[p:k] = level
            level = int(best[k])
            out[k] = level
            st.changes += 1
            p = k + 1
        st.score, st.level, st.filled = S[-1].copy(), level, float(filled[-1])
        return out

    def _decide_one(self, score0: np.ndarray, ll: np.ndarray) -> np.ndarray:
        """:meth:`_decide` of one bin (the replay's, core/replay_tracks.py), in scalars: the same
        arithmetic (s = λ s₀ + (1 − λ) ℓ as the first row of :meth:`_window`)."""
        st = self.state
        s = self.decay * score0 + (1.0 - self.decay) * ll
        filled = 1.0 - (1.0 - st.filled) * self.decay
        level = st.level
        best = int(np.argmax(s))
        if best != level and filled > 0.63 and s[best] - s[level] > math.log(SWITCH_RATIO) / self.n_eff:
            level = best
            st.changes += 1
        st.score, st.level, st.filled = s, level, filled
        return np.array([level], np.int64)

    def _window(self, s0: np.ndarray, per_bin: np.ndarray) -> np.ndarray:
        """s_b = λ s_{b-1} + (1 − λ) ℓ_b for every bin, WINDOW_BLOCK bins at a time."""
        n = per_bin.shape[0]
        out = np.empty_like(per_bin)
        tri, lam_pow = self._window_maps
        s = s0
        for b0 in range(0, n, WINDOW_BLOCK):
            blk = per_bin[b0:b0 + WINDOW_BLOCK]
            m = blk.shape[0]
            out[b0:b0 + m] = lam_pow[:m, None] * s[None, :] + tri[:m, :m] @ blk
            s = out[b0 + m - 1]
        return out


def _block_maps(i: int, Phi: np.ndarray, gain: np.ndarray, S: np.ndarray) -> SensorBank:
    """The block maps of SensorBank from Φ and the gains K (L, 3, d)."""
    L, _, d = gain.shape
    c = Phi[0]                                                   # HΦ
    A = np.eye(d) - gain[..., :, None] * np.eye(d)[0]           # I − K H
    A = A @ Phi                                                  # (L, 3, d, d)
    power = np.empty((BLOCK + 1, L, 3, d, d))
    power[0] = np.eye(d)
    for m in range(1, BLOCK + 1):
        power[m] = A @ power[m - 1]
    pred_x = np.einsum('e,kLaed->kLad', c, power[:BLOCK])       # c A^k
    AK = np.einsum('mLade,Lae->mLad', power, gain)               # A^m K
    pred_z = np.zeros((BLOCK, BLOCK, L, 3))
    carry = np.zeros((BLOCK + 1, BLOCK, L, 3, d))
    for k in range(BLOCK + 1):
        for j in range(k):
            if k < BLOCK:
                pred_z[k, j] = np.einsum('d,Lad->La', c, AK[k - 1 - j])
            carry[k, j] = AK[k - 1 - j]
    z_map = np.ascontiguousarray(pred_z.transpose(3, 1, 0, 2)).reshape(3, BLOCK, BLOCK * L)
    x_map = np.ascontiguousarray(pred_x.transpose(2, 1, 3, 0))
    return SensorBank(i, gain, S, pred_x, pred_z, power, carry, np.log(S), z_map, x_map)


def _block_scores(bank: SensorBank, Zb: np.ndarray, X0: np.ndarray) -> np.ndarray:
    """The scores of full blocks Zb (nb, B, 3) from their start states X0 (nb, L, 3, d): per axis
    the predictions Σ_j c A^(k−1−j) K z_j + c A^k x (nb, B, L) as matrix products, e²/S + ln S
    summed over the axes in order (axis by axis: a few blocks' arrays stay in cache)."""
    nb, B, _ = Zb.shape
    L = bank.S.shape[0]
    acc = None
    for a in range(3):
        pred = (Zb[:, :, a] @ bank.z_map[a]).reshape(nb, B, L)
        pred += np.matmul(X0[:, :, a, :].transpose(1, 0, 2), bank.x_map[a]).transpose(1, 2, 0)
        np.subtract(Zb[:, :, a, None], pred, out=pred)                   # e
        t = pred * pred / bank.S[:, a] + bank.log_S[:, a]
        acc = t if acc is None else acc + t
    return (-0.5 * acc).reshape(nb * B, L)


def _per_axis(Zb: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """Σ_j maps[..., j, L, a, ...] z[b, j, a] for blocks Zb (nb, B, 3) and maps (K, B, L, 3[, d]) or
    (B, L, 3, d): one matrix product per axis (BLAS), shaped (nb, K, L, 3) or (nb, L, 3, d)."""
    nb, B, _ = Zb.shape
    if maps.ndim == 4 and maps.shape[0] == B and maps.shape[1] == B:      # pred_z: (k, j, L, a)
        K, _, L, _ = maps.shape
        out = np.empty((nb, K, L, 3))
        for a in range(3):
            M = maps[:, :, :, a].transpose(1, 0, 2).reshape(B, K * L)        # (j, k·L)
            out[..., a] = (Zb[:, :, a] @ M).reshape(nb, K, L)
        return out
    _, L, _, d = maps.shape                                                 # carry: (j, L, a, d)
    out = np.empty((nb, L, 3, d))
    for a in range(3):
        M = maps[:, :, a, :].reshape(B, L * d)
        out[:, :, a, :] = (Zb[:, :, a] @ M).reshape(nb, L, d)
    return out
