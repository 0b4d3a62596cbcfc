"""The fixed-layout Imu/Vector3Stamped CDR codec against rosbags' generic (de)serializer.

Equality is exact (bit for bit): both sides copy IEEE doubles, no arithmetic is involved.
"""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from virtual_gyro.core.series import ImuSeries, Vector3Series
from virtual_gyro.io import imu_cdr
from virtual_gyro.io.bag import generic_decoder

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
IMU = 'sensor_msgs/msg/Imu'
V3S = 'geometry_msgs/msg/Vector3Stamped'
# the string length (with NUL) mod 8 sets the padding before the first double: cover all residues
FRAME_LENGTHS = [0, 1, 2, 3, 4, 5, 7, 8, 13]


def _stamp(rng):
    return T['builtin_interfaces/msg/Time'](sec=int(rng.integers(-2**31, 2**31)),
                                            nanosec=int(rng.integers(0, 10**9)))


def make_imu(rng, frame: str):
    v3, q = T['geometry_msgs/msg/Vector3'], T['geometry_msgs/msg/Quaternion']
    return T[IMU](header=T['std_msgs/msg/Header'](stamp=_stamp(rng), frame_id=frame),
                  orientation=q(*rng.normal(size=4)), orientation_covariance=rng.normal(size=9),
                  angular_velocity=v3(*rng.normal(size=3)), angular_velocity_covariance=rng.normal(size=9),
                  linear_acceleration=v3(*rng.normal(size=3)),
                  linear_acceleration_covariance=rng.normal(size=9))


def assert_imu_row(s: ImuSeries, i: int, msg) -> None:
    st = msg.header.stamp
    assert s.stamp_ns[i] == st.sec * 1_000_000_000 + st.nanosec
    frame = s.frame_ids[i] if s.frame_ids is not None else s.frame_id
    assert frame == msg.header.frame_id
    o, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
    np.testing.assert_array_equal(s.orientation[i], [o.x, o.y, o.z, o.w])
    np.testing.assert_array_equal(s.orientation_cov[i], msg.orientation_covariance)
    np.testing.assert_array_equal(s.gyro[i], [w.x, w.y, w.z])
    np.testing.assert_array_equal(s.gyro_cov[i], msg.angular_velocity_covariance)
    np.testing.assert_array_equal(s.accel[i], [a.x, a.y, a.z])
    np.testing.assert_array_equal(s.accel_cov[i], msg.linear_acceleration_covariance)


@pytest.mark.parametrize('little', [True, False], ids=['le', 'be'])
@pytest.mark.parametrize('nchar', FRAME_LENGTHS)
def test_decode_matches_rosbags(nchar: int, little: bool) -> None:
    rng = np.random.default_rng(nchar)
    frame = 'abcdefghijklmnop'[:nchar]
    msgs = [make_imu(rng, frame) for _ in range(20)]
    raws = [bytes(TS.serialize_cdr(m, IMU, little_endian=little)) for m in msgs]
    assert raws[0][:4] == (imu_cdr.ENCAP_LE if little else imu_cdr.ENCAP_BE)
    assert len(raws[0]) == imu_cdr.payload_size(nchar + 1)
    s = imu_cdr.decode_imu_batch(raws)
    assert len(s) == 20 and s.frame_ids is None
    for i, m in enumerate(msgs):
        assert_imu_row(s, i, m)
        stamp, fr, gyro, accel = imu_cdr.decode_imu_one(raws[i])
        assert (stamp, fr) == (s.stamp_ns[i], frame)
        np.testing.assert_array_equal(gyro, s.gyro[i])
        np.testing.assert_array_equal(accel, s.accel[i])
        assert imu_cdr.decode_imu_one(raws[i], read_frame=False) == (stamp, '', gyro, accel)


def test_mixed_batch_keeps_order() -> None:
    """Different frame lengths, both byte orders and trailing pad bytes interleaved in one batch."""
    rng = np.random.default_rng(7)
    msgs, raws = [], []
    for i in range(90):
        m = make_imu(rng, 'xyzxyzxyzxyzx'[:FRAME_LENGTHS[i % 9]])
        raw = bytes(TS.serialize_cdr(m, IMU, little_endian=bool(i % 2)))
        raw += b'\0' * (i % 4 if i % 5 == 0 else 0)  # rosbags accepts up to 3 trailing bytes
        msgs.append(m)
        raws.append(raw)
    s = imu_cdr.decode_imu_batch(raws)
    assert s.frame_ids is not None
    for i, m in enumerate(msgs):
        assert_imu_row(s, i, m)
        TS.deserialize_cdr(raws[i], IMU)  # (rosbags agrees these are valid)


