#!/usr/bin/env python3
"""Relative gyro gains (core.array_gains) on the MIMU4444 recordings: the split-array gain, before and after.

    python bench/real_gains.py [--realdata DIR] [--out FILE]

For each recording in ``DIR`` (default ../shared/realdata: mimu4444_exp1, mimu4444_exp2): the
mountings (core.mounting, against IMU 1) and the gains are fitted on the first half of the motion,
and the split-array variance gain is evaluated on the second half, before (the mountings only) and
after the gain correction ω_i = R_i G_i⁻¹ y_i, of the plain mean and of ours: the engine (as
fuse_bag runs it, default parameters) on each half of the array separately, with the calibration
fusion reads: noise terms and turn-on biases from calibration_node on the still windows, the
fitted mountings, and after, the gains and their misfit per rad/s κ (``gain_residual``, which the
engine adds to the measurement noise as κ²|ω|², core/gain_residual.py). Transfer: the whole
calibration (noise terms, biases, mountings, gains) of one recording, its gains fitted on all its
motion, used on all the motion of the other. The estimated gains are printed against the board
layout, so the two recordings compare (each fit holds with its own mountings, which differ by
tenths of a degree).

Split-array variance gain, per body axis: the mean over the 16 cross pairs (i ≤ 4 < j) of
Var(ω_i − ω_j) over Var(mean₁₋₄ − mean₅₋₈), the same correction on both sides (ideal 4 for equal,
independent sensors). Motion: |ω| of the plain mean (board layout) over 20 °/s, without the samples
where any IMU axis is within 0.5 % of its ±2000 °/s range; still: the still windows of
bench/results.py, variances about each window's mean. Bars (issue 16), on ours after the
correction: in motion a gain ≥ 3, ≥ 1.2× the plain mean's before, and ≥ 2 on every axis, also in
transfer (≥ 3); in the still windows no lower than before.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import methods as M  # noqa: E402
import results as R  # noqa: E402

from virtual_gyro.atomic import write_text_atomic  # noqa: E402
from virtual_gyro.core import array_gains as ag  # noqa: E402
from virtual_gyro.core.calibration import Calibration  # noqa: E402
from virtual_gyro.core.mounting import estimate_mounting  # noqa: E402
from virtual_gyro.core.quaternion import rotation_matrix  # noqa: E402
from virtual_gyro.io.bag import read_imu_bag  # noqa: E402
from virtual_gyro.tools.calibrate import calibrate as calibration_node  # noqa: E402

FULL_SCALE = math.radians(2000.0)
MOTION_DEG_S = 20.0
MOTION_BAR, AXIS_BAR, OVER_MEAN = 3.0, 2.0, 1.2


@dataclass
class Recording:
    """One recording's gyros (8, T, 3) on the shared clock, its parts (T,) masks, its ``series``
    and ``noise``: calibration_node's calibration from the still windows (noise terms, biases)."""

    name: str
    t: np.ndarray
    gyro: np.ndarray
    rate_hz: float
    motion: np.ndarray
    still: np.ndarray
    series: list
    noise: Calibration


@dataclass
class Calibrated:
    """What a fit gives the fusion: the mountings (8, 4), the gains (the fit's record) and the
    noise terms and biases of the recording it comes from."""

    source: str
    rotations: np.ndarray
    fit: ag.GainFit
    noise: Calibration

    def calibration(self, with_gain: bool) -> Calibration:
        """The document fusion reads: ``noise`` with these mountings and, ``with_gain``, the gains,
        their intervals and κ."""
        f = self.fit
        sensors = [replace(s, rotation=np.asarray(q, float), gain=f.gain[i] if with_gain else np.eye(3),
                           gain_interval_95=f.gain_interval_95[i] if with_gain else None,
                           gain_residual=f.relative_residual[i] if with_gain else None)
                   for i, (s, q) in enumerate(zip(self.noise.sensors, self.rotations, strict=True))]
        return replace(self.noise, sensors=sensors)


def load(path: Path) -> Recording:
    data = read_imu_bag(path, R.REAL_TOPICS)
    series = [data[t] for t in R.REAL_TOPICS]
    m = min(len(s) for s in series)
    series = [s.slice(slice(0, m)) for s in series]
    gyro = np.stack([s.gyro for s in series])
    rate = 1e9 / float(np.median(np.diff(series[0].stamp_ns)))
    layout = np.array([rotation_matrix(q) for q in R.REAL_LAYOUT])
    mean = np.einsum('iab,itb->ta', layout, gyro) / len(gyro)
    motion = (np.linalg.norm(mean, axis=1) > math.radians(MOTION_DEG_S)) & ag.unsaturated(gyro, FULL_SCALE)
    still = R.still_mask(series, rate)
    with contextlib.redirect_stderr(io.StringIO()):
        noise = calibration_node([s.slice(still) for s in series]).calibration
    return Recording(path.name, series[0].t, gyro, rate, motion, still, series, noise)


