#!/usr/bin/env python3
"""Issue 15's motion bars: the virtual gyro in motion against the interpolated mean and one gyro.

    python bench/motion.py [--params FILE.yaml] [--set key=value ...] [--scenarios S1,S2,S3,S4]
                           [--seed N] [--no-smooth] [--out docs/results/motion.md] [--plot s4.png]

The scenarios (bench/motion_scenarios.py): S1 mixed rates 50-200 Hz with ±1 ms jitter and 1 % drops,
S2 four 100-Hz gyros with asynchronous phases, S3 16 still gyros, S4 still → motion → still. All in
the body frame, fused with the simulation's true calibration. Every run is ``fuse_all`` (or
``smooth_all``) with ``FusionParams.from_dict(overrides)``, ``output_mode: reference`` on sensor 0
(S1, S4: the 50-Hz gyro). Metrics, over the record minus its first 5 s and last 0.1 s:

- RMS error (√ of the mean square over samples and axes, °/h) against the truth at the output's own
  stamps: the causal output, ``--smooth``, ``output_delay_s: 0.02`` (when FusionParams has it; its
  stamps are taken as the estimate's time), the *interpolated mean* (non-causal: each sensor
  rotated to the body, its true bias removed, linearly interpolated to the same stamps, plain
  mean), and the best single gyro (the lowest RMS of the sensors, each at its own stamps);
- the lag, d = -⟨e, ω̇⟩/⟨ω̇, ω̇⟩ (e ≈ -d·ω̇, ω̇ the truth's), in motion, ms;
- covariance honesty: the fraction of samples and axes with |e| > 3σ, σ from the published
  ``omega_cov`` (Gaussian: 0.27 %);
- S3: σ(0.01 s) (overlapping Allan deviation) of the output against the plain mean and against
  ``BASELINE`` (main's default motion model before issue 15), and the 1-s bias stability against
  the mean single gyro's / √N (``series_stats``, as docs/results/static_table4.md).

``evaluate(overrides, scenarios, seed)`` returns the same figures as a dict for a tuning loop; the
simulations stay cached in the process, the figures that do not depend on the overrides (single
gyros, plain mean, baseline) also on disk (JSON under /tmp, keyed by the code).
"""

from __future__ import annotations

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')   # small matrices: as fuse_bag does

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass, field, fields  # noqa: E402
from functools import lru_cache  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NamedTuple  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))

import methods as M  # noqa: E402
import motion_scenarios as S  # noqa: E402
import results as R  # noqa: E402
import yaml  # noqa: E402

from virtual_gyro.atomic import write_text_atomic  # noqa: E402
from virtual_gyro.core.engine import FusionEngine  # noqa: E402
from virtual_gyro.core.estimates import EstimateBatch  # noqa: E402
from virtual_gyro.core.fusion_params import FusionParams  # noqa: E402
from virtual_gyro.core.offline import fuse_all  # noqa: E402
from virtual_gyro.core.smoother import smooth_all  # noqa: E402
from virtual_gyro.core.units import from_si  # noqa: E402
from virtual_gyro.errors import UserError  # noqa: E402
from virtual_gyro.tools.fusion_report import series_stats  # noqa: E402

#: main's default motion model before issue 15 (25af3b5): the baseline of the still σ(0.01 s) bar.
#: Pin here any new FusionParams field whose default changes the still output.
BASELINE = {'omega_noise_density': 0.1, 'rate_model': 'random_walk'}
#: s: the fixed lag of the ``output_delay_s`` bar
DELAY_S = 0.02


class Row(NamedTuple):
    """One printed figure: its key, label and bar (None = for information; ``absolute``: on |value|)."""

    key: str
    label: str
    bar: float | None = None
    absolute: bool = False


_MOTION_ROWS = [
    Row('rms_causal', 'RMS causal °/h'), Row('rms_interp', 'RMS interpolated mean °/h'),
    Row('rms_best_single', 'RMS best single gyro °/h'),
    Row('causal_over_interp', 'causal / interpolated mean', 1.25),
    Row('causal_over_best', 'causal / best single'),
    Row('smooth_over_interp', '--smooth / interpolated mean', 0.7),
    Row('delay_over_interp', f'output_delay_s {DELAY_S:g} / interpolated mean', 1.0),
    Row('lag_causal_ms', 'lag causal ms', 1.0, True), Row('lag_smooth_ms', 'lag --smooth ms'),
    Row('lag_delay_ms', f'lag output_delay_s {DELAY_S:g} ms'), Row('cov_exceed', '|e| > 3σ fraction', 0.01),
    Row('faults', 'fault events')]
