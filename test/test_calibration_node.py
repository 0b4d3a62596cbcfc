"""calibration_node, run as the installed executable on real rosbag2 files: output, options,
timing report, and every bad input (one-line error or warning + skip, no traceback, no file)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from virtual_gyro.core.calibration import load_calibration
from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.io.bag import write_imu_bag

PROG = 'calibration_node'


def _run(exe, *args, check_rc=None):
    p = subprocess.run([exe(PROG), *map(str, args)], capture_output=True, text=True, timeout=120)
    assert 'Traceback' not in p.stderr, p.stderr
    if check_rc is not None:
        assert p.returncode == check_rc, (p.returncode, p.stdout[-2000:], p.stderr[-2000:])
    return p


def _assert_one_line_error(p, *words):
    assert p.returncode != 0
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith(f'{PROG}: error:')]
    assert len(errors) == 1, p.stderr
    for w in words:
        assert w in errors[0], (w, errors[0])


def _no_output(out: Path):
    assert not out.exists()
    assert not list(out.parent.glob(f'.{out.name}.*')), 'temporary left behind'


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory, exe):
    """3 static gyros, 300 s at 100 Hz, from the installed ``simulate``."""
    d = tmp_path_factory.mktemp('sim') / 'bag'
    subprocess.run([exe('simulate'), str(d), '--sensors', '3', '--duration', '300', '--seed', '4', '--quiet'],
                   check=True, capture_output=True, timeout=120)
    return d


def _series(n_sensors=2, duration=60.0, seed=0, **cfg):
    c = SimulationConfig.from_dict({'sensor_count': n_sensors, 'duration': duration, **cfg})
    return simulate_array(c, seed=seed).sensors


def test_full_run_yaml_plot_kalibr_table(exe, sim_bag, tmp_path):
    out = tmp_path / 'cal.yaml'
    png = tmp_path / 'allan.png'
    kal = tmp_path / 'kalibr'
    p = _run(exe, sim_bag, '--output', out, '--plot', png, '--kalibr-dir', kal, check_rc=0)
    cal = load_calibration(out)  # the schema validates it (PSD correlations, shapes, units)
    assert [s.topic for s in cal.sensors] == ['/imu0/data', '/imu1/data', '/imu2/data']
    truth = yaml.safe_load((sim_bag / 'simulation.yaml').read_text())
    n_true = np.array([s['gyro']['noise_density'] for s in truth['sensors']])
    n_fit = np.array([s.gyro.noise_density for s in cal.sensors])
    # N from 300 s at 100 Hz: sd per fit ~1% (EDF ~ 3e4 at τ = dt); 5% is > 4 sd
    np.testing.assert_allclose(n_fit, n_true, rtol=0.05)
    for s in cal.sensors:
        assert s.rate_hz == pytest.approx(100.0, rel=1e-6)
        iv = s.gyro.interval_95['noise_density']
        # (closed: the curve match may move a value to its interval's edge, core.curve_match)
        assert np.all(iv[:, 0] <= s.gyro.noise_density) and np.all(s.gyro.noise_density <= iv[:, 1])
        # K is not resolved in 300 s: resolved false, the interval [0, bound], the best estimate inside
        assert np.all(s.gyro.upper_bound('random_walk')) and not s.gyro.resolved['random_walk'].any()
        iv = s.gyro.interval_95['random_walk']
        assert np.all(iv[:, 0] == 0) and np.all(s.gyro.random_walk <= iv[:, 1])
    assert cal.gyro_random_walk_correlation.shape == (3, 3, 3)
    assert cal.extra['timing']['/imu0/data']['action'] == 'none'
    assert 'static' in ' '.join(cal.notes) or 'not estimable' in ' '.join(cal.notes)
    # the Kalibr files
    files = sorted(kal.glob('*.yaml'))
    assert len(files) == 3
    k0 = yaml.safe_load(files[0].read_text())
    assert set(k0) == {'rostopic', 'update_rate', 'accelerometer_noise_density', 'accelerometer_random_walk',
                       'gyroscope_noise_density', 'gyroscope_random_walk'}
    assert k0['gyroscope_noise_density'] == pytest.approx(float(np.max(cal.sensors[0].gyro.noise_density)))
    # the plot
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 20_000
    # the table: paper units, summary, timing
    for word in ('N [deg/sqrt(h)]', 'B [deg/h]', 'K [deg/h/sqrt(h)]', 'R [deg/h^2]', 'BS 1s [deg/h]',
                 'array summary', 'timing (from header stamps)', '100.0000 Hz from stamps', 'used as is'):
        assert word in p.stdout, word
    assert '/truth/imu' in p.stderr  # the truth topic is named and skipped


def test_terms_start_end(exe, sim_bag, tmp_path):
    out = tmp_path / 'nk.yaml'
    _run(exe, sim_bag, '--topics', '/imu1/data', '--terms', 'N,K', '--start', '10', '--end', '130',
         '--output', out, '--quiet', check_rc=0)
    cal = load_calibration(out)
    assert [s.topic for s in cal.sensors] == ['/imu1/data']
    g = cal.sensors[0].gyro
    assert np.all(g.quantization == 0) and np.all(g.bias_instability == 0) and np.all(g.rate_ramp == 0)
    assert np.all(g.noise_density > 0)
    assert cal.source['duration_s'] == pytest.approx(120.0, abs=0.02)
    assert cal.extra['fit']['terms'] == ['N', 'K']


def test_drops_and_jitter_are_reported(exe, tmp_path):
    bag = tmp_path / 'drops'
    series = _series(2, 120.0, seed=1, defaults={'drop_probability': 0.002, 'jitter': 1e-4})
    write_imu_bag(bag, series)
    out = tmp_path / 'drops.yaml'
    p = _run(exe, bag, '--output', out, check_rc=0)
    t = load_calibration(out).extra['timing']['/imu0/data']
    dropped = 12_000 - len(series[0])
    assert t['dropped'] == dropped > 0
    assert t['action'] == 'resampled' and t['interpolated'] == dropped
    assert t['jitter_s'] == pytest.approx(1e-4, rel=0.1)  # 12k residuals: sd of the std ~0.7%
    assert 'resampled' in p.stdout


def test_bad_topic_skipped_rest_used(exe, tmp_path):
    # one topic with 5% of its stamps out of order and one with NaN in 5 messages: the first is
    # skipped with a warning, the second keeps its good messages
    s = _series(3, 60.0, seed=2)
    st = s[1].stamp_ns.copy()
    st[::20] = st[0]
    s[1] = ImuSeries(topic=s[1].topic, frame_id=s[1].frame_id, stamp_ns=st, gyro=s[1].gyro, accel=s[1].accel,
                     recv_ns=s[1].recv_ns)
    bag = tmp_path / 'mixed'
    write_imu_bag(bag, s)
    out = tmp_path / 'mixed.yaml'
    p = _run(exe, bag, '--output', out, '--quiet', check_rc=0)
    assert 'warning: /imu1/data: header stamps are not monotonic' in p.stderr
    assert [x.topic for x in load_calibration(out).sensors] == ['/imu0/data', '/imu2/data']


def _nan_bag(path: Path, n_bad: int, n: int = 3000):
    """A bag written with rosbags' own writer (ours refuses NaN): /imu0/data, NaN in n_bad msgs."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    imu_t = ts.types['sensor_msgs/msg/Imu']
    hdr_t = ts.types['std_msgs/msg/Header']
    time_t = ts.types['builtin_interfaces/msg/Time']
    v3 = ts.types['geometry_msgs/msg/Vector3']
    quat = ts.types['geometry_msgs/msg/Quaternion']
    rng = np.random.default_rng(0)
    cov = np.zeros(9)
    # SQLite3 on purpose: this also covers reading a rosbags-written SQLite3 bag end to end
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection('/imu0/data', imu_t.__msgtype__, typestore=ts)
        for k in range(n):
            t = 1_700_000_000_000_000_000 + k * 10_000_000
            g = rng.standard_normal(3) * 1e-3
            if n_bad and k % (n // n_bad) == n // n_bad // 2:  # never the first or last
                g[1] = np.nan
            msg = imu_t(header=hdr_t(stamp=time_t(sec=t // 10**9, nanosec=t % 10**9), frame_id='imu0'),
                        orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=cov,
                        angular_velocity=v3(x=g[0], y=g[1], z=g[2]), angular_velocity_covariance=cov,
                        linear_acceleration=v3(x=0.0, y=0.0, z=9.8), linear_acceleration_covariance=cov)
            w.write(conn, t, ts.serialize_cdr(msg, imu_t.__msgtype__))


def test_nan_samples(exe, tmp_path):
    few = tmp_path / 'nan_few'
    _nan_bag(few, 5)
    out = tmp_path / 'few.yaml'
    p = _run(exe, few, '--output', out, '--quiet', check_rc=0)
    assert '5 messages with NaN/Inf samples dropped' in p.stderr
    assert load_calibration(out).extra['timing']['/imu0/data']['dropped'] == 5
    many = tmp_path / 'nan_many'
    _nan_bag(many, 1000)
    out = tmp_path / 'many.yaml'
    p = _run(exe, many, '--output', out)
    _assert_one_line_error(p, '/imu0/data', 'NaN')
    _no_output(out)


def test_bad_inputs_one_line_errors(exe, sim_bag, tmp_path):
    out = tmp_path / 'x.yaml'
    # nonexistent, empty directory, corrupt file
    _assert_one_line_error(_run(exe, tmp_path / 'nope', '-o', out), 'nope')
    (tmp_path / 'empty').mkdir()
    _assert_one_line_error(_run(exe, tmp_path / 'empty', '-o', out), 'empty')
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'\x89MCAP0\r\n' + bytes(100))
    _assert_one_line_error(_run(exe, junk, '-o', out), 'junk.mcap')
    # no Imu topic at all
    vec = tmp_path / 'vec'
    st = 1_700_000_000_000_000_000 + np.arange(100) * 10_000_000
    write_imu_bag(vec, [], vectors=[Vector3Series('/v', 'f', st, np.zeros((100, 3)))])
    _assert_one_line_error(_run(exe, vec, '-o', out), 'no sensor_msgs/msg/Imu topics')
    # an unknown topic
    _assert_one_line_error(_run(exe, sim_bag, '--topics', '/imu9/data', '-o', out), '/imu9/data')
    # too short for the analysis
    short = tmp_path / 'short'
    write_imu_bag(short, _series(1, 1.0))
    _assert_one_line_error(_run(exe, short, '-o', out), 'too short')
    # every stamp out of order
    s = _series(1, 30.0)[0]
    rev = tmp_path / 'rev'
    write_imu_bag(rev, [ImuSeries(topic=s.topic, frame_id=s.frame_id, stamp_ns=s.stamp_ns[::-1].copy(),
                                  gyro=s.gyro, accel=s.accel, recv_ns=s.recv_ns)])
    _assert_one_line_error(_run(exe, rev, '-o', out), 'not monotonic')
    # unwritable outputs: checked before the analysis
    _assert_one_line_error(_run(exe, sim_bag, '-o', '/proc/cal.yaml'), '/proc/cal.yaml')
    _assert_one_line_error(_run(exe, sim_bag, '--plot', tmp_path / 'no' / 'p.png'), 'does not exist')
    _assert_one_line_error(_run(exe, sim_bag, '--terms', 'N,Z'), '--terms')
    _no_output(out)


def test_dynamic_bag_mounting_into_yaml(exe, tmp_path):
    # a dynamic array with known mountings and stamp offsets: the YAML carries them (the
    # issue's bars: 1° and one sample period, 10 ms)
    q = [np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.7071067811865476, -0.7071067811865476, 0.0]),
         np.array([0.9238795325112867, 0.0, 0.0, 0.3826834323650898])]
    offsets = [0.0, 0.02, -0.035]
    c = SimulationConfig.from_dict({'sensor_count': 3, 'duration': 60.0, 'profile': 'dynamic'})
    for s, qi, oi in zip(c.sensors, q, offsets, strict=True):
        s.rotation, s.time_offset_s = qi, oi
    bag = tmp_path / 'dyn'
    write_imu_bag(bag, simulate_array(c, seed=3).sensors)
    out = tmp_path / 'dyn.yaml'
    p = _run(exe, bag, '--output', out, check_rc=0)
    cal = load_calibration(out)
    from virtual_gyro.core.mounting import rotation_angle_deg

    for s, qi, oi in zip(cal.sensors, q, offsets, strict=True):
        assert rotation_angle_deg(s.rotation, qi) < 1.0
        assert abs(s.time_offset_s - oi) < 0.01
    assert cal.extra['mounting']['/imu1/data']['estimated'] is True
    assert 'recording has motion' in p.stderr  # the noise terms are flagged as motion-affected


