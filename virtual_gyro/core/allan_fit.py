"""The weighted IEEE Std 952 fit of the five noise terms to an Allan variance, and the
cross-sensor fit of their correlations to an Allan covariance.

The model (:mod:`virtual_gyro.core.ieee952`), linear in ``c = [Q², N², B², K², R²]``, is fitted
by weighted non-negative least squares on σ², the weights being the model variance of each
estimate (2σ⁴/EDF, iterated); parameter covariances come from a sandwich estimate that
accounts for the correlation between estimates at neighbouring τ. The Allan covariance of two
channels is fitted the same way (Vaccaro & Zaki 2017), giving each term's correlation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from virtual_gyro.core.allan import AllanCovariance, edf_oavar
from virtual_gyro.core.chi2 import chi2_interval
from virtual_gyro.core.ieee952 import TERM_KEYS, basis, parse_terms
from virtual_gyro.core.nnls import nnls_small
from virtual_gyro.core.tones import Tone, tones_avar

#: power-law noise type of each term (the α of S_y ∝ f^α): white PM, white FM, flicker FM,
#: random-walk FM; the rate ramp is treated like random-walk FM for EDF and correlation
_ALPHA = (2, 0, -1, -2, -2)
#: correlation between σ² estimates at τ1, τ2 for each pure term: exp(−a·|ln(τ2/τ1)|^p), PSD
#: for p ≤ 2; (a, p) fitted to simulated white, flicker and random-walk rate noise on this grid
#: (correlations 0.52/0.16/0.0, 0.70/0.31/0.09, 0.88/0.67/0.45 at ratios 2/4/10)
_KERNEL = ((3.0, 1.0), (1.0, 1.3), (0.68, 1.55), (0.24, 1.5), (0.24, 1.5))
_DETERMINISTIC_EDF = 1e12
_Z95 = 1.959963984540054


# ---------------------------------------------------------------------------- EDF and correlation of σ²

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


# ---------------------------------------------------------------------------- the fit

@dataclass
class AllanFit:
    """Result of the weighted IEEE Std 952 fit of one channel (SI units).

    ``coef`` [Q², N², B², K², R²] (0 for excluded terms), ``coef_cov`` its (5, 5) sandwich
    covariance; ``value`` the best estimate √coef of each coefficient (resolved or not: the curve
    of the values is the fitted curve), ``interval`` (5, 2) its 95% interval ([0, ub] where the
    term is not resolved), ``supported`` (5,) bool: resolved, the interval excludes 0.
    ``edf`` and ``ci`` are the per-τ EDF and 95% χ² interval of σ². ``model_error`` ε: the relative
    misfit of the five-term model beyond the estimates' own scatter (0 when they explain it), added
    to each σ²'s variance as (ε σ²)² in the weights and the intervals. ``tones``: the channel's
    sinusoidal terms (IEEE Std 952 Annex C, :mod:`virtual_gyro.core.tones`), part of the model
    (``dt`` the sample period their Allan curve needs).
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
    model_error: float = 0.0
    weights_g: np.ndarray = field(repr=False, default=None)
    tones: tuple[Tone, ...] = ()
    dt: float = 0.0

    @property
    def ci(self) -> np.ndarray:
        """(T, 2) 95% χ² interval of each σ² estimate, from its EDF."""
        return chi2_interval(self.avar, self.edf)

    def model(self, tau: np.ndarray) -> np.ndarray:
        """Fitted σ²(τ): the power-law terms and the tones."""
        return basis(tau) @ self.coef + self.tone_avar(tau)

    def tone_avar(self, tau: np.ndarray) -> np.ndarray:
        """The tones' share of σ²(τ) (0 without tones)."""
        return tones_avar(tau, self.dt, self.tones) if self.tones else np.zeros(np.shape(tau))

    def model_band(self, tau: np.ndarray, level: float = 0.95) -> np.ndarray:
        """(T, 2) pointwise interval of the fitted σ²(τ) from the coefficient covariance."""
        a = basis(tau)
        mu = a @ self.coef + self.tone_avar(tau)
        sd = np.sqrt(np.maximum(np.einsum('ti,ij,tj->t', a, self.coef_cov, a), 0.0))
        from scipy import special

        z = special.ndtri(0.5 + level / 2.0)
        return np.stack([np.maximum(mu - z * sd, 0.0), mu + z * sd], axis=-1)

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in zip(TERM_KEYS, self.value, strict=True)}


