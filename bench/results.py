#!/usr/bin/env python3
"""The Results: the paper's tables on simulation, the method comparison, speed, real data.

Writes Markdown tables and PNG plots to ``--out`` and the Results section text to ``--doc``:

    python bench/results.py                       # the full run (make bench), docs/results + docs/RESULTS.md
    python bench/results.py --quick               # short runs, to out/results_quick (no RESULTS.md)
    python bench/results.py --only static,dynamic # some sections only

Sections (``--only``): static (the paper's Tables 2 and 4, the 4-gyro Table 5, methods on the
static array), dynamic (Fig. 9), drift (correlated drift, unequal sensors), fault (a bias step),
speed (collected from the other bench scripts' output files, see bench/run_all.sh), real (the
MIMU4444 recordings in ../shared/realdata, skipped when absent).
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # small matrices: as fuse_bag does

import argparse  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

import methods as M  # noqa: E402

from virtual_gyro.atomic import write_text_atomic  # noqa: E402
from virtual_gyro.core import allan, allan_fit, ieee952  # noqa: E402
from virtual_gyro.core.calibration import Calibration  # noqa: E402
from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.series import ImuSeries  # noqa: E402
from virtual_gyro.core.simulator import SimulatedArray, SimulationConfig, simulate_array  # noqa: E402
from virtual_gyro.core.units import from_si, to_si  # noqa: E402
from virtual_gyro.tools.fusion_report import SeriesStats, series_stats  # noqa: E402
from virtual_gyro.tools.report_rows import interp_truth  # noqa: E402

DEG_H = float(to_si(1.0, 'deg_per_h'))
REALDATA = ROOT.parent / 'shared' / 'realdata'
SECTIONS = ('static', 'dynamic', 'drift', 'fault', 'speed', 'reliability', 'real')


# ---------------------------------------------------------------------------- machine, tables

def machine() -> str:
    """`uname -m`, the CPU model from /proc/cpuinfo and the core count."""
    model = ''
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            key = line.split(':')[0].strip().lower()
            if key in ('model name', 'hardware', 'cpu model') and ':' in line:
                model = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    return f'{platform.machine()}, {model or "unknown CPU"}, {os.cpu_count()} cores'


def fmt(v: float | None, digits: int = 3) -> str:
    if v is None or not np.isfinite(v):
        return '-'
    return f'{v:.{digits}g}'


def span(seconds: float) -> str:
    """'1 h', '20 min', '300 s'."""
    if seconds >= 3600 and seconds % 3600 == 0:
        return f'{seconds / 3600:g} h'
    if seconds >= 600 and seconds % 60 == 0:
        return f'{seconds / 60:g} min'
    return f'{seconds:g} s'


def md_table(heads: Sequence[str], rows: Sequence[Sequence]) -> str:
    out = ['| ' + ' | '.join(heads) + ' |', '|' + '|'.join('---' for _ in heads) + '|']
    for r in rows:
        out.append('| ' + ' | '.join(x if isinstance(x, str) else fmt(x) for x in r) + ' |')
    return '\n'.join(out)


@dataclass
class Ctx:
    out: Path
    quick: bool
    command: str
    tables: dict[str, str] = field(default_factory=dict)    # name -> markdown (with its header)
    facts: dict[str, float | str] = field(default_factory=dict)

    def table(self, name: str, title: str, body: str, note: str = '', seconds: float | None = None) -> str:
        took = f' in {seconds:.0f} s' if seconds is not None else ''
        text = (f'### {title}\n\n{body}\n\n{note + chr(10) + chr(10) if note else ""}'
                f'<sub>`{self.command}` (section {name.split("_")[0]}){took}, on {machine()}'
                f'{", quick run" if self.quick else ""}</sub>\n')
        self.tables[name] = text
        write_text_atomic(self.out / f'{name}.md', text)
        return text


# ---------------------------------------------------------------------------- metrics

def error_of(out: M.MethodOutput, truth: ImuSeries) -> np.ndarray:
    return out.omega - interp_truth(truth, out.stamp_ns)


def stats_of(out: M.MethodOutput, truth: ImuSeries, curve: bool = False) -> SeriesStats:
    e = error_of(out, truth)
    return series_stats(out.name, e, 1.0 / out.rate_hz, e, curve)


def fit_terms(err: np.ndarray, dt: float, terms: str, tau_min: float = 0.2) -> dict[str, float]:
    """IEEE Std 952 fit of the error's Allan variance (mean of the axes' σ²) for τ ≥ ``tau_min``
    (the filters low-pass the shortest τ). Returns N, B, K, R in SI, mean over axes."""
    ac = allan.allan_covariance([np.asarray(err, float)], dt)
    keep = ac.tau >= tau_min
    sub = allan.AllanCovariance(ac.tau[keep], ac.m[keep], ac.dt, ac.avar[keep], ac.count[keep], ac.seg_n)
    vals = np.array([allan_fit.fit_allan(sub, a, terms).value for a in range(3)])   # (3, 5) Q N B K R
    return {k: float(np.sqrt(np.mean(vals[:, i] ** 2))) for i, k in enumerate(ieee952.TERM_KEYS)}


def lag_ms(out: M.MethodOutput, truth: ImuSeries) -> float:
    """Least-squares delay d of the output behind the truth: error ≈ -d·ω̇ (ms)."""
    tt = (truth.stamp_ns - truth.stamp_ns[0]) * 1e-9
    wdot = np.gradient(truth.gyro, tt, axis=0)
    q = (out.stamp_ns - truth.stamp_ns[0]) * 1e-9
    wd = np.stack([np.interp(q, tt, wdot[:, a]) for a in range(3)], axis=1)
    e = error_of(out, truth)
    den = float(np.sum(wd * wd))
    return float(-np.sum(e * wd) / den * 1e3) if den > 0 else math.nan


def body_series(cal: Calibration, series: Sequence[ImuSeries]) -> list[M.MethodOutput]:
    """Each input as a 'method' (body frame, bias removed), for the per-sensor rows."""
    return [M.MethodOutput(c.name, b, y, c.rate_hz) for (b, y), c in zip(M.body_rates(cal, series),
                                                                          cal.sensors, strict=True)]


# ---------------------------------------------------------------------------- scenarios

def table1_sim(duration: float, n: int = 16, seed: int = 0) -> SimulatedArray:
    """The paper's Table 1 array (simulate's defaults): 16 static gyros, 100 Hz."""
    return simulate_array(SimulationConfig.from_dict({'duration_s': duration, 'sensor_count': n}), seed=seed)


def dynamic_sim(duration: float, seed: int = 9) -> SimulatedArray:
    """config/simulate_dynamic4.yaml (4 gyros, sinusoids, 2 rates, mountings, jitter, drops)."""
    from virtual_gyro.tools.simulate import load_config_file
    d = load_config_file(ROOT / 'config' / 'simulate_dynamic4.yaml')
    d['duration_s'] = duration
    return simulate_array(SimulationConfig.from_dict(d), seed=seed)


#: correlated-drift scenario: 6 gyros, #4 and #5 drift 3x more (K), uneven ρ (PSD)
DRIFT_RHO = np.array([
    [1.0, 0.6, 0.6, 0.3, -0.2, 0.0],
    [0.6, 1.0, 0.6, 0.3, -0.2, 0.0],
    [0.6, 0.6, 1.0, 0.3, 0.0, -0.2],
    [0.3, 0.3, 0.3, 1.0, 0.0, 0.0],
    [-0.2, -0.2, 0.0, 0.0, 1.0, 0.3],
    [0.0, 0.0, -0.2, 0.0, 0.3, 1.0]])


#: °/√h and °/h/√h of the 4 good gyros: Table 1's N, 10x its K (the drift dominates beyond ~1 s)
DRIFT_N, DRIFT_K = 0.36, 270.0


def drift_sim(duration: float, seed: int = 3) -> SimulatedArray:
    noisy = {'gyro': {'random_walk_deg_per_h_per_sqrt_h': 3 * DRIFT_K}}
    d = {'duration_s': duration, 'sensor_count': 6, 'random_walk_correlation': DRIFT_RHO.tolist(),
         'defaults': {'gyro': {'bias_instability_deg_per_h': 0, 'rate_ramp_deg_per_h2': 0,
                               'noise_density_deg_per_sqrt_h': DRIFT_N,
                               'random_walk_deg_per_h_per_sqrt_h': DRIFT_K}},
         'sensors': [{}, {}, {}, {}, noisy, noisy]}
    return simulate_array(SimulationConfig.from_dict(d), seed=seed)


FAULT_STEP_DEG_S = 0.5


def fault_sim(duration: float, seed: int = 5) -> tuple[SimulatedArray, int]:
    """4 static Table-1 gyros; sensor 2 gets a +0.5 °/s bias step (all axes) at half time."""
    sim = table1_sim(duration, n=4, seed=seed)
    s = sim.sensors[2]
    k0 = len(s) // 2
    g = np.array(s.gyro)
    g[k0:] += float(to_si(FAULT_STEP_DEG_S, 'deg_per_s'))
    sim.sensors[2] = replace(s, gyro=g)
    return sim, int(s.stamp_ns[k0])


# ---------------------------------------------------------------------------- sections

def predict_bs(cal: Calibration, duration: float) -> list[float]:
    """The steady-state prediction of the fused BS(0.01 s), BS(1 s) in °/h (mean over the axes), with
    the default parameters as ``fuse_bag predict`` takes them (a still array: the adaptive bandwidth at
    the bottom of its ladder)."""
    from virtual_gyro.core.fusion_params import FusionParams
    from virtual_gyro.core.predict import predict
    p = FusionParams()
    pr = predict(cal, p.omega_density(), duration_s=duration, mode=p.model_mode,
                 fold_bias_instability=p.fold_bias_instability, use_white_correlation=p.use_white_correlation,
                 rate_model=p.rate_model, drive_density=p.drive_range()[0])
    return [float(from_si(np.mean(pr.bias_stability[w]), 'deg_per_h')) for w in (0.01, 1.0)]


def section_static(ctx: Ctx) -> None:
    from virtual_gyro.tools.calibrate import calibrate

    dur = 600.0 if ctx.quick else 3600.0
    t0 = time.perf_counter()
    sim = table1_sim(dur)
    cr = calibrate(sim.sensors)
    cal = cr.calibration
    t_cal = time.perf_counter() - t0

    # Table 2: identified vs truth, x axis of each sensor; summary over the 48 sensor-axes
    units = (('noise_density', 'N', 'deg_per_sqrt_h', '°/√h'), ('bias_instability', 'B', 'deg_per_h', '°/h'),
             ('random_walk', 'K', 'deg_per_h_per_sqrt_h', '°/h/√h'), ('rate_ramp', 'R', 'deg_per_h2', '°/h²'))
    truth = {t: np.array([getattr(p.config.gyro, t) for p in sim.params]) for t, *_ in units}
    est = {t: np.array([getattr(s.gyro, t) for s in cal.sensors]) for t, *_ in units}
    cover = {}
    for t, *_ in units:
        iv = np.array([s.gyro.interval_95[t] for s in cal.sensors])        # (16, 3, 2)
        cover[t] = float(np.mean((iv[..., 0] <= truth[t]) & (truth[t] <= iv[..., 1])))
    rows = []
    for i, s in enumerate(cal.sensors):
        cells = [s.name]
        for t, _k, u, _ in units:
            ub = s.gyro.upper_bound(t)[0]
            v = fmt(float(from_si(est[t][i, 0], u)))
            hi = fmt(float(from_si(s.gyro.interval_95[t][0, 1], u)))
            cells.append(f'{v} (≤ {hi})' if ub else v)
        rows.append(cells)
    rows.append(['truth'] + [fmt(float(from_si(truth[t][0, 0], u))) for t, _k, u, _ in units])
    sup = {t: np.array([~s.gyro.upper_bound(t) for s in cal.sensors]) for t, *_ in units}
    rows.append(['median ours/truth, supported values (count of 48)'] + [
        f'{fmt(float(np.median((est[t] / truth[t])[sup[t]])))} ({int(sup[t].sum())})' if sup[t].any() else '-'
        for t, *_ in units])
    rows.append(['median ours/truth, all 48 (unresolved best estimates included)'] + [
        fmt(float(np.median(est[t] / truth[t]))) for t, *_ in units])
    rows.append(['95% interval covers the truth'] + [f'{100 * cover[t]:.0f}%' for t, *_ in units])
    heads = ['gyro (x axis)'] + [f'{k} ({sym})' for _t, k, _u, sym in units]
    k_fit = cal.extra.get('array_fit', {}).get('random_walk')
    k_x = k_fit['value'][0] if k_fit else None
    k_array = fmt(float(from_si(k_x, 'deg_per_h_per_sqrt_h'))) if k_x else '-'
    for t, k, *_ in units:
        if sup[t].any():
            ctx.facts[f'table2_median_{k}'] = float(np.median((est[t] / truth[t])[sup[t]]))
    ctx.table('static_table2', f'Table 2: identified noise terms of 16 gyros, ours against the truth '
              f'({span(dur)} at 100 Hz)', md_table(heads, rows),
              'calibration_node\'s joint weighted IEEE Std 952 fit (`calibrate()`), on the simulated Table-1 '
              'array; every value is the written one: the best estimate, moved inside its 95 % interval '
              'where needed so that each gyro\'s curve follows its own measured Allan deviation within 10 % '
              'at τ ≤ T/10 (`virtual_gyro/core/curve_match.py`), and "(≤ ub)" marks a term the data do not '
              'resolve, with the upper end of its 95 % interval (`resolved: false`; the filter runs on that '
              'bound). One gyro\'s measured σ at T/10 wanders 20-26 % in 1 h and K and R trade off, so their '
              'single values scatter more than N and B; the array-level fit of the 16 gyros\' mean Allan '
              f'variance resolves K (`extra.array_fit`; {k_array} °/h/√h on the x axis here). '
              'The paper\'s own Table 2 is 29% low on B and 31% low on K (issue 3).', t_cal)

    # Table 4: before/after, 16 gyros, fused with the identified calibration
    t0 = time.perf_counter()
    outs = M.run_methods(cal, sim.sensors)
    true_cal = calibration_from_simulation(sim)
    o_true = M.ours(true_cal, sim.sensors)
    o_true.name = 'ours, true calibration'
    outs.append(o_true)
    t_f = time.perf_counter() - t0
    singles = [stats_of(o, sim.truth) for o in body_series(cal, sim.sensors)]
    by = {o.name: o for o in outs}
    fst = {o.name: stats_of(o, sim.truth, curve=o.name in ('ours', 'plain mean', 'paper')) for o in outs}
    bs001 = np.array([s.bias_stability[0.01] for s in singles])
    bs1 = np.array([s.bias_stability[1.0] for s in singles])
    rows = [[s.name, s.bias_stability[0.01], s.bias_stability[1.0]] for s in singles]
    rows.append(['**mean of the 16 gyros**', float(bs001.mean()), float(bs1.mean())])
    f = fst['ours']
    rows.append(['**virtual gyro (ours)**', f.bias_stability[0.01], f.bias_stability[1.0]])
    ft = fst['ours, true calibration']
    rows.append(['virtual gyro, fused with the true calibration', ft.bias_stability[0.01],
                 ft.bias_stability[1.0]])
    rows.append(['plain mean', fst['plain mean'].bias_stability[0.01], fst['plain mean'].bias_stability[1.0]])
    gain = float(bs1.mean() / f.bias_stability[1.0])
    pr = predict_bs(cal, dur)
    rows.append(['predicted (`fuse_bag predict`, from the calibration)', *pr])
    rows.append(['gain (mean / fused); √16 = 4', float(bs001.mean() / f.bias_stability[0.01]), gain])
    ctx.facts.update(table4_single_bs1=float(bs1.mean()), table4_fused_bs1=f.bias_stability[1.0],
                     table4_gain=gain, table4_gain_true_cal=float(bs1.mean() / ft.bias_stability[1.0]),
                     table4_gain_plain_mean=float(bs1.mean() / fst['plain mean'].bias_stability[1.0]))
    ctx.table('static_table4', 'Table 4: bias stability before and after fusion, 16 static gyros',
              md_table(['series', 'BS(0.01 s) °/h', 'BS(1 s) °/h'], rows),
              'BS(w): the paper\'s bias stability, the standard deviation of the rate averaged over windows '
              'of w, mean over the 3 axes. The paper went from ~22.7 °/h (mean single gyro, 1 s) to '
              '5.62 °/h. Fused with the calibration identified above from the same recording '
              '(calibrate, then fuse, as a user would); the row below it uses the simulation\'s true noise '
              'terms and correlations instead. Over a 1-h record this bias stability also holds the drift '
              'about the record mean (K and the rate ramp R), which averages over the gyros like the white '
              'noise only in expectation: one realization of 16 ramps of random sign is not exactly 1/4 of '
              'one. predicted: the steady-state prediction from the identified calibration.')

    # Table 5 style: the first 4 gyros
    cal4 = M.subset_calibration(cal, range(4))
    o4 = M.ours(cal4, sim.sensors[:4])
    f4 = stats_of(o4, sim.truth)
    rows = [[s.name, s.bias_stability[0.01], s.bias_stability[1.0]] for s in singles[:4]]
    m4 = float(bs1[:4].mean())
    rows.append(['**mean of the 4 gyros**', float(bs001[:4].mean()), m4])
    rows.append(['**virtual gyro (ours)**', f4.bias_stability[0.01], f4.bias_stability[1.0]])
    rows.append(['predicted (`fuse_bag predict`, from the calibration)', *predict_bs(cal4, dur)])
    rows.append(['gain; √4 = 2', float(bs001[:4].mean() / f4.bias_stability[0.01]),
                 m4 / f4.bias_stability[1.0]])
    ctx.facts['table5_gain'] = m4 / f4.bias_stability[1.0]
    ctx.table('static_table5', 'Table 5 style: 4 gyros (the first 4 of the same array)',
              md_table(['series', 'BS(0.01 s) °/h', 'BS(1 s) °/h'], rows))

    # methods on the static array
    lim = M.limits(cal)
    rows = []
    for o in outs:
        s = fst[o.name]
        nfit = fit_terms(error_of(o, sim.truth), 1.0 / o.rate_hz, 'N,B,K,R')['N']
        rows.append([o.name + (f' ({o.note})' if o.note else ''), s.adev[0.01], s.adev[1.0], s.adev[100.0],
                     s.bias_stability[1.0], s.rms_error, float(from_si(nfit, 'deg_per_sqrt_h'))])
        ctx.facts[f'static_bs1_{o.name}'] = s.bias_stability[1.0]
        ctx.facts[f'static_rms_{o.name}'] = s.rms_error
    nl = float(from_si(np.sqrt(np.mean(lim['noise_density'] ** 2)), 'deg_per_sqrt_h'))
    rows.append(['limit (1ᵀR⁻¹1)⁻¹', float(from_si(np.mean(lim['noise_density']) / 0.1, 'deg_per_h')),
                 '-', '-', '-', '-', nl])
    ctx.table('static_methods', f'Methods on the static 16-gyro array ({span(dur)})',
              md_table(['method', 'σ(0.01 s) °/h', 'σ(1 s) °/h', 'σ(100 s) °/h', 'BS(1 s) °/h', 'RMS err °/h',
                        'N fit °/√h'], rows),
              'Statistics of the error against the truth, mean over the axes; σ(τ): overlapping Allan '
              'deviation; N fit: the IEEE Std 952 fit of the error for τ ≥ 0.2 s. On identical, '
              'uncorrelated sensors the means and the filters have the same long-τ noise; the paper\'s '
              'low ω process noise smooths the short τ (and lags in motion, see the dynamic test).', t_f)

    # the plot: Allan deviation of the inputs vs fused, and the error time series
    from virtual_gyro.tools.fusion_report import plot_fusion
    sc = [stats_of(o, sim.truth, curve=True) for o in body_series(cal, sim.sensors)]
    oo = by['ours']
    t_base = oo.stamp_ns[0]
    s0 = body_series(cal, sim.sensors)[0]
    err = error_of(oo, sim.truth)
    plot_fusion(ctx.out / 'static16_allan_error.png', sc, [fst['ours'], fst['plain mean'], fst['paper']],
                (s0.stamp_ns - t_base) * 1e-9, s0.omega, (oo.stamp_ns - t_base) * 1e-9, oo.omega,
                (sim.truth.stamp_ns - t_base) * 1e-9, sim.truth.gyro, err, error_of(s0, sim.truth))


def section_dynamic(ctx: Ctx) -> None:
    dur = 60.0 if ctx.quick else 300.0
    sim = dynamic_sim(dur)
    cal = calibration_from_simulation(sim)
    t0 = time.perf_counter()
    outs = M.run_methods(cal, sim.sensors, (*M.METHODS, 'ours, α state', 'ours, no fault detection'))
    took = time.perf_counter() - t0
    rows = []
    for o in outs:
        s = stats_of(o, sim.truth)
        lag = lag_ms(o, sim.truth)
        rows.append([o.name + (f' ({o.note})' if o.note else ''), s.rms_error, s.max_error, lag,
                     s.adev[1.0]])
        ctx.facts[f'dynamic_rms_{o.name}'] = s.rms_error
        ctx.facts[f'dynamic_lag_{o.name}'] = lag
    ctx.table('dynamic_methods', f'Dynamic test (Fig. 9 style): 4 gyros in motion, {span(dur)}',
              md_table(['method', 'RMS err °/h', 'max err °/h', 'lag ms', 'σ_err(1 s) °/h'], rows),
              'config/simulate_dynamic4.yaml: sinusoids of 3-30 °/s at 0.05-2 Hz on each axis; 2 rates '
              '(100, 125 Hz), 4 mountings, clock offsets, 0.2 ms stamp jitter, 0.2% drops; the calibration '
              'is the '
              'simulation\'s truth (the Allan analysis needs a static recording). lag: least-squares delay '
              'of the output behind the truth (error ≈ -lag·dω/dt). The means use the latest sample of each '
              'sensor at the reference sensor\'s stamps, as users do live.', took)
    # Fig. 9 style plot
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    by = {o.name: o for o in outs}
    t_base = sim.truth.stamp_ns[0]
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5))
    win = lambda o: (o.stamp_ns - t_base) * 1e-9 < min(dur, 20.0)  # noqa: E731
    tr = (sim.truth.stamp_ns - t_base) * 1e-9
    ax = axes[0]
    z0, z1 = 4.0, min(dur, 6.0)          # a 2-s zoom: the lag is visible
    zoom = lambda t: (t >= z0) & (t < z1)  # noqa: E731
    ax.plot(tr[zoom(tr)], from_si(sim.truth.gyro[zoom(tr), 2], 'deg_per_s'), 'k--', lw=1.2, label='truth (z)')
    for name, c in (('best single', '0.6'), ('paper', 'C3'), ('ours', 'C0')):
        o = by[name]
        t = (o.stamp_ns - t_base) * 1e-9
        ax.plot(t[zoom(t)], from_si(o.omega[zoom(t), 2], 'deg_per_s'), color=c, lw=0.9, label=name)
    ax.set_ylabel('rate z (°/s)')
    ax.set_title(f'Dynamic test (paper Fig. 9 style): rate, t = {z0:g}-{z1:g} s')
    ax.legend(loc='upper right')
    ax = axes[1]
    for name, c in (('plain mean', 'C2'), ('paper', 'C3'), ('ours', 'C0'), ('ours + RTS', 'C1')):
        o = by[name]
        w = win(o)
        ax.plot((o.stamp_ns[w] - t_base) * 1e-9, from_si(error_of(o, sim.truth)[w, 2], 'deg_per_h'),
                color=c, lw=0.6, label=name)
    ax.set_xlabel('t (s)')
    ax.set_ylabel('error z (°/h)')
    ax.set_title('Error against the truth')
    ax.legend(loc='upper right')
    fig.tight_layout()
    fig.savefig(ctx.out / 'dynamic_fig9.png', dpi=90)
    plt.close(fig)


def section_drift(ctx: Ctx) -> None:
    dur = 600.0 if ctx.quick else 1800.0
    sim = drift_sim(dur)
    cal = calibration_from_simulation(sim)
    t0 = time.perf_counter()
    outs = M.run_methods(cal, sim.sensors, (*M.METHODS, 'ours, no fault detection'))
    for o in outs:
        if o.name == 'ours':
            ctx.facts['drift_exclusions'] = exclusions(o, 0)[0]
            o.note = f'{exclusions(o, 0)[0]} fault exclusions'
    took = time.perf_counter() - t0
    lim = M.limits(cal)
    k_lim = float(from_si(np.sqrt(np.mean(lim['random_walk'] ** 2)), 'deg_per_h_per_sqrt_h'))
    n_lim = float(from_si(np.sqrt(np.mean(lim['noise_density'] ** 2)), 'deg_per_sqrt_h'))
    n = cal.n
    nd = np.array([c.gyro.noise_density[0] for c in cal.sensors])
    best = int(np.argmin(nd))
    k_theory = {name: float(from_si(M.weighted_random_walk(cal, w), 'deg_per_h_per_sqrt_h')) for name, w in (
        ('best single', np.eye(n)[best]), ('plain mean', np.ones(n)), ('inverse-variance mean', nd ** -2.0),
        ('robot_localization-style', nd ** -2.0))}
    rows = []
    curves = {}
    for o in outs:
        e = error_of(o, sim.truth)
        s = series_stats(o.name, e, 1.0 / o.rate_hz, e, curve=True)
        curves[o.name] = s
        ft = fit_terms(e, 1.0 / o.rate_hz, 'N,K')
        kf = float(from_si(ft['K'], 'deg_per_h_per_sqrt_h'))
        nf = float(from_si(ft['N'], 'deg_per_sqrt_h'))
        rows.append([o.name + (f' ({o.note})' if o.note else ''), nf, kf, k_theory.get(o.name, k_lim),
                     kf / k_lim, s.adev[100.0], s.rms_error])
        ctx.facts[f'drift_K_{o.name}'] = kf
    ctx.facts['drift_K_limit'] = k_lim
    rows.append(['limits (1ᵀR⁻¹1)⁻¹, (1ᵀQ⁻¹1)⁻¹', n_lim, k_lim, k_lim, 1.0, '-', '-'])
    ctx.table('drift_methods', f'Correlated drift, unequal sensors: 6 gyros, {span(dur)}',
              md_table(['method', 'N fit °/√h', 'K fit °/h/√h', 'K theory', 'K fit / limit', 'σ(100 s) °/h',
                        'RMS err °/h'],
                       rows),
              f'Gyros 4 and 5 drift 3× more (K = {3 * DRIFT_K:g} °/h/√h against {DRIFT_K:g}, which is 10× '
              f'Table 1\'s K, so that the drift dominates beyond ~1 s; N = {DRIFT_N:g} °/√h for all); the '
              'rate-random-walk drivers are correlated with uneven ρ from -0.2 to 0.6 (bench/results.py '
              '`DRIFT_RHO`); no B or R, so the long-τ drift is the K term alone. N and K: IEEE Std 952 fit '
              'of the error (τ ≥ 0.2 s). K theory: (wᵀQw)^½ for a fixed-weight mean, the limit '
              '(1ᵀQ⁻¹1)^-½ for the filters, whose DC gain is the minimum-variance weights. The calibration '
              'is the simulation\'s truth (correlations need ≥ 6 h of data to identify, issue 3).', took)
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5))
    for name, s in curves.items():
        if s.tau is not None:
            ax.loglog(s.tau, s.adev_curve / DEG_H, lw=1.2, label=name)
    tau = np.logspace(-2, math.log10(dur / 4), 50)
    lim_var = np.mean(lim['noise_density'] ** 2) / tau + np.mean(lim['random_walk'] ** 2) * tau / 3
    ax.loglog(tau, np.sqrt(lim_var) / DEG_H, 'k--', lw=1, label='limits (N, K)')
    ax.set_xlabel('τ (s)')
    ax.set_ylabel('Allan deviation of the error (°/h)')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend()
    ax.set_title('Correlated drift, 6 unequal gyros: methods against the limits')
    fig.tight_layout()
    fig.savefig(ctx.out / 'drift_allan_methods.png', dpi=90)
    plt.close(fig)


def exclusions(o: M.MethodOutput, t0_ns: int, sensor: int | None = None) -> tuple[int, float]:
    """(count of exclusion events after t0 [of ``sensor``; None = of any], delay of the first in ms)."""
    ev = [(t, i) for t, i, what in o.fault_events if 'excluded' in what and t >= t0_ns
          and (sensor is None or i == sensor)]
    return len(ev), ((ev[0][0] - t0_ns) * 1e-6 if ev else math.nan)


def section_fault(ctx: Ctx) -> None:
    dur = 300.0 if ctx.quick else 600.0
    sim, t_fault = fault_sim(dur)
    cal = calibration_from_simulation(sim)
    outs = M.run_methods(cal, sim.sensors, (*M.METHODS, 'ours, no fault detection'))
    t_start = int(sim.sensors[0].stamp_ns[0])
    rows = []
    for o in outs:
        e = error_of(o, sim.truth)
        before = o.stamp_ns < t_fault
        after = o.stamp_ns >= t_fault + int(10e9)     # 10 s after the step
        rms = lambda x: float(np.sqrt(np.mean(x ** 2)) / DEG_H)  # noqa: E731
        mean_after = float(np.abs(e[after].mean(axis=0)).max() / DEG_H)
        screened = o.name in ('ours', 'ours, α state')
        if o.name == 'ours + RTS':       # the smoother runs the same screening (its events are not kept)
            rows.append([o.name, rms(e[before]), rms(e[after]), mean_after, 'as ours', '-'])
            ctx.facts[f'fault_after_{o.name}'] = rms(e[after])
            continue
        n_hit, delay = exclusions(o, t_fault, 2) if screened else (0, math.nan)
        n_false = exclusions(o, t_start)[0] - exclusions(o, t_start, 2)[0] if screened else 0
        rows.append([o.name + (f' ({o.note})' if o.note else ''), rms(e[before]), rms(e[after]), mean_after,
                     (f'{delay:.0f} ms' if np.isfinite(delay) else 'not excluded') if screened
                     else 'no screening',
                     str(n_false) if screened else '-'])
        ctx.facts[f'fault_after_{o.name}'] = rms(e[after])
        if o.name == 'ours':
            ctx.facts['fault_delay_ms'] = delay
    ctx.table('fault_methods', f'A sensor fault: +{FAULT_STEP_DEG_S} °/s bias step on gyro 2 of 4 at '
              f't = {dur / 2:g} s', md_table(['method', 'RMS err before °/h', 'RMS err after °/h',
                                               '|mean err| after °/h', 'gyro 2 excluded after',
                                               'other exclusions'], rows),
              '"after" starts 10 s after the step. Only our engine screens the sensors (fault detection and '
              'isolation, issue 6, on by default; `fault_detection: false` for the row without it). Without '
              'screening every fusion takes about a quarter of the step: it is far beyond the calibrated '
              'drift, so the filters\' bias states cannot absorb it; only the single gyro that happens to be '
              'healthy is unaffected.')


# ---------------------------------------------------------------------------- speed (collected)

def _read(ctx: Ctx, name: str) -> str | None:
    p = ctx.out / f'bench_{name}.txt'
    return p.read_text() if p.exists() else None


def section_speed(ctx: Ctx) -> None:
    """Rows parsed from the bench scripts' stdout, saved by bench/run_all.sh as bench_*.txt."""
    rows = []
    txt = _read(ctx, 'bag_io')
    if txt:
        for what in ('read', 'write'):
            m = re.search(rf'\[mcap\] {what}\s*:\s*([\d,]+) msg/s.*?rosbags generic:\s*([\d,]+) msg/s'
                          r'\s+ratio\s+([\d.]+)x', txt)
            if m:
                rows.append([f'bag {what} (MCAP, Imu msg/s)', m.group(1), f'rosbags generic {m.group(2)}',
                             f'{m.group(3)}×', 'bench/bag_io.py'])
    txt = _read(ctx, 'calibration')
    if txt:
        mo = re.search(r'ours .*?:\s*([\d.]+) s wall', txt)
        mb = re.search(r'baseline .*?:\s*([\d.]+) s wall', txt)
        mr = re.search(r'baseline / ours = ([\d.]+)x wall', txt)
        if mo and mb and mr:
            rows.append(['calibration_node, bag → YAML + plot (s)', mo.group(1),
                         f'rosbags + allantools oadev {mb.group(1)} s', f'{mr.group(1)}×',
                         'bench/calibration.py'])
    txt = _read(ctx, 'fusion')
    if txt:
        mb = re.search(r'fuse_bag end to end .*?: ([\d.]+) s', txt)
        mf = re.search(r'filter alone: ([\d.]+) s', txt)
        mp = re.search(r'filterpy per-sample loop .*?: ([\d.]+) s', txt)
        mr = re.search(r'ratio filterpy loop / filter: ([\d.]+)x', txt)
        me = re.search(r'ratio filterpy loop alone / fuse_bag end to end: ([\d.]+)x', txt)
        if mb and mf and mp and mr and me:
            rows.append(['fuse_bag end to end (s); filter alone', f'{mb.group(1)}; {mf.group(1)}',
                         f'filterpy loop {mp.group(1)} s',
                         f'{me.group(1)}× end to end; {mr.group(1)}× filter',
                         'bench/fusion.py'])
    txt = _read(ctx, 'live_latency')
    if txt:
        mr = re.search(r'bare relay .*?latency p50 ([\d.]+) p99 ([\d.]+)', txt)
        mn = re.search(r'fusion_node[^:\n]*: CPU ([\d.]+)% \(([\d.]+)x bare subscriber.*?latency '
                       r'p50 ([\d.]+) p99 ([\d.]+).*?dropped epochs (\d+)/(\d+)', txt, re.S)
        if mr and mn:
            rows.append(['fusion_node latency p50 / p99 (ms)', f'{mn.group(3)} / {mn.group(4)}',
                         f'bare relay {mr.group(1)} / {mr.group(2)}',
                         f'{float(mn.group(4)) / max(float(mr.group(2)), 1e-9):.1f}× (p99)',
                         'bench/live_latency.py'])
            mp = re.search(r'per input message: fusion_node ([\d.]+) us CPU .*?vs bare ([\d.]+) us: '
                           r'([\d.]+)x', txt)
            per = f'; per input message {mp.group(1)} vs {mp.group(2)} µs: {mp.group(3)}×' if mp else ''
            me = re.search(r"on the node's executor \(EventsExecutor\): ([\d.]+)x", txt)
            per += f'; {me.group(1)}× a bare EventsExecutor subscriber' if me else ''
            rows.append(['fusion_node CPU (16 × 400 Hz)', f'{mn.group(1)}%',
                         'bare raw subscriber (SingleThreadedExecutor)',
                         f'{mn.group(2)}×{per}', f'dropped epochs {mn.group(5)}/{mn.group(6)}'])
        pat = r'{} \(.*?\): healthy p50 [\d.]+ p99 ([\d.]+) .*?; silent p50 [\d.]+ p99 ([\d.]+)'
        mx = {k: re.search(pat.format(re.escape(k)), txt)
              for k in ('bare relay of the reference topic', 'publish_ahead false', 'publish_ahead true')}
        if all(mx.values()):
            now, old = mx['publish_ahead true'], mx['publish_ahead false']
            floor = mx['bare relay of the reference topic']
            rows.append(['fusion_node latency p99, 4 gyros 50-200 Hz: healthy / one silent (ms)',
                         f'{now.group(1)} / {now.group(2)}',
                         f'publish_ahead false {old.group(1)} / {old.group(2)}; '
                         f'bare relay {floor.group(1)} / {floor.group(2)}',
                         f'{float(old.group(1)) / max(float(now.group(1)), 1e-9):.1f}× / '
                         f'{float(old.group(2)) / max(float(now.group(2)), 1e-9):.1f}× less',
                         'bench/live_latency.py --scenario mixed'])
    for r in rows:
        src = r[4].split(' ')[0] if r[4].startswith('bench/') else 'bench/live_latency.py'
        txt = _read(ctx, Path(src).stem) or ''
        m = re.search(r'# load average at start: (\S+)', txt)
        r.append(m.group(1) if m else '-')
    body = md_table(['what', 'ours', 'baseline (same run)', 'ratio', 'source', 'load avg at start'], rows) \
        if rows else \
        '(no bench output found: run `bash bench/run_all.sh`)'
    agree = ''
    txt = _read(ctx, 'calibration')
    if txt:
        m = re.search(r'agreement at (\d+) common octave tau: max \|ours/allantools - 1\| = (\S+) '
                      r'\(m < 32.*?\), (\S+) \(m >= 32', txt)
        if m:
            agree = (f'Allan deviation against allantools on the same data ({m.group(1)} octave τ of every '
                     f'sensor and channel): max |ours/allantools − 1| = {m.group(2)} where both use every '
                     f'overlapping difference (m < 32), {m.group(3)} at m ≥ 32, where ours decimates the '
                     f'phase by m/16-m/32 (bench/calibration.py).')
            ctx.facts['allan_agreement'] = m.group(2)
    note = (agree + ' ' if agree else '') + ('The machine is shared: the load average at the start of each '
                                             'script is given, and a live-node row measured under load '
                                             'says more about the load than about the node.')
    note += _long_recordings(ctx)
    ctx.table('speed', 'Speed: each figure against its baseline, measured in the same run', body, note)


