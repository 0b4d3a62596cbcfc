"""Writing a rosbag2 directory atomically: one storage file and its ``metadata.yaml``."""

from __future__ import annotations

from pathlib import Path

import yaml

from virtual_gyro.atomic import atomic_path
from virtual_gyro.io.rosbag2.metadata import EXTENSIONS, YAML_DUMPER, bag_metadata
from virtual_gyro.io.rosbag2.outgoing import Out
from virtual_gyro.io.rosbag2.protocols import StorageWriter, WriteOptions
from virtual_gyro.io.rosbag2.storage_mcap_writer import McapWriter
from virtual_gyro.io.rosbag2.storage_sqlite3 import Sqlite3Writer

WRITERS: dict[str, StorageWriter] = {'mcap': McapWriter(), 'sqlite3': Sqlite3Writer()}


def write_bag(final: Path, outs: list[Out], storage: str, options: WriteOptions) -> None:
    """``final``/``<name>_0.<ext>`` and ``final``/metadata.yaml (the storage file embeds the same
    metadata), written in a temporary directory renamed into place."""
    with atomic_path(final) as tmp:
        tmp.mkdir()
        rel = f'{final.name}_0.{EXTENSIONS[storage]}'
        meta = bag_metadata(outs, storage, rel)
        text = yaml.dump(meta, Dumper=YAML_DUMPER, sort_keys=False)
        inner = yaml.dump(meta['rosbag2_bagfile_information'], Dumper=YAML_DUMPER, sort_keys=False)
        WRITERS[storage].write(tmp / rel, outs, inner, options)
        (tmp / 'metadata.yaml').write_text(text)
