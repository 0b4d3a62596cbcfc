"""Reading Imu / Vector3Stamped topics from MCAP files in bulk.

The summary's chunk indexes and the per-channel Message Index records give every message's offset
in its (once-decompressed) chunk; all payloads of one size decode through one numpy view
(:mod:`virtual_gyro.io.imu_cdr`), anything outside the fixed CDR layout through rosbags' generic
deserializer. Two passes: the index entries of every file size the output arrays, then the
chunks are decoded one by one (the next one decompressing meanwhile).
"""

from __future__ import annotations

import struct
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import zstandard

from virtual_gyro.errors import UserError
from virtual_gyro.io import imu_cdr
from virtual_gyro.io.imu_cdr import Decoded, Fields
from virtual_gyro.io.rosbag2.mcap_format import (
    FOOTER,
    OP_MESSAGE,
    U64,
    Mcap,
    Scratch,
    chunk_records,
    file_bytes,
    gather8,
    index_entries,
    parse_mcap,
    scan_records,
)
from virtual_gyro.io.rosbag2.protocols import FIELDS, Bag, Corrupt, Keep, Topic, TopicData, in_log_order
from virtual_gyro.io.rosbag2.typeinfo import generic_decoder

_MSG_HEAD = np.dtype({'names': ['op', 'len'], 'formats': ['u1', '<u8'], 'offsets': [0, 1], 'itemsize': 9})
_PAYLOAD = 31  # a Message record's payload starts after opcode, length, channel, sequence, log, publish
_MSG_FIXED = 22  # the record length of an empty payload (channel u16, sequence u32, log u64, publish u64)


@dataclass
class Dest:
    """Preallocated arrays of one topic, filled run by run."""

    fields: Fields
    msgtype: str
    keep: Keep = None  # float64 fields to decode (None: all)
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

    def finish(self) -> TopicData:
        d = self.dec
        return in_log_order(Decoded(d.stamp_ns, self.names or [''], d.frame_index, d.values), self.recv)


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


class _Lengths(NamedTuple):
    lens: np.ndarray  # record length of each message
    common: int  # their common length (0 if they differ)
    step: int  # their common spacing (0 if uneven)


def _record_lengths(buf: np.ndarray, offs: np.ndarray) -> _Lengths:
    """Lengths of the Message records at ``offs``, checked against the chunk (zero-copy if evenly
    spaced)."""
    k = offs.size
    step = np.diff(offs)
    d = int(step[0]) if k > 1 else 0
    even = d >= 9 and bool((step == d).all())
    o0, o1 = (int(offs[0]), int(offs[-1])) if even else (int(offs.min()), int(offs.max()))
    if o0 < 0 or o1 + _PAYLOAD > buf.size:
        raise Corrupt('message index points outside its chunk')
    if even:
        head = np.ndarray((k,), dtype=_MSG_HEAD, buffer=buf, offset=o0, strides=(d,))
        ops, lens = head['op'], head['len']
    else:
        ops, lens = buf[offs], gather8(buf, offs + 1)
    l0 = int(lens[0])
    uniform = bool((lens == l0).all())
    if ((l0 < _MSG_FIXED) if uniform else bool((lens < _MSG_FIXED).any())) or (ops != OP_MESSAGE).any() \
            or o1 + 9 + (l0 if uniform else int(lens.max())) > buf.size:
        raise Corrupt('message index does not match the chunk records')
    return _Lengths(lens, l0 if uniform else 0, d if even else 0)


def _put(dest: Dest, out: Decoded, at: slice | np.ndarray, dec: Decoded) -> None:
    """Write decoded rows into ``out[at]``, merging frame-id tables."""
    out.stamp_ns[at] = dec.stamp_ns
    for n, v in dec.values.items():
        out.values[n][at] = v
    idx = dec.frame_index.copy()
    dest.add_names(dec.frame_ids, idx)
    out.frame_index[at] = idx


def _decode_compressed(buf: np.ndarray, starts: np.ndarray, sizes: np.ndarray, dest: Dest,
                       out: Decoded) -> None:
    """rosbag2 'message' compression: every payload is its own zstd frame."""
    try:
        dctx = zstandard.ZstdDecompressor()
        raws = [dctx.decompress(bytes(buf[a:a + n])) for a, n in zip(starts.tolist(), sizes.tolist(),
                                                                     strict=True)]
    except zstandard.ZstdError as exc:
        raise Corrupt(f'corrupt compressed message ({exc})') from None
    dec = imu_cdr.decode_batch(raws, dest.fields, fallback=generic_decoder(dest.msgtype), keep=dest.keep)
    _put(dest, out, slice(None), dec)


