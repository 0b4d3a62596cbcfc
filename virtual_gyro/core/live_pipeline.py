"""The live pipeline: messages in arrival order in, the estimates to publish out. Pure numpy, no ROS.

fusion_node and ``fuse_bag --order receive`` share it: the reorder buffer (:mod:`~virtual_gyro.core.align`),
the engine's committed pass (:mod:`~virtual_gyro.core.live_commit`) and the publish-ahead step
(:mod:`~virtual_gyro.core.ahead`).

- **The committed pass** is the truth for the state, the health and the offline stamp order: the
  aligner releases the samples in (body stamp, sensor) order up to its watermark (every active sensor
  past them, or ``max_latency_s`` behind the newest stamp) and :meth:`FusionEngine.process` runs them
  with the full fault screening and the fast path, exactly as offline.
- **Publish ahead** (``publish_ahead``, default on): an output is published the moment the sample that
  defines it arrives; reference mode: the reference sensor's sample at t; rate mode: the first sample
  with body stamp ≥ the grid time t (with every grid time up to its stamp). Its value: the exact
  filter from a committed checkpoint over the samples received since, up to t, predicted to t
  (:class:`~virtual_gyro.core.ahead.AheadReplay`). **The published value at t is the filter's estimate
  from the samples that had arrived when it was published**; a sample that comes later with an earlier
  stamp (a slower sensor) is not dropped: it enters the committed pass and every later publication.
  Where every sample up to t has arrived, that is the committed estimate at t to rounding (the same
  filter on the same samples; it differs only where the χ² gate and the fault detector decide a
  sample differently). Until the committed pass has a state (the start, after a reset) the outputs
  come from it.
- A sample that defines no output is replayed when it arrives, unless another sensor's sample is due
  at its stamp (:meth:`~virtual_gyro.core.align.Aligner.sibling_expected`: an epoch of both): the next
  output's step then has only its own epoch left (the same epochs, computed earlier).
- The committed pass then gets the samples in batches of :data:`COMMIT_EVERY_S` (fewer, cheaper engine
  calls), in a background thread in the node; the checkpoint the publish-ahead step starts from is
  that of the newest batch released :data:`AHEAD_LAG` steps (or :data:`AHEAD_LAG_S`) before, a rule
  on the order of events alone, so the numbers do not depend on the thread's progress. Taking it up
  keeps the replay's epochs after it where its epoch there holds the checkpoint's state, bit for bit
  (:meth:`~virtual_gyro.core.ahead.AheadReplay.rebase`: the committed pass took the same samples; on
  its frozen periodic gains, the same phase and P with x within ``fast_path_tol``·σ); only where it
  did not (an exclusion, a rejected sample, a new R, the fast path entered or left) is the replay run
  again from it.
- Off: each output waits for the committed pass: the numbers of the offline stamp order.
- Each output time is published once, in increasing order: the committed pass's estimate at a time
  already published is not published again (nor one at or before the newest published time). A
  backwards time jump (:data:`~virtual_gyro.core.align.JUMP`) flushes, resets and starts over.

:func:`fuse_receive_order` feeds a recording in its log-time (receive) order, with the log time as
the clock of the stale-sensor timeouts: what the node did with the same arrivals.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.ahead import AheadReplay, Checkpoint, gate_threshold
from virtual_gyro.core.align import ACCEPTED, JUMP, Aligner, Batch
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.live_commit import Committer
from virtual_gyro.errors import UserError


@dataclass(frozen=True)
class LiveSettings:
    """The pipeline's parameters (the node's, and ``fuse_bag --order receive``'s from the same file)."""

    max_latency_s: float = 0.05      # s of stamp time the reorder buffer waits for a slow sensor
    sensor_timeout_s: float = 0.5    # s on the clock without a message before a sensor is excluded
    publish_ahead: bool = True       # publish when the sample defining an output arrives

    @classmethod
    def from_dict(cls, values: Mapping, source: str = 'parameters') -> LiveSettings:
        """The keys of :data:`LIVE_KEYS` found in ``values`` (the others take their defaults),
        validated; a bad value raises UserError naming the key."""
        out = {}
        for key in ('max_latency_s', 'sensor_timeout_s'):
            if key in values:
                v = values[key]
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise UserError(f'{source}: key {key}: expected a number, got {v!r}')
                if not (math.isfinite(v) and v > 0):
                    raise UserError(f'{source}: key {key}: must be > 0, got {v!r}')
                out[key] = float(v)
        if 'publish_ahead' in values:
            v = values['publish_ahead']
            if not isinstance(v, bool):
                raise UserError(f'{source}: key publish_ahead: expected true or false, got {v!r}')
            out['publish_ahead'] = v
        return cls(**out)


