"""The simulator (core.simulator, core.noise_processes): each IEEE Std 952 term against its Allan formula,
the correlated drivers, the mounting convention, stamps, drops and the config.

Allan deviations are computed with allantools (an independent estimator). Tolerances come from
the equivalent degrees of freedom (EDF) of the overlapping Allan variance (NIST SP 1065,
Table 5): an estimate at averaging factor m is ~ σ²·χ²_edf/edf, so its relative standard
deviation is √(2/edf); pooling C independent sensor-axes divides that by √C. We allow 5 such
standard deviations (a false alarm about once in 10⁶ per check) plus, where stated, a small
systematic allowance for the discrete-time generator.
"""

from __future__ import annotations

import math

import allantools
import numpy as np
import pytest

from virtual_gyro.core.ieee952 import FLICKER
from virtual_gyro.core.noise_processes import allan_deviation_model, allan_variance_model
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.core.units import split_unit_key, to_si
from virtual_gyro.errors import UserError

ZERO_GYRO = {'quantization': 0, 'noise_density': 0, 'bias_instability': 0, 'random_walk': 0,
             'rate_ramp': 0, 'turn_on_bias': 0, 'lsb': 0}
ZERO_ACCEL = {'noise_density': 0, 'random_walk': 0, 'turn_on_bias': 0, 'lsb': 0}


def edf_oavar(n: int, m: np.ndarray, alpha: int) -> np.ndarray:
    """EDF of the overlapping Allan variance (NIST SP 1065 Table 5), N = n + 1 phase points."""
    big_n = n + 1.0
    m = np.asarray(m, dtype=float)
    if alpha == 2:    # white PM (quantization)
        return (big_n + 1) * (big_n - 2 * m) / (2 * (big_n - m))
    if alpha == 0:    # white FM (angle random walk)
        return (3 * (big_n - 1) / (2 * m) - 2 * (big_n - 2) / big_n) * 4 * m**2 / (4 * m**2 + 5)
    if alpha == -1:   # flicker FM (bias instability)
        return np.where(m == 1, 2 * (big_n - 2) ** 2 / (2.3 * big_n - 4.9),
                        5 * big_n**2 / (4 * m * (big_n + 3 * m)))
    if alpha == -2:   # random-walk FM (rate random walk)
        return (big_n - 2) / m * ((big_n - 1) ** 2 - 3 * m * (big_n - 1) + 4 * m**2) / (big_n - 3) ** 2
    raise ValueError(alpha)


def pooled_avar(series: list[np.ndarray], rate: float, taus: np.ndarray) -> np.ndarray:
    """Mean overlapping Allan variance over independent channels (allantools.oadev)."""
    out = []
    for y in series:
        t, ad, _, _ = allantools.oadev(y, rate=rate, data_type='freq', taus=taus)
        assert np.allclose(t, taus)
        out.append(ad**2)
    return np.mean(out, axis=0)


def run_term(gyro: dict, rate: float, duration: float, sensors: int = 4, seed: int = 1,
             **top) -> tuple[list[np.ndarray], SimulationConfig]:
    zero = {k: v for k, v in ZERO_GYRO.items() if k not in {split_unit_key(g)[0] for g in gyro}}
    d = {'sensor_count': sensors, 'duration_s': duration,
         'defaults': {'rate_hz': rate, 'gyro': {**zero, **gyro}, 'accel': ZERO_ACCEL}, **top}
    cfg = SimulationConfig.from_dict(d)
    sim = simulate_array(cfg, seed)
    return [s.gyro[:, a] for s in sim.sensors for a in range(3)], cfg


def check_term(channels: list[np.ndarray], rate: float, taus: np.ndarray, model: np.ndarray,
               alpha: int, systematic: float = 0.0) -> np.ndarray:
    avar = pooled_avar(channels, rate, taus)
    edf = edf_oavar(len(channels[0]), np.round(taus * rate), alpha) * len(channels)
    sd = np.sqrt(2.0 / edf)  # relative standard deviation of the pooled Allan variance
    ratio = avar / model
    assert np.all(np.abs(ratio - 1.0) <= 5.0 * sd + systematic), (taus, ratio, sd)
    return ratio


