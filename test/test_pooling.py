"""Pooling of identified noise terms across the array (FusionParams.pool_noise_estimates).

The bar it serves (issue 4, paper reproduction): calibrate a static 16-gyro Table-1 recording, then
fuse it, as a user would. Without pooling, the fits' ±10 % scatter of B between identical gyros
gives unequal weights and the fused 1-s bias stability misses 1.1 × (mean single)/4.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from virtual_gyro.core.allan import bias_stability
from virtual_gyro.core.calibration import POOLED_TERMS, pool_noise_estimates
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.tools.calibrate import calibrate

DEG_H = np.pi / 180 / 3600
Z95 = 1.959964


def with_estimates(cal, rng, sigma, factor=None):
    """``cal`` with each term drawn as truth·exp(σ z) (× factor per sensor) and its 95 % interval."""
    sensors = []
    for i, s in enumerate(cal.sensors):
        kw, iv = {}, {}
        for t in POOLED_TERMS:
            v = np.asarray(getattr(s.gyro, t), float) * (1.0 if factor is None else factor[i])
            est = v * np.exp(sigma * rng.standard_normal(3))
            kw[t] = est
            iv[t] = np.stack([est * np.exp(-Z95 * sigma), est * np.exp(Z95 * sigma)], axis=1)
        sensors.append(replace(s, gyro=replace(s.gyro, interval_95=iv, **kw)))
    return replace(cal, sensors=sensors)


@pytest.fixture(scope='module')
def base_cal():
    sim = simulate_array(SimulationConfig.from_dict({'duration_s': 5.0, 'sensor_count': 16}), seed=2)
    return calibration_from_simulation(sim)


def log_spread(cal, term):
    v = np.array([getattr(s.gyro, term) for s in cal.sensors])
    return np.log(v).std(axis=0, ddof=1)


def test_identical_sensors_are_pooled(base_cal) -> None:
    """16 identical gyros fitted with 8 % errors: the scatter is estimation noise. Positive-part
    James–Stein gives λ = 0 whenever s² ≤ (n-3)/(n-1)·σ² (probability ≈ 0.35 per term and axis
    here) and λ ≤ ~0.6 otherwise, so the pooled spread is well under half the fitted one."""
    cal = with_estimates(base_cal, np.random.default_rng(4), 0.08)
    pooled = pool_noise_estimates(cal)
    for t in POOLED_TERMS:
        assert (log_spread(pooled, t) < 0.5 * log_spread(cal, t)).all(), t
        # the common value is the geometric mean of the fits
        g0 = np.exp(np.log([getattr(s.gyro, t) for s in cal.sensors]).mean(axis=0))
        g1 = np.exp(np.log([getattr(s.gyro, t) for s in pooled.sensors]).mean(axis=0))
        np.testing.assert_allclose(g1, g0, rtol=1e-12)


def test_distinct_sensors_keep_their_values(base_cal) -> None:
    """Two gyros 3× noisier (log 3 = 1.1 apart), fitted within 2 %: λ > 0.99, values within 1 %."""
    factor = np.ones(16)
    factor[[4, 5]] = 3.0
    cal = with_estimates(base_cal, np.random.default_rng(5), 0.02, factor)
    pooled = pool_noise_estimates(cal)
    for t in POOLED_TERMS:
        a = np.array([getattr(s.gyro, t) for s in cal.sensors])
        b = np.array([getattr(s.gyro, t) for s in pooled.sensors])
        np.testing.assert_allclose(b, a, rtol=0.01, err_msg=t)


def test_left_alone_without_intervals_upper_bounds_or_few_sensors(base_cal) -> None:
    assert pool_noise_estimates(base_cal) is base_cal              # no intervals (a hand-written YAML)
    cal = with_estimates(base_cal, np.random.default_rng(6), 0.08)
    few = replace(cal, sensors=cal.sensors[:3],
                  gyro_random_walk_correlation=cal.gyro_random_walk_correlation[:, :3, :3],
                  gyro_white_correlation=cal.gyro_white_correlation[:, :3, :3])
    assert pool_noise_estimates(few) is few
    s0 = cal.sensors[0]
    iv = dict(s0.gyro.interval_95)
    iv['random_walk'] = iv['random_walk'].copy()
    iv['random_walk'][1, 0] = 0.0                                    # K_y of sensor 0: an upper bound
    cal = replace(cal, sensors=[replace(s0, gyro=replace(s0.gyro, interval_95=iv)), *cal.sensors[1:]])
    pooled = pool_noise_estimates(cal)
    k0 = np.array([s.gyro.random_walk[1] for s in cal.sensors])
    k1 = np.array([s.gyro.random_walk[1] for s in pooled.sensors])
    np.testing.assert_array_equal(k1, k0)
    assert not np.array_equal([s.gyro.random_walk[0] for s in pooled.sensors],
                              [s.gyro.random_walk[0] for s in cal.sensors])


def test_paper_reproduction_with_the_identified_calibration() -> None:
    """1 h Table-1 array (bench/results.py's static section): calibrate, then fuse. The fused 1-s
    bias stability (1 h: 3600 windows × 3 axes, 0.7 % relative std) meets ≤ 1.1 × mean/4 with
    pooling (7.94 °/h against 8.02 measured, the jerk model; 7.89 with the random-walk rate model) and
    is better than without pooling, on this seed."""
    sim = simulate_array(SimulationConfig.from_dict({'duration_s': 3600.0, 'sensor_count': 16}), seed=0)
    cal = calibrate(sim.sensors).calibration
    fused = {}
    for pool in (True, False):
        eng = FusionEngine(cal, FusionParams(pool_noise_estimates=pool))
        out = fuse_all(eng, sim.sensors)
        fused[pool] = float(bias_stability([out.omega], 0.01, 1.0).mean())
    single = []
    for i, s in enumerate(sim.sensors):
        yb = (s.gyro - eng.gyro_bias[i]) @ eng.model.rot[i].T
        single.append(bias_stability([yb], 0.01, 1.0).mean())
    bar = 1.1 * float(np.mean(single)) / 4
    assert fused[True] <= bar, (fused[True] / DEG_H, bar / DEG_H)
    assert fused[True] < fused[False]
