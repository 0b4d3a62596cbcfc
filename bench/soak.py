"""Soak test of the installed fusion_node (issue 6): memory, dropped epochs, latency, continuity.

    python bench/soak.py                       # 16 IMUs x 400 Hz for 10 min
    python bench/soak.py --duration 60         # shorter
    python bench/soak.py --stress              # 16 x 1 kHz: more than one rclpy thread takes here

Targets (normal): RSS growth of the node <= 5 MB after the warm-up (the first 20 % of the run, at
least 10 s), no dropped epochs, no crash (exit code 0 on SIGINT). Stress: the node degrades
gracefully: drops are counted on /diagnostics, latency stays bounded, memory flat, and the output
never stops (largest gap between fused messages). Baseline in the same run: the RSS growth of the
recorder process (a plain rclpy subscriber storing every message it gets).

Reuses bench/live_latency.py's roles (publisher, recorder) and helpers. Run it with the package
built (`make build; source install/setup.bash`).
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
import live_latency as ll  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    return float('nan')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=600.0, help='published seconds (default 600)')
    ap.add_argument('--n', type=int, default=16)
    ap.add_argument('--rate', type=float, default=None, help='Hz per IMU (default 400; 1000 with --stress)')
    ap.add_argument('--stress', action='store_true', help='16 x 1 kHz')
    ap.add_argument('--domain', type=int, default=100 + os.getpid() % 50)
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='extra node parameter')
    a = ap.parse_args()
    a.rate = a.rate or (1000.0 if a.stress else 400.0)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    with tempfile.TemporaryDirectory(prefix='vg_soak_') as d:
        tmp = Path(d)
        ll.write_calibration(tmp / 'cal.yaml', a.n, a.rate)
        params = tmp / 'params.yaml'
        extra = {k: yaml.safe_load(v) for k, _, v in (kv.partition('=') for kv in a.set)}
        params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
            'calibration_file': str(tmp / 'cal.yaml'), 'input_topics': ll.topics(a.n),
            'qos': 'sensor_data', 'frame_id': 'base_link', **extra}}}))
        print(f'soak: {a.n} IMUs x {a.rate:g} Hz for {a.duration:g} s into fusion_node '
              f'({"stress" if a.stress else "normal"}), {os.cpu_count()} cores, load average '
              f'{os.getloadavg()[0]:.2f} before', flush=True)
        env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain))
        node = subprocess.Popen([ll.fusion_exe(), '--ros-args', '--params-file', str(params)], env=env,
                                stdout=subprocess.DEVNULL, stderr=open(tmp / 'node.err', 'w'))
        stop = tmp / 'stop'
        rec_out = tmp / 'rec.npy'
        rec = ll.child('recorder', a, rec_out, executor='events', stop=stop, topic='/virtual_gyro/imu')
        pub_out = tmp / 'pub.npy'
        pub = ll.child('publisher', a, pub_out, duration=a.duration, match=a.n)
        while not ll._publishing(pub, Path(str(pub_out) + '.started')):
            if node.poll() is not None:
                raise SystemExit(f'fusion_node exited early: {(tmp / "node.err").read_text()[-500:]}')
            time.sleep(0.05)
        t0 = time.monotonic()
        warm = max(10.0, 0.2 * a.duration)
        samples = []          # (t, node RSS, recorder RSS, node CPU s)
        crashed = False
        while pub.poll() is None:
            if node.poll() is not None:
                crashed = True
                break
            samples.append((time.monotonic() - t0, rss_mb(node.pid), rss_mb(rec.pid),
                            ll.cpu_seconds(node.pid)))
            time.sleep(2.0)
        time.sleep(1.0)
        stop.touch()
        rec.wait(timeout=30)
        rc = None
        if not crashed:
            node.send_signal(2)
            rc = node.wait(timeout=15)
        S = np.array(samples)
        after = S[S[:, 0] >= warm]
        if len(after) < 2:
            after = S[-2:]
        growth = after[-1, 1] - after[0, 1]
        rec_growth = after[-1, 2] - after[0, 2]
        cpu = (after[-1, 3] - after[0, 3]) / max(after[-1, 0] - after[0, 0], 1e-9)
        skip = int(warm * a.rate)
        sent, lat = ll.epoch_latencies(pub_out, rec_out, skip)
        log = np.load(pub_out)
        got = np.load(rec_out)
        dropped = len(sent) - len(lat)
        arr = np.sort(got[:, 1]) * 1e-9
        inside = arr[(arr >= log[skip, 1] * 1e-9) & (arr <= log[-1, 1] * 1e-9)] if len(sent) else arr
        max_gap = float(np.diff(inside).max() * 1e3) if len(inside) > 1 else float('inf')
        pub_rate = (len(log) - 1) / max((log[-1, 1] - log[0, 1]) * 1e-9, 1e-9)
        diag = json.loads(Path(str(rec_out) + '.diag.json').read_text()).get('last', {}) \
            if Path(str(rec_out) + '.diag.json').exists() else {}
        print(f'publisher: {len(log)} epochs at {pub_rate:.0f} Hz achieved (asked {a.rate:g})')
        print(f'node RSS: {S[0, 1]:.1f} MB at start, {after[0, 1]:.1f} MB after the {warm:.0f}-s warm-up, '
              f'{after[-1, 1]:.1f} MB at the end: growth {growth:+.2f} MB (target <= 5 MB); '
              f'recorder (baseline, stores every message) {rec_growth:+.2f} MB')
        print(f'node CPU {cpu * 100:.0f}% of a core after the warm-up')
        if len(lat):
            print(f'epochs after warm-up: {len(sent)}, fused messages received {len(lat)}, dropped {dropped} '
                  f'({100 * dropped / max(len(sent), 1):.2f}%; target 0 in the normal run); latency p50 '
                  f'{np.percentile(lat, 50):.2f} p99 {np.percentile(lat, 99):.2f} max {lat.max():.2f} ms')
        else:
            print(f'epochs after warm-up: {len(sent)}, no fused message received')
        print(f'output continuity: largest gap between fused messages {max_gap:.1f} ms '
              f'(nominal period {1e3 / a.rate:.2f} ms)')
        recv = sum(int(st['values'].get('received', 0)) for st in diag.values())
        print(f'input messages received by the node (its /diagnostics): {recv} of {len(log) * a.n} published '
              f'({100 * (1 - recv / max(len(log) * a.n, 1)):.1f}% lost before the node: DDS best effort)')
        drops = {}
        for name, st in diag.items():
            v = st['values']
            for k in ('late', 'duplicate', 'invalid', 'lost', 'lost_messages', 'dropped', 'rejected',
                      'overruns', 'queue_drops', 'skipped', 'dropped_epochs'):
                if k in v and v[k] not in ('0', 0):
                    drops[f'{name.split("/")[-1]}.{k}'] = v[k]
            if name.endswith('filter'):
                print(f'  /diagnostics {name}: level {st["level"]}: {st["message"]}; '
                      f'executor {v.get("executor", "?")}')
        print(f'  /diagnostics drop counters (non-zero): {drops or "none"}')
        for line in (tmp / 'node.err').read_text().splitlines():
            if "executor" in line.lower() or "OVR" in line:
                print(f"  node log: {line.strip()[:300]}")
        print(f'node exit: {"CRASHED" if crashed else f"code {rc}"}; stderr tail: '
              f'{(tmp / "node.err").read_text().strip()[-300:] or "-"}')
        # nothing measured (a run no longer than the warm-up, no output) is no pass
        ok = not crashed and rc == 0 and growth <= 5.0 and (a.stress or dropped == 0) and len(lat) > 0
        if a.stress:
            ok = ok and max_gap < 1000.0
        print('PASS' if ok else 'FAIL')
    return 0


if __name__ == '__main__':
    sys.exit(main())
