"""The published acceleration: the inverse-variance mean of each sensor's latest accelerometer sample.

Each sensor's latest sample (rotated to the body frame, calibrated bias removed) as of each output
time, weighted by its information Λ_i = (R_i diag(n_i²·rate_i) R_iᵀ)⁻¹ (n_i: its accelerometer
noise density): acc = C Σ Λ_i a_i, C = (Σ Λ_i)⁻¹. Lever-arm effects are ignored. Pure numpy.
"""

from __future__ import annotations

import numpy as np

from virtual_gyro.core.calibration import Calibration


class AccelMean:
    """Weights per pattern of sensors heard from (cached) and each sensor's last sample so far."""

    def __init__(self, cal: Calibration, rot: np.ndarray, default_density: float) -> None:
        """``rot`` (N, 3, 3) sensor → body; ``default_density`` (m/s²/√Hz) where the calibration has none."""
        n = self.n = cal.n
        self.info = np.empty((n, 3, 3))
        self._weights: dict[bytes, tuple] = {}
        self._all: tuple | None = None      # the weights of every sensor (the usual case)
        for i, s in enumerate(cal.sensors):
            nd = np.where(s.accel.noise_density > 0, s.accel.noise_density, default_density)
            cov = rot[i] @ np.diag(nd ** 2 * s.rate_hz) @ rot[i].T
            self.info[i] = np.linalg.inv(cov)
        self.reset()

    def reset(self) -> None:
        """No sample of any sensor yet."""
        self.last = np.zeros((self.n, 3))
        self.seen = np.zeros(self.n, dtype=bool)

    def latest(self, sensor: np.ndarray, ep_mask: np.ndarray, ep_size: np.ndarray, acc_body: np.ndarray,
               rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each sensor's latest sample as of each output's record (``rec``: 0 = before this call,
        e = after epoch e-1 of the call's epochs ``ep_mask``/``ep_size``), and whether it has one
        (K, N); keeps each sensor's last sample for the next call."""
        n = self.n
        K = rec.size
        E = ep_mask.size
        acc_prev, seen_prev = self.last.copy(), self.seen.copy()
        lat = np.empty((K, n, 3))
        have = np.empty((K, n), dtype=bool)
        full = (1 << n) - 1
        sync = bool(K and E and sensor.size == n * E and np.all(ep_mask == full) and rec.min() >= 1)
        if sync:   # every epoch holds every sensor: the latest samples are the epoch's own
            lat[:] = acc_body.reshape(E, n, 3)[rec - 1]
            have[:] = True
        if sync and E == 1:   # one epoch of every sensor, in sensor order
            self.last[:] = acc_body
            self.seen[:] = True
        elif sensor.size:   # each sensor's last sample
            at = np.full(n, -1)
            np.maximum.at(at, sensor, np.arange(sensor.size))
            u = np.flatnonzero(at >= 0)
            self.last[u] = acc_body[at[u]]
            self.seen[u] = True
        if not K or sync:
            return lat, have
        ep_of_sample = np.repeat(np.arange(E), ep_size)
        for i in range(n):   # forward fill of each sensor's sample index over the records
            sel = np.flatnonzero(sensor == i)
            idx = np.full(E + 1, -1, dtype=np.int64)
            idx[ep_of_sample[sel] + 1] = sel
            np.maximum.accumulate(idx, out=idx)
            li = idx[rec]
            okp = li >= 0
            lat[:, i] = np.where(okp[:, None], acc_body[np.maximum(li, 0)] if sel.size else 0.0,
                                 acc_prev[i])
            have[:, i] = okp | seen_prev[i]
        return lat, have

    def mean(self, lat: np.ndarray, have: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The weighted mean of the latest samples ``lat`` (K, N, 3) where ``have``, and its
        covariance C (1e6·I where no sensor has a sample yet)."""
        K, n = have.shape
        if K and have.all():       # every sensor heard from (the usual case): one weight set
            if self._all is None:
                self._all = self._weights_of(np.ones(n, dtype=bool))
            C, _, Wf = self._all
            return lat.reshape(K, -1) @ Wf, np.repeat(C[None], K, axis=0)
        acc = np.zeros((K, 3))
        acov = np.zeros((K, 3, 3))
        patterns = np.unique(have, axis=0)
        for pattern in patterns:
            rows = np.flatnonzero((have == pattern).all(axis=1))
            if not pattern.any():
                acov[rows] = np.eye(3) * 1e6    # no accelerometer sample yet: unknown
                continue
            C, used, Wf = self._weights_of(pattern)
            if rows.size == K and used.size == n:
                acc = lat.reshape(K, -1) @ Wf
            else:
                acc[rows] = lat[rows][:, used].reshape(rows.size, -1) @ Wf
            acov[rows] = C
        return acc, acov

    def _weights_of(self, pattern: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Weights of the sensors in ``pattern`` (cached): C = (Σ Λ_i)⁻¹, the sensors used, and W
        (3·n_used, 3) with acc = lat @ W."""
        key = pattern.tobytes()
        hit = self._weights.get(key)
        if hit is None:
            info = self.info[pattern]
            C = np.linalg.inv(info.sum(axis=0))
            Wt = np.einsum('ab,ibc->iac', C, info)            # (n_used, 3, 3)
            hit = self._weights[key] = (C, np.flatnonzero(pattern), Wt.transpose(1, 0, 2).reshape(3, -1).T)
        return hit
