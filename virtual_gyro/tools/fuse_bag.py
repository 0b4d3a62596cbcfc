"""``fuse_bag``: fuse a recorded gyro array into one virtual gyro, offline (a shell over core.offline).

    fuse_bag IN OUT --calibration cal.yaml [--params fusion.yaml] [--topics T ...] [--order stamp|receive]
             [--output-topic /virtual_gyro/imu] [--smooth] [--report report.md] [--plot fused.png]
    fuse_bag predict --calibration cal.yaml [--sensors N] [--omega-noise-density Q]

OUT is a rosbag2 with:

- ``--output-topic`` (default ``/virtual_gyro/imu``): sensor_msgs/Imu, one message per estimate,
  header.stamp = the estimate's body-clock time, frame_id ``--frame-id`` (default base_link);
  angular_velocity_covariance = P_νν + σ_c²·I, linear_acceleration (inverse-variance weighted mean)
  with its covariance, orientation_covariance[0] = -1 (REP 145: no orientation).
- ``/virtual_gyro/bias/<sensor name>``: geometry_msgs/Vector3Stamped per sensor, in the sensor's
  own frame (frame_id = the input's), rad/s: its calibrated turn-on bias plus its estimated
  deviation from the common mode (y_i - R_iᵀ·ω_fused ≈ bias + noise), at ``--bias-rate``
  (default 10 Hz, the first estimate of each interval; 0 = one per estimate).

``--order stamp`` (the default) fuses the samples in stamp order, each output with every sample up
to its time. ``--order receive`` feeds the messages in the bag's log-time (receive) order through the
node's live pipeline (core/live_pipeline.py: reorder buffer, publish ahead; ``max_latency_s``,
``sensor_timeout_s`` and ``publish_ahead`` from the ``--params`` file, the log time as the clock of
the timeouts): the numbers the node published on those arrivals.

With ``--smooth`` the fused topic carries the Rauch-Tung-Striebel smoothed estimates (offline
only, non-causal) and the table shows both; on a long (streamed) bag in fixed-interval blocks of
``--smooth-block`` s plus a lag from the smoother gains' decay (core/smoother_blocks.py). The
table: paper style, per input (body frame) and fused. ``predict`` prints the expected Allan
deviation of the virtual gyro from the calibration.

Faults and bad input (issue 6): the engine's fault detection (core/faults/) excludes and takes
back sensors; the table marks them ("imu2 (excl. 1×)") and the printed/report lines give, per
sensor, exclusions, rejected spikes, saturated/NaN samples, zero stamps, duplicates, out-of-order
messages and restarts (a restarted recording is fused segment by segment, the filter reset with a
warning), plus warnings for a frame_id that does not match the calibration's sensor name and a
rate that differs from the calibrated one. Output and report directories are probed before
anything is written.
"""

from __future__ import annotations

import os

# The filter's work is many small matrix products; OpenBLAS threads only spin on them (measured:
# 4x the CPU time on 2 cores). One BLAS thread unless the user asked otherwise; set before numpy.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
# numpy asks for transparent huge pages on every array over 4 MB; where the kernel compacts memory
# for them on the spot (defrag = madvise, as on the benchmark VM) each fresh array stalls: merging
# the inputs took 0.5-0.7 s instead of 0.1-0.25 s, the whole run 1-2 s more. Off unless asked for.
os.environ.setdefault('NUMPY_MADVISE_HUGEPAGE', '0')

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING, NamedTuple  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from virtual_gyro.atomic import check_writable, write_text_atomic
from virtual_gyro.cli import run
from virtual_gyro.core.calibration import Calibration, load_calibration
from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.live_pipeline import LIVE_KEYS, LiveSettings, fuse_receive_order
from virtual_gyro.core.offline import fuse_all
from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.core.smoother_blocks import DEFAULT_BLOCK_S
from virtual_gyro.core.topic_match import SensorInput, match_inputs
from virtual_gyro.errors import UserError
from virtual_gyro.tools.report_rows import (
    covariance_coverage,
    fused_rows,
    interp_truth,
    may_fork,
    report_basis,
    start_input_rows,
)

