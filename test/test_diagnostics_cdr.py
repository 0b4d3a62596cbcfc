"""The node's raw DiagnosticArray payload has rclpy's own layout and decodes back.

(rclpy's serializer leaves its alignment padding unset, so the bytes are compared field by field
through rclpy's deserializer, and by length.)"""

from __future__ import annotations

import pytest

rclpy_serialization = pytest.importorskip('rclpy.serialization')
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402

from virtual_gyro.io.diagnostics_cdr import Status, encode_diagnostic_array  # noqa: E402

CASES = [
    [],
    [Status('n: a', 'hw', DiagnosticStatus.OK, 'OK', [])],
    [Status('n: imu0', '/imu0/data', DiagnosticStatus.WARN, 'lost 3', [('rate_hz', '400.00'), ('x', '')]),
     Status('n: imu1 é', '', DiagnosticStatus.STALE, 'stale: excluded, no message for 0.50 s',
            [('k' * i, 'v' * (7 - i)) for i in range(8)]),
     Status('f', 'base_link', 2, '', [('abc', 'de')]),
     Status('g', 'h', DiagnosticStatus.ERROR, 'm', [])],
]


@pytest.mark.parametrize('statuses', CASES)
def test_raw_diagnostics_equal_rclpy_serialization(statuses) -> None:
    stamp_ns = 1_700_000_123_456_789_012
    raw = encode_diagnostic_array(stamp_ns, statuses)
    msg = DiagnosticArray()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    for st in statuses:
        lv = st.level if isinstance(st.level, bytes) else bytes((st.level,))
        msg.status.append(DiagnosticStatus(level=lv, name=st.name, message=st.message,
                                           hardware_id=st.hardware_id,
                                           values=[KeyValue(key=k, value=v) for k, v in st.values]))
    assert len(raw) == len(rclpy_serialization.serialize_message(msg))
    back = rclpy_serialization.deserialize_message(raw, DiagnosticArray)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == divmod(stamp_ns, 1_000_000_000)
    assert back.status == msg.status
