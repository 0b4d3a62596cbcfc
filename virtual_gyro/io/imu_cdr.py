"""Fixed-layout CDR codec for sensor_msgs/Imu and geometry_msgs/Vector3Stamped (pure numpy).

A ROS 2 message serialized as XCDR1 (plain CDR) starts with a 4-byte encapsulation header
(``00 01`` little-endian, ``00 00`` big-endian, then 2 option bytes). Alignment is relative to the
byte after that header. For a stamped message the body is::

    int32 sec | uint32 nanosec | uint32 n | frame_id (n bytes, NUL included) | pad to 8 | float64 ...

so once ``n`` is known the layout is fixed and many payloads decode through one numpy structured
view. Payloads that do not fit the layout are handed to a caller-given ``fallback`` (the bag
module passes rosbags' generic deserializer), keeping this module free of rosbags.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from virtual_gyro.core.series import ImuSeries, Vector3Series

ENCAP_LE = b'\x00\x01\x00\x00'  # CDR_LE (XCDR1 little-endian)
ENCAP_BE = b'\x00\x00\x00\x00'  # CDR_BE (XCDR1 big-endian)
_ID_LE = 0x0100  # first two bytes 00 01 read as a little-endian uint16
_ID_BE = 0x0000

#: float64 fields after the header, in wire order: (name, count)
IMU_FIELDS: tuple[tuple[str, int], ...] = (
    ('orientation', 4), ('orientation_cov', 9), ('gyro', 3), ('gyro_cov', 9),
    ('accel', 3), ('accel_cov', 9))
VECTOR3_FIELDS: tuple[tuple[str, int], ...] = (('vector', 3),)

Fields = Sequence[tuple[str, int]]
_HEAD = 4 + 12  # encapsulation + sec + nanosec + string length


def _align8(x: int) -> int:
    return (x + 7) & ~7


def _body_start(strlen: int) -> int:
    """Offset (from payload start) of the first float64 for a frame_id length field ``strlen``."""
    return 4 + _align8(12 + strlen)


def payload_size(strlen: int, fields: Fields = IMU_FIELDS) -> int:
    """Payload size in bytes for a frame_id length field ``strlen`` (NUL included)."""
    return _body_start(strlen) + 8 * sum(c for _, c in fields)


def stamped_dtype(size: int, fields: Fields = IMU_FIELDS, *, big_endian: bool = False,
                  offset: int = 0, itemsize: int | None = None) -> np.dtype:
    """Structured dtype of a ``size``-byte stamped payload placed ``offset`` bytes into an item.

    ``frame`` covers the string bytes plus the alignment padding (uint8). ``itemsize``
    defaults to ``offset + size`` (lets a writer prepend e.g. an MCAP record header).
    """
    return _dtype(int(size), tuple(fields), bool(big_endian), int(offset),
                  int(itemsize) if itemsize is not None else int(offset + size))


@lru_cache(maxsize=256)
def _dtype(size: int, fields: tuple, big_endian: bool, offset: int, itemsize: int) -> np.dtype:
    e = '>' if big_endian else '<'
    body = size - 8 * sum(c for _, c in fields)
    if body < _HEAD or (body - 4) % 8:
        raise ValueError(f'{size}-byte payload does not fit the stamped layout')
    names = ['encap', 'sec', 'nanosec', 'strlen', 'frame']
    formats: list = [('u1', (4,)), e + 'i4', e + 'u4', e + 'u4', ('u1', (body - _HEAD,))]
    offsets = [0, 4, 8, 12, 16]
    pos = body
    for name, count in fields:
        names.append(name)
        formats.append((e + 'f8', (count,)))
        offsets.append(pos)
        pos += 8 * count
    return np.dtype({'names': names, 'formats': formats, 'offsets': [offset + o for o in offsets],
                     'itemsize': itemsize})


def fixed_dtype(size: int, fields: Fields = IMU_FIELDS) -> np.dtype | None:
    """The little-endian :func:`stamped_dtype` for a ``size``-byte payload, or None if no fixed layout fits.

    Up to 3 trailing padding bytes (some serializers pad the payload to 4) are tolerated, as rosbags does.
    """
    body = size - 8 * sum(c for _, c in fields)
    r = (body - 4) % 8
    if body - r < _HEAD or r > 3:
        return None
    return stamped_dtype(size - r, fields, itemsize=size)


@dataclass
class Decoded:
    """Fields of a batch of stamped messages, in input order.

    ``frame_ids`` holds the distinct frame ids and ``frame_index`` (M,) indexes into it.
    ``values`` maps each float64 field name (e.g. ``gyro``) to an (M, count) array.
    """

    stamp_ns: np.ndarray
    frame_ids: list[str]
    frame_index: np.ndarray
    values: dict[str, np.ndarray]

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def _decode_strings(frames: np.ndarray, strlen: np.ndarray, index_out: np.ndarray | None = None
                    ) -> tuple[list[str], np.ndarray]:
    """Distinct frame ids and per-row index from (k, w) uint8 string regions (NUL and padding masked)."""
    k, w = frames.shape
    index = np.zeros(k, dtype=np.intp) if index_out is None else index_out
    if w == 0 or k == 0:
        index[:] = 0
        return [''], index
    n = strlen - 1  # characters before the NUL
    if (n == n[0]).all():
        m = max(int(n[0]), 0)
        head = frames[:, :m]
        if (head == head[0]).all():  # the usual case: one frame_id for the whole batch
            index[:] = 0
            return [bytes(head[0]).decode('utf-8', errors='replace')], index
    masked = np.where(np.arange(w)[None, :] < n[:, None], frames, 0).astype(np.uint8)
    as_bytes = np.ascontiguousarray(masked).view(f'S{w}').ravel()
    uniq, inverse = np.unique(as_bytes, return_inverse=True)
    index[:] = inverse.ravel()
    return [u.decode('utf-8', errors='replace') for u in uniq.tolist()], index


def _layout_of(dt: np.dtype, fields: Fields) -> tuple[int, int, int]:
    """(offset, payload size, body start) of a :func:`stamped_dtype`."""
    off = dt.fields['encap'][1]
    last, count = fields[-1]
    size = dt.fields[last][1] + 8 * count - off
    return off, size, dt.fields[fields[0][0]][1] - off


def kept_fields(fields: Fields, keep: Sequence[str] | None) -> list[tuple[str, int]]:
    """The float64 fields of ``fields`` named in ``keep`` (None: all), in wire order."""
    return list(fields) if keep is None else [(n, c) for n, c in fields if n in keep]


def decode_view(view_le: np.ndarray, fields: Fields = IMU_FIELDS, out: Decoded | None = None,
                keep: Sequence[str] | None = None) -> tuple[Decoded, np.ndarray]:
    """Decode a 1-D array viewed with a little-endian :func:`stamped_dtype` (any offset/itemsize).

    ``fields`` is the wire layout; only the float64 fields named in ``keep`` (None: all; with
    ``out``: those of ``out.values``) are copied out.

    Big-endian rows (encapsulation ``00 00``) are re-read through the byte-swapped dtype. Returns the
    decoded rows and a boolean mask of the rows that fit the fixed layout: rows outside it are
    dropped, or, when ``out`` (preallocated arrays of the same length) is given, left for the caller
    to overwrite with the generic decoder.
    """
    dt_le = view_le.dtype
    off, size, body = _layout_of(dt_le, fields)
    k = view_le.shape[0]
    if out is not None and k:
        fast = _decode_uniform(view_le, out, body)
        if fast is not None:
            return fast
    encap = view_le['encap']
    e0, e1 = encap[:, 0], encap[:, 1]
    little = (e0 == 0) & (e1 == 1)
    if out is None:
        out = Decoded(np.empty(k, dtype=np.int64), [], np.empty(k, dtype=np.intp),
                      {name: np.empty((k, c)) for name, c in kept_fields(fields, keep)})
    stamp, vals = out.stamp_ns, out.values
    if little.all():
        big = np.zeros(k, dtype=bool)
        parts = [(None, view_le)]
    else:
        big = (e0 == 0) & (e1 == 0)
        view_be = view_le.view(_dtype(size, tuple(fields), True, off, dt_le.itemsize))
        parts = [(little, view_le), (big, view_be)]
    strlen = np.empty(k, dtype=np.int64)
    for sel, view in parts:
        if sel is None:
            part, sel = view, slice(None)
        elif not sel.any():
            continue
        else:
            part = view[sel]
        if isinstance(sel, slice):
            np.multiply(part['sec'].astype(np.int64), 1_000_000_000, out=stamp)
            stamp += part['nanosec']
        else:
            stamp[sel] = part['sec'].astype(np.int64) * 1_000_000_000 + part['nanosec']
        strlen[sel] = part['strlen']
        for name, v in vals.items():
            v[sel] = part[name]
    ok = little | big
    # the string length must give exactly this body offset (else the layout is different)
    ok &= ((12 + strlen + 7) & ~7) + 4 == body
    frames = view_le['frame']
    if ok.all():
        names, _ = _decode_strings(frames, strlen, out.frame_index)
        return Decoded(stamp, names, out.frame_index, vals), ok
    keep = np.flatnonzero(ok)
    if not keep.size:
        out.frame_index[:] = 0
        return Decoded(stamp, [''], out.frame_index, vals), ok
    names, idx = _decode_strings(frames[keep], strlen[keep])
    out.frame_index[:] = 0
    out.frame_index[keep] = idx
    return Decoded(stamp, names, out.frame_index, vals), ok


@lru_cache(maxsize=256)
def _raw_dtype(dt_le: np.dtype, names: tuple[str, ...]) -> np.dtype:
    """The float fields ``names`` of ``dt_le`` items as raw bytes (void items of their size)."""
    return np.dtype({'names': list(names), 'formats': [f'V{dt_le.fields[n][0].itemsize}' for n in names],
                     'offsets': [dt_le.fields[n][1] for n in names], 'itemsize': dt_le.itemsize})


@lru_cache(maxsize=256)
def _probe_dtype(dt_le: np.dtype, words: int) -> np.dtype | None:
    """The encapsulation id (u16) and the first ``words`` u64 of the frame_id region of ``dt_le``
    items (None if they would not fit in an item)."""
    off = dt_le.fields['encap'][1]
    if off + 16 + 8 * words > dt_le.itemsize:
        return None
    return np.dtype({'names': ['id', 'head'], 'formats': ['<u2', ('<u8', (words,))],
                     'offsets': [off, off + 16], 'itemsize': dt_le.itemsize})


def _decode_uniform(view_le: np.ndarray, out: Decoded, body: int) -> tuple[Decoded, np.ndarray] | None:
    """:func:`decode_view` for the usual batch (all little-endian, one frame_id of at most 31
    bytes): a few whole-array checks instead of the per-row masks; None when the batch is not
    like that (the general code then decodes it)."""
    strlen = view_le['strlen']
    s0 = int(strlen[0])
    if not 1 <= s0 <= 32 or ((12 + s0 + 7) & ~7) + 4 != body:
        return None
    words = (s0 + 7) // 8
    pdt = _probe_dtype(view_le.dtype, words)
    if pdt is None:
        return None
    probe = view_le.view(pdt)
    if not ((probe['id'] == _ID_LE).all() and (strlen == s0).all()):
        return None
    head = probe['head']                        # (k, words): the characters and the NUL, then more
    mask = np.full(words, np.uint64(0xFFFF_FFFF_FFFF_FFFF))
    if s0 % 8:
        mask[-1] = np.uint64((1 << (8 * (s0 % 8))) - 1)
    first = head[0] & mask
    if not ((head & mask) == first).all():
        return None
    stamp = out.stamp_ns
    np.multiply(view_le['sec'], np.int64(1_000_000_000), out=stamp)
    stamp += view_le['nanosec']
    raw = view_le.view(_raw_dtype(view_le.dtype, tuple(out.values)))
    for name, v in out.values.items():
        if v.flags.c_contiguous:        # the bytes as they are (a float copy of unaligned rows is slower)
            v.view(raw.dtype[name]).reshape(v.shape[0])[...] = raw[name]
        else:
            v[...] = view_le[name]
    out.frame_index[:] = 0
    name = first.astype('<u8').tobytes()[:s0 - 1].decode('utf-8', errors='replace')
    return Decoded(stamp, [name], out.frame_index, out.values), np.ones(view_le.shape[0], dtype=bool)


def decode_groups(view_le: np.ndarray, group: np.ndarray, first: np.ndarray, fields: Fields,
                  keep: Sequence[str]) -> tuple[np.ndarray, dict[str, np.ndarray], list[str]] | None:
    """:func:`_decode_uniform` for the rows of several topics at once (a chunk of an MCAP bag):
    ``group`` (K,) each row's topic, ``first`` a row of each. Stamps (K,), the ``keep`` float fields
    (K, count) and each topic's frame_id, where every row is little-endian with the fixed layout
    and each topic has one frame_id of at most 31 bytes; None otherwise (decode topic by topic)."""
    off, size, body = _layout_of(view_le.dtype, fields)
    strlen = view_le['strlen'].astype(np.int64)
    if not ((strlen >= 1) & (strlen <= 32) & ((((12 + strlen + 7) & ~7) + 4) == body)).all():
        return None
    words = (int(strlen.max()) + 7) // 8
    pdt = _probe_dtype(view_le.dtype, words)
    if pdt is None:
        return None
    probe = view_le.view(pdt)
    masked = probe['head'] & _byte_masks(words)[strlen]            # each row's characters and NUL
    ref = first[group]
    same = (strlen == strlen[ref]).all() and (masked == masked[ref]).all()
    if not ((probe['id'] == _ID_LE).all() and same):
        return None
    stamp = np.empty(strlen.size, np.int64)
    np.multiply(view_le['sec'], np.int64(1_000_000_000), out=stamp)
    stamp += view_le['nanosec']
    raw = view_le.view(_raw_dtype(view_le.dtype, tuple(keep)))
    vals = {}
    for name in keep:
        v = vals[name] = np.empty((strlen.size, view_le.dtype.fields[name][0].shape[0]))
        v.view(raw.dtype[name]).reshape(strlen.size)[...] = raw[name]
    names = [masked[r].astype('<u8').tobytes()[:int(strlen[r]) - 1].decode('utf-8', errors='replace')
             for r in first.tolist()]
    return stamp, vals, names


@lru_cache(maxsize=8)
def _byte_masks(words: int) -> np.ndarray:
    """(33, words) uint64: for a string region of s ≤ 32 bytes, the mask of its first s bytes."""
    out = np.zeros((33, words), dtype=np.uint64)
    for s_ in range(33):
        for w in range(words):
            nb = min(max(s_ - 8 * w, 0), 8)
            out[s_, w] = np.uint64((1 << (8 * nb)) - 1)
    return out


def decode_rows(rows: np.ndarray, fields: Fields = IMU_FIELDS,
                keep: Sequence[str] | None = None) -> tuple[Decoded, np.ndarray]:
    """Decode a (k, size) uint8 array holding one payload per row; see :func:`decode_view`."""
    rows = np.ascontiguousarray(rows)
    dt = fixed_dtype(rows.shape[1], fields)
    if dt is None:
        raise ValueError(f'{rows.shape[1]}-byte payloads do not fit the fixed layout')
    return decode_view(rows.view(dt).reshape(rows.shape[0]), fields, keep=keep)


def decode_generic(payloads: Sequence[bytes], fallback: Callable[[bytes], tuple] | None,
                   fields: Fields = IMU_FIELDS, keep: Sequence[str] | None = None) -> Decoded:
    """Decode payloads one by one with ``fallback(raw) -> (stamp_ns, frame_id, {field: values})``."""
    if fallback is None:
        raise ValueError('payload does not fit the fixed CDR layout and no fallback decoder was given')
    k = len(payloads)
    stamp = np.empty(k, dtype=np.int64)
    out = {name: np.empty((k, c)) for name, c in kept_fields(fields, keep)}
    frame_list: list[str] = []
    for i, raw in enumerate(payloads):
        st, frame, vals = fallback(raw)
        stamp[i] = st
        frame_list.append(frame)
        for name, v in out.items():
            v[i] = vals[name]
    names = sorted(set(frame_list))
    lookup = {n: i for i, n in enumerate(names)}
    index = np.array([lookup[f] for f in frame_list], dtype=np.intp)
    return Decoded(stamp, names or [''], index, out)


def concat_decoded(parts: Sequence[Decoded], fields: Fields = IMU_FIELDS,
                   keep: Sequence[str] | None = None) -> Decoded:
    """Concatenate decoded batches (frame-id tables merged)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return Decoded(np.zeros(0, np.int64), [''], np.zeros(0, np.intp),
                       {n: np.zeros((0, c)) for n, c in kept_fields(fields, keep)})
    if len(parts) == 1:
        return parts[0]
    names = sorted({n for p in parts for n in p.frame_ids})
    lookup = {n: i for i, n in enumerate(names)}
    index = np.concatenate([np.array([lookup[n] for n in p.frame_ids], dtype=np.intp)[p.frame_index]
                            for p in parts])
    return Decoded(np.concatenate([p.stamp_ns for p in parts]), names, index,
                   {n: np.concatenate([p.values[n] for p in parts]) for n in parts[0].values})


