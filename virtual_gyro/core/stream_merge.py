"""The merge of :func:`offline.merge_samples` for a recording read piece by piece. Pure numpy.

Each piece's samples are merged in (body stamp, sensor) order with the samples a later piece can
still precede: a sample is released once every sensor has a later (or equal) body stamp, so the
released stream is the whole recording's merge, cut between epochs. The carry-over is bounded by
the stamp skew between the topics. Only inputs whose header stamps are positive and never step
back (per topic, in log order) are handled; anything else raises :class:`NeedsWholeRecord` (the
whole-record screening cuts restarts, sorts out-of-order messages and drops bad stamps).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.offline import Merged, _median, _merge


class NeedsWholeRecord(Exception):
    """The input needs the whole-record screening (the caller fuses it whole)."""


class Piece(NamedTuple):
    """One sensor's next samples (log order)."""

    stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def _empty() -> Piece:
    return Piece(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))


def as_piece(series: Any) -> Piece:
    """A series' (``stamp_ns``, ``gyro``, ``accel``) as a piece; None or empty: an empty piece."""
    if series is None or not len(series):
        return _empty()
    return Piece(series.stamp_ns, series.gyro, series.accel)


class StreamMerger:
    """Pieces of the N input series in, merged samples (:class:`offline.Merged`) out, in the order
    of the whole recording's merge. ``counts[i]``: sensor i's message count (for the rate check)."""

    def __init__(self, engine: FusionEngine, counts: Sequence[int]) -> None:
        self.engine = engine
        n = engine.n
        self.carry = [_empty() for _ in range(n)]
        self.last: list[int | None] = [None] * n          # last header stamp seen
        # the header-stamp steps of each sensor, for the rate check of offline.screen_inputs
        # (int32, clipped at 2.1 s: 4 B a message, the only state that grows with the recording)
        self.steps = [np.zeros(max(int(c) - 1, 0), np.int32) for c in counts]
        self.n_seen = [0] * n

    def push(self, pieces: Sequence[Piece]) -> Merged:
        """The samples released by the next pieces (one per sensor; may be empty)."""
        for i, p in enumerate(pieces):
            self._check(i, p)
        joined = [_join(c, p) for c, p in zip(self.carry, pieces, strict=True)]
        off = self.engine.offsets_ns
        if any(v is None for v in self.last):
            return self._hold(joined)
        cutoff = min(int(v) + int(off[i]) for i, v in enumerate(self.last))
        out, self.carry = [], []
        for i, p in enumerate(joined):
            k = int(np.searchsorted(p.stamp_ns + off[i], cutoff, side='left'))
            out.append(Piece(p.stamp_ns[:k], p.gyro[:k], p.accel[:k]))
            self.carry.append(Piece(p.stamp_ns[k:], p.gyro[k:], p.accel[k:]))
        return _merge(self.engine, out)

    def _hold(self, joined: list[Piece]) -> Merged:
        """Before every sensor has a sample, nothing is released."""
        self.carry = joined
        return _merge(self.engine, [_empty()] * self.engine.n)

    def flush(self) -> Merged:
        """The samples still held (after the last piece)."""
        out, self.carry = self.carry, [_empty() for _ in range(self.engine.n)]
        return _merge(self.engine, out)

    def _check(self, i: int, p: Piece) -> None:
        st = np.asarray(p.stamp_ns, dtype=np.int64)
        if not st.size:
            return
        name = self.engine.cal.sensors[i].name
        if int(st.min()) <= 0:
            raise NeedsWholeRecord(f'sensor {name}: zero or negative stamps')
        prev = self.last[i]
        d = np.diff(st) if prev is None else np.diff(np.r_[prev, st])
        if d.size and int(d.min()) < 0:
            raise NeedsWholeRecord(f'sensor {name}: stamps step back (out-of-order or restarted)')
        j = self.n_seen[i] - (1 if self.n_seen[i] else 0)
        if j + d.size > self.steps[i].size:
            raise NeedsWholeRecord(f'sensor {name}: more messages than the bag index says')
        self.steps[i][j:j + d.size] = np.minimum(d, np.iinfo(np.int32).max)
        self.n_seen[i] += st.size
        self.last[i] = int(st[-1])

    def rate_warnings(self) -> list[str]:
        """The rate check of :func:`offline.screen_inputs` (median step over each half), at the end."""
        out = []
        for i, s in enumerate(self.engine.cal.sensors):
            n = self.n_seen[i]
            d = self.steps[i][:max(n - 1, 0)]
            h = n // 2
            for q0, q1 in ((0, h), (h, n)):
                dd = d[q0:q1 - 1] if q1 - q0 >= 2 else d[:0]
                dd = dd[dd > 0].astype(np.int64)
                if dd.size >= 10:
                    r = 1e9 / _median(dd)
                    if abs(r / s.rate_hz - 1) > 0.1:
                        out.append(f'sensor {s.name}: rate {r:.4g} Hz in part of the input, the '
                                   f'calibration says {s.rate_hz:.4g} Hz (noise model assumes the latter)')
                        break
        return out


def _join(a: Piece, b: Piece) -> Piece:
    if not len(a):
        return Piece(np.asarray(b.stamp_ns, np.int64), np.asarray(b.gyro, float), np.asarray(b.accel, float))
    if not len(b):
        return a
    return Piece(np.r_[a.stamp_ns, b.stamp_ns], np.concatenate([a.gyro, b.gyro]),
                 np.concatenate([a.accel, b.accel]))
