"""Writing a rosbag2 MCAP bag incrementally: one storage file per flushed part (as ``ros2 bag``'s
file splitting gives), the ``metadata.yaml`` listing them all at the end, everything in a
temporary directory renamed into place only when :meth:`SplitBagWriter.close` succeeds."""

from __future__ import annotations

import contextlib
from pathlib import Path

import yaml

from virtual_gyro.atomic import atomic_path
from virtual_gyro.io.rosbag2.metadata import YAML_DUMPER, bag_metadata
from virtual_gyro.io.rosbag2.outgoing import Out
from virtual_gyro.io.rosbag2.protocols import WriteOptions
from virtual_gyro.io.rosbag2.storage_mcap_writer import write_mcap


class SplitBagWriter:
    """``final``/``<name>_<k>.mcap`` per :meth:`write`, then ``metadata.yaml``; use as a context
    manager: on an exception nothing is left at ``final`` (nor in a temporary)."""

    def __init__(self, final: str | Path, options: WriteOptions) -> None:
        self.final = Path(final)
        self.options = options
        self._ctx = contextlib.ExitStack()
        self.tmp: Path | None = None
        self.files: list[dict] = []

    def __enter__(self) -> SplitBagWriter:
        self.tmp = self._ctx.enter_context(atomic_path(self.final))
        self.tmp.mkdir()
        return self

    def __exit__(self, *exc) -> bool | None:
        if exc[0] is None:
            (self.tmp / 'metadata.yaml').write_text(
                yaml.dump(self._metadata(), Dumper=YAML_DUMPER, sort_keys=False))
        return self._ctx.__exit__(*exc)

    def write(self, outs: list[Out]) -> None:
        """The next part: the same topics in the same order on every call."""
        rel = f'{self.final.name}_{len(self.files)}.mcap'
        meta = bag_metadata(outs, 'mcap', rel)['rosbag2_bagfile_information']
        write_mcap(self.tmp / rel, outs, yaml.dump(meta, Dumper=YAML_DUMPER, sort_keys=False), self.options)
        self.files.append(meta)

    def _metadata(self) -> dict:
        """The bag's document: the parts' counts summed, their files listed."""
        parts = [f for f in self.files if f['message_count']] or self.files[:1]
        doc = dict(parts[0])
        start = min(f['starting_time']['nanoseconds_since_epoch'] for f in parts)
        end = max(f['starting_time']['nanoseconds_since_epoch'] + f['duration']['nanoseconds'] for f in parts)
        topics = [dict(t) for t in parts[0]['topics_with_message_count']]
        for t in topics:
            name = t['topic_metadata']['name']
            t['message_count'] = sum(u['message_count'] for f in self.files
                                     for u in f['topics_with_message_count']
                                     if u['topic_metadata']['name'] == name)
        doc.update(duration={'nanoseconds': end - start}, starting_time={'nanoseconds_since_epoch': start},
                   message_count=sum(f['message_count'] for f in self.files),
                   topics_with_message_count=topics,
                   relative_file_paths=[p for f in self.files for p in f['relative_file_paths']],
                   files=[e for f in self.files for e in f['files']])
        return {'rosbag2_bagfile_information': doc}