def take_decoded(d: Decoded, sel: np.ndarray) -> Decoded:
    """Rows ``sel`` of a decoded batch (index array or mask)."""
    return Decoded(d.stamp_ns[sel], d.frame_ids, d.frame_index[sel], {n: v[sel] for n, v in d.values.items()})


def decode_batch(payloads: Sequence[bytes | memoryview], fields: Fields = IMU_FIELDS, *,
                 fallback: Callable[[bytes], tuple] | None = None,
                 keep: Sequence[str] | None = None) -> Decoded:
    """Decode many stamped payloads: group by size, one numpy view per group, fallback for the rest.

    Only the float64 fields named in ``keep`` (None: all of ``fields``) are decoded."""
    k = len(payloads)
    sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=k)
    if k == 0:
        return concat_decoded([], fields, keep)
    order_parts: list[np.ndarray] = []
    parts: list[Decoded] = []
    for size in np.unique(sizes).tolist():
        idx = np.flatnonzero(sizes == size)
        if fixed_dtype(size, fields) is not None:
            if idx.size == k:
                blob = b''.join(payloads)
            else:
                blob = b''.join([payloads[i] for i in idx.tolist()])
            rows = np.frombuffer(blob, dtype=np.uint8).reshape(idx.size, size)
            dec, ok = decode_rows(rows, fields, keep)
            parts.append(dec if ok.all() else take_decoded(dec, ok))
            order_parts.append(idx[ok])
            bad = idx[~ok]
        else:
            bad = idx
        if bad.size:
            parts.append(decode_generic([bytes(payloads[i]) for i in bad.tolist()], fallback, fields, keep))
            order_parts.append(bad)
    merged = concat_decoded(parts, fields, keep)
    order = np.concatenate(order_parts)
    if np.array_equal(order, np.arange(k)):
        return merged
    inv = np.empty(k, dtype=np.intp)
    inv[order] = np.arange(k)
    return take_decoded(merged, inv)


