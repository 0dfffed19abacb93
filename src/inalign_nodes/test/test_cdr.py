"""The block CDR encoder writes what rclpy serialises (padding aside), and decodes it back."""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Imu, MagneticField

from gx2_driver.messages import MessageBytes, stamp_parts
from inalign_nodes import cdr

CASES = [
    ("sensor_msgs/msg/Imu", Imu, "imu_link", ""),
    ("sensor_msgs/msg/Imu", Imu, "imu", ""),
    ("sensor_msgs/msg/MagneticField", MagneticField, "a_longer_frame_name", ""),
    ("geometry_msgs/msg/PoseStamped", PoseStamped, "odom", ""),
    ("geometry_msgs/msg/PoseWithCovarianceStamped", PoseWithCovarianceStamped, "odom", ""),
    ("nav_msgs/msg/Odometry", Odometry, "odom", "base_link"),
    ("nav_msgs/msg/Odometry", Odometry, "o", "base_footprint"),
]


def _fill(message: object, values: np.ndarray) -> None:
    """Put the values into the message's float fields in declaration order."""
    it = iter(values.tolist())

    def visit(obj: object) -> None:
        for name in obj.get_fields_and_field_types():  # type: ignore[attr-defined]
            if name in ("header", "child_frame_id"):
                continue
            child = getattr(obj, name)
            if isinstance(child, float):
                setattr(obj, name, next(it))
            elif hasattr(child, "get_fields_and_field_types"):
                visit(child)
            else:  # fixed-size covariance array
                setattr(obj, name, [next(it) for _ in range(len(child))])

    visit(message)


@pytest.mark.parametrize(("msgtype", "cls", "frame_id", "child"), CASES)
def test_block_encoding_equals_rclpy_serialisation(
    msgtype: str, cls: type, frame_id: str, child: str
) -> None:
    rng = np.random.default_rng(7)
    lay = cdr.layout(msgtype, frame_id, child)
    stamps = np.array([0.0, 1000.123456789, 1_765_000_000.5])
    values = rng.normal(size=(3, lay.doubles))
    block = cdr.encode(lay, stamps, values)
    for i in range(3):
        message = cls()
        message.header.frame_id = frame_id
        message.header.stamp.sec, message.header.stamp.nanosec = divmod(
            round(stamps[i] * 1e9), 1_000_000_000
        )
        if child:
            message.child_frame_id = child
        _fill(message, values[i])
        ours, theirs = block[i].tobytes(), serialize_message(message)
        # rclpy leaves its alignment padding uninitialised: compare lengths, then values.
        assert len(ours) == len(theirs)
        assert deserialize_message(ours, cls) == message
        start = lay.values_offset
        assert ours[start:] == theirs[start:]
        assert ours[:16] == theirs[:16]


