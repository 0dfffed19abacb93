"""`inalign allan`: a simulated static IMU's noise recovered, the files usable as written."""

from __future__ import annotations

import contextlib
import io
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from inalign_core.imu import NoiseModel
from inalign_nodes import cli, params

RATE_HZ = 50.0


def _simulate(path: Path, scenario: str, *extra: str) -> None:
    assert cli.main(["simulate", scenario, "-o", str(path), "--rate", str(RATE_HZ), *extra]) == 0


def _truth(bag: Path) -> dict[str, Any]:
    # The simulator's true errors, from the bag's metadata.yaml (rosbag2 custom_data).
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    truth: dict[str, Any] = json.loads(info["custom_data"]["inalign.truth"])
    errors: dict[str, Any] = truth["sensor_errors"]
    return errors


@pytest.fixture(scope="module")
def static_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """A 10 min static GX2-class recording (white noise + Gauss-Markov) and its analysis."""
    root = tmp_path_factory.mktemp("allan")
    bag = root / "static"
    _simulate(bag, "static", "--duration", "600", "--seed", "3")
    out = root / "out"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert cli.main(["allan", str(bag), "-o", str(out)]) == 0
    return bag, out, err.getvalue()


def _strict_json(path: Path) -> Any:
    def reject(constant: str) -> None:
        raise AssertionError(f"{path.name} holds {constant}, which is not JSON")

    return json.loads(path.read_text(), parse_constant=reject)


def test_white_noise_of_the_simulated_sensor_is_recovered(
    static_run: tuple[Path, Path, str],
) -> None:
    bag, out, _ = static_run
    errors = _truth(bag)
    arw_true = math.degrees(errors["gyro"]["arw_rad_sqrt_s"]) * 60.0
    vrw_true = errors["accel"]["vrw_m_s_sqrt_s"] * 60.0
    doc = _strict_json(out / "allan.json")
    # 30 000 samples: the 1 s Allan value rests on ~600 clusters, a few % scatter.
    np.testing.assert_allclose(doc["gyro"]["arw_deg_sqrt_h"], arw_true, rtol=0.08)
    np.testing.assert_allclose(doc["accel"]["vrw_m_s_sqrt_h"], vrw_true, rtol=0.08)


def test_a_static_ten_minute_record_gives_no_warning(static_run: tuple[Path, Path, str]) -> None:
    assert static_run[2] == ""


def test_noise_yaml_loads_through_the_node_parameters_into_the_noise_model(
    static_run: tuple[Path, Path, str],
) -> None:
    bag, out, _ = static_run
    errors = _truth(bag)
    nodes = params.load_parameter_file(out / "noise.yaml")
    names = {s.name for s in params.NOISE_PARAMS}
    for node, specs in (
        (params.ALIGNMENT_NODE, params.ALIGNMENT_PARAMS),
        (params.STRAPDOWN_NODE, params.STRAPDOWN_PARAMS),
    ):
        assert set(nodes[node]) == names
        noise = params.noise_model(params.node_values(nodes, node, specs, "noise.yaml"))
        np.testing.assert_allclose(
            noise.gyro_arw_rad_sqrt_s, errors["gyro"]["arw_rad_sqrt_s"], rtol=0.08
        )
        np.testing.assert_allclose(
            noise.accel_vrw_m_s_sqrt_s, errors["accel"]["vrw_m_s_sqrt_s"], rtol=0.08
        )
        # One run cannot show the turn-on bias spread: the gx2-class prior stays.
        gx2 = NoiseModel.gx2()
        np.testing.assert_allclose(noise.gyro_bias_sigma_rad_s, gx2.gyro_bias_sigma_rad_s)
        np.testing.assert_allclose(noise.accel_bias_sigma_m_s2, gx2.accel_bias_sigma_m_s2)


