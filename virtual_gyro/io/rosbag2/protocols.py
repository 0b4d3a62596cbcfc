"""The records and protocols the rosbag2 storages share (one reader and one writer per storage).

A :class:`StorageReader` lists the topics of one storage file and reads the wanted topics of a
bag; a :class:`StorageWriter` writes the outgoing topics into one storage file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import IMU_FIELDS, VECTOR3_FIELDS, Decoded, Fields

if TYPE_CHECKING:
    from virtual_gyro.io.rosbag2.outgoing import Out

IMU_TYPE = 'sensor_msgs/msg/Imu'
VECTOR3_TYPE = 'geometry_msgs/msg/Vector3Stamped'
MCAP_MAGIC = b'\x89MCAP0\r\n'
SQLITE_MAGIC = b'SQLite format 3\x00'
ZSTD_MAGIC = b'\x28\xb5\x2f\xfd'
#: float64 fields of each supported message type, in wire order
FIELDS: dict[str, Fields] = {IMU_TYPE: IMU_FIELDS, VECTOR3_TYPE: VECTOR3_FIELDS}
#: float64 fields to decode (None: all)
Keep = tuple[str, ...] | None


class Corrupt(Exception):
    """Malformed storage file (turned into a UserError naming the file)."""


@dataclass
class Topic:
    """One topic of a bag and its message count."""

    name: str
    msgtype: str
    count: int = 0


@dataclass
class Bag:
    """An opened rosbag2: its storage files and how they are compressed."""

    path: Path
    storage: str  # 'mcap' | 'sqlite3'
    files: list[Path]
    compression_mode: str = ''  # '', 'file', 'message'

    @property
    def file_compressed(self) -> bool:
        return self.compression_mode == 'file'

    @property
    def message_compressed(self) -> bool:
        return self.compression_mode == 'message'


class TopicData(NamedTuple):
    """The decoded messages of one topic and their log (receive) times."""

    decoded: Decoded
    recv_ns: np.ndarray


def in_log_order(dec: Decoded, recv: np.ndarray) -> TopicData:
    """``dec`` and ``recv`` stably sorted by log time (unchanged when already in order)."""
    if recv.size > 1 and (np.diff(recv) < 0).any():
        order = np.argsort(recv, kind='stable')
        dec = imu_cdr.take_decoded(dec, order)
        recv = recv[order]
    return TopicData(dec, recv)


@dataclass(frozen=True)
class WriteOptions:
    """How a storage file is written (MCAP: chunk size and zstd level; SQLite3 ignores them)."""

    chunk_bytes: int
    compression: str | None  # 'zstd' or None
    level: int = 1


class StorageReader(Protocol):
    """Reads one storage format."""

    def topics(self, f: Path, file_compressed: bool) -> dict[str, Topic]:
        """Every topic of storage file ``f`` (raises Corrupt and the format's own errors)."""
        ...

    def read(self, bag: Bag, msgtype: str, names: list[str], progress: bool,
             keep: Keep) -> dict[str, TopicData]:
        """Topics ``names`` (all of ``msgtype``) of every file of ``bag``, in log order."""
        ...


class StorageWriter(Protocol):
    """Writes one storage format."""

    def write(self, dst: Path, outs: list[Out], metadata_text: str, options: WriteOptions) -> None:
        """The messages of ``outs`` in log-time order into storage file ``dst``."""
        ...
