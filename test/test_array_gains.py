"""Relative gains of an array (core.array_gains) against the simulator's truth; the simulator's gain terms.

The bars (issue 16): 8 gyros with a 1 % scale-factor spread and 0.3° misalignments, 10 min of
hand-held-like motion at 62.5 Hz: the relative scale factors within 0.05 %, the misalignments within
0.02°, and the 95 % intervals cover the truth in ≥ 80 % of the elements. With MEMS-grade white noise
(0.2 °/s per sample) and rates of hundreds of °/s, one element's standard error is ~1e-5 (about
σ / (rms rate · √samples)), so the accuracy bars hold with a margin of ~30 standard errors: they are
engineering bars, the coverage check is the statistical one. 72 elements (63 free after the
convention's 9 constraints) covered at 95 % fall below 80 % with a probability under 1e-6; at 80 %
the test still catches intervals too narrow by a factor of ~1.5.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from virtual_gyro.core import array_gains as ag
from virtual_gyro.core.mounting import estimate_mounting
from virtual_gyro.core.quaternion import rotation_matrix
from virtual_gyro.core.simulator import SimulationConfig, sensor_truth_to_dict, simulate_array

RATE = 62.5
#: body rate: per axis four sinusoids of 30-240 °/s at 0.25-3.9 Hz (phases and frequencies differ)
MOTION = [{'axis': ax, 'amplitude_deg_per_s': a, 'frequency_hz': f * k, 'phase': p + 1.7 * k}
          for ax, k in (('x', 1.0), ('y', 1.13), ('z', 0.89))
          for a, f, p in ((240.0, 0.31, 0.0), (120.0, 0.83, 1.0), (60.0, 1.7, 2.0), (30.0, 3.1, 3.0))]
MEMS_GYRO = {'noise_density_deg_per_s_per_sqrt_hz': 0.025, 'bias_instability_deg_per_h': 20.0,
             'random_walk_deg_per_h_per_sqrt_h': 50.0, 'rate_ramp': 0.0, 'turn_on_bias_deg_per_s': 1.5,
             'lsb_deg_per_s': 0.061}
#: turned sensors (unit quaternions [w, x, y, z]); sensor 0 is the body frame
ROTATIONS = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.70710678, -0.70710678, 0.0], [0.70710678, 0.0, 0.0, 0.70710678],
             [0.0, 1.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 1.0],
             [0.9396926, 0.0914087, 0.1828175, 0.2742262], [0.70710678, -0.70710678, 0.0, 0.0]]


def array_config(duration: float = 600.0, seed: int = 4, profile: str = 'dynamic',
                 **gyro: float) -> SimulationConfig:
    prof = {'type': 'dynamic', 'components': MOTION} if profile == 'dynamic' else {'type': 'static'}
    return SimulationConfig.from_dict({
        'sensor_count': 8, 'duration_s': duration, 'seed': seed, 'profile': prof,
        'defaults': {'rate_hz': RATE, 'gyro': {**MEMS_GYRO, **gyro}},
        'sensors': [{'rotation': q} for q in ROTATIONS]})


def mountings(gyro: np.ndarray, t: np.ndarray, seconds: float = 120.0) -> np.ndarray:
    """Each sensor's rotation as calibration_node estimates it (Kabsch against sensor 0), from the
    first ``seconds`` (enough motion; the gains are compared in the same rotations)."""
    k = int(seconds * RATE)
    return np.array([[1.0, 0, 0, 0]] + [estimate_mounting(t[:k], gyro[0, :k], t[:k], g[:k]).rotation
                                         for g in gyro[1:]])


def true_relative_gains(sim, rotations: np.ndarray) -> np.ndarray:
    """The simulator's gains in the convention, against the same rotations as the estimate."""
    rot_true = np.array([rotation_matrix(q) for q in ROTATIONS])
    h = np.array([p.gain @ r.T for p, r in zip(sim.params, rot_true, strict=True)])
    return ag.relative_gains(h, np.array([rotation_matrix(q) for q in rotations]))


@pytest.fixture(scope='module')
def gain_run():
    sim = simulate_array(array_config(scale_factor_percent=1.0, misalignment_deg=0.3,
                                      g_sensitivity_deg_per_s_per_g=0.02))
    gyro = np.stack([s.gyro for s in sim.sensors])
    rotations = mountings(gyro, sim.sensors[0].t)
    return sim, rotations, ag.fit_gains(gyro, rotations, RATE)


def test_gains_recovered_within_the_bars(gain_run) -> None:
    sim, rotations, fit = gain_run
    truth = true_relative_gains(sim, rotations)
    assert fit.estimable, fit.reason
    assert np.abs(ag.scale_factors(truth)).max() > 0.01        # the spread is there to find
    err = fit.gain - truth
    assert np.abs(np.diagonal(err, axis1=1, axis2=2)).max() < 5e-4
    assert np.abs(ag.misalignments(err)).max() < math.radians(0.02)
    lo, hi = fit.gain_interval_95[..., 0], fit.gain_interval_95[..., 1]
    assert np.mean((lo <= truth) & (truth <= hi)) >= 0.8
    # the convention holds exactly: the array's mean body-frame gain is the identity
    rot = np.array([rotation_matrix(q) for q in rotations])
    assert np.allclose(np.mean(rot @ fit.gain @ rot.transpose(0, 2, 1), axis=0), np.eye(3), atol=1e-12)


