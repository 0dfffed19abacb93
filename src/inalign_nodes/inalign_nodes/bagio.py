"""rosbag2 input and output with rosbags: IMU and magnetometer topics decoded in blocks.

Reading deserialises nothing message by message: the CDR bytes of `sensor_msgs/Imu` and
`sensor_msgs/MagneticField` have a fixed layout once the frame id is known, so a block of
messages is decoded as one numpy array (:mod:`inalign_nodes.cdr`). A block whose layout
differs (big-endian CDR, mixed frame ids) goes through the rosbags deserialiser instead, so
every message is decoded either way.

For MCAP storage, the usual case (chunked and indexed files whose chunks follow one another
in time, as rosbag2 and rosbags write them), the messages of the two topics are taken
straight out of each chunk through the chunk's message index: the chunks rosbags opens, the
messages it yields, in the order it yields them (by log time, ties in record order), as
arrays of record offsets: a block's messages are gathered from the chunks' bytes in one
array, with no Python object per message. Anything else goes through rosbags' message
iterator. Writing MCAP, a block of fixed-layout messages becomes its message records
in one array (:meth:`BagWriter.write_block`): the same bytes the per-message writer produces.
"""

from __future__ import annotations

import json
import os
import sqlite3
import struct
import sys
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import (
    CompressionMode,
    ReaderError,
    StoragePlugin,
    Writer,
    WriterError,
    storage_mcap,
)
from rosbags.rosbag2.metadata import dump_qos_v9
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

from inalign_core.types import FloatArray
from inalign_nodes import cdr

IMU_TYPE = cdr.IMU_TYPE
MAG_TYPE = cdr.MAG_TYPE
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TRUTH_KEY = "inalign.truth"

_TYPESTORE: Typestore | None = None


