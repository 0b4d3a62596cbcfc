"""Zero-rate update: the array's common-mode gyro bias from a still window, and its write-back.

Pure numpy, no ROS. A static array cannot separate its common-mode bias c from ω: the fused rate ν
contains it (IEEE Std 952's bias, common to every sensor, is unobservable from their differences).
While the platform is known to be still, ω = 0 (Earth rate aside), so the mean of ν over the last
``window_s`` of estimate stamps is c (Earth rate included); the live node subtracts it from every
output afterwards. :func:`calibration_with_bias` writes the filter's per-sensor biases, plus c seen in
each sensor's frame (R_iᵀ·c), back into a calibration.
"""

from __future__ import annotations

import copy
from collections import deque
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.calibration import Calibration


def vector_text(v: np.ndarray | None) -> str:
    """``[x, y, z]`` with 6 significant digits (``none`` for no vector): the node's text form."""
    return 'none' if v is None else '[' + ', '.join(f'{x:.6g}' for x in np.ravel(v)) + ']'


class ZeroRateResult(NamedTuple):
    """Outcome of one zero-rate update: taken or not, and the sentence saying why."""

    ok: bool
    message: str


class ZeroRate:
    """Common-mode bias c = mean ν over a still window of the fused output (see the module docstring)."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        #: c (rad/s, body frame) once an update succeeded; subtracted from the output from then on
        self.offset: np.ndarray | None = None
        self._buf: deque[tuple[int, float, float, float]] = deque()

    def reset_window(self) -> None:
        """Forget the window (a reset of the timeline); a known offset stays."""
        self._buf.clear()

    def add(self, stamp_ns: np.ndarray, omega: np.ndarray, _accel: np.ndarray) -> None:
        """Append published estimates (stamps, ν before the offset) and drop those older than the window."""
        buf = self._buf
        buf.extend(zip(stamp_ns.tolist(), *omega.T.tolist(), strict=True))
        if buf:
            oldest = buf[-1][0] - round(self.window_s * 1e9)
            while buf and buf[0][0] < oldest:
                buf.popleft()

    def update(self, still_threshold: float) -> ZeroRateResult:
        """Take c = mean ν over the window, if the window is full (≥ 0.9 ``window_s``) and looks
        still (per-axis std of ν ≤ ``still_threshold`` rad/s)."""
        if len(self._buf) < 2:
            return ZeroRateResult(False, 'no fused output yet')
        arr = np.array(self._buf, dtype=float)
        span = (self._buf[-1][0] - self._buf[0][0]) * 1e-9
        if span < 0.9 * self.window_s:
            return ZeroRateResult(
                False, f'only {span:.2f} s of output, need zero_rate_window_s = {self.window_s} s')
        nu = arr[:, 1:]
        std = nu.std(axis=0)
        if np.any(std > still_threshold):
            return ZeroRateResult(False, f'platform not still: std of the fused rate {vector_text(std)} '
                                         f'rad/s exceeds zero_rate_still_threshold_rad_s = {still_threshold}')
        self.offset = nu.mean(axis=0)
        return ZeroRateResult(True, f'common-mode bias {vector_text(self.offset)} rad/s from {len(nu)} '
                                    f'estimates over {span:.2f} s (std {vector_text(std)} rad/s)')


def calibration_with_bias(cal: Calibration, biases: np.ndarray, rot: np.ndarray,
                          common_mode: np.ndarray | None) -> Calibration:
    """A copy of ``cal`` whose gyro.bias are the filter's estimates (sensor frames).

    ``biases[i]`` (the engine's: calibrated turn-on bias + estimated deviation from the common
    mode) plus, when known from a zero-rate update, the common-mode bias c seen in sensor i's
    frame, R_iᵀ·c (``rot[i]`` = R_i, sensor -> body).
    """
    out = copy.deepcopy(cal)
    for i, s in enumerate(out.sensors):
        b = np.asarray(biases[i], dtype=float).copy()
        if common_mode is not None:
            b += rot[i].T @ common_mode
        s.gyro.bias = b
    out.notes = [*out.notes, 'gyro.bias: written by fusion_node ~/save_bias'
                 + (' (with the zero-rate common mode)' if common_mode is not None else '')]
    return out
