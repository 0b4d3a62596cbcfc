"""Mounting: rotation (Kabsch) and time offset (cross-correlation) relative to sensor 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from virtual_gyro.core import mounting, simulator

REALDATA = Path(__file__).resolve().parents[2] / 'shared' / 'realdata' / 'mimu4444_exp1'


def _random_quat(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = _random_quat(rng)
        np.testing.assert_allclose(mounting.matrix_to_quat_wxyz(mounting.quat_to_matrix(q)), q, atol=1e-12)
    # 180° rotations (w = 0) take the other branch
    q = np.array([0.0, 0.7071067811865476, -0.7071067811865476, 0.0])
    assert mounting.rotation_angle_deg(mounting.matrix_to_quat_wxyz(mounting.quat_to_matrix(q)), q) < 1e-6


def test_dynamic_array_rotation_and_offset():
    # simulate's dynamic profile (sinusoids of 3-30 °/s), 4 sensors with random mountings and
    # stamp offsets; the bars: rotations within 1°, offsets within one sample (10 ms)
    rng = np.random.default_rng(3)
    offsets = [0.0, 0.013, -0.027, 0.051]
    cfg = simulator.SimulationConfig.from_dict({'profile': 'dynamic', 'duration': 120.0, 'sensor_count': 4})
    for i, s in enumerate(cfg.sensors):
        if i:
            s.rotation = _random_quat(rng)
        s.time_offset_s = offsets[i]
    sim = simulator.simulate_array(cfg, seed=1)
    epoch = sim.sensors[0].stamp_ns[0]
    t0 = (sim.sensors[0].stamp_ns - epoch) * 1e-9
    for i in range(1, 4):
        s = sim.sensors[i]
        est = mounting.estimate_mounting(t0, sim.sensors[0].gyro, (s.stamp_ns - epoch) * 1e-9, s.gyro)
        assert est.estimable
        assert mounting.rotation_angle_deg(est.rotation, cfg.sensors[i].rotation) < 1.0
        assert abs(est.time_offset_s - (offsets[i] - offsets[0])) < 0.01
        # the fit's own angle uncertainty is reported and small
        assert 0 < est.angle_sd_deg < 0.5


def test_static_array_is_not_estimable():
    cfg = simulator.SimulationConfig.from_dict({'duration': 120.0, 'sensor_count': 2})
    sim = simulator.simulate_array(cfg, seed=2)
    t = (sim.sensors[0].stamp_ns - sim.sensors[0].stamp_ns[0]) * 1e-9
    est = mounting.estimate_mounting(t, sim.sensors[0].gyro, t, sim.sensors[1].gyro)
    assert not est.estimable and 'not estimable' in est.reason
    np.testing.assert_array_equal(est.rotation, [1.0, 0.0, 0.0, 0.0])
    assert est.time_offset_s == 0.0


@pytest.mark.skipif(not REALDATA.is_dir(), reason='real MIMU4444 data not present')
def test_real_mimu4444_mounting():
    # the board's layout (README): odd IMUs aligned with IMU 1, even ones rotated by the
    # quaternion (0, 0.7071, -0.7071, 0); one shared clock. Vigorous motion from ~490 s.
    from virtual_gyro.io.bag import read_imu_bag

    data = read_imu_bag(REALDATA)
    names = sorted(data, key=lambda t: int(t.split('/imu')[1].split('/')[0]))
    ref = data[names[0]]
    epoch = ref.stamp_ns[0]
    even = np.array([0.0, 0.7071067811865476, -0.7071067811865476, 0.0])
    ident = np.array([1.0, 0.0, 0.0, 0.0])

    def window(s):
        t = (s.stamp_ns - epoch) * 1e-9
        w = (t > 500) & (t < 560)
        return t[w], s.gyro[w]

    t0, g0 = window(ref)
    for k, name in enumerate(names[1:], start=2):
        t, g = window(data[name])
        est = mounting.estimate_mounting(t0, g0, t, g)
        assert est.estimable
        expected = even if k % 2 == 0 else ident
        assert mounting.rotation_angle_deg(est.rotation, expected) < 2.0, (name, est.rotation)
        assert abs(est.time_offset_s) < 1.0 / 62.5  # shared stamps


def test_shared_clock_offset_is_written_as_zero():
    """One clock for both sensors: the estimate is noise (µs) and must come out exactly 0,
    so that fusion keeps the epochs synchronous; a real 5-ms offset survives (>> 3 sd)."""
    rng = np.random.default_rng(7)
    rate = 100.0
    t = np.arange(0, 60, 1 / rate)
    w = np.stack([np.sin(2 * np.pi * f * t + p) for f, p in ((0.3, 0), (0.7, 1), (1.1, 2))], axis=1)
    noise = 2e-3
    e0 = mounting.estimate_mounting(t, w + noise * rng.standard_normal(w.shape),
                                    t, w + noise * rng.standard_normal(w.shape))
    assert e0.estimable and e0.time_offset_s == 0.0 and e0.time_offset_sd_s > 0
    shift = 5e-3
    w_late = np.stack([np.sin(2 * np.pi * f * (t + shift) + p)
                       for f, p in ((0.3, 0), (0.7, 1), (1.1, 2))], axis=1)
    # the sensor stamps t are `shift` early: it saw the truth at t + shift
    e1 = mounting.estimate_mounting(t, w + noise * rng.standard_normal(w.shape),
                                    t, w_late + noise * rng.standard_normal(w.shape))
    assert abs(abs(e1.time_offset_s) - shift) < 1e-3
