"""``calibration_node``: Allan-variance noise identification of an IMU array, bag -> YAML.

    calibration_node BAG [--topics T ...] [--output cal.yaml] [--plot allan.png]
                     [--kalibr-dir DIR] [--start S --end S] [--terms Q,N,B,K,R]

The command line: it checks the options, reads the bag's Imu topics (ground truth and empty
topics left out, the ``--start``/``--end`` window cut), runs the pipeline
(:func:`virtual_gyro.tools.calibrate.calibrate`, no bag needed) and writes the YAML, the Kalibr
files, the plot and the table (:mod:`virtual_gyro.tools.calibration_report`).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from virtual_gyro.atomic import check_writable
from virtual_gyro.cli import run
from virtual_gyro.core.calibration import save_calibration
from virtual_gyro.core.ieee952 import parse_terms
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.errors import UserError
from virtual_gyro.tools.calibrate import PROG, CalibrationRun, calibrate
from virtual_gyro.tools.calibrate_stream import NeedsWholeRecording, calibrate_stream
from virtual_gyro.tools.calibration_report import format_report, write_kalibr

#: Imu topics under this prefix are ground truth (``simulate``), not sensors
TRUTH_PREFIX = '/truth/'
#: recordings of at least this many sensor messages are streamed when they can be (about 380 MB read whole)
STREAM_MIN_MESSAGES = 2_000_000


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
    ap.add_argument('--read', choices=('auto', 'stream', 'whole'), default='auto',
                    help='stream: one pass in bounded memory when the recording allows it (static, regular '
                         'stamps, one clock); whole: hold the recording; auto (default): stream from '
                         f'{STREAM_MIN_MESSAGES:,} messages')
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
    terms = _check_options(args)
    preload = None
    if args.plot is not None:  # import matplotlib while the bag is read (numpy releases the GIL)
        preload = threading.Thread(target=_import_plotting, daemon=True)
        preload.start()
    cr = _streamed(args, terms)
    if cr is None:
        series, show = _read_sensors(args)
        series = _window(series, args)
        bar = _ProgressBar(len(series)) if show else None
        cr = calibrate(series, terms=terms, source=_source(args), echo=True,
                       progress=bar.step if bar else None)
        if bar is not None:
            bar.close()
    _write_outputs(cr, args, preload)
    if not args.quiet:
        print(format_report(cr))
        if args.output:
            print(f'\nwrote {args.output}')
    return 0


# ---------------------------------------------------------------------------- the steps

def _check_options(args: argparse.Namespace) -> tuple[str, ...] | None:
    """Every option checked, and every output found writable, before the bag is read; the
    ``--terms`` parsed (None: all)."""
    try:
        terms = parse_terms(args.terms) if args.terms else None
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
    return terms


def _read_sensors(args: argparse.Namespace) -> tuple[list[ImuSeries], bool]:
    """The bag's sensor topics with messages (ground truth left out unless named in
    ``--topics``), and whether to show progress bars."""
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
    return series, show


def _sensor_counts(args: argparse.Namespace, counts: dict[str, int]) -> dict[str, int]:
    """Topic → message count of the sensors to analyse (ground truth left out unless named)."""
    if args.topics is not None:
        return {t: counts[t] for t in dict.fromkeys(args.topics) if t in counts}
    return {t: c for t, c in counts.items() if not t.startswith(TRUTH_PREFIX)}


def _streamed(args: argparse.Namespace, terms: tuple[str, ...] | None) -> CalibrationRun | None:
    """The calibration in one streamed pass (:mod:`virtual_gyro.tools.calibrate_stream`) for a long
    recording (``STREAM_MIN_MESSAGES``) that it covers; None: read the bag whole."""
    from virtual_gyro.io.bag import list_imu_topics, stream_imu_bag, streams

    if args.read == 'whole' or args.start is not None or args.end is not None:
        return None
    counts = list_imu_topics(args.bag)
    want = _sensor_counts(args, counts)
    if args.topics is not None and len(want) < len(set(args.topics)):
        return None   # (the whole read names the missing topic)
    total = sum(want.values())
    if (args.read == 'auto' and total < STREAM_MIN_MESSAGES) or 0 in want.values():
        return None
    if not streams(args.bag):
        if args.read == 'stream':
            print(f'{PROG}: note: {args.bag}: not an indexed MCAP bag: reading it whole', file=sys.stderr)
        return None
    if args.topics is None:
        for t in counts:
            if t.startswith(TRUTH_PREFIX):
                print(f'{PROG}: note: {t}: ground truth topic, not a sensor; skipped (name it in --topics '
                      'to analyse it)', file=sys.stderr)
    bar = _message_bar(total, 'calibration: read + Allan sums', args.progress)
    try:
        cr = calibrate_stream(stream_imu_bag(args.bag, list(want), fields=('stamp', 'gyro', 'accel')), want,
                              terms=terms, source=_source(args), echo=True,
                              advance=bar.update if bar is not None else None)
    except NeedsWholeRecording as exc:
        print(f'{PROG}: note: {exc}: reading the bag whole (memory grows with the recording)',
              file=sys.stderr)
        return None
    finally:
        if bar is not None:
            bar.close()
    return cr


def _message_bar(total: int, desc: str, forced: bool):
    """A tqdm bar over messages (rate in messages/s and ETA), or None without a TTY (unless forced)."""
    if not (forced or sys.stderr.isatty()):
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit='msg', unit_scale=True, file=sys.stderr, leave=False)


def _window(series: list[ImuSeries], args: argparse.Namespace) -> list[ImuSeries]:
    """The messages between ``--start`` and ``--end`` (seconds after the first stamp of all)."""
    if args.start is None and args.end is None:
        return series
    first = min(int(s.stamp_ns[0]) for s in series)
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
    if not cut:
        raise UserError(f'{args.bag}: no messages between --start and --end')
    return cut


class _ProgressBar:
    """The analysis steps on a tqdm bar: two per sensor and one (the shared-grid path takes fewer)."""

    def __init__(self, n_series: int) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=2 * n_series + 1, desc='calibration', file=sys.stderr, leave=False)

    def step(self, label: str) -> None:
        self.bar.set_postfix_str(label, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.update(self.bar.total - self.bar.n)
        self.bar.close()


def _source(args: argparse.Namespace) -> dict:
    """The document's ``source``: the bag, and the window asked for."""
    source = {'bag': str(Path(args.bag).absolute())}
    if args.start is not None:
        source['start_offset_s'] = float(args.start)
    if args.end is not None:
        source['end_offset_s'] = float(args.end)
    return source


def _write_outputs(cr: CalibrationRun, args: argparse.Namespace, preload: threading.Thread | None) -> None:
    """The calibration YAML, the Kalibr files and the plot; a failed write is a one-line error."""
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


if __name__ == '__main__':
    sys.exit(main())