#: the keys of :class:`LiveSettings`
LIVE_KEYS = tuple(f.name for f in fields(LiveSettings))

#: with publish ahead, the committed pass gets the samples right after an output was published, once
#: the watermark has moved this far (s of stamp time) since their last release (or when more than
#: ``max_pending`` samples wait): fewer, larger engine calls cost less (the fault screening, the
#: stamp jitter and the bandwidth bank work per call and sensor; measured on the 4-sensor 50-200 Hz
#: array of bench/live_latency.py, a loaded 2-core VM: 1.6 ms of CPU for 1 sample, 6.5 ms for 22,
#: 15 ms for 90; one call per reference sample overran the node. At 16 x 400 Hz, in the node's
#: coroutine thread: 0.31 ms per epoch for 50-ms batches, 0.15 ms for 200-ms ones, when the step
#: memo keeps every step the pass has still to take: core/replay_memo.py)
COMMIT_EVERY_S = 0.2
#: the publish-ahead step starts from the checkpoint of the newest committed batch released at
#: least this many publish-ahead steps before, or :data:`AHEAD_LAG_S` of stamp time before (the
#: newest stamp then against the one now; slow output rates): the committed pass has that long to
#: finish it in its thread, which runs in the gaps between the messages (:data:`LEND_SHARE`), about
#: two commit intervals; the checkpoint in use depends on the order of events only. A long lag costs
#: nothing where the replay's epochs are kept (:meth:`LivePipeline._take_up`), while a short one
#: makes the caller wait for the pass (with 4 steps, 10 ms at 16 x 400 Hz: at almost every take-up;
#: a 200-ms batch there takes the pass about 16 steps of turns, 12 ms of CPU)
AHEAD_LAG = 64
AHEAD_LAG_S = 2 * COMMIT_EVERY_S
#: the committed pass's thread runs between the messages up to this share of the output period
#: after each output published ahead (:meth:`LivePipeline.lend`; to its next pause point after it,
#: 0.20 ms later at p99 on the 4-sensor array, 0.52 ms at 16 x 400 Hz, timed in process on the 2-core
#: VM with 200-ms batches): the rest is the data path's,
#: for the messages up to the next output (0.3-0.5 of the period at 16 x 400 Hz there; the pass
#: takes 0.15-0.3 of it, spread over the lag)
LEND_SHARE = 0.3


class _Job(NamedTuple):
    """A batch handed to the committed pass, the publish-ahead steps done and the newest stamp
    received before."""

    seq: int
    released_at: int
    released_ns: int
    batch: Batch


