"""Kalman-filter mechanics: exact updates and the periodic steady-state fast path.

- :func:`update`: one (batch or single-sensor) measurement update (paper eqs. 9-11).
  Samples sharing a stamp may be stacked: that is the same estimate as updating them one by one.
- :class:`Periodic`: the converged gains of a repeating pattern of epochs. Once P has converged
  (:class:`ConvergenceMonitor`), the filter is linear time-invariant per period,
  x_{m+1} = A x_m + u_m, and :func:`run_periodic` evaluates it for many periods at once
  (a Hillis-Steele scan of the affine recursion, in blocks). It is an exact-to-rounding
  replacement of the time-varying filter because it is entered only when P is within
  ``tol`` (default 1e-5, relative) of its periodic fixed point; measured effect on ω: ~1e-16 rad/s,
  on the biases ~7e-11 rad/s (the slow bias modes carry the remaining P error; 1e-8 gives ~2e-14
  but stays on the exact path about 1.5x longer: 28 k instead of 18 k epochs at 16 x 400 Hz).
- Transitions: Φ = I for the paper's random-walk rate; with the angular-acceleration state each
  phase carries its Φ_j and F_j = (I - K_j H_j) Φ_j. The RTS smoother is
  :func:`virtual_gyro.core.smoother.smooth_all` (it needs the engine's records).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: state dimension up to which :func:`predict` uses the full products (measured: 6 against 9 µs at
#: d = 18, 26 against 12 µs at d = 54)
SMALL_STATE = 30


def predict(x: np.ndarray, P: np.ndarray, Phi: np.ndarray | None, Qd: np.ndarray, motion: slice
            ) -> tuple[np.ndarray, np.ndarray]:
    """Time update x⁻ = Φx, P⁻ = ΦPΦᵀ + Q_d for a Φ that is the identity but on the rows and columns
    ``motion`` (the Taylor block of ν, α, j; None: Φ = I): only those rows and columns of P change,
    O(d·k) instead of the O(d³) of the full products (below :data:`SMALL_STATE` rows the full
    products cost less; the same numbers here)."""
    return predict_state(x, Phi, motion), predict_covariance(P, Phi, Qd, motion)


def predict_state(x: np.ndarray, Phi: np.ndarray | None, motion: slice) -> np.ndarray:
    """x⁻ = Φx of :func:`predict`."""
    if Phi is None:
        return x
    if x.shape[0] <= SMALL_STATE:
        return Phi @ x
    x = x.copy()
    x[motion] = Phi[motion, motion] @ x[motion]
    return x


def predict_covariance(P: np.ndarray, Phi: np.ndarray | None, Qd: np.ndarray, motion: slice) -> np.ndarray:
    """P⁻ = ΦPΦᵀ + Q_d of :func:`predict`."""
    if Phi is None:
        return P + Qd
    if P.shape[0] <= SMALL_STATE:
        return Phi @ P @ Phi.T + Qd
    F = Phi[motion, motion]
    P = P.copy()
    P[motion, :] = F @ P[motion, :]
    P[:, motion] = P[:, motion] @ F.T
    P += Qd
    return P


def update(x: np.ndarray, P: np.ndarray, H: np.ndarray, R: np.ndarray, y: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update; returns x⁺, P⁺ = P - K·(P Hᵀ)ᵀ (symmetrized), gain K, innovation, S.

    The short form is exact for the optimal gain. P is kept symmetric, it converges and is then
    frozen (fast path), so the Joseph form's extra cost buys nothing here (see the 1e7-step test).
    """
    return update_with_inverse(x, P, H, R, y, inverse=False)[:5]


