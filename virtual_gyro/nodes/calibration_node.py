"""``calibration_node``: Allan-variance noise identification of an IMU array, bag -> YAML.

    calibration_node BAG [--topics T ...] [--output cal.yaml] [--plot allan.png]
                     [--kalibr-dir DIR] [--start S --end S] [--terms Q,N,B,K,R]

A command-line shell over :mod:`virtual_gyro.core.allan` (OADEV, the weighted IEEE Std 952
fit, Allan covariance), :mod:`virtual_gyro.core.timing` (rate, gaps, drops and jitter from header
stamps) and :mod:`virtual_gyro.core.mounting` (rotation and time offset relative to sensor 0).
The pipeline itself, :func:`calibrate`, takes :class:`ImuSeries` and returns the
:class:`Calibration` document, so it needs no bag.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from virtual_gyro.atomic import check_writable, write_text_atomic
from virtual_gyro.cli import run
from virtual_gyro.core import allan, allan_fit, ieee952, mounting, stillness, timing
from virtual_gyro.core.calibration import (
    TERMS,
    Calibration,
    NoiseTerms,
    SensorCalibration,
    check_correlation,
    save_calibration,
)
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.units import from_si
from virtual_gyro.errors import UserError

PROG = 'calibration_node'
#: at most this share of messages with NaN/Inf may be dropped (else the topic is skipped)
MAX_BAD_SAMPLES = 0.1
#: shortest usable recording (s) and sample count
MIN_DURATION_S = 2.0
MIN_SAMPLES = 200
BS_WINDOWS_S = (0.01, 1.0)
#: |ρ_white| above this, and significant, contradicts the paper's diagonal R
WHITE_RHO_NOTE = 0.05
#: a recording with motion: its noise analysis uses the still stretches if they hold this much
STILL_MIN_S = 30.0
#: Imu topics under this prefix are ground truth (``simulate``), not sensors
TRUTH_PREFIX = '/truth/'


@dataclass
class SensorResult:
    """Everything :func:`calibrate` found for one topic."""

    series: ImuSeries
    timing: timing.TimingReport
    gyro_fits: list[allan_fit.AllanFit]
    accel_fits: list[allan_fit.AllanFit]
    gyro_ac: allan.AllanCovariance
    bias_stability: dict[float, np.ndarray]
    mount: mounting.MountingEstimate
    calibration: SensorCalibration


@dataclass
class CalibrationRun:
    """The document plus what the table and the plot need."""

    calibration: Calibration
    sensors: list[SensorResult]
    rho_rw: np.ndarray          # (3, N, N) raw estimates (NaN: not estimable)
    rho_rw_sd: np.ndarray
    rho_white: np.ndarray
    rho_white_sd: np.ndarray
    warnings: list[str] = field(default_factory=list)


def _warn(msg: str, warnings: list[str], echo: bool) -> None:
    warnings.append(msg)
    if echo:
        print(f'{PROG}: warning: {msg}', file=sys.stderr)


def _clean(s: ImuSeries, warnings: list[str], echo: bool) -> ImuSeries | None:
    """Drop messages with non-finite gyro/accel; None when too many or too few remain."""
    if np.isfinite(s.gyro.sum() + s.accel.sum()):  # a NaN or Inf anywhere would propagate
        return s
    ok = np.isfinite(s.gyro).all(axis=1) & np.isfinite(s.accel).all(axis=1)
    bad = int((~ok).sum())
    if bad == 0:
        return s
    if bad > MAX_BAD_SAMPLES * len(s):
        _warn(f'{s.topic}: {bad} of {len(s)} messages have NaN/Inf samples; topic skipped', warnings, echo)
        return None
    _warn(f'{s.topic}: {bad} messages with NaN/Inf samples dropped', warnings, echo)
    return s.slice(ok)


def _noise_terms(fits: list[allan_fit.AllanFit], bias: np.ndarray) -> NoiseTerms:
    t = NoiseTerms(bias=np.asarray(bias, dtype=float))
    for k, name in enumerate(TERMS):
        setattr(t, name, np.array([f.value[k] for f in fits]))
        t.interval_95[name] = np.array([f.interval[k] for f in fits])
    return t


def calibrate(series: Sequence[ImuSeries], *, terms: str | Sequence[str] | None = None,
              source: dict | None = None, echo: bool = False,
              progress: Callable[[str], None] | None = None,
              _mounts: list[mounting.MountingEstimate] | None = None) -> CalibrationRun:
    """Identify every sensor's noise terms, the array's correlations and the mounting.

    A recording with motion gives the mounting; its noise terms, biases and correlations then
    come from its still stretches (:mod:`virtual_gyro.core.stillness`) when they hold at least
    ``STILL_MIN_S`` (the motion would otherwise enter them, and every sensor's common motion
    would look like correlated noise). Topics that cannot be used (too short, stamps out of
    order, mostly NaN) are skipped with a warning; :class:`UserError` when none is usable.
    """
    keys = ieee952.parse_terms(terms)
    warnings: list[str] = []
    usable = []
    for s in series:
        s2 = _clean(s, warnings, echo)
        if s2 is None:
            continue
        try:
            rep = timing.analyze_stamps(s2.stamp_ns, s2.topic)
        except UserError as exc:
            if len(series) == 1:
                raise
            _warn(f'{exc}; topic skipped', warnings, echo)
            continue
        n_grid = sum(b - a for a, b in rep.segments)
        if rep.duration_s < MIN_DURATION_S or n_grid < MIN_SAMPLES:
            msg = (f'{s.topic}: recording too short for the analysis ({rep.duration_s:.2f} s, '
                   f'{n_grid} samples; need {MIN_DURATION_S:g} s and {MIN_SAMPLES} samples)')
            if len(series) == 1:
                raise UserError(msg)
            _warn(msg + '; topic skipped', warnings, echo)
            continue
        if _mounts is None:      # (the still-stretch pass: the gaps between stretches are ours)
            for note in rep.notes:
                _warn(note, warnings, echo)
        usable.append((s2, rep))
    if not usable:
        if not warnings:
            raise UserError('no Imu messages to analyse')
        more = f' (and {len(warnings) - 1} more warnings)' if len(warnings) > 1 else ''
        raise UserError(f'no usable Imu topic: {warnings[0]}{more}')

    epoch = min(int(s.stamp_ns[0]) for s, _ in usable)
    n = len(usable)
    starts_all = [timing.segment_times(rep, epoch) for _, rep in usable]

    # mounting relative to sensor 0, from the raw stamps
    s0 = usable[0][0]
    t0 = (s0.stamp_ns - epoch) * 1e-9
    mounts = list(_mounts) if _mounts is not None else []
    ref_noise = mounting.noise_std(s0.gyro) if n > 1 else None
    for i, (s, _rep) in enumerate(usable if _mounts is None else ()):
        if progress:
            progress(f'mounting {s.topic}')
        if i == 0:
            mounts.append(mounting.MountingEstimate(
                estimable=True, rotation=np.array([1.0, 0, 0, 0]), time_offset_s=0.0, angle_sd_deg=0.0,
                time_offset_sd_s=0.0, n_samples=len(s), reason='reference sensor'))
            continue
        ti = (s.stamp_ns - epoch) * 1e-9
        mounts.append(mounting.estimate_mounting(t0, s0.gyro, ti, s.gyro, ref_noise=ref_noise))
    moving = any(m.estimable for m in mounts[1:])
    if n > 1 and not moving:
        _warn(f'{mounts[1].reason}; rotations set to identity and time offsets to 0', warnings, echo)
    if moving and _mounts is None:
        still = stillness.majority([stillness.still_intervals(s.stamp_ns, s.gyro) for s, _ in usable])
        still_s = sum(b - a for a, b in still) * 1e-9
        if still_s >= STILL_MIN_S:
            if progress:
                progress('still stretches')
            sub = calibrate([s.slice(stillness.in_intervals(s.stamp_ns, still)) for s, _ in usable],
                            terms=terms, source=source, echo=False, progress=progress, _mounts=mounts)
            return _with_full_record(sub, usable, warnings, still, still_s, echo)
        _warn(f'the recording has motion and only {still_s:.0f} s of still stretches (need '
              f'{STILL_MIN_S:g} s): the noise terms include the motion (use --start/--end to select '
              'a static stretch)', warnings, echo)

    # one shared grid (same clock, no mounting to undo): one pass gives every variance and the
    # gyro covariances; otherwise per sensor, then the body-frame gyros on sensor 0's grid
    r0 = usable[0][1]
    shared = n > 1 and not moving and all(
        abs(r.dt_s / r0.dt_s - 1) < 1e-9 and r.segments == r0.segments
        and abs(r.t0_ns - r0.t0_ns) < 0.01 * r0.dt_s * 1e9 for _, r in usable)
    shared = shared and all(len(s) == len(usable[0][0]) and np.array_equal(r.kept, r0.kept)
                            for s, r in usable)
    if shared:  # per sensor, gyro and accel blocks side by side: no copy unless gaps are filled
        segs_all = [list(zip(timing.uniform_segments(r0, s.gyro), timing.uniform_segments(r0, s.accel),
                             strict=True)) for s, _r in usable]
        # every gyro first (the covariance channels, a leading slice), then every accelerometer
        joint = [[segs_all[i][k][0] for i in range(n)] + [segs_all[i][k][1] for i in range(n)]
                 for k in range(len(r0.segments))]
        gyro_segs_all = [[g for g, _a in segs] for segs in segs_all]
    else:
        segs_all = [timing.uniform_segments(rep, np.hstack([s.gyro, s.accel])) for s, rep in usable]
        gyro_segs_all = [[x[:, :3] for x in segs] for segs in segs_all]
    if shared:
        if progress:
            progress('Allan variance (all sensors)')
        jac = allan.allan_covariance(joint, r0.dt_s, cross=range(3 * n))
        jfits = [allan_fit.fit_allan(jac, c, keys) for c in range(6 * n)]

    results = []
    for i, (s, rep) in enumerate(usable):
        segs = segs_all[i]
        if shared:
            cols = [3 * i, 3 * i + 1, 3 * i + 2, 3 * n + 3 * i, 3 * n + 3 * i + 1, 3 * n + 3 * i + 2]
            ac = allan.AllanCovariance(jac.tau, jac.m, jac.dt, jac.avar[:, cols], jac.count, jac.seg_n)
            fits = [jfits[c] for c in cols]
        else:
            if progress:
                progress(f'Allan variance {s.topic}')
            ac = allan.allan_covariance(segs, rep.dt_s)
            fits = [allan_fit.fit_allan(ac, c, keys) for c in range(6)]
        bs = {w: allan.bias_stability(gyro_segs_all[i], rep.dt_s, w) for w in BS_WINDOWS_S}
        g_bias = np.mean(s.gyro, axis=0)
        a_bias = np.mean(s.accel, axis=0)
        m = mounts[i]
        name = s.frame_id or s.topic.strip('/').replace('/', '_')
        sc = SensorCalibration(name=name, topic=s.topic, rate_hz=float(rep.rate_hz),
                               rotation=np.asarray(m.rotation, dtype=float),
                               time_offset_s=float(m.time_offset_s),
                               gyro=_noise_terms(fits[:3], g_bias), accel=_noise_terms(fits[3:], a_bias))
        results.append(SensorResult(series=s, timing=rep, gyro_fits=fits[:3], accel_fits=fits[3:],
                                    gyro_ac=allan.AllanCovariance(ac.tau, ac.m, ac.dt, ac.avar[:, :3],
                                                                  ac.count, ac.seg_n),
                                    bias_stability=bs, mount=m, calibration=sc))

    # cross-sensor: the gyros' Allan covariance, per axis
    rho_rw = np.full((3, n, n), np.nan)
    rho_rw_sd = np.full((3, n, n), np.nan)
    rho_wh = np.full((3, n, n), np.nan)
    rho_wh_sd = np.full((3, n, n), np.nan)
    for a in range(3):
        for m_ in (rho_rw, rho_wh):
            np.fill_diagonal(m_[a], 1.0)
        for m_ in (rho_rw_sd, rho_wh_sd):
            np.fill_diagonal(m_[a], 0.0)
    cac = None
    if shared:
        cac, cfits = jac, jfits
    elif n > 1:
        if progress:
            progress('Allan covariance')
        starts = [[t + r.mount.time_offset_s for t in st] for st, r in zip(starts_all, results, strict=True)]
        body = []
        for r, gsegs in zip(results, gyro_segs_all, strict=True):
            rot = mounting.quat_to_matrix(r.mount.rotation) if r.mount.estimable else np.eye(3)
            body.append([x @ rot.T for x in gsegs])
        grid = timing.common_grid(starts, body, [r.timing.dt_s for r in results])
        if not grid:
            _warn('the sensors share no common stretch of time: no cross-sensor correlation', warnings, echo)
        else:
            cac = allan.allan_covariance(grid, results[0].timing.dt_s, cross=True)
            cfits = [allan_fit.fit_allan(cac, c, keys) for c in range(3 * n)]
    if cac is not None:
        for a in range(3):
            for i in range(n):
                for j in range(i + 1, n):
                    ci, cj = 3 * i + a, 3 * j + a  # both layouts put the gyros first
                    cf = allan_fit.fit_cross(cac, ci, cj, cfits[ci], cfits[cj])
                    for mat, sd, k in ((rho_rw, rho_rw_sd, 3), (rho_wh, rho_wh_sd, 1)):
                        mat[a, i, j] = mat[a, j, i] = cf.rho[k]
                        sd[a, i, j] = sd[a, j, i] = cf.rho_sd[k]
    corr_rw = np.stack([allan_fit.nearest_correlation(np.clip(rho_rw[a], -1, 1)) for a in range(3)])
    corr_wh = np.stack([allan_fit.nearest_correlation(np.clip(rho_wh[a], -1, 1)) for a in range(3)])
    for a in range(3):
        check_correlation(corr_rw[a], f'correlation.gyro_random_walk.{"xyz"[a]}')
        check_correlation(corr_wh[a], f'correlation.gyro_white.{"xyz"[a]}')
    notes = []
    iu = np.triu_indices(n, 1)
    if n > 1:
        if np.isnan(rho_rw[:, iu[0], iu[1]]).any():
            notes.append('random-walk correlation not estimable for some pairs (K not resolved in both '
                         'sensors): set to 0 there')
        big_sd = np.nanmax(rho_rw_sd[:, iu[0], iu[1]]) if np.isfinite(rho_rw_sd[:, iu[0], iu[1]]).any() else 0
        if big_sd > 0.15:
            notes.append(f'random-walk correlations are uncertain (sd up to {big_sd:.2f}, see '
                         'correlation_sd): record longer for a usable estimate')
        wh = rho_wh[:, iu[0], iu[1]]
        whsd = rho_wh_sd[:, iu[0], iu[1]]
        sig = np.isfinite(wh) & (np.abs(wh) > WHITE_RHO_NOTE) & (np.abs(wh) > 3 * whsd)
        if sig.any():
            top = np.nanmax(np.abs(wh))
            notes.append(f'white noise is correlated between sensors (|rho| up to {top:.3f} '
                         f'in {int(sig.sum())} axis-pairs): the paper\'s diagonal R does not hold')
    if moving and _mounts is None:
        notes.append('recording has motion: correlations are of the body-frame rates on sensor 0\'s grid '
                     'and include the common motion, not only the sensor noise')
    for r in results:
        if r.timing.dt_s > min(BS_WINDOWS_S) * 1.5:
            notes.append(f'{r.series.topic}: sample period {r.timing.dt_s * 1e3:.1f} ms is longer than '
                         f'{min(BS_WINDOWS_S):g} s: that bias stability is of single samples')
    for k in ('Q', 'N', 'B', 'K', 'R'):
        if k not in keys:
            notes.append(f'term {k} not fitted (--terms {",".join(keys)}): reported as 0')

    # the document
    rep0 = results[0].timing
    src = dict(source or {})
    t_first = min(int(r.series.stamp_ns[0]) for r in results)
    t_last = max(int(r.series.stamp_ns[-1]) for r in results)
    src.setdefault('start_s', t_first * 1e-9)
    src.setdefault('end_s', t_last * 1e-9)
    src['duration_s'] = (t_last - t_first) * 1e-9
    extra = {
        'timing': {r.series.topic: r.timing.as_dict() for r in results},
        'mounting': {r.series.topic: {'estimated': bool(r.mount.estimable) and i > 0,
                                      'angle_sd_deg': _f(r.mount.angle_sd_deg),
                                      'samples': int(r.mount.n_samples), 'note': r.mount.reason}
                     for i, r in enumerate(results)},
        'bias_stability': {r.series.topic: {f'window_{w:g}s_deg_per_h': from_si(v, 'deg_per_h').tolist()
                                            for w, v in r.bias_stability.items()} for r in results},
        'correlation_sd': {
            'gyro_random_walk': {ax: np.nan_to_num(rho_rw_sd[a], nan=-1.0).tolist()
                                 for a, ax in enumerate('xyz')},
            'gyro_white': {ax: np.nan_to_num(rho_wh_sd[a], nan=-1.0).tolist() for a, ax in enumerate('xyz')},
            'note': 'standard deviation of each estimated rho; -1 = not estimable',
        },
        'correlation_estimate': {
            'gyro_random_walk': {ax: np.nan_to_num(rho_rw[a], nan=0.0).tolist()
                                 for a, ax in enumerate('xyz')},
            'gyro_white': {ax: np.nan_to_num(rho_wh[a], nan=0.0).tolist() for a, ax in enumerate('xyz')},
            'note': 'raw pairwise estimates before the nearest-correlation-matrix projection',
        },
        'fit': {'terms': list(keys), 'tau_grid_points': int(len(results[0].gyro_ac.tau)),
                'method': 'joint weighted least squares on the Allan variance (IEEE Std 952), '
                          'weights from EDF, 95% intervals; lower bound 0 = upper bound only'},
    }
    del rep0
    cal = Calibration(sensors=[r.calibration for r in results], gyro_random_walk_correlation=corr_rw,
                      gyro_white_correlation=corr_wh, source=src, notes=notes + warnings, extra=extra)
    return CalibrationRun(calibration=cal, sensors=results, rho_rw=rho_rw, rho_rw_sd=rho_rw_sd,
                          rho_white=rho_wh, rho_white_sd=rho_wh_sd, warnings=warnings)


def _with_full_record(sub: CalibrationRun, usable: list, warnings: list[str],
                      still: list[tuple[int, int]], still_s: float, echo: bool) -> CalibrationRun:
    """The still-stretch pass's result, described as of the whole recording: its timing, its
    time span, its warnings, and a note of where the noise came from."""
    note = (f'the recording has motion: noise terms, biases and correlations from its '
            f'{len(still)} still stretches ({still_s:.0f} s); mounting from the whole recording')
    _warn(note, warnings, echo)
    cal = sub.calibration
    reps = {s.topic: rep for s, rep in usable}
    full = {s.topic: s for s, _ in usable}
    for r in sub.sensors:
        r.timing = reps[r.series.topic]
        r.series = full[r.series.topic]
    cal.extra['timing'] = {t: rep.as_dict() for t, rep in reps.items()}
    cal.extra['still_stretches_s'] = [[a * 1e-9, b * 1e-9] for a, b in still]
    t_first = min(int(s.stamp_ns[0]) for s, _ in usable)
    t_last = max(int(s.stamp_ns[-1]) for s, _ in usable)
    cal.source.update(start_s=t_first * 1e-9, end_s=t_last * 1e-9, duration_s=(t_last - t_first) * 1e-9)
    cal.notes = [x for x in cal.notes if x not in sub.warnings] + warnings + sub.warnings
    sub.warnings[:0] = warnings
    return sub


def _f(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


# ---------------------------------------------------------------------------- report

_COLS = (('noise_density', 'N [deg/sqrt(h)]', 'deg_per_sqrt_h'),
         ('bias_instability', 'B [deg/h]', 'deg_per_h'),
         ('random_walk', 'K [deg/h/sqrt(h)]', 'deg_per_h_per_sqrt_h'),
         ('rate_ramp', 'R [deg/h^2]', 'deg_per_h2'))


def _cell(t: NoiseTerms, term: str, unit: str, a: int) -> str:
    v = float(from_si(getattr(t, term)[a], unit))
    iv = from_si(t.interval_95[term][a], unit)
    if iv[1] <= 0:
        return '-'
    if t.upper_bound(term)[a]:
        return f'< {v:.3g}'
    return f'{v:.3g} [{iv[0]:.3g}, {iv[1]:.3g}]'


def format_report(cr: CalibrationRun) -> str:
    """The per-sensor table in the paper's units, the array summary and the timing report."""
    lines = []
    w = 32
    head = 'axis ' + ''.join(f'{h:<{w}}' for _, h, _ in _COLS) + 'BS 0.01s [deg/h]  BS 1s [deg/h]'
    for r in cr.sensors:
        sc = r.calibration
        lines.append(f'{sc.name} ({sc.topic}), {sc.rate_hz:.3f} Hz, gyro; 95% intervals, "< x" = upper bound')
        lines.append(head)
        for a, ax in enumerate('xyz'):
            cells = ''.join(f'{_cell(sc.gyro, term, unit, a):<{w}}' for term, _, unit in _COLS)
            bs = [float(from_si(r.bias_stability[win][a], 'deg_per_h')) for win in BS_WINDOWS_S]
            lines.append(f'{ax:<5}{cells}{bs[0]:<18.4g}{bs[1]:.4g}')
        lines.append('')
    n = len(cr.sensors)
    lines.append(f'array summary ({n} sensors, median over sensors [min, max], all axes)')
    for term, h, unit in _COLS:
        vals = np.concatenate([from_si(getattr(r.calibration.gyro, term), unit) for r in cr.sensors])
        ub = np.concatenate([r.calibration.gyro.upper_bound(term) for r in cr.sensors])
        tag = f'  ({int(ub.sum())} of {ub.size} upper bounds)' if ub.any() else ''
        lines.append(f'  {h:<20} {np.median(vals):.4g} [{vals.min():.4g}, {vals.max():.4g}]{tag}')
    for win in BS_WINDOWS_S:
        vals = np.concatenate([from_si(r.bias_stability[win], 'deg_per_h') for r in cr.sensors])
        lines.append(f'  {"BS " + f"{win:g}" + " s [deg/h]":<20} {np.nanmedian(vals):.4g} '
                     f'[{np.nanmin(vals):.4g}, {np.nanmax(vals):.4g}]')
    if n > 1:
        iu = np.triu_indices(n, 1)
        for name, mat, sd in (('rho random walk', cr.rho_rw, cr.rho_rw_sd),
                              ('rho white', cr.rho_white, cr.rho_white_sd)):
            parts = []
            for a, ax in enumerate('xyz'):
                v = mat[a][iu]
                s = sd[a][iu]
                if np.isfinite(v).any():
                    parts.append(f'{ax}: mean {np.nanmean(v):+.3f} [{np.nanmin(v):+.3f}, '
                                 f'{np.nanmax(v):+.3f}] sd~{np.nanmedian(s):.3f}')
                else:
                    parts.append(f'{ax}: not estimable')
            lines.append(f'  {name:<20} ' + '; '.join(parts))
        for r in cr.sensors[1:]:
            m = r.mount
            if m.estimable:
                lines.append(f'  mounting {r.calibration.name}: q = {np.round(m.rotation, 4).tolist()} '
                             f'(+-{m.angle_sd_deg:.2f} deg), time offset {m.time_offset_s * 1e3:+.3f} ms')
            else:
                lines.append(f'  mounting {r.calibration.name}: not estimable ({m.reason})')
    lines.append('')
    lines.append('timing (from header stamps)')
    for r in cr.sensors:
        lines.append('  ' + r.timing.summary())
    if cr.calibration.notes:
        lines.append('')
        lines.append('notes')
        lines.extend(f'  - {x}' for x in cr.calibration.notes)
    return '\n'.join(lines)


