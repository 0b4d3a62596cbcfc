"""Allan variance: OADEV, EDF and χ² intervals, the weighted IEEE Std 952 fit, Allan covariance.

Conventions: rates ``y`` sampled every ``dt`` seconds; the angle ``θ_k = dt·Σ_{i<k} y_i`` is the
phase; the overlapping Allan variance at cluster size ``m`` (τ = m·dt) is
``σ²(τ) = <(θ_{k+2m} − 2θ_{k+m} + θ_k)²> / (2τ²)`` (IEEE Std 952 Annex C), computed from the
cumulative sum, O(n) per τ. The Allan covariance of two channels replaces the square by the
product of their second differences (Vaccaro & Zaki 2017).

The IEEE Std 952 model, linear in the squared coefficients ``c = [Q², N², B², K², R²]``::

    σ²(τ) = 3Q²/τ² + N²/τ + (2 ln2/π) B² + K² τ/3 + R² τ²/2

is fitted by weighted non-negative least squares on σ², the weights being the model variance of
each estimate (2σ⁴/EDF, iterated); parameter covariances come from a sandwich estimate that
accounts for the correlation between estimates at neighbouring τ.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

#: the IEEE Std 952 terms, in the order of the model
TERM_KEYS = ('Q', 'N', 'B', 'K', 'R')
TERM_NAMES = ('quantization', 'noise_density', 'bias_instability', 'random_walk', 'rate_ramp')
#: power-law noise type of each term (the α of S_y ∝ f^α): white PM, white FM, flicker FM,
#: random-walk FM; the rate ramp is treated like random-walk FM for EDF and correlation
_ALPHA = (2, 0, -1, -2, -2)
#: correlation between σ² estimates at τ1, τ2 for each pure term: exp(−a·|ln(τ2/τ1)|^p), PSD
#: for p ≤ 2; (a, p) fitted to simulated white, flicker and random-walk rate noise on this grid
#: (correlations 0.52/0.16/0.0, 0.70/0.31/0.09, 0.88/0.67/0.45 at ratios 2/4/10)
_KERNEL = ((3.0, 1.0), (1.0, 1.3), (0.68, 1.55), (0.24, 1.5), (0.24, 1.5))
_FLOOR = 2.0 * math.log(2.0) / math.pi
_DETERMINISTIC_EDF = 1e12  # 0.4413: (0.664)² for the flicker floor
#: cluster sizes at or above this use a phase decimated by a power of two (partial overlap)
_FULL_OVERLAP_MAX = 32
_Z95 = 1.959963984540054


def basis(tau: np.ndarray) -> np.ndarray:
    """(T, 5) columns of the IEEE Std 952 model: σ²(τ) = basis(τ) @ [Q², N², B², K², R²]."""
    tau = np.asarray(tau, dtype=float)
    return np.stack([3.0 / tau**2, 1.0 / tau, np.full_like(tau, _FLOOR), tau / 3.0, tau**2 / 2.0], axis=-1)


def parse_terms(spec: str | Sequence[str] | None) -> tuple[str, ...]:
    """'N,K' or ['N', 'K'] -> ('N', 'K') in model order; None -> all five terms."""
    if spec is None:
        return TERM_KEYS
    items = spec.replace(' ', '').split(',') if isinstance(spec, str) else list(spec)
    items = [s.upper() for s in items if s]
    bad = [s for s in items if s not in TERM_KEYS]
    if bad or not items:
        raise ValueError(f'unknown Allan term(s) {bad or items}; choose from {",".join(TERM_KEYS)}')
    return tuple(k for k in TERM_KEYS if k in items)


# ---------------------------------------------------------------------------- the τ grid

def _stride(m: int) -> int:
    """Phase decimation for cluster size m: 1 below 32, else the power of two ≤ m/16."""
    if m < _FULL_OVERLAP_MAX:
        return 1
    return 1 << int(math.floor(math.log2(m / 16.0)))


def cluster_sizes(n: int, per_decade: int = 10, max_fraction: float = 0.25) -> np.ndarray:
    """Cluster sizes m = 1 … max_fraction·n: every integer up to 10, then log-spaced with
    ``per_decade`` points a decade. Large m are rounded to a multiple of their decimation stride
    (≤ 1/32 relative change)."""
    m_max = int(max_fraction * n)
    if m_max < 1:
        return np.zeros(0, dtype=np.int64)
    dense = np.arange(1, min(m_max, 10) + 1)
    if m_max > 10:
        k = int(math.ceil(per_decade * math.log10(m_max / 10.0))) + 1
        dense = np.concatenate([dense, np.round(np.logspace(1.0, math.log10(m_max), k))])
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
            s = _stride(mk)
            while mk % s:
                s //= 2
            if s not in pyramid:
                prev = max(p for p in pyramid if p < s and s % p == 0)
                pyramid[s] = np.ascontiguousarray(pyramid[prev][:: s // prev])
            plan.append((k, pyramid[s], mk // s))

        def one(task, sub=sub, kc=kc):
            k, t, q = task
            n_d = t.shape[0] - 2 * q
            acc = np.zeros(t.shape[1])
            g = np.zeros((kc, kc))
            # per-thread scratch: fresh multi-MB temporaries per block would each cost page faults
            lag_buf, d_buf = scratch.get(threading.get_ident(), (None, None))
            if lag_buf is None or lag_buf.shape[0] < _BLOCK + q:
                lag_buf = np.empty((_BLOCK + max(q, 64), t.shape[1]))
                d_buf = np.empty((_BLOCK, t.shape[1]))
                scratch[threading.get_ident()] = (lag_buf, d_buf)
            for b0 in range(0, n_d, _BLOCK):
                b1 = min(n_d, b0 + _BLOCK)
                # θ_{k+q} − θ_k, then θ_{k+2q} − 2θ_{k+q} + θ_k
                lag = np.subtract(t[b0 + q:b1 + 2 * q], t[b0:b1 + q], out=lag_buf[:b1 - b0 + q])
                d = np.subtract(lag[q:], lag[:-q], out=d_buf[:b1 - b0])
                acc += np.einsum('ij,ij->j', d, d)
                if kc:
                    dk = d[:, :kc] if leading else d[:, sub]
                    g += dk.T @ dk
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


# ---------------------------------------------------------------------------- EDF and intervals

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


def term_edf(ac: AllanCovariance) -> np.ndarray:
    """(T, 5) EDF of each pure-term σ² estimate, summed over the segments.

    The rate ramp R is a deterministic trend (IEEE Std 952): its share of σ² does not
    fluctuate by itself (EDF → ∞); only its cross term with the noise does (see :func:`_mix`).
    """
    out = np.zeros((len(ac.m), len(TERM_KEYS)))
    for n in ac.seg_n:
        for t, alpha in enumerate(_ALPHA):
            out[:, t] += edf_oavar(n + 1, ac.m, alpha)
    out[:, 4] = _DETERMINISTIC_EDF
    return np.maximum(out, 1.0)


def _mix(parts: np.ndarray, edf_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EDF of a sum of independent terms (parts (T, 5) of σ²) and normalized weights g (T, 5).

    For the random terms, Var(σ̂²_n) ≈ 2σ⁴ s², s = Σ_t f_t/√EDF_t (f_t the share of term t in
    σ²). The deterministic rate ramp (share f_R) adds only its cross term with the noise,
    2·(2σ_R²σ_n²)/EDF_n², EDF_n = (1 − f_R)²/s² being the EDF of the random part.
    """
    tot = parts.sum(axis=1, keepdims=True)
    f = np.where(tot > 0, parts / np.where(tot > 0, tot, 1.0), 0.2)
    a = f / np.sqrt(edf_t)
    a[:, 4] = 0.0
    s = a.sum(axis=1)
    f_r = np.minimum(f[:, 4], 1.0 - 1e-12)
    cross = 2.0 * f_r * s**4 / (1.0 - f_r) ** 3
    a[:, 4] = np.sqrt(cross)
    w = a / a.sum(axis=1, keepdims=True)
    return 1.0 / (s**2 + cross), w