def test_nonzero_padding_is_ignored() -> None:
    """CDR padding bytes are unspecified; only the string's own bytes name the frame."""
    rng = np.random.default_rng(3)
    m = make_imu(rng, 'ab')  # 12 + 3 bytes of string: 1 padding byte before the doubles
    raw = bytearray(TS.serialize_cdr(m, IMU))
    assert raw[4 + 15] == 0
    raw[4 + 15] = 0xAA
    s = imu_cdr.decode_imu_batch([bytes(raw)] * 3)
    assert s.frame_id == 'ab' and s.frame_ids is None
    assert TS.deserialize_cdr(bytes(raw), IMU).header.frame_id == 'ab'
    assert_imu_row(s, 2, m)


def test_odd_payloads_go_to_the_fallback() -> None:
    rng = np.random.default_rng(4)
    msgs = [make_imu(rng, 'imu0') for _ in range(4)]
    raws = [bytes(TS.serialize_cdr(m, IMU)) for m in msgs]
    odd = bytearray(raws[2])
    odd[12:16] = (40).to_bytes(4, 'little')  # string length that does not match the payload size
    raws[2] = bytes(odd)
    with pytest.raises(ValueError):
        imu_cdr.decode_imu_batch(raws)
    with pytest.raises(ValueError):
        imu_cdr.decode_imu_one(raws[2])
    seen = []

    def fallback(raw: bytes) -> tuple:
        seen.append(raw)
        vals = {n: np.full(c, 7.0) for n, c in imu_cdr.IMU_FIELDS}
        return 123, 'fallback', vals

    s = imu_cdr.decode_imu_batch(raws, fallback=fallback)
    assert seen == [raws[2]]
    assert s.frame_ids == ['imu0', 'imu0', 'fallback', 'imu0']
    assert s.stamp_ns[2] == 123 and (s.gyro[2] == 7.0).all()
    for i in (0, 1, 3):
        assert_imu_row(s, i, msgs[i])
    # the rosbags-backed fallback rejects it too (not a valid Imu): an error, never a silent value
    with pytest.raises(Exception, match='decode'):
        imu_cdr.decode_imu_batch(raws, fallback=generic_decoder(IMU))


def test_unknown_encapsulation_is_not_read_as_plain_cdr() -> None:
    rng = np.random.default_rng(5)
    m = make_imu(rng, 'imu0')
    raw = bytearray(TS.serialize_cdr(m, IMU))
    raw[0:2] = b'\x00\x03'  # PL_CDR_LE (parameter list): the plain layout does not apply
    with pytest.raises(ValueError):
        imu_cdr.decode_imu_batch([bytes(raw)])
    with pytest.raises(ValueError):
        imu_cdr.decode_imu_one(bytes(raw))


def _series(rng, n: int, frame: str) -> ImuSeries:
    ocov = rng.normal(size=(n, 9))
    ocov[:, 0] = -1.0
    return ImuSeries(topic='/imu', frame_id=frame, stamp_ns=rng.integers(-2**62, 2**62, n),
                     gyro=rng.normal(size=(n, 3)), accel=rng.normal(size=(n, 3)),
                     orientation=rng.normal(size=(n, 4)), orientation_cov=ocov,
                     gyro_cov=rng.normal(size=(n, 9)), accel_cov=rng.normal(size=(n, 9)))


@pytest.mark.parametrize('nchar', FRAME_LENGTHS)
def test_encode_matches_rosbags_bytes(nchar: int) -> None:
    rng = np.random.default_rng(100 + nchar)
    s = _series(rng, 15, 'FRAMEframeFRAMEframe'[:nchar])
    s.stamp_ns = rng.integers(-2**31 * 10**9, (2**31 - 1) * 10**9, 15)
    raws = imu_cdr.encode_imu_batch(s)
    for i, raw in enumerate(raws):
        msg = TS.deserialize_cdr(raw, IMU)
        assert_imu_row(s, i, msg)
        assert raw == bytes(TS.serialize_cdr(msg, IMU))  # byte for byte, padding included
    back = imu_cdr.decode_imu_batch(raws)
    for f in ('stamp_ns', 'gyro', 'accel', 'orientation', 'orientation_cov', 'gyro_cov', 'accel_cov'):
        np.testing.assert_array_equal(getattr(back, f), getattr(s, f))


