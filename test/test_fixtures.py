"""The committed fixture bags are what ``bags/make_bags.sh`` regenerates, bit for bit."""

from __future__ import annotations

import os
import subprocess
from itertools import zip_longest
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from virtual_gyro.tools.simulate import SIDECAR_NAME

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'
NAMES = ('static4', 'dynamic4')


@pytest.fixture(scope='module')
def regenerated(exe, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp('bags')
    env = {**os.environ, 'SIMULATE': exe('simulate')}
    subprocess.run(['bash', str(BAGS / 'make_bags.sh'), str(out)], check=True, env=env,
                   capture_output=True, timeout=300)
    return out


def messages(path: Path):
    with Reader(path) as r:
        conns = sorted((c.topic, c.msgtype, c.msgcount) for c in r.connections)
        yield conns
        for c, t, raw in r.messages():
            yield c.topic, t, bytes(raw)


@pytest.mark.parametrize('name', NAMES)
def test_message_data_is_bit_for_bit(regenerated, name) -> None:
    committed, fresh = messages(BAGS / name), messages(regenerated / name)
    assert next(committed) == next(fresh)  # same topics, types and counts
    n = 0
    for a, b in zip_longest(committed, fresh):
        assert a == b, f'{name}: message {n} differs ({a and a[:2]} vs {b and b[:2]})'
        n += 1
    assert n > 10000


@pytest.mark.parametrize('name', NAMES)
def test_files_are_bit_for_bit(regenerated, name) -> None:
    # nothing time-dependent is embedded: the whole directory is reproducible
    files = sorted(p.name for p in (BAGS / name).iterdir())
    assert files == sorted(p.name for p in (regenerated / name).iterdir())
    assert SIDECAR_NAME in files and 'metadata.yaml' in files
    for f in files:
        assert (BAGS / name / f).read_bytes() == (regenerated / name / f).read_bytes(), f


def test_fixtures_have_the_documented_features() -> None:
    s4 = yaml.safe_load((BAGS / 'static4' / SIDECAR_NAME).read_text())
    assert s4['config']['profile']['type'] == 'static' and len(s4['sensors']) == 4
    d4 = yaml.safe_load((BAGS / 'dynamic4' / SIDECAR_NAME).read_text())
    assert d4['config']['profile']['type'] == 'dynamic'
    sensors = d4['sensors']
    assert len({tuple(np.round(s['rotation'], 6)) for s in sensors}) == 4
    assert sorted({s['rate_hz'] for s in sensors}) == [100.0, 125.0]
    assert all(s['jitter_s'] > 0 for s in sensors) and sum(s['dropped'] for s in sensors) > 0
    total = sum(p.stat().st_size for n in NAMES for p in (BAGS / n).iterdir())
    assert total < 8e6  # "a few MB"
