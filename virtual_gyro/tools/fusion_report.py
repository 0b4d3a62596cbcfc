"""fuse_bag's before/after table (the paper's Table 4 style) and its matplotlib plot.

Every statistic is in datasheet units at this edge (°/h) and is the mean over the body axes x, y, z
of the per-axis value. Inputs are taken in the body frame (R_i·y_i, calibrated bias removed), so
sensors and the fused output are compared on the same axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.atomic import atomic_path
from virtual_gyro.core.allan import bias_stability, oadev
from virtual_gyro.core.units import from_si

if TYPE_CHECKING:
    from virtual_gyro.core.engine_health import EngineHealth

#: the paper's table columns
ADEV_TAUS = (0.01, 0.1, 1.0, 10.0, 100.0)
BIAS_WINDOWS = (0.01, 1.0)


@dataclass
class SeriesStats:
    """One row: a rate series (M, 3) rad/s at nominal step ``dt``, and its error against the truth."""

    name: str
    dt: float
    adev: dict[float, float] = field(default_factory=dict)       # τ -> °/h (nan: too short)
    bias_stability: dict[float, float] = field(default_factory=dict)
    rms_error: float | None = None                                # °/h, against /truth/imu
    max_error: float | None = None
    # for the plot
    tau: np.ndarray | None = None
    adev_curve: np.ndarray | None = None


def series_stats(name: str, y: np.ndarray, dt: float, error: np.ndarray | None = None,
                 curve: bool = True) -> SeriesStats:
    """Allan deviation at the table's τ, the paper's bias stability, RMS error (all °/h).

    ``curve``: also the Allan curve (60 log-spaced τ) for the plot.
    """
    y = np.asarray(y, dtype=float).reshape(-1, 3)
    st = SeriesStats(name=name, dt=dt)
    M = y.shape[0]
    curve_m = np.round(np.logspace(0, math.log10(max(M // 4, 1)), 60 if curve else 0)).astype(int)
    table_m = {t: int(round(t / dt)) for t in ADEV_TAUS}
    ok_m = [m for m in table_m.values() if m >= 1 and M >= 4 * m]
    ms = np.unique(np.concatenate([curve_m[curve_m >= 1], np.array(ok_m, dtype=int)]))
    if M >= 8 and ms.size:
        sig = np.array([oadev(y[:, a], dt, ms)[1] for a in range(3)])     # (3, len(ms))
        st.tau = ms * dt
        st.adev_curve = sig.mean(axis=0)
        for t, m in table_m.items():
            st.adev[t] = float(from_si(sig[:, np.searchsorted(ms, m)].mean(), 'deg_per_h')) \
                if m in ok_m else math.nan
    else:
        st.adev = {t: math.nan for t in ADEV_TAUS}
    for w in BIAS_WINDOWS:
        st.bias_stability[w] = float(from_si(np.nanmean(bias_stability([y], dt, w)), 'deg_per_h')) \
            if M >= 2 * max(1, round(w / dt)) else math.nan
    if error is not None and error.size:
        e = np.asarray(error, dtype=float).reshape(-1, 3)
        st.rms_error = float(from_si(np.sqrt(np.mean(e ** 2, axis=0)).mean(), 'deg_per_h'))
        st.max_error = float(from_si(np.abs(e).max(), 'deg_per_h'))
    return st


#: a recording whose still stretches cover at least this fraction is static: the whole is used
STATIC_FRACTION = 0.9


@dataclass(frozen=True)
class TableBasis:
    """What the table's statistics were computed on: 'truth' (the error against /truth/imu),
    'whole' (a static recording: the rates as recorded) or 'still' (a recording with motion and no
    truth: the still stretches, each about its own mean; body stamps (start, end) ns)."""

    kind: str
    intervals: tuple[tuple[int, int], ...] = ()
    fraction: float = 1.0

    def note(self) -> str:
        """The line that says what the table measured."""
        if self.kind == 'truth':
            return 'table: the error against /truth/imu'
        if self.kind == 'whole':
            return 'table: the whole recording (static: no motion found)'
        if not self.intervals:
            return ('table: the whole recording, WITH its motion (no truth and no still stretch of '
                    '≥ 3 s): the statistics are of the motion, not of the noise')
        secs = sum(b - a for a, b in self.intervals) * 1e-9
        return (f'table: the still stretches only ({len(self.intervals)} of them, {secs:.0f} s, '
                f'{100 * self.fraction:.0f}% of the recording; no truth, the motion left out), each '
                f'about its own mean')

    def select(self, stamp_ns: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The rows the statistics take: all, or the still stretches each about its own mean."""
        if self.kind != 'still' or not self.intervals:
            return y
        t = np.asarray(stamp_ns, dtype=np.int64)
        parts = [y[(t >= a) & (t < b)] for a, b in self.intervals]
        parts = [p - p.mean(axis=0) for p in parts if p.shape[0]]
        return np.concatenate(parts) if parts else y[:0]


