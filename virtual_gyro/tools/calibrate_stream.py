"""``calibration_node`` on a long recording: the bag read once, piece by piece, in bounded memory.

:func:`calibrate_stream` gives what :func:`virtual_gyro.tools.calibrate.calibrate` gives (up to
rounding: Allan deviations within 1e-12 relative, see test/test_calibration_stream.py) for the
recordings that need nothing but running sums: a static array on one clock (or a single
sensor), every topic regular (finite samples, stamps in order, no gap, one segment). What it keeps:

- every message's header stamp, 8 bytes a message (the clock is fitted to all of them,
  :func:`virtual_gyro.core.timing.analyze_stamps`); the only term that grows with the recording;
- the Allan sums of every channel and the gyros' Allan covariance at every τ of the grid
  (:class:`virtual_gyro.core.allan_stream.AllanAccumulator`), the sample sums (biases), the
  bias-stability window sums;
- the first ``MOUNT_SAMPLES`` gyro samples of each topic: the mounting step, which on a static
  array says "no motion" (an array with motion in them is not static: see below);
- one piece (about 2¹⁹ messages) being read and the previous one in the Allan sums.

Measured (bench/long_recordings.py, 16 × 100 Hz): 0.48 GB max RSS for 1 h, 0.63 GB for 4 h, i.e.
about 0.42 GB + 9 bytes a message (16 × 400 Hz × 8 h, 184 M messages: about 2.1 GB, the stamps).

For any other recording (motion, gaps, NaN samples, several clocks) it returns the reason, and the
command line reads the bag whole as before (memory ∝ the recording: about 190 bytes a message).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from virtual_gyro.core import allan, array_mean, timing
from virtual_gyro.core.allan_stream import AllanAccumulator
from virtual_gyro.core.ieee952 import parse_terms
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.core.tones import WelchAccumulator, accumulated_tones
from virtual_gyro.errors import UserError
from virtual_gyro.tools.calibrate import (
    BS_WINDOWS_S,
    MIN_DURATION_S,
    MIN_SAMPLES,
    CalibrationRun,
    Cross,
    SampleMeans,
    Topic,
    assemble_run,
    fit_channels,
    mountings,
    record_array_mean,
    sensor_result,
    shares_grid,
    split_joint,
    warn,
)

#: gyro samples per topic kept for the mounting step (10.9 min at 100 Hz)
MOUNT_SAMPLES = 1 << 16


class NeedsWholeRecording(Exception):
    """The recording needs the in-memory pipeline (the message says why)."""


class WindowMeans:
    """The paper's bias stability (:func:`allan.bias_stability`) from running sums: the std of
    the means over non-overlapping windows of ``k`` samples (one segment)."""

    def __init__(self, k: int, offset: np.ndarray) -> None:
        self.k = k
        self.offset = offset
        self._rest = np.zeros((0, len(offset)))
        self.s1 = np.zeros(len(offset))
        self.s2 = np.zeros(len(offset))
        self.n = 0

    def add(self, rows: np.ndarray) -> None:
        x = np.concatenate([self._rest, rows]) if len(self._rest) else rows
        nw = len(x) // self.k
        means = x[:nw] if self.k == 1 else x[: nw * self.k].reshape(nw, self.k, -1).mean(axis=1)
        d = means - self.offset
        self.s1 += d.sum(axis=0)
        self.s2 += np.einsum('ij,ij->j', d, d)
        self.n += nw
        self._rest = x[nw * self.k:].copy()

    def std(self) -> np.ndarray:
        if self.n < 2:
            return np.full(len(self.offset), np.nan)
        var = (self.s2 - self.s1**2 / self.n) / (self.n - 1)
        return np.sqrt(np.maximum(var, 0.0))


@dataclass
class _TopicSums:
    """What the pass keeps of one topic."""

    topic: str
    stamps: np.ndarray            # (the bag's message count) filled piece by piece: one allocation
    frames: Counter = field(default_factory=Counter)
    n: int = 0
    last_stamp: int = -(1 << 62)
    gyro_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mount_t: list[np.ndarray] = field(default_factory=list)
    mount_g: list[np.ndarray] = field(default_factory=list)
    n_mount: int = 0
    windows: dict[float, WindowMeans] = field(default_factory=dict)
    pending: list[np.ndarray] = field(default_factory=list)

    def add(self, s: ImuSeries) -> None:
        if len(s) == 0:
            return
        if not np.isfinite(s.gyro.sum() + s.accel.sum()):
            raise NeedsWholeRecording(f'{self.topic}: NaN/Inf samples')
        st = s.stamp_ns
        if st[0] <= self.last_stamp or (len(st) > 1 and not (np.diff(st) > 0).all()):
            raise NeedsWholeRecording(f'{self.topic}: header stamps out of order')
        self.frames[s.frame_id] += len(s)
        if s.frame_ids is not None:
            raise NeedsWholeRecording(f'{self.topic}: frame_id varies')
        if self.n + len(st) > len(self.stamps):
            raise NeedsWholeRecording(f'{self.topic}: more messages than the bag index says')
        self.stamps[self.n:self.n + len(st)] = st
        self.last_stamp = int(st[-1])
        self.n += len(s)
        self.gyro_sum += s.gyro.sum(axis=0)
        self.accel_sum += s.accel.sum(axis=0)
        if self.n_mount < MOUNT_SAMPLES:
            k = min(len(s), MOUNT_SAMPLES - self.n_mount)
            self.mount_t.append(st[:k].copy())
            self.mount_g.append(np.array(s.gyro[:k]))
            self.n_mount += k
        if not self.windows:
            dt = float(np.median(np.diff(st))) * 1e-9 if len(st) > 1 else 0.0
            if not dt > 0:
                raise NeedsWholeRecording(f'{self.topic}: first piece too short')
            off = s.gyro.mean(axis=0)
            self.windows = {w: WindowMeans(max(1, int(round(w / dt))), off) for w in BS_WINDOWS_S}
        for wm in self.windows.values():
            wm.add(s.gyro)
        self.pending.append(np.hstack([s.gyro, s.accel]))

    def take(self, k: int) -> np.ndarray:
        """The first ``k`` pending (gyro, accel) rows."""
        x = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        self.pending = [x[k:]] if k < len(x) else []
        return x[:k]

    def n_pending(self) -> int:
        return sum(len(p) for p in self.pending)


def _stamps_only(t: _TopicSums, stamps: np.ndarray) -> ImuSeries:
    """The topic as a series of stamps: its samples were streamed (NaN views, no memory)."""
    m = len(stamps)
    nan3 = np.broadcast_to(np.full(3, np.nan), (m, 3))
    zero9 = np.broadcast_to(np.zeros(9), (m, 9))
    return ImuSeries(topic=t.topic, frame_id=t.frames.most_common(1)[0][0], stamp_ns=stamps, gyro=nan3,
                     accel=nan3, recv_ns=stamps,
                     orientation=np.broadcast_to(np.array([0.0, 0, 0, 1]), (m, 4)),
                     orientation_cov=np.broadcast_to(np.r_[-1.0, np.zeros(8)], (m, 9)),
                     gyro_cov=zero9, accel_cov=zero9)


def _mount_series(t: _TopicSums) -> ImuSeries:
    g = np.concatenate(t.mount_g)
    return ImuSeries(topic=t.topic, frame_id='', stamp_ns=np.concatenate(t.mount_t), gyro=g,
                     accel=np.zeros_like(g))


def _joint_rows(sums: list[_TopicSums]) -> np.ndarray | None:
    """The rows every topic has pending, side by side: every gyro, then every accelerometer."""
    k = min(t.n_pending() for t in sums)
    if k == 0:
        return None
    rows = [t.take(k) for t in sums]
    return np.hstack([r[:, :3] for r in rows] + [r[:, 3:] for r in rows])


class _GyroSpectra:
    """The gyros' Welch accumulator (:mod:`virtual_gyro.core.tones`), made at the first rows
    with the first piece's sample period; its period is set to the fitted one at the end. Beside
    it, the window means of the gyros' equal-weight mean (:mod:`virtual_gyro.core.array_mean`),
    with the first topic's windows."""

    def __init__(self, sums: list[_TopicSums]) -> None:
        self.sums = sums
        self.acc: WelchAccumulator | None = None
        self.mean_windows: dict[float, WindowMeans] = {}

    def add(self, rows: np.ndarray, inner: Callable[[np.ndarray], None]) -> None:
        inner(rows)
        n = len(self.sums)
        if self.acc is None:
            st = self.sums[0].stamps[:min(self.sums[0].n, 1 << 16)]
            self.acc = WelchAccumulator(3 * n, float(np.median(np.diff(st))) * 1e-9)
        self.acc.add(rows[:, :3 * n])
        mean = rows[:, :3 * n].reshape(len(rows), n, 3).mean(axis=1)
        if not self.mean_windows:
            off = mean.mean(axis=0)
            self.mean_windows = {w: WindowMeans(wm.k, off) for w, wm in self.sums[0].windows.items()}
        for wm in self.mean_windows.values():
            wm.add(mean)

    def tones(self, dt: float) -> list:
        if self.acc is None:
            return []
        self.acc.dt = dt
        return accumulated_tones(self.acc)


