"""The values whose IEEE Std 952 curve reproduces the measured Allan deviation.

A fit's best estimate (:func:`virtual_gyro.core.allan_fit.fit_allan`) is the curve the data
support on average; at τ near T/10, where one channel's measured σ has a relative sd of 20-26 %
over 1 h, the measured curve wanders off it. The values written to a calibration are the point
of the fit's 95 % box (its ``interval``, on the squared coefficients) nearest to the best estimate
in the fit's own metric (Σ_τ (Δσ²(τ))²/Var σ̂²(τ)) whose curve lies within ``tol`` of the measured
σ at every τ ≤ ``t_max``: a constrained weighted least-squares fit. Where no five-term curve in
the box comes that close (the measured curve bends against the power laws: their sum is
log-convex in log τ), the band is the least one the box reaches, the Chebyshev fit's miss
(:attr:`CurveMatch.floor`). The box keeps every value statistically consistent with the data.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from virtual_gyro.core.allan_fit import AllanFit
from virtual_gyro.core.ieee952 import TERM_KEYS, basis

#: the calibration's tolerance on its curve: |σ_values/σ_measured − 1| (issue 17)
CURVE_TOL = 0.10
#: the τ span it holds on: up to this fraction of the longest uniform stretch
CURVE_SPAN = 0.1
#: held back from the tolerance for the phase decimation at m ≥ 32 (:func:`allan.allan_covariance`):
#: its σ differs from the full overlap by ≤ 1 % (measured on the Table-1 array, every m, 48 channels)
DECIMATION_MARGIN = 0.01
_BISECTIONS = 16
_ALMOST_ONE = 0.999
_NEGLIGIBLE = 1e-9


class CurveMatch(NamedTuple):
    """``value`` (5,) the written values; ``miss`` their curve's largest relative miss over the
    band's τ (:func:`curve_miss`); ``floor`` the least such miss of any five-term curve in the
    fit's 95 % box (0 when the target band is reachable)."""

    value: np.ndarray
    miss: float
    floor: float


class _Band(NamedTuple):
    """The curve rows at the band's τ (:func:`_span`), scaled: ``rows @ x`` is σ²_model/σ̂²
    minus the tones' share ``tone``; x = c/scale within [lo, hi]."""

    rows: np.ndarray
    tone: np.ndarray
    scale: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def t_max_of(fit: AllanFit, seg_n: tuple[int, ...]) -> float:
    """The curve's span: CURVE_SPAN of the longest uniform stretch."""
    return CURVE_SPAN * max(seg_n) * fit.dt


def _span(fit: AllanFit, t_max: float) -> np.ndarray:
    """The τ ≤ t_max whose measured σ² is positive and finite (the grid holds every octave τ,
    :func:`virtual_gyro.core.allan.cluster_sizes`)."""
    return (fit.tau <= t_max) & np.isfinite(fit.avar) & (fit.avar > 0)


def curve_miss(fit: AllanFit, value: np.ndarray, t_max: float) -> float:
    """Max |σ_values(τ)/σ̂(τ) − 1| over τ ≤ t_max (the tones in the model)."""
    sel = _span(fit, t_max)
    model = basis(fit.tau[sel]) @ np.square(value) + fit.tone_avar(fit.tau[sel])
    return float(np.max(np.abs(np.sqrt(model / fit.avar[sel]) - 1.0), initial=0.0))


def match_curve(fit: AllanFit, value: np.ndarray, t_max: float, tol: float = CURVE_TOL) -> CurveMatch:
    """The values nearest to ``value`` (the fit's, or the array's where it took them) whose curve
    follows the measured σ within ``tol − DECIMATION_MARGIN`` at every τ ≤ t_max, inside the
    fit's 95 % box; ``value`` itself when it already does."""
    target = tol - DECIMATION_MARGIN
    value = np.asarray(value, dtype=float)
    miss = curve_miss(fit, value, t_max)
    if miss <= target or not np.any(_span(fit, t_max)):
        return CurveMatch(value, miss, 0.0)
    band = _band(fit, t_max)
    floor = 0.0 if _feasible(band, target) is not None else _least_band(band, target)
    x = _nearest(fit, band, np.square(value) / band.scale, max(target, floor))
    out = np.clip(np.sqrt(np.maximum(x * band.scale, 0.0)), fit.interval[:, 0], fit.interval[:, 1])
    return CurveMatch(out, curve_miss(fit, out, t_max), floor)