if TYPE_CHECKING:
    from virtual_gyro.core.engine_health import EngineHealth

PROG = 'fuse_bag'
TRUTH_TOPIC = '/truth/imu'
BIAS_PREFIX = '/virtual_gyro/bias/'


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG, description='Fuse the gyros of a recorded IMU array into one virtual gyro '
                               '(the redundant-gyro Kalman filter), offline.',
        epilog='Subcommand: "fuse_bag predict --calibration cal.yaml [--sensors N] '
               '[--omega-noise-density Q]" prints the expected Allan deviation of the virtual gyro.')
    ap.add_argument('inp', metavar='IN', help='input rosbag2 (directory, .mcap or .db3)')
    ap.add_argument('out', metavar='OUT', help='output rosbag2 directory')
    ap.add_argument('--calibration', required=True, metavar='CAL.yaml',
                    help='calibration document (calibration_node output)')
    ap.add_argument('--params', metavar='FUSION.yaml', help='fusion parameters (see config/fusion.yaml)')
    ap.add_argument('--topics', nargs='+', metavar='T',
                    help='input Imu topics, matched to the calibration sensors by topic or name, in any '
                         'order; CAL:=ACTUAL feeds sensor CAL from topic ACTUAL '
                         '(default: the calibration\'s topics)')
    ap.add_argument('--order', choices=('stamp', 'receive'), default='stamp',
                    help='stamp: every sample in stamp order (default); receive: the messages in log-time '
                         "order through the node's live pipeline (what fusion_node published)")
    ap.add_argument('--output-topic', default='/virtual_gyro/imu', help='fused Imu topic')
    ap.add_argument('--frame-id', default='base_link', help='frame_id of the fused Imu')
    ap.add_argument('--smooth', action='store_true', help='RTS smoother (offline, non-causal)')
    ap.add_argument('--smooth-block', type=float, default=DEFAULT_BLOCK_S, metavar='S',
                    help='--smooth on a long (streamed) bag: the backward pass over blocks of S s plus '
                         'a lag M from the smoother gains\' decay (≈ 45 s on the Table 1 array); memory: '
                         'the epochs of 1.25 S + M s, 8·(dim + 3) B each (+ 8·dim² off the fast path) '
                         f'(default {DEFAULT_BLOCK_S:g})')
    ap.add_argument('--report', metavar='REPORT.md', help='write the table and health as Markdown')
    ap.add_argument('--plot', metavar='FUSED.png', help='write the Allan / time-series plot')
    ap.add_argument('--bias-rate', type=float, default=10.0, metavar='HZ',
                    help='rate of the /virtual_gyro/bias/<name> topics (default 10 Hz; 0 = every estimate)')
    ap.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap', help='OUT storage')
    ap.add_argument('--no-progress', action='store_true', help='no progress bar')
    ap.add_argument('--quiet', action='store_true', help='do not print the table')
    return ap


def load_params(path: str | Path | None) -> FusionParams:
    """Read a fusion params YAML: a plain mapping, or ROS style ``node: {ros__parameters: {...}}``.

    In the ROS style only the fusion parameters are taken (the node's own keys are ignored); in a
    plain mapping the live pipeline's keys (:func:`load_live_settings`) are skipped too.
    """
    doc, ros = _params_doc(path)
    if not doc:
        return FusionParams()
    if ros:
        from dataclasses import fields

        from virtual_gyro.core.units import split_unit_key
        names = {f.name for f in fields(FusionParams)}
        doc = {k: v for k, v in doc.items() if split_unit_key(k)[0] in names or k in names}
    else:
        doc = {k: v for k, v in doc.items() if k not in LIVE_KEYS}
    return FusionParams.from_dict(doc, str(path))


def load_live_settings(path: str | Path | None) -> LiveSettings:
    """The live pipeline's keys (``max_latency_s``, ``sensor_timeout_s``, ``publish_ahead``) of the same
    params file, for ``--order receive``: the node's params file gives what the node used."""
    doc, _ros = _params_doc(path)
    return LiveSettings.from_dict(doc or {}, str(path))


