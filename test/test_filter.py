"""The filter mechanics against references: filterpy, the batch update of eqs. 9-11, the exact path.

Equalities here are numerical identities (same mathematics, different order of rounding), so the
tolerances are rounding-level: 1e-9 rad/s where many thousands of updates accumulate, 1e-12
where the brief asks for an exact identity.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import KalmanFilter

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.filter import affine_scan, inverse3, update, update_with_inverse
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import build_model, calibration_from_simulation
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.filterpy_reference import filterpy_reference


def merged(sim, engine):
    """All samples of a simulation sorted by (body stamp, sensor), as the engine wants them."""
    s = np.concatenate([np.full(len(x), i) for i, x in enumerate(sim.sensors)])
    st = np.concatenate([x.stamp_ns for x in sim.sensors])
    g = np.concatenate([x.gyro for x in sim.sensors])
    a = np.concatenate([x.accel for x in sim.sensors])
    o = np.lexsort((s, engine.body_stamp(s, st)))
    return s[o], st[o], g[o], a[o]


def async_sim(duration=8.0, seed=3):
    cfg = SimulationConfig.from_dict({
        'duration_s': duration, 'sensor_count': 3, 'profile': 'dynamic',
        'sensors': [
            {'rate_hz': 100.0, 'jitter_s': 2e-4},
            {'rate_hz': 50.0, 'phase_s': 0.003, 'rotation': [0.5, 0.5, 0.5, 0.5], 'time_offset_s': 0.002},
            {'rate_hz': 200.0, 'phase_s': 0.001, 'drop_probability': 0.02,
             'rotation': [0.0, 1.0, 0.0, 0.0]},
        ]})
    return simulate_array(cfg, seed=seed)


@pytest.mark.parametrize('mode,rate_model', [('reduced', 'random_walk'), ('paper', 'random_walk'),
                                             ('reduced', 'acceleration'), ('reduced', 'jerk')])
def test_engine_matches_filterpy_async(mode, rate_model):
    """Mixed rates, phases, jitter, drops, rotations, time offsets: same ω as filterpy to 1e-9 rad/s.
    The motion models with a fixed drive density and no stamp-jitter term: the filter's mechanics
    (the adaptive bandwidth and the jitter estimate have their own tests, test_motion_model.py)."""
    sim = async_sim()
    cal = calibration_from_simulation(sim)
    eng = FusionEngine(cal, FusionParams(model_mode=mode, batch_synchronous=False, rate_model=rate_model,
                                         jerk_noise_density=1.0, snap_noise_density=30.0,
                                         stamp_jitter_s=0.0))
    s, st, g, a = merged(sim, eng)
    out = eng.process(s, st, g, a)
    body, xs = filterpy_reference(eng, s, st, g)
    # reference-mode outputs: the state after the last sample with body stamp <= t
    idx = np.searchsorted(body, out.stamp_ns, side='right') - 1
    assert len(out) == np.count_nonzero(s == 0)
    err = np.abs(out.omega - xs[idx][:, eng.model.omega]).max()
    assert err < 1e-9, err


def sync_cal(n=4, seed=0):
    cfg = SimulationConfig.from_dict({'duration_s': 2.0, 'sensor_count': n, 'profile': 'dynamic'})
    sim = simulate_array(cfg, seed=seed)
    return sim, calibration_from_simulation(sim)


def test_sequential_equals_batch_eqs_9_11():
    """Synchronous sensors: one-by-one updates == the stacked update with H = [I_N 1_N] (to 1e-12)."""
    sim, cal = sync_cal()
    # paper mode, identity mountings: the paper's per-axis H = [I_N 1_N] is the stacked H
    m = build_model(cal, 0.1, mode='paper')
    n = cal.n
    Hb = np.vstack([m.H[i] for i in range(n)])
    for a in range(3):
        rows = np.arange(n) * 3 + a
        cols = list(np.arange(n) * 3 + a) + [3 * n + a]
        assert np.array_equal(Hb[np.ix_(rows, cols)], np.hstack([np.eye(n), np.ones((n, 1))]))
    Rb = scipy.linalg.block_diag(*m.R)
    rng = np.random.default_rng(1)
    x, P = np.zeros(m.dim), m.P0.copy()
    xb, Pb = x.copy(), P.copy()
    for _ in range(50):
        P = P + m.Qc * 0.01
        Pb = Pb + m.Qc * 0.01
        y = rng.normal(0, 1e-3, 3 * n)
        for i in range(n):
            x, P, *_ = update(x, P, m.H[i], m.R[i], y[3 * i:3 * i + 3])
        xb, Pb, *_ = update(xb, Pb, Hb, Rb, y)
    assert np.abs(x - xb).max() < 1e-12
    assert np.abs(P - Pb).max() < 1e-12 * np.abs(Pb).max()
    # and the engine: batch_synchronous on/off agree to 1e-12 rad/s
    outs = []
    for batch in (True, False):
        eng = FusionEngine(cal, FusionParams(batch_synchronous=batch))
        outs.append(eng.process(*merged(sim, eng)))
    assert np.abs(outs[0].omega - outs[1].omega).max() < 1e-12


def fast_sim(duration=60.0, drop=0.0, seed=5):
    """4 sensors at 100 Hz with strong drift, so P converges in seconds (τ_c = N/K ≈ 1 s)."""
    cfg = SimulationConfig.from_dict({
        'duration_s': duration, 'sensor_count': 4, 'profile': 'dynamic',
        'defaults': {'gyro': {'random_walk_deg_per_h_per_sqrt_h': 1500.0, 'bias_instability': 0.0,
                              'rate_ramp': 0.0}, 'drop_probability': drop}})
    return simulate_array(cfg, seed=seed)


def mixed_rate_sim(duration=30.0, seed=2):
    """100, 200 (phase 2.5 ms, rotated) and 50 Hz (phase 4 ms): a period of 7 epochs per 20 ms."""
    strong = {'random_walk_deg_per_h_per_sqrt_h': 6000.0, 'bias_instability': 0.0, 'rate_ramp': 0.0}
    cfg = SimulationConfig.from_dict({
        'duration_s': duration, 'sensor_count': 3, 'profile': 'dynamic',
        'sensors': [{'rate_hz': 100.0, 'gyro': strong},
                    {'rate_hz': 200.0, 'phase_s': 0.0025, 'gyro': strong, 'rotation': [0.5, 0.5, 0.5, 0.5]},
                    {'rate_hz': 50.0, 'phase_s': 0.004, 'gyro': strong}]})
    return simulate_array(cfg, seed=seed)


@pytest.mark.parametrize('drop,rate_model', [(0.0, 'random_walk'), (1e-4, 'random_walk'),
                                             (0.0, 'acceleration'), ('mixed', 'random_walk')])
def test_fast_path_equals_exact(drop, rate_model):
    """The frozen periodic gains (entered at 1e-5 convergence, left at each dropout) == exact path."""
    sim = mixed_rate_sim() if drop == 'mixed' else fast_sim(drop=drop)
    cal = calibration_from_simulation(sim)
    res = []
    nis = []
    for fast in (True, False):
        eng = FusionEngine(cal, FusionParams(fast_path=fast, rate_model=rate_model))
        res.append((eng.process(*merged(sim, eng)), eng.health()['filter']))
        nis.append([s['nis'] for s in eng.health()['sensors']])
    (o1, h1), (o2, h2) = res
    assert np.allclose(nis[0], nis[1], rtol=1e-9)      # the vectorized innovation statistic too
    # no drops: converged after ~16 bias time constants (~1400 epochs), then frozen to the end;
    # with drops the exact path re-converges after each one before freezing again
    share = h1['fast_epochs'] / (h1['fast_epochs'] + h1['exact_epochs'])
    assert share > (0.05 if drop == 1e-4 else 0.6), share
    if drop != 1e-4:   # (with drops it may end on the exact path)
        assert h1['period_epochs'] == (7 if drop == 'mixed' else 1)
    assert h2['fast_epochs'] == 0
    assert np.array_equal(o1.stamp_ns, o2.stamp_ns)
    assert np.abs(o1.omega - o2.omega).max() < 1e-9
    assert np.abs(o1.omega_cov - o2.omega_cov).max() < 1e-9 * np.abs(o2.omega_cov).max()
    assert np.abs(o1.biases - o2.biases).max() < 1e-9


def test_chunked_equals_one_call():
    """Message by message (random chunks, watermark = last stamp) == one call, to 1e-9 rad/s."""
    sim = fast_sim(duration=30.0, drop=2e-4)
    cal = calibration_from_simulation(sim)
    eng = FusionEngine(cal, FusionParams())
    s, st, g, a = merged(sim, eng)
    whole = eng.process(s, st, g, a)
    eng2 = FusionEngine(cal, FusionParams())
    body = eng2.body_stamp(s, st)
    # cut only between epochs (the aligner releases complete epochs)
    cuts = np.flatnonzero(np.diff(body) != 0) + 1
    rng = np.random.default_rng(0)
    cuts = np.sort(rng.choice(cuts, size=cuts.size // 7, replace=False))
    parts = [eng2.process(s[i:j], st[i:j], g[i:j], a[i:j])
             for i, j in zip(np.r_[0, cuts], np.r_[cuts, s.size], strict=True)]
    chunked = type(whole).concat(parts)
    assert np.array_equal(whole.stamp_ns, chunked.stamp_ns)
    assert np.abs(whole.omega - chunked.omega).max() < 1e-9
    assert np.abs(whole.accel - chunked.accel).max() < 1e-12


def test_affine_scan_matches_loop():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(5, 5))
    A *= 0.95 / np.max(np.abs(np.linalg.eigvals(A)))
    u = rng.normal(size=(1300, 5))
    x = rng.normal(size=5)
    ref = np.empty_like(u)
    for m in range(u.shape[0]):
        x = A @ x + u[m]
        ref[m] = x
    out = affine_scan(A, u, ref[0] * 0 + (np.linalg.solve(A, ref[0] - u[0])), block=256)
    assert np.abs(out - ref).max() < 1e-10


def _sda(A, G, Hq, steps_log2):
    """Doubling of X' = Q + A X (I + G X)^-1 Aᵀ: after k doublings, X_{2^k} = H_k + A_k X_0 (...)."""
    d = A.shape[0]
    eye = np.eye(d)
    Ak, Gk, Hk = A.copy(), G.copy(), Hq.copy()
    for _ in range(steps_log2):
        W = np.linalg.inv(eye + Gk @ Hk)
        Ak, Gk, Hk = Ak @ W @ Ak, Gk + Ak @ W @ Gk @ Ak.T, Hk + Ak.T @ Hk @ W @ Ak
    return Ak, Gk, Hk


