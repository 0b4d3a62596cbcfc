"""Issue 17: the calibrations users really write (white noise only, biases 0 or of another day) and
a calibration that does not fit (core/calibration_defaults.py, core/faults, core/consistency.py).

Simulations of 8 (or 4) gyros at 100 Hz with the Table-1 noise terms (N 0.36 °/√h, B 7.5 °/h,
K 27 °/h/√h, R 34 °/h²); turn-on biases drawn at 3 °/s (1σ) per axis where said.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from virtual_gyro.core.calibration import Calibration, NoiseTerms
from virtual_gyro.core.calibration_defaults import DEFAULT_TURN_ON_BIAS_STDDEV, turn_on_bias_stddev
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.faults import EXCLUDED
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation, white_noise_density
from virtual_gyro.core.offline import fuse_all, merge_samples
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.core.units import to_si
from virtual_gyro.tools.fusion_report import table_basis

RATE = 100.0
TURN_ON = 3.0 * 3600.0      # °/h: 3 °/s


def simulate(n: int, seconds: float, seed: int, turn_on_deg_h: float = TURN_ON, drift_factor: float = 1.0):
    cfg = SimulationConfig.from_dict({'duration_s': seconds, 'defaults': {'gyro': {
        'turn_on_bias_deg_per_h': turn_on_deg_h,
        'random_walk_deg_per_h_per_sqrt_h': 27.0 * drift_factor}}}, sensor_count=n, rate_hz=RATE)
    return simulate_array(cfg, seed=seed)


def white_only(cal: Calibration) -> Calibration:
    """The per-sample white noise only (a quick still test: std/√rate), biases 0, nothing else."""
    return replace(cal, sensors=[replace(s, gyro=NoiseTerms(noise_density=white_noise_density(
        s.gyro.noise_density, s.gyro.quantization, s.rate_hz))) for s in cal.sensors])


def window_noise(y: np.ndarray, w: int) -> float:
    """Per-sample std about each w-sample window's mean, mean over the axes."""
    m = y.shape[0] // w
    blk = y[:m * w].reshape(m, w, 3)
    return float(np.sqrt(np.mean((blk - blk.mean(axis=1, keepdims=True)) ** 2, axis=(0, 1))).mean())


def exclusions(eng: FusionEngine) -> int:
    return sum(s.exclusions + s.rejected_samples for s in eng.health_record().sensors)


@pytest.fixture(scope='module')
def biased8():
    sim = simulate(8, 40.0, seed=5)
    return sim, calibration_from_simulation(sim)


