"""The publish-ahead replay's own copies of the engine's adaptive estimators. Pure numpy.

The committed pass decides the bandwidth level (core/bandwidth.py) and each sensor's stamp jitter
(core/stamp_jitter.py) sample by sample. The replay from a checkpoint (core/ahead.py) forks both at
the checkpoint and runs them on its own accepted samples in the same order, so that an output
published ahead uses the level and the σ_t² the committed pass will use at its epochs: live equals
the committed (and the offline) estimate wherever both accept the same samples.

A track is immutable once an epoch of the replay holds it (a cut goes back to an earlier epoch's):
every change makes a new one. The bandwidth track feeds its samples to its selector lazily, when a
bin they are in must be decided (every ``bandwidth_step_s``), not at every epoch; the jitter track
keeps the estimator's running sums as Python numbers (an epoch copies them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from virtual_gyro.core.bandwidth import BandwidthSelector
from virtual_gyro.core.stamp_jitter import MIN_COUNT, RESOLUTION_S, StampJitter


@dataclass(frozen=True, slots=True)
class BandwidthTrack:
    """A fork of the selector, and the accepted samples (sensor, body stamp, body-frame rate) after
    the ones it was fed; ``decided``: its :meth:`level_at` results by the last bin they close (a
    replay cut back to an epoch takes up its track again: a bin is decided once per track)."""

    selector: BandwidthSelector
    queue: tuple = ()
    decided: dict = field(default_factory=dict, repr=False, compare=False)

    def level_at(self, t_ns: int) -> tuple[int, BandwidthTrack]:
        """The level in force at an epoch stamped ``t_ns`` (every earlier accepted sample added),
        and the track after deciding the bins that end before it."""
        sel = self.selector
        st = sel.state
        first = st.next_bin
        if first is None and self.queue:
            first = -(-int(self.queue[0][1]) // sel.step_ns)
        last = -(-int(t_ns) // sel.step_ns) - 1
        if first is None or last < first:
            return st.level, self                        # no bin to decide yet
        hit = self.decided.get(last)
        if hit is not None:
            return hit
        twin = sel.fork()
        if self.queue:
            s, b, z = zip(*self.queue, strict=True)
            twin.feed(np.array(s, np.int64), np.array(b, np.int64), np.array(z, float))
        out = self.decided[last] = (twin.level_before(t_ns), BandwidthTrack(twin))
        return out

    def add(self, sensor: list[int], body: list[int], z: np.ndarray) -> BandwidthTrack:
        """The track with an epoch's accepted samples added (the bank sensors' only, once the
        selector has its first bin: the others do not enter its scores)."""
        sel = self.selector
        keep = (range(len(sensor)) if sel.state.next_bin is None
                else [k for k, i in enumerate(sensor) if i in sel.sensors])
        if not keep:
            return self
        return BandwidthTrack(sel, self.queue + tuple((sensor[k], body[k], z[k]) for k in keep))


class JitterTrack:
    """The stamp-jitter estimator's state (core/stamp_jitter.py) per sensor, in Python lists: the
    last two stamps, the sum of (Δ²t)² and its count."""

    __slots__ = ('period', 'fixed', 'p0', 'p1', 'sum', 'count')

    def __init__(self, period: list[float], fixed: float | None, p0: list[int], p1: list[int],
                 sq_sum: list[float], count: list[int]) -> None:
        self.period, self.fixed = period, fixed
        self.p0, self.p1, self.sum, self.count = p0, p1, sq_sum, count

    @classmethod
    def of(cls, est: StampJitter) -> JitterTrack:
        """A copy of the estimator's state now."""
        return cls(est.period_ns.tolist(), est.fixed_variance(), est.prev[:, 0].tolist(),
                   est.prev[:, 1].tolist(), est.sum.tolist(), est.count.tolist())

    def fork(self) -> JitterTrack:
        return JitterTrack(self.period, self.fixed, self.p0[:], self.p1[:], self.sum[:], self.count[:])

    def push(self, i: int, t: int) -> float:
        """σ_t² (s²) in force at sensor ``i``'s sample stamped ``t``, counting it: the arithmetic of
        :meth:`StampJitter.variance` on one sample, in the same order (the same numbers)."""
        if self.fixed is not None:
            return self.fixed
        p0, p1 = self.p0[i], self.p1[i]
        s, c = self.sum[i], self.count[i]
        if p0 >= 0:
            T = self.period[i]
            g1, g2 = float(p1 - p0), float(t - p1)
            if abs(g1 - T) < 0.5 * T and abs(g2 - T) < 0.5 * T:
                d = min(max(g2 - g1, -0.5 * T), 0.5 * T)
                s, c = s + d * d, c + 1
        self.sum[i], self.count[i], self.p0[i], self.p1[i] = s, c, p1, t
        var = s / max(c, 1) / 6.0 * 1e-18 if c >= MIN_COUNT else 0.0
        return var if var >= RESOLUTION_S ** 2 else 0.0

    def restore(self, i: int, other: JitterTrack) -> None:
        """Sensor ``i``'s state as in ``other`` (a sample taken back)."""
        self.p0[i], self.p1[i] = other.p0[i], other.p1[i]
        self.sum[i], self.count[i] = other.sum[i], other.count[i]
