"""``fuse_bag --smooth`` on a streamed bag (issue 18): the RTS smoother in fixed-interval blocks with a
lag (core/smoother_blocks.py) against the whole-record smoother."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from virtual_gyro.core.calibration import save_calibration
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import _merge
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.core.smoother import smoothing_engine
from virtual_gyro.core.smoother_blocks import LAG_STEP_S, LAG_TOLERANCE, truncation_lag
from virtual_gyro.io.bag import read_imu_bag, read_vector3_bag, write_imu_bag

#: the streamed and whole forward passes differ by rounding only (test_fuse_stream: < 1e-12 rad/s)
ROUNDING = 1e-12


def _fuse(exe, bag: Path, out: Path, cal: Path, *extra: str, piece: str | None = None):
    env = dict(os.environ)
    env.pop('VG_STREAM_PIECE', None)
    if piece:
        env['VG_STREAM_PIECE'] = piece
    r = subprocess.run([exe('fuse_bag'), str(bag), str(out), '--calibration', str(cal), '--no-progress',
                        '--smooth', '--report', str(out) + '.md', *extra], capture_output=True, text=True,
                       timeout=600, env=env)
    assert r.returncode == 0, r.stderr
    return r


def _whole_and_streamed(exe, tmp_path: Path, duration_s: float, *extra: str):
    """A 3-gyro dynamic array with truth, fused with --smooth whole and streamed (pieces of 2000
    messages); the simulation, the two outputs and the streamed run."""
    cfg = SimulationConfig.from_dict({'duration_s': duration_s, 'sensor_count': 3, 'profile': 'dynamic',
                                      'sensors': [{}, {'rate_hz': 200.0}, {'phase_s': 0.004}]})
    sim = simulate_array(cfg, seed=21)
    bag = tmp_path / 'bag'
    write_imu_bag(bag, [*sim.sensors, sim.truth], chunk_bytes=1 << 15)
    cal = tmp_path / 'cal.yaml'
    save_calibration(calibration_from_simulation(sim), cal)
    _fuse(exe, bag, tmp_path / 'whole', cal)
    r = _fuse(exe, bag, tmp_path / 'streamed', cal, *extra, piece='2000')
    assert 'reading the whole recording' not in r.stderr, r.stderr
    return sim, tmp_path / 'whole', tmp_path / 'streamed', r


def _differences(a: Path, b: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """|Δν| (K, 3) of the fused topic and |Δb| per bias topic, the stamps checked equal."""
    x, y = read_imu_bag(a)['/virtual_gyro/imu'], read_imu_bag(b)['/virtual_gyro/imu']
    assert np.array_equal(x.stamp_ns, y.stamp_ns)
    va, vb = read_vector3_bag(a), read_vector3_bag(b)
    assert set(va) == set(vb)
    for t in va:
        assert np.array_equal(va[t].stamp_ns, vb[t].stamp_ns), t
    return np.abs(x.gyro - y.gyro), {t: np.abs(va[t].vector - vb[t].vector) for t in va}


def test_one_block_is_the_whole_smoother(exe, tmp_path):
    """A record shorter than L + M is one block: the whole-record smoother to rounding."""
    _sim, whole, streamed, r = _whole_and_streamed(exe, tmp_path, 20.0)
    dw, db = _differences(whole, streamed)
    assert dw.max() < 1e-9, f'ν differs by {dw.max():.3g} rad/s at estimate {int(dw.argmax()) // 3}'
    for t, d in db.items():
        assert d.max() < 1e-9, f'{t}: differs by {d.max():.3g} rad/s'
    assert 'one block (the whole record)' in Path(str(streamed) + '.md').read_text()
    assert 'fused+smooth' in r.stdout


def test_blocks_differ_by_the_truncation_bound(exe, tmp_path):
    """Blocks of 10 s over 150 s: the streamed smoother differs from the whole one by the truncation
    error of its lag M. Once the forward filter has converged (the engine's own test: its fast path
    engages), the smoother gains bound that error's std σ_T (core/smoother_blocks.truncation_lag):
    |Δ| ≤ 6 σ_T (6σ of a Gaussian: 2e-9 per sample, a few hundred independent values here) plus
    rounding, for ν and for every bias topic (σ of Σ_j B_ij δ_j ≤ Σ_j |B_ij| σ_T,j). Before that
    (P still from the prior) the bound is M's definition: |Δν| ≤ 6 ε σ of the published ν."""
    sim, whole, streamed, _r = _whole_and_streamed(exe, tmp_path, 150.0, '--smooth-block', '10')
    eng = smoothing_engine(calibration_from_simulation(sim), FusionParams())
    mg = _merge(eng, sim.sensors)
    b0, converged = int(mg.body[0]), None
    cuts = np.searchsorted(mg.body, b0 + np.arange(0, 121) * 10 ** 9)
    for i, j in zip(cuts[:-1], cuts[1:], strict=True):                  # 1-s calls, up to 120 s
        eng.process(mg.sensor[i:j], mg.stamp_ns[i:j], mg.gyro[i:j], mg.accel[i:j])
        converged = converged or (int(mg.body[j - 1]) if eng.periodic is not None else None)
        if converged and mg.body[j - 1] > converged + 10 ** 10:
            break
    assert converged is not None, 'the filter never reached its steady state'
    st = eng.recorder[-1].stamp_ns
    lag = truncation_lag(eng, int(st[-1] - st[-2]))
    assert 5.0 < lag.seconds < 120.0, lag.seconds      # the bias deviations' memory: tens of s
    note = Path(str(streamed) + '.md').read_text()
    assert f'{lag.seconds:g} s of lag' in note, note
    dw, db = _differences(whole, streamed)
    x = read_imu_bag(whole)['/virtual_gyro/imu']
    rel = dw / (6 * LAG_TOLERANCE * np.sqrt(x.gyro_cov[:, [0, 4, 8]]))
    assert rel.max() <= 1, f'ν: {rel.max():.3g} × 6εσ at estimate {int(rel.argmax()) // 3}'
    late = x.stamp_ns >= converged
    bound_w = 6 * lag.truncation_std[eng.model.omega] + ROUNDING
    over = dw[late] / bound_w
    assert over.max() <= 1, f'ν: {over.max():.3g} × the bound at {int(over.argmax()) // 3} after convergence'
    B = np.abs(eng.bias_full)                                            # (N, 3, dim)
    vb = read_vector3_bag(whole)
    for i, s in enumerate(eng.cal.sensors):
        t = '/virtual_gyro/bias/' + s.name
        over = db[t][vb[t].stamp_ns >= converged] / (6 * B[i] @ lag.truncation_std + ROUNDING)
        assert over.max() <= 1, f'{t}: {over.max():.3g} × the bound after convergence'
    assert max(d.max() for d in db.values()) > 0, 'the blocks changed nothing: not truncated'
    assert len(list(streamed.glob('*.mcap'))) > 1                       # written block by block


