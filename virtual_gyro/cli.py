"""Shared entry-point wrapper for the command-line tools: one-line errors, no tracebacks."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from virtual_gyro.errors import UserError


def run(main: Callable[[Sequence[str] | None], int | None], prog: str,
        argv: Sequence[str] | None = None) -> int:
    """Run ``main(argv)``; a :class:`UserError` becomes ``prog: error: msg`` and exit 2."""
    try:
        rc = main(argv)
    except UserError as exc:
        print(f'{prog}: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'{prog}: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    return int(rc or 0)
