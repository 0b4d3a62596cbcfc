"""The calibration pipeline behind ``calibration_node``: Imu series -> :class:`Calibration`.

Named steps of :func:`calibrate`: the usable topics (:mod:`virtual_gyro.core.timing`), the
mounting relative to sensor 0 (:mod:`virtual_gyro.core.mounting`), the still stretches of a
recording with motion (:mod:`virtual_gyro.core.stillness`), every channel's overlapping Allan
variance and weighted IEEE Std 952 fit (:mod:`virtual_gyro.core.allan`,
:mod:`virtual_gyro.core.allan_fit`), the cross-sensor correlations from the gyros' Allan
covariance, the notes, and the document. It reads no bag: the command line is
:mod:`virtual_gyro.tools.calibration_cli`.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from virtual_gyro.core import allan, array_mean, mounting, stillness, timing
from virtual_gyro.core.allan_fit import (
    AllanFit,
    AxisCorrelations,
    axis_correlations,
    fit_allan,
    nearest_correlation,
)
from virtual_gyro.core.array_mean import ArrayMean
from virtual_gyro.core.calibration import (
    TERMS,
    Calibration,
    NoiseTerms,
    SensorCalibration,
    check_correlation,
)
from virtual_gyro.core.curve_match import CURVE_TOL, CurveMatch, match_curve, t_max_of
from virtual_gyro.core.ieee952 import TERM_KEYS, parse_terms
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.tones import Tone, channel_tones
from virtual_gyro.core.units import from_si
from virtual_gyro.errors import UserError
from virtual_gyro.tools.calibration_gains import GainStep, fit_array_gains

#: the executable's name, the prefix of the warnings echoed to stderr
PROG = 'calibration_node'
#: at most this share of messages with NaN/Inf may be dropped (else the topic is skipped)
MAX_BAD_SAMPLES = 0.1
#: shortest usable recording (s) and sample count
MIN_DURATION_S = 2.0
MIN_SAMPLES = 200
BS_WINDOWS_S = (0.01, 1.0)
#: |ρ_white| above this, and significant, contradicts the paper's diagonal R
WHITE_RHO_NOTE = 0.05
#: terms the array-level fit leaves to each sensor: the rate ramp is a trend, not a shared intensity
PER_SENSOR_TERMS = ('rate_ramp',)
#: a fit's relative model error (AllanFit.model_error) above this gets a note
MODEL_ERROR_NOTE = 0.1
#: a recording with motion: its noise analysis uses the still stretches if they hold this much
STILL_MIN_S = 30.0


@dataclass
class SensorResult:
    """Everything :func:`calibrate` found for one topic."""

    series: ImuSeries
    timing: timing.TimingReport
    gyro_fits: list[AllanFit]
    accel_fits: list[AllanFit]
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
    gains: GainStep | None = None      # the relative gains (a recording with motion), else None
    #: per topic, 'gyro' and 'accel': each axis's match of its values to the measured curve
    curve: dict[str, dict[str, list[CurveMatch]]] = field(default_factory=dict)


class Topic(NamedTuple):
    """A usable topic: its finite samples and the timing of their stamps."""

    series: ImuSeries
    timing: timing.TimingReport


class SensorAllan(NamedTuple):
    """One sensor's Allan variance: 6 channels (gyro x y z, accel x y z), their fits, and the
    gyro's uniform segments."""

    ac: allan.AllanCovariance
    fits: list[AllanFit]
    gyro_segs: list[np.ndarray]


class Cross(NamedTuple):
    """The Allan covariance whose channel ``3·i + a`` is gyro i's axis a, and every channel's fit."""

    ac: allan.AllanCovariance
    fits: list[AllanFit]


def warn(msg: str, warnings: list[str], echo: bool) -> None:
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
        warn(f'{s.topic}: {bad} of {len(s)} messages have NaN/Inf samples; topic skipped', warnings, echo)
        return None
    warn(f'{s.topic}: {bad} messages with NaN/Inf samples dropped', warnings, echo)
    return s.slice(ok)