#: the rows in print order; S2's bar is on the best single gyro, not on the interpolated mean
ROWS: dict[str, list[Row]] = {
    'S1': _MOTION_ROWS,
    'S2': [r._replace(bar={'causal_over_best': 0.65, 'causal_over_interp': None}.get(r.key, r.bar))
           for r in _MOTION_ROWS],
    'S3': [Row('rms_causal', 'RMS causal °/h'), Row('adev001_causal', 'σ(0.01 s) causal °/h'),
           Row('adev001_plain', 'σ(0.01 s) plain mean °/h'),
           Row('adev001_baseline', 'σ(0.01 s) baseline °/h'),
           Row('adev001_over_plain', 'σ(0.01 s) causal / plain mean'),
           Row('adev001_over_baseline', 'σ(0.01 s) causal / baseline', 0.5),
           Row('bs1_over_single_sqrtn', 'BS(1 s) causal / (single / √N)', 1.1),
           Row('cov_exceed', '|e| > 3σ fraction', 0.01), Row('faults', 'fault events')],
    'S4': [Row('rms_causal_still', 'RMS causal, still °/h'),
           Row('rms_causal_motion', 'RMS causal, motion °/h'),
           Row('causal_over_interp_still', 'causal / interpolated mean, still'),
           Row('causal_over_interp_motion', 'causal / interpolated mean, motion'),
           Row('lag_causal_ms_motion', 'lag causal in motion ms', 1.0, True),
           Row('cov_exceed_still', '|e| > 3σ fraction, still', 0.01),
           Row('cov_exceed_motion', '|e| > 3σ fraction, motion', 0.01), Row('faults', 'fault events')],
}
#: EstimateBatch's fields of the contract; any other per-estimate field is plotted as an adaptation signal
_BATCH_FIELDS = ('stamp_ns', 'omega', 'omega_cov', 'accel', 'accel_cov', 'biases')


@dataclass
class Output:
    """An output on the evaluated window: stamps, error e = ω̂ - ω (rad/s), its covariance, ω̇ there."""

    stamp_ns: np.ndarray
    err: np.ndarray
    cov: np.ndarray | None
    wdot: np.ndarray
    moving: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    faults: int = 0

    def sel(self, mask: np.ndarray) -> Output:
        return Output(self.stamp_ns[mask], self.err[mask], None if self.cov is None else self.cov[mask],
                      self.wdot[mask], self.moving[mask], {k: v[mask] for k, v in self.extras.items()},
                      self.faults)


def _deg_h(x: float) -> float:
    return float(from_si(x, 'deg_per_h'))


def _output(scn: S.Scenario, stamp_ns: np.ndarray, omega: np.ndarray, cov: np.ndarray | None = None,
            extras: dict | None = None, faults: int = 0) -> Output:
    k = scn.keep(stamp_ns)
    st = np.asarray(stamp_ns)[k]
    ex = {n: np.asarray(v)[k] for n, v in (extras or {}).items()}
    return Output(st, np.asarray(omega)[k] - scn.truth(st), None if cov is None else np.asarray(cov)[k],
                  scn.truth_rate(st), scn.moving(st), ex, faults)


def _extras(est: EstimateBatch) -> dict[str, np.ndarray]:
    """Per-estimate fields beyond the contract (e.g. an adaptation or bandwidth signal)."""
    out = {}
    for f in fields(est):
        v = getattr(est, f.name)
        if f.name not in _BATCH_FIELDS and isinstance(v, np.ndarray) and v.shape[:1] == (len(est),):
            out[f.name] = v
    return out


def params_for(scn: S.Scenario, overrides: dict) -> FusionParams:
    """FusionParams.from_dict of the overrides, with the bench's output mode and reference sensor."""
    return FusionParams.from_dict({**overrides, 'output_mode': 'reference', 'reference_sensor': scn.ref},
                                  source='overrides')


def has_output_delay() -> bool:
    return 'output_delay_s' in {f.name for f in fields(FusionParams)}


def causal(scn: S.Scenario, overrides: dict) -> Output:
    eng = FusionEngine(scn.cal, params_for(scn, overrides))
    est = fuse_all(eng, scn.series)
    return _output(scn, est.stamp_ns, est.omega, est.omega_cov, _extras(est), len(eng.faults.events))


