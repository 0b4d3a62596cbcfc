"""Relative gains of the gyros of an array, from a recording with motion (array self-calibration).

Model of sensor i of n, in its own frame, on a common time grid (its mounting R_i = R(q_i) and time
offset already estimated, :mod:`core.mounting`):

    y_i(t) = G_i R_iᵀ ω(t) + b_i + n_i(t),        n_i white, std σ_i per axis

G_i is the 3×3 gain matrix: the IEEE Std 952 scale factor (relative: G_aa − 1) on the diagonal,
the input-axis misalignment and non-orthogonality (small angles, rad: G_ab) off it. The constant
bias b_i and the body rate ω(t) at every sample are nuisance parameters: no reference motion is
needed (Carlsson, Skog & Jaldén, "Self-calibration of inertial sensor arrays", IEEE Sensors J.
21(6), 2021). Fusion undoes the gain: ω_body ≈ R_i G_i⁻¹ (y_i − b_i).

Convention. Only gains relative to the array are observable: G_i R_iᵀ A with ω replaced by A⁻¹ω
fits the data as well, for any A. The array's mean gain in the body frame is the identity,
(1/n) Σ R_i G_i R_iᵀ = I, and its mean bias is zero, (1/n) Σ R_i b_i = 0, like the common-mode
bias. The gains are relative to the rotations they were fitted with: store them together.

Fit. The weighted least squares min Σ_t Σ_i ‖(y_i(t) − H_i ω(t) − b_i)/σ_i‖² over H_i = G_i R_iᵀ,
b_i and every ω(t) is a rank-3 approximation of the whitened, centred data (3n channels × T
samples), whose global minimum is the top-3 eigenspace of the whitened covariance (Eckart–Young).
It is solved directly: the fixed point the paper's block coordinate descent (alternating least
squares) iterates to, without iterations or a starting point. ω(t) is then the weighted
consensus (Hᵀ W H)⁻¹ Hᵀ W (y(t) − b).

95 % intervals: a block bootstrap over time, estimate ± 1.96 × the standard deviation of the
replicates. The LS covariance from the residual variance would assume white, homoscedastic
residuals; in motion a real array's misfit follows the motion (unequal lags and bandwidths,
nonlinearity, g-sensitivity), and resampling blocks longer than its correlation keeps both its
correlation and its dependence on the rate. A replicate re-weights the blocks' moment sums, so it
costs one 3n × 3n eigendecomposition. On the MIMU4444 recordings (bench/real_gains.py) the misfit
in motion is ~9 °/s rms, 45× the white noise, yet nearly white: the bootstrap's standard errors
change by < 10 % from 0.5-s to 10-s blocks and match the white-residual LS ones within ~10 %, and
the gains of two recordings of the same board agree within their combined 95 % intervals in 93 %
of the elements.

g-sensitivity (rate per specific force) is not estimated. On the MIMU4444 recordings the relative
g-sensitivity fitted in the 20 still orientations is at most ~0.05 °/s/g, differs between two
recordings of the same board, and a fit of it in motion leaves the held-out split-array gain
unchanged (4.015 against 4.017 on exp1): nothing the data supports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.mounting import _unclipped
from virtual_gyro.core.quaternion import rotation_matrix

__all__ = ['GainFit', 'Moments', 'block_moments', 'fit_gains', 'misalignments', 'relative_gains',
           'relative_residual',
           'scale_factors', 'undo_gain', 'unsaturated']

#: the 3rd over the 4th eigenvalue of the whitened covariance: the motion must span 3 axes
MIN_EXCITATION = 100.0
MIN_SAMPLES = 200
Z95 = 1.959964


class Moments(NamedTuple):
    """Per time block k: ``count`` (K,) samples used, ``total`` (K, 3n) their sum and ``cross``
    (K, 3n, 3n) their sum of outer products, of the data minus ``center`` (3n,)."""

    count: np.ndarray
    total: np.ndarray
    cross: np.ndarray
    center: np.ndarray


@dataclass(frozen=True)
class GainFit:
    """The relative gains of n sensors (see the module docstring for the convention).

    ``gain`` (n, 3, 3) in each sensor's frame, ``gain_sd`` its bootstrap standard deviation and
    ``gain_interval_95`` (n, 3, 3, 2) [lo, hi]; ``bias`` (n, 3) rad/s, relative; ``residual_sd``
    (n, 3) rad/s the rms misfit per sensor axis, against ``noise_sd`` (n, 3) the white noise the
    fit was weighted by; ``relative_residual`` (n, 3) the misfit per rad/s of rate, κ (see
    :func:`relative_residual`); ``excitation`` the 3rd over the 4th eigenvalue of the whitened
    covariance.
    Not estimable: identity gains, zero-width intervals, and ``reason`` says why.
    """

    estimable: bool
    gain: np.ndarray
    gain_sd: np.ndarray
    gain_interval_95: np.ndarray
    bias: np.ndarray
    residual_sd: np.ndarray
    noise_sd: np.ndarray
    n_samples: int
    excitation: float
    reason: str = ''
    relative_residual: np.ndarray | None = None


def unsaturated(gyro: np.ndarray, full_scale: float | None = None) -> np.ndarray:
    """(T,) mask of the samples where no axis of any sensor (gyro (n, T, 3)) is near its range:
    within 0.5 % of ``full_scale`` (rad/s), or, when None, at a detected plateau."""
    g = np.asarray(gyro, dtype=float)
    if full_scale is not None:
        return ~(np.abs(g) >= 0.995 * full_scale).any(axis=(0, 2))
    return np.logical_and.reduce([_unclipped(gi) for gi in g])


def block_moments(gyro: np.ndarray, use: np.ndarray, block: int) -> Moments:
    """The moment sums of the used samples of ``gyro`` (n, T, 3), per block of ``block`` samples."""
    n, t, _ = gyro.shape
    z = np.transpose(gyro, (1, 0, 2)).reshape(t, 3 * n)
    center = z[use].mean(axis=0)
    k = -(-t // block)
    zc = np.zeros((k * block, 3 * n))
    zc[:t][use] = z[use] - center
    w = np.zeros(k * block)
    w[:t][use] = 1.0
    zb = zc.reshape(k, block, 3 * n)
    return Moments(w.reshape(k, block).sum(axis=1), zb.sum(axis=1),
                   np.einsum('kti,ktj->kij', zb, zb), center)


def _pooled(m: Moments, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (B, 3n) and covariance (B, 3n, 3n) of the blocks taken ``weights`` (B, K) times."""
    cnt = weights @ m.count
    mean = (weights @ m.total) / cnt[:, None]
    d = m.total.shape[1]
    cov = (weights @ m.cross.reshape(len(m.count), -1)).reshape(-1, d, d) / cnt[:, None, None]
    return mean + m.center, cov - mean[:, :, None] * mean[:, None, :]


