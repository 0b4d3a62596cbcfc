#!/usr/bin/env python3
"""Benchmark: calibration_node against the straightforward pipeline, on the same bag.

The load (the issue's bar): a 1 h, 4-IMU, 100 Hz rosbag2 (1.44 M Imu messages) to YAML and plot
in ≤ 10 s, and ≥ 5x faster than rosbags' generic deserializer + allantools' octave-grid ``oadev``
(gyro and accelerometer, every sensor). Both run in this process's machine, one after the other.
Also prints the agreement of our deviations with allantools' at common τ.

    python bench/calibration.py [--minutes 60] [--sensors 4] [--bag DIR] [--keep]

Section ``values`` (issue 17, honest calibration values): does the curve of the written values
follow the measured Allan deviation, do the 95 % intervals hold the truth, and does ``fuse_bag
predict`` from the calibration give the bias stability fusion then achieves (simulated Table-1
arrays of 16 and 4 gyros, 1 h, several seeds; the real MIMU4444 still stretches):

    python bench/calibration.py values [--seeds 0 1 2] [--real DIR ...]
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
sys.path.insert(0, str(ROOT / 'bench'))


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


# ---------------------------------------------------------------------------- section values

#: the bar's τ range: up to T/10 of the record (T: the longest uniform segment)
CURVE_FRACTION = 0.1
#: the bar's tolerance on the curve, and the relative standard error of a measured σ below which
#: a miss of that size is more than 3 of the measurement's own sd (so the fit, not the data, misses)
CURVE_TOL = 0.10
RESOLVABLE_SE = CURVE_TOL / 3


def curve_misfit(r) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per gyro channel of a calibrate() SensorResult, max |σ_values(τ)/σ_measured(τ) − 1| over
    τ ≤ T/10 of the values written to the calibration, and over the τ among them where the
    measured σ has a relative sd ≤ RESOLVABLE_SE (1/√(2·EDF)); and the (C, T') ratios."""
    from virtual_gyro.core.calibration import TERMS
    from virtual_gyro.core.ieee952 import basis

    ac, fits = r.gyro_ac, r.gyro_fits
    t_max = CURVE_FRACTION * max(ac.seg_n) * ac.dt
    sel = ac.tau <= t_max
    a = basis(ac.tau[sel])
    values = np.array([getattr(r.calibration.gyro, t) for t in TERMS]).T       # (3, 5)
    ratio = np.array([np.sqrt((a @ (v ** 2) + f.tone_avar(ac.tau[sel])) / ac.avar[sel, c]) - 1
                      for c, (f, v) in enumerate(zip(fits, values, strict=True))])
    se = np.array([1 / np.sqrt(2 * f.edf[sel]) for f in fits])
    fine = np.where(se <= RESOLVABLE_SE, np.abs(ratio), 0.0)
    return np.abs(ratio).max(axis=1), fine.max(axis=1), ratio


def octave_misfit(sim, cr) -> np.ndarray:
    """Per gyro channel, the written values' curve against allantools' overlapping ADEV at the
    octave τ ≤ T/10 (every overlapping difference): the bar measured by another tool."""
    import allantools

    from virtual_gyro.core.calibration import TERMS
    from virtual_gyro.core.ieee952 import basis

    out = []
    for s, r in zip(sim.sensors, cr.sensors, strict=True):
        dt = r.gyro_ac.dt
        t_max = CURVE_FRACTION * len(s.gyro) * dt
        for a, f in enumerate(r.gyro_fits):
            taus, ad, _, _ = allantools.oadev(s.gyro[:, a], rate=1.0 / dt, data_type='freq', taus='octave')
            keep = taus <= t_max * (1 + 1e-9)
            v = np.array([getattr(r.calibration.gyro, t)[a] for t in TERMS])
            model = np.sqrt(basis(taus[keep]) @ v**2 + f.tone_avar(taus[keep]))
            out.append(float(np.abs(model / ad[keep] - 1).max()))
    return np.array(out)