def _still_motion_still(tmp_path, seed=11):
    """4 gyros (3 mountings), still 60 s, turned by hand for 40 s (≈ 1 rad/s), still 60 s, 100 Hz."""
    t = np.arange(0.0, 160.0, 0.005)
    on = (t >= 60) & (t < 100)
    ramp = np.clip(np.minimum(t - 60, 100 - t), 0, 1)         # 1-s fade in and out
    w = np.stack([np.sin(2 * np.pi * 0.5 * t), np.sin(2 * np.pi * 0.3 * t + 1),
                  np.cos(2 * np.pi * 0.4 * t)], axis=1)
    w *= (on * ramp)[:, None]
    prof = tmp_path / 'profile.csv'
    np.savetxt(prof, np.column_stack([t, w]), delimiter=',', header='t,wx,wy,wz', comments='')
    q = [np.array([1.0, 0, 0, 0]), np.array([0.0, 0.7071067811865476, -0.7071067811865476, 0.0]),
         np.array([0.9238795325112867, 0.0, 0.0, 0.3826834323650898]), np.array([1.0, 0, 0, 0])]
    c = SimulationConfig.from_dict({'sensor_count': 4, 'duration': 159.0,
                                    'profile': {'type': 'file', 'file': str(prof)}}, rate_hz=100.0)
    for s, qi in zip(c.sensors, q, strict=True):
        s.rotation = qi
    return simulate_array(c, seed=seed), q