def _kernel(tau: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(T, T) model correlation between σ² estimates (a PSD mixture of stretched-exponential
    kernels in log τ, one per term, mixed by the terms' shares ``g``)."""
    lr = np.abs(np.log(tau)[:, None] - np.log(tau)[None, :])
    out = np.zeros_like(lr)
    for t, (a, p) in enumerate(_KERNEL):
        k = np.exp(-a * lr**p)
        if _ALPHA[t] == 2:  # white PM: estimates share the Σx² term (corr ≈ 0.5 at any τ ratio)
            k = 0.5 + 0.5 * k
        r = np.sqrt(g[:, t])
        out += r[:, None] * r[None, :] * k
    return out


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
    :data:`_WH_NU`). No scipy: the plot's bands need no scipy import (0.4 s of start-up)."""
    nu = np.asarray(nu, dtype=float)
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


# ---------------------------------------------------------------------------- the fit

@dataclass
class AllanFit:
    """Result of the weighted IEEE Std 952 fit of one channel (SI units).

    ``coef`` [Q², N², B², K², R²] (0 for excluded terms), ``coef_cov`` its (5, 5) sandwich
    covariance; ``value`` the reported coefficient (the upper bound where not supported),
    ``interval`` (5, 2) 95% intervals ([0, ub] for upper bounds), ``supported`` (5,) bool.
    ``edf`` and ``ci`` are the per-τ EDF and 95% χ² interval of σ².
    """

    terms: tuple[str, ...]
    tau: np.ndarray
    avar: np.ndarray
    coef: np.ndarray
    coef_cov: np.ndarray
    value: np.ndarray
    interval: np.ndarray
    supported: np.ndarray
    edf: np.ndarray
    weights_g: np.ndarray = field(repr=False, default=None)

    @property
    def ci(self) -> np.ndarray:
        """(T, 2) 95% χ² interval of each σ² estimate, from its EDF."""
        return chi2_interval(self.avar, self.edf)

    def model(self, tau: np.ndarray) -> np.ndarray:
        """Fitted σ²(τ)."""
        return basis(tau) @ self.coef

    def model_band(self, tau: np.ndarray, level: float = 0.95) -> np.ndarray:
        """(T, 2) pointwise interval of the fitted σ²(τ) from the coefficient covariance."""
        a = basis(tau)
        mu = a @ self.coef
        sd = np.sqrt(np.maximum(np.einsum('ti,ij,tj->t', a, self.coef_cov, a), 0.0))
        from scipy import special

        z = special.ndtri(0.5 + level / 2.0)
        return np.stack([np.maximum(mu - z * sd, 0.0), mu + z * sd], axis=-1)

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(TERM_KEYS, self.value, strict=True)}