def curve_floors(cr) -> np.ndarray:
    """Per gyro channel, the least miss any five-term curve inside the 95 % intervals achieves
    (core.curve_match; 0 where one is within the target band)."""
    return np.array([m.floor for r in cr.sensors for m in cr.curve[r.series.topic]['gyro']])


def predicted_bs1(cal, path: Path) -> float:
    """``fuse_bag predict --calibration PATH``'s 1-s bias stability, mean over the axes (°/h)."""
    from virtual_gyro.core.calibration import save_calibration

    save_calibration(cal, path)
    exe = ROOT / 'install' / 'virtual_gyro' / 'lib' / 'virtual_gyro' / 'fuse_bag'
    cmd = [str(exe)] if exe.exists() else [sys.executable, '-m', 'virtual_gyro.tools.fuse_bag']
    out = subprocess.run(cmd + ['predict', '--calibration', str(path)], check=True, capture_output=True,
                         text=True).stdout
    line = next(x for x in out.splitlines() if x.startswith('bias stability (1 s'))
    return float(np.mean([float(v) for v in line.split(':')[1].replace('°/h', '').split('/')]))


def _coverage(cal, sim) -> dict[str, float]:
    terms = ('noise_density', 'bias_instability', 'random_walk', 'rate_ramp')
    out = {}
    for t in terms:
        truth = np.array([getattr(p.config.gyro, t) for p in sim.params])       # (n, 3)
        iv = np.array([s.gyro.interval_95[t] for s in cal.sensors])              # (n, 3, 2)
        out[t] = float(np.mean((iv[..., 0] <= truth) & (truth <= iv[..., 1])))
    return out


def values_simulated(seed: int, work: Path) -> dict:
    """One Table-1 seed: the 16-gyro calibration's curve misfit and coverage; achieved against
    predicted 1-s bias stability for its 16 gyros and for a 1-h calibration of the first 4."""
    import methods as M
    from results import stats_of, table1_sim

    from virtual_gyro.tools.calibrate import calibrate

    sim = table1_sim(3600.0, 16, seed)
    row: dict = {'seed': seed}
    for n in (16, 4):
        cr = calibrate(sim.sensors[:n])
        if n == 16:
            mis = [curve_misfit(r) for r in cr.sensors]
            row['floor'] = curve_floors(cr)
            row['octave'] = octave_misfit(sim, cr)
            row['misfit'] = np.concatenate([m[0] for m in mis])
            row['misfit_fine'] = np.concatenate([m[1] for m in mis])
            ratio = np.concatenate([m[2] for m in mis])
            row['median_curve'] = float(np.abs(np.median(ratio, axis=0)).max())
            row['coverage'] = _coverage(cr.calibration, sim)
        achieved = stats_of(M.ours(cr.calibration, sim.sensors[:n]), sim.truth).bias_stability[1.0]
        row[f'bs{n}'] = (achieved, predicted_bs1(cr.calibration, work / f'cal{n}_{seed}.yaml'))
    return row


def values_real(bag: Path) -> dict:
    """A real recording's still stretches: the curve misfit of every gyro channel."""
    from virtual_gyro.io.bag import read_imu_bag
    from virtual_gyro.tools.calibrate import calibrate

    cr = calibrate(list(read_imu_bag(bag, None, fields=('stamp', 'gyro', 'accel')).values()))
    mis = [curve_misfit(r) for r in cr.sensors]
    ac = cr.sensors[0].gyro_ac
    return {'bag': bag.name, 'misfit': np.concatenate([m[0] for m in mis]), 'floor': curve_floors(cr),
            'misfit_fine': np.concatenate([m[1] for m in mis]),
            't_max': CURVE_FRACTION * max(ac.seg_n) * ac.dt, 'stretches': len(ac.seg_n)}


def _pct(v: np.ndarray) -> str:
    return (f'median {100 * np.median(v):.1f} %, max {100 * v.max():.1f} %, '
            f'{100 * np.mean(v <= CURVE_TOL):.0f} % of {len(v)} channels within {100 * CURVE_TOL:g} %')


