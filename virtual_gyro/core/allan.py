"""Allan variance: the τ grid, OADEV and Allan covariance, EDF, bias stability.

Conventions: rates ``y`` sampled every ``dt`` seconds; the angle ``θ_k = dt·Σ_{i<k} y_i`` is the
phase; the overlapping Allan variance at cluster size ``m`` (τ = m·dt) is
``σ²(τ) = <(θ_{k+2m} − 2θ_{k+m} + θ_k)²> / (2τ²)`` (IEEE Std 952 Annex C), computed from the
cumulative sum, O(n) per τ. The Allan covariance of two channels replaces the square by the
product of their second differences (Vaccaro & Zaki 2017).

The IEEE Std 952 model is in :mod:`virtual_gyro.core.ieee952`, its weighted fit in
:mod:`virtual_gyro.core.allan_fit`, the χ² quantiles and intervals in :mod:`virtual_gyro.core.chi2`.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

# re-exported for core/faults.py until it imports from core.chi2

#: cluster sizes at or above this use a phase decimated by a power of two (partial overlap)
_FULL_OVERLAP_MAX = 32


# ---------------------------------------------------------------------------- the τ grid

def _stride(m: int) -> int:
    """Phase decimation for cluster size m: 1 below 32, else the power of two ≤ m/16."""
    if m < _FULL_OVERLAP_MAX:
        return 1
    return 1 << int(math.floor(math.log2(m / 16.0)))


def phase_stride(m: int) -> int:
    """The decimation of the phase used for cluster size m: the power of two ≤ m/16 that divides m."""
    s = _stride(m)
    while m % s:
        s //= 2
    return s


def cluster_sizes(n: int, per_decade: int = 10, max_fraction: float = 0.25) -> np.ndarray:
    """Cluster sizes m = 1 … max_fraction·n: every integer up to 10, then log-spaced with
    ``per_decade`` points a decade, and every power of two (the octave grid of most Allan tools:
    the calibration's curve is held at the τ others measure it at). Large m are rounded to a
    multiple of their decimation stride (≤ 1/32 relative change; a power of two stays itself)."""
    m_max = int(max_fraction * n)
    if m_max < 1:
        return np.zeros(0, dtype=np.int64)
    dense = np.arange(1, min(m_max, 10) + 1)
    if m_max > 10:
        k = int(math.ceil(per_decade * math.log10(m_max / 10.0))) + 1
        octave = 2.0 ** np.arange(4, int(math.log2(m_max)) + 1)
        dense = np.concatenate([dense, np.round(np.logspace(1.0, math.log10(m_max), k)), octave])
    out = set()
    for m in np.unique(dense.astype(np.int64)):
        s = _stride(int(m))
        out.add(int(s * round(m / s)))
    return np.asarray(sorted(m for m in out if 1 <= m <= m_max), dtype=np.int64)


# ---------------------------------------------------------------------------- estimation

def _phases(blocks: Sequence[np.ndarray], dt: float, mean: np.ndarray) -> np.ndarray:
    """(n+1, C) phase θ from column blocks of (n, C_b) rates, the mean removed (for precision)."""
    n = len(blocks[0])
    th = np.empty((n + 1, len(mean)))
    th[0] = 0.0
    c0 = 0
    for b in blocks:
        np.subtract(b, mean[c0:c0 + b.shape[1]], out=th[1:, c0:c0 + b.shape[1]])
        c0 += b.shape[1]
    np.cumsum(th[1:], axis=0, out=th[1:])
    th *= dt
    return th


def _blocks(seg) -> list[np.ndarray]:
    parts = list(seg) if isinstance(seg, (list, tuple)) else [seg]
    return [np.asarray(p, dtype=float).reshape(len(p), -1) for p in parts]


@dataclass
class AllanCovariance:
    """Overlapping Allan variance of C channels (and covariance of some) on a τ grid.

    ``avar`` (T, C) holds σ²; ``cov`` (T, K, K) the Allan covariance of the channels
    ``cross_idx`` (None when none was asked); ``count[k]`` is the number of second differences
    summed at ``tau[k]``; ``seg_n`` are the segment lengths (samples), from which the EDF is
    computed.
    """

    tau: np.ndarray
    m: np.ndarray
    dt: float
    avar: np.ndarray
    count: np.ndarray
    seg_n: tuple[int, ...]
    cov: np.ndarray | None = None
    cross_idx: tuple[int, ...] = ()

    @property
    def adev(self) -> np.ndarray:
        """(T, C) Allan deviations."""
        return np.sqrt(self.avar)

    def covariance(self, i: int, j: int) -> np.ndarray:
        """(T,) Allan covariance of channels i and j (both in ``cross_idx``)."""
        pos = {c: k for k, c in enumerate(self.cross_idx)}
        return self.cov[:, pos[i], pos[j]]


#: samples per block of the inner loop (keeps the second differences in cache)
_BLOCK = 16384


def second_difference_sums(t: np.ndarray, q: int, k0: int, k1: int, sub: np.ndarray | None, kc: int,
                           scratch: dict) -> tuple[np.ndarray, np.ndarray]:
    """Σ_k d_k² per channel and Σ_k d_kᵀd_k of the first ``kc`` channels (or of the channels
    ``sub``), d_k = θ_{k+2q} − 2θ_{k+q} + θ_k for k in [k0, k1), in cache-sized blocks.
    ``scratch``: per-thread buffers, reused across calls."""
    acc = np.zeros(t.shape[1])
    g = np.zeros((kc, kc))
    # per-thread scratch: fresh multi-MB temporaries per block would each cost page faults
    lag_buf, d_buf = scratch.get(threading.get_ident(), (None, None))
    if lag_buf is None or lag_buf.shape[0] < _BLOCK + q or lag_buf.shape[1] != t.shape[1]:
        lag_buf = np.empty((_BLOCK + max(q, 64), t.shape[1]))
        d_buf = np.empty((_BLOCK, t.shape[1]))
        scratch[threading.get_ident()] = (lag_buf, d_buf)
    for b0 in range(k0, k1, _BLOCK):
        b1 = min(k1, b0 + _BLOCK)
        # θ_{k+q} − θ_k, then θ_{k+2q} − 2θ_{k+q} + θ_k
        lag = np.subtract(t[b0 + q:b1 + 2 * q], t[b0:b1 + q], out=lag_buf[:b1 - b0 + q])
        d = np.subtract(lag[q:], lag[:-q], out=d_buf[:b1 - b0])
        acc += np.einsum('ij,ij->j', d, d)
        if kc:
            dk = d[:, :kc] if sub is None else d[:, sub]
            g += dk.T @ dk
    return acc, g


def allan_covariance(segments: Sequence[np.ndarray], dt: float, m: np.ndarray | None = None,
                     cross: bool | Sequence[int] = False, progress=None) -> AllanCovariance:
    """Overlapping Allan variance of uniformly sampled rates, and the Allan covariance of the
    channels in ``cross`` (True: all).

    ``segments``: arrays (n_i, C) of rates, each uniformly sampled at ``dt`` (or lists of
    column blocks (n_i, C_b), taken side by side without a copy); the sums of
    squared second differences and their counts are pooled over segments. For m ≥ 32 the
    phase is decimated by a power of two s ≤ m/16 (k stepped by s: ≥ 16 overlapping starts per
    cluster), which leaves the estimate unbiased and its variance within about 1% of the full
    overlap, for a cost O(n/s).
    """
    segs = [b for b in (_blocks(s) for s in segments) if len(b[0]) >= 3]
    if not segs:
        raise ValueError('no segment long enough for an Allan variance')
    c = sum(b.shape[1] for b in segs[0])
    cross_idx = tuple(range(c)) if cross is True else tuple(int(i) for i in (cross or ()))
    kc = len(cross_idx)
    sub = np.asarray(cross_idx, dtype=np.intp)
    leading = cross_idx == tuple(range(kc))  # the cross channels come first: a slice, no copy
    n_max = max(len(s[0]) for s in segs)
    if m is None:
        m = cluster_sizes(n_max)
    m = np.asarray(m, dtype=np.int64)
    total = sum(len(s[0]) for s in segs)
    mean = sum(np.concatenate([b.sum(axis=0) for b in s]) for s in segs) / total
    sq = np.zeros((len(m), c))
    gram = np.zeros((len(m), kc, kc))
    count = np.zeros(len(m), dtype=np.int64)
    scratch: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for seg in segs:
        th = _phases(seg, dt, mean)
        seg_len = len(seg[0])
        pyramid = {1: th}
        plan = []
        for k, mk in enumerate(m):
            mk = int(mk)
            if 2 * mk > seg_len:
                continue
            s = phase_stride(mk)
            if s not in pyramid:
                prev = max(p for p in pyramid if p < s and s % p == 0)
                pyramid[s] = np.ascontiguousarray(pyramid[prev][:: s // prev])
            plan.append((k, pyramid[s], mk // s))

        def one(task, sub=sub, kc=kc, leading=leading):
            k, t, q = task
            n_d = t.shape[0] - 2 * q
            acc, g = second_difference_sums(t, q, 0, n_d, sub if kc and not leading else None, kc, scratch)
            return k, n_d, acc, g

        # numpy releases the GIL in the block operations: two threads use both cores
        if len(plan) > 4 and seg_len * c > 200_000 and (os.cpu_count() or 1) > 1:
            with ThreadPoolExecutor(max_workers=2) as pool:
                done = list(pool.map(one, plan))
        else:
            done = [one(task) for task in plan]
        for k, n_d, acc, g in done:
            sq[k] += acc
            gram[k] += g
            count[k] += n_d
            if progress is not None:
                progress(1)
    keep = count > 0
    tau = m[keep] * dt
    norm = 2.0 * tau**2 * count[keep]
    return AllanCovariance(tau=tau, m=m[keep], dt=dt, avar=sq[keep] / norm[:, None], count=count[keep],
                           seg_n=tuple(len(s[0]) for s in segs),
                           cov=gram[keep] / norm[:, None, None] if kc else None, cross_idx=cross_idx)


def oadev(y: np.ndarray, dt: float, m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of one rate series: (τ, σ(τ))."""
    res = allan_covariance([np.asarray(y, dtype=float).reshape(-1, 1)], dt, m)
    return res.tau, res.adev[:, 0]


# ---------------------------------------------------------------------------- EDF

def edf_oavar(n_phase: np.ndarray | float, m: np.ndarray | float, alpha: int) -> np.ndarray:
    """Equivalent degrees of freedom of the overlapping Allan variance (NIST SP 1065, §5.3).

    ``n_phase`` phase points (samples + 1), cluster size ``m``, power-law noise type ``alpha``.
    """
    big_n = np.asarray(n_phase, dtype=float)
    m = np.asarray(m, dtype=float)
    with np.errstate(divide='ignore', invalid='ignore'):
        if alpha == 2:
            edf = (big_n + 1) * (big_n - 2 * m) / (2 * (big_n - m))
        elif alpha == 1:
            edf = np.exp(np.sqrt(np.maximum(np.log((big_n - 1) / (2 * m)), 0)
                                 * np.log((2 * m + 1) * (big_n - 1) / 4)))
        elif alpha == 0:
            edf = (3 * (big_n - 1) / (2 * m) - 2 * (big_n - 2) / big_n) * 4 * m**2 / (4 * m**2 + 5)
        elif alpha == -1:
            edf = np.where(m == 1, 2 * (big_n - 2) / (2.3 * big_n - 4.9),
                           5 * big_n**2 / (4 * m * (big_n + 3 * m)))
        elif alpha == -2:
            edf = ((big_n - 2) / m * ((big_n - 1) ** 2 - 3 * m * (big_n - 1) + 4 * m**2)
                   / (big_n - 3) ** 2)
        else:
            raise ValueError(f'no EDF for alpha={alpha}')
    return np.where(2 * m < big_n, np.maximum(np.nan_to_num(edf, nan=1.0), 1.0), 0.0)


# ---------------------------------------------------------------------------- bias stability

def bias_stability(segments: Sequence[np.ndarray], dt: float, window_s: float) -> np.ndarray:
    """The paper's "bias stability": std of the rate averaged over windows of ``window_s``.

    Non-overlapping windows of max(1, round(window_s/dt)) samples, pooled over segments;
    returns one value per channel (NaN when fewer than 2 windows fit).
    """
    k = max(1, int(round(window_s / dt)))
    means = []
    for seg in segments:
        seg = np.asarray(seg, dtype=float).reshape(len(seg), -1)
        nw = len(seg) // k
        if nw:   # (a window of one sample is its own mean: no copy)
            means.append(seg[:nw] if k == 1 else seg[: nw * k].reshape(nw, k, -1).mean(axis=1))
    if not means:
        return np.full(np.asarray(segments[0]).reshape(len(segments[0]), -1).shape[1], np.nan)
    allm = means[0] if len(means) == 1 else np.concatenate(means, axis=0)
    if len(allm) < 2:
        return np.full(allm.shape[1], np.nan)
    return allm.std(axis=0, ddof=1)
