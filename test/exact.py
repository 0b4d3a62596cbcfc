"""Exact comparisons of large data that fail fast and briefly.

``assert big_a == big_b`` makes pytest diff the two operands (difflib over megabytes of repr, which
with ``CI=true`` is not even truncated): minutes of work to print a wall of text. These helpers find
the first difference with numpy and fail with one line: where, and a short excerpt of both sides.
"""

from __future__ import annotations

import numpy as np
import pytest

EXCERPT = 16  # bytes shown around the first difference


def first_difference(a: bytes, b: bytes) -> int | None:
    """Offset of the first differing byte (the shorter length if one is a prefix), None if equal."""
    n = min(len(a), len(b))
    neq = np.flatnonzero(np.frombuffer(a, np.uint8, n) != np.frombuffer(b, np.uint8, n))
    if neq.size:
        return int(neq[0])
    return None if len(a) == len(b) else n


def describe_difference(a: bytes, b: bytes, what: str) -> str | None:
    """'<what>: first difference at byte k of n: <hex> vs <hex>', or None if a == b."""
    at = first_difference(a, b)
    if at is None:
        return None
    lo = max(0, at - EXCERPT // 2)
    ex_a, ex_b = a[lo:lo + EXCERPT].hex(' '), b[lo:lo + EXCERPT].hex(' ')
    sizes = f'{len(a)} bytes' if len(a) == len(b) else f'{len(a)} vs {len(b)} bytes'
    return f'{what}: first difference at byte {at} of {sizes}; from byte {lo}: {ex_a} | {ex_b}'


def assert_same_bytes(a: bytes, b: bytes, what: str) -> None:
    """Fail (one line, no pytest diff) at the first byte where a and b differ."""
    msg = describe_difference(a, b, what)
    if msg is not None:
        pytest.fail(msg, pytrace=False)


def first_array_difference(a: np.ndarray, b: np.ndarray, what: str) -> str | None:
    """'<what>: shape … vs …' or '<what>[i]: x vs y (k of n rows differ)' for the first differing row."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return f'{what}: shape {a.shape} vs {b.shape}'
    rows = a.reshape(a.shape[0], -1) if a.ndim else a.reshape(1, 1)
    other = b.reshape(rows.shape)
    bad = np.flatnonzero(np.any((rows != other) & ~(np.isnan(rows) & np.isnan(other))
                                if rows.dtype.kind == 'f' else rows != other, axis=1))
    if not bad.size:
        return None
    i = int(bad[0])
    return f'{what}[{i}]: {rows[i].tolist()} vs {other[i].tolist()} ({bad.size} of {len(rows)} rows differ)'
