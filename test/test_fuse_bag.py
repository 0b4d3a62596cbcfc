"""fuse_bag end to end: the installed executable on a real rosbag2, and its one-line errors."""

from __future__ import annotations

import copy
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
from exact import first_array_difference

from virtual_gyro.core.calibration import calibration_to_dict, save_calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.model import calibration_from_simulation
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.io.bag import read_imu_bag, read_vector3_bag, write_imu_bag


@pytest.fixture(scope='module')
def array_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp('fuse')
    cfg = SimulationConfig.from_dict({
        'duration_s': 20.0, 'sensor_count': 3, 'profile': 'dynamic',
        'sensors': [{}, {'rotation': [0.5, 0.5, 0.5, 0.5], 'rate_hz': 200.0},
                    {'phase_s': 0.004, 'time_offset_s': 0.001}]})
    sim = simulate_array(cfg, seed=7)
    bag = d / 'array'
    write_imu_bag(bag, [*sim.sensors, sim.truth])
    cal = calibration_from_simulation(sim)
    cal_path = d / 'cal.yaml'
    save_calibration(cal, cal_path)
    return d, bag, cal_path, sim, cal


def fuse(exe, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([exe('fuse_bag'), *map(str, args)], capture_output=True, text=True, timeout=300)


def test_fuse_bag_end_to_end(exe, array_bag):
    d, bag, cal_path, sim, cal = array_bag
    out = d / 'fused'
    report, plot = d / 'report.md', d / 'fused.png'
    r = fuse(exe, bag, out, '--calibration', cal_path, '--report', report, '--plot', plot, '--bias-rate', 0)
    assert r.returncode == 0, r.stderr
    # the same numbers as the core, in process
    eng = FusionEngine(cal, FusionParams())
    ref = fuse_all(eng, sim.sensors)
    got = read_imu_bag(out)
    assert set(got) == {'/virtual_gyro/imu'}
    imu = got['/virtual_gyro/imu']
    assert imu.frame_id == 'base_link'
    assert np.array_equal(imu.stamp_ns, ref.stamp_ns)
    assert np.abs(imu.gyro - ref.omega).max() < 1e-12
    assert np.abs(imu.gyro_cov - ref.omega_cov.reshape(-1, 9)).max() < 1e-18
    assert np.abs(imu.accel - ref.accel).max() < 1e-12
    assert np.all(imu.orientation_cov[:, 0] == -1.0)           # REP 145: no orientation
    assert np.all(imu.gyro_cov[:, [0, 4, 8]] > 0)
    assert np.all(np.isfinite(imu.gyro)) and np.all(np.isfinite(imu.accel_cov))
    biases = read_vector3_bag(out)
    assert set(biases) == {f'/virtual_gyro/bias/{s.name}' for s in cal.sensors}
    b1 = biases['/virtual_gyro/bias/imu1']
    assert b1.frame_id == 'imu1'
    assert np.abs(b1.vector - ref.biases[:, 1]).max() < 1e-12
    # the table: every sensor and the fused row, the truth columns, the 1-s gain line
    lines = r.stdout.splitlines()
    assert lines[0].split()[:3] == ['series', 'σ(0.01', 's)']
    assert [ln.split()[0] for ln in lines[2:6]] == ['imu0', 'imu1', 'imu2', 'fused']
    assert 'RMS err' in lines[0]
    assert any(ln.startswith('1-s bias stability: mean single sensor') for ln in lines)
    assert '|' in report.read_text() and 'Health' in report.read_text()
    assert plot.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_fuse_bag_smooth_and_params(exe, array_bag, tmp_path):
    d, bag, cal_path, sim, cal = array_bag
    params = tmp_path / 'fusion.yaml'
    params.write_text(Path(__file__).resolve().parents[1].joinpath('config', 'fusion.yaml').read_text()
                      + 'output_mode: rate\noutput_rate_hz: 50.0\n')
    out = tmp_path / 'smoothed'
    r = fuse(exe, bag, out, '--calibration', cal_path, '--params', params, '--smooth',
             '--output-topic', '/vg/imu', '--frame-id', 'body')
    assert r.returncode == 0, r.stderr
    assert 'fused+smooth' in r.stdout
    imu = read_imu_bag(out)['/vg/imu']
    assert imu.frame_id == 'body'
    assert np.all(np.diff(imu.stamp_ns) == 20_000_000)


def write_cal(path: Path, doc: dict) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_refuses_to_replace_a_non_bag_directory(exe, array_bag, tmp_path):
    d, bag, cal_path, sim, cal = array_bag
    keep = tmp_path / 'precious'
    keep.mkdir()
    (keep / 'notes.txt').write_text('mine')
    r = fuse(exe, bag, keep, '--calibration', cal_path)
    assert r.returncode == 2 and 'is not a rosbag2 directory; refusing to replace it' in r.stderr
    assert (keep / 'notes.txt').read_text() == 'mine'


@pytest.mark.parametrize('case', ['topic', 'count', 'missing', 'non_psd', 'one_sensor', 'params'])
def test_bad_input_one_line_nothing_written(exe, array_bag, tmp_path, case):
    d, bag, cal_path, sim, cal = array_bag
    doc = calibration_to_dict(cal)
    args: list = []
    if case == 'topic':
        doc['sensors'][1]['topic'] = '/nope/data'
        expect = 'topic /nope/data (calibration key sensors[1].topic) is not an Imu topic of the bag'
    elif case == 'count':
        args = ['--topics', '/imu0/data', '/imu1/data']
        expect = '--topics: no input for calibration sensor(s) /imu2/data; list every sensor'
    elif case == 'missing':
        del doc['sensors'][2]['rate_hz']
        expect = 'key sensors[2].rate_hz: missing'
    elif case == 'non_psd':
        bad = np.array([[1.0, 0.9, -0.9], [0.9, 1.0, 0.9], [-0.9, 0.9, 1.0]])
        doc['correlation']['gyro_random_walk']['y'] = bad.tolist()
        expect = 'key correlation.gyro_random_walk.y: matrix is not positive semidefinite'
    elif case == 'one_sensor':
        doc = copy.deepcopy(doc)
        doc['sensors'] = doc['sensors'][:1]
        for k in ('gyro_random_walk', 'gyro_white'):
            doc['correlation'][k] = {a: [[1.0]] for a in 'xyz'}
        expect = 'key sensors: fusion needs at least 2 sensors, got 1'
    else:
        p = tmp_path / 'p.yaml'
        p.write_text('omega_noise_density: -2\n')
        args = ['--params', p]
        expect = 'key omega_noise_density: must be > 0'
    cp = write_cal(tmp_path / 'cal.yaml', doc)
    out = tmp_path / 'out'
    r = fuse(exe, bag, out, '--calibration', cp, *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('fuse_bag: error: '), r.stderr
    assert expect in lines[0], lines[0]
    assert 'Traceback' not in r.stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith('.')] == []


def _write_raw_bag(path: Path, series) -> None:
    """Write ImuSeries with rosbags' own writer, in log order (ours refuses NaN and bad stamps)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    imu_t, hdr_t = T['sensor_msgs/msg/Imu'], T['std_msgs/msg/Header']
    time_t = T['builtin_interfaces/msg/Time']
    v3, quat = T['geometry_msgs/msg/Vector3'], T['geometry_msgs/msg/Quaternion']
    cov = np.zeros(9)
    with Writer(path, version=8) as w:
        conns = [w.add_connection(s.topic, imu_t.__msgtype__, typestore=ts) for s in series]
        rows = sorted((int(s.recv_ns[k]), i, k) for i, s in enumerate(series) for k in range(len(s)))
        for log_t, i, k in rows:
            s = series[i]
            t = int(s.stamp_ns[k])
            g, a = s.gyro[k], s.accel[k]
            msg = imu_t(header=hdr_t(stamp=time_t(sec=t // 10**9, nanosec=t % 10**9), frame_id=s.frame_id),
                        orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=cov,
                        angular_velocity=v3(x=g[0], y=g[1], z=g[2]), angular_velocity_covariance=cov,
                        linear_acceleration=v3(x=a[0], y=a[1], z=a[2]), linear_acceleration_covariance=cov)
            w.write(conns[i], log_t, ts.serialize_cdr(msg, imu_t.__msgtype__))


def test_bad_messages_counted_and_handled(exe, tmp_path):
    """NaN, zero stamps, duplicates, out-of-order, a restart, a wrong frame_id, a rate change:
    each counted in the report, the output finite, exit 0 (issue 6)."""
    from virtual_gyro.core.series import ImuSeries
    cfg = SimulationConfig.from_dict({'duration_s': 30.0, 'sensor_count': 3})
    sim = simulate_array(cfg, seed=13)  # 100 Hz
    cal = calibration_from_simulation(sim)
    cal_path = tmp_path / 'cal.yaml'
    save_calibration(cal, cal_path)
    ser = []
    for i, s in enumerate(sim.sensors):
        st = s.stamp_ns.copy()
        g = np.array(s.gyro, copy=True)
        a = np.array(s.accel, copy=True)
        keep = np.ones(len(s), dtype=bool)
        if i == 0:
            g[500:510] = np.nan
            st[[700, 800, 900]] = 0
        if i == 1:
            st[1001:1010:2] = st[1000:1009:2]                   # 5 duplicated stamps
            for k in range(1200, 1210, 2):                      # 5 swapped pairs
                st[k], st[k + 1] = st[k + 1], st[k]
        if i == 2:
            keep[2001::2] = False                               # 100 Hz -> 50 Hz for the last third
        st[2500:] -= int(20e9)                                  # the recording restarts 20 s back
        ser.append(ImuSeries(topic=s.topic, frame_id='wrong_frame' if i == 1 else s.frame_id,
                             stamp_ns=st[keep], gyro=g[keep], accel=a[keep],
                             recv_ns=s.stamp_ns[keep]))
    bag = tmp_path / 'bad'
    _write_raw_bag(bag, ser)
    out = tmp_path / 'out'
    rep = tmp_path / 'report.md'
    r = fuse(exe, bag, out, '--calibration', cal_path, '--report', rep, '--quiet')
    assert r.returncode == 0, r.stderr
    text = rep.read_text()
    for expect in ('sensor imu0: ', '10 NaN/Inf samples', '3 zero/negative stamps', 'sensor imu1: ',
                   '5 duplicate stamps', 'out-of-order messages', '1 time restarts',
                   'sensor imu2: rate 50', 'filter reset'):
        assert expect in text, (expect, text)
    assert 'wrong_frame' not in text    # matched by topic: a frame_id of another name is fine
    fused = read_imu_bag(out, ['/virtual_gyro/imu'])['/virtual_gyro/imu']
    assert np.isfinite(fused.gyro).all() and np.isfinite(fused.gyro_cov).all()
    # one estimate per reference sample but the 3 zero stamps (NaN samples still get one,
    # extrapolated); the overlap after the restart is fused again, from a reset filter
    assert len(fused) == len(sim.sensors[0]) - 3


@pytest.mark.parametrize('case', ['no_bag', 'corrupt_bag', 'size', 'negative', 'ref_sensor',
                                  'rotations', 'fault_param', 'out_unwritable', 'report_unwritable'])
def test_bad_files_one_line_nothing_written(exe, array_bag, tmp_path, case):
    """Issue 6: each bad file or parameter → one line naming the file and key, exit 2, no output.
    (/proc takes no new file even for root, so it stands for an unwritable directory.)"""
    d, bag, cal_path, sim, cal = array_bag
    doc = calibration_to_dict(cal)
    out = tmp_path / 'out'
    inp, args = bag, []
    if case == 'no_bag':
        inp = tmp_path / 'nope'
        expect = 'nope: input bag not found'
    elif case == 'corrupt_bag':
        inp = tmp_path / 'corrupt.mcap'
        inp.write_bytes(b'not a bag' * 50)
        expect = 'corrupt.mcap: not an MCAP or SQLite3 bag file'
    elif case == 'size':
        doc['sensors'][1]['gyro']['noise_density'] = [1e-4, 1e-4]
        expect = 'key sensors[1].gyro.noise_density: expected 3 numbers'
    elif case == 'negative':
        doc['sensors'][0]['gyro']['random_walk'] = [-1e-6, 1e-6, 1e-6]
        expect = 'key sensors[0].gyro.random_walk: values must be >= 0'
    elif case in ('ref_sensor', 'rotations', 'fault_param'):
        p = tmp_path / 'p.yaml'
        p.write_text({'ref_sensor': 'reference_sensor: 3\n', 'rotations': 'rotations: [1, 0, 0, 0]\n',
                      'fault_param': 'fault_false_alarm_probability: 2\n'}[case])
        args = ['--params', p]
        expect = {'ref_sensor': 'p.yaml: key reference_sensor: 3 but the calibration has 3 sensors',
                  'rotations': 'p.yaml: key rotations: 4 values, expected 4 per sensor',
                  'fault_param': 'p.yaml: key fault_false_alarm_probability: must be in (0, 1)'}[case]
    elif case == 'out_unwritable':
        out = Path('/proc/vg_out')
        expect = '/proc/vg_out: cannot write the output bag in /proc'
    else:
        args = ['--report', '/proc/vg_report.md']
        expect = '/proc/vg_report.md: cannot write the report in /proc'
    cp = write_cal(tmp_path / 'cal.yaml', doc)
    r = fuse(exe, inp, out, '--calibration', cp, *args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('fuse_bag: error: '), r.stderr
    assert expect in lines[0], lines[0]
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith('.')] == []


def test_topics_in_any_order_and_remapped_give_the_same_output(exe, array_bag, tmp_path):
    """--topics matches calibration sensors by name: any order, or a CAL:=ACTUAL remap, is the same run."""
    d, bag, cal_path, sim, cal = array_bag
    doc = calibration_to_dict(cal)
    doc['sensors'][1]['topic'] = '/left/gyro'      # the calibration was made under another topic name
    renamed = tmp_path / 'renamed.yaml'
    renamed.write_text(yaml.safe_dump(doc))
    runs = {'calibration order': (cal_path, []),
            'reversed': (cal_path, ['--topics', '/imu2/data', '/imu1/data', '/imu0/data']),
            'remapped': (renamed, ['--topics', 'imu2/data', '/left/gyro:=/imu1/data', 'imu0'])}
    fused = {}
    for name, (c, args) in runs.items():
        out = tmp_path / name.replace(' ', '_')
        r = fuse(exe, bag, out, '--calibration', c, '--quiet', *args)
        assert r.returncode == 0, (name, r.stderr[-500:])
        fused[name] = read_imu_bag(out, ['/virtual_gyro/imu'])['/virtual_gyro/imu']
    for name in ('reversed', 'remapped'):
        for f in ('stamp_ns', 'gyro', 'gyro_cov'):
            diff = first_array_difference(getattr(fused['calibration order'], f), getattr(fused[name], f), f)
            assert diff is None, f'{name}: {diff}'
    for args, expect in ((['/imu0/data', '/imu0/data', '/imu2/data'], 'sensor /imu0/data is given twice'),
                         (['/imu0/data', '/imu1/data', '/imu7/data'], 'imu7/data is not a sensor of the')):
        r = fuse(exe, bag, tmp_path / 'bad', '--calibration', cal_path, '--topics', *args)
        assert r.returncode == 2 and expect in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / 'bad').exists()
