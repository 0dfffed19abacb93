"""odom -> base_link on /tf with the pose of each odometry/ins message, through tf2_ros.

An odometry source is the authority for the transform from its frame to the robot's
(REP-105), and consumers such as RViz and nav2 look the pose up in tf rather than on the
topic. tf2_ros comes with a ROS 2 install (ros-jazzy-tf2-ros), not with the PyPI wheels: where
it cannot be imported the node says so once, at start, and publishes odometry/ins alone.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

from geometry_msgs.msg import TransformStamped
from rclpy.node import Node

from gx2_driver.messages import stamp_parts


def odometry_transform(
    stamp_s: float, row: Sequence[float], odom_frame: str, base_frame: str
) -> TransformStamped:
    """The transform of one `odometry/ins` row (:func:`conversions.odometry_rows`): the pose
    of ``base_frame`` in ``odom_frame`` (position, then orientation x, y, z, w), stamped as the
    odometry message of the same sample."""
    message = TransformStamped()
    message.header.stamp.sec, message.header.stamp.nanosec = stamp_parts(stamp_s)
    message.header.frame_id = odom_frame
    message.child_frame_id = base_frame
    translation, rotation = message.transform.translation, message.transform.rotation
    translation.x, translation.y, translation.z = row[0], row[1], row[2]
    rotation.x, rotation.y, rotation.z, rotation.w = row[3], row[4], row[5], row[6]
    return message


class OdomTransformBroadcaster:
    """Sends the transform of each odometry row through a ``tf2_ros.TransformBroadcaster``."""

    def __init__(self, broadcaster: Any, odom_frame: str, base_frame: str) -> None:
        self.broadcaster = broadcaster
        self.odom_frame = odom_frame
        self.base_frame = base_frame
        self.sent = 0

    def send(self, stamps: Sequence[float], rows: Sequence[Sequence[float]]) -> None:
        """One transform per odometry row (stamps (N,) s, rows (N, 85)), in one /tf message."""
        self.broadcaster.sendTransform(
            [
                odometry_transform(stamp, row, self.odom_frame, self.base_frame)
                for stamp, row in zip(stamps, rows, strict=True)
            ]
        )
        self.sent += len(rows)


def odom_broadcaster(
    node: Node, publish_tf: bool, odom_frame: str, base_frame: str
) -> OdomTransformBroadcaster | None:
    """The node's broadcaster, or None when there is none: ``publish_tf`` false, or tf2_ros
    not importable (then one log line says that no transform is broadcast, and why)."""
    if not publish_tf:
        return None
    try:
        tf2_ros = importlib.import_module("tf2_ros")
    except ImportError as error:
        node.get_logger().info(
            f"no {odom_frame} -> {base_frame} transform is broadcast: tf2_ros cannot be imported "
            f"({error}; a ROS 2 install has it in ros-jazzy-tf2-ros, the PyPI wheels do not); "
            "odometry/ins carries the pose (publish_tf false leaves this line out)"
        )
        return None
    return OdomTransformBroadcaster(tf2_ros.TransformBroadcaster(node), odom_frame, base_frame)