def _decode_run(buf: np.ndarray, offs: np.ndarray, dest: Dest, out: Decoded,
                message_compressed: bool = False) -> None:
    """Decode the Message records at ``offs`` of one channel in ``buf`` into ``out`` (views of dest)."""
    lens, l0, step = _record_lengths(buf, offs)
    sizes = lens.astype(np.int64) - _MSG_FIXED
    starts = offs + _PAYLOAD
    fields = dest.fields
    if message_compressed:
        _decode_compressed(buf, starts, sizes, dest, out)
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


class Run(NamedTuple):
    cid: int  # channel id
    entries: np.ndarray  # (k, 2) uint64 [log time, record offset]


@dataclass
class Task:
    """Wanted messages of one chunk (``source`` = its file offset) or of an in-memory buffer."""

    source: int | np.ndarray
    runs: list[Run]


def _plan_mcap(m: Mcap, want: set[int]) -> list[Task]:
    """Message-index entries of the wanted channels, chunk by chunk (no decompression)."""
    if m.chunks is None or (not m.chunks and m.counts):
        return _plan_scan(m, want, 8, len(m.buf) - 8 - FOOTER)
    tasks = []
    for ch in m.chunks:
        sel = [c for c in ch.index_offsets if c in want]
        if sel:
            runs = [Run(c, index_entries(m.buf, ch.index_offsets[c], c)) for c in sel]
            tasks.append(Task(ch.offset, runs))
        elif not ch.index_offsets and ch.index_length == 0:  # a chunk written without message index
            n = U64.unpack_from(m.buf, ch.offset + 1)[0]
            tasks.extend(_plan_scan(m, want, ch.offset, ch.offset + 9 + n))
    return tasks


def _plan_scan(m: Mcap, want: set[int], start: int, end: int) -> list[Task]:
    """Tasks from a linear record scan (files without summary, chunks without index)."""
    sink: list = []
    scan_records(m.buf, start, end, m, want, sink)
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
        runs = [Run(c, a[a[:, 0] == c][:, 1:].astype(np.uint64)) for c in dict.fromkeys(a[:, 0].tolist())]
        tasks.append(Task(arr, runs))
    return tasks


def mcap_topics(b: memoryview) -> dict[str, Topic]:
    """Every topic of one MCAP file, with its message count (Statistics record, else the index)."""
    m = parse_mcap(b)
    counts: dict[int, int] = {}
    if m.counts is not None:
        counts = dict(m.counts)
    else:
        for t in _plan_mcap(m, set(m.channels)):
            for c, ent in t.runs:
                counts[c] = counts.get(c, 0) + ent.shape[0]
    out: dict[str, Topic] = {}
    for cid, ch in m.channels.items():
        t = out.setdefault(ch.topic, Topic(ch.topic, m.msgtype(cid)))
        t.count += counts.get(cid, 0)
    return out


class _FilePlan(NamedTuple):
    path: Path
    buf: memoryview
    mcap: Mcap
    tasks: list[Task]


def _plan_file(f: Path, b: memoryview, msgtype: str, dests: dict[str, Dest]) -> _FilePlan:
    """The tasks of one file; counts its wanted messages into ``dests``."""
    try:
        m = parse_mcap(b)
        want = {cid for cid, ch in m.channels.items() if ch.topic in dests and m.msgtype(cid) == msgtype}
        tasks = _plan_mcap(m, want) if want else []
    except (Corrupt, struct.error, ValueError) as exc:
        raise UserError(f'{f}: corrupt bag file ({exc})') from None
    for t in tasks:
        for c, ent in t.runs:
            dests[m.channels[c].topic].n += ent.shape[0]
    return _FilePlan(f, b, m, tasks)


def _load(plan: _FilePlan, scratch: tuple[Scratch, Scratch], j: int) -> np.ndarray:
    """The records of task ``j`` (a chunk decompressed into ``scratch[j % 2]``)."""
    src = plan.tasks[j].source
    return chunk_records(plan.buf, src, scratch[j % 2]) if isinstance(src, int) else src


