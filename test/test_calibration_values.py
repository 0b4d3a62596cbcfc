"""Honest calibration values (issue 17): best estimates as the values, the 95 % bound beside them
with ``resolved``; the filter runs unresolved terms at their bound; ``predict`` uses the filter's
conservative gains and the sensors' best-estimate noise."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from virtual_gyro.core.allan import bias_stability
from virtual_gyro.core.calibration import (
    calibration_from_dict,
    calibration_to_dict,
    conservative_calibration,
    load_calibration,
    save_calibration,
)
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.noise_processes import flicker_rate_noise
from virtual_gyro.core.predict import predict
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.errors import UserError

#: the drift terms a 1-h Table-1 calibration leaves unresolved, and the bound over the best estimate
UNRESOLVED = ('random_walk', 'rate_ramp')
BOUND = 3.0


@pytest.fixture(scope='module')
def truth_cal():
    sim = simulate_array(SimulationConfig.from_dict({'duration_s': 5.0, 'sensor_count': 4}), seed=3)
    return calibration_from_simulation(sim)


def with_flags(cal, legacy: bool = False):
    """``cal`` as calibration_node writes it: N and B resolved (±5 %), K and R not ([0, 3×value]);
    ``legacy``: as written before ``resolved`` existed (an unresolved value was its bound)."""
    sensors = []
    for s in cal.sensors:
        g = s.gyro
        iv, res, kw = {}, {}, {}
        for t in ('noise_density', 'bias_instability', *UNRESOLVED):
            v = np.asarray(getattr(g, t), float)
            if t in UNRESOLVED:
                iv[t] = np.stack([np.zeros(3), BOUND * v], axis=1)
                res[t] = np.zeros(3, bool)
                if legacy:
                    kw[t] = BOUND * v
            else:
                iv[t] = np.stack([0.95 * v, 1.05 * v], axis=1)
                res[t] = np.ones(3, bool)
        sensors.append(replace(s, gyro=replace(g, interval_95=iv, resolved={} if legacy else res, **kw)))
    return replace(cal, sensors=sensors)


def test_resolved_round_trip_and_errors(truth_cal, tmp_path):
    cal = with_flags(truth_cal)
    path = tmp_path / 'cal.yaml'
    save_calibration(cal, path)
    back = load_calibration(path)
    for s, b in zip(cal.sensors, back.sensors, strict=True):
        for t in UNRESOLVED:
            assert b.gyro.upper_bound(t).all() and not b.gyro.upper_bound('noise_density').any()
            assert np.array_equal(b.gyro.resolved[t], s.gyro.resolved[t])
    doc = calibration_to_dict(cal)
    doc['sensors'][1]['gyro']['resolved']['rate_ramp'] = ['no', True, True]
    with pytest.raises(UserError, match=r'sensors\[1\]\.gyro\.resolved\.rate_ramp: expected 3 booleans'):
        calibration_from_dict(doc, 'cal.yaml')


def test_conservative_calibration_takes_the_bound(truth_cal):
    """Unresolved terms at the top of their interval, resolved ones and the N-only datasheet-style
    calibration untouched; a legacy document (values already the bounds) gives the same."""
    cal = with_flags(truth_cal)
    cons = conservative_calibration(cal)
    legacy = conservative_calibration(with_flags(truth_cal, legacy=True))
    for s, c, lg, t0 in zip(cal.sensors, cons.sensors, legacy.sensors, truth_cal.sensors, strict=True):
        for t in UNRESOLVED:
            assert np.allclose(getattr(c.gyro, t), BOUND * getattr(t0.gyro, t), rtol=1e-12)
            assert np.array_equal(getattr(c.gyro, t), getattr(lg.gyro, t))
            assert np.array_equal(getattr(s.gyro, t), getattr(t0.gyro, t))   # the input is not changed
        for t in ('noise_density', 'bias_instability'):
            assert np.array_equal(getattr(c.gyro, t), getattr(t0.gyro, t))
    assert conservative_calibration(truth_cal) is truth_cal     # no intervals: taken as given


def test_engine_runs_on_the_bound(truth_cal):
    """The filter built from best estimates + flags is the filter of the former bound-valued file."""
    p = FusionParams()
    new = FusionEngine(with_flags(truth_cal), p).model
    old = FusionEngine(with_flags(truth_cal, legacy=True), p).model
    assert np.array_equal(new.Qc, old.Qc) and np.array_equal(new.K_eff, old.K_eff)


def test_predict_uses_best_estimates_for_the_noise(truth_cal):
    """Prediction from best estimates + bounds: the filter's gains from the bounds barely matter
    (within 3 % of the prediction from the truth), where reading the bounds as the noise (the
    former values) inflates the 1-s bias stability over 1 h by > 30 %."""
    kw = dict(omega_noise_density=0.1, duration_s=3600.0, tau=[1.0])
    truth = predict(truth_cal, **kw).bias_stability[1.0].mean()
    ours = predict(with_flags(truth_cal), **kw).bias_stability[1.0].mean()
    bounds = predict(with_flags(truth_cal, legacy=True), **kw).bias_stability[1.0].mean()
    assert ours == pytest.approx(truth, rel=0.03)
    assert bounds > 1.3 * truth


def test_flicker_bias_stability_about_the_record_mean():
    """The flicker part of the bias stability over a record D is (B²/π)·ln(D/w), not the Allan floor
    (2 ln2/π)·B² (IEEE Std 952 PSD B²/(π f); Frullani's integral of sinc²).

    Statistics: 64 independent 1/f channels of 3600 s; the variance of one channel's 1-s window
    means about its record mean has a relative sd of ~0.35 (a log-spread spectrum: few effective
    degrees of freedom), so the mean of 64 has ~4.4 %; 12 % is ~2.7σ. The Allan floor is 5.9× lower.
    """
    n, dt, d, b = 64, 0.01, 3600.0, 1e-4
    x = flicker_rate_noise(int(d / dt), dt, np.full(n, b), np.random.default_rng(8))
    measured = float(np.mean(bias_stability([x], dt, 1.0) ** 2))
    expected = b**2 / math.pi * math.log(d / 1.0)
    assert measured == pytest.approx(expected, rel=0.12), (measured / expected)
    # the prediction for an array whose drift is only B: its bias stability is that of the flicker
    cal = with_flags(simulate_cal_b_only(b))
    pr = predict(cal, omega_noise_density=0.1, duration_s=d, tau=[1.0])
    bc2 = b**2 / cal.n          # equal weights on identical, independent sensors
    assert float(np.mean(pr.bias_stability[1.0] ** 2)) == pytest.approx(
        bc2 / math.pi * math.log(d) + float(np.mean(pr.adev_white[0] ** 2)), rel=0.02)


def simulate_cal_b_only(b: float):
    cfg = SimulationConfig.from_dict({'duration_s': 5.0, 'sensor_count': 4, 'defaults': {'gyro': {
        'bias_instability': b, 'random_walk': 0.0, 'rate_ramp': 0.0}}})
    return calibration_from_simulation(simulate_array(cfg, seed=1))


def test_array_level_fit_resolves_k():
    """16 identical Table-1 gyros, 1 h (at 10 Hz: K shows at τ ≥ 10 s, where the Allan statistics do
    not depend on the rate): no single gyro resolves K, the fit of their mean Allan variance does
    (16× the EDF), and the sensors take its best estimate (interval and resolved flag their own),
    except where a sensor's own measured curve does not follow the array's value: there the values
    move within the sensor's intervals until it does (:mod:`virtual_gyro.core.curve_match`).

    Statistics: one 1-h fit's K² has a relative sd of ~60 % (K and R trade off); the array's, over
    16 independent sensors, ~15 % on K² (~8 % on K): 30 % on K is > 3σ. Measured on this seed: 7 of
    48 channels keep the array's K; the rms of the written K is 0.83/1.01/0.88 of the truth."""
    from virtual_gyro.core.curve_match import CURVE_TOL, DECIMATION_MARGIN, curve_miss, t_max_of
    from virtual_gyro.tools.calibrate import calibrate

    cfg = SimulationConfig.from_dict({'sensor_count': 16, 'duration_s': 3600.0,
                                      'defaults': {'rate_hz': 10.0}})
    sim = simulate_array(cfg, seed=21)
    run = calibrate(sim.sensors)
    cal = run.calibration
    k_true = sim.params[0].config.gyro.random_walk
    rec = cal.extra['array_fit']['random_walk']
    assert all(len(s) == 16 for s in rec['sensors']), [len(s) for s in rec['sensors']]
    np.testing.assert_allclose(rec['value'], k_true, rtol=0.30)
    kept = 0
    for s, r in zip(cal.sensors, run.sensors, strict=True):
        assert not s.gyro.resolved['random_walk'].any()            # one sensor alone does not resolve it
        assert np.all(s.gyro.interval_95['random_walk'][:, 0] == 0)
        for a, fit in enumerate(r.gyro_fits):
            if s.gyro.random_walk[a] == rec['value'][a]:
                kept += 1
                continue
            # moved: with the array's K (the other terms as the fit's) its curve misses the band
            v = fit.value.copy()
            v[3] = rec['value'][a]
            assert curve_miss(fit, v, t_max_of(fit, r.gyro_ac.seg_n)) > CURVE_TOL - DECIMATION_MARGIN
    assert kept >= 1, kept
    # the moved values follow each sensor's own measured curve, which is unbiased: their rms over
    # the 16 sensors estimates K as the array's fit does (the same ~8 % sd on K)
    rms = np.sqrt(np.mean([s.gyro.random_walk ** 2 for s in cal.sensors], axis=0))
    np.testing.assert_allclose(rms, k_true, rtol=0.30)


def test_predict_from_a_1h_calibration_matches_fusion():
    """Issue 17's bar: ``fuse_bag predict`` (default parameters) from a 1-h calibration of 4 Table-1
    gyros within 15 % of the 1-s bias stability the fusion then achieves on the same recording.

    On its own record the prediction takes the drift the record had (the calibration measures the
    array mean's: core.array_mean). The drift terms give only its expectation over records: the 4
    ramps' signs and random walks move the achieved figure by ~10 % between records, and that
    expectation missed it by up to +24 % on seeds 0-9 of bench/calibration.py values (+61 % before
    the values were best estimates). With the record's drift: -3.0 to +1.9 % over the 20 arrays of
    those seeds (4 and 16 gyros), sd ~1.3 %: the filter's fused output against the array mean's.
    So 6 % (> 4 sd) is checked as well as the bar."""
    from virtual_gyro.core.offline import fuse_all
    from virtual_gyro.tools.calibrate import calibrate

    sim = simulate_array(SimulationConfig.from_dict({'sensor_count': 4, 'duration_s': 3600.0}), seed=3)
    cal = calibrate(sim.sensors).calibration
    p = FusionParams()
    out = fuse_all(FusionEngine(cal, p), sim.sensors)
    assert np.array_equal(out.stamp_ns, sim.truth.stamp_ns[:len(out)])
    achieved = bias_stability([out.omega - sim.truth.gyro[:len(out)]], 0.01, 1.0).mean()
    pr = predict(cal, p.omega_density(), duration_s=3600.0, tau=[1.0], mode=p.model_mode,
                 fold_bias_instability=p.fold_bias_instability, use_white_correlation=p.use_white_correlation,
                 rate_model=p.rate_model, drive_density=p.drive_range()[0])
    assert pr.drift_measured
    ratio = float(pr.bias_stability[1.0].mean() / achieved)
    assert abs(ratio - 1) <= 0.15, f'predicted/achieved = {ratio:.3f}'
    assert abs(ratio - 1) <= 0.06, f'predicted/achieved = {ratio:.3f}'