def test_covariance_bounded_1e7_steps():
    """P stays symmetric PD and bounded over 2^24 ≈ 1.7e7 steps (reduced model); the paper's grows.

    The filter's predicted-covariance recursion is X' = Q_d + Φ X (I + M X)^-1 Φᵀ with
    M = Σ HᵢᵀRᵢ⁻¹Hᵢ (synchronous sensors; Φ = I for the random-walk rate, also the acceleration
    state). Structure-preserving doubling composes it 2^k times exactly, so 2^24 steps cost 24
    iterations. Checked against the direct recursion for 2^10 steps.
    """
    sim, cal = sync_cal(n=3)
    dt = 0.01
    for mode, rate_model in (('reduced', 'random_walk'), ('paper', 'random_walk'),
                             ('reduced', 'acceleration')):
        m = build_model(cal, 0.1, mode=mode, rate_model=rate_model)
        M = sum(m.H[i].T @ np.linalg.inv(m.R[i]) @ m.H[i] for i in range(cal.n))
        Phi, Q = m.transition(dt)
        Phi = np.eye(m.dim) if Phi is None else Phi
        X = m.P0.copy()
        for _ in range(1 << 10):
            X = Q + Phi @ X @ np.linalg.inv(np.eye(m.dim) + M @ X) @ Phi.T
        A0 = Phi.T   # the doubling's form X' = Q + Aᵀ X (I + G X)⁻¹ A
        Ak, Gk, Hk = _sda(A0, M, Q, 10)
        X10 = Hk + Ak.T @ m.P0 @ np.linalg.inv(np.eye(m.dim) + Gk @ m.P0) @ Ak
        assert np.abs(X10 - X).max() < 1e-6 * np.abs(X).max()
        post = {}
        for k in (20, 24):
            Ak, Gk, Hk = _sda(A0, M, Q, k)
            Xk = Hk + Ak.T @ m.P0 @ np.linalg.inv(np.eye(m.dim) + Gk @ m.P0) @ Ak
            Xp = Xk @ np.linalg.inv(np.eye(m.dim) + M @ Xk)
            assert np.abs(Xp - Xp.T).max() < 1e-12 * np.abs(Xp).max()
            post[k] = 0.5 * (Xp + Xp.T)
        sw = {k: np.sqrt(post[k][m.omega, m.omega].diagonal()) for k in post}
        if mode == 'reduced':
            assert np.linalg.eigvalsh(post[24]).min() > 0
            # bounded and converged: 2^20 and 2^24 steps give the same P
            assert np.abs(post[24] - post[20]).max() < 1e-9 * np.abs(post[24]).max()
            # ν std = the white-noise limit of 3 sensors per sample, N/sqrt(dt·3) (within 2%)
            white = cal.sensors[0].gyro.noise_density / np.sqrt(dt * cal.n)
            assert np.allclose(sw[24], white, rtol=0.02) or rate_model == 'acceleration'
            assert np.all(sw[24] <= white * 1.02)
        else:
            # the common mode is unobservable: the paper's ω variance keeps growing
            assert np.all(sw[24] > 1.1 * sw[20])


