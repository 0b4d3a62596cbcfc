"""Atomic outputs: write to a temporary sibling, then rename into place."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from virtual_gyro.errors import UserError


def check_writable(path: str | os.PathLike[str], what: str, *, directory: bool = False) -> None:
    """Fail early, in one line, when ``path`` (an output to create or replace, or with
    ``directory`` an existing folder to write into) cannot be written: its folder is missing or
    refuses a probe file (works as root too)."""
    p = Path(path).absolute()
    parent = p if directory and p.is_dir() else p.parent
    if not parent.is_dir():
        raise UserError(f'{p}: directory {parent} does not exist')
    try:
        fd, probe = tempfile.mkstemp(prefix='.probe.', dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UserError(f'{p}: cannot write the {what} in {parent} ({exc.strerror})') from None


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path``.

    Works for files and for directories (a rosbag2 is a directory). On any
    exception the temporary is removed, so no half-written output is left behind.
    """
    final = Path(path).absolute()
    if not final.parent.is_dir():
        raise UserError(f'{final}: directory {final.parent} does not exist')
    if final.exists() and not overwrite:
        raise UserError(f'{final}: already exists')
    try:
        tmpdir = Path(tempfile.mkdtemp(prefix=f'.{final.name}.', suffix='.tmp', dir=final.parent))
    except OSError as exc:
        raise UserError(f'{final}: cannot write in {final.parent} ({exc.strerror})') from None
    tmp = tmpdir / final.name
    try:
        yield tmp
        if not tmp.exists():
            raise RuntimeError(f'{final}: nothing was written')
        if final.is_dir() and not final.is_symlink():
            shutil.rmtree(final)
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
