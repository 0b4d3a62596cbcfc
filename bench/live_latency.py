"""Live-node load test: 16 IMUs at 400 Hz into one fusion_node (issue 5 performance bars).

Targets: no dropped epochs; p99 latency <= 5 ms from the arrival of the last input of an epoch to
the arrival of the fused message at a subscriber; node CPU <= 1.5x the CPU of a bare rclpy node
that subscribes (raw=True) to the same 16 topics, measured in the same run. Also printed, as the
floors rclpy and DDS allow here: a bare subscriber (CPU) and a bare relay (subscribe + republish
one topic: CPU and latency).

Latency clock: CLOCK_MONOTONIC, shared by all processes. "Arrival of the last input" is taken as
the moment the publisher returned from publishing it (so transport of the input is included: the
figure is an upper bound). The recorder is a separate process.

    python bench/live_latency.py                 # 60 s per phase (3 phases)
    python bench/live_latency.py --duration 10   # quick
    python bench/live_latency.py --set fault_detection=false   # any extra node parameter
Run it with the package built (`make build; source install/setup.bash`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

N_SENSORS = 16
RATE_HZ = 400.0
WARMUP_S = 3.0
CLK_TCK = os.sysconf('SC_CLK_TCK')


def topics(n: int) -> list[str]:
    return [f'/imu{i}/data' for i in range(n)]


# ------------------------------------------------------------------ roles (child processes)

def _ros(domain: int):
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    return rclpy, ctx


def role_publisher(a: argparse.Namespace) -> None:
    """Publish N topics at RATE_HZ (raw CDR) for a.duration s; log (stamp, t_last_input) per epoch."""
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    from virtual_gyro.core.series import ImuSeries
    from virtual_gyro.io.imu_cdr import encode_imu_batch
    rclpy, ctx = _ros(a.domain)
    node = Node('bench_pub', context=ctx)
    pubs = [node.create_publisher(Imu, t, qos_profile_sensor_data) for t in topics(a.n)]
    end = time.monotonic() + 20
    while any(p.get_subscription_count() < 1 for p in pubs[:a.match]):
        if time.monotonic() > end:
            raise SystemExit('publisher: subscribers did not match')
        time.sleep(0.05)
    time.sleep(0.5)
    rng = np.random.default_rng(0)
    period_ns = round(1e9 / a.rate)
    chunk = int(a.rate)                      # one second of messages encoded at a time
    sg, sa = GYRO_DENSITY * np.sqrt(a.rate), ACCEL_DENSITY * np.sqrt(a.rate)   # per-sample σ
    t0_stamp = time.time_ns() // period_ns * period_ns
    n_epochs = int(a.duration * a.rate)
    log = np.zeros((n_epochs, 2), dtype=np.int64)
    t_start = time.monotonic_ns() + 20_000_000
    Path(a.out + '.started').touch()
    k = 0
    while k < n_epochs:
        m = min(chunk, n_epochs - k)
        stamps = t0_stamp + (k + np.arange(m, dtype=np.int64)) * period_ns
        payloads = [encode_imu_batch(ImuSeries(
            topic=t, frame_id=f'imu{i}', stamp_ns=stamps, gyro=rng.normal(0, sg, (m, 3)),
            accel=rng.normal(0, sa, (m, 3)) + [0, 0, 9.81])) for i, t in enumerate(topics(a.n))]
        for j in range(m):
            due = t_start + (k + j) * period_ns
            while (now := time.monotonic_ns()) < due:
                if due - now > 300_000:
                    time.sleep((due - now - 200_000) * 1e-9)
            for i in range(a.n):
                pubs[i].publish(payloads[i][j])
            log[k + j] = (stamps[j], time.monotonic_ns())
        k += m
    time.sleep(1.0)
    np.save(a.out, log)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _executor(ctx):
    """The executor of the helper processes: VG_BENCH_EXECUTOR = single_threaded (default) or events."""
    if os.environ.get('VG_BENCH_EXECUTOR', 'single_threaded') == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=ctx)
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=ctx)


def _spin_until_stop(ctx, node, stop: Path, on_check=None) -> None:
    ex = _executor(ctx)
    ex.add_node(node)
    k = 0
    while True:
        ex.spin_once(timeout_sec=0.1)
        k += 1
        if k % 64 == 0:
            if on_check is not None:
                on_check()
            if stop.exists():
                return


def role_bare(a: argparse.Namespace) -> None:
    """Subscribe raw to the N topics and count (the floor of an rclpy subscriber)."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu
    rclpy, ctx = _ros(a.domain)
    node = rclpy.create_node('bench_bare', context=ctx)
    count = [0]
    timeline: list[tuple[float, int]] = []

    def cb(_raw: bytes) -> None:
        count[0] += 1
    for t in topics(a.n):
        node.create_subscription(Imu, t, cb, qos_profile_sensor_data, raw=True)
    _spin_until_stop(ctx, node, Path(a.stop), lambda: timeline.append((time.monotonic(), count[0])))
    Path(a.out).write_text(json.dumps({'received': count[0], 'timeline': timeline}))