def _band(fit: AllanFit, t_max: float) -> _Band:
    sel = _span(fit, t_max)
    a = basis(fit.tau[sel]) / fit.avar[sel, None]
    scale = 1.0 / np.maximum(a.max(axis=0), 1e-300)
    box = np.square(fit.interval)
    on = np.array([k in fit.terms for k in TERM_KEYS])
    hi = np.where(on, box[:, 1] / scale, 0.0)
    lo = np.minimum(np.where(on, box[:, 0] / scale, 0.0), hi)
    return _Band(a * scale, fit.tone_avar(fit.tau[sel]) / fit.avar[sel], scale, lo, hi)


def _limits(band: _Band, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """The σ band [1 − δ, 1 + δ] as bounds on rows @ x."""
    return (1.0 - delta) ** 2 - band.tone, (1.0 + delta) ** 2 - band.tone


def _feasible(band: _Band, delta: float) -> np.ndarray | None:
    """A point of the box whose curve lies in the band (an LP), or None."""
    from scipy.optimize import linprog

    low, high = _limits(band, delta)
    res = linprog(np.zeros(5), A_ub=np.vstack([band.rows, -band.rows]), b_ub=np.concatenate([high, -low]),
                  bounds=list(zip(band.lo, band.hi, strict=True)), method='highs')
    return res.x if res.status == 0 else None


def _bisect(feasible_at, lo: float, hi: float) -> float:
    """The least t in (lo, hi] with feasible_at(t), for a monotone feasibility (hi if none is)."""
    if not feasible_at(hi):
        return hi
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if feasible_at(mid) else (mid, hi)
    return hi


def _least_band(band: _Band, target: float) -> float:
    """The least δ > ``target`` for which a curve of the box lies within [1 − δ, 1 + δ] at every
    τ: the Chebyshev fit's miss."""
    return _bisect(lambda t: _feasible(band, t) is not None, target, _ALMOST_ONE)


def _nearest(fit: AllanFit, band: _Band, x0: np.ndarray, delta: float) -> np.ndarray:
    """argmin (x − x0)ᵀ F (x − x0) in the box and the band, F the fit's weighted normal matrix
    (SLSQP; the LP's feasible point if it does not converge)."""
    from scipy.optimize import minimize

    a = basis(fit.tau) * band.scale
    model = np.maximum(fit.model(fit.tau), 1e-300)
    var = model**2 * (2.0 / np.maximum(fit.edf, 1.0) + fit.model_error**2)
    aw = a / np.sqrt(var)[:, None]
    f = aw.T @ aw
    f = f / np.max(np.abs(f))
    low, high = _limits(band, delta * (1.0 - 1e-6))
    cons = [{'type': 'ineq', 'fun': lambda x: band.rows @ x - low, 'jac': lambda x: band.rows},
            {'type': 'ineq', 'fun': lambda x: high - band.rows @ x, 'jac': lambda x: -band.rows}]
    start = np.clip(x0, band.lo, band.hi)
    res = minimize(lambda x: float((x - x0) @ f @ (x - x0)), start, jac=lambda x: 2.0 * f @ (x - x0),
                   bounds=list(zip(band.lo, band.hi, strict=True)), constraints=cons, method='SLSQP',
                   options={'maxiter': 200, 'ftol': 1e-14})
    lo_b, hi_b = _limits(band, delta)
    ok = res.success and np.all(band.rows @ res.x >= lo_b - 1e-9) and np.all(band.rows @ res.x <= hi_b + 1e-9)
    if ok:  # (a share of the curve below 1e-9 is the solver's rounding of a bound: the bound)
        return np.where(res.x - band.lo < _NEGLIGIBLE, band.lo, np.clip(res.x, band.lo, band.hi))
    fallback = _feasible(band, delta)
    return start if fallback is None else fallback
