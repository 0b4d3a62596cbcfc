#!/usr/bin/env python3
"""Benchmark: calibration_node against the straightforward pipeline, on the same bag.

The load (the issue's bar): a 1 h, 4-IMU, 100 Hz rosbag2 (1.44 M Imu messages) to YAML and plot
in ≤ 10 s, and ≥ 5x faster than rosbags' generic deserializer + allantools' octave-grid ``oadev``
(gyro and accelerometer, every sensor). Both run in this process's machine, one after the other.
Also prints the agreement of our deviations with allantools' at common τ.

    python bench/calibration.py [--minutes 60] [--sensors 4] [--bag DIR] [--keep]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_bag(path: Path, minutes: float, sensors: int) -> int:
    from virtual_gyro.core.simulator import SimulationConfig, simulate_array
    from virtual_gyro.io.bag import write_imu_bag

    cfg = SimulationConfig.from_dict({'sensor_count': sensors, 'duration': minutes * 60.0})
    sim = simulate_array(cfg, seed=0)
    write_imu_bag(path, sim.sensors)
    return sum(len(s) for s in sim.sensors)


def ours(bag: Path, out: Path) -> tuple[float, float]:
    exe = ROOT / 'install' / 'virtual_gyro' / 'lib' / 'virtual_gyro' / 'calibration_node'
    cmd = [str(exe)] if exe.exists() else [sys.executable, '-m', 'virtual_gyro.tools.calibration_cli']
    env = dict(os.environ)
    # the source tree first; the install's site-packages hold the entry point's metadata (what
    # `source install/setup.bash` adds)
    py = f'python{sys.version_info.major}.{sys.version_info.minor}'
    site = ROOT / 'install' / 'virtual_gyro' / 'lib' / py / 'site-packages'
    env['PYTHONPATH'] = os.pathsep.join([str(ROOT), str(site), env.get('PYTHONPATH', '')])
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd + [str(bag), '--output', str(out / 'cal.yaml'), '--plot', str(out / 'allan.png'),
                          '--quiet'], check=True, env=env, cwd=out)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def baseline(bag: Path) -> tuple[float, float, dict]:
    """rosbags' generic reader/deserializer into arrays, then allantools.oadev(taus='octave')."""
    import allantools
    from rosbags.highlevel import AnyReader

    t0 = time.perf_counter()
    c0 = time.process_time()
    data: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.msgtype == 'sensor_msgs/msg/Imu']
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            st = m.header.stamp
            w, a = m.angular_velocity, m.linear_acceleration
            data.setdefault(conn.topic, []).append((st.sec * 1e9 + st.nanosec, w.x, w.y, w.z, a.x, a.y, a.z))
    arrays = {k: np.array(v) for k, v in data.items()}
    t_read = time.perf_counter() - t0
    devs = {}
    for topic, arr in arrays.items():
        rate = 1e9 / np.median(np.diff(arr[:, 0]))
        for c in range(1, 7):
            devs[(topic, c - 1)] = allantools.oadev(arr[:, c], rate=rate, data_type='freq', taus='octave')[:2]
    return time.perf_counter() - t0, time.process_time() - c0, t_read, (arrays, devs)


def agreement(arrays: dict, devs: dict) -> tuple[float, float, int]:
    """Max relative difference of our OADEV vs allantools' at the octave τ (m < 32 / m ≥ 32)."""
    from virtual_gyro.core import allan

    full, part, n = 0.0, 0.0, 0
    for (topic, c), (taus, ad) in devs.items():
        arr = arrays[topic]
        dt = float(np.median(np.diff(arr[:, 0]))) * 1e-9
        m = np.rint(np.asarray(taus) / dt).astype(int)
        keep = m <= len(arr) // 4
        _, ours_dev = allan.oadev(arr[:, c + 1], dt, m=m[keep])
        rel = np.abs(ours_dev / np.asarray(ad)[keep] - 1)
        small = m[keep] < 32
        full = max(full, float(rel[small].max()))
        if (~small).any():
            part = max(part, float(rel[~small].max()))
        n += int(keep.sum())
    return full, part, n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--minutes', type=float, default=60.0)
    ap.add_argument('--sensors', type=int, default=4)
    ap.add_argument('--bag', type=Path, help='use this bag instead of simulating one')
    ap.add_argument('--keep', action='store_true', help='keep the simulated bag')
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix='vg_bench_cal_'))
    try:
        bag = args.bag
        if bag is None:
            bag = work / 'array'
            t = time.perf_counter()
            n = make_bag(bag, args.minutes, args.sensors)
            print(f'bag: {n} Imu messages ({args.sensors} IMUs, {args.minutes:g} min, 100 Hz), '
                  f'simulated and written in {time.perf_counter() - t:.1f} s')
        print(f'machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, '
              f'Python {platform.python_version()}')
        load = os.getloadavg()[0]
        t_ours, cpu_ours = ours(bag, work)
        print(f'ours      calibration_node BAG --output --plot: {t_ours:6.2f} s wall, {cpu_ours:6.2f} s CPU '
              '(bar: <= 10 s for 1 h x 4 IMUs)')
        t_base, cpu_base, t_read, (arrays, devs) = baseline(bag)
        print(f'baseline  rosbags deserialize + allantools oadev(octave): {t_base:6.2f} s wall, '
              f'{cpu_base:6.2f} s CPU (read {t_read:.2f} s, oadev {t_base - t_read:.2f} s)')
        print(f'ratio     baseline / ours = {t_base / t_ours:.1f}x wall, {cpu_base / cpu_ours:.1f}x CPU '
              f'(bar: >= 5x; load average at start {load:.2f} on {os.cpu_count()} cores)')
        full, part, n = agreement(arrays, devs)
        print(f'agreement at {n} common octave tau: max |ours/allantools - 1| = {full:.1e} '
              f'(m < 32, full overlap), {part:.1e} (m >= 32, phase decimated by m/16..m/32)')
        if args.keep and args.bag is None:
            print(f'bag kept at {bag}')
            return 0
    finally:
        if not (args.keep and args.bag is None):
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
