"""The covariance side of the live filter's updates, kept for reuse by the publish-ahead replay and
the committed pass. Pure numpy.

In a Kalman update the gain K, the posterior P⁺ and the innovation covariance S depend on the prior
P, the transition (Δt, bandwidth level) and the epoch's sensors (H, R), not on the samples, as long
as R has no stamp-jitter or residual-gain term (which depend on the state). Each epoch is computed
first by a replay (core/ahead.py), from a checkpoint of the committed pass, and later again by the
committed pass and by the replays from newer checkpoints, from the same P (the same arithmetic on
the same samples: the same bits) wherever the same samples were accepted. Its P⁺, K and S⁻¹ blocks
are computed once and then looked up, leaving the state side (x⁻ = Φx, x⁺ = x⁻ + K(y − Hx⁻)): the
same numbers as computing them again. A covariance is identified by a token: a hash of its bytes for
one of unknown origin (a checkpoint's, the committed pass's at a call's start), a serial number for
one the memo made (the committed pass and its checkpoints carry it on). Thread-safe (the committed
pass may run in a thread of its own, core/live_commit.py).

Bounded in bytes (:data:`MEMO_BYTES`), the least recently used steps go first: the memo must hold
every step from the checkpoint in use to the newest epoch replayed, which the committed pass has still
to take (at 16 x 400 Hz with 200-ms batches, about 300 steps of 29-71 kB: 15 MB); on the fast path
the replays take the committed pass's frozen gains and need none.
"""

from __future__ import annotations

import threading
from itertools import count
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.filter import inverse_blocks, predict, predict_state, update_with_inverse

#: the memo's size bound (its steps' H, K, P⁺ and S⁻¹ arrays)
MEMO_BYTES = 32 << 20

#: (P's token, Δt ns, bandwidth level, sensor mask, R's token): one step's covariance side
StepKey = tuple[int, int, int, int, int]


def step_key(p_token: int, dt_ns: int, level: int, mask: int, r_token: int) -> StepKey:
    """The :data:`StepKey` of one update: the replay and the committed pass must build it alike."""
    return (p_token, dt_ns, level, mask, r_token)


class CovStep(NamedTuple):
    """One update's covariance side: H of its sensors, the gain, P⁺ (and its token), the innovation
    covariance's inverse S⁻¹ (one sample) or the inverses of its per-sample 3 × 3 blocks."""

    H: np.ndarray
    K: np.ndarray
    P: np.ndarray
    token: int
    Sinv: np.ndarray | None      # (3, 3), one sample
    blocks: np.ndarray | None    # (s, 3, 3), several


class MemoUpdate(NamedTuple):
    """:meth:`StepMemo.update`'s result: x⁺, P⁺, the gain, the innovation, the inverse S blocks
    (s, 3, 3) and P⁺'s token."""

    x: np.ndarray
    P: np.ndarray
    K: np.ndarray
    nu: np.ndarray
    blocks: np.ndarray
    token: int


class StepMemo:
    """(prior token, Δt ns, level, sensor mask, R token) → :class:`CovStep`, at most ``max_bytes`` of
    them, in the order of their last use (the least recent first)."""

    def __init__(self, max_bytes: int = MEMO_BYTES) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self.steps: dict[StepKey, CovStep] = {}
        self._serial = count(1)
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    @staticmethod
    def token_of(P: np.ndarray) -> int:
        """A checkpoint covariance's token: equal bytes, equal token (a negative number)."""
        return -abs(hash(P.tobytes())) - 1

    def get(self, key: StepKey) -> CovStep | None:
        """The step of ``key`` (None: not kept), now the most recently used."""
        with self._lock:
            step = self.steps.pop(key, None)
            if step is None:
                self.misses += 1
                return None
            self.hits += 1
            self.steps[key] = step          # (dicts keep insertion order: to the end)
        return step

    def put(self, key: StepKey, H: np.ndarray, K: np.ndarray, P: np.ndarray,
            Sinv: np.ndarray | None, blocks: np.ndarray | None) -> CovStep:
        step = CovStep(H, K, P, next(self._serial), Sinv, blocks)
        with self._lock:
            steps = self.steps
            old = steps.pop(key, None)
            if old is not None:
                self.bytes -= _size(old)
            steps[key] = step
            self.bytes += _size(step)
            while self.bytes > self.max_bytes and len(steps) > 1:     # the least recently used first
                self.bytes -= _size(steps.pop(next(iter(steps))))
        return step

    def update(self, key: StepKey, x: np.ndarray, P: np.ndarray, Phi: np.ndarray | None,
               Qd: np.ndarray | None, H: np.ndarray, R: np.ndarray, y: np.ndarray, motion: slice
               ) -> MemoUpdate:
        """Predict (Φ, Q_d; None: the same stamp) and update (paper eqs. 9-11) from (x, P) whose
        step ``key`` is :data:`StepKey`: the covariance side from the memo, or
        computed (the arithmetic of the exact filter) and kept."""
        step = self.get(key)
        if step is not None:
            x = predict_state(x, Phi, motion)
            nu = y - step.H @ x
            blocks = step.Sinv[None] if step.blocks is None else step.blocks
            return MemoUpdate(x + step.K @ nu, step.P, step.K, nu, blocks, step.token)
        if Qd is not None:
            x, P = predict(x, P, Phi, Qd, motion)
        sz = y.size // 3
        x, P, K, nu, S, Sinv = update_with_inverse(x, P, H, R, y, inverse=sz == 1)
        blocks = None if sz == 1 else inverse_blocks(S, sz)
        step = self.put(key, H, K, P, Sinv, blocks)
        return MemoUpdate(x, P, K, nu, Sinv[None] if blocks is None else blocks, step.token)


class LaterPut:
    """A step memo's stand-in for an epoch that a cut is expected to take back (the reference
    sample's epoch alone, its siblings due: core/ahead.py): it looks steps up in ``memo`` but keeps
    its one put for later (:meth:`commit`, when the epoch was kept after all), so that a step that
    nobody will take costs no copy into the memo and evicts none. Until then its P has no token."""

    def __init__(self, memo: StepMemo) -> None:
        self.memo = memo
        self.args: tuple | None = None

    def get(self, key: StepKey) -> CovStep | None:
        return self.memo.get(key)

    def put(self, key: StepKey, H: np.ndarray, K: np.ndarray, P: np.ndarray,
            Sinv: np.ndarray | None, blocks: np.ndarray | None) -> CovStep:
        self.args = (key, H, K, P, Sinv, blocks)
        return CovStep(H, K, P, None, Sinv, blocks)

    def commit(self, r_token: int | None) -> int | None:
        """Put the kept step into the memo now (while R is still the key's ``r_token``): its token."""
        if self.args is None or self.args[0][-1] != r_token:
            return None
        return self.memo.put(*self.args).token


def _size(step: CovStep) -> int:
    """The bytes a step holds (H counted too: the engine's cache of it is dropped with a new R)."""
    return (step.H.nbytes + step.K.nbytes + step.P.nbytes + (step.Sinv.nbytes if step.Sinv is not None else 0)
            + (step.blocks.nbytes if step.blocks is not None else 0))