class LivePipeline:
    """Aligner + committed engine pass + publish ahead (see the module docstring).

    ``threaded``: the committed pass runs in a background thread (core/live_commit.py; the same
    numbers). ``on_reset(sensor, text)`` is called when the pipeline reset the filter: a backwards
    time jump of ``sensor``'s stamps, or (sensor None) a batch the engine refused."""

    @property
    def publish_ahead(self) -> bool:
        """Publish ahead of the committed pass: the setting, except with ``output_delay_s`` (the
        fixed-lag estimate at t − delay needs every sample up to t: it comes from the committed pass)."""
        return self._ahead_on

    def __init__(self, engine: FusionEngine, settings: LiveSettings,
                 on_reset: Callable[[int | None, str], None] | None = None, threaded: bool = False) -> None:
        self.settings = settings
        self.on_reset = on_reset
        cal = engine.cal
        n = cal.n
        self.aligner = Aligner(n, [int(v) for v in engine.offsets_ns], round(settings.max_latency_s * 1e9),
                               round(settings.sensor_timeout_s * 1e9),
                               round(engine.params.reset_on_backwards_s * 1e9),
                               periods_ns=[round(1e9 / s.rate_hz) for s in cal.sensors])
        #: samples held at most while waiting for an output time: at least two commit intervals of
        #: the array's nominal rates (fewer would cut the committed pass's batches short: at 16 x
        #: 400 Hz, 64·N samples are 160 ms)
        rate = sum(s.rate_hz for s in cal.sensors)
        self.max_pending = max(256, 64 * n, math.ceil(2 * COMMIT_EVERY_S * rate))
        #: the newest published output time (None: nothing since the start or the last reset)
        self.published_ns: int | None = None
        self.resets = 0
        #: outputs published ahead of the committed pass
        self.published_ahead = 0
        #: checkpoints taken up with the replay's own epochs after them (:meth:`_take_up`)
        self.rebased = 0
        #: checkpoints taken up (:meth:`_take_up`)
        self.taken_up = 0
        #: durations of the engine calls and publish-ahead steps (ns)
        self.work_ns: deque[int] = deque(maxlen=4000)
        self._commit_every_ns = round(COMMIT_EVERY_S * 1e9)
        self._lag_ns = round(AHEAD_LAG_S * 1e9)
        self._threaded = threaded
        self._committer: Committer | None = None
        self._use(engine)

    @property
    def engine(self) -> FusionEngine:
        return self._committer.engine

    def _use(self, engine: FusionEngine) -> None:
        """Go on with ``engine`` (no checkpoint yet)."""
        if self._committer is not None:
            self._committer.close()
        self._committer = Committer(engine, self._threaded, self.work_ns.append)
        self.aligner.time_jump_ns = round(engine.params.reset_on_backwards_s * 1e9)
        self._cache_ahead()
        self._gate = gate_threshold(engine)
        p = engine.params
        #: the sensor whose samples define the outputs (reference mode), None in rate mode
        self._ref = p.reference_sensor if p.output_mode == 'reference' else None
        rate = (engine.cal.sensors[p.reference_sensor].rate_hz if p.output_mode == 'reference'
                else p.output_rate_hz)
        self._lend_s = LEND_SHARE / rate
        self._lend_until = 0.0                    # perf_counter s: see lend()
        self._replay: AheadReplay | None = None   # the replay from the checkpoint in use (core/ahead.py)
        self._jobs: list[_Job] = []               # batches released to the committed pass after it
        self._steps = 0                           # publish-ahead steps
        self._due = False                         # a release is left for settle()

    # ------------------------------------------------------------------ input

    def push(self, sensor: int, stamp_ns: int, gyro: Sequence[float], accel: Sequence[float],
             arrival_ns: int) -> EstimateBatch | None:
        """One message (header stamp, sensor-frame values) that arrived at ``arrival_ns`` on the
        clock of the timeouts; returns the estimates to publish now (None: none). With publish ahead
        the committed pass is left for :meth:`settle`, to run once these are published."""
        if self._committer.error is not None:
            self._reset(None, self._committer.error)
        r = self.aligner.push(sensor, stamp_ns, gyro, accel, arrival_ns)
        if r is ACCEPTED:
            if self._ahead_on and self._replay is not None:
                self._touch()
                out = self._ahead()
                if out is None:
                    self._extend_closed(sensor)
                # the committed pass right after an output: it has the most time before the next
                self._due = out is not None or self.aligner.pending() > self.max_pending // 2
                return out
            out = self._commit()         # outputs from the committed pass (ahead from its first run)
            return _join(out, self._ahead()) if self._ahead_on else out
        if r is JUMP:
            return self._jump(sensor, stamp_ns, gyro, accel, arrival_ns)
        return None

    def settle(self) -> EstimateBatch | None:
        """The committed pass left by :meth:`push`, and its estimates not yet published."""
        if not self._due:
            return None
        self._due = False
        return self._commit()

    def feed(self, sensor: Sequence[int], stamp_ns: Sequence[int], gyro: np.ndarray, accel: np.ndarray,
             arrival_ns: Sequence[int]) -> EstimateBatch:
        """:meth:`push` and :meth:`settle` of each message in the given (arrival) order; all the
        estimates to publish."""
        outs = []
        gl, al = np.asarray(gyro, float).tolist(), np.asarray(accel, float).tolist()
        for i, st, g, a, t in zip(np.asarray(sensor).tolist(), np.asarray(stamp_ns).tolist(), gl, al,
                                  np.asarray(arrival_ns).tolist(), strict=True):
            for o in (self.push(i, st, g, a, t), self.settle()):
                if o is not None:
                    outs.append(o)
        return EstimateBatch.concat(outs) if outs else EstimateBatch.empty(self.engine.n)

    def tick(self, now_ns: int) -> EstimateBatch | None:
        """The clock's tick: exclude stale sensors (the watermark stops waiting for them), commit."""
        self.aligner.check_timeouts(now_ns)
        self._due = False
        return self._commit()

    def flush(self) -> EstimateBatch | None:
        """Commit everything buffered (end of stream, before a reset or a new engine)."""
        self._due = False
        return self._commit(flush=True)

    def apply(self, settings: LiveSettings) -> None:
        """New limits at run time (the aligner's timeline and buffer stay)."""
        self.settings = settings
        self._cache_ahead()
        al = self.aligner
        al.max_latency_ns = round(settings.max_latency_s * 1e9)
        al.sensor_timeout_ns = round(settings.sensor_timeout_s * 1e9)

    def replace_engine(self, engine: FusionEngine) -> EstimateBatch | None:
        """Flush into the current engine, then go on with ``engine`` (new filter parameters)."""
        out = self.flush()
        self._use(engine)
        return out

    def _cache_ahead(self) -> None:
        """:attr:`publish_ahead` for the data path (after new settings or a new engine)."""
        self._ahead_on = self.settings.publish_ahead and self.engine.params.output_delay_s == 0

    def close(self) -> None:
        """Finish the committed pass and stop its thread."""
        self._committer.close()

    def lend(self, tick: bool = False) -> None:
        """Let the committed pass's thread run (core/live_commit.py), when it has batches waiting: after
        a message, up to :data:`LEND_SHARE` of the output period after the last output published
        ahead; on the clock's ``tick``, or when more than two batches wait (no output for a while:
        the reference sensor silent), for that long from now. Nothing without a thread."""
        com = self._committer
        now = tick or com.pending > 2
        com.lend(time.perf_counter() + self._lend_s if now else self._lend_until)

    def thread_ids(self) -> list[int]:
        """Native id of the committed pass's thread (none without one)."""
        tid = self._committer.native_id
        return [] if tid is None else [tid]

    # ------------------------------------------------------------------ steps

    def _commit(self, flush: bool = False) -> EstimateBatch | None:
        """Release what the watermark allows to the committed pass: with publish ahead, once it has
        moved :data:`COMMIT_EVERY_S`, not waiting for it (its estimates were published ahead); else
        (and until the first checkpoint), in reference mode once the next reference sample can be
        emitted (earlier releases only cost engine calls), waiting for its estimates."""
        al = self.aligner
        ahead = self._ahead_on
        behind = ahead and self._replay is not None and not flush
        if behind:
            r = al.released_ns
            b = al.release(None if r is None else r + self._commit_every_ns, self.max_pending)
            if b is None:
                return None
        elif flush:
            b = al.flush()
        elif (p := self.engine.params).output_mode == 'reference':
            t = al.first_pending(p.reference_sensor)
            b = al.release(-1 if t is None else t, self.max_pending)
        else:
            b = al.release()
        if b is None:
            return None
        self._touch()
        if behind:
            self._jobs.append(_Job(self._committer.submit(b), self._steps, al.newest(), b))
            return None
        res = self._committer.result(self._committer.submit(b, wait=True))
        if self._committer.error is not None:
            self._reset(None, self._committer.error)
            return None
        self._jobs.clear()
        if ahead:
            self._take_up(res.checkpoint)
        return self._fresh(res.estimates) if res.estimates is not None else None

    def _touch(self) -> None:
        """Samples accepted with an earlier stamp than replayed: cut the replay there."""
        lo = self.aligner.take_touched()
        if lo is not None and self._replay is not None:
            self._replay.cut(lo)

    def _take_up(self, ckpt: Checkpoint | None) -> None:
        """Go on from a newer checkpoint of the committed pass: with the replay's epochs after it
        where they start from its state (:meth:`AheadReplay.rebase`: the usual case, nothing is
        computed again), else with a replay from it (the next step replays the samples since)."""
        if ckpt is None:
            return
        rep = self._replay.rebase(ckpt) if self._replay is not None else None
        self._replay = rep or AheadReplay(self.engine, ckpt, self._gate, self._committer.memo)
        self.rebased += rep is not None
        self.taken_up += 1

    def _checkpoint(self, now_ns: int) -> list[Batch]:
        """Take up the checkpoint for a publish-ahead step up to stamp ``now_ns`` (:data:`AHEAD_LAG`);
        the batches released to the committed pass after it (their samples are not in it)."""
        jobs = self._jobs
        old = now_ns - self._lag_ns
        k = 0
        while k < len(jobs) and (jobs[k].released_at <= self._steps - AHEAD_LAG
                                 or jobs[k].released_ns <= old):
            k += 1
        if k:
            job = jobs[k - 1]
            self._take_up(self._committer.result(job.seq).checkpoint)   # (if not done: runs it now)
            del jobs[:k]
        return [j.batch for j in jobs]

    def _ahead(self) -> EstimateBatch | None:
        """The outputs defined by the samples received so far and not yet published, published
        ahead of the committed pass: reference mode, at the buffered reference samples; rate mode,
        at the grid times up to the newest stamp (normally the sample just received defines them;
        at the start, also those received before the filter's first checkpoint)."""
        if self._replay is None:
            return None
        al = self.aligner
        pub = self.published_ns
        ref = self._ref
        newest = al.newest(ref)
        if newest is None or (pub is not None and newest <= pub):
            return None
        eng = self.engine
        t0 = time.perf_counter_ns()
        released = self._checkpoint(newest)
        rep = self._replay
        ckpt = rep.ckpt
        if ref is not None:       # (a batch released up to a watermark ≤ pub has no time after pub)
            times = np.array([t for b in released if pub is None or b.watermark_ns > pub
                              for t in _bodies(eng, b, ref)] + al.pending_stamps(ref), dtype=np.int64)
            if pub is not None:
                times = times[times > pub]
        else:
            times = eng.grid_between(pub, newest, ckpt.next_grid)
        times = times[times >= ckpt.t_last]
        if not times.size:
            return None
        T = int(times[-1])
        end = rep.end_ns
        # the reference sample's epoch alone, its siblings due: cut when they come, not memoized
        prov = T if ref is not None and al.sibling_expected(ref, T) else None
        rep.extend(_concat([*released, al.peek(end)], end, eng), prov)
        est = rep.estimate(times)
        self._lend_until = time.perf_counter() + self._lend_s
        self._steps += 1
        self.published_ns = T
        self.published_ahead += len(times)
        self.work_ns.append(time.perf_counter_ns() - t0)
        return est

    def _extend_closed(self, sensor: int) -> None:
        """A sample that defines no output: replay the epochs up to its stamp now, when no other
        sensor's sample is due at that stamp (:meth:`Aligner.sibling_expected`), so that the next
        output's step has only its own epoch left (the same epochs, computed earlier)."""
        al, rep = self.aligner, self._replay
        body = al.newest(sensor)
        end = rep.end_ns
        if body is None or body <= end or al.sibling_expected(sensor, body):
            return
        eng = self.engine
        b = _concat([*(j.batch for j in self._jobs), al.peek(end)], end, eng, until_ns=body)
        if len(b):
            rep.extend(b)

    def _fresh(self, est: EstimateBatch) -> EstimateBatch | None:
        """The committed estimates after the newest published time (the others were published)."""
        if not len(est):
            return None
        pub = self.published_ns
        if pub is not None and est.stamp_ns[0] <= pub:
            keep = est.stamp_ns > pub
            if not keep.any():
                return None
            est = est.take(keep)
        self.published_ns = int(est.stamp_ns[-1])
        return est

    def _jump(self, sensor: int, stamp_ns: int, gyro: Sequence[float], accel: Sequence[float],
              arrival_ns: int) -> EstimateBatch | None:
        """A backwards jump of the stamps: flush, reset, and take the sample on the new timeline."""
        out = self.flush()
        ev = self.aligner.events
        text = ev.pop()[2] if ev and ev[-1][0] == 'jump' else 'stamp jumped back'
        self._reset(sensor, text)
        return _join(out, self.push(sensor, stamp_ns, gyro, accel, arrival_ns))

    def _reset(self, sensor: int | None, text: str) -> None:
        self._committer.close()
        self.engine.reset()
        self.aligner.reset()
        self.published_ns = None
        self.resets += 1
        self._use(self.engine)
        if self.on_reset is not None:
            self.on_reset(sensor, text)