def _cells(r: dict) -> list[str]:
    """The curve columns of a row: channels within 10 % at every τ ≤ T/10 (max miss), the same
    where the measured σ resolves 10 %, and the median curve's largest miss."""
    mis, fine = r['misfit'], r['misfit_fine']
    med = f'{100 * r["median_curve"]:.1f} %' if 'median_curve' in r else '-'
    over = mis > CURVE_TOL
    octave = r.get('octave')
    oct_cell = ('-' if octave is None
                else f'{np.sum(octave <= CURVE_TOL)}/{len(octave)} ({100 * octave.max():.0f} %)')
    return [f'{np.sum(~over)}/{len(mis)} ({100 * mis.max():.0f} %)', oct_cell,
            f'{np.sum(over & (r["floor"] > CURVE_TOL))}/{np.sum(over)}',
            f'{np.sum(fine <= CURVE_TOL)}/{len(fine)} ({100 * fine.max():.1f} %)', med]


def values_table(rows: list[dict], real: list[dict], command: str) -> str:
    """docs/results/calibration_values.md: the rows of every seed and recording."""
    heads = ['data', 'channels within 10 % at every τ ≤ T/10 (max miss)',
             'the same against allantools\' octave oadev',
             'of those beyond: no five-term curve in the 95 % intervals is within 10 %',
             'within 10 % where σ̂ resolves it (max)', 'median curve, max miss',
             'truth in interval_95 N/B/K/R',
             '16 gyros: achieved → predicted °/h', '4 gyros: achieved → predicted °/h']
    lines = ['| ' + ' | '.join(heads) + ' |', '|' + '---|' * len(heads)]
    for r in rows:
        cov = '/'.join(f'{100 * v:.0f}' for v in r['coverage'].values()) + ' %'
        bs = [f'{a:.3g} → {p:.3g} ({100 * (p / a - 1):+.0f} %)' for a, p in (r['bs16'], r['bs4'])]
        lines.append('| ' + ' | '.join([f'Table-1 sim, seed {r["seed"]}', *_cells(r), cov, *bs]) + ' |')
    for r in real:
        lines.append('| ' + ' | '.join([f'{r["bag"]} still stretches (τ ≤ {r["t_max"]:.2g} s)', *_cells(r),
                                        '-', '-', '-']) + ' |')
    ratio = {n: np.array([r[f'bs{n}'][1] / r[f'bs{n}'][0] for r in rows]) for n in (16, 4)}
    note = (f'Simulated: the Table-1 array (16 gyros, 100 Hz, 1 h), calibrated by `calibrate()`; the 4-gyro '
            'column is a separate 1-h calibration of its first 4 gyros. Curve: the Allan deviation of the '
            'values written to the calibration (IEEE Std 952 model, the tones included) against the '
            'measured one, per gyro axis, at every τ of the grid up to T/10 (T: the longest uniform '
            'stretch), and the same against allantools\' overlapping ADEV of the sensor\'s samples at the '
            'octave τ (another tool, every overlapping difference). The values are the best estimates, '
            'moved within their 95 % intervals as little as '
            'the fit\'s own weights allow until that curve is within 9 % (10 % less 1 % for the phase '
            'decimation of the measured σ at m ≥ 32) at every τ of the grid up to T/10 '
            '(`virtual_gyro/core/curve_match.py`; the grid holds every octave τ); '
            'where no five-term curve inside the intervals is (fourth column: checked by linear '
            'programming, channel by channel), they are the Chebyshev fit, the least miss there is. One '
            'channel\'s measured σ at T/10 has a relative sd of 20-26 % over 1 h, and the sum of the five '
            'power laws is log-convex in log τ, so a tail that bends down and up again is not followed. '
            '"Where σ̂ resolves it" restricts to the τ whose measured σ '
            f'has a relative sd ≤ {100 * RESOLVABLE_SE:.1f} % (10 % = 3 sd), and "median curve" is the '
            'median over the 48 identical channels of the curve against the measured one. Predicted: '
            '`fuse_bag predict --calibration CAL`, which on the calibration\'s own record takes the drift '
            'that record had (its array mean, measured: `virtual_gyro/core/array_mean.py`); '
            'achieved: the 1-s bias stability of the fusion (default parameters) against the truth, mean '
            'over the axes. '
            f'predicted/achieved over the seeds: 16 gyros {ratio[16].mean():.3f} '
            f'({ratio[16].min():.3f} to {ratio[16].max():.3f}), 4 gyros {ratio[4].mean():.3f} '
            f'({ratio[4].min():.3f} to {ratio[4].max():.3f}). Real: the MIMU4444 recordings\' still '
            'stretches (hand-placed, ≤ 25 s each): their gyros carry tones of 0.01-0.3 °/s at 0.3-30 Hz, '
            'different per sensor axis (aliased MEMS drive tones); the calibration finds them (IEEE Std 952 '
            'Annex C, `gyro.tones`) and the curve holds their Allan variance. No ADIS16405 recording is '
            'here.')
    load = os.getloadavg()[0]
    return ('### Calibration values against the measured Allan deviation, and `fuse_bag predict`\n\n'
            + '\n'.join(lines) + f'\n\n{note}\n\n<sub>`{command}`, on {platform.machine()}, '
            f'{os.cpu_count()} cores (load average {load:.1f})</sub>\n')


