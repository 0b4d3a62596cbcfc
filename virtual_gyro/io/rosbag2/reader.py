"""Topic listing, selection and reading over any storage (the storage readers do the decoding)."""

from __future__ import annotations

import sqlite3
import struct
from collections.abc import Sequence

from virtual_gyro.errors import UserError
from virtual_gyro.io.rosbag2.protocols import Bag, Corrupt, Keep, StorageReader, Topic, TopicData
from virtual_gyro.io.rosbag2.storage_mcap_reader import McapReader
from virtual_gyro.io.rosbag2.storage_sqlite3 import Sqlite3Reader

READERS: dict[str, StorageReader] = {'mcap': McapReader(), 'sqlite3': Sqlite3Reader()}


def all_topics(bag: Bag) -> dict[str, Topic]:
    """Every topic of every storage file of ``bag``, counts summed."""
    reader = READERS[bag.storage]
    out: dict[str, Topic] = {}
    for f in bag.files:
        try:
            found = reader.topics(f, bag.file_compressed)
        except (Corrupt, sqlite3.DatabaseError, struct.error, ValueError) as exc:
            raise UserError(f'{f}: corrupt bag file ({exc})') from None
        for name, t in found.items():
            dst = out.setdefault(name, Topic(name, t.msgtype))
            dst.count += t.count
    return out


def list_typed(bag: Bag, msgtype: str) -> dict[str, int]:
    """Topic -> message count of the ``msgtype`` topics, sorted by topic."""
    return {n: t.count for n, t in sorted(all_topics(bag).items()) if t.msgtype == msgtype}


def select(bag: Bag, msgtype: str, topics: Sequence[str] | None) -> list[str]:
    """The ``msgtype`` topics to read: all (sorted) for None, else ``topics`` checked, in their order."""
    every = all_topics(bag)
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


def read_topics(bag: Bag, msgtype: str, names: list[str], progress: bool,
                keep: Keep = None) -> dict[str, TopicData]:
    """Topics ``names`` of ``bag``, decoded, in log order."""
    return READERS[bag.storage].read(bag, msgtype, names, progress, keep)
