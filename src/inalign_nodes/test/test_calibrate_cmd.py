"""`inalign calibrate mag|imu`: calibration files from simulated recordings, merging, refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from inalign_core.imu import Calibration, mg_to_m_s2
from inalign_nodes import params
from inalign_nodes.calibration_io import read_calibration, write_calibration
from inalign_nodes.cli import main


def _truth(bag: Path) -> dict[str, Any]:
    """The simulator's sensor errors, read from the bag's metadata.yaml directly."""
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    errors: dict[str, Any] = json.loads(info["custom_data"]["inalign.truth"])["sensor_errors"]
    return errors


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bags")
    out = {}
    for name, extra in (
        ("tumble", []),
        ("six-position", []),
        ("static", ["--duration", "20"]),
        ("turns", ["--duration", "60"]),
    ):
        path = root / name
        assert main(["simulate", name, "-o", str(path), "--seed", "5", *extra]) == 0
        out[name] = path
    return out


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["calibrate", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_mag_writes_the_hard_and_soft_iron_of_the_simulated_unit(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.yaml"
    code, text, _ = _run(capsys, "mag", str(bags["tumble"]), "-o", str(out))
    assert code == 0
    assert "field strength before" in text and "field strength after" in text
    truth = _truth(bags["tumble"])["mag"]
    cal = read_calibration(out)
    np.testing.assert_allclose(cal.mag_hard_iron_t, truth["hard_iron_t"], atol=0.2e-6)
    # The fitted correction undoes the distortion up to scale.
    product = cal.mag_soft_iron @ np.array(truth["soft_iron_distortion"])
    np.testing.assert_allclose(product / np.mean(np.diag(product)), np.eye(3), atol=1e-3)
    # Only the mag section was estimated: the rest is the identity.
    np.testing.assert_array_equal(cal.accel_matrix, np.eye(3))
    np.testing.assert_array_equal(cal.gyro_bias_rad_s, np.zeros(3))
    # The nodes' calibration_file parameter and `replay --calibration` read the same file.
    via_params = params.calibration({"calibration_file": str(out)})
    np.testing.assert_array_equal(via_params.mag_soft_iron, cal.mag_soft_iron)


def test_imu_writes_accel_bias_scale_and_gyro_bias(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.yaml"
    code, text, _ = _run(
        capsys, "imu", str(bags["six-position"]), "-o", str(out), "--height", "100"
    )
    assert code == 0, text
    assert "6 rests" in text and "misalignment not estimated" in text
    truth = _truth(bags["six-position"])
    cal = read_calibration(out)
    # The GX2 preset's bias drifts (Gauss-Markov 0.5 mg over 100 s) between the holds, so the
    # constant-bias fit is held to 1 mg and 1000 ppm here (the core test, with a stable bias,
    # to 0.5 mg and 500 ppm).
    accel_bias = np.array(truth["accel"]["bias_m_s2"]) + truth["accel"]["gauss_markov_initial_m_s2"]
    np.testing.assert_allclose(cal.accel_bias_m_s2, accel_bias, atol=float(mg_to_m_s2(1.0)))
    scale = np.diag(np.linalg.inv(cal.accel_matrix)) - 1.0
    np.testing.assert_allclose(scale, truth["accel"]["scale_factor"], atol=1000e-6)
    # Gyro: 0.1-0.3 deg/s of turn-on bias found to within the noise of about a minute of rest
    # plus the unresolved horizontal Earth rate.
    gyro_bias = np.array(truth["gyro"]["bias_rad_s"]) + truth["gyro"]["gauss_markov_initial_rad_s"]
    assert np.min(np.abs(gyro_bias)) > math.radians(0.05)
    np.testing.assert_allclose(cal.gyro_bias_rad_s, gyro_bias, atol=math.radians(0.02))
    np.testing.assert_array_equal(cal.gyro_matrix, np.eye(3))


def test_an_existing_file_is_merged_into(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.yaml"
    gyro_matrix = np.diag([1.01, 0.99, 1.02])
    write_calibration(
        Calibration(gyro_matrix=gyro_matrix, accel_bias_m_s2=np.array([0.1, 0.2, 0.3])), out
    )
    assert _run(capsys, "mag", str(bags["tumble"]), "-o", str(out))[0] == 0
    after_mag = read_calibration(out)
    np.testing.assert_array_equal(after_mag.gyro_matrix, gyro_matrix)  # kept
    np.testing.assert_array_equal(after_mag.accel_bias_m_s2, [0.1, 0.2, 0.3])  # kept
    assert np.linalg.norm(after_mag.mag_hard_iron_t) > 0.0  # written
    assert _run(capsys, "imu", str(bags["six-position"]), "-o", str(out))[0] == 0
    after_imu = read_calibration(out)
    np.testing.assert_array_equal(after_imu.mag_hard_iron_t, after_mag.mag_hard_iron_t)  # kept
    np.testing.assert_array_equal(after_imu.gyro_matrix, gyro_matrix)  # not estimated: kept
    assert not np.allclose(after_imu.accel_bias_m_s2, [0.1, 0.2, 0.3])  # replaced
    # Each section says where it came from.
    header = out.read_text().splitlines()[:4]
    assert any(line.startswith("# mag: inalign calibrate mag") for line in header)
    assert any(line.startswith("# accel: inalign calibrate imu") for line in header)


def test_mag_refuses_turns_about_one_axis(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.yaml"
    code, _, err = _run(capsys, "mag", str(bags["turns"]), "-o", str(out))
    assert code == 1
    assert err.count("\n") == 1 and "cover" in err and "Traceback" not in err
    assert not out.exists()


def test_imu_refuses_fewer_than_six_orientations(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.yaml"
    code, _, err = _run(capsys, "imu", str(bags["static"]), "-o", str(out))
    assert code == 1
    assert err.count("\n") == 1 and "1 distinct orientation" in err and "need at least 6" in err
    assert not out.exists()


def test_a_malformed_existing_file_is_an_error_and_left_alone(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal.yaml"
    out.write_text("mag: {hard_iron_t: [1, 2]}\n")
    code, _, err = _run(capsys, "mag", str(bags["tumble"]), "-o", str(out))
    assert code == 1
    assert err.count("\n") == 1 and "hard_iron_t" in err
    assert out.read_text() == "mag: {hard_iron_t: [1, 2]}\n"
    assert [p.name for p in tmp_path.iterdir()] == ["cal.yaml"]  # no staging left behind


def test_a_missing_topic_is_named(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = _run(
        capsys, "mag", str(bags["tumble"]), "-o", str(tmp_path / "c.yaml"), "--topic", "/nope"
    )
    assert code == 1 and "no topic /nope" in err and err.count("\n") == 1
    code, _, err = _run(capsys, "imu", str(tmp_path / "absent"), "-o", str(tmp_path / "c.yaml"))
    assert code == 1 and "no such bag" in err