def _noise_terms(fits: list[AllanFit], bias: np.ndarray) -> NoiseTerms:
    t = NoiseTerms(bias=np.asarray(bias, dtype=float), tones=[list(f.tones) for f in fits])
    for k, name in enumerate(TERMS):
        setattr(t, name, np.array([f.value[k] for f in fits]))
        t.interval_95[name] = np.array([f.interval[k] for f in fits])
        t.resolved[name] = np.array([bool(f.supported[k]) for f in fits])
    return t


def calibrate(series: Sequence[ImuSeries], *, terms: str | Sequence[str] | None = None,
              source: dict | None = None, echo: bool = False,
              progress: Callable[[str], None] | None = None,
              _mounts: list[mounting.MountingEstimate] | None = None,
              _gains: GainStep | None = None) -> CalibrationRun:
    """Identify every sensor's noise terms, the array's correlations, the mounting and, with
    motion, each gyro's gain relative to the array (:mod:`virtual_gyro.tools.calibration_gains`).

    A recording with motion gives the mounting; its noise terms, biases and correlations then
    come from its still stretches (:mod:`virtual_gyro.core.stillness`) when they hold at least
    ``STILL_MIN_S`` (the motion would otherwise enter them, and every sensor's common motion
    would look like correlated noise). Topics that cannot be used (too short, stamps out of
    order, mostly NaN) are skipped with a warning; :class:`UserError` when none is usable.
    """
    keys = parse_terms(terms)
    warnings: list[str] = []
    # (the still-stretch pass, given the mounting: the gaps between stretches are ours)
    usable = _usable_topics(series, warnings, echo, gap_notes=_mounts is None)
    epoch = min(int(u.series.stamp_ns[0]) for u in usable)
    n = len(usable)
    mounts = list(_mounts) if _mounts is not None else mountings(usable, epoch, progress)
    moving = any(m.estimable for m in mounts[1:])
    if n > 1 and not moving:
        warn(f'{mounts[1].reason}; rotations set to identity and time offsets to 0', warnings, echo)
    gains = _gains
    if moving and _mounts is None:
        gains = _gain_step(usable, mounts, epoch, warnings, echo, progress)
        sub = _from_still_stretches(usable, mounts, terms, source, warnings, echo, progress, gains)
        if sub is not None:
            return sub

    shared = shares_grid(usable, moving)
    if shared:
        per_sensor, cross = _allan_shared(usable, keys, progress)
    else:
        per_sensor, cross = _allan_each(usable, keys, progress), None
    results = [_sensor_result(u, per_sensor[i], mounts[i]) for i, u in enumerate(usable)]
    if gains is not None:
        _set_gains(results, gains)
    if cross is None and n > 1:
        cross = _body_frame_covariance(results, per_sensor, epoch, keys, warnings, echo, progress)
    run = assemble_run(results, cross, keys, source, warnings, motion=moving and _mounts is None,
                       gains=gains)
    r0 = usable[0].timing
    if shared and _mounts is None and len(r0.segments) == 1:   # one static record on one clock
        segs = [timing.uniform_segments(r0, u.series.gyro)[0] for u in usable]
        record_array_mean(run, array_mean.measure(segs, r0.dt_s, BS_WINDOWS_S, cross.ac))
    return run


def record_array_mean(run: CalibrationRun, am: ArrayMean) -> None:
    """The static record's array mean (:mod:`virtual_gyro.core.array_mean`) into the document:
    the drift ``fuse_bag predict`` takes for this array over this record."""
    run.calibration.extra[array_mean.KEY] = am.as_dict()


