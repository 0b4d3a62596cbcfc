"""fuse_bag piece by piece (issue 18): the streamed path gives the whole-record path's bag and report."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from virtual_gyro.core.calibration import save_calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import _merge
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.core.stream_merge import Piece, StreamMerger
from virtual_gyro.io.bag import read_imu_bag, read_vector3_bag, write_imu_bag
from virtual_gyro.tools.simulate import SIDECAR_NAME, load_config_file

ROOT = Path(__file__).resolve().parents[1]


def _mixed(d: Path):
    """3 sensors at 100 / 200 Hz, one with a phase and a clock offset: the topics skewed."""
    cfg = SimulationConfig.from_dict({
        'duration_s': 20.0, 'sensor_count': 3, 'profile': 'dynamic',
        'sensors': [{}, {'rotation': [0.5, 0.5, 0.5, 0.5], 'rate_hz': 200.0},
                    {'phase_s': 0.004, 'time_offset_s': 0.001}]})
    sim = simulate_array(cfg, seed=11)
    bag = d / 'mixed'
    write_imu_bag(bag, [*sim.sensors, sim.truth], chunk_bytes=1 << 15)   # small chunks: many pieces
    return bag, sim


def _bundled(d: Path):
    bag = ROOT / 'bags' / 'dynamic4'
    if not (bag / SIDECAR_NAME).exists():
        pytest.skip('bags/dynamic4 not present')
    return bag, simulate_array(SimulationConfig.from_dict(load_config_file(bag / SIDECAR_NAME)))


def _run(exe, bag, out, cal, *extra, piece: str | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop('VG_STREAM_PIECE', None)
    if piece:
        env['VG_STREAM_PIECE'] = piece
    return subprocess.run([exe('fuse_bag'), str(bag), str(out), '--calibration', str(cal), '--no-progress',
                           '--report', str(out) + '.md', *extra], capture_output=True, text=True,
                          timeout=300, env=env)


def _whole_then_streamed(exe, tmp_path: Path, bag: Path, sim, topics) -> subprocess.CompletedProcess:
    """``topics`` written to ``bag`` in small chunks, fused whole (to tmp_path/whole) and streamed in
    pieces of 500 messages (tmp_path/streamed) with the simulation's calibration; the streamed run."""
    write_imu_bag(bag, topics, chunk_bytes=1 << 15)
    cal = tmp_path / 'cal.yaml'
    save_calibration(calibration_from_simulation(sim), cal)
    r = _run(exe, bag, tmp_path / 'whole', cal)
    assert r.returncode == 0, r.stderr
    r = _run(exe, bag, tmp_path / 'streamed', cal, piece='500')
    assert r.returncode == 0, r.stderr
    return r


def _report_lines(out: Path) -> list[str]:
    """The report without the output's name and the filter's wall time (the lines that differ)."""
    text = Path(str(out) + '.md').read_text().replace(str(out), 'OUT')
    return [ln.split('; filter ')[0] for ln in text.splitlines()]


@pytest.mark.parametrize(('make', 'piece'), [(_bundled, '3000'), (_mixed, '500')],
                         ids=['dynamic4', 'mixed-rates'])
def test_streamed_equals_whole(exe, tmp_path, make, piece):
    bag, sim = make(tmp_path)
    cal = tmp_path / 'cal.yaml'
    save_calibration(calibration_from_simulation(sim), cal)
    whole, streamed = tmp_path / 'whole', tmp_path / 'streamed'
    r = _run(exe, bag, whole, cal)
    assert r.returncode == 0, r.stderr
    r = _run(exe, bag, streamed, cal, piece=piece)
    assert r.returncode == 0, r.stderr
    assert 'reading the whole recording' not in r.stderr
    assert len(list(streamed.glob('*.mcap'))) > 1          # written part by part
    a, b = read_imu_bag(whole), read_imu_bag(streamed)
    assert set(a) == set(b) == {'/virtual_gyro/imu'}
    x, y = a['/virtual_gyro/imu'], b['/virtual_gyro/imu']
    assert np.array_equal(x.stamp_ns, y.stamp_ns)
    # the same engine calls up to where the chunks are cut: rounding only (values ~1 rad/s)
    for f in ('gyro', 'accel', 'gyro_cov', 'accel_cov'):
        d = np.abs(getattr(x, f) - getattr(y, f))
        assert d.max() < 1e-12, f'{f}: differs by {d.max():.3g} at estimate {int(d.argmax()) // 3}'
    va, vb = read_vector3_bag(whole), read_vector3_bag(streamed)
    assert set(va) == set(vb)
    for t in va:
        assert np.array_equal(va[t].stamp_ns, vb[t].stamp_ns), t
        assert np.abs(va[t].vector - vb[t].vector).max() < 1e-12, t
        assert va[t].frame_id == vb[t].frame_id, t
    # the table (4 significant digits), faults, coverage and health: the same text
    assert _report_lines(whole) == _report_lines(streamed)