def smoothed(scn: S.Scenario, overrides: dict) -> Output:
    est = smooth_all(scn.cal, params_for(scn, overrides), scn.series)
    return _output(scn, est.stamp_ns, est.omega, est.omega_cov)


def interp_rms(scn: S.Scenario, out: Output) -> float:
    """RMS error of the interpolated mean at the output's stamps (rad/s)."""
    return S.rms(S.interpolated_mean(scn.cal, scn.series, out.stamp_ns) - scn.truth(out.stamp_ns))


def singles(scn: S.Scenario) -> list[Output]:
    """Each sensor at its own body stamps, rotated, its true bias removed."""
    return [_output(scn, b, y) for b, y in M.body_rates(scn.cal, scn.series)]


# ---------------------------------------------------------------------------- override-free references

@lru_cache(maxsize=1)
def _code_key() -> str:
    h = hashlib.sha256()
    for p in sorted((ROOT / 'virtual_gyro').rglob('*.py')) + sorted((ROOT / 'bench').glob('*.py')):
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _cache_dir() -> Path:
    d = Path(tempfile.gettempdir()) / f'virtual_gyro_motion_bench_{os.getuid()}'
    d.mkdir(mode=0o700, exist_ok=True)
    return d


def _reference_figures(scn: S.Scenario) -> dict[str, float]:
    """The figures that do not depend on the overrides (°/h): single gyros, plain mean, baseline."""
    if scn.name != 'S3':
        return {'rms_best_single': min(_deg_h(S.rms(o.err)) for o in singles(scn))}
    dt = 1.0 / scn.cal.sensors[scn.ref].rate_hz
    bs1 = [series_stats('single', o.err, 1.0 / c.rate_hz, curve=False).bias_stability[1.0]
           for o, c in zip(singles(scn), scn.cal.sensors, strict=True)]
    pm = M.plain_mean(scn.cal, scn.series, scn.ref)
    plain = _output(scn, pm.stamp_ns, pm.omega)
    base = causal(scn, BASELINE)
    return {'bs1_single_mean': float(np.mean(bs1)),
            'adev001_plain': series_stats('plain', plain.err, dt, curve=False).adev[0.01],
            'adev001_baseline': series_stats('baseline', base.err, dt, curve=False).adev[0.01]}


_SCENARIOS: dict[tuple[str, int], S.Scenario] = {}
_REFS: dict[tuple[str, int], dict[str, float]] = {}


def scenario(name: str, seed: int | None = None) -> S.Scenario:
    """The scenario, simulated once per process."""
    key = (name, S.SEEDS[name] if seed is None else int(seed))
    if key not in _SCENARIOS:
        _SCENARIOS[key] = S.build(name, key[1])
    return _SCENARIOS[key]


def reference_figures(scn: S.Scenario, disk_cache: bool = True) -> dict[str, float]:
    key = (scn.name, scn.seed)
    if key in _REFS:
        return _REFS[key]
    path = None
    if disk_cache:
        tag = json.dumps([scn.name, scn.seed, S.DURATIONS[scn.name], BASELINE, _code_key()])
        path = _cache_dir() / f'{scn.name}_{scn.seed}_{hashlib.sha256(tag.encode()).hexdigest()[:16]}.json'
        if path.is_file():
            _REFS[key] = {k: float(v) for k, v in json.loads(path.read_text()).items()}
            return _REFS[key]
    refs = _reference_figures(scn)
    if path is not None:
        write_text_atomic(path, json.dumps(refs))
    _REFS[key] = refs
    return refs


# ---------------------------------------------------------------------------- metrics per scenario

def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) else math.nan


