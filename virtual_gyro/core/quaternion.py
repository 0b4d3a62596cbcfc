"""Quaternion [w, x, y, z] -> rotation matrix (the TF convention of the calibration document)."""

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
