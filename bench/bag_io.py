"""Bag I/O speed: read and write rates of virtual_gyro.io.bag against rosbags' generic CDR path.

Targets (issue 2): reading >= 1,000,000 Imu messages/s from an MCAP bag in the page cache,
writing >= 300,000 messages/s. The baseline is rosbags' Reader/Writer with the generic
``deserialize_cdr``/``serialize_cdr`` (typestore ROS2_JAZZY) on the same bag, timed on a
prefix of the messages (it is ~100x slower) and reported as a rate.

    python bench/bag_io.py            # 4 topics x 1 h at 100 Hz = 1.44 M messages
    python bench/bag_io.py --quick    # 4 topics x 2 min
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from itertools import islice
from pathlib import Path

import numpy as np

try:
    import virtual_gyro  # noqa: F401  (installed, or on PYTHONPATH)
except ImportError:  # run from a checkout without the install sourced
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from virtual_gyro.core.series import ImuSeries  # noqa: E402
from virtual_gyro.io.bag import read_imu_bag, write_imu_bag  # noqa: E402


def make_series(n_topics: int, n: int, seed: int = 0) -> list[ImuSeries]:
    """``n_topics`` Imu topics of ``n`` messages at 100 Hz with random rates and constant covariances."""
    rng = np.random.default_rng(seed)
    out = []
    t0 = 1_700_000_000_000_000_000
    for i in range(n_topics):
        stamp = t0 + np.arange(n, dtype=np.int64) * 10_000_000 + i * 1000
        m = ImuSeries(topic=f'/imu{i}/data', frame_id=f'imu{i}', stamp_ns=stamp,
                      gyro=rng.normal(0, 0.01, (n, 3)), accel=rng.normal(0, 0.1, (n, 3)) + [0, 0, 9.81],
                      recv_ns=stamp + rng.integers(100_000, 200_000, n),
                      gyro_cov=np.tile(np.eye(3).ravel() * 1e-6, (n, 1)),
                      accel_cov=np.tile(np.eye(3).ravel() * 1e-4, (n, 1)))
        out.append(m)
    return out


def best_of(fn, repeat: int) -> float:
    """Shortest wall time of ``repeat`` calls (others' load on a shared machine only adds time)."""
    best = float('inf')
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def rosbags_read_rate(bag: Path, k: int) -> float:
    """Messages/s of rosbags' Reader + generic deserialize_cdr over the first ``k`` messages."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    t = time.perf_counter()
    n = 0
    with Reader(bag) as r:
        for conn, _t, raw in islice(r.messages(), k):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            _ = (msg.angular_velocity.x, msg.linear_acceleration.x)
            n += 1
    return n / (time.perf_counter() - t)


def rosbags_write_rate(series: list[ImuSeries], out: Path, k: int, storage: str) -> float:
    """Messages/s of building messages, generic serialize_cdr and rosbags' Writer for ``k`` messages."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Imu, Header, Time = T['sensor_msgs/msg/Imu'], T['std_msgs/msg/Header'], T['builtin_interfaces/msg/Time']
    Quat, Vec = T['geometry_msgs/msg/Quaternion'], T['geometry_msgs/msg/Vector3']
    per = max(1, k // len(series))
    t = time.perf_counter()
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    w = Writer(out, version=9, storage_plugin=plugin)
    if storage == 'mcap':  # same zstd chunk compression as ours
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        conns = [w.add_connection(s.topic, Imu.__msgtype__, typestore=ts) for s in series]
        for j in range(per):
            for s, c in zip(series, conns, strict=True):
                sec, nsec = divmod(int(s.stamp_ns[j]), 1_000_000_000)
                g, a = s.gyro[j], s.accel[j]
                msg = Imu(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=s.frame_id),
                          orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0),
                          orientation_covariance=s.orientation_cov[j],
                          angular_velocity=Vec(x=g[0], y=g[1], z=g[2]),
                          angular_velocity_covariance=s.gyro_cov[j],
                          linear_acceleration=Vec(x=a[0], y=a[1], z=a[2]),
                          linear_acceleration_covariance=s.accel_cov[j])
                w.write(c, int(s.recv_ns[j]), ts.serialize_cdr(msg, Imu.__msgtype__))
    return per * len(series) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='4 topics x 2 min instead of 1 h')
    ap.add_argument('--topics', type=int, default=4)
    ap.add_argument('--baseline-messages', type=int, default=40_000)
    ap.add_argument('--sqlite', action='store_true', help='also time the SQLite3 storage')
    ap.add_argument('--repeat', type=int, default=5, help='best of N runs (the machine may be shared)')
    args = ap.parse_args()
    n = 12_000 if args.quick else 360_000
    series = make_series(args.topics, n)
    total = args.topics * n
    tmp = Path(tempfile.mkdtemp(prefix='bag_io_bench.'))
    try:
        storages = ['mcap', 'sqlite3'] if args.sqlite else ['mcap']
        print(f'{total} Imu messages ({args.topics} topics x {n})')
        for storage in storages:
            bag = tmp / f'bag_{storage}'

            def write(bag=bag, storage=storage):
                shutil.rmtree(bag, ignore_errors=True)
                write_imu_bag(bag, series, storage=storage)

            tw = best_of(write, args.repeat)
            read_imu_bag(bag)  # page cache warm-up
            tr = best_of(lambda bag=bag: read_imu_bag(bag), args.repeat)
            size = sum(p.stat().st_size for p in bag.iterdir())
            base_r = rosbags_read_rate(bag, args.baseline_messages)
            base_w = rosbags_write_rate(series, tmp / f'base_{storage}', args.baseline_messages, storage)
            wr, rr = total / tw, total / tr
            print(f'[{storage}] bag {size / 1e6:.1f} MB')
            rows = (('read ', rr, tr, base_r, 1e6), ('write', wr, tw, base_w, 3e5))
            for what, rate, secs, base, target in rows:
                verdict = 'PASS' if rate >= target else 'FAIL'
                if storage != 'mcap':
                    verdict = '(targets are for MCAP)'
                elif args.quick:
                    verdict += ' (quick run: fixed costs weigh more; the targets are for the 1 h bag)'
                print(f'[{storage}] {what}: {rate:12,.0f} msg/s  ({secs:.3f} s)   '
                      f'rosbags generic: {base:10,.0f} msg/s   ratio {rate / base:6.1f}x   '
                      f'target >= {target:9,.0f}: {verdict}')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == '__main__':
    main()
