"""Non-negative least squares for a handful of columns (the Allan fit's terms, the tone floor)."""

from __future__ import annotations

import numpy as np

_SUBSETS: dict[int, list[np.ndarray]] = {}


def nnls_small(a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Non-negative least squares for a handful of columns: the best feasible solution over
    every subset of active columns (exact; 2^p − 1 small normal-equation solves, p ≤ 5)."""
    p = a.shape[1]
    if p not in _SUBSETS:
        _SUBSETS[p] = [np.array([k for k in range(p) if mask >> k & 1]) for mask in range(1, 1 << p)]
    g = a.T @ a
    b = a.T @ y
    yy = float(y @ y)
    best, best_r = np.zeros(p), yy
    for cols in _SUBSETS[p]:
        gs = g[cols[:, None], cols]
        bs = b[cols]
        try:
            x = np.linalg.solve(gs, bs)
        except np.linalg.LinAlgError:
            continue
        if x.min() < 0:
            continue
        rr = yy - float(x @ bs)  # at the LS solution of the subset, xᵀG x = xᵀb
        if rr < best_r:
            best = np.zeros(p)
            best[cols] = x
            best_r = rr
    return best