def _params_doc(path: str | Path | None) -> tuple[dict | None, bool]:
    """The parameters mapping of a params YAML (None: no file or empty), and whether it is ROS style."""
    if path is None:
        return None, False
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise UserError(f'{p}: params file not found') from None
    except OSError as exc:
        raise UserError(f'{p}: cannot read params file ({exc.strerror})') from None
    except yaml.YAMLError:
        raise UserError(f'{p}: not valid YAML') from None
    if doc is None:
        return None, False
    if not isinstance(doc, dict):
        raise UserError(f'{p}: expected a mapping of fusion parameters')
    ros = [v['ros__parameters'] for v in doc.values()
           if isinstance(v, dict) and isinstance(v.get('ros__parameters'), dict)]
    return (ros[0], True) if ros else (doc, False)


class _Timer:
    """Phase wall times on stderr when VG_TIMING is set (for bench/fusion.py)."""

    def __init__(self) -> None:
        self.on = bool(os.environ.get('VG_TIMING'))
        self.t = time.perf_counter()
        self.parts: list[str] = []

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.parts.append(f'{name} {now - self.t:.2f} s')
        self.t = now

    def done(self) -> None:
        if self.on:
            print('timing: ' + ', '.join(self.parts), file=sys.stderr)


class Progress:
    """A one-line progress bar on stderr, for long bags: the share done, the rate in messages
    (samples) per second and the time left at that rate."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled
        self.t0 = time.monotonic()
        self.last = -1

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        pct = int(100 * done / total)
        if pct == self.last and done < total:
            return
        self.last = pct
        bar = '#' * (pct // 4)
        el = time.monotonic() - self.t0
        rate = done / el if el > 0 else 0.0
        eta = f'ETA {(total - done) / rate:5.0f} s' if rate > 0 and done < total else f'{el:6.1f} s'
        sys.stderr.write(f'\r{self.label} [{bar:<25}] {pct:3d}% {rate / 1e6:5.2f} M msg/s {eta}')
        if done >= total:
            sys.stderr.write('\n')
        sys.stderr.flush()


def resolve_topics(cal: Calibration, bag_topics: dict[str, int], topics: Sequence[str] | None,
                   inp: str) -> list[SensorInput]:
    """The input of each calibration sensor, matched by name (core.topic_match); errors name topic / key."""
    inputs = match_inputs(cal.topics(), [s.name for s in cal.sensors], topics or [], '--topics')
    out = []
    for i, (t, remapped) in enumerate(inputs):
        if t not in bag_topics and '/' + t.lstrip('/') in bag_topics:
            t = '/' + t.lstrip('/')
        if t not in bag_topics:
            avail = ', '.join(sorted(bag_topics)) or 'none'
            where = '--topics' if topics else f'calibration key sensors[{i}].topic'
            raise UserError(f'{inp}: topic {t} ({where}) is not an Imu topic of the bag '
                            f'(Imu topics: {avail})')
        if bag_topics[t] == 0:
            raise UserError(f'{inp}: topic {t} has no messages')
        out.append(SensorInput(t, remapped))
    return out


def fused_series(out: EstimateBatch, topic: str, frame_id: str) -> ImuSeries:
    """The fused estimates as an Imu topic (REP 145: orientation_covariance[0] = -1)."""
    k = len(out)
    # the constant fields as read-only broadcast views: no memory per message, written from one row
    return ImuSeries(topic=topic, frame_id=frame_id, stamp_ns=out.stamp_ns, gyro=out.omega,
                     accel=out.accel, recv_ns=out.stamp_ns, gyro_cov=out.omega_cov.reshape(k, 9),
                     accel_cov=out.accel_cov.reshape(k, 9),
                     orientation=np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (k, 4)),
                     orientation_cov=np.broadcast_to(np.array([-1.0] + [0.0] * 8), (k, 9)))


def bias_series(out: EstimateBatch, cal: Calibration, frames: Sequence[str],
                rate_hz: float = 0.0) -> list[Vector3Series]:
    """Per-sensor bias topics; ``rate_hz`` > 0 keeps the first estimate in each 1/rate interval."""
    sel = slice(None)
    if rate_hz > 0 and len(out):
        bucket = (out.stamp_ns * rate_hz // 1e9).astype(np.int64)
        sel = np.flatnonzero(np.r_[True, np.diff(bucket) != 0])
    return [Vector3Series(topic=BIAS_PREFIX + s.name, frame_id=frames[i], stamp_ns=out.stamp_ns[sel],
                          vector=out.biases[sel, i, :]) for i, s in enumerate(cal.sensors)]


class _Loaded(NamedTuple):
    """What :func:`_load` read: the configuration and the bag's series."""

    cal: Calibration
    params: FusionParams
    inputs: list[SensorInput]      # per calibration sensor: its topic, whether remapped
    series: list[ImuSeries]        # per calibration sensor
    truth: ImuSeries | None        # the bag's /truth/imu, if any
    show: bool                     # progress bars