def role_relay(a: argparse.Namespace) -> None:
    """Subscribe raw to the first topic and republish it on /bench/relay."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu
    rclpy, ctx = _ros(a.domain)
    node = rclpy.create_node('bench_relay', context=ctx)
    pub = node.create_publisher(Imu, '/bench/relay', qos_profile_sensor_data)
    node.create_subscription(Imu, topics(a.n)[0], pub.publish, qos_profile_sensor_data, raw=True)
    _spin_until_stop(ctx, node, Path(a.stop))


def role_recorder(a: argparse.Namespace) -> None:
    """Record (stamp, arrival monotonic ns) of every message on a.topic; keep the last diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Imu

    from virtual_gyro.io.imu_cdr import decode_imu_one
    rclpy, ctx = _ros(a.domain)
    node = rclpy.create_node('bench_rec', context=ctx)
    rec: list[tuple[int, int]] = []
    diag: list = []

    def cb(raw: bytes) -> None:
        t = time.monotonic_ns()
        rec.append((decode_imu_one(raw)[0], t))
    # best effort as sensor_data, but a deep reader history: it measures what the subject sends,
    # not its own queue (sensor_data keeps 5: one 13-ms pause of this process would drop a burst)
    deep = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=1000)
    node.create_subscription(Imu, a.topic, cb, deep, raw=True)
    received: list[tuple[float, int]] = []      # (arrival, messages the node received in all)

    def on_diag(m) -> None:
        diag.append(m)
        total = sum(int(kv.value) for st in m.status for kv in st.values if kv.key == 'received')
        received.append((time.monotonic(), total))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    _spin_until_stop(ctx, node, Path(a.stop))
    np.save(a.out, np.array(rec, dtype=np.int64).reshape(-1, 2))
    last = {}
    if diag:
        for s in diag[-1].status:
            last[s.name] = {'level': int.from_bytes(s.level, 'little') if isinstance(s.level, bytes)
                            else int(s.level), 'message': s.message,
                            'values': {kv.key: kv.value for kv in s.values}}
    Path(str(a.out) + '.diag.json').write_text(json.dumps({'last': last, 'timeline': received}))


# ------------------------------------------------------------------ orchestration

