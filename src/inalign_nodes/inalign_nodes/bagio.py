"""rosbag2 input and output with rosbags: IMU and magnetometer topics decoded in blocks.

Reading deserialises nothing message by message: the CDR bytes of `sensor_msgs/Imu` and
`sensor_msgs/MagneticField` have a fixed layout once the frame id is known, so a block of
messages is decoded as one numpy array (:mod:`inalign_nodes.cdr`). A block whose layout
differs (big-endian CDR, mixed frame ids) goes through the rosbags deserialiser instead, so
every message is decoded either way.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from inalign_core.types import FloatArray
from inalign_nodes import cdr

IMU_TYPE = "sensor_msgs/msg/Imu"
MAG_TYPE = "sensor_msgs/msg/MagneticField"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TRUTH_KEY = "inalign.truth"

_TYPESTORE: Typestore | None = None


def typestore() -> Typestore:
    """The ROS 2 Jazzy message types (built once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


class BagError(Exception):
    """A recording that cannot be used; the message names the bag and the problem."""


@dataclass
class ImuBlock:
    """Consecutive IMU samples of a recording, in the order they were recorded.

    Attributes
    ----------
    stamps : (N,) header stamps, s
    gyro_rad_s : (N, 3) angular rate in the message's frame
    accel_m_s2 : (N, 3) specific force in the message's frame
    mag_t : (N, 3) the magnetometer sample attached to each IMU sample (the first magnetometer
        message recorded before it and not yet attached), tesla; NaN where there is none
    """

    stamps: FloatArray
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_t: FloatArray

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass
class ReadCounts:
    """What a reader has seen so far."""

    imu: int = 0
    mag: int = 0
    mag_attached: int = 0
    frame_ids: set[str] = field(default_factory=set)


class ImuBagReader:
    """Streams the IMU (and magnetometer) samples of a rosbag2 recording in blocks.

    Parameters
    ----------
    path : a rosbag2 directory (sqlite3 or mcap, compressed or not) or its storage file
    imu_topic, mag_topic : topic names; the magnetometer topic is optional (absent: NaN)
    block_size : samples per block
    """

    def __init__(
        self,
        path: str | Path,
        imu_topic: str = "/imu/data_raw",
        mag_topic: str | None = "/imu/mag",
        block_size: int = 8192,
    ) -> None:
        self.path = Path(path)
        self.imu_topic = imu_topic
        self.mag_topic = mag_topic
        self.block_size = block_size
        self.counts = ReadCounts()
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag")
        try:
            self._reader = AnyReader([self.path], default_typestore=typestore())
            self._reader.open()
        except (AnyReaderError, ReaderError, OSError, ValueError, KeyError) as error:
            raise BagError(f"{self.path}: not a readable rosbag2 recording ({error})") from None
        topics = {c.topic: c.msgtype for c in self._reader.connections}
        self._imu = self._connections(imu_topic, IMU_TYPE, topics)
        self._mag = (
            self._connections(mag_topic, MAG_TYPE, topics)
            if mag_topic and mag_topic in topics
            else []
        )
        self.duration_s = (self._reader.end_time - self._reader.start_time) * 1e-9
        self.imu_message_count = sum(c.msgcount for c in self._imu)

    def _connections(self, topic: str, msgtype: str, topics: dict[str, str]) -> list[Connection]:
        if topic not in topics:
            listed = ", ".join(sorted(topics)) or "none"
            raise BagError(f"{self.path}: no topic {topic} (topics: {listed})")
        if topics[topic] != msgtype:
            raise BagError(f"{self.path}: topic {topic} is {topics[topic]}, expected {msgtype}")
        return [c for c in self._reader.connections if c.topic == topic]

    @property
    def has_mag(self) -> bool:
        return bool(self._mag)

    def custom_data(self) -> dict[str, str]:
        """The bag's metadata custom data (rosbag2 version 6 on), empty where there is none."""
        metadata = self.path / "metadata.yaml"
        if not metadata.is_file():
            return {}
        try:
            info = yaml.safe_load(metadata.read_text()).get("rosbag2_bagfile_information", {})
        except (OSError, yaml.YAMLError, AttributeError):
            return {}
        data = info.get("custom_data") or {}
        return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}

    def truth(self) -> dict[str, Any] | None:
        """The simulator's true sensor errors (`inalign.truth`), or None."""
        text = self.custom_data().get(TRUTH_KEY)
        return json.loads(text) if text else None

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> ImuBagReader:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _decode(
        self, raws: list[bytes | memoryview], msgtype: str, doubles: int
    ) -> tuple[FloatArray, FloatArray]:
        fast = cdr.decode(msgtype, raws)
        if fast is not None:
            stamps, values, frame_id = fast
            self.counts.frame_ids.add(frame_id)
            return stamps, values[:, :doubles]
        stamps = np.empty(len(raws))
        values = np.empty((len(raws), doubles))
        for i, raw in enumerate(raws):
            message: Any = self._reader.deserialize(bytes(raw), msgtype)
            stamps[i] = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
            self.counts.frame_ids.add(message.header.frame_id)
            if msgtype == IMU_TYPE:
                flat = [*_quat(message.orientation), *message.orientation_covariance]
                flat += [*_vec(message.angular_velocity), *message.angular_velocity_covariance]
                flat += [*_vec(message.linear_acceleration)]
            else:
                flat = [*_vec(message.magnetic_field)]
            values[i] = flat[:doubles]
        return stamps, values

    def blocks(self) -> Iterator[ImuBlock]:
        """The samples in recording order, `block_size` IMU samples at a time."""
        imu_ids = {c.id for c in self._imu}
        mag_ids = {c.id for c in self._mag}
        imu_raw: list[bytes | memoryview] = []
        mag_raw: list[bytes | memoryview] = []
        # mag_before[k]: how many IMU messages of this block preceded magnetometer message k
        mag_before: list[int] = []
        try:
            # Reading every topic and filtering here is faster than rosbags' per-topic merge.
            for connection, _, raw in self._reader.messages():
                if connection.id in imu_ids:
                    imu_raw.append(raw)
                    if len(imu_raw) == self.block_size:
                        yield self._block(imu_raw, mag_raw, mag_before)
                        imu_raw, mag_raw, mag_before = [], [], []
                elif connection.id in mag_ids:
                    mag_raw.append(raw)
                    mag_before.append(len(imu_raw))
        except (AnyReaderError, ReaderError, OSError, ValueError, KeyError, EOFError) as error:
            raise BagError(f"{self.path}: corrupt or truncated recording ({error})") from None
        except Exception as error:  # zstd/lz4/sqlite errors carry their own types
            raise BagError(f"{self.path}: corrupt or truncated recording ({error})") from None
        if imu_raw:
            yield self._block(imu_raw, mag_raw, mag_before)

    def _block(
        self,
        imu_raw: list[bytes | memoryview],
        mag_raw: list[bytes | memoryview],
        mag_before: list[int],
    ) -> ImuBlock:
        # Imu: orientation 4, its covariance 9, angular velocity 3, covariance 9, accel 3.
        stamps, values = self._decode(imu_raw, IMU_TYPE, 28)
        n = len(imu_raw)
        mag = np.full((n, 3), np.nan)
        self.counts.imu += n
        if mag_raw:
            _, mag_values = self._decode(mag_raw, MAG_TYPE, 3)
            self.counts.mag += len(mag_raw)
            # A magnetometer sample goes with the first IMU sample recorded after it; a later
            # one for the same IMU sample replaces an earlier one (numpy assignment keeps the
            # last). Only those recorded after the bag's last IMU sample have none.
            index = np.asarray(mag_before)
            keep = index < n
            mag[index[keep]] = mag_values[keep]
            self.counts.mag_attached += int(np.unique(index[keep]).size)
        return ImuBlock(
            stamps=stamps,
            gyro_rad_s=np.ascontiguousarray(values[:, 13:16]),
            accel_m_s2=np.ascontiguousarray(values[:, 25:28]),
            mag_t=mag,
        )

    def poses(self, topic: str = "/truth/pose") -> Iterator[tuple[float, FloatArray, FloatArray]]:
        """The truth poses (stamp s, position (3,) m, quaternion (4,) w, x, y, z), if any."""
        connections = [c for c in self._reader.connections if c.topic == topic]
        for connection, _, raw in self._reader.messages(connections=connections):
            message: Any = self._reader.deserialize(raw, connection.msgtype)
            stamp = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
            p, q = message.pose.position, message.pose.orientation
            yield stamp, np.array([p.x, p.y, p.z]), np.array([q.w, q.x, q.y, q.z])

    def has_topic(self, topic: str) -> bool:
        return any(c.topic == topic for c in self._reader.connections)