def test_allan_model_terms() -> None:
    tau = np.array([0.01, 1.0, 100.0])
    assert np.allclose(allan_deviation_model(tau, Q=2.0), math.sqrt(3) * 2.0 / tau)
    assert np.allclose(allan_deviation_model(tau, N=2.0), 2.0 / np.sqrt(tau))
    assert np.allclose(allan_deviation_model(tau, B=2.0), 0.6643 * 2.0, rtol=1e-4)
    assert np.allclose(allan_deviation_model(tau, K=2.0), 2.0 * np.sqrt(tau / 3))
    assert np.allclose(allan_deviation_model(tau, R=2.0), 2.0 * tau / math.sqrt(2))
    total = allan_variance_model(tau, 1, 2, 3, 4, 5)
    parts = sum(allan_variance_model(tau, **{k: v}) for k, v in zip('QNBKR', (1, 2, 3, 4, 5), strict=True))
    assert np.allclose(total, parts)


def test_angle_random_walk_alone() -> None:
    n_si = to_si(0.36, 'deg_per_sqrt_h')
    ch, _ = run_term({'noise_density_deg_per_sqrt_h': 0.36}, rate=100.0, duration=1000.0)
    taus = np.array([0.01, 0.1, 1.0, 10.0])
    check_term(ch, 100.0, taus, allan_variance_model(taus, N=n_si), alpha=0)


def test_bias_instability_is_flicker_with_flat_floor() -> None:
    b_si = to_si(7.5, 'deg_per_h')
    ch, _ = run_term({'bias_instability_deg_per_h': 7.5}, rate=10.0, duration=4000.0)
    # flat over two decades; 2% systematic allowance for the FFT generator's band edges
    # (measured: within 1% from 10 to 1000 samples over 300 realizations)
    taus = np.array([1.0, 3.0, 10.0, 30.0, 100.0])
    ratio = check_term(ch, 10.0, taus, np.full(taus.size, FLICKER * b_si**2), alpha=-1,
                       systematic=0.02)
    # a first-order Gauss-Markov process would rise as √τ then fall as 1/√τ: not flat
    assert np.ptp(np.sqrt(ratio[:3])) < 0.05


def test_rate_random_walk_alone() -> None:
    k_si = to_si(27.0, 'deg_per_h_per_sqrt_h')
    ch, _ = run_term({'random_walk_deg_per_h_per_sqrt_h': 27.0}, rate=10.0, duration=20000.0, sensors=8)
    taus = np.array([10.0, 100.0, 300.0])
    check_term(ch, 10.0, taus, allan_variance_model(taus, K=k_si), alpha=-2)


def test_rate_ramp_alone_is_exact() -> None:
    r_si = to_si(34.0, 'deg_per_h2')
    ch, _ = run_term({'rate_ramp_deg_per_h2': 34.0}, rate=10.0, duration=2000.0, sensors=2)
    taus = np.array([1.0, 10.0, 100.0])
    avar = pooled_avar(ch, 10.0, taus)
    # deterministic: a bin average of a line is its midpoint value, so σ = Rτ/√2 exactly
    assert np.allclose(avar, allan_variance_model(taus, R=r_si), rtol=1e-6)
    slopes = np.array([np.polyfit(np.arange(c.size) / 10.0, c, 1)[0] for c in ch])
    assert np.allclose(np.abs(slopes), r_si, rtol=1e-9)


def test_quantization_alone() -> None:
    q_si = to_si(2.0, 'arcsec')
    ch, _ = run_term({'quantization_arcsec': 2.0}, rate=100.0, duration=200.0)
    taus = np.array([0.01, 0.1, 1.0])
    check_term(ch, 100.0, taus, allan_variance_model(taus, Q=q_si), alpha=2)


