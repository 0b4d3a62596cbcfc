"""χ² quantiles and intervals without scipy: the EDF intervals of Allan variances and the
detector's thresholds.

``chi2_upper_quantile`` is scipy's ``chdtri`` (Wilson–Hilferty start, Newton on the regularized
incomplete gamma tail); ``chi2_interval`` the χ² confidence interval of a variance from its EDF
(NIST SP 1065, §5.3).
"""

from __future__ import annotations

import functools
import math

import numpy as np

#: above this many degrees of freedom the Wilson–Hilferty quantile is used as is (relative error
#: < 2e-6 for tail probabilities 2.5%..97.5%, < 3e-5 at 1e-4)
_WH_NU = 1.0e3


def _gamma_tails(a: np.ndarray, y: np.ndarray, lga: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Regularized incomplete gamma (P, Q) at (a, y), ``lga`` = ln Γ(a): series below y = a + 1,
    Lentz's continued fraction above (each tail computed where it does not cancel)."""
    pre = np.exp(-y + a * np.log(y) - lga)
    p = np.zeros_like(y)
    q = np.zeros_like(y)
    ser = y < a + 1.0
    if ser.any():
        aa, yy = a[ser], y[ser]
        term = 1.0 / aa
        tot = term.copy()
        for n in range(1, 5000):  # ~6·√a terms near y = a (a ≤ 500 here)
            term = term * yy / (aa + n)
            tot += term
            if not (term >= 1e-16 * tot).any():  # NaN counts as converged
                break
        p[ser] = pre[ser] * tot
        q[ser] = 1.0 - p[ser]
    cf = ~ser
    if cf.any():
        aa, yy = a[cf], y[cf]
        tiny = 1e-300
        b = yy + 1.0 - aa
        c = np.full_like(yy, 1.0 / tiny)
        d = 1.0 / b
        h = d.copy()
        for i in range(1, 5000):
            an = -i * (i - aa)
            b = b + 2.0
            d = an * d + b
            d = np.where(np.abs(d) < tiny, tiny, d)
            c = b + an / c
            c = np.where(np.abs(c) < tiny, tiny, c)
            d = 1.0 / d
            delta = d * c
            h = h * delta
            if not (np.abs(delta - 1.0) >= 1e-15).any():
                break
        q[cf] = pre[cf] * h
        p[cf] = 1.0 - q[cf]
    return p, q


def chi2_upper_quantile(nu: np.ndarray, q: float) -> np.ndarray:
    """x with P(χ²_ν > x) = q (scipy's ``chdtri``): Wilson–Hilferty start, Newton on the exact
    incomplete gamma tail (relative accuracy ~1e-12; Wilson–Hilferty alone above ν = 1000, see
    :data:`_WH_NU`). No scipy: the plot's bands need no scipy import (0.4 s of start-up).
    A single ν is memoized: the consistency monitor asks for the same few (ν, q) every second
    (uncached, ~1.4 ms a call: fuse_bag on 16 × 100 Hz took 116 s of CPU for 1 h instead of 14.5)."""
    arr = np.asarray(nu, dtype=float)
    if arr.size == 1:
        v = _one_quantile(float(arr.reshape(-1)[0]), float(q))
        return np.float64(v) if arr.ndim == 0 else np.full(arr.shape, v)
    return _quantiles(arr, q)


@functools.lru_cache(maxsize=4096)
def _one_quantile(nu: float, q: float) -> float:
    return float(_quantiles(np.array([nu]), q)[0])


def _quantiles(nu: np.ndarray, q: float) -> np.ndarray:
    """:func:`chi2_upper_quantile` of an array of ν."""
    flat = np.atleast_1d(nu).ravel()
    z = _norm_upper_quantile(q)
    k = 2.0 / (9.0 * flat)
    x = flat * np.maximum(1.0 - k + z * np.sqrt(k), 1e-3) ** 3
    exact = flat <= _WH_NU
    if exact.any():
        a = flat[exact] / 2.0
        y = x[exact] / 2.0
        small = y < 0.5 * a  # lower tail start from P ≈ y^a / Γ(a + 1)
        if small.any():
            ga1 = np.array([math.lgamma(v + 1.0) for v in a[small].tolist()])
            y[small] = np.minimum(y[small], np.exp((math.log1p(-q) + ga1) / a[small]))
        lga = np.array([math.lgamma(v) for v in a.tolist()])
        for _ in range(60):  # Newton in log y, steps clamped to a factor e
            _p, qq = _gamma_tails(a, y, lga)
            dens_y = np.exp(-y + a * np.log(y) - lga)  # y · density of the Γ(a) variable
            with np.errstate(divide='ignore', invalid='ignore'):
                du = np.clip(np.nan_to_num((qq - q) / dens_y, nan=0.0), -1.0, 1.0)
            y = y * np.exp(du)
            if (np.abs(du) <= 1e-9).all():  # quadratic convergence: the error left is ~du²
                break
        x[exact] = 2.0 * y
    return x.reshape(nu.shape) if nu.ndim else x[0]


def _norm_upper_quantile(q: float) -> float:
    """z with P(Z > z) = q for a standard normal (bisection on erfc: exact to double precision)."""
    lo, hi = -40.0, 40.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 0.5 * math.erfc(mid / math.sqrt(2.0)) > q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def chi2_interval(avar: np.ndarray, edf: np.ndarray, level: float = 0.95) -> np.ndarray:
    """(T, 2) χ² confidence interval of σ² from its EDF: [σ²·ν/χ²_hi, σ²·ν/χ²_lo]."""
    a = (1.0 - level) / 2.0
    lo = avar * edf / chi2_upper_quantile(edf, a)      # χ² quantile 1 − a
    hi = avar * edf / chi2_upper_quantile(edf, 1 - a)  # χ² quantile a
    return np.stack([lo, hi], axis=-1)