def table_basis(bodies: Sequence[tuple[np.ndarray, np.ndarray]], has_truth: bool) -> TableBasis:
    """The basis of the table from the inputs (body stamps, body-frame rates per sensor): the
    stretches most sensors call still (core/stillness.py) unless there is a truth or the recording
    is static."""
    from virtual_gyro.core.stillness import majority, still_intervals
    if has_truth:
        return TableBasis('truth')
    iv = majority([still_intervals(t, y) for t, y in bodies if t.size])
    t0 = min(int(t[0]) for t, _ in bodies if t.size)
    t1 = max(int(t[-1]) for t, _ in bodies if t.size)
    frac = sum(b - a for a, b in iv) / max(t1 - t0, 1)
    if frac >= STATIC_FRACTION:
        return TableBasis('whole')
    return TableBasis('still', tuple(iv), frac)


def _cell(v: float | None, width: int) -> str:
    if v is None or not math.isfinite(v):
        return f'{"-":>{width}}'
    return f'{v:>{width}.4g}'


def table_text(rows: Sequence[SeriesStats], markdown: bool = False) -> str:
    """The before/after table: ADEV at 0.01..100 s, bias stability at 0.01 and 1 s, truth errors."""
    has_truth = any(r.rms_error is not None for r in rows)
    heads = (['series'] + [f'σ({t:g} s)' for t in ADEV_TAUS] + [f'BS({w:g} s)' for w in BIAS_WINDOWS]
             + (['RMS err', 'max err'] if has_truth else []))
    body = []
    for r in rows:
        vals = ([r.adev.get(t) for t in ADEV_TAUS] + [r.bias_stability.get(w) for w in BIAS_WINDOWS]
                + ([r.rms_error, r.max_error] if has_truth else []))
        body.append((r.name, vals))
    note = ('°/h, mean over the body axes x, y, z; σ(τ): overlapping Allan deviation; BS(w): the '
            'paper\'s bias stability, the std of the rate averaged over windows of w'
            + ('; all of the error against /truth/imu' if has_truth else ''))
    if markdown:
        lines = ['| ' + ' | '.join(heads) + ' |', '|' + '---|' * len(heads)]
        for name, vals in body:
            lines.append('| ' + ' | '.join([name] + [_cell(v, 1).strip() for v in vals]) + ' |')
        return '\n'.join(lines) + f'\n\n{note}\n'
    w0 = max(12, max(len(n) for n, _ in body) + 2)
    lines = [f'{heads[0]:<{w0}}' + ''.join(f'{h:>11}' for h in heads[1:])]
    lines.append('-' * len(lines[0]))
    for name, vals in body:
        lines.append(f'{name:<{w0}}' + ''.join(_cell(v, 11) for v in vals))
    lines.append(note)
    return '\n'.join(lines)


def improvement_line(rows: Sequence[SeriesStats], fused: SeriesStats) -> str:
    """'1-s bias stability: mean single X °/h -> fused Y °/h (gain G×; sqrt(N) = S)'."""
    single = [r.bias_stability.get(1.0, math.nan) for r in rows]
    single = [v for v in single if math.isfinite(v)]
    f = fused.bias_stability.get(1.0, math.nan)
    if not single or not math.isfinite(f) or f <= 0:
        return ''
    m = float(np.mean(single))
    return (f'1-s bias stability: mean single sensor {m:.4g} °/h -> {fused.name} {f:.4g} °/h '
            f'(gain {m / f:.3g}x; sqrt(N) = {math.sqrt(len(single)):.3g})')


