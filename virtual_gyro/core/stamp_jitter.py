"""Each sensor's header-stamp jitter, estimated from its own stamps as they come. Pure numpy.

A driver stamps sample k at t_k = t_0 + k·T + e_k with white jitter e_k of variance σ_t²; the
second difference Δ²t_k = t_k − 2t_{k−1} + t_{k−2} = e_k − 2e_{k−1} + e_{k−2} has variance 6σ_t²
and no dependence on the rate. The estimate is the running mean of (Δ²t)²/6 over consecutive
stamps whose two gaps are within half a period of the nominal T (a dropped message is skipped),
each clipped to ±T/2. A stamp error δt is a rate error α·δt (α the angular acceleration): the
engine adds σ_t²·R_iᵀ(α̂α̂ᵀ + P_αα)R_i to the sample's measurement noise.

Values below ``RESOLUTION_S`` (stamps on an exact grid, rounded to the ns) count as 0.
"""

from __future__ import annotations

import numpy as np

#: s: a jitter below this is a stamp on an exact grid
RESOLUTION_S = 1e-6
#: second differences needed before the estimate is used
MIN_COUNT = 16


class StampJitter:
    """Per sensor: the last two stamps, the sum of (Δ²t)² and its count."""

    def __init__(self, rate_hz: np.ndarray, fixed_s: float | None) -> None:
        """``fixed_s``: a given jitter for every sensor (None: estimated)."""
        self.period_ns = 1e9 / np.asarray(rate_hz, dtype=float)
        self.fixed = fixed_s
        self.reset()

    def reset(self) -> None:
        n = self.period_ns.size
        self.prev = np.full((n, 2), -1, dtype=np.int64)
        self.sum = np.zeros(n)
        self.count = np.zeros(n, dtype=np.int64)

    def current(self) -> np.ndarray:
        """Each sensor's σ_t² (s²) in force now (as :meth:`variance` gives its next sample)."""
        if self.fixed is not None:
            return np.full(self.period_ns.size, self._fixed_variance())
        return _variance(self.sum, self.count)

    def fixed_variance(self) -> float | None:
        """The given σ_t² (s²) of every sample (None: estimated)."""
        return None if self.fixed is None else self._fixed_variance()

    def _fixed_variance(self) -> float:
        return self.fixed ** 2 if self.fixed >= RESOLUTION_S else 0.0

    @property
    def active(self) -> bool:
        """Whether any sensor may carry a jitter term."""
        return self.fixed is None or self.fixed >= RESOLUTION_S

    def variance(self, sensor: np.ndarray, body: np.ndarray) -> np.ndarray:
        """σ_t² (s²) in force at each sample (sorted by stamp), counting the samples themselves."""
        out = np.zeros(sensor.size)
        if self.fixed is not None:
            out[:] = self._fixed_variance()
            return out
        for i in np.flatnonzero(np.bincount(sensor)):       # the sensors present (np.unique's, no sort)
            sel = np.flatnonzero(sensor == i)
            out[sel] = self._sensor(int(i), body[sel])
        return out

    def _sensor(self, i: int, t: np.ndarray) -> np.ndarray:
        T = self.period_ns[i]
        full = np.concatenate([self.prev[i][self.prev[i] >= 0], t])
        k0 = full.size - t.size                         # index of the first new stamp in full
        d1 = np.diff(full).astype(float)
        ok_gap = np.abs(d1 - T) < 0.5 * T
        d2 = np.diff(d1)
        ok = ok_gap[1:] & ok_gap[:-1]
        sq = np.where(ok, np.clip(d2, -0.5 * T, 0.5 * T) ** 2, 0.0)
        # second difference j (0-based in d2) ends at stamp j + 2 of full
        contrib = np.zeros(full.size)
        cnt = np.zeros(full.size, dtype=np.int64)
        contrib[2:] = sq
        cnt[2:] = ok
        s = np.cumsum(np.concatenate([[self.sum[i]], contrib[k0:]]))[1:]   # in order: batching-exact
        c = self.count[i] + np.cumsum(cnt[k0:])
        self.sum[i], self.count[i] = s[-1], c[-1]
        self.prev[i] = full[-2:] if full.size >= 2 else np.array([-1, full[-1]])
        return _variance(s, c)


def _variance(sq_sum: np.ndarray, count: np.ndarray) -> np.ndarray:
    """σ_t² (s²) from running sums of (Δ²t)² (ns²) and their counts: mean/6, 0 before MIN_COUNT
    second differences and below the resolution."""
    var = np.where(count >= MIN_COUNT, sq_sum / np.maximum(count, 1) / 6.0, 0.0) * 1e-18
    return np.where(var >= RESOLUTION_S ** 2, var, 0.0)
