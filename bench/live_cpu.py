"""In-process CPU of the live pipeline per input message (issue 15's 16 x 400 Hz bar), no ROS.

The messages bench/live_latency.py publishes (16 IMUs at 400 Hz stamped alike, or the mixed
4-IMU 50-200 Hz array), fed through :class:`~virtual_gyro.core.live_pipeline.LivePipeline` in
arrival order with push + settle, as fusion_node's callback does (its CDR decode is not in it).
Prints µs of CPU per message, per phase of the run (the first seconds are the exact filter before
the committed P converges, the node's state during the 30-s bench).

    python bench/live_cpu.py                      # both scenarios, 10 s each
    python bench/live_cpu.py --scenario array16 --seconds 30 --profile /tmp/p.prof
    python bench/live_cpu.py --ab 3               # same process: the committed pass without / with
                                                  # the shared step memo, alternating, 3 rounds

Against another source tree (e.g. main, ``git archive main virtual_gyro | tar -x -C /tmp/base``):
alternate ``PYTHONPATH=/tmp/base:$PYTHONPATH python bench/live_cpu.py`` with this tree's runs.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import live_latency as ll  # noqa: E402

from virtual_gyro.core.calibration import load_calibration  # noqa: E402
from virtual_gyro.core.engine import FusionEngine  # noqa: E402
from virtual_gyro.core.fusion_params import FusionParams  # noqa: E402
from virtual_gyro.core.live_pipeline import LivePipeline, LiveSettings  # noqa: E402


class Load:
    """Messages in arrival order: sensor, header stamp, gyro, accel, arrival (ns)."""

    def __init__(self, sensor: np.ndarray, stamp: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                 arrival: np.ndarray) -> None:
        self.sensor, self.stamp, self.gyro, self.accel, self.arrival = sensor, stamp, gyro, accel, arrival


def array16(seconds: float, n: int = ll.N_SENSORS, rate: float = ll.RATE_HZ) -> Load:
    """bench/live_latency.py's array16 load: every sensor stamped alike, published imu0 first."""
    rng = np.random.default_rng(0)
    E = int(seconds * rate)
    per = round(1e9 / rate)
    stamp = np.repeat(1_000_000_000_000 + np.arange(E, dtype=np.int64) * per, n)
    sensor = np.tile(np.arange(n, dtype=np.int64), E)
    gyro = rng.normal(0, ll.GYRO_DENSITY * np.sqrt(rate), (E * n, 3))
    accel = rng.normal(0, ll.ACCEL_DENSITY * np.sqrt(rate), (E * n, 3)) + [0, 0, 9.81]
    return Load(sensor, stamp, gyro, accel, stamp + 200_000)


def mixed(seconds: float) -> Load:
    """bench/live_latency.py's mixed load (one sensor silent from 6 to 12 s of the measured time)."""
    sched = ll.mixed_schedule(seconds)
    rng = np.random.default_rng(1)
    base = 1_000_000_000_000
    sensor = sched[:, 0]
    rates = np.array(ll.MIXED_RATES)[sensor]
    gyro = rng.normal(0, 1, (sensor.size, 3)) * (ll.GYRO_DENSITY * np.sqrt(rates))[:, None]
    accel = rng.normal(0, 1, (sensor.size, 3)) * (ll.ACCEL_DENSITY * np.sqrt(rates))[:, None] + [0, 0, 9.81]
    return Load(sensor, base + sched[:, 1], gyro, accel, base + sched[:, 2])


def pipeline(scenario: str, tmp: Path, extra: dict | None = None) -> LivePipeline:
    cal_path = tmp / f'{scenario}.yaml'
    if scenario == 'array16':
        ll.write_calibration(cal_path, ll.N_SENSORS, ll.RATE_HZ)
        values: dict = {}
    else:
        ll.write_calibration(cal_path, len(ll.MIXED_RATES), 0.0, ll.MIXED_RATES)
        values = {'reference_sensor': ll.MIXED_REFERENCE}
    values.update(extra or {})
    params = FusionParams.from_dict(values)
    cal = load_calibration(str(cal_path))
    return LivePipeline(FusionEngine(cal, params), LiveSettings(sensor_timeout_s=1e3))