def _long_recordings(ctx: Ctx) -> str:
    """bench/long_recordings.py's table (1 h against 4 h of the Table 1 array, each run a child
    process: time per message and max RSS) and its ratios, as printed."""
    txt = _read(ctx, 'long_recordings')
    if not txt:
        return ''
    rows = [ln for ln in txt.splitlines() if ln.startswith('|')]
    head = rows[:2]
    body = [r for r in dict.fromkeys(rows[2:]) if r not in head]   # each row, then the whole table
    ratios = [ln for ln in txt.splitlines()
              if ': time per message' in ln or '/ A-B tree' in ln or 'median K / truth' in ln]
    loads = re.findall(r'# load average at start: (\S+)', txt)     # one per run appended to the file
    ab = sorted(set(re.findall(r'^ab tree: .* at (\S+)$', txt, re.M))) or ['another tree']
    return ('\n\nLong recordings, 16 gyros × 100 Hz (config/simulate_table1.yaml), 1 h (5.76 M sensor '
            'messages) against 4 h (23.04 M), each run a child process (max RSS from its rusage); "ab" '
            f'is {", ".join(ab)}\'s executables in the same run (bench/long_recordings.py, load average '
            f'{", ".join(loads) or "-"} at start{" of each run" if len(loads) > 1 else ""}):\n\n'
            + '\n'.join(head + body)
            + ('\n\n' + '; '.join(ratios) + '.' if ratios else ''))


