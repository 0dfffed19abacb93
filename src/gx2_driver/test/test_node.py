"""gx2_node over the emulator: REP-103 frames, REP-145 markers, diagnostics, gyro-bias service."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Imu, MagneticField
from std_srvs.srv import Trigger

from gx2_driver.emulator import Gx2Emulator
from gx2_driver.node import Gx2Node


@pytest.fixture
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _spin_until(executor: SingleThreadedExecutor, done: Callable[[], bool], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)


def _graph(
    context: Context, tmp_path: Path, record: str, speed: float = 1.0
) -> tuple[Gx2Emulator, Gx2Node, Node, SingleThreadedExecutor, dict[str, list[object]]]:
    emulator = Gx2Emulator(tmp_path / "gx2", speed=speed)
    emulator.start()
    node = Gx2Node(
        context=context,
        parameter_overrides=[
            Parameter("port", value=str(tmp_path / "gx2")),
            Parameter("record", value=record),
            Parameter("device_time_scale", value=speed),
        ],
    )
    probe = rclpy.create_node("probe", context=context)
    got: dict[str, list[object]] = {"raw": [], "mag": [], "data": [], "diag": []}
    probe.create_subscription(Imu, "imu/data_raw", got["raw"].append, qos_profile_sensor_data)
    probe.create_subscription(MagneticField, "imu/mag", got["mag"].append, qos_profile_sensor_data)
    probe.create_subscription(Imu, "imu/data", got["data"].append, qos_profile_sensor_data)
    probe.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe)
    return emulator, node, probe, executor, got


def _teardown(emulator: Gx2Emulator, node: Node, probe: Node, ex: SingleThreadedExecutor) -> None:
    ex.shutdown()
    node.destroy_node()
    probe.destroy_node()
    emulator.stop()


def test_level_unit_pointing_north_publishes_gravity_up_in_flu(
    context: Context, tmp_path: Path
) -> None:
    emulator, node, probe, executor, got = _graph(context, tmp_path, "CB")
    try:
        _spin_until(executor, lambda: len(got["raw"]) > 50 and bool(got["diag"]), 15.0)
    finally:
        _teardown(emulator, node, probe, executor)
    raw = got["raw"]
    assert len(raw) > 50, "fewer than 50 samples in 15 s"
    last = raw[-1]
    assert isinstance(last, Imu)
    assert last.header.frame_id == "imu_link"
    assert last.linear_acceleration.z == pytest.approx(9.81, abs=0.05)
    assert abs(last.linear_acceleration.x) < 0.05 and abs(last.linear_acceleration.y) < 0.05
    assert last.orientation_covariance[0] == -1.0
    assert last.angular_velocity_covariance[0] > 0.0
    assert got["mag"], "no magnetometer messages with record CB"
    mag = got["mag"][-1]
    assert isinstance(mag, MagneticField)
    # Northern hemisphere: the field points north and down, x is north: +x, -z (FLU).
    assert mag.magnetic_field.x > 0 and mag.magnetic_field.z < 0
    assert not got["data"], "imu/data without an orientation record"
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in raw]  # type: ignore[attr-defined]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    status = got["diag"][-1].status[0]  # type: ignore[attr-defined]
    values = {kv.key: kv.value for kv in status.values}
    assert int(values["checksum_errors"]) == 0
    assert status.hardware_id


def test_cc_record_publishes_the_device_orientation_as_yaw_plus_90_in_enu(
    context: Context, tmp_path: Path
) -> None:
    emulator, node, probe, executor, got = _graph(context, tmp_path, "CC")
    try:
        _spin_until(executor, lambda: len(got["data"]) > 10, 15.0)
    finally:
        _teardown(emulator, node, probe, executor)
    assert got["data"], "no imu/data with record CC"
    q = got["data"][-1].orientation  # type: ignore[attr-defined]
    # x axis north = yaw +90° about up: q = (cos 45°, 0, 0, sin 45°)
    assert q.w == pytest.approx(0.7071, abs=0.01)
    assert q.z == pytest.approx(0.7071, abs=0.01)
    assert abs(q.x) < 0.01 and abs(q.y) < 0.01


def test_gyro_bias_service_answers_and_streaming_goes_on(context: Context, tmp_path: Path) -> None:
    emulator, node, probe, executor, got = _graph(context, tmp_path, "CB", speed=10.0)
    client = probe.create_client(Trigger, "imu/capture_gyro_bias")
    try:
        _spin_until(executor, lambda: len(got["raw"]) > 20, 10.0)
        assert client.wait_for_service(timeout_sec=5.0)
        future = client.call_async(Trigger.Request())
        # The service blocks the node's callback while the device samples; the reader
        # thread keeps publishing, so spin on a second executor for the probe.
        probe_executor = SingleThreadedExecutor(context=context)
        executor.remove_node(probe)
        probe_executor.add_node(probe)
        worker = threading.Thread(target=lambda: executor.spin_once(timeout_sec=10.0))
        worker.start()
        count_before = len(got["raw"])
        _spin_until(probe_executor, future.done, 10.0)
        worker.join(10.0)
        _spin_until(probe_executor, lambda: len(got["raw"]) > count_before + 20, 5.0)
        probe_executor.shutdown()
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()
        emulator.stop()
    assert future.done(), "no answer from imu/capture_gyro_bias"
    response = future.result()
    assert response.success, response.message
    assert "rad/s" in response.message
    assert len(got["raw"]) > count_before + 20, "streaming stopped after the bias capture"
