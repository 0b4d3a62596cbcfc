"""The motion model of the rate: ν and its derivatives as a chain of integrators. Pure numpy.

Order k = 0 (``random_walk``, the paper's ω), 1 (``acceleration``: ν̇ = α) or 2 (``jerk``: ν̇ = α,
α̇ = j). The highest state is driven by white noise of density q (rad/s^(k+2)/√Hz: the angular
acceleration for k = 0, the jerk for k = 1, the snap for k = 2). Per axis, over dt (the
continuous white-noise integrator chain, e.g. Bar-Shalom, Li & Kirubarajan 2001, §6.2):

    Φ_ij = dt^(j−i) / (j−i)!   (j ≥ i),     Q_ij = q² dt^(a+b+1) / ((a+b+1)·a!·b!),  a = k−i, b = k−j.
"""

from __future__ import annotations

import math

import numpy as np

#: rate model name -> the order k of the chain (derivative states after ν)
ORDERS = {'random_walk': 0, 'acceleration': 1, 'jerk': 2}


def _tables(order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Coefficients and powers of dt in Φ and Q: Φ = Fc·dt^Fp (upper triangle), Q = q²·Qc·dt^Qp."""
    d = order + 1
    i, j = np.meshgrid(np.arange(d), np.arange(d), indexing='ij')
    fp = np.maximum(j - i, 0)
    fc = np.where(j >= i, 1.0 / np.array([math.factorial(int(k)) for k in fp.ravel()]).reshape(d, d), 0.0)
    a, b = order - i, order - j
    qp = a + b + 1
    qc = 1.0 / (qp * np.vectorize(math.factorial)(a) * np.vectorize(math.factorial)(b))
    return fc, fp.astype(float), qc, qp.astype(float)


_TABLES = {k: _tables(k) for k in ORDERS.values()}


def taylor_phi(dt: float, order: int) -> np.ndarray:
    """Φ (k+1, k+1) of one axis over dt."""
    fc, fp, _, _ = _TABLES[order]
    return fc * dt ** fp


def drive_cov(dt: float, order: int, q: float) -> np.ndarray:
    """Q (k+1, k+1) of one axis over dt for drive density q."""
    _, _, qc, qp = _TABLES[order]
    return (q * q) * qc * dt ** qp


def taylor_phi_many(dt: np.ndarray, order: int) -> np.ndarray:
    """Φ for each of K intervals: (K, k+1, k+1)."""
    fc, fp, _, _ = _TABLES[order]
    return fc[None] * np.asarray(dt, float)[:, None, None] ** fp[None]


def drive_cov_many(dt: np.ndarray, order: int, q: float) -> np.ndarray:
    """Q for each of K intervals: (K, k+1, k+1)."""
    _, _, qc, qp = _TABLES[order]
    return (q * q) * qc[None] * np.asarray(dt, float)[:, None, None] ** qp[None]
