"""The installed ``simulate`` executable end to end: bag content, sidecar, table, errors."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from virtual_gyro.core.simulator import SimulationConfig, simulate_array
from virtual_gyro.tools.simulate import SIDECAR_NAME
from virtual_gyro.tools.simulate import main as simulate_main

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def sim(exe, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([exe('simulate'), *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env=os.environ.copy())


def read_bag(path: Path) -> dict[str, list]:
    """Every message through rosbags' generic deserializer: topic -> [(log time, msg)]."""
    out: dict[str, list] = {}
    with Reader(path) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, TYPESTORE.deserialize_cdr(raw, conn.msgtype)))
    return out


def test_help(exe) -> None:
    p = sim(exe, '--help')
    assert p.returncode == 0
    for flag in ('--sensors', '--duration', '--rate', '--seed', '--profile', '--storage', '--config'):
        assert flag in p.stdout


def test_bag_matches_core_and_sidecar(exe, tmp_path) -> None:
    out = tmp_path / 'arr'
    p = sim(exe, str(out), '--sensors', '3', '--duration', '20', '--seed', '5', '--profile', 'dynamic')
    assert p.returncode == 0, p.stderr
    # the printed table is in the paper's units: Table 1 values
    assert 'N °/√h' in p.stdout and '0.36' in p.stdout and '7.5' in p.stdout and '27' in p.stdout
    assert '34' in p.stdout and p.stdout.count('\nimu') == 3
    msgs = read_bag(out)
    assert sorted(msgs) == ['/imu0/data', '/imu1/data', '/imu2/data', '/truth/imu']
    cfg = SimulationConfig.from_dict({'sensor_count': 3, 'duration_s': 20.0, 'profile': 'dynamic'})
    ref = simulate_array(cfg, 5)
    for i, s in enumerate(ref.sensors):
        got = msgs[f'/imu{i}/data']
        assert len(got) == len(s) == 2000
        assert all(m.header.frame_id == f'imu{i}' for _, m in got)
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in got])
        gyro = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for _, m in got])
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                        for _, m in got])
        assert np.array_equal(stamps, s.stamp_ns) and np.array_equal(gyro, s.gyro)
        assert np.array_equal(acc, s.accel)
        assert got[0][1].orientation_covariance[0] == -1.0  # REP 145
    truth = msgs['/truth/imu']
    assert len(truth) == len(ref.truth)
    assert np.allclose([m.angular_velocity.z for _, m in truth], ref.truth.gyro[:, 2], rtol=0, atol=0)
    side = yaml.safe_load((out / SIDECAR_NAME).read_text())
    assert side['seed'] == 5 and len(side['sensors']) == 3
    g = side['sensors'][0]['gyro_datasheet']
    assert np.allclose(g['noise_density_deg_per_sqrt_h'], 0.36)
    assert np.allclose(g['random_walk_deg_per_h_per_sqrt_h'], 27.0)
    assert np.allclose(side['sensors'][2]['gyro']['rate_ramp_slope'], ref.params[2].rate_ramp_slope)
    # the sidecar is a config: it reproduces the run exactly
    again = tmp_path / 'again'
    p = sim(exe, str(again), '--config', str(out / SIDECAR_NAME), '--quiet')
    assert p.returncode == 0 and p.stdout == ''
    a2 = read_bag(again)
    for topic in msgs:
        assert [m.angular_velocity.x for _, m in a2[topic]] == [m.angular_velocity.x for _, m in msgs[topic]]


def test_sqlite3_storage_and_config_file(exe, tmp_path) -> None:
    cfg = tmp_path / 'c.yaml'
    cfg.write_text(yaml.safe_dump({
        'sensor_count': 2, 'duration_s': 5,
        'sensors': [{'rate_hz': 50}, {'rate_hz': 200, 'drop_probability': 0.1}]}))
    out = tmp_path / 'db'
    p = sim(exe, str(out), '--config', str(cfg), '--storage', 'sqlite3', '--seed', '2')
    assert p.returncode == 0, p.stderr
    assert list(out.glob('*.db3'))
    msgs = read_bag(out)
    assert len(msgs['/imu0/data']) == 250
    ref = simulate_array(SimulationConfig.from_dict(yaml.safe_load(cfg.read_text())), 2)
    assert len(msgs['/imu1/data']) == len(ref.sensors[1]) < 1000


def test_bad_config_key_is_one_line_error(exe, tmp_path) -> None:
    cfg = tmp_path / 'bad.yaml'
    cfg.write_text('defaults:\n  gyro:\n    noise_densty_deg_per_sqrt_h: 0.3\n')
    p = sim(exe, str(tmp_path / 'x'), '--config', str(cfg))
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('simulate: error:')
    assert str(cfg) in lines[0] and 'defaults.gyro.noise_densty_deg_per_sqrt_h' in lines[0]
    assert not (tmp_path / 'x').exists()


def test_bad_values_and_outputs_are_one_line_errors(tmp_path, capsys) -> None:
    # in-process through the console script's main (the same cli.run wrapper), to save start-ups
    cfg = tmp_path / 'neg.yaml'
    cfg.write_text('defaults: {gyro: {random_walk: -1}}\n')
    (tmp_path / 'afile').write_text('keep me')
    (tmp_path / 'notabag').mkdir()
    (tmp_path / 'notabag' / 'precious.txt').write_text('keep me')
    cases = [
        ([str(tmp_path / 'x'), '--config', str(cfg)], 'must be >= 0'),
        ([str(tmp_path / 'no' / 'such' / 'dir')], 'does not exist'),
        ([str(tmp_path / 'afile')], 'not a directory'),
        ([str(tmp_path / 'notabag')], 'not a rosbag2'),
        ([str(tmp_path / 'x'), '--config', str(tmp_path / 'missing.yaml')], 'not found'),
        ([str(tmp_path / 'x'), '--sensors', '0'], '--sensors'),
        ([str(tmp_path / 'x'), '--profile', str(tmp_path / 'none.csv')], 'none.csv'),
    ]
    for args, match in cases:
        rc = simulate_main([*args, '--duration', '2'])
        err = capsys.readouterr().err
        assert rc == 2, (args, err)
        assert len(err.strip().splitlines()) == 1 and match in err, (args, err)
        assert err.startswith('simulate: error: ')
    assert (tmp_path / 'afile').read_text() == 'keep me'
    assert (tmp_path / 'notabag' / 'precious.txt').read_text() == 'keep me'
    assert not (tmp_path / 'x').exists()
    assert not [f for f in tmp_path.iterdir() if f.name.startswith('.')]  # no temporaries left


def test_example_configs_parse_and_table1_is_the_default() -> None:
    from virtual_gyro.tools.simulate import load_config_file

    root = Path(__file__).resolve().parents[1] / 'config'
    table1 = SimulationConfig.from_dict(load_config_file(root / 'simulate_table1.yaml'),
                                        root / 'simulate_table1.yaml')
    assert table1.to_dict() == SimulationConfig.from_dict({}).to_dict()
    for name in ('simulate_static4.yaml', 'simulate_dynamic4.yaml'):
        cfg = SimulationConfig.from_dict(load_config_file(root / name), root / name)
        assert cfg.n == 4
