"""The IEEE Std 952 gyro error processes: their Allan variance and their generators (SI).

Each generator draws one term of ``y = ω + …`` for n samples at period T from a given random stream;
the simulator (core/simulator.py) adds them up.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from virtual_gyro.core.ieee952 import FLICKER
from virtual_gyro.core.portable_math import psd_cholesky, times_transpose


def allan_variance_model(tau: ArrayLike, Q: ArrayLike = 0.0, N: ArrayLike = 0.0, B: ArrayLike = 0.0,
                         K: ArrayLike = 0.0, R: ArrayLike = 0.0) -> np.ndarray:
    """IEEE Std 952 Allan variance: σ²(τ) = 3Q²/τ² + N²/τ + (2 ln2/π)B² + K²τ/3 + R²τ²/2 (SI)."""
    tau = np.asarray(tau, dtype=float)
    return (3.0 * np.square(Q) / tau**2 + np.square(N) / tau + FLICKER * np.square(B)
            + np.square(K) * tau / 3.0 + np.square(R) * tau**2 / 2.0)


def allan_deviation_model(tau: ArrayLike, Q: ArrayLike = 0.0, N: ArrayLike = 0.0, B: ArrayLike = 0.0,
                          K: ArrayLike = 0.0, R: ArrayLike = 0.0) -> np.ndarray:
    """Square root of :func:`allan_variance_model`."""
    return np.sqrt(allan_variance_model(tau, Q, N, B, K, R))


def white_rate_noise(n: int, dt: float, N: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Angle random walk: white rate noise of density N (rad/s/√Hz), std N/√T. Shape (n, len(N))."""
    N = np.atleast_1d(np.asarray(N, dtype=float))
    return rng.standard_normal((n, N.size)) * (N / math.sqrt(dt))


def quantization_noise(n: int, dt: float, Q: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Quantization noise Q (rad): the rate of a white angle error of std Q, (e_k - e_{k-1})/T."""
    Q = np.atleast_1d(np.asarray(Q, dtype=float))
    e = rng.standard_normal((n + 1, Q.size)) * Q
    return np.diff(e, axis=0) / dt


def _regular_length(n: int) -> int:
    """The smallest 2^a·3^b·5^c ≥ n (a fast FFT length)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35 << max(0, (-(-n // p35) - 1).bit_length())  # p35 times the power of 2 ≥ n/p35
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def flicker_rate_noise(n: int, dt: float, B: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Bias instability B (rad/s): 1/f rate noise with one-sided PSD B²/(π f), Allan floor 0.664·B.

    White Gaussian noise is shaped by 1/√f in the frequency domain over a record twice as long
    as needed (so the circular wrap-around falls outside the kept samples); the DC bin is zero.
    The white noise is drawn directly as its spectrum (independent complex Gaussian bins).
    """
    B = np.atleast_1d(np.asarray(B, dtype=float))
    length = _regular_length(2 * n)
    nf = length // 2 + 1
    # the rfft of `length` unit-variance white samples: E|X_k|² = length, real DC and Nyquist bins
    spec = rng.standard_normal((B.size, nf, 2)).view(np.complex128)[..., 0]
    spec *= math.sqrt(length / 2.0)
    if length % 2 == 0:
        spec[:, -1] = spec[:, -1].real * math.sqrt(2.0)
    f = np.fft.rfftfreq(length, dt)
    gain = np.zeros_like(f)
    # white noise of unit variance has one-sided PSD 2T; the gain turns it into 1/(π f)
    gain[1:] = np.sqrt(1.0 / (math.pi * f[1:] * 2.0 * dt))
    spec *= gain
    x = np.fft.irfft(spec, n=length, axis=-1)[:, :n] * B[:, None]
    return np.ascontiguousarray(x.T)


def brownian_motion(t: np.ndarray, K: np.ndarray, corr: np.ndarray, rng: np.random.Generator, *,
                    t0: float | None = None, b0: np.ndarray | None = None) -> np.ndarray:
    """Rate random walk: N correlated Brownian motions of intensities K (rad/s²/√Hz) at times t (s).

    ``corr`` is the N×N correlation matrix of the drivers (the paper's eq. 13). The motion starts
    at ``b0`` (default 0) at time ``t0`` (default ``t[0]``), so a long record can be drawn in
    consecutive pieces. Returns (len(t), N).
    """
    inc = rng.standard_normal((t.size, K.size))
    if not np.array_equal(corr, np.eye(K.size)):
        # the unique Cholesky factor (an eigenbasis is arbitrary within a repeated eigenvalue, and
        # LAPACK kernels pick different ones), applied without BLAS: the same bits on every CPU
        inc = times_transpose(inc, psd_cholesky(corr))
    sdt = np.sqrt(np.diff(t, prepend=t[0] if t0 is None else t0))
    if sdt.size > 2 and np.all(sdt[2:] == sdt[1]):  # a uniform grid: one scale for all rows
        inc[1:] *= sdt[1] * K
        inc[0] *= sdt[0] * K
    else:
        inc *= sdt[:, None] * K[None, :]
    b = np.cumsum(inc, axis=0, out=inc)
    if b0 is not None:
        b += b0
    return b
