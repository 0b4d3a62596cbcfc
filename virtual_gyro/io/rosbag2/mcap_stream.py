"""Reading Imu topics of an MCAP bag piece by piece: bounded memory for recordings of any length.

:func:`stream_mcap` yields the wanted topics' messages a group of chunks at a time, each group's
messages in log order, the groups in file and chunk order. Memory: one group (about
``group_messages`` messages) decoded, plus one chunk decompressing ahead; the Message Index of a
chunk is read just before the chunk, and the file's pages already decoded are dropped from the
resident set (``madvise``), so a long bag does not fill the process's RSS with its mapped pages.

Only indexed MCAP files stream (every file rosbag2 and ``simulate`` write); the others (no
summary, file compression, chunks without index) give :class:`NotStreamable` and the caller
reads the bag whole.
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from virtual_gyro.errors import UserError
from virtual_gyro.io.rosbag2.mcap_format import (
    Mcap,
    Scratch,
    chunk_records,
    index_entries,
    mapped_file,
    parse_mcap,
)
from virtual_gyro.io.rosbag2.protocols import FIELDS, Bag, Corrupt, Keep, TopicData
from virtual_gyro.io.rosbag2.storage_mcap_reader import Dest, Run, Task, decode_task

#: about this many messages per yielded group (all topics together)
GROUP_MESSAGES = 1 << 19


class NotStreamable(Exception):
    """The bag cannot be read piece by piece (the caller reads it whole)."""


def streamable(bag: Bag) -> bool:
    """True when :func:`stream_mcap` can read ``bag``: MCAP files with a summary and chunk indexes,
    without file compression."""
    if bag.storage != 'mcap' or bag.file_compressed:
        return False
    for f in bag.files:
        with mapped_file(f) as (mv, _mm):
            try:
                m = parse_mcap(mv)
            except (Corrupt, struct.error, ValueError) as exc:
                raise UserError(f'{f}: corrupt bag file ({exc})') from None
            if not m.chunks or any(not c.index_offsets and c.index_length == 0 for c in m.chunks):
                return False
    return True


def _drop_pages(mm: mmap.mmap, start: int, upto: int) -> int:
    """Release the mapped pages of file offsets [start, upto) from the resident set (whole pages;
    ``start`` page-aligned); returns where the next release starts."""
    end = upto - upto % mmap.PAGESIZE
    if end > start and hasattr(mm, 'madvise'):
        mm.madvise(mmap.MADV_DONTNEED, start, end - start)
    return max(start, end)


def _tasks(m: Mcap, want: set[int], chunks: list) -> list[Task]:
    tasks = []
    for ch in chunks:
        sel = [c for c in ch.index_offsets if c in want]
        if sel:
            runs = [Run(c, index_entries(m.buf, ch.index_offsets[c], c)) for c in sel]
            tasks.append(Task(ch.offset, runs))
    return tasks


def _groups(m: Mcap, want: set[int], group_messages: int) -> Iterator[list]:
    """The file's chunks in groups of about ``group_messages`` wanted messages (from the chunk
    index sizes alone: the Message Index records hold 16 bytes per message)."""
    group: list = []
    n = 0
    for ch in m.chunks:
        sel = [c for c in ch.index_offsets if c in want]
        if not sel:
            continue
        k = sum(struct.unpack_from('<I', m.buf, ch.index_offsets[c] + 11)[0] // 16 for c in sel)
        group.append(ch)
        n += k
        if n >= group_messages:
            yield group
            group, n = [], 0
    if group:
        yield group


def stream_mcap(bag: Bag, msgtype: str, names: list[str], keep: Keep = None,
                group_messages: int = GROUP_MESSAGES) -> Iterator[dict[str, TopicData]]:
    """Topic → its messages (log order within the group) of every group of chunks, in file order.

    Raises :class:`NotStreamable` before the first group when the bag does not stream."""
    if not streamable(bag):
        raise NotStreamable(str(bag.path))
    scratch = (Scratch(), Scratch())
    for f in bag.files:
        with mapped_file(f) as (mv, mm):
            m = parse_mcap(mv)
            want = {cid for cid, ch in m.channels.items() if ch.topic in names and m.msgtype(cid) == msgtype}
            if want:
                yield from _stream_file(f, m, mm, want, msgtype, names, keep, group_messages, scratch)


def _stream_file(f: Path, m: Mcap, mm: mmap.mmap, want: set[int], msgtype: str, names: list[str],
                 keep: Keep, group_messages: int,
                 scratch: tuple[Scratch, Scratch]) -> Iterator[dict[str, TopicData]]:
    """One file's groups; the next chunk decompresses while one is decoded."""
    def load(t: Task, j: int):
        return chunk_records(m.buf, t.source, scratch[j % 2])

    dropped = 0
    with ThreadPoolExecutor(1) as pool:
        for chunks in _groups(m, want, group_messages):
            try:
                tasks = _tasks(m, want, chunks)
                dests = {n: Dest(FIELDS[msgtype], msgtype, keep) for n in names}
                for t in tasks:
                    for c, ent in t.runs:
                        dests[m.channels[c].topic].n += ent.shape[0]
                for d in dests.values():
                    d.allocate()
                nxt = pool.submit(load, tasks[0], 0)
                for i, t in enumerate(tasks):
                    buf = nxt.result()
                    if i + 1 < len(tasks):
                        nxt = pool.submit(load, tasks[i + 1], i + 1)
                    decode_task(t, buf, m, dests, False)
            except (Corrupt, struct.error) as exc:
                raise UserError(f'{f}: corrupt bag file ({exc})') from None
            last = chunks[-1]
            dropped = _drop_pages(mm, dropped, last.offset + last.length)
            yield {n: d.finish() for n, d in dests.items()}