def _bodies(engine: FusionEngine, b: Batch, sensor: int) -> list[int]:
    """Body stamps of ``sensor``'s samples in a batch."""
    sel = b.sensor == sensor
    return engine.body_stamp(b.sensor[sel], b.stamp_ns[sel]).tolist()


def _concat(batches: list[Batch], after_ns: int, engine: FusionEngine, until_ns: int | None = None) -> Batch:
    """The batches' samples with body stamp > ``after_ns`` (and ≤ ``until_ns``), in order, as one
    batch (the last one is the aligner's, already > ``after_ns``)."""
    parts = [b for b in batches[:-1] if len(b) and b.watermark_ns > after_ns]   # (body stamps ≤ it)
    last = batches[-1]
    if not parts and (until_ns is None or not len(last)
                      or int(engine.body_stamp(last.sensor[-1:], last.stamp_ns[-1:])[0]) <= until_ns):
        return last               # (in (body stamp, sensor) order: the last sample has the largest)
    parts.append(last)
    sensor = np.concatenate([b.sensor for b in parts])
    stamp = np.concatenate([b.stamp_ns for b in parts])
    body = engine.body_stamp(sensor, stamp)
    keep = body > after_ns
    if until_ns is not None:
        keep &= body <= until_ns
    return Batch(sensor[keep], stamp[keep], np.concatenate([b.gyro for b in parts])[keep],
                 np.concatenate([b.accel for b in parts])[keep], batches[-1].watermark_ns)