#: what an Imu field that was not decoded reads as (REP 145: no orientation; unknown covariances)
_IMU_DEFAULTS = {'orientation': (0.0, 0.0, 0.0, 1.0), 'orientation_cov': (-1.0,) + (0.0,) * 8,
                 'gyro_cov': (0.0,) * 9, 'accel_cov': (0.0,) * 9}


def decoded_to_imu(d: Decoded, topic: str, recv_ns: np.ndarray | None = None) -> ImuSeries:
    """An :class:`ImuSeries` from decoded Imu fields (see :func:`imu_from_values`)."""
    counts = np.bincount(d.frame_index, minlength=len(d.frame_ids)) if len(d) else np.ones(1, int)
    frame_id = d.frame_ids[int(np.argmax(counts))]
    frame_ids = None
    if len(d) and (counts > 0).sum() > 1:
        frame_ids = [d.frame_ids[i] for i in d.frame_index.tolist()]
    return imu_from_values(topic, frame_id, d.stamp_ns, recv_ns, d.values, frame_ids)


def imu_from_values(topic: str, frame_id: str, stamp_ns: np.ndarray, recv_ns: np.ndarray | None,
                    values: dict[str, np.ndarray], frame_ids: list[str] | None = None) -> ImuSeries:
    """An :class:`ImuSeries` of these decoded fields: the ones not given are read-only broadcast
    views of :data:`_IMU_DEFAULTS` (no memory per message); gyro and accel must be present."""
    v = dict(values)
    for name, default in _IMU_DEFAULTS.items():
        if name not in v:
            v[name] = np.broadcast_to(np.array(default), (len(stamp_ns), len(default)))
    s = ImuSeries(topic=topic, frame_id=frame_id, stamp_ns=stamp_ns, gyro=v['gyro'], accel=v['accel'],
                  recv_ns=recv_ns, orientation=v['orientation'], orientation_cov=v['orientation_cov'],
                  gyro_cov=v['gyro_cov'], accel_cov=v['accel_cov'])
    s.frame_ids = frame_ids
    return s


