"""The overlapping Allan variance and covariance of :func:`allan.allan_covariance`, accumulated
piece by piece: memory bounded by the τ grid and the piece, not by the recording.

The same sums as the batch estimate (IEEE Std 952 Annex C, second differences of the phase
θ_k = Σ_{i<k} y_i, decimated by the same power of two s for m ≥ 32). For every stride s only
the last 2·q_max(s) + 1 decimated phase values are kept between pieces (q = m/s ≤ 63), so the
state is Σ_s (2·q_max(s) + 1) × C floats plus the (T, C) sums and (T, K, K) Gram matrices.
The phase is accumulated in samples (dt = 1) and the sums are scaled by dt² at the end, so the
sample period may be known only after the last piece; the mean removed before the cumulative
sum (for precision only: it cancels in every second difference) is the first piece's.
Agreement with the batch estimate: rounding only (tested to 1e-9 relative at every τ).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from virtual_gyro.core.allan import AllanCovariance, phase_stride, second_difference_sums


class AllanAccumulator:
    """Running sums for the overlapping Allan variance of C channels at cluster sizes ``m``,
    and the Allan covariance of the first ``cross`` channels. Feed each uniform segment's rows
    in order with :meth:`add`; :meth:`end_segment` between segments; :meth:`result` at the end."""

    def __init__(self, m: np.ndarray, channels: int, cross: int = 0, threads: int | None = None) -> None:
        self.m = np.asarray(m, dtype=np.int64)
        self.c = channels
        self.kc = cross
        self.sq = np.zeros((len(self.m), channels))
        self.gram = np.zeros((len(self.m), cross, cross))
        self.count = np.zeros(len(self.m), dtype=np.int64)
        self.seg_n: list[int] = []
        self.offset: np.ndarray | None = None
        strides = [phase_stride(int(mk)) for mk in self.m]
        self._plan = [(k, s, int(mk) // s) for k, (mk, s) in enumerate(zip(self.m, strides, strict=True))]
        self._keep = {}
        for _k, s, q in self._plan:
            self._keep[s] = max(self._keep.get(s, 0), 2 * q)
        self._scratch: dict = {}
        cpus = os.cpu_count() or 1
        self.threads = min(2, cpus) if threads is None else threads
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self._start()

    def _start(self) -> None:
        self._n = 0                       # samples of the current segment so far
        self._carry = np.zeros(self.c)    # Σ (y − offset) so far (θ_n in samples)
        self._tails: dict[int, np.ndarray] = {s: np.zeros((0, self.c)) for s in self._keep}

    def add(self, rows: np.ndarray) -> None:
        """The next (k, C) rates of the current segment."""
        rows = np.asarray(rows, dtype=float)
        k = len(rows)
        if k == 0:
            return
        if self.offset is None:
            self.offset = rows.mean(axis=0)
        buf = np.empty((k + 1, self.c))
        buf[0] = self._carry
        np.subtract(rows, self.offset, out=buf[1:])
        np.cumsum(buf, axis=0, out=buf)           # θ_n … θ_{n+k}
        lo = 0 if self._n == 0 else self._n + 1   # the first new phase index
        units = {}
        for s, keep in self._keep.items():
            j0 = -(-lo // s) * s
            new = buf[j0 - self._n::s]
            u = np.concatenate([self._tails[s], new]) if len(self._tails[s]) else np.ascontiguousarray(new)
            units[s] = (u, len(new))
            self._tails[s] = u[-keep:].copy() if len(u) > keep else u
        self._carry = buf[-1].copy()
        self._n += k
        tasks = [(ki, units[s], q) for ki, s, q in self._plan]
        done = self._pool.map(self._one, tasks) if self._pool is not None and k * self.c > 200_000 \
            else map(self._one, tasks)
        for ki, n_d, acc, g in done:
            if n_d > 0:
                self.sq[ki] += acc
                self.gram[ki] += g
                self.count[ki] += n_d

    def _one(self, task: tuple) -> tuple:
        ki, (u, n_new), q = task
        k1 = len(u) - 2 * q
        k0 = max(0, len(u) - n_new - 2 * q)
        if k1 <= k0:
            return ki, 0, None, None
        acc, g = second_difference_sums(u, q, k0, k1, None, self.kc, self._scratch)
        return ki, k1 - k0, acc, g

    def end_segment(self) -> None:
        """Close the current segment (the next :meth:`add` starts a new phase)."""
        if self._n:
            self.seg_n.append(self._n)
        self._start()

    def result(self, dt: float) -> AllanCovariance:
        """The estimate for sample period ``dt`` (s), as :func:`allan.allan_covariance` returns it."""
        self.end_segment()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        keep = self.count > 0
        tau = self.m[keep] * dt
        norm = 2.0 * (self.m[keep].astype(float)) ** 2 * self.count[keep]   # the dt² cancels
        return AllanCovariance(tau=tau, m=self.m[keep], dt=dt, avar=self.sq[keep] / norm[:, None],
                               count=self.count[keep], seg_n=tuple(self.seg_n),
                               cov=self.gram[keep] / norm[:, None, None] if self.kc else None,
                               cross_idx=tuple(range(self.kc)))