def _pass(pieces: Iterable[dict[str, ImuSeries]], sums: list[_TopicSums], acc: AllanAccumulator,
          advance: Callable[[int], None] | None, overlap: bool, spectra: _GyroSpectra) -> None:
    """Every piece into the topics' sums, the joint Allan sums and the gyros' spectra; with
    ``overlap`` the Allan sums of one piece run in a thread while the next piece is read (numpy
    releases the GIL)."""
    with ThreadPoolExecutor(1) as feeder:
        job = None
        for piece in pieces:
            for t in sums:
                if t.topic in piece:
                    t.add(piece[t.topic])
            rows = _joint_rows(sums)
            if job is not None:
                job.result()
                job = None
            if rows is not None:
                job = (feeder.submit(spectra.add, rows, acc.add) if overlap
                       else spectra.add(rows, acc.add))
            if advance is not None:
                advance(sum(len(s) for s in piece.values()))
        if job is not None:
            job.result()


def _timing(t: _TopicSums, index: np.ndarray) -> timing.TimingReport:
    """The topic's timing; a recording that is not one regular stretch needs the whole record.
    ``index``: arange(n), shared by every topic as its ``kept`` and ``grid_index`` (a regular
    stretch keeps every message, on consecutive grid indices)."""
    rep = timing.analyze_stamps(t.stamps, t.topic)
    if rep.action != 'none' or rep.n_out_of_order or rep.segments != [(0, t.n)]:
        raise NeedsWholeRecording(f'{t.topic}: not one regular stretch ({rep.summary()})')
    if rep.duration_s < MIN_DURATION_S or t.n < MIN_SAMPLES:
        raise NeedsWholeRecording(f'{t.topic}: recording too short')
    if not (np.array_equal(rep.kept, index) and np.array_equal(rep.grid_index, index)):
        raise NeedsWholeRecording(f'{t.topic}: not one regular stretch')
    rep.kept = rep.grid_index = index
    return rep