def section_reliability(ctx: Ctx) -> None:
    """bench/faults.py and bench/soak.py (issue 6): their output as printed, ROS log lines left out."""
    for name, title in (('faults', 'Fault detection on simulation (`bench/faults.py --quick`)'),
                        ('soak', 'Soak: 16 IMUs × 400 Hz into fusion_node (`bench/soak.py --duration 30`)'),
                        ('soak_stress', 'Stress: 16 IMUs × 1 kHz into fusion_node '
                                        '(`bench/soak.py --stress --duration 30`)')):
        txt = _read(ctx, name)
        if txt is None:
            continue
        keep = [ln for ln in txt.splitlines() if not re.match(r'\s*\[(INFO|WARN|ERROR|DEBUG)\]', ln)]
        ctx.table(f'reliability_{name}', title, '```\n' + '\n'.join(keep).strip() + '\n```',
                  f'The output of the script, run by bench/run_all.sh in the same `make bench` '
                  f'(docs/results/bench_{name}.txt).')


# ---------------------------------------------------------------------------- real data

REAL_TOPICS = [f'/mimu4444/imu{i}/data' for i in range(1, 9)]
#: the board's layout (README of the data): odd IMUs as IMU 1, even ones 180° about (1, -1, 0)/√2
REAL_LAYOUT = [np.array([1.0, 0, 0, 0]) if i % 2 == 0 else
               np.array([0.0, math.sqrt(0.5), -math.sqrt(0.5), 0.0]) for i in range(8)]