def typestore() -> Typestore:
    """The ROS 2 Jazzy message types (built once: about 0.2 s)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


# The ROS 2 definitions of the messages inalign writes and of the types they contain, as
# .msg text: a store of these is built in milliseconds (:func:`written_typestore`).
WRITTEN_DEFINITIONS = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w",
    "geometry_msgs/msg/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose",
    "geometry_msgs/msg/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/msg/PoseWithCovarianceStamped": (
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose"
    ),
    "geometry_msgs/msg/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/msg/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "sensor_msgs/msg/Imu": (
        "std_msgs/Header header\n"
        "geometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n"
        "geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n"
        "geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance"
    ),
    "sensor_msgs/msg/MagneticField": (
        "std_msgs/Header header\n"
        "geometry_msgs/Vector3 magnetic_field\nfloat64[9] magnetic_field_covariance"
    ),
    "nav_msgs/msg/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist"
    ),
}
_WRITTEN_TYPESTORE: Typestore | None = None


def written_typestore() -> Typestore:
    """The types of :data:`WRITTEN_DEFINITIONS` (the same as :func:`typestore`'s, tested)."""
    global _WRITTEN_TYPESTORE
    if _WRITTEN_TYPESTORE is None:
        store = get_typestore(Stores.EMPTY)
        for name, text in WRITTEN_DEFINITIONS.items():
            store.register(get_types_from_msg(text, name))
        _WRITTEN_TYPESTORE = store
    return _WRITTEN_TYPESTORE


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


# What reading a damaged recording raises besides rosbags' own errors: a compressed file
# cut short (EOFError, ZstdError), a damaged database, a missing file.
READ_ERRORS: tuple[type[BaseException], ...] = (
    AnyReaderError,
    ReaderError,
    OSError,
    ValueError,
    KeyError,
    EOFError,
    zstd.ZstdError,
    sqlite3.Error,
)


def open_bag(path: Path) -> AnyReader:
    """An open AnyReader of a bag, or BagError naming it; the Jazzy types are built only for
    a bag that carries no message definitions (rosbag2 stores them from Iron on)."""
    try:
        reader = AnyReader([path])
        try:
            reader.open()
        except AnyReaderError as error:
            if "no type definitions" not in str(error):
                raise
            reader = AnyReader([path], default_typestore=typestore())
            reader.open()
    except READ_ERRORS as error:
        hint = ""
        if path.is_dir() and unfinished(path):
            hint = f"; its writer did not finish: 'inalign reindex {path}' recovers what it holds"
        raise BagError(f"{path}: not a readable rosbag2 recording ({error}){hint}") from None
    return reader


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
        self._reader = open_bag(self.path)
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
        return _custom_data(self.path / "metadata.yaml")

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
        try:
            storages = self._mcap_storages()
            if storages is None:
                yield from self._message_blocks()
            else:
                yield from self._chunk_blocks(storages)
        except (AnyReaderError, ReaderError, OSError, ValueError, KeyError, EOFError) as error:
            raise BagError(f"{self.path}: corrupt or truncated recording ({error})") from None
        except Exception as error:  # zstd/lz4/sqlite errors carry their own types
            raise BagError(f"{self.path}: corrupt or truncated recording ({error})") from None

    def _message_blocks(self) -> Iterator[ImuBlock]:
        """:meth:`blocks` through rosbags' message iterator."""
        imu_raw: list[bytes | memoryview] = []
        mag_raw: list[bytes | memoryview] = []
        # mag_before[k]: how many IMU messages of this block preceded magnetometer message k
        mag_before: list[int] = []
        imu_ids = {c.id for c in self._imu}
        wanted = [*self._imu, *self._mag]
        for connection, _, raw in self._reader.messages(connections=wanted):
            if connection.id in imu_ids:
                imu_raw.append(raw)
                if len(imu_raw) >= self.block_size:
                    yield self._block(imu_raw, mag_raw, mag_before)
                    imu_raw, mag_raw, mag_before = [], [], []
            else:
                mag_raw.append(raw)
                mag_before.append(len(imu_raw))
        if imu_raw:
            yield self._block(imu_raw, mag_raw, mag_before)

    def _chunk_blocks(self, storages: list[storage_mcap.McapReader]) -> Iterator[ImuBlock]:
        """:meth:`blocks` from MCAP chunks (:func:`_mcap_chunks`), with no Python object per
        message: the same blocks as :meth:`_message_blocks`."""
        imu: list[_Records] = []  # the IMU messages of the block being filled
        mag: list[_Records] = []  # its magnetometer messages
        pending = 0  # IMU messages in ``imu``
        for storage in storages:
            for is_imu, starts, ends, raw in _mcap_chunks(storage, self.imu_topic, self.mag_topic):
                imu_at = np.flatnonzero(is_imu)
                mag_at = np.flatnonzero(~is_imu)
                if mag_at.size:
                    # The IMU messages of the block before each magnetometer message.
                    before = pending + np.searchsorted(imu_at, mag_at)
                    mag.append(_Records(raw, starts[mag_at], ends[mag_at], before))
                if imu_at.size:
                    imu.append(_Records(raw, starts[imu_at], ends[imu_at], _NO_COUNTS))
                    pending += imu_at.size
                while pending >= self.block_size:
                    size = self.block_size
                    block_imu, imu = _split(imu, size)
                    cut = [int(np.searchsorted(r.before, size)) for r in mag]
                    block_mag = [r.part(0, c) for r, c in zip(mag, cut, strict=True) if c]
                    mag = [
                        r.part(c, len(r), -size)
                        for r, c in zip(mag, cut, strict=True)
                        if c < len(r)
                    ]
                    pending -= size
                    yield self._records_block(block_imu, block_mag)
        if pending:
            yield self._records_block(imu, mag)

    def _records_block(self, imu: list[_Records], mag: list[_Records]) -> ImuBlock:
        """The block of these message records (:meth:`_block` without a list of messages)."""
        stamps, values = self._decode_records(imu, IMU_TYPE, 28)
        if not mag:
            return self._assemble(stamps, values, None, _NO_COUNTS)
        before = np.concatenate([r.before for r in mag])
        return self._assemble(stamps, values, self._decode_records(mag, MAG_TYPE, 3)[1], before)

    def _decode_records(
        self, records: list[_Records], msgtype: str, doubles: int
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`_decode` of message records: one gather of their bytes where they all have
        one size, else message by message."""
        lengths = np.concatenate([r.ends - r.starts for r in records])
        if np.all(lengths == lengths[0]):
            size = int(lengths[0])
            rows = np.concatenate([_rows(r.raw, r.starts, size) for r in records])
            fast = cdr.decode_rows(msgtype, rows)
            if fast is not None:
                stamps, values, frame_id = fast
                self.counts.frame_ids.add(frame_id)
                return stamps, values[:, :doubles]
        return self._decode([m for r in records for m in r.messages()], msgtype, doubles)

    def _mcap_storages(self) -> list[storage_mcap.McapReader] | None:
        """The bag's MCAP files when their chunks can be read directly, else None."""
        readers = getattr(self._reader, "readers", [])
        if len(readers) != 1 or not self._reader.is2:
            return None
        storage = getattr(readers[0], "storage", None)
        metadata = getattr(storage, "metadata", None)
        if getattr(metadata, "compression_mode", None) == "message":
            return None
        files = getattr(storage, "storages", [storage])
        if not files or not all(_mcap_chunks_in_order(f) for f in files):
            return None
        return list(files)

    def _block(
        self,
        imu_raw: list[bytes | memoryview],
        mag_raw: list[bytes | memoryview],
        mag_before: list[int],
    ) -> ImuBlock:
        # Imu: orientation 4, its covariance 9, angular velocity 3, covariance 9, accel 3.
        stamps, values = self._decode(imu_raw, IMU_TYPE, 28)
        mag_values = self._decode(mag_raw, MAG_TYPE, 3)[1] if mag_raw else None
        return self._assemble(stamps, values, mag_values, np.asarray(mag_before, dtype=np.int64))

    def _assemble(
        self,
        stamps: FloatArray,
        values: FloatArray,
        mag_values: FloatArray | None,
        mag_before: npt.NDArray[np.int64],
    ) -> ImuBlock:
        """A block from its decoded IMU messages (``values``: the Imu doubles) and
        magnetometer messages, ``mag_before[k]`` the IMU messages before magnetometer k."""
        n = stamps.shape[0]
        mag = np.full((n, 3), np.nan)
        self.counts.imu += n
        if mag_values is not None:
            self.counts.mag += mag_values.shape[0]
            # A magnetometer sample goes with the first IMU sample recorded after it; a later
            # one for the same IMU sample replaces an earlier one (numpy assignment keeps the
            # last). Only those recorded after the bag's last IMU sample have none.
            keep = mag_before < n
            mag[mag_before[keep]] = mag_values[keep]
            self.counts.mag_attached += int(np.unique(mag_before[keep]).size)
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


_MESSAGE_OP = 0x05
_MESSAGE_INDEX_OP = 0x07
# A message record: opcode (1), record length (8), channel id (2), sequence (4), log time (8),
# publish time (8), then the message data.
_MESSAGE_HEADER = 31
# A chunk record: opcode, length, start and end time, uncompressed size (3 x 8), CRC (4),
# compression name (4 + len), compressed size (8), then the records.
_CHUNK_CRC_AT = 9 + 24
_CHUNK_DATA_AT = 9 + 40


def _mcap_chunks_in_order(storage: object) -> bool:
    """Whether concatenating the chunks of an MCAP file gives rosbags' message order."""
    if not isinstance(storage, storage_mcap.McapReader) or storage.bio is None:
        return False
    chunks = storage.chunks
    if not chunks:
        return False  # an unindexed file: rosbags scans it record by record
    ordered = sorted(chunks, key=lambda c: c.chunk_start_offset)
    # rosbags merges the chunks by log time, ties by file offset: with the chunks one after
    # the other in time, that is the file order.
    return all(a.message_end_time <= b.message_start_time for a, b in pairwise(ordered))


def _mcap_index(bio: Any, offset: int, channel: int) -> npt.NDArray[np.uint64]:
    """(K, 2) log times and in-chunk offsets from a message index record."""
    bio.seek(offset)
    head = storage_mcap.read_exact(bio, 15)
    op, _, channel_id, size = struct.unpack("<BQHI", head)
    if op != _MESSAGE_INDEX_OP or channel_id != channel or size % 16:
        raise ReaderError(f"invalid message index record at offset {offset}")
    data = storage_mcap.read_exact(bio, size)
    return np.frombuffer(data, dtype="<u8").reshape(-1, 2)


def _mcap_chunks(
    storage: storage_mcap.McapReader, imu_topic: str, mag_topic: str | None
) -> Iterator[tuple[npt.NDArray[np.bool_], npt.NDArray[np.int64], npt.NDArray[np.int64], bytes]]:
    """One MCAP file's IMU and magnetometer messages in rosbags' order, chunk by chunk:
    (is IMU, start and end of each message's data in the chunk, the chunk's bytes).

    Each chunk holding either topic (per its message index, as rosbags decides) is read and
    decompressed once; the records are located through the message index and checked.
    """
    imu = {c.id for c in storage.connections if c.topic == imu_topic}
    mag = {c.id for c in storage.connections if mag_topic and c.topic == mag_topic}
    bio = storage.bio
    if bio is None:
        raise ReaderError("the MCAP file is not open")
    for chunk in sorted(storage.chunks, key=lambda c: c.chunk_start_offset):
        parts = [
            (_mcap_index(bio, chunk.message_index_offsets[cid], cid), cid in imu, cid)
            for cid in sorted(imu | mag)
            if chunk.channel_count.get(cid, 0) and cid in chunk.message_index_offsets
        ]
        if not parts:
            continue
        bio.seek(chunk.chunk_start_offset + _CHUNK_CRC_AT)
        (crc,) = struct.unpack("<I", storage_mcap.read_exact(bio, 4))
        bio.seek(chunk.chunk_start_offset + _CHUNK_DATA_AT + len(chunk.compression))
        raw = storage_mcap.decompress(
            storage_mcap.read_exact(bio, chunk.compressed_size),
            chunk.compression,
            chunk.uncompressed_size,
            crc,
        )
        buf = np.frombuffer(raw, dtype=np.uint8)
        times = np.concatenate([p[0][:, 0] for p in parts])
        offsets = np.concatenate([p[0][:, 1] for p in parts]).astype(np.int64)
        channels = np.concatenate([np.full(len(p[0]), p[2], dtype=np.int64) for p in parts])
        is_imu = np.concatenate([np.full(len(p[0]), p[1], dtype=bool) for p in parts])
        if offsets.size and (offsets.min() < 0 or offsets.max() + _MESSAGE_HEADER > buf.size):
            raise ReaderError("message index points outside its chunk")
        # The records must be where the index says: a message record of that channel, whose
        # data ends inside the chunk.
        fields = _rows(raw, offsets, _MESSAGE_HEADER)
        lengths = fields[:, 1:9].copy().view("<u8")[:, 0].astype(np.int64)
        found = fields[:, 9:11].copy().view("<u2")[:, 0]
        logged = fields[:, 15:23].copy().view("<u8")[:, 0]
        ends = offsets + 9 + lengths
        if not (
            np.all(fields[:, 0] == _MESSAGE_OP)
            and np.array_equal(found, channels)
            and np.array_equal(logged, times)
            and np.all(lengths >= _MESSAGE_HEADER - 9)
            and np.all(ends <= buf.size)
        ):
            raise ReaderError("message index does not match its chunk's records")
        # rosbags yields a chunk's messages sorted by log time, ties in record order.
        order = np.lexsort((offsets, times))
        yield is_imu[order], offsets[order] + _MESSAGE_HEADER, ends[order], raw


_NO_COUNTS = np.empty(0, dtype=np.int64)


def _rows(raw: bytes, starts: npt.NDArray[np.int64], size: int) -> npt.NDArray[np.uint8]:
    """``raw[start : start + size]`` for each start, as the rows of one (N, size) array."""
    windows = np.lib.stride_tricks.sliding_window_view(np.frombuffer(raw, dtype=np.uint8), size)
    return windows[starts]


@dataclass
class _Records:
    """Messages of one chunk (:func:`_mcap_chunks`), their data ``raw[starts:ends]``; for
    magnetometer messages, ``before`` counts the IMU messages of the block before each."""

    raw: bytes
    starts: npt.NDArray[np.int64]
    ends: npt.NDArray[np.int64]
    before: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def part(self, first: int, last: int, shift: int = 0) -> _Records:
        """Messages ``first:last``, with ``shift`` added to ``before``."""
        before = self.before[first:last] + shift if self.before.size else self.before
        return _Records(self.raw, self.starts[first:last], self.ends[first:last], before)

    def messages(self) -> list[memoryview]:
        view = memoryview(self.raw)
        return [view[a:b] for a, b in zip(self.starts.tolist(), self.ends.tolist(), strict=True)]


def _split(records: list[_Records], count: int) -> tuple[list[_Records], list[_Records]]:
    """The first ``count`` messages of ``records`` and the rest."""
    head: list[_Records] = []
    for i, r in enumerate(records):
        if count < len(r):
            if count:
                head.append(r.part(0, count))
            return head, [r.part(count, len(r)), *records[i + 1 :]]
        head.append(r)
        count -= len(r)
    return head, []


# rosbags closes an MCAP chunk after the message that takes it past this size.
_CHUNK_LIMIT = 2**20


def _write_mcap_block(
    writer: Writer,
    storage: storage_mcap.McapWriter,
    stamps_ns: npt.NDArray[np.int64],
    blocks: list[tuple[int, npt.NDArray[np.uint8]]],
) -> None:
    """Append message records to rosbags' MCAP writer exactly as ``writer.write`` would.

    Sample k's message of each channel in turn, as (channel id, (N, size) bytes) blocks;
    the bookkeeping (message index, times, counts, chunk size limit) is rosbags' own.
    """
    n = stamps_ns.shape[0]
    sizes = [_MESSAGE_HEADER + block.shape[1] for _, block in blocks]
    records = np.empty((n, sum(sizes)), dtype=np.uint8)
    stamp_bytes = stamps_ns.astype("<u8").view(np.uint8).reshape(n, 8)
    column = 0
    for (cid, block), size in zip(blocks, sizes, strict=True):
        if block.shape[0] != n:
            raise ValueError(f"expected {n} messages, got {block.shape[0]}")
        header = struct.pack("<BQHI", _MESSAGE_OP, size - 9, cid, 0)
        records[:, column : column + 15] = np.frombuffer(header, dtype=np.uint8)
        records[:, column + 15 : column + 23] = stamp_bytes
        records[:, column + 23 : column + 31] = stamp_bytes
        records[:, column + 31 : column + size] = block
        column += size
    flat = records.reshape(-1)
    # Message m (sample m // T, channel m % T) starts at byte starts[m] of ``flat``.
    per_sample = np.cumsum([0, *sizes])
    starts = (np.arange(n)[:, None] * per_sample[-1] + per_sample[None, :-1]).reshape(-1)
    ends = starts + np.tile(sizes, n)
    width = len(blocks)
    channel_ids = [cid for cid, _ in blocks]
    stamps = np.repeat(stamps_ns, width).astype(np.uint64)
    first = 0
    total = n * width
    while first < total:
        chunk = storage.chunk
        base = chunk.bio.tell()
        # rosbags writes a message, then closes the chunk if it has grown past the limit.
        over = np.flatnonzero(base + ends[first:] - starts[first] > _CHUNK_LIMIT)
        last = first + (int(over[0]) if over.size else total - first - 1)
        offsets = (base + starts[first : last + 1] - starts[first]).astype(np.uint64)
        msgs: dict[int, Any] = chunk.msgs
        part = stamps[first : last + 1]
        # Message m is of channel m % width: each channel's messages are every width-th.
        written: dict[int, int] = {}
        for j in range(min(width, last + 1 - first)):
            cid = channel_ids[(first + j) % width]
            entries = msgs[cid]
            if not isinstance(entries, _MessageIndex):
                msgs[cid] = entries = _MessageIndex(entries)
            entries.add(part[j::width], offsets[j::width])
            written[cid] = written.get(cid, 0) + len(part[j::width])
        low, high = int(part.min()), int(part.max())
        chunk.message_start_time = min(low, chunk.message_start_time)
        chunk.message_end_time = max(high, chunk.message_end_time)
        storage.message_start_time = min(low, storage.message_start_time)
        storage.message_end_time = max(high, storage.message_end_time)
        writer.min_timestamp = min(low, writer.min_timestamp)
        writer.max_timestamp = max(high, writer.max_timestamp)
        for cid, count in written.items():
            storage.channel_stats[cid] += count
            writer.counts[cid] += count
        chunk.bio.write(flat[starts[first] : ends[last]].data)
        if chunk.bio.tell() > _CHUNK_LIMIT:
            _close_mcap_chunk(storage)
        first = last + 1


class _MessageIndex:
    """A chunk's message index entries (log time, offset) of one channel, kept as arrays.

    Stands in for the list of tuples rosbags keeps (its writer appends tuples, its
    ``close_chunk`` takes ``len`` and iterates pairs); the block writer adds arrays, and
    :func:`_close_mcap_chunk` packs them without a tuple per message.
    """

    def __init__(self, entries: list[tuple[int, int]]) -> None:
        self._parts: list[npt.NDArray[np.uint64]] = []
        self._count = 0
        for entry in entries:
            self.append(entry)

    def add(self, times: npt.NDArray[np.uint64], offsets: npt.NDArray[np.uint64]) -> None:
        self._parts.append(np.column_stack([times, offsets]))
        self._count += times.shape[0]

    def append(self, entry: tuple[int, int]) -> None:
        self._parts.append(np.array([entry], dtype=np.uint64))
        self._count += 1

    def table(self) -> npt.NDArray[np.uint64]:
        """(N, 2) log times and offsets, in the order they were added."""
        return np.concatenate(self._parts) if self._parts else np.empty((0, 2), np.uint64)

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter([(int(t), int(o)) for t, o in self.table().tolist()])


def _close_mcap_chunk(storage: storage_mcap.McapWriter) -> None:
    """rosbags' ``McapWriter.close_chunk``, with each message index packed in one go."""
    chunk = storage.chunk
    size = chunk.bio.tell()
    data = chunk.bio.getbuffer()  # no copy of the chunk's bytes (the compressors take buffers)
    compressed = storage.compressor(data)  # type: ignore[arg-type]
    name = storage.compression.encode()
    head = struct.pack("<QQQI", chunk.message_start_time, chunk.message_end_time, size, 0)
    body = head + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(compressed))
    bio = storage.bio
    chunk_start = bio.tell()
    bio.write(struct.pack("<BQ", 0x06, len(body) + len(compressed)) + body)
    bio.write(compressed)
    compressed_size = len(compressed)
    del compressed
    data.release()
    chunk_end = bio.tell()
    offsets: list[tuple[int, int]] = []
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, bio.tell()))
        if isinstance(msgs, _MessageIndex):
            index = msgs.table().astype("<u8").tobytes()
        else:
            index = np.array(msgs, dtype="<u8").reshape(-1, 2).tobytes()
        bio.write(struct.pack("<BQHI", _MESSAGE_INDEX_OP, 6 + len(index), cid, len(index)))
        bio.write(index)
    rec = BytesIO()
    rec.write(
        struct.pack(
            "<QQQQI",
            chunk.message_start_time,
            chunk.message_end_time,
            chunk_start,
            chunk_end - chunk_start,
            len(offsets) * 10,
        )
    )
    for cid, offset in offsets:
        rec.write(struct.pack("<HQ", cid, offset))
    rec.write(struct.pack("<Q", bio.tell() - chunk_end))
    rec.write(struct.pack("<I", len(name)) + name)
    rec.write(struct.pack("<QQ", compressed_size, size))
    storage.chunks.append(rec)
    storage.chunk = storage_mcap.PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))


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

    def add_topic(self, topic: str, msgtype: str, latched: bool = False) -> None:
        written = written_typestore()
        store = written if msgtype in written.fielddefs else typestore()
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=store, offered_qos_profiles=[_qos(latched)]
        )

    def write(self, topic: str, stamp_s: float, message: Any) -> None:
        connection = self._connections[topic]
        raw = typestore().serialize_cdr(message, connection.msgtype)
        self._writer.write(connection, round(stamp_s * 1e9), raw)

    def write_raw(self, topic: str, stamp_s: float, raw: bytes) -> None:
        self._writer.write(self._connections[topic], round(stamp_s * 1e9), raw)

    def write_block(
        self, stamps_s: npt.ArrayLike, messages: Sequence[tuple[str, npt.NDArray[np.uint8]]]
    ) -> None:
        """Write N samples of one or more topics: sample k of each topic in turn, then k + 1.

        Parameters
        ----------
        stamps_s : (N,) receive stamps, s (rounded to the nanosecond)
        messages : (topic, (N, size) CDR bytes, one message per row) per topic

        Equal to calling :meth:`write_raw` for each message in that order (the same bytes
        in the file); for MCAP storage the records are built as one array.
        """
        stamps_ns = np.round(np.asarray(stamps_s, dtype=np.float64).reshape(-1) * 1e9).astype(
            np.int64
        )
        n = stamps_ns.shape[0]
        if n == 0 or not messages:
            return
        storage = self._writer.storage
        if (
            not isinstance(storage, storage_mcap.McapWriter)
            or self._writer.compression_mode == CompressionMode.MESSAGE
        ):
            stamps = stamps_ns.tolist()
            rows = [(self._connections[t], block) for t, block in messages]
            for k in range(n):
                for connection, block in rows:
                    self._writer.write(connection, stamps[k], block[k].tobytes())
            return
        _write_mcap_block(
            self._writer,
            storage,
            stamps_ns,
            [(self._connections[t].id, block) for t, block in messages],
        )

    def set_custom_data(self, key: str, value: str) -> None:
        self._writer.set_custom_data(key, value)

    def flush(self) -> None:
        """Put what was written so far into the file for good: an MCAP chunk is closed and
        indexed (as when it fills), an sqlite3 transaction committed. After a crash,
        :func:`reindex` recovers everything up to the last flush."""
        storage = self._writer.storage
        try:
            if isinstance(storage, storage_mcap.McapWriter):
                if storage.chunk.msgs:
                    _close_mcap_chunk(storage)
                storage.bio.flush()
            elif storage is not None:
                storage.conn.commit()  # type: ignore[attr-defined]
        except (OSError, sqlite3.Error) as error:
            raise BagError(f"{self.path}: cannot write the recording ({error})") from None

    def close(self) -> None:
        try:
            self._writer.close()
        except WriterError as error:
            raise BagError(f"{self.path}: could not finish the recording ({error})") from None

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Recordings whose writer did not finish