class _Fused(NamedTuple):
    """What :func:`_fuse` produced."""

    engine: FusionEngine
    fused: dict[str, EstimateBatch]    # 'fused' (and 'fused+smooth'): the table's rows
    final: EstimateBatch               # what is written: the smoothed estimates with --smooth
    elapsed: float                     # s, filter (and smoother)
    pending_rows: Callable[[], list]   # the inputs' table rows (a forked child's)


def _main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == 'predict':
        from virtual_gyro.tools.fuse_predict import predict_main

        return predict_main(argv[1:])
    args = _parse(argv)
    cal, params = _load_config(args)
    _check_paths(args)
    timer = _Timer()
    from virtual_gyro.tools.fuse_stream import fuse_streamed
    if fuse_streamed(args, cal, params, timer):   # a long indexed MCAP bag, piece by piece
        timer.done()
        return 0
    ld = _load(args, cal, params, timer)
    fu = _fuse(args, ld, timer)
    _write(args, ld, fu)
    timer('write')
    _report(args, ld, fu, timer)
    timer('report/plot')
    timer.done()
    return 0


def _parse(argv: list[str]) -> argparse.Namespace:
    args = build_parser().parse_args(argv)
    if not (math.isfinite(args.bias_rate) and args.bias_rate >= 0):
        raise UserError(f'--bias-rate must be >= 0, got {args.bias_rate:g}')
    if not (math.isfinite(args.smooth_block) and args.smooth_block > 0):
        raise UserError(f'--smooth-block must be > 0 s, got {args.smooth_block:g}')
    return args


def _load_config(args: argparse.Namespace) -> tuple[Calibration, FusionParams]:
    cal = load_calibration(args.calibration)
    params = load_params(args.params)
    params.check_calibration(cal, args.params or 'params')
    live = load_live_settings(args.params)
    if args.order == 'receive' and params.reset_on_backwards_s <= live.max_latency_s:
        raise UserError(f'{args.params}: key reset_on_backwards_s: must be > max_latency_s '
                        f'({live.max_latency_s}), got {params.reset_on_backwards_s}')
    return cal, params


def _check_paths(args: argparse.Namespace) -> None:
    """The input exists; the output bag, report and plot can be written (probed before any work)."""
    if not Path(args.inp).exists():
        raise UserError(f'{args.inp}: input bag not found')
    if Path(args.out).absolute() == Path(args.inp).absolute():
        raise UserError(f'{args.out}: output must differ from the input bag')
    check_writable(args.out, 'output bag', directory=False)
    out_p = Path(args.out)
    if out_p.exists() and not out_p.is_dir():
        raise UserError(f'{out_p}: exists and is not a directory (a rosbag2 is a directory)')
    if out_p.is_dir() and any(out_p.iterdir()) and not (out_p / 'metadata.yaml').is_file():
        raise UserError(f'{out_p}: exists and is not a rosbag2 directory; refusing to replace it')
    for opt, what in ((args.report, 'report'), (args.plot, 'plot')):
        if opt:
            check_writable(opt, what)


