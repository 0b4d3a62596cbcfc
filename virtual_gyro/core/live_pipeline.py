"""The live pipeline: messages in arrival order in, the estimates to publish out. Pure numpy, no ROS.

fusion_node and ``fuse_bag --order receive`` share it: the reorder buffer (:mod:`~virtual_gyro.core.align`),
the engine's committed pass and the publish-ahead step (:mod:`~virtual_gyro.core.ahead`).

- **The committed pass** is the truth for the state, the health and the offline stamp order: the
  aligner releases the samples in (body stamp, sensor) order up to its watermark (every active sensor
  past them, or ``max_latency_s`` behind the newest stamp) and :meth:`FusionEngine.process` runs them
  with the full fault screening and the fast path, exactly as offline.
- **Publish ahead** (``publish_ahead``, default on): an output is published the moment the sample that
  defines it arrives; reference mode: the reference sensor's sample at t; rate mode: the first sample
  with body stamp ≥ the grid time t (with every grid time up to its stamp). If the committed pass has
  already reached t, its estimate; else the estimate of :func:`~virtual_gyro.core.ahead.estimate_ahead`
  from the committed state and the buffered samples up to t. **The published value at t is the
  filter's estimate from the samples that had arrived when it was published**; a sample that comes
  later with an earlier stamp (a slower sensor) is not dropped: it enters the committed pass and every
  later publication. Nothing is published before the committed pass has run once.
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

import numpy as np

from virtual_gyro.core.ahead import estimate_ahead, gate_threshold
from virtual_gyro.core.align import ACCEPTED, JUMP, Aligner
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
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


class LivePipeline:
    """Aligner + committed engine pass + publish ahead (see the module docstring).

    ``on_reset(sensor, text)`` is called when the pipeline reset the filter: a backwards time jump
    of ``sensor``'s stamps, or (sensor None) a batch the engine refused."""

    def __init__(self, engine: FusionEngine, settings: LiveSettings,
                 on_reset: Callable[[int | None, str], None] | None = None) -> None:
        self.engine = engine
        self.settings = settings
        self.on_reset = on_reset
        cal = engine.cal
        n = cal.n
        self.offsets_ns = [int(v) for v in engine.offsets_ns]
        self.aligner = Aligner(n, self.offsets_ns, round(settings.max_latency_s * 1e9),
                               round(settings.sensor_timeout_s * 1e9),
                               round(engine.params.reset_on_backwards_s * 1e9),
                               periods_ns=[round(1e9 / s.rate_hz) for s in cal.sensors])
        #: samples held at most while waiting for an output time
        self.max_pending = max(256, 64 * n)
        #: the newest published output time (None: nothing since the start or the last reset)
        self.published_ns: int | None = None
        self.resets = 0
        #: outputs published ahead of the committed pass
        self.published_ahead = 0
        #: durations of the pushes that ran the engine or the publish-ahead step (ns)
        self.work_ns: deque[int] = deque(maxlen=4000)
        self._gate = gate_threshold(engine)
        self._ran = False        # the last _commit ran the engine

    # ------------------------------------------------------------------ input

    def push(self, sensor: int, stamp_ns: int, gyro: Sequence[float], accel: Sequence[float],
             arrival_ns: int) -> EstimateBatch | None:
        """One message (header stamp, sensor-frame values) that arrived at ``arrival_ns`` on the
        clock of the timeouts; returns the estimates to publish now (None: none)."""
        r = self.aligner.push(sensor, stamp_ns, gyro, accel, arrival_ns)
        if r is ACCEPTED:
            return self._accepted()
        if r is JUMP:
            return self._jump(sensor, stamp_ns, gyro, accel, arrival_ns)
        return None

    def feed(self, sensor: Sequence[int], stamp_ns: Sequence[int], gyro: np.ndarray, accel: np.ndarray,
             arrival_ns: Sequence[int]) -> EstimateBatch:
        """:meth:`push` of each message in the given (arrival) order; all the estimates to publish."""
        outs = []
        gl, al = np.asarray(gyro, float).tolist(), np.asarray(accel, float).tolist()
        for i, st, g, a, t in zip(np.asarray(sensor).tolist(), np.asarray(stamp_ns).tolist(), gl, al,
                                  np.asarray(arrival_ns).tolist(), strict=True):
            o = self.push(i, st, g, a, t)
            if o is not None:
                outs.append(o)
        return EstimateBatch.concat(outs) if outs else EstimateBatch.empty(self.engine.n)

    def tick(self, now_ns: int) -> EstimateBatch | None:
        """The clock's tick: exclude stale sensors (the watermark stops waiting for them), commit."""
        self.aligner.check_timeouts(now_ns)
        return self._commit()

    def flush(self) -> EstimateBatch | None:
        """Commit everything buffered (end of stream, before a reset or a new engine)."""
        return self._commit(flush=True)

    def apply(self, settings: LiveSettings) -> None:
        """New limits at run time (the aligner's timeline and buffer stay)."""
        self.settings = settings
        al = self.aligner
        al.max_latency_ns = round(settings.max_latency_s * 1e9)
        al.sensor_timeout_ns = round(settings.sensor_timeout_s * 1e9)

    def replace_engine(self, engine: FusionEngine) -> EstimateBatch | None:
        """Flush into the current engine, then go on with ``engine`` (new filter parameters)."""
        out = self.flush()
        self.engine = engine
        self.aligner.time_jump_ns = round(engine.params.reset_on_backwards_s * 1e9)
        self._gate = gate_threshold(engine)
        return out

    # ------------------------------------------------------------------ steps

    def _accepted(self) -> EstimateBatch | None:
        t0 = time.perf_counter_ns()
        out = self._commit()
        ran = out is not None or self._ran
        if self.settings.publish_ahead:
            ahead = self._ahead()
            if ahead is not None:
                ran = True
                out = ahead if out is None else EstimateBatch.concat([out, ahead])
        if ran:
            self.work_ns.append(time.perf_counter_ns() - t0)
        return out

    def _commit(self, flush: bool = False) -> EstimateBatch | None:
        """Release what the watermark allows (held in reference mode until the next reference sample
        can be emitted: earlier releases only cost engine calls) into the engine."""
        self._ran = False
        al = self.aligner
        eng = self.engine
        if flush:
            b = al.flush()
        elif eng.params.output_mode == 'reference':
            t = al.first_pending(eng.params.reference_sensor)
            b = al.release(-1 if t is None else t, self.max_pending)
        else:
            b = al.release()
        if b is None:
            return None
        self._ran = True
        try:
            est = eng.process(b.sensor, b.stamp_ns, b.gyro, b.accel, watermark_ns=b.watermark_ns)
        except ValueError as exc:        # never expected (the aligner sorts); do not die for it
            self._reset(None, f'filter refused a batch ({exc})')
            return None
        return self._fresh(est)

    def _ahead(self) -> EstimateBatch | None:
        """The outputs defined by the samples received so far and not yet published, published
        ahead of the committed pass: reference mode, at the buffered reference samples; rate mode,
        at the grid times up to the newest stamp (normally the sample just received defines them;
        at the start, also those received before the filter's first commit)."""
        eng = self.engine
        if eng.t_last is None:
            return None
        al = self.aligner
        pub = self.published_ns
        if eng.params.output_mode == 'reference':
            ref = eng.params.reference_sensor
            newest = al.newest(ref)
            if newest is None or (pub is not None and newest <= pub):
                return None
            times = np.array(al.pending_stamps(ref), dtype=np.int64)
            if pub is not None:
                times = times[times > pub]
        else:
            newest = al.newest()
            if newest is None or (pub is not None and newest <= pub):
                return None
            times = eng.grid_between(pub, newest)
        times = times[times >= eng.t_last]
        if not times.size:
            return None
        est = estimate_ahead(eng, al.peek(int(times[-1])), times, self._gate)
        self.published_ns = int(times[-1])
        self.published_ahead += len(times)
        return est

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
        again = self.push(sensor, stamp_ns, gyro, accel, arrival_ns)
        if out is None:
            return again
        return out if again is None else EstimateBatch.concat([out, again])

    def _reset(self, sensor: int | None, text: str) -> None:
        self.engine.reset()
        self.aligner.reset()
        self.published_ns = None
        self.resets += 1
        if self.on_reset is not None:
            self.on_reset(sensor, text)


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
