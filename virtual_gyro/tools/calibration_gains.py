"""``calibration_node``'s gain step: each gyro's 3×3 gain relative to the array, from the motion.

The sensors' raw (sensor-frame) rates are put on sensor 0's grid, each shifted by its estimated
time offset (:func:`virtual_gyro.core.timing.common_grid`: window averages kept), over the stretches
every sensor covers; :func:`virtual_gyro.core.array_gains.fit_gains` then fits the gains G_i with the
estimated rotations R_i, y_i = G_i R_iᵀ ω + b_i, under the convention (1/n) Σ R_i G_i R_iᵀ = I, with
a block-bootstrap 95 % interval per element. Not estimable (a mounting not estimated, the motion
not exciting all 3 axes, too few common samples): identity gains and a reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from virtual_gyro.core import array_gains, mounting, timing
from virtual_gyro.core.series import ImuSeries

__all__ = ['GainStep', 'SensorGain', 'fit_array_gains']


class SensorGain(NamedTuple):
    """One sensor's fitted gain (3, 3), its 95 % interval (3, 3, 2) and κ (3,), the misfit per rad/s."""

    gain: np.ndarray
    interval_95: np.ndarray
    residual: np.ndarray


@dataclass(frozen=True)
class GainStep:
    """The gain fit of the array (``fit``, None when it could not be attempted) of the sensors
    ``topics`` and, when the gains are not estimable, ``reason``: why they are the identity."""

    topics: tuple[str, ...]
    fit: array_gains.GainFit | None
    reason: str = ''

    @property
    def estimable(self) -> bool:
        return self.fit is not None and self.fit.estimable

    def per_sensor(self) -> dict[str, SensorGain]:
        """Topic -> its :class:`SensorGain`; empty when not estimable."""
        if not self.estimable:
            return {}
        f = self.fit
        return {t: SensorGain(g, iv, k) for t, g, iv, k in zip(
            self.topics, f.gain, f.gain_interval_95, f.relative_residual, strict=True)}

    def extra(self) -> dict:
        """The document's ``gain_fit`` section: what the fit used and how well it fitted."""
        d: dict = {'estimated': self.estimable}
        if self.fit is not None:
            d['samples'] = int(self.fit.n_samples)
            d['excitation'] = _finite(self.fit.excitation)
        if self.estimable:
            d['residual_sd_deg_per_s'] = {t: np.degrees(r).tolist()
                                          for t, r in zip(self.topics, self.fit.residual_sd, strict=True)}
        else:
            d['note'] = self.reason
        d['method'] = ('relative gains y_i = gain_i R_i^T w + b_i, rank-3 weighted least squares over '
                       'the whole recording on sensor 0\'s grid, mean body-frame gain = identity, '
                       '95% intervals from a 2-s block bootstrap')
        return d


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def fit_array_gains(series: Sequence[ImuSeries], reports: Sequence[timing.TimingReport],
                    mounts: Sequence[mounting.MountingEstimate], epoch: int) -> GainStep:
    """The gains of the sensors ``series`` (their timing ``reports``, their ``mounts`` relative to
    sensor 0, stamps in ns after ``epoch``) on sensor 0's grid."""
    topics = tuple(s.topic for s in series)
    late = [s.topic for s, m in zip(series[1:], mounts[1:], strict=True) if not m.estimable]
    if late:
        return GainStep(topics, None, f'mounting of {", ".join(late)} not estimated')
    starts = [[t + m.time_offset_s for t in timing.segment_times(r, epoch)]
              for r, m in zip(reports, mounts, strict=True)]
    segs = [timing.uniform_segments(r, s.gyro) for s, r in zip(series, reports, strict=True)]
    grid = timing.common_grid(starts, segs, [r.dt_s for r in reports])
    if not grid:
        return GainStep(topics, None, 'the sensors share no common stretch of time')
    n = len(series)
    z = np.concatenate(grid, axis=0)
    gyro = np.ascontiguousarray(z.reshape(len(z), n, 3).transpose(1, 0, 2))
    rotations = np.array([m.rotation for m in mounts], dtype=float)
    fit = array_gains.fit_gains(gyro, rotations, 1.0 / reports[0].dt_s)
    return GainStep(topics, fit, '' if fit.estimable else fit.reason)
