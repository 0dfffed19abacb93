"""The driver's messages as CDR bytes, for rclpy's publish of serialised messages.

rclpy publishes ``bytes`` as they are; this saves building a message object and rclpy's
conversion of it for each record (about 0.1 ms a message on a 2-core PC with three
subscribers, most of it in the conversion). The bytes are those rclpy's own serialisation
gives the same message (tested): the XCDR1 little-endian encapsulation, the header
(stamp, frame id) and the message's float64 fields in declaration order, aligned to 8
bytes from the start of the data.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

ENCAPSULATION_LE = b"\x00\x01\x00\x00"
_STAMP = struct.Struct("<iI")
_LENGTH = struct.Struct("<I")

# sensor_msgs/Imu: orientation (x, y, z, w), its covariance (9), angular velocity (3), its
# covariance (9), linear acceleration (3), its covariance (9).
IMU_DOUBLES = 37
IMU_ORIENTATION = 0
IMU_ORIENTATION_COV = 4
IMU_GYRO = 13
IMU_GYRO_COV = 16
IMU_ACCEL = 25
IMU_ACCEL_COV = 28
# sensor_msgs/MagneticField: the field (3) and its covariance (9).
MAG_DOUBLES = 12


def stamp_parts(stamp_s: float) -> tuple[int, int]:
    """(sec, nanosec) of a stamp in seconds, nanoseconds rounded."""
    sec = math.floor(stamp_s)
    nanosec = round((stamp_s - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


class MessageBytes:
    """Serialises messages of one type and frame id: a header, then ``doubles`` float64."""

    def __init__(self, frame_id: str, doubles: int) -> None:
        name = frame_id.encode("utf-8") + b"\x00"
        string = _LENGTH.pack(len(name)) + name
        # The stamp takes 8 bytes; the doubles start at the next multiple of 8.
        self._frame = string + bytes(-len(string) % 8)
        self._values = struct.Struct(f"<{doubles}d")

    def __call__(self, stamp_s: float, values: Sequence[float]) -> bytes:
        return b"".join(
            (
                ENCAPSULATION_LE,
                _STAMP.pack(*stamp_parts(stamp_s)),
                self._frame,
                self._values.pack(*values),
            )
        )
