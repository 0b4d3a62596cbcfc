"""Sampling from header stamps: rate, gaps, dropped messages, jitter; uniform segments.

A sensor is taken to sample on a uniform clock; its header stamps are that clock plus jitter.
:func:`analyze_stamps` fits the clock (rate and phase) to the stamps by least squares on the
sample index, the index counting the messages that are missing. Missing messages are then
handled in one of two ways, and the report says which:

- ``resampled``: short gaps (≤ ``max_fill`` samples) are filled on the uniform grid by linear
  interpolation;
- ``split``: at a longer gap the series is split into segments, each analysed on its own grid
  (Allan sums are pooled over segments).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from virtual_gyro.errors import UserError

#: at most this share of out-of-order / duplicate stamps is dropped with a warning
MAX_OUT_OF_ORDER = 0.01
#: gaps of up to this many missing samples are filled by interpolation
MAX_FILL = 5
#: a segment shorter than this many samples is discarded
MIN_SEGMENT = 64


@dataclass
class TimingReport:
    """What the stamps of one topic say (times in s, rate in Hz)."""

    topic: str
    n_messages: int
    rate_hz: float
    duration_s: float
    jitter_s: float                 # rms of stamp residuals about the fitted uniform clock
    n_out_of_order: int = 0         # duplicate or non-increasing stamps, dropped
    n_gaps: int = 0
    n_dropped: int = 0              # messages missing on the fitted clock
    max_gap_s: float = 0.0
    action: str = 'none'            # none | resampled | split | split+resampled
    n_filled: int = 0
    segments: list[tuple[int, int]] = field(default_factory=list)  # grid-index ranges [a, b)
    discarded_samples: int = 0
    t0_ns: int = 0                  # fitted clock: stamp of grid index k = t0_ns + k·dt
    notes: list[str] = field(default_factory=list)
    #: per kept message: its grid index (internal; not written to reports)
    grid_index: np.ndarray = field(default=None, repr=False)
    #: indices into the original message order of the kept messages
    kept: np.ndarray = field(default=None, repr=False)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    def summary(self) -> str:
        s = (f'{self.topic}: {self.n_messages} msgs, {self.rate_hz:.4f} Hz from stamps, '
             f'{self.duration_s:.1f} s, jitter {self.jitter_s * 1e6:.1f} us rms, '
             f'{self.n_gaps} gaps ({self.n_dropped} dropped, max {self.max_gap_s:.3f} s)')
        if self.n_out_of_order:
            s += f', {self.n_out_of_order} out-of-order/duplicate stamps dropped'
        what = {'none': 'used as is', 'resampled': f'resampled ({self.n_filled} samples interpolated)',
                'split': f'split into {len(self.segments)} segments',
                'split+resampled': f'split into {len(self.segments)} segments, '
                                   f'{self.n_filled} samples interpolated'}[self.action]
        return s + f'; {what}'

    def as_dict(self) -> dict:
        return {'rate_hz': float(self.rate_hz), 'messages': int(self.n_messages),
                'duration_s': float(self.duration_s), 'jitter_s': float(self.jitter_s),
                'gaps': int(self.n_gaps), 'dropped': int(self.n_dropped),
                'max_gap_s': float(self.max_gap_s), 'out_of_order': int(self.n_out_of_order),
                'action': self.action, 'interpolated': int(self.n_filled),
                'segments': [[int(a), int(b)] for a, b in self.segments],
                'discarded_samples': int(self.discarded_samples)}


def _fit_clock(stamp_s: np.ndarray, dt0: float) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Grid index per stamp, clock period and offset, residuals (s)."""
    dt = dt0
    d = np.diff(stamp_s)
    idx = None
    off = 0.0
    for _ in range(2):
        steps = np.rint(d / dt)
        np.maximum(steps, 1.0, out=steps)
        k = np.empty(len(stamp_s))
        k[0] = 0.0
        np.cumsum(steps, out=k[1:])
        km = k.mean()
        sm = stamp_s.mean()
        kc = k - km
        dt = float(np.dot(kc, stamp_s - sm) / np.dot(kc, kc))
        off = sm - dt * km
        idx = k
    resid = stamp_s - (off + dt * idx)
    return idx.astype(np.int64), dt, off, resid


