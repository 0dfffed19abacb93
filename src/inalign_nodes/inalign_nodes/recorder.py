"""inalign_recorder: records topics of the live graph into a rosbag2 (rosbags), closed on Ctrl-C.

For machines with the ROS wheels only (no rosbag2): subscribes to each listed topic once a
publisher of it appears, with the reliability and durability its publishers offer (latched
topics stay latched in the bag), and writes every message as received, the serialised bytes
unchanged, stamped with the receive time of the node's clock (simulated under
``use_sim_time``), as `ros2 bag record` does.

What it has written goes into the file for good every :data:`FLUSH_PERIOD_S` (an MCAP chunk
closed and indexed, an sqlite3 transaction committed): should the recorder be killed, `inalign
reindex` recovers all but the last second.
"""

from __future__ import annotations

import functools
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import try_shutdown

from gx2_driver.startup import node_arguments, parameter_lines
from inalign_nodes.bagio import BagError, BagWriter, typestore
from inalign_nodes.node_support import CONFIG_ERRORS, init_ros, spin

DEFAULT_TOPICS = [
    "/imu/data_raw",
    "/imu/mag",
    "/imu/data",
    "/alignment/result",
    "/alignment/initial_pose",
    "/odometry/ins",
    "/diagnostics",
]
DISCOVERY_PERIOD_S = 0.2
FLUSH_PERIOD_S = 1.0
PARAMETERS = (
    ("topics", DEFAULT_TOPICS, "topics to record (absolute names)"),
    ("output", "inalign_recording", "bag directory to create"),
    ("storage", "mcap", "mcap or sqlite3"),
)
STARTUP_ERRORS: tuple[type[BaseException], ...] = (BagError, *CONFIG_ERRORS)
DESCRIPTION = (
    "Records the listed topics into a rosbag2 (mcap or sqlite3), each message as received, "
    "stamped with its receive time; written for good every second; closed on SIGINT or SIGTERM."
)


def message_class(msgtype: str) -> Any:
    """The Python class of a type name like ``sensor_msgs/msg/Imu``."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class RecorderNode(Node):
    """Subscribes to the `topics` parameter's topics and writes them to the bag `output`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("inalign_recorder", **kwargs)
        value = {
            name: self.declare_parameter(
                name, default, ParameterDescriptor(description=text, read_only=True)
            ).value
            for name, default, text in PARAMETERS
        }
        topics = value["topics"]
        output = str(value["output"])
        storage = str(value["storage"])
        self.topics = [self.resolve_topic_name(str(t)) for t in topics]
        self.writer = BagWriter(Path(output), storage=storage)
        self.counts: dict[str, int] = {}
        self._closed = False
        self._unknown: set[str] = set()
        self.create_timer(DISCOVERY_PERIOD_S, self._discover)
        self.create_timer(FLUSH_PERIOD_S, self.writer.flush)
        self.get_logger().info(f"recording {', '.join(self.topics)} into {output}")

    def _discover(self) -> None:
        """Subscribe to listed topics that have appeared since the last look."""
        known = dict(self.get_topic_names_and_types())
        for topic in self.topics:
            if topic in self.counts or topic not in known or topic in self._unknown:
                continue
            msgtype = known[topic][0]
            try:
                cls = message_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                cls = None
            if cls is None or msgtype not in typestore().types:
                self.get_logger().warning(f"{topic}: type {msgtype} cannot be recorded, skipped")
                self._unknown.add(topic)
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            latched = all(
                p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers
            )
            reliable = all(
                p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers
            )
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=1 if latched else 1000,
                reliability=ReliabilityPolicy.RELIABLE
                if reliable
                else ReliabilityPolicy.BEST_EFFORT,
                durability=DurabilityPolicy.TRANSIENT_LOCAL
                if latched
                else DurabilityPolicy.VOLATILE,
            )
            self.writer.add_topic(topic, msgtype, latched=latched)
            self.counts[topic] = 0
            self.create_subscription(
                cls,
                topic,
                functools.partial(self._write, topic),
                qos,
                raw=True,
            )

    def _write(self, topic: str, raw: bytes) -> None:
        if self._closed:
            return
        now = self.get_clock().now().nanoseconds
        try:
            self.writer.write_raw(topic, now * 1e-9, raw)
        except OSError as error:  # a full chunk going to a full disk
            path = self.writer.path
            raise BagError(f"{path}: cannot write the recording ({error.strerror})") from None
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the bag (idempotent)."""
        if not self._closed:
            self._closed = True
            self.writer.close()
            # Printed, not logged: after Ctrl-C the context (and /rosout with it) is gone.
            total = sum(self.counts.values())
            print(f"inalign_recorder: {total} messages written to {self.writer.path}", flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """`ros2 run inalign_nodes inalign_recorder --ros-args -p output:=DIR`; stops on SIGINT or
    SIGTERM, closing the bag."""
    args = node_arguments("inalign_recorder", DESCRIPTION, parameter_lines(PARAMETERS), argv)
    if isinstance(args, int):
        return args
    node: RecorderNode | None = None
    status = 0
    try:
        try:
            stop = init_ros(args, kernels=False)
            if stop.is_set():
                return 0
            node = RecorderNode()
        except STARTUP_ERRORS as error:
            print(f"inalign_recorder: {error}", file=sys.stderr)
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        spin(executor, stop)
        executor.shutdown()
    except BagError as error:  # the disk filled up, the directory went
        print(f"inalign_recorder: {error}", file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            try:
                node.close()
            except BagError as error:
                print(f"inalign_recorder: {error}", file=sys.stderr)
                status = 1
            node.destroy_node()
        try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