def calibrate(rec: Recording, upto: int, use: np.ndarray, label: str) -> Calibrated:
    """Mountings from the samples before ``upto``, then the gains on the samples ``use``."""
    t, g = rec.t[:upto], rec.gyro[:, :upto]
    mounts = [estimate_mounting(t, g[0], t, gi) for gi in g[1:]]
    late = [abs(m.time_offset_s) for m in mounts if abs(m.time_offset_s) > 1e-4]
    if late:
        print(f'note: {rec.name}: time offsets up to {max(late) * 1e3:.2f} ms ignored (one clock)')
    rotations = np.array([[1.0, 0.0, 0.0, 0.0]] + [m.rotation for m in mounts])
    return Calibrated(label, rotations, ag.fit_gains(rec.gyro, rotations, rec.rate_hz, use=use), rec.noise)


def body_rates(gyro: np.ndarray, cal: Calibrated, with_gain: bool) -> np.ndarray:
    """ω_i = R_i G_i⁻¹ y_i (8, T, 3); G_i = I without the gains (biases drop out of the variances)."""
    rot = np.array([rotation_matrix(q) for q in cal.rotations])
    y = np.stack([ag.undo_gain(g, G) for g, G in zip(gyro, cal.fit.gain, strict=True)]) if with_gain else gyro
    return np.einsum('iab,itb->ita', rot, y)


def split_variance_gain(body: np.ndarray, split: np.ndarray, sel: np.ndarray, windows: bool
                        ) -> tuple[np.ndarray, float]:
    """Per body axis the split-array variance gain (see the module docstring) of the difference
    ``split`` (T, 3) of the two halves' estimates, and the rms over axes of that difference
    (rad/s). ``windows``: about each still window's mean, else about the mean."""
    if windows:
        wins = R._windows(sel)

        def var(d: np.ndarray) -> np.ndarray:
            return R.window_std(d, wins) ** 2
    else:
        def var(d: np.ndarray) -> np.ndarray:
            return np.var(d[sel], axis=0)
    pairs = np.mean([var(body[i] - body[j]) for i in range(4) for j in range(4, 8)], axis=0)
    v = var(split)
    return pairs / v, float(np.sqrt(v.mean()))


def ours_split(rec: Recording, cal: Calibration) -> np.ndarray:
    """fused₁₋₄ − fused₅₋₈ (T, 3) of the engine on each half (one clock: both at IMU 1's samples)."""
    fa = M.ours(M.subset_calibration(cal, range(4)), rec.series[:4])
    fb = M.ours(M.subset_calibration(cal, range(4, 8)), rec.series[4:])
    n = min(len(fa.omega), len(fb.omega))
    if n != len(rec.t) or not np.array_equal(fa.stamp_ns[:n], fb.stamp_ns[:n]):
        raise RuntimeError(f'{rec.name}: the halves\' estimates are not on one grid')
    return fa.omega - fb.omega


class Splits:
    """Each correction's body rates and split differences of a recording, computed once per calibration."""

    def __init__(self, rec: Recording, cal: Calibrated) -> None:
        self.body = {g: body_rates(rec.gyro, cal, g) for g in (False, True)}
        self.split = {('plain mean', g): b[:4].mean(axis=0) - b[4:].mean(axis=0)
                      for g, b in self.body.items()}
        for g in (False, True):
            self.split[('ours', g)] = ours_split(rec, cal.calibration(g))


def gain_rows(rec: Recording, cal: Calibrated, sp: Splits, part: str, sel: np.ndarray, windows: bool
              ) -> list[list]:
    rows = []
    for method in ('plain mean', 'ours'):
        for label, with_gain in (('mountings only', False), ('mountings + gains', True)):
            vg, sd = split_variance_gain(sp.body[with_gain], sp.split[(method, with_gain)], sel, windows)
            rows.append([rec.name, cal.source, part, f'{sel.sum() / rec.rate_hz:.0f} s', method, label,
                         *[f'{v:.2f}' for v in vg], f'{vg.mean():.2f}', f'{math.degrees(sd):.3f}'])
    return rows


ACCEL_BINS_DEG_S2 = (0.0, 1e3, 5e3, 2e4, math.inf)


def independent_variances(resid: np.ndarray) -> np.ndarray:
    """Each IMU's own error variance σ_i² (n, 3) from the variances of its residual against the mean
    of the others, Var(r_i) = σ_i² + Σ_{j≠i} σ_j² / (n−1)², for independent errors (a linear solve)."""
    n = len(resid)
    a = np.full((n, n), 1.0 / (n - 1) ** 2)
    np.fill_diagonal(a, 1.0)
    return np.linalg.solve(a, np.var(resid, axis=1))


