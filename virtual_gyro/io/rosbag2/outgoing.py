"""The topics to write: validated typed records and their log-time merge order."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.errors import UserError
from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import IMU_FIELDS, VECTOR3_FIELDS, Fields
from virtual_gyro.io.rosbag2.protocols import IMU_TYPE, VECTOR3_TYPE


@dataclass
class Out:
    """One topic to write: its field arrays, stamps and receive (log) times."""

    topic: str
    msgtype: str
    frame_id: str
    stamp_ns: np.ndarray
    recv_ns: np.ndarray
    values: dict[str, np.ndarray]
    fields: Fields

    @property
    def size(self) -> int:
        """CDR payload size in bytes (the same for every message: one frame_id)."""
        return imu_cdr.payload_size(len(self.frame_id.encode('utf-8')) + 1, self.fields)


def outs_of(path: Path, imu: Sequence[ImuSeries], vectors: Sequence[Vector3Series]) -> list[Out]:
    """The topics to write to ``path``, checked (topic names, finite values, stamps, receive times)."""
    outs = []
    for s in imu:
        outs.append(Out(s.topic, IMU_TYPE, s.frame_id, s.stamp_ns, s.recv_ns, imu_cdr.imu_values(s),
                        IMU_FIELDS))
    for v in vectors:
        outs.append(Out(v.topic, VECTOR3_TYPE, v.frame_id, v.stamp_ns, v.stamp_ns, {'vector': v.vector},
                        VECTOR3_FIELDS))
    seen = set()
    for o in outs:
        if not o.topic.startswith('/'):
            raise UserError(f'{path}: topic {o.topic!r}: a topic name must start with /')
        if o.topic in seen:
            raise UserError(f'{path}: topic {o.topic}: given twice')
        seen.add(o.topic)
        for name, v in o.values.items():
            if not np.isfinite(v[:1] if v.ndim == 2 and v.strides[0] == 0 else v).all():
                raise UserError(f'{path}: topic {o.topic}: {name} holds NaN or infinite values; '
                                'refusing to write')
        try:
            imu_cdr.split_stamp(o.stamp_ns)
        except ValueError as exc:
            raise UserError(f'{path}: topic {o.topic}: {exc}') from None
        if o.recv_ns.size and o.recv_ns.min() < 0:
            raise UserError(f'{path}: topic {o.topic}: negative receive time')
    return outs


class MergeOrder(NamedTuple):
    """Every message in global log-time order (stable: ties keep the topic order)."""

    tix: np.ndarray  # topic index (into ``outs``)
    rix: np.ndarray  # row index within its topic
    log: np.ndarray  # log time (ns)


def merge_order(outs: list[Out]) -> MergeOrder:
    """Global log-time order of the messages of ``outs``."""
    recv = np.concatenate([o.recv_ns for o in outs]) if outs else np.zeros(0, np.int64)
    tix = np.concatenate([np.full(len(o.recv_ns), i, dtype=np.int64) for i, o in enumerate(outs)]) \
        if outs else np.zeros(0, np.int64)
    rix = np.concatenate([np.arange(len(o.recv_ns)) for o in outs]) if outs else np.zeros(0, np.int64)
    order = np.argsort(recv, kind='stable')
    return MergeOrder(tix[order], rix[order], recv[order])