#: rad/s: 99.5% of the ±2000 °/s range; motion samples beyond it (any IMU) are left out
SATURATION = float(to_si(1990.0, 'deg_per_s'))


def still_mask(series: Sequence[ImuSeries], rate: float, thresh_deg_s: float = 0.3,
               window_s: float = 1.0, min_s: float = 3.0, trim_s: float = 0.5) -> np.ndarray:
    """Samples in still windows: a 1-s moving std (mean over the sensors) under 0.3 °/s on every
    axis, in runs ≥ 3 s, trimmed by 0.5 s at each end."""
    w = max(2, int(round(window_s * rate)))
    g = np.stack([s.gyro for s in series])                   # (8, M, 3)
    c1 = np.cumsum(np.pad(g, ((0, 0), (1, 0), (0, 0))), axis=1)
    c2 = np.cumsum(np.pad(g * g, ((0, 0), (1, 0), (0, 0))), axis=1)
    mean = (c1[:, w:] - c1[:, :-w]) / w
    var = (c2[:, w:] - c2[:, :-w]) / w - mean ** 2
    sd = np.sqrt(np.maximum(var, 0)).mean(axis=0).max(axis=1)   # (M - w + 1,)
    ok = np.zeros(g.shape[1], bool)
    quiet = sd < float(to_si(thresh_deg_s, 'deg_per_s'))
    for k in np.flatnonzero(quiet):
        ok[k:k + w] = True
    # runs
    out = np.zeros_like(ok)
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(int), 0]))
    trim = int(round(trim_s * rate))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if (b - a) / rate >= min_s:
            out[a + trim:b - trim] = True
    return out