def assemble_run(results: list[SensorResult], cross: Cross | None, keys: tuple[str, ...],
                 source: dict | None, warnings: list[str], *, motion: bool,
                 gains: GainStep | None = None) -> CalibrationRun:
    """The document from every sensor's result and the array's Allan covariance: the array-level
    joint fit of the terms a sensor does not resolve alone, correlations (raw and projected), notes,
    source and extra sections."""
    array_fit = array_level(results, keys)
    curve = match_curves(results)
    rho = axis_correlations(cross.ac if cross else None, cross.fits if cross else [], len(results))
    corr_rw, corr_wh = _projected(rho)
    notes = _notes(rho, results, keys, motion=motion) + _curve_notes(results, curve)
    cal = Calibration(sensors=[r.calibration for r in results], gyro_random_walk_correlation=corr_rw,
                      gyro_white_correlation=corr_wh, source=_source(results, source),
                      notes=notes + warnings, extra=_extra(results, rho, keys))
    if array_fit:
        cal.extra['array_fit'] = array_fit
    cal.extra['fit']['curve_miss'] = {topic: {kind: [float(m.miss) for m in ms] for kind, ms in per.items()}
                                      for topic, per in curve.items()}
    if gains is not None:
        cal.extra['gain_fit'] = gains.extra()
    return CalibrationRun(calibration=cal, sensors=results, rho_rw=rho.random_walk,
                          rho_rw_sd=rho.random_walk_sd, rho_white=rho.white, rho_white_sd=rho.white_sd,
                          warnings=warnings, gains=gains, curve=curve)


# ---------------------------------------------------------------------------- the steps

def _usable_topics(series: Sequence[ImuSeries], warnings: list[str], echo: bool, *,
                   gap_notes: bool) -> list[Topic]:
    """The topics with finite samples, monotonic stamps and enough of them; a topic that fails
    is skipped with a warning (raised when it is the only one); :class:`UserError` when none is
    left. ``gap_notes``: echo the timing report's notes (gaps, drops) as warnings."""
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
            warn(f'{exc}; topic skipped', warnings, echo)
            continue
        n_grid = sum(b - a for a, b in rep.segments)
        if rep.duration_s < MIN_DURATION_S or n_grid < MIN_SAMPLES:
            msg = (f'{s.topic}: recording too short for the analysis ({rep.duration_s:.2f} s, '
                   f'{n_grid} samples; need {MIN_DURATION_S:g} s and {MIN_SAMPLES} samples)')
            if len(series) == 1:
                raise UserError(msg)
            warn(msg + '; topic skipped', warnings, echo)
            continue
        if gap_notes:
            for note in rep.notes:
                warn(note, warnings, echo)
        usable.append(Topic(s2, rep))
    if not usable:
        if not warnings:
            raise UserError('no Imu messages to analyse')
        more = f' (and {len(warnings) - 1} more warnings)' if len(warnings) > 1 else ''
        raise UserError(f'no usable Imu topic: {warnings[0]}{more}')
    return usable


def mountings(usable: list[Topic], epoch: int,
               progress: Callable[[str], None] | None) -> list[mounting.MountingEstimate]:
    """Each sensor's rotation and time offset relative to sensor 0, from the raw stamps."""
    s0 = usable[0].series
    t0 = (s0.stamp_ns - epoch) * 1e-9
    ref_noise = mounting.noise_std(s0.gyro) if len(usable) > 1 else None
    mounts = []
    for i, (s, _rep) in enumerate(usable):
        if progress:
            progress(f'mounting {s.topic}')
        if i == 0:
            mounts.append(mounting.MountingEstimate(
                estimable=True, rotation=np.array([1.0, 0, 0, 0]), time_offset_s=0.0, angle_sd_deg=0.0,
                time_offset_sd_s=0.0, n_samples=len(s), reason='reference sensor'))
            continue
        ti = (s.stamp_ns - epoch) * 1e-9
        mounts.append(mounting.estimate_mounting(t0, s0.gyro, ti, s.gyro, ref_noise=ref_noise))
    return mounts


