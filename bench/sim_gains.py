#!/usr/bin/env python3
"""Relative gyro gains (core.array_gains) on simulation: the issue-16 bars over several seeds, and the speed.

    python bench/sim_gains.py [--seeds 10] [--minutes 10] [--out FILE]

Per seed: 8 gyros (turned mountings, MEMS noise 0.025 °/s/√Hz, 20 °/h bias instability, 0.061 °/s
LSB) with a 1 % scale-factor spread, 0.3° misalignments and 0.02 °/s/g g-sensitivity, hand-held-like
motion (per axis four sinusoids of 30-240 °/s at 0.25-3.9 Hz) at 62.5 Hz; the mountings (core.mounting,
against sensor 0) and the gains fitted on the whole recording, as calibration_node does, and compared
with the simulator's truth in the same convention and rotations. Bars: scale factors within 0.05 %,
misalignments within 0.02° (the worst element of every seed), the 95 % intervals covering the truth in
≥ 80 % of the elements (pooled over the seeds, and the lowest seed), the mounting + gain fit ≤ 10 s
(wall clock, with the load average: the machine is shared).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from virtual_gyro.atomic import write_text_atomic
from virtual_gyro.core import array_gains as ag
from virtual_gyro.core.mounting import estimate_mounting
from virtual_gyro.core.quaternion import rotation_matrix
from virtual_gyro.core.simulator import SimulationConfig, simulate_array

RATE = 62.5
MOTION = [{'axis': ax, 'amplitude_deg_per_s': a, 'frequency_hz': f * k, 'phase': p + 1.7 * k}
          for ax, k in (('x', 1.0), ('y', 1.13), ('z', 0.89))
          for a, f, p in ((240.0, 0.31, 0.0), (120.0, 0.83, 1.0), (60.0, 1.7, 2.0), (30.0, 3.1, 3.0))]
GYRO = {'noise_density_deg_per_s_per_sqrt_hz': 0.025, 'bias_instability_deg_per_h': 20.0,
        'random_walk_deg_per_h_per_sqrt_h': 50.0, 'rate_ramp': 0.0, 'turn_on_bias_deg_per_s': 1.5,
        'lsb_deg_per_s': 0.061, 'scale_factor_percent': 1.0, 'misalignment_deg': 0.3,
        'g_sensitivity_deg_per_s_per_g': 0.02}
ROTATIONS = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.70710678, -0.70710678, 0.0], [0.70710678, 0.0, 0.0, 0.70710678],
             [0.0, 1.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 1.0],
             [0.9396926, 0.0914087, 0.1828175, 0.2742262], [0.70710678, -0.70710678, 0.0, 0.0]]
SF_BAR, MIS_BAR_DEG, COVER_BAR, SPEED_BAR_S = 5e-4, 0.02, 0.8, 10.0


def one_seed(seed: int, minutes: float) -> tuple[float, float, float, float]:
    """(max |Δ scale factor|, max |Δ misalignment| rad, coverage, seconds of the mounting + gain fit)."""
    sim = simulate_array(SimulationConfig.from_dict({
        'sensor_count': 8, 'duration_s': 60.0 * minutes, 'seed': seed,
        'profile': {'type': 'dynamic', 'components': MOTION},
        'defaults': {'rate_hz': RATE, 'gyro': GYRO}, 'sensors': [{'rotation': q} for q in ROTATIONS]}))
    gyro = np.stack([s.gyro for s in sim.sensors])
    t = sim.sensors[0].t
    t0 = time.perf_counter()
    rotations = np.array([[1.0, 0, 0, 0]] + [estimate_mounting(t, gyro[0], t, g).rotation for g in gyro[1:]])
    fit = ag.fit_gains(gyro, rotations, RATE)
    took = time.perf_counter() - t0
    rot_true = np.array([rotation_matrix(q) for q in ROTATIONS])
    truth = ag.relative_gains(np.array([p.gain @ r.T for p, r in zip(sim.params, rot_true, strict=True)]),
                              np.array([rotation_matrix(q) for q in rotations]))
    err = fit.gain - truth
    lo, hi = fit.gain_interval_95[..., 0], fit.gain_interval_95[..., 1]
    return (float(np.abs(np.diagonal(err, axis1=1, axis2=2)).max()),
            float(np.abs(ag.misalignments(err)).max()), float(np.mean((lo <= truth) & (truth <= hi))), took)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seeds', type=int, default=10)
    ap.add_argument('--minutes', type=float, default=10.0)
    ap.add_argument('--out', type=Path, help='also write the table to this markdown file (the Results)')
    a = ap.parse_args(argv)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = run(a)
    sys.stdout.write(buf.getvalue())
    if a.out is not None:
        cmd = f'python bench/sim_gains.py --seeds {a.seeds} --minutes {a.minutes:g}'
        write_text_atomic(a.out, '### Relative gains on simulation: 8 gyros, 1 % scale-factor spread, 0.3° '
                          f'misalignments, {a.minutes:g} min of hand-held-like motion\n\n'
                          f'{buf.getvalue().strip()}\n\n<sub>`{cmd}`</sub>\n')
    return status


def run(a: argparse.Namespace) -> int:
    """The measurement; prints the table and the bars."""
    print(f'load average {os.getloadavg()[0]:.2f} at the start; {a.seeds} seeds × {a.minutes:g} min, '
          f'8 gyros\n')
    print('| seed | max Δ scale factor (%) | max Δ misalignment (°) | coverage of the 95 % intervals | '
          'mounting + gain fit (s) |\n|---|---|---|---|---|')
    res = []
    for seed in range(a.seeds):
        sf, mis, cov, took = one_seed(seed, a.minutes)
        res.append((sf, mis, cov, took))
        print(f'| {seed} | {sf * 100:.4f} | {math.degrees(mis):.4f} | {cov * 100:.0f} % | {took:.2f} |',
              flush=True)
    sf, mis, cov, took = (np.array(c) for c in zip(*res, strict=True))
    ok = bool(sf.max() <= SF_BAR and math.degrees(mis.max()) <= MIS_BAR_DEG and cov.mean() >= COVER_BAR
              and took.max() <= SPEED_BAR_S)
    print(f'\nworst: scale factor {sf.max() * 100:.4f} % (bar {SF_BAR * 100:g} %), misalignment '
          f'{math.degrees(mis.max()):.4f}° (bar {MIS_BAR_DEG:g}°); coverage {cov.mean() * 100:.1f} % pooled, '
          f'lowest seed {cov.min() * 100:.0f} % (bar {COVER_BAR * 100:g} %); fit {took.max():.2f} s at most '
          f'(bar {SPEED_BAR_S:g} s, load average {os.getloadavg()[0]:.2f} at the end): '
          f'{"met" if ok else "NOT met"}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