def test_lag_is_where_the_truncation_falls_below_the_tolerance():
    """M is the first lag (0.5 s steps) with every state's truncation std ≤ ε of its smoothed std:
    the ratio at M is ≤ ε, and a shorter lag (the engine in the same state) leaves more."""
    cfg = SimulationConfig.from_dict({'duration_s': 30.0, 'sensor_count': 4, 'profile': 'static'})
    sim = simulate_array(cfg, seed=2)
    eng = smoothing_engine(calibration_from_simulation(sim), FusionParams())
    mg = _merge(eng, sim.sensors)
    eng.process(mg.sensor, mg.stamp_ns, mg.gyro, mg.accel)
    lag = truncation_lag(eng, 10 ** 7)
    assert (lag.truncation_std <= LAG_TOLERANCE * lag.smoothed_std).all()
    looser = truncation_lag(eng, 10 ** 7, tol=30 * LAG_TOLERANCE)
    assert looser.seconds < lag.seconds - LAG_STEP_S, (looser.seconds, lag.seconds)
    assert (looser.truncation_std > LAG_TOLERANCE * looser.smoothed_std).any()


@pytest.mark.parametrize('bad', ['0', '-3', 'nan'])
def test_bad_smooth_block_is_a_one_line_error(exe, tmp_path, bad):
    r = subprocess.run([exe('fuse_bag'), str(tmp_path / 'in'), str(tmp_path / 'out'), '--calibration',
                        str(tmp_path / 'c.yaml'), '--smooth', '--smooth-block', bad], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode != 0
    assert '--smooth-block must be > 0 s' in r.stderr and 'Traceback' not in r.stderr, r.stderr
