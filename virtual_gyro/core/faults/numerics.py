"""The detector's numeric kernels: row-wise reductions, quadratic forms, run lengths, the
baseline's exponential mean, the χ²(3) tail. Pure numpy."""

from __future__ import annotations

import math

import numpy as np

from virtual_gyro.core.chi2 import chi2_upper_quantile


def all3(b: np.ndarray) -> np.ndarray:
    """``b.all(axis=1)`` for (k, 3) booleans, column-wise (numpy reduces a short last axis slowly)."""
    return b[:, 0] & b[:, 1] & b[:, 2]


def any3(b: np.ndarray) -> np.ndarray:
    """``b.any(axis=1)`` for (k, 3) booleans, column-wise."""
    return b[:, 0] | b[:, 1] | b[:, 2]


def sq(x: np.ndarray) -> np.ndarray:
    """Row-wise squared norms of (k, 3)."""
    return np.einsum('ka,ka->k', x, x)


def quad(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """v_kᵀ M_k v_k for (k, 3) and (k, 3, 3): one einsum for a few rows, two (faster) on long blocks."""
    if v.shape[0] < 64:
        return np.einsum('ka,kab,kb->k', v, M, v)
    return np.einsum('ka,ka->k', v, np.einsum('kab,kb->ka', M, v))


def chi2_3(q: float) -> float:
    """The χ²(3) upper-tail quantile (scipy's ``chdtri(3, q)``, without importing scipy)."""
    return float(chi2_upper_quantile(np.array([3.0]), q)[0])


def run_lengths(flag: np.ndarray, carry: int) -> np.ndarray:
    """Length of the run of True ending at each element (carry: the run before element 0)."""
    flag = np.asarray(flag, dtype=bool)
    if not flag.size:
        return np.zeros(0, dtype=np.int64)
    idx = np.arange(flag.size)
    last_false = np.where(~flag, idx, -1)
    np.maximum.accumulate(last_false, out=last_false)
    run = idx - last_false
    run = np.where(last_false < 0, run + int(carry), run)
    return np.where(flag, run, 0).astype(np.int64)


def ewma(x: np.ndarray, b0: np.ndarray, alpha: float, n0: float) -> np.ndarray:
    """Exponential mean b_k = b_{k-1} + α_k (x_k − b_{k-1}), α_k = max(α, 1/(n0 + k)) (a plain mean
    while fewer than 1/α samples are in); returns b after each sample."""
    m = x.shape[0]
    b0 = np.asarray(b0, float)
    k = n0 + 1 + np.arange(m)
    npl = int(np.sum(1.0 / k > alpha))
    y = np.empty_like(x)
    if npl:
        y[:npl] = (b0 * n0 + np.cumsum(x[:npl], axis=0)) / k[:npl, None]
    bs = y[npl - 1] if npl else b0
    if npl < m:
        y[npl:] = ewma_fixed(x[npl:], alpha, bs)
    return y


def ewma_fixed(x: np.ndarray, alpha: float, y0: np.ndarray) -> np.ndarray:
    """y_k = (1 − α) y_{k−1} + α x_k from y_0, for k = 1..m, as y_k = aᵏ (y_0 + α Σ_{j≤k} a⁻ʲ x_j)
    (a = 1 − α) in runs short enough that a⁻ʲ stays ≤ 1e4 (rounding ≲ 1e-12 relative)."""
    a = 1.0 - alpha
    run = x.shape[0] if a >= 1.0 else max(1, int(math.log(1e4) / -math.log(a)))
    out = np.empty_like(x)
    y = np.asarray(y0, dtype=float)
    for s0 in range(0, x.shape[0], run):
        xb = x[s0:s0 + run]
        p = a ** np.arange(1, xb.shape[0] + 1, dtype=float)
        out[s0:s0 + xb.shape[0]] = p[:, None] * (y + alpha * np.cumsum(xb / p[:, None], axis=0))
        y = out[s0 + xb.shape[0] - 1]
    return out
