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


def test_noise_yaml_holds_doubles_for_the_ros_parameter_parser(
    static_run: tuple[Path, Path, str],
) -> None:
    rclpy_parameter = pytest.importorskip("rclpy.parameter", reason="rclpy is not installed")
    from rcl_interfaces.msg import ParameterType

    _, out, _ = static_run
    parsed = rclpy_parameter.parameter_dict_from_yaml_file(
        str(out / "noise.yaml"), target_nodes=[params.STRAPDOWN_NODE]
    )
    assert {s.name for s in params.NOISE_PARAMS} <= set(parsed)
    for spec in params.NOISE_PARAMS:
        assert parsed[spec.name].value.type == ParameterType.PARAMETER_DOUBLE_ARRAY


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
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "rest"
    _simulate(bag, "static", "--duration", "60", "--seed", "5")
    capsys.readouterr()
    assert cli.main(["allan", str(bag), "-o", str(tmp_path / "out")]) == 0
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
