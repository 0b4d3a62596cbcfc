"""The motion model of issue 15: the jerk chain, the adaptive bandwidth, the stamp-jitter estimate
and the fixed-lag output (core/motion.py, bandwidth.py, stamp_jitter.py, fixed_lag.py).

The end-to-end bars (RMS against the interpolated mean and the best single gyro, lag, still σ)
are measured by bench/motion.py; these tests check the pieces exactly or against their statistics.
"""

from __future__ import annotations

import numpy as np
import pytest

from virtual_gyro.core.bandwidth import steady_state
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.motion import drive_cov, taylor_phi
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.core.stamp_jitter import StampJitter

MOTION = [{'axis': 'x', 'amplitude_deg_per_s': 20, 'frequency_hz': 0.1},
          {'axis': 'x', 'amplitude_deg_per_s': 5, 'frequency_hz': 1.0, 'phase_deg': 30},
          {'axis': 'y', 'amplitude_deg_per_s': 15, 'frequency_hz': 0.2, 'phase_deg': 60},
          {'axis': 'y', 'amplitude_deg_per_s': 3, 'frequency_hz': 2.0},
          {'axis': 'z', 'amplitude_deg_per_s': 30, 'frequency_hz': 0.05, 'phase_deg': 90}]


def _array(moving: bool, duration: float = 12.0, jitter: float = 0.0, seed: int = 3):
    sensors = [{'rate_hz': r, 'phase_s': p, 'jitter_s': jitter}
               for r, p in ((50, 0.0), (100, 0.003), (100, 0.007), (200, 0.001))]
    sensors[1]['rotation'] = [0.7071067811865476, 0, 0, 0.7071067811865476]
    cfg = SimulationConfig.from_dict({
        'seed': seed, 'sensor_count': 4, 'duration_s': duration, 'sensors': sensors,
        'profile': {'type': 'dynamic', 'components': MOTION} if moving else {'type': 'static'},
        'defaults': {'gyro': {'noise_density_deg_per_sqrt_h': 0.36, 'bias_instability_deg_per_h': 7.5,
                              'random_walk_deg_per_h_per_sqrt_h': 27, 'turn_on_bias_deg_per_s': 0.05}}})
    sim = simulate_array(cfg)
    return sim, calibration_from_simulation(sim)


@pytest.fixture(scope='module')
def moving():
    return _array(True)


@pytest.fixture(scope='module')
def still():
    return _array(False)


def test_taylor_chain_matches_its_definition():
    """Φ(a)Φ(b) = Φ(a+b) and Q(a+b) = Φ(b)Q(a)Φ(b)ᵀ + Q(b): the chain's semigroup, exact to rounding."""
    for order in (1, 2):
        a, b, q = 0.013, 0.004, 7.0
        assert np.allclose(taylor_phi(a, order) @ taylor_phi(b, order), taylor_phi(a + b, order),
                           rtol=1e-14, atol=0)
        lhs = drive_cov(a + b, order, q)
        rhs = taylor_phi(b, order) @ drive_cov(a, order, q) @ taylor_phi(b, order).T + drive_cov(b, order, q)
        assert np.allclose(lhs, rhs, rtol=1e-12, atol=0)


@pytest.mark.parametrize('order', [1, 2])
def test_bank_steady_state_solves_the_riccati_equation(order):
    """The doubling solution is scipy's DARE solution (to 1e-9 relative) and its fixed point."""
    from scipy.linalg import solve_discrete_are
    h, q, q_nu, r = 0.01, 5.0, 1e-3, 1e-6
    K, S = steady_state(h, order, q, q_nu, r)
    Phi = taylor_phi(h, order)
    Q = drive_cov(h, order, q)
    Q[0, 0] += q_nu ** 2 * h
    H = np.zeros((order + 1, 1))
    H[0, 0] = 1.0
    P = solve_discrete_are(Phi.T, H, Q, np.array([[r]]))
    rel = np.max(np.abs(K - P[:, 0] / (P[0, 0] + r)) / np.abs(K))
    assert rel < 1e-9 and abs(S / (P[0, 0] + r) - 1) < 1e-9, f'order {order}: gain off by {rel:.2e}'


def test_bandwidth_low_when_still_high_in_motion(still, moving):
    """The adaptive level: the bottom of the ladder's lower third still, its upper part in motion."""
    levels = {}
    for name, (sim, cal) in (('still', still), ('moving', moving)):
        eng = FusionEngine(cal, FusionParams())
        fuse_all(eng, sim.sensors)
        levels[name] = eng.level
    n = eng.adapter.levels
    assert levels['still'] <= n // 3, f'still: level {levels["still"]} of {n}'
    assert levels['moving'] > levels['still'] + 2, f'levels {levels}'


