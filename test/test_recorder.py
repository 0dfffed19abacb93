"""inalign_recorder killed (SIGKILL) while it records: `inalign reindex` recovers all but the
last second of what it received."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu
from support import executable, installed_environment

from inalign_nodes.bagio import ImuBagReader

RATE_HZ = 100.0
PUBLISHED = 300
# What the recorder may not have written for good when it dies: its last second, and as much
# again for a busy machine that delays its callbacks.
MAY_LOSE_S = 2.0


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_killed_recorder_loses_at_most_its_last_seconds(tmp_path: Path, storage: str) -> None:
    env = installed_environment()
    bag = tmp_path / "recording"
    recorder = subprocess.Popen(
        [
            str(executable("inalign_nodes", "inalign_recorder")),
            *("--ros-args", "-p", f"output:={bag}", "-p", f"storage:={storage}"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=env,
    )
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("driver", context=context)
    publisher = node.create_publisher(
        Imu,
        "imu/data_raw",
        QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
        ),
    )
    sent_at: list[float] = []
    try:
        deadline = time.monotonic() + 60.0
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert publisher.get_subscription_count() > 0, "the recorder never subscribed"
        message = Imu()
        for k in range(PUBLISHED):
            message.header.stamp.sec = 1000 + k
            message.angular_velocity.x = float(k)
            publisher.publish(message)
            sent_at.append(time.monotonic())
            time.sleep(1.0 / RATE_HZ)
        recorder.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        recorder.wait(timeout=30.0)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert recorder.returncode == -signal.SIGKILL
    assert not (bag / "metadata.yaml").exists()

    reindex = subprocess.run(
        [str(executable("inalign_nodes", "inalign")), "reindex", str(bag)],
        capture_output=True,
        text=True,
        timeout=60.0,
        env=env,
    )
    assert reindex.returncode == 0, reindex.stderr
    assert "recovered" in reindex.stdout
    with ImuBagReader(bag, mag_topic=None) as reader:
        received = np.concatenate([b.gyro_rad_s[:, 0] for b in reader.blocks()])
    # What it has is what was sent, in order, from the first message on.
    np.testing.assert_array_equal(received, np.arange(received.size))
    kept_until = np.searchsorted(sent_at, killed_at - MAY_LOSE_S)
    assert received.size >= kept_until > 0, (received.size, kept_until)