def relative_gains(body_to_sensor: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """G_i = H_i A R_i with A = ((1/n) Σ R_i H_i)⁻¹: maps H_i (…, n, 3, 3), y_i = H_i ω, to the
    gains of the convention (1/n) Σ R_i G_i R_iᵀ = I; ``rot`` (n, 3, 3) the rotations R_i."""
    a = np.linalg.inv(np.einsum('iab,...ibc->...ac', rot, body_to_sensor) / rot.shape[0])
    return np.einsum('...iab,...bc,icd->...iad', body_to_sensor, a, rot)


def _subspace(cov: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (…, 3n) of the whitened covariance and H (…, n, 3, 3) spanning its top-3
    eigenspace, unwhitened (any basis: :func:`relative_gains` fixes it)."""
    lam, vec = np.linalg.eigh(cov / sigma[:, None] / sigma[None, :])
    h = vec[..., -3:] * sigma[:, None]
    return lam, h.reshape(*h.shape[:-2], len(sigma) // 3, 3, 3)


def _residual_sd(cov: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Per channel, the rms of the data off the fitted rank-3 subspace: diag of the whitened
    covariance's lower eigen-part Σ_{k>3} λ_k v_k v_kᵀ, unwhitened."""
    lam, vec = np.linalg.eigh(cov / sigma[:, None] / sigma[None, :])
    rest = np.einsum('ik,k,ik->i', vec[:, :-3], lam[:-3], vec[:, :-3])
    return np.sqrt(np.maximum(rest, 0.0)) * sigma


def _bootstrap_sd(m: Moments, sigma: np.ndarray, rot: np.ndarray, n_boot: int,
                  rng: np.random.Generator) -> np.ndarray:
    """Standard deviation (n, 3, 3) of the gains over ``n_boot`` replicates that draw the
    non-empty blocks with replacement."""
    full = np.flatnonzero(m.count > 0)
    draws = rng.integers(0, full.size, size=(n_boot, full.size))
    weights = np.zeros((n_boot, len(m.count)))
    np.add.at(weights, (np.arange(n_boot)[:, None], full[draws]), 1.0)
    _, cov = _pooled(m, weights)
    _, h = _subspace(cov, sigma)
    return relative_gains(h, rot).std(axis=0, ddof=1)


def _not_estimable(n: int, noise: np.ndarray, used: int, exc: float, reason: str) -> GainFit:
    eye = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    return GainFit(False, eye, np.zeros((n, 3, 3)), np.stack([eye, eye], axis=-1), np.zeros((n, 3)),
                   np.full((n, 3), np.nan), noise, used, exc, reason)


def fit_gains(gyro: np.ndarray, rotations: np.ndarray, rate_hz: float, *, use: np.ndarray | None = None,
              noise_sd: np.ndarray | None = None, block_s: float = 2.0, n_boot: int = 200,
              seed: int = 0) -> GainFit:
    """Relative gains of n sensors from their samples ``gyro`` (n, T, 3) rad/s, each in its own
    frame, on a common grid at ``rate_hz``; ``rotations`` (n, 4) [w, x, y, z] their mountings.

    ``use`` (T,): the samples to fit (default: :func:`unsaturated`); ``noise_sd`` (n, 3): each
    axis's noise per sample, the weights (default: the misfit of an unweighted fit, which in motion
    holds more than the white noise);
    ``block_s``: the bootstrap's block length; ``seed`` its random draws.
    """
    g = np.asarray(gyro, dtype=float)
    n = g.shape[0]
    rot = np.array([rotation_matrix(q) for q in np.asarray(rotations, dtype=float)])
    use = unsaturated(g) if use is None else np.asarray(use, dtype=bool)
    used = int(use.sum())
    noise = np.full((n, 3), np.nan) if noise_sd is None else np.asarray(noise_sd, dtype=float)
    if n < 2:
        return _not_estimable(n, noise, used, float('nan'), 'one sensor: gains are relative to an array')
    if used < MIN_SAMPLES:
        return _not_estimable(n, noise, used, float('nan'), f'{used} samples, need {MIN_SAMPLES}')
    m = block_moments(g, use, max(1, int(round(block_s * rate_hz))))
    mean, cov = (x[0] for x in _pooled(m, np.ones((1, len(m.count)))))
    if noise_sd is None:
        noise = _misfit_weights(cov, n)
    sigma = np.maximum(noise.reshape(-1), max(1e-3 * float(np.median(noise)), 1e-12))
    lam, h = _subspace(cov, sigma)
    exc = float(lam[-3] / max(lam[-4], 1e-300))
    if exc < MIN_EXCITATION:
        return _not_estimable(n, noise, used, exc, f'motion too weak: the 3rd principal rate is {exc:.1f}x '
                                                   f'the noise in variance, need {MIN_EXCITATION:g}')
    gain = relative_gains(h, rot)
    y_mean = mean.reshape(n, 3)
    w_mean = np.einsum('iab,ib->a', rot, y_mean) / n          # gauge: (1/n) Σ R_i b_i = 0
    bias = y_mean - np.einsum('iab,icb,c->ia', gain, rot, w_mean)
    sd = _bootstrap_sd(m, sigma, rot, n_boot, np.random.default_rng(seed))
    half = Z95 * sd
    resid = _residual_sd(cov, sigma).reshape(n, 3)
    return GainFit(True, gain, sd, np.stack([gain - half, gain + half], axis=-1), bias, resid, noise,
                   used, exc, relative_residual=relative_residual(resid, cov, w_mean, rot))


def relative_residual(residual_sd: np.ndarray, cov: np.ndarray, w_mean: np.ndarray,
                      rot: np.ndarray) -> np.ndarray:
    """κ_ia = √(n/(n − 1))·(rms misfit of sensor i, axis a) / (rms |ω| of the fitted samples)
    (n, 3): the misfit per rad/s of rate, which the fusion adds to the measurement noise in motion
    as κ²|ω|² (core/model.py). The misfit is measured off the array's consensus, which holds 1/n of
    each sensor's own error: √(n/(n − 1)) restores it. E|ω|² = tr(A Σ Aᵀ) + |ω̄|², A the plain
    mean (1/n)[R_1 … R_n] of the (centred) data covariance Σ."""
    n = rot.shape[0]
    a = np.concatenate(list(rot), axis=1) / n
    ms = float(np.trace(a @ cov @ a.T) + w_mean @ w_mean)
    return residual_sd * math.sqrt(n / (n - 1.0)) / math.sqrt(max(ms, 1e-300))


def _misfit_weights(cov: np.ndarray, n: int) -> np.ndarray:
    """Per-axis noise (n, 3) from an unweighted fit's misfit, its 3 of 3n degrees of freedom
    restored (√(n / (n − 1))) and floored at a tenth of the median: the weights of the final fit."""
    sd = _residual_sd(cov, np.ones(3 * n)) * np.sqrt(n / (n - 1.0))
    return np.maximum(sd, 0.1 * float(np.median(sd))).reshape(n, 3)


def undo_gain(y: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """G⁻¹·y for rows y (…, 3) of one sensor's samples (bias removed first by the caller)."""
    return np.linalg.solve(gain, np.asarray(y, dtype=float).T).T


def scale_factors(gain: np.ndarray) -> np.ndarray:
    """Relative scale-factor errors G_aa − 1 (…, 3)."""
    return np.diagonal(gain, axis1=-2, axis2=-1) - 1.0


def misalignments(gain: np.ndarray) -> np.ndarray:
    """The off-diagonal elements G_ab, a ≠ b (small angles, rad), with a zero diagonal."""
    return gain * (1.0 - np.eye(3))
