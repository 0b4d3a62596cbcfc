"""The README and docs/ tell the truth.

docs/RESULTS.md is the generated Results; the README's short summary quotes its headline figures, and
each one is compared here with docs/results/facts.json or docs/RESULTS.md, so the summary cannot go stale.
Every page and file the README and docs/ link exists, every ``make`` target named exists, and the
parameter and option tables match config/virtual_gyro.yaml and the executables' --help.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))

from splice_results import RESULTS_DIR, RESULTS_DOC, generate  # noqa: E402

README = ROOT / 'README.md'
DOCS = ROOT / 'docs'
PAGES = ('theory.md', 'fusion_node.md', 'calibration_file.md', 'architecture.md', 'executables.md',
         'RESULTS.md')
LINK = re.compile(r'\]\(([^)\s]+)\)')

#: README summary figure -> (facts.json key, the README's phrase around it with {} for the figure)
FACT_FIGURES = [
    ('table4_single_bs1', '1-s bias stability {} →'),
    ('table4_fused_bs1', '→ {} °/h'),
    ('table4_gain', 'a gain of {} against √16 = 4'),
    ('table5_gain', 'with 4 gyros the gain is {} (√4 = 2)'),
    ('dynamic_lag_ours', 'ours lags {} ms'),
    ('dynamic_rms_ours', '(RMS error {} °/h)'),
    ('dynamic_lag_paper', "the paper's filter lags {} ms"),
    ('drift_K_ours', 'fused rate random walk {} °/h/√h'),
    ('drift_K_limit', 'against the limit {} and'),
    ('drift_K_plain mean', 'and {} for the plain mean'),
    ('fault_delay_ms', 'excluded {} ms after the step'),
    ('fault_after_ours', 'RMS error after it {} °/h'),
    ('fault_after_plain mean', 'the plain mean {} °/h'),
    ('real_ratio_mimu4444_exp1_ours', 'fused noise {} of a single IMU'),
    ('real_ratio_mimu4444_exp1_plain mean', '(plain mean {},'),
    ('real_exclusions_mimu4444_exp1', '{} exclusions'),
    ('gains_mimu4444_exp1_motion_ours_before', 'gain of ours {} →'),
    ('gains_mimu4444_exp1_motion_ours_after', '→ {} on exp1 and'),
    ('gains_mimu4444_exp2_motion_ours_before', 'on exp1 and {} →'),
    ('gains_mimu4444_exp2_motion_ours_after', '→ {} on exp2 (the'),
    ('gains_mimu4444_exp1_motion_plain mean_before', '(the plain mean {} →'),
    ('gains_mimu4444_exp1_motion_plain mean_after', '→ {} and'),
    ('gains_mimu4444_exp2_motion_plain mean_before', 'and {} → '),
    ('gains_mimu4444_exp2_motion_plain mean_after', '→ {}; ideal 4)'),
    ('gains_mimu4444_exp2_transfer_ours_after', 'ours {} on exp2 and'),
    ('gains_mimu4444_exp1_transfer_ours_after', 'and {} on exp1;'),
    ('gains_mimu4444_exp1_still_ours_before', 'still, ours {} →'),
    ('gains_mimu4444_exp1_still_ours_after', '→ {} and'),
    ('gains_mimu4444_exp2_still_ours_before', 'and {} →'),
    ('gains_mimu4444_exp2_still_ours_after', '→ {} |'),
]
#: README summary figure -> (row of the Results' speed table, its column, which number of the cell, phrase)
SPEED_FIGURES = [
    ('calibration_node, bag', 'ours', 0, '| {} s, '),
    ('calibration_node, bag', 'ratio', 0, '{} rosbags + allantools'),
    ('fuse_bag end to end', 'ours', 0, '| {} s end to end'),
    ('fuse_bag end to end', 'ratio', 0, '{} a filterpy loop'),
    ('fusion_node latency', 'ours', 1, 'latency p99 {} ms'),
    ('fusion_node CPU', 'source', 0, 'dropped epochs {}'),
]
NUMBER = re.compile(r'\d[\d,]*(?:\.\d+)?(?:/\d+)?×?')


def _section(text: str, heading: str) -> str:
    """The body of the ``## heading`` section of ``text``."""
    m = re.search(rf'^## {re.escape(heading)}\n(.*?)(?=^## |\Z)', text, re.M | re.S)
    assert m, f'no section "## {heading}"'
    return m.group(1)


def _fmt(value: float | int | str) -> str:
    """A fact as docs/RESULTS.md prints it (bench/results.py's fmt: 3 significant digits)."""
    import results as R

    return R.fmt(value) if isinstance(value, float) else str(value)


def _speed_cell(results: str, row: str, column: str) -> str:
    table = _section(results, 'Results').split('#### Speed', 1)[1]
    lines = [ln for ln in table.splitlines() if ln.startswith('|')]
    head = [c.strip() for c in lines[0].strip('|').split('|')]
    for ln in lines[2:]:
        cells = [c.strip() for c in ln.strip('|').split('|')]
        if cells[0].startswith(row):
            return cells[head.index(column)]
    raise AssertionError(f'speed table: no row {row!r}')


