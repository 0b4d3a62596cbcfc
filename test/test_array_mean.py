"""The calibration record's array mean (virtual_gyro.core.array_mean): its measured common-mode
drift, written to the calibration and used by ``fuse_bag predict`` for that record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from virtual_gyro.core import array_mean
from virtual_gyro.core.calibration import load_calibration, save_calibration
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

DT = 0.01
N_DENSITY = 1e-3        # rad/s/√Hz
D = 600.0


def _sensors(rng: np.random.Generator, n: int, slope: np.ndarray) -> list[np.ndarray]:
    """n sensors of white noise (N_DENSITY) plus a common ramp ``slope`` (rad/s², body frame)."""
    t = np.arange(int(D / DT))[:, None] * DT
    return [rng.normal(0.0, N_DENSITY / math.sqrt(DT), (len(t), 3)) + t * slope for _ in range(n)]


def test_white_noise_leaves_no_drift():
    """Without drift the bias stability of 1-s means is the white part N²/(n·w): the measured drift
    share stays within the sampling error of that variance (600 windows: sd √(2/600) ≈ 6 %; the
    bar, 20 % of the white variance, is > 3 sd)."""
    am = array_mean.measure(_sensors(np.random.default_rng(1), 4, np.zeros(3)), DT, (1.0,))
    white = (N_DENSITY / 2) ** 2 / 1.0
    np.testing.assert_allclose(am.noise_density, N_DENSITY / 2, rtol=0.02)
    assert np.all(am.drift_variance(1.0) <= 0.2 * white), am.drift_variance(1.0) / white


def test_a_common_ramp_is_measured():
    """A ramp s common to every sensor: the drift share of Var ȳ_1s is (s·D)²/12 (the ramp about the
    record mean). The estimate's sd relative to it is √(4·white/(600·drift)) ≲ 1.4 % here (600
    windows, the white part ≤ 5 % of the drift's): 5 % is > 3 sd. N of the mean is the white
    noise's, the ramp notwithstanding."""
    slope = np.array([2e-5, -1.5e-5, 3e-5])
    am = array_mean.measure(_sensors(np.random.default_rng(2), 3, slope), DT, (0.01, 1.0))
    np.testing.assert_allclose(am.drift_variance(1.0), (slope * D) ** 2 / 12, rtol=0.05)
    np.testing.assert_allclose(am.noise_density, N_DENSITY / math.sqrt(3), rtol=0.03)
    assert am.drift_variance(0.5) is None
    assert am.n == 3 and am.duration_s == pytest.approx(D)


def test_the_array_mean_round_trips_through_the_calibration_file(tmp_path):
    from virtual_gyro.tools.calibrate import calibrate

    sim = simulate_array(SimulationConfig.from_dict({'sensor_count': 3, 'duration_s': 120.0}), seed=4)
    cal = calibrate(sim.sensors).calibration
    am = array_mean.from_extra(cal.extra)
    assert am is not None and am.n == 3 and am.duration_s == pytest.approx(120.0, rel=1e-3)
    save_calibration(cal, tmp_path / 'cal.yaml')
    back = array_mean.from_extra(load_calibration(tmp_path / 'cal.yaml').extra)
    for w in (0.01, 1.0):
        np.testing.assert_allclose(back.bias_stability[w], am.bias_stability[w], rtol=1e-12)
    np.testing.assert_allclose(back.noise_density, am.noise_density, rtol=1e-12)
    assert array_mean.same_record(back, 3, 120.0) and not array_mean.same_record(back, 4, 120.0)
    assert not array_mean.same_record(back, 3, 3600.0)


_TWO_AXES = {'sensors': 3, 'duration_s': 1.0, 'bias_stability': {'window_1s_deg_per_h': [1.0, 2.0]},
             'noise_density_deg_per_sqrt_h': [1, 1, 1], 'quantization_deg': [0, 0, 0]}


@pytest.mark.parametrize('bad', [None, {}, {'sensors': 3}, _TWO_AXES, 'text'])
def test_a_malformed_array_mean_is_ignored(bad):
    assert array_mean.from_extra({array_mean.KEY: bad} if bad is not None else {}) is None


def test_a_record_with_gaps_has_no_array_mean():
    """The array mean needs one uniform record: with dropped messages the calibration writes none."""
    from virtual_gyro.tools.calibrate import calibrate

    cfg = SimulationConfig.from_dict({'sensor_count': 2, 'duration_s': 60.0,
                                      'defaults': {'drop_probability': 0.01}})
    cal = calibrate(simulate_array(cfg, seed=2).sensors).calibration
    assert array_mean.KEY not in cal.extra