@pytest.mark.parametrize(("msgtype", "cls", "frame_id", "child"), CASES)
def test_decoding_returns_the_encoded_values(
    msgtype: str, cls: type, frame_id: str, child: str
) -> None:
    lay = cdr.layout(msgtype, frame_id, child)
    values = np.random.default_rng(3).normal(size=(5, lay.doubles))
    stamps = 1000.0 + np.arange(5) * 0.01
    block = cdr.encode(lay, stamps, values)
    decoded = cdr.decode(msgtype, [row.tobytes() for row in block])
    assert decoded is not None
    np.testing.assert_allclose(decoded[0], stamps, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(decoded[1], values)
    assert decoded[2] == frame_id


def test_mixed_layouts_are_left_to_the_slow_path() -> None:
    a = cdr.encode(cdr.layout("sensor_msgs/msg/Imu", "a"), [1.0], np.zeros((1, 37)))
    b = cdr.encode(cdr.layout("sensor_msgs/msg/Imu", "abcde"), [1.0], np.zeros((1, 37)))
    assert cdr.decode("sensor_msgs/msg/Imu", [a[0].tobytes(), b[0].tobytes()]) is None
    big_endian = b"\x00\x00" + a[0].tobytes()[2:]
    assert cdr.decode("sensor_msgs/msg/Imu", [big_endian]) is None


@pytest.mark.parametrize("frame_id", ["imu_link", "imu", "", "a_longer_frame_name"])
@pytest.mark.parametrize(
    ("msgtype", "cls"),
    [("sensor_msgs/msg/Imu", Imu), ("sensor_msgs/msg/MagneticField", MagneticField)],
)
def test_single_message_decoder_reads_what_rclpy_serialises(
    msgtype: str, cls: type, frame_id: str
) -> None:
    decoder = cdr.MessageDecoder(msgtype)
    rng = np.random.default_rng(11)
    for stamp_ns in (0, 1_000_123_456_789, 1_765_000_000_500_000_000):
        message = cls()
        message.header.frame_id = frame_id
        message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        values = rng.normal(size=cdr.DOUBLES[msgtype])
        _fill(message, values)
        decoded = decoder(serialize_message(message))
        assert decoded is not None
        stamp, got, frame = decoded
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        # The same stamp as the block decoder's (and the nodes' stamp_seconds).
        assert stamp == float(sec) + float(nsec) * 1e-9
        np.testing.assert_array_equal(got, values)
        assert frame == frame_id


def test_single_message_decoder_refuses_other_layouts() -> None:
    decoder = cdr.MessageDecoder("sensor_msgs/msg/Imu")
    good = cdr.encode(cdr.layout("sensor_msgs/msg/Imu", "imu_link"), [1.0], np.ones((1, 37)))
    raw = good[0].tobytes()
    assert decoder(raw) is not None
    assert decoder(b"\x00\x00" + raw[2:]) is None  # big-endian encapsulation
    assert decoder(raw[:-8]) is None  # truncated
    assert decoder(raw + b"\x00" * 8) is None  # longer than the layout
    assert decoder(raw[:10]) is None
    with pytest.raises(KeyError):
        cdr.MessageDecoder("nav_msgs/msg/Odometry")


@pytest.mark.parametrize(
    ("msgtype", "frame_id", "child"),
    [
        ("nav_msgs/msg/Odometry", "odom", "base_link"),
        ("nav_msgs/msg/Odometry", "o", "base_link_xyz"),
        ("sensor_msgs/msg/Imu", "imu_link", None),
        ("sensor_msgs/msg/Imu", "imu", None),
        ("sensor_msgs/msg/MagneticField", "", None),
    ],
)
def test_one_message_packs_to_the_bytes_of_the_block_encoder(
    msgtype: str, frame_id: str, child: str | None
) -> None:
    rng = np.random.default_rng(5)
    lay = cdr.layout(msgtype, frame_id, child or "")
    stamps = [1.0, 1734567890.123456789, 12.9999999996, 0.5e-9, 1.5e-9, 7.0000000005]
    values = rng.normal(size=(len(stamps), lay.doubles))
    block = cdr.encode(lay, stamps, values)
    one = MessageBytes(frame_id, lay.doubles, child)
    for stamp, row, expected in zip(stamps, values, block, strict=True):
        assert one(stamp, row.tolist()) == expected.tobytes()


def test_a_decoded_stamp_survives_encoding_and_decoding_again() -> None:
    # Stamps as a node decodes them at today's Unix times (float64 spacing 238 ns): what it
    # publishes with such a stamp (the alignment result) must decode to the same float.
    rng = np.random.default_rng(11)
    sec = rng.integers(1_700_000_000, 1_900_000_000, 2000)
    nsec = rng.integers(0, 1_000_000_000, 2000)
    stamps = sec + nsec * 1e-9
    lay = cdr.layout("sensor_msgs/msg/Imu", "imu_link")
    block = cdr.encode(lay, stamps, np.zeros((2000, 37)))
    decoded = cdr.decode("sensor_msgs/msg/Imu", [row.tobytes() for row in block])
    assert decoded is not None
    np.testing.assert_array_equal(decoded[0], stamps)
    for stamp in stamps[:200].tolist():
        sec_, nsec_ = stamp_parts(stamp)
        assert sec_ + nsec_ * 1e-9 == stamp
