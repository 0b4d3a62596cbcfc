"""rosbag2 metadata: opening a bag (``metadata.yaml``, storage sniffing) and the written metadata."""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from virtual_gyro.errors import UserError
from virtual_gyro.io.rosbag2.outgoing import Out
from virtual_gyro.io.rosbag2.protocols import MCAP_MAGIC, SQLITE_MAGIC, ZSTD_MAGIC, Bag
from virtual_gyro.io.rosbag2.typeinfo import type_info
from virtual_gyro.yaml_io import SAFE_LOADER as YAML_LOADER

YAML_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)
#: storage identifier -> storage file extension
EXTENSIONS = {'mcap': 'mcap', 'sqlite3': 'db3'}


def _sniff(p: Path) -> str | None:
    """'mcap', 'sqlite3' or 'zstd' from a file's magic bytes (None: none of them)."""
    try:
        with open(p, 'rb') as f:
            head = f.read(16)
    except OSError as exc:
        raise UserError(f'{p}: cannot read ({exc.strerror})') from None
    if head.startswith(MCAP_MAGIC):
        return 'mcap'
    if head.startswith(SQLITE_MAGIC):
        return 'sqlite3'
    if head.startswith(ZSTD_MAGIC):
        return 'zstd'
    return None


def _from_metadata(p: Path, meta_path: Path) -> tuple[list[Path], str, str]:
    """(storage files, storage identifier, compression mode) that ``metadata.yaml`` lists."""
    try:
        meta = yaml.load(meta_path.read_text(), Loader=YAML_LOADER)['rosbag2_bagfile_information']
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
    return files, ident, '' if mode == 'none' else mode


def open_bag(path: str | os.PathLike[str]) -> Bag:
    """A rosbag2 directory (with or without ``metadata.yaml``) or a single .mcap/.db3 file."""
    p = Path(path)
    if not p.exists():
        raise UserError(f'{p}: no such bag (file or directory not found)')
    if p.is_dir():
        meta_path = p / 'metadata.yaml'
        if meta_path.is_file():
            files, ident, mode = _from_metadata(p, meta_path)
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
    return Bag(p, kinds.pop(), files, mode)


def bag_metadata(outs: list[Out], storage: str, rel: str) -> dict:
    """The ``metadata.yaml`` document (version 9, Jazzy) of one storage file ``rel`` holding ``outs``."""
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
                                'type_description_hash': type_info(o.msgtype)[1]},
             'message_count': len(o.recv_ns)} for o in outs],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [rel],
        'files': [{'path': rel, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': end - start}, 'message_count': count}],
        'custom_data': {},
        'ros_distro': 'jazzy',
    }}
