"""Copy docs/RESULTS.md (written by bench/results.py) into the README's Results section.

The README holds the section between the markers ``<!-- results:start -->`` and
``<!-- results:end -->``; image links are rewritten to be relative to the project root.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
START, END = '<!-- results:start -->', '<!-- results:end -->'


def splice(readme: str, results: str) -> str:
    """``readme`` with its Results section replaced by ``results``."""
    if START not in readme or END not in readme:
        raise SystemExit(f'{ROOT / "README.md"}: markers {START} / {END} not found')
    head, rest = readme.split(START, 1)
    _, tail = rest.split(END, 1)
    body = results.replace('](results/', '](docs/results/').strip()
    return f'{head}{START}\n{body}\n{END}{tail}'


def main() -> int:
    readme = ROOT / 'README.md'
    text = splice(readme.read_text(), (ROOT / 'docs' / 'RESULTS.md').read_text())
    tmp = readme.with_suffix('.md.tmp')
    tmp.write_text(text)
    tmp.replace(readme)
    print(f'{readme}: Results section updated from docs/RESULTS.md')
    return 0


if __name__ == '__main__':
    sys.exit(main())
