"""odom -> base_link on /tf: each odometry/ins pose as a TransformStamped, or one line saying
that no transform is broadcast when tf2_ros cannot be imported."""

from __future__ import annotations

import sys
import types
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message

from gx2_driver.messages import MessageBytes
from inalign_core.navigation import NavOutput
from inalign_core.rotation import quat_normalize
from inalign_nodes.conversions import ODOMETRY_DOUBLES, mounting_quaternion, odometry_rows
from inalign_nodes.strapdown_node import StrapdownNode
from inalign_nodes.tf_broadcast import OdomTransformBroadcaster, odometry_transform

LINE = "transform is broadcast"


class FakeBroadcaster:
    """tf2_ros.TransformBroadcaster's interface: made with the node, sendTransform(list)."""

    def __init__(self, node: Any, qos: Any = None) -> None:
        self.node = node
        self.messages: list[list[TransformStamped]] = []

    def sendTransform(self, transform: Any) -> None:
        self.messages.append(list(transform))


def fake_tf2_ros() -> types.ModuleType:
    module = types.ModuleType("tf2_ros")
    module.TransformBroadcaster = FakeBroadcaster  # type: ignore[attr-defined]
    return module


@pytest.fixture
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _output(n: int = 5) -> NavOutput:
    rng = np.random.default_rng(8)
    a = rng.normal(size=(n, 6, 6))
    return NavOutput(
        stamp_s=1_700_000_000.123456789 + np.arange(n) / 285.714,
        q_enu_flu=quat_normalize(rng.normal(size=(n, 4))),
        pos_enu_m=rng.normal(size=(n, 3)),
        vel_enu_m_s=rng.normal(size=(n, 3)),
        vel_body_m_s=rng.normal(size=(n, 3)),
        omega_body_rad_s=rng.normal(size=(n, 3)),
        pose_cov=a @ np.swapaxes(a, 1, 2),
        twist_cov=a @ np.swapaxes(a, 1, 2),
        accel_bias_m_s2=np.zeros((n, 3)),
    )


def test_the_transform_has_the_stamp_frames_and_pose_of_the_odometry_message() -> None:
    out = _output()
    # A mounting rotation, so that base_link's pose differs from the IMU's.
    rows = odometry_rows(out, mounting_quaternion([2.0, -1.0, 90.0])).tolist()
    odometry = MessageBytes("odom", ODOMETRY_DOUBLES, "base_link")
    for stamp, row in zip(out.stamp_s.tolist(), rows, strict=True):
        transform = odometry_transform(stamp, row, "odom", "base_link")
        message = deserialize_message(odometry(stamp, row), Odometry)
        assert isinstance(transform, TransformStamped)
        assert transform.header == message.header
        assert transform.header.frame_id == "odom" and transform.child_frame_id == "base_link"
        p, q = message.pose.pose.position, message.pose.pose.orientation
        t, r = transform.transform.translation, transform.transform.rotation
        assert (t.x, t.y, t.z) == (p.x, p.y, p.z)
        assert (r.x, r.y, r.z, r.w) == (q.x, q.y, q.z, q.w)


def test_the_broadcaster_sends_the_transforms_of_a_block_in_one_message() -> None:
    out = _output()
    rows = odometry_rows(out, mounting_quaternion([0.0, 0.0, 0.0])).tolist()
    fake = FakeBroadcaster(None)
    broadcaster = OdomTransformBroadcaster(fake, "odom", "base_link")
    stamps = out.stamp_s.tolist()
    broadcaster.send(stamps, rows)
    (sent,) = fake.messages
    expected = [
        odometry_transform(s, r, "odom", "base_link") for s, r in zip(stamps, rows, strict=True)
    ]
    assert sent == expected and broadcaster.sent == len(rows)


def test_without_tf2_ros_one_line_at_start_says_that_no_transform_is_broadcast(
    context: Context, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "tf2_ros", None)  # `import tf2_ros` raises ImportError
    node = StrapdownNode(context=context)
    try:
        lines = [line for line in capfd.readouterr().err.splitlines() if LINE in line]
        assert len(lines) == 1, lines
        assert "no odom -> base_link transform is broadcast: tf2_ros cannot be imported" in lines[0]
        assert node.tf is None
        status = {kv.key: kv.value for kv in node.diagnostic_status().values}
        assert status["transforms_broadcast"] == "off"
    finally:
        node.destroy_node()


def test_with_tf2_ros_the_node_makes_its_broadcaster_unless_publish_tf_is_false(
    context: Context, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "tf2_ros", fake_tf2_ros())
    node = StrapdownNode(context=context)
    try:
        assert node.tf is not None and isinstance(node.tf.broadcaster, FakeBroadcaster)
        assert node.tf.broadcaster.node is node
        assert (node.tf.odom_frame, node.tf.base_frame) == ("odom", "base_link")
    finally:
        node.destroy_node()
    off = StrapdownNode(context=context, parameter_overrides=[Parameter("publish_tf", value=False)])
    try:
        assert off.tf is None
    finally:
        off.destroy_node()
    assert LINE not in capfd.readouterr().err
