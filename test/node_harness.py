"""Nodes under test in one executor, fed crafted messages: the alignment and strapdown nodes.

A seeded GX2-class unit at rest as samples, a feeding publisher that sends each IMU message
then its magnetometer message as gx2_node does, recording subscriptions, and the core Aligner
over the samples as the node pairs them (the reference the node's result must equal).
"""

from __future__ import annotations

import sys
import time
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, MagneticField

from gx2_driver.messages import stamp_parts
from inalign_core import simulate as sim
from inalign_core.alignment import Aligner, AlignmentResult
from inalign_nodes import params
from inalign_nodes.alignment_node import AlignmentNode
from inalign_nodes.conversions import alignment_row, fill
from inalign_nodes.node_support import LATCHED_QOS
from inalign_nodes.strapdown_node import StrapdownNode

ALIGNMENT = {"min_static_s": 2.0, "max_static_s": 3.0, "coarse_s": 1.0}
T0 = 1_700_000_000.0


@dataclass
class Samples:
    """IMU samples (stamps (N,), gyro (N, 3), accel (N, 3), mag (N, 3) with NaN = none)."""

    t: np.ndarray
    w: np.ndarray
    f: np.ndarray
    m: np.ndarray

    def take(self, keep: np.ndarray) -> Samples:
        return Samples(self.t[keep], self.w[keep], self.f[keep], self.m[keep])


def at_rest(duration_s: float = 5.0, seed: int = 3) -> Samples:
    scenario = sim.make_scenario("static", duration_s=duration_s, t0_s=T0)
    s = sim.simulate(scenario, "gx2", seed)
    # The stamps as a message carries them (whole nanoseconds), as the nodes see them.
    stamps = np.array([sec + nsec * 1e-9 for sec, nsec in map(stamp_parts, s.stamps)])
    return Samples(stamps, s.gyro_rad_s, s.accel_m_s2, s.mag_t)


def consumed(samples: Samples) -> Samples:
    """The samples as the nodes pair them: each IMU sample with the previous one's field."""
    m = np.vstack([np.full((1, 3), np.nan), samples.m[:-1]])
    return Samples(samples.t, samples.w, samples.f, m)


def reference_aligner(samples: Samples) -> Aligner:
    """The core Aligner over paired samples, one at a time as the node feeds it."""
    values = params.resolve(params.ALIGNMENT_PARAMS, ALIGNMENT, "test")
    aligner = Aligner(params.aligner_config(values), params.noise_model(values))
    for k in range(samples.t.shape[0]):
        result = aligner.add(
            samples.t[k : k + 1], samples.w[k : k + 1], samples.f[k : k + 1], samples.m[k : k + 1]
        )
        if result is not None:
            break
    return aligner


def reference(samples: Samples) -> AlignmentResult:
    """The result of :func:`_reference_aligner` (at the end of the samples if not before)."""
    return reference_aligner(samples).finish()