def test_still_stretches_by_majority_when_one_sensor_vibrates(exe, tmp_path):
    """The still stretches are the times most sensors call still: sensor 0 on a mount vibrating at
    7 Hz (0.01 rad/s on x, ≈ 7× its per-sample noise in every 1-s window) is never still by itself,
    yet the other three find the two 60-s holds (as calibration with sensor 0's verdict alone
    would not: it would take the noise from the whole recording, motion included)."""
    from dataclasses import replace
    sim, _q = _still_motion_still(tmp_path)
    s0 = sim.sensors[0]
    tt = (s0.stamp_ns - s0.stamp_ns[0]) * 1e-9
    g = s0.gyro.copy()
    g[:, 0] += 0.01 * np.sin(2 * np.pi * 7.0 * tt)
    sensors = [replace(s0, gyro=g), *sim.sensors[1:]]
    bag = tmp_path / 'vibrating'
    write_imu_bag(bag, sensors)
    out = tmp_path / 'vibrating.yaml'
    p = _run(exe, bag, '--output', out, check_rc=0)
    assert 'still stretches' in p.stderr
    cal = load_calibration(out)
    stretches = cal.extra['still_stretches_s']
    assert len(stretches) == 2 and sum(b - a for a, b in stretches) > 100
    off = ~np.eye(3, dtype=bool)            # the three steady sensors: no common motion in them
    assert np.abs(cal.gyro_white_correlation[:, 1:, 1:][:, off]).max() < 0.06