def leftover(rec: Recording, cal: Calibrated, sel: np.ndarray) -> str:
    """What the gains leave in motion (``sel``): each IMU against the mean of the other 7, by the
    angular acceleration |ω̇| of the array mean; a per-IMU delay (least squares on ω̇); and the variance
    of the plain mean over that of the inverse-variance weighting of the IMUs' own error variances,
    the most any per-sensor weighting can gain over the mean for independent errors."""
    body = body_rates(rec.gyro, cal, True)
    n = len(body)
    resid = np.stack([body[i] - (body.sum(0) - body[i]) / (n - 1) for i in range(n)])[:, sel]
    accel = np.gradient(body.mean(0), 1.0 / rec.rate_hz, axis=0)[sel]
    size = np.degrees(np.linalg.norm(accel, axis=1))
    edges = list(zip(ACCEL_BINS_DEG_S2, ACCEL_BINS_DEG_S2[1:], strict=False))
    rms = [math.degrees(float(np.sqrt(np.mean(resid[:, (size >= lo) & (size < hi)] ** 2))))
           for lo, hi in edges]
    delay = np.einsum('ita,ta->ia', resid, accel) / np.einsum('ta,ta->a', accel, accel)
    var = independent_variances(resid)
    mean_over_best = float(np.mean(var.sum(0) / n ** 2 * (1.0 / var).sum(0)))
    sd = np.degrees(np.sqrt(var))
    bins = ', '.join(f'{lo:g}-{hi:g}: {v:.2f}' for (lo, hi), v in zip(edges, rms, strict=True))
    return (f'{rec.name}, motion after the gains: residual of each IMU against the other {n - 1}, rms °/s '
            f'by |ω̇| (°/s²) {bins}; per-IMU delay on ω̇ at most {np.abs(delay).max() * 1e3:.3f} ms; '
            f'own error sd {sd.min():.2f}-{sd.max():.2f} °/s; the plain mean\'s variance over the best '
            f'per-sensor weighting\'s: {mean_over_best:.3f}')


def pm(value: float, half: float, scale: float, digits: int) -> str:
    return f'{value * scale:+.{digits}f} ± {half * scale:.{digits}f}'


def estimate_tables(cal: Calibrated) -> str:
    """Relative scale factors (%) and misalignments (°) against the board layout, 95 % half-widths."""
    sf_rows, mis_rows = [], []
    gains, sd = in_layout(cal)
    for i, (g, h) in enumerate(zip(gains, ag.Z95 * sd, strict=True)):
        sf_rows.append([f'imu{i + 1}', *[pm(g[a, a] - 1.0, h[a, a], 100.0, 3) for a in range(3)]])
        mis_rows.append([f'imu{i + 1}', *[pm(g[a, b], h[a, b], 180 / math.pi, 3)
                                          for a in range(3) for b in range(3) if a != b]])
    return (R.md_table(['IMU', 'scale factor x (%)', 'y (%)', 'z (%)'], sf_rows) + '\n\n'
            + R.md_table(['IMU', *[f'G_{a}{b} (°)' for a in 'xyz' for b in 'xyz' if a != b]], mis_rows))


def in_layout(cal: Calibrated) -> tuple[np.ndarray, np.ndarray]:
    """The gains and their sd re-expressed against the board's layout rotations (the maps
    H_i = G_i R_iᵀ are what a fit determines; each fit's own rotations differ by tenths of a degree)."""
    rot = np.array([rotation_matrix(q) for q in cal.rotations])
    layout = np.array([rotation_matrix(q) for q in R.REAL_LAYOUT])
    return ag.relative_gains(cal.fit.gain @ rot.transpose(0, 2, 1), layout), cal.fit.gain_sd


def repeatability(a: Calibrated, b: Calibrated) -> str:
    """How the two recordings' gains agree (against the layout), compared with their combined interval."""
    (ga, sa), (gb, sb) = in_layout(a), in_layout(b)
    d = ga - gb
    within = np.mean(np.abs(d) <= ag.Z95 * np.sqrt(sa ** 2 + sb ** 2))
    return (f'{a.source} against {b.source}, both against the board layout: |Δ| of the scale factors '
            f'max {np.abs(np.diagonal(d, axis1=1, axis2=2)).max() * 100:.3f} %, of the misalignments '
            f'max {math.degrees(np.abs(ag.misalignments(d)).max()):.3f}°; {within * 100:.0f} % of the '
            f'elements within 1.96 combined sd')


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--realdata', type=Path, default=R.REALDATA)
    ap.add_argument('--out', type=Path, help='also write the tables to this markdown file (the Results) '
                    'and the figures into facts.json beside it')
    args = ap.parse_args(argv)
    buf = io.StringIO()
    facts: dict[str, float] = {}
    with contextlib.redirect_stdout(buf):
        status = run(args, facts)
    sys.stdout.write(buf.getvalue())
    if args.out is not None and facts:
        tables = buf.getvalue().split('\n### ', 1)[-1]
        footer = f'<sub>`python bench/real_gains.py`, on {R.machine()}</sub>'
        write_text_atomic(args.out, f'### {tables.rstrip()}\n\n{footer}\n')
        path = args.out.parent / 'facts.json'
        old = json.loads(path.read_text()) if path.exists() else {}
        write_text_atomic(path, json.dumps({**old, **facts}, indent=1, sort_keys=True) + '\n')
    return status


