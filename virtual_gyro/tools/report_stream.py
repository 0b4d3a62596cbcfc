"""fuse_bag's table statistics (:func:`fusion_report.series_stats`) accumulated piece by piece.

Memory is bounded by the τ grid and the pieces, not by the recording: the overlapping Allan
variance through :class:`~virtual_gyro.core.allan_stream.AllanAccumulator` (the table's τ only: no
plotted curve), the bias stability from the window means combined batch by batch (Chan et al.'s
pairwise update of the mean and the sum of squared deviations), the RMS / max error from running
sums. Agreement with the whole-record statistics: rounding only. The errors against /truth/imu are
taken once the truth covers a sample (the truth's samples are held only back to the oldest
sample still waiting, so the interpolation is the whole record's).
"""

from __future__ import annotations

import math

import numpy as np

from virtual_gyro.core.allan_stream import AllanAccumulator
from virtual_gyro.core.units import from_si
from virtual_gyro.tools.fusion_report import ADEV_TAUS, BIAS_WINDOWS, SeriesStats


def _col_sums(y: np.ndarray) -> np.ndarray:
    """Sums over the rows of (n, 3) or the middle axis of (m, n, 3): einsum's loop, a fourth of the
    time of numpy's reduction of a short last axis (the same sums to rounding)."""
    return np.einsum('ij->j', y) if y.ndim == 2 else np.einsum('ijk->ik', y)


