"""The covariance side of the publish-ahead replay's updates, kept for reuse. Pure numpy.

In a Kalman update the gain K, the posterior P⁺ and the innovation covariance S depend on the prior
P, the transition (Δt, bandwidth level) and the epoch's sensors (H, R), not on the samples, as long
as R has no stamp-jitter term (which depends on α̂). At steady state every checkpoint the replay
starts from carries the same P (the committed pass's frozen periodic P⁺, copied bit for bit), and
the replay's epochs repeat the same few (Δt, sensors) steps: their P⁺, K and S⁻¹ blocks are computed
once and then looked up, leaving the state side (x⁻ = Φx, x⁺ = x⁻ + K(y − Hx⁻)): the same numbers
as computing them again. A covariance is identified by a token: a hash of its bytes for a
checkpoint's, a serial number for one the memo made. Bounded: cleared when full.
"""

from __future__ import annotations

from itertools import count
from typing import NamedTuple

import numpy as np


class CovStep(NamedTuple):
    """One update's covariance side: H of its sensors, the gain, P⁺ (and its token), the innovation
    covariance's inverse S⁻¹ (one sample) or the inverses of its per-sample 3 × 3 blocks."""

    H: np.ndarray
    K: np.ndarray
    P: np.ndarray
    token: int
    Sinv: np.ndarray | None      # (3, 3), one sample
    blocks: np.ndarray | None    # (s, 3, 3), several


class StepMemo:
    """(prior token, Δt ns, level, sensor mask) → :class:`CovStep`, at most ``entries`` of them."""

    def __init__(self, entries: int = 128) -> None:
        self.entries = entries
        self.steps: dict[tuple[int, int, int, int], CovStep] = {}
        self._serial = count(1)
        self.hits = 0
        self.misses = 0

    @staticmethod
    def token_of(P: np.ndarray) -> int:
        """A checkpoint covariance's token: equal bytes, equal token (a negative number)."""
        return -abs(hash(P.tobytes())) - 1

    def get(self, key: tuple[int, int, int, int]) -> CovStep | None:
        step = self.steps.get(key)
        if step is None:
            self.misses += 1
        else:
            self.hits += 1
        return step

    def put(self, key: tuple[int, int, int, int], H: np.ndarray, K: np.ndarray, P: np.ndarray,
            Sinv: np.ndarray | None, blocks: np.ndarray | None) -> CovStep:
        if len(self.steps) >= self.entries:
            self.steps.clear()
        step = self.steps[key] = CovStep(H, K, P, next(self._serial), Sinv, blocks)
        return step
