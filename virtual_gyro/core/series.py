"""ImuSeries: one Imu topic as numpy arrays (the unit the bag I/O and the core exchange)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ImuSeries:
    """All messages of one sensor_msgs/Imu topic, in message (log) order.

    Shapes, for M messages: ``stamp_ns`` (M,) int64 header stamps; ``recv_ns`` (M,) int64
    log/receive stamps; ``gyro`` and ``accel`` (M, 3) float64, rad/s and m/s²;
    ``orientation`` (M, 4) [x, y, z, w] as in the message; the three covariances (M, 9).
    """

    topic: str
    frame_id: str
    stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    recv_ns: np.ndarray | None = None
    orientation: np.ndarray | None = None
    orientation_cov: np.ndarray | None = None
    gyro_cov: np.ndarray | None = None
    accel_cov: np.ndarray | None = None
    #: per-message frame_id where it varies within the topic (rare); else None
    frame_ids: list[str] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.stamp_ns = np.asarray(self.stamp_ns, dtype=np.int64)
        m = self.stamp_ns.shape[0]
        self.gyro = np.asarray(self.gyro, dtype=np.float64).reshape(m, 3)
        self.accel = np.asarray(self.accel, dtype=np.float64).reshape(m, 3)
        if self.recv_ns is None:
            self.recv_ns = self.stamp_ns.copy()
        else:
            self.recv_ns = np.asarray(self.recv_ns, dtype=np.int64)
        if self.orientation is None:
            self.orientation = np.zeros((m, 4))
            self.orientation[:, 3] = 1.0
        if self.orientation_cov is None:
            self.orientation_cov = np.zeros((m, 9))
            self.orientation_cov[:, 0] = -1.0  # REP 145: no orientation
        if self.gyro_cov is None:
            self.gyro_cov = np.zeros((m, 9))
        if self.accel_cov is None:
            self.accel_cov = np.zeros((m, 9))

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def t(self) -> np.ndarray:
        """Header stamps in seconds since the first message (float64)."""
        return (self.stamp_ns - self.stamp_ns[0]) * 1e-9 if len(self) else np.zeros(0)

    def slice(self, sel: slice | np.ndarray) -> ImuSeries:
        """A new series holding the messages selected by ``sel``."""
        return ImuSeries(
            topic=self.topic, frame_id=self.frame_id, stamp_ns=self.stamp_ns[sel],
            gyro=self.gyro[sel], accel=self.accel[sel], recv_ns=self.recv_ns[sel],
            orientation=self.orientation[sel], orientation_cov=self.orientation_cov[sel],
            gyro_cov=self.gyro_cov[sel], accel_cov=self.accel_cov[sel])


@dataclass
class Vector3Series:
    """A geometry_msgs/Vector3Stamped topic as arrays: ``stamp_ns`` (M,), ``vector`` (M, 3)."""

    topic: str
    frame_id: str
    stamp_ns: np.ndarray
    vector: np.ndarray

    def __post_init__(self) -> None:
        self.stamp_ns = np.asarray(self.stamp_ns, dtype=np.int64)
        self.vector = np.asarray(self.vector, dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])