def _wnnls(a: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted NNLS, columns scaled for conditioning."""
    sw = np.sqrt(w)
    aw = a * sw[:, None]
    scale = np.linalg.norm(aw, axis=0)
    scale[scale == 0] = 1.0
    return nnls_small(aw / scale, y * sw) / scale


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
              iterations: int = 8, avar: np.ndarray | None = None,
              tones: Sequence[Tone] = ()) -> AllanFit:
    """Joint weighted least-squares fit of the 5 IEEE Std 952 terms to one channel's σ²(τ).

    Weights are 1/Var(σ̂²) = EDF/(2σ⁴) with σ² and the EDF's noise mix from the current model
    (iteratively reweighted, so that points that happen to fluctuate low are not favoured): the
    χ² maximum-likelihood estimate, mean-unbiased. Coefficients are kept ≥ 0 (NNLS). Their
    covariance is a sandwich estimate with the correlation of σ̂² between neighbouring τ
    (:func:`_kernel`). A term whose 95% interval on its squared coefficient reaches 0 is not
    resolved (``supported`` False): its interval is then [0, upper bound], and its value stays the
    best estimate, so that the model curve of the values is the fit (an upper bound as the value
    would lift the curve above the data wherever that term matters). The calibration then moves
    the values within their intervals until that curve follows the measured one
    (:mod:`virtual_gyro.core.curve_match`).

    ``tones`` (:func:`virtual_gyro.core.tones.channel_tones`): sinusoidal terms whose Allan curve
    enters the model with the amplitudes the periodogram measured (its estimate of a tone's power
    is far tighter than the Allan variance's at the few τ the tone shapes); the power-law terms
    are fitted with them in the model.
    """
    keys = parse_terms(terms)
    sel = np.array([k in keys for k in TERM_KEYS])
    tau = ac.tau
    y_si = ac.avar[:, channel] if avar is None else np.asarray(avar, dtype=float)
    ys = float(np.max(y_si)) if np.max(y_si) > 0 else 1.0
    y = y_si / ys  # fit in units of the largest σ² (no under/overflow in the weights)
    floor = 1e-12
    fixed = tones_avar(tau, ac.dt, tones) / ys
    a_full = basis(tau)
    a = a_full[:, sel]
    edf_t = term_edf(ac)
    # first pass: weights from the data assuming white FM, then from the model
    w = edf_t[:, 1] / np.maximum(y, floor) ** 2
    coef = np.zeros(5)
    eps2 = 0.0
    for _ in range(iterations):
        x = _wnnls(a, y - fixed, w)
        new = np.zeros(5)
        new[sel] = x
        model = np.maximum(a_full @ new + fixed, floor)
        edf, g = _mix(a_full * new, edf_t)
        eps2_new = _model_error(y - model, 2.0 * model**2 / edf, model, len(y) - np.count_nonzero(x))
        var = 2.0 * model**2 / edf + eps2_new * model**2
        w = 1.0 / var
        done = np.allclose(new, coef, rtol=1e-5, atol=0) and abs(eps2_new - eps2) <= 1e-3 * eps2_new
        coef, eps2 = new, eps2_new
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
    value = np.sqrt(np.maximum(coef, 0.0))
    interval = np.stack([np.where(supported, np.sqrt(np.maximum(lo_c, 0.0)), 0.0),
                         np.sqrt(np.maximum(hi_c, 0.0))], axis=1)
    value[~sel] = 0.0
    interval[~sel] = 0.0
    return AllanFit(terms=keys, tau=tau, avar=y, coef=coef, coef_cov=cov, value=value,
                    interval=interval, supported=supported, edf=edf, model_error=math.sqrt(eps2),
                    weights_g=g, tones=tuple(tones), dt=float(ac.dt))


def _model_error(r: np.ndarray, var: np.ndarray, model: np.ndarray, dof: int) -> float:
    """Relative model error ε² of a fit (a random-effects term, as in meta-analysis): the ε² ≥ 0
    with Σ r²/(var + ε²·model²) = dof, 0 when the estimates' own variances explain the residuals
    r. (E[Σ r²/var] ≈ dof holds whatever the correlation between neighbouring τ.) A real sensor
    with noise outside the five terms (tones, a filter's roll-off) gets ε > 0 instead of letting
    its thousands-of-EDF short-τ points drag the long-τ terms."""
    def chi2(e2: float) -> float:
        return float(np.sum(r**2 / (var + e2 * model**2)))

    dof = max(int(dof), 1)
    if chi2(0.0) <= dof:
        return 0.0
    lo, hi = 0.0, 1e-4
    while chi2(hi) > dof and hi < 1e6:
        lo, hi = hi, 4.0 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2(mid) > dof else (lo, mid)
    return hi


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



@dataclass
class AxisCorrelations:
    """Per-axis correlations between the gyros of an array, (3, n, n) each: ρ of the rate random
    walk K and of the white noise N (IEEE Std 952 terms) and their sd; NaN where not estimable,
    the diagonal 1 (sd 0)."""

    random_walk: np.ndarray
    random_walk_sd: np.ndarray
    white: np.ndarray
    white_sd: np.ndarray


def axis_correlations(ac: AllanCovariance | None, fits: Sequence[AllanFit], n: int) -> AxisCorrelations:
    """Every pair's :func:`fit_cross` on each axis, from the Allan covariance of n 3-axis gyros
    whose channel ``3·i + a`` is sensor i's axis a (``fits`` the channels' :func:`fit_allan`);
    ``ac`` None: no pair estimable."""
    rho_rw = np.full((3, n, n), np.nan)
    rho_rw_sd = np.full((3, n, n), np.nan)
    rho_wh = np.full((3, n, n), np.nan)
    rho_wh_sd = np.full((3, n, n), np.nan)
    for a in range(3):
        for m_ in (rho_rw, rho_wh):
            np.fill_diagonal(m_[a], 1.0)
        for m_ in (rho_rw_sd, rho_wh_sd):
            np.fill_diagonal(m_[a], 0.0)
    if ac is not None:
        for a in range(3):
            for i in range(n):
                for j in range(i + 1, n):
                    ci, cj = 3 * i + a, 3 * j + a
                    cf = fit_cross(ac, ci, cj, fits[ci], fits[cj])
                    for mat, sd, k in ((rho_rw, rho_rw_sd, 3), (rho_wh, rho_wh_sd, 1)):
                        mat[a, i, j] = mat[a, j, i] = cf.rho[k]
                        sd[a, i, j] = sd[a, j, i] = cf.rho_sd[k]
    return AxisCorrelations(rho_rw, rho_rw_sd, rho_wh, rho_wh_sd)