def analyze_stamps(stamp_ns: np.ndarray, topic: str = '', *, max_fill: int = MAX_FILL,
                   min_segment: int = MIN_SEGMENT) -> TimingReport:
    """Detect rate, gaps, drops and jitter from header stamps; plan the uniform segments.

    Raises :class:`UserError` when the stamps cannot give a clock (fewer than 3 messages,
    more than 1% out of order, no positive interval).
    """
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    n = len(stamp_ns)
    if n < 3:
        raise UserError(f'{topic}: only {n} messages, too short for the analysis')
    prev_max = np.maximum.accumulate(np.concatenate([[np.iinfo(np.int64).min], stamp_ns[:-1]]))
    kept = np.flatnonzero(stamp_ns > prev_max)
    n_bad = n - len(kept)
    if n_bad > MAX_OUT_OF_ORDER * n:
        raise UserError(f'{topic}: header stamps are not monotonic ({n_bad} of {n} messages '
                        f'out of order or duplicated)')
    st = stamp_ns[kept]
    base = int(st[0])
    rel = (st - base) * 1e-9
    d = np.diff(rel)
    if len(d) < 2 or not np.median(d) > 0:
        raise UserError(f'{topic}: header stamps do not advance')
    idx, dt, off, resid = _fit_clock(rel, float(np.median(d)))
    steps = np.diff(idx)
    gap_at = np.flatnonzero(steps > 1)
    rep = TimingReport(topic=topic, n_messages=n, rate_hz=1.0 / dt,
                       duration_s=float(rel[-1] - rel[0]), jitter_s=float(np.std(resid)),
                       n_out_of_order=n_bad, n_gaps=len(gap_at),
                       n_dropped=int((steps[gap_at] - 1).sum()),
                       max_gap_s=float(d[gap_at].max()) if len(gap_at) else 0.0,
                       t0_ns=base + int(round(off * 1e9)), grid_index=idx, kept=kept)
    if n_bad:
        rep.notes.append(f'{topic}: {n_bad} out-of-order or duplicate stamps dropped')
    if rep.jitter_s > 0.25 * dt:
        rep.notes.append(f'{topic}: stamp jitter {rep.jitter_s * 1e3:.2f} ms is over a quarter of the '
                         f'sample period; drop detection is unreliable')
    # split at long gaps, fill short ones
    cuts = [int(i) for i in gap_at if steps[i] - 1 > max_fill]
    bounds = [0] + [c + 1 for c in cuts] + [len(idx)]
    segs = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        ga, gb = int(idx[a]), int(idx[b - 1]) + 1
        if gb - ga >= min_segment:
            segs.append((ga, gb))
        else:
            rep.discarded_samples += b - a
    if not segs:
        raise UserError(f'{topic}: no stretch of at least {min_segment} samples without a long gap')
    rep.segments = segs
    in_seg = np.zeros(len(idx), dtype=bool)
    for ga, gb in segs:
        in_seg |= (idx >= ga) & (idx < gb)
    rep.n_filled = int(sum(gb - ga for ga, gb in segs) - in_seg.sum())
    if cuts:
        rep.action = 'split+resampled' if rep.n_filled else 'split'
    elif rep.n_filled:
        rep.action = 'resampled'
    if rep.discarded_samples:
        rep.notes.append(f'{topic}: {rep.discarded_samples} samples in segments shorter than '
                         f'{min_segment} samples discarded')
    return rep


def uniform_segments(rep: TimingReport, data: np.ndarray) -> list[np.ndarray]:
    """The planned segments of ``data`` (M, C) (original message order) on the uniform grid."""
    x = np.asarray(data, dtype=float)
    if len(rep.kept) != len(x):
        x = x[rep.kept]
    x = x.reshape(len(x), -1)
    idx = rep.grid_index
    out = []
    for ga, gb in rep.segments:
        a, b = np.searchsorted(idx, [ga, gb])
        ii = idx[a:b] - ga
        if len(ii) == gb - ga:
            out.append(x[a:b])
            continue
        grid = np.arange(gb - ga)
        out.append(np.stack([np.interp(grid, ii, x[a:b, c]) for c in range(x.shape[1])], axis=1))
    return out


def segment_times(rep: TimingReport, epoch_ns: int) -> list[float]:
    """Start time (s after ``epoch_ns``) of each planned segment on the fitted clock."""
    return [(rep.t0_ns - epoch_ns) * 1e-9 + ga * rep.dt_s for ga, _ in rep.segments]


def common_grid(starts: Sequence[Sequence[float]], segs: Sequence[Sequence[np.ndarray]],
                dts: Sequence[float], ref: int = 0) -> list[np.ndarray]:
    """Put N sensors' uniform segments on one grid (the reference sensor's) for cross analysis.

    ``starts[i][s]`` start time of segment s of sensor i (its first sample's time, s),
    ``segs[i][s]`` (n, C) rates, ``dts[i]`` the period. Each sensor's integrated angle is
    interpolated linearly to the grid's sample boundaries, so window averages are kept. Returns
    arrays (n_k, N·C) over the stretches that every sensor covers.
    """
    dt = dts[ref]
    # intervals covered by each sensor (sample boundaries)
    cover = [[(t - dts[i] / 2, t + (len(x) - 0.5) * dts[i]) for t, x in zip(starts[i], segs[i], strict=True)]
             for i in range(len(segs))]
    common = cover[0]
    for cv in cover[1:]:
        nxt = []
        for a0, b0 in common:
            for a1, b1 in cv:
                a, b = max(a0, a1), min(b0, b1)
                if b - a > 2 * dt:
                    nxt.append((a, b))
        common = nxt
    out = []
    for a, b in common:
        # align to the reference sensor's sample boundaries
        t_ref0 = next(t for (t, x) in zip(starts[ref], segs[ref], strict=True)
                      if t - dt / 2 <= a + 1e-9 and a < t + len(x) * dt)
        k0 = int(np.ceil((a - (t_ref0 - dt / 2)) / dt - 1e-6))
        edge0 = t_ref0 - dt / 2 + k0 * dt
        nk = int(np.floor((b - edge0) / dt + 1e-6))
        if nk < 3:
            continue
        edges = edge0 + dt * np.arange(nk + 1)
        cols = []
        for i in range(len(segs)):
            for t, x in zip(starts[i], segs[i], strict=True):
                lo, hi = t - dts[i] / 2, t + (len(x) - 0.5) * dts[i]
                if lo <= edges[0] + 1e-9 and edges[-1] <= hi + 1e-9:
                    break
            e_i = lo + dts[i] * np.arange(len(x) + 1)
            th = np.zeros((len(x) + 1, x.shape[1]))
            np.cumsum(x * dts[i], axis=0, out=th[1:])
            th_g = np.stack([np.interp(edges, e_i, th[:, c]) for c in range(x.shape[1])], axis=1)
            cols.append(np.diff(th_g, axis=0) / dt)
        out.append(np.concatenate(cols, axis=1))
    return out
