"""The engine's output: :class:`EstimateBatch`, K estimates of the virtual gyro. Pure numpy.

Published quantities (see the README's "What the covariance means"):

- ``omega``: ν = ω + c, the virtual gyro's rate. c, the minimum-variance common-mode bias of the
  array, is unobservable without an external reference (reduced model) and is part of the output.
- ``omega_cov`` = P_νν + σ_c²·I, σ_c = ``common_mode_bias_stddev`` (default: the virtual gyro's
  predicted bias instability from the calibration). robot_localization has no gyro-bias state and
  takes each message as an independent measurement: keep the default there. Use 0 for a
  downstream estimator with its own gyro-bias state (an INS/VIO filter), which then estimates c.
- ``accel``: inverse-variance weighted mean of the latest accelerometer sample of each sensor,
  rotated to the body frame, calibrated bias removed; lever-arm effects are ignored.
- ``biases``: per sensor, in its own frame, its calibrated turn-on bias plus its estimated
  deviation from the common mode: y_i - R_iᵀ·omega ≈ biases[i] + noise.
- ``bandwidth_hz``: the motion model's bandwidth in force, (q/N_a)^(1/(k+1))/2π for the drive
  density q, the chain's order k and the array's white noise density N_a (core/bandwidth.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np


@dataclass
class EstimateBatch:
    """K estimates: body-clock stamps, ν (rad/s), its covariance, accel, per-sensor biases."""

    stamp_ns: np.ndarray    # (K,) int64
    omega: np.ndarray       # (K, 3) rad/s, body frame
    omega_cov: np.ndarray   # (K, 3, 3)
    accel: np.ndarray       # (K, 3) m/s², body frame
    accel_cov: np.ndarray   # (K, 3, 3)
    biases: np.ndarray      # (K, N, 3) rad/s, each sensor's own frame (see the module docstring)
    bandwidth_hz: np.ndarray  # (K,) the motion model's bandwidth in force

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @staticmethod
    def empty(n: int) -> EstimateBatch:
        """No estimate, for an array of ``n`` sensors."""
        return EstimateBatch(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                             np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, n, 3)), np.zeros(0))

    def take(self, rows: np.ndarray) -> EstimateBatch:
        """The estimates at ``rows`` (a mask or indices)."""
        return EstimateBatch(*[getattr(self, f.name)[rows] for f in fields(EstimateBatch)])

    @staticmethod
    def concat(batches: Sequence[EstimateBatch]) -> EstimateBatch:
        """The batches one after the other (at least one)."""
        batches = list(batches)
        if not batches:
            raise ValueError('concat needs at least one batch')
        return EstimateBatch(*[np.concatenate([getattr(b, f.name) for b in batches])
                               for f in fields(EstimateBatch)])