_SUBSETS: dict[int, list[np.ndarray]] = {}


def _nnls(a: np.ndarray, y: np.ndarray) -> np.ndarray:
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


def _wnnls(a: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted NNLS, columns scaled for conditioning."""
    sw = np.sqrt(w)
    aw = a * sw[:, None]
    scale = np.linalg.norm(aw, axis=0)
    scale[scale == 0] = 1.0
    return _nnls(aw / scale, y * sw) / scale


def _sandwich(a: np.ndarray, w: np.ndarray, var: np.ndarray, corr: np.ndarray) -> np.ndarray:
    """Covariance of the WLS estimate with weights w when the data covariance is D·corr·D."""
    aw = a * w[:, None]
    bread = aw.T @ a
    scale = np.sqrt(np.maximum(np.diag(bread), 1e-300))
    binv = np.linalg.pinv(bread / np.outer(scale, scale)) / np.outer(scale, scale)
    sd = np.sqrt(var)
    meat = aw.T @ (corr * np.outer(sd, sd)) @ aw
    return binv @ meat @ binv


def fit_allan(ac: AllanCovariance, channel: int = 0, terms: Sequence[str] | str | None = None,
              iterations: int = 8, avar: np.ndarray | None = None) -> AllanFit:
    """Joint weighted least-squares fit of the 5 IEEE Std 952 terms to one channel's σ²(τ).

    Weights are 1/Var(σ̂²) = EDF/(2σ⁴) with σ² and the EDF's noise mix from the current model
    (iteratively reweighted, so that points that happen to fluctuate low are not favoured): the
    χ² maximum-likelihood estimate, mean-unbiased. Coefficients are kept ≥ 0 (NNLS). Their
    covariance is a sandwich estimate with the correlation of σ̂² between neighbouring τ
    (:func:`_kernel`). A term whose 95% interval on its squared coefficient reaches 0 is not
    supported: its value is then the upper bound of that interval.
    """
    keys = parse_terms(terms)
    sel = np.array([k in keys for k in TERM_KEYS])
    tau = ac.tau
    y_si = ac.avar[:, channel] if avar is None else np.asarray(avar, dtype=float)
    ys = float(np.max(y_si)) if np.max(y_si) > 0 else 1.0
    y = y_si / ys  # fit in units of the largest σ² (no under/overflow in the weights)
    floor = 1e-12
    a_full = basis(tau)
    a = a_full[:, sel]
    edf_t = term_edf(ac)
    # first pass: weights from the data assuming white FM, then from the model
    w = edf_t[:, 1] / np.maximum(y, floor) ** 2
    coef = np.zeros(5)
    for _ in range(iterations):
        x = _wnnls(a, y, w)
        new = np.zeros(5)
        new[sel] = x
        model = np.maximum(a_full @ new, floor)
        edf, g = _mix(a_full * new, edf_t)
        var = 2.0 * model**2 / edf
        w = 1.0 / var
        done = np.allclose(new, coef, rtol=1e-5, atol=0)
        coef = new
        if done:
            break
    cov = np.zeros((5, 5))
    cov[np.ix_(sel, sel)] = _sandwich(a, w, var, _kernel(tau, g))
    coef = coef * ys
    cov = cov * ys**2
    y = y_si
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    lo_c = coef - _Z95 * sd
    hi_c = coef + _Z95 * sd
    supported = sel & (lo_c > 0)
    value = np.where(supported, np.sqrt(coef), np.sqrt(np.maximum(hi_c, 0.0)))
    interval = np.stack([np.where(supported, np.sqrt(np.maximum(lo_c, 0.0)), 0.0),
                         np.sqrt(np.maximum(hi_c, 0.0))], axis=1)
    value[~sel] = 0.0
    interval[~sel] = 0.0
    return AllanFit(terms=keys, tau=tau, avar=y, coef=coef, coef_cov=cov, value=value,
                    interval=interval, supported=supported, edf=edf,
                    weights_g=g)


# ---------------------------------------------------------------------------- cross-sensor

@dataclass
class CrossFit:
    """Correlation of each IEEE Std 952 term between two channels, from their Allan covariance.

    ``rho`` (5,) and ``rho_sd`` (5,): NaN where the term is not in both channels' fits.
    """

    rho: np.ndarray
    rho_sd: np.ndarray
    coef: np.ndarray


def fit_cross(ac: AllanCovariance, i: int, j: int, fit_i: AllanFit, fit_j: AllanFit,
              iterations: int = 3) -> CrossFit:
    """Fit the Allan covariance σ_ij²(τ) = Σ_t ρ_t X_i,t X_j,t f_t(τ) (Vaccaro & Zaki 2017).

    Uses the terms present (non-zero) in both channels' fits, weights from
    Var(σ̂_ij²) ≈ (σ_i²σ_j² + σ_ij⁴)/EDF with model values, and the same sandwich covariance as
    :func:`fit_allan`. ``ρ_t = c_ij,t / √(c_i,t c_j,t)``, reported only for terms supported in
    both channels (NaN otherwise).
    """
    sel = (fit_i.coef > 0) & (fit_j.coef > 0)
    rho = np.full(5, np.nan)
    rho_sd = np.full(5, np.nan)
    coef = np.zeros(5)
    if not sel.any():
        return CrossFit(rho, rho_sd, coef)
    a_full = basis(ac.tau)
    a = a_full[:, sel]
    vi = fit_i.model(ac.tau)
    vj = fit_j.model(ac.tau)
    ys = math.sqrt(vi.max() * vj.max())  # work in units of the typical σ²
    vi, vj = vi / ys, vj / ys
    y = ac.covariance(i, j) / ys
    edf = np.sqrt(fit_i.edf * fit_j.edf)
    g = 0.5 * (fit_i.weights_g + fit_j.weights_g)
    cij = np.zeros(len(ac.tau))
    for _ in range(iterations):
        var = (vi * vj + cij**2) / edf
        w = 1.0 / var
        aw = a * w[:, None]
        bread = aw.T @ a
        x = np.linalg.lstsq(bread, aw.T @ y, rcond=None)[0]
        coef = np.zeros(5)
        coef[sel] = x
        cij = a_full @ coef
    cov = _sandwich(a, w, var, _kernel(ac.tau, g))
    norm = np.sqrt(fit_i.coef[sel] * fit_j.coef[sel]) / ys
    coef = coef * ys
    rho[sel] = x / norm
    rho_sd[sel] = np.sqrt(np.maximum(np.diag(cov), 0.0)) / norm
    weak = ~(fit_i.supported & fit_j.supported)
    rho[weak] = np.nan
    rho_sd[weak] = np.nan
    return CrossFit(rho, rho_sd, coef)


def nearest_correlation(mat: np.ndarray, iterations: int = 100, tol: float = 1e-10) -> np.ndarray:
    """Nearest valid correlation matrix (symmetric, unit diagonal, PSD): Higham (2002)
    alternating projections with Dykstra's correction, then an exact PSD clean-up."""
    a = 0.5 * (np.asarray(mat, dtype=float) + np.asarray(mat, dtype=float).T)
    a = np.nan_to_num(a, nan=0.0)
    np.fill_diagonal(a, 1.0)
    y = a.copy()
    ds = np.zeros_like(a)
    for _ in range(iterations):
        r = y - ds
        lam, v = np.linalg.eigh(r)
        x = (v * np.maximum(lam, 0.0)) @ v.T
        ds = x - r
        y_new = x.copy()
        np.fill_diagonal(y_new, 1.0)
        if np.linalg.norm(y_new - y) < tol:
            y = y_new
            break
        y = y_new
    lam, v = np.linalg.eigh(0.5 * (y + y.T))
    x = (v * np.maximum(lam, 0.0)) @ v.T
    d = np.sqrt(np.maximum(np.diag(x), 1e-300))
    x = x / np.outer(d, d)
    x = 0.5 * (x + x.T)
    np.fill_diagonal(x, 1.0)
    return np.clip(x, -1.0, 1.0)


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
