"""Issue 17: the curve of the calibration's values follows the measured Allan deviation
(virtual_gyro.core.curve_match), on simulation and on the real MIMU4444 recordings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import REALDATA

from virtual_gyro.core import allan, allan_fit, simulator
from virtual_gyro.core.calibration import TERMS
from virtual_gyro.core.curve_match import (
    CURVE_TOL,
    DECIMATION_MARGIN,
    curve_miss,
    match_curve,
    t_max_of,
)
from virtual_gyro.core.ieee952 import basis
from virtual_gyro.core.simulation_config import GyroErrors

DT = 0.01
TARGET = CURVE_TOL - DECIMATION_MARGIN


def _white_and_walk(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    white = rng.normal(0.0, 1e-3 / math.sqrt(DT), (n, 1))
    walk = np.cumsum(rng.normal(0.0, 2e-5 * math.sqrt(DT), (n, 1)), axis=0)
    return white + walk


def _fisher_distance(fit: allan_fit.AllanFit, v: np.ndarray, v0: np.ndarray) -> float:
    """(c − c0)ᵀ F (c − c0), F the fit's weighted normal matrix (the match's objective)."""
    model = fit.model(fit.tau)
    var = model**2 * (2.0 / np.maximum(fit.edf, 1.0) + fit.model_error**2)
    d = basis(fit.tau) @ (np.square(v) - np.square(v0))
    return float(np.sum(d**2 / var))


@pytest.fixture(scope='module')
def wandering():
    """Fits of 1 h of white noise and rate random walk (100 Hz) whose tail wanders off the fit."""
    out = []
    for seed in range(12):
        ac = allan.allan_covariance([_white_and_walk(360_000, seed)], DT)
        fit = allan_fit.fit_allan(ac, 0)
        t_max = t_max_of(fit, ac.seg_n)
        if curve_miss(fit, fit.value, t_max) > CURVE_TOL:
            out.append((fit, t_max))
    assert len(out) >= 3, len(out)   # the tail's σ has a ~25 % sd at T/10: most fits miss 10 %
    return out


def test_a_curve_already_within_the_band_is_kept():
    ac = allan.allan_covariance([_white_and_walk(100_000, 1)], DT)
    fit = allan_fit.fit_allan(ac, 0)
    t_max = 1.0   # white-noise dominated, EDF ≥ 1e4
    assert curve_miss(fit, fit.value, t_max) < TARGET
    m = match_curve(fit, fit.value, t_max)
    assert np.array_equal(m.value, fit.value) and m.floor == 0.0


def test_a_wandering_tail_is_followed_with_the_least_change(wandering):
    """The matched curve is within the target band at every τ ≤ T/10, or (floor > 0) no curve in the
    box is; the values stay in their 95 % intervals, N (fixed by EDF ~ 1e5) moves < 0.5 %, and the
    change is no larger, in the fit's metric, than a feasible point of the LP's."""
    from virtual_gyro.core import curve_match as cm

    for fit, t_max in wandering:
        m = match_curve(fit, fit.value, t_max)
        where = f'fit with tail miss {curve_miss(fit, fit.value, t_max):.3f}'
        if m.floor == 0.0:
            assert m.miss <= TARGET + 1e-6, where
        else:
            assert m.floor > TARGET and m.miss <= m.floor + 1e-6, where
        assert np.all((fit.interval[:, 0] <= m.value) & (m.value <= fit.interval[:, 1])), where
        assert abs(m.value[1] / fit.value[1] - 1) < 0.005, where
        band = cm._band(fit, t_max)
        lp = cm._feasible(band, max(TARGET, m.floor))
        if lp is not None:
            v_lp = np.sqrt(np.maximum(lp * band.scale, 0.0))
            d_lp = _fisher_distance(fit, v_lp, fit.value)
            assert _fisher_distance(fit, m.value, fit.value) <= d_lp * 1.001, where


def test_a_bump_no_power_law_follows_gets_the_chebyshev_fit():
    """A sum of the five power laws is log-convex in log τ: it has no interior maximum, so a +41 %
    bump of σ at one τ cannot be followed to 10 %. The values are then the Chebyshev fit inside the
    box: the least miss at every τ (about half the bump), and no curve of the box does better."""
    from virtual_gyro.core import curve_match as cm

    ac = allan.allan_covariance([_white_and_walk(360_000, 3)], DT)
    fit = allan_fit.fit_allan(ac, 0)
    t_max = t_max_of(fit, ac.seg_n)
    k = int(np.argmin(np.abs(fit.tau - 30.0)))
    fit.avar = fit.avar.copy()
    fit.avar[k] *= 2.0
    m = match_curve(fit, fit.value, t_max)
    assert 0.15 < m.floor < 0.25, m.floor
    assert m.miss <= m.floor * (1 + 1e-3) + 1e-6, (m.miss, m.floor)
    assert cm._feasible(cm._band(fit, t_max), m.floor * 0.98) is None


@pytest.fixture(scope='module')
def table1_run():
    """The Table-1 array (16 gyros x 3 axes, 100 Hz, 1 h) through calibrate()."""
    from virtual_gyro.tools.calibrate import calibrate

    sim = simulator.simulate_array(simulator.SimulationConfig(), seed=0)
    return sim, calibrate(sim.sensors)


def _check_curves(run, min_within: int) -> None:
    """Every gyro channel's written values in their 95 % intervals, their curve's miss as recorded;
    within the target band, or (floor > 0: no curve of the box is) within the least band; and at
    least ``min_within`` channels within 10 % at every τ ≤ T/10."""
    misses = []
    for r in run.sensors:
        t_max = t_max_of(r.gyro_fits[0], r.gyro_ac.seg_n)
        values = np.array([getattr(r.calibration.gyro, t) for t in TERMS]).T
        # the miss over the band's τ, as the document records it
        miss = np.array([curve_miss(f, v, t_max) for f, v in zip(r.gyro_fits, values, strict=True)])
        recorded = run.calibration.extra['fit']['curve_miss'][r.series.topic]['gyro']
        np.testing.assert_allclose(miss, recorded, rtol=1e-9, atol=1e-12)
        for term in TERMS:
            iv = r.calibration.gyro.interval_95[term]
            v = getattr(r.calibration.gyro, term)
            assert np.all((iv[:, 0] <= v) & (v <= iv[:, 1])), f'{r.series.topic} {term}'
        for ax, m, mi in zip('xyz', run.curve[r.series.topic]['gyro'], miss, strict=True):
            bound = TARGET if m.floor == 0 else m.floor * (1 + 1e-3)
            assert mi <= bound + 1e-6, f'{r.series.topic} {ax}: miss {mi:.3f}, band {bound:.3f}'
        misses.append(miss)
    miss = np.concatenate(misses)
    assert np.sum(miss <= CURVE_TOL) >= min_within, f'{np.sum(miss <= CURVE_TOL)}/{len(miss)} within 10 %'


def test_table1_calibration_curves_follow_the_measured_allan_deviation(table1_run):
    """Issue 17's bar on simulation: the written values' curve within 10 % of the measured σ at
    every τ ≤ T/10.

    Statistics: a channel's measured σ at T/10 has a relative sd of 20-26 %; where its tail bends
    against every five-term curve in the fit's 95 % box (measured: 5 of 48 and 4 of 48 on seeds 0
    and 1, the floor by LP) the values follow it as closely as the box allows. So: ≥ 38 of 48
    channels within 10 % at every τ ≤ T/10 (p ≈ 0.9, binomial sd ≈ 2 channels: 43 - 2.5 sd), and
    every channel within 10 % wherever its measured σ resolves 10 % (relative sd ≤ 3.3 %)."""
    sim, run = table1_run
    _check_curves(run, min_within=38)


def test_table1_curves_measured_by_allantools(table1_run):
    """The same bar measured by another tool: allantools' overlapping ADEV of each gyro's samples
    (every overlapping difference) at its octave τ ≤ T/10, against the written values' curve. The
    calibration's τ grid holds every octave τ, so the two agree but for the phase decimation
    (≤ 1 %): measured 43, 45 and 46 of 48 on seeds 0, 1 and 4 (33, 34 and 40 before the grid held
    them: the octave τ 328 s lay between its 287 and 369 s); ≥ 38 as above."""
    import allantools

    sim, run = table1_run
    within, worst = 0, (0.0, '')
    for s, r in zip(sim.sensors, run.sensors, strict=True):
        t_max = 0.1 * len(s.gyro) * DT
        for a, f in enumerate(r.gyro_fits):
            taus, ad, _, _ = allantools.oadev(s.gyro[:, a], rate=1 / DT, data_type='freq', taus='octave')
            keep = taus <= t_max
            v = np.array([getattr(r.calibration.gyro, t)[a] for t in TERMS])
            model = np.sqrt(basis(taus[keep]) @ v**2 + f.tone_avar(taus[keep]))
            miss = float(np.abs(model / ad[keep] - 1).max())
            within += miss <= CURVE_TOL
            worst = max(worst, (miss, f'{s.topic} axis {a}'))
    assert within >= 38, f'{within}/48 within 10 % (worst {worst[0]:.3f} on {worst[1]})'


def test_table1_median_curve_of_the_values_is_unbiased(table1_run):
    """The values follow each channel's measured curve, which is unbiased: the median over the 48
    identical channels of σ_values/σ_true − 1 within 10 % at every τ ≤ T/10 (its sampling sd at
    T/10 ≈ 1.25·26 %/√48 ≈ 4.7 %, far less below)."""
    g = GyroErrors()
    truth = np.array([g.quantization[0], g.noise_density[0], g.bias_instability[0], g.random_walk[0],
                      g.rate_ramp[0]])
    ratios = []
    for r in table1_run[1].sensors:
        f = r.gyro_fits[0]
        tau = f.tau[f.tau <= t_max_of(f, r.gyro_ac.seg_n)]
        true_curve = basis(tau) @ truth**2
        for a in range(3):
            v = np.array([getattr(r.calibration.gyro, t)[a] for t in TERMS])
            ratios.append(np.sqrt(basis(tau) @ v**2 / true_curve) - 1)
    med = np.median(ratios, axis=0)
    k = int(np.argmax(np.abs(med)))
    assert np.abs(med).max() <= 0.10, f'median off by {med[k]:+.3f} at τ = {tau[k]:.3g} s'


@pytest.mark.parametrize('name,min_within', [('mimu4444_exp1', 22), ('mimu4444_exp2', 20)])
def test_real_calibration_curves_follow_the_measured_allan_deviation(name, min_within):
    """Issue 17's bar on the real MIMU4444 still stretches (τ ≤ T/10 ≈ 2-3 s; their tones in the
    model): measured 24/24 and 22/24 channels within 10 % at every τ, every channel within 10 %
    where the measured σ resolves it; the two on exp2 bend against every five-term curve. The bar
    keeps 2 channels of slack (the tones found vary with the stretches)."""
    bag = REALDATA / name
    if not bag.exists():
        pytest.skip(f'{bag} absent')
    from virtual_gyro.io.bag import read_imu_bag
    from virtual_gyro.tools.calibrate import calibrate

    run = calibrate(list(read_imu_bag(bag, None, fields=('stamp', 'gyro', 'accel')).values()))
    _check_curves(run, min_within=min_within)
