"""The step memo of the live filter (core/replay_memo.py): bounded in bytes, least recently used first."""

from __future__ import annotations

import numpy as np

from virtual_gyro.core.replay_memo import StepMemo, step_key


def _put(memo: StepMemo, k: int, d: int = 18) -> None:
    """A step of a d-state filter with one sample (H 3×d, K d×3, P d×d, S⁻¹ 3×3) under key k."""
    memo.put(step_key(k, 5_000_000, 0, 1, 7), np.zeros((3, d)), np.zeros((d, 3)), np.eye(d), np.eye(3), None)


def test_memo_drops_the_least_recently_used_steps_beyond_its_bytes():
    """Four steps where three fit: the one not looked up since it was kept goes; a lookup keeps a step."""
    d = 18
    size = (2 * d * 3 + d * d + 9) * 8
    memo = StepMemo(max_bytes=3 * size)
    for k in (1, 2, 3):
        _put(memo, k, d)
    assert memo.bytes == 3 * size
    assert memo.get(step_key(1, 5_000_000, 0, 1, 7)) is not None          # 1 is now the most recent
    _put(memo, 4, d)
    kept = sorted(key[0] for key in memo.steps)
    assert kept == [1, 3, 4], f'kept {kept}: the least recently used (2) should have gone'
    assert memo.bytes == 3 * size and memo.hits == 1
    assert memo.get(step_key(2, 5_000_000, 0, 1, 7)) is None and memo.misses == 1


def test_memo_keeps_a_step_put_again_once():
    """The same key kept again replaces its step (its bytes counted once)."""
    d = 18
    memo = StepMemo()
    _put(memo, 1, d)
    first = memo.bytes
    _put(memo, 1, d)
    assert len(memo.steps) == 1 and memo.bytes == first