def test_encode_rejects_stamps_outside_int32_seconds() -> None:
    s = _series(np.random.default_rng(0), 2, 'a')
    s.stamp_ns = np.array([0, 2**31 * 10**9])
    with pytest.raises(ValueError, match='int32'):
        imu_cdr.encode_imu_batch(s)


def test_encode_one_is_a_rep145_imu() -> None:
    raw = imu_cdr.encode_imu_one(-1_500_000_000, 'imu3', np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]),
                                 gyro_cov=np.eye(3) * 1e-6, accel_cov=np.eye(3) * 1e-3)
    msg = TS.deserialize_cdr(raw, IMU)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (-2, 500_000_000)
    assert msg.header.frame_id == 'imu3'
    assert msg.orientation_covariance[0] == -1.0 and msg.orientation.w == 1.0
    assert [msg.angular_velocity.x, msg.angular_velocity.z] == [1.0, 3.0]
    np.testing.assert_array_equal(msg.angular_velocity_covariance, (np.eye(3) * 1e-6).ravel())
    assert msg.linear_acceleration.y == 5.0
    assert imu_cdr.decode_imu_one(raw)[:2] == (-1_500_000_000, 'imu3')


@pytest.mark.parametrize('nchar', [0, 3, 4, 11])
def test_vector3_stamped_round_trip(nchar: int) -> None:
    rng = np.random.default_rng(nchar)
    v = Vector3Series(topic='/v', frame_id='base_link_xx'[:nchar], stamp_ns=np.arange(10) * 10**8 + 5,
                      vector=rng.normal(size=(10, 3)))
    raws = imu_cdr.encode_vector3_batch(v)
    for i, raw in enumerate(raws):
        msg = TS.deserialize_cdr(raw, V3S)
        assert msg.header.frame_id == v.frame_id
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == v.stamp_ns[i]
        assert [msg.vector.x, msg.vector.y, msg.vector.z] == v.vector[i].tolist()
        assert raw == bytes(TS.serialize_cdr(msg, V3S))
    big = [bytes(TS.serialize_cdr(TS.deserialize_cdr(r, V3S), V3S, little_endian=False)) for r in raws]
    for batch in (raws, big):
        back = imu_cdr.decode_vector3_batch(batch)
        np.testing.assert_array_equal(back.stamp_ns, v.stamp_ns)
        np.testing.assert_array_equal(back.vector, v.vector)
        assert back.frame_id == v.frame_id


def test_encoders_refuse_nan() -> None:
    with pytest.raises(ValueError, match='gyro'):
        imu_cdr.encode_imu_one(0, 'f', np.array([0.0, np.nan, 0.0]), np.zeros(3))
    s = _series(np.random.default_rng(1), 3, 'f')
    s.stamp_ns = np.arange(3)
    s.accel_cov[1, 4] = np.inf
    with pytest.raises(ValueError, match='accel_cov'):
        imu_cdr.encode_imu_batch(s)


def test_publish_imu_hands_on_only_finite_publishable_estimates():
    """fusion_node's Imu publishing (nodes/publish.py): an estimate with a NaN, an infinite
    covariance or a stamp outside builtin_interfaces/Time is not published (the mask says which);
    the others go out as CDR payloads of their values, ν − c."""
    from virtual_gyro.core.estimates import EstimateBatch
    from virtual_gyro.nodes.publish import publish_imu
    K = 5
    est = EstimateBatch(stamp_ns=np.array([1, 2, 3, 2**31 * 10**9, 5], np.int64),   # (ns; 2³¹ s: too late)
                        omega=np.full((K, 3), 0.1), omega_cov=np.tile(np.eye(3) * 1e-6, (K, 1, 1)),
                        accel=np.tile([0.0, 0.0, 9.81], (K, 1)), accel_cov=np.tile(np.eye(3), (K, 1, 1)),
                        biases=np.zeros((K, 1, 3)), bandwidth_hz=np.ones(K))
    est.omega[1, 2] = np.nan
    est.accel_cov[2, 0, 0] = np.inf
    sent: list[bytes] = []
    ok = publish_imu(sent.append, est, 'base_link', np.array([0.01, 0.0, 0.0]))
    assert ok.tolist() == [True, False, False, False, True]
    got = [imu_cdr.decode_imu_one(raw) for raw in sent]
    assert [g[0] for g in got] == [1, 5] and all(g[1] == 'base_link' for g in got)
    np.testing.assert_allclose([g[2] for g in got], [[0.09, 0.1, 0.1]] * 2, rtol=0, atol=1e-15)