def test_values_the_curve_does_not_show_keep_the_default_and_say_so(
    static_run: tuple[Path, Path, str],
) -> None:
    _, out, _ = static_run
    doc = _strict_json(out / "allan.json")
    text = (out / "noise.yaml").read_text()
    nodes = params.load_parameter_file(out / "noise.yaml")
    defaults = {s.name: s.default for s in params.NOISE_PARAMS}
    assert "# gyro_bias_sigma_deg_s:" in text and "# accel_bias_sigma_mg:" in text
    for sensor, name in (("gyro", "gyro_bias_tau_s"), ("accel", "accel_bias_tau_s")):
        tau = doc[sensor]["correlation_time_s"]
        written = nodes[params.ALIGNMENT_NODE][name]
        for axis in range(3):
            if tau[axis] is None:
                assert written[axis] == defaults[name][axis]
                assert f"# {name}:" in text
            else:
                assert written[axis] == pytest.approx(tau[axis], rel=1e-5)


def test_noise_yaml_loads_into_a_node_started_with_it(
    static_run: tuple[Path, Path, str],
) -> None:
    rclpy = pytest.importorskip("rclpy", reason="rclpy is not installed")
    from rclpy.context import Context

    from inalign_nodes.strapdown_node import StrapdownNode

    _, out, _ = static_run
    text = (out / "noise.yaml").read_text()
    assert text.endswith("\n")
    written = params.load_parameter_file(out / "noise.yaml")[params.STRAPDOWN_NODE]
    context = Context()
    rclpy.init(context=context)
    try:
        # The `/**` section reaches the node; rclpy refuses an integer for a double.
        node = StrapdownNode(
            context=context, cli_args=["--ros-args", "--params-file", str(out / "noise.yaml")]
        )
        try:
            for spec in params.NOISE_PARAMS:
                assert list(node.get_parameter(spec.name).value) == written[spec.name]
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


