"""predict: the steady-state Riccati prediction of the virtual gyro against simulation and the engine."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from virtual_gyro.core.allan import bias_stability, oadev
from virtual_gyro.core.calibration import save_calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import build_model, calibration_from_simulation
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.predict import predict, steady_state
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

DEG_H = np.pi / 180 / 3600


@pytest.fixture(scope='module')
def four():
    cfg = SimulationConfig.from_dict({'duration_s': 300.0, 'sensor_count': 4})
    sim = simulate_array(cfg, seed=2)
    cal = calibration_from_simulation(sim)
    eng = FusionEngine(cal, FusionParams(rate_model='random_walk'))   # the model predict() defaults to
    return sim, cal, eng, fuse_all(eng, sim.sensors)


def test_predicted_allan_matches_simulation(four):
    """Predicted ADEV at 0.01, 0.1, 1 s and 1-s bias stability within 10 % of the simulated output.

    300 s at 100 Hz, pooled over 3 axes: the overlapping ADEV at τ = 1 s has ~450 EDF per axis
    (white noise), i.e. a relative std of ~3.3 % per axis, ~1.9 % pooled; the bias stability
    (300 windows × 3 axes) ~2.4 %. 10 % is ≥ 4σ. (Measured agreement: ≤ 2.5 %.)
    """
    sim, cal, eng, out = four
    err = out.omega - sim.truth.gyro[:len(out)]
    assert np.array_equal(out.stamp_ns, sim.truth.stamp_ns[:len(out)])
    pr = predict(cal, 0.1, tau=[0.01, 0.1, 1.0], duration_s=300.0)
    ms = np.array([1, 10, 100])
    simulated = np.mean([oadev(err[:, a], 0.01, ms)[1] for a in range(3)], axis=0)
    assert np.allclose(pr.adev.mean(axis=1), simulated, rtol=0.10), (pr.adev.mean(1), simulated)
    bs = bias_stability([err], 0.01, 1.0).mean()
    assert pr.bias_stability[1.0].mean() == pytest.approx(bs, rel=0.10)


def test_steady_state_equals_engine(four):
    """The DARE steady state is the P the engine converges to (its frozen fast-path P, entered
    within fast_path_tol of the fixed point, relative to √(P_ii P_jj) element by element)."""
    sim, cal, eng, out = four
    assert eng.periodic is not None and eng.periodic.p == 1
    m = build_model(cal, 0.1)
    Pm, Pp, K, H, R = steady_state(m, 0.01)
    scale = np.sqrt(np.outer(np.diag(Pp), np.diag(Pp)))
    assert (np.abs(Pp - eng.periodic.P_post[0]) / scale).max() < eng.params.fast_path_tol
    om = m.omega
    assert np.allclose(np.sqrt(np.diag(out.omega_cov[-1]) - eng.sigma_c ** 2), np.sqrt(np.diag(Pp[om, om])),
                       rtol=1e-6)


def test_more_sensors_and_bandwidth(four):
    """White part scales as 1/√N; lower ω noise: narrower bandwidth and longer lag."""
    _, cal, _, _ = four
    p4 = predict(cal, 0.1, 4, tau=[0.01])
    p16 = predict(cal, 0.1, 16, tau=[0.01])
    assert p16.adev_white[0].mean() == pytest.approx(p4.adev_white[0].mean() / 2, rel=0.01)
    slow, fast = predict(cal, 1e-3), predict(cal, 1e-2)
    assert slow.bandwidth_hz[0] < fast.bandwidth_hz[0] < 50.0
    assert slow.lag_s[0] > 5 * fast.lag_s[0]


def test_predict_cli(exe, tmp_path, four):
    _, cal, _, _ = four
    path = tmp_path / 'cal.yaml'
    save_calibration(cal, path)
    r = subprocess.run([exe('fuse_bag'), 'predict', '--calibration', str(path), '--sensors', '16',
                        '--omega-noise-density', '0.1'], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert 'virtual gyro of 16 sensors' in r.stdout
    line = [ln for ln in r.stdout.splitlines() if ln.startswith('bias stability (1 s')][0]
    # the default model: the jerk chain, its adaptive bandwidth at the bottom of its ladder (still)
    still = dict(rate_model='jerk', drive_density=FusionParams().drive_range()[0])
    expected = predict(cal, 0.1, 16, **still).bias_stability[1.0][0] / DEG_H
    assert f'{expected:.4g}' in line
    # "how many gyros do I need?": the smallest N whose predicted 1-s bias stability meets X
    r = subprocess.run([exe('fuse_bag'), 'predict', '--calibration', str(path), '--duration', '300',
                        '--target-deg-per-h', '8'], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    n = int(r.stdout.strip().splitlines()[-1].split(': ')[1].split()[0])
    q = FusionParams().omega_density()
    bs = [predict(cal, q, k, duration_s=300.0, **still).bias_stability[1.0].max() / DEG_H for k in (n - 1, n)]
    assert bs[1] <= 8.0 < bs[0]
    r = subprocess.run([exe('fuse_bag'), 'predict', '--calibration', str(path), '--sensors', '1'],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == 'fuse_bag: error: --sensors must be >= 2, got 1'


def test_predict_cli_on_the_calibration_record(exe, tmp_path):
    """A calibration of a static record measures its array mean: predict then defaults to that
    record's length and takes its measured drift (and says so, with the drift terms' expectation
    beside it); another record length, or another array size, is the expectation alone."""
    from virtual_gyro.tools.calibrate import calibrate

    sim = simulate_array(SimulationConfig.from_dict({'duration_s': 300.0, 'sensor_count': 4}), seed=6)
    cal = calibrate(sim.sensors).calibration
    path = tmp_path / 'cal.yaml'
    save_calibration(cal, path)

    def run(*extra):
        r = subprocess.run([exe('fuse_bag'), 'predict', '--calibration', str(path), *extra],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return r.stdout

    out = run()
    assert 'bias stability (1 s windows, 300 s record):' in out
    assert "the drift of the calibration's own record" in out
    p = FusionParams()
    kw = dict(mode=p.model_mode, fold_bias_instability=p.fold_bias_instability,
              use_white_correlation=p.use_white_correlation, rate_model=p.rate_model,
              drive_density=p.drive_range()[0], tau=[1.0])
    rec = predict(cal, p.omega_density(), duration_s=300.0, **kw)
    assert rec.drift_measured
    line = [ln for ln in out.splitlines() if ln.startswith('bias stability (1 s')][0]
    assert f'{rec.bias_stability[1.0][0] / DEG_H:.4g}' in line
    for extra in (('--duration', '3600'), ('--sensors', '8')):
        assert "own record" not in run(*extra)
    model = predict(cal, p.omega_density(), duration_s=300.0, record_drift=False, **kw)
    assert not model.drift_measured
    np.testing.assert_allclose(model.bias_stability[1.0], rec.bias_stability_model[1.0], rtol=1e-12)


def test_white_correlation_in_prediction(four):
    """N equal sensors with white correlation ρ: the fused white noise is σ²(1 + (N-1)ρ)/N."""
    _, cal, _, _ = four
    import copy
    c = copy.deepcopy(cal)
    rho = 0.3
    c.gyro_white_correlation = np.broadcast_to(np.full((4, 4), rho) + (1 - rho) * np.eye(4), (3, 4, 4)).copy()
    p0 = predict(cal, 1.0, tau=[0.01])
    p1 = predict(c, 1.0, tau=[0.01])
    ratio = p1.adev_white[0] / p0.adev_white[0]
    assert np.allclose(ratio, np.sqrt(1 + 3 * rho), rtol=0.01)


def test_prediction_acceleration_state(four):
    """rate_model 'acceleration': the same agreement with simulation (10 %, same statistics)."""
    sim, cal, _, _ = four
    p = FusionParams(rate_model='acceleration', omega_noise_density=1e-3, jerk_noise_density=1.0)
    out = fuse_all(FusionEngine(cal, p), sim.sensors)
    err = out.omega - sim.truth.gyro[:len(out)]
    pr = predict(cal, 1e-3, tau=[0.01, 0.1, 1.0], duration_s=300.0, rate_model='acceleration',
                 drive_density=p.jerk_noise_density)
    simulated = np.mean([oadev(err[:, a], 0.01, np.array([1, 10, 100]))[1] for a in range(3)], axis=0)
    assert np.allclose(pr.adev.mean(axis=1), simulated, rtol=0.10)
    assert np.all(np.abs(pr.lag_s) < 1e-6)      # an α state tracks a ramp without lag
    assert np.all(pr.bandwidth_hz < 50.0)