def write_kalibr(cr: CalibrationRun, directory: str | Path) -> list[Path]:
    """One Kalibr imu.yaml per sensor (the largest axis value, Kalibr's SI units)."""
    d = Path(directory)
    out = []
    for r in cr.sensors:
        sc = r.calibration
        doc = {
            'rostopic': sc.topic,
            'update_rate': float(round(sc.rate_hz, 6)),
            'accelerometer_noise_density': float(np.max(sc.accel.noise_density)),
            'accelerometer_random_walk': float(np.max(sc.accel.random_walk)),
            'gyroscope_noise_density': float(np.max(sc.gyro.noise_density)),
            'gyroscope_random_walk': float(np.max(sc.gyro.random_walk)),
        }
        p = d / f'imu_{sc.name}.yaml'
        write_text_atomic(p, yaml.safe_dump(doc, sort_keys=False))
        out.append(p)
    return out


# ---------------------------------------------------------------------------- command line

def _writable(path: str | None, what: str) -> None:
    """Fail before the analysis when ``path`` cannot be written."""
    if path is None:
        return
    if what != 'directory' and Path(path).is_dir():
        raise UserError(f'{Path(path).absolute()}: is a directory, expected a file path for the {what}')
    check_writable(path, what, directory=what == 'directory')


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG, description='Allan-variance noise identification of an IMU array from a rosbag2 '
                               '(MCAP or SQLite3) into a calibration YAML.')
    ap.add_argument('bag', metavar='BAG', help='rosbag2 directory or file')
    ap.add_argument('--topics', nargs='+', metavar='T', help='Imu topics (default: every sensor_msgs/Imu)')
    ap.add_argument('--output', '-o', metavar='cal.yaml', help='calibration YAML to write (atomically)')
    ap.add_argument('--plot', metavar='allan.png', help='Allan deviation plot (PNG)')
    ap.add_argument('--kalibr-dir', metavar='DIR', help='write one Kalibr imu.yaml per sensor here')
    ap.add_argument('--start', type=float, metavar='S', help='skip the first S seconds (header stamps)')
    ap.add_argument('--end', type=float, metavar='S', help='stop S seconds after the first stamp')
    ap.add_argument('--terms', metavar='Q,N,B,K,R', help='restrict the model, e.g. N,K (Kalibr)')
    ap.add_argument('--progress', action='store_true', help='show progress bars even without a TTY')
    ap.add_argument('--quiet', action='store_true', help='do not print the table')
    return ap


