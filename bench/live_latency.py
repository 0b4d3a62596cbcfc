"""Live-node load tests of fusion_node (issue 5 and issue 15 performance bars), two scenarios.

**array16** (issue 5): 16 IMUs at 400 Hz, all stamped alike. Targets: no dropped epochs; p99 latency
<= 5 ms from the arrival of the sample that completes an epoch's output to the arrival of the fused
message at a subscriber; node CPU <= 1.5x the CPU of a bare rclpy node that subscribes (raw=True) to
the same 16 topics, measured in the same run. Also printed, as the floors rclpy and DDS allow here:
a bare subscriber (CPU) and a bare relay (subscribe + republish one topic: CPU and latency), and
the node with ``publish_ahead: false`` (before issue 15: each output waits for the last input of
its epoch).

**mixed** (issue 15): 4 IMUs at 50, 100, 100 and 200 Hz with random sampling phases and a driver
delay of 0.1-1 ms, the 200 Hz one the reference sensor (an output per sample: the most outputs, and
the longest wait for the 50 Hz one), imu1 silent for 6 s. Target: p99 <= 5 ms while all sensors
are healthy and p99 <= 5 ms while imu1 is silent, with the default ``publish_ahead: true``; the
same run measures ``publish_ahead: false`` as the baseline.

Latency: from the moment the bench's publisher returned from publishing the sample that completes
an output to the arrival of that output at a recorder (a separate process; CLOCK_MONOTONIC,
shared by all processes): transport both ways included, an upper bound of the node's own delay.
The sample that completes an output is the reference sample at its time with ``publish_ahead``
(the node publishes on its arrival), and without it the last input the output needs (array16:
the last of the epoch's 16), or in the mixed scenario, where the node waits for the slowest
sensor, the reference sample too: the wait for the slower sensors is what the figure shows.

    python bench/live_latency.py                       # both scenarios, 60 s per phase
    python bench/live_latency.py --duration 10         # quick
    python bench/live_latency.py --scenario mixed      # one of them
    python bench/live_latency.py --set fault_detection=false   # any extra node parameter
    chrt -f 10 python bench/live_latency.py           # on a shared machine (root): real-time priority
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
#: the node's CPU is also printed per window of this many seconds of the measured time
CPU_WINDOW_S = 10.0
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
    """Publish N topics at RATE_HZ (raw CDR) for a.duration s; log (stamp, t_last_input,
    t_first_input) per epoch (the first: the reference sensor imu0's)."""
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
    log = np.zeros((n_epochs, 3), dtype=np.int64)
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
            pubs[0].publish(payloads[0][j])
            first = time.monotonic_ns()
            for i in range(1, a.n):
                pubs[i].publish(payloads[i][j])
            log[k + j] = (stamps[j], time.monotonic_ns(), first)
        k += m
    time.sleep(1.0)
    np.save(a.out, log)
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


#: the mixed array of issue 15: the rates, the reference sensor (the 200 Hz one), the sensor that goes
#: silent and its silence (s of the measured time, after the warm-up)
MIXED_RATES = (50.0, 100.0, 100.0, 200.0)
MIXED_REFERENCE = 3
MIXED_SILENT = 1
MIXED_SILENCE_S = (6.0, 12.0)


def mixed_schedule(duration_s: float, seed: int = 0) -> np.ndarray:
    """(sensor, stamp offset ns, publication offset ns) of every message of the mixed scenario, in
    publication order: random sampling phases, a driver delay of 0.1-1 ms, the silent sensor's
    messages in its silence left out."""
    rng = np.random.default_rng(seed)
    lo, hi = (round((WARMUP_S + x) * 1e9) for x in MIXED_SILENCE_S)
    rows = []
    for i, r in enumerate(MIXED_RATES):
        per = round(1e9 / r)
        t = int(rng.integers(0, per)) + np.arange(int(duration_s * r), dtype=np.int64) * per
        t = t[t < duration_s * 1e9]
        if i == MIXED_SILENT:
            t = t[(t < lo) | (t >= hi)]
        rows.append(np.stack([np.full(t.size, i), t, t + rng.integers(100_000, 1_000_000, t.size)], axis=1))
    out = np.concatenate(rows)
    return out[np.argsort(out[:, 2], kind='stable')]


def role_mixed_publisher(a: argparse.Namespace) -> None:
    """Publish the mixed scenario (raw CDR) for a.duration s; log (sensor, stamp, stamp offset,
    publication ns) per message."""
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    from virtual_gyro.core.series import ImuSeries
    from virtual_gyro.io.imu_cdr import encode_imu_batch
    rclpy, ctx = _ros(a.domain)
    node = Node('bench_mixed_pub', context=ctx)
    n = len(MIXED_RATES)
    pubs = [node.create_publisher(Imu, t, qos_profile_sensor_data) for t in topics(n)]
    end = time.monotonic() + 20
    while any(p.get_subscription_count() < 1 for p in pubs):
        if time.monotonic() > end:
            raise SystemExit('publisher: subscribers did not match')
        time.sleep(0.05)
    time.sleep(0.5)
    sched = mixed_schedule(a.duration)
    base = time.time_ns() // 1_000_000_000 * 1_000_000_000
    rng = np.random.default_rng(1)
    payloads: list[list[bytes]] = []
    for i, r in enumerate(MIXED_RATES):
        st = base + sched[sched[:, 0] == i, 1]
        m = st.size
        payloads.append(encode_imu_batch(ImuSeries(
            topic=topics(n)[i], frame_id=f'imu{i}', stamp_ns=st,
            gyro=rng.normal(0, GYRO_DENSITY * np.sqrt(r), (m, 3)),
            accel=rng.normal(0, ACCEL_DENSITY * np.sqrt(r), (m, 3)) + [0, 0, 9.81])))
    nxt = [0] * n
    log = np.zeros((len(sched), 4), dtype=np.int64)
    t_start = time.monotonic_ns() + 20_000_000
    Path(a.out + '.started').touch()
    for k, (i, off, due) in enumerate(sched.tolist()):
        due += t_start
        while (now := time.monotonic_ns()) < due:
            if due - now > 300_000:
                time.sleep((due - now - 200_000) * 1e-9)
        pubs[i].publish(payloads[i][nxt[i]])
        nxt[i] += 1
        log[k] = (i, base + off, off, time.monotonic_ns())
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


def role_relay_mixed(a: argparse.Namespace) -> None:
    """The mixed scenario's floor: subscribe raw to its topics, republish the reference one on
    /bench/relay (each message's stamp then arrives at the recorder as an output would)."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu
    rclpy, ctx = _ros(a.domain)
    node = rclpy.create_node('bench_relay', context=ctx)
    pub = node.create_publisher(Imu, '/bench/relay', qos_profile_sensor_data)
    for i, t in enumerate(topics(len(MIXED_RATES))):
        node.create_subscription(Imu, t, pub.publish if i == MIXED_REFERENCE else (lambda _raw: None),
                                 qos_profile_sensor_data, raw=True)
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


def write_calibration(path: Path, n: int, rate: float, rates: tuple[float, ...] | None = None) -> None:
    """The bench's calibration: n IMUs at ``rate`` (or at ``rates``), the load's noise terms."""
    from virtual_gyro.core.calibration import Calibration, NoiseTerms, SensorCalibration, save_calibration
    deg_h = np.pi / 180 / 3600
    rates = rates or (rate,) * n
    sensors = [SensorCalibration(
        name=f'imu{i}', topic=t, rate_hz=rates[i],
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


def epoch_latencies(pub_out: str | Path, rec_out: str | Path, skip: int, col: int = 1
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(sent epochs after the first ``skip``, latency in ms of each one that arrived): from the
    publisher's (stamp, last input ns, first input ns) log (``col`` 1: from the last input, 2: from
    the first, the reference sensor's) and the recorder's (stamp, arrival ns) log."""
    sent = np.load(pub_out)[skip:]
    got = np.load(rec_out)
    arrival = dict(zip(got[:, 0].tolist(), got[:, 1].tolist(), strict=True))
    lat = np.array([arrival[r[0]] - r[col] for r in sent.tolist() if r[0] in arrival], dtype=float) * 1e-6
    return sent, lat


def start_node(a: argparse.Namespace, tmp: Path, name: str, params: dict, cal: str = 'cal.yaml',
               n_topics: int | None = None) -> subprocess.Popen:
    """fusion_node on the bench's calibration and topics, with ``params`` and the --set ones."""
    path = tmp / f'{name}_params.yaml'
    extra = {k: yaml.safe_load(v) for k, _, v in (kv.partition('=') for kv in a.set)}
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        'calibration_file': str(tmp / cal), 'input_topics': topics(n_topics or a.n),
        'qos': 'sensor_data', 'frame_id': 'base_link', **params, **extra}}}))
    env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain))
    prof = ['-m', 'cProfile', '-o', f'{a.profile}.{name}'] if a.profile else []
    return subprocess.Popen([sys.executable, *prof, fusion_exe(), '--ros-args', '--params-file', str(path)],
                            env=env)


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
    else:       # 'fusion' (publish ahead, the default) or 'fusion_baseline' (publish_ahead: false)
        subj = start_node(a, tmp, subject, {'publish_ahead': subject == 'fusion'})
        procs.append(child('recorder', a, rec_out, executor='events', stop=stop, topic='/virtual_gyro/imu'))
    pub_out = tmp / f'{subject}_pub.npy'
    pub = child('publisher', a, pub_out, duration=a.duration + WARMUP_S, match=match)
    while not _publishing(pub, Path(str(pub_out) + '.started')):
        time.sleep(0.05)
    time.sleep(WARMUP_S)
    marks = [(time.monotonic(), cpu_seconds(subj.pid))]     # (wall, CPU s) every CPU_WINDOW_S
    end = marks[0][0] + a.duration - 0.5
    while (now := time.monotonic()) < end:
        time.sleep(min(CPU_WINDOW_S, end - now))
        marks.append((time.monotonic(), cpu_seconds(subj.pid)))
    (w0, c0), (w1, c1) = marks[0], marks[-1]
    if pub.wait() != 0:
        raise SystemExit(f'{subject}: the publisher failed')
    time.sleep(0.5)
    stop.touch()
    for p in procs:
        p.wait()
    if subject.startswith('fusion'):
        subj.send_signal(2)
        rc = subj.wait(timeout=10)
    else:
        rc = subj.wait()
    windows = zip(marks, marks[1:], strict=False)
    res = {'cpu': (c1 - c0) / (w1 - w0), 'rc': rc,
           'cpu_windows': [(cb - ca) / (wb - wa) for (wa, ca), (wb, cb) in windows]}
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
    # from the sample that completes the output: imu0's with publish ahead, else the last one
    sent, lat = epoch_latencies(pub_out, rec_out, int(WARMUP_S * a.rate), col=2 if subject == 'fusion' else 1)
    res.update(epochs=len(sent), received=len(lat), dropped=len(sent) - len(lat))
    if len(lat):
        res.update(p50=float(np.percentile(lat, 50)), p99=float(np.percentile(lat, 99)), max=float(lat.max()))
        if len(lat) == len(sent):          # (per window only without drops: the rows then align)
            res['p99_windows'] = window_p99(sent[:, 0], lat)
    return res


