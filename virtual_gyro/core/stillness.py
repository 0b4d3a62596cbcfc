"""Still stretches of a recording with motion: where the Allan analysis may look at the noise.

Pure numpy. The common motion of an array is in every sensor alike, so one sensor shows it: a
1-s window is *still* when the standard deviation of that sensor's rate on each axis is below
``factor`` × its per-sample white noise (estimated from first differences in the quietest blocks,
:func:`virtual_gyro.core.mounting.noise_std`). Still windows that join into runs of at least
``min_run_s`` are kept, trimmed by ``trim_s`` at each end (the ends of a hold carry the settling).
For an array, :func:`majority` keeps the times most sensors call still: one sensor's own verdict
can fail (a vibrating mount, or a noise estimate the first differences get wrong).
"""

from __future__ import annotations

import numpy as np

from virtual_gyro.core.mounting import noise_std


def still_intervals(stamp_ns: np.ndarray, gyro: np.ndarray, *, window_s: float = 1.0, factor: float = 1.5,
                    min_run_s: float = 3.0, trim_s: float = 0.5) -> list[tuple[int, int]]:
    """[(start_ns, end_ns), ...] (end exclusive) of the still runs of one sensor's samples."""
    t = np.asarray(stamp_ns, dtype=np.int64)
    g = np.asarray(gyro, dtype=float)
    if t.size < 3:
        return []
    dt = float(np.median(np.diff(t))) * 1e-9
    w = max(2, int(round(window_s / dt)))
    if t.size < w:
        return []
    sig = noise_std(g)
    c1 = np.cumsum(np.pad(g, ((1, 0), (0, 0))), axis=0)
    c2 = np.cumsum(np.pad(g * g, ((1, 0), (0, 0))), axis=0)
    mean = (c1[w:] - c1[:-w]) / w
    var = (c2[w:] - c2[:-w]) / w - mean ** 2
    quiet = (np.sqrt(np.maximum(var, 0.0)) < factor * sig).all(axis=1)      # window k: [k, k + w)
    ok = np.zeros(t.size, dtype=bool)
    starts = np.flatnonzero(quiet)
    if starts.size:    # a sample is still when a quiet window covers it
        cover = np.zeros(t.size + 1, dtype=np.int64)
        np.add.at(cover, starts, 1)
        np.add.at(cover, starts + w, -1)
        ok = np.cumsum(cover)[:-1] > 0
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    out = []
    trim = int(round(trim_s * 1e9))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        t0, t1 = int(t[a]) + trim, int(t[b - 1]) - trim
        if (t[b - 1] - t[a]) * 1e-9 >= min_run_s and t1 > t0:
            out.append((t0, t1))
    return out


def in_intervals(stamp_ns: np.ndarray, intervals: list[tuple[int, int]]) -> np.ndarray:
    """Mask of the stamps inside any of the (start, end) intervals."""
    t = np.asarray(stamp_ns, dtype=np.int64)
    m = np.zeros(t.size, dtype=bool)
    for a, b in intervals:
        m |= (t >= a) & (t < b)
    return m


def majority(per_sensor: list[list[tuple[int, int]]]) -> list[tuple[int, int]]:
    """The (start, end) intervals inside the still intervals of more than half of the sensors."""
    edges = [(a, 1) for iv in per_sensor for a, _ in iv] + [(b, -1) for iv in per_sensor for _, b in iv]
    edges.sort()                                    # at a shared time, ends (-1) before starts
    need = len(per_sensor) // 2 + 1
    out, count, start = [], 0, 0
    for t, d in edges:
        before = count
        count += d
        if before < need <= count:
            start = t
        elif count < need <= before and t > start:
            out.append((start, t))
    return out
