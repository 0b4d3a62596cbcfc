"""Calibration in bounded memory: the streamed Allan sums and the one-pass pipeline against the
whole-recording ones (same τ grid, same overlaps: rounding only), and ``calibration_node --read``
on real bags (streamed, and read whole when the recording needs it)."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import yaml

from virtual_gyro.core import allan
from virtual_gyro.core.allan_stream import AllanAccumulator
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.io.bag import stream_imu_bag, write_imu_bag
from virtual_gyro.tools.calibrate import calibrate
from virtual_gyro.tools.calibrate_stream import NeedsWholeRecording, calibrate_stream

#: rounding only: the sums are the same second differences added in another order (≈ 1e-13 seen)
REL = 1e-9


def _worst(a: np.ndarray, b: np.ndarray) -> str:
    r = np.abs(a / b - 1)
    i = np.unravel_index(np.argmax(r), r.shape)
    return f'worst relative difference {r[i]:.3g} at index {tuple(int(x) for x in i)}'


def _pieces(series: list[ImuSeries], rng: np.random.Generator):
    """The series cut into pieces of random length (each topic cut at its own places)."""
    pos = [0] * len(series)
    while any(p < len(s) for p, s in zip(pos, series, strict=True)):
        piece = {}
        for i, s in enumerate(series):
            k = int(rng.integers(1, 9000))
            piece[s.topic] = s.slice(slice(pos[i], pos[i] + k))
            pos[i] += k
        yield piece


def test_accumulator_equals_batch_at_every_tau_with_segments_and_cross():
    rng = np.random.default_rng(3)
    # white noise, a rate random walk and a bias: 5 channels, two segments
    segs = [0.02 + rng.normal(size=(n, 5)) * 1e-3 + np.cumsum(rng.normal(size=(n, 5)) * 1e-6, axis=0)
            for n in (150_000, 40_000)]
    m = allan.cluster_sizes(150_000)
    ref = allan.allan_covariance(segs, 0.005, m=m, cross=range(3))
    acc = AllanAccumulator(m, 5, 3)
    for seg in segs:
        i = 0
        while i < len(seg):
            k = int(rng.integers(1, 30_000))
            acc.add(seg[i:i + k])
            i += k
        acc.end_segment()
    got = acc.result(0.005)
    assert np.array_equal(got.m, ref.m) and np.array_equal(got.count, ref.count), 'grid or overlaps differ'
    assert got.seg_n == ref.seg_n
    assert np.allclose(got.avar, ref.avar, rtol=REL, atol=0), _worst(got.avar, ref.avar)
    scale = np.sqrt(np.einsum('tii,tjj->tij', ref.cov, ref.cov))
    assert np.abs(got.cov - ref.cov).max() <= REL * scale.max(), 'covariance differs'


def test_one_pass_equals_whole_recording():
    cfg = SimulationConfig.from_dict({'sensor_count': 4, 'duration': 400.0})
    series = simulate_array(cfg, seed=5).sensors
    whole = calibrate(series)
    counts = {s.topic: len(s) for s in series}
    streamed = calibrate_stream(_pieces(series, np.random.default_rng(1)), counts)
    for a, b in zip(streamed.sensors, whole.sensors, strict=True):
        assert np.array_equal(a.gyro_ac.m, b.gyro_ac.m), f'{a.series.topic}: τ grid differs'
        assert np.allclose(a.gyro_ac.adev, b.gyro_ac.adev, rtol=REL, atol=0), \
            f'{a.series.topic}: {_worst(a.gyro_ac.adev, b.gyro_ac.adev)}'
        for term in ('noise_density', 'random_walk', 'bias_instability'):
            x, y = getattr(a.calibration.gyro, term), getattr(b.calibration.gyro, term)
            assert np.allclose(x, y, rtol=1e-7, atol=0), f'{a.series.topic} {term}: {_worst(x, y)}'
        assert np.allclose(a.calibration.gyro.bias, b.calibration.gyro.bias, rtol=1e-9, atol=1e-15)
        for w in a.bias_stability:
            assert np.allclose(a.bias_stability[w], b.bias_stability[w], rtol=1e-9, atol=0), f'window {w}'
        assert a.timing.as_dict() == b.timing.as_dict()
    assert np.nanmax(np.abs(streamed.rho_white - whole.rho_white)) < 1e-9
    assert streamed.calibration.notes == whole.calibration.notes


def test_a_gap_needs_the_whole_recording():
    cfg = SimulationConfig.from_dict({'sensor_count': 2, 'duration': 60.0,
                                      'defaults': {'drop_probability': 0.01}})
    series = simulate_array(cfg, seed=2).sensors
    with pytest.raises(NeedsWholeRecording):
        calibrate_stream(_pieces(series, np.random.default_rng(0)), {s.topic: len(s) for s in series})


def test_streamed_bag_pieces_rebuild_the_bag(tmp_path):
    series = simulate_array(SimulationConfig.from_dict({'sensor_count': 3, 'duration': 30.0}), seed=1).sensors
    bag = tmp_path / 'b'
    write_imu_bag(bag, series, chunk_bytes=1 << 14)
    parts: dict[str, list] = {s.topic: [] for s in series}
    n_pieces = 0
    for piece in stream_imu_bag(bag, fields=('stamp', 'gyro', 'accel'), group_messages=1000):
        n_pieces += 1
        for t, s in piece.items():
            parts[t].append(s)
    assert n_pieces > 1
    for s in series:
        got = np.concatenate([p.gyro for p in parts[s.topic]])
        assert np.array_equal(got, s.gyro), s.topic
        assert np.array_equal(np.concatenate([p.stamp_ns for p in parts[s.topic]]), s.stamp_ns), s.topic


def _cli(exe, *args):
    p = subprocess.run([exe('calibration_node'), *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    assert 'Traceback' not in p.stderr, p.stderr
    assert p.returncode == 0, p.stderr[-2000:]
    return p


def _numbers(path) -> dict:
    doc = yaml.safe_load(path.read_text())
    doc['source'].pop('bag')
    for m in doc['mounting'].values():
        m.pop('samples')       # the mounting step's samples: 2^16 streamed, all read whole
    return doc


def _close(a, b, where=''):
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _close(a[k], b[k], f'{where}.{k}')
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f'{where}[{i}]')
    elif isinstance(a, float):
        # 1e-9 relative, or 1e-9 absolute for the correlations near 0
        assert a == pytest.approx(b, rel=1e-9, abs=1e-9), where
    else:
        assert a == b, where


def test_cli_streamed_equals_whole(exe, tmp_path):
    cfg = SimulationConfig.from_dict({'sensor_count': 3, 'duration': 300.0})
    bag = tmp_path / 'b'
    write_imu_bag(bag, simulate_array(cfg, seed=4).sensors)
    _cli(exe, bag, '-o', tmp_path / 'w.yaml', '--read', 'whole', '--quiet')
    p = _cli(exe, bag, '-o', tmp_path / 's.yaml', '--read', 'stream', '--quiet')
    assert 'reading the bag whole' not in p.stderr
    _close(_numbers(tmp_path / 's.yaml'), _numbers(tmp_path / 'w.yaml'))


def test_cli_stream_falls_back_on_gaps(exe, tmp_path):
    cfg = SimulationConfig.from_dict({'sensor_count': 2, 'duration': 60.0,
                                      'defaults': {'drop_probability': 0.01}})
    bag = tmp_path / 'b'
    write_imu_bag(bag, simulate_array(cfg, seed=3).sensors)
    _cli(exe, bag, '-o', tmp_path / 'w.yaml', '--read', 'whole', '--quiet')
    p = _cli(exe, bag, '-o', tmp_path / 's.yaml', '--read', 'stream', '--quiet')
    assert 'reading the bag whole' in p.stderr
    assert (tmp_path / 's.yaml').read_text() == (tmp_path / 'w.yaml').read_text()