def test_biases_and_misfit(gain_run) -> None:
    sim, rotations, fit = gain_run
    rot = np.array([rotation_matrix(q) for q in rotations])
    b_true = np.array([p.gyro_turn_on_bias for p in sim.params])
    # the relative biases b_i − G_i R_iᵀ c, with c the mean body-frame bias (the convention), within
    # twice the drift over 10 min (bias instability and rate random walk: ~0.005-0.01 °/s)
    c = np.mean(np.einsum('iab,ib->ia', rot, b_true), axis=0)
    want = b_true - np.einsum('iab,icb,c->ia', fit.gain, rot, c)
    assert np.abs(fit.bias - want).max() < math.radians(0.02)
    white = math.radians(0.025) * math.sqrt(RATE)
    assert np.allclose(fit.residual_sd, white * math.sqrt(7 / 8), rtol=0.1)


def test_the_convention_is_a_choice_of_basis() -> None:
    rng = np.random.default_rng(0)
    rot = np.array([rotation_matrix(q) for q in ROTATIONS])
    h = np.array([(np.eye(3) + 0.01 * rng.standard_normal((3, 3))) @ r.T for r in rot])
    a = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    assert np.allclose(ag.relative_gains(h @ a, rot), ag.relative_gains(h, rot), atol=1e-12)
    y = rng.standard_normal((5, 3))
    assert np.allclose(ag.undo_gain(y @ h[1].T, h[1]), y)


def test_static_or_single_not_estimable() -> None:
    sim = simulate_array(array_config(duration=60.0, profile='static', scale_factor_percent=1.0))
    gyro = np.stack([s.gyro for s in sim.sensors])
    fit = ag.fit_gains(gyro, np.array(ROTATIONS), RATE)
    assert not fit.estimable and 'motion too weak' in fit.reason
    assert np.array_equal(fit.gain, np.broadcast_to(np.eye(3), (8, 3, 3)))
    assert not ag.fit_gains(gyro[:1], np.array(ROTATIONS[:1]), RATE).estimable
    assert 'samples' in ag.fit_gains(gyro, np.array(ROTATIONS), RATE, use=np.zeros(len(gyro[0]), bool)).reason


def test_saturated_samples_left_out() -> None:
    g = np.zeros((2, 100, 3))
    g[1, 10, 2] = 34.9
    assert ag.unsaturated(g, full_scale=35.0).sum() == 99
    assert ag.unsaturated(g, full_scale=40.0).all()


def test_simulator_gain_terms_and_sidecar() -> None:
    """y = (I + diag(s) + M)·R(q)ᵀ·ω + S·R(q)ᵀ·f_body on a noise-free turning body; the drawn values
    are in the sidecar, and a sensor without gain errors has no gain keys."""
    zero = {k: 0.0 for k in ('quantization', 'noise_density', 'bias_instability', 'random_walk',
                             'rate_ramp', 'turn_on_bias', 'lsb')}
    q = ROTATIONS[6]
    cfg = SimulationConfig.from_dict({
        'sensor_count': 2, 'duration_s': 2.0, 'profile': {'type': 'static', 'rate_deg_per_s': [30, -50, 80]},
        'defaults': {'rate_hz': 50.0, 'rotation': q, 'gyro': zero},
        'sensors': [{'gyro': {'scale_factor_ppm': [5000, 8000, 3000], 'misalignment_deg': [0.2, 0.3, 0.4],
                              'g_sensitivity_deg_per_s_per_g': 0.05}}, {}]})
    sim = simulate_array(cfg)
    p = sim.params[0]
    assert np.all(p.scale_factor != 0) and np.all(np.diag(p.misalignment) == 0)
    assert np.all(p.misalignment[~np.eye(3, dtype=bool)] != 0) and np.all(p.g_sensitivity != 0)
    rot = rotation_matrix(q)
    m = len(sim.sensors[0])
    omega, force = sim.truth.gyro[:m], sim.truth.accel[:m]       # the truth grid is the sensors' grid
    want = omega @ (p.gain @ rot.T).T + force @ (p.g_sensitivity @ rot.T).T
    assert np.abs(sim.sensors[0].gyro - want).max() < 1e-12
    assert np.abs(sim.sensors[1].gyro - omega @ rot).max() < 1e-12
    d0, d1 = sensor_truth_to_dict(p), sensor_truth_to_dict(sim.params[1])
    assert np.allclose(d0['gyro']['misalignment_value'], p.misalignment)
    assert np.allclose(d0['gyro']['g_sensitivity_value'], p.g_sensitivity)
    assert np.allclose(d0['gyro_datasheet']['scale_factor_value_ppm'], p.scale_factor * 1e6)
    assert not any(k.startswith(('scale_factor', 'misalignment', 'g_sensitivity')) for k in d1['gyro'])
    assert SimulationConfig.from_dict(cfg.to_dict()).sensors[0].gyro.misalignment[1] == pytest.approx(
        math.radians(0.3))