def motion_metrics(scn: S.Scenario, overrides: dict, smooth: bool, refs: dict[str, float]
                   ) -> dict[str, float]:
    """S1, S2: RMS of the outputs and of the references, their ratios, lags, covariance honesty."""
    c = causal(scn, overrides)
    m = {'rms_causal': _deg_h(S.rms(c.err)), 'rms_interp': _deg_h(interp_rms(scn, c)),
         'rms_best_single': refs['rms_best_single'], 'lag_causal_ms': 1e3 * S.lsq_lag_s(c.err, c.wdot),
         'cov_exceed': S.sigma_exceed_fraction(c.err, c.cov), 'faults': float(c.faults)}
    m['causal_over_interp'] = _ratio(m['rms_causal'], m['rms_interp'])
    m['causal_over_best'] = _ratio(m['rms_causal'], m['rms_best_single'])
    for name, out in (('smooth', smoothed(scn, overrides) if smooth else None),
                      ('delay', causal(scn, {**overrides, 'output_delay_s': DELAY_S})
                       if has_output_delay() else None)):
        if out is None:
            m[f'{name}_over_interp'] = m[f'lag_{name}_ms'] = math.nan
            continue
        m[f'rms_{name}'] = _deg_h(S.rms(out.err))
        m[f'{name}_over_interp'] = _ratio(m[f'rms_{name}'], _deg_h(interp_rms(scn, out)))
        m[f'lag_{name}_ms'] = 1e3 * S.lsq_lag_s(out.err, out.wdot)
    return m


def still_metrics(scn: S.Scenario, overrides: dict, refs: dict[str, float]) -> dict[str, float]:
    """S3: σ(0.01 s) against the plain mean and the baseline, BS(1 s) against single/√N, honesty."""
    c = causal(scn, overrides)
    st = series_stats('causal', c.err, 1.0 / scn.cal.sensors[scn.ref].rate_hz, curve=False)
    m = {'rms_causal': _deg_h(S.rms(c.err)), 'adev001_causal': st.adev[0.01], **refs,
         'bs1_causal': st.bias_stability[1.0], 'cov_exceed': S.sigma_exceed_fraction(c.err, c.cov),
         'faults': float(c.faults)}
    m['adev001_over_plain'] = _ratio(m['adev001_causal'], refs['adev001_plain'])
    m['adev001_over_baseline'] = _ratio(m['adev001_causal'], refs['adev001_baseline'])
    m['bs1_over_single_sqrtn'] = _ratio(m['bs1_causal'], refs['bs1_single_mean'] / math.sqrt(scn.cal.n))
    return m


def profile_metrics(scn: S.Scenario, overrides: dict) -> tuple[dict[str, float], Output]:
    """S4: per segment (still, motion) RMS against the interpolated mean, honesty; lag in motion."""
    c = causal(scn, overrides)
    m: dict[str, float] = {'faults': float(c.faults)}
    for seg, mask in (('still', ~c.moving), ('motion', c.moving)):
        o = c.sel(mask)
        m[f'rms_causal_{seg}'] = _deg_h(S.rms(o.err))
        m[f'rms_interp_{seg}'] = _deg_h(interp_rms(scn, o))
        m[f'causal_over_interp_{seg}'] = _ratio(m[f'rms_causal_{seg}'], m[f'rms_interp_{seg}'])
        m[f'cov_exceed_{seg}'] = S.sigma_exceed_fraction(o.err, o.cov)
    mv = c.sel(c.moving)
    m['lag_causal_ms_motion'] = 1e3 * S.lsq_lag_s(mv.err, mv.wdot)
    return m, c


@dataclass
class Report:
    """The figures of one run (``scenario.key``), seconds per scenario, S4's causal output (the plot)."""

    metrics: dict[str, float]
    seconds: dict[str, float]
    s4: Output | None = None
    s4_scenario: S.Scenario | None = None


def _names(scenarios: str | Sequence[str]) -> list[str]:
    names = [s.strip() for s in scenarios.split(',')] if isinstance(scenarios, str) else list(scenarios)
    bad = [s for s in names if s not in S.SCENARIOS]
    if bad or not names:
        known = ', '.join(S.SCENARIOS)
        raise UserError(f'--scenarios: unknown {", ".join(bad) or "(none)"} (known: {known})')
    return names


def run(overrides: dict | None = None, scenarios: str | Sequence[str] = S.SCENARIOS, seed: int | None = None,
        *, smooth: bool = True, disk_cache: bool = True) -> Report:
    """Every metric of the scenarios, with ``FusionParams.from_dict(overrides)``."""
    overrides = dict(overrides or {})
    rep = Report({}, {})
    for name in _names(scenarios):
        t0 = time.perf_counter()
        scn = scenario(name, seed)
        if name in ('S1', 'S2'):
            m = motion_metrics(scn, overrides, smooth, reference_figures(scn, disk_cache))
        elif name == 'S3':
            m = still_metrics(scn, overrides, reference_figures(scn, disk_cache))
        else:
            m, rep.s4 = profile_metrics(scn, overrides)
            rep.s4_scenario = scn
        rep.metrics.update({f'{name}.{k}': float(v) for k, v in m.items()})
        rep.seconds[name] = time.perf_counter() - t0
    return rep