class Harness:
    """A context with the nodes under test, a feeding publisher and recording subscriptions."""

    def __init__(self, *, strapdown: bool = False) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.alignment = AlignmentNode(
            context=self.context,
            parameter_overrides=[Parameter(k, value=v) for k, v in ALIGNMENT.items()],
        )
        self.nodes: list[Node] = [self.alignment]
        self.strapdown: StrapdownNode | None = None
        if strapdown:
            self.strapdown = StrapdownNode(context=self.context)
            self.nodes.append(self.strapdown)
        self.feeder = rclpy.create_node("feeder", context=self.context)
        self.nodes.append(self.feeder)
        self.pub_imu = self.feeder.create_publisher(Imu, "imu/data_raw", 1000)
        self.pub_mag = self.feeder.create_publisher(MagneticField, "imu/mag", 1000)
        self.pub_result = self.feeder.create_publisher(Imu, "alignment/result", LATCHED_QOS)
        self.results: list[Imu] = []
        self.odometry: list[Odometry] = []
        self.diagnostics: list[DiagnosticArray] = []
        self.feeder.create_subscription(Imu, "alignment/result", self.results.append, LATCHED_QOS)
        self.feeder.create_subscription(Odometry, "odometry/ins", self.odometry.append, 1000)
        self.feeder.create_subscription(
            DiagnosticArray, "/diagnostics", self.diagnostics.append, 50
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        for node in self.nodes:
            self.executor.add_node(node)
        self.spin_for(0.2)

    def spin_until(self, done: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)
        return done()

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def feed(self, samples: Samples, chunk: int = 50) -> None:
        """Publish each IMU sample then its magnetometer sample, as gx2_node does."""
        nodes = [n for n in (self.alignment, self.strapdown) if n is not None]
        for start in range(0, samples.t.shape[0], chunk):
            stop = min(start + chunk, samples.t.shape[0])
            targets = [n.imu_messages + stop - start for n in nodes]
            for k in range(start, stop):
                imu = Imu()
                imu.header.frame_id = "imu_link"
                imu.header.stamp.sec, imu.header.stamp.nanosec = stamp_parts(samples.t[k])
                imu.orientation_covariance[0] = -1.0
                w, f = samples.w[k], samples.f[k]
                imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = w
                a = imu.linear_acceleration
                a.x, a.y, a.z = f
                self.pub_imu.publish(imu)
                if np.all(np.isfinite(samples.m[k])):
                    mag = MagneticField()
                    mag.header = imu.header
                    field = mag.magnetic_field
                    field.x, field.y, field.z = samples.m[k]
                    self.pub_mag.publish(mag)
            reached = self.spin_until(
                lambda targets=targets: all(
                    n.imu_messages >= target for n, target in zip(nodes, targets, strict=True)
                )
            )
            assert reached, "the nodes did not take the published samples"

    def status(self, node: AlignmentNode | StrapdownNode) -> tuple[Any, dict[str, str]]:
        """The node's newest published diagnostic status and its values."""
        self.diagnostics.clear()
        node.publish_diagnostics()

        def mine() -> list[Any]:
            name = f"{node.get_name()}:"
            return [s for a in self.diagnostics for s in a.status if s.name.startswith(name)]

        self.spin_until(lambda: bool(mine()))
        status = mine()[-1]
        return status, {kv.key: kv.value for kv in status.values}

    def close(self) -> None:
        self.executor.shutdown()
        for node in reversed(self.nodes):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def assert_same_result(message: Imu, expected: AlignmentResult) -> None:
    row = np.array(
        [message.orientation.x, message.orientation.y, message.orientation.z, message.orientation.w]
    )
    np.testing.assert_array_equal(row, alignment_row(expected)[0:4])
    stamp = (message.header.stamp.sec, message.header.stamp.nanosec)
    assert stamp == stamp_parts(expected.window_end_s or 0.0)
    np.testing.assert_array_equal(
        [message.angular_velocity.x, message.angular_velocity.y, message.angular_velocity.z],
        expected.gyro_bias_rad_s,
    )


def result_message(result: AlignmentResult) -> Imu:
    message = fill(Imu(), alignment_row(result))
    message.header.frame_id = "imu_link"
    message.header.stamp.sec, message.header.stamp.nanosec = stamp_parts(result.window_end_s or 0.0)
    return message


def fake_tf2_ros(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """tf2_ros with a broadcaster that keeps what it is sent (the list returned)."""
    sent: list[Any] = []

    class Broadcaster:  # tf2_ros.TransformBroadcaster's interface
        def __init__(self, node: Node) -> None:
            self.node = node

        def sendTransform(self, transforms: list[Any]) -> None:
            sent.extend(transforms)

    fake = types.ModuleType("tf2_ros")
    fake.TransformBroadcaster = Broadcaster  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "tf2_ros", fake)
    return sent