_MCAP_MAGIC = b"\x89MCAP0\r\n"
_SCHEMA_OP, _CHANNEL_OP, _CHUNK_OP = 0x03, 0x04, 0x06
_CHUNK_INDEX_OP, _STATISTICS_OP, _SUMMARY_OFFSET_OP, _DATA_END_OP, _FOOTER_OP = (
    0x08,
    0x0B,
    0x0E,
    0x0F,
    0x02,
)
# Records that only come after the data section (its end, the summary, the footer).
_AFTER_DATA = {0x02, 0x08, 0x0A, 0x0B, 0x0C, 0x0D, 0x0E, 0x0F}


@dataclass(frozen=True)
class Reindexed:
    """What :func:`reindex` made of a recording: its storage, messages and topics, and the
    bytes of an unfinished record at the end of the storage file that were left out."""

    storage: str
    messages: int
    topics: int
    dropped_bytes: int


def _storage_file(path: Path) -> tuple[Path, str]:
    files = [p for p in sorted(path.iterdir()) if p.suffix in (".mcap", ".db3")]
    compressed = [p.name for p in path.iterdir() if p.name.endswith((".mcap.zstd", ".db3.zstd"))]
    if compressed and not files:
        raise BagError(
            f"{path}: {compressed[0]} is compressed, and rosbag2 compresses a file only once "
            "its recording is closed: nothing to reindex"
        )
    if len(files) != 1:
        found = ", ".join(p.name for p in files) or "none"
        raise BagError(f"{path}: expected one .mcap or .db3 storage file, found {found}")
    return files[0], "mcap" if files[0].suffix == ".mcap" else "sqlite3"


