"""Write docs/RESULTS.md, the full Results, from what bench/results.py left in docs/results/.

``make bench`` runs every bench script, then ``bench/results.py`` (the tables ``docs/results/*.md``, the
plots, the figures ``docs/results/facts.json`` and docs/RESULTS.md), then this script, which rebuilds
docs/RESULTS.md from those files alone. test/test_readme.py checks that the committed docs/RESULTS.md is
exactly this text. The generated Results go only there: README.md carries a short hand-written summary,
whose figures the same test compares with facts.json and docs/RESULTS.md.

    python bench/splice_results.py            # rewrite docs/RESULTS.md
    python bench/splice_results.py --check    # exit 1 if docs/RESULTS.md differs
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / 'docs' / 'results'
RESULTS_DOC = ROOT / 'docs' / 'RESULTS.md'


def generate(results_dir: Path = RESULTS_DIR, doc: Path = RESULTS_DOC) -> str:
    """The text of ``doc`` from ``results_dir``'s tables (``*.md``) and figures (``facts.json``)."""
    sys.path.insert(0, str(ROOT / 'bench'))
    import results as R  # noqa: E402  (numpy and the package, only when generating)

    results_dir, doc = results_dir.resolve(), doc.resolve()
    ctx = R.Ctx(out=results_dir, quick=False, command='python bench/results.py')
    ctx.facts = json.loads((results_dir / 'facts.json').read_text())
    ctx.tables = {p.stem: p.read_text() for p in sorted(results_dir.glob('*.md'))}
    return R.results_doc(ctx, doc)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--check', action='store_true', help='only compare; exit 1 if docs/RESULTS.md differs')
    a = ap.parse_args(argv)
    text = generate()
    if a.check:
        same = RESULTS_DOC.exists() and RESULTS_DOC.read_text() == text
        print(f'{RESULTS_DOC}: {"up to date" if same else "differs from docs/results/; run this script"}')
        return 0 if same else 1
    tmp = RESULTS_DOC.with_suffix('.md.tmp')
    tmp.write_text(text)
    tmp.replace(RESULTS_DOC)
    print(f'{RESULTS_DOC}: written from docs/results/ (tables and facts.json)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
