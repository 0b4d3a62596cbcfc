"""Reading YAML files with one-line errors that name the file (and the line)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from virtual_gyro.errors import UserError

#: libyaml's parser where PyYAML has it (the same safe constructors; a 130-kB calibration in 0.1 s, not 1 s)
SAFE_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def read_yaml(path: str | Path, what: str) -> Any:
    """Parse the YAML file ``path``; ``what`` names it in errors (e.g. ``'calibration file'``)."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise UserError(f'{p}: {what} not found') from None
    except IsADirectoryError:
        raise UserError(f'{p}: {what} is a directory, expected a YAML file') from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, 'strerror', None) or 'not UTF-8 text'
        raise UserError(f'{p}: cannot read {what} ({reason})') from None
    try:
        return yaml.load(text, Loader=SAFE_LOADER)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark else ''
        raise UserError(f'{p}: {what} is not valid YAML{where}') from None
