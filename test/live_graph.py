"""The live graph inside pytest: emulated GX2 -> gx2_node -> alignment_node -> strapdown_node.

One private Context, one single-threaded executor, the emulator playing a simulated scenario
faster than real time, and a probe node whose subscriptions record what the graph publishes
(and flag any incompatible-QoS event).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Imu, MagneticField

from gx2_driver.emulator import Faults, Gx2Emulator, SourceSample
from gx2_driver.node import Gx2Node
from inalign_core import navigation
from inalign_core import simulate as sim
from inalign_nodes.alignment_node import AlignmentNode
from inalign_nodes.node_support import LATCHED_QOS, SENSOR_QOS
from inalign_nodes.strapdown_node import StrapdownNode

# Short windows so that the graph aligns within seconds of simulated rest.
FAST_ALIGNMENT = {"min_static_s": 6.0, "max_static_s": 8.0, "coarse_s": 3.0}


def scenario_source(
    scenario: sim.Scenario, imu: str = "gx2", seed: int = 0, ideal: bool = False
) -> Iterator[SourceSample]:
    """The emulator's sample source for a simulator scenario (REP-103 axes, SI units)."""
    for chunk in sim.iter_simulation(scenario, imu, seed, ideal, chunk_samples=1000):
        t = chunk.stamps - scenario.t0_s
        for i in range(t.shape[0]):
            yield SourceSample(
                float(t[i]),
                chunk.gyro_rad_s[i],
                chunk.accel_m_s2[i],
                chunk.mag_t[i],
                chunk.truth.q_enu_flu[i],
            )


@dataclass
class Probe:
    """What the test's subscriptions received, in arrival order."""

    raw: list[Imu] = field(default_factory=list)
    mag: list[MagneticField] = field(default_factory=list)
    result: list[Imu] = field(default_factory=list)
    pose: list[PoseWithCovarianceStamped] = field(default_factory=list)
    odometry: list[Odometry] = field(default_factory=list)
    imu_data: list[Imu] = field(default_factory=list)
    diagnostics: list[DiagnosticArray] = field(default_factory=list)
    incompatible: list[str] = field(default_factory=list)

    def statuses(self, name_prefix: str) -> list[Any]:
        """The diagnostic statuses whose name starts with ``name_prefix``, oldest first."""
        return [s for a in self.diagnostics for s in a.status if s.name.startswith(name_prefix)]


class LiveGraph:
    """Builds, spins and tears down the in-process graph (use as a context manager)."""

    def __init__(
        self,
        tmp_path: Path,
        source: Iterator[SourceSample],
        speed: float,
        alignment: dict[str, Any] | None = None,
        strapdown: dict[str, Any] | None = None,
        params_file: Path | None = None,
        faults: Faults | None = None,
    ) -> None:
        # As the executables do (node_support.init_ros): the kernels ready before any node.
        navigation.warm_up()
        self.context = Context()
        rclpy.init(context=self.context)
        self.probe_data = Probe()
        self.nodes: list[Node] = []
        self.executor = SingleThreadedExecutor(context=self.context)
        overrides = ["--ros-args", "--params-file", str(params_file)] if params_file else []

        def node_args(values: dict[str, Any] | None) -> dict[str, Any]:
            kwargs: dict[str, Any] = {"context": self.context}
            if overrides:
                kwargs["cli_args"] = overrides
            kwargs["parameter_overrides"] = [
                Parameter(k, value=v) for k, v in (values or {}).items()
            ]
            return kwargs

        self.probe = rclpy.create_node("probe", context=self.context)
        self._subscribe_probe()
        self.alignment = AlignmentNode(**node_args(alignment))
        self.strapdown = StrapdownNode(**node_args(strapdown))
        self.nodes += [self.probe, self.alignment, self.strapdown]
        for node in self.nodes:
            self.executor.add_node(node)
        # Let the subscriptions match before the first sample is published.
        self.spin_for(0.3)
        link = tmp_path / "gx2"
        self.emulator = Gx2Emulator(link, source=source, speed=speed, faults=faults)
        self.emulator.start()
        self.driver = Gx2Node(
            context=self.context,
            parameter_overrides=[
                Parameter("port", value=str(link)),
                Parameter("device_time_scale", value=float(speed)),
            ],
        )
        self.nodes.append(self.driver)
        self.executor.add_node(self.driver)

    def _subscribe_probe(self) -> None:
        data = self.probe_data
        probe = self.probe

        def flag(where: str) -> Callable[[Any], None]:
            return lambda info: data.incompatible.append(f"{where}: {info.last_policy_kind}")

        def sub(msg_type: Any, topic: str, store: list[Any], qos: Any) -> None:
            events = SubscriptionEventCallbacks(incompatible_qos=flag(topic))
            probe.create_subscription(msg_type, topic, store.append, qos, event_callbacks=events)

        # The magnetometer first, as the nodes do: arrival order then matches theirs.
        sub(MagneticField, "imu/mag", data.mag, SENSOR_QOS)
        sub(Imu, "imu/data_raw", data.raw, SENSOR_QOS)
        sub(Imu, "alignment/result", data.result, LATCHED_QOS)
        sub(PoseWithCovarianceStamped, "alignment/initial_pose", data.pose, LATCHED_QOS)
        # Deep enough for the burst of a navigation catching up on buffered samples.
        deep = QoSProfile(depth=1000)
        sub(Odometry, "odometry/ins", data.odometry, deep)
        sub(Imu, "imu/data", data.imu_data, deep)
        sub(DiagnosticArray, "/diagnostics", data.diagnostics, 50)
        # A publisher on a topic nobody else publishes, to see a reliable subscriber's events.
        probe.create_publisher(
            Imu,
            "probe/unused",
            LATCHED_QOS,
            event_callbacks=PublisherEventCallbacks(incompatible_qos=flag("probe/unused")),
        )

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.01)
        return done()

    def stop_source(self) -> None:
        """Stop the emulator and let the graph take every queued sample.

        The driver stays: destroying a publisher can discard the samples a subscriber has
        not taken yet (the probe, served first, would then have one more than the nodes).
        """
        self.emulator.stop()

        def counts() -> tuple[int, ...]:
            data = self.probe_data
            nodes = (self.alignment.imu_messages, self.strapdown.imu_messages)
            return (*nodes, len(data.raw), len(data.mag), len(data.odometry))

        before = None
        deadline = time.monotonic() + 20.0
        while counts() != before and time.monotonic() < deadline:
            before = counts()
            self.spin_for(0.3)

    def close(self) -> None:
        self.executor.shutdown()
        for node in reversed(self.nodes):
            node.destroy_node()
        self.emulator.stop()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> LiveGraph:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def stamp_s(message: Any) -> float:
    return float(message.header.stamp.sec) + float(message.header.stamp.nanosec) * 1e-9


def xyz(v: Any) -> np.ndarray:
    return np.array([v.x, v.y, v.z])