def evaluate(overrides: dict | None = None, scenarios: str | Sequence[str] = S.SCENARIOS,
             seed: int | None = None, *, smooth: bool = True, disk_cache: bool = True) -> dict[str, float]:
    """``{'S1.causal_over_interp': 1.6, ...}``: every figure (°/h, ms, ratios, fractions) of
    :func:`run`, for a tuning loop (the simulations are cached in the process)."""
    return run(overrides, scenarios, seed, smooth=smooth, disk_cache=disk_cache).metrics


# ---------------------------------------------------------------------------- report

def _status(r: Row, v: float) -> str:
    if r.bar is None:
        return ''
    if not math.isfinite(v):
        return 'n/a'
    return 'PASS' if (abs(v) if r.absolute else v) <= r.bar else 'FAIL'


def _value(r: Row, v: float) -> str:
    if not math.isfinite(v):
        return 'n/a'
    return f'{v:.0f}' if r.key == 'faults' else f'{100 * v:.2f} %' if 'exceed' in r.key else f'{v:.3g}'


def _bar(r: Row) -> str:
    if r.bar is None:
        return ''
    return f'≤ {100 * r.bar:g} %' if 'exceed' in r.key else f'{"|·| " if r.absolute else ""}≤ {r.bar:g}'


def rows(metrics: dict[str, float]) -> list[list[str]]:
    """[scenario, metric, value, bar, PASS/FAIL/n/a/''] per line, for the scenarios in ``metrics``."""
    out = []
    for name in S.SCENARIOS:
        for r in ROWS[name]:
            v = metrics.get(f'{name}.{r.key}')
            if v is not None:
                out.append([name, r.label, _value(r, v), _bar(r), _status(r, v)])
    return out


def text_table(metrics: dict[str, float]) -> str:
    lines = [f'{"":4}{"metric":42}{"value":>10}  {"bar":<12}']
    for name, label, val, lim, ok in rows(metrics):
        lines.append(f'{name:4}{label:42}{val:>10}  {lim:<12}{ok}')
    return '\n'.join(lines)


def markdown(rep: Report, command: str, overrides: dict, seed: int | None) -> str:
    seeds = ', '.join(f'{n} {S.SEEDS[n] if seed is None else seed}' for n in rep.seconds)
    scen = '\n'.join(f'- {n}: {S.TITLES[n]}, {S.DURATIONS[n]:g} s ({rep.seconds[n]:.0f} s to run)'
                     for n in rep.seconds)
    cells = [[c.replace('|', '\\|') for c in r] for r in rows(rep.metrics)]   # Markdown cells
    delay = '' if has_output_delay() else ' FusionParams has no `output_delay_s` yet: its rows are n/a.'
    return (f'### Motion bars (issue 15)\n\n{scen}\n\n'
            f'{R.md_table(["scenario", "metric", "value", "bar", "status"], cells)}\n\n'
            f'Overrides: `{json.dumps(overrides) if overrides else "none (the defaults)"}`; seeds: {seeds}. '
            f'True calibration; metrics over each record minus its first {S.WARMUP_S:g} s. Interpolated '
            'mean: each sensor rotated, true bias removed, linearly interpolated to the output stamps, '
            'plain mean (non-causal). Lag: -⟨e, ω̇⟩/⟨ω̇, ω̇⟩. Baseline: '
            f'`{json.dumps(BASELINE)}` (main before issue 15).{delay} '
            'Scenarios and metrics: bench/motion.py, bench/motion_scenarios.py.\n\n'
            f'<sub>`{command}`, on {R.machine()}</sub>\n')


