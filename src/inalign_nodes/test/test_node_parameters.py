"""The nodes declare the parameter specs with descriptors; the shipped files load into them."""

from __future__ import annotations

import ast
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from inalign_nodes import params
from inalign_nodes.alignment_node import AlignmentNode
from inalign_nodes.strapdown_node import StrapdownNode

PACKAGE = Path(__file__).resolve().parents[1]
CONFIG = PACKAGE / "config" / "inalign.yaml"
LAUNCH = PACKAGE / "launch" / "inalign.launch.py"


@pytest.fixture
def context() -> Iterator[Context]:
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def test_every_spec_is_declared_with_its_range_choices_and_read_only_flag(
    context: Context,
) -> None:
    for node_class, specs in (
        (AlignmentNode, params.ALIGNMENT_PARAMS),
        (StrapdownNode, params.STRAPDOWN_PARAMS),
    ):
        node = node_class(context=context)
        try:
            descriptors = node.describe_parameters([s.name for s in specs])
            for spec, d in zip(specs, descriptors, strict=True):
                assert d.description == spec.description
                assert d.read_only == spec.read_only, spec.name
                if spec.low is not None:
                    assert d.floating_point_range[0].from_value == spec.low, spec.name
                    assert d.floating_point_range[0].to_value == spec.high, spec.name
                for choice in spec.choices:
                    assert choice in d.additional_constraints
                assert node.get_parameter(spec.name).value == spec.default
        finally:
            node.destroy_node()


def test_bad_values_are_refused_with_a_reason_and_good_ones_apply_at_restart(
    context: Context,
) -> None:
    node = AlignmentNode(context=context)
    try:
        refused = node.set_parameters(
            [
                Parameter("latitude_deg", value=95.0),
                Parameter("mode", value="magic"),
                Parameter("gyro_arw_deg_sqrt_h", value=[1.0, -2.0, 1.0]),
                Parameter("coarse_s", value=20.0),  # longer than min_static_s
                Parameter("calibration_file", value="/tmp/x.yaml"),
            ]
        )
        assert [r.successful for r in refused] == [False] * 5
        assert "mode must be one of" in refused[1].reason
        assert "out of range" in refused[2].reason
        assert "coarse_s <= min_static_s" in refused[3].reason
        assert node.aligner.config.mode == "full"
        (accepted,) = node.set_parameters([Parameter("mode", value="paper")])
        assert accepted.successful
        assert node.aligner.config.mode == "full", "a running alignment keeps its settings"
        client = node.create_client(Trigger, "alignment/restart")
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        future = client.call_async(Trigger.Request())
        executor.spin_until_future_complete(future, timeout_sec=5.0)
        executor.shutdown()
        assert future.done() and future.result().success
        assert node.aligner.config.mode == "paper"
    finally:
        node.destroy_node()


def test_the_shipped_parameter_file_holds_the_defaults_and_loads_into_each_node(
    context: Context, tmp_path: Path
) -> None:
    nodes = params.load_parameter_file(CONFIG)
    assert set(nodes) == {"gx2_node", "alignment_node", "strapdown_node"}
    for name, specs in (
        (params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS),
        (params.STRAPDOWN_NODE, params.STRAPDOWN_PARAMS),
    ):
        assert set(nodes[name]) == {s.name for s in specs}, f"{CONFIG}: {name} is not complete"
        values = params.node_values(nodes, name, specs, str(CONFIG))
        for spec in specs:
            expected = spec.default
            if isinstance(expected, float | list):
                expected = pytest.approx(expected, rel=1e-12)
            assert values[spec.name] == expected, spec.name
    # ROS itself reads it (types included: a 45 where 45.0 is due would be refused).
    args = ["--ros-args", "--params-file", str(CONFIG)]
    for node_class in (AlignmentNode, StrapdownNode):
        node = node_class(context=context, cli_args=args)
        node.destroy_node()
    from gx2_driver.node import Gx2Node

    driver = Gx2Node(
        context=context,
        cli_args=args,
        parameter_overrides=[Parameter("port", value=str(tmp_path / "none"))],
    )
    try:
        for key, value in nodes["gx2_node"].items():
            if key != "port":
                assert driver.get_parameter(key).value == value, key
    finally:
        driver.destroy_node()


def test_diagnostics_keep_coming_with_a_simulated_clock_that_does_not_run(
    context: Context,
) -> None:
    node = AlignmentNode(
        context=context, parameter_overrides=[Parameter("use_sim_time", value=True)]
    )
    probe = rclpy.create_node("probe", context=context)
    got: list[DiagnosticArray] = []
    probe.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()
    assert got, "no diagnostics within 5 s while /clock is silent"
    assert got[0].status[0].message.endswith("no samples on imu/data_raw")


def _calls(tree: ast.AST, name: str) -> list[dict[str, object]]:
    """The constant arguments of each call of ``name`` (positional ones as arg0, arg1...)."""
    found = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, "id", None) == name:
            constants: dict[str, object] = {
                f"arg{i}": a.value for i, a in enumerate(call.args) if isinstance(a, ast.Constant)
            }
            for k in call.keywords:
                if k.arg and isinstance(k.value, ast.Constant):
                    constants[k.arg] = k.value.value
            found.append(constants)
    return found


def test_launch_file_starts_the_three_installed_executables_with_its_arguments() -> None:
    tree = ast.parse(LAUNCH.read_text())
    nodes = {(n["package"], n["executable"], n["name"]) for n in _calls(tree, "Node")}
    assert nodes == {
        ("gx2_driver", "gx2_node", "gx2_node"),
        ("inalign_nodes", "alignment_node", "alignment_node"),
        ("inalign_nodes", "strapdown_node", "strapdown_node"),
    }
    arguments = {a["arg0"] for a in _calls(tree, "DeclareLaunchArgument")}
    assert arguments == {"port", "namespace", "params_file"}
    for package, executable, _ in nodes:
        setup = (PACKAGE.parent / package / "setup.py").read_text()
        assert f'"scripts/{executable}"' in setup, f"{package} has no {executable} script"
