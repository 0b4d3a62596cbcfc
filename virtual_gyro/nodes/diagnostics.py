"""fusion_node's /diagnostics report, built from plain records: no rclpy, no DDS.

Once a second the node hands :func:`build_statuses` what it knows (the aligner's
:class:`~virtual_gyro.core.align.SensorStats`, the engine's health, its own counters) and the
counters of the previous report; it gets back one status per sensor, one for the filter
(diagnostic_msgs/DiagnosticStatus as :class:`~virtual_gyro.io.diagnostics_cdr.Status`) and the
counters to hand back next time. Rates and "in the last dt s" counts are differences of counters
over dt of the node clock (dt = 0 on the first report and after a clock reset: no rate then).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from virtual_gyro.core.align import SensorStats
from virtual_gyro.core.consistency import KINDS, WARN_KINDS
from virtual_gyro.core.engine_health import EngineHealth, SensorHealth
from virtual_gyro.core.zero_rate import vector_text
from virtual_gyro.io.diagnostics_cdr import Status

#: diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3


@dataclass(frozen=True)
class Counters:
    """The counters as of the previous report (``stamp_ns`` None: there was none)."""

    stamp_ns: int | None
    accepted: tuple[int, ...]
    rejected: tuple[int, ...]
    lost: tuple[int, ...]
    outputs: int = 0

    @staticmethod
    def start(n: int) -> Counters:
        """Before the first report: every counter 0."""
        return Counters(None, (0,) * n, (0,) * n, (0,) * n)


@dataclass(frozen=True)
class NodeState:
    """What the node reports of itself besides the aligner's counters and the engine's health."""

    node_name: str                  # fully qualified: the prefix of every status name
    names: Sequence[str]            # sensor names (calibration order)
    topics: Sequence[str]           # their input topics (each sensor's hardware_id)
    frame_id: str                   # the filter status's hardware_id
    outputs: int                    # fused estimates published
    pending: int                    # samples in the reorder buffer
    resets: int                     # filter resets
    unpublishable: int              # estimates dropped as not publishable (non-finite, bad stamp)
    processing_ns: Sequence[int]    # recent engine call durations (ns)
    executor: str                   # the executor spinning the node
    common_mode_bias: np.ndarray | None     # the zero-rate update's c (rad/s), if any


class Report(NamedTuple):
    """One /diagnostics report and the counters for the next one."""

    statuses: list[Status]
    counters: Counters


def build_statuses(node: NodeState, stats: Sequence[SensorStats], health: EngineHealth, now_ns: int,
                   prev: Counters) -> Report:
    """The statuses of one report at ``now_ns`` (node clock): one per sensor, then the filter's."""
    # (0 after a sim-time reset: no rate for that period)
    dt = (now_ns - prev.stamp_ns) * 1e-9 if prev.stamp_ns is not None else 0.0
    dt = max(dt, 0.0)
    statuses = [_sensor_status(node, i, st, health.sensors[i], now_ns, dt, prev)
                for i, st in enumerate(stats)]
    statuses.append(_filter_status(node, stats, health, dt, prev))
    counters = Counters(now_ns, tuple(st.accepted for st in stats), tuple(st.rejected for st in stats),
                        tuple(st.lost for st in stats), node.outputs)
    return Report(statuses, counters)


