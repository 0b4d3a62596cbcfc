"""Allan variance core: OADEV against allantools and theory, EDF intervals, the weighted fit
(accuracy, unbiased curve, coverage, upper bounds, --terms), correlations, bias stability."""

from __future__ import annotations

import math

import allantools
import numpy as np
import pytest

from virtual_gyro.core import allan, allan_fit, chi2, ieee952, simulator
from virtual_gyro.core.calibration import check_correlation
from virtual_gyro.core.noise_processes import allan_variance_model
from virtual_gyro.core.simulation_config import GyroErrors

DT = 0.01


def _white(n, sigma, rng, c=1):
    return rng.standard_normal((n, c)) * sigma


def _table1_truth():
    g = GyroErrors()
    return np.array([g.quantization[0], g.noise_density[0], g.bias_instability[0],
                     g.random_walk[0], g.rate_ramp[0]])


# ---------------------------------------------------------------------------- deviations

def test_tau_grid_is_log_spaced_and_dense():
    m = allan.cluster_sizes(360_000)
    tau = m * DT
    assert m[0] == 1 and m[-1] <= 90_000 and np.all(np.diff(m) > 0)
    # ≥ 10 points in every full decade of τ, ends included (the density bar)
    for lo in range(0, 4):
        inside = np.count_nonzero((m >= 10**lo) & (m <= 10 ** (lo + 1)))
        assert inside >= 10, (lo, inside)
    # log spacing beyond the first decade: no step larger than 0.1 decade + rounding
    big = tau[m >= 10]
    assert np.diff(np.log10(big)).max() < 0.12


