"""The Results' directions hold: short re-runs of bench/results.py's scenarios, and the committed numbers.

Each test re-runs a short version of one benchmark of the Results section (docs/RESULTS.md, made by
``make bench``) with fixed seeds and checks that its conclusion still holds, with a tolerance from the
statistics of that short run; the last test checks the committed figures (docs/results/facts.json)
against the same directions, so docs/RESULTS.md cannot go stale unnoticed (test/test_readme.py checks
the README's summary of it).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'bench'))

import methods as M  # noqa: E402
import results as R  # noqa: E402

from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.units import to_si  # noqa: E402

DEG_H = float(to_si(1.0, 'deg_per_h'))


def test_static_16_gyros_gain_near_4():
    """Paper Table 4: the fused 1-s bias stability is the mean single value / √16.

    300 s → 300 one-second windows × 3 axes: the std of the fused rate is estimated to
    1/√(2·900) ≈ 2.4 %, the mean over 16 single gyros to < 1 %, so the gain is 4 ± 0.1 (1σ);
    ±12 % is > 4σ. A method that does not average (or double-counts) lands far outside.
    """
    sim = R.table1_sim(300.0, n=16, seed=11)
    cal = calibration_from_simulation(sim)
    singles = [R.stats_of(o, sim.truth).bias_stability[1.0] for o in R.body_series(cal, sim.sensors)]
    fused = R.stats_of(M.ours(cal, sim.sensors), sim.truth).bias_stability[1.0]
    gain = float(np.mean(singles)) / fused
    assert 3.5 <= gain <= 4.5, gain


def test_correlated_drift_fused_beats_plain_mean():
    """Unequal drift with uneven ρ: the fused rate random walk is near (1ᵀQ⁻¹1)^-½, the plain mean's
    is (wᵀQw)^½ = 1.3× that (theory, same calibration).

    20 min with K 10× Table 1's: the drift dominates from ~1 s, the K fit uses τ up to 300 s; its
    relative scatter for one realization of 3 axes is ≈ 10 % (seen over seeds), so ours within 1.3× of
    the limit and below the plain mean's fitted K are both > 2σ from failing by chance.
    """
    sim = R.drift_sim(1200.0, seed=3)
    cal = calibration_from_simulation(sim)
    k_lim = float(np.sqrt(np.mean(M.limits(cal)['random_walk'] ** 2)))
    k_mean_theory = M.weighted_random_walk(cal, np.ones(cal.n))
    assert k_mean_theory > 1.2 * k_lim      # the scenario separates the methods at all
    fits = {}
    # the filter without the fault screening (which false-alarms on this strongly drifting array;
    # reported to issue 6, and shown in the Results)
    for o in (M.ours_no_fdi(cal, sim.sensors), M.plain_mean(cal, sim.sensors)):
        fits[o.name] = R.fit_terms(R.error_of(o, sim.truth), 1.0 / o.rate_hz, 'N,K')['K']
    ours = fits['ours, no fault detection']
    assert ours <= 1.3 * k_lim, ours / k_lim
    assert ours < fits['plain mean'], fits


def test_dynamic_paper_filter_lags():
    """Fig. 9: the paper's low ω process noise lags by tens of ms; ours by < 1 ms and beats the live mean.

    30 s of sinusoids up to 2 Hz: the lag is a least-squares fit over 3000 × 3 samples of an error
    dominated by the lag itself for the paper filter (RMS ≫ the white noise), so 10 ms is a
    conservative bound on a measured ~40 ms; ours is measured at ~0.1 ms.
    """
    sim = R.dynamic_sim(30.0)
    cal = calibration_from_simulation(sim)
    outs = {o.name: o for o in (M.paper_filter(cal, sim.sensors), M.ours(cal, sim.sensors),
                                M.plain_mean(cal, sim.sensors))}
    lag = {k: R.lag_ms(o, sim.truth) for k, o in outs.items()}
    rms = {k: R.stats_of(o, sim.truth).rms_error for k, o in outs.items()}
    assert lag['paper'] > 10.0, lag
    assert abs(lag['ours']) < 1.0, lag
    assert rms['ours'] < rms['plain mean'] < rms['paper'], rms


def test_fault_corrupts_the_plain_mean():
    """A +0.5 °/s step on 1 of 4 gyros moves the plain mean by a quarter of it; ours excludes the gyro
    (fault detection) and the best single gyro is healthy. The error mean over 50 s × 100 Hz has a
    white-noise s.e. of ~216/√5000/2 ≈ 1.5 °/h against a shift of 450 °/h, so ±10 % (and 5 % of the
    shift for the unaffected ones) is wide."""
    sim, t_fault = R.fault_sim(100.0)
    cal = calibration_from_simulation(sim)
    step = R.FAULT_STEP_DEG_S * 3600.0 / 4           # °/h
    for o in (M.plain_mean(cal, sim.sensors), M.best_single(cal, sim.sensors), M.ours(cal, sim.sensors)):
        e = R.error_of(o, sim.truth)[o.stamp_ns >= t_fault] / DEG_H
        shift = float(np.abs(e.mean(axis=0)).mean())
        if o.name == 'plain mean':
            assert abs(shift / step - 1) < 0.1, shift
        else:        # the healthy single gyro; ours excludes the faulty one (issue 6) within ms
            assert shift < 0.05 * step, (o.name, shift)


@pytest.mark.skipif(not (R.REALDATA / 'mimu4444_exp1').is_dir(), reason='real MIMU4444 data absent')
def test_real_data_fused_noise_and_mounting():
    """MIMU4444 exp1: in the 20 still windows (~460 s × 62.5 Hz × 8 IMUs) the fused noise is below the
    plain mean's (measured 0.33 vs 0.39 of a single IMU; the IMUs are unequal, so the weighting
    helps), and the mounting fit is within 2° of the board's layout (measured < 0.5°)."""
    from virtual_gyro.io.bag import read_imu_bag
    from virtual_gyro.tools.calibrate import calibrate

    data = read_imu_bag(R.REALDATA / 'mimu4444_exp1', R.REAL_TOPICS)
    series = [data[t] for t in R.REAL_TOPICS]
    m = min(len(s) for s in series)
    series = [s.slice(slice(0, m)) for s in series]
    still = R.still_mask(series, 62.5)
    wins = R._windows(still)
    assert len(wins) >= 15
    cal = calibrate([s.slice(still) for s in series]).calibration
    from dataclasses import replace
    cal = replace(cal, sensors=[replace(s, rotation=R.REAL_LAYOUT[i]) for i, s in enumerate(cal.sensors)])
    single = np.mean([R.window_std(y, wins) for _b, y in M.body_rates(cal, series)], axis=0)
    # without the fault screening: on this clean recording it excludes sensors (reported to issue 6)
    r_ours = float(np.mean(R.window_std(M.ours_no_fdi(cal, series).omega, wins) / single))
    r_mean = float(np.mean(R.window_std(M.plain_mean(cal, series).omega, wins) / single))
    assert r_ours < r_mean < 0.5, (r_ours, r_mean)
    # per sample, below the 1/√8 of a memoryless average: the adaptive bandwidth smooths a still
    # array (docs/theory.md#the-motion-model); but not frozen
    assert r_ours > 0.02, r_ours
    from virtual_gyro.core.mounting import rotation_angle_deg
    est = calibrate(series).calibration
    angles = [rotation_angle_deg(s.rotation, R.REAL_LAYOUT[i]) for i, s in enumerate(est.sensors)]
    assert max(angles) < 2.0, angles


FACTS = ROOT / 'docs' / 'results' / 'facts.json'


@pytest.mark.skipif(not FACTS.exists(), reason='no committed results (run make bench)')
def test_committed_results_hold_their_direction():
    """The figures in docs/RESULTS.md (from facts.json, written by the same run) say what the text says."""
    f = json.loads(FACTS.read_text())
    if 'table4_gain' in f:
        assert 3.5 <= f['table4_gain'] <= 4.5
        assert 1.7 <= f['table5_gain'] <= 2.3
    if 'dynamic_lag_paper' in f:
        assert f['dynamic_lag_paper'] > 10.0 > 1.0 > abs(f['dynamic_lag_ours'])
        assert f['dynamic_rms_ours'] < f['dynamic_rms_plain mean']
    if 'drift_K_ours, no fault detection' in f:
        assert f['drift_K_ours, no fault detection'] < f['drift_K_plain mean']
        assert f['drift_K_ours, no fault detection'] <= 1.3 * f['drift_K_limit']
