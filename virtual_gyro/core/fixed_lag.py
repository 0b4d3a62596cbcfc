"""Fixed-lag smoothing for ``output_delay_s``: the estimate at t − d from every sample up to t. Pure numpy.

The engine keeps its last epochs' posteriors (stamp, bandwidth level, x, P) over the delay and a
little more. For an output time t it runs the Rauch-Tung-Striebel backward pass (the smoother's
equations, :mod:`virtual_gyro.core.smoother`) from the last epoch at or before t back to the epoch
before τ = t − d, and evaluates the smoothed state at τ with the smoother's formula for a time
between two epochs. The accelerometer output at τ is the weighted mean of each sensor's latest
accelerometer sample at or before τ, as for the undelayed output.

Cost: one backward step per epoch in the delay per output (≈ d × the summed sample rate when
batched epochs are off), each a few dim² products.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from virtual_gyro.core.engine import FusionEngine


class LagEpoch(NamedTuple):
    """One epoch's posterior."""

    stamp: int
    level: int
    x: np.ndarray
    P: np.ndarray


class Smoothed(NamedTuple):
    """The smoothed estimates at the delayed times."""

    omega: np.ndarray        # (K, 3)
    omega_cov: np.ndarray    # (K, 3, 3) out block of ν
    x: np.ndarray            # (K, dim) full state (for the biases)
    accel_latest: np.ndarray  # (K, N, 3) each sensor's latest accelerometer sample at or before τ
    accel_have: np.ndarray   # (K, N) bool
    level: np.ndarray        # (K,) the bandwidth level at each τ's epoch


class FixedLag:
    """The epochs and accelerometer samples of the last ``delay_ns`` (and one epoch before)."""

    def __init__(self, delay_ns: int, n: int) -> None:
        self.delay_ns = int(delay_ns)
        self.n = n
        self.reset()

    def reset(self) -> None:
        self.epochs: deque[LagEpoch] = deque()
        self.acc: deque[tuple[int, int, np.ndarray]] = deque()     # (stamp, sensor, accel body)
        self.acc_floor = np.zeros((self.n, 3))
        self.acc_floor_seen = np.zeros(self.n, dtype=bool)

    def push(self, stamps: np.ndarray, levels: np.ndarray, X: np.ndarray, Ps: list[np.ndarray],
             sensor: np.ndarray, body: np.ndarray, acc_body: np.ndarray) -> None:
        """Add a call's epochs (posteriors) and its accepted samples' accelerations."""
        for k in range(stamps.size):
            self.epochs.append(LagEpoch(int(stamps[k]), int(levels[k]), X[k], Ps[k]))
        for k in range(sensor.size):
            self.acc.append((int(body[k]), int(sensor[k]), acc_body[k]))

    def prune(self, t_min: int) -> None:
        """Drop what no output at or after τ = t_min needs (keeping one epoch at or before it)."""
        while len(self.epochs) > 1 and self.epochs[1].stamp <= t_min:
            self.epochs.popleft()
        while self.acc and self.acc[0][0] <= t_min and len(self.acc) > 1:
            # keep each sensor's latest sample at or before t_min as the floor
            st, i, a = self.acc.popleft()
            self.acc_floor[i] = a
            self.acc_floor_seen[i] = True

    def estimate(self, eng: FusionEngine, taus: np.ndarray, ends: np.ndarray) -> Smoothed:
        """The smoothed ν at each τ from the epochs up to the matching end time t."""
        from virtual_gyro.core.smoother import backward_pass, between_epochs
        m = eng.model
        K = taus.size
        epochs = list(self.epochs)
        stamps = np.array([e.stamp for e in epochs], dtype=np.int64)
        levels = np.array([e.level for e in epochs], dtype=np.int64)
        omega = np.empty((K, 3))
        cov = np.empty((K, 3, 3))
        xs = np.empty((K, m.dim))
        lvl = np.empty(K, np.int64)
        for k in range(K):
            j0 = max(int(np.searchsorted(stamps, taus[k], side='right')) - 1, 0)
            j1 = int(np.searchsorted(stamps, ends[k], side='right'))
            ep = epochs[j0:j1]
            X = np.array([e.x for e in ep])
            Ps = [e.P for e in ep]
            Xs, Pss = backward_pass(eng, stamps[j0:j1], levels[j0:j1], X, Ps)
            if len(ep) == 1 or taus[k] <= stamps[j0]:      # no later epoch: the filter's prediction
                dt = np.array([(taus[k] - stamps[j0]) * 1e-9])
                w, c = eng.extrapolate(Xs[:1], Pss[:1], dt, eng.drive_at(levels[j0:j0 + 1]))
            else:
                w, c = between_epochs(eng, taus[k:k + 1], np.zeros(1, np.int64), stamps[j0:j1],
                                      levels[j0:j1], X, Ps, Xs, Pss)
            omega[k], cov[k], xs[k], lvl[k] = w[0], c[0], Xs[0], levels[j0]
        lat, have = self._accel_at(taus)
        return Smoothed(omega, cov, xs, lat, have, lvl)

    def _accel_at(self, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        K = taus.size
        lat = np.broadcast_to(self.acc_floor, (K, self.n, 3)).copy()
        have = np.broadcast_to(self.acc_floor_seen, (K, self.n)).copy()
        if self.acc:
            st = np.array([a[0] for a in self.acc], dtype=np.int64)
            sn = np.array([a[1] for a in self.acc], dtype=np.int64)
            av = np.array([a[2] for a in self.acc])
            for i in range(self.n):
                sel = np.flatnonzero(sn == i)
                if not sel.size:
                    continue
                k = np.searchsorted(st[sel], taus, side='right') - 1
                ok = k >= 0
                lat[ok, i] = av[sel[k[ok]]]
                have[ok, i] = True
        return lat, have
