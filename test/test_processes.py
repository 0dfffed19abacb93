"""The graph as separate processes, started as `ros2 run` starts them, ending cleanly on SIGINT.

The installed console scripts run from ``ros2_ws/install/<pkg>/lib/<pkg>/`` with the
installed packages first on their path (``make setup`` builds them); the test process only
listens, from its own ROS context.
"""

from __future__ import annotations

import math
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import Imu
from support import executable, installed_environment

from inalign_core.rotation import quat_from_xyzw, quat_to_euler
from inalign_nodes.bagio import typestore
from inalign_nodes.node_support import LATCHED_QOS, SENSOR_QOS

SPEED = 2.0
FAST_ALIGNMENT = ["-p", "min_static_s:=6.0", "-p", "max_static_s:=8.0", "-p", "coarse_s:=3.0"]
STOP_TIMEOUT_S = 5.0


@dataclass
class Process:
    name: str
    popen: subprocess.Popen[bytes]
    stderr_path: Path

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")


class Processes:
    """Started processes; all of them get SIGINT at the end."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.started: list[Process] = []
        self.env = installed_environment()

    def start(self, package: str, name: str, *args: str) -> Process:
        stderr_path = self.tmp_path / f"{name}.stderr"
        popen = subprocess.Popen(
            [str(executable(package, name)), *args],
            stdout=(self.tmp_path / f"{name}.stdout").open("wb"),
            stderr=stderr_path.open("wb"),
            env=self.env,
            cwd=self.tmp_path,
        )
        process = Process(name, popen, stderr_path)
        self.started.append(process)
        return process

    def interrupt_all(self) -> dict[str, float | None]:
        """SIGINT to every process (the newest first); how long each took to exit."""
        took: dict[str, float | None] = {}
        for process in reversed(self.started):
            if process.popen.poll() is None:
                process.popen.send_signal(signal.SIGINT)
        start = time.monotonic()
        for process in reversed(self.started):
            try:
                process.popen.wait(timeout=max(0.1, start + STOP_TIMEOUT_S - time.monotonic()))
                took[process.name] = time.monotonic() - start
            except subprocess.TimeoutExpired:
                took[process.name] = None
        return took

    def kill_all(self) -> None:
        for process in self.started:
            if process.popen.poll() is None:
                process.popen.kill()
                process.popen.wait()


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    p = Processes(tmp_path)
    yield p
    p.kill_all()


@pytest.fixture
def listener() -> Iterator[tuple[rclpy.node.Node, SingleThreadedExecutor, dict[str, list]]]:
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("test_listener", context=context)
    got: dict[str, list] = {"result": [], "odometry": []}
    node.create_subscription(Imu, "alignment/result", got["result"].append, LATCHED_QOS)
    node.create_subscription(
        Odometry, "odometry/ins", got["odometry"].append, QoSProfile(depth=1000)
    )
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    yield node, executor, got
    executor.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=context)


def _wait(executor: SingleThreadedExecutor, got: dict[str, list], odometry: int) -> None:
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and not (got["result"] and len(got["odometry"]) >= odometry):
        executor.spin_once(timeout_sec=0.05)


def _assert_level_and_north_east(result: Imu) -> None:
    """The emulator's static-pendulum scenario rests level with its x axis at yaw 30°."""
    o = result.orientation
    roll, pitch, yaw = np.degrees(quat_to_euler(quat_from_xyzw([o.x, o.y, o.z, o.w])))
    assert abs(roll) < 0.5 and abs(pitch) < 0.5, (roll, pitch)
    assert yaw == pytest.approx(30.0, abs=3.0)


def _assert_clean_exit(processes: Processes) -> None:
    took = processes.interrupt_all()
    for process in processes.started:
        text = process.stderr()
        assert took[process.name] is not None, f"{process.name} still running 5 s after SIGINT"
        assert "Traceback" not in text, f"{process.name}:\n{text}"
        assert process.popen.returncode == 0, f"{process.name} exited {process.popen.returncode}"


def _emulator(processes: Processes, tmp_path: Path) -> Path:
    link = tmp_path / "gx2"
    processes.start(
        "gx2_driver", "gx2_emulator", "--link", str(link), "--scenario", "static-pendulum",
        "--speed", str(SPEED), "--ideal",
    )  # fmt: skip
    return link


def test_separate_processes_align_navigate_record_and_stop_on_sigint(
    processes: Processes, listener: tuple, tmp_path: Path
) -> None:
    _, executor, got = listener
    link = _emulator(processes, tmp_path)
    processes.start("inalign_nodes", "inalign_recorder", "--ros-args", "-p", "output:=recording")
    processes.start("inalign_nodes", "alignment_node", "--ros-args", *FAST_ALIGNMENT)
    processes.start("inalign_nodes", "strapdown_node")
    processes.start(
        "gx2_driver", "gx2_node", "--ros-args", "-p", f"port:={link}",
        "-p", f"device_time_scale:={SPEED}",
    )  # fmt: skip
    _wait(executor, got, odometry=50)
    _assert_clean_exit(processes)

    assert got["result"], "no alignment/result from the processes"
    assert len(got["odometry"]) >= 50, f"{len(got['odometry'])} odometry/ins messages"
    _assert_level_and_north_east(got["result"][0])
    assert got["odometry"][-1].child_frame_id == "base_link"

    # The recorder closed its bag on SIGINT: readable, with the graph's topics in it.
    with AnyReader([tmp_path / "recording"], default_typestore=typestore()) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        latched = {
            c.topic: c.ext.offered_qos_profiles[0].durability.name for c in reader.connections
        }
    assert counts.get("/alignment/result") == 1
    assert latched["/alignment/result"] == "TRANSIENT_LOCAL"
    assert counts.get("/imu/data_raw", 0) > 100
    assert counts.get("/odometry/ins", 0) > 0 and counts.get("/diagnostics", 0) > 0