def test_unhandled_options_read_whole(exe, tmp_path):
    bag, sim = _mixed(tmp_path)
    cal = tmp_path / 'cal.yaml'
    save_calibration(calibration_from_simulation(sim), cal)
    r = _run(exe, bag, tmp_path / 'out', cal, '--order', 'receive', piece='3000')
    assert r.returncode == 0, r.stderr
    assert 'fuse_bag: --order receive: reading the whole recording' in r.stderr
    assert 'receive (log-time) order through the live pipeline' in r.stdout


def test_merger_releases_the_whole_merge():
    """Pieces of uneven, skewed lengths: the released samples, concatenated, are the whole merge."""
    cfg = SimulationConfig.from_dict({'duration_s': 3.0, 'sensor_count': 3, 'profile': 'dynamic',
                                      'sensors': [{}, {'rate_hz': 200.0}, {'phase_s': 0.003,
                                                                           'time_offset_s': 0.002}]})
    sim = simulate_array(cfg, seed=3)
    eng = FusionEngine(calibration_from_simulation(sim), FusionParams())
    whole = _merge(eng, sim.sensors)
    merger = StreamMerger(eng, [len(s) for s in sim.sensors])
    rng = np.random.default_rng(0)
    cuts = [np.sort(rng.integers(0, len(s), 7)) for s in sim.sensors]
    cuts[0][:3] = 0                                   # sensor 0 absent from the first pieces
    parts = []
    for k in range(8):
        pieces = []
        for s, c in zip(sim.sensors, cuts, strict=True):
            b = np.r_[0, c, len(s)]
            pieces.append(Piece(s.stamp_ns[b[k]:b[k + 1]], s.gyro[b[k]:b[k + 1]], s.accel[b[k]:b[k + 1]]))
        parts.append(merger.push(pieces))
    parts.append(merger.flush())
    for f in ('sensor', 'stamp_ns', 'gyro', 'accel', 'body'):
        got = np.concatenate([getattr(p, f) for p in parts])
        assert np.array_equal(got, getattr(whole, f)), f


def test_backward_stamp_found_while_streaming_reads_whole(exe, tmp_path):
    """An out-of-order message late in the bag: the streamed part is discarded, the whole path runs."""
    cfg = SimulationConfig.from_dict({'duration_s': 10.0, 'sensor_count': 3, 'profile': 'dynamic'})
    sim = simulate_array(cfg, seed=5)
    s1 = sim.sensors[1]
    k = int(0.8 * len(s1))
    s1.stamp_ns[[k, k + 1]] = s1.stamp_ns[[k + 1, k]]        # two messages swapped
    r = _whole_then_streamed(exe, tmp_path, tmp_path / 'swapped', sim, [*sim.sensors, sim.truth])
    assert 'stamps step back (out-of-order or restarted): reading the whole recording' in r.stderr
    assert '1 out-of-order messages' in Path(str(tmp_path / 'streamed') + '.md').read_text()
    assert _report_lines(tmp_path / 'whole') == _report_lines(tmp_path / 'streamed')
    assert len(list((tmp_path / 'streamed').glob('*.mcap'))) == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')]   # no temporary left


@pytest.mark.parametrize('profile', ['static', 'dynamic'])
def test_without_truth_the_table_basis_is_the_whole_paths(exe, tmp_path, profile):
    """No truth topic: a static recording streams, its table on the whole recording as the whole path
    says (fusion_report.table_basis); one with motion is read whole, for its still stretches."""
    cfg = SimulationConfig.from_dict({'duration_s': 20.0, 'sensor_count': 3, 'profile': profile})
    sim = simulate_array(cfg, seed=7)
    r = _whole_then_streamed(exe, tmp_path, tmp_path / profile, sim, sim.sensors)
    fell_back = 'motion and no truth' in r.stderr
    assert fell_back == (profile == 'dynamic'), r.stderr
    assert _report_lines(tmp_path / 'whole') == _report_lines(tmp_path / 'streamed')
    assert ('table: the whole recording (static' in r.stdout) == (profile == 'static'), r.stdout
