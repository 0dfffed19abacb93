"""Vectorised CDR encoding and decoding of the fixed-layout messages inalign reads and writes.

`sensor_msgs/Imu`, `MagneticField`, `geometry_msgs/PoseStamped`,
`PoseWithCovarianceStamped` and `nav_msgs/Odometry` are, in little-endian CDR (XCDR1, the
encoding rosbag2 stores): a 4-byte encapsulation header, the `std_msgs/Header` (stamp as
int32 seconds and uint32 nanoseconds, the frame id as a uint32 length with the terminating
NUL, then the bytes), for Odometry a second string (the child frame id, 4-byte aligned),
then float64 values only, 8-byte aligned counted from after the encapsulation header. With
the frame ids fixed, every message of a topic has the same length, so a block of messages is
one numpy array. The tests check the bytes against rclpy's and rosbags' serialisers.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from gx2_driver.messages import ENCAPSULATION_LE as _ENCAPSULATION_LE
from gx2_driver.messages import STAMP as _STAMP
from gx2_driver.messages import frame_prefix
from inalign_core.types import FloatArray

IMU_TYPE = "sensor_msgs/msg/Imu"
MAG_TYPE = "sensor_msgs/msg/MagneticField"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"

# Number of float64 values after the header (and child frame id) of each message type.
DOUBLES = {
    IMU_TYPE: 37,  # orientation 4, cov 9, rate 3, cov 9, accel 3, cov 9
    MAG_TYPE: 12,  # field 3, cov 9
    "geometry_msgs/msg/PoseStamped": 7,  # position 3, orientation 4 (x, y, z, w)
    "geometry_msgs/msg/PoseWithCovarianceStamped": 43,  # pose 7, cov 36
    ODOMETRY_TYPE: 85,  # pose 7, cov 36, twist 6, cov 36
}
HAS_CHILD_FRAME = {ODOMETRY_TYPE}


@dataclass(frozen=True)
class Layout:
    """Byte layout of one message type with given frame ids."""

    msgtype: str
    prefix: bytes  # everything from the frame id's length to the first double, padding included
    doubles: int

    @property
    def values_offset(self) -> int:
        return 12 + len(self.prefix)

    @property
    def size(self) -> int:
        return self.values_offset + 8 * self.doubles


@functools.lru_cache(maxsize=64)
def layout(msgtype: str, frame_id: str, child_frame_id: str = "") -> Layout:
    """The layout of `msgtype` messages whose header says `frame_id`."""
    if msgtype not in DOUBLES:
        raise KeyError(f"no fixed CDR layout for {msgtype}")
    child = child_frame_id if msgtype in HAS_CHILD_FRAME else None
    return Layout(msgtype, frame_prefix(frame_id, child), DOUBLES[msgtype])


def encode(lay: Layout, stamps_s: npt.ArrayLike, values: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """Serialise N messages: returns an (N, size) byte array, one message per row, the bytes
    :class:`gx2_driver.messages.MessageBytes` gives each (tested).

    A replay writes hundreds of thousands of messages: as one array a block of them costs
    a few numpy operations, where the live nodes serialise one message at a time.

    Parameters
    ----------
    lay : the message layout
    stamps_s : (N,) header stamps, s (rounded to the nanosecond)
    values : (N, lay.doubles) the float64 fields in message order
    """
    stamps = np.asarray(stamps_s, dtype=np.float64).reshape(-1)
    flat = np.asarray(values, dtype=np.float64).reshape(stamps.shape[0], lay.doubles)
    whole = np.floor(stamps)
    total_ns = whole.astype(np.int64) * 1_000_000_000 + np.round((stamps - whole) * 1e9).astype(
        np.int64
    )  # as gx2_driver.messages.stamp_parts does
    sec, nsec = np.divmod(total_ns, 1_000_000_000)
    out = np.empty((stamps.shape[0], lay.size), dtype=np.uint8)
    out[:, :4] = np.frombuffer(_ENCAPSULATION_LE, dtype=np.uint8)
    out[:, 4:8] = sec.astype("<i4").view(np.uint8).reshape(-1, 4)
    out[:, 8:12] = nsec.astype("<u4").view(np.uint8).reshape(-1, 4)
    out[:, 12 : lay.values_offset] = np.frombuffer(lay.prefix, dtype=np.uint8)
    out[:, lay.values_offset :] = flat.astype("<f8").view(np.uint8).reshape(stamps.shape[0], -1)
    return out


def decode(
    msgtype: str, raws: Sequence[bytes | memoryview]
) -> tuple[FloatArray, FloatArray, str] | None:
    """Decode N messages of one layout: (stamps (N,) s, values (N, doubles), frame id).

    Returns None when the messages do not share one little-endian layout of `msgtype` (the
    caller then deserialises them one by one).
    """
    size = len(raws[0])
    if any(len(raw) != size for raw in raws):
        return None
    return decode_rows(msgtype, np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(-1, size))


def decode_rows(
    msgtype: str, data: npt.NDArray[np.uint8]
) -> tuple[FloatArray, FloatArray, str] | None:
    """:func:`decode` of N messages of one size given as the rows of ``data`` (N, size)."""
    first = data[0].tobytes()
    if len(first) < 16 or first[:4] != _ENCAPSULATION_LE:
        return None
    length = int.from_bytes(first[12:16], "little")
    frame_id = first[16 : 16 + length - 1].decode("utf-8", "replace")
    child = ""
    if msgtype in HAS_CHILD_FRAME:
        start = 16 + length + (-(12 + length)) % 4
        child_length = int.from_bytes(first[start : start + 4], "little")
        child = first[start + 4 : start + 3 + child_length].decode("utf-8", "replace")
    lay = layout(msgtype, frame_id, child)
    prefix = first[12 : lay.values_offset]
    if len(first) != lay.size or prefix != lay.prefix:
        return None
    # Every message must carry the same encapsulation header and frame ids as the first.
    expected = np.frombuffer(_ENCAPSULATION_LE + first[4:12] + prefix, dtype=np.uint8)
    same = data[:, : lay.values_offset] == expected
    if not (same[:, :4].all() and same[:, 12:].all()):
        return None
    sec = np.ascontiguousarray(data[:, 4:8]).view("<i4")[:, 0].astype(np.float64)
    nsec = np.ascontiguousarray(data[:, 8:12]).view("<u4")[:, 0].astype(np.float64)
    values = np.ascontiguousarray(data[:, lay.values_offset :]).view("<f8")
    return sec + nsec * 1e-9, values.astype(np.float64), frame_id


class MessageDecoder:
    """Decodes single serialised messages of one fixed-layout type (raw subscriptions).

    The layout is that of :func:`decode`; it is worked out once per frame id. Calling it
    returns ``(stamp s, values, frame id)``, or None for a message in another layout (the
    caller then deserialises it with rclpy).
    """

    def __init__(self, msgtype: str) -> None:
        if msgtype not in DOUBLES or msgtype in HAS_CHILD_FRAME:
            raise KeyError(f"no single-message decoder for {msgtype}")
        self.msgtype = msgtype
        self._frame_raw = b""
        self._frame_id = ""
        self._size = -1
        self._values = struct.Struct(f"<{DOUBLES[msgtype]}d")
        self._offset = 0

    def __call__(self, raw: bytes) -> tuple[float, tuple[float, ...], str] | None:
        if len(raw) < 16 or raw[:4] != _ENCAPSULATION_LE:
            return None
        length = int.from_bytes(raw[12:16], "little")
        frame_raw = raw[16 : 16 + length]
        if frame_raw != self._frame_raw or self._size < 0:
            if length < 1 or len(raw) < 16 + length or frame_raw[-1:] != b"\x00":
                return None
            frame_id = frame_raw[:-1].decode("utf-8", "replace")
            lay = layout(self.msgtype, frame_id)
            self._frame_raw, self._frame_id = frame_raw, frame_id
            self._size, self._offset = lay.size, lay.values_offset
        if len(raw) != self._size:
            return None
        sec, nsec = _STAMP.unpack_from(raw, 4)
        return (
            float(sec) + float(nsec) * 1e-9,
            self._values.unpack_from(raw, self._offset),
            (self._frame_id),
        )