def test_white_correlation_stacked_update():
    """With gyro_white_correlation the stacked update uses the correlated R (filterpy, batch)."""
    sim, cal = sync_cal(n=3)
    rho = np.array([[1.0, 0.4, 0.1], [0.4, 1.0, 0.2], [0.1, 0.2, 1.0]])
    cal.gyro_white_correlation = np.broadcast_to(rho, (3, 3, 3)).copy()
    eng = FusionEngine(cal, FusionParams(rate_model='random_walk'))
    s, st, g, a = merged(sim, eng)
    out = eng.process(s, st, g, a)
    m = eng.model
    H = np.vstack([m.H[i] for i in range(3)])
    nd = np.array([c.gyro.noise_density for c in cal.sensors])
    R = np.zeros((9, 9))
    for i in range(3):
        for j in range(3):
            R[3 * i:3 * i + 3, 3 * j:3 * j + 3] = np.diag(rho[i, j] * nd[i] * nd[j] * 100.0)
    assert np.allclose(eng._hr(0b111)[1], R, rtol=1e-12, atol=0)
    kf = KalmanFilter(dim_x=m.dim, dim_z=9)
    kf.x = np.zeros((m.dim, 1))
    kf.P = m.P0.copy()
    kf.F = np.eye(m.dim)
    kf.Q = m.Qc * 0.01
    y = (g - eng.gyro_bias[s]).reshape(-1, 9)
    xs = []
    for k in range(y.shape[0]):
        if k:
            kf.predict()
        kf.update(y[k].reshape(9, 1), R=R, H=H)
        xs.append(kf.x[m.omega, 0].copy())
    assert np.abs(out.omega - np.array(xs)).max() < 1e-9