def _sensor_status(node: NodeState, i: int, st: SensorStats, h: SensorHealth, now: int, dt: float,
                   prev: Counters) -> Status:
    """Sensor i: stale, not seen yet, excluded or suspect (the filter's verdict), rejected or lost
    samples since the last report, else OK; its counters and the filter's health of it."""
    s = Status(name=f'{node.node_name}: {node.names[i]}', hardware_id=node.topics[i])
    rate = (st.accepted - prev.accepted[i]) / dt if dt > 0 else 0.0
    if not st.active:
        silent = (now - st.last_arrival_ns) * 1e-9
        s.level, s.message = STALE, f'stale: excluded, no message for {silent:.2f} s'
    elif not st.seen:
        s.level, s.message = WARN, 'no message yet'
    elif h.excluded:
        why = h.fault_reason or 'inconsistent with the others'
        s.level, s.message = ERROR, f'excluded by the filter: {why}'
    elif h.suspect:
        s.level = WARN
        s.message = f'suspect: {h.fault_reason or "inconsistent with the others"}'
    elif h.consistency in WARN_KINDS:
        s.level = WARN
        s.message = f'calibration does not fit: {KINDS[h.consistency]}'
    elif st.rejected > prev.rejected[i]:
        s.level = WARN
        s.message = (f'rejected samples in the last {dt:.1f} s: '
                     f'{st.rejected - prev.rejected[i]} (in all {st.late} late, '
                     f'{st.duplicate} duplicate, {st.invalid} invalid)')
    elif st.lost > prev.lost[i]:
        s.level = WARN
        s.message = (f'lost before the node in the last {dt:.1f} s: {st.lost - prev.lost[i]} '
                     f'messages (gaps in the stamps; {st.lost} in all)')
    else:
        s.level, s.message = OK, 'OK'
    kv = {'topic': node.topics[i], 'rate_hz': f'{rate:.2f}',
          'last_stamp': f'{st.last_stamp_ns * 1e-9:.9f}', 'received': st.received,
          'accepted': st.accepted, 'late': st.late, 'duplicate': st.duplicate,
          'invalid': st.invalid, 'lost': st.lost, 'time_jumps': st.jumps, 'exclusions': st.exclusions,
          'active': st.active}
    kv.update({f'filter_{k}': v for k, v in h.as_dict().items() if k not in ('name', 'topic')})
    s.values = key_values(kv)
    return s


def _filter_status(node: NodeState, stats: Sequence[SensorStats], health: EngineHealth, dt: float,
                   prev: Counters) -> Status:
    """The filter: no or one active sensor, sensors excluded by the filter, an unisolated fault,
    unpublishable estimates, else OK; the node's counters and the filter's health."""
    f = Status(name=f'{node.node_name}: filter', hardware_id=node.frame_id)
    out_rate = (node.outputs - prev.outputs) / dt if dt > 0 else 0.0
    active = sum(st.active for st in stats)
    proc = np.array(node.processing_ns) if node.processing_ns else np.zeros(1)
    fkv = {'outputs': node.outputs, 'output_rate_hz': f'{out_rate:.2f}', 'active_sensors': active,
           'pending_samples': node.pending, 'resets': node.resets,
           'lost_messages': sum(st.lost for st in stats),
           'unpublishable_dropped': node.unpublishable,
           'processing_p99_ms': f'{np.percentile(proc, 99) * 1e-6:.3f}', 'executor': node.executor,
           'common_mode_bias': vector_text(node.common_mode_bias)}
    fkv.update(health.filter.as_dict())
    if active == 0:
        f.level, f.message = STALE, 'no active sensor'
    elif active < 2:
        f.level, f.message = WARN, f'only {active} active sensor'
    elif health.filter.excluded_sensors:
        f.level = WARN
        f.message = f'fault: {", ".join(health.filter.excluded_sensors)} excluded by the filter'
    elif health.filter.unisolated_fault:
        f.level, f.message = WARN, 'a fault is detected but cannot be isolated'
    elif health.filter.consistency_warnings:
        f.level, f.message = WARN, health.filter.consistency_warnings[0]
    elif node.unpublishable:
        f.level, f.message = WARN, f'{node.unpublishable} unpublishable estimates dropped'
    else:
        f.level, f.message = OK, f'OK: {active}/{len(node.names)} sensors'
    f.values = key_values(fkv)
    return f


def key_values(d: dict) -> list[tuple[str, str]]:
    """diagnostic_msgs/KeyValue pairs: floats with 6 significant digits, vectors as ``[x, y, z]``."""
    out = []
    for k, v in d.items():
        if isinstance(v, float | np.floating):
            v = f'{float(v):.6g}'
        elif isinstance(v, np.ndarray | list | tuple):
            try:
                v = vector_text(np.asarray(v, dtype=float))
            except (TypeError, ValueError):          # e.g. a list of messages or names
                v = '; '.join(str(x) for x in v)
        out.append((str(k), str(v)))
    return out