def test_motion_then_still_noise_from_the_still_stretches(exe, tmp_path):
    """Still 60 s, turned by hand for 40 s (≈ 1 rad/s), still 60 s: the mounting comes from the
    motion, the noise terms and correlations from the 2 still stretches. The common motion is
    ~1000× the white noise (σ ≈ 1e-3 rad/s per sample): had it entered the analysis, every white
    correlation would be ≈ 1 and N far off. Truth: uncorrelated white noise, N = 0.36 °/√h.
    With ~110 s of 100 Hz data the sd of a correlation estimate is ≈ 0.01; |ρ| < 0.06 is 6 sd.
    The Allan fit of N has a few % of uncertainty here: ±10% is > 3 sd."""
    sim, q = _still_motion_still(tmp_path)
    bag = tmp_path / 'mixed'
    write_imu_bag(bag, sim.sensors)
    out = tmp_path / 'mixed.yaml'
    p = _run(exe, bag, '--output', out, check_rc=0)
    assert 'still stretches' in p.stderr
    cal = load_calibration(out)
    from virtual_gyro.core.mounting import rotation_angle_deg
    for s, qi, truth in zip(cal.sensors, q, sim.params, strict=True):
        assert rotation_angle_deg(s.rotation, qi) < 1.0
        np.testing.assert_allclose(s.gyro.noise_density, truth.config.gyro.noise_density, rtol=0.10)
    off = ~np.eye(4, dtype=bool)
    assert np.abs(cal.gyro_white_correlation[:, off]).max() < 0.06
    stretches = cal.extra['still_stretches_s']
    assert len(stretches) == 2 and sum(b - a for a, b in stretches) > 100