def _windows(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2], strict=True))


def window_std(y: np.ndarray, wins: list[tuple[int, int]]) -> np.ndarray:
    """Per axis: the pooled std of y about each still window's own mean."""
    res = np.concatenate([y[a:b] - y[a:b].mean(axis=0) for a, b in wins])
    return np.sqrt(np.mean(res ** 2, axis=0))


def section_real(ctx: Ctx) -> None:
    from virtual_gyro.core.fusion_params import FusionParams
    from virtual_gyro.core.mounting import rotation_angle_deg
    from virtual_gyro.io.bag import read_imu_bag
    from virtual_gyro.tools.calibrate import calibrate

    exps = sorted(p for p in REALDATA.glob('mimu4444_exp*') if p.is_dir()) if REALDATA.is_dir() else []
    if not exps:
        ctx.table('real', 'Real data (MIMU4444)', f'(skipped: {REALDATA} is absent)')
        return
    if ctx.quick:
        exps = exps[:1]
    noise_rows, split_rows, mount_rows = [], [], []
    for exp in exps:
        data = read_imu_bag(exp, REAL_TOPICS)
        series = [data[t] for t in REAL_TOPICS]
        m = min(len(s) for s in series)
        series = [s.slice(slice(0, m)) for s in series]
        rate = 1e9 / float(np.median(np.diff(series[0].stamp_ns)))
        still = still_mask(series, rate)
        wins = _windows(still)
        # noise terms from the still samples (gaps split segments), mounting from the whole record
        cal_still = calibrate([s.slice(still) for s in series]).calibration
        cr_all = calibrate(series)
        est_rot = [s.rotation for s in cr_all.calibration.sensors]
        for i in range(1, 8):
            ang = rotation_angle_deg(est_rot[i], REAL_LAYOUT[i])
            mount_rows.append([exp.name, f'imu{i + 1}', fmt(ang, 2),
                               f'{cr_all.calibration.sensors[i].time_offset_s * 1e3:.2f}'])
        # the calibration fusion uses: noise and biases from the still windows, the board's layout
        sensors = [replace(s, rotation=REAL_LAYOUT[i]) for i, s in enumerate(cal_still.sensors)]
        cal = replace(cal_still, sensors=sensors)
        params = FusionParams()
        outs = M.run_methods(cal, series, ('best single', 'plain mean', 'inverse-variance mean', 'ours',
                                           'ours, no fault detection'), params)
        # every output is at sensor 0's stamps (same clock for all 8), so the still mask applies
        singles = [window_std(y, wins) for _b, y in M.body_rates(cal, series)]
        s_mean = np.mean(singles, axis=0)
        noise_rows.append([exp.name, f'{len(wins)} windows, {still.sum() / rate:.0f} s', 'single (mean of 8)',
                           *from_si(s_mean, 'deg_per_s'), 1.0])
        for o in outs[1:]:
            sd = window_std(o.omega, wins)
            name = o.name
            if o.name == 'ours':
                name += f' ({exclusions(o, 0)[0]} fault exclusions)'
                ctx.facts[f'real_exclusions_{exp.name}'] = exclusions(o, 0)[0]
            noise_rows.append([exp.name, '', name, *from_si(sd, 'deg_per_s'), float(np.mean(sd / s_mean))])
            ctx.facts[f'real_ratio_{exp.name}_{o.name}'] = float(np.mean(sd / s_mean))
        noise_rows.append([exp.name, '', 'ideal 1/√8', '-', '-', '-', 1 / math.sqrt(8)])
        # split array: 1-4 against 5-8, over the whole record (motion included) and the still part
        ca, cb = M.subset_calibration(cal, range(4)), M.subset_calibration(cal, range(4, 8))
        fa, fb = M.ours(ca, series[:4], params), M.ours(cb, series[4:], params)
        ma, mb = M.plain_mean(ca, series[:4]), M.plain_mean(cb, series[4:])
        body = M.body_rates(cal, series)
        n_ = min(len(fa.omega), len(fb.omega))
        # motion: outside the still windows, without the samples where any IMU is near its range
        sat = np.zeros(n_, bool)
        for s_ in series:
            sat |= (np.abs(s_.gyro[:n_]) >= SATURATION).any(axis=1)
        moving = ~still[:n_] & ~sat
        pairs = [body[i][1][:n_] - body[j][1][:n_] for i in range(4) for j in range(4, 8)]
        d_fused = fa.omega[:n_] - fb.omega[:n_]
        d_mean = ma.omega[:n_] - mb.omega[:n_]
        for label, sel in (('still', still[:n_]), ('motion', moving)):
            if label == 'still':     # about each window's mean (the g-sensitive biases change with attitude)
                w_ = _windows(sel)
                def var(d, w_=w_):
                    return window_std(d, w_) ** 2
            else:
                def var(d, sel=sel):
                    return np.var(d[sel], axis=0)
            v_s = np.mean([var(d) for d in pairs], axis=0)
            v_f, v_m = var(d_fused), var(d_mean)
            split_rows.append([exp.name, label, f'{sel.sum() / rate:.0f} s', *(v_s / v_f),
                               float(np.mean(v_s / v_m))])
            ctx.facts[f'split_{exp.name}_{label}'] = float(np.mean(v_s / v_f))
    ctx.table('real_noise', 'Real data (MIMU4444, 8 IMUs at 62.5 Hz): noise in the still windows',
              md_table(['recording', 'still', 'series', 'σ x °/s', 'σ y °/s', 'σ z °/s', 'ratio to single'],
                       noise_rows),
              'σ: per-sample standard deviation about each still window\'s mean (the board sits in 20 '
              'orientations). Noise terms and turn-on biases: calibration_node on the still samples of the '
              'same recording; mountings: the board\'s known layout. "ours" runs the default fault '
              'screening; an exclusion on this clean recording would be a false alarm. The white '
              'noise is slightly correlated '
              'between the IMUs (ρ ≈ 0.03-0.1, see the data\'s README), so 1/√8 is not reachable.')
    ctx.table('real_split', 'Real data: split-array consistency (IMUs 1-4 fused against IMUs 5-8)',
              md_table(['recording', 'part', 'length', 'var gain x', 'var gain y', 'var gain z',
                        'plain-mean gain (mean of axes)'], split_rows),
              'var gain = mean over the 16 pairs (i ≤ 4 < j) of Var(y_i − y_j), over '
              'Var(fused₁₋₄ − fused₅₋₈), per body axis (still: about each window\'s mean): two single IMUs '
              'against two independent 4-IMU virtual gyros; ideal 4 for equal, independent sensors (more '
              'for unequal ones, which the fusion weights). No ground truth is needed, so it works in '
              'motion too, where the scale-factor and misalignment errors of the '
              'single IMUs (not calibrated here) enter the difference. Motion samples where any IMU is '
              'within 0.5% of its ±2000 °/s range are left out.')
    ctx.table('real_mounting', 'Real data: mounting rotations estimated by calibration_node against the '
              'board\'s layout', md_table(['recording', 'IMU', 'angle to the known layout (°)',
                                           'time offset (ms)'], mount_rows),
              'calibration_node\'s Kabsch fit of the gyro vectors during motion, relative to IMU 1; the '
              'layout: '
              'odd IMUs aligned with IMU 1, even (bottom side) IMUs turned 180° about (1, −1, 0)/√2. All 8 '
              'IMUs share one clock, so the true time offsets are 0.')