def unfinished(path: Path) -> bool:
    """Whether the bag directory ``path`` looks like a recording that was not closed: no
    metadata.yaml, or an MCAP file without its footer."""
    try:
        storage, kind = _storage_file(path)
    except BagError:
        return False
    if not (path / "metadata.yaml").is_file():
        return True
    if kind != "mcap":
        return False
    with storage.open("rb") as bio:
        size = bio.seek(0, os.SEEK_END)
        bio.seek(max(0, size - len(_MCAP_MAGIC)))
        return bio.read() != _MCAP_MAGIC


def reindex(path: Path) -> Reindexed:
    """Make a recording whose writer did not finish (killed, crashed, cut short) readable.

    An MCAP file keeps every chunk written in full with its message index; an unfinished
    record at its end is cut off, and the file gets the summary and footer its writer did
    not write. An sqlite3 file keeps every committed transaction (opening it rolls back the
    one in progress). Then metadata.yaml is written from the storage (custom data of an
    earlier metadata.yaml kept), as `ros2 bag reindex` does.

    Raises
    ------
    BagError
        Not a bag directory, no single storage file, a storage file that is not one, or a
        recording that is complete already.
    """
    if not path.is_dir():
        raise BagError(f"{path}: not a bag directory")
    storage, kind = _storage_file(path)
    if not unfinished(path):
        raise BagError(f"{path}: the recording is complete (metadata.yaml, storage closed)")
    custom = _custom_data(path / "metadata.yaml")
    dropped = 0
    try:
        if kind == "mcap":
            dropped = _repair_mcap(storage)
        else:
            _roll_back_sqlite(storage)
        reader: storage_mcap.McapReader | Sqlite3Reader = (
            storage_mcap.McapReader(storage) if kind == "mcap" else Sqlite3Reader(storage)
        )
        reader.open()
        try:
            connections = list(reader.connections)
            meta = reader.metadata
        finally:
            reader.close()
    except (ReaderError, OSError, sqlite3.Error, EOFError, zstd.ZstdError) as error:
        raise BagError(f"{path}: cannot recover {storage.name} ({error})") from None
    count = sum(c.msgcount for c in connections)
    start = meta.start_time if count else 0
    duration = max(0, meta.end_time - 1 - meta.start_time) if count else 0
    info = {
        "version": 9,
        "storage_identifier": kind,
        "relative_file_paths": [storage.name],
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": c.topic,
                    "type": c.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": dump_qos_v9(_offered_qos(c)),
                    "type_description_hash": c.digest or _type_hash(c.msgtype),
                },
                "message_count": c.msgcount,
            }
            for c in connections
        ],
        "compression_format": "",
        "compression_mode": "",
        "files": [
            {
                "path": storage.name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }
        ],
        "custom_data": custom or None,
        "ros_distro": "rosbags",
    }
    text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
    target = path / "metadata.yaml"
    staging = target.with_name(".metadata.yaml.reindex")
    try:
        staging.write_text(text)
        os.replace(staging, target)
    except OSError as error:
        staging.unlink(missing_ok=True)
        raise BagError(f"{path}: cannot write metadata.yaml ({error.strerror or error})") from None
    return Reindexed(kind, count, len(connections), dropped)


