"""fuse_bag's default path on a long indexed MCAP bag: read, merge, filter, write and tabulate the
recording piece by piece, in memory bounded by the piece (issue 18), with the whole-record path's
numbers (the same merge order, the same engine calls cut between epochs, the same statistics to
rounding).

- reading: :func:`io.bag.stream_imu_bag` (a group of chunks at a time);
- merging: :class:`core.stream_merge.StreamMerger` (a carry-over bounded by the stamp skew);
- screening: one piece ahead in a forked child that reads the bag and sends this process the
  pieces (core/screen_ahead.py, where two cores and ``VG_NO_FORK`` unset), its decisions the
  filter's;
- writing: :class:`io.rosbag2.split_writer.SplitBagWriter` (one MCAP file per flushed part, the
  bag renamed into place at the end);
- the table: :mod:`tools.report_stream` (no Allan curve: ``--plot`` reads the bag whole).

Used when the bag holds at least :data:`STREAM_MIN_MESSAGES` messages (``VG_STREAM_PIECE=N`` forces
it, with pieces of about N messages). ``--smooth`` smooths in fixed-interval blocks with a lag
(:class:`core.smoother_blocks.BlockSmoother`, ``--smooth-block``). ``--order receive``, ``--plot``,
``--storage sqlite3``, bags that are not indexed MCAP and inputs that need the whole-record screening (bad
stamps, out-of-order messages, restarts) take the whole-record path, with a one-line note.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.offline import Merged
from virtual_gyro.core.screen_ahead import Remote, ScreenAheadFailed, start_pieces
from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.core.smoother import smoothing_engine
from virtual_gyro.core.smoother_blocks import LAG_TOLERANCE, BlockSmoother
from virtual_gyro.core.stillness import majority, still_intervals
from virtual_gyro.core.stream_merge import NeedsWholeRecord, StreamMerger, as_piece
from virtual_gyro.errors import UserError
from virtual_gyro.tools.fusion_report import STATIC_FRACTION, TableBasis
from virtual_gyro.tools.report_rows import may_fork
from virtual_gyro.tools.report_stream import ErrorFeed, RowAccumulator, TruthTrack

#: the fewest messages (inputs and truth) for which fuse_bag streams (about 10 min of 16 × 100 Hz)
STREAM_MIN_MESSAGES = 1_000_000
#: messages per piece read
PIECE_MESSAGES = 1 << 18
#: shared memory per message of a piece sent by the screening child (stamps, receive stamps, gyro,
#: accel: 64 B; room for a piece of a few more messages than asked)
SHARED_BYTES_PER_MESSAGE = 80
#: estimates per output file part (at most one piece's messages)
FLUSH_ESTIMATES = 1 << 19


def unhandled(args: argparse.Namespace) -> str | None:
    """Why the options need the whole-record path (None: they stream)."""
    for on, why in ((args.order != 'stamp', '--order receive'), (args.plot, '--plot'),
                    (args.storage != 'mcap', '--storage sqlite3')):
        if on:
            return why
    return None


#: s of each sensor's samples carried into the next piece's still-run detection (its runs need ≥ 3 s)
STILL_CARRY_S = 10.0


def fuse_streamed(args: argparse.Namespace, cal: Calibration, params: FusionParams, timer) -> bool:
    """Fuse, write and report piece by piece; False (nothing written) where the whole path is needed."""
    from virtual_gyro.io.bag import list_imu_topics, streams
    from virtual_gyro.tools.fuse_bag import TRUTH_TOPIC, resolve_topics

    bag_topics = list_imu_topics(args.inp)
    inputs = resolve_topics(cal, bag_topics, args.topics, args.inp)
    topics = [s.topic for s in inputs]
    truth = TRUTH_TOPIC if TRUTH_TOPIC in bag_topics and TRUTH_TOPIC not in topics else None
    total = sum(bag_topics[t] for t in topics + ([truth] if truth else []))
    forced = os.environ.get('VG_STREAM_PIECE')
    if not forced and total < STREAM_MIN_MESSAGES:
        return False
    why = unhandled(args) or (None if streams(args.inp) else 'not an indexed MCAP bag')
    if why is None:
        try:
            _Run(args, cal, params, inputs, [bag_topics[t] for t in topics], truth, total).go(
                int(forced) if forced else PIECE_MESSAGES, timer)
            return True
        except (NeedsWholeRecord, ScreenAheadFailed) as exc:
            why = str(exc)
    print(f'fuse_bag: {why}: reading the whole recording', file=sys.stderr)
    return False


def _pack(piece: dict[str, ImuSeries]) -> dict[str, tuple]:
    """A piece read (topic → series) as the screening child sends it: the fields read, no more."""
    return {t: (s.frame_id, s.frame_ids, s.stamp_ns, s.recv_ns, {'gyro': s.gyro, 'accel': s.accel})
            for t, s in piece.items()}


def _unpack(payload: dict[str, tuple]) -> dict[str, ImuSeries]:
    """:func:`_pack`'s piece back as series (the fields not read as the reader leaves them)."""
    from virtual_gyro.io.imu_cdr import imu_from_values
    return {t: imu_from_values(t, f, st, recv, v, ids) for t, (f, ids, st, recv, v) in payload.items()}