def _join(a: EstimateBatch | None, b: EstimateBatch | None) -> EstimateBatch | None:
    if a is None:
        return b
    return a if b is None else EstimateBatch.concat([a, b])


def fuse_receive_order(engine: FusionEngine, series: Sequence, settings: LiveSettings,
                       progress: Callable[[int, int], None] | None = None) -> EstimateBatch:
    """A recording through the live pipeline in log-time (receive) order, ties by sensor index,
    the log time as the clock of the timeouts: the estimates the node published on these arrivals.

    The pipeline's rejections are added to the engine's input counts: late, duplicate and invalid
    messages to ``dropped`` (late ones also as ``out_of_order``, duplicates as ``duplicates``),
    backwards jumps as ``restarts``."""
    n = engine.n
    if len(series) != n:
        raise ValueError(f'expected {n} series, got {len(series)}')
    sensor = np.concatenate([np.full(len(s), i, dtype=np.int64) for i, s in enumerate(series)])
    recv = np.concatenate([np.asarray(s.recv_ns, dtype=np.int64) for s in series])
    order = np.lexsort((sensor, recv))      # stable: one sensor's messages keep their log order
    stamp = np.concatenate([np.asarray(s.stamp_ns, dtype=np.int64) for s in series])[order]
    gyro = np.concatenate([np.asarray(s.gyro, float) for s in series])[order]
    accel = np.concatenate([np.asarray(s.accel, float) for s in series])[order]
    sensor, recv = sensor[order], recv[order]
    pipe = LivePipeline(engine, settings)
    outs = []
    M = sensor.size
    step = 20_000
    for k in range(0, M, step):
        sl = slice(k, k + step)
        o = pipe.feed(sensor[sl], stamp[sl], gyro[sl], accel[sl], recv[sl])
        if len(o):
            outs.append(o)
        if progress is not None:
            progress(min(k + step, M), M)
    if (o := pipe.flush()) is not None:
        outs.append(o)
    for i, st in enumerate(pipe.aligner.stats):
        engine.dropped[i] += st.late + st.duplicate + st.invalid
        c = engine.input_counts[i]
        c['out_of_order'] += st.late
        c['duplicates'] += st.duplicate
        c['restarts'] += st.jumps
    return EstimateBatch.concat(outs) if outs else EstimateBatch.empty(n)
