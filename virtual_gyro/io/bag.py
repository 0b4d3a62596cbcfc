"""rosbag2 read/write for sensor_msgs/Imu (and Vector3Stamped) topics, MCAP or SQLite3, in bulk.

Reading parses MCAP records directly: the summary's chunk indexes and the per-channel
MessageIndex records give every message's offset in its (once-decompressed) chunk, and all
payloads of one size decode through one numpy view (:mod:`virtual_gyro.io.imu_cdr`). Anything
outside the fixed CDR layout goes to rosbags' generic deserializer. Writing builds MCAP chunks
from structured arrays (no per-message Python) and a Jazzy-compatible ``metadata.yaml``.
"""

from __future__ import annotations

import mmap
import os
import sqlite3
import struct
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np
import yaml
import zstandard

from virtual_gyro.atomic import atomic_path
from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.errors import UserError
from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import IMU_FIELDS, VECTOR3_FIELDS, Decoded, Fields

IMU_TYPE = 'sensor_msgs/msg/Imu'
VECTOR3_TYPE = 'geometry_msgs/msg/Vector3Stamped'
MCAP_MAGIC = b'\x89MCAP0\r\n'
SQLITE_MAGIC = b'SQLite format 3\x00'
_FIELDS = {IMU_TYPE: IMU_FIELDS, VECTOR3_TYPE: VECTOR3_FIELDS}
_YAML_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)  # libyaml when present: 10x faster
_YAML_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)


class _Corrupt(Exception):
    """Internal: malformed storage file (turned into a UserError naming the path)."""


# ------------------------------------------------------------------------------------ generic fallback
@cache
def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def generic_decoder(msgtype: str) -> Callable[[bytes], tuple]:
    """rosbags' generic CDR deserializer in the ``imu_cdr`` fallback form."""
    ts = _typestore()

    def decode(raw: bytes) -> tuple:
        try:
            msg = ts.deserialize_cdr(raw, msgtype)
        except Exception as exc:  # rosbags raises assorted errors on malformed CDR
            raise _Corrupt(f'cannot decode a {msgtype} message ({type(exc).__name__}: {exc})') from None
        st = msg.header.stamp
        if msgtype == IMU_TYPE:
            q, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
            vals = {'orientation': [q.x, q.y, q.z, q.w], 'orientation_cov': msg.orientation_covariance,
                    'gyro': [w.x, w.y, w.z], 'gyro_cov': msg.angular_velocity_covariance,
                    'accel': [a.x, a.y, a.z], 'accel_cov': msg.linear_acceleration_covariance}
        else:
            vals = {'vector': [msg.vector.x, msg.vector.y, msg.vector.z]}
        return st.sec * 1_000_000_000 + st.nanosec, msg.header.frame_id, vals

    return decode


# ------------------------------------------------------------------------------------ storage discovery
@dataclass
class _Topic:
    name: str
    msgtype: str
    count: int = 0


@dataclass
class _Bag:
    path: Path
    storage: str  # 'mcap' | 'sqlite3'
    files: list[Path]
    compression_mode: str = ''  # '', 'file', 'message'


def _sniff(p: Path) -> str | None:
    try:
        with open(p, 'rb') as f:
            head = f.read(16)
    except OSError as exc:
        raise UserError(f'{p}: cannot read ({exc.strerror})') from None
    if head.startswith(MCAP_MAGIC):
        return 'mcap'
    if head.startswith(SQLITE_MAGIC):
        return 'sqlite3'
    if head.startswith(b'\x28\xb5\x2f\xfd'):
        return 'zstd'
    return None


def _open_bag(path: str | os.PathLike[str]) -> _Bag:
    p = Path(path)
    if not p.exists():
        raise UserError(f'{p}: no such bag (file or directory not found)')
    if p.is_dir():
        meta_path = p / 'metadata.yaml'
        if meta_path.is_file():
            try:
                meta = yaml.load(meta_path.read_text(), Loader=_YAML_LOADER)['rosbag2_bagfile_information']
                rel = list(meta['relative_file_paths'])
                ident = str(meta.get('storage_identifier', ''))
                mode = str(meta.get('compression_mode', '') or '').lower()
            except (yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError) as exc:
                mark = getattr(exc, 'problem_mark', None)
                why = (f'invalid YAML at line {mark.line + 1}' if mark else
                       f'missing key {exc}' if isinstance(exc, KeyError) else ' '.join(str(exc).split()))
                raise UserError(f'{meta_path}: not a rosbag2 metadata file ({why})') from None
            files = [p / r for r in rel]
            for f in files:
                if not f.is_file():
                    raise UserError(f'{p}: bag file {f.name} listed in metadata.yaml is missing')
            if mode not in ('', 'none', 'file', 'message'):
                raise UserError(f'{p}: unsupported compression mode {mode!r}')
            mode = '' if mode == 'none' else mode
        else:
            files = sorted([*p.glob('*.mcap'), *p.glob('*.db3')])
            ident, mode = '', ''
        if not files:
            raise UserError(f'{p}: not a rosbag2 (no metadata.yaml and no .mcap/.db3 files)')
    else:
        files, ident, mode = [p], '', ''
    kinds = set()
    for f in files:
        kind = _sniff(f)
        if kind == 'zstd':
            mode = 'file'
            kind = 'mcap' if '.mcap' in f.name else 'sqlite3' if '.db3' in f.name else ident or None
        if kind is None:
            raise UserError(f'{f}: not an MCAP or SQLite3 bag file')
        kinds.add(kind)
    if len(kinds) != 1:
        raise UserError(f'{p}: mixes MCAP and SQLite3 files')
    return _Bag(p, kinds.pop(), files, mode)


@contextmanager
def _file_bytes(f: Path, compressed: bool) -> Iterator[memoryview]:
    """The bytes of a storage file (memory-mapped; decompressed in memory for file compression)."""
    if compressed:
        with open(f, 'rb') as fh:
            try:
                data = zstandard.ZstdDecompressor().stream_reader(fh).read()
            except zstandard.ZstdError as exc:
                raise UserError(f'{f}: corrupt zstd-compressed bag file ({exc})') from None
        yield memoryview(data)
        return
    with open(f, 'rb') as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            raise UserError(f'{f}: empty file, not a bag')
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    mv = memoryview(mm)
    try:
        yield mv
    finally:
        mv.release()
        try:
            mm.close()
        except BufferError:  # an array still views the map (e.g. on an error path): the GC closes it
            pass


