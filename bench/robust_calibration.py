#!/usr/bin/env python3
"""Issue 17: fusion with the calibrations users really write, against the plain mean.

    python bench/robust_calibration.py [--realdata DIR] [--sim-duration S] [--only real|sim]

Per data set, the fused still noise over the plain mean's (the pooled std about each still
window's mean, mean over the body axes; ≤ 1.05 is the bar) and the fault exclusions, for:

- ``full``: the calibration of the still samples (noise terms, turn-on biases; the board layout);
- ``white only``: the same with only the white noise N (biases 0, no Q, B, K, R, no intervals):
  what a user writes from a datasheet;
- ``biases zeroed``: ``full`` with its turn-on biases set to 0; its noise after 10 s against
  ``full``'s (bar: within 2 %).

Data: the MIMU4444 recordings (still stretches of bench/results.py) and a simulation of the
Table-1 array (config/simulate_table1.yaml) with turn-on biases of 3 °/s (1σ) per axis.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import methods as M  # noqa: E402
import results as R  # noqa: E402

from virtual_gyro.core.calibration import Calibration, NoiseTerms  # noqa: E402
from virtual_gyro.core.fusion_params import FusionParams  # noqa: E402
from virtual_gyro.core.model import calibration_from_simulation, white_noise_density  # noqa: E402
from virtual_gyro.core.simulator import SimulationConfig, simulate_array  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TURN_ON_DEG_S = 3.0


def white_only(cal: Calibration) -> Calibration:
    """Only the white noise per sensor and axis, as a quick still test measures it (the per-sample
    std / √rate: N_w = √(N² + 2Q²f + Σ Ω₀²/(2f)), angle random walk, quantization and tones
    together): biases 0, no other term, no intervals."""
    sensors = [replace(s, gyro=NoiseTerms(noise_density=np.sqrt(white_noise_density(
        s.gyro.noise_density, s.gyro.quantization, s.rate_hz) ** 2 + s.gyro.tone_power() / s.rate_hz)))
        for s in cal.sensors]
    return replace(cal, sensors=sensors, gyro_random_walk_correlation=Calibration.identity_correlation(cal.n))


def biases_zeroed(cal: Calibration) -> Calibration:
    return replace(cal, sensors=[replace(s, gyro=replace(s.gyro, bias=np.zeros(3))) for s in cal.sensors])


def one_s_std(y: np.ndarray, wins, rate: float) -> float:
    """The std of the 1-s means about each still window's mean (mean over the axes): BS(1 s)."""
    k = max(1, int(round(rate)))
    res = []
    for a, b in wins:
        m = (b - a) // k
        if m >= 2:
            blk = y[a:a + m * k].reshape(m, k, 3).mean(axis=1)
            res.append(blk - blk.mean(axis=0))
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2, axis=0)).mean())


def rows_for(name: str, cal: Calibration, series, wins, wins10, params: FusionParams,
             rate: float) -> list[str]:
    """One line per calibration variant: fused / plain-mean noise (per sample and of 1-s means),
    the noise after 10 s against the full calibration's, exclusions, rejected samples."""
    out = []
    pm = M.plain_mean(cal, series).omega
    plain, plain1 = R.window_std(pm, wins).mean(), one_s_std(pm, wins, rate)
    full = None
    for label, c in (('full', cal), ('white only', white_only(cal)), ('biases zeroed', biases_zeroed(cal))):
        o = M.ours(c, series, params)
        ratio = R.window_std(o.omega, wins).mean() / plain
        ratio1 = one_s_std(o.omega, wins, rate) / plain1
        after10 = R.window_std(o.omega, wins10).mean()
        if full is None:
            full = after10
        exc = R.exclusions(o, 0)[0]
        rej = sum(1 for _t, _i, w in o.fault_events if 'spike rejected' in w)
        out.append(f'{name:<22s} {label:<14s} fused/plain {ratio:6.4f} (1-s means {ratio1:6.4f})   '
                   f'after 10 s vs full {after10 / full:7.5f}   exclusions {exc:3d}   '
                   f'spike rejections {rej:4d}')
    return out


def windows_after(wins, t0_index: int):
    return [(max(a, t0_index), b) for a, b in wins if b > t0_index + 2]


def real(realdata: Path, params: FusionParams) -> list[str]:
    from virtual_gyro.io.bag import read_imu_bag
    from virtual_gyro.tools.calibrate import calibrate
    out = []
    for exp in sorted(p for p in realdata.glob('mimu4444_exp*') if p.is_dir()):
        data = read_imu_bag(exp, R.REAL_TOPICS)
        series = [data[t] for t in R.REAL_TOPICS]
        m = min(len(s) for s in series)
        series = [s.slice(slice(0, m)) for s in series]
        rate = 1e9 / float(np.median(np.diff(series[0].stamp_ns)))
        still = R.still_mask(series, rate)
        wins = R._windows(still)
        cal = calibrate([s.slice(still) for s in series]).calibration
        cal = replace(cal, sensors=[replace(s, rotation=R.REAL_LAYOUT[i]) for i, s in enumerate(cal.sensors)])
        out += rows_for(exp.name, cal, series, wins, windows_after(wins, int(10 * rate)), params, rate)
    return out


def sim(duration: float, params: FusionParams, seed: int) -> list[str]:
    import yaml
    d = yaml.safe_load((ROOT / 'config' / 'simulate_table1.yaml').read_text())
    d['defaults']['gyro']['turn_on_bias_deg_per_h'] = TURN_ON_DEG_S * 3600.0
    cfg = SimulationConfig.from_dict(d, duration_s=duration)
    s = simulate_array(cfg, seed=seed)
    cal = calibration_from_simulation(s)
    n = len(s.sensors[0])
    w = int(10 * 100.0)
    wins = [(a, min(a + w, n)) for a in range(0, n, w)]
    return rows_for(f'sim Table 1 seed {seed}', cal, s.sensors, wins, windows_after(wins, w), params, 100.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    default = R.REALDATA if R.REALDATA.is_dir() else ROOT.parents[1] / 'shared' / 'realdata'
    ap.add_argument('--realdata', type=Path, default=default)
    ap.add_argument('--sim-duration', type=float, default=300.0)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--only', choices=('real', 'sim'))
    a = ap.parse_args()
    params = FusionParams()
    lines = []
    if a.only != 'sim' and a.realdata.is_dir():
        lines += real(a.realdata, params)
    if a.only != 'real':
        lines += sim(a.sim_duration, params, a.seed)
    print('\n'.join(lines))
    return 0


if __name__ == '__main__':
    sys.exit(main())
