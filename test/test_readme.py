"""The README tells the truth: its Results section is the generated one, its commands exist."""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))

from splice_results import splice  # noqa: E402


def test_results_section_is_the_generated_one():
    readme = (ROOT / 'README.md').read_text()
    results = (ROOT / 'docs' / 'RESULTS.md').read_text()
    assert splice(readme, results) == readme, 'run `python bench/splice_results.py` after `make bench`'


def test_linked_files_exist():
    readme = (ROOT / 'README.md').read_text()
    for link in re.findall(r'\]\(((?:docs|config|bags|launch|bench)/[^)#]+)\)', readme):
        assert (ROOT / link).exists(), link


def test_make_targets_named_in_readme_exist():
    readme = (ROOT / 'README.md').read_text()
    makefile = (ROOT / 'Makefile').read_text()
    for target in set(re.findall(r'`make (\w+)`', readme)):
        assert re.search(rf'^{target}:', makefile, re.M), target
