"""The zero-rate update (common-mode bias from a still window) and the bias write-back, in the core."""

from __future__ import annotations

import numpy as np

from virtual_gyro.core.calibration import Calibration, NoiseTerms, SensorCalibration
from virtual_gyro.core.zero_rate import ZeroRate, calibration_with_bias, vector_text

T0 = 1_800_000_000_000_000_000


def feed(z: ZeroRate, seconds: float, rate: float, omega: np.ndarray, t0: int = T0) -> int:
    m = int(seconds * rate)
    stamps = t0 + np.arange(m, dtype=np.int64) * round(1e9 / rate)
    z.add(stamps, np.broadcast_to(omega, (m, 3)) if np.ndim(omega) == 1 else omega, np.zeros((m, 3)))
    return int(stamps[-1])


def test_refuses_without_a_full_window():
    z = ZeroRate(1.0)
    assert z.update(0.01) == (False, 'no fused output yet')
    feed(z, 0.5, 100.0, np.zeros(3))
    res = z.update(0.01)
    assert not res.ok and res.message == 'only 0.49 s of output, need zero_rate_window_s = 1.0 s'
    assert z.offset is None


def test_takes_the_mean_of_a_still_window_only():
    rng = np.random.default_rng(0)
    c = np.array([0.01, -0.02, 0.005])
    z = ZeroRate(1.0)
    feed(z, 3.0, 100.0, c + rng.normal(0, 1e-3, (300, 3)))
    res = z.update(0.01)
    assert res.ok and res.message.startswith('common-mode bias [')
    assert 'from 101 estimates over 1.00 s' in res.message
    np.testing.assert_allclose(z.offset, c, atol=5e-4)
    # motion: refused, the known offset stays
    z2 = ZeroRate(1.0)
    feed(z2, 2.0, 100.0, np.sin(np.arange(200) / 10.0)[:, None] * np.ones(3))
    res = z2.update(0.01)
    assert not res.ok and res.message.startswith('platform not still: std of the fused rate [')
    assert res.message.endswith('rad/s exceeds zero_rate_still_threshold_rad_s = 0.01')
    z.reset_window()
    assert z.update(0.01) == (False, 'no fused output yet') and z.offset is not None


def test_window_keeps_the_last_window_s_of_stamps():
    z = ZeroRate(0.5)
    feed(z, 1.0, 100.0, np.ones(3))
    last = feed(z, 1.0, 100.0, np.zeros(3), t0=T0 + 1_000_000_000)
    assert z._buf[0][0] == last - 500_000_000
    assert z.update(1.0).ok and np.array_equal(z.offset, np.zeros(3))


def test_calibration_with_bias_adds_the_common_mode_in_each_sensor_frame():
    eye = Calibration.identity_correlation(2)
    cal = Calibration([SensorCalibration(name=f'imu{i}', topic=f'/imu{i}/data', rate_hz=100.0,
                                         gyro=NoiseTerms(noise_density=np.full(3, 1e-3))) for i in range(2)],
                      eye, eye.copy())
    rot = np.stack([np.eye(3), np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])])   # R_i: sensor -> body
    b = np.array([[1e-3, 0, 0], [0, 2e-3, 0]])
    c = np.array([0.01, 0.02, 0.03])
    out = calibration_with_bias(cal, b, rot, c)
    np.testing.assert_allclose(out.sensors[0].gyro.bias, b[0] + c)
    np.testing.assert_allclose(out.sensors[1].gyro.bias, b[1] + rot[1].T @ c)
    assert out.notes[-1] == 'gyro.bias: written by fusion_node ~/save_bias (with the zero-rate common mode)'
    assert np.array_equal(cal.sensors[0].gyro.bias, np.zeros(3))          # a copy
    only = calibration_with_bias(cal, b, rot, None)
    np.testing.assert_allclose(only.sensors[1].gyro.bias, b[1])
    assert only.notes[-1] == 'gyro.bias: written by fusion_node ~/save_bias'


def test_vector_text():
    assert vector_text(None) == 'none'
    assert vector_text(np.array([1e-3, -2.5e-7, 3.0])) == '[0.001, -2.5e-07, 3]'
