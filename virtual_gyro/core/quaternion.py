"""Quaternion [w, x, y, z] <-> rotation matrix (the TF convention of the calibration document)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def rotation_matrix(q: ArrayLike) -> np.ndarray:
    """R(q) for a unit quaternion [w, x, y, z] (normalized here), shape (3, 3).

    For a mounting ``rotation`` (TF body -> sensor) it maps sensor-frame vectors into the body
    frame: ``ω_body = R(q) · y_sensor``.
    """
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_from_matrix(r: ArrayLike) -> np.ndarray:
    """[w, x, y, z] of a rotation matrix (Shepperd's method), w ≥ 0."""
    m = np.asarray(r, dtype=float)
    tr = np.trace(m)
    cands = np.array([tr, m[0, 0], m[1, 1], m[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = k - 1
        j, k2 = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k2, k2], 1e-300))
        q = np.zeros(4)
        q[0] = (m[k2, j] - m[j, k2]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k2] = (m[k2, i] + m[i, k2]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
