"""gx2_driver.messages: the bytes rclpy's own serialisation gives the same messages.

rclpy leaves the alignment padding after the frame id as it finds it in memory: those
bytes are compared as zero on our side and skipped on rclpy's.
"""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, MagneticField

from gx2_driver import messages as m

FRAME_IDS = ["", "a", "imu", "imu_lin", "imu_link", "imu_link_ned", "ünï", "x" * 37]
STAMPS = [0.0, 1.5, 1_700_000_000.123456789, 12.9999999996, 3.0000000004, 2.0**31 - 1.5]


def _imu(frame_id: str, stamp_s: float, values: list[float]) -> Imu:
    msg = Imu()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = m.stamp_parts(stamp_s)
    o = msg.orientation
    o.x, o.y, o.z, o.w = values[0:4]
    msg.orientation_covariance = values[4:13]
    w, a = msg.angular_velocity, msg.linear_acceleration
    w.x, w.y, w.z = values[13:16]
    msg.angular_velocity_covariance = values[16:25]
    a.x, a.y, a.z = values[25:28]
    msg.linear_acceleration_covariance = values[28:37]
    return msg


def _same_but_padding(ours: bytes, rclpys: bytes, frame_id: str, doubles: int) -> None:
    assert len(ours) == len(rclpys)
    pad = slice(16 + len(frame_id.encode()) + 1, len(ours) - 8 * doubles)
    assert ours[pad] == bytes(pad.stop - pad.start) and pad.stop - pad.start < 8
    assert ours[: pad.start] == rclpys[: pad.start] and ours[pad.stop :] == rclpys[pad.stop :]


@pytest.mark.parametrize("frame_id", FRAME_IDS)
def test_imu_and_magnetic_field_bytes_are_rclpys(frame_id: str) -> None:
    rng = np.random.default_rng(len(frame_id))
    imu_bytes = m.MessageBytes(frame_id, m.IMU_DOUBLES)
    mag_bytes = m.MessageBytes(frame_id, m.MAG_DOUBLES)
    for stamp in STAMPS:
        values = rng.normal(size=m.IMU_DOUBLES).tolist()
        raw = imu_bytes(stamp, values)
        _same_but_padding(raw, serialize_message(_imu(frame_id, stamp, values)), frame_id, 37)
        back = deserialize_message(raw, Imu)
        assert back.header.frame_id == frame_id
        assert back.linear_acceleration_covariance[8] == values[36]
        field = rng.normal(size=m.MAG_DOUBLES).tolist()
        mag = MagneticField()
        mag.header.frame_id = frame_id
        mag.header.stamp.sec, mag.header.stamp.nanosec = m.stamp_parts(stamp)
        mag.magnetic_field.x, mag.magnetic_field.y, mag.magnetic_field.z = field[0:3]
        mag.magnetic_field_covariance = field[3:12]
        _same_but_padding(mag_bytes(stamp, field), serialize_message(mag), frame_id, 12)


def test_stamps_round_to_the_nearest_nanosecond_and_carry_into_the_second() -> None:
    assert m.stamp_parts(12.9999999996) == (13, 0)
    assert m.stamp_parts(3.0000000004) == (3, 0)
    assert m.stamp_parts(1.25) == (1, 250_000_000)
    assert m.stamp_parts(-0.5) == (-1, 500_000_000)
