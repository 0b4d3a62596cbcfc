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


def taylor_phi(dt: float, order: int) -> np.ndarray:
    """Φ (k+1, k+1) of one axis over dt."""
    d = order + 1
    F = np.eye(d)
    for i in range(d):
        for j in range(i + 1, d):
            F[i, j] = dt ** (j - i) / math.factorial(j - i)
    return F


def drive_cov(dt: float, order: int, q: float) -> np.ndarray:
    """Q (k+1, k+1) of one axis over dt for drive density q."""
    d = order + 1
    Q = np.empty((d, d))
    for i in range(d):
        for j in range(d):
            a, b = order - i, order - j
            Q[i, j] = q * q * dt ** (a + b + 1) / ((a + b + 1) * math.factorial(a) * math.factorial(b))
    return Q


def taylor_phi_many(dt: np.ndarray, order: int) -> np.ndarray:
    """Φ for each of K intervals: (K, k+1, k+1)."""
    d = order + 1
    F = np.broadcast_to(np.eye(d), (dt.size, d, d)).copy()
    for i in range(d):
        for j in range(i + 1, d):
            F[:, i, j] = dt ** (j - i) / math.factorial(j - i)
    return F


def drive_cov_many(dt: np.ndarray, order: int, q: float) -> np.ndarray:
    """Q for each of K intervals: (K, k+1, k+1)."""
    d = order + 1
    Q = np.empty((dt.size, d, d))
    for i in range(d):
        for j in range(d):
            a, b = order - i, order - j
            Q[:, i, j] = q * q * dt ** (a + b + 1) / ((a + b + 1) * math.factorial(a) * math.factorial(b))
    return Q