def _offered_qos(connection: Connection) -> list[Qos]:
    ext = connection.ext
    return list(ext.offered_qos_profiles) if isinstance(ext, ConnectionExtRosbag2) else []


def _custom_data(metadata: Path) -> dict[str, str]:
    """The custom data of a metadata.yaml, empty where there is none (or no such file)."""
    try:
        info = yaml.safe_load(metadata.read_text()).get("rosbag2_bagfile_information", {})
        data = info.get("custom_data") or {}
    except (OSError, yaml.YAMLError, AttributeError):
        return {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _type_hash(msgtype: str) -> str:
    store = typestore()
    return store.hash_rihs01(msgtype) if msgtype in store.fielddefs else ""


def _roll_back_sqlite(db: Path) -> None:
    """Open the database as a writer would: sqlite rolls back the transaction a crash left
    in its journal (rosbags reads databases as immutable, journal unseen)."""
    connection = sqlite3.connect(db)
    try:
        connection.execute("SELECT count(*) FROM messages").fetchone()
    finally:
        connection.close()


@dataclass
class _ScannedChunk:
    """A chunk record of an unfinished MCAP file and the message index records after it."""

    start: int
    length: int
    head: bytes  # start and end time, uncompressed size, CRC: the first 28 bytes of the record
    compression: str
    compressed_size: int
    counts: dict[int, int]  # messages per channel
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_length: int = 0

    @property
    def complete(self) -> bool:
        return self.counts.keys() <= self.index_offsets.keys()


def _inner_records(data: bytes) -> Iterator[tuple[int, bytes]]:
    """(opcode, the whole record) of the records in a decompressed chunk."""
    at = 0
    while at + 9 <= len(data):
        (length,) = struct.unpack_from("<Q", data, at + 1)
        end = at + 9 + length
        if end > len(data):
            raise ReaderError("a record inside a chunk runs past its end")
        yield data[at], data[at:end]
        at = end


def _repair_mcap(file: Path) -> int:
    """Cut an unfinished MCAP file after its last chunk written in full with its message
    index, and write the summary and footer; returns the bytes cut off."""
    schemas: dict[int, bytes] = {}
    channels: dict[int, bytes] = {}
    chunks: list[_ScannedChunk] = []
    with file.open("r+b") as bio:
        size = bio.seek(0, os.SEEK_END)
        bio.seek(0)
        if bio.read(8) != _MCAP_MAGIC or bio.read(1) != b"\x01":
            raise ReaderError("not an MCAP file")
        (length,) = struct.unpack("<Q", storage_mcap.read_exact(bio, 8))
        good_end = at = 17 + length
        while at + 9 <= size:
            bio.seek(at)
            op, length = struct.unpack("<BQ", bio.read(9))
            end = at + 9 + length
            if op in _AFTER_DATA or end > size or (op == _CHUNK_OP and not _done(chunks)):
                break
            record = bio.read(length)
            if op == _CHUNK_OP:
                chunks.append(_scan_chunk(at, record, schemas, channels))
            elif op == _MESSAGE_INDEX_OP and chunks:
                chunks[-1].index_offsets[struct.unpack_from("<H", record)[0]] = at
                chunks[-1].index_length += 9 + length
            elif op in (_SCHEMA_OP, _CHANNEL_OP):
                table = schemas if op == _SCHEMA_OP else channels
                table[struct.unpack_from("<H", record)[0]] = _record(op, record)
            elif op == _MESSAGE_OP:
                raise ReaderError("messages outside chunks: not a recording rosbags wrote")
            at = end
            if _done(chunks):
                good_end = at
        if not _done(chunks):
            chunks.pop()  # the crash came between a chunk and its message index
        bio.truncate(good_end)
        bio.seek(good_end)
        _write_mcap_summary(bio, schemas, channels, chunks)
    return int(size - good_end)


def _done(chunks: list[_ScannedChunk]) -> bool:
    return not chunks or chunks[-1].complete


def _scan_chunk(
    at: int, record: bytes, schemas: dict[int, bytes], channels: dict[int, bytes]
) -> _ScannedChunk:
    """A chunk record's facts, its schema and channel records added to the tables."""
    uncompressed, crc = struct.unpack_from("<QI", record, 16)
    (name_length,) = struct.unpack_from("<I", record, 28)
    compression = record[32 : 32 + name_length].decode()
    (compressed_size,) = struct.unpack_from("<Q", record, 32 + name_length)
    payload = record[40 + name_length : 40 + name_length + compressed_size]
    counts: dict[int, int] = defaultdict(int)
    raw = storage_mcap.decompress(payload, compression, uncompressed, crc)
    for op, inner in _inner_records(raw):
        (key,) = struct.unpack_from("<H", inner, 9)
        if op == _SCHEMA_OP:
            schemas[key] = inner
        elif op == _CHANNEL_OP:
            channels[key] = inner
        elif op == _MESSAGE_OP:
            counts[key] += 1
    return _ScannedChunk(at, 9 + len(record), record[:28], compression, compressed_size, counts)


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _write_mcap_summary(
    bio: Any,
    schemas: dict[int, bytes],
    channels: dict[int, bytes],
    chunks: list[_ScannedChunk],
) -> None:
    """The data end, summary and footer of an MCAP file whose data section ends here."""
    bio.write(_record(_DATA_END_OP, struct.pack("<I", 0)))
    summary_start = bio.tell()
    groups: list[tuple[int, int, int]] = []  # (opcode, start, length) of each summary group

    def group(op: int, records: Iterator[bytes] | list[bytes]) -> None:
        start = bio.tell()
        for record in records:
            bio.write(record)
        if bio.tell() > start:
            groups.append((op, start, bio.tell() - start))

    group(_SCHEMA_OP, [schemas[k] for k in sorted(schemas)])
    group(_CHANNEL_OP, [channels[k] for k in sorted(channels)])
    group(
        _CHUNK_INDEX_OP,
        [
            _record(
                _CHUNK_INDEX_OP,
                c.head[:16]
                + struct.pack("<QQI", c.start, c.length, 10 * len(c.index_offsets))
                + b"".join(struct.pack("<HQ", k, v) for k, v in sorted(c.index_offsets.items()))
                + struct.pack("<QI", c.index_length, len(c.compression))
                + c.compression.encode()
                + struct.pack("<Q", c.compressed_size)
                + c.head[16:24],
            )
            for c in chunks
        ],
    )
    counts: dict[int, int] = defaultdict(int)
    for c in chunks:
        for cid, n in c.counts.items():
            counts[cid] += n
    times = [struct.unpack_from("<QQ", c.head) for c in chunks if c.counts]
    first = min((t[0] for t in times), default=0)
    last = max((t[1] for t in times), default=0)
    per_channel = b"".join(struct.pack("<HQ", k, counts[k]) for k in sorted(counts))
    statistics = struct.pack(
        "<QHIIIIQQI",
        sum(counts.values()),
        len(schemas),
        len(channels),
        0,
        0,
        len(chunks),
        first,
        last,
        len(per_channel),
    )
    group(_STATISTICS_OP, [_record(_STATISTICS_OP, statistics + per_channel)])
    offsets_start = bio.tell()
    for op, start, length in groups:
        bio.write(_record(_SUMMARY_OFFSET_OP, struct.pack("<BQQ", op, start, length)))
    bio.write(_record(_FOOTER_OP, struct.pack("<QQI", summary_start, offsets_start, 0)))
    bio.write(_MCAP_MAGIC)