def test_white_only_calibration_is_no_worse_than_the_plain_mean(biased8):
    """With turn-on biases of 3 °/s (1σ) and only N in the calibration, nothing is excluded or
    rejected and the fused noise is within 5 % of the plain mean's (per sample and of 1-s means,
    about 10-s means after the first 10 s). On main the screening rejected the first samples as
    spikes and excluded sensors. The bar's 5 % is far above the estimates' own scatter (σ of a std
    over 3000 samples × 3 axes: 0.8 %)."""
    sim, cal = biased8
    eng = FusionEngine(white_only(cal), FusionParams())
    out = fuse_all(eng, sim.sensors)
    assert exclusions(eng) == 0, eng.faults.events[:3]
    assert any('no drift terms' in w for w in eng.warnings)
    k = int(10 * RATE)
    plain = np.mean([s.gyro for s in sim.sensors], axis=0)[k:]
    fused = out.omega[k:]
    assert window_noise(fused, 1000) <= 1.05 * window_noise(plain, 1000)
    def one_s(y):
        return y[:y.shape[0] // 100 * 100].reshape(-1, 100, 3).mean(axis=1)
    assert window_noise(one_s(fused), 10) <= 1.05 * window_noise(one_s(plain), 10)


def test_zeroed_biases_are_learned_within_seconds(biased8):
    """A correct calibration whose biases were set to 0 (another power-up): no exclusion, and after
    10 s the fused error is within 2 % of the run with the right biases (the two runs share the
    noise: the difference is the bias estimates' transient only)."""
    sim, cal = biased8
    zeroed = replace(cal, sensors=[replace(s, gyro=replace(s.gyro, bias=np.zeros(3))) for s in cal.sensors])
    runs = {}
    for name, c in (('right', cal), ('zeroed', zeroed)):
        eng = FusionEngine(c, FusionParams())
        out = fuse_all(eng, sim.sensors)
        assert exclusions(eng) == 0, (name, eng.faults.events[:3])
        runs[name] = out
    k = int(10 * RATE)
    t = sim.truth.stamp_ns.astype(float)
    truth = np.stack([np.interp(runs['right'].stamp_ns.astype(float), t, sim.truth.gyro[:, a])
                      for a in range(3)], axis=1)
    # the common mode c of the turn-on biases is unobservable: compare the noise about 10-s means
    e_right = window_noise(runs['right'].omega[k:] - truth[k:], 1000)
    e_zero = window_noise(runs['zeroed'].omega[k:] - truth[k:], 1000)
    assert abs(e_zero / e_right - 1.0) < 0.02, (e_zero, e_right)


def test_the_prior_comes_from_the_calibration_and_is_given_in_deg_per_s(biased8):
    _sim, cal = biased8
    assert np.all(turn_on_bias_stddev(white_only(cal)) == DEFAULT_TURN_ON_BIAS_STDDEV)
    spread = turn_on_bias_stddev(cal)          # the calibrated biases' spread over the array (3 °/s drawn)
    assert np.all((spread > to_si(2.0, 'deg_per_s')) & (spread < to_si(4.0, 'deg_per_s')))
    p = FusionParams.from_dict({'initial_bias_stddev_deg_per_s': 1.5})
    assert p.initial_bias_stddev == pytest.approx(float(to_si(1.5, 'deg_per_s')))
    assert np.all(turn_on_bias_stddev(cal, p.initial_bias_stddev) == p.initial_bias_stddev)


def _drift_run(drift_factor: float, seed: int, seconds: float = 15.0):
    """Drift (K) drift_factor× the calibrated, fed epoch by epoch; the time of the first misfit line."""
    sim = simulate(4, seconds, seed, turn_on_deg_h=0.0, drift_factor=drift_factor)
    cal = calibration_from_simulation(sim)
    cal = replace(cal, sensors=[replace(s, gyro=replace(s.gyro, random_walk=s.gyro.random_walk
                                                        / drift_factor)) for s in cal.sensors])
    eng = FusionEngine(cal, FusionParams())
    s, st, g, a, body = merge_samples(eng, sim.sensors)
    when = None
    for k in range(0, len(s), 4):
        eng.process(s[k:k + 4], st[k:k + 4], g[k:k + 4], a[k:k + 4], int(body[k + 3]))
        if when is None and eng.consistency.warned:
            when = (body[k] - body[0]) * 1e-9
    return eng, when


@pytest.mark.parametrize('seed', [1, 3])
def test_drift_larger_than_calibrated_is_said_once_within_10_s(seed):
    """K 100× the calibrated: one line naming the sensor and the term within 10 s, and the
    majority of the array is never excluded. The same run with the right K: nothing (each still
    second fails a consistent model's band with p ≈ 2e-3, 3 in a row ≈ 1e-8)."""
    eng, when = _drift_run(100.0, seed)
    lines = eng.health_record().filter.consistency_warnings
    assert len(lines) == 1 and 'drift larger than calibrated' in lines[0] and 'sensor' in lines[0], lines
    assert when is not None and when <= 10.0, when
    assert sum(w.startswith('calibration does not fit') for w in eng.warnings) == 1
    assert int(np.sum(eng.faults.status == EXCLUDED)) <= (eng.n - 1) // 2
    ok, _ = _drift_run(1.0, seed)
    assert ok.health_record().filter.consistency_warnings == []


def test_most_of_the_array_is_never_excluded():
    """A model that does not fit any sensor (K 100× the calibrated over 60 s): at most ⌊(n−1)/2⌋
    sensors are out for a statistical test; the rest are kept as suspect ('model')."""
    sim = simulate(4, 60.0, 2, turn_on_deg_h=0.0, drift_factor=100.0)
    cal = calibration_from_simulation(sim)
    cal = replace(cal, sensors=[replace(s, gyro=replace(s.gyro, random_walk=s.gyro.random_walk / 100.0))
                                for s in cal.sensors])
    eng = FusionEngine(cal, FusionParams())
    fuse_all(eng, sim.sensors)
    assert int(np.sum(eng.faults.status == EXCLUDED)) <= 1
    kept = [w for _, _, w in eng.faults.events if w.startswith('kept')]
    assert kept, eng.faults.events[:5]


def test_the_table_basis_is_the_still_stretches_of_a_moving_recording():
    """No truth, still – motion – still: the table takes the still stretches and says so; a
    static recording is taken whole; with a truth, the error."""
    rng = np.random.default_rng(0)
    t = (np.arange(6000) * 1e7).astype(np.int64)       # 60 s at 100 Hz
    y = rng.normal(0.0, 1e-3, (6000, 3))
    moving = y.copy()
    moving[2000:4000] += np.sin(np.arange(2000) / 30.0)[:, None]      # 20 s of motion (≈ 1 rad/s)
    b = table_basis([(t, moving)] * 3, has_truth=False)
    assert b.kind == 'still' and 'still stretches' in b.note()
    secs = sum(e - s for s, e in b.intervals) * 1e-9
    assert 30.0 < secs < 40.0, secs            # 40 s still less the trims
    assert b.select(t, moving).shape[0] < 4000
    assert table_basis([(t, y)] * 3, has_truth=False).kind == 'whole'
    assert table_basis([(t, moving)] * 3, has_truth=True).kind == 'truth'


def test_a_restart_after_a_stream_gap_learns_the_new_turn_on_bias():
    """Sensor 2 stops for 2 s (> RESTART_GAP_S) and comes back with a new turn-on bias of 3 °/s
    (a power cycle): it is not excluded (on main: excluded for 'bias', never readmitted), and from
    3 s after its return the fused noise (about 1-s means: its share δ/4 of the unobservable
    common-mode bias enters the output, as turn-on biases do at start-up) is within 5 % of the run
    without the gap (σ of the ratio over 1700 samples × 3 axes ≈ 1 %)."""
    sim = simulate(4, 40.0, seed=7, turn_on_deg_h=0.0)
    cal = calibration_from_simulation(sim)
    s2 = sim.sensors[2]
    t = (s2.stamp_ns - s2.stamp_ns[0]) * 1e-9
    keep = (t < 15.0) | (t >= 17.0)
    g = s2.gyro.copy()
    g[t >= 17.0] += float(to_si(3.0, 'deg_per_s'))
    gap = list(sim.sensors)
    gap[2] = replace(s2, stamp_ns=s2.stamp_ns[keep], gyro=g[keep], accel=s2.accel[keep])
    tt = sim.truth.stamp_ns.astype(float)
    err = {}
    for name, ser in (('plain', sim.sensors), ('gap', gap)):
        eng = FusionEngine(cal, FusionParams())
        o = fuse_all(eng, ser)
        assert exclusions(eng) == 0, (name, eng.faults.events[:4])
        sel = o.stamp_ns >= s2.stamp_ns[0] + int(20e9)
        tr = np.stack([np.interp(o.stamp_ns[sel].astype(float), tt, sim.truth.gyro[:, a]) for a in range(3)],
                      axis=1)
        err[name] = window_noise(o.omega[sel] - tr, 100)
    assert any('restarted' in w for _, _, w in eng.faults.events)
    assert err['gap'] < 1.05 * err['plain'], err