def values_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog='bench/calibration.py values')
    ap.add_argument('--seeds', type=int, nargs='+', default=list(range(10)))
    ap.add_argument('--real', type=Path, nargs='*', default=[Path('/work/shared/realdata/mimu4444_exp1'),
                                                             Path('/work/shared/realdata/mimu4444_exp2')])
    ap.add_argument('--out', type=Path, help='also write the markdown table here')
    args = ap.parse_args(argv)
    print(f'load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores')
    work = Path(tempfile.mkdtemp(prefix='vg_bench_values_'))
    try:
        rows, real = [], []
        for seed in args.seeds:
            r = values_simulated(seed, work)
            rows.append(r)
            cov = ', '.join(f'{k} {100 * v:.0f} %' for k, v in r['coverage'].items())
            print(f'seed {seed}: curve of the values vs measured ADEV, tau <= T/10: {_pct(r["misfit"])}; '
                  f'where the measured sigma has sd <= {100 * RESOLVABLE_SE:.1f} %: '
                  f'{_pct(r["misfit_fine"])}; '
                  f'median over the 48 channels within {100 * r["median_curve"]:.1f} % at every tau')
            print(f'seed {seed}: the same against allantools octave oadev: {_pct(r["octave"])}')
            print(f'seed {seed}: truth inside interval_95: {cov}')
            for n in (16, 4):
                a, p = r[f'bs{n}']
                print(f'seed {seed}: {n:2d} gyros: 1-s bias stability achieved {a:.3g} °/h, '
                      f'fuse_bag predict {p:.3g} °/h ({100 * (p / a - 1):+.1f} %)')
        for n in (16, 4):
            ratio = np.array([r[f'bs{n}'][1] / r[f'bs{n}'][0] for r in rows])
            print(f'{n:2d} gyros over {len(rows)} seeds: predicted/achieved mean {ratio.mean():.3f}, '
                  f'range {ratio.min():.3f}..{ratio.max():.3f} (bar: within 15 %)')
        for bag in args.real:
            if not bag.exists():
                print(f'{bag}: absent, skipped')
                continue
            r = values_real(bag)
            real.append(r)
            print(f'{r["bag"]} ({r["stretches"]} still stretches, tau <= {r["t_max"]:.2f} s): '
                  f'{_pct(r["misfit"])}; where resolvable: {_pct(r["misfit_fine"])}')
        if args.out is not None:
            from virtual_gyro.atomic import write_text_atomic
            cmd = 'python bench/calibration.py values --seeds ' + ' '.join(map(str, args.seeds))
            write_text_atomic(args.out, values_table(rows, real, cmd))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def main() -> int:
    if sys.argv[1:2] == ['values']:
        return values_main(sys.argv[2:])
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