def plot_s4(path: Path, scn: S.Scenario, out: Output) -> None:
    """S4 over time: the error and ±3σ published, σ against the error's 1-s RMS, adaptation signals."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    t = scn.run_time(out.stamp_ns)
    sd = np.sqrt(np.diagonal(out.cov, axis1=1, axis2=2))
    nrow = 3 if out.extras else 2
    fig, axes = plt.subplots(nrow, 1, figsize=(9, 2.6 * nrow + 0.6), sharex=True)
    ax = axes[0]
    for a, c in enumerate(('C0', 'C1', 'C2')):
        ax.plot(t, from_si(out.err[:, a], 'deg_per_h'), color=c, lw=0.4, label='error ' + 'xyz'[a])
    ax.plot(t, from_si(3 * sd.mean(axis=1), 'deg_per_h'), 'k', lw=1.0, label='±3σ published (mean of axes)')
    ax.plot(t, -from_si(3 * sd.mean(axis=1), 'deg_per_h'), 'k', lw=1.0)
    ax.set_ylabel('°/h')
    ax.legend(loc='upper right', fontsize=7, ncol=2)
    ax.set_title(f'S4: still → motion → still, causal output ({scn.name}, seed {scn.seed})')
    ax = axes[1]
    w = max(1, int(round(scn.cal.sensors[scn.ref].rate_hz)))
    box = np.ones(w)
    run_rms = np.sqrt(np.convolve(np.mean(out.err ** 2, axis=1), box, mode='same')
                      / np.convolve(np.ones(len(t)), box, mode='same'))
    ax.plot(t, from_si(run_rms, 'deg_per_h'), 'C3', lw=1.0, label='error, 1-s RMS (axes)')
    ax.plot(t, from_si(np.sqrt(np.mean(sd ** 2, axis=1)), 'deg_per_h'), 'k', lw=0.5,
            label='σ published (axes)')
    ax.set_ylabel('°/h')
    ax.legend(loc='upper right', fontsize=7)
    for name, v in out.extras.items():
        axes[2].plot(t, v.reshape(len(t), -1), lw=0.8, label=name)
    if out.extras:
        axes[2].legend(loc='upper right', fontsize=7)
        axes[2].set_ylabel('engine signal')
    for ax in axes:
        ax.axvspan(S.S4_STILL_S, S.S4_STILL_S + S.S4_MOTION_S, color='0.9', zorder=0)
    axes[-1].set_xlabel('t (s); grey: motion')
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _overrides(params: str | None, sets: Sequence[str]) -> dict:
    """The non-default fields of ``--params`` (fuse_bag's reader), then every ``--set key=value``."""
    from virtual_gyro.tools.fuse_bag import load_params
    p = load_params(params)
    out = {f.name: getattr(p, f.name) for f in fields(p) if getattr(p, f.name) != f.default}
    for s in sets:
        key, eq, value = s.partition('=')
        if not eq or not key.strip():
            raise UserError(f'--set {s}: expected key=value')
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise UserError(f'--set {s}: the value is not valid YAML') from None
    FusionParams.from_dict(out, source='--params/--set')   # fails here, naming the key
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--params', metavar='FILE.yaml', help='fusion parameters (as fuse_bag --params)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', help='one parameter (repeat)')
    ap.add_argument('--scenarios', default=','.join(S.SCENARIOS), help='comma-separated, of S1,S2,S3,S4')
    ap.add_argument('--seed', type=int, default=None,
                    help='one seed for every scenario (default: each its own)')
    ap.add_argument('--no-smooth', action='store_true', help='skip the RTS smoother rows')
    ap.add_argument('--no-cache', action='store_true', help='recompute the override-free references')
    ap.add_argument('--out', type=Path, help='write the table as Markdown')
    ap.add_argument('--plot', type=Path, help='S4 over time (PNG)')
    a = ap.parse_args(argv)
    overrides = _overrides(a.params, a.set)
    if a.plot is not None and 'S4' not in _names(a.scenarios):
        raise UserError('--plot needs scenario S4')
    t0 = time.perf_counter()
    rep = run(overrides, a.scenarios, a.seed, smooth=not a.no_smooth, disk_cache=not a.no_cache)
    print(f'overrides: {json.dumps(overrides) if overrides else "none (the defaults)"}')
    print(text_table(rep.metrics))
    took = ', '.join(f'{n} {s:.0f} s' for n, s in rep.seconds.items())
    print(f'({took}; {time.perf_counter() - t0:.0f} s)')
    if a.out is not None:
        cmd = ' '.join(['python bench/motion.py', *(sys.argv[1:] if argv is None else argv)])
        write_text_atomic(a.out, markdown(rep, cmd, overrides, a.seed))
        print(f'wrote {a.out}')
    if a.plot is not None and rep.s4 is not None and rep.s4_scenario is not None:
        plot_s4(a.plot, rep.s4_scenario, rep.s4)
        print(f'wrote {a.plot}')
    return 0


if __name__ == '__main__':
    from virtual_gyro.cli import run as cli_run
    sys.exit(cli_run(main, 'motion.py'))
