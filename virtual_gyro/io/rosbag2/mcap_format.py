"""MCAP records (https://mcap.dev/spec): parsing the summary, decompressing chunks, the linear scan
of files without an index, and the encoding helpers the writer uses.

Every record is ``opcode u8 | length u64 | body``; strings are ``u32 length | UTF-8``; a map is
``u32 byte length | entries``.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import zstandard

from virtual_gyro.errors import UserError
from virtual_gyro.io.rosbag2.protocols import MCAP_MAGIC, Corrupt

# record opcodes
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0D, 0x0E, 0x0F
FOOTER_BODY = 20  # summary start u64, summary offset start u64, summary crc u32
FOOTER = 9 + FOOTER_BODY  # the Footer record, then the closing magic

U16 = struct.Struct('<H')
U32 = struct.Struct('<I')
U64 = struct.Struct('<Q')
REC = struct.Struct('<BQ')
MAP16_64 = np.dtype([('c', '<u2'), ('o', '<u8')])  # MCAP map<uint16, uint64> entry


# ------------------------------------------------------------------------------------ file access
@contextmanager
def file_bytes(f: Path, compressed: bool) -> Iterator[memoryview]:
    """The bytes of a storage file (memory-mapped; decompressed in memory for file compression)."""
    if compressed:
        with open(f, 'rb') as fh:
            try:
                data = zstandard.ZstdDecompressor().stream_reader(fh).read()
            except zstandard.ZstdError as exc:
                raise UserError(f'{f}: corrupt zstd-compressed bag file ({exc})') from None
        yield memoryview(data)
        return
    with mapped_file(f) as (mv, _mm):
        yield mv


@contextmanager
def mapped_file(f: Path) -> Iterator[tuple[memoryview, mmap.mmap]]:
    """The bytes of an uncompressed storage file, memory-mapped, and the map (for ``madvise``)."""
    with open(f, 'rb') as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            raise UserError(f'{f}: empty file, not a bag')
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    mv = memoryview(mm)
    try:
        yield mv, mm
    finally:
        mv.release()
        try:
            mm.close()
        except BufferError:  # an array still views the map (e.g. on an error path): the GC closes it
            pass


# ------------------------------------------------------------------------------------ records
def read_str(b: memoryview, pos: int) -> tuple[str, int]:
    """The string at ``pos`` and the position after it."""
    n = U32.unpack_from(b, pos)[0]
    return bytes(b[pos + 4:pos + 4 + n]).decode('utf-8', errors='replace'), pos + 4 + n


def records(b: memoryview, start: int, end: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of the records in ``b[start:end]``."""
    pos = start
    while pos < end:
        if pos + 9 > end:
            raise Corrupt(f'truncated record at offset {pos}')
        op, n = REC.unpack_from(b, pos)
        body = pos + 9
        if body + n > end:
            raise Corrupt(f'truncated record at offset {pos}')
        yield op, body, body + n
        pos = body + n


class Schema(NamedTuple):
    name: str
    encoding: str


class Channel(NamedTuple):
    topic: str
    schema_id: int
    encoding: str  # message encoding ('cdr')


@dataclass
class ChunkIdx:
    """A Chunk Index record: where a chunk and its per-channel Message Index records are."""

    start_time: int
    end_time: int
    offset: int
    length: int
    index_offsets: dict[int, int]  # channel id -> file offset of its Message Index record
    index_length: int


@dataclass
class Mcap:
    """The definitions and index of one MCAP file."""

    buf: memoryview
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[ChunkIdx] | None = None  # None: no summary, scan linearly
    counts: dict[int, int] | None = None  # channel id -> message count (the Statistics record)

    def msgtype(self, cid: int) -> str:
        """The channel's schema name (with its encoding when not CDR)."""
        ch = self.channels[cid]
        schema = self.schemas.get(ch.schema_id)
        name = schema.name if schema is not None else ''
        return name if ch.encoding == 'cdr' else f'{name} ({ch.encoding})'


def _definition(m: Mcap, op: int, b: memoryview, s: int) -> bool:
    """Record a Schema or Channel record into ``m``; False for any other record."""
    if op == OP_SCHEMA:
        sid = U16.unpack_from(b, s)[0]
        name, pos = read_str(b, s + 2)
        enc, pos = read_str(b, pos)
        m.schemas[sid] = Schema(name, enc)
    elif op == OP_CHANNEL:
        cid, sid = struct.unpack_from('<HH', b, s)
        topic, pos = read_str(b, s + 4)
        enc, pos = read_str(b, pos)
        m.channels[cid] = Channel(topic, sid, enc)
    else:
        return False
    return True