def _load(args: argparse.Namespace, cal: Calibration, params: FusionParams, timer: _Timer) -> _Loaded:
    """Read the calibration sensors' topics (and the truth topic, if the bag has one)."""
    from virtual_gyro.io.bag import list_imu_topics, read_imu_bag

    bag_topics = list_imu_topics(args.inp)
    inputs = resolve_topics(cal, bag_topics, args.topics, args.inp)
    topics = [s.topic for s in inputs]
    want = topics + ([TRUTH_TOPIC] if TRUTH_TOPIC in bag_topics and TRUTH_TOPIC not in topics else [])
    total = sum(bag_topics[t] for t in want)
    show = not args.no_progress and total > 200_000
    data = read_imu_bag(args.inp, want, progress=show, fields=('stamp', 'gyro', 'accel'))
    timer('read')
    return _Loaded(cal, params, inputs, [data[t] for t in topics], data.get(TRUTH_TOPIC), show)


def _fuse(args: argparse.Namespace, ld: _Loaded, timer: _Timer) -> _Fused:
    """Filter (and smooth) the series; the inputs' table rows start meanwhile in a forked child."""
    cal, params, series = ld.cal, ld.params, ld.series
    engine = FusionEngine(cal, params)
    for i, s in enumerate(series):   # a remapped input: its frame_id is the hint that it is right
        if ld.inputs[i].remapped and s.frame_id and s.frame_id != cal.sensors[i].name:
            engine.warn(f'{s.topic}: frame_id {s.frame_id!r} does not match the calibration '
                        f'(key sensors[{i}].name = {cal.sensors[i].name!r}); fused as remapped')
    pending_rows = start_input_rows(engine, series, ld.truth, curve=bool(args.plot))   # meanwhile
    t0 = time.monotonic()
    if args.order == 'receive':
        out = fuse_receive_order(engine, series, load_live_settings(args.params),
                                 progress=Progress('fuse', ld.show))
    else:
        out = fuse_all(engine, series, progress=Progress('fuse', ld.show), screen_ahead=may_fork())
    timer('filter')
    if len(out) == 0:
        raise UserError(f'{args.inp}: no fused estimate (no sample of the reference sensor '
                        f'{cal.sensors[params.reference_sensor].topic})')
    fused = {'fused': out}
    final = out
    if args.smooth:
        from virtual_gyro.core.smoother import smooth_all
        final = smooth_all(cal, params, series)
        fused['fused+smooth'] = final
    elapsed = time.monotonic() - t0
    if not (np.isfinite(final.omega).all() and np.isfinite(final.omega_cov).all()):
        raise UserError(f'{args.inp}: the filter produced non-finite values; check the calibration')
    return _Fused(engine, fused, final, elapsed, pending_rows)


def _write(args: argparse.Namespace, ld: _Loaded, fu: _Fused) -> None:
    """The output bag: the fused Imu topic and the per-sensor bias topics."""
    from virtual_gyro.io.bag import write_imu_bag

    frames = [s.frame_id for s in ld.series]
    write_imu_bag(args.out, [fused_series(fu.final, args.output_topic, args.frame_id)],
                  vectors=bias_series(fu.final, ld.cal, frames, args.bias_rate), storage=args.storage)


class ReportInput(NamedTuple):
    """What the table and the summary lines are made of (whole-record or streamed run)."""

    engine: FusionEngine
    rows: list                     # the inputs' table rows
    frows: list                    # the fused outputs' rows
    estimates: int                 # estimates written
    elapsed: float                 # s, filter (and smoother)
    coverage: dict[str, float]     # fused output -> share of |error| > 3σ (with a truth topic)
    basis: str                     # the line that says what the table measured
    notes: tuple[str, ...] = ()    # further summary lines (the streamed --smooth's blocks)


def _report(args: argparse.Namespace, ld: _Loaded, fu: _Fused, timer: _Timer) -> None:
    """The table and summary lines (printed unless --quiet), the --report file and the --plot."""
    rows, frows = fu.pending_rows(), fused_rows(fu.engine, fu.fused, ld.truth, bool(args.plot), ld.series)
    timer('table')
    cover = {name: covariance_coverage(o, ld.truth) for name, o in fu.fused.items()} \
        if ld.truth is not None else {}
    basis = report_basis(fu.engine, ld.series, ld.truth).note()
    write_report(args, ReportInput(fu.engine, rows, frows, len(fu.final), fu.elapsed, cover, basis))
    if args.plot:
        _plot(args, ld, fu, rows, frows)