@pytest.fixture(scope="module")
def short_rest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A minute at rest: too short for the rate random walk (no +1/2 line)."""
    bag = tmp_path_factory.mktemp("rest") / "rest"
    _simulate(bag, "static", "--duration", "60", "--seed", "5")
    return bag


def test_the_site_given_goes_into_the_wildcard_section_for_both_nodes(
    short_rest: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    argv = ["allan", str(short_rest), "-o", str(out), "--latitude", "52.5", "--height", "34"]
    assert cli.main(argv) == 0
    sections = yaml.safe_load((out / "noise.yaml").read_text())
    assert list(sections) == ["/**"]
    nodes = params.load_parameter_file(out / "noise.yaml")
    for node in (params.ALIGNMENT_NODE, params.STRAPDOWN_NODE):
        assert (nodes[node]["latitude_deg"], nodes[node]["height_m"]) == (52.5, 34.0)


def test_the_site_of_a_parameter_file_is_copied_and_an_option_replaces_it(
    short_rest: Path, tmp_path: Path
) -> None:
    given = tmp_path / "site.yaml"
    given.write_text(
        "/**:\n  ros__parameters:\n    latitude_deg: 52.5\n    declination_deg: 4.0\n"
        "    mode: paper\n"
    )
    out = tmp_path / "out"
    argv = ["allan", str(short_rest), "-o", str(out), "--params", str(given), "--height", "34"]
    assert cli.main(argv) == 0
    written = params.load_parameter_file(out / "noise.yaml")[params.ALIGNMENT_NODE]
    assert written["latitude_deg"] == 52.5 and written["declination_deg"] == 4.0
    assert written["height_m"] == 34.0
    assert "mode" not in written, "only the site is copied"


@pytest.mark.parametrize(
    ("extra", "text", "expected"),
    [
        (["--latitude", "95"], None, "--latitude: latitude_deg = 95.0 is out of range"),
        (
            [],
            "alignment_node:\n  ros__parameters:\n    latitude_deg: 52.5\n",
            "latitude_deg is 52.5 for alignment_node but 45.0 for strapdown_node",
        ),
    ],
    ids=["range", "two sites"],
)
def test_a_bad_site_exits_1_with_one_line_and_writes_nothing(
    short_rest: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    text: str | None,
    expected: str,
) -> None:
    if text is not None:
        (tmp_path / "site.yaml").write_text(text)
        extra = [*extra, "--params", str(tmp_path / "site.yaml")]
    out = tmp_path / "out"
    assert cli.main(["allan", str(short_rest), "-o", str(out), *extra]) == cli.EXIT_BAD_INPUT
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("inalign allan: ") and expected in line
    assert not out.exists()


def test_the_plot_titles_name_only_the_lines_drawn(
    short_rest: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from matplotlib.figure import Figure

    panels: list[tuple[str, int]] = []
    savefig = Figure.savefig

    def record(self: Figure, *args: Any, **kwargs: Any) -> None:
        for ax in self.axes:
            dash_dots = sum(line.get_linestyle() == "-." for line in ax.get_lines())
            panels.append((ax.get_title(), dash_dots))
        savefig(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", record)
    assert cli.main(["allan", str(short_rest), "-o", str(tmp_path / "out")]) == 0
    assert len(panels) == 2
    assert any(lines == 0 for _, lines in panels), "a minute shows no rate random walk"
    for title, lines in panels:
        assert ("+1/2" in title) == (lines > 0), title


def test_allan_json_has_the_documented_schema(static_run: tuple[Path, Path, str]) -> None:
    _, out, _ = static_run
    doc = _strict_json(out / "allan.json")
    gyro_keys = {
        "arw_deg_sqrt_h",
        "bias_instability_deg_h",
        "bias_instability_tau_s",
        "rate_random_walk_deg_h_sqrt_h",
        "correlation_time_s",
    }
    accel_keys = {"vrw_m_s_sqrt_h", "bias_instability_mg", "bias_instability_tau_s"}
    assert gyro_keys <= set(doc["gyro"]) and accel_keys <= set(doc["accel"])
    for sensor in ("gyro", "accel"):
        for key, values in doc[sensor].items():
            assert len(values) == 3, key
            assert all(v is None or isinstance(v, int | float) for v in values), key
    assert doc["samples"] == round(600 * RATE_HZ)
    assert doc["rate_hz"] == pytest.approx(RATE_HZ)
    assert doc["duration_s"] == pytest.approx(600.0, abs=0.1)


def test_allan_png_is_a_valid_png(static_run: tuple[Path, Path, str]) -> None:
    from matplotlib import image

    _, out, _ = static_run
    data = (out / "allan.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert width >= 800 and height >= 400
    pixels = image.imread(out / "allan.png")
    assert pixels.shape[:2] == (height, width)
    assert float(np.std(pixels)) > 0.0  # something is drawn


def test_max_duration_uses_only_the_first_seconds(
    static_run: tuple[Path, Path, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag, _, _ = static_run
    out = tmp_path / "short"
    assert cli.main(["allan", str(bag), "-o", str(out), "--max-duration", "120"]) == 0
    doc = _strict_json(out / "allan.json")
    assert doc["samples"] == round(120 * RATE_HZ) + 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "only 2.0 min" in err[0]


def test_a_moving_short_recording_warns_but_is_still_analysed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "pendulum"
    _simulate(bag, "static-pendulum", "--duration", "60", "--rest", "30")
    capsys.readouterr()
    out = tmp_path / "out"
    assert cli.main(["allan", str(bag), "-o", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2
    assert "min long" in err[0] and "does not look static" in err[1]
    assert all(line.startswith("inalign allan: warning: ") for line in err)
    assert {p.name for p in out.iterdir()} == {"noise.yaml", "allan.json", "allan.png"}


def test_a_static_short_recording_is_not_called_moving(
    short_rest: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capsys.readouterr()
    assert cli.main(["allan", str(short_rest), "-o", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert "min long" in err and "static" not in err


@pytest.mark.parametrize(
    ("what", "expected"),
    [("bag", "no such bag"), ("topic", "no topic /imu/nothing"), ("type", "expected sensor_msgs")],
)
def test_bad_input_exits_1_with_one_line_and_writes_nothing(
    static_run: tuple[Path, Path, str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    what: str,
    expected: str,
) -> None:
    bag, _, _ = static_run
    argv = {
        "bag": [str(tmp_path / "missing")],
        "topic": [str(bag), "--topic", "/imu/nothing"],
        "type": [str(bag), "--topic", "/imu/mag"],
    }[what]
    out = tmp_path / "out"
    assert cli.main(["allan", *argv, "-o", str(out)]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("inalign allan: ") and expected in err[0]
    assert not out.exists()


def test_an_existing_output_is_refused_naming_overwrite(
    short_rest: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "out").mkdir()
    argv = ["allan", str(short_rest), "-o", str(tmp_path / "out")]
    assert cli.main(argv) == cli.EXIT_BAD_INPUT
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "exists already" in line and "--overwrite" in line
    assert cli.main([*argv, "--overwrite"]) == 0