def _note(facts: dict[str, float], rows: list[list], part: str) -> None:
    """The means of a :func:`gain_rows` block as facts
    ``gains_<recording>_<part>_<method>_<before|after>``."""
    for row in rows:
        when = 'after' if 'gains' in row[5] else 'before'
        facts[f'gains_{row[0]}_{part}_{row[4]}_{when}'] = float(row[9])


def run(args: argparse.Namespace, facts: dict[str, float]) -> int:
    """The measurement; prints the tables and puts the figures into ``facts``."""
    exps = sorted(p for p in args.realdata.glob('mimu4444_exp*') if p.is_dir()) \
        if args.realdata.is_dir() else []
    if not exps:
        print(f'skipped: no mimu4444_exp* in {args.realdata}')
        return 0
    recs = [load(p) for p in exps]
    rows, full, leftovers, ok = [], [], [], True
    for rec in recs:
        idx = np.flatnonzero(rec.motion)
        cut = int(idx[len(idx) // 2])
        first, second = rec.motion.copy(), rec.motion.copy()
        first[cut:], second[:cut] = False, False
        half = calibrate(rec, cut, first, f'{rec.name}, motion 1st half')
        sp = Splits(rec, half)
        motion_rows = gain_rows(rec, half, sp, 'motion, 2nd half', second, False)
        still_rows = gain_rows(rec, half, sp, 'still', rec.still, True)
        rows += motion_rows + still_rows
        leftovers.append(leftover(rec, half, second))
        _note(facts, motion_rows, 'motion')
        _note(facts, still_rows, 'still')
        ok &= _bars(motion_rows) & _still_bar(still_rows)
        t0 = time.perf_counter()
        full.append(calibrate(rec, len(rec.t), rec.motion, f'{rec.name}, all motion'))
        print(f'{rec.name}: mountings + gains of {len(rec.t)} epochs x 8 IMUs in '
              f'{time.perf_counter() - t0:.1f} s ({full[-1].fit.n_samples} motion samples fitted)')
    transfers = zip(full, recs[::-1], strict=True) if len(recs) == 2 else []
    for src, rec in transfers:
        transfer_rows = gain_rows(rec, src, Splits(rec, src), 'motion, all', rec.motion, False)
        rows += transfer_rows
        _note(facts, transfer_rows, 'transfer')
        ok &= _bars(transfer_rows)
    print('\n### Split-array variance gain, plain mean and ours (IMUs 1-4 against 5-8)\n')
    print(R.md_table(['recording', 'calibration from', 'evaluated on', 'length', 'method', 'correction',
                      'gain x', 'gain y', 'gain z', 'mean', 'split σ (°/s)'], rows))
    print('\n' + '\n\n'.join(leftovers))
    for cal in full:
        print(f'\n### Relative gains, {cal.source}: sensor frame, against the board layout '
              f'(95 % half-widths)\n')
        print(estimate_tables(cal))
    if len(full) == 2:
        print('\n' + repeatability(*full))
    print(f'\nbars (ours in motion, after the gains: mean ≥ {MOTION_BAR:g} and ≥ {OVER_MEAN:g}× the plain '
          f'mean\'s with the mountings only, every axis ≥ {AXIS_BAR:g}; still: not lower than before): '
          f'{"met" if ok else "NOT met"}')
    return 0 if ok else 1


def _bars(rows: list[list]) -> bool:
    """The motion bars on one block of :func:`gain_rows` (plain before, after; ours before, after)."""
    mean_before = float(rows[0][9])
    axes, mean = [float(v) for v in rows[3][6:9]], float(rows[3][9])
    return mean >= MOTION_BAR and mean >= OVER_MEAN * mean_before and min(axes) >= AXIS_BAR


def _still_bar(rows: list[list]) -> bool:
    """Ours after the gains, still, no lower than before (to the table's 2 decimals)."""
    return float(rows[3][9]) >= float(rows[2][9]) - 0.005


if __name__ == '__main__':
    raise SystemExit(main())