def plot_fusion(path: str | Path, rows: Sequence[SeriesStats], fused: Sequence[SeriesStats],
                t_in: np.ndarray, y_in: np.ndarray, t_out: np.ndarray, y_out: np.ndarray,
                t_truth: np.ndarray | None = None, y_truth: np.ndarray | None = None,
                error: np.ndarray | None = None, err_in: np.ndarray | None = None) -> None:
    """Allan deviation of each input vs fused; rate time series (paper Figs. 6, 7, 9); error."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    deg_h = float(from_si(1.0, 'deg_per_h'))
    n_plots = 3 if error is not None else 2
    fig, axes = plt.subplots(n_plots, 1, figsize=(9, 3.4 * n_plots))
    ax = axes[0]
    for k, r in enumerate(rows):
        if r.tau is not None:
            ax.loglog(r.tau, r.adev_curve * deg_h, color='0.6', lw=0.8, label='inputs' if k == 0 else None)
    for r, c in zip(fused, ('C0', 'C3'), strict=False):
        if r.tau is not None:
            ax.loglog(r.tau, r.adev_curve * deg_h, color=c, lw=2, label=r.name)
    ax.set_xlabel('τ (s)')
    ax.set_ylabel('Allan deviation (°/h)')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend()
    ax.set_title('Allan deviation: inputs vs virtual gyro (mean over axes'
                 + (', of the error against the truth)' if error is not None else ')'))
    ax = axes[1]
    ax.plot(t_in, y_in[:, 2] * deg_h, color='0.6', lw=0.5, label='one input (z, body)')
    ax.plot(t_out, y_out[:, 2] * deg_h, color='C0', lw=0.8, label='fused (z)')
    if t_truth is not None:
        ax.plot(t_truth, y_truth[:, 2] * deg_h, color='k', lw=0.8, ls='--', label='truth (z)')
    ax.set_xlabel('t (s)')
    ax.set_ylabel('rate (°/h)')
    ax.legend(loc='upper right')
    ax.set_title('Rate: a single gyro vs the virtual gyro (paper Figs. 6, 7, 9)')
    if error is not None:
        ax = axes[2]
        if err_in is not None:
            ax.plot(t_in, err_in[:, 2] * deg_h, color='0.7', lw=0.4, label='one input - truth (z)')
        for a, lab in enumerate('xyz'):
            ax.plot(t_out, error[:, a] * deg_h, lw=0.5, label=f'fused - truth ({lab})')
        ax.set_xlabel('t (s)')
        ax.set_ylabel('error (°/h)')
        ax.legend(loc='upper right')
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format='png', dpi=90)
    plt.close(fig)


def fault_lines(health: EngineHealth) -> list[str]:
    """Report lines of the fault detector and the input screening (``FusionEngine.health_record()``).

    One line per sensor that had an exclusion, a 'suspect' state or rejected/dropped samples; one
    line if faults can be detected but not isolated (2 active sensors); the engine's warnings.
    """
    out = []
    f = health.filter
    for s in health.sensors:
        bits = []
        if s.exclusions:
            bits.append(f'excluded {s.exclusions}× (last: {s.fault_reason or "-"}), now {s.fault}')
        elif s.suspect:
            bits.append(f'suspect ({s.fault_reason}): a fault detected but not isolated')
        for n, what in ((s.rejected_samples, 'spike samples rejected'),
                        (s.saturated_samples, 'saturated samples'), (s.nonfinite, 'NaN/Inf samples'),
                        (s.bad_stamps, 'zero/negative stamps'), (s.duplicates, 'duplicate stamps'),
                        (s.out_of_order, 'out-of-order messages'), (s.restarts, 'time restarts'),
                        (s.dropped, 'samples dropped (late, duplicate, NaN, bad stamp)')):
            if n:
                bits.append(f'{n} {what}')
        if bits:
            out.append(f'sensor {s.name}: ' + '; '.join(bits))
    if f.fault_detection and not f.fault_isolation:
        out.append('fault isolation: only 2 active sensors, so a fault is detected but not isolated; both '
                   'are kept and the published covariance is inflated while they disagree'
                   + (f' (now: {f.unisolated_fault})' if f.unisolated_fault else ''))
    for w in f.warnings:
        out.append(f'warning: {w}')
    return out