def decode_imu_batch(payloads: Sequence[bytes | memoryview], *, topic: str = '',
                     recv_ns: np.ndarray | None = None,
                     fallback: Callable[[bytes], tuple] | None = None) -> ImuSeries:
    """Decode sensor_msgs/Imu CDR payloads into an :class:`ImuSeries` (input order kept).

    ``fallback(raw) -> (stamp_ns, frame_id, {field: values})`` decodes payloads outside the fixed layout.
    """
    return decoded_to_imu(decode_batch(payloads, IMU_FIELDS, fallback=fallback), topic, recv_ns)


def decode_vector3_batch(payloads: Sequence[bytes | memoryview], *, topic: str = '',
                         fallback: Callable[[bytes], tuple] | None = None) -> Vector3Series:
    """Decode geometry_msgs/Vector3Stamped CDR payloads into a :class:`Vector3Series`."""
    d = decode_batch(payloads, VECTOR3_FIELDS, fallback=fallback)
    counts = np.bincount(d.frame_index, minlength=len(d.frame_ids)) if len(d) else np.ones(1, int)
    return Vector3Series(topic=topic, frame_id=d.frame_ids[int(np.argmax(counts))], stamp_ns=d.stamp_ns,
                         vector=d.values['vector'])


# ----------------------------------------------------------------------------------------- single message
_ONE = {e: struct.Struct(e + 'iII') for e in '<>'}
# gyro and accel, skipping orientation (+ covariance) and the gyro covariance
_GYRO_ACCEL = {e: struct.Struct(e + f'{8 * 13}x3d{8 * 9}x3d') for e in '<>'}