def run(pipe: LivePipeline, load: Load, marks: list[int]) -> tuple[list[float], int]:
    """Feed the load; CPU seconds at each message index of ``marks``; the outputs published."""
    sensor, stamp, arrival = load.sensor.tolist(), load.stamp.tolist(), load.arrival.tolist()
    gyro, accel = load.gyro.tolist(), load.accel.tolist()
    out = []
    n_out = 0
    mk = set(marks)
    for k in range(len(sensor)):
        if k in mk:
            out.append(time.process_time())
        est = pipe.push(sensor[k], stamp[k], gyro[k], accel[k], arrival[k])
        if est is not None:
            n_out += len(est)
        est = pipe.settle()
        if est is not None:
            n_out += len(est)
    out.append(time.process_time())
    return out, n_out


def ab_rounds(scenario: str, seconds: float, rounds: int, tmp: Path, extra: dict) -> None:
    """The committed pass computing its own covariance steps (engine.step_memo None: as before the
    shared memo) against taking them from the replays' memo, alternating in this process; the
    ratio of the median µs per message (the same load, the same machine state)."""
    load = array16(seconds) if scenario == 'array16' else mixed(seconds)
    M = load.sensor.size
    cost: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for shared in (False, True):
            pipe = pipeline(scenario, tmp, extra)
            if not shared:
                pipe.engine.step_memo = None
            cpu, _ = run(pipe, load, [0])
            cost[shared].append((cpu[-1] - cpu[0]) / M * 1e6)
    off, on = (float(np.median(cost[k])) for k in (False, True))
    print(f'{scenario}: us CPU/msg, committed pass on its own {off:.0f} '
          f'({" ".join(f"{v:.0f}" for v in cost[False])}), with the shared step memo {on:.0f} '
          f'({" ".join(f"{v:.0f}" for v in cost[True])}): ratio {on / off:.2f}')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--scenario', choices=('both', 'array16', 'mixed'), default='both')
    ap.add_argument('--seconds', type=float, default=10.0, help='seconds of stamp time fed')
    ap.add_argument('--phase', type=float, default=2.0, help='seconds per reported phase')
    ap.add_argument('--profile', default=None, metavar='FILE', help='cProfile into FILE.<scenario>')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='a filter parameter (YAML value)')
    ap.add_argument('--ab', type=int, default=0, metavar='ROUNDS',
                    help='alternate the committed pass without / with the shared step memo')
    a = ap.parse_args()
    import yaml
    extra = {k: yaml.safe_load(v) for k, _, v in (kv.partition('=') for kv in a.set)}
    print(f'load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)')
    with tempfile.TemporaryDirectory(prefix='vg_cpu_') as d:
        for sc in ('array16', 'mixed') if a.scenario == 'both' else (a.scenario,):
            if a.ab:
                ab_rounds(sc, a.seconds, a.ab, Path(d), extra)
                continue
            load = array16(a.seconds) if sc == 'array16' else mixed(a.seconds)
            pipe = pipeline(sc, Path(d), extra)
            M = load.sensor.size
            per_s = M / a.seconds
            marks = [int(k * a.phase * per_s) for k in range(int(np.ceil(a.seconds / a.phase)))]
            prof = cProfile.Profile() if a.profile else None
            if prof:
                prof.enable()
            cpu, n_out = run(pipe, load, marks)
            if prof:
                prof.disable()
                prof.dump_stats(f'{a.profile}.{sc}')
            bounds = marks + [M]
            rows = [f'{(cpu[k + 1] - cpu[k]) / max(bounds[k + 1] - bounds[k], 1) * 1e6:.0f}'
                    for k in range(len(marks))]
            eng = pipe.engine
            print(f'{sc}: {M} messages, {n_out} outputs; us CPU/msg per {a.phase:g} s: {" ".join(rows)}; '
                  f'all {(cpu[-1] - cpu[0]) / M * 1e6:.0f}; exact epochs {eng.exact_epochs}, '
                  f'fast {eng.fast_epochs}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