class _WindowMeans:
    """The std (ddof 1) of the means of consecutive windows of ``k`` rows, as
    :func:`allan.bias_stability` computes it for one segment."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.rest = np.zeros((0, 3))
        self.n = 0
        self.mean = np.zeros(3)
        self.m2 = np.zeros(3)

    def add(self, y: np.ndarray) -> None:
        if self.rest.shape[0]:
            y = np.concatenate([self.rest, y])
        nw = y.shape[0] // self.k
        self.rest = y[nw * self.k:].copy()
        if not nw:
            return
        w = y[:nw] if self.k == 1 else _col_sums(y[:nw * self.k].reshape(nw, self.k, 3)) / self.k
        mb = _col_sums(w) / nw
        d = w - mb
        m2b = np.einsum('ij,ij->j', d, d)
        n = self.n + nw
        delta = mb - self.mean
        self.m2 = self.m2 + m2b + delta ** 2 * (self.n * nw / n)
        self.mean = self.mean + delta * (nw / n)
        self.n = n

    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / (self.n - 1)) if self.n >= 2 else np.full(3, np.nan)


class RowAccumulator:
    """One table row: a (K, 3) rate series (rad/s, step ``dt``) given piece by piece; with
    ``error`` the series is the error against the truth (and the RMS / max error are kept)."""

    def __init__(self, name: str, dt: float, error: bool) -> None:
        self.name, self.dt, self.error = name, dt, error
        self.table_m = {t: int(round(t / dt)) for t in ADEV_TAUS}
        self.ms = np.unique([m for m in self.table_m.values() if m >= 1]).astype(np.int64)
        self.allan = AllanAccumulator(self.ms, 3, threads=1) if self.ms.size else None
        self.windows = {w: _WindowMeans(max(1, int(round(w / dt)))) for w in BIAS_WINDOWS}
        self.count = 0
        self.sq = np.zeros(3)
        self.max_abs = 0.0

    def add(self, y: np.ndarray) -> None:
        y = np.asarray(y, dtype=float).reshape(-1, 3)
        if not y.shape[0]:
            return
        self.count += y.shape[0]
        if self.allan is not None:
            self.allan.add(y)
        for acc in self.windows.values():
            acc.add(y)
        if self.error:
            self.sq += np.einsum('ij,ij->j', y, y)
            self.max_abs = max(self.max_abs, float(np.abs(y).max()))

    def stats(self) -> SeriesStats:
        """The row as :func:`fusion_report.series_stats` gives it (``curve`` False)."""
        st = SeriesStats(name=self.name, dt=self.dt)
        M = self.count
        ok = {m for m in self.table_m.values() if m >= 1 and M >= 4 * m}
        if M >= 8 and ok and self.allan is not None:
            res = self.allan.result(self.dt)
            sig = dict(zip(res.m.tolist(), res.adev.mean(axis=1).tolist(), strict=True))
            st.adev = {t: float(from_si(sig[m], 'deg_per_h')) if m in ok and m in sig else math.nan
                       for t, m in self.table_m.items()}
        else:
            st.adev = {t: math.nan for t in ADEV_TAUS}
        for w, acc in self.windows.items():
            st.bias_stability[w] = float(from_si(np.nanmean(acc.std()), 'deg_per_h')) \
                if M >= 2 * max(1, round(w / self.dt)) else math.nan
        if self.error and M:
            st.rms_error = float(from_si(np.sqrt(self.sq / M).mean(), 'deg_per_h'))
            st.max_error = float(from_si(self.max_abs, 'deg_per_h'))
        return st


class TruthTrack:
    """The /truth/imu samples read so far (back to the oldest query still to come), linearly
    interpolated as :func:`report_rows.interp_truth` does over the whole topic."""

    def __init__(self) -> None:
        self.t0: int | None = None
        self.stamp = np.zeros(0, np.int64)
        self.gyro = np.zeros((0, 3))
        self.done = False

    def extend(self, stamp: np.ndarray, gyro: np.ndarray) -> bool:
        """Append; False if the stamps step back (not handled piece by piece)."""
        st = np.asarray(stamp, dtype=np.int64)
        if not st.size:
            return True
        if self.t0 is None:
            self.t0 = int(st[0])
        both = np.r_[self.stamp[-1:], st]
        if (np.diff(both) <= 0).any():
            return False
        self.stamp = np.r_[self.stamp, st]
        self.gyro = np.concatenate([self.gyro, np.asarray(gyro, dtype=float)])
        return True

    def covered(self, q: np.ndarray) -> int:
        """How many leading (sorted) queries the samples so far interpolate as the whole topic would."""
        if self.done:
            return int(q.size)
        if not self.stamp.size:
            return 0
        return int(np.searchsorted(q, self.stamp[-1], side='right'))

    def at(self, q: np.ndarray) -> np.ndarray:
        t = (self.stamp - self.t0).astype(float)
        x = (np.asarray(q, dtype=np.int64) - self.t0).astype(float)
        return np.stack([np.interp(x, t, self.gyro[:, a]) for a in range(3)], axis=1)

    def trim(self, floor_ns: int) -> None:
        """Drop the samples no query at or after ``floor_ns`` needs."""
        k = max(int(np.searchsorted(self.stamp, floor_ns, side='right')) - 1, 0)
        if k:
            self.stamp, self.gyro = self.stamp[k:], self.gyro[k:]


class ErrorFeed:
    """A row's queries (stamps, rates) waiting until the truth covers them."""

    def __init__(self, row: RowAccumulator) -> None:
        self.row = row
        self.stamp = np.zeros(0, np.int64)
        self.y = np.zeros((0, 3))
        self.cov_diag: np.ndarray | None = None   # fused: the published σ² per axis (3σ coverage)
        self.beyond = 0
        self.cells = 0
        self.last: int | None = None

    def push(self, stamp: np.ndarray, y: np.ndarray, truth: TruthTrack,
             cov_diag: np.ndarray | None = None) -> None:
        self.stamp = np.r_[self.stamp, np.asarray(stamp, np.int64)]
        if self.stamp.size:
            self.last = int(self.stamp[-1])
        self.y = np.concatenate([self.y, y])
        if cov_diag is not None:
            self.cov_diag = cov_diag if self.cov_diag is None else np.concatenate([self.cov_diag, cov_diag])
        k = truth.covered(self.stamp)
        if not k:
            return
        err = self.y[:k] - truth.at(self.stamp[:k])
        self.row.add(err)
        if self.cov_diag is not None:
            self.beyond += int(np.count_nonzero(np.abs(err) > 3 * np.sqrt(self.cov_diag[:k])))
            self.cells += err.size
            self.cov_diag = self.cov_diag[k:]
        self.stamp, self.y = self.stamp[k:], self.y[k:]

    def oldest(self) -> int | None:
        """The oldest stamp a query may still have (None: no query yet)."""
        return int(self.stamp[0]) if self.stamp.size else self.last

    def coverage(self) -> float:
        return self.beyond / self.cells if self.cells else math.nan
