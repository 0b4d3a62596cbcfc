"""The committed fixture bags are what ``bags/make_bags.sh`` regenerates, bit for bit.

The simulator uses only operations that give the same bits on every CPU (core/portable_math.py), so
this holds on any x86-64 machine, whatever its BLAS kernel, SIMD level or thread count. A difference
is reported in one line (test/exact.py): the first differing byte of the file and, for a bag, the
first differing message. It is never a pytest diff of megabytes.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from exact import describe_difference, first_array_difference

from virtual_gyro.io.bag import read_imu_bag
from virtual_gyro.tools.simulate import SIDECAR_NAME

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / 'bags'
NAMES = ('static4', 'dynamic4')


@pytest.fixture(scope='module')
def fresh_bags(exe, tmp_path_factory):
    """Every fixture as ``make_bags.sh`` writes it, regenerated concurrently (one process per bag)."""
    out = tmp_path_factory.mktemp('bags')
    env = {**os.environ, 'SIMULATE': exe('simulate')}
    procs = {name: (subprocess.Popen(['bash', str(BAGS / 'make_bags.sh'), str(out), name], env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE), out / name)
             for name in NAMES}
    yield procs
    for proc, _ in procs.values():
        proc.kill()
        proc.communicate()


def regenerated(fresh_bags, name: str) -> Path:
    proc, path = fresh_bags[name]
    _, err = proc.communicate(timeout=300)
    if proc.returncode:
        why = err.decode(errors='replace').strip()[-300:]
        pytest.fail(f'make_bags.sh {name} failed: {why}', pytrace=False)
    return path


def first_sample_difference(committed: Path, fresh: Path) -> str:
    """The first differing sample of the two bags' Imu series, per topic and field, in one line."""
    try:
        a, b = read_imu_bag(committed), read_imu_bag(fresh)
    except Exception as exc:  # noqa: BLE001 - a corrupt fixture is a finding, not a traceback
        return f'a bag is unreadable ({type(exc).__name__}: {str(exc)[:200]})'
    if list(a) != list(b):
        return f'topics {list(a)} vs {list(b)}'
    for topic in a:
        for f in ('stamp_ns', 'recv_ns', 'gyro', 'accel', 'gyro_cov', 'accel_cov'):
            diff = first_array_difference(getattr(a[topic], f), getattr(b[topic], f), f'{topic} {f}')
            if diff is not None:
                return diff
    return 'the Imu series read from both are equal (so it is in record headers, indexes or metadata)'


@pytest.mark.parametrize('name', NAMES)
def test_fixture_is_bit_for_bit(fresh_bags, name) -> None:
    # nothing time-dependent is embedded: the whole directory is reproducible
    fresh = regenerated(fresh_bags, name)
    files = sorted(p.name for p in (BAGS / name).iterdir())
    assert files == sorted(p.name for p in fresh.iterdir())
    assert SIDECAR_NAME in files and 'metadata.yaml' in files
    for f in files:
        diff = describe_difference((BAGS / name / f).read_bytes(), (fresh / f).read_bytes(), f'{name}/{f}')
        if diff is not None and f.endswith('.mcap'):
            diff += f'; {first_sample_difference(BAGS / name, fresh)}'
        if diff is not None:
            pytest.fail(f'{diff} (regenerate with `make bags` if the simulator changed)', pytrace=False)


def _dispatched_cpu_features() -> str:
    """numpy's SIMD targets that this CPU runs (NPY_DISABLE_CPU_FEATURES turns them off)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return ' '.join(d for d in __cpu_dispatch__ if __cpu_features__.get(d))


#: other BLAS kernels and no numpy SIMD dispatch. SkylakeX is AVX-512: on a CPU without it, any
#: OpenBLAS compute kernel would die of an illegal instruction, so passing proves none is called.
KERNELS = {'Prescott': {'OPENBLAS_CORETYPE': 'Prescott'}, 'Sandybridge': {'OPENBLAS_CORETYPE': 'Sandybridge'},
           'Haswell': {'OPENBLAS_CORETYPE': 'Haswell'}, 'SkylakeX': {'OPENBLAS_CORETYPE': 'SkylakeX'},
           'one thread': {'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'},
           'no numpy SIMD': {'NPY_DISABLE_CPU_FEATURES': _dispatched_cpu_features()}}


@pytest.mark.parametrize('kernel', KERNELS)
def test_static4_is_the_same_under_other_kernels(exe, tmp_path, kernel) -> None:
    """static4 (correlated drift drivers: once an eigenbasis, the kernel-dependent part) for each kernel."""
    env = {**os.environ, **KERNELS[kernel]}
    out = tmp_path / 'static4'
    config = ROOT / 'config' / 'simulate_static4.yaml'
    run = subprocess.run([exe('simulate'), str(out), '--config', str(config), '--quiet'], env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, f'{kernel}: exit {run.returncode}: {run.stderr.strip()[-300:]}'
    diff = describe_difference((BAGS / 'static4' / 'static4_0.mcap').read_bytes(),
                               (out / 'static4_0.mcap').read_bytes(), f'static4 under {kernel}')
    if diff is not None:
        pytest.fail(diff, pytrace=False)


def test_a_flipped_byte_is_reported_at_its_offset() -> None:
    """One flipped byte in a 4-MB fixture: found at once and named by its offset, in one short line."""
    data = (BAGS / 'static4' / 'static4_0.mcap').read_bytes()
    at = len(data) // 2 + 12345
    bad = bytearray(data)
    bad[at] ^= 0x40
    msg = describe_difference(data, bytes(bad), 'static4_0.mcap')
    assert msg is not None and f'byte {at} of {len(data)} bytes' in msg and len(msg) < 200, msg
    assert describe_difference(data, data[:-1], 'x') is not None  # a truncation is a difference too
    assert describe_difference(data, data, 'x') is None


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