def test_one_samples_update_by_the_adjugate_equals_the_lu_solve():
    """A 3 x 3 S inverted by its adjugate (filter.inverse3) against LAPACK's LU solve: S⁻¹ to 1e-12
    relative over matrices of condition up to ~1e4 (float64 rounding times the condition), and the
    update's x⁺, P⁺ to 1e-12 relative; an indefinite or non-finite S goes to the solve instead."""
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(500):
        A = rng.normal(size=(3, 3))
        S = A @ A.T + 10 ** rng.uniform(-3, 1) * np.eye(3)
        S = 0.5 * (S + S.T)
        want = np.linalg.solve(S, np.eye(3))
        worst = max(worst, float(np.max(np.abs(inverse3(S) - want)) / np.max(np.abs(want))))
    assert worst < 1e-12, worst
    assert inverse3(np.diag([1.0, -1.0, 1.0])) is None
    assert inverse3(np.full((3, 3), np.nan)) is None
    d = 20
    B = rng.normal(size=(d, d))
    P = B @ B.T * 1e-4 + 1e-6 * np.eye(d)
    H = rng.normal(size=(3, d))
    R = np.diag([4e-6, 5e-6, 6e-6])
    x, y = rng.normal(size=d) * 1e-3, rng.normal(size=3) * 1e-3
    x1, P1, *_ = update_with_inverse(x, P, H, R, y, inverse=True)
    x2, P2, *_ = update_with_inverse(x, P, H, R, y, inverse=False)      # (the LU solve)
    np.testing.assert_allclose(x1, x2, rtol=1e-12, atol=0)
    np.testing.assert_allclose(P1, P2, rtol=1e-12, atol=1e-12 * np.abs(P2).max())