def test_results_doc_is_the_generated_one():
    assert RESULTS_DOC.read_text() == generate(), \
        'docs/RESULTS.md is not what docs/results/ gives: run `python bench/splice_results.py`'


def test_readme_is_a_landing_page():
    text = README.read_text()
    assert len(text.encode()) <= 15 * 1024, len(text.encode())
    assert '<!-- results:start -->' not in text and '#### ' not in text, 'a Results copy'
    assert '## Reproducibility' in text


def test_summary_figures_are_the_results():
    summary = _section(README.read_text(), 'Results')
    facts = json.loads((RESULTS_DIR / 'facts.json').read_text())
    results = RESULTS_DOC.read_text()
    for key, phrase in FACT_FIGURES:
        quoted = phrase.format(_fmt(facts[key]))
        assert quoted in summary, f'README Results summary: expected {quoted!r} (facts.json {key})'
    for row, column, index, phrase in SPEED_FIGURES:
        cell = _speed_cell(results, row, column)
        quoted = phrase.format(NUMBER.findall(cell)[index])
        assert quoted in summary, f'README Results summary: expected {quoted!r} (speed table, {row}: {cell})'
    # no other figure either: every number of the summary is one of docs/RESULTS.md's
    for n in set(re.findall(r'\d+(?:\.\d+)?', summary)):
        assert re.search(rf'(?<![\d.]){re.escape(n)}(?!\d)', results), f'README summary: {n}: not in RESULTS'


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r'[^\w\- ]', '', heading.replace('`', '').strip().lower()).replace(' ', '-')


def _anchors(page: Path) -> set[str]:
    text = re.sub(r'^```.*?^```', '', page.read_text(), flags=re.M | re.S)
    return {_slug(h) for h in re.findall(r'^#{1,6} (.+)$', text, re.M)}


@pytest.mark.parametrize('page', [README, *(DOCS / p for p in PAGES)], ids=lambda p: p.name)
def test_links_resolve(page):
    for target in LINK.findall(page.read_text()):
        if re.match(r'[a-z]+:', target):
            continue
        path, _, anchor = target.partition('#')
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f'{page.name}: {target}'
        if anchor and dest.suffix == '.md':
            assert anchor in _anchors(dest), f'{page.name}: {target}: no such heading'


def test_every_docs_page_exists_and_is_linked_from_the_readme():
    links = {t.partition('#')[0] for t in LINK.findall(README.read_text())}
    for p in PAGES:
        assert (DOCS / p).exists(), p
        assert f'docs/{p}' in links, f'README does not link docs/{p}'


def test_make_targets_named_exist():
    makefile = (ROOT / 'Makefile').read_text()
    for page in (README, *(DOCS / p for p in PAGES)):
        for target in set(re.findall(r'`make (\w+)`', page.read_text())):
            assert re.search(rf'^{target}:', makefile, re.M), f'{page.name}: make {target}'


def _config_defaults() -> dict[str, str]:
    """config/virtual_gyro.yaml: key -> its default as written, 'unset' for a commented-out key."""
    out = {}
    for ln in (ROOT / 'config' / 'virtual_gyro.yaml').read_text().splitlines():
        m = re.match(r'^ {4}(# ?)?([a-z_0-9]+): +(\S.*?)(?: +# .*)?$', ln)
        if m:
            out[m.group(2)] = 'unset' if m.group(1) else m.group(3)
    return out


def _param_rows(text: str) -> dict[str, str]:
    return {k: v.strip('`') for k, v in re.findall(r'^\| `([a-z_0-9]+)` \| ([^|]+?) \|', text, re.M)}


def test_parameter_tables_match_the_config():
    config = _config_defaults()
    assert len(config) > 40, config   # the parser still reads the file
    reference = _param_rows(_section((DOCS / 'fusion_node.md').read_text(), 'Parameters'))
    assert set(reference) == set(config), set(reference) ^ set(config)
    readme = _param_rows(_section(README.read_text(), 'The most important parameters'))
    assert readme
    for rows, where in ((reference, 'docs/fusion_node.md'), (readme, 'README.md')):
        for key, default in rows.items():
            assert default == config[key], f'{where}: {key} default {default!r}, config {config[key]!r}'


COMMANDS = [['simulate'], ['calibration_node'], ['fuse_bag'], ['fuse_bag', 'predict']]


@pytest.mark.parametrize('command', COMMANDS, ids=' '.join)
def test_every_option_is_documented(exe, command):
    p = subprocess.run([exe(command[0]), *command[1:], '--help'], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    doc = (DOCS / 'executables.md').read_text()
    for opt in set(re.findall(r'(?<![\w-])(--[a-z][a-z0-9-]*)', p.stdout)) - {'--help'}:
        assert f'`{opt}' in doc, f'docs/executables.md: {" ".join(command)} {opt} is not documented'
