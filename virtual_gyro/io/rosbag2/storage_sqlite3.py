"""The SQLite3 storage (rosbag2 schema version 4, Jazzy): reader and writer.

Reading fetches the wanted topics' rows in one query and decodes each topic's payloads as one
batch (:func:`virtual_gyro.io.imu_cdr.decode_batch`); writing inserts every message with one
``executemany`` in log-time order.
"""

from __future__ import annotations

import os
import sqlite3
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard

from virtual_gyro.errors import UserError
from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import Decoded
from virtual_gyro.io.rosbag2.outgoing import Out, merge_order
from virtual_gyro.io.rosbag2.protocols import (
    FIELDS,
    Bag,
    Corrupt,
    Keep,
    Topic,
    TopicData,
    WriteOptions,
    in_log_order,
)
from virtual_gyro.io.rosbag2.typeinfo import generic_decoder, type_info


# ------------------------------------------------------------------------------------ reading
@contextmanager
def _sqlite(f: Path, compressed: bool) -> Iterator[sqlite3.Connection]:
    """A read-only connection to storage file ``f`` (decompressed to a temporary file first for
    file compression)."""
    tmp = None
    if compressed:
        import tempfile
        fd, tmp = tempfile.mkstemp(suffix='.db3')
        with os.fdopen(fd, 'wb') as out, open(f, 'rb') as fh:
            try:
                zstandard.ZstdDecompressor().copy_stream(fh, out)
            except zstandard.ZstdError as exc:
                raise UserError(f'{f}: corrupt zstd-compressed bag file ({exc})') from None
        src = Path(tmp)
    else:
        src = f
    try:
        conn = sqlite3.connect(f'file:{src.absolute()}?mode=ro&immutable=1', uri=True)
        try:
            yield conn
        finally:
            conn.close()
    finally:
        if tmp:
            os.unlink(tmp)


def _sqlite_topics(conn: sqlite3.Connection) -> dict[str, Topic]:
    rows = conn.execute('SELECT id, name, type FROM topics').fetchall()
    counts = dict(conn.execute('SELECT topic_id, count(*) FROM messages GROUP BY topic_id').fetchall())
    out: dict[str, Topic] = {}
    for tid, name, typ in rows:
        t = out.setdefault(name, Topic(name, typ))
        t.count += counts.get(tid, 0)
    return out


@dataclass
class _Acc:
    """Decoded parts of one topic, file by file."""

    parts: list[Decoded] = field(default_factory=list)
    recv: list[np.ndarray] = field(default_factory=list)


def _read_file(conn: sqlite3.Connection, want_types: set[str], topics: set[str] | None,
               message_compressed: bool, accs: dict[str, _Acc], keep: Keep = None) -> None:
    """Decode the wanted topics of one storage file into ``accs``."""
    rows = conn.execute('SELECT id, name, type FROM topics').fetchall()
    want = {tid: (name, typ) for tid, name, typ in rows
            if typ in want_types and (topics is None or name in topics)}
    if not want:
        return
    q = ','.join(str(int(t)) for t in want)
    res = conn.execute(f'SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({q}) ORDER BY id')
    fetched = res.fetchall()
    if not fetched:
        return
    tids, stamps, datas = zip(*fetched, strict=True)
    del fetched
    tids_a = np.array(tids, dtype=np.int64)
    stamps_a = np.array(stamps, dtype=np.int64)
    if message_compressed:
        d = zstandard.ZstdDecompressor()
        datas = [d.decompress(x) for x in datas]
    for tid, (name, typ) in want.items():
        idx = np.flatnonzero(tids_a == tid)
        if not idx.size:
            continue
        payloads = [datas[i] for i in idx.tolist()] if idx.size != len(datas) else datas
        dec = imu_cdr.decode_batch(payloads, FIELDS[typ], fallback=generic_decoder(typ), keep=keep)
        acc = accs.setdefault(name, _Acc())
        acc.parts.append(dec)
        acc.recv.append(stamps_a[idx])


class Sqlite3Reader:
    """The SQLite3 :class:`~virtual_gyro.io.rosbag2.protocols.StorageReader`."""

    def topics(self, f: Path, file_compressed: bool) -> dict[str, Topic]:
        with _sqlite(f, file_compressed) as conn:
            return _sqlite_topics(conn)

    def read(self, bag: Bag, msgtype: str, names: list[str], progress: bool,
             keep: Keep) -> dict[str, TopicData]:
        accs: dict[str, _Acc] = {}
        for f in bag.files:
            try:
                with _sqlite(f, bag.file_compressed) as conn:
                    _read_file(conn, {msgtype}, set(names), bag.message_compressed, accs, keep)
            except (Corrupt, sqlite3.DatabaseError, struct.error) as exc:
                raise UserError(f'{f}: corrupt bag file ({exc})') from None
        out = {}
        for name in names:
            acc = accs.get(name, _Acc())
            dec = imu_cdr.concat_decoded(acc.parts, FIELDS[msgtype], keep)
            recv = np.concatenate(acc.recv) if acc.recv else np.zeros(0, np.int64)
            out[name] = in_log_order(dec, recv)
        return out


# ------------------------------------------------------------------------------------ writing
_SCHEMA = """
CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
  serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL,
  type_description_hash TEXT NOT NULL);
CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL,
  encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);
CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
  data BLOB NOT NULL);
INSERT INTO schema(schema_version, ros_distro) VALUES (4, 'jazzy');
"""


def write_sqlite(dst: Path, outs: list[Out], metadata_text: str) -> None:
    """The messages of ``outs`` (uncompressed) as a SQLite3 storage file."""
    conn = sqlite3.connect(str(dst))
    try:
        conn.execute('PRAGMA journal_mode=OFF')
        conn.execute('PRAGMA synchronous=OFF')
        conn.executescript(_SCHEMA)
        for t in dict.fromkeys(o.msgtype for o in outs):
            msgdef, h = type_info(t)
            conn.execute('INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition, '
                         'type_description_hash) VALUES (?, ?, ?, ?)', (t, 'ros2msg', msgdef, h))
        for cid, o in enumerate(outs, 1):
            conn.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                         (cid, o.topic, o.msgtype, 'cdr', '[]', type_info(o.msgtype)[1]))
        payloads = []
        for o in outs:
            arr = np.zeros(len(o.stamp_ns), dtype=imu_cdr.stamped_dtype(o.size, o.fields))
            imu_cdr.fill_stamped(arr, o.stamp_ns, o.frame_id, o.values)
            payloads.append(imu_cdr.split_payloads(arr.tobytes(), o.size))
        tix, rix, log = merge_order(outs)
        data = map(lambda t, r: payloads[t][r], tix.tolist(), rix.tolist())
        rows = zip((tix + 1).tolist(), log.tolist(), data, strict=True)
        conn.executemany('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)', rows)
        conn.execute('CREATE INDEX timestamp_idx ON messages (timestamp ASC)')
        conn.execute('INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)', (9, metadata_text))
        conn.commit()
    finally:
        conn.close()


class Sqlite3Writer:
    """The SQLite3 :class:`~virtual_gyro.io.rosbag2.protocols.StorageWriter` (chunking and
    compression options do not apply)."""

    def write(self, dst: Path, outs: list[Out], metadata_text: str, options: WriteOptions) -> None:
        write_sqlite(dst, outs, metadata_text)