def update_with_inverse(x: np.ndarray, P: np.ndarray, H: np.ndarray, R: np.ndarray, y: np.ndarray,
                        inverse: bool = True) -> tuple[np.ndarray, ...]:
    """:func:`update`, with K solved from S (one LU solve, numpy's LAPACK; no scipy import); also
    returns S⁻¹ from the same solve when ``inverse`` (else None). Forming K = P Hᵀ · inv(S) would
    lose digits on the poorly conditioned common-mode directions (1e-12 against 1e-15 rad/s in the
    batch test); one sample's 3 × 3 S (R, the white noise, on its diagonal) is well conditioned:
    its S⁻¹ by the adjugate (:func:`inverse3`), K = P Hᵀ S⁻¹."""
    PHt = P @ H.T
    S = H @ PHt + R
    S = 0.5 * (S + S.T)
    d = PHt.shape[0]
    Sinv = inverse3(S) if inverse and S.shape[0] == 3 else None
    if Sinv is not None:
        K = PHt @ Sinv
    elif inverse:
        m = S.shape[0]
        rhs = np.empty((m, d + m))
        rhs[:, :d] = PHt.T
        rhs[:, d:] = np.eye(m)
        sol = np.linalg.solve(S, rhs)
        K = sol[:, :d].T
        Sinv = 0.5 * (sol[:, d:] + sol[:, d:].T)
    else:
        K = np.linalg.solve(S, PHt.T).T
        Sinv = None
    innov = y - H @ x
    x = x + K @ innov
    P = P - K @ PHt.T
    return x, 0.5 * (P + P.T), K, innov, S, Sinv


def inverse3(S: np.ndarray) -> np.ndarray | None:
    """The inverse of a symmetric 3 × 3 matrix by its adjugate (cofactors over the determinant), in
    floats; None unless it is positive definite and finite (the caller then solves)."""
    (a, b, c), (_, e, f), (_, _, i) = S.tolist()
    A, B, C = e * i - f * f, c * f - b * i, b * f - c * e
    det = a * A + b * B + c * C
    D, E, F = a * i - c * c, b * c - a * f, a * e - b * b
    if not (a > 0.0 and F > 0.0 and det > 0.0 and math.isfinite(det)):     # (leading minors)
        return None
    return np.array([[A, B, C], [B, D, E], [C, E, F]]) / det


def inverse_blocks(S: np.ndarray, sz: int) -> np.ndarray:
    """The inverses of the ``sz`` diagonal 3 × 3 blocks of a stacked update's S: (sz, 3, 3)."""
    ar = np.arange(sz)
    return np.linalg.inv(S.reshape(sz, 3, sz, 3)[ar, :, ar, :])


@dataclass
class Periodic:
    """Frozen gains of one period of p epochs (phase j: gain K_j, F_j = I - K_j H_j, P⁺_j, ...)."""

    keys: list[tuple[int, int]]     # (Δt ns, sensor mask) per phase
    masks: list[tuple[int, ...]]    # sensors of each phase, in update order
    K: list[np.ndarray]
    F: list[np.ndarray]
    H: list[np.ndarray]
    S_inv_blocks: list[np.ndarray]  # per phase (s_j, 3, 3): inverse of each sensor's S block
    P_post: list[np.ndarray]
    Phi: list[np.ndarray | None] | None = None   # transition before each phase (None: Φ = I)

    @property
    def p(self) -> int:
        return len(self.keys)

    def period_matrix(self) -> np.ndarray:
        A = np.eye(self.F[0].shape[0])
        for F in self.F:
            A = F @ A
        return A


def affine_scan(A: np.ndarray, u: np.ndarray, x0: np.ndarray, block: int = 4096) -> np.ndarray:
    """x_{m+1} = A x_m + u_m for m = 0..M-1; returns x_1..x_M (M, d). Blocked Hillis-Steele scan."""
    M, d = u.shape
    out = np.empty((M, d))
    powers = [A]
    while (1 << len(powers)) < min(block, M):
        powers.append(powers[-1] @ powers[-1])
    x = np.asarray(x0, dtype=float)
    for s0 in range(0, M, block):
        v = u[s0:s0 + block].copy()
        v[0] += A @ x
        s, k = 1, 0
        while s < v.shape[0]:
            v[s:] = v[s:] + v[:-s] @ powers[k].T
            s *= 2
            k += 1
        out[s0:s0 + v.shape[0]] = v
        x = v[-1]
    return out


