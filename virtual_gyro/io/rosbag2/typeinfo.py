"""Message definitions and RIHS01 type hashes of the written types; rosbags' generic CDR fallback.

The writers need no typestore for Imu and Vector3Stamped (importing one costs ~0.1 s): their
ros2msg definitions and hashes are spelled out here, as rosbags' Jazzy typestore gives them
(test_fast_paths checks they still match).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache

from virtual_gyro.io.rosbag2.protocols import IMU_TYPE, VECTOR3_TYPE, Corrupt

_SEP = '=' * 80 + '\n'
_HEADER_DEFS = (_SEP + 'MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n'
                + _SEP + 'MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n')
_VECTOR3_DEF = _SEP + 'MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n'
#: message type -> (ros2msg definition, RIHS01 hash)
TYPE_INFO = {
    IMU_TYPE: (
        'std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n'
        'geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n'
        'geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n'
        + _HEADER_DEFS + _SEP + 'MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n'
        + _VECTOR3_DEF,
        'RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b'),
    VECTOR3_TYPE: (
        'std_msgs/Header header\ngeometry_msgs/Vector3 vector\n' + _HEADER_DEFS + _VECTOR3_DEF,
        'RIHS01_d4829622288cbb443886e7ea94ea5671a3b1be6bab4ad04224432a65f7d7887a'),
}


@cache
def typestore():
    """rosbags' ROS 2 Jazzy typestore (imported on first use)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


@cache
def type_info(msgtype: str) -> tuple[str, str]:
    """(ros2msg definition, RIHS01 type hash) of a message type."""
    if msgtype in TYPE_INFO:
        return TYPE_INFO[msgtype]
    ts = typestore()
    return ts.generate_msgdef(msgtype, ros_version=2)[0], ts.hash_rihs01(msgtype)


def generic_decoder(msgtype: str) -> Callable[[bytes], tuple]:
    """rosbags' generic CDR deserializer in the ``imu_cdr`` fallback form."""
    ts = typestore()

    def decode(raw: bytes) -> tuple:
        try:
            msg = ts.deserialize_cdr(raw, msgtype)
        except Exception as exc:  # rosbags raises assorted errors on malformed CDR
            raise Corrupt(f'cannot decode a {msgtype} message ({type(exc).__name__}: {exc})') from None
        st = msg.header.stamp
        if msgtype == IMU_TYPE:
            q, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
            vals = {'orientation': [q.x, q.y, q.z, q.w], 'orientation_cov': msg.orientation_covariance,
                    'gyro': [w.x, w.y, w.z], 'gyro_cov': msg.angular_velocity_covariance,
                    'accel': [a.x, a.y, a.z], 'accel_cov': msg.linear_acceleration_covariance}
        else:
            vals = {'vector': [msg.vector.x, msg.vector.y, msg.vector.z]}
        return st.sec * 1_000_000_000 + st.nanosec, msg.header.frame_id, vals

    return decode
