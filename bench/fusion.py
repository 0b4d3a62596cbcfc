"""fuse_bag speed: a 1 h, 4-IMU, 100 Hz bag (1.44 M messages), end to end, against filterpy.

Targets (issue 4): fuse_bag end to end (read, filter, write, table) ≤ 15 s, ≥ 10× faster than a
plain per-sample filterpy ``KalmanFilter`` loop on the same data and matrices, with the same
estimates to 1e-9 rad/s. Both are measured in this run, on this machine.

    python bench/fusion.py [--duration 3600] [--sensors 4] [--baseline-samples N] [--repeat 3] [--keep DIR]

``--baseline-samples`` runs filterpy on the first N samples only and scales its time linearly
(the loop's cost per sample is constant); the equality is then checked on that prefix.
``--repeat``: both fuse_bag and the filterpy loop run that many times, and each side's fastest run
counts (this VM's timings vary by ±30 % from run to run). fuse_bag uses both cores (its fault
screening and its table run in forked children), so its CPU time is printed too.
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # as fuse_bag does (small matrices)
os.environ.setdefault('NUMPY_MADVISE_HUGEPAGE', '0')   # as fuse_bag does (no THP compaction stalls)

import argparse  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from virtual_gyro.core.calibration import save_calibration  # noqa: E402
from virtual_gyro.core.engine import FusionEngine  # noqa: E402
from virtual_gyro.core.fusion_params import FusionParams  # noqa: E402
from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.offline import fuse_all, merge_samples  # noqa: E402
from virtual_gyro.core.simulator import SimulationConfig, simulate_array  # noqa: E402
from virtual_gyro.filterpy_reference import filterpy_reference  # noqa: E402
from virtual_gyro.io.bag import read_imu_bag, write_imu_bag  # noqa: E402


def filterpy_loop(engine: FusionEngine, s, st, g, limit: int | None):
    """The per-sample filterpy loop, timed; ω after each sample."""
    t0 = time.perf_counter()
    body, xs = filterpy_reference(engine, s, st, g, limit)
    return time.perf_counter() - t0, body, xs[:, engine.model.omega]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=3600.0)
    ap.add_argument('--sensors', type=int, default=4)
    ap.add_argument('--baseline-samples', type=int, default=None)
    ap.add_argument('--repeat', type=int, default=3, help='runs of each side; the fastest counts')
    ap.add_argument('--keep', metavar='DIR', help='keep the bags in DIR')
    args = ap.parse_args()
    exe = ROOT / 'install' / 'virtual_gyro' / 'lib' / 'virtual_gyro' / 'fuse_bag'
    if not exe.exists():
        print(f'{exe} not installed: run make build', file=sys.stderr)
        return 1
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix='vg_bench_fusion_'))
    work.mkdir(parents=True, exist_ok=True)
    cfg = SimulationConfig.from_dict({'duration_s': args.duration, 'sensor_count': args.sensors})
    sim = simulate_array(cfg, seed=1)
    bag, out = work / 'array', work / 'fused'
    cal_path = work / 'cal.yaml'
    write_imu_bag(bag, [*sim.sensors, sim.truth])
    cal = calibration_from_simulation(sim)
    save_calibration(cal, cal_path)
    n_msgs = sum(len(s) for s in sim.sensors)
    print(f'machine: {platform.node()} {platform.machine()}, {os.cpu_count()} cores, '
          f'python {platform.python_version()}')
    print(f'bag: {args.sensors} IMUs x {cfg.sensors[0].rate_hz:g} Hz x {args.duration:g} s '
          f'= {n_msgs} messages')

    # fuse_bag end to end, the installed executable as a user runs it
    runs = []
    for _ in range(max(1, args.repeat)):
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        r = subprocess.run([str(exe), str(bag), str(out), '--calibration', str(cal_path), '--no-progress'],
                           capture_output=True, text=True, env={**os.environ, 'VG_TIMING': '1'})
        wall = time.perf_counter() - t0
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if r.returncode:
            print(r.stderr, file=sys.stderr)
            return 1
        cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        runs.append((wall, cpu, r))
    t_bag, cpu_bag, r = min(runs, key=lambda x: x[0])
    fused = read_imu_bag(out)['/virtual_gyro/imu']

    # the filter alone, in process
    eng = FusionEngine(cal, FusionParams())
    t0 = time.perf_counter()
    est = fuse_all(eng, sim.sensors)
    t_filter = time.perf_counter() - t0
    h = eng.health()['filter']

    # the baseline: filterpy with the same matrices, those of a fixed bandwidth (the adaptive one's
    # still level: its choice is tested in test/test_motion_model.py) and no stamp-jitter term
    fixed = FusionParams(snap_noise_density=FusionParams().drive_range()[0], stamp_jitter_s=0.0)
    eng_fixed = FusionEngine(cal, fixed)
    est_fixed = fuse_all(eng_fixed, sim.sensors)
    s, st, g, _a, _b = merge_samples(eng_fixed, sim.sensors)
    t_fp, body, xs = min((filterpy_loop(eng_fixed, s, st, g, args.baseline_samples)
                          for _ in range(max(1, args.repeat))), key=lambda x: x[0])
    scale = s.size / body.size
    t_fp_full = t_fp * scale
    idx = np.searchsorted(body, est_fixed.stamp_ns, side='right') - 1
    ok = est_fixed.stamp_ns <= body[-1]
    diff = float(np.abs(est_fixed.omega[ok] - xs[idx[ok]]).max())
    assert np.array_equal(est.stamp_ns, fused.stamp_ns)
    assert np.allclose(est.omega, fused.gyro, rtol=0, atol=1e-9)

    walls = ', '.join(f'{w:.2f}' for w, _, _ in runs)
    print(f'fuse_bag end to end (read, filter, write, table): {t_bag:.2f} s   (target <= 15 s; '
          f'fastest of {len(runs)}: {walls} s; CPU {cpu_bag:.2f} s on {os.cpu_count()} cores)')
    phases = [ln for ln in r.stderr.splitlines() if ln.startswith('timing: ')]
    if phases:
        print(f'  fuse_bag phases: {phases[-1][8:]} (the rest: interpreter start and imports)')
    print(f'  filter alone: {t_filter:.2f} s, {1e6 * t_filter / n_msgs:.2f} us/message; '
          f'{h["fast_epochs"]} of {h["fast_epochs"] + h["exact_epochs"]} epochs on the fast path')
    what = 'all' if scale == 1 else f'first {body.size} of {s.size} messages, scaled x{scale:.1f}'
    print(f'filterpy per-sample loop ({what}): {t_fp_full:.1f} s, {1e6 * t_fp / body.size:.1f} us/message')
    io = max(t_bag - t_filter, 0.0)
    print(f'ratio filterpy loop / filter: {t_fp_full / t_filter:.1f}x   (target >= 10x)')
    print(f'ratio filterpy loop alone / fuse_bag end to end: {t_fp_full / t_bag:.1f}x   (target >= 10x); '
          f'by CPU time: {t_fp_full / cpu_bag:.1f}x')
    print(f'ratio filterpy loop + the same I/O and table ({t_fp_full + io:.1f} s) / fuse_bag end to end: '
          f'{(t_fp_full + io) / t_bag:.1f}x')
    print(f'max |omega_engine - omega_filterpy| (fixed bandwidth) = {diff:.3g} rad/s over '
          f'{int(ok.sum())} estimates (target <= 1e-9)')
    return 0 if (diff <= 1e-9) else 1


if __name__ == '__main__':
    sys.exit(main())
