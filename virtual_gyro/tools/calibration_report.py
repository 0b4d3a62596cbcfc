"""``calibration_node``'s outputs besides the calibration YAML: the table printed to stdout, and one
Kalibr ``imu.yaml`` per sensor."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from virtual_gyro.atomic import write_text_atomic
from virtual_gyro.core.calibration import NoiseTerms
from virtual_gyro.core.units import from_si
from virtual_gyro.tools.calibrate import BS_WINDOWS_S, CalibrationRun

_COLS = (('noise_density', 'N [deg/sqrt(h)]', 'deg_per_sqrt_h'),
         ('bias_instability', 'B [deg/h]', 'deg_per_h'),
         ('random_walk', 'K [deg/h/sqrt(h)]', 'deg_per_h_per_sqrt_h'),
         ('rate_ramp', 'R [deg/h^2]', 'deg_per_h2'))


def _cell(t: NoiseTerms, term: str, unit: str, a: int) -> str:
    v = float(from_si(getattr(t, term)[a], unit))
    iv = from_si(t.interval_95[term][a], unit)
    if iv[1] <= 0:
        return '-'
    if t.upper_bound(term)[a]:   # not resolved: the best estimate and the 95 % bound
        return f'{v:.3g} [0, <{iv[1]:.3g}]'
    return f'{v:.3g} [{iv[0]:.3g}, {iv[1]:.3g}]'


def format_report(cr: CalibrationRun) -> str:
    """The per-sensor table in the paper's units, the array summary and the timing report."""
    lines = _sensor_tables(cr)
    lines += _array_summary(cr)
    lines += _gain_lines(cr)
    lines.append('')
    lines.append('timing (from header stamps)')
    for r in cr.sensors:
        lines.append('  ' + r.timing.summary())
    if cr.calibration.notes:
        lines.append('')
        lines.append('notes')
        lines.extend(f'  - {x}' for x in cr.calibration.notes)
    return '\n'.join(lines)


def _sensor_tables(cr: CalibrationRun) -> list[str]:
    """Per sensor, one line per gyro axis: N, B, K, R with their 95% intervals, bias stability."""
    lines = []
    w = 32
    head = 'axis ' + ''.join(f'{h:<{w}}' for _, h, _ in _COLS) + 'BS 0.01s [deg/h]  BS 1s [deg/h]'
    for r in cr.sensors:
        sc = r.calibration
        lines.append(f'{sc.name} ({sc.topic}), {sc.rate_hz:.3f} Hz, gyro; best estimates [95% intervals]; '
                     '"[0, <ub]" = not resolved')
        lines.append(head)
        for a, ax in enumerate('xyz'):
            cells = ''.join(f'{_cell(sc.gyro, term, unit, a):<{w}}' for term, _, unit in _COLS)
            bs = [float(from_si(r.bias_stability[win][a], 'deg_per_h')) for win in BS_WINDOWS_S]
            lines.append(f'{ax:<5}{cells}{bs[0]:<18.4g}{bs[1]:.4g}')
        lines.append('')
    return lines


def _array_summary(cr: CalibrationRun) -> list[str]:
    """Median [min, max] of each term over sensors and axes; correlations; mountings."""
    lines = []
    n = len(cr.sensors)
    lines.append(f'array summary ({n} sensors, median over sensors [min, max], all axes)')
    for term, h, unit in _COLS:
        vals = np.concatenate([from_si(getattr(r.calibration.gyro, term), unit) for r in cr.sensors])
        ub = np.concatenate([r.calibration.gyro.upper_bound(term) for r in cr.sensors])
        tag = f'  ({int(ub.sum())} of {ub.size} not resolved)' if ub.any() else ''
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
    return lines


def _gain_lines(cr: CalibrationRun) -> list[str]:
    """With motion, one line per sensor: the relative scale factors G_aa − 1 (%) and the
    misalignments G_ab (small angles, deg), each ± its 95% half-width, and κ (%, the misfit per
    rad/s of rate); else nothing."""
    if cr.gains is None:
        return []
    if not cr.gains.estimable:
        return [f'  gains: not estimated ({cr.gains.reason}): identity']
    lines = ['  gains relative to the array (mean body-frame gain = identity), +- 95% half-widths:']
    for r in cr.sensors:
        sc = r.calibration
        if sc.gain_interval_95 is None:
            continue
        g, half = sc.gain, (sc.gain_interval_95[..., 1] - sc.gain_interval_95[..., 0]) / 2
        sf = ' '.join(f'{ax} {(g[a, a] - 1) * 100:+.3f}+-{half[a, a] * 100:.3f}'
                      for a, ax in enumerate('xyz'))
        mis = ' '.join(f'{"xyz"[a]}{"xyz"[b]} {np.degrees(g[a, b]):+.3f}+-{np.degrees(half[a, b]):.3f}'
                       for a in range(3) for b in range(3) if a != b)
        kappa = '' if sc.gain_residual is None else \
            '; misfit per rate [%] ' + ' '.join(f'{k * 100:.2f}' for k in sc.gain_residual)
        lines.append(f'  gain {sc.name}: scale factor [%] {sf}; misalignment [deg] {mis}{kappa}')
    return lines


def write_kalibr(cr: CalibrationRun, directory: str | Path) -> list[Path]:
    """One Kalibr imu.yaml per sensor (the largest axis value, Kalibr's SI units; a term the data do
    not resolve at its 95 % bound, as a filter should take it; the gyro's tones as white noise,
    √(N² + Σ Ω₀²/(2·rate)), Kalibr having no term for them)."""
    d = Path(directory)
    out = []
    for r in cr.sensors:
        sc = r.calibration
        gyro, accel = sc.gyro.conservative(), sc.accel.conservative()
        doc = {
            'rostopic': sc.topic,
            'update_rate': float(round(sc.rate_hz, 6)),
            'accelerometer_noise_density': float(np.max(accel.noise_density)),
            'accelerometer_random_walk': float(np.max(accel.random_walk)),
            'gyroscope_noise_density': float(np.max(np.sqrt(gyro.noise_density**2
                                                            + gyro.tone_power() / sc.rate_hz))),
            'gyroscope_random_walk': float(np.max(gyro.random_walk)),
        }
        p = d / f'imu_{sc.name}.yaml'
        write_text_atomic(p, yaml.safe_dump(doc, sort_keys=False))
        out.append(p)
    return out