# ------------------------------------------------------------------------------------ MCAP parsing
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_REC = struct.Struct('<BQ')
_MAP16_64 = np.dtype([('c', '<u2'), ('o', '<u8')])  # MCAP map<uint16, uint64> entry


def _str(b: memoryview, pos: int) -> tuple[str, int]:
    n = _U32.unpack_from(b, pos)[0]
    return bytes(b[pos + 4:pos + 4 + n]).decode('utf-8', errors='replace'), pos + 4 + n


def _records(b: memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of the records in ``b[start:end]``."""
    pos = start
    while pos < end:
        if pos + 9 > end:
            raise _Corrupt(f'truncated record at offset {pos}')
        op, n = _REC.unpack_from(b, pos)
        body = pos + 9
        if body + n > end:
            raise _Corrupt(f'truncated record at offset {pos}')
        yield op, body, body + n
        pos = body + n


@dataclass
class _ChunkIdx:
    start_time: int
    end_time: int
    offset: int
    length: int
    index_offsets: dict[int, int]
    index_length: int


@dataclass
class _Mcap:
    buf: memoryview
    schemas: dict[int, tuple[str, str]] = field(default_factory=dict)  # id -> (name, encoding)
    channels: dict[int, tuple[str, int, str]] = field(default_factory=dict)  # id -> (topic, schema, encoding)
    chunks: list[_ChunkIdx] | None = None  # None: no summary, scan linearly
    counts: dict[int, int] | None = None

    def msgtype(self, cid: int) -> str:
        topic, sid, enc = self.channels[cid]
        name = self.schemas.get(sid, ('', ''))[0]
        return name if enc == 'cdr' else f'{name} ({enc})'


def _parse_schema(b: memoryview, s: int) -> tuple[int, str, str]:
    sid = _U16.unpack_from(b, s)[0]
    name, pos = _str(b, s + 2)
    enc, pos = _str(b, pos)
    return sid, name, enc


def _parse_channel(b: memoryview, s: int) -> tuple[int, str, int, str]:
    cid, sid = struct.unpack_from('<HH', b, s)
    topic, pos = _str(b, s + 4)
    enc, pos = _str(b, pos)
    return cid, topic, sid, enc


def _definition(m: _Mcap, op: int, b: memoryview, s: int) -> bool:
    """Record a Schema or Channel record into ``m``; False for any other record."""
    if op == 0x03:
        sid, name, enc = _parse_schema(b, s)
        m.schemas[sid] = (name, enc)
    elif op == 0x04:
        cid, topic, sid, enc = _parse_channel(b, s)
        m.channels[cid] = (topic, sid, enc)
    else:
        return False
    return True


def _parse_mcap(b: memoryview) -> _Mcap:
    n = len(b)
    if n < 16 or bytes(b[:8]) != MCAP_MAGIC:
        raise _Corrupt('not an MCAP file')
    if bytes(b[n - 8:]) != MCAP_MAGIC or n < 8 + 29 + 8 or b[n - 8 - 29] != 0x02:
        raise _Corrupt('truncated MCAP (no footer; the recording was cut short? try `ros2 bag reindex`)')
    summary_start = _U64.unpack_from(b, n - 8 - 20)[0]
    m = _Mcap(b)
    if summary_start == 0:  # no summary: find schemas and channels by a linear scan
        _scan(m, want=set())
        return m
    if summary_start >= n - 37:
        raise _Corrupt('corrupt MCAP footer')
    m.chunks = []
    for op, s, _e in _records(b, summary_start, n - 8 - 29):
        if _definition(m, op, b, s):
            continue
        if op == 0x08:
            t0, t1, off, length = struct.unpack_from('<QQQQ', b, s)
            mlen = _U32.unpack_from(b, s + 32)[0]
            ent = np.frombuffer(b, dtype=_MAP16_64, count=mlen // 10, offset=s + 36)
            idx_len = _U64.unpack_from(b, s + 36 + mlen)[0]
            m.chunks.append(_ChunkIdx(t0, t1, off, length, dict(zip(ent['c'].tolist(), ent['o'].tolist(),
                                                                    strict=True)), idx_len))
        elif op == 0x0B:
            mlen = _U32.unpack_from(b, s + 42)[0]
            ent = np.frombuffer(b, dtype=_MAP16_64, count=mlen // 10, offset=s + 46)
            m.counts = dict(zip(ent['c'].tolist(), ent['o'].tolist(), strict=True))
    m.chunks.sort(key=lambda c: c.offset)
    if not m.channels:  # summary without channel records: take them from the data section
        _scan(m, want=set())
    return m




class _Scratch:
    """Reusable buffers (fresh large allocations cost page faults on every chunk) and a zstd context."""

    def __init__(self) -> None:
        self._bufs: dict[str, np.ndarray] = {}
        self.dctx = zstandard.ZstdDecompressor()

    def get(self, name: str, n: int) -> np.ndarray:
        b = self._bufs.get(name)
        if b is None or b.size < n:
            b = self._bufs[name] = np.empty(max(n, 1 << 16), dtype=np.uint8)
        return b[:n]


def _zstd_into(dctx: zstandard.ZstdDecompressor, data: memoryview, out: np.ndarray) -> int:
    reader = dctx.stream_reader(data)
    mv = memoryview(out)
    n = 0
    while n < out.size:
        k = reader.readinto(mv[n:])
        if not k:
            break
        n += k
    return n


def _chunk_records(b: memoryview, off: int, scratch: _Scratch | None = None) -> np.ndarray:
    """Decompressed records of the Chunk record at ``off`` as a uint8 array (in ``scratch`` if given)."""
    if off + 9 > len(b) or b[off] != 0x06:
        raise _Corrupt(f'no chunk record at offset {off}')
    n = _U64.unpack_from(b, off + 1)[0]
    s = off + 9
    if s + n > len(b):
        raise _Corrupt(f'truncated chunk at offset {off}')
    usize = _U64.unpack_from(b, s + 16)[0]
    comp, pos = _str(b, s + 28)
    rlen = _U64.unpack_from(b, pos)[0]
    data = b[pos + 8:pos + 8 + rlen]
    try:
        if comp == '':
            out = bytes(data)  # a copy: arrays must not outlive the file's memory map
        elif comp == 'zstd' and scratch is not None:
            arr = scratch.get('chunk', usize + 1)  # one spare byte: detects a too-long stream
            if _zstd_into(scratch.dctx, data, arr) != usize:
                raise _Corrupt(f'corrupt chunk at offset {off} (size mismatch)')
            return arr[:usize]
        elif comp == 'zstd':
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif comp == 'lz4':
            import lz4.frame
            out = lz4.frame.decompress(data)
        else:
            raise _Corrupt(f'unsupported chunk compression {comp!r}')
    except zstandard.ZstdError as exc:
        raise _Corrupt(f'corrupt chunk at offset {off} ({exc})') from None
    if len(out) != usize:
        raise _Corrupt(f'corrupt chunk at offset {off} (size mismatch)')
    return np.frombuffer(out, dtype=np.uint8)


def _scan_records(b: memoryview | np.ndarray, start: int, end: int, m: _Mcap, want: set[int],
                  sink: list) -> None:
    """Linear scan (no index): schemas/channels into ``m``, wanted messages (cid, log, offset) to sink."""
    mv = memoryview(b) if isinstance(b, np.ndarray) else b
    for op, s, _e in _records(mv, start, end):
        if _definition(m, op, mv, s):
            continue
        if op == 0x05:
            cid = _U16.unpack_from(mv, s)[0]
            if cid in want:
                sink.append((cid, _U64.unpack_from(mv, s + 6)[0], s - 9, b))
        elif op == 0x06:
            recs = _chunk_records(mv, s - 9)
            inner: list = []
            _scan_records(recs, 0, len(recs), m, want, inner)
            sink.extend(inner)


def _scan(m: _Mcap, want: set[int]) -> list:
    sink: list = []
    _scan_records(m.buf, 8, len(m.buf) - 8 - 29, m, want, sink)
    return sink


def _index_entries(b: memoryview, off: int, cid: int) -> np.ndarray:
    if off + 15 > len(b) or b[off] != 0x07 or _U16.unpack_from(b, off + 9)[0] != cid:
        raise _Corrupt(f'bad message index at offset {off}')
    n = _U32.unpack_from(b, off + 11)[0]
    if off + 15 + n > len(b):
        raise _Corrupt(f'truncated message index at offset {off}')
    return np.frombuffer(b, dtype='<u8', count=n // 8, offset=off + 15).reshape(-1, 2).copy()


def _gather8(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    """uint64 little-endian values at byte offsets ``at`` (unaligned)."""
    win = np.lib.stride_tricks.sliding_window_view(buf, 8)
    return win[at].copy().view('<u8').ravel()


@dataclass
class _Dest:
    """Preallocated arrays of one topic, filled run by run."""

    fields: Fields
    msgtype: str
    keep: tuple[str, ...] | None = None  # float64 fields to decode (None: all)
    n: int = 0
    pos: int = 0
    names: list[str] = field(default_factory=list)
    dec: Decoded | None = None
    recv: np.ndarray | None = None

    def allocate(self) -> None:
        self.dec = Decoded(np.empty(self.n, np.int64), [], np.zeros(self.n, np.intp),
                           {name: np.empty((self.n, c))
                            for name, c in imu_cdr.kept_fields(self.fields, self.keep)})
        self.recv = np.empty(self.n, np.int64)

    def take(self, k: int) -> tuple[int, int, Decoded]:
        a = self.pos
        self.pos += k
        d = self.dec
        return a, self.pos, Decoded(d.stamp_ns[a:self.pos], [], d.frame_index[a:self.pos],
                                    {n: v[a:self.pos] for n, v in d.values.items()})

    def add_names(self, names: list[str], index: np.ndarray) -> None:
        """Merge a run's frame-id table into the topic's one (remapping ``index`` in place)."""
        lut = []
        for nm in names:
            if nm not in self.names:
                self.names.append(nm)
            lut.append(self.names.index(nm))
        if lut != list(range(len(lut))):
            index[:] = np.asarray(lut, dtype=np.intp)[index]

    def finish(self) -> tuple[Decoded, np.ndarray]:
        d = self.dec
        d = Decoded(d.stamp_ns, self.names or [''], d.frame_index, d.values)
        recv = self.recv
        if recv.size > 1 and (np.diff(recv) < 0).any():  # keep log order across chunks and files
            order = np.argsort(recv, kind='stable')
            d = imu_cdr.take_decoded(d, order)
            recv = recv[order]
        return d, recv


def _payload_view(buf: np.ndarray, starts: np.ndarray, size: int, dt: np.dtype, step: int = 0) -> np.ndarray:
    """Payloads of ``size`` bytes at ``starts`` viewed as ``dt`` (zero-copy when evenly spaced;
    ``step``: their known spacing)."""
    k = starts.size
    if step >= size:
        return np.ndarray((k,), dtype=dt, buffer=buf, offset=int(starts[0]), strides=(step,))
    if k > 1:
        step = np.diff(starts)
        d = int(step[0])
        if d >= size and (step == d).all():
            return np.ndarray((k,), dtype=dt, buffer=buf, offset=int(starts[0]), strides=(d,))
    rows = np.lib.stride_tricks.sliding_window_view(buf, size)[starts]  # (np.take would copy the window)
    return rows.view(dt).reshape(k)


_MSG_HEAD = np.dtype({'names': ['op', 'len'], 'formats': ['u1', '<u8'], 'offsets': [0, 1], 'itemsize': 9})


def _record_lengths(buf: np.ndarray, offs: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Lengths of the Message records at ``offs``, checked against the chunk (zero-copy if evenly
    spaced), with the common length (0 if they differ) and the common spacing (0 if uneven)."""
    k = offs.size
    step = np.diff(offs)
    d = int(step[0]) if k > 1 else 0
    even = d >= 9 and bool((step == d).all())
    o0, o1 = (int(offs[0]), int(offs[-1])) if even else (int(offs.min()), int(offs.max()))
    if o0 < 0 or o1 + 31 > buf.size:
        raise _Corrupt('message index points outside its chunk')
    if even:
        head = np.ndarray((k,), dtype=_MSG_HEAD, buffer=buf, offset=o0, strides=(d,))
        ops, lens = head['op'], head['len']
    else:
        ops, lens = buf[offs], _gather8(buf, offs + 1)
    l0 = int(lens[0])
    uniform = bool((lens == l0).all())
    if ((l0 < 22) if uniform else bool((lens < 22).any())) or (ops != 0x05).any() \
            or o1 + 9 + (l0 if uniform else int(lens.max())) > buf.size:
        raise _Corrupt('message index does not match the chunk records')
    return lens, (l0 if uniform else 0), (d if even else 0)


def _put(dest: _Dest, out: Decoded, at: slice | np.ndarray, dec: Decoded) -> None:
    """Write decoded rows into ``out[at]``, merging frame-id tables."""
    out.stamp_ns[at] = dec.stamp_ns
    for n, v in dec.values.items():
        out.values[n][at] = v
    idx = dec.frame_index.copy()
    dest.add_names(dec.frame_ids, idx)
    out.frame_index[at] = idx


def _decode_run(buf: np.ndarray, offs: np.ndarray, dest: _Dest, out: Decoded,
                message_compressed: bool = False) -> None:
    """Decode the Message records at ``offs`` of one channel in ``buf`` into ``out`` (views of dest)."""
    lens, l0, step = _record_lengths(buf, offs)
    sizes = lens.astype(np.int64) - 22
    starts = offs + 31
    fields = dest.fields
    if message_compressed:  # rosbag2 'message' compression: every payload is its own zstd frame
        try:
            dctx = zstandard.ZstdDecompressor()
            raws = [dctx.decompress(bytes(buf[a:a + n])) for a, n in zip(starts.tolist(), sizes.tolist(),
                                                                         strict=True)]
        except zstandard.ZstdError as exc:
            raise _Corrupt(f'corrupt compressed message ({exc})') from None
        dec = imu_cdr.decode_batch(raws, fields, fallback=generic_decoder(dest.msgtype), keep=dest.keep)
        _put(dest, out, slice(None), dec)
        return
    size0 = int(sizes[0])
    groups = [(None, size0)] if l0 else [(np.flatnonzero(sizes == s), s) for s in np.unique(sizes).tolist()]
    for sel, size in groups:
        st = starts if sel is None else starts[sel]
        dt = imu_cdr.fixed_dtype(size, fields)
        if dt is not None:
            view = _payload_view(buf, st, size, dt, step if sel is None else 0)
            if sel is None:
                dec, ok = imu_cdr.decode_view(view, fields, out=out)
                dest.add_names(dec.frame_ids, out.frame_index)
            else:
                dec, ok = imu_cdr.decode_view(view, fields, keep=dest.keep)
                _put(dest, out, sel, dec)
        else:
            ok = np.zeros(st.size, dtype=bool)
        if not ok.all():
            bad = np.flatnonzero(~ok)
            at = bad if sel is None else sel[bad]
            raws = [bytes(buf[s:s + size]) for s in st[bad].tolist()]
            gen = imu_cdr.decode_generic(raws, generic_decoder(dest.msgtype), fields, dest.keep)
            _put(dest, out, at, gen)


@dataclass
class _Task:
    """Wanted messages of one chunk (``source`` = its file offset) or of an in-memory buffer."""

    source: int | np.ndarray
    runs: list[tuple[int, np.ndarray]]  # (channel id, (k, 2) [log time, record offset])


def _plan_mcap(m: _Mcap, want: set[int]) -> list[_Task]:
    """Message-index entries of the wanted channels, chunk by chunk (no decompression)."""
    if m.chunks is None or (not m.chunks and m.counts):
        return _plan_scan(m, want, 8, len(m.buf) - 8 - 29)
    tasks = []
    for ch in m.chunks:
        sel = [c for c in ch.index_offsets if c in want]
        if sel:
            tasks.append(_Task(ch.offset, [(c, _index_entries(m.buf, ch.index_offsets[c], c)) for c in sel]))
        elif not ch.index_offsets and ch.index_length == 0:  # a chunk written without message index
            n = _U64.unpack_from(m.buf, ch.offset + 1)[0]
            tasks.extend(_plan_scan(m, want, ch.offset, ch.offset + 9 + n))
    return tasks


def _plan_scan(m: _Mcap, want: set[int], start: int, end: int) -> list[_Task]:
    """Tasks from a linear record scan (files without summary, chunks without index)."""
    sink: list = []
    _scan_records(m.buf, start, end, m, want, sink)
    groups: dict[int, tuple[np.ndarray, list]] = {}
    for cid, log, off, holder in sink:
        key = id(holder)
        if key not in groups:
            arr = holder if isinstance(holder, np.ndarray) else np.frombuffer(holder, dtype=np.uint8)
            groups[key] = (arr, [])
        groups[key][1].append((cid, log, off))
    tasks = []
    for arr, items in groups.values():
        a = np.array(items, dtype=np.int64).reshape(-1, 3)
        runs = [(c, a[a[:, 0] == c][:, 1:].astype(np.uint64)) for c in dict.fromkeys(a[:, 0].tolist())]
        tasks.append(_Task(arr, runs))
    return tasks


def _mcap_topics(b: memoryview) -> dict[str, _Topic]:
    m = _parse_mcap(b)
    counts: dict[int, int] = {}
    if m.counts is not None:
        counts = dict(m.counts)
    else:
        for t in _plan_mcap(m, set(m.channels)):
            for c, ent in t.runs:
                counts[c] = counts.get(c, 0) + ent.shape[0]
    out: dict[str, _Topic] = {}
    for cid, (topic, _sid, _enc) in m.channels.items():
        t = out.setdefault(topic, _Topic(topic, m.msgtype(cid)))
        t.count += counts.get(cid, 0)
    return out


def _read_mcap(bag: _Bag, msgtype: str, names: list[str], progress: bool,
               keep: tuple[str, ...] | None = None) -> dict[str, tuple[Decoded, np.ndarray]]:
    """Two passes: index entries of every file (sizes the outputs), then decode chunk by chunk."""
    dests = {n: _Dest(_FIELDS[msgtype], msgtype, keep) for n in names}
    with ExitStack() as stack:
        plans = []
        for f in bag.files:
            b = stack.enter_context(_file_bytes(f, bag.compression_mode == 'file'))
            try:
                m = _parse_mcap(b)
                want = {cid for cid, (t, _, _) in m.channels.items()
                        if t in dests and m.msgtype(cid) == msgtype}
                tasks = _plan_mcap(m, want) if want else []
            except (_Corrupt, struct.error, ValueError) as exc:
                raise UserError(f'{f}: corrupt bag file ({exc})') from None
            for t in tasks:
                for c, ent in t.runs:
                    dests[m.channels[c][0]].n += ent.shape[0]
            plans.append((f, b, m, tasks))
        for d in dests.values():
            d.allocate()
        scratch = (_Scratch(), _Scratch())  # double buffer: the next chunk decompresses meanwhile
        for f, b, m, tasks in plans:

            def load(j: int, b=b, tasks=tasks) -> np.ndarray:
                src = tasks[j].source
                return _chunk_records(b, src, scratch[j % 2]) if isinstance(src, int) else src

            with ThreadPoolExecutor(1) as pool:
                nxt = pool.submit(load, 0) if tasks else None
                for i, t in enumerate(tasks):
                    try:
                        buf = nxt.result()
                        nxt = pool.submit(load, i + 1) if i + 1 < len(tasks) else None
                        _decode_task(t, buf, m, dests, bag.compression_mode == 'message')
                    except (_Corrupt, struct.error) as exc:
                        raise UserError(f'{f}: corrupt bag file ({exc})') from None
                    if progress and (i + 1) % max(1, len(tasks) // 10) == 0:
                        print(f'{f}: {100 * (i + 1) // len(tasks)}%', file=sys.stderr)
    return {n: d.finish() for n, d in dests.items()}


def _decode_task(t: _Task, buf: np.ndarray, m: _Mcap, dests: dict[str, _Dest],
                 message_compressed: bool) -> None:
    """Decode the wanted runs of one chunk into their topics' arrays."""
    for c, ent in t.runs:
        dest = dests[m.channels[c][0]]
        a, z, out = dest.take(ent.shape[0])
        dest.recv[a:z] = ent[:, 0]
        _decode_run(buf, ent[:, 1].astype(np.int64), dest, out, message_compressed)


@dataclass
class _Acc:
    """Decoded parts of one topic (SQLite3 path)."""

    parts: list[Decoded] = field(default_factory=list)
    recv: list[np.ndarray] = field(default_factory=list)


# ------------------------------------------------------------------------------------ SQLite3
@contextmanager
def _sqlite(f: Path, compressed: bool) -> Iterator[sqlite3.Connection]:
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


def _sqlite_topics(conn: sqlite3.Connection) -> tuple[dict[str, _Topic], dict[int, str]]:
    rows = conn.execute('SELECT id, name, type FROM topics').fetchall()
    counts = dict(conn.execute('SELECT topic_id, count(*) FROM messages GROUP BY topic_id').fetchall())
    out: dict[str, _Topic] = {}
    ids: dict[int, str] = {}
    for tid, name, typ in rows:
        t = out.setdefault(name, _Topic(name, typ))
        t.count += counts.get(tid, 0)
        ids[tid] = typ
    return out, ids


def _read_sqlite_file(conn: sqlite3.Connection, want_types: set[str], topics: set[str] | None,
                      message_compressed: bool, accs: dict[str, _Acc],
                      keep: tuple[str, ...] | None = None) -> None:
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
        dec = imu_cdr.decode_batch(payloads, _FIELDS[typ], fallback=generic_decoder(typ), keep=keep)
        acc = accs.setdefault(name, _Acc())
        acc.parts.append(dec)
        acc.recv.append(stamps_a[idx])


# ------------------------------------------------------------------------------------ public reading
def _all_topics(bag: _Bag) -> dict[str, _Topic]:
    out: dict[str, _Topic] = {}
    for f in bag.files:
        try:
            if bag.storage == 'mcap':
                with _file_bytes(f, bag.compression_mode == 'file') as b:
                    found = _mcap_topics(b)
            else:
                with _sqlite(f, bag.compression_mode == 'file') as conn:
                    found, _ = _sqlite_topics(conn)
        except (_Corrupt, sqlite3.DatabaseError, struct.error, ValueError) as exc:
            raise UserError(f'{f}: corrupt bag file ({exc})') from None
        for name, t in found.items():
            dst = out.setdefault(name, _Topic(name, t.msgtype))
            dst.count += t.count
    return out


def list_imu_topics(path: str | os.PathLike[str]) -> dict[str, int]:
    """Topic → message count for every sensor_msgs/msg/Imu topic of the bag (sorted by topic)."""
    return _list_typed(_open_bag(path), IMU_TYPE)


def _list_typed(bag: _Bag, msgtype: str) -> dict[str, int]:
    return {n: t.count for n, t in sorted(_all_topics(bag).items()) if t.msgtype == msgtype}


def _select(bag: _Bag, msgtype: str, topics: Sequence[str] | None) -> list[str]:
    every = _all_topics(bag)
    typed = sorted(n for n, t in every.items() if t.msgtype == msgtype)
    if not typed:
        others = ', '.join(f'{n} [{t.msgtype}]' for n, t in sorted(every.items())) or 'none'
        raise UserError(f'{bag.path}: no {msgtype} topics in this bag (topics: {others})')
    if topics is None:
        return typed
    if isinstance(topics, str):
        topics = [topics]
    for t in topics:
        if t not in every:
            raise UserError(f'{bag.path}: topic {t} not found (its {msgtype} topics: {", ".join(typed)})')
        if every[t].msgtype != msgtype:
            raise UserError(f'{bag.path}: topic {t} is {every[t].msgtype}, not {msgtype} '
                            f'(its {msgtype} topics: {", ".join(typed)})')
    return list(dict.fromkeys(topics))


def _read(bag: _Bag, msgtype: str, names: list[str], progress: bool,
          keep: tuple[str, ...] | None = None) -> dict[str, tuple[Decoded, np.ndarray]]:
    if bag.storage == 'mcap':
        return _read_mcap(bag, msgtype, names, progress, keep)
    accs: dict[str, _Acc] = {}
    for f in bag.files:
        try:
            with _sqlite(f, bag.compression_mode == 'file') as conn:
                _read_sqlite_file(conn, {msgtype}, set(names), bag.compression_mode == 'message', accs, keep)
        except (_Corrupt, sqlite3.DatabaseError, struct.error) as exc:
            raise UserError(f'{f}: corrupt bag file ({exc})') from None
    out = {}
    for name in names:
        acc = accs.get(name, _Acc())
        dec = imu_cdr.concat_decoded(acc.parts, _FIELDS[msgtype], keep)
        recv = np.concatenate(acc.recv) if acc.recv else np.zeros(0, np.int64)
        if recv.size > 1 and (np.diff(recv) < 0).any():
            order = np.argsort(recv, kind='stable')
            dec = imu_cdr.take_decoded(dec, order)
            recv = recv[order]
        out[name] = (dec, recv)
    return out


#: what ``read_imu_bag(fields=...)`` can name (stamps, gyro and accel are always read)
IMU_FIELD_NAMES = ('stamp', 'gyro', 'accel', 'orientation', 'orientation_cov', 'gyro_cov', 'accel_cov')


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
    keep = None
    if fields is not None:
        bad = [f for f in fields if f not in IMU_FIELD_NAMES]
        if bad:
            raise ValueError(f'unknown Imu field(s) {bad}; choose from {", ".join(IMU_FIELD_NAMES)}')
        keep = tuple(n for n, _ in IMU_FIELDS if n in ('gyro', 'accel') or n in fields)
    bag = _open_bag(path)
    names = _select(bag, IMU_TYPE, topics)
    out = {}
    for name, (dec, recv) in _read(bag, IMU_TYPE, names, progress, keep).items():
        if start_ns is not None or end_ns is not None:
            keep = np.ones(len(dec), dtype=bool)
            if start_ns is not None:
                keep &= dec.stamp_ns >= start_ns
            if end_ns is not None:
                keep &= dec.stamp_ns < end_ns
            if not keep.all():
                dec, recv = imu_cdr.take_decoded(dec, keep), recv[keep]
        out[name] = imu_cdr.decoded_to_imu(dec, name, recv)
    return out


def read_vector3_bag(path: str | os.PathLike[str],
                     topics: Sequence[str] | None = None) -> dict[str, Vector3Series]:
    """Read geometry_msgs/Vector3Stamped topics into :class:`Vector3Series` (log order)."""
    bag = _open_bag(path)
    names = _select(bag, VECTOR3_TYPE, topics)
    out = {}
    for name, (dec, _recv) in _read(bag, VECTOR3_TYPE, names, False).items():
        counts = np.bincount(dec.frame_index, minlength=len(dec.frame_ids)) if len(dec) else np.ones(1, int)
        out[name] = Vector3Series(topic=name, frame_id=dec.frame_ids[int(np.argmax(counts))],
                                  stamp_ns=dec.stamp_ns, vector=dec.values['vector'])
    return out


# ------------------------------------------------------------------------------------ writing
_PREFIX = 31  # MCAP Message record: opcode u8, length u64, channel u16, sequence u32, log u64, publish u64


def _record_dtype(size: int, fields: Fields) -> np.dtype:
    d = imu_cdr.stamped_dtype(size, fields, offset=_PREFIX)
    names = ['op', 'reclen', 'channel', 'seq', 'log', 'pub', *d.names]
    formats = ['u1', '<u8', '<u2', '<u4', '<u8', '<u8'] + [d.fields[n][0] for n in d.names]
    offsets = [0, 1, 9, 11, 15, 23] + [d.fields[n][1] for n in d.names]
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': d.itemsize})


@dataclass
class _Out:
    """One topic to write: its records' dtype, field arrays and stamps."""

    topic: str
    msgtype: str
    frame_id: str
    stamp_ns: np.ndarray
    recv_ns: np.ndarray
    values: dict[str, np.ndarray]
    fields: Fields

    @property
    def size(self) -> int:
        return imu_cdr.payload_size(len(self.frame_id.encode('utf-8')) + 1, self.fields)


def _outs(path: Path, imu: Sequence[ImuSeries], vectors: Sequence[Vector3Series]) -> list[_Out]:
    outs = []
    for s in imu:
        outs.append(_Out(s.topic, IMU_TYPE, s.frame_id, s.stamp_ns, s.recv_ns, imu_cdr.imu_values(s),
                         IMU_FIELDS))
    for v in vectors:
        outs.append(_Out(v.topic, VECTOR3_TYPE, v.frame_id, v.stamp_ns, v.stamp_ns, {'vector': v.vector},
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


def _merge_order(outs: list[_Out]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global log-time order: (topic index, row index, log time) per message, stable across topics."""
    recv = np.concatenate([o.recv_ns for o in outs]) if outs else np.zeros(0, np.int64)
    tix = np.concatenate([np.full(len(o.recv_ns), i, dtype=np.int64) for i, o in enumerate(outs)]) \
        if outs else np.zeros(0, np.int64)
    rix = np.concatenate([np.arange(len(o.recv_ns)) for o in outs]) if outs else np.zeros(0, np.int64)
    order = np.argsort(recv, kind='stable')
    return tix[order], rix[order], recv[order]


def _w_str(s: str) -> bytes:
    b = s.encode('utf-8')
    return _U32.pack(len(b)) + b


def _w_rec(op: int, body: bytes) -> bytes:
    return _REC.pack(op, len(body)) + body


def _w_map_str(d: dict[str, str]) -> bytes:
    body = b''.join(_w_str(k) + _w_str(v) for k, v in d.items())
    return _U32.pack(len(body)) + body


_SEP = '=' * 80 + '\n'
_HEADER_DEFS = (_SEP + 'MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n'
                + _SEP + 'MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n')
_VECTOR3_DEF = _SEP + 'MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n'
#: (message definition, RIHS01 hash) of the written types, as rosbags' Jazzy typestore gives them
#: (test_bag_io checks they still match): writing then needs no typestore (~0.1 s to import)
_TYPE_INFO = {
    IMU_TYPE: (
        'std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n'
        'geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n'
        'geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n'
        + _HEADER_DEFS + _SEP + 'MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n'
        + _VECTOR3_DEF,
        'RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b'),
    VECTOR3_TYPE: (
        'std_msgs/Header header\ngeometry_msgs/Vector3 vector\n' + _HEADER_DEFS + _VECTOR3_DEF,
        'RIHS01_d4829622288cbb443886e7ea94ea5671a3b1be6bab4ad04224432a65f7d7887a'),
}


@cache
def _type_info(msgtype: str) -> tuple[str, str]:
    """(ros2msg definition, RIHS01 type hash) of a message type."""
    if msgtype in _TYPE_INFO:
        return _TYPE_INFO[msgtype]
    ts = _typestore()
    return ts.generate_msgdef(msgtype, ros_version=2)[0], ts.hash_rihs01(msgtype)


def _compress_workers() -> int:
    """Threads compressing chunks while the next is built: two on a multi-core machine."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return 2 if n > 1 else 1


def _record_template(o: _Out, dt: np.dtype, channel: int) -> tuple[np.ndarray, list[str]]:
    """The bytes shared by every record of ``o`` (header, encapsulation, frame_id and the constant
    fields: broadcast views, e.g. REP 145 orientation defaults) and the names of the other fields."""
    const = {n: v[:1] for n, v in o.values.items() if v.ndim == 2 and len(v) and v.strides[0] == 0}
    t = np.zeros(1, dtype=dt)
    t['op'] = 0x05
    t['reclen'] = _PREFIX - 9 + o.size
    t['channel'] = channel
    imu_cdr.fill_stamped(t, np.zeros(1, np.int64), o.frame_id, const)
    return t.view(np.uint8).copy(), [n for n in o.values if n not in const]


def _write_mcap(dst: Path, outs: list[_Out], metadata_text: str, chunk_bytes: int, compression: str | None,
                level: int = 1) -> None:
    types = list(dict.fromkeys(o.msgtype for o in outs))
    schema_recs = b''
    for sid, t in enumerate(types, 1):
        msgdef, _ = _type_info(t)
        data = msgdef.encode()
        schema_recs += _w_rec(0x03, _U16.pack(sid) + _w_str(t) + _w_str('ros2msg')
                              + _U32.pack(len(data)) + data)
    channel_recs = b''
    for cid, o in enumerate(outs, 1):
        meta = {'offered_qos_profiles': '[]', 'topic_type_hash': _type_info(o.msgtype)[1]}
        channel_recs += _w_rec(0x04, struct.pack('<HH', cid, types.index(o.msgtype) + 1) + _w_str(o.topic)
                               + _w_str('cdr') + _w_map_str(meta))
    tix, rix, log = _merge_order(outs)
    rsize = np.array([_PREFIX + o.size for o in outs], dtype=np.int64)
    sizes = rsize[tix] if tix.size else np.zeros(0, np.int64)
    ends = np.cumsum(sizes)
    # chunk boundaries: cut whenever the running size passes a multiple of chunk_bytes
    cuts = np.searchsorted(ends, np.arange(chunk_bytes, int(ends[-1]) if ends.size else 0, chunk_bytes),
                           side='left') + 1 if ends.size else np.zeros(0, np.int64)
    bounds = np.unique(np.concatenate([[0], cuts, [tix.size]])).tolist() if tix.size else [0]
    dtypes = [_record_dtype(o.size, o.fields) for o in outs]
    templates = [_record_template(o, dt, ti + 1) for ti, (o, dt) in enumerate(zip(outs, dtypes, strict=True))]
    comp_name = 'zstd' if compression == 'zstd' else ''
    workers = _compress_workers() if comp_name else 1
    local = threading.local()
    # chunk j is built in scratch[j % (workers + 1)] while the workers compress the `workers` before it
    scratch = [_Scratch() for _ in range(workers + 1)]

    def fill(rec: np.ndarray, rec_bytes: np.ndarray, ti: int, rows: np.ndarray, logs: np.ndarray) -> None:
        """Complete MCAP Message records (header + CDR payload) of rows of topic ``ti`` into ``rec``
        (``rec_bytes``: the same memory as (k, itemsize) uint8)."""
        o = outs[ti]
        tmpl, variable = templates[ti]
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

    def build(j: int, a: int, z: int) -> tuple[np.ndarray, list]:
        """The uncompressed records of messages a..z (global order) and their per-channel index."""
        t_c, r_c, l_c = tix[a:z], rix[a:z], log[a:z]
        pos = np.concatenate([[0], ends[a:z - 1] - (ends[a - 1] if a else 0)]).astype(np.int64)
        usize = int(ends[z - 1] - (ends[a - 1] if a else 0))
        buf = scratch[j % len(scratch)].get('chunk', usize)
        one = t_c.size and int(t_c[0]) == int(t_c[-1]) and (t_c == t_c[0]).all()
        index_parts = []
        for ti in ([int(t_c[0])] if one else np.unique(t_c).tolist()):
            sel = slice(None) if one else np.flatnonzero(t_c == ti)
            p = pos[sel]
            k = p.size
            rs = int(rsize[ti])
            step = int(p[1] - p[0]) if k > 1 else rs
            if k == 1 or (step >= rs and bool((np.diff(p) == step).all())):
                # evenly spaced records (one topic, or topics in turn): filled in place in the chunk
                at = buf[int(p[0]):]
                rec = np.ndarray((k,), dtype=dtypes[ti], buffer=at, strides=(step,))
                fill(rec, np.lib.stride_tricks.as_strided(at, shape=(k, rs), strides=(step, 1)),
                     ti, r_c[sel], l_c[sel])
            else:
                rec = np.empty(k, dtype=dtypes[ti])
                fill(rec, rec.view(np.uint8).reshape(k, rs), ti, r_c[sel], l_c[sel])
                win = np.lib.stride_tricks.as_strided(buf, shape=(usize - rs + 1, rs), strides=(1, 1))
                win[p] = rec.view(np.uint8).reshape(k, rs)
            index_parts.append((ti + 1, np.stack([l_c[sel], p], axis=1).astype('<u8')))
        return buf, index_parts

    def squeeze(buf: np.ndarray) -> bytes | np.ndarray:
        if not comp_name:
            return buf
        comp = getattr(local, 'comp', None)
        if comp is None:   # one compressor per worker thread (they are not thread-safe)
            comp = local.comp = zstandard.ZstdCompressor(level=level)
        return comp.compress(buf)

    chunk_index = []
    with open(dst, 'wb') as fh, ThreadPoolExecutor(workers) as pool:
        fh.write(MCAP_MAGIC)
        fh.write(_w_rec(0x01, _w_str('ros2') + _w_str('virtual_gyro')))
        fh.write(schema_recs + channel_recs)
        spans = list(zip(bounds[:-1], bounds[1:], strict=True))
        queue: list = []
        for j in range(len(spans) + workers):
            if j < len(spans):  # build chunk j while the workers compress the ones before it
                a, z = spans[j]
                buf, index_parts = build(j, a, z)
                queue.append((pool.submit(squeeze, buf), buf.size, index_parts,
                              int(log[a:z].min()), int(log[a:z].max())))
            if not queue or (len(queue) < workers + 1 and j < len(spans)):
                continue
            fut, usize, index_parts, t0, t1 = queue.pop(0)
            data = fut.result()
            chunk_off = fh.tell()
            body_head = struct.pack('<QQQI', t0, t1, usize, 0) + _w_str(comp_name) + _U64.pack(len(data))
            fh.write(_REC.pack(0x06, len(body_head) + len(data)) + body_head)
            fh.write(data)
            chunk_len = fh.tell() - chunk_off
            idx_offsets = {}
            for cid, ent in index_parts:
                idx_offsets[cid] = fh.tell()
                eb = ent.astype('<u8').tobytes()
                fh.write(_w_rec(0x07, _U16.pack(cid) + _U32.pack(len(eb)) + eb))
            idx_len = fh.tell() - chunk_off - chunk_len
            ent = b''.join(_U16.pack(c) + _U64.pack(v) for c, v in idx_offsets.items())
            chunk_index.append(_w_rec(0x08, struct.pack('<QQQQ', t0, t1, chunk_off, chunk_len)
                                      + _U32.pack(len(ent)) + ent + _U64.pack(idx_len) + _w_str(comp_name)
                                      + _U64.pack(len(data)) + _U64.pack(usize)))
        meta_start = fh.tell()
        fh.write(_w_rec(0x0C, _w_str('rosbag2') + _w_map_str({'serialized_metadata': metadata_text})))
        meta_len = fh.tell() - meta_start
        fh.write(_w_rec(0x0F, _U32.pack(0)))
        summary_start = fh.tell()
        groups = []
        for op, blob in ((0x03, schema_recs), (0x04, channel_recs), (0x08, b''.join(chunk_index))):
            if blob:
                groups.append((op, fh.tell(), len(blob)))
                fh.write(blob)
        mi_start = fh.tell()
        fh.write(_w_rec(0x0D, _U64.pack(meta_start) + _U64.pack(meta_len) + _w_str('rosbag2')))
        groups.append((0x0D, mi_start, fh.tell() - mi_start))
        st_start = fh.tell()
        counts = b''.join(_U16.pack(i + 1) + _U64.pack(len(o.recv_ns)) for i, o in enumerate(outs))
        t0 = int(log.min()) if log.size else 0
        t1 = int(log.max()) if log.size else 0
        fh.write(_w_rec(0x0B, _U64.pack(int(tix.size)) + _U16.pack(len(types))
                        + struct.pack('<IIII', len(outs), 0, 1, len(chunk_index)) + struct.pack('<QQ', t0, t1)
                        + _U32.pack(len(counts)) + counts))
        groups.append((0x0B, st_start, fh.tell() - st_start))
        so_start = fh.tell()
        for op, start, length in groups:
            fh.write(_w_rec(0x0E, struct.pack('<BQQ', op, start, length)))
        fh.write(_w_rec(0x02, struct.pack('<QQI', summary_start, so_start, 0)))
        fh.write(MCAP_MAGIC)


_SQLITE_SCHEMA = """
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


def _write_sqlite(dst: Path, outs: list[_Out], metadata_text: str) -> None:
    conn = sqlite3.connect(str(dst))
    try:
        conn.execute('PRAGMA journal_mode=OFF')
        conn.execute('PRAGMA synchronous=OFF')
        conn.executescript(_SQLITE_SCHEMA)
        for t in dict.fromkeys(o.msgtype for o in outs):
            msgdef, h = _type_info(t)
            conn.execute('INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition, '
                         'type_description_hash) VALUES (?, ?, ?, ?)', (t, 'ros2msg', msgdef, h))
        for cid, o in enumerate(outs, 1):
            conn.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                         (cid, o.topic, o.msgtype, 'cdr', '[]', _type_info(o.msgtype)[1]))
        payloads = []
        for o in outs:
            arr = np.zeros(len(o.stamp_ns), dtype=imu_cdr.stamped_dtype(o.size, o.fields))
            imu_cdr.fill_stamped(arr, o.stamp_ns, o.frame_id, o.values)
            payloads.append(imu_cdr.split_payloads(arr.tobytes(), o.size))
        tix, rix, log = _merge_order(outs)
        data = map(lambda t, r: payloads[t][r], tix.tolist(), rix.tolist())
        rows = zip((tix + 1).tolist(), log.tolist(), data, strict=True)
        conn.executemany('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)', rows)
        conn.execute('CREATE INDEX timestamp_idx ON messages (timestamp ASC)')
        conn.execute('INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)', (9, metadata_text))
        conn.commit()
    finally:
        conn.close()


def _metadata(outs: list[_Out], storage: str, rel: str) -> dict:
    recv = [o.recv_ns for o in outs if o.recv_ns.size]
    start = int(min(r.min() for r in recv)) if recv else 0
    end = int(max(r.max() for r in recv)) if recv else 0
    count = int(sum(len(o.recv_ns) for o in outs))
    return {'rosbag2_bagfile_information': {
        'version': 9,
        'storage_identifier': storage,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': o.topic, 'type': o.msgtype, 'serialization_format': 'cdr',
                                'offered_qos_profiles': [],
                                'type_description_hash': _type_info(o.msgtype)[1]},
             'message_count': len(o.recv_ns)} for o in outs],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [rel],
        'files': [{'path': rel, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': end - start}, 'message_count': count}],
        'custom_data': {},
        'ros_distro': 'jazzy',
    }}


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
    outs = _outs(final, imu, vectors)
    with atomic_path(final) as tmp:
        tmp.mkdir()
        rel = f'{final.name}_0.{"mcap" if storage == "mcap" else "db3"}'
        meta = _metadata(outs, storage, rel)
        text = yaml.dump(meta, Dumper=_YAML_DUMPER, sort_keys=False)
        inner = yaml.dump(meta['rosbag2_bagfile_information'], Dumper=_YAML_DUMPER, sort_keys=False)
        if storage == 'mcap':
            _write_mcap(tmp / rel, outs, inner, chunk_bytes, 'zstd' if compression == 'zstd' else None)
        else:
            _write_sqlite(tmp / rel, outs, inner)
        (tmp / 'metadata.yaml').write_text(text)