def calibrate_stream(pieces: Iterable[dict[str, ImuSeries]], counts: dict[str, int], *,
                     terms: str | Sequence[str] | None = None, source: dict | None = None,
                     echo: bool = False, advance: Callable[[int], None] | None = None,
                     threads: int | None = None, overlap: bool = True) -> CalibrationRun:
    """The calibration of the topics ``counts`` (topic → message count) from ``pieces`` (each:
    topic → its next messages, in log order). ``advance(k)``: k more messages done. ``overlap``:
    the Allan sums of a piece in a thread while the next is read; ``threads``: the Allan sums'
    own threads (default 1 with ``overlap``, else 2).
    Raises :class:`NeedsWholeRecording` when the recording is not one this pass covers."""
    keys = parse_terms(terms)
    names = list(counts)
    n = len(names)
    if n > 1 and len(set(counts.values())) > 1:
        raise NeedsWholeRecording('the topics hold different message counts')
    sums = [_TopicSums(t, np.empty(counts[t], dtype=np.int64)) for t in names]
    # the Allan sums on one thread beside the read: measured the fastest on 2 cores (two threads
    # for the sums as well oversubscribe them; see docs/results/speed.md)
    threads = threads if threads is not None else (1 if overlap else None)
    acc = AllanAccumulator(allan.cluster_sizes(counts[names[0]]), 6 * n, 3 * n if n > 1 else 0, threads)
    spectra = _GyroSpectra(sums)
    _pass(pieces, sums, acc, advance, overlap, spectra)
    if any(t.n_pending() for t in sums) or any(t.n != counts[t.topic] for t in sums):
        raise NeedsWholeRecording('the topics hold different message counts')
    warnings: list[str] = []
    try:
        index = np.arange(sums[0].n)
        reps = [_timing(t, index if len(index) == t.n else np.arange(t.n)) for t in sums]
    except UserError as exc:
        raise NeedsWholeRecording(str(exc)) from None
    for rep in reps:
        for note in rep.notes:
            warn(note, warnings, echo)
    full = [Topic(_stamps_only(t, t.stamps), rep) for t, rep in zip(sums, reps, strict=True)]
    mount_topics = [Topic(_mount_series(t), rep) for t, rep in zip(sums, reps, strict=True)]
    epoch = min(int(t.stamps[0]) for t in sums)
    mounts = mountings(mount_topics, epoch, None)
    if any(m.estimable for m in mounts[1:]):
        raise NeedsWholeRecording('the recording has motion')
    if n > 1:
        if not shares_grid(full, False):
            raise NeedsWholeRecording('the sensors are not on one clock')
        warn(f'{mounts[1].reason}; rotations set to identity and time offsets to 0', warnings, echo)
    return _results(sums, full, reps, mounts, acc, keys, source, warnings, spectra)


