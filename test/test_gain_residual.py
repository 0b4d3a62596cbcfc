"""The residual gain error in motion as measurement noise, R_i + diag(Σ_g,i)·|ω|² (core/gain_residual.py),
and the fault screening's motion allowance derived from it (issue 16).

The simulated array: 8 gyros in motion of ~340 °/s rms; 4 of them 5× noisier (white) than the
others, and every calibrated gain off the truth by δ_i, elements ~ N(0, s²), s = 0.5 %, less their
array mean (the part the gain convention cannot see), with ``gain_residual`` = s. The fused error
is Σ_i w_i δ_i ω: zero for equal weights, and with the white weights (25:1, nearly the 4 quiet gyros
alone) about s|ω|·√(1/4 − 1/8) ≈ 0.6 °/s per axis (measured 0.77). With the motion term the weights
go nearly equal where s|ω| dominates the white noise (0.1-0.5 °/s per sample), and what is left is
that noise and the filter's lag (measured 0.17 °/s; the plain mean 0.13). The bar, half, has a
margin of over 2× on both sides. Without the term (the engine ignoring ``gain_residual``) the two
runs are the same: the test fails.
"""

from __future__ import annotations

import copy
import math

import numpy as np
from test_array_gains import MEMS_GYRO, MOTION, RATE, ROTATIONS
from test_engine_gains import _rms_error

from virtual_gyro.core.calibration import calibration_from_dict, calibration_to_dict
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.gain_residual import gain_noise, scale_factor_tolerance
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.quaternion import rotation_matrix
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

SPREAD = 0.005


def _sim():
    quiet, loud = 0.0125, 0.0625          # °/s/√Hz: 0.1 and 0.5 °/s per sample at 62.5 Hz
    cfg = SimulationConfig.from_dict({
        'sensor_count': 8, 'duration_s': 60.0, 'seed': 21,
        'profile': {'type': 'dynamic', 'components': MOTION},
        'defaults': {'rate_hz': RATE,
                     'gyro': {**MEMS_GYRO, 'scale_factor_percent': 1.0, 'misalignment_deg': 0.3}},
        'sensors': [{'rotation': q, 'gyro': {'noise_density_deg_per_s_per_sqrt_hz': quiet if i % 2 else loud}}
                    for i, q in enumerate(ROTATIONS)]})
    return simulate_array(cfg)


def _off_gains(sim, kappa: bool):
    """The simulation's calibration with every gain off the truth by δ_i (elements ~ N(0, s²),
    s = SPREAD, minus their body-frame mean: Σ R_i δ_i R_iᵀ = 0, a misfit only relative to the
    array, as the gain convention leaves it), and κ = s."""
    cal = calibration_from_simulation(sim)
    rot = np.array([rotation_matrix(s.rotation) for s in cal.sensors])
    d = SPREAD * np.random.default_rng(3).standard_normal((8, 3, 3))
    d -= rot.transpose(0, 2, 1) @ np.mean(rot @ d @ rot.transpose(0, 2, 1), axis=0) @ rot
    for s, p, di in zip(cal.sensors, sim.params, d, strict=True):
        s.gain = np.asarray(p.gain, float) + di
        s.gain_residual = np.full(3, SPREAD) if kappa else None
    return cal


def test_motion_term_weights_the_array_evenly() -> None:
    sim = _sim()
    white, rate_noise = _rms_error(_off_gains(sim, False), sim), _rms_error(_off_gains(sim, True), sim)
    assert rate_noise < 0.5 * white, (f'rms error {math.degrees(rate_noise):.3f} °/s with the term, '
                                      f'{math.degrees(white):.3f} °/s without')


def test_gain_noise_and_the_document() -> None:
    sim = _sim()
    cal = _off_gains(sim, True)
    half = np.zeros((3, 3)) + 1.959964e-3       # a 95 % half-width of 1.96e-3: σ_G = 1e-3 per element
    cal.sensors[2].gain_interval_95 = np.stack([cal.sensors[2].gain - half, cal.sensors[2].gain + half], -1)
    sg = gain_noise(cal)
    assert np.allclose(sg[0], SPREAD ** 2) and np.allclose(sg[2], SPREAD ** 2 + 3e-6)
    back = calibration_from_dict(calibration_to_dict(cal))
    assert np.allclose(back.sensors[5].gain_residual, SPREAD)
    assert gain_noise(calibration_from_simulation(sim)) is None          # no gain_residual: no term


def test_fault_allowance_from_the_residual() -> None:
    """s_f = √((1 + 1/(n − 1))·max Σ_g) with a gain_residual; the fixed tolerance without one."""
    sim = _sim()
    with_kappa = FusionEngine(_off_gains(sim, True), FusionParams())
    want = math.sqrt(8 / 7) * SPREAD
    assert with_kappa.faults.cfg.scale_factor_tolerance == scale_factor_tolerance(gain_noise(with_kappa.cal))
    assert abs(with_kappa.faults.cfg.scale_factor_tolerance - want) < 1e-12
    plain = FusionEngine(copy.deepcopy(calibration_from_simulation(sim)), FusionParams())
    assert plain.faults.cfg.scale_factor_tolerance == FusionParams().fault_scale_factor_tolerance
