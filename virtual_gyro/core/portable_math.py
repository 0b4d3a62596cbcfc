"""Elementary functions and small linear algebra that give the same bits on every CPU.

The simulator's output for a seed must not depend on the BLAS/LAPACK kernel, numpy's SIMD dispatch or
the thread count. Everything here is built from IEEE 754 basic operations only (+, −, ×, ÷, √ and
rounding to an integer), each of which is correctly rounded: numpy's elementwise ufuncs for these give
the same result in every SIMD lane width, and Python floats are IEEE doubles. No BLAS call (``@``,
``np.dot``, ``np.linalg``), no libm or SVML transcendental, and no factorization that is defined only
up to a choice (an eigenbasis of a repeated eigenvalue) is used.

Accuracy: ``sin_cos`` and ``exp`` are within a few ulp of the correctly rounded value for the
arguments the simulator uses (|x| < 1e7 rad for sin/cos).
"""

from __future__ import annotations

import math
from decimal import Decimal, localcontext

import numpy as np
from numpy.typing import ArrayLike


def _split(value: Decimal, bits: int) -> tuple[float, Decimal]:
    """The leading ``bits`` significant bits of ``value`` as a float, and the exact remainder."""
    e = math.frexp(float(value))[1]
    head = math.ldexp(float(round(value * Decimal(2) ** (bits - e))), e - bits)
    return head, value - Decimal(head)


def _three_parts(value: Decimal) -> tuple[float, float, float]:
    """value ≈ c1 + c2 + c3, c1 and c2 with 30 significant bits (so k·c1, k·c2 are exact for |k| < 2²³)."""
    c1, rest = _split(value, 30)
    c2, rest = _split(rest, 30)
    return c1, c2, float(rest)


_PI = '3.14159265358979323846264338327950288419716939937510582097494459230781640628620899863'
_LN2 = '0.693147180559945309417232121458176568075500134360255254120680009493393621969694715605'
with localcontext() as _ctx:     # 80 digits for the constants, without touching the global context
    _ctx.prec = 80
    _PIO2 = _three_parts(Decimal(_PI) / 2)
    _LN2_PARTS = _three_parts(Decimal(_LN2))
    _TWO_OVER_PI = float(2 / Decimal(_PI))
    _INV_LN2 = float(1 / Decimal(_LN2))
#: Taylor coefficients, exact to double rounding: sin to x²¹, cos to x²⁰ on |r| ≤ π/4 (next term < 1e-21)
_SIN = [(-1.0) ** k / math.factorial(2 * k + 1) for k in range(11)]
_COS = [(-1.0) ** k / math.factorial(2 * k) for k in range(11)]
#: exp(r) to r¹⁸ on |r| ≤ ln2/2 (next term < 1e-24)
_EXP = [1.0 / math.factorial(k) for k in range(19)]


