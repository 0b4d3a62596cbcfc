"""Mounting of each sensor relative to sensor 0, from gyro vectors recorded during motion.

- Time offset: the peak of the cross-correlation of the rate magnitudes |ω| (which do not
  depend on the mounting), refined to a fraction of a sample by a parabola through the peak.
- Rotation: Wahba's problem solved by the Kabsch/SVD method on bias-centred gyro vectors,
  ω_0 ≈ R·y_i + c, over the samples with motion. R is the TF rotation body → sensor
  (ω_body = R(q)·y_sensor, body = sensor 0's frame).

On a static recording neither can be estimated; the result says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from virtual_gyro.core.quaternion import quaternion_from_matrix as matrix_to_quat_wxyz
from virtual_gyro.core.quaternion import rotation_matrix as quat_to_matrix

__all__ = ['MountingEstimate', 'estimate_mounting', 'kabsch', 'matrix_to_quat_wxyz', 'noise_std',
           'quat_to_matrix', 'rotation_angle_deg', 'time_offset']

#: motion needed: the 2nd principal std of ω_0 over this many times the Kabsch residual rms
MIN_EXCITATION = 10.0
MIN_MOTION_SAMPLES = 50
#: a time offset within this many standard errors of 0 is written as 0 (a shared clock gives
#: µs-level estimates that would only split every epoch of the fusion into N updates)
OFFSET_SIGNIFICANCE = 3.0


@dataclass
class MountingEstimate:
    """``rotation`` [w, x, y, z] (identity when not estimable), ``time_offset_s`` (add it to
    the sensor's stamps to get sensor 0's clock), ``angle_sd_deg`` an rms angular uncertainty
    from the fit residuals, ``n_samples`` the motion samples used."""

    estimable: bool
    rotation: np.ndarray
    time_offset_s: float
    angle_sd_deg: float = float('nan')
    residual_rad_s: float = float('nan')
    n_samples: int = 0
    reason: str = ''
    time_offset_sd_s: float = float('nan')


def noise_std(gyro: np.ndarray, block: int = 64) -> float:
    """Per-sample white-noise std from first differences in the quietest blocks (10th
    percentile of the per-block std over ``block`` samples), averaged over axes."""
    d = np.diff(np.asarray(gyro, dtype=float), axis=0)
    nb = len(d) // block
    if nb < 1:
        return float(np.mean(np.std(d, axis=0)) / np.sqrt(2.0))
    sd = d[: nb * block].reshape(nb, block, -1).std(axis=1)
    return float(np.mean(np.percentile(sd, 10, axis=0)) / np.sqrt(2.0))


def _unclipped(g: np.ndarray) -> np.ndarray:
    """Mask of samples no axis of which sits at a saturation plateau."""
    a = np.abs(g)
    top = a.max(axis=0)
    ok = np.ones(len(g), dtype=bool)
    for c in range(g.shape[1]):
        if top[c] > 0 and np.count_nonzero(a[:, c] >= 0.999 * top[c]) > 5:
            ok &= a[:, c] < 0.98 * top[c]
    return ok


def time_offset(t_ref: np.ndarray, g_ref: np.ndarray, t: np.ndarray, g: np.ndarray,
                max_offset_s: float = 0.5) -> float:
    """Offset (s) to add to ``t`` to align |g| with |g_ref|, by cross-correlating the
    magnitudes on the reference grid (linear interpolation) with a parabolic peak refinement."""
    dt = float(np.median(np.diff(t_ref)))
    lo, hi = max(t_ref[0], t[0]), min(t_ref[-1], t[-1])
    grid = np.arange(lo, hi, dt)
    a = np.interp(grid, t_ref, np.linalg.norm(g_ref, axis=1))
    b = np.interp(grid, t, np.linalg.norm(g, axis=1))
    a -= a.mean()
    b -= b.mean()
    n = len(grid)
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    xc = np.fft.irfft(np.fft.rfft(a, nfft) * np.conj(np.fft.rfft(b, nfft)), nfft)
    lmax = max(1, min(int(max_offset_s / dt), n // 4))
    lags = np.arange(-lmax, lmax + 1)
    vals = xc[lags % nfft]
    k = int(np.argmax(vals))
    frac = 0.0
    if 0 < k < len(vals) - 1:
        y0, y1, y2 = vals[k - 1], vals[k], vals[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            frac = 0.5 * (y0 - y2) / den
    # xc[L] = Σ a(t+L) b(t): |g_ref|(t+L) matches |g|(t), so stamps of g are L behind
    return float((lags[k] + frac) * dt)


def kabsch(y: np.ndarray, w_ref: np.ndarray) -> np.ndarray:
    """Rotation matrix R minimizing Σ‖(w_ref − w̄_ref) − R(y − ȳ)‖² (Wahba/Kabsch via SVD)."""
    yc = y - y.mean(axis=0)
    wc = w_ref - w_ref.mean(axis=0)
    h = yc.T @ wc
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _golden(f, lo: float, hi: float, tol: float) -> float:
    """Minimum of a unimodal f on [lo, hi] by golden-section search."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return 0.5 * (a + b)


def _offset_sd(cost, off: float, dt: float, n: int) -> float:
    """Standard error of the least-squares offset: Var = 2 σ² / cost'' with σ² = cost / (3n)."""
    h = 0.05 * dt
    c0 = cost(off)
    curv = (cost(off + h) - 2.0 * c0 + cost(off - h)) / (h * h)
    if not curv > 0:
        return float('inf')
    return float(np.sqrt(2.0 * (c0 / max(3 * n - 4, 1)) / curv))