def test_turn_on_bias_and_lsb() -> None:
    ch, cfg = run_term({'turn_on_bias_deg_per_s': 0.5, 'lsb_deg_per_s': 0.01,
                        'noise_density_deg_per_sqrt_h': 0.36}, rate=100.0, duration=20.0, sensors=16)
    lsb = to_si(0.01, 'deg_per_s')
    steps = np.concatenate(ch) / lsb
    assert np.allclose(steps, np.round(steps), atol=1e-6)
    # 48 drawn biases of 1-sigma 0.5 deg/s: the sample std is within 5/sqrt(2*48) = 51% relative
    means = np.array([c.mean() for c in ch])
    assert abs(means.std() / to_si(0.5, 'deg_per_s') - 1.0) < 5.0 / math.sqrt(2 * 48)


def _rrw_increments(sim, sensor: int, axis: int, every: int = 1) -> np.ndarray:
    return np.diff(sim.components[sensor]['random_walk'][::every, axis])


def _fisher_ok(x: np.ndarray, y: np.ndarray, rho: float) -> float:
    """Assert the sample correlation matches rho: Fisher z, standard error 1/sqrt(n-3), 5 SE."""
    r = float(np.corrcoef(x, y)[0, 1])
    se = 1.0 / math.sqrt(x.size - 3)
    assert abs(math.atanh(r) - math.atanh(rho)) < 5.0 * se, (r, rho, se)
    return r


def test_rate_random_walk_correlation_scalar() -> None:
    cfg = SimulationConfig.from_dict({
        'sensor_count': 4, 'duration_s': 600.0, 'random_walk_correlation': 0.6,
        'defaults': {'gyro': {**ZERO_GYRO, 'random_walk': 1e-4}, 'accel': ZERO_ACCEL}})
    sim = simulate_array(cfg, 3, keep_components=True)
    for a in range(3):
        for i in range(4):
            for j in range(i + 1, 4):
                _fisher_ok(_rrw_increments(sim, i, a), _rrw_increments(sim, j, a), 0.6)


def test_rate_random_walk_correlation_matrix_per_axis() -> None:
    mx = [[1, 0.8, 0.2], [0.8, 1, -0.3], [0.2, -0.3, 1]]
    mz = [[1, -0.4, -0.4], [-0.4, 1, -0.4], [-0.4, -0.4, 1]]
    cfg = SimulationConfig.from_dict({
        'sensor_count': 3, 'duration_s': 300.0,
        'random_walk_correlation': {'x': mx, 'y': np.eye(3).tolist(), 'z': mz},
        'defaults': {'gyro': {**ZERO_GYRO, 'random_walk': 1e-4}, 'accel': ZERO_ACCEL}})
    sim = simulate_array(cfg, 4, keep_components=True)
    for a, mat in enumerate((mx, np.eye(3), mz)):
        for i in range(3):
            for j in range(i + 1, 3):
                _fisher_ok(_rrw_increments(sim, i, a), _rrw_increments(sim, j, a), float(mat[i][j]))


def test_rate_random_walk_correlation_across_rates() -> None:
    # 100 and 125 Hz share an instant every 40 ms: increments between shared instants carry rho
    cfg = SimulationConfig.from_dict({
        'sensor_count': 2, 'duration_s': 600.0, 'random_walk_correlation': 0.7,
        'defaults': {'gyro': {**ZERO_GYRO, 'random_walk': 1e-4}, 'accel': ZERO_ACCEL},
        'sensors': [{'rate_hz': 100}, {'rate_hz': 125}]})
    sim = simulate_array(cfg, 5, keep_components=True)
    assert np.array_equal(sim.sample_time_ns[0][::4], sim.sample_time_ns[1][::5][:15000])
    for a in range(3):
        x = _rrw_increments(sim, 0, a, every=4)
        y = _rrw_increments(sim, 1, a, every=5)[:x.size]
        _fisher_ok(x, y, 0.7)


def test_bad_correlation_is_refused() -> None:
    with pytest.raises(UserError, match='positive semidefinite'):
        SimulationConfig.from_dict({'sensor_count': 4, 'random_walk_correlation': -0.5}, 'c.yaml')
    with pytest.raises(UserError, match='c.yaml: key random_walk_correlation.*3x3'):
        SimulationConfig.from_dict({'sensor_count': 3, 'random_walk_correlation': [[1, 0], [0, 1]]},
                                   'c.yaml')