def _decode_file(plan: _FilePlan, dests: dict[str, Dest], scratch: tuple[Scratch, Scratch],
                 message_compressed: bool, progress: bool) -> None:
    """Decode every task of one file (double buffer: the next chunk decompresses meanwhile)."""
    f, tasks = plan.path, plan.tasks
    total = sum(ent.shape[0] for t in tasks for _c, ent in t.runs)
    done, t0 = 0, time.monotonic()
    with ThreadPoolExecutor(1) as pool:
        nxt = pool.submit(_load, plan, scratch, 0) if tasks else None
        for i, t in enumerate(tasks):
            try:
                buf = nxt.result()
                nxt = pool.submit(_load, plan, scratch, i + 1) if i + 1 < len(tasks) else None
                decode_task(t, buf, plan.mcap, dests, message_compressed)
            except (Corrupt, struct.error) as exc:
                raise UserError(f'{f}: corrupt bag file ({exc})') from None
            done += sum(ent.shape[0] for _c, ent in t.runs)
            if progress and (i + 1) % max(1, len(tasks) // 10) == 0:
                rate = done / max(time.monotonic() - t0, 1e-9)
                print(f'{f}: {100 * (i + 1) // len(tasks)}%, {rate / 1e6:.2f} M msg/s, '
                      f'ETA {(total - done) / rate:.0f} s', file=sys.stderr)


def decode_task(t: Task, buf: np.ndarray, m: Mcap, dests: dict[str, Dest],
                 message_compressed: bool) -> None:
    """Decode the wanted runs of one chunk into their topics' arrays."""
    if not message_compressed and len(t.runs) > 1 and _decode_chunk(t, buf, m, dests):
        return
    for c, ent in t.runs:
        dest = dests[m.channels[c].topic]
        a, z, out = dest.take(ent.shape[0])
        dest.recv[a:z] = ent[:, 0]
        _decode_run(buf, ent[:, 1].astype(np.int64), dest, out, message_compressed)


def _decode_chunk(t: Task, buf: np.ndarray, m: Mcap, dests: dict[str, Dest]) -> bool:
    """The usual chunk in one pass (:func:`imu_cdr.decode_groups`): its wanted messages evenly
    spaced, of one record length and one layout, one frame_id per topic. False (nothing written)
    otherwise: then run by run. The same values as run by run, without its per-run overhead."""
    ds = [dests[m.channels[c].topic] for c, _ in t.runs]
    if any(d.fields != ds[0].fields or d.keep != ds[0].keep or d.dec is None for d in ds):
        return False
    offs = np.concatenate([ent[:, 1] for _, ent in t.runs], dtype=np.int64, casting='unsafe')
    k = offs.size
    o0 = int(offs.min())
    span = int(offs.max()) - o0
    if span % (k - 1):
        return False
    step = span // (k - 1)
    pos = offs - o0
    if step < 9 or (pos % step).any():
        return False
    pos //= step
    if np.bincount(pos, minlength=k).max() != 1:          # each slot of the grid once: nothing between
        return False
    _lens, l0, _st = _record_lengths(buf, o0 + step * np.arange(k, dtype=np.int64))
    dt = imu_cdr.fixed_dtype(l0 - _MSG_FIXED, ds[0].fields) if l0 else None
    if dt is None:
        return False
    sizes = np.array([ent.shape[0] for _, ent in t.runs])
    cuts = np.r_[0, np.cumsum(sizes)]
    group = np.empty(k, np.int64)
    group[pos] = np.repeat(np.arange(sizes.size), sizes)
    view = np.ndarray((k,), dtype=dt, buffer=buf, offset=o0 + _PAYLOAD, strides=(step,))
    got = imu_cdr.decode_groups(view, group, pos[cuts[:-1]], ds[0].fields, list(ds[0].dec.values))
    if got is None:
        return False
    stamp, vals, names = got
    for g, ((_c, ent), dest) in enumerate(zip(t.runs, ds, strict=True)):
        a, z, out = dest.take(ent.shape[0])
        dest.recv[a:z] = ent[:, 0]
        rows = pos[cuts[g]:cuts[g + 1]]
        np.take(stamp, rows, out=out.stamp_ns)
        for n, v in out.values.items():
            np.take(vals[n], rows, axis=0, out=v)
        out.frame_index[:] = 0
        dest.add_names([names[g]], out.frame_index)
    return True


class McapReader:
    """The MCAP :class:`~virtual_gyro.io.rosbag2.protocols.StorageReader`."""

    def topics(self, f: Path, file_compressed: bool) -> dict[str, Topic]:
        with file_bytes(f, file_compressed) as b:
            return mcap_topics(b)

    def read(self, bag: Bag, msgtype: str, names: list[str], progress: bool,
             keep: Keep) -> dict[str, TopicData]:
        dests = {n: Dest(FIELDS[msgtype], msgtype, keep) for n in names}
        with ExitStack() as stack:
            plans = [_plan_file(f, stack.enter_context(file_bytes(f, bag.file_compressed)), msgtype, dests)
                     for f in bag.files]
            for d in dests.values():
                d.allocate()
            scratch = (Scratch(), Scratch())
            for plan in plans:
                _decode_file(plan, dests, scratch, bag.message_compressed, progress)
        return {n: d.finish() for n, d in dests.items()}
