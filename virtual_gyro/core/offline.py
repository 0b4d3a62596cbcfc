"""Offline fusion of whole records: merge, input screening, the chunked driver. Pure numpy.

- :func:`merge_samples`: N series into one (body stamp, sensor)-sorted stream for
  :meth:`~virtual_gyro.core.engine.FusionEngine.process`.
- :func:`screen_inputs`: bad stamps, restarts, out-of-order messages and rate mismatches, counted
  in ``engine.input_counts``.
- :func:`fuse_all`: the whole record in chunks cut between epochs; on a long record, with the fault
  screening one chunk ahead in a forked child (:mod:`~virtual_gyro.core.screen_ahead`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.detector_protocol import Screener
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.restarts import restart_rows

#: fewest samples for which :func:`fuse_all`'s ``screen_ahead`` forks (below, a fork costs more)
SCREEN_AHEAD_MIN_SAMPLES = 200_000
#: epochs per chunk when screening ahead: the filter waits for the child's first chunk only
SCREEN_AHEAD_CHUNK_EPOCHS = 20_000


class Merged(NamedTuple):
    """The samples of all sensors in (body stamp, sensor) order."""

    sensor: np.ndarray               # (M,) int64
    stamp_ns: np.ndarray             # (M,) header stamps
    gyro: np.ndarray                 # (M, 3)
    accel: np.ndarray                # (M, 3)
    body: np.ndarray                 # (M,) body stamps
    epoch_starts: np.ndarray | None  # the index of every epoch's first sample, when known


def merge_samples(engine: FusionEngine, series: Sequence) -> tuple[np.ndarray, ...]:
    """Concatenate N ImuSeries (sensor i = series[i]) and sort by (body stamp, sensor).

    Returns (sensor, header stamp, gyro, accel, body stamp), ready for :meth:`FusionEngine.process`.
    Duplicate (body stamp, sensor) samples are kept once (the first in log order).
    """
    return tuple(_merge(engine, series))[:5]


def _merge(engine: FusionEngine, series: Sequence) -> Merged:
    """:func:`merge_samples` plus the sample index of every epoch start when known (else None).

    Inputs stamped in lock step (the same strictly increasing body stamps on every sensor, as a
    synchronously sampled array gives) are interleaved without a sort; anything else takes the
    sort by (body stamp, sensor) below. Both give the same arrays.
    """
    n = engine.n
    if len(series) != n:
        raise ValueError(f'expected {n} series, got {len(series)}')
    sts = [np.asarray(x.stamp_ns, dtype=np.int64) for x in series]
    bodies = [st + engine.offsets_ns[i] for i, st in enumerate(sts)]   # = engine.body_stamp
    sync = _lockstep(bodies)
    if sync:
        L = bodies[0].size
        s = np.tile(np.arange(n, dtype=np.int64), L)
        st = np.stack(sts, axis=1).reshape(-1)
        g, a = _interleave([x.gyro for x in series]), _interleave([x.accel for x in series])
        body = np.repeat(bodies[0], n)
        return Merged(s, st, g, a, body, np.arange(0, L * n, n))
    s = np.concatenate([np.full(len(x), i, dtype=np.int64) for i, x in enumerate(series)])
    st = np.concatenate(sts)
    body = np.concatenate(bodies)
    if body.size and n < 64 and int(body.max()) - int(body.min()) < (1 << 56):
        key = body - body.min()
        key <<= 6
        key |= s
        o = np.argsort(key, kind='stable')   # each series is mostly sorted: timsort merges the runs
        del key
    else:
        o = np.lexsort((s, body))
    g = np.concatenate([x.gyro for x in series])
    a = np.concatenate([x.accel for x in series])
    s, st, body = s[o], st[o], body[o]
    g, a = np.take(g, o, axis=0), np.take(a, o, axis=0)
    if s.size > 1:
        dup = np.zeros(s.size, dtype=bool)
        dup[1:] = (body[1:] == body[:-1]) & (s[1:] == s[:-1])
        if dup.any():
            for i in np.unique(s[dup]):
                engine.input_counts[int(i)]['duplicates'] += int(np.sum(s[dup] == i))
            keep = ~dup
            s, st, g, a, body = s[keep], st[keep], g[keep], a[keep], body[keep]
    return Merged(s, st, g, a, body, None)


def _interleave(rows: Sequence[np.ndarray]) -> np.ndarray:
    """Row k of every array, in turn: ``np.stack(rows, axis=1).reshape(-1, C)``, copying whole rows."""
    v = [np.asarray(r) for r in rows]
    dt = np.result_type(*v)
    c = v[0].shape[1]
    if all(r.dtype == dt and r.ndim == 2 and r.shape[1] == c and r.flags.c_contiguous for r in v):
        row = np.dtype([('r', dt, (c,))])      # one item per row: a row is copied as one block
        return np.stack([r.view(row).reshape(-1) for r in v], axis=1).view(dt).reshape(-1, c)
    out = np.empty((v[0].shape[0], len(v), c), dtype=dt)
    for i, r in enumerate(v):
        out[:, i] = r
    return out.reshape(-1, c)


def _lockstep(bodies: Sequence[np.ndarray]) -> bool:
    """True if every sensor has the same strictly increasing body stamps (and there are some)."""
    b0 = bodies[0]
    if b0.size == 0 or any(b.size != b0.size for b in bodies):
        return False
    if not (b0[1:] > b0[:-1]).all():
        return False
    return all(np.array_equal(b, b0) for b in bodies[1:])


@dataclass
class _Part:
    """A slice of one input series (stamps, gyro, accel) for :func:`fuse_all`."""

    stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def screen_inputs(engine: FusionEngine, series: Sequence) -> list[list[_Part]]:
    """Offline input checks, in log order, counted in ``engine.input_counts`` per sensor:

    - zero or negative stamps: dropped ('bad_stamps');
    - a stamp more than ``reset_on_backwards_s`` before the previous one (a restarted bag or sim
      time): the series is cut there into segments; segment k of every series is fused after
      segment k-1, and the engine resets with a warning ('restarts');
    - smaller backwards steps (out-of-order messages): sorted ('out_of_order');
    - a rate that differs from the calibration's by > 10 % (median over a segment's first or
      second half): a warning (the measurement noise assumes the calibrated rate).
    Returns the segments of each series.
    """
    thr = int(round(engine.params.reset_on_backwards_s * 1e9))
    segs: list[list[_Part]] = []
    for i, x in enumerate(series):
        st = np.asarray(x.stamp_ns, dtype=np.int64)
        g, a = np.asarray(x.gyro, float), np.asarray(x.accel, float)
        good = st > 0
        c = engine.input_counts[i]
        bad = st.size - int(np.count_nonzero(good))
        c['bad_stamps'] += bad
        if bad:
            st, g, a = st[good], g[good], a[good]
        d = np.diff(st)
        back = d < 0
        if back.any():
            cut = np.flatnonzero(d < -thr) + 1
            c['restarts'] += int(cut.size)
            c['out_of_order'] += int(np.count_nonzero(back & (d >= -thr)))
        else:
            cut = np.zeros(0, np.int64)
        bounds = np.r_[0, cut, st.size]
        parts = [_Part(st[b0:b1], g[b0:b1], a[b0:b1]) for b0, b1 in zip(bounds[:-1], bounds[1:], strict=True)]
        segs.append(parts)
        rate = engine.cal.sensors[i].rate_hz
        name = engine.cal.sensors[i].name
        for b0, b1, p in zip(bounds[:-1].tolist(), bounds[1:].tolist(), parts, strict=True):
            h = len(p) // 2
            for q0, q1 in ((b0, b0 + h), (b0 + h, b1)):
                dd = _sorted_steps(st, d, back, q0, q1)
                dd = dd[dd > 0]
                if dd.size >= 10:
                    r = 1e9 / _median(dd)
                    if abs(r / rate - 1) > 0.1:
                        engine.warn(f'sensor {name}: rate {r:.4g} Hz in part of the input, the '
                                    f'calibration says {rate:.4g} Hz (noise model assumes the latter)')
                        break
    return segs


def _sorted_steps(st: np.ndarray, d: np.ndarray, back: np.ndarray, q0: int, q1: int) -> np.ndarray:
    """``np.diff(np.sort(st[q0:q1]))``; the steps ``d = np.diff(st)`` as they are if that part is sorted."""
    if q1 - q0 < 2:
        return d[:0]
    if not back[q0:q1 - 1].any():
        return d[q0:q1 - 1]
    return np.diff(np.sort(st[q0:q1]))


def _median(v: np.ndarray) -> float:
    """``float(np.median(v))`` (a constant ``v``, the usual steady rate, without the partition)."""
    lo, hi = v.min(), v.max()
    if lo == hi:
        return float(np.median(v[:1]))
    return float(np.median(v))


def fuse_all(engine: FusionEngine, series: Sequence, chunk_epochs: int = 200_000,
             progress: Callable[[int, int], None] | None = None, screen_ahead: bool = False) -> EstimateBatch:
    """Offline: feed all samples in order, in chunks cut between epochs; ``progress(done, total)``.

    The inputs are screened first (:func:`screen_inputs`): a restarted series is fused segment
    by segment (the engine resets at each restart; the output's stamps then jump back too).

    ``screen_ahead``: on a long record, the fault screening runs one chunk ahead in a forked
    child (:mod:`~virtual_gyro.core.screen_ahead`), with the same decisions and end state."""
    segs = screen_inputs(engine, series)
    k = max(len(p) for p in segs) if segs else 0
    if k > 1:
        outs = [_fuse_sorted(engine, [p[j] if j < len(p) else _Part(np.zeros(0, np.int64), np.zeros((0, 3)),
                                                                     np.zeros((0, 3))) for p in segs],
                             chunk_epochs, progress) for j in range(k)]
        return EstimateBatch.concat(outs)
    return _fuse_sorted(engine, [p[0] for p in segs], chunk_epochs, progress, screen_ahead)


def _fuse_sorted(engine: FusionEngine, series: Sequence, chunk_epochs: int, progress,
                 screen_ahead: bool = False) -> EstimateBatch:
    mg = _merge(engine, series)
    M = mg.sensor.size
    if M == 0:
        return EstimateBatch.empty(engine.n)
    ahead = screen_ahead and engine.faults.cfg.enabled and M >= SCREEN_AHEAD_MIN_SAMPLES
    if ahead:
        chunk_epochs = min(chunk_epochs, SCREEN_AHEAD_CHUNK_EPOCHS)
    cuts = np.flatnonzero(np.diff(mg.body) != 0) + 1 if mg.epoch_starts is None else mg.epoch_starts[1:]
    gaps = restart_rows(mg.sensor, mg.body, engine.last_stamp)     # a restart starts a call
    gap_starts = np.searchsorted(mg.body, mg.body[gaps], side='left')
    bounds = np.r_[0, cuts[chunk_epochs - 1::chunk_epochs], gap_starts, M]
    bounds = np.unique(bounds)
    if ahead:
        return _fuse_screened_ahead(engine, mg, bounds, progress)
    return EstimateBatch.concat(list(_fuse_chunks(engine, mg, bounds, progress)))


def _fuse_chunks(engine: FusionEngine, mg: Merged, bounds: np.ndarray, progress,
                 screener: Screener | None = None) -> Iterator[EstimateBatch]:
    """The estimates of the chunks ``[bounds[k], bounds[k + 1])``, one chunk at a time."""
    M = mg.sensor.size
    for i, j in zip(bounds[:-1], bounds[1:], strict=True):
        yield engine.process(mg.sensor[i:j], mg.stamp_ns[i:j], mg.gyro[i:j], mg.accel[i:j], screener=screener)
        if progress is not None:
            progress(int(j), int(M))


def _fuse_screened_ahead(engine: FusionEngine, mg: Merged, bounds: np.ndarray, progress) -> EstimateBatch:
    """:func:`_fuse_chunks` on the decisions of a forked child that screens one chunk ahead, its
    detector's end state then taken over. If the child fails, the engine's detector catches up
    on the chunks filtered so far and the rest is fused in one process: the same numbers."""
    from virtual_gyro.core import screen_ahead as sa
    since = engine.order_state()
    parts: list[EstimateBatch] = []
    remote = None
    try:
        remote = sa.start(engine, mg.sensor, mg.gyro, mg.accel, mg.body, bounds)
        for part in _fuse_chunks(engine, mg, bounds, progress, screener=remote):
            parts.append(part)       # one by one: on a failure, ``parts`` holds the chunks filtered
        engine.faults.import_state(remote.final_state())
        return EstimateBatch.concat(parts)
    except sa.ScreenAheadFailed as e:
        engine.warn(f'{e}; fusing in one process')
    finally:
        if remote is not None:
            remote.close()
    done = len(parts)
    for i, j in zip(bounds[:done].tolist(), bounds[1:done + 1].tolist(), strict=True):
        engine.faults.screen(*engine.screen_input(mg.sensor[i:j], mg.body[i:j], mg.gyro[i:j], mg.accel[i:j],
                                                  since))
    parts.extend(_fuse_chunks(engine, mg, bounds[done:], progress))
    return EstimateBatch.concat(parts)