def test_inalign_graph_runs_the_three_nodes_from_one_parameter_file(
    processes: Processes, listener: tuple, tmp_path: Path
) -> None:
    _, executor, got = listener
    link = _emulator(processes, tmp_path)
    params = {
        # A shared section with a typo: each of the three nodes says it ignores it.
        "/**": {"ros__parameters": {"mode": "full", "latitude_dge": 52.5}},
        "gx2_node": {"ros__parameters": {"port": str(link), "device_time_scale": SPEED}},
        "alignment_node": {
            "ros__parameters": {"min_static_s": 6.0, "max_static_s": 8.0, "coarse_s": 3.0}
        },
        "strapdown_node": {"ros__parameters": {"base_frame_id": "robot"}},
    }
    params_file = tmp_path / "graph.yaml"
    params_file.write_text(yaml.safe_dump(params))
    graph = processes.start(
        "inalign_nodes", "inalign_graph", "--ros-args", "--params-file", str(params_file)
    )
    _wait(executor, got, odometry=20)
    _assert_clean_exit(processes)

    assert got["result"], "no alignment/result from inalign_graph"
    _assert_level_and_north_east(got["result"][0])
    assert got["odometry"], "no odometry/ins from inalign_graph"
    # Each node read its own section: the window length and the child frame show it.
    assert "waiting for 6 to 8 s of rest" in graph.stderr()
    assert got["odometry"][0].child_frame_id == "robot"
    warned = [line for line in graph.stderr().splitlines() if "parameter latitude_dge" in line]
    assert len(warned) == 3, graph.stderr()
    assert all("did you mean latitude_deg?" in line for line in warned)
    assert math.isfinite(got["odometry"][-1].pose.pose.position.x)


def test_a_driver_killed_during_the_rest_fails_one_attempt_and_the_graph_aligns_by_itself(
    processes: Processes, listener: tuple, tmp_path: Path
) -> None:
    node, executor, got = listener
    raw: list[Imu] = []
    diagnostics: list[DiagnosticArray] = []
    node.create_subscription(Imu, "imu/data_raw", raw.append, SENSOR_QOS)
    node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 50)
    link = tmp_path / "gx2"
    # In real time: a driver started again stamps by the host's clock, a gap forward (faster
    # than real time, its stamps would jump back: a restarted recording).
    processes.start("gx2_driver", "gx2_emulator", "--link", str(link), "--scenario", "static")
    short = ["-p", "min_static_s:=4.0", "-p", "max_static_s:=5.0", "-p", "coarse_s:=1.5"]
    alignment = processes.start("inalign_nodes", "alignment_node", "--ros-args", *short)
    processes.start("inalign_nodes", "strapdown_node")
    driver_args = ["--ros-args", "-p", f"port:={link}"]
    driver = processes.start("gx2_driver", "gx2_node", *driver_args)

    def alignment_state() -> dict[str, str] | None:
        """The newest diagnostic values of the alignment node."""
        for array in reversed(diagnostics):
            for status in array.status:
                if status.name.startswith("alignment_node"):
                    return {kv.key: kv.value for kv in status.values}
        return None

    def state_is(state: str) -> bool:
        values = alignment_state()
        return values is not None and values["state"] == state

    # In the fine alignment (1.5 to 2.6 s into the rest, at least 4 s needed), kill -9 the
    # driver, and start it again.
    deadline = time.monotonic() + 30.0
    while not state_is("fine") and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    assert state_is("fine"), f"{len(raw)} samples from the driver, alignment: {alignment_state()}"
    driver.popen.kill()
    driver.popen.wait()
    processes.start("gx2_driver", "gx2_node", *driver_args)
    _wait(executor, got, odometry=20)
    deadline = time.monotonic() + 5.0
    while not state_is("aligned") and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    processes.started.remove(driver)
    _assert_clean_exit(processes)

    assert got["result"], "no alignment/result after the driver came back"
    assert len(got["odometry"]) >= 20, f"{len(got['odometry'])} odometry/ins messages"
    warned = [line for line in alignment.stderr().splitlines() if "attempt 1 failed" in line]
    assert len(warned) == 1, alignment.stderr()
    assert "gap in the data" in warned[0] and "waiting for the next rest" in warned[0]
    values = alignment_state()
    assert values is not None and values["state"] == "aligned" and values["failed_attempts"] == "1"
    assert values["last_failure"].startswith("gap in the data at ")
