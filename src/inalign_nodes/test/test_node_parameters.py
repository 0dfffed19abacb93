"""The nodes declare the parameter specs with descriptors; the shipped files load into them."""

from __future__ import annotations

import ast
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
import yaml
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


def test_the_shipped_file_writes_what_both_filter_nodes_take_once_in_the_wildcard() -> None:
    sections = {k: set(v["ros__parameters"]) for k, v in yaml.safe_load(CONFIG.read_text()).items()}
    align = {s.name for s in params.ALIGNMENT_PARAMS}
    nav = {s.name for s in params.STRAPDOWN_PARAMS}
    assert next(iter(sections)) == "/**", "the wildcard first: a node's section after it wins"
    assert sections["/**"] == align & nav
    assert sections[params.ALIGNMENT_NODE] == align - nav
    assert sections[params.STRAPDOWN_NODE] == nav - align
    assert sections[params.GX2_NODE] == set(params.GX2_PARAMETERS)


WILDCARD_FILE = """\
/**:
  ros__parameters:
    latitude_deg: 52.5
    height_m: 34.0
    mode: paper
    gyro_arw_deg_sqrt_h: [0.3, 0.3, 0.4]
    mounting_rpy_deg: [0.0, 0.0, 90.0]
alignment_node:
  ros__parameters:
    latitude_deg: 50.0
    min_static_s: 5.0
    coarse_s: 2.0
strapdown_node:
  ros__parameters:
    buffer_s: 3.0
"""


def test_nodes_started_with_a_wildcard_file_get_the_values_replay_reads_from_it(
    context: Context, tmp_path: Path
) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(WILDCARD_FILE)
    nodes = params.load_parameter_file(path)
    args = ["--ros-args", "--params-file", str(path)]
    for node_class, name, specs in (
        (AlignmentNode, params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS),
        (StrapdownNode, params.STRAPDOWN_NODE, params.STRAPDOWN_PARAMS),
    ):
        expected = params.node_values(nodes, name, specs, str(path))
        node = node_class(context=context, cli_args=args)
        try:
            got = {s.name: node.get_parameter(s.name).value for s in specs}
        finally:
            node.destroy_node()
        for spec in specs:
            assert got[spec.name] == pytest.approx(expected[spec.name]), (name, spec.name)
    assert nodes[params.ALIGNMENT_NODE]["latitude_deg"] == 50.0
    assert nodes[params.STRAPDOWN_NODE]["latitude_deg"] == 52.5
    assert nodes[params.STRAPDOWN_NODE]["mounting_rpy_deg"] == [0.0, 0.0, 90.0]


TYPO_FILE = """\
/**:
  ros__parameters:
    heigth_m: 3.0
    mounting_rpy_deg: [0.0, 0.0, 90.0]
    port: /dev/null
alignment_node:
  ros__parameters:
    latitude_dge: 52.5
"""


def _warnings(text: str, node: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("[WARN]") and f"[{node}]" in line]


def test_a_node_warns_once_for_each_given_key_that_no_node_of_the_graph_declares(
    context: Context, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from gx2_driver.node import Gx2Node

    path = tmp_path / "params.yaml"
    path.write_text(TYPO_FILE)
    args = ["--ros-args", "--params-file", str(path)]
    port = [Parameter("port", value=str(tmp_path / "none"))]
    for make in (
        lambda: AlignmentNode(context=context, cli_args=args),
        lambda: StrapdownNode(context=context, cli_args=args),
        lambda: Gx2Node(context=context, cli_args=args, parameter_overrides=port),
    ):
        make().destroy_node()
    err = capfd.readouterr().err
    align = _warnings(err, params.ALIGNMENT_NODE)
    assert len(align) == 2, err
    assert "heigth_m" in align[0] and "did you mean height_m?" in align[0]
    assert "latitude_dge" in align[1] and "did you mean latitude_deg?" in align[1]
    # The alignment_node section does not reach the others; /** keys of another node
    # (mounting_rpy_deg, port) are not typos anywhere.
    for node in (params.STRAPDOWN_NODE, params.GX2_NODE):
        (warning,) = _warnings(err, node)
        assert "heigth_m" in warning, err


def test_the_driver_and_the_recorder_declare_the_names_the_file_check_knows(
    context: Context, tmp_path: Path
) -> None:
    from gx2_driver.node import Gx2Node
    from inalign_nodes.recorder import RecorderNode

    driver = Gx2Node(context=context, parameter_overrides=[Parameter("port", value="/nowhere")])
    recorder = RecorderNode(
        context=context, parameter_overrides=[Parameter("output", value=str(tmp_path / "bag"))]
    )
    try:
        for node, names in (
            (driver, params.GX2_PARAMETERS),
            (recorder, params.RECORDER_PARAMETERS),
        ):
            declared = set(node.list_parameters([], 0).names) - params.ROS_PARAMETERS
            assert declared == set(names), node.get_name()
    finally:
        recorder.close()
        recorder.destroy_node()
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
