"""The reference the production filter is checked against: a plain per-sample filterpy loop.

Same matrices as the engine (``engine.model``), one predict + update per sample, no fast path,
no stacking. Used by the equality tests and by ``bench/fusion.py`` as the speed baseline.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from virtual_gyro.core.engine import FusionEngine


def filterpy_reference(engine: FusionEngine, s: np.ndarray, st: np.ndarray, g: np.ndarray,
                       limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run samples (sensor ``s``, header stamp ``st``, gyro ``g``), sorted by body stamp, through
    filterpy's ``KalmanFilter``; return (body stamps, the state after each sample), the first
    ``limit`` samples only when given."""
    model = engine.model
    kf = KalmanFilter(dim_x=model.dim, dim_z=3)
    kf.x = np.zeros((model.dim, 1))
    kf.P = model.P0.copy()
    kf.F = np.eye(model.dim)
    body = engine.body_stamp(s, st)
    y = g - engine.gyro_bias[s]
    m = s.size if limit is None else min(limit, s.size)
    xs = np.empty((m, model.dim))
    t_last = body[0]
    for k in range(m):
        dt = (body[k] - t_last) * 1e-9
        if dt > 0:
            phi, qd = model.transition(dt)
            kf.F = np.eye(model.dim) if phi is None else phi
            kf.Q = qd
            kf.predict()
        t_last = body[k]
        kf.update(y[k].reshape(3, 1), R=model.R[s[k]], H=model.H[s[k]])
        xs[k] = kf.x[:, 0]
    return body[:m], xs