def estimate_mounting(t_ref: np.ndarray, g_ref: np.ndarray, t: np.ndarray, g: np.ndarray,
                      max_offset_s: float = 0.5, ref_noise: float | None = None) -> MountingEstimate:
    """Rotation and time offset of one sensor (t, g) relative to the reference (t_ref, g_ref).

    Times in s on a common epoch, gyro (M, 3) rad/s. Not estimable (identity, offset 0) when
    the reference does not rotate about at least two axes well above its noise.
    ``ref_noise``: the reference's :func:`noise_std`, when already known.
    """
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    g_ref = np.asarray(g_ref, dtype=float)
    g = np.asarray(g, dtype=float)
    if len(g_ref) < MIN_MOTION_SAMPLES or len(g) < MIN_MOTION_SAMPLES:
        return MountingEstimate(False, ident, 0.0, reason='too few samples')
    sig = max(noise_std(g_ref) if ref_noise is None else ref_noise, 1e-9)
    mag = np.linalg.norm(g_ref - np.median(g_ref, axis=0), axis=1)
    moving = mag > 10.0 * sig
    if moving.sum() >= MIN_MOTION_SAMPLES:
        sig = max(sig, noise_std(g))
        moving = mag > 10.0 * sig
    if moving.sum() < MIN_MOTION_SAMPLES:
        return MountingEstimate(False, ident, 0.0, n_samples=int(moving.sum()),
                                reason='no motion: rotation and time offset not estimable')
    off = time_offset(t_ref, g_ref, t, g, max_offset_s)
    # sensor's samples at the reference instants: stamp t + off = t_ref
    gi = np.stack([np.interp(t_ref - off, t, g[:, c]) for c in range(3)], axis=1)
    inside = (t_ref - off >= t[0]) & (t_ref - off <= t[-1])
    use = inside & moving & _unclipped(g_ref) & _unclipped(gi)
    if use.sum() < MIN_MOTION_SAMPLES:
        return MountingEstimate(False, ident, 0.0, n_samples=int(use.sum()),
                                reason='too few samples with motion: rotation and time offset not estimable')
    r = kabsch(gi[use], g_ref[use])
    # refine the offset on the full vectors (rotation held), then the rotation again
    dt = float(np.median(np.diff(t_ref)))

    # Linear interpolation at a fraction f between samples averages the white noise down to
    # ((1-f)² + f²)·σ²: uncorrected, the cost would favour half-sample offsets. Add that back.
    sig_g = noise_std(g)
    t_use = t_ref[use]

    def cost(o: float) -> float:
        yi = np.stack([np.interp(t_use - o, t, g[:, c]) for c in range(3)], axis=1)
        e = (g_ref[use] - g_ref[use].mean(axis=0)) - (yi - yi.mean(axis=0)) @ r.T
        k = np.clip(np.searchsorted(t, t_use - o) - 1, 0, len(t) - 2)
        f = np.clip((t_use - o - t[k]) / (t[k + 1] - t[k]), 0.0, 1.0)
        return float(np.sum(e * e) + 3.0 * sig_g**2 * np.sum(2.0 * f * (1.0 - f)))

    off = _golden(cost, off - dt, off + dt, dt * 1e-3)
    off_sd = _offset_sd(cost, off, dt, int(use.sum()))
    if abs(off) < OFFSET_SIGNIFICANCE * off_sd:
        off = 0.0
    gi = np.stack([np.interp(t_ref - off, t, g[:, c]) for c in range(3)], axis=1)
    r = kabsch(gi[use], g_ref[use])
    yc = gi[use] - gi[use].mean(axis=0)
    wc = g_ref[use] - g_ref[use].mean(axis=0)
    res = wc - yc @ r.T
    rms_res = float(np.sqrt(np.mean(np.sum(res**2, axis=1)) / 3.0))
    lam = np.linalg.eigvalsh(wc.T @ wc / len(wc))
    exc = float(np.sqrt(max(lam[-2], 0.0)) / max(rms_res, 1e-12))
    if exc < MIN_EXCITATION:
        return MountingEstimate(False, ident, 0.0, n_samples=int(use.sum()), residual_rad_s=rms_res,
                                reason=f'motion too weak (2nd principal rate {exc:.1f} x the fit '
                                       f'residual, need {MIN_EXCITATION:g}): not estimable')
    # small-angle sd: residual per axis over the rms rate, over √samples
    rms_sig = float(np.sqrt(np.mean(np.sum(wc**2, axis=1)) / 3.0))
    sd = np.degrees(rms_res / max(rms_sig, 1e-12) / np.sqrt(use.sum()))
    return MountingEstimate(True, matrix_to_quat_wxyz(r), off, angle_sd_deg=float(sd),
                            time_offset_sd_s=off_sd,
                            residual_rad_s=rms_res, n_samples=int(use.sum()))


def rotation_angle_deg(q1: np.ndarray, q2: np.ndarray) -> float:
    """Angle (deg) of the rotation between two [w, x, y, z] quaternions."""
    d = abs(float(np.dot(q1 / np.linalg.norm(q1), q2 / np.linalg.norm(q2))))
    return float(np.degrees(2.0 * np.arccos(min(d, 1.0))))