def cpu_seconds(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


#: the load's white noise densities (rad/s/√Hz, m/s²/√Hz): the calibration and the publisher agree,
#: so the fault detector sees consistent sensors (as on a real, calibrated array)
GYRO_DENSITY = 0.36 * np.pi / 180 / 60     # 0.36 °/√h
ACCEL_DENSITY = 1e-3


def write_calibration(path: Path, n: int, rate: float) -> None:
    from virtual_gyro.core.calibration import Calibration, NoiseTerms, SensorCalibration, save_calibration
    deg_h = np.pi / 180 / 3600
    sensors = [SensorCalibration(
        name=f'imu{i}', topic=t, rate_hz=rate,
        gyro=NoiseTerms(noise_density=np.full(3, GYRO_DENSITY),
                        random_walk=np.full(3, 27 * deg_h / 60), bias_instability=np.full(3, 7.5 * deg_h)),
        accel=NoiseTerms(noise_density=np.full(3, ACCEL_DENSITY)))
        for i, t in enumerate(topics(n))]
    save_calibration(Calibration(sensors, Calibration.identity_correlation(n),
                                 Calibration.identity_correlation(n), source={'bench': 'live_latency'}), path)


def fusion_exe() -> str:
    from ament_index_python.packages import get_package_prefix
    return str(Path(get_package_prefix('virtual_gyro')) / 'lib' / 'virtual_gyro' / 'fusion_node')


def child(role: str, a: argparse.Namespace, out: Path, executor: str = 'single_threaded',
          **extra) -> subprocess.Popen:
    cmd = [sys.executable, __file__, '--role', role, '--domain', str(a.domain), '--n', str(a.n),
           '--rate', str(a.rate), '--out', str(out)]
    for k, v in extra.items():
        cmd += [f'--{k}', str(v)]
    return subprocess.Popen(cmd, env=dict(os.environ, VG_BENCH_EXECUTOR=executor))


def _publishing(pub: subprocess.Popen, started: Path) -> bool:
    """True once the publisher has matched its subscribers and started publishing."""
    if pub.poll() is not None:
        raise SystemExit('publisher exited early')
    return started.exists()


def epoch_latencies(pub_out: str | Path, rec_out: str | Path, skip: int) -> tuple[np.ndarray, np.ndarray]:
    """(sent epochs after the first ``skip``, latency in ms of each one that arrived): from the
    publisher's (stamp, last input ns) log and the recorder's (stamp, arrival ns) log."""
    sent = np.load(pub_out)[skip:]
    got = np.load(rec_out)
    arrival = dict(zip(got[:, 0].tolist(), got[:, 1].tolist(), strict=True))
    lat = np.array([arrival[st] - t for st, t in sent.tolist() if st in arrival], dtype=float) * 1e-6
    return sent, lat


def measure(a: argparse.Namespace, tmp: Path, subject: str) -> dict:
    """One phase: start the subject (+ recorder), publish for a.duration, measure CPU and latency."""
    stop = tmp / f'{subject}.stop'
    procs = []
    rec_out = tmp / f'{subject}_rec.npy'
    match = a.n
    if subject.startswith('bare'):     # 'bare' (SingleThreadedExecutor) or 'bare_events'
        executor = 'events' if subject == 'bare_events' else 'single_threaded'
        subj = child('bare', a, tmp / f'{subject}.json', executor=executor, stop=stop)
    elif subject == 'relay':
        subj = child('relay', a, tmp / 'relay.out', stop=stop)
        procs.append(child('recorder', a, rec_out, executor='events', stop=stop, topic='/bench/relay'))
        match = 1
    else:
        params = tmp / 'params.yaml'
        extra = {k: yaml.safe_load(v) for k, _, v in (kv.partition('=') for kv in a.set)}
        params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
            'calibration_file': str(tmp / 'cal.yaml'), 'input_topics': topics(a.n),
            'qos': 'sensor_data', 'frame_id': 'base_link', **extra}}}))
        env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain))
        prof = ['-m', 'cProfile', '-o', a.profile] if a.profile else []
        cmd = [sys.executable, *prof, fusion_exe(), '--ros-args', '--params-file', str(params)]
        subj = subprocess.Popen(cmd, env=env)
        procs.append(child('recorder', a, rec_out, executor='events', stop=stop, topic='/virtual_gyro/imu'))
    pub_out = tmp / f'{subject}_pub.npy'
    pub = child('publisher', a, pub_out, duration=a.duration + WARMUP_S, match=match)
    while not _publishing(pub, Path(str(pub_out) + '.started')):
        time.sleep(0.05)
    time.sleep(WARMUP_S)
    c0, w0 = cpu_seconds(subj.pid), time.monotonic()
    time.sleep(a.duration - 0.5)
    c1, w1 = cpu_seconds(subj.pid), time.monotonic()
    if pub.wait() != 0:
        raise SystemExit(f'{subject}: the publisher failed')
    time.sleep(0.5)
    stop.touch()
    for p in procs:
        p.wait()
    if subject == 'fusion':
        subj.send_signal(2)
        rc = subj.wait(timeout=10)
    else:
        rc = subj.wait()
    res = {'cpu': (c1 - c0) / (w1 - w0), 'rc': rc}
    timeline = None
    if subject.startswith('bare'):
        timeline = json.loads((tmp / f'{subject}.json').read_text())['timeline']
    diag_file = Path(str(rec_out) + '.diag.json')
    if diag_file.exists():
        d = json.loads(diag_file.read_text())
        res['diagnostics'] = d['last']
        timeline = d['timeline']
    if timeline:
        tl = np.array(timeline, dtype=float).reshape(-1, 2)
        msgs = float(np.interp(w1, tl[:, 0], tl[:, 1]) - np.interp(w0, tl[:, 0], tl[:, 1]))
        if msgs > 0:
            res['cpu_us_per_msg'] = (c1 - c0) / msgs * 1e6
            res['msgs_per_s'] = msgs / (w1 - w0)
    if subject.startswith('bare'):
        return res
    sent, lat = epoch_latencies(pub_out, rec_out, int(WARMUP_S * a.rate))
    res.update(epochs=len(sent), received=len(lat), dropped=len(sent) - len(lat))
    if len(lat):
        res.update(p50=float(np.percentile(lat, 50)), p99=float(np.percentile(lat, 99)), max=float(lat.max()))
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=60.0, help='measured seconds per phase')
    ap.add_argument('--n', type=int, default=N_SENSORS)
    ap.add_argument('--rate', type=float, default=RATE_HZ)
    ap.add_argument('--domain', type=int, default=150 + os.getpid() % 50)
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='an extra fusion_node parameter, e.g. --set fault_detection=false')
    ap.add_argument('--profile', default=None, metavar='FILE', help="cProfile the node's process into FILE")
    ap.add_argument('--role', default=None, help=argparse.SUPPRESS)
    ap.add_argument('--out', default=None, help=argparse.SUPPRESS)
    ap.add_argument('--match', type=int, default=N_SENSORS, help=argparse.SUPPRESS)
    ap.add_argument('--stop', default=None, help=argparse.SUPPRESS)
    ap.add_argument('--topic', default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role:
        {'publisher': role_publisher, 'bare': role_bare, 'relay': role_relay,
         'recorder': role_recorder}[a.role](a)
        return 0
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    with tempfile.TemporaryDirectory(prefix='vg_live_') as d:
        tmp = Path(d)
        write_calibration(tmp / 'cal.yaml', a.n, a.rate)
        print(f'load: {a.n} IMUs x {a.rate:g} Hz, {a.duration:g} s measured per phase '
              f'(after {WARMUP_S:g} s warm-up), ROS_DOMAIN_ID={a.domain}, {os.cpu_count()} cores, '
              f'machine load average {os.getloadavg()[0]:.2f} before the run')
        bare = measure(a, tmp, 'bare')
        bare_ev = measure(a, tmp, 'bare_events')
        for b, what in ((bare, 'SingleThreadedExecutor'), (bare_ev, 'EventsExecutor')):
            print(f'bare subscriber ({a.n} raw subscriptions, {what}): CPU {b["cpu"] * 100:.1f}% of a core, '
                  f'{b.get("msgs_per_s", 0):.0f} msg/s received, {b.get("cpu_us_per_msg", 0):.1f} us CPU/msg')
        relay = measure(a, tmp, 'relay')
        print(f'bare relay (1 topic): CPU {relay["cpu"] * 100:.1f}%, latency p50 {relay.get("p50", 0):.3f} '
              f'p99 {relay.get("p99", 0):.3f} max {relay.get("max", 0):.3f} ms, '
              f'dropped {relay["dropped"]}/{relay["epochs"]}')
        node = measure(a, tmp, 'fusion')
        ratio = node['cpu'] / bare['cpu'] if bare['cpu'] > 0 else float('inf')
        label = f'fusion_node ({", ".join(a.set)})' if a.set else 'fusion_node (default parameters)'
        print(f'{label}: CPU {node["cpu"] * 100:.1f}% ({ratio:.2f}x bare subscriber; target <= 1.5x), '
              f'latency p50 {node.get("p50", 0):.3f} p99 {node.get("p99", 0):.3f} '
              f'max {node.get("max", 0):.3f} ms (target p99 <= 5 ms), '
              f'dropped epochs {node["dropped"]}/{node["epochs"]} (target 0), exit code {node["rc"]}')
        ratio_ev = node['cpu'] / bare_ev['cpu'] if bare_ev['cpu'] > 0 else float('inf')
        print(f'  against the bare subscriber on the node\'s executor (EventsExecutor): {ratio_ev:.2f}x')
        if 'cpu_us_per_msg' in node and 'cpu_us_per_msg' in bare:
            print(f'  per input message: fusion_node {node["cpu_us_per_msg"]:.1f} us CPU '
                  f'({node["msgs_per_s"]:.0f} msg/s received) vs bare {bare["cpu_us_per_msg"]:.1f} us: '
                  f'{node["cpu_us_per_msg"] / bare["cpu_us_per_msg"]:.2f}x (the CPU ratio at equal load); '
                  f'bare on EventsExecutor {bare_ev.get("cpu_us_per_msg", 0):.1f} us')
        for name, st in node.get('diagnostics', {}).items():
            v = st['values']
            if name.endswith('filter'):
                print(f'  {name}: {st["message"]}; processing p99 {v.get("processing_p99_ms")} ms')
            elif st['level'] != 0:
                print(f'  {name}: {st["message"]}')
        print(f'machine load average {os.getloadavg()[0]:.2f} after the run (other processes share the '
              f'cores: above ~{os.cpu_count() - 1.5:.1f} the figures measure the contention)')
        ok = (node['dropped'] == 0 and node.get('p99', 1e9) <= 5.0 and ratio <= 1.5)
        print('PASS' if ok else 'FAIL')
    return 0


if __name__ == '__main__':
    sys.exit(main())
