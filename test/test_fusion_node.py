"""The installed ``fusion_node`` in a real ROS graph (issue 5).

The node runs as a separate process (as ``ros2 run`` starts it), each test on its own
ROS_DOMAIN_ID; a player publishes bag messages with real rclpy publishers and a recorder
subscribes to the node's outputs. See test/rosgraph.py.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Vector3Stamped
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import qos_profile_sensor_data
from rosgraph import Graph, NodeProcess, Player, Recorder, reliable, write_params
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from virtual_gyro.core.calibration import (
    Calibration,
    NoiseTerms,
    SensorCalibration,
    load_calibration,
    save_calibration,
)
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import merge_samples
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.io.bag import read_imu_bag, write_imu_bag
from virtual_gyro.tools.simulate import SIDECAR_NAME, load_config_file

ROOT = Path(__file__).resolve().parents[1]
PLAY_S = 6.0          # seconds of the dynamic bag played into the node
SPEED = 2.0           # playback speed (x real time)


def stamps_of(msgs) -> np.ndarray:
    return np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in msgs], np.int64)


def omega_of(msgs) -> np.ndarray:
    return np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in msgs])


def level(status) -> int:
    return status.level[0] if isinstance(status.level, bytes) else int(status.level)


@pytest.fixture(scope='module')
def dynamic(exe, tmp_path_factory):
    """The dynamic 4-gyro fixture bag (bags/dynamic4, else simulated here) and its truth calibration."""
    bag = ROOT / 'bags' / 'dynamic4'
    if not (bag / SIDECAR_NAME).exists():
        bag = tmp_path_factory.mktemp('dyn') / 'dynamic4'
        config = ROOT / 'config' / 'simulate_dynamic4.yaml'
        subprocess.run([exe('simulate'), str(bag), '--config', str(config), '--duration', str(PLAY_S + 2),
                        '--quiet'], check=True, timeout=120)
    # the calibration from the simulation's exact truth (re-simulated from its sidecar)
    sim = simulate_array(SimulationConfig.from_dict(load_config_file(bag / SIDECAR_NAME)))
    cal = calibration_from_simulation(sim)
    d = tmp_path_factory.mktemp('dyncal')
    save_calibration(cal, d / 'cal.yaml')
    t0 = min(int(s.stamp_ns[0]) for s in sim.sensors)
    end = t0 + int(PLAY_S * 1e9)
    series = read_imu_bag(bag, cal.topics(), end_ns=end)
    truth = read_imu_bag(bag, ['/truth/imu'])['/truth/imu']
    return {'bag': bag, 'cal': cal, 'cal_path': d / 'cal.yaml', 'series': [series[t] for t in cal.topics()],
            'truth': truth, 'dir': d}


def test_bad_parameters_refused_at_start(exe, tmp_path, ros_domain):
    """Each bad start: exit code 2 and one line naming the file, key or topic; no traceback."""
    save_calibration(simple_calibration(2, 100.0, 1e-3), tmp_path / 'cal.yaml')
    cal = str(tmp_path / 'cal.yaml')
    cases = {
        'missing': ({'calibration_file': str(tmp_path / 'nope.yaml')},
                    'nope.yaml: calibration file not found'),
        'topics': ({'calibration_file': cal, 'input_topics': ['/imu0/data', '/imuX/data']},
                   '/imuX/data is not a sensor of the calibration'),
        'filter': ({'calibration_file': cal, 'omega_noise_density': -1.0},
                   'omega_noise_density: must be > 0'),
        'reference': ({'calibration_file': cal, 'reference_sensor': 5},
                      'reference_sensor: 5 but the calibration has 2 sensors'),
        'node': ({'calibration_file': cal, 'qos': 'fast'}, "key qos: expected 'sensor_data'"),
        'executor': ({'calibration_file': cal, 'executor': 'fast'}, 'key executor: expected one of auto'),
    }
    procs = {k: NodeProcess(exe('fusion_node'), write_params(tmp_path / f'{k}.yaml', p), domain=ros_domain)
             for k, (p, _) in cases.items()}
    for k, (_, want) in cases.items():
        rc = procs[k].wait(timeout=30)
        err = procs[k].stderr.strip()
        assert rc == 2, (k, err)
        assert want in err, (k, err)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith('fusion_node: error: '), (k, err)
        assert 'Traceback' not in err


def test_live_equals_offline_and_is_accurate(exe, dynamic, ros_domain, tmp_path):
    """Play the bag into the node without loss, outputs once every sensor passed them
    (publish_ahead: false): the same fused values as the engine offline (and fuse_bag) to 1e-9
    rad/s; accurate against the truth; runtime bad params refused; SIGINT exits cleanly."""
    filt = {'omega_noise_density': 0.03, 'reset_on_backwards_s': 8.0}   # (must exceed max_latency_s)
    # offline first: the same engine calls on the sorted samples, in one call
    engine = FusionEngine(dynamic['cal'], FusionParams.from_dict(filt))
    s, st, gy, ac, _ = merge_samples(engine, dynamic['series'])
    off = engine.process(s, st, gy, ac)
    # lossless: reliable QoS, deep queues, a reorder window and a stale timeout far beyond any
    # stall of this (loaded) machine
    params = write_params(tmp_path / 'p.yaml', {
        'calibration_file': str(dynamic['cal_path']), 'qos': 'reliable', 'qos_depth': 5000,
        'max_latency_s': 4.0, 'sensor_timeout_s': 2.0, 'frame_id': 'body', 'publish_ahead': False, **filt})
    node = NodeProcess(exe('fusion_node'), params, domain=ros_domain)
    with node, Graph(ros_domain) as g:
        rec = Recorder(g, {'/virtual_gyro/imu': Imu, '/virtual_gyro/bias/imu1': Vector3Stamped},
                       reliable(20000))
        player = Player(g, dynamic['series'])
        player.wait_matched(timeout=30)
        end = time.monotonic() + 10
        while rec.subs[0].get_publisher_count() < 1 and time.monotonic() < end:
            time.sleep(0.02)
        sent = player.play(speed=SPEED)
        # all sensors time out after the last message: the node flushes the reorder buffer
        rec.wait_for('/virtual_gyro/imu', len(off), timeout=30)
        time.sleep(0.3)                  # (anything more would be a duplicate)
        live = [m for _, m in rec.msgs['/virtual_gyro/imu']]

        # runtime parameter changes are validated; a bad one is refused with the reason
        client = AsyncParameterClient(g.node, '/fusion_node')
        assert client.wait_for_services(timeout_sec=10)
        res = g.call(client.set_parameters([Parameter('omega_noise_density', value=-2.0),
                                            Parameter('max_latency_s', value=0.0)]))
        assert [r.successful for r in res.results] == [False, False]
        assert 'omega_noise_density' in res.results[0].reason and 'must be > 0' in res.results[0].reason
        assert 'max_latency_s' in res.results[1].reason
        res = g.call(client.set_parameters([Parameter('calibration_file', value='/tmp/other.yaml')]))
        assert not res.results[0].successful
        # the node is still alive and running with its parameters
        got = g.call(client.get_parameters(['omega_noise_density']))
        assert got.values[0].double_value == 0.03
        # a good change is taken (a filter parameter restarts the filter)
        res = g.call(client.set_parameters([Parameter('max_latency_s', value=0.1),
                                            Parameter('omega_noise_density', value=0.05)]))
        assert all(r.successful for r in res.results), [r.reason for r in res.results]
        bias_msgs = [m for _, m in rec.msgs['/virtual_gyro/bias/imu1']]
        # the platform was moving: the zero-rate update refuses (std of ~0.1-0.5 rad/s >> 0.005)
        zr = g.service(Trigger, '/fusion_node/zero_rate_update')
        assert not zr.success and 'platform not still' in zr.message, zr.message
        rc = node.interrupt()
    assert rc == 0, node.stderr
    assert 'Traceback' not in node.stderr + node.stdout
    assert 'filter parameters changed: filter restarted' in node.stderr
    assert 'executor: events' in node.stderr            # 'auto' on the wall clock
    assert sent == sum(len(s) for s in dynamic['series'])

    t_live = stamps_of(live)
    assert len(live) == len(off), 'every estimate of the offline run is published once (no drop)'
    assert np.array_equal(t_live, off.stamp_ns)
    np.testing.assert_allclose(omega_of(live), off.omega, rtol=0, atol=1e-9)
    cov = np.array([m.angular_velocity_covariance for m in live]).reshape(-1, 3, 3)
    # the same covariances to rounding (relative to the variances; off-diagonals are ~1e-22)
    np.testing.assert_allclose(cov, off.omega_cov, rtol=1e-9, atol=1e-12 * float(off.omega_cov.max()))
    assert all(m.orientation_covariance[0] == -1.0 and m.header.frame_id == 'body' for m in live)
    assert len(bias_msgs) >= PLAY_S * 10 * 0.8      # ~10 Hz of stamp time
    assert all(np.isfinite([b.vector.x, b.vector.y, b.vector.z]).all() and b.header.frame_id == 'imu1'
               for b in bias_msgs)      # in the sensor's own frame, as fuse_bag writes them

    # fuse_bag on the same messages: the same values
    fuse_bag = shutil.which('fuse_bag') or exe('fuse_bag')
    prefix = tmp_path / 'prefix'
    write_imu_bag(prefix, dynamic['series'])
    out = tmp_path / 'fused'
    p = subprocess.run([fuse_bag, str(prefix), str(out), '--calibration', str(dynamic['cal_path']),
                        '--params', str(params)],     # the node's own params file: one file for both
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    fb = read_imu_bag(out, ['/virtual_gyro/imu'])['/virtual_gyro/imu']
    assert np.array_equal(fb.stamp_ns, t_live)
    np.testing.assert_allclose(omega_of(live), fb.gyro, rtol=0, atol=1e-9)

    # accuracy against the truth (body rate at the estimate's stamp, linear interpolation)
    tr = dynamic['truth']
    w_true = np.stack([np.interp(t_live, tr.stamp_ns, tr.gyro[:, a]) for a in range(3)], axis=1)
    err = omega_of(live) - w_true
    ref = dynamic['series'][0]          # imu0 is mounted in the body frame (identity rotation)
    raw_err = ref.gyro - np.stack([np.interp(ref.stamp_ns, tr.stamp_ns, tr.gyro[:, a]) for a in range(3)], 1)
    raw_err -= dynamic['cal'].sensors[0].gyro.bias
    rms, raw_rms = np.sqrt((err ** 2).mean(axis=0)), np.sqrt((raw_err ** 2).mean(axis=0))
    # In motion the rate state (a random walk of density omega_noise_density) must track up to
    # ~0.7 rad/s² of angular acceleration from 4 asynchronous sensors, so the gain over one sensor
    # is small: the engine gives 0.83-0.89 of imu0's RMS here. 0.95 leaves the sampling error of a
    # 6-s RMS (~600 correlated estimates, a few %) as margin; it fails if the fusion adds error.
    assert np.all(rms < 0.95 * raw_rms), (rms, raw_rms)
    # and the filter's own covariance (P_νν + σ_c², per axis) is consistent with the error:
    # the RMS error lies within [0.5, 1.5] x the predicted standard deviation
    sd = np.sqrt(np.mean(cov[:, [0, 1, 2], [0, 1, 2]], axis=0))
    assert np.all((rms > 0.5 * sd) & (rms < 1.5 * sd)), (rms, sd)


def test_live_equals_fuse_bag_in_receive_order(exe, dynamic, ros_domain, tmp_path):
    """Publish ahead (the default) with a slow sensor: the inputs published in a known order (imu3
    30 ms after its stamps, imu1 8 ms, the others 1 ms, ±1 ms), one message every 2 ms so that they
    arrive in it; the node publishes what ``fuse_bag --order receive`` computes from a bag of the
    same messages with that order as log time, to 1e-9 rad/s; every output once, in order, none
    non-finite; it does not wait for imu3 (its values differ from the stamp order's). With the
    adaptive bandwidth and the estimated stamp jitter (the defaults)."""
    filt = {'omega_noise_density': 0.03}
    t0 = min(int(s.stamp_ns[0]) for s in dynamic['series'])
    series = [s.slice(s.stamp_ns < t0 + int(3e9)) for s in dynamic['series']]
    cal = dynamic['cal']
    eng = FusionEngine(cal, FusionParams.from_dict(filt))
    rng = np.random.default_rng(11)
    delay_ms = [1, 8, 1, 30]
    arrivals = []
    for i, s in enumerate(series):
        a = eng.body_stamp(np.full(len(s), i), s.stamp_ns) + delay_ms[i] * 1_000_000
        a = np.maximum.accumulate(a + rng.integers(-1_000_000, 1_000_000, len(s)))   # FIFO per topic
        arrivals.append(a)
    allarr = np.concatenate(arrivals)
    who = np.concatenate([np.full(len(s), i) for i, s in enumerate(series)])
    idx = np.concatenate([np.arange(len(s)) for s in series])
    order = np.lexsort((who, allarr))
    log_ns = np.empty(order.size, np.int64)
    log_ns[order] = t0 + np.arange(order.size) * 2_000_000       # the publication times below
    at = np.cumsum([0] + [len(s) for s in series])
    for i, s in enumerate(series):
        s.recv_ns = log_ns[at[i]:at[i + 1]]
    write_imu_bag(tmp_path / 'arrivals', series)
    params = write_params(tmp_path / 'p.yaml', {
        'calibration_file': str(dynamic['cal_path']), 'qos': 'reliable', 'qos_depth': 5000,
        'max_latency_s': 0.1, 'sensor_timeout_s': 5.0, 'frame_id': 'body', **filt})
    fuse_bag = shutil.which('fuse_bag') or exe('fuse_bag')
    p = subprocess.run([fuse_bag, str(tmp_path / 'arrivals'), str(tmp_path / 'fused'), '--calibration',
                        str(dynamic['cal_path']), '--params', str(params), '--order', 'receive', '--quiet'],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    want = read_imu_bag(tmp_path / 'fused', ['/virtual_gyro/imu'])['/virtual_gyro/imu']
    node = NodeProcess(exe('fusion_node'), params, domain=ros_domain)
    with node, Graph(ros_domain) as g:
        rec = Recorder(g, {'/virtual_gyro/imu': Imu}, reliable(20000))
        player = Player(g, series)
        player.wait_matched(timeout=30)
        end = time.monotonic() + 10
        while rec.subs[0].get_publisher_count() < 1 and time.monotonic() < end:
            time.sleep(0.02)
        player.play_in_order(list(zip(who[order].tolist(), idx[order].tolist(), strict=True)), 0.002)
        rec.wait_for('/virtual_gyro/imu', len(want), timeout=30)
        rec.wait_quiet('/virtual_gyro/imu', quiet_s=0.5)
        live = [m for _, m in rec.msgs['/virtual_gyro/imu']]
        rc = node.interrupt()
    assert rc == 0 and 'Traceback' not in node.stderr, node.stderr
    t_live = stamps_of(live)
    assert len(live) == len(want), (len(live), len(want))
    assert np.array_equal(t_live, want.stamp_ns) and np.all(np.diff(t_live) > 0)
    w_live = omega_of(live)
    assert np.isfinite(w_live).all()
    assert all(np.isfinite(m.angular_velocity_covariance).all() for m in live)
    np.testing.assert_allclose(w_live, want.gyro, rtol=0, atol=1e-9)
    cov = np.array([m.angular_velocity_covariance for m in live])
    np.testing.assert_allclose(cov, want.gyro_cov, rtol=1e-9, atol=1e-12 * float(want.gyro_cov.max()))
    # not the stamp order: the outputs did not wait for imu3 (its 2-4 latest samples are missing)
    s_, st, gy, ac, _ = merge_samples(eng, series)
    stamp_order = eng.process(s_, st, gy, ac)
    assert np.array_equal(stamp_order.stamp_ns, t_live)
    assert np.abs(stamp_order.omega - w_live).max() > 1e-6


def simple_calibration(n: int, rate: float, nd: float, rw: float = 0.0) -> Calibration:
    """n identical sensors, identity mountings, white noise density nd (and bias random walk rw)."""
    eye = Calibration.identity_correlation(n)
    return Calibration([SensorCalibration(name=f'imu{i}', topic=f'/imu{i}/data', rate_hz=rate,
                                          gyro=NoiseTerms(noise_density=np.full(3, nd),
                                                          random_walk=np.full(3, rw)))
                        for i in range(n)], eye, eye.copy())


def static_series(n: int, seconds: float, rate: float, bias: np.ndarray, nd: float, seed: int = 0
                  ) -> list[ImuSeries]:
    """n static sensors (identity mounting) with a common bias and white noise of density nd."""
    rng = np.random.default_rng(seed)
    m = int(seconds * rate)
    t0 = 1_800_000_000_000_000_000
    stamps = t0 + np.arange(m, dtype=np.int64) * round(1e9 / rate)
    return [ImuSeries(topic=f'/imu{i}/data', frame_id=f'imu{i}', stamp_ns=stamps,
                      gyro=bias + rng.normal(0, nd * np.sqrt(rate), (m, 3)),
                      accel=np.array([0, 0, 9.81]) + rng.normal(0, 0.01, (m, 3))) for i in range(n)]


def test_silent_sensor_diagnostics_and_zero_rate(exe, ros_domain, tmp_path):
    """A sensor that goes silent turns stale/excluded on /diagnostics, then OK when it returns;
    the zero-rate update estimates the common-mode bias and save_bias writes it back."""
    n, rate, nd = 3, 100.0, 1e-3
    bias = np.array([0.01, -0.02, 0.005])      # common to all sensors: unobservable without ZUPT
    save_calibration(simple_calibration(n, rate, nd, 1e-6), tmp_path / 'cal.yaml')
    params = write_params(tmp_path / 'p.yaml', {
        'calibration_file': str(tmp_path / 'cal.yaml'), 'qos': 'reliable', 'qos_depth': 2000,
        'sensor_timeout_s': 0.5, 'zero_rate_window_s': 1.0, 'zero_rate_still_threshold_rad_s': 0.02})
    series = static_series(n, 7.0, rate, bias, nd)
    t0 = int(series[0].stamp_ns[0])
    silent = (t0 + int(2.0e9), t0 + int(4.0e9))      # imu2 says nothing for 2 s of stamp time
    node = NodeProcess(exe('fusion_node'), params, domain=ros_domain)
    with node, Graph(ros_domain) as g:
        rec = Recorder(g, {'/virtual_gyro/imu': Imu, '/diagnostics': DiagnosticArray})
        player = Player(g, series)
        player.wait_matched(timeout=30)
        marks = {}

        def on_publish(i, st, mono):
            if st >= t0 + int(1.5e9) and 'zupt' not in marks:
                marks['zupt'] = True
                # the platform has been still for > 1 s: estimate the common-mode bias
                fut = g.node.create_client(Trigger, '/fusion_node/zero_rate_update').call_async(
                    Trigger.Request())
                marks['fut'] = fut
                marks['after'] = len(rec.msgs['/virtual_gyro/imu'])
        player.play(speed=1.0, skip=lambda i, st: i == 2 and silent[0] <= st < silent[1],
                    on_publish=on_publish)
        zr = g.call(marks['fut'])
        diags = list(rec.msgs['/diagnostics'])     # while the data flowed (they all go stale after)
        saved = g.service(Trigger, '/fusion_node/save_bias')
        out = [m for _, m in rec.msgs['/virtual_gyro/imu']]
        rc = node.interrupt()
    assert rc == 0 and 'Traceback' not in node.stderr, node.stderr

    def status(msg, suffix):
        return next(s for s in msg.status if s.name.endswith(suffix))
    levels = [level(status(m, ': imu2')) for _, m in diags]
    assert DiagnosticStatus.STALE[0] in levels, levels
    first_stale = levels.index(DiagnosticStatus.STALE[0])
    stale_msg = status(diags[first_stale][1], ': imu2')
    assert 'excluded' in stale_msg.message
    kv = {v.key: v.value for v in stale_msg.values}
    assert kv['active'] == 'False'
    # its 1-s rate window falls while it is silent (the first stale status may come only
    # sensor_timeout_s = 0.5 s into the silence, when the window still holds ~rate/2 samples)
    stale_rates = [float({v.key: v.value for v in status(m, ': imu2').values}['rate_hz'])
                   for (_, m), lv in zip(diags, levels, strict=True) if lv == DiagnosticStatus.STALE[0]]
    assert min(stale_rates) < rate / 2, stale_rates
    # the others stay OK meanwhile, and the filter reports 2 of 3 sensors
    assert level(status(diags[first_stale][1], ': imu0')) == 0
    assert 'OK: 2/3' in status(diags[first_stale][1], ': filter').message
    # back: a later status is OK (or WARN for the one sample dropped as late on its return) with its rate
    back = [status(m, ': imu2') for _, m in diags[first_stale + 1:]]
    assert any(level(s) == 0 for s in back), [s.message for s in back]
    last = {v.key: v.value for v in back[-1].values}
    assert last['active'] == 'True' and abs(float(last['rate_hz']) - rate) < 0.2 * rate
    # the rates of the healthy sensors are right (±20%: the 1-s window holds 100 ± a few samples)
    imu0 = {v.key: v.value for v in status(diags[-1][1], ': imu0').values}
    assert abs(float(imu0['rate_hz']) - rate) < 0.2 * rate
    # messages that never arrived are counted from the gap in imu2's stamps: 2 s at 100 Hz = 200
    # missing, less the one its return may need as a late one (reliable QoS: nothing else is lost)
    assert 199 <= int(last['lost']) <= 200, last['lost']
    assert int(imu0['lost']) == 0

    # zero-rate update: c = the mean fused rate over the 1-s still window ≈ the common bias.
    # Fused white noise over 1 s: 1e-3/sqrt(3) rad/s/√Hz / sqrt(1 s) ≈ 6e-4 rad/s; 3e-3 is 5 σ.
    assert zr.success, zr.message
    after = omega_of(out[marks['after'] + 50:])
    np.testing.assert_allclose(after.mean(axis=0), 0.0, atol=3e-3)
    before = omega_of(out[:marks['after']][-100:])
    np.testing.assert_allclose(before.mean(axis=0), bias, atol=3e-3)
    # save_bias: each sensor's gyro.bias now holds the common bias (identity mountings)
    assert saved.success, saved.message
    back_cal = load_calibration(tmp_path / 'cal.yaml')
    for s in back_cal.sensors:
        np.testing.assert_allclose(s.gyro.bias, bias, atol=3e-3)


def test_calibration_misfit_is_a_warn_on_diagnostics(exe, ros_domain, tmp_path):
    """Drift 100× larger than calibrated (K of 4 gyros at 100 Hz, core/consistency.py): within
    10 s of the first message a sensor's /diagnostics status is WARN and names the term, and the
    filter's status carries the one warning line; nothing of it is printed as a traceback."""
    from dataclasses import replace as _replace
    cfg = SimulationConfig.from_dict({'duration_s': 12.0, 'defaults': {'gyro': {
        'random_walk_deg_per_h_per_sqrt_h': 2700.0}}}, sensor_count=4, rate_hz=100.0)
    sim = simulate_array(cfg, seed=4)
    cal = calibration_from_simulation(sim)
    cal = _replace(cal, sensors=[_replace(s, gyro=_replace(s.gyro, random_walk=s.gyro.random_walk / 100.0))
                                 for s in cal.sensors])
    save_calibration(cal, tmp_path / 'cal.yaml')
    params = write_params(tmp_path / 'p.yaml', {'calibration_file': str(tmp_path / 'cal.yaml'),
                                                'qos': 'reliable', 'qos_depth': 2000})
    node = NodeProcess(exe('fusion_node'), params, domain=ros_domain)
    first: list[int] = []
    with node, Graph(ros_domain) as g:
        rec = Recorder(g, {'/diagnostics': DiagnosticArray})
        player = Player(g, sim.sensors)
        player.wait_matched(timeout=30)
        player.play(speed=1.0, on_publish=lambda i, st, mono: first.append(mono) if not first else None)
        time.sleep(1.5)
        diags = list(rec.msgs['/diagnostics'])
        rc = node.interrupt()
    assert rc == 0 and 'Traceback' not in node.stderr, node.stderr
    warn = [(t, st) for t, m in diags for st in m.status
            if level(st) == DiagnosticStatus.WARN[0] and 'drift larger than calibrated' in st.message]
    assert warn, [st.message for _, m in diags for st in m.status][-10:]
    assert (warn[0][0] - first[0]) * 1e-9 <= 10.0, (warn[0][0] - first[0]) * 1e-9
    filt = [st for _, m in diags for st in m.status if st.name.endswith(': filter')]
    assert any('calibration does not fit' in st.message for st in filt)


def test_input_overrun_leaves_the_events_executor(exe, ros_domain, tmp_path):
    """'auto' starts on the EventsExecutor; an input it cannot keep up with (its thread hardly idles
    and more than 25% of the messages are lost, in 5 of 6 s) makes it switch to the
    SingleThreadedExecutor (the EventsExecutor's event queue grows without bound under an overrun,
    and its timers starve), and the node goes on fusing and reporting. Losses alone (a lossy
    link) do not."""
    n, rate, nd = 4, 1000.0, 1e-3
    save_calibration(simple_calibration(n, rate, nd, 1e-6), tmp_path / 'cal.yaml')
    params = write_params(tmp_path / 'p.yaml', {
        'calibration_file': str(tmp_path / 'cal.yaml'), 'qos': 'sensor_data', 'qos_depth': 5})
    series = static_series(n, 100.0, rate, np.zeros(3), nd)
    t0 = int(series[0].stamp_ns[0])
    period = round(1e9 / rate)
    node = NodeProcess(exe('fusion_node'), params, domain=ros_domain)
    with node, Graph(ros_domain) as g:
        rec = Recorder(g, {'/virtual_gyro/imu': Imu, '/diagnostics': DiagnosticArray},
                       qos=qos_profile_sensor_data)
        player = Player(g, series, qos=qos_profile_sensor_data)
        player.wait_matched(timeout=30)
        # 3 s of a lossy link at the nominal rate (half the messages never sent): the node idles
        player.play(speed=1.0, skip=lambda i, st: st >= t0 + int(3e9) or ((st - t0) // period) % 2 == 1)
        lossy = list(rec.msgs['/diagnostics'])
        # then 97 s of stamps at 10x real time (≈ 10 s of 40 k messages/s): far more than it takes
        player.play(speed=10.0, skip=lambda i, st: st < t0 + int(3e9))
        time.sleep(1.5)
        diags = list(rec.msgs['/diagnostics'])
        n_out = len(rec.msgs['/virtual_gyro/imu'])
        rc = node.interrupt()
    assert rc == 0 and 'Traceback' not in node.stderr, node.stderr
    assert 'executor: events' in node.stderr
    assert 'input overrun' in node.stderr and 'switching to the SingleThreadedExecutor' in node.stderr

    def executor_of(msg):
        f = next(s for s in msg.status if s.name.endswith(': filter'))
        return {v.key: v.value for v in f.values}['executor']
    assert lossy and all(executor_of(m) == 'events' for _, m in lossy), [executor_of(m) for _, m in lossy]
    kinds = [executor_of(m) for _, m in diags]
    # after the switch the timers run again: diagnostics keep coming, and so did the output
    assert kinds.count('single_threaded (input overrun)') >= 1, kinds
    assert n_out > 1000, n_out


def test_sim_time_backwards_jump_and_auto_zero_rate(exe, ros_domain, tmp_path):
    """use_sim_time: /clock drives the diagnostics timer (and timeouts); a backwards jump of the
    stamps (a bag restarting) resets the filter and the output resumes; the automatic
    stationarity detector estimates the common-mode bias on still data."""
    from rosgraph_msgs.msg import Clock

    n, rate, nd = 3, 100.0, 1e-3
    bias = np.array([-0.01, 0.015, 0.02])
    save_calibration(simple_calibration(n, rate, nd, 1e-6), tmp_path / 'cal.yaml')
    params = write_params(tmp_path / 'p.yaml', {
        'calibration_file': str(tmp_path / 'cal.yaml'), 'qos': 'reliable', 'qos_depth': 2000,
        # (a generous stale timeout: at 4x real time a stall of this loaded machine would exclude
        # sensors whose messages are still queued, and their samples would then be late)
        'use_sim_time': True, 'sensor_timeout_s': 2.0, 'zero_rate_auto': True, 'zero_rate_window_s': 1.0,
        'zero_rate_still_threshold_rad_s': 0.02})
    first = static_series(n, 5.0, rate, bias, nd, seed=1)
    t0 = int(first[0].stamp_ns[0])
    again = static_series(n, 1.0, rate, bias, nd, seed=2)    # the "bag" restarts 100 s earlier
    for s in again:
        s.stamp_ns = s.stamp_ns - int(100e9)
    node = NodeProcess(exe('fusion_node'), params, domain=ros_domain)
    with node, Graph(ros_domain) as g:
        clock = g.node.create_publisher(Clock, '/clock', 10)
        rec = Recorder(g, {'/virtual_gyro/imu': Imu, '/diagnostics': DiagnosticArray})
        players = [Player(g, first), Player(g, again)]
        players[0].wait_matched(timeout=30, settle=0.0)
        players[1].wait_matched(timeout=30)
        end = time.monotonic() + 10
        while clock.get_subscription_count() < 1 and time.monotonic() < end:
            time.sleep(0.02)

        def tick(_i, st, _mono):
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(st, 1_000_000_000)
            clock.publish(msg)
        players[0].play(speed=4.0, on_publish=tick)      # 5 s of sim time in 1.25 s
        # let the first timeline arrive before the restart: messages of it still in flight on
        # other topics would otherwise reach the node after the reset, on the wrong timeline
        rec.wait_quiet('/virtual_gyro/imu', quiet_s=0.5, timeout=10)
        players[1].play(speed=4.0, on_publish=tick)
        rec.wait_quiet('/virtual_gyro/imu', quiet_s=0.5, timeout=10)
        out = [m for _, m in rec.msgs['/virtual_gyro/imu']]
        diags = [m for _, m in rec.msgs['/diagnostics']]
        rc = node.interrupt()
    assert rc == 0 and 'Traceback' not in node.stderr, node.stderr
    assert 'executor: single_threaded' in node.stderr   # 'auto' with use_sim_time
    # diagnostics on the sim clock: stamped within the published clock, about 1 per sim second
    # although the 5 s of sim time passed in about 1.25 s of wall time
    d_stamps = stamps_of([d for d in diags]) if diags else np.zeros(0)
    in_first = d_stamps[(d_stamps >= t0) & (d_stamps <= t0 + int(5.1e9))]
    assert 4 <= in_first.size <= 6, d_stamps
    # the automatic zero-rate update: the common bias is removed after the first still window
    t_out = stamps_of(out)
    w = omega_of(out)
    # (the node may lag the clock a little, so a tick can find its window not yet full: by 3.5 s
    # at least two ticks have seen a full window)
    late = (t_out > t0 + int(3.5e9)) & (t_out < t0 + int(5e9))
    # before the first full window (0.9 x zero_rate_window_s of output) nothing can be estimated
    early = (t_out > t0 + int(0.1e9)) & (t_out < t0 + int(0.8e9))
    np.testing.assert_allclose(w[early].mean(axis=0), bias, atol=3e-3)    # 5 sigma, as above
    np.testing.assert_allclose(w[late].mean(axis=0), 0.0, atol=3e-3, err_msg=node.stderr)
    assert 'zero-rate update: common-mode bias' in node.stderr
    # the backwards jump: reported, the filter reset, the output resumes on the new timeline
    assert 'time jumped backwards' in node.stderr and 'filter reset' in node.stderr
    assert np.sum(t_out >= t0) > 0.9 * len(first[0])
    k = int(np.argmax(t_out < t0))                # the first estimate on the new timeline
    after = t_out[k:]
    assert np.all(after < t0 - int(90e9)), 'nothing of the old timeline after the reset'
    assert after.size >= 0.9 * len(again[0]) and np.all(np.diff(after) > 0)


def test_shipped_config_and_launch_file():
    """config/virtual_gyro.yaml names every node and filter parameter (one name end to end, the
    same file works for fuse_bag --params); the launch file declares its arguments and compiles
    (launch/launch_ros are not installed here, so it is not run)."""
    import ast
    import dataclasses
    import re

    import yaml

    from virtual_gyro.nodes.fusion_node import NODE_PARAMS
    from virtual_gyro.tools.fuse_bag import load_params
    text = (ROOT / 'config' / 'virtual_gyro.yaml').read_text()
    params = yaml.safe_load(text)['/**']['ros__parameters']
    assert set(NODE_PARAMS) <= set(params)
    commented = set(re.findall(r'^\s*#\s*(\w+):', text, re.M))
    keys = set(params) | commented
    for f in dataclasses.fields(FusionParams):     # (or its key in datasheet units, e.g. *_deg_per_s)
        assert f.name in keys or any(k.startswith(f.name + '_') for k in keys), f.name
    filt = {k: v for k, v in params.items() if k in {f.name for f in dataclasses.fields(FusionParams)}}
    assert FusionParams.from_dict(filt) == load_params(ROOT / 'config' / 'virtual_gyro.yaml')
    # every line that sets a key carries its comment
    for line in text.splitlines():
        if re.match(r'^\s{4}\w+:', line):
            assert '#' in line, line
    src = (ROOT / 'launch' / 'virtual_gyro.launch.py').read_text()
    tree = ast.parse(src)
    declared = {c.args[0].value for c in ast.walk(tree) if isinstance(c, ast.Call)
                and getattr(c.func, 'id', '') == 'DeclareLaunchArgument'}
    assert {'params_file', 'calibration_file', 'namespace', 'use_sim_time', 'remappings'} <= declared
    assert "executable='fusion_node'" in src and "package='virtual_gyro'" in src