def _gain_step(usable: list[Topic], mounts: list[mounting.MountingEstimate], epoch: int,
               warnings: list[str], echo: bool, progress: Callable[[str], None] | None) -> GainStep:
    """The gains relative to the array from the whole recording; a warning when not estimable."""
    if progress:
        progress('relative gains')
    step = fit_array_gains([u.series for u in usable], [u.timing for u in usable], mounts, epoch)
    if not step.estimable:
        warn(f'gains not estimated ({step.reason}): set to identity', warnings, echo)
    return step


def _set_gains(results: list[SensorResult], gains: GainStep) -> None:
    """Each sensor's gain, its 95 % interval and its misfit per rad/s κ, when estimable (else the
    identity stays)."""
    fitted = gains.per_sensor()
    for r in results:
        if r.series.topic in fitted:
            sg = fitted[r.series.topic]
            r.calibration.gain = np.array(sg.gain, dtype=float)
            r.calibration.gain_interval_95 = np.array(sg.interval_95, dtype=float)
            r.calibration.gain_residual = np.array(sg.residual, dtype=float)


def _from_still_stretches(usable: list[Topic], mounts: list[mounting.MountingEstimate],
                          terms: str | Sequence[str] | None, source: dict | None, warnings: list[str],
                          echo: bool, progress: Callable[[str], None] | None,
                          gains: GainStep) -> CalibrationRun | None:
    """A recording with motion: the analysis of the times most sensors call still, when they
    hold at least ``STILL_MIN_S`` (None, with a warning, when they do not)."""
    still = stillness.majority([stillness.still_intervals(s.stamp_ns, s.gyro) for s, _ in usable])
    still_s = sum(b - a for a, b in still) * 1e-9
    if still_s < STILL_MIN_S:
        warn(f'the recording has motion and only {still_s:.0f} s of still stretches (need '
              f'{STILL_MIN_S:g} s): the noise terms include the motion (use --start/--end to select '
              'a static stretch)', warnings, echo)
        return None
    if progress:
        progress('still stretches')
    sub = calibrate([s.slice(stillness.in_intervals(s.stamp_ns, still)) for s, _ in usable],
                    terms=terms, source=source, echo=False, progress=progress, _mounts=mounts,
                    _gains=gains)
    return _with_full_record(sub, usable, warnings, still, still_s, echo)


def _with_full_record(sub: CalibrationRun, usable: list[Topic], warnings: list[str],
                      still: list[tuple[int, int]], still_s: float, echo: bool) -> CalibrationRun:
    """The still-stretch pass's result, described as of the whole recording: its timing, its
    time span, its warnings, and a note of where the noise came from."""
    note = (f'the recording has motion: noise terms, biases and correlations from its '
            f'{len(still)} still stretches ({still_s:.0f} s); mounting from the whole recording')
    warn(note, warnings, echo)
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


def shares_grid(usable: list[Topic], moving: bool) -> bool:
    """Several sensors on one grid (same clock, same stamps, no mounting to undo)."""
    r0 = usable[0].timing
    shared = len(usable) > 1 and not moving and all(
        abs(r.dt_s / r0.dt_s - 1) < 1e-9 and r.segments == r0.segments
        and abs(r.t0_ns - r0.t0_ns) < 0.01 * r0.dt_s * 1e9 for _, r in usable)
    return shared and all(len(s) == len(usable[0].series) and np.array_equal(r.kept, r0.kept)
                          for s, r in usable)