def _chunk_index(b: memoryview, s: int) -> ChunkIdx:
    t0, t1, off, length = struct.unpack_from('<QQQQ', b, s)
    mlen = U32.unpack_from(b, s + 32)[0]
    ent = np.frombuffer(b, dtype=MAP16_64, count=mlen // 10, offset=s + 36)
    idx_len = U64.unpack_from(b, s + 36 + mlen)[0]
    offsets = dict(zip(ent['c'].tolist(), ent['o'].tolist(), strict=True))
    return ChunkIdx(t0, t1, off, length, offsets, idx_len)


def parse_mcap(b: memoryview) -> Mcap:
    """Definitions, chunk indexes and message counts from the summary (or a scan, without one)."""
    n = len(b)
    if n < 16 or bytes(b[:8]) != MCAP_MAGIC:
        raise Corrupt('not an MCAP file')
    if bytes(b[n - 8:]) != MCAP_MAGIC or n < 8 + FOOTER + 8 or b[n - 8 - FOOTER] != OP_FOOTER:
        raise Corrupt('truncated MCAP (no footer; the recording was cut short? try `ros2 bag reindex`)')
    summary_start = U64.unpack_from(b, n - 8 - FOOTER_BODY)[0]
    m = Mcap(b)
    if summary_start == 0:  # no summary: find schemas and channels by a linear scan
        scan(m, want=set())
        return m
    if summary_start >= n - 37:
        raise Corrupt('corrupt MCAP footer')
    m.chunks = []
    for op, s, _e in records(b, summary_start, n - 8 - FOOTER):
        if _definition(m, op, b, s):
            continue
        if op == OP_CHUNK_INDEX:
            m.chunks.append(_chunk_index(b, s))
        elif op == OP_STATISTICS:
            mlen = U32.unpack_from(b, s + 42)[0]
            ent = np.frombuffer(b, dtype=MAP16_64, count=mlen // 10, offset=s + 46)
            m.counts = dict(zip(ent['c'].tolist(), ent['o'].tolist(), strict=True))
    m.chunks.sort(key=lambda c: c.offset)
    if not m.channels:  # summary without channel records: take them from the data section
        scan(m, want=set())
    return m


# ------------------------------------------------------------------------------------ chunks
class Scratch:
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


def chunk_records(b: memoryview, off: int, scratch: Scratch | None = None) -> np.ndarray:
    """Decompressed records of the Chunk record at ``off`` as a uint8 array (in ``scratch`` if given)."""
    if off + 9 > len(b) or b[off] != OP_CHUNK:
        raise Corrupt(f'no chunk record at offset {off}')
    n = U64.unpack_from(b, off + 1)[0]
    s = off + 9
    if s + n > len(b):
        raise Corrupt(f'truncated chunk at offset {off}')
    usize = U64.unpack_from(b, s + 16)[0]
    comp, pos = read_str(b, s + 28)
    rlen = U64.unpack_from(b, pos)[0]
    data = b[pos + 8:pos + 8 + rlen]
    try:
        if comp == '':
            out = bytes(data)  # a copy: arrays must not outlive the file's memory map
        elif comp == 'zstd' and scratch is not None:
            arr = scratch.get('chunk', usize + 1)  # one spare byte: detects a too-long stream
            if _zstd_into(scratch.dctx, data, arr) != usize:
                raise Corrupt(f'corrupt chunk at offset {off} (size mismatch)')
            return arr[:usize]
        elif comp == 'zstd':
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif comp == 'lz4':
            import lz4.frame
            out = lz4.frame.decompress(data)
        else:
            raise Corrupt(f'unsupported chunk compression {comp!r}')
    except zstandard.ZstdError as exc:
        raise Corrupt(f'corrupt chunk at offset {off} ({exc})') from None
    if len(out) != usize:
        raise Corrupt(f'corrupt chunk at offset {off} (size mismatch)')
    return np.frombuffer(out, dtype=np.uint8)


class ScanHit(NamedTuple):
    """A wanted Message record found by a linear scan."""

    cid: int
    log: int
    offset: int  # of the record in ``holder``
    holder: memoryview | np.ndarray  # the file, or the decompressed chunk that holds it


def scan_records(b: memoryview | np.ndarray, start: int, end: int, m: Mcap, want: set[int],
                 sink: list[ScanHit]) -> None:
    """Linear scan (no index): schemas/channels into ``m``, wanted messages to ``sink``."""
    mv = memoryview(b) if isinstance(b, np.ndarray) else b
    for op, s, _e in records(mv, start, end):
        if _definition(m, op, mv, s):
            continue
        if op == OP_MESSAGE:
            cid = U16.unpack_from(mv, s)[0]
            if cid in want:
                sink.append(ScanHit(cid, U64.unpack_from(mv, s + 6)[0], s - 9, b))
        elif op == OP_CHUNK:
            recs = chunk_records(mv, s - 9)
            inner: list[ScanHit] = []
            scan_records(recs, 0, len(recs), m, want, inner)
            sink.extend(inner)


def scan(m: Mcap, want: set[int]) -> list[ScanHit]:
    """Scan the whole data section of ``m``."""
    sink: list[ScanHit] = []
    scan_records(m.buf, 8, len(m.buf) - 8 - FOOTER, m, want, sink)
    return sink


def index_entries(b: memoryview, off: int, cid: int) -> np.ndarray:
    """The (k, 2) [log time, record offset] entries of channel ``cid``'s Message Index at ``off``."""
    if off + 15 > len(b) or b[off] != OP_MESSAGE_INDEX or U16.unpack_from(b, off + 9)[0] != cid:
        raise Corrupt(f'bad message index at offset {off}')
    n = U32.unpack_from(b, off + 11)[0]
    if off + 15 + n > len(b):
        raise Corrupt(f'truncated message index at offset {off}')
    return np.frombuffer(b, dtype='<u8', count=n // 8, offset=off + 15).reshape(-1, 2).copy()


def gather8(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    """uint64 little-endian values at byte offsets ``at`` (unaligned)."""
    win = np.lib.stride_tricks.sliding_window_view(buf, 8)
    return win[at].copy().view('<u8').ravel()


# ------------------------------------------------------------------------------------ encoding
def w_str(s: str) -> bytes:
    b = s.encode('utf-8')
    return U32.pack(len(b)) + b


def w_rec(op: int, body: bytes) -> bytes:
    return REC.pack(op, len(body)) + body


def w_map_str(d: dict[str, str]) -> bytes:
    body = b''.join(w_str(k) + w_str(v) for k, v in d.items())
    return U32.pack(len(body)) + body