def write_report(args: argparse.Namespace, ri: ReportInput) -> None:
    """The table and summary lines (printed unless --quiet) and the --report file."""
    from virtual_gyro.tools.fusion_report import table_text

    rows, frows = ri.rows, ri.frows
    health = ri.engine.health_record()
    for r, hs in zip(rows, health.sensors, strict=True):
        if hs.exclusions or hs.fault != 'ok':
            r.name = f'{r.name} (excl. {hs.exclusions}×)' if hs.exclusions else f'{r.name} (suspect)'
    text = table_text(rows + frows)
    extra = _summary_lines(args, ri, health)
    if not args.quiet:
        print(text)
        print('\n'.join(e for e in extra if e))
    if args.report:
        md = [f'# fuse_bag report: {args.inp}', '', table_text(rows + frows, markdown=True), '']
        md += [f'- {e}' for e in extra if e]
        health_yaml = yaml.safe_dump(_rounded(health.as_dict()), sort_keys=False)
        md += ['', '## Health', '', '```', health_yaml, '```', '']
        write_text_atomic(args.report, '\n'.join(md))


def _rounded(value):
    """The health record with its floats at 6 significant digits (the report's precision: the last
    digits depend on how the samples were batched)."""
    if isinstance(value, float):
        return float(f'{value:.6g}')
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


def _summary_lines(args: argparse.Namespace, ri: ReportInput, health: EngineHealth) -> list[str]:
    """Below the table: the improvement, the faults, the output and the filter's cost, the 3σ coverage."""
    from virtual_gyro.tools.fusion_report import fault_lines, improvement_line

    extra = [ri.basis, improvement_line(ri.rows, ri.frows[-1])] + fault_lines(health)
    h = health.filter
    extra.append(f'{ri.estimates} estimates on {args.output_topic} -> {args.out}; filter {ri.elapsed:.2f} s '
                 f'({h.fast_epochs} of {h.fast_epochs + h.exact_epochs} epochs on the '
                 f'steady-state fast path); common-mode allowance σ_c = '
                 f'{ri.engine.sigma_c * 180 / math.pi * 3600:.3g} °/h')
    if args.order == 'receive':
        live = load_live_settings(args.params)
        extra.append(f'receive (log-time) order through the live pipeline: publish_ahead '
                     f'{str(live.publish_ahead).lower()}, max_latency_s {live.max_latency_s:g}, '
                     f'sensor_timeout_s {live.sensor_timeout_s:g} (of log time)')
    for name, c in ri.coverage.items():
        extra.append(f'{name}: |error| > 3σ in {100 * c:.2f}% of samples')
    return extra + list(ri.notes)


def _plot(args: argparse.Namespace, ld: _Loaded, fu: _Fused, rows: list, frows: list) -> None:
    """--plot: the reference sensor (body frame, bias removed) and the fused rate (errors, with a truth)."""
    from virtual_gyro.tools.fusion_report import plot_fusion

    engine, final, truth = fu.engine, fu.final, ld.truth
    ref = ld.params.reference_sensor
    s0 = ld.series[ref]
    yb = (s0.gyro - engine.gyro_bias[ref]) @ engine.model.rot[ref].T
    tb = (engine.body_stamp(np.full(len(s0), ref), s0.stamp_ns) - final.stamp_ns[0]) * 1e-9
    to = (final.stamp_ns - final.stamp_ns[0]) * 1e-9
    tt_, yt, err, err_in = None, None, None, None
    if truth is not None:
        tt_ = (truth.stamp_ns - final.stamp_ns[0]) * 1e-9
        yt = truth.gyro
        err = final.omega - interp_truth(truth, final.stamp_ns)
        err_in = yb - interp_truth(truth, engine.body_stamp(np.full(len(s0), ref), s0.stamp_ns))
    plot_fusion(args.plot, rows, frows, tb, yb, to, final.omega, tt_, yt, err, err_in)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``fuse_bag``: one-line errors (exit 2), no tracebacks."""
    return run(_main, PROG, argv)


if __name__ == '__main__':
    sys.exit(main())