def _allan_shared(usable: list[Topic], keys: tuple[str, ...],
                  progress: Callable[[str], None] | None) -> tuple[list[SensorAllan], Cross]:
    """One pass over the shared grid: every channel's variance and the gyros' covariances."""
    n = len(usable)
    r0 = usable[0].timing
    # per sensor, gyro and accel blocks side by side: no copy unless gaps are filled
    segs_all = [list(zip(timing.uniform_segments(r0, s.gyro), timing.uniform_segments(r0, s.accel),
                         strict=True)) for s, _r in usable]
    # every gyro first (the covariance channels, a leading slice), then every accelerometer
    joint = [[segs_all[i][k][0] for i in range(n)] + [segs_all[i][k][1] for i in range(n)]
             for k in range(len(r0.segments))]
    if progress:
        progress('Allan variance (all sensors)')
    jac = allan.allan_covariance(joint, r0.dt_s, cross=range(3 * n))
    tones = channel_tones([np.hstack(seg[:n]) for seg in joint], r0.dt_s)
    jfits = fit_channels(jac, keys, tones)
    return split_joint(jac, jfits, [[g for g, _a in segs] for segs in segs_all]), Cross(jac, jfits)


def fit_channels(ac: allan.AllanCovariance, keys: tuple[str, ...],
                 tones: Sequence[Sequence[Tone]]) -> list[AllanFit]:
    """Every channel's fit, the first ``len(tones)`` (the gyros) with their tones."""
    return [fit_allan(ac, c, keys, tones=tones[c] if c < len(tones) else ())
            for c in range(ac.avar.shape[1])]


def split_joint(jac: allan.AllanCovariance, jfits: list[AllanFit],
                gyro_segs: list[list[np.ndarray]]) -> list[SensorAllan]:
    """Each sensor's 6 channels of the joint estimate (every gyro first, then every accelerometer)."""
    n = len(gyro_segs)
    per_sensor = []
    for i, segs in enumerate(gyro_segs):
        cols = [3 * i, 3 * i + 1, 3 * i + 2, 3 * n + 3 * i, 3 * n + 3 * i + 1, 3 * n + 3 * i + 2]
        ac = allan.AllanCovariance(jac.tau, jac.m, jac.dt, jac.avar[:, cols], jac.count, jac.seg_n)
        per_sensor.append(SensorAllan(ac, [jfits[c] for c in cols], segs))
    return per_sensor


def _allan_each(usable: list[Topic], keys: tuple[str, ...],
                progress: Callable[[str], None] | None) -> list[SensorAllan]:
    """Each sensor's variance on its own grid."""
    segs_all = [timing.uniform_segments(rep, np.hstack([s.gyro, s.accel])) for s, rep in usable]
    per_sensor = []
    for (s, rep), segs in zip(usable, segs_all, strict=True):
        if progress:
            progress(f'Allan variance {s.topic}')
        ac = allan.allan_covariance(segs, rep.dt_s)
        fits = fit_channels(ac, keys, channel_tones([x[:, :3] for x in segs], rep.dt_s))
        per_sensor.append(SensorAllan(ac, fits, [x[:, :3] for x in segs]))
    return per_sensor


def _sensor_result(u: Topic, sa: SensorAllan, m: mounting.MountingEstimate) -> SensorResult:
    """The sensor's noise terms, biases, bias stability and mounting."""
    s, rep = u
    bs = {w: allan.bias_stability(sa.gyro_segs, rep.dt_s, w) for w in BS_WINDOWS_S}
    return sensor_result(s, rep, sa, m, SampleMeans(np.mean(s.gyro, axis=0), np.mean(s.accel, axis=0)), bs)


class SampleMeans(NamedTuple):
    """A sensor's mean gyro (rad/s) and accelerometer (m/s²) sample: its biases."""

    gyro: np.ndarray
    accel: np.ndarray


def sensor_result(s: ImuSeries, rep: timing.TimingReport, sa: SensorAllan, m: mounting.MountingEstimate,
                  means: SampleMeans, bs: dict[float, np.ndarray]) -> SensorResult:
    """One sensor's result from its Allan variance (6 channels), biases and bias stability."""
    ac, fits = sa.ac, sa.fits
    name = s.frame_id or s.topic.strip('/').replace('/', '_')
    sc = SensorCalibration(name=name, topic=s.topic, rate_hz=float(rep.rate_hz),
                           rotation=np.asarray(m.rotation, dtype=float),
                           time_offset_s=float(m.time_offset_s),
                           gyro=_noise_terms(fits[:3], means.gyro), accel=_noise_terms(fits[3:], means.accel))
    return SensorResult(series=s, timing=rep, gyro_fits=fits[:3], accel_fits=fits[3:],
                        gyro_ac=allan.AllanCovariance(ac.tau, ac.m, ac.dt, ac.avar[:, :3],
                                                      ac.count, ac.seg_n),
                        bias_stability=bs, mount=m, calibration=sc)