#: bytes of the Imu's float64 fields (after the header and its padding)
_IMU_VALUES = 8 * sum(c for _, c in IMU_FIELDS)


def decode_imu_one(raw: bytes | memoryview, read_frame: bool = True
                   ) -> tuple[int, str, tuple[float, ...], tuple[float, ...]]:
    """Decode one sensor_msgs/Imu CDR payload: ``(stamp_ns, frame_id, gyro(3), accel(3))``
    (frame_id '' unless ``read_frame``: the node reads it from a topic's first message only).

    For single messages (the live node's raw subscriptions: plain tuples, the cheapest to hand
    on). Raises ValueError if the payload is not plain CDR or does not match the Imu layout.
    """
    size = len(raw)
    if size < _HEAD + 296 or raw[0] != 0 or raw[1] > 1:
        raise ValueError('not a plain-CDR sensor_msgs/Imu payload')
    e = '>' if raw[1] == 0 else '<'
    sec, nsec, strlen = _ONE[e].unpack_from(raw, 4)
    start = _body_start(strlen)
    if not 0 <= size - start - _IMU_VALUES <= 3:  # up to 3 trailing padding bytes, as rosbags accepts
        raise ValueError('not a plain-CDR sensor_msgs/Imu payload')
    v = _GYRO_ACCEL[e].unpack_from(raw, start)
    frame = bytes(raw[16:16 + max(strlen - 1, 0)]).decode('utf-8', errors='replace') if read_frame else ''
    return sec * 1_000_000_000 + nsec, frame, v[:3], v[3:]


