"""Writing Imu / Vector3Stamped topics as one MCAP file, in bulk.

Messages go in global log-time order into chunks of about ``chunk_bytes``; every Message record
(header + CDR payload) of a topic has the same size, so a chunk is filled through one numpy
structured view per topic (no per-message Python), from a template holding the constant bytes.
While chunk j is built, worker threads zstd-compress the ones before it.
"""

from __future__ import annotations

import os
import struct
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np
import zstandard

from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import Fields
from virtual_gyro.io.rosbag2.mcap_format import (
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_SCHEMA,
    OP_STATISTICS,
    OP_SUMMARY_OFFSET,
    REC,
    U16,
    U32,
    U64,
    Scratch,
    w_map_str,
    w_rec,
    w_str,
)
from virtual_gyro.io.rosbag2.outgoing import Out, merge_order
from virtual_gyro.io.rosbag2.protocols import MCAP_MAGIC, WriteOptions
from virtual_gyro.io.rosbag2.typeinfo import type_info

_PREFIX = 31  # MCAP Message record: opcode u8, length u64, channel u16, sequence u32, log u64, publish u64
_as_strided = np.lib.stride_tricks.as_strided


def _record_dtype(size: int, fields: Fields) -> np.dtype:
    """A whole Message record (header, then the ``size``-byte stamped payload) as one structured dtype."""
    d = imu_cdr.stamped_dtype(size, fields, offset=_PREFIX)
    names = ['op', 'reclen', 'channel', 'seq', 'log', 'pub', *d.names]
    formats = ['u1', '<u8', '<u2', '<u4', '<u8', '<u8'] + [d.fields[n][0] for n in d.names]
    offsets = [0, 1, 9, 11, 15, 23] + [d.fields[n][1] for n in d.names]
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': d.itemsize})


def _record_template(o: Out, dt: np.dtype, channel: int) -> tuple[np.ndarray, list[str]]:
    """The bytes shared by every record of ``o`` (header, encapsulation, frame_id and the constant
    fields: broadcast views, e.g. REP 145 orientation defaults) and the names of the other fields."""
    const = {n: v[:1] for n, v in o.values.items() if v.ndim == 2 and len(v) and v.strides[0] == 0}
    t = np.zeros(1, dtype=dt)
    t['op'] = OP_MESSAGE
    t['reclen'] = _PREFIX - 9 + o.size
    t['channel'] = channel
    imu_cdr.fill_stamped(t, np.zeros(1, np.int64), o.frame_id, const)
    return t.view(np.uint8).copy(), [n for n in o.values if n not in const]