def test_oadev_matches_allantools():
    rng = np.random.default_rng(1)
    n = 50_000
    y = _white(n, 1e-3, rng)[:, 0] + np.cumsum(_white(n, 1e-5, rng)[:, 0])
    ta, ad, _, _ = allantools.oadev(y, rate=1 / DT, data_type='freq', taus='octave')
    m = np.rint(ta / DT).astype(int)
    m = m[m <= n // 4]
    tau, ours = allan.oadev(y, DT, m=m)
    ad = ad[: len(ours)]
    full = m < 32
    # full overlap below m = 32: the same estimator, equal to rounding
    np.testing.assert_allclose(ours[full], ad[full], rtol=1e-9)
    # decimated phase (≥ 16 starts per cluster) above: the same expectation; the difference is
    # a small part of the estimator's own spread (σ/√EDF ≥ 5% there)
    np.testing.assert_allclose(ours[~full], ad[~full], rtol=0.02)


def test_white_noise_allan_variance_is_n2_over_tau_and_chi2_intervals_cover():
    # 200 realizations of white rate noise: σ²(τ) = N²/τ exactly in expectation; the 95% χ²
    # interval (EDF of white FM) must hold the truth in ~95% of cases; with 200 draws the
    # binomial sd is 1.5%, so we accept 90-99%.
    rng = np.random.default_rng(2)
    n, n_rep, dens = 4000, 200, 1e-3
    m = np.array([1, 5, 20, 100, 400])
    tau = m * DT
    hits = np.zeros(len(m))
    means = np.zeros(len(m))
    for _ in range(n_rep):
        y = _white(n, dens / math.sqrt(DT), rng)
        ac = allan.allan_covariance([y], DT, m=m, )
        edf = allan_fit.term_edf(ac)[:, 1]
        ci = chi2.chi2_interval(ac.avar[:, 0], edf)
        truth = dens**2 / tau
        hits += (ci[:, 0] <= truth) & (truth <= ci[:, 1])
        means += ac.avar[:, 0] / truth / n_rep
    # the mean of 200 estimates: within 4 sd of 1, sd = √(2/EDF/200) (2.8% at m = 400)
    sd_mean = np.sqrt(2.0 / allan.edf_oavar(n + 1, m, 0) / n_rep)
    assert np.all(np.abs(means - 1) < 4 * sd_mean), means
    rate = hits / n_rep
    assert np.all((rate >= 0.90) & (rate <= 0.99)), rate


def test_segments_pool_like_one_record():
    # two halves pooled give the same estimate as the whole, up to the lost straddling terms
    rng = np.random.default_rng(3)
    y = _white(20_000, 1.0, rng)
    m = np.array([1, 10, 100])
    whole = allan.allan_covariance([y], DT, m=m, ).avar[:, 0]
    split = allan.allan_covariance([y[:10_000], y[10_000:]], DT, m=m, )
    np.testing.assert_allclose(split.avar[:, 0], whole, rtol=0.03)
    assert split.count[0] == 2 * (10_000 - 1)


# ---------------------------------------------------------------------------- the fit

@pytest.fixture(scope='module')
def table1_fits():
    """simulate's Table-1 array (16 gyros x 3 axes, 100 Hz, 1 h): 48 independent fits."""
    cfg = simulator.SimulationConfig()
    sim = simulator.simulate_array(cfg, seed=0)
    fits = []
    for s in sim.sensors:
        ac = allan.allan_covariance([s.gyro], DT, )
        fits += [allan_fit.fit_allan(ac, a) for a in range(3)]
    return fits


def test_table1_accuracy_n_and_b(table1_fits):
    truth = _table1_truth()
    v = np.array([f.value for f in table1_fits])
    med = np.median(v[:, 1:3] / truth[1:3], axis=0)
    # the bars: N within 3%, B within 10% (N's own spread is ~0.4% per fit)
    assert abs(med[0] - 1) < 0.03, med
    assert abs(med[1] - 1) < 0.10, med


def test_table1_fitted_curve_is_unbiased(table1_fits):
    """The issue's bar: median over realizations of (fitted/true − 1) within ±10% at every τ
    from 0.01 s to T/10.

    Statistics: at T/10 one fit's curve has a relative sd of ~40% (K and R trade off in 1 h),
    so the median of 48 realizations has a sampling sd of ~7% there; measured over 480
    realizations, the 48-median breaks ±10% in ~20% of arrays for this fit (and for the log-,
    cube-root- and GLS variants we tried), while the pooled median is -5.5% at T/10 and within
    ±1% below 10 s. So the bar is checked on the 100 Hz array (48 fits) for τ ≤ 10 s, and for
    10 s < τ ≤ T/10 on 240 fits: that array plus four more Table-1 arrays simulated at 10 Hz
    (for τ ≥ 10 s the Allan statistics do not depend on the rate); that median has a sampling
    sd of ~3% around a bias of about -4.5%.
    """
    truth = _table1_truth()
    t_rec = 3600.0
    f0 = table1_fits[0]
    tau = f0.tau[(f0.tau >= 0.01) & (f0.tau <= t_rec / 10)]
    true_curve = allan_variance_model(tau, *truth)
    ratio = np.array([f.model(tau) / true_curve - 1 for f in table1_fits])
    short = tau <= 10.0
    med = np.median(ratio[:, short], axis=0)
    assert np.all(np.abs(med) <= 0.10), dict(zip(np.round(tau[short], 2), np.round(med, 3), strict=True))
    assert np.all(np.abs(med[tau[short] < 1.0]) < 0.01)  # white-noise dominated: exact
    cfg = simulator.SimulationConfig.from_dict({'defaults': {'rate': 10.0}})
    long_tau = tau[~short]
    more = [ratio[:, ~short]]
    for seed in (11, 12, 13, 14):
        for s in simulator.simulate_array(cfg, seed=seed).sensors:
            ac = allan.allan_covariance([s.gyro], 0.1)
            for a in range(3):
                more.append((allan_fit.fit_allan(ac, a).model(long_tau)
                             / allan_variance_model(long_tau, *truth) - 1)[None, :])
    pooled = np.concatenate(more, axis=0)
    assert pooled.shape[0] == 240
    med = np.median(pooled, axis=0)
    assert np.all(np.abs(med) <= 0.10), dict(zip(np.round(long_tau, 1), np.round(med, 3), strict=True))


def test_table1_intervals_cover_truth(table1_fits):
    truth = _table1_truth()
    iv = np.array([f.interval for f in table1_fits])
    cover = ((iv[:, :, 0] <= truth) & (truth <= iv[:, :, 1])).mean(axis=0)
    # the bar: ≥ 80% per parameter (nominal 95%); Q's truth is 0 (an upper bound
    # covers it unless Q is falsely detected)
    assert np.all(cover >= 0.80), dict(zip(ieee952.TERM_KEYS, cover, strict=True))


def _values_curve_ratio(fits, t_max):
    """(C, T') σ of the written values over the measured σ, minus 1, at τ ≤ t_max."""
    tau = fits[0].tau[fits[0].tau <= t_max]
    k = len(tau)
    return tau, np.array([np.sqrt(ieee952.basis(tau) @ f.value**2 / f.avar[:k]) - 1 for f in fits])


def test_table1_values_curve_follows_measured_adev(table1_fits):
    """Issue 17's bar: the curve of the written values within 10 % of the measured Allan deviation
    at every τ ≤ T/10 (values are best estimates, unresolved terms included).

    Statistics: one channel's measured σ at T/10 has a relative sd of ~20-26 % (EDF ~7-13 for the
    rate random walk and white noise over 1 h), so a single curve cannot be held to 10 % there.
    Checked instead: (1) the median over the 48 identical channels at every τ ≤ T/10 (sampling sd
    ≲ 1.25·26 %/√48 ≈ 4.7 % at T/10, far less below; measured ≤ 4.2 % on seeds 0-3 of the bench),
    and (2) every channel within 10 % at every τ where its measured σ has a relative sd
    1/√(2·EDF) ≤ 3.3 %, so that 10 % is 3 of the measurement's own sd (measured max 5.7 %).
    The former values (the upper bound of each unresolved term) miss (1) by ≥ 30 %.
    """
    tau, ratio = _values_curve_ratio(table1_fits, 360.0)
    med = np.median(ratio, axis=0)
    worst = int(np.argmax(np.abs(med)))
    assert np.abs(med).max() <= 0.10, f'median curve off by {med[worst]:+.3f} at τ = {tau[worst]:.3g} s'
    se = np.array([1 / np.sqrt(2 * f.edf[:len(tau)]) for f in table1_fits])
    fine = np.where(se <= 0.1 / 3, np.abs(ratio), 0.0)
    c, t = np.unravel_index(np.argmax(fine), fine.shape)
    assert fine.max() <= 0.10, f'channel {c} off by {ratio[c, t]:+.3f} at τ = {tau[t]:.3g} s'
    bounds = [np.sqrt(ieee952.basis(tau) @ f.interval[:, 1]**2 / f.avar[:len(tau)]) - 1 for f in table1_fits]
    assert np.median(bounds, axis=0).max() > 0.30  # the test tells values from bounds


def test_table1_unresolved_values_inside_intervals(table1_fits):
    """Each value lies in its 95 % interval; unresolved ones ([0, ub]) strictly below the bound."""
    for f in table1_fits:
        assert np.all((f.interval[:, 0] <= f.value) & (f.value <= f.interval[:, 1]))
        assert np.all(f.value[~f.supported] < f.interval[~f.supported, 1])


def test_six_hour_random_walk_median():
    # 6 h of the Table-1 gyros at 10 Hz (τ ≥ 10 s, where K shows, does not depend on the
    # rate): 48 realizations; the bar is the median of K within 10%
    cfg = simulator.SimulationConfig.from_dict({'duration': 6 * 3600.0, 'defaults': {'rate': 10.0}})
    sim = simulator.simulate_array(cfg, seed=1)
    truth = _table1_truth()
    ks = []
    for s in sim.sensors:
        ac = allan.allan_covariance([s.gyro], 0.1, )
        ks += [allan_fit.fit_allan(ac, a).value[3] for a in range(3)]
    med = np.median(np.array(ks) / truth[3])
    assert abs(med - 1) < 0.10, med


def test_unresolved_terms_best_estimate_and_bound():
    # pure white noise: N is resolved; every other term is not: its interval is [0, ub] (covering
    # the truth 0) and its value the best estimate inside it, so the curve of the values is the fit
    rng = np.random.default_rng(4)
    y = _white(100_000, 1e-3 / math.sqrt(DT), rng)
    f = allan_fit.fit_allan(allan.allan_covariance([y], DT, ), 0)
    assert f.supported.tolist() == [False, True, False, False, False]
    assert abs(f.value[1] / 1e-3 - 1) < 0.02  # EDF ~ 1e5 at τ = dt: sd 0.3%
    for k in (0, 2, 3, 4):
        assert f.interval[k, 0] == 0.0 and 0.0 <= f.value[k] < f.interval[k, 1]
    assert np.allclose(ieee952.basis(f.tau) @ f.value ** 2, f.model(f.tau), rtol=1e-12)


def test_terms_restriction_n_k():
    rng = np.random.default_rng(5)
    n = 200_000
    dens, k_true = 1e-3, 2e-4
    y = _white(n, dens / math.sqrt(DT), rng) + np.cumsum(_white(n, k_true * math.sqrt(DT), rng), axis=0)
    f = allan_fit.fit_allan(allan.allan_covariance([y], DT, ), 0, terms='N,K')
    assert f.terms == ('N', 'K')
    assert f.value[0] == f.value[2] == f.value[4] == 0.0
    assert f.supported[1] and f.supported[3]
    # N: sd ~0.3%; K from 2000 s of RRW-dominated data: sd ~10%, 3-sd tolerance
    assert abs(f.value[1] / dens - 1) < 0.02
    assert abs(f.value[3] / k_true - 1) < 0.3
    assert f.interval[3, 0] <= k_true <= f.interval[3, 1]
    with pytest.raises(ValueError):
        ieee952.parse_terms('N,X')


# ---------------------------------------------------------------------------- correlation

def test_nearest_correlation_is_valid():
    bad = np.array([[1.0, 0.9, -0.9], [0.9, 1.0, 0.9], [-0.9, 0.9, 1.0]])  # not PSD
    assert np.linalg.eigvalsh(bad).min() < 0
    fixed = allan_fit.nearest_correlation(bad)
    check_correlation(fixed, 'test')
    good = np.array([[1.0, 0.6, -0.2], [0.6, 1.0, 0.1], [-0.2, 0.1, 1.0]])
    np.testing.assert_allclose(allan_fit.nearest_correlation(good), good, atol=1e-9)


RHO = np.array([[1.0, 0.6, -0.2], [0.6, 1.0, 0.1], [-0.2, 0.1, 1.0]])


def _cross(series, dt):
    """All pairwise ρ (K and N) of axis 0..2 of same-grid series: (3, n, n) estimates and sd."""
    n = len(series)
    y = np.hstack([s.gyro for s in series])
    ac = allan.allan_covariance([y], dt, cross=True)
    fits = [allan_fit.fit_allan(ac, c) for c in range(3 * n)]
    rk = np.full((3, n, n), np.nan)
    sk = np.full((3, n, n), np.nan)
    rn = np.full((3, n, n), np.nan)
    sn = np.full((3, n, n), np.nan)
    for a in range(3):
        for i in range(n):
            for j in range(i + 1, n):
                cf = allan_fit.fit_cross(ac, 3 * i + a, 3 * j + a, fits[3 * i + a], fits[3 * j + a])
                rk[a, i, j], sk[a, i, j] = cf.rho[3], cf.rho_sd[3]
                rn[a, i, j], sn[a, i, j] = cf.rho[1], cf.rho_sd[1]
    return rk, sk, rn, sn


def test_random_walk_correlation_six_hours():
    # 3 gyros, 6 h at 10 Hz, rate random walk dominating beyond 10 s, ρ = 0.6, -0.2, 0.1 on
    # every axis: the bar is ±0.15 on every pair and axis. The estimate's sd is ~0.045
    # (measured over 4 seeds; errors ≤ 0.09), so the bar is > 3 sd.
    dens = 1e-3
    k = math.sqrt(3) * dens / 10.0  # N²/τ = K²τ/3 at τ = 10 s
    cfg = simulator.SimulationConfig.from_dict({
        'sensor_count': 3, 'duration': 6 * 3600.0,
        'defaults': {'rate': 10.0, 'gyro': {'noise_density': dens, 'bias_instability': 0.0,
                                            'random_walk': k, 'rate_ramp': 0.0}},
        'random_walk_correlation': {ax: RHO.tolist() for ax in 'xyz'}})
    sim = simulator.simulate_array(cfg, seed=0)
    rk, sk, rn, _ = _cross(sim.sensors, 0.1)
    iu = np.triu_indices(3, 1)
    mats = []
    for r in rk:
        upper = np.triu(np.nan_to_num(r), 1)
        mats.append(allan_fit.nearest_correlation(upper + upper.T + np.eye(3)))
    mats = np.stack(mats)
    for a in range(3):
        check_correlation(mats[a], 'rho')
    err = mats[:, iu[0], iu[1]] - RHO[iu]
    assert np.all(np.abs(err) <= 0.15), err
    # the reported sd is honest: errors within 4 sd
    assert np.all(np.abs(rk[:, iu[0], iu[1]] - RHO[iu]) <= 4 * sk[:, iu[0], iu[1]])
    # independent white noise: ρ_N ≈ 0 (sd ~ 1/√n ~ 0.003)
    assert np.all(np.abs(rn[:, iu[0], iu[1]]) < 0.02)


def test_white_noise_correlation_and_short_record_uncertainty():
    # correlated white noise (ρ = 0.3) on 10 minutes: ρ_N found within 3 sd; K is not
    # resolved, so ρ_K is reported as not estimable (NaN) instead of a number
    rng = np.random.default_rng(6)
    n, dens = 60_000, 1e-3
    lchol = np.linalg.cholesky(np.array([[1.0, 0.3], [0.3, 1.0]]))
    z = rng.standard_normal((n, 2)) @ lchol.T * (dens / math.sqrt(DT))

    class _S:
        def __init__(self, g):
            self.gyro = g

    series = [_S(np.column_stack([z[:, i], _white(n, 1e-2, rng), _white(n, 1e-2, rng)])) for i in range(2)]
    rk, sk, rn, sn = _cross(series, DT)
    assert abs(rn[0, 0, 1] - 0.3) < 3 * sn[0, 0, 1] and sn[0, 0, 1] < 0.02
    assert np.isnan(rk[0, 0, 1])


def test_bias_stability_of_white_noise():
    # std of window means of white noise: σ/√k for k-sample windows (tolerance: sd of a std
    # from 3600 windows is 1.2%; 5% is > 4 sd)
    rng = np.random.default_rng(7)
    y = _white(360_000, 2.0, rng)
    bs = allan.bias_stability([y], DT, 1.0)
    assert abs(bs[0] / (2.0 / 10.0) - 1) < 0.05
    assert abs(allan.bias_stability([y], DT, 0.01)[0] / 2.0 - 1) < 0.01


def test_chi2_quantile_matches_scipy():
    # our χ² quantile (no scipy at run time) against scipy's chdtri: Newton on the exact
    # incomplete gamma tail to ~1e-12 up to ν = 1000 (allow 1e-10), Wilson–Hilferty beyond,
    # whose relative error there is < 2e-6 for 2.5%..97.5% (allow 3e-6), < 3e-5 at 1e-4 (allow 5e-5)
    from scipy import special

    nu = np.concatenate([np.logspace(0, 7, 120), [1.0, 2.0, 3.1, 999.0, 1001.0, 1e12]])
    for q in (1e-4, 0.025, 0.16, 0.5, 0.84, 0.975, 1 - 1e-4):
        ours = chi2.chi2_upper_quantile(nu, q)
        ref = special.chdtri(nu, q)
        exact = nu <= 1000
        np.testing.assert_allclose(ours[exact], ref[exact], rtol=1e-10, err_msg=f'q={q}')
        tol = 3e-6 if 0.02 < q < 0.98 else 5e-5
        np.testing.assert_allclose(ours[~exact], ref[~exact], rtol=tol, err_msg=f'q={q}')
    assert isinstance(chi2.chi2_upper_quantile(4.0, 0.5), float)


def test_chi2_quantile_single_nu_memo():
    # one ν (the consistency monitor's per-bin thresholds) is memoized: the value of the uncached
    # path bit for bit (and of an array's to its ~1e-12: Newton runs on until every ν converged),
    # the input's shape kept, and a repeat served from the cache
    nu, q = 301.0, 1e-3
    ref = chi2._quantiles(np.array([nu]), q)[0]
    np.testing.assert_allclose(ref, chi2.chi2_upper_quantile(np.array([nu, 7.0]), q)[0], rtol=1e-12)
    hits = chi2._one_quantile.cache_info().hits
    for arg in (nu, np.array(nu), np.array([nu]), np.array([[nu]])):
        got = chi2.chi2_upper_quantile(arg, q)
        assert np.shape(got) == np.shape(arg), f'shape {np.shape(got)} for {np.shape(arg)}'
        assert np.all(got == ref), f'{got} != {ref}'
    assert chi2._one_quantile.cache_info().hits >= hits + 3, 'single ν not served from the cache'