def run_periodic(per: Periodic, x0: np.ndarray, phase0: int, gyro: np.ndarray, starts: np.ndarray,
                 n_sensors: int, white: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the frozen periodic filter over E = len(starts) epochs starting at ``phase0``.

    Epoch e's samples are rows ``starts[e] : starts[e] + s_e`` of ``gyro`` (sensor frame, calibrated
    bias removed, in the phase's sensor order). Returns the posterior states (E, d) and, per sensor,
    the sum and count of the normalized innovation squared (NIS). ``white`` (E, N, 3), if given,
    receives each sample's whitened innovation νL (S⁻¹ = LLᵀ; core/consistency.py).
    """
    E = starts.shape[0]
    p = per.p
    d = x0.shape[0]
    X = np.empty((E, d))
    nis_sum = np.zeros(n_sensors)
    nis_cnt = np.zeros(n_sensors, dtype=np.int64)
    sizes = [len(m) for m in per.masks]

    Phis = per.Phi or [None] * p
    Ls = [np.linalg.cholesky(b) for b in per.S_inv_blocks] if white is not None else None

    def one(e: int, x: np.ndarray) -> np.ndarray:
        j = (phase0 + e) % p
        y = gyro[starts[e]:starts[e] + sizes[j]].reshape(-1)
        if Phis[j] is not None:
            x = Phis[j] @ x
        nu = y - per.H[j] @ x
        x = x + per.K[j] @ nu
        v = nu.reshape(-1, 3)
        np.add.at(nis_sum, list(per.masks[j]), np.einsum('ka,kab,kb->k', v, per.S_inv_blocks[j], v))
        nis_cnt[list(per.masks[j])] += 1
        if Ls is not None:
            white[e, list(per.masks[j])] = np.einsum('ka,kab->kb', v, Ls[j])
        X[e] = x
        return x

    x = np.asarray(x0, dtype=float)
    e = 0
    while e < E and (phase0 + e) % p != 0:
        x = one(e, x)
        e += 1
    n_per = (E - e) // p
    if n_per >= 2:
        rows = sum(sizes)
        block = gyro[starts[e]:starts[e] + n_per * rows].reshape(n_per, rows * 3)
        offs = np.concatenate([[0], np.cumsum(sizes)]) * 3
        Y = [block[:, offs[j]:offs[j + 1]] for j in range(p)]
        u = np.zeros((n_per, d))
        for j in range(p):
            u = u @ per.F[j].T + Y[j] @ per.K[j].T
        ends = affine_scan(per.period_matrix(), u, x)
        Xs = np.vstack([x[None, :], ends[:-1]])
        for j in range(p):
            if Phis[j] is not None:
                Xs = Xs @ Phis[j].T
            nu = Y[j] - Xs @ per.H[j].T
            Xs = Xs + nu @ per.K[j].T
            X[e + j:e + n_per * p:p] = Xs
            # NIS per sensor: v S⁻¹ vᵀ = ‖v L‖² with S⁻¹ = L Lᵀ (Cholesky), batched per sensor
            v = nu.reshape(n_per, sizes[j], 3).transpose(1, 0, 2)            # (s, n_per, 3)
            L = np.linalg.cholesky(per.S_inv_blocks[j])                      # (s, 3, 3)
            w = np.matmul(v, L)
            nis_sum[list(per.masks[j])] += np.einsum('kma,kma->k', w, w)
            nis_cnt[list(per.masks[j])] += n_per
            if white is not None:
                white[e + j:e + n_per * p:p, list(per.masks[j])] = w.transpose(1, 0, 2)
        x = X[e + n_per * p - 1]
        e += n_per * p
    while e < E:
        x = one(e, x)
        e += 1
    return X, nis_sum, nis_cnt


class ConvergenceMonitor:
    """Decides, causally and deterministically, when P has reached its periodic fixed point.

    It tracks the keys (Δt ns, sensor mask) of the epochs; when the last 4p + 8 keys repeat with the
    smallest period p ≤ ``max_period``, it compares P at phase-aligned snapshots C periods apart,
    with C ≈ the slowest closed-loop time constant, and bounds the distance to the fixed point by
    the contraction ρ = λ_max(A)^{2C}: dist ≤ 10·δ·ρ/(1-ρ). It fires when dist < ``tol``.
    """

    def __init__(self, max_period: int = 64, tol: float = 1e-5, history: int = 1024) -> None:
        self.max_period = max_period
        self.tol = tol
        self.history = history
        self.reset()

    def reset(self) -> None:
        self.keys: list[tuple[int, int]] = []
        # the last max_period epochs (sensors, K, H, S_inv_blocks, P_post, Φ or None): a period is at
        # most that long, and each item holds several (3N)² matrices (≈ 70 kB at N = 16)
        self.recent: list[tuple] = []
        self.p = 0
        self.streak = 0
        self.snap: np.ndarray | None = None
        self.snap_streak = 0
        self.interval = 0
        self.seen: dict[tuple[int, int], int] = {}
        self.count = 0

    def _find_period(self) -> int:
        """The smallest p ≤ max_period for which the recent keys repeat with period p (checked
        over up to two periods: a key may occur more than once within one period), else 0.

        A key index gives a cheap reject when the key has not occurred recently (jittered stamps).
        """
        key, n = self.keys[-1], self.count
        last = self.seen.get(key)
        self.seen[key] = n
        if len(self.seen) > 4 * self.history:     # jittered stamps: every key is new
            self.seen = {key: n}
        if last is None or n - last > self.max_period:
            return 0
        k = self.keys
        for p in range(n - last, min(self.max_period, len(k) - 1) + 1):
            m = min(len(k) - p, 2 * p)
            if k[-1 - p] == key and k[len(k) - m:] == k[len(k) - m - p:len(k) - p]:
                return p
        return 0

    def push(self, key: tuple[int, int], item: tuple, P: np.ndarray) -> Periodic | None:
        """Record one exact epoch; returns the frozen :class:`Periodic` when converged."""
        self.keys.append(key)
        self.recent.append(item)
        self.count += 1
        if len(self.keys) > self.history:
            del self.keys[: len(self.keys) - self.history]
        if len(self.recent) > self.max_period:
            del self.recent[: len(self.recent) - self.max_period]
        if self.p and len(self.keys) > self.p and key == self.keys[-1 - self.p]:
            self.streak += 1
            self.seen[key] = self.count
        else:
            self.p = self._find_period()
            self.streak = 0
            self.snap = None
            return None
        p = self.p
        if self.streak < 4 * p + 8 or self.streak % p:
            return None
        if self.snap is None or self.streak - self.snap_streak < self.interval:
            if self.snap is None:
                self.snap, self.snap_streak = P.copy(), self.streak
                self.interval = self._interval()
            return None
        scale = np.sqrt(np.outer(np.diag(P), np.diag(P))) + 1e-300
        delta = float(np.max(np.abs(P - self.snap) / scale))
        lam = self._radius()
        rho = lam ** (2 * (self.streak - self.snap_streak) // p)
        dist = 10.0 * delta * rho / max(1.0 - rho, 1e-300)
        self.snap, self.snap_streak = P.copy(), self.streak
        self.interval = self._interval(lam)
        if dist < self.tol and rho < 0.9:
            items = self.recent[-p:]
            return Periodic(keys=list(self.keys[-p:]), masks=[it[0] for it in items],
                            K=[it[1] for it in items], F=self._F(items),
                            H=[it[2] for it in items], S_inv_blocks=[it[3] for it in items],
                            P_post=[it[4] for it in items], Phi=[it[5] for it in items])
        return None

    @staticmethod
    def _F(items: list[tuple]) -> list[np.ndarray]:
        """Per epoch F = (I - K H) Φ: x⁺ = F x⁺_prev + K y."""
        out = []
        for it in items:
            F = np.eye(it[1].shape[0]) - it[1] @ it[2]
            out.append(F if it[5] is None else F @ it[5])
        return out

    def _radius(self) -> float:
        """Spectral radius of the period's closed-loop transition A = Π (I - K_j H_j)."""
        A = None
        for F in self._F(self.recent[-self.p:]):
            A = F if A is None else F @ A
        return float(np.max(np.abs(np.linalg.eigvals(A))))

    def _interval(self, lam: float | None = None) -> int:
        """Snapshot spacing in epochs: about one slowest time constant (ρ ≈ e⁻²), at least 8p."""
        lam = self._radius() if lam is None else lam
        periods = int(min(1e6, np.ceil(1.0 / max(1.0 - lam, 1e-7))))
        return self.p * max(8, periods)