def _vec(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def _quat(q: Any) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def _qos(latched: bool) -> Qos:
    never = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1 if latched else 10,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


class BagWriter:
    """Writes a rosbag2 recording (mcap by default) with typed topics.

    Latched topics are stored with a reliable, transient-local depth-1 offered QoS, so that
    `ros2 bag play` re-offers them as the live graph did.
    """

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        self.path = Path(path)
        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise BagError(f"unknown storage {storage!r} (mcap or sqlite3)")
        if self.path.exists():
            raise BagError(f"{self.path} exists already: not overwriting a recording")
        self._writer = Writer(self.path, version=9, storage_plugin=plugins[storage])
        self._connections: dict[str, Connection] = {}
        self._writer.open()
        self.types = typestore().types
        self.typestore = typestore()

    def add_topic(self, topic: str, msgtype: str, latched: bool = False) -> None:
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.typestore, offered_qos_profiles=[_qos(latched)]
        )

    def write(self, topic: str, stamp_s: float, message: Any) -> None:
        connection = self._connections[topic]
        raw = self.typestore.serialize_cdr(message, connection.msgtype)
        self._writer.write(connection, round(stamp_s * 1e9), raw)

    def write_raw(self, topic: str, stamp_s: float, raw: bytes) -> None:
        self._writer.write(self._connections[topic], round(stamp_s * 1e9), raw)

    def set_custom_data(self, key: str, value: str) -> None:
        self._writer.set_custom_data(key, value)

    def close(self) -> None:
        try:
            self._writer.close()
        except WriterError as error:
            raise BagError(f"{self.path}: could not finish the recording ({error})") from None

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
