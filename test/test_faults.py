"""Fault detection and isolation (issue 6), on simulations with injected faults (core/faults.py).

One 4-gyro 400 Hz static array of 40 s; sensor 2 faulty from 10 s to 25 s. The detection bounds
are the documented ones; each statistical margin is argued next to its assertion.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.faults import FAULT_KINDS, inject_fault
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

T0, T1, FAULTY, RATE = 10.0, 25.0, 2, 400.0


def truth_at(sim, stamps):
    t = sim.truth.stamp_ns.astype(float)
    return np.stack([np.interp(stamps.astype(float), t, sim.truth.gyro[:, a]) for a in range(3)], axis=1)


@pytest.fixture(scope='module')
def array4():
    cfg = SimulationConfig.from_dict({'duration_s': 40.0}, sensor_count=4, rate_hz=RATE)
    sim = simulate_array(cfg, seed=21)
    cal = calibration_from_simulation(sim)
    eng = FusionEngine(cal, FusionParams())
    clean = fuse_all(eng, sim.sensors)
    return sim, cal, eng, clean


def head(series, seconds):
    k = int(seconds * RATE)
    return [replace(s, stamp_ns=s.stamp_ns[:k], gyro=s.gyro[:k], accel=s.accel[:k]) for s in series]


def faulty(sim, cal, kind, sensor=FAULTY):
    s = sim.sensors[sensor]
    sig = float(cal.sensors[sensor].gyro.noise_density[0] * np.sqrt(RATE))
    ser = list(sim.sensors)
    ser[sensor] = replace(s, gyro=inject_fault(s.gyro, s.stamp_ns, kind, T0, T1, sig, rate_hz=RATE))
    onset = int(s.stamp_ns[int(round(T0 * RATE))])
    return ser, onset, sig


def test_clean_data_no_false_alarm(array4):
    """No exclusion and no rejected sample on 4 × 16 000 clean samples.

    Each test fires with p = 1e-9 per sample (χ²₃ tail; ≤ 4 tests per sample): expected false
    alarms ≤ 4 · 64 000 · 1e-9 ≈ 3e-4, so P(any) < 1e-3 (Poisson). The bench measures ≥ 1 h.
    """
    sim, cal, eng, clean = array4
    h = eng.health()
    assert all(s['fault'] == 'ok' and s['exclusions'] == 0 and s['rejected_samples'] == 0
               for s in h['sensors'])
    assert h['filter']['fault_isolation'] and h['filter']['unisolated_fault'] == ''
    # and the detector changes nothing on clean data: identical to the engine without it
    off = fuse_all(FusionEngine(cal, FusionParams(fault_detection=False)), sim.sensors)
    assert np.array_equal(off.omega, clean.omega) and np.array_equal(off.omega_cov, clean.omega_cov)


# delay bounds in samples of the faulty sensor (core/faults.py): spike 0 (the sample itself);
# burst: the 3rd spike (every 10 samples) = 20; step of 1.5σ: ≤ W = 100 (at W samples the
# window mean is 1.5σ / (σ·√(4/3)/√W) = 13 σ_w, against a threshold of √χ²₃(1e-9) = 6.7 σ_w: the
# margin is > 6 σ_w of the window mean's own noise); ramp reaching 3σ in 10 s: the window mean
# crosses 6.7 σ_w ≈ 0.77σ at ≈ 2.6 s ≈ 1030 samples; ≤ 2000 leaves a 2× margin; stuck: exactly
# fault_stuck_samples − 1 (10 identical readings); saturation and NaN: exactly 5 − 1.
BOUNDS = {'spike': (0, 'spike rejected'), 'spike_burst': (20, 'excluded (spikes)'),
          'bias_step': (100, 'excluded (bias)'), 'bias_ramp': (2000, 'excluded (bias)'),
          'stuck': (9, 'excluded (stuck)'), 'saturation': (4, 'excluded (saturated)'),
          'nan': (4, 'excluded (nonfinite)')}


@pytest.mark.parametrize('kind', FAULT_KINDS)
def test_fault_detected_isolated_readmitted(array4, kind):
    sim, cal, eng0, clean = array4
    ser, onset, sig = faulty(sim, cal, kind)
    params = FusionParams(gyro_range_rad_s=0.5) if kind == 'saturation' else FusionParams()
    eng = FusionEngine(cal, params)
    out = fuse_all(eng, ser)
    assert np.isfinite(out.omega).all() and np.isfinite(out.omega_cov).all()
    assert len(out) == len(clean)       # the output never stops
    ev = [(t, i, w) for t, i, w in eng.faults.events if t >= onset]
    assert ev and all(i == FAULTY for _, i, _ in ev), ev          # isolated: only the faulty one
    bound, what = BOUNDS[kind]
    excl = [t for t, _, w in ev if w == what]
    assert excl, ev
    delay = round((excl[0] - onset) * 1e-9 * RATE)
    assert delay <= bound, (kind, delay)
    if kind in ('stuck', 'saturation', 'nan'):
        assert delay == bound
    h = eng.health()['sensors'][FAULTY]
    if kind == 'spike':   # isolated spikes: each sample rejected, the sensor stays in
        assert h['exclusions'] == 0 and h['rejected_samples'] == int(T1 - T0)
    else:
        assert h['exclusions'] == 1
    # taken back after the fault (hysteresis: 200 consistent samples), before the end (15 s later)
    assert h['fault'] == 'ok'
    assert eng.health()['filter']['excluded_sensors'] == []
    # the fused error during the fault stays at the 3-sensor level: rms ≤ 1.15·√(4/3)·(fault-free).
    # The rms over 6000 epochs × 3 axes of a filter with a few-sample correlation time has a
    # relative sampling error of ~2 %; 15 % is > 5σ. The plain mean's offset: see below.
    inside = (out.stamp_ns >= onset) & (out.stamp_ns < onset + int((T1 - T0) * 1e9))
    err = out.omega[inside] - truth_at(sim, out.stamp_ns[inside])
    err0 = clean.omega[inside] - truth_at(sim, clean.stamp_ns[inside])
    rms = np.sqrt(np.mean(err ** 2))
    rms0 = np.sqrt(np.mean(err0 ** 2))
    assert rms <= 1.15 * np.sqrt(4 / 3) * rms0, (kind, rms, rms0)
    # plain mean of the 4 readings: corrupted by the fault (the offset of a 1.5σ step is
    # 1.5σ/4 ≈ 0.37σ; the fused mean error's own noise is σ/2/√(6000/few) < 0.02σ)
    z = np.mean([(s.gyro - eng.gyro_bias[i]) @ eng.model.rot[i].T for i, s in enumerate(ser)], axis=0)
    zin = z[inside[:len(z)]]
    off_fused = np.abs(np.mean(err, axis=0)).max()
    if kind in ('bias_step', 'bias_ramp', 'saturation', 'spike_burst'):
        off_mean = np.abs(np.mean(zin - truth_at(sim, out.stamp_ns[inside]), axis=0)).max()
        assert off_mean > 5 * off_fused and off_mean > 0.2 * sig, (kind, off_mean, off_fused)
    if kind == 'nan':
        assert not np.isfinite(zin).all()
    assert off_fused < 0.1 * sig


def test_chunked_equals_one_call_with_a_fault(array4):
    """Offline (one call) and live (here in 250-sample chunks) take the same decisions."""
    sim, cal, _, _ = array4
    ser, onset, _ = faulty(sim, cal, 'bias_step')
    ser = head(ser, 12.0)      # the exclusion is ~64 samples after 10 s
    e1 = FusionEngine(cal, FusionParams())
    whole = fuse_all(e1, ser)
    e2 = FusionEngine(cal, FusionParams())
    parts = []
    for a in range(0, len(ser[0]), 250):
        parts.append(fuse_all(e2, [replace(s, stamp_ns=s.stamp_ns[a:a + 250], gyro=s.gyro[a:a + 250],
                                           accel=s.accel[a:a + 250]) for s in ser]))
    chunked = EstimateBatch.concat(parts)
    assert e1.faults.events == e2.faults.events
    assert np.abs(whole.omega - chunked.omega).max() < 1e-9


def test_fast_path_exact_with_a_fault(array4):
    """An exclusion changes the measurement pattern; the fast path stays exact to rounding."""
    sim, cal, _, _ = array4
    ser, _, _ = faulty(sim, cal, 'stuck')
    ser = head(ser, 11.0)
    o = [fuse_all(FusionEngine(cal, FusionParams(fast_path=f)), ser) for f in (True, False)]
    assert np.abs(o[0].omega - o[1].omega).max() < 1e-9


def test_two_sensors_detect_but_do_not_isolate():
    """2 gyros, 1.5σ step in one: both 'suspect', neither excluded; the covariance is inflated so
    that |error| > 3σ stays rare (≤ 1 %; Gaussian: 0.27 %)."""
    cfg = SimulationConfig.from_dict({'duration_s': 30.0}, sensor_count=2, rate_hz=RATE)
    sim = simulate_array(cfg, seed=5)
    cal = calibration_from_simulation(sim)
    ser, onset, sig = faulty(sim, cal, 'bias_step', sensor=1)
    eng = FusionEngine(cal, FusionParams())
    mid = [replace(s, stamp_ns=s.stamp_ns[:int(20 * RATE)], gyro=s.gyro[:int(20 * RATE)],
                   accel=s.accel[:int(20 * RATE)]) for s in ser]
    out = fuse_all(eng, mid)
    h = eng.health()
    assert h['filter']['fault_isolation'] is False
    assert h['filter']['unisolated_fault'] == 'bias'
    assert {s['fault'] for s in h['sensors']} == {'suspect'}
    assert h['filter']['excluded_sensors'] == []
    inside = out.stamp_ns >= onset + int(1e9)
    err = out.omega[inside] - truth_at(sim, out.stamp_ns[inside])
    sd = np.sqrt(np.einsum('kaa->ka', out.omega_cov[inside]))
    assert np.mean(np.abs(err) > 3 * sd) < 0.01
    # the flag clears after the fault (consistent again with hysteresis)
    rest = [replace(s, stamp_ns=s.stamp_ns[int(20 * RATE):], gyro=s.gyro[int(20 * RATE):],
                    accel=s.accel[int(20 * RATE):]) for s in ser]
    fuse_all(eng, rest)
    assert eng.health()['filter']['unisolated_fault'] == ''


def test_threshold_is_the_chi2_tail():
    cfg = SimulationConfig.from_dict({'duration_s': 1.0}, sensor_count=3)
    cal = calibration_from_simulation(simulate_array(cfg, seed=1))
    eng = FusionEngine(cal, FusionParams(fault_false_alarm_probability=1e-6))
    assert eng.faults.thr == pytest.approx(chi2.isf(1e-6, 3))


@pytest.mark.parametrize('epochs_per_call', [1, 3])
def test_epoch_by_epoch_equals_one_call(array4, epochs_per_call):
    """The live node's calls (one or a few epochs each: the detector's vectorized one-sample-per-
    sensor path, epoch by epoch) take the same decisions and give the same numbers as one offline
    call (the general path)."""
    from virtual_gyro.core.offline import merge_samples
    sim, cal, _, _ = array4
    ser, _, _ = faulty(sim, cal, 'spike_burst')
    ser = head(ser, 11.0)
    e1 = FusionEngine(cal, FusionParams())
    whole = fuse_all(e1, ser)
    e2 = FusionEngine(cal, FusionParams())
    s, st, g, a, body = merge_samples(e2, ser)
    c = 4 * epochs_per_call
    outs = [e2.process(s[k:k + c], st[k:k + c], g[k:k + c], a[k:k + c], int(body[min(k + c, len(s)) - 1]))
            for k in range(0, len(s), c)]
    assert e1.faults.events and e1.faults.events == e2.faults.events
    assert np.abs(whole.omega - EstimateBatch.concat(outs).omega).max() < 1e-9


def _moving_array(seconds=20.0, seed=31):
    """4 gyros at 400 Hz turning (30 °/s at 0.5 Hz and 60 °/s at 0.2 Hz on x/z, 45 °/s at 0.3 Hz on y)."""
    cfg = SimulationConfig.from_dict({
        'duration_s': seconds,
        'profile': {'type': 'dynamic', 'components': [
            {'axis': 'x', 'amplitude_deg_per_s': 30, 'frequency_hz': 0.5, 'phase_deg': 0},
            {'axis': 'y', 'amplitude_deg_per_s': 45, 'frequency_hz': 0.3, 'phase_deg': 40},
            {'axis': 'z', 'amplitude_deg_per_s': 60, 'frequency_hz': 0.2, 'phase_deg': 80}]}},
        sensor_count=4, rate_hz=RATE)
    sim = simulate_array(cfg, seed=seed)
    return sim, calibration_from_simulation(sim)


def _imperfect(sim):
    """Sensor 1 with a 1% scale-factor error, sensor 3 read 1 ms late (a lag mismatch)."""
    ser = list(sim.sensors)
    ser[1] = replace(ser[1], gyro=ser[1].gyro * 1.01)
    s3 = ser[3]
    t = s3.stamp_ns.astype(float)
    late = np.stack([np.interp(t - 1e6, t, s3.gyro[:, a]) for a in range(3)], axis=1)
    ser[3] = replace(s3, gyro=late)
    return ser


def test_motion_with_scale_factor_and_lag_differences_is_not_a_fault():
    """Real arrays differ in scale factor and lag; in motion that is a residual of |ω|·1% and
    |α|·1 ms, i.e. up to ≈ 18σ and 1.5σ of a sample here. The default allowances (2%, 2 ms: twice
    these errors) keep the screening quiet; without them the same data raises false alarms."""
    sim, cal = _moving_array()
    ser = _imperfect(sim)
    eng = FusionEngine(cal, FusionParams())
    fuse_all(eng, ser)
    assert eng.faults.events == []
    bare = FusionEngine(cal, FusionParams(fault_scale_factor_tolerance=0.0, fault_timing_tolerance_s=0.0))
    fuse_all(bare, ser)
    assert any('excluded' in what or 'rejected' in what for _, _, what in bare.faults.events)


def test_bias_step_in_motion_is_still_detected():
    """The allowance scales with the motion and does not blind the test: a 0.2 rad/s step on one
    gyro while turning at up to ≈ 1.4 rad/s. Window allowance ≈ 2%·|ω| + 2 ms·|α| ≲ 0.03 rad/s,
    threshold ≈ 6.7 × that = 0.2 at the very worst; the step is excluded within W = 100 samples
    (about 5 samples at the typical |ω| ≈ 0.6 rad/s)."""
    sim, cal = _moving_array()
    ser = _imperfect(sim)
    s = ser[2]
    t = (s.stamp_ns - s.stamp_ns[0]) * 1e-9
    g = s.gyro.copy()
    g[t >= 8.0, 1] += 0.2
    ser[2] = replace(s, gyro=g)
    eng = FusionEngine(cal, FusionParams())
    out = fuse_all(eng, ser)
    onset = int(s.stamp_ns[np.searchsorted(t, 8.0)])
    ev = [(st, i, w) for st, i, w in eng.faults.events if 'excluded' in w]
    assert ev and ev[0][1] == 2 and ev[0][0] >= onset
    assert (ev[0][0] - onset) * 1e-9 * RATE <= 100
    # while it is out, the fused error stays at the 3-sensor level (far below the step)
    late = out.stamp_ns > onset + int(2e9)
    err = out.omega[late] - truth_at(sim, out.stamp_ns[late])
    assert np.abs(err[:, 1]).max() < 0.02


def test_quiet_epochs_take_the_full_paths_decisions(monkeypatch):
    """The live node's steady state (one epoch of every sensor, nothing to decide) skips the event
    bookkeeping; in motion, with imperfect sensors, a spike burst and a bias step, it gives the
    same events and bit-identical estimates as the full one-epoch path, and it is the common case."""
    from virtual_gyro.core.faults import FaultDetector
    from virtual_gyro.core.offline import merge_samples
    sim, cal = _moving_array(seconds=12.0)
    ser = _imperfect(sim)
    s2 = ser[2]
    t = (s2.stamp_ns - s2.stamp_ns[0]) * 1e-9
    g = inject_fault(s2.gyro, s2.stamp_ns, 'spike_burst', 3.0, 4.0, 0.01, rate_hz=RATE)
    g[t >= 8.0, 1] += 0.2
    ser[2] = replace(s2, gyro=g)
    runs = []
    for quiet in (True, False):
        if not quiet:
            monkeypatch.setattr(FaultDetector, '_quiet_epoch', lambda *_a: False)
        # the simulation's offsets are calibrated exactly: a turn-on bias prior of 1 µrad/s lets
        # the baselines converge at the first sample (with the default 3 °/s prior the first
        # 10·W samples of each sensor take the full path while they learn the offsets)
        eng = FusionEngine(cal, FusionParams(initial_bias_stddev=1e-6))
        s, st, gg, a, body = merge_samples(eng, ser)
        outs = [eng.process(s[k:k + 4], st[k:k + 4], gg[k:k + 4], a[k:k + 4], int(body[k + 3]))
                for k in range(0, len(s), 4)]
        runs.append((EstimateBatch.concat(outs), list(eng.faults.events), eng.faults.quiet_epochs))
    (o1, ev1, q1), (o2, ev2, q2) = runs
    assert ev1 and ev1 == ev2
    whats = [w for _, _, w in ev1]
    assert 'spike rejected' in whats and 'readmitted' in whats, whats
    assert sum('excluded' in w for w in whats) >= 2, whats     # the burst, then the step
    assert np.array_equal(o1.omega, o2.omega) and np.array_equal(o1.omega_cov, o2.omega_cov)
    assert q2 == 0 and q1 > 0.5 * len(outs), (q1, len(outs))


def test_quantization_enters_the_per_sample_noise():
    """R (and the detector's residual covariance) holds the per-sample variance N²·f + 2Q²·f²
    (white_noise_density): a sensor dominated by quantization is weighted by what it really shows.
    Measured per-sample variance of a static sensor with only N and Q: 16 000 samples, so the
    relative standard error of a variance is √(2/16 000) ≈ 1.1%; 5% is > 4 standard errors."""
    from virtual_gyro.core.model import build_model
    cfg = SimulationConfig.from_dict({
        'duration_s': 40.0, 'defaults': {'gyro': {
            'quantization_arcsec': 20.0, 'noise_density_deg_per_sqrt_h': 0.36,
            'bias_instability_deg_per_h': 0, 'random_walk_deg_per_h_per_sqrt_h': 0,
            'rate_ramp_deg_per_h2': 0}}}, sensor_count=3, rate_hz=RATE)
    sim = simulate_array(cfg, seed=4)
    cal = calibration_from_simulation(sim)
    model = build_model(cal, 0.1)
    for i, s in enumerate(sim.sensors):
        measured = np.var(s.gyro, axis=0)      # static: the truth is 0, the turn-on bias is the mean
        expected = np.diag(model.R[i])
        assert np.all(np.abs(measured / expected - 1) < 0.05), (measured, expected)
        n_only = cal.sensors[i].gyro.noise_density ** 2 * RATE
        assert np.all(expected > 1.5 * n_only)      # Q matters here: the test can tell


@pytest.mark.parametrize('alpha', [1.0 / 24000, 1.0 / 6000, 0.01, 0.5])
def test_fixed_exponential_mean_equals_the_recursion(alpha):
    """The detector's baseline over a block (closed form in runs) equals the plain recursion
    y_k = (1 − α) y_{k−1} + α x_k to 1e-12 of the data's scale, for slow and fast means."""
    from virtual_gyro.core.faults import _ewma_fixed
    rng = np.random.default_rng(5)
    x = rng.normal(0.3, 1.0, (20000, 3))
    y0 = np.array([1.0, -2.0, 0.5])
    ref = np.empty_like(x)
    y = y0.copy()
    for k in range(x.shape[0]):
        y = (1.0 - alpha) * y + alpha * x[k]
        ref[k] = y
    assert np.abs(_ewma_fixed(x, alpha, y0) - ref).max() < 1e-12