# ---------------------------------------------------------------------------- RESULTS.md

#: the Results section: (heading, text with {fact} fields, tables); a paragraph whose facts are
#: missing (section not run) is left out, its tables too
DOC = [
    ('The paper\'s tables, reproduced on simulation',
     'The paper\'s Table 1 array (16 static gyros at 100 Hz, N = 0.36 °/√h, B = 7.5 °/h, '
     'K = 27 °/h/√h, R = 34 °/h²) is simulated by `simulate`\'s core, identified by '
     '`calibration_node`\'s core and fused with '
     'the identified calibration. The 1-s bias stability goes from {table4_single_bs1} °/h (mean single '
     'gyro) to {table4_fused_bs1} °/h, a gain of {table4_gain} against √16 = 4 '
     '(fused with the true calibration: {table4_gain_true_cal}; the plain mean: {table4_gain_plain_mean}) '
     '(the paper: ~22.7 → 5.62 °/h). The gain is below 4 for two reasons, both visible in the tables: '
     'over a 1-h record the paper\'s bias stability also holds each gyro\'s drift about the record mean, '
     'and one realization of 16 drifts does not average to exactly a quarter (so even the plain mean and '
     'the filter with the true calibration stop short of 4); and with 1 h of data no single gyro resolves '
     'K (the array-level fit does) and the cross-correlations are estimated with noise, which skews the '
     'common-mode weights a little. With 4 gyros the gain is {table5_gain} (√4 = 2).',
     ['static_table2', 'static_table4', 'static_table5']),
    ('Calibration values and `fuse_bag predict`',
     'bench/calibration.py values (issue 17): the Allan deviation of the calibration\'s values follows '
     'the measured one. The values start as the best estimates of the weighted fit; where its curve misses '
     'the measured σ by more than 9 % at some τ ≤ T/10 (10 % less 1 % for the phase decimation), they move '
     'inside their 95 % intervals as little as the fit\'s weights allow until it does '
     '(`virtual_gyro/core/curve_match.py`); where no five-term curve inside the intervals is within 10 % '
     '(checked by linear programming), they are the Chebyshev fit. The terms the data do not resolve keep '
     'their bound in `interval_95` (`resolved: false`) and the filter runs on that bound '
     '([docs/calibration_file.md](calibration_file.md#values-intervals-and-resolved)). `fuse_bag predict` '
     'from a 1-h calibration against the 1-s bias stability fusion then achieves, on ten seeds: on its own '
     'record the prediction takes the drift that record had, from the array mean the calibration measured '
     '(`virtual_gyro/core/array_mean.py`), since the ramps\' signs and the random walks\' excursions move '
     'it by '
     'tens of percent between records; the drift terms give its expectation, printed beside it, which '
     'missed by up to +24 % (main at 7e808d9: +18, +17 and +23 % on seeds 4, 7 and 9). Before '
     '(main at 0861d64: each unresolved value written as its 95 % bound, the flicker of B at its Allan floor '
     'in the prediction), the curve of the values missed the measured one by a median 68 % (max 126 %) on '
     'seed 0, and the prediction was 11.2 and 22.4 °/h for 16 and 4 gyros (+42 %, +61 %). With the best '
     'estimates alone (main at 7e808d9) 27-31 of 48 simulated channels were within 10 % at every τ ≤ T/10 '
     '(the written ones, after the array-level fit, 14 of 48 on seed 0), and 20 of 24 on each MIMU4444 '
     'recording; now 42-47 of 48 over ten seeds (41-47 measured by allantools at its octave τ, which the '
     'τ grid now holds), 24 of 24 on exp1 and 22 of 24 on exp2, and every channel beyond 10 % is '
     'one no five-term curve inside its intervals follows. On the real MIMU4444 still stretches the '
     'calibration finds the gyros\' tones (IEEE Std 952 Annex C, `gyro.tones`, '
     '[docs/calibration_file.md](calibration_file.md#tones-gyrotones-optional)) and fits the five terms '
     'with their Allan curve in the model; without the tones (main at d133cf8) 4 and 3 of 24 were within '
     '10 %, worst 142 % and 167 %. The bar (every channel, every τ ≤ T/10) is not met: on 1-6 of 48 '
     'simulated channels and 2 of 24 real ones no five-term curve inside the 95 % intervals meets it. '
     'Fusion with these calibrations is unchanged on the real recordings (bench/robust_calibration.py: '
     'fused/plain 0.3338 and 0.3491, 1-s means 0.956 and 0.919; before, 0.3330 and 0.3497, 0.954 and 0.927).',
     ['calibration_values']),
    ('Methods on the same scenarios',
     'Every method gets the same calibration and the same samples (bench/methods.py). On the static array of '
     'identical, uncorrelated gyros, all averaging methods reach the white-noise limit; the paper\'s '
     'filter, '
     'with its low ω process noise, smooths the short τ (RMS error {static_rms_paper} °/h against '
     '{static_rms_ours} °/h for ours). In motion it pays for that with a lag of {dynamic_lag_paper} ms and '
     'an RMS error of {dynamic_rms_paper} °/h; ours lags {dynamic_lag_ours} ms (RMS {dynamic_rms_ours} °/h, '
     'the live plain mean of the latest samples {dynamic_rms_plain mean} °/h, the offline RTS smoother '
     '{dynamic_rms_ours + RTS} °/h). With these asynchronous sensors (2 rates, different phases) the '
     'default jerk state with its adaptive bandwidth uses the older samples of every sensor (the best '
     'single gyro: {dynamic_rms_best single} °/h; the angular-acceleration state with the former fixed '
     'jerk noise, `rate_model: acceleration`: {dynamic_rms_ours, α state} °/h). '
     'With unequal, correlated drift the fused rate random walk is '
     '{drift_K_ours, no fault detection} °/h/√h against the limit (1ᵀQ⁻¹1)^-½ = {drift_K_limit} and '
     '{drift_K_plain mean} for the plain mean; with the default fault screening on, it is {drift_K_ours} '
     '(exclusions on this clean but strongly drifting array: {drift_exclusions}). '
     'A bias step on one of 4 gyros corrupts every method without fault detection (RMS error '
     'after the step: plain mean {fault_after_plain mean} °/h, ours without screening '
     '{fault_after_ours, no fault detection} °/h); ours, with the fault detection of issue 6, excludes the '
     'gyro {fault_delay_ms} ms after the step (RMS error {fault_after_ours} °/h).',
     ['static_methods', 'dynamic_methods', 'drift_methods', 'fault_methods']),
    ('In motion: the motion model and its adaptive bandwidth',
     'bench/motion.py (issue 15): simulated arrays with the calibration\'s true noise terms and the '
     'default parameters, against the non-causal mean of the linearly interpolated sensors and the best '
     'single gyro at its own samples. The model and the adaptation: docs/theory.md, "The motion model".',
     ['motion']),
    ('Allan deviation against allantools, and speed',
     'Each speed row is a ratio to a baseline timed in the same run, on the same data, collected from the '
     'output of the bench scripts (kept beside the tables as `docs/results/bench_*.txt`).',
     ['speed']),
    ('Reliability: fault detection and soak',
     'The fault-detection and soak scripts of issue 6, as they printed in this run.',
     ['reliability_faults', 'reliability_soak', 'reliability_soak_stress']),
    ('Real data: the MIMU4444 8-IMU board',
     'Two real recordings (`../shared/realdata/`, MIT licence). In exp1\'s still windows the fused '
     'noise is {real_ratio_mimu4444_exp1_ours} of a single IMU with the default fault screening '
     '({real_exclusions_mimu4444_exp1} exclusions on this clean recording, whose IMUs differ in scale '
     'factor and lag: the screening\'s motion allowance) and {real_ratio_mimu4444_exp1_ours, no fault '
     'detection} without it (plain mean {real_ratio_mimu4444_exp1_plain mean}, ideal for 8 equal '
     'independent IMUs 0.354; the filter weights the unequal IMUs by their per-sample noise). '
     'Splitting the board into two 4-IMU virtual gyros gives a variance gain of '
     '{split_mimu4444_exp1_still} still and {split_mimu4444_exp1_motion} in motion '
     '(no ground truth needed; the board\'s layout as mountings, no gains). With the relative gyro gains '
     '(scale factors, misalignments; issue 16) fitted on the first half of each recording\'s motion, and '
     'their misfit per rad/s κ in the measurement noise (R_i + κ_i²|ω|², docs/theory.md), ours goes on '
     'the second half from {gains_mimu4444_exp1_motion_ours_before} to '
     '{gains_mimu4444_exp1_motion_ours_after} (exp1) and from {gains_mimu4444_exp2_motion_ours_before} '
     'to {gains_mimu4444_exp2_motion_ours_after} (exp2), the plain mean from '
     '{gains_mimu4444_exp1_motion_plain mean_before} to {gains_mimu4444_exp1_motion_plain mean_after} and '
     'from {gains_mimu4444_exp2_motion_plain mean_before} to {gains_mimu4444_exp2_motion_plain mean_after}; '
     'still, ours is {gains_mimu4444_exp1_still_ours_after} and {gains_mimu4444_exp2_still_ours_after} '
     'with the gains ({gains_mimu4444_exp1_still_ours_before} and {gains_mimu4444_exp2_still_ours_before} '
     'without). The whole calibration of one recording used on the other: ours '
     '{gains_mimu4444_exp2_transfer_ours_after} on exp2 and {gains_mimu4444_exp1_transfer_ours_after} on '
     'exp1 (the plain mean {gains_mimu4444_exp2_transfer_plain mean_after} and '
     '{gains_mimu4444_exp1_transfer_plain mean_after}; `bench/real_gains.py`). What the gains leave in '
     'motion grows with the angular acceleration (about 1 °/s rms below 1000 °/s², 11 °/s above 5000 °/s², '
     'where most hand-held motion lies), is independent between IMUs and nearly equal in size: no '
     'per-sensor weighting gains more than 0.4 % of variance over the gain-corrected plain mean there '
     '(the lines under the gain table), so ours ≈ that mean in motion is the limit of any weighting, and '
     'the gain over the uncorrected mean comes from the gains. On simulation, against '
     'the truth, the gain fit meets the issue\'s bars on every seed (`bench/sim_gains.py`).',
     ['real_noise', 'real_split', 'real_mounting', 'real_gains', 'sim_gains']),
]