class _Run:
    """One streamed run's state: the engine, the merge, the table's accumulators, the output."""

    def __init__(self, args: argparse.Namespace, cal: Calibration, params: FusionParams, inputs: Sequence,
                 counts: list[int], truth: str | None, total: int) -> None:
        from virtual_gyro.tools.fuse_bag import Progress
        self.args, self.cal, self.inputs, self.truth_topic, self.total = args, cal, inputs, truth, total
        self.engine = FusionEngine(cal, params)
        self.counts = counts
        self.merger = StreamMerger(self.engine, counts)
        #: the fault screening one piece ahead in a forked child (core/screen_ahead.py), or None
        self.remote: Remote | None = None
        self.truth = TruthTrack() if truth else None
        err = truth is not None
        self.rows = [RowAccumulator(s.name, 1.0 / s.rate_hz, err) for s in cal.sensors]
        p = params
        dt = 1.0 / (p.output_rate_hz if p.output_mode == 'rate' else cal.sensors[p.reference_sensor].rate_hz)
        self.frow = RowAccumulator('fused', dt, err)
        #: --smooth: the smoother's forward pass and blocks, its row (the written estimates)
        self.smoother = (BlockSmoother(smoothing_engine(cal, params), args.smooth_block)
                         if args.smooth else None)
        self.frows = [self.frow] + ([RowAccumulator('fused+smooth', dt, err)] if args.smooth else [])
        self.feeds = [ErrorFeed(r) for r in self.rows + self.frows] if err else []
        self.frames: list[str | None] = [None] * len(cal.sensors)
        #: without a truth: each sensor's still runs, piece by piece, and the body-stamp span (the
        #: table's basis, fusion_report.table_basis)
        self.still: list[list[tuple[int, int]]] = [[] for _ in cal.sensors]
        self.still_tail = [(np.zeros(0, np.int64), np.zeros((0, 3))) for _ in cal.sensors]
        self.span: list[int] = []
        self.warn_at = 0
        self.buffer: list[EstimateBatch] = []
        self.buffered = 0
        self.estimates = 0
        self.elapsed = 0.0
        self.bucket: int | None = None
        self.progress = Progress('fuse', not args.no_progress)

    def go(self, piece_messages: int, timer) -> None:
        from virtual_gyro.io.bag import stream_imu_bag
        from virtual_gyro.io.rosbag2.protocols import WriteOptions
        from virtual_gyro.io.rosbag2.split_writer import SplitBagWriter
        from virtual_gyro.tools.fuse_bag import ReportInput, write_report

        self.flush_at = min(FLUSH_ESTIMATES, piece_messages)
        self.piece_messages = piece_messages
        topics = [s.topic for s in self.inputs]
        want = topics + ([self.truth_topic] if self.truth_topic else [])
        done = 0

        def read() -> Iterator[dict[str, ImuSeries]]:
            return stream_imu_bag(self.args.inp, want, fields=('stamp', 'gyro', 'accel'),
                                  group_messages=piece_messages)

        with SplitBagWriter(self.args.out, WriteOptions(1 << 21, 'zstd')) as self.writer, self._ahead(read):
            for piece in (_unpack(p) for p in self.remote.payloads()) if self.remote else read():
                truth = piece.get(self.truth_topic) if self.truth_topic else None
                self._piece([piece.get(t) for t in topics], truth)
                done += sum(len(s) for s in piece.values())
                self.progress(min(done, self.total - 1), self.total)
            self._fuse(self.merger.flush(), last=True)
            if self.remote is not None:
                self.engine.faults.import_state(self.remote.final_state())
            if self.truth is not None:
                self.truth.done = True
                for f in self.feeds:
                    f.push(np.zeros(0, np.int64), np.zeros((0, 3)), self.truth,
                           np.zeros((0, 3)) if f.row in self.frows else None)
            if self.estimates == 0:
                ref = self.cal.sensors[self.engine.params.reference_sensor].topic
                raise UserError(f'{self.args.inp}: no fused estimate (no sample of the reference sensor '
                                f'{ref})')
            self._flush()
            basis = self._basis()          # (may still send the run to the whole path)
        self.progress(self.total, self.total)
        timer('stream (read, filter, write)')
        self._rate_warnings()
        ffeeds = self.feeds[len(self.rows):]
        cover = {f.row.name: f.coverage() for f in ffeeds}
        write_report(self.args, ReportInput(self.engine, [r.stats() for r in self.rows],
                                            [r.stats() for r in self.frows], self.estimates, self.elapsed,
                                            cover, basis, self._smooth_notes()))
        timer('report')

    def _stillness(self, i: int, body: np.ndarray, yb: np.ndarray) -> None:
        """Sensor i's still runs (core/stillness.py) on its last STILL_CARRY_S and this piece, joined
        to the runs found so far: a run across a piece boundary is found whole."""
        tb, ty = self.still_tail[i]
        t, y = np.concatenate([tb, body]), np.concatenate([ty, yb])
        for a, b in still_intervals(t, y):
            runs = self.still[i]
            if runs and a <= runs[-1][1]:
                runs[-1] = (min(runs[-1][0], a), max(runs[-1][1], b))
            else:
                runs.append((a, b))
        keep = t >= t[-1] - round(STILL_CARRY_S * 1e9)
        self.still_tail[i] = (t[keep], y[keep])
        self.span = [min(self.span[:1] + [int(t[0])]), max(self.span[1:] + [int(t[-1])])]

    def _basis(self) -> str:
        """What the table measured: the error against the truth, or a static recording's whole
        (fusion_report.table_basis); a recording with motion and no truth is read whole instead,
        for its still stretches (NeedsWholeRecord)."""
        if self.truth_topic:
            return TableBasis('truth').note()
        iv = majority(self.still)
        frac = sum(b - a for a, b in iv) / max(self.span[1] - self.span[0], 1) if self.span else 0.0
        if frac < STATIC_FRACTION:
            raise NeedsWholeRecord('motion and no truth: the table takes the still stretches')
        return TableBasis('whole').note()

    @contextlib.contextmanager
    def _ahead(self, read: Callable[[], Iterable[dict[str, ImuSeries]]]) -> Iterator[None]:
        """The fault screening one piece ahead: a forked child reads the bag, sends each piece here
        and screens the merged pieces while this process filters (both cores); its decisions drive
        the filter."""
        topics = [s.topic for s in self.inputs]
        counts = self.counts

        def pieces(engine: FusionEngine, send: Callable[[dict | None], None]) -> Iterator[Merged]:
            merger = StreamMerger(engine, counts)
            for piece in read():
                send(_pack(piece))
                yield merger.push([as_piece(piece.get(t)) for t in topics])
            send(None)
            yield merger.flush()

        if may_fork() and self.engine.faults.cfg.enabled:
            slot = self.piece_messages * SHARED_BYTES_PER_MESSAGE
            self.remote = start_pieces(self.engine, pieces, slot)
        try:
            yield
        finally:
            if self.remote is not None:
                self.remote.close()

    def _piece(self, series: list[ImuSeries | None], truth: ImuSeries | None) -> None:
        self._note_frames(series)
        if truth is not None and not self.truth.extend(truth.stamp_ns, truth.gyro):
            raise NeedsWholeRecord(f'{self.truth_topic}: stamps step back')
        eng = self.engine
        pieces = [as_piece(s) for s in series]
        for i, s in enumerate(series):
            if s is None or not len(s):
                continue
            yb = (s.gyro - eng.gyro_bias[i]) @ eng.model.rot[i].T
            body = np.asarray(s.stamp_ns, np.int64) + eng.offsets_ns[i]
            if self.truth is not None:
                self.feeds[i].push(body, yb, self.truth)
            else:
                self.rows[i].add(yb)
                self._stillness(i, body, yb)
        self._fuse(self.merger.push(pieces))
        if self.truth is not None:
            floors = [f.oldest() for f in self.feeds]
            if all(v is not None for v in floors):
                self.truth.trim(min(floors))

    def _note_frames(self, series: list[ImuSeries | None]) -> None:
        """The inputs' frame_ids (the bias topics'), and the remapped-input warning of fuse_bag."""
        cal = self.cal
        for i, s in enumerate(series):
            if self.frames[i] is None and s is not None and len(s):
                self.frames[i] = s.frame_id
                if self.inputs[i].remapped and s.frame_id and s.frame_id != cal.sensors[i].name:
                    self.engine.warn(f'{s.topic}: frame_id {s.frame_id!r} does not match the calibration '
                                     f'(key sensors[{i}].name = {cal.sensors[i].name!r}); fused as remapped')
                self.warn_at = len(self.engine.warnings)

    def _fuse(self, mg, last: bool = False) -> None:
        """Filter the released samples; with --smooth also the smoother's forward pass, and the
        blocks it completes (the rest at the ``last`` call)."""
        self._estimates(self._filter(mg))
        if self.smoother is None:
            return
        t0 = time.monotonic()
        done = list(self.smoother.process(mg)) if mg.sensor.size else []
        rest = self.smoother.flush() if last else None
        self.elapsed += time.monotonic() - t0
        for out in done + ([rest] if rest is not None else []):
            self._final(out)

    def _smooth_notes(self) -> tuple[str, ...]:
        """The report's line on the blocks (--smooth)."""
        sm = self.smoother
        if sm is None:
            return ()
        lag = f'{sm.lag.seconds:g} s of lag (truncation ≤ {LAG_TOLERANCE:g} of the smoothed σ)' \
            if sm.lag is not None else 'one block (the whole record)'
        return (f'--smooth in blocks of {self.args.smooth_block:g} s, {lag}: {max(sm.blocks, 1)} blocks, '
                f'at most {sm.most_epochs} epochs held',)

    def _filter(self, mg) -> EstimateBatch | None:
        if not mg.sensor.size:
            return None
        t0 = time.monotonic()
        out = self.engine.process(mg.sensor, mg.stamp_ns, mg.gyro, mg.accel, screener=self.remote)
        self.elapsed += time.monotonic() - t0
        return out

    def _estimates(self, out: EstimateBatch | None) -> None:
        """The causal filter's estimates: the fused row, and what is written (without --smooth)."""
        if out is None or not len(out):
            return
        self._row(0, out)
        if self.smoother is None:
            self._write(out)

    def _final(self, out: EstimateBatch) -> None:
        """Smoothed estimates: their row and what is written."""
        if len(out):
            self._row(1, out)
            self._write(out)

    def _row(self, k: int, out: EstimateBatch) -> None:
        """Fused row k (0: causal, 1: smoothed) gets ``out``, finite or a one-line error."""
        if not (np.isfinite(out.omega).all() and np.isfinite(out.omega_cov).all()):
            raise UserError(f'{self.args.inp}: the filter produced non-finite values; check the calibration')
        if self.truth is not None:
            self.feeds[len(self.rows) + k].push(out.stamp_ns, out.omega, self.truth,
                                                np.einsum('kaa->ka', out.omega_cov))
        else:
            self.frows[k].add(out.omega)

    def _write(self, out: EstimateBatch) -> None:
        """Estimates for the output bag (flushed as a file part every FLUSH_ESTIMATES)."""
        self.estimates += len(out)
        self.buffer.append(out)
        self.buffered += len(out)
        if self.buffered >= self.flush_at:
            self._flush()

    def _flush(self) -> None:
        """The buffered estimates as the output bag's next file."""
        from virtual_gyro.io.rosbag2.outgoing import outs_of
        from virtual_gyro.tools.fuse_bag import fused_series

        if not self.buffer:
            return
        out = EstimateBatch.concat(self.buffer)
        self.buffer, self.buffered = [], 0
        frames = [f or '' for f in self.frames]
        imu = fused_series(out, self.args.output_topic, self.args.frame_id)
        self.writer.write(outs_of(self.writer.final, [imu], self._bias(out, frames)))

    def _bias(self, out: EstimateBatch, frames: list[str]) -> list[Vector3Series]:
        """fuse_bag.bias_series, the first estimate of each 1/rate interval across the parts."""
        from virtual_gyro.tools.fuse_bag import BIAS_PREFIX
        rate = self.args.bias_rate
        sel = slice(None)
        if rate > 0:
            bucket = (out.stamp_ns * rate // 1e9).astype(np.int64)
            first = self.bucket is None or bucket[0] != self.bucket
            sel = np.flatnonzero(np.r_[first, np.diff(bucket) != 0])
            self.bucket = int(bucket[-1])
        return [Vector3Series(topic=BIAS_PREFIX + s.name, frame_id=frames[i], stamp_ns=out.stamp_ns[sel],
                              vector=out.biases[sel, i, :]) for i, s in enumerate(self.cal.sensors)]

    def _rate_warnings(self) -> None:
        """The whole path's rate warnings, where it gives them: after the input warnings."""
        w = self.engine.warnings
        new = [t for t in self.merger.rate_warnings() if t not in w]
        w[self.warn_at:self.warn_at] = new
        del w[:-10]