def window_p99(stamp_ns: np.ndarray, lat: np.ndarray) -> list[float]:
    """The latency p99 (ms) per CPU_WINDOW_S of stamp time, from the first stamp."""
    k = ((stamp_ns - stamp_ns[0]) // round(CPU_WINDOW_S * 1e9)).astype(np.int64)
    return [float(np.percentile(lat[k == w], 99)) for w in range(int(k.max()) + 1) if (k == w).any()]


def measure_mixed(a: argparse.Namespace, tmp: Path, ahead: bool | None) -> dict:
    """One phase of the mixed scenario: fusion_node with ``publish_ahead`` = ``ahead`` (None: the
    bare relay of the reference topic instead); the latency of each output from the publication of
    the reference sample at its time, healthy and while the silent sensor is silent."""
    name = {True: 'mixed_ahead', False: 'mixed_baseline', None: 'mixed_relay'}[ahead]
    stop = tmp / f'{name}.stop'
    rec_out, pub_out = tmp / f'{name}_rec.npy', tmp / f'{name}_pub.npy'
    dur = max(a.duration, MIXED_SILENCE_S[1] + 4.0)
    if ahead is None:
        subj = child('relay_mixed', a, tmp / 'relay_mixed.out', stop=stop)
        topic = '/bench/relay'
    else:
        subj = start_node(a, tmp, name, {'publish_ahead': ahead, 'reference_sensor': MIXED_REFERENCE},
                          cal='mixed_cal.yaml', n_topics=len(MIXED_RATES))
        topic = '/virtual_gyro/imu'
    rec = child('recorder', a, rec_out, executor='events', stop=stop, topic=topic)
    pub = child('mixed_publisher', a, pub_out, duration=dur + WARMUP_S)
    while not _publishing(pub, Path(str(pub_out) + '.started')):
        time.sleep(0.05)
    time.sleep(WARMUP_S)
    c0, w0 = cpu_seconds(subj.pid), time.monotonic()
    if pub.wait() != 0:
        raise SystemExit(f'{name}: the publisher failed')
    c1, w1 = cpu_seconds(subj.pid), time.monotonic()
    time.sleep(0.5)
    stop.touch()
    rec.wait()
    if ahead is not None:
        subj.send_signal(2)
    rc = subj.wait(timeout=10)
    log = np.load(pub_out)
    got = np.load(rec_out)
    arrival = dict(zip(got[:, 0].tolist(), got[:, 1].tolist(), strict=True))
    ref = log[(log[:, 0] == MIXED_REFERENCE) & (log[:, 2] >= WARMUP_S * 1e9)]
    have = np.array([st in arrival for st in ref[:, 1].tolist()], dtype=bool)
    lat = np.array([arrival[st] - t for st, t in ref[have][:, [1, 3]].tolist()], dtype=float) * 1e-6
    off = ref[have, 2] * 1e-9 - WARMUP_S
    lo, hi = MIXED_SILENCE_S
    parts = {'healthy': (off < lo) | (off >= hi + 1.0), 'silent': (off >= lo) & (off < hi),
             'overall': np.ones(off.size, dtype=bool)}
    res = {'cpu': (c1 - c0) / (w1 - w0), 'rc': rc, 'outputs': int(have.sum()), 'expected': len(ref)}
    for k, sel in parts.items():
        if sel.any():
            res[k] = {'p50': float(np.percentile(lat[sel], 50)), 'p99': float(np.percentile(lat[sel], 99)),
                      'max': float(lat[sel].max()), 'n': int(sel.sum())}
    return res


def run_mixed(a: argparse.Namespace, tmp: Path) -> bool:
    """The mixed scenario: the baseline (publish_ahead: false) and the default, one after the other."""
    write_calibration(tmp / 'mixed_cal.yaml', len(MIXED_RATES), 0.0, MIXED_RATES)
    rates = '/'.join(f'{r:g}' for r in MIXED_RATES)
    print(f'mixed: {len(MIXED_RATES)} IMUs at {rates} Hz, random phases, 0.1-1 ms driver delay; reference '
          f'imu{MIXED_REFERENCE}; imu{MIXED_SILENT} silent from {MIXED_SILENCE_S[0]:g} to '
          f'{MIXED_SILENCE_S[1]:g} s; latency from the publication of the reference sample to the '
          f'arrival of its output')
    out = {}
    for ahead in (None, False, True):
        r = out[ahead] = measure_mixed(a, tmp, ahead)
        what = {None: 'bare relay of the reference topic (the floor)', False: 'publish_ahead false (before)',
                True: 'publish_ahead true (default)'}[ahead]
        figs = '; '.join(f'{k} p50 {r[k]["p50"]:.3f} p99 {r[k]["p99"]:.3f} max {r[k]["max"]:.3f} ms'
                         for k in ('healthy', 'silent', 'overall') if k in r)
        print(f'  {what}: {figs}; outputs {r["outputs"]}/{r["expected"]}; CPU {r["cpu"] * 100:.1f}%; '
              f'exit code {r["rc"]}')
    b, n = out[False], out[True]
    for k in ('healthy', 'silent'):
        if k in b and k in n:
            gain = b[k]['p99'] / max(n[k]['p99'], 1e-9)
            print(f'  p99 {k}: {b[k]["p99"]:.3f} -> {n[k]["p99"]:.3f} ms ({gain:.1f}x less; target <= 5 ms)')
    ok = all(k in n and n[k]['p99'] <= 5.0 for k in ('healthy', 'silent'))
    print(f'mixed: {"PASS" if ok else "FAIL"}')
    return ok


def run_array16(a: argparse.Namespace, tmp: Path) -> bool:
    """The 16 x 400 Hz load: bare subscribers, a relay, the node before (publish_ahead: false) and now."""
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
    before = measure(a, tmp, 'fusion_baseline')
    node = measure(a, tmp, 'fusion')
    ratio = node['cpu'] / bare['cpu'] if bare['cpu'] > 0 else float('inf')
    label = f'fusion_node ({", ".join(a.set)})' if a.set else 'fusion_node (default parameters)'
    print(f'{label}: CPU {node["cpu"] * 100:.1f}% ({ratio:.2f}x bare subscriber; target <= 1.5x), '
          f'latency p50 {node.get("p50", 0):.3f} p99 {node.get("p99", 0):.3f} '
          f'max {node.get("max", 0):.3f} ms (target p99 <= 5 ms), '
          f'dropped epochs {node["dropped"]}/{node["epochs"]} (target 0), exit code {node["rc"]}')
    print(f'  before, publish_ahead false (latency from the last input of the epoch): CPU '
          f'{before["cpu"] * 100:.1f}% ({before["cpu"] / max(bare["cpu"], 1e-9):.2f}x bare), latency p50 '
          f'{before.get("p50", 0):.3f} p99 {before.get("p99", 0):.3f} max {before.get("max", 0):.3f} ms, '
          f'dropped epochs {before["dropped"]}/{before["epochs"]}; CPU now / before '
          f'{node["cpu"] / max(before["cpu"], 1e-9):.2f}x')
    if bare['cpu'] > 0 and len(node['cpu_windows']) > 1:
        windows = ' '.join(f'{c / bare["cpu"]:.2f}' for c in node['cpu_windows'])
        fast = [st['values'].get('filter_fast_epochs', st['values'].get('fast_epochs', '?'))
                for name, st in node.get('diagnostics', {}).items() if name.endswith('filter')]
        print(f'  CPU per {CPU_WINDOW_S:g} s of the measured time, x bare subscriber: {windows} (the exact '
              'filter converges from its prior first, then runs on its frozen periodic gains: '
              f'{fast[0] if fast else "?"} fast-path epochs at the end)')
    if node.get('p99_windows'):
        p99s = ' '.join(f'{v:.2f}' for v in node['p99_windows'])
        print(f'  latency p99 per {CPU_WINDOW_S:g} s, ms: {p99s}')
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
    ok = node['dropped'] == 0 and node.get('p99', 1e9) <= 5.0 and ratio <= 1.5
    print(f'array16: {"PASS" if ok else "FAIL"}')
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--scenario', choices=('both', 'array16', 'mixed'), default='both',
                    help='array16: 16 IMUs x 400 Hz; mixed: 4 IMUs at 50-200 Hz, one silent for 6 s')
    ap.add_argument('--duration', type=float, default=60.0, help='measured seconds per phase')
    ap.add_argument('--n', type=int, default=N_SENSORS)
    ap.add_argument('--rate', type=float, default=RATE_HZ)
    ap.add_argument('--domain', type=int, default=150 + os.getpid() % 50)
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='an extra fusion_node parameter, e.g. --set fault_detection=false')
    ap.add_argument('--profile', default=None, metavar='FILE',
                    help="cProfile the node's process into FILE.<phase>")
    ap.add_argument('--role', default=None, help=argparse.SUPPRESS)
    ap.add_argument('--out', default=None, help=argparse.SUPPRESS)
    ap.add_argument('--match', type=int, default=N_SENSORS, help=argparse.SUPPRESS)
    ap.add_argument('--stop', default=None, help=argparse.SUPPRESS)
    ap.add_argument('--topic', default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role:
        {'publisher': role_publisher, 'mixed_publisher': role_mixed_publisher, 'bare': role_bare,
         'relay': role_relay, 'relay_mixed': role_relay_mixed, 'recorder': role_recorder}[a.role](a)
        return 0
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    policy = {os.SCHED_OTHER: 'SCHED_OTHER', os.SCHED_FIFO: 'SCHED_FIFO', os.SCHED_RR: 'SCHED_RR'}.get(
        os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
    print(f'scheduling of the bench processes: {policy} priority {os.sched_getparam(0).sched_priority} '
          '(on a shared machine: `chrt -f 10 python bench/live_latency.py`, as root; the processes then '
          'preempt the others, as a quiet machine would let them run)')
    ok = True
    with tempfile.TemporaryDirectory(prefix='vg_live_') as d:
        tmp = Path(d)
        if a.scenario in ('both', 'array16'):
            ok &= run_array16(a, tmp)
        if a.scenario in ('both', 'mixed'):
            ok &= run_mixed(a, tmp)
        print(f'machine load average {os.getloadavg()[0]:.2f} after the run (other processes share the '
              f'cores: above ~{os.cpu_count() - 1.5:.1f} the figures measure the contention)')
        print('PASS' if ok else 'FAIL')
    return 0


if __name__ == '__main__':
    sys.exit(main())