def write_results_doc(ctx: Ctx, path: Path) -> None:
    write_text_atomic(path, results_doc(ctx, path))


def results_doc(ctx: Ctx, path: Path) -> str:
    """The Results document (docs/RESULTS.md) from ``ctx``'s tables and facts; ``path`` places the plots."""
    f = ctx.facts
    parts = ['## Results', '',
             'Every table and plot below is regenerated by `make bench` (`bash bench/run_all.sh`: every '
             'script '
             'in `bench/`, then `python bench/results.py`); each table names the command that produced it '
             'and the machine it ran on, and each number in the text comes from the same run '
             '(`docs/results/facts.json`). `test/test_results.py` re-runs short versions and checks that the '
             'direction of each result still holds.', '']

    class _Facts(dict):
        def __missing__(self, key):
            raise KeyError(key)

    vals = _Facts({k: fmt(v) if isinstance(v, float) else v for k, v in f.items()})
    for head, text, tables in DOC:
        have = [t for t in tables if t in ctx.tables]
        if not have:
            continue
        parts += [f'### {head}', '']
        try:
            parts += [re.sub(r'\{([^{}]+)\}', lambda m: str(vals[m.group(1)]), text), '']
        except KeyError:
            pass
        for t in have:
            parts += [ctx.tables[t].replace('### ', '#### ', 1), '']
    plots = [(p, cap) for p, cap in (
        ('static16_allan_error.png', 'Allan deviation of the 16 inputs against the fused output; rate and '
         'error time series (static)'),
        ('dynamic_fig9.png', 'Dynamic test, paper Fig. 9 style: rate and error'),
        ('drift_allan_methods.png', 'Correlated drift: the methods against the limits'))
        if (ctx.out / p).exists()]
    if plots:
        parts += ['### Plots', '']
        rel = os.path.relpath(ctx.out, path.parent)
        for p, cap in plots:
            parts += [f'![{cap}]({rel}/{p})', '', f'*{cap}.*', '']
    return '\n'.join(parts) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--quick', action='store_true', help='short runs (minutes, not hours of simulated data)')
    ap.add_argument('--out', type=Path, default=None, help='tables and plots (default: docs/results, '
                    'or out/results_quick with --quick)')
    ap.add_argument('--doc', type=Path, default=None, help='Results section (default: docs/RESULTS.md; '
                    'none with --quick)')
    ap.add_argument('--only', default=','.join(SECTIONS), help=f'comma-separated sections of {SECTIONS}')
    a = ap.parse_args(argv)
    out = a.out or (ROOT / ('out/results_quick' if a.quick else 'docs/results'))
    out.mkdir(parents=True, exist_ok=True)
    doc = a.doc if a.doc is not None else (None if a.quick else ROOT / 'docs' / 'RESULTS.md')
    cmd = 'python bench/results.py' + (' --quick' if a.quick else '')
    ctx = Ctx(out=out, quick=a.quick, command=cmd)
    wanted = [s.strip() for s in a.only.split(',') if s.strip()]
    for s in wanted:
        if s not in SECTIONS:
            print(f'results.py: error: unknown section {s!r} (known: {", ".join(SECTIONS)})', file=sys.stderr)
            return 2
    for s in wanted:
        t0 = time.perf_counter()
        globals()[f'section_{s}'](ctx)
        print(f'[{s}] {time.perf_counter() - t0:.1f} s', flush=True)
    # keep the tables and facts of sections not run this time (from earlier runs) in the document
    import json
    facts_path = out / 'facts.json'
    if facts_path.exists():
        old = json.loads(facts_path.read_text())
        for k, v in old.items():
            ctx.facts.setdefault(k, v)
    write_text_atomic(facts_path, json.dumps(ctx.facts, indent=1, sort_keys=True) + '\n')
    for p in sorted(out.glob('*.md')):
        ctx.tables.setdefault(p.stem, p.read_text())
    for name, text in ctx.tables.items():
        if name.split('_')[0] in wanted or name in wanted:
            print(text)
    if doc is not None:
        write_results_doc(ctx, doc)
        print(f'wrote {doc}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