def _results(sums: list[_TopicSums], full: list[Topic], reps: list[timing.TimingReport], mounts: list,
             acc: AllanAccumulator, keys: tuple[str, ...], source: dict | None,
             warnings: list[str], spectra: _GyroSpectra) -> CalibrationRun:
    """The document from the pass's sums (the pipeline's last steps)."""
    n = len(sums)
    for t, rep in zip(sums, reps, strict=True):
        for w, wm in t.windows.items():
            if wm.k != max(1, int(round(w / rep.dt_s))):
                raise NeedsWholeRecording(f'{t.topic}: bias-stability window changed with the fitted rate')
    jac = acc.result(reps[0].dt_s)
    if not np.array_equal(jac.m, allan.cluster_sizes(sums[0].n)[:len(jac.m)]):
        raise NeedsWholeRecording('the τ grid changed')
    jfits = fit_channels(jac, keys, spectra.tones(reps[0].dt_s))
    per_sensor = split_joint(jac, jfits, [[] for _ in sums])
    results = []
    for i, (t, u) in enumerate(zip(sums, full, strict=True)):
        means = SampleMeans(t.gyro_sum / t.n, t.accel_sum / t.n)
        bs = {w: wm.std() for w, wm in t.windows.items()}
        results.append(sensor_result(u.series, u.timing, per_sensor[i], mounts[i], means, bs))
    cross = Cross(jac, jfits) if n > 1 else None
    run = assemble_run(results, cross, keys, source, warnings, motion=False)
    if n > 1:
        nd, q = array_mean.white_terms(jac, n)
        bs = {w: wm.std() for w, wm in spectra.mean_windows.items()}
        record_array_mean(run, array_mean.ArrayMean(n=n, duration_s=sums[0].n * reps[0].dt_s,
                                                    bias_stability=bs, noise_density=nd, quantization=q))
    return run