def test_batching_does_not_change_the_output(moving):
    """One call, or one call per message, give the same numbers: the bandwidth decisions, the jitter
    estimate and the filter depend only on the sequence of samples."""
    sim, cal = moving
    ref = fuse_all(FusionEngine(cal, FusionParams()), sim.sensors)
    eng = FusionEngine(cal, FusionParams())
    rows = sorted((int(s.stamp_ns[k]) + round(cal.sensors[i].time_offset_s * 1e9), i, k)
                  for i, s in enumerate(sim.sensors) for k in range(len(s)))
    got = []
    for _, i, k in rows[:3000]:
        s = sim.sensors[i]
        out = eng.process(np.array([i]), s.stamp_ns[k:k + 1], s.gyro[k:k + 1], s.accel[k:k + 1])
        got.append(out.omega)
    got = np.concatenate(got)
    diff = np.max(np.abs(got - ref.omega[:len(got)]))
    assert len(got) > 100 and diff < 1e-12, f'{len(got)} outputs, largest difference {diff:.2e} rad/s'


def test_stamp_jitter_estimate():
    """σ_t from the second differences: 10 000 Gaussian stamps of σ = 0.5 ms give σ² to ≈ 2 %
    (Var of the mean of (Δ²t)²: 72σ⁴·1.94/M, the lags 1 and 2 correlated), checked at 10 %; exact
    stamps (ns-rounded grid) give 0; a drop is skipped."""
    rng = np.random.default_rng(1)
    T = 1e9 / 100
    t = np.round(np.arange(10_000) * T + rng.normal(0, 0.5e6, 10_000)).astype(np.int64)
    t = np.delete(t, [500, 501, 4000])
    est = StampJitter(np.array([100.0]), None)
    v = est.variance(np.zeros(t.size, np.int64), t)
    assert abs(np.sqrt(v[-1]) / 0.5e-3 - 1) < 0.10, f'sigma {np.sqrt(v[-1]) * 1e3:.3f} ms'
    exact = np.round(np.arange(3000) * (1e9 / 333.0)).astype(np.int64)
    assert StampJitter(np.array([333.0]), None).variance(np.zeros(3000, np.int64), exact).max() == 0.0
    # fed in pieces: the same running estimate
    est2 = StampJitter(np.array([100.0]), None)
    parts = np.concatenate([est2.variance(np.zeros(c.size, np.int64), c) for c in np.array_split(t, 7)])
    assert np.array_equal(parts, v)


def test_output_delay_is_the_smoother_of_the_data_so_far(moving):
    """output_delay_s = d: the estimate at τ = t − d equals the RTS smoother of the samples up to
    t, evaluated at τ (smooth_all on the record cut at t), to rounding. The reference sensor samples
    every 20 ms on an exact grid, so with d = 20 ms each τ is one of its stamps."""
    from virtual_gyro.core.smoother import smooth_all
    sim, cal = moving
    d = 0.02
    p = FusionParams(output_delay_s=d)
    out = fuse_all(FusionEngine(cal, p), sim.sensors)
    ref_t = sim.sensors[0].stamp_ns
    assert np.array_equal(out.stamp_ns, ref_t[ref_t - round(d * 1e9) >= ref_t[0]][:len(out)] - round(d * 1e9))
    k = len(out) // 2
    t_end = int(out.stamp_ns[k]) + round(d * 1e9)
    cut = [s.slice(slice(0, int(np.searchsorted(s.stamp_ns + round(c.time_offset_s * 1e9), t_end,
                                                side='right'))))
           for s, c in zip(sim.sensors, cal.sensors, strict=True)]
    sm = smooth_all(cal, FusionParams(), cut)
    j = int(np.searchsorted(sm.stamp_ns, out.stamp_ns[k]))
    assert sm.stamp_ns[j] == out.stamp_ns[k]
    diff = np.max(np.abs(sm.omega[j] - out.omega[k]))
    assert diff < 1e-9, f'at τ = {out.stamp_ns[k]}: fixed lag and smoother differ by {diff:.2e} rad/s'


def test_one_bin_decisions_equal_a_batchs():
    """The publish-ahead replay decides the bandwidth bins one at a time (BandwidthSelector's
    scalar one-bin path); the committed pass decides many per call (the windowed scores by block
    products). On the same per-bin scores, with still and moving stretches that switch the level,
    both take the same level after every bin and end with the same window to rounding (1e-12
    relative: the block products sum the same terms in another order)."""
    from virtual_gyro.core.bandwidth import BandwidthSelector
    sel = BandwidthSelector(np.full((4, 3), 1e-6), np.tile(np.eye(3), (4, 1, 1)),
                            np.array([100.0, 100.0, 200.0, 50.0]), 1, 1e-4, 1e2, 1e-2, 0.0, 0.01, 0.5)
    rng = np.random.default_rng(5)
    L = sel.levels
    tilt = np.where(np.arange(600)[:, None] // 150 % 2, 0.3, -0.3) * np.arange(L)
    scores = rng.normal(0, 1, (600, L)) + tilt
    one, batch = sel.fork(), sel.fork()
    levels_one = np.concatenate([one._decide(scores[k:k + 1]) for k in range(600)])
    levels_batch = batch._decide(scores)
    assert one.state.changes >= 3, 'the level switches'
    assert np.array_equal(levels_one, levels_batch), int(np.flatnonzero(levels_one != levels_batch)[0])
    np.testing.assert_allclose(one.state.score, batch.state.score, rtol=1e-12)
    assert abs(one.state.filled - batch.state.filled) <= 1e-15