def array_level(results: list[SensorResult], keys: tuple[str, ...]) -> dict:
    """The array-level joint fit: per axis, the IEEE Std 952 fit of the sensors' mean Allan
    variance (their EDF add up, as for identical, independent sensors). Where a sensor's own fit
    does not resolve a noise term, the array's does, and the array's value lies in the sensor's own
    95 % interval, the sensor's value becomes the array's best estimate (its interval and
    ``resolved`` stay its own: the filter's bound is unchanged). The noise intensities Q, N, B, K
    are what identical sensors share; the rate ramp R is a deterministic trend of each sensor's own
    (its slope), so it stays per sensor. Empty for one sensor or unequal τ grids."""
    ac0 = results[0].gyro_ac
    if len(results) < 2 or any(not np.array_equal(r.gyro_ac.tau, ac0.tau) for r in results):
        return {}
    seg_n = tuple(n for r in results for n in r.gyro_ac.seg_n)
    out: dict[str, dict[str, list]] = {}
    for a in range(3):
        mean = np.mean([r.gyro_ac.avar[:, a] for r in results], axis=0)
        pooled = allan.AllanCovariance(ac0.tau, ac0.m, ac0.dt, mean[:, None], ac0.count, seg_n)
        # the mean of the sensors' tone curves: each tone at amplitude Ω₀/√n
        tones = [Tone(t.frequency_hz, t.amplitude / math.sqrt(len(results)))
                 for r in results for t in r.gyro_fits[a].tones]
        fit = fit_allan(pooled, 0, keys, tones=tones)
        for k, term in enumerate(TERMS):
            if not fit.supported[k] or term in PER_SENSOR_TERMS:
                continue
            took = []
            for r in results:
                g = r.calibration.gyro
                lo, hi = g.interval_95[term][a]
                if g.upper_bound(term)[a] and lo <= fit.value[k] <= hi:
                    getattr(g, term)[a] = fit.value[k]
                    took.append(r.series.topic)
            if took:
                rec = out.setdefault(term, {'value': [None] * 3, 'interval_95': [None] * 3,
                                            'sensors': [[], [], []]})
                rec['value'][a] = float(fit.value[k])
                rec['interval_95'][a] = [float(v) for v in fit.interval[k]]
                rec['sensors'][a] = took
    return out


def match_curves(results: list[SensorResult]) -> dict[str, dict[str, list[CurveMatch]]]:
    """Every channel's written values moved, within their 95 % intervals, until their curve
    follows the measured Allan deviation (:func:`virtual_gyro.core.curve_match.match_curve`), after
    the array-level fit; per topic, the gyro's and the accelerometer's matches."""
    out: dict[str, dict[str, list[CurveMatch]]] = {}
    for r in results:
        t_max = t_max_of(r.gyro_fits[0], r.gyro_ac.seg_n)
        per = out.setdefault(r.series.topic, {})
        for kind, terms, fits in (('gyro', r.calibration.gyro, r.gyro_fits),
                                  ('accel', r.calibration.accel, r.accel_fits)):
            per[kind] = []
            for a, fit in enumerate(fits):
                m = match_curve(fit, np.array([getattr(terms, t)[a] for t in TERMS]), t_max)
                for k, t in enumerate(TERMS):
                    getattr(terms, t)[a] = m.value[k]
                per[kind].append(m)
    return out


