"""Screening ahead A/B: fuse_all with the fault screening in a forked child one chunk ahead, and without.

Issue 14, item 3: the screen-ahead path (core/screen_ahead.py) earns its code only by its measured
gain. Both sides run in this one process on the same simulated bag (by default bench/fusion.py's:
4 IMUs x 100 Hz x 3600 s, seed 1), in alternating order, ``--repeat`` times each; each side's
fastest run counts (this VM's timings vary by ±30 % from run to run and other jobs share its two
cores). Printed per run: wall time and CPU time (this process + its reaped children, the screening
child included). The sides:

- ``off``: one process, fuse_all's default chunks (what fuse_bag does on one core or with VG_NO_FORK);
- ``off, same chunks``: one process, the screen-ahead path's chunks (SCREEN_AHEAD_CHUNK_EPOCHS), to
  tell the gain of the second core from that of the chunk size;
- ``on``: screening ahead (what fuse_bag does on two cores).

With the same chunks the outputs must be identical (np.array_equal on every field) and the engines'
health equal, run after run. fuse_all's default chunks (200 000 epochs) against the screen-ahead
path's (20 000) change the filter's last bits (about 1e-18 rad/s on a 1e-3 rad/s noise): that
difference is printed (max |Δ|), not required to be 0.

    python bench/screen_ahead.py [--duration 3600] [--sensors 4] [--rate 100] [--repeat 3]
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # as fuse_bag does (small matrices)
os.environ.setdefault('NUMPY_MADVISE_HUGEPAGE', '0')   # as fuse_bag does (no THP compaction stalls)

import argparse  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NamedTuple  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from virtual_gyro.core.engine import FusionEngine  # noqa: E402
from virtual_gyro.core.estimates import EstimateBatch  # noqa: E402
from virtual_gyro.core.fusion_params import FusionParams  # noqa: E402
from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.offline import SCREEN_AHEAD_CHUNK_EPOCHS, SCREEN_AHEAD_MIN_SAMPLES, fuse_all  # noqa: E402
from virtual_gyro.core.simulator import SimulationConfig, simulate_array  # noqa: E402

FIELDS = ('stamp_ns', 'omega', 'omega_cov', 'accel', 'accel_cov', 'biases')


class Side(NamedTuple):
    name: str
    kwargs: dict


class Run(NamedTuple):
    wall: float        # s
    cpu: float         # s, user + system, this process and its reaped children
    cpu_children: float   # s, of that: the reaped children (the screening child)
    out: EstimateBatch
    health: dict
    warnings: list[str]


def _cpu() -> tuple[float, float]:
    """(CPU s of this process and its reaped children, of the children alone)."""
    me, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    kids = ch.ru_utime + ch.ru_stime
    return me.ru_utime + me.ru_stime + kids, kids


def run_side(cal, sensors, side: Side) -> Run:
    """One fuse_all on a fresh engine (building it is not timed)."""
    eng = FusionEngine(cal, FusionParams())
    c0, t0 = _cpu(), time.perf_counter()
    out = fuse_all(eng, sensors, **side.kwargs)
    wall, c1 = time.perf_counter() - t0, _cpu()
    return Run(wall, c1[0] - c0[0], c1[1] - c0[1], out, eng.health(), list(eng.warnings))


def same(a: Run, b: Run) -> bool:
    """Every output field bit-identical and the engines' health equal."""
    return all(np.array_equal(getattr(a.out, f), getattr(b.out, f)) for f in FIELDS) and a.health == b.health


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=3600.0)
    ap.add_argument('--sensors', type=int, default=4)
    ap.add_argument('--rate', type=float, default=100.0, help='Hz per IMU')
    ap.add_argument('--repeat', type=int, default=3, help='runs of each side; the fastest counts')
    args = ap.parse_args()
    cfg = SimulationConfig.from_dict({'duration_s': args.duration}, sensor_count=args.sensors,
                                     rate_hz=args.rate)
    sim = simulate_array(cfg, seed=1)
    cal = calibration_from_simulation(sim)
    sensors = list(sim.sensors)
    n_msgs = sum(len(s) for s in sensors)
    print(f'machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores '
          f'({len(os.sched_getaffinity(0))} usable), python {platform.python_version()}; '
          f'load average at start: {" ".join(Path("/proc/loadavg").read_text().split()[:3])}')
    print(f'bag: {args.sensors} IMUs x {args.rate:g} Hz x {args.duration:g} s = {n_msgs} samples')
    if n_msgs < SCREEN_AHEAD_MIN_SAMPLES:
        print(f'too short: screening ahead needs >= {SCREEN_AHEAD_MIN_SAMPLES} samples', file=sys.stderr)
        return 1
    sides = [Side('off', {'screen_ahead': False}),
             Side('off, same chunks', {'screen_ahead': False, 'chunk_epochs': SCREEN_AHEAD_CHUNK_EPOCHS}),
             Side('on', {'screen_ahead': True})]
    runs: dict[str, list[Run]] = {s.name: [] for s in sides}
    for k in range(max(1, args.repeat)):
        for side in (sides if k % 2 == 0 else sides[::-1]):    # alternating order
            r = run_side(cal, sensors, side)
            runs[side.name].append(r)
            print(f'  run {k + 1} {side.name:<17} wall {r.wall:6.2f} s   CPU {r.cpu:6.2f} s '
                  f'(children {r.cpu_children:.2f} s)', flush=True)
    best = {name: min(rs, key=lambda r: r.wall) for name, rs in runs.items()}
    for name, r in best.items():
        walls = ', '.join(f'{x.wall:.2f}' for x in runs[name])
        cpus = ', '.join(f'{x.cpu:.2f}' for x in runs[name])
        print(f'{name:<17} fastest wall {r.wall:6.2f} s (runs {walls}); CPU of that run {r.cpu:.2f} s '
              f'(runs {cpus})')
    off, chunks, on = best['off'], best['off, same chunks'], best['on']
    fell_back = [w for r in runs['on'] for w in r.warnings if 'one process' in w]
    print(f'ratio best wall off / on: {off.wall / on.wall:.2f}x; off with the same chunks / on: '
          f'{chunks.wall / on.wall:.2f}x; CPU on / off: {on.cpu / off.cpu:.2f}x')
    par = on.cpu - on.cpu_children
    print(f'on: this process {par:.2f} s CPU, the screening child {on.cpu_children:.2f} s; on two idle '
          f'cores the wall would be the larger, {max(par, on.cpu_children):.2f} s, against off\'s CPU '
          f'{off.cpu:.2f} s: at best {off.cpu / max(par, on.cpu_children):.2f}x')
    print(f'per sample: off {1e6 * off.wall / n_msgs:.2f} us, on {1e6 * on.wall / n_msgs:.2f} us (wall)')
    identical = all(same(r, on) for name in ('on', 'off, same chunks') for r in runs[name])
    repeat = all(same(r, off) for r in runs['off'])
    print(f'outputs identical, on and off with the same chunks (np.array_equal on {", ".join(FIELDS)}; '
          f'health equal), all runs: {identical}; off run to run: {repeat}'
          + (f'; screening ahead fell back: {fell_back[0]}' if fell_back else ''))
    d_om = float(np.abs(on.out.omega - off.out.omega).max())
    d_b = float(np.abs(on.out.biases - off.out.biases).max())
    print(f'on against off with the default chunks: max |Δω| {d_om:.2g} rad/s, max |Δbias| {d_b:.2g} rad/s '
          '(other chunks: last bits)')
    identical = identical and repeat
    return 0 if identical and not fell_back else 1


if __name__ == '__main__':
    sys.exit(main())
