"""What the engine needs of a fault detector: the :class:`Screener` and :class:`Detector` protocols.

:class:`~virtual_gyro.core.faults.FaultDetector` is the detector. A :class:`Screener` decides the
samples of one :meth:`FusionEngine.process` call in its place (``screener=``): fuse_all's
screening ahead (:mod:`~virtual_gyro.core.screen_ahead`) hands the filter the decisions a forked
child made with the engine's own detector, then moves that detector's end state over with
:meth:`Detector.export_state` / :meth:`Detector.import_state`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from virtual_gyro.core.faults import DetectorState, FaultConfig


class ScreenInput(NamedTuple):
    """The arguments of one :meth:`Screener.screen` call, in (body stamp, sensor) order."""

    sensor: np.ndarray     # (M,) sensor index
    body: np.ndarray       # (M,) body stamp, ns
    raw: np.ndarray        # (M, 3) the readings, rad/s, sensor frame
    z: np.ndarray          # (M, 3) calibrated bias removed, body frame: z_i = R_i (y_i − b_i)
    bad: np.ndarray        # (M,) NaN/Inf samples (never accepted)


@runtime_checkable
class Screener(Protocol):
    """Decides samples: the accept mask and the covariance inflation (M, 3) of an unisolated fault."""

    def screen(self, sensor: np.ndarray, body: np.ndarray, raw: np.ndarray, z: np.ndarray,
               bad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]: ...


@runtime_checkable
class Detector(Screener, Protocol):
    """A fault detector with state: what :class:`~virtual_gyro.core.engine.FusionEngine` reads."""

    cfg: FaultConfig
    status: np.ndarray                  # (N,) faults.OK / EXCLUDED / SUSPECT
    events: list[tuple[int, int, str]]  # (body stamp, sensor, what)
    unisolated_alarms: int
    exclusions: np.ndarray              # (N,) counters kept across a time restart
    rejected: np.ndarray
    saturated: np.ndarray

    @property
    def unisolated(self) -> str:
        """'' or the test of a fault detected but not isolated."""
        ...

    def reset(self) -> None:
        """Back to the state before any sample."""

    def health(self, i: int) -> dict:
        """Sensor ``i``'s fault fields of :class:`~virtual_gyro.core.engine_health.SensorHealth`."""
        ...

    def isolating(self) -> bool:
        """Enough sensors (≥ 3) not excluded to tell which one is faulty."""
        ...

    def export_state(self) -> DetectorState:
        """Everything the detector learned, a picklable copy, for :meth:`import_state`."""
        ...

    def import_state(self, state: DetectorState) -> None:
        """Take over a state from :meth:`export_state` of a detector of the same configuration."""
