"""Time alignment for the live node: a reorder buffer that releases samples in (body stamp, sensor) order.

Pure Python/numpy, no ROS. The node pushes every message as it arrives; the aligner gives back
ordered batches for ``FusionEngine.process(..., watermark_ns)``.

- **Watermark** = min over *active* sensors of their latest body stamp: an epoch is released the
  moment its last input arrives (each sensor's own messages are expected in stamp order, as one
  publisher per topic gives them). It never lags the newest stamp seen by more than
  ``max_latency_ns`` (a slow sensor is not waited for longer), and it never goes back.
- **Late**: a message at or below the released watermark cannot be processed in order any more;
  it is dropped and counted (``late``).
- **Duplicate**: a (body stamp, sensor) already buffered or equal to the sensor's latest stamp is
  dropped and counted.
- **Invalid**: stamp ≤ 0 or a non-finite value: dropped and counted (nothing NaN reaches the filter).
- **Stale**: a sensor with no message for ``sensor_timeout_ns`` on the caller's clock (the node
  clock, checked by :meth:`Aligner.check_timeouts` at least every timeout/2; a larger gap between
  checks is taken as a jump of that clock and restarts the count) is excluded: the watermark no
  longer waits for it. It is taken back with its next message that is in order, or late by less
  than ``max_latency_ns`` (a sensor in step with the others arrives just after the epoch it missed
  was released: that one sample is dropped). Exclusions and returns are queued in
  :attr:`Aligner.events`.
- **Lost**: with the sensors' nominal periods (``periods_ns``), a gap of k periods between a
  sensor's consecutive stamps counts k − 1 messages lost before the node (best-effort transport,
  a driver's overrun); a message that arrives out of order takes one back.
- **Backwards jump**: a stamp more than ``time_jump_ns`` behind its sensor's latest stamp (a bag
  restarting, a sim-time reset). :meth:`Aligner.push` returns :data:`JUMP` without taking the
  sample; the caller flushes, resets the engine and the aligner, and pushes the sample again.

Body stamp = header stamp + the sensor's calibrated time offset (``offsets_ns``), the same as
``FusionEngine.body_stamp``; batches carry the *header* stamps, which is what ``process`` takes.
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: results of :meth:`Aligner.push`
ACCEPTED, LATE, DUPLICATE, INVALID, JUMP = 'accepted', 'late', 'duplicate', 'invalid', 'jump'

_NEG = -(2 ** 63)


@dataclass(slots=True)
class Batch:
    """Samples released in (body stamp, sensor) order, and the watermark that released them."""

    sensor: np.ndarray      # (M,) int64
    stamp_ns: np.ndarray    # (M,) int64 header stamps
    gyro: np.ndarray        # (M, 3) rad/s, sensor frame
    accel: np.ndarray       # (M, 3) m/s^2, sensor frame
    watermark_ns: int

    def __len__(self) -> int:
        return int(self.sensor.shape[0])


@dataclass(slots=True)
class SensorStats:
    """Counters and state of one input (what the node reports on /diagnostics)."""

    received: int = 0
    accepted: int = 0
    late: int = 0
    duplicate: int = 0
    invalid: int = 0
    jumps: int = 0
    exclusions: int = 0
    lost: int = 0               # messages missing from the stamp sequence (never received)
    active: bool = True
    seen: bool = False
    last_stamp_ns: int = 0      # header stamp of the newest accepted message
    last_arrival_ns: int = 0    # caller clock at the newest message of any kind

    @property
    def rejected(self) -> int:
        return self.late + self.duplicate + self.invalid


class Aligner:
    """Reorder buffer keyed by (body stamp, sensor); see the module docstring for the rules."""

    def __init__(self, n: int, offsets_ns: Sequence[int], max_latency_ns: int,
                 sensor_timeout_ns: int, time_jump_ns: int | None = None,
                 periods_ns: Sequence[int] | None = None) -> None:
        if len(offsets_ns) != n:
            raise ValueError(f'{len(offsets_ns)} offsets for {n} sensors')
        if periods_ns is not None and len(periods_ns) != n:
            raise ValueError(f'{len(periods_ns)} periods for {n} sensors')
        self.periods_ns = [int(p) for p in periods_ns] if periods_ns is not None else None
        self.n = n
        self.offsets_ns = [int(o) for o in offsets_ns]
        self.max_latency_ns = int(max_latency_ns)
        self.sensor_timeout_ns = int(sensor_timeout_ns)
        self.time_jump_ns = int(time_jump_ns if time_jump_ns is not None
                                else max(10 * max_latency_ns, 1_000_000_000))
        self.stats = [SensorStats() for _ in range(n)]
        #: (kind, sensor, detail) tuples: ('excluded' | 'returned' | 'jump', i, text); the caller drains it
        self.events: list[tuple[str, int, str]] = []
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the timeline (buffer, stamps, watermark); counters are kept."""
        self._buf: list[tuple] = []      # the buffered samples, sorted by (body stamp, sensor)
        self._touched: int | None = None   # the earliest body stamp accepted since take_touched()
        self._keys: set[tuple[int, int]] = set()
        self._pending_of: list[list[int]] = [[] for _ in range(self.n)]   # per-sensor heaps of body stamps
        self._last_body = [_NEG] * self.n
        self._max_body = _NEG
        self._released = _NEG
        self._started = False
        self._next_check = 0
        self._last_check_ns: int | None = None
        self._dirty = False
        self._holders = self.n     # active sensors whose latest stamp is <= the released watermark
        for s in self.stats:
            s.active, s.seen = True, False

    @property
    def released_ns(self) -> int | None:
        """The watermark of the last release (None before the first)."""
        return None if self._released == _NEG else self._released

    def pending(self) -> int:
        """Samples waiting in the buffer."""
        return len(self._buf)

    def active(self) -> list[bool]:
        return [s.active for s in self.stats]

    def watermark(self) -> int:
        """Current watermark: min over active sensors of their latest body stamp, floored at
        newest − max_latency, never below the previous release. No active sensor: newest."""
        w = None
        for s, last in zip(self.stats, self._last_body, strict=True):
            if s.active and (w is None or last < w):
                w = last
        if w is None:
            w = self._max_body
        floor = self._max_body - self.max_latency_ns if self._max_body != _NEG else _NEG
        return max(w, floor, self._released)

    # ------------------------------------------------------------------ input

    def push(self, sensor: int, stamp_ns: int, gyro: Sequence[float], accel: Sequence[float],
             now_ns: int) -> str:
        """Offer one message (header stamp, sensor-frame values) that arrived at ``now_ns``.

        Returns :data:`ACCEPTED`, :data:`LATE`, :data:`DUPLICATE`, :data:`INVALID` or :data:`JUMP`.
        """
        st = self.stats[sensor]
        st.received += 1
        st.last_arrival_ns = now_ns
        if not self._started:
            self._started = True
            for s in self.stats:          # sensors never heard of time out from the first message
                s.last_arrival_ns = now_ns
        gx, gy, gz = gyro
        ax, ay, az = accel
        if stamp_ns <= 0 or not math.isfinite(gx + gy + gz + ax + ay + az):
            st.invalid += 1
            return INVALID
        body = stamp_ns + self.offsets_ns[sensor]
        last = self._last_body[sensor]
        if last != _NEG and body < last - self.time_jump_ns:
            st.jumps += 1
            self.events.append(('jump', sensor, f'stamp jumped back {(last - body) * 1e-9:.3f} s'))
            return JUMP
        key = (body, sensor)
        if body == last or key in self._keys:
            st.duplicate += 1
            return DUPLICATE
        if self.periods_ns is not None and last != _NEG:
            if body > last:
                per = self.periods_ns[sensor]
                if body - last >= 2 * per - per // 2:    # (a gap: the periods missing in it)
                    st.lost += (body - last + per // 2) // per - 1
            elif st.lost:
                st.lost -= 1             # counted lost when the later one came first
        if body <= self._released:
            st.late += 1
            if not st.active and body > self._released - self.max_latency_ns:
                # back in step with the others: wait for it again from its next message on
                self._take_back(sensor, st, body)
            return LATE
        self._keys.add(key)
        bisect.insort(self._buf, (body, sensor, stamp_ns, gx, gy, gz, ax, ay, az))
        if self._touched is None or body < self._touched:
            self._touched = body
        heapq.heappush(self._pending_of[sensor], body)
        if body > last:
            self._last_body[sensor] = body
            st.last_stamp_ns = stamp_ns
        if body > self._max_body:
            self._max_body = body
        # the watermark can only move once no active sensor holds it, or the latency floor passes it
        if last <= self._released < body and st.active:
            self._holders -= 1
            if self._holders <= 0:
                self._dirty = True
        if body - self.max_latency_ns > self._released:
            self._dirty = True
        st.accepted += 1
        st.seen = True
        if not st.active:
            self._take_back(sensor, st, body)
        if now_ns >= self._next_check:
            self.check_timeouts(now_ns)
        return ACCEPTED

    def _take_back(self, sensor: int, st: SensorStats, body: int) -> None:
        st.active = True
        if body > self._last_body[sensor]:
            self._last_body[sensor] = body
        self._count_holders()
        self.events.append(('returned', sensor, 'messages again'))

    def _count_holders(self) -> None:
        r = self._released
        self._holders = sum(1 for s, last in zip(self.stats, self._last_body, strict=True)
                            if s.active and last <= r)
        if self._holders == 0:
            self._dirty = True

    def check_timeouts(self, now_ns: int) -> None:
        """Exclude every active sensor silent for more than the timeout (caller's clock)."""
        self._next_check = now_ns + max(self.sensor_timeout_ns // 8, 1)
        prev, self._last_check_ns = self._last_check_ns, now_ns
        if not self._started:
            return
        if prev is None or now_ns - prev > self.sensor_timeout_ns:
            # the clock jumped forward since the last check (the first /clock of a sim-time run,
            # a frozen process): arrivals stamped before cannot be compared; start over from now
            for s in self.stats:
                s.last_arrival_ns = now_ns
            return
        for i, s in enumerate(self.stats):
            if now_ns < s.last_arrival_ns:       # the clock went back (sim time restarted)
                s.last_arrival_ns = now_ns
            elif s.active and now_ns - s.last_arrival_ns > self.sensor_timeout_ns:
                s.active = False
                s.exclusions += 1
                self._dirty = True
                self._count_holders()
                silent = (now_ns - s.last_arrival_ns) * 1e-9
                self.events.append(('excluded', i, f'no message for {silent:.3f} s'))

    # ------------------------------------------------------------------ output

    def first_pending(self, sensor: int) -> int | None:
        """Body stamp of the oldest buffered sample of ``sensor`` (None if none)."""
        h = self._pending_of[sensor]
        return h[0] if h else None

    def newest(self, sensor: int | None = None) -> int | None:
        """Body stamp of the newest accepted sample of ``sensor`` (None: of any sensor), None if none."""
        b = self._max_body if sensor is None else self._last_body[sensor]
        return None if b == _NEG else b

    def sibling_expected(self, sensor: int, body_ns: int) -> bool:
        """Another active sensor's next sample (its latest body stamp + its period) is due within a
        sixteenth of its period of ``body_ns`` and has not come: a sensor that may share ``sensor``'s
        stamps (an epoch of both). Scanned from the next sensor on: drivers of one board publish in
        sensor order, so the one due is usually the next."""
        periods = self.periods_ns
        if periods is None:
            return True
        stats, lasts = self.stats, self._last_body
        n = len(stats)
        for k in range(1, n):
            j = (sensor + k) % n
            last = lasts[j]
            if last < body_ns and last != _NEG and stats[j].active \
                    and abs(last + periods[j] - body_ns) <= periods[j] // 16:
                return True
        return False

    def pending_stamps(self, sensor: int) -> list[int]:
        """Body stamps of the buffered samples of ``sensor``, ascending."""
        return sorted(self._pending_of[sensor])

    def peek(self, after_ns: int | None = None) -> Batch:
        """The buffered samples with body stamp > ``after_ns`` (None: all), in (body stamp, sensor)
        order, left in the buffer (the publish-ahead step of core/live_pipeline.py reads them)."""
        buf = self._buf
        k = 0 if after_ns is None else bisect.bisect_right(buf, (after_ns, self.n))
        return _batch(buf[k:], self._released)

    def take_touched(self) -> int | None:
        """The earliest body stamp of the samples accepted since the last call (None: none)."""
        t, self._touched = self._touched, None
        return t

    def release(self, until_ns: int | None = None, max_pending: int | None = None) -> Batch | None:
        """Pop every buffered sample at or below the watermark; None when the watermark did not move.

        ``until_ns``: hold the release until the watermark reaches it (the next time an output can
        be emitted: releasing earlier only costs engine calls), unless more than ``max_pending``
        samples are buffered. ``-1`` holds with no output time known.
        """
        if not self._dirty:
            return None
        hold = until_ns is not None and (max_pending is None or len(self._buf) <= max_pending)
        if hold and (until_ns < 0 or max(self._max_body, self._released) < until_ns):
            return None                  # (the watermark is at most that: no need to compute it)
        w = self.watermark()
        if hold and w < until_ns:
            return None                  # still dirty: re-examined at the next call
        self._dirty = False
        if w <= self._released:
            return None
        self._released = w
        self._count_holders()
        return self._pop_until(w)

    def flush(self) -> Batch | None:
        """Release everything buffered (end of stream, before a reset)."""
        if not self._buf:
            return None
        w = max(self._max_body, self._released)
        self._released = w
        self._count_holders()
        return self._pop_until(w)

    def _pop_until(self, w: int) -> Batch:
        buf, keys, pend = self._buf, self._keys, self._pending_of
        k = bisect.bisect_right(buf, (w, self.n))
        out = buf[:k]
        del buf[:k]
        for e in out:
            keys.discard((e[0], e[1]))
            heapq.heappop(pend[e[1]])
        return _batch(out, w)


def _batch(out: list[tuple], w: int) -> Batch:
    """Buffer entries (body, sensor, stamp, gx, gy, gz, ax, ay, az), in order, as a :class:`Batch`."""
    m = len(out)
    if m == 0:
        return Batch(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)),
                     np.zeros((0, 3)), w)
    sensor = np.fromiter((e[1] for e in out), np.int64, m)
    stamp = np.fromiter((e[2] for e in out), np.int64, m)
    vals = np.array([e[3:] for e in out], dtype=np.float64)
    return Batch(sensor, stamp, vals[:, :3], vals[:, 3:], w)