def _curve_notes(results: list[SensorResult], curve: dict[str, dict[str, list[CurveMatch]]]) -> list[str]:
    """A note for each gyro whose measured Allan deviation no five-term curve follows to CURVE_TOL."""
    notes = []
    for r in results:
        ms = curve[r.series.topic]['gyro']
        bad = [f'{ax} {m.floor:.0%}' for ax, m in zip('xyz', ms, strict=True) if m.floor > CURVE_TOL]
        if bad:
            notes.append(f'{r.series.topic}: no IEEE Std 952 curve within the 95 % intervals follows the '
                         f'measured gyro Allan deviation to {CURVE_TOL:.0%} at tau <= T/10 (least miss: '
                         f'{", ".join(bad)}): the values follow it that closely')
    return notes


def _body_frame_covariance(results: list[SensorResult], per_sensor: list[SensorAllan], epoch: int,
                           keys: tuple[str, ...], warnings: list[str], echo: bool,
                           progress: Callable[[str], None] | None) -> Cross | None:
    """The gyros' Allan covariance on sensor 0's grid: body-frame rates (the mounting undone),
    over the stretches of time every sensor covers (None, with a warning, when there is none)."""
    if progress:
        progress('Allan covariance')
    starts = [[t + r.mount.time_offset_s for t in timing.segment_times(r.timing, epoch)] for r in results]
    body = []
    for r, sa in zip(results, per_sensor, strict=True):
        rot = mounting.quat_to_matrix(r.mount.rotation) if r.mount.estimable else np.eye(3)
        body.append([x @ rot.T for x in sa.gyro_segs])
    grid = timing.common_grid(starts, body, [r.timing.dt_s for r in results])
    if not grid:
        warn('the sensors share no common stretch of time: no cross-sensor correlation', warnings, echo)
        return None
    cac = allan.allan_covariance(grid, results[0].timing.dt_s, cross=True)
    return Cross(cac, [fit_allan(cac, c, keys) for c in range(3 * len(results))])


def _projected(rho: AxisCorrelations) -> tuple[np.ndarray, np.ndarray]:
    """The nearest valid correlation matrices (per axis) of the random-walk and white estimates."""
    corr_rw = np.stack([nearest_correlation(np.clip(rho.random_walk[a], -1, 1)) for a in range(3)])
    corr_wh = np.stack([nearest_correlation(np.clip(rho.white[a], -1, 1)) for a in range(3)])
    for a in range(3):
        check_correlation(corr_rw[a], f'correlation.gyro_random_walk.{"xyz"[a]}')
        check_correlation(corr_wh[a], f'correlation.gyro_white.{"xyz"[a]}')
    return corr_rw, corr_wh


