"""fuse_bag's report table rows: each input (body frame) and each fused output, against the truth,
or without one on what fusion_report.table_basis says (a static recording's whole, or the still
stretches of one with motion); the inputs' rows in a forked child while the filter runs."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from virtual_gyro.core.engine import FusionEngine
from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.core.series import ImuSeries
from virtual_gyro.forked import start_child, stop_child


def interp_truth(truth: ImuSeries, stamps: np.ndarray) -> np.ndarray:
    """The truth rate (M, 3) linearly interpolated at ``stamps`` (int64 ns)."""
    if _at_truth_stamps(truth, stamps):
        return np.asarray(truth.gyro, dtype=float)   # what np.interp gives at its own nodes
    t = (truth.stamp_ns - truth.stamp_ns[0]).astype(float)
    q = (np.asarray(stamps) - truth.stamp_ns[0]).astype(float)
    return np.stack([np.interp(q, t, truth.gyro[:, a]) for a in range(3)], axis=1)


def _at_truth_stamps(truth: ImuSeries, stamps: np.ndarray) -> bool:
    """True if ``stamps`` are the truth's own (strictly increasing, finite rates): no interpolation."""
    ts = truth.stamp_ns
    stamps = np.asarray(stamps)
    if stamps.shape != ts.shape or ts.size < 2 or not np.array_equal(stamps, ts):
        return False
    if int(ts[-1]) - int(ts[0]) >= 1 << 53 or not (ts[1:] > ts[:-1]).all():
        return False
    return bool(np.isfinite(truth.gyro).all())


def report_rows(engine: FusionEngine, series: Sequence[ImuSeries], fused: dict[str, EstimateBatch],
                truth: ImuSeries | None, curve: bool = True):
    """Table rows: each input in the body frame (bias removed), then each fused output.

    With a truth topic the statistics are of the error against it (so motion does not enter the
    Allan deviation); without, of the rate itself (a static recording, as in the paper).
    """
    return input_rows(engine, series, truth, curve), fused_rows(engine, fused, truth, curve, series)


def input_rows(engine: FusionEngine, series: Sequence[ImuSeries], truth: ImuSeries | None,
               curve: bool = True) -> list:
    """The table rows of the inputs (see :func:`report_rows`); needs only the calibration."""
    from virtual_gyro.tools.fusion_report import series_stats
    cal = engine.cal
    rows = []
    basis = report_basis(engine, series, truth)
    for i, s in enumerate(series):
        yb = (s.gyro - engine.gyro_bias[i]) @ engine.model.rot[i].T
        body = np.asarray(s.stamp_ns, dtype=np.int64) + engine.offsets_ns[i]   # engine.body_stamp
        err = yb - interp_truth(truth, body) if truth is not None else None
        rows.append(series_stats(cal.sensors[i].name, yb if err is None else err,
                                 1.0 / cal.sensors[i].rate_hz, err, curve)
                    if err is not None else
                    series_stats(cal.sensors[i].name, basis.select(body, yb), 1.0 / cal.sensors[i].rate_hz,
                                 None, curve))
    return rows


def report_basis(engine: FusionEngine, series: Sequence[ImuSeries], truth: ImuSeries | None):
    """What the table measures (fusion_report.table_basis): the truth, the whole or the still stretches."""
    from virtual_gyro.tools.fusion_report import table_basis
    bodies = [(np.asarray(s.stamp_ns, dtype=np.int64) + engine.offsets_ns[i],
               (s.gyro - engine.gyro_bias[i]) @ engine.model.rot[i].T) for i, s in enumerate(series)]
    return table_basis(bodies, truth is not None)


def fused_rows(engine: FusionEngine, fused: dict[str, EstimateBatch], truth: ImuSeries | None,
               curve: bool = True, series: Sequence[ImuSeries] | None = None) -> list:
    """The table rows of the fused outputs (see :func:`report_rows`; ``series``: the inputs, for
    the still stretches of a recording with motion and no truth)."""
    from virtual_gyro.tools.fusion_report import series_stats
    cal = engine.cal
    frows = []
    basis = report_basis(engine, series, truth) if series is not None and truth is None else None
    p = engine.params
    dt = 1.0 / (p.output_rate_hz if p.output_mode == 'rate' else cal.sensors[p.reference_sensor].rate_hz)
    for name, out in fused.items():
        err = out.omega - interp_truth(truth, out.stamp_ns) if truth is not None else None
        y = out.omega if err is not None or basis is None else basis.select(out.stamp_ns, out.omega)
        frows.append(series_stats(name, y if err is None else err, dt, err, curve))
    return frows


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def may_fork() -> bool:
    """Work may go to a forked child: two cores or more, and ``VG_NO_FORK`` unset."""
    return _cores() >= 2 and not os.environ.get('VG_NO_FORK')


def start_input_rows(engine: FusionEngine, series: Sequence[ImuSeries], truth: ImuSeries | None,
                     curve: bool = True) -> Callable[[], list]:
    """:func:`input_rows` in a forked child while this process runs the filter (one core each).

    Returns a function that gives the rows: the child's, or, where fork is not available, a
    single core, or the child failed, computed then and there.
    """
    def here() -> list:
        return input_rows(engine, series, truth, curve)

    if not may_fork():
        return here
    try:
        recv, child = start_child(_send_input_rows, engine, series, truth, curve)
    except (ValueError, OSError):
        return here

    def result() -> list:
        try:
            rows = recv.recv()
        except (EOFError, OSError):
            rows = None
        finally:
            stop_child(recv, child)
        return rows if isinstance(rows, list) else here()

    return result


def _send_input_rows(conn, engine: FusionEngine, series: Sequence[ImuSeries], truth: ImuSeries | None,
                     curve: bool) -> None:
    """The forked child of :func:`start_input_rows`: at the lowest priority, so that it takes
    the cores only when the filter and its screening child leave them idle."""
    try:
        os.nice(19)
        rows = input_rows(engine, series, truth, curve)
    except BaseException:     # the parent computes them itself
        rows = None
    conn.send(rows)
    conn.close()


def covariance_coverage(out: EstimateBatch, truth: ImuSeries) -> float:
    """Share of (sample, axis) with |error| > 3σ (σ from the published covariance)."""
    err = out.omega - interp_truth(truth, out.stamp_ns)
    sig = np.sqrt(np.einsum('kaa->ka', out.omega_cov))
    return float(np.mean(np.abs(err) > 3 * sig))