def _horner(coeffs: list[float], x: np.ndarray) -> np.ndarray:
    """Σ coeffs[k]·x^k by Horner's rule, one multiply and one add per step (never fused)."""
    p = np.full_like(x, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        p = p * x
        p = p + c
    return p


def sin_cos(x: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """sin x and cos x: Cody-Waite reduction by π/2 in three parts, Taylor kernels on [−π/4, π/4]."""
    x = np.asarray(x, dtype=float)
    k = np.rint(x * _TWO_OVER_PI)
    r = x - k * _PIO2[0]
    r = r - k * _PIO2[1]
    r = r - k * _PIO2[2]
    r2 = r * r
    s = _horner(_SIN, r2) * r
    c = _horner(_COS, r2)
    q = np.mod(k, 4.0)
    sin = np.where(q == 0, s, np.where(q == 1, c, np.where(q == 2, -s, -c)))
    cos = np.where(q == 0, c, np.where(q == 1, -s, np.where(q == 2, -c, s)))
    return sin, cos


def sin(x: ArrayLike) -> np.ndarray:
    """sin x, the same bits on every CPU (see :func:`sin_cos`)."""
    return sin_cos(x)[0]


def exp(x: ArrayLike) -> np.ndarray:
    """eˣ = 2ᵏ·e^r, r = x − k·ln2 (three-part Cody-Waite), Taylor kernel; exact scaling by ldexp."""
    x = np.asarray(x, dtype=float)
    k = np.rint(x * _INV_LN2)
    r = x - k * _LN2_PARTS[0]
    r = r - k * _LN2_PARTS[1]
    r = r - k * _LN2_PARTS[2]
    return np.ldexp(_horner(_EXP, r), k.astype(np.int64))


def sqrt_sum_squares(v: ArrayLike) -> float:
    """‖v‖₂ of a short vector: the correctly rounded sum (math.fsum), then √ (no BLAS ``dnrm2``)."""
    return math.sqrt(math.fsum(float(a) * float(a) for a in np.ravel(v)))


def psd_cholesky(a: ArrayLike, tol: float = 1e-12) -> np.ndarray:
    """Lower-triangular L with L·Lᵀ = A for a symmetric positive semi-definite A.

    The Cholesky factor is unique for a positive definite A, unlike an eigenbasis. A pivot that
    vanishes (below ``tol``·max diagonal: a singular A, e.g. ρ = 1) gives a zero column. Computed in
    Python floats with correctly rounded sums (math.fsum), so no LAPACK kernel is involved.
    """
    m = np.asarray(a, dtype=float)
    n = m.shape[0]
    scale = max((float(m[i, i]) for i in range(n)), default=0.0)
    low = [[0.0] * n for _ in range(n)]
    for j in range(n):
        d = math.fsum([float(m[j, j])] + [-low[j][k] * low[j][k] for k in range(j)])
        if d <= tol * scale:
            continue
        low[j][j] = math.sqrt(d)
        for i in range(j + 1, n):
            s = math.fsum([float(m[i, j])] + [-low[i][k] * low[j][k] for k in range(j)])
            low[i][j] = s / low[j][j]
    return np.array(low)


def times_transpose(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """x·Mᵀ for a (rows, n) x and a small (p, n) M, as elementwise products summed in index order.

    Replaces ``x @ m.T``, whose BLAS kernel (FMA or not, blocking) changes the last bits by CPU.
    Zero entries of M are skipped (a triangular factor costs half).
    """
    cols = np.ascontiguousarray(x.T)
    out = np.zeros((m.shape[0], x.shape[0]))
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            c = float(m[i, j])
            if c != 0.0:
                out[i] += cols[j] * c
    return np.ascontiguousarray(out.T)


def quaternion_matrix(q: ArrayLike) -> np.ndarray:
    """R(q) of a unit quaternion [w, x, y, z], normalized here (Python floats, no BLAS)."""
    n = sqrt_sum_squares(q)
    w, x, y, z = (float(c) / n for c in np.ravel(q))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_product(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q of (m, 4) arrays [w, x, y, z]: the rotation q, then p."""
    pw, px, py, pz = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    qw, qx, qy, qz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=1)


def normalized(q: np.ndarray) -> np.ndarray:
    """Rows of q divided by their norm (squares summed in index order)."""
    n = np.sqrt(((q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1]) + q[:, 2] * q[:, 2]) + q[:, 3] * q[:, 3])
    return q / n[:, None]


def quaternion_from_rotvec(v: np.ndarray) -> np.ndarray:
    """[w, x, y, z] of rotation vectors v (m, 3): cos(θ/2), sin(θ/2)·v/θ; series for θ < 1e-3."""
    theta = np.sqrt((v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]) + v[:, 2] * v[:, 2])
    s, c = sin_cos(0.5 * theta)
    small = theta < 1e-3
    t2 = theta * theta
    series = 0.5 - t2 / 48.0 + (t2 * t2) / 3840.0
    scale = np.where(small, series, s / np.where(small, 1.0, theta))
    return np.concatenate([c[:, None], v * scale[:, None]], axis=1)