def _notes(rho: AxisCorrelations, results: list[SensorResult], keys: tuple[str, ...], *,
           motion: bool) -> list[str]:
    """What the reader of the document should know: correlations not estimable or uncertain,
    correlated white noise, motion, long sample periods, terms left out."""
    notes = []
    n = len(results)
    iu = np.triu_indices(n, 1)
    if n > 1:
        if np.isnan(rho.random_walk[:, iu[0], iu[1]]).any():
            notes.append('random-walk correlation not estimable for some pairs (K not resolved in both '
                         'sensors): set to 0 there')
        rw_sd = rho.random_walk_sd[:, iu[0], iu[1]]
        big_sd = np.nanmax(rw_sd) if np.isfinite(rw_sd).any() else 0
        if big_sd > 0.15:
            notes.append(f'random-walk correlations are uncertain (sd up to {big_sd:.2f}, see '
                         'correlation_sd): record longer for a usable estimate')
        wh = rho.white[:, iu[0], iu[1]]
        whsd = rho.white_sd[:, iu[0], iu[1]]
        sig = np.isfinite(wh) & (np.abs(wh) > WHITE_RHO_NOTE) & (np.abs(wh) > 3 * whsd)
        if sig.any():
            top = np.nanmax(np.abs(wh))
            notes.append(f'white noise is correlated between sensors (|rho| up to {top:.3f} '
                         f'in {int(sig.sum())} axis-pairs): the paper\'s diagonal R does not hold')
    if motion:
        notes.append('recording has motion: correlations are of the body-frame rates on sensor 0\'s grid '
                     'and include the common motion, not only the sensor noise')
    for r in results:
        if r.timing.dt_s > min(BS_WINDOWS_S) * 1.5:
            notes.append(f'{r.series.topic}: sample period {r.timing.dt_s * 1e3:.1f} ms is longer than '
                         f'{min(BS_WINDOWS_S):g} s: that bias stability is of single samples')
    for r in results:
        eps = max(f.model_error for f in r.gyro_fits)
        if eps > MODEL_ERROR_NOTE:
            notes.append(f'{r.series.topic}: the IEEE Std 952 terms miss its gyro Allan deviation by '
                         f'~{eps:.0%} beyond the scatter (noise neither the five terms nor the tones found '
                         'hold): values are the best fit, intervals widened (fit.model_error)')
    for k in TERM_KEYS:
        if k not in keys:
            notes.append(f'term {k} not fitted (--terms {",".join(keys)}): reported as 0')
    return notes


# ---------------------------------------------------------------------------- the document

def _f(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _source(results: list[SensorResult], source: dict | None) -> dict:
    """The caller's description of the input plus the analysed time span."""
    src = dict(source or {})
    t_first = min(int(r.series.stamp_ns[0]) for r in results)
    t_last = max(int(r.series.stamp_ns[-1]) for r in results)
    src.setdefault('start_s', t_first * 1e-9)
    src.setdefault('end_s', t_last * 1e-9)
    src['duration_s'] = (t_last - t_first) * 1e-9
    return src


def _extra(results: list[SensorResult], rho: AxisCorrelations, keys: tuple[str, ...]) -> dict:
    """The document's extra sections: timing, mounting, bias stability, raw correlations, fit."""
    def per_axis(mat: np.ndarray, nan: float) -> dict[str, list]:
        return {ax: np.nan_to_num(mat[a], nan=nan).tolist() for a, ax in enumerate('xyz')}

    return {
        'timing': {r.series.topic: r.timing.as_dict() for r in results},
        'mounting': {r.series.topic: {'estimated': bool(r.mount.estimable) and i > 0,
                                      'angle_sd_deg': _f(r.mount.angle_sd_deg),
                                      'samples': int(r.mount.n_samples), 'note': r.mount.reason}
                     for i, r in enumerate(results)},
        'bias_stability': {r.series.topic: {f'window_{w:g}s_deg_per_h': from_si(v, 'deg_per_h').tolist()
                                            for w, v in r.bias_stability.items()} for r in results},
        'correlation_sd': {
            'gyro_random_walk': per_axis(rho.random_walk_sd, -1.0),
            'gyro_white': per_axis(rho.white_sd, -1.0),
            'note': 'standard deviation of each estimated rho; -1 = not estimable',
        },
        'correlation_estimate': {
            'gyro_random_walk': per_axis(rho.random_walk, 0.0),
            'gyro_white': per_axis(rho.white, 0.0),
            'note': 'raw pairwise estimates before the nearest-correlation-matrix projection',
        },
        'fit': {'terms': list(keys), 'tau_grid_points': int(len(results[0].gyro_ac.tau)),
                'model_error': {r.series.topic: [float(f.model_error) for f in r.gyro_fits] for r in results},
                'method': 'joint weighted least squares on the Allan variance (IEEE Std 952), '
                          'weights from EDF; values are the best estimates, moved within their 95% '
                          'intervals where needed so that their curve follows the measured Allan '
                          'deviation within 10% at tau <= T/10 (curve_miss: the largest relative miss); '
                          'resolved false (lower bound 0): only the upper bound is significant'},
    }