def compress_workers() -> int:
    """Threads compressing chunks while the next is built: two on a multi-core machine."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return 2 if n > 1 else 1


class _Definitions(NamedTuple):
    """The Schema records (one per message type) and Channel records (one per topic)."""

    types: list[str]
    schemas: bytes
    channels: bytes


def _definitions(outs: list[Out]) -> _Definitions:
    types = list(dict.fromkeys(o.msgtype for o in outs))
    schemas = b''
    for sid, t in enumerate(types, 1):
        data = type_info(t)[0].encode()
        schemas += w_rec(OP_SCHEMA, U16.pack(sid) + w_str(t) + w_str('ros2msg') + U32.pack(len(data)) + data)
    channels = b''
    for cid, o in enumerate(outs, 1):
        meta = {'offered_qos_profiles': '[]', 'topic_type_hash': type_info(o.msgtype)[1]}
        channels += w_rec(OP_CHANNEL, struct.pack('<HH', cid, types.index(o.msgtype) + 1) + w_str(o.topic)
                          + w_str('cdr') + w_map_str(meta))
    return _Definitions(types, schemas, channels)


@dataclass(frozen=True)
class _Layout:
    """Where every message goes: the global log-time order, record sizes and chunk spans."""

    tix: np.ndarray  # topic index, per message in log order
    rix: np.ndarray  # row index within its topic
    log: np.ndarray  # log time
    rsize: np.ndarray  # record size per topic
    ends: np.ndarray  # end offset of each record in the concatenated records
    spans: list[tuple[int, int]]  # messages [a, z) of each chunk


def _layout(outs: list[Out], chunk_bytes: int) -> _Layout:
    """Cut the log-ordered records into chunks whenever the running size passes a multiple of chunk_bytes."""
    tix, rix, log = merge_order(outs)
    rsize = np.array([_PREFIX + o.size for o in outs], dtype=np.int64)
    sizes = rsize[tix] if tix.size else np.zeros(0, np.int64)
    ends = np.cumsum(sizes)
    cuts = np.searchsorted(ends, np.arange(chunk_bytes, int(ends[-1]) if ends.size else 0, chunk_bytes),
                           side='left') + 1 if ends.size else np.zeros(0, np.int64)
    bounds = np.unique(np.concatenate([[0], cuts, [tix.size]])).tolist() if tix.size else [0]
    return _Layout(tix, rix, log, rsize, ends, list(zip(bounds[:-1], bounds[1:], strict=True)))


class _ChannelIndex(NamedTuple):
    cid: int
    entries: np.ndarray  # (k, 2) '<u8' [log time, offset in the chunk]


class _ChunkBuilder:
    """The uncompressed records of a chunk, built in one of ``n_buffers`` reusable buffers."""

    def __init__(self, outs: list[Out], lay: _Layout, n_buffers: int) -> None:
        self.outs, self.lay = outs, lay
        self.dtypes = [_record_dtype(o.size, o.fields) for o in outs]
        self.templates = [_record_template(o, dt, ti + 1) for ti, (o, dt) in enumerate(zip(outs, self.dtypes,
                                                                                           strict=True))]
        self.scratch = [Scratch() for _ in range(n_buffers)]

    def build(self, j: int, a: int, z: int) -> tuple[np.ndarray, list[_ChannelIndex]]:
        """Chunk ``j``: the records of messages a..z (global order) and their per-channel index."""
        lay = self.lay
        t_c, r_c, l_c = lay.tix[a:z], lay.rix[a:z], lay.log[a:z]
        base = lay.ends[a - 1] if a else 0
        pos = np.concatenate([[0], lay.ends[a:z - 1] - base]).astype(np.int64)
        usize = int(lay.ends[z - 1] - base)
        buf = self.scratch[j % len(self.scratch)].get('chunk', usize)
        one = t_c.size and int(t_c[0]) == int(t_c[-1]) and (t_c == t_c[0]).all()
        index = []
        for ti in ([int(t_c[0])] if one else np.unique(t_c).tolist()):
            sel = slice(None) if one else np.flatnonzero(t_c == ti)
            self._place(buf, ti, pos[sel], r_c[sel], l_c[sel])
            index.append(_ChannelIndex(ti + 1, np.stack([l_c[sel], pos[sel]], axis=1).astype('<u8')))
        return buf, index

    def _place(self, buf: np.ndarray, ti: int, p: np.ndarray, rows: np.ndarray, logs: np.ndarray) -> None:
        """The records of rows ``rows`` of topic ``ti`` at offsets ``p`` of ``buf``."""
        k = p.size
        rs = int(self.lay.rsize[ti])
        step = int(p[1] - p[0]) if k > 1 else rs
        if k == 1 or (step >= rs and bool((np.diff(p) == step).all())):
            # evenly spaced records (one topic, or topics in turn): filled in place in the chunk
            at = buf[int(p[0]):]
            rec = np.ndarray((k,), dtype=self.dtypes[ti], buffer=at, strides=(step,))
            self._fill(rec, _as_strided(at, shape=(k, rs), strides=(step, 1)), ti, rows, logs)
        else:
            rec = np.empty(k, dtype=self.dtypes[ti])
            self._fill(rec, rec.view(np.uint8).reshape(k, rs), ti, rows, logs)
            win = _as_strided(buf, shape=(buf.size - rs + 1, rs), strides=(1, 1))
            win[p] = rec.view(np.uint8).reshape(k, rs)

    def _fill(self, rec: np.ndarray, rec_bytes: np.ndarray, ti: int, rows: np.ndarray,
              logs: np.ndarray) -> None:
        """Complete Message records (header + CDR payload) of rows of topic ``ti`` into ``rec``
        (``rec_bytes``: the same memory as (k, itemsize) uint8)."""
        o = self.outs[ti]
        tmpl, variable = self.templates[ti]
        k = rows.size
        sl = slice(int(rows[0]), int(rows[-1]) + 1) if int(rows[-1]) - int(rows[0]) + 1 == k else rows
        rec_bytes[:] = tmpl    # the constant bytes (every byte is covered by a field)
        rec['seq'] = rows
        rec['log'] = logs
        rec['pub'] = logs
        sec, nsec = imu_cdr.split_stamp(o.stamp_ns[sl])
        rec['sec'] = sec
        rec['nanosec'] = nsec
        for n in variable:
            rec[n] = o.values[n][sl]


class _Compressor:
    """zstd at ``level``, one compressor per worker thread (they are not thread-safe); no-op for ''."""

    def __init__(self, name: str, level: int) -> None:
        self.name, self.level = name, level
        self._local = threading.local()

    def __call__(self, buf: np.ndarray) -> bytes | np.ndarray:
        if not self.name:
            return buf
        comp = getattr(self._local, 'comp', None)
        if comp is None:
            comp = self._local.comp = zstandard.ZstdCompressor(level=self.level)
        return comp.compress(buf)


class _Pending(NamedTuple):
    """A chunk handed to the compressing workers."""

    data: Future  # of its (compressed) records
    usize: int  # uncompressed size
    index: list[_ChannelIndex]
    t0: int  # first and last log time
    t1: int


class _McapFile:
    """An MCAP file being written: header and definitions, chunks with their message indexes,
    then metadata, the summary (definitions, chunk indexes, statistics), its offsets and the footer."""

    def __init__(self, fh: BinaryIO, comp_name: str, defs: _Definitions) -> None:
        self.fh, self.comp_name, self.defs = fh, comp_name, defs
        self.chunk_index: list[bytes] = []
        fh.write(MCAP_MAGIC)
        fh.write(w_rec(OP_HEADER, w_str('ros2') + w_str('virtual_gyro')))
        fh.write(defs.schemas + defs.channels)

    def chunk(self, p: _Pending) -> None:
        """Write a Chunk record and its Message Index records; keep its Chunk Index record."""
        fh = self.fh
        data = p.data.result()
        chunk_off = fh.tell()
        body_head = struct.pack('<QQQI', p.t0, p.t1, p.usize, 0) + w_str(self.comp_name) + U64.pack(len(data))
        fh.write(REC.pack(OP_CHUNK, len(body_head) + len(data)) + body_head)
        fh.write(data)
        chunk_len = fh.tell() - chunk_off
        idx_offsets = {}
        for cid, ent in p.index:
            idx_offsets[cid] = fh.tell()
            eb = ent.astype('<u8').tobytes()
            fh.write(w_rec(OP_MESSAGE_INDEX, U16.pack(cid) + U32.pack(len(eb)) + eb))
        idx_len = fh.tell() - chunk_off - chunk_len
        ent = b''.join(U16.pack(c) + U64.pack(v) for c, v in idx_offsets.items())
        self.chunk_index.append(w_rec(OP_CHUNK_INDEX, struct.pack('<QQQQ', p.t0, p.t1, chunk_off, chunk_len)
                                      + U32.pack(len(ent)) + ent + U64.pack(idx_len) + w_str(self.comp_name)
                                      + U64.pack(len(data)) + U64.pack(p.usize)))

    def _group(self, op: int, blob: bytes) -> tuple[int, int, int]:
        """Write a summary group: (opcode, start, length) for its Summary Offset record."""
        start = self.fh.tell()
        self.fh.write(blob)
        return op, start, len(blob)

    def finish(self, metadata_text: str, statistics: bytes) -> None:
        """Metadata, Data End, the summary, the summary offsets, the footer and the closing magic."""
        fh = self.fh
        meta_start = fh.tell()
        fh.write(w_rec(OP_METADATA, w_str('rosbag2') + w_map_str({'serialized_metadata': metadata_text})))
        meta_len = fh.tell() - meta_start
        fh.write(w_rec(OP_DATA_END, U32.pack(0)))
        summary_start = fh.tell()
        blobs = ((OP_SCHEMA, self.defs.schemas), (OP_CHANNEL, self.defs.channels),
                 (OP_CHUNK_INDEX, b''.join(self.chunk_index)))
        groups = [self._group(op, blob) for op, blob in blobs if blob]
        groups.append(self._group(OP_METADATA_INDEX, w_rec(OP_METADATA_INDEX, U64.pack(meta_start)
                                                           + U64.pack(meta_len) + w_str('rosbag2'))))
        groups.append(self._group(OP_STATISTICS, statistics))
        so_start = fh.tell()
        for op, start, length in groups:
            fh.write(w_rec(OP_SUMMARY_OFFSET, struct.pack('<BQQ', op, start, length)))
        fh.write(w_rec(OP_FOOTER, struct.pack('<QQI', summary_start, so_start, 0)))
        fh.write(MCAP_MAGIC)


def _statistics(outs: list[Out], lay: _Layout, n_types: int, n_chunks: int) -> bytes:
    """The Statistics record: message, schema, channel, attachment, metadata and chunk counts,
    the log-time range and the per-channel message counts."""
    counts = b''.join(U16.pack(i + 1) + U64.pack(len(o.recv_ns)) for i, o in enumerate(outs))
    t0 = int(lay.log.min()) if lay.log.size else 0
    t1 = int(lay.log.max()) if lay.log.size else 0
    return w_rec(OP_STATISTICS, U64.pack(int(lay.tix.size)) + U16.pack(n_types)
                 + struct.pack('<IIII', len(outs), 0, 1, n_chunks) + struct.pack('<QQ', t0, t1)
                 + U32.pack(len(counts)) + counts)


def write_mcap(dst: Path, outs: list[Out], metadata_text: str, options: WriteOptions) -> None:
    """The messages of ``outs`` as an MCAP file with a full summary (ros2 bag and rosbags read it)."""
    defs = _definitions(outs)
    lay = _layout(outs, options.chunk_bytes)
    comp_name = 'zstd' if options.compression == 'zstd' else ''
    workers = compress_workers() if comp_name else 1
    # chunk j is built in buffer j % (workers + 1) while the workers compress the `workers` before it
    builder = _ChunkBuilder(outs, lay, workers + 1)
    squeeze = _Compressor(comp_name, options.level)
    with open(dst, 'wb') as fh, ThreadPoolExecutor(workers) as pool:
        out = _McapFile(fh, comp_name, defs)
        queue: list[_Pending] = []
        for j, (a, z) in enumerate(lay.spans):
            buf, index = builder.build(j, a, z)
            queue.append(_Pending(pool.submit(squeeze, buf), buf.size, index,
                                  int(lay.log[a:z].min()), int(lay.log[a:z].max())))
            if len(queue) > workers:
                out.chunk(queue.pop(0))
        while queue:
            out.chunk(queue.pop(0))
        out.finish(metadata_text, _statistics(outs, lay, len(defs.types), len(out.chunk_index)))


class McapWriter:
    """The MCAP :class:`~virtual_gyro.io.rosbag2.protocols.StorageWriter`."""

    def write(self, dst: Path, outs: list[Out], metadata_text: str, options: WriteOptions) -> None:
        write_mcap(dst, outs, metadata_text, options)