def quat_matrix(q) -> np.ndarray:
    """R(q), [w, x, y, z], written out (independent of scipy)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


ROTATIONS = [[1, 0, 0, 0], [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], [0, 1, 0, 0],
             [0.9396926207859084, 0.0914087284685044, 0.1828174569370088, 0.2742261854055132]]


def noise_free(profile, duration=30.0, rates=(100, 100, 125, 125), **top) -> SimulationConfig:
    return SimulationConfig.from_dict({
        'sensor_count': 4, 'duration_s': duration, 'profile': profile, **top,
        'defaults': {'gyro': ZERO_GYRO, 'accel': ZERO_ACCEL},
        'sensors': [{'rotation': q, 'rate_hz': r, 'phase_s': 0.001 * i}
                    for i, (q, r) in enumerate(zip(ROTATIONS, rates, strict=True))]})


def test_rotation_convention_on_noise_free_dynamic_run() -> None:
    cfg = noise_free('dynamic')
    sim = simulate_array(cfg, 0)
    g = cfg.gravity
    for i, s in enumerate(sim.sensors):
        r = quat_matrix(ROTATIONS[i])
        t = (sim.sample_time_ns[i] - sim.sample_time_ns[0][0]) * 1e-9
        omega_body = cfg.profile.omega(t)
        assert np.allclose(s.gyro @ r.T, omega_body, atol=1e-13, rtol=0)  # ω_body = R(q)·y_sensor
        f_body = s.accel @ r.T
        assert np.allclose(np.linalg.norm(f_body, axis=1), g, atol=1e-9)
    # a hand case: turned 90° about z, a body rate about x reads as -y in the sensor
    sim = simulate_array(noise_free({'type': 'static', 'rate': [1.0, 0, 0]}, duration=1.0), 0)
    assert np.allclose(sim.sensors[1].gyro, [0.0, -1.0, 0.0], atol=1e-15)
    assert np.allclose(sim.sensors[0].accel[0], [0.0, 0.0, g])  # level at t = 0
    # the body turns about x at 1 rad/s: f_body = g [0, sin t, cos t]; sensor 2 is upside down
    t2 = (sim.sample_time_ns[2] - sim.sample_time_ns[0][0]) * 1e-9
    expect = g * np.stack([0 * t2, np.sin(t2), np.cos(t2)], axis=1)
    assert np.allclose(sim.sensors[2].accel, expect * [1, -1, -1], atol=1e-6)


def test_truth_specific_force_follows_attitude() -> None:
    # rotation about x only: θ(t) = A/(2πf)(1 - cos 2πft), f_body = g [0, sin θ, cos θ]
    amp, freq = math.radians(30.0), 0.2
    cfg = noise_free({'type': 'dynamic', 'components': [{'axis': 'x', 'amplitude': amp,
                                                          'frequency_hz': freq}]}, duration=60.0)
    sim = simulate_array(cfg, 0)
    t = sim.truth.t
    theta = amp / (2 * math.pi * freq) * (1 - np.cos(2 * math.pi * freq * t))
    expect = cfg.gravity * np.stack([np.zeros_like(t), np.sin(theta), np.cos(theta)], axis=1)
    # midpoint-rule attitude: error O(ω̈ dt²) per step, ~1e-7 rad over the run
    assert np.allclose(sim.truth.accel, expect, atol=1e-5)
    assert sim.truth.topic == '/truth/imu' and np.allclose(sim.truth.gyro[:, 1:], 0.0)


def test_csv_profile_is_interpolated(tmp_path) -> None:
    p = tmp_path / 'prof.csv'
    t = np.linspace(0.0, 12.0, 13)
    w = np.stack([np.sin(t), np.cos(t), t / 10], axis=1)
    rows = ['t,wx_deg_per_s,wy_deg_per_s,wz_deg_per_s'] + [
        f'{a},{b},{c},{d}' for a, (b, c, d) in zip(t, np.degrees(w), strict=True)]
    p.write_text('\n'.join(rows) + '\n')
    cfg = noise_free(str(p), duration=10.0)
    sim = simulate_array(cfg, 0)
    ts = (sim.sample_time_ns[0] - sim.sample_time_ns[0][0]) * 1e-9
    expect = np.stack([np.interp(ts, t, w[:, a]) for a in range(3)], axis=1)
    assert np.allclose(sim.sensors[0].gyro, expect, atol=1e-12)
    with pytest.raises(UserError, match='covers 0..12 s'):
        noise_free(str(p), duration=20.0)


def test_stamps_offsets_and_jitter() -> None:
    start = 1_700_000_000_000_000_000
    sim = simulate_array(SimulationConfig.from_dict({'sensor_count': 3, 'duration_s': 10.0}), 0)
    # jitter 0 and equal rates: all sensors share identical stamps on the nominal grid
    grid = start + np.arange(1000) * 10_000_000
    for s in sim.sensors:
        assert np.array_equal(s.stamp_ns, grid) and np.array_equal(s.recv_ns, grid)
    cfg = SimulationConfig.from_dict({
        'sensor_count': 2, 'duration_s': 200.0,
        'sensors': [{'time_offset_s': 0.004, 'phase_s': 0.002, 'latency_s': 0.001},
                    {'jitter_s': 1e-4, 'time_offset_s': -0.003, 'rate_hz': 125}]})
    sim = simulate_array(cfg, 0)
    s0, s1 = sim.sensors
    t0 = sim.sample_time_ns[0]
    assert np.array_equal(t0, start + 2_000_000 + np.arange(20000) * 10_000_000)
    assert np.array_equal(s0.stamp_ns, t0 - 4_000_000)      # header + time_offset = body time
    assert np.array_equal(s0.recv_ns, t0 + 1_000_000)
    err = (s1.stamp_ns - (sim.sample_time_ns[1] + 3_000_000)) * 1e-9
    n = err.size
    # sample std of n Gaussian draws: relative SE 1/sqrt(2n); mean: SE sigma/sqrt(n)
    assert abs(err.std() / 1e-4 - 1.0) < 5.0 / math.sqrt(2 * n)
    assert abs(err.mean()) < 5.0 * 1e-4 / math.sqrt(n)


def test_drop_probability() -> None:
    p = 0.05
    cfg = SimulationConfig.from_dict({'sensor_count': 4, 'duration_s': 100.0,
                                      'defaults': {'drop_probability': p}})
    sim = simulate_array(cfg, 7)
    total = sum(x.samples for x in sim.params)
    dropped = sum(x.dropped for x in sim.params)
    assert dropped == total - sum(len(s) for s in sim.sensors)
    # binomial count: 5 standard deviations
    assert abs(dropped - total * p) < 5.0 * math.sqrt(total * p * (1 - p))
    for s, t in zip(sim.sensors, sim.sample_time_ns, strict=True):
        assert np.array_equal(s.stamp_ns, t)  # survivors keep their own stamps
        assert np.all(np.diff(t) % 10_000_000 == 0)


def test_sensor_streams_do_not_depend_on_array_size() -> None:
    small = simulate_array(SimulationConfig.from_dict({'sensor_count': 2, 'duration_s': 5.0,
                                                       'random_walk_correlation': 0.0}), 9,
                           keep_components=True)
    big = simulate_array(SimulationConfig.from_dict({'sensor_count': 5, 'duration_s': 5.0}), 9,
                         keep_components=True)
    for k in ('white', 'flicker', 'ramp'):
        assert np.array_equal(small.components[1][k], big.components[1][k])
    again = simulate_array(SimulationConfig.from_dict({'sensor_count': 2, 'duration_s': 5.0}), 9)
    assert np.array_equal(again.sensors[1].gyro, small.sensors[1].gyro)


def test_defaults_are_table1() -> None:
    cfg = SimulationConfig.from_dict({})
    assert cfg.n == 16 and cfg.duration_s == 3600.0 and cfg.profile.kind == 'static'
    g = cfg.sensors[0].gyro
    assert np.allclose(g.noise_density, 0.36 * math.pi / 180 / 60)
    assert np.allclose(g.bias_instability, 7.5 * math.pi / 180 / 3600)
    assert np.allclose(g.random_walk, 27 * math.pi / 180 / 3600 / 60)
    assert np.allclose(g.rate_ramp, 34 * math.pi / 180 / 3600**2)
    assert all(s.rate_hz == 100.0 and np.array_equal(s.rotation, [1, 0, 0, 0]) for s in cfg.sensors)
    assert np.array_equal(cfg.random_walk_correlation, np.broadcast_to(np.eye(16), (3, 16, 16)))


def test_unit_keys_equal_si_keys_and_round_trip() -> None:
    a = SimulationConfig.from_dict({'defaults': {'gyro': {'noise_density_deg_per_sqrt_h': 0.36,
                                                          'bias_instability_deg_per_h': [1, 2, 3]}},
                                    'duration_s': 10})
    b = SimulationConfig.from_dict({'defaults': {'gyro': {'noise_density': to_si(0.36, 'deg_per_sqrt_h'),
                                                          'bias_instability': to_si([1, 2, 3], 'deg_per_h')}},
                                    'duration': 10})
    assert np.allclose(a.sensors[3].gyro.bias_instability, b.sensors[3].gyro.bias_instability, rtol=1e-15)
    assert np.allclose(a.sensors[3].gyro.noise_density, b.sensors[3].gyro.noise_density, rtol=1e-15)
    c = SimulationConfig.from_dict(noise_free('dynamic').to_dict())
    assert c.to_dict() == noise_free('dynamic').to_dict()


@pytest.mark.parametrize(('doc', 'match'), [
    ({'defaults': {'gyro': {'noise_densty': 1}}}, r'cfg.yaml: key defaults.gyro.noise_densty: unknown'),
    ({'bogus': 1}, r'cfg.yaml: key bogus: unknown key'),
    ({'defaults': {'gyro': {'noise_density': -1.0}}}, r'key defaults.gyro.noise_density: must be >= 0'),
    ({'defaults': {'gyro': {'noise_density_deg_per_h': 1.0}}}, r'unit deg_per_h does not fit'),
    ({'defaults': {'gyro': {'noise_density': 1, 'noise_density_deg_per_sqrt_h': 1}}}, 'given twice'),
    ({'sensors': [{'rotation': [1, 1, 0, 0]}]}, r'sensors\[0\].rotation: .*unit norm'),
    ({'sensors': [{'rate_hz': 0}]}, r'sensors\[0\].rate_hz: must be > 0'),
    ({'profile': {'type': 'wobbly'}}, r'profile.type'),
    ({'sensor_count': 1, 'sensors': [{}, {}]}, r'2 per-sensor entries for 1 sensors'),
])
def test_bad_config_names_file_and_key(doc, match) -> None:
    with pytest.raises(UserError, match=match):
        SimulationConfig.from_dict(doc, 'cfg.yaml')


def test_accelerometer_white_noise_and_random_walk() -> None:
    vrw, arw = to_si(100.0, 'ug_per_sqrt_hz'), 1e-3
    for accel, taus, model, alpha in (
            ({'noise_density_ug_per_sqrt_hz': 100.0}, np.array([0.1, 1.0, 10.0]),
             lambda t: vrw**2 / t, 0),
            ({'random_walk_m_per_s3_per_sqrt_hz': arw}, np.array([10.0, 100.0]),
             lambda t: arw**2 * t / 3, -2)):
        zero = {k: v for k, v in ZERO_ACCEL.items() if k not in {split_unit_key(a)[0] for a in accel}}
        cfg = SimulationConfig.from_dict({'sensor_count': 4, 'duration_s': 3000.0, 'defaults': {
            'rate_hz': 10.0, 'gyro': ZERO_GYRO, 'accel': {**zero, **accel}}})
        sim = simulate_array(cfg, 11)
        g = np.array([0.0, 0.0, cfg.gravity])
        ch = [s.accel[:, a] - g[a] for s in sim.sensors for a in range(3)]
        check_term(ch, 10.0, taus, model(taus), alpha=alpha)