def _import_plotting() -> None:
    from virtual_gyro.tools.allan_plot import preload

    preload()


def _single_threaded_blas() -> None:
    """Keep numpy's OpenBLAS to one thread: the analysis runs its own two threads, and idle
    OpenBLAS workers spin between the many small products (CPU burnt for nothing)."""
    import ctypes
    import glob

    for lib in glob.glob(os.path.join(os.path.dirname(np.__file__) + '.libs', '*openblas*')):
        try:
            dll = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ('scipy_openblas_set_num_threads64_', 'scipy_openblas_set_num_threads',
                     'openblas_set_num_threads64_', 'openblas_set_num_threads'):
            fn = getattr(dll, name, None)
            if fn is not None:
                fn(1)
                return


def _keep_freed_memory() -> None:
    """glibc malloc: serve the many few-MB numpy temporaries from the heap and keep freed memory
    (instead of a fresh mmap per temporary, each page faulted in again: ~20k faults, 0.2 s)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    mallopt(m_mmap_threshold, 32 << 20)  # glibc's maximum
    mallopt(m_trim_threshold, 1 << 30)


def main(argv: Sequence[str] | None = None) -> int:
    _single_threaded_blas()
    _keep_freed_memory()
    return run(_main, PROG, argv)


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    try:
        terms = ieee952.parse_terms(args.terms) if args.terms else None
    except ValueError as exc:
        raise UserError(f'--terms: {exc}') from None
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise UserError(f'--end {args.end:g} must be after --start {args.start:g}')
    _writable(args.output, 'calibration file')
    _writable(args.plot, 'plot')
    if args.kalibr_dir is not None:
        kd = Path(args.kalibr_dir).absolute()
        if kd.exists() and not kd.is_dir():
            raise UserError(f'{kd}: --kalibr-dir exists and is not a directory')
        _writable(str(kd) if kd.exists() else str(kd.parent), 'directory')
    if args.plot is not None and not args.plot.lower().endswith('.png'):
        raise UserError(f'{args.plot}: --plot must be a .png file')

    preload = None
    if args.plot is not None:  # import matplotlib while the bag is read (numpy releases the GIL)
        preload = threading.Thread(target=_import_plotting, daemon=True)
        preload.start()
    from virtual_gyro.io.bag import list_imu_topics, read_imu_bag

    counts = list_imu_topics(args.bag)
    total = sum(counts.values()) if args.topics is None else sum(counts.get(t, 0) for t in args.topics)
    show = args.progress or (sys.stderr.isatty() and total > 300_000)
    data = read_imu_bag(args.bag, args.topics, progress=show, fields=('stamp', 'gyro', 'accel'))
    series = list(data.values())
    if args.topics is None:
        truth = [s.topic for s in series if s.topic.startswith(TRUTH_PREFIX)]
        series = [s for s in series if not s.topic.startswith(TRUTH_PREFIX)]
        for t in truth:
            print(f'{PROG}: note: {t}: ground truth topic, not a sensor; skipped (name it in --topics '
                  'to analyse it)', file=sys.stderr)
        if not series:
            raise UserError(f'{args.bag}: the only Imu topics are ground truth ({", ".join(truth)})')
    empty = [s.topic for s in series if len(s) == 0]
    series = [s for s in series if len(s)]
    for t in empty:
        print(f'{PROG}: warning: {t}: no messages; topic skipped', file=sys.stderr)
    if not series:
        raise UserError(f'{args.bag}: the Imu topics hold no messages')
    first = min(int(s.stamp_ns[0]) for s in series)
    if args.start is not None or args.end is not None:
        lo = first + int(round((args.start or 0.0) * 1e9))
        hi = first + int(round(args.end * 1e9)) if args.end is not None else None
        cut = []
        for s in series:
            keep = s.stamp_ns >= lo
            if hi is not None:
                keep &= s.stamp_ns < hi
            if keep.any():
                cut.append(s.slice(keep))
            else:
                print(f'{PROG}: warning: {s.topic}: no messages between --start and --end; topic skipped',
                      file=sys.stderr)
        series = cut
        if not series:
            raise UserError(f'{args.bag}: no messages between --start and --end')
    bar = None
    if show:
        from tqdm import tqdm
        bar = tqdm(total=2 * len(series) + 1, desc='calibration', file=sys.stderr, leave=False)

    def step(label: str) -> None:
        if bar is not None:
            bar.set_postfix_str(label, refresh=False)
            bar.update(1)

    source = {'bag': str(Path(args.bag).absolute())}
    if args.start is not None:
        source['start_offset_s'] = float(args.start)
    if args.end is not None:
        source['end_offset_s'] = float(args.end)
    cr = calibrate(series, terms=terms, source=source, echo=True, progress=step if bar else None)
    if bar is not None:
        bar.update(bar.total - bar.n)  # the shared-grid path takes fewer steps
        bar.close()
    try:
        if args.output:
            save_calibration(cr.calibration, args.output)
        if args.kalibr_dir:
            Path(args.kalibr_dir).mkdir(parents=False, exist_ok=True)
            write_kalibr(cr, args.kalibr_dir)
        if args.plot:
            if preload is not None:
                preload.join()
            from virtual_gyro.tools.allan_plot import plot_allan
            plot_allan(cr, args.plot)
    except OSError as exc:
        raise UserError(f'{exc.filename or args.output}: cannot write ({exc.strerror})') from None
    if not args.quiet:
        print(format_report(cr))
        if args.output:
            print(f'\nwrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
