"""fusion_node's three ways of publishing, one function each.

- the fused Imu: raw CDR bytes (:func:`~virtual_gyro.io.imu_cdr.encode_imu_one`), one per estimate
  (the data path: no message object is built);
- the per-sensor biases: geometry_msgs/Vector3Stamped message objects, at ``bias_publish_rate_hz``
  of stamp time (:func:`bias_rows` picks the estimates);
- /diagnostics: one raw DiagnosticArray payload
  (:func:`~virtual_gyro.io.diagnostics_cdr.encode_diagnostic_array`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from rclpy.publisher import Publisher

from virtual_gyro.core.estimates import EstimateBatch
from virtual_gyro.io.diagnostics_cdr import Status, encode_diagnostic_array
from virtual_gyro.io.imu_cdr import encode_imu_one


def publish_imu(publish: Callable[[bytes], None], est: EstimateBatch, frame_id: str,
                common_mode: np.ndarray | None) -> np.ndarray:
    """Publish each estimate as a fused Imu, ν − c (c: the zero-rate update's common-mode bias);
    returns the mask of the published ones (an estimate with a non-finite value or a stamp outside
    builtin_interfaces/Time is not publishable)."""
    c = common_mode
    omega = est.omega - c if c is not None else est.omega
    ok = np.ones(len(est), dtype=bool)
    for k in range(len(est)):
        try:
            raw = encode_imu_one(int(est.stamp_ns[k]), frame_id, omega[k], est.accel[k],
                                 est.omega_cov[k], est.accel_cov[k])
        except ValueError:           # a non-finite value, or a stamp outside builtin_interfaces/Time
            ok[k] = False
            continue
        publish(raw)
    return ok


class BiasRows(NamedTuple):
    """The estimates whose biases go out now, and the stamp before which the next call sends none."""

    rows: Sequence[int]
    next_ns: int


def bias_rows(stamp_ns: np.ndarray, rate_hz: float, next_ns: int) -> BiasRows:
    """At ``rate_hz`` > 0 of stamp time: the last estimate once its stamp reaches ``next_ns``;
    at 0: every estimate."""
    if rate_hz <= 0:
        return BiasRows(range(len(stamp_ns)), next_ns)
    if stamp_ns[-1] < next_ns:
        return BiasRows((), next_ns)
    return BiasRows([len(stamp_ns) - 1], int(stamp_ns[-1]) + round(1e9 / rate_hz))


def publish_biases(pubs: Sequence[Publisher], est: EstimateBatch, rows: Sequence[int],
                   frames: Sequence[str]) -> None:
    """Publish the biases of estimates ``rows``: rad/s in each sensor's own frame (``frames[i]``);
    a non-finite one is skipped."""
    for k in rows:
        msg = Vector3Stamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(est.stamp_ns[k]), 1_000_000_000)
        for i, pub in enumerate(pubs):
            b = est.biases[k, i]
            if not np.isfinite(b).all():
                continue
            msg.header.frame_id = frames[i]
            msg.vector.x, msg.vector.y, msg.vector.z = (float(b[0]), float(b[1]), float(b[2]))
            pub.publish(msg)


def publish_diagnostics(pub: Publisher, stamp_ns: int, statuses: Sequence[Status]) -> None:
    """Publish one DiagnosticArray stamped ``stamp_ns`` (node clock) as a raw CDR payload."""
    pub.publish(encode_diagnostic_array(stamp_ns, statuses))