# ----------------------------------------------------------------------------------------- encoding
def split_stamp(stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """builtin_interfaces/Time (sec int32, nanosec uint32) from int64 ns; ValueError if out of range."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    sec, nsec = np.divmod(stamp_ns, 1_000_000_000)
    if sec.size and (sec.min() < -2**31 or sec.max() >= 2**31):
        raise ValueError('stamp does not fit builtin_interfaces/Time (int32 seconds)')
    return sec, nsec


def fill_stamped(arr: np.ndarray, stamp_ns: np.ndarray, frame_id: str, values: dict[str, np.ndarray]) -> None:
    """Fill a structured array of :func:`stamped_dtype` (little-endian) with one frame_id."""
    fb = frame_id.encode('utf-8')
    w = arr.dtype.fields['frame'][0].shape[0]
    if len(fb) + 1 > w:
        raise ValueError(f'frame_id {frame_id!r} does not fit this layout')
    arr['encap'] = np.frombuffer(ENCAP_LE, dtype=np.uint8)
    sec, nsec = split_stamp(stamp_ns)
    arr['sec'] = sec
    arr['nanosec'] = nsec
    arr['strlen'] = len(fb) + 1
    region = np.zeros(w, dtype=np.uint8)
    region[:len(fb)] = np.frombuffer(fb, dtype=np.uint8)
    arr['frame'] = region
    for name, v in values.items():
        arr[name] = v


def _check_finite(values: dict[str, np.ndarray]) -> None:
    for name, v in values.items():
        if not np.isfinite(v).all():
            raise ValueError(f'{name} holds NaN or infinite values (never encoded)')


def imu_values(series: ImuSeries) -> dict[str, np.ndarray]:
    """The float64 fields of an :class:`ImuSeries` keyed as in :data:`IMU_FIELDS`."""
    return {'orientation': series.orientation, 'orientation_cov': series.orientation_cov, 'gyro': series.gyro,
            'gyro_cov': series.gyro_cov, 'accel': series.accel, 'accel_cov': series.accel_cov}


def split_payloads(buf: bytes, size: int) -> list[bytes]:
    """Cut a buffer of back-to-back ``size``-byte payloads into a list of bytes."""
    mv = memoryview(buf)
    return [bytes(mv[i:i + size]) for i in range(0, len(buf), size)]


def encode_imu_batch(series: ImuSeries) -> list[bytes]:
    """Little-endian CDR payloads of every message of ``series`` (frame_id = ``series.frame_id``)."""
    size = payload_size(len(series.frame_id.encode('utf-8')) + 1)
    arr = np.zeros(len(series), dtype=stamped_dtype(size, IMU_FIELDS))
    values = imu_values(series)
    _check_finite(values)
    fill_stamped(arr, series.stamp_ns, series.frame_id, values)
    return split_payloads(arr.tobytes(), size)


def encode_vector3_batch(series: Vector3Series) -> list[bytes]:
    """Little-endian CDR payloads of a geometry_msgs/Vector3Stamped series."""
    size = payload_size(len(series.frame_id.encode('utf-8')) + 1, VECTOR3_FIELDS)
    arr = np.zeros(len(series), dtype=stamped_dtype(size, VECTOR3_FIELDS))
    _check_finite({'vector': series.vector})
    fill_stamped(arr, series.stamp_ns, series.frame_id, {'vector': series.vector})
    return split_payloads(arr.tobytes(), size)


def _floats(x) -> list[float]:
    return np.asarray(x, dtype=np.float64).ravel().tolist()


@lru_cache(maxsize=64)
def _one_struct(nbytes: int) -> struct.Struct:
    pad = _align8(12 + nbytes + 1) - (12 + nbytes + 1)
    return struct.Struct(f'<4siII{nbytes + 1}s{pad}x37d')


def encode_imu_one(stamp_ns: int, frame_id: str, gyro: np.ndarray, accel: np.ndarray,
                   gyro_cov: np.ndarray | None = None, accel_cov: np.ndarray | None = None,
                   orientation_cov0: float = -1.0) -> bytes:
    """One little-endian CDR sensor_msgs/Imu payload (orientation identity, REP 145 cov[0] = −1).

    For single messages (raw publishing in the live node); ValueError on NaN or infinite values.
    """
    fb = frame_id.encode('utf-8')
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    if not -2**31 <= sec < 2**31:
        raise ValueError('stamp does not fit builtin_interfaces/Time (int32 seconds)')
    g = _floats(gyro)
    a = _floats(accel)
    gc = [0.0] * 9 if gyro_cov is None else _floats(gyro_cov)
    ac = [0.0] * 9 if accel_cov is None else _floats(accel_cov)
    if len(g) != 3 or len(a) != 3 or len(gc) != 9 or len(ac) != 9:
        raise ValueError('gyro/accel need 3 values, their covariances 9')
    doubles = [0.0, 0.0, 0.0, 1.0, float(orientation_cov0)] + [0.0] * 8 + g + gc + a + ac
    if not all(map(math.isfinite, doubles)):
        raise ValueError('gyro, accel or a covariance holds NaN or infinite values (never encoded)')
    return _one_struct(len(fb)).pack(ENCAP_LE, sec, nsec, len(fb) + 1, fb, *doubles)
