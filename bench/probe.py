"""Latency probe of `make bench`: records when odometry/ins and imu/data_raw messages arrive.

Run as its own process (so that the emulator, in the bench's process, never waits for this
one's interpreter lock): ``probe.py OUT.json [imu_data]``. Until SIGINT it notes the stamp and
the CLOCK_MONOTONIC arrival time of every message, and ``OUT.json.ready`` appears at the first
odometry message; on SIGINT it writes ``{"odometry": [[stamp, t], ...], "raw": [...]}``, with
``imu_data`` also ``"imu_data": [...]`` (the strapdown node builds imu/data only for a
subscriber).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import rclpy
import rclpy.utilities
from nav_msgs.msg import Odometry
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.qos import qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import Imu


def main() -> int:
    out = Path(sys.argv[1])
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    node = rclpy.create_node("bench_probe")
    seen: dict[str, list[tuple[float, float]]] = {"odometry": [], "raw": []}
    if sys.argv[2:] == ["imu_data"]:
        seen["imu_data"] = []

    def keep(kind: str) -> Any:
        def on_message(message: Any) -> None:
            stamp = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
            seen[kind].append((stamp, time.monotonic()))
            if kind == "odometry" and len(seen[kind]) == 1:
                out.with_name(out.name + ".ready").touch()

        return on_message

    node.create_subscription(Odometry, "odometry/ins", keep("odometry"), qos_profile_sensor_data)
    node.create_subscription(Imu, "imu/data_raw", keep("raw"), qos_profile_sensor_data)
    if "imu_data" in seen:
        node.create_subscription(Imu, "imu/data", keep("imu_data"), qos_profile_sensor_data)
    executor = EventsExecutor()  # the cheaper executor adds less to the latency it measures
    executor.add_node(node)
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)
    out.write_text(json.dumps(seen))
    executor.shutdown()
    node.destroy_node()
    rclpy.utilities.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
