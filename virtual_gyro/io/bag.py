"""rosbag2 read/write for sensor_msgs/Imu (and Vector3Stamped) topics, MCAP or SQLite3, in bulk.

The public face of :mod:`virtual_gyro.io.rosbag2` (one module per storage, behind the protocols
of :mod:`~virtual_gyro.io.rosbag2.protocols`). Reading parses MCAP records directly and decodes
all payloads of one size through one numpy view (:mod:`virtual_gyro.io.imu_cdr`); anything
outside the fixed CDR layout goes to rosbags' generic deserializer. Writing builds MCAP chunks
from structured arrays (no per-message Python) and a Jazzy-compatible ``metadata.yaml``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.errors import UserError
from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import IMU_FIELDS
from virtual_gyro.io.rosbag2.mcap_stream import GROUP_MESSAGES, NotStreamable, stream_mcap, streamable
from virtual_gyro.io.rosbag2.metadata import open_bag
from virtual_gyro.io.rosbag2.outgoing import outs_of
from virtual_gyro.io.rosbag2.protocols import IMU_TYPE, VECTOR3_TYPE, WriteOptions
from virtual_gyro.io.rosbag2.reader import list_typed, read_topics, select
from virtual_gyro.io.rosbag2.typeinfo import generic_decoder
from virtual_gyro.io.rosbag2.writer import write_bag

__all__ = ['IMU_FIELD_NAMES', 'IMU_TYPE', 'VECTOR3_TYPE', 'NotStreamable', 'generic_decoder',
           'list_imu_topics', 'read_imu_bag', 'read_vector3_bag', 'stream_imu_bag', 'streams',
           'write_imu_bag']

#: what ``read_imu_bag(fields=...)`` can name (stamps, gyro and accel are always read)
IMU_FIELD_NAMES = ('stamp', 'gyro', 'accel', 'orientation', 'orientation_cov', 'gyro_cov', 'accel_cov')


def list_imu_topics(path: str | os.PathLike[str]) -> dict[str, int]:
    """Topic → message count for every sensor_msgs/msg/Imu topic of the bag (sorted by topic)."""
    return list_typed(open_bag(path), IMU_TYPE)


def read_imu_bag(path: str | os.PathLike[str], topics: Sequence[str] | None = None, *,
                 start_ns: int | None = None, end_ns: int | None = None,
                 progress: bool = False, fields: Sequence[str] | None = None) -> dict[str, ImuSeries]:
    """Read sensor_msgs/Imu topics of a rosbag2 (directory, .mcap or .db3) into :class:`ImuSeries`.

    ``topics`` None reads every Imu topic in sorted order, else the given ones in that order.
    Messages are in log (receive) order; ``recv_ns`` is the bag's log time. ``start_ns``/``end_ns``
    keep messages whose *header* stamp is in ``[start_ns, end_ns)``. ``fields`` (names from
    :data:`IMU_FIELD_NAMES`; None: all) limits the decoding: stamps, gyro and accel are always read,
    orientation and covariances only when named, else they are read-only broadcast views of the
    REP 145 defaults (identity, ``orientation_cov[0] = -1``, zero covariances).
    """
    keep = _kept(fields)
    bag = open_bag(path)
    names = select(bag, IMU_TYPE, topics)
    out = {}
    for name, (dec, recv) in read_topics(bag, IMU_TYPE, names, progress, keep).items():
        if start_ns is not None or end_ns is not None:
            inside = np.ones(len(dec), dtype=bool)
            if start_ns is not None:
                inside &= dec.stamp_ns >= start_ns
            if end_ns is not None:
                inside &= dec.stamp_ns < end_ns
            if not inside.all():
                dec, recv = imu_cdr.take_decoded(dec, inside), recv[inside]
        out[name] = imu_cdr.decoded_to_imu(dec, name, recv)
    return out


def streams(path: str | os.PathLike[str]) -> bool:
    """True when :func:`stream_imu_bag` can read the bag (indexed MCAP, no file compression)."""
    return streamable(open_bag(path))


def stream_imu_bag(path: str | os.PathLike[str], topics: Sequence[str] | None = None, *,
                   fields: Sequence[str] | None = None,
                   group_messages: int = GROUP_MESSAGES) -> Iterator[dict[str, ImuSeries]]:
    """The Imu topics of an indexed MCAP bag a piece at a time (about ``group_messages``): topic → its
    next messages, in log order within the piece (:mod:`virtual_gyro.io.rosbag2.mcap_stream`).
    ``fields`` as for :func:`read_imu_bag`. :class:`NotStreamable` (before the first piece) for
    other storages: read the bag whole."""
    keep = _kept(fields)
    bag = open_bag(path)
    names = select(bag, IMU_TYPE, topics)
    for piece in stream_mcap(bag, IMU_TYPE, names, keep, group_messages):
        yield {name: imu_cdr.decoded_to_imu(dec, name, recv) for name, (dec, recv) in piece.items()}


def _kept(fields: Sequence[str] | None) -> tuple[str, ...] | None:
    """The float fields to decode for ``fields`` (None: all)."""
    if fields is None:
        return None
    bad = [f for f in fields if f not in IMU_FIELD_NAMES]
    if bad:
        raise ValueError(f'unknown Imu field(s) {bad}; choose from {", ".join(IMU_FIELD_NAMES)}')
    return tuple(n for n, _ in IMU_FIELDS if n in ('gyro', 'accel') or n in fields)


def read_vector3_bag(path: str | os.PathLike[str],
                     topics: Sequence[str] | None = None) -> dict[str, Vector3Series]:
    """Read geometry_msgs/Vector3Stamped topics into :class:`Vector3Series` (log order)."""
    bag = open_bag(path)
    names = select(bag, VECTOR3_TYPE, topics)
    out = {}
    for name, (dec, _recv) in read_topics(bag, VECTOR3_TYPE, names, False).items():
        counts = np.bincount(dec.frame_index, minlength=len(dec.frame_ids)) if len(dec) else np.ones(1, int)
        out[name] = Vector3Series(topic=name, frame_id=dec.frame_ids[int(np.argmax(counts))],
                                  stamp_ns=dec.stamp_ns, vector=dec.values['vector'])
    return out


def write_imu_bag(path: str | os.PathLike[str], imu: Sequence[ImuSeries], *,
                  vectors: Sequence[Vector3Series] = (), storage: str = 'mcap',
                  compression: str | None = 'zstd', chunk_bytes: int = 1 << 21) -> None:
    """Write Imu (and Vector3Stamped) series as a rosbag2 directory, atomically.

    Messages are interleaved across topics in log-time order (log time = ``recv_ns``; stable, so
    ties keep the given topic order). MCAP chunks are zstd-compressed by default; ``storage`` may
    be ``'sqlite3'`` (uncompressed). ``ros2 bag`` (Jazzy) and rosbags read the result.
    """
    if storage not in ('mcap', 'sqlite3'):
        raise UserError(f'{path}: unknown storage {storage!r} (use mcap or sqlite3)')
    if compression not in (None, '', 'zstd', 'none'):
        raise UserError(f'{path}: unknown compression {compression!r} (use zstd or none)')
    final = Path(path)
    outs = outs_of(final, imu, vectors)
    write_bag(final, outs, storage, WriteOptions(chunk_bytes, 'zstd' if compression == 'zstd' else None))
