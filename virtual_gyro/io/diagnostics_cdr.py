"""diagnostic_msgs/DiagnosticArray as one little-endian CDR payload, for raw publishing.

fusion_node's 1 Hz report holds ~460 key/value pairs at 16 sensors. Building the message objects
and letting rclpy serialize them took 2–3 ms, a pause of the data path once per second; encoding
the same payload here takes a fraction of that. Layout (XCDR1): Header (int32 sec, uint32 nanosec,
string frame_id), then sequence<DiagnosticStatus> (byte level, string name, string message, string
hardware_id, sequence<KeyValue> (string key, string value)); strings are uint32 length (with the
NUL) + UTF-8 + NUL, every uint32 aligned to 4 from the start of the body.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

from virtual_gyro.io.imu_cdr import ENCAP_LE

_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')
_PAD = (b'', b'\0\0\0', b'\0\0', b'\0')     # to the next multiple of 4, by length mod 4


@dataclass
class Status:
    """One diagnostic_msgs/DiagnosticStatus: level 0 OK, 1 WARN, 2 ERROR, 3 STALE."""

    name: str
    hardware_id: str = ''
    level: int | bytes = 0
    message: str = ''
    values: list[tuple[str, str]] = field(default_factory=list)


@lru_cache(maxsize=4096)
def _string(s: str) -> bytes:
    """A CDR string (cached: the keys and names repeat every report)."""
    b = s.encode('utf-8')
    return _U32.pack(len(b) + 1) + b + b'\0'


@lru_cache(maxsize=4096)
def _string4(s: str) -> bytes:
    """:func:`_string` padded to a multiple of 4 (what follows it is 4-aligned)."""
    b = _string(s)
    return b + _PAD[len(b) % 4]


def encode_diagnostic_array(stamp_ns: int, statuses: Sequence[Status], frame_id: str = '') -> bytes:
    """The CDR payload of a DiagnosticArray stamped ``stamp_ns`` (node clock) with ``statuses``.

    Every string starts 4-aligned, so each is padded to 4 except the one before a status's level
    byte (which has no alignment), after which the name is aligned again."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    out = [ENCAP_LE, _STAMP.pack(sec, nsec), _string4(frame_id), _U32.pack(len(statuses))]
    at = 0                  # position of the next level byte, mod 4
    for st in statuses:
        level = st.level[0] if isinstance(st.level, bytes) else int(st.level)
        out.append(bytes((level,)) + b'\0' * (-(at + 1) % 4))   # the byte, then the name's alignment
        out.append(_string4(st.name))
        out.append(_string4(st.message))
        out.append(_string4(st.hardware_id))
        out.append(_U32.pack(len(st.values)))
        kv = st.values
        out.extend(_string4(k) + _string4(v) for k, v in kv[:-1])
        if kv:
            last = _string(kv[-1][1])
            out.append(_string4(kv[-1][0]) + last)
            at = len(last) % 4
        else:
            at = 0
    return b''.join(out)
