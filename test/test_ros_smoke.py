"""The ROS 2 environment works launch-free: private contexts, bounded spins, clean shutdown."""

from __future__ import annotations

import time

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu


def test_imu_message_crosses_a_private_context() -> None:
    context = Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("smoke", context=context)
        publisher = node.create_publisher(Imu, "smoke/imu", 10)
        received: list[Imu] = []
        node.create_subscription(Imu, "smoke/imu", received.append, qos_profile_sensor_data)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        message = Imu()
        message.header.frame_id = "imu_link"
        message.linear_acceleration.z = 9.81
        message.orientation_covariance[0] = -1.0
        deadline = time.monotonic() + 10.0
        while not received and time.monotonic() < deadline:
            publisher.publish(message)
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    assert not context.ok()
    assert received, "no Imu message arrived within 10 s"
    assert received[0].header.frame_id == "imu_link"
    assert received[0].linear_acceleration.z == 9.81
    assert received[0].orientation_covariance[0] == -1.0
