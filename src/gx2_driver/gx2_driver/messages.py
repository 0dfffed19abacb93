"""Messages as CDR bytes, for rclpy's publish of serialised messages.

rclpy publishes ``bytes`` as they are; this saves building a message object and rclpy's
conversion of it for each message. The bytes are those rclpy's own serialisation gives the
same message (tested): the XCDR1 little-endian encapsulation, the header (stamp, frame id),
for Odometry the child frame id, and the message's float64 fields in declaration order,
aligned to 8 bytes from the start of the data. The driver's messages are built here, and the
strapdown node's; :mod:`inalign_nodes.cdr` encodes whole blocks of the same layouts.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

ENCAPSULATION_LE = b"\x00\x01\x00\x00"
STAMP = struct.Struct("<iI")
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
    """(sec, nanosec) of a stamp in seconds, the nanoseconds rounded.

    Seconds and fraction are rounded apart: ``stamp * 1e9`` alone is off by up to 128 ns at
    today's Unix times (float64 spacing there is 238 ns), and its decoded stamp can come back
    one float step away from the original.
    """
    sec = math.floor(stamp_s)
    nanosec = round((stamp_s - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


def frame_prefix(frame_id: str, child_frame_id: str | None = None) -> bytes:
    """The bytes between the stamp and the first float64: the frame id (and child frame id)
    as CDR strings, then the padding to 8 bytes."""
    data = b""
    offset = 8  # offsets count from after the encapsulation; the stamp takes 0..8
    for text in (frame_id,) if child_frame_id is None else (frame_id, child_frame_id):
        pad = -offset % 4
        name = text.encode("utf-8") + b"\x00"
        data += bytes(pad) + _LENGTH.pack(len(name)) + name
        offset += pad + 4 + len(name)
    return data + bytes(-offset % 8)


class MessageBytes:
    """Serialises single messages of one layout: a header with ``frame_id`` (and for
    Odometry ``child_frame_id``), then ``doubles`` float64 values."""

    def __init__(self, frame_id: str, doubles: int, child_frame_id: str | None = None) -> None:
        self._frame = frame_prefix(frame_id, child_frame_id)
        self._values = struct.Struct(f"<{doubles}d")

    def __call__(self, stamp_s: float, values: Sequence[float]) -> bytes:
        return b"".join(
            (
                ENCAPSULATION_LE,
                STAMP.pack(*stamp_parts(stamp_s)),
                self._frame,
                self._values.pack(*values),
            )
        )
