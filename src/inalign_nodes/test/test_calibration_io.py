"""The calibration file: YAML round trip, the documented format, clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from inalign_core.imu import Calibration, CalibrationError
from inalign_nodes.calibration_io import read_calibration, write_calibration


def _sample_calibration() -> Calibration:
    rng = np.random.default_rng(5)
    return Calibration(
        gyro_bias_rad_s=rng.normal(0, 1e-3, 3),
        gyro_matrix=np.eye(3) + rng.normal(0, 1e-3, (3, 3)),
        accel_bias_m_s2=rng.normal(0, 0.05, 3),
        accel_matrix=np.eye(3) + rng.normal(0, 1e-3, (3, 3)),
        mag_hard_iron_t=rng.normal(0, 1e-5, 3),
        mag_soft_iron=np.eye(3) + rng.normal(0, 0.05, (3, 3)),
    )


def test_yaml_round_trip_is_exact(tmp_path: Path) -> None:
    cal = _sample_calibration()
    path = tmp_path / "cal.yaml"
    write_calibration(cal, path)
    back = read_calibration(path)
    for name in (
        "gyro_bias_rad_s",
        "gyro_matrix",
        "accel_bias_m_s2",
        "accel_matrix",
        "mag_hard_iron_t",
        "mag_soft_iron",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(cal, name))


def test_yaml_in_the_documented_format_is_read(tmp_path: Path) -> None:
    path = tmp_path / "cal.yaml"
    path.write_text(
        "gyro:  {bias_rad_s: [0.001, -0.002, 0.003], matrix: [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}\n"
        "mag:   {hard_iron_t: [1.0e-6, 0, 0]}\n"
    )
    cal = read_calibration(path)
    np.testing.assert_allclose(cal.gyro_bias_rad_s, [0.001, -0.002, 0.003])
    np.testing.assert_allclose(cal.gyro_matrix, np.diag([1.0, 1.0, 2.0]))
    np.testing.assert_array_equal(cal.accel_matrix, np.eye(3))  # missing section: identity
    np.testing.assert_array_equal(cal.mag_soft_iron, np.eye(3))  # missing key: identity
    np.testing.assert_allclose(cal.mag_hard_iron_t, [1e-6, 0, 0])


def test_empty_yaml_file_is_the_identity(tmp_path: Path) -> None:
    path = tmp_path / "cal.yaml"
    path.write_text("")
    np.testing.assert_array_equal(read_calibration(path).gyro_matrix, np.eye(3))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("gyro: {bias_rad_s: [1, 2]}", r"gyro\.bias_rad_s: expected a list of 3 numbers"),
        ("gyro: {bias_rad_s: abc}", r"gyro\.bias_rad_s: expected a list of 3 numbers"),
        ("accel: {bias_m_s2: [1, x, 3]}", r"accel\.bias_m_s2: expected a list of 3 numbers"),
        ("accel: {matrix: [[1, 0], [0, 1]]}", r"accel\.matrix: expected a 3x3"),
        ("mag: {soft_iron: [[1,0,0],[0,1,0],[0,0,0]]}", r"mag\.soft_iron: matrix is singular"),
        ("mag: {hard_iron_t: [.nan, 0, 0]}", r"mag\.hard_iron_t: expected finite numbers"),
        ("gyros: {bias_rad_s: [0, 0, 0]}", r"unknown section\(s\) \['gyros'\]"),
        ("gyro: {bias: [0, 0, 0]}", r"gyro: unknown key\(s\) \['bias'\], expected bias_rad_s"),
        ("gyro: [1, 2, 3]", r"gyro: expected a mapping"),
        ("- 1\n- 2\n", r"expected a mapping with gyro/accel/mag"),
        ("gyro: {bias_rad_s: [0, 0, 0]\n", r"not valid YAML"),
    ],
)
def test_malformed_file_names_the_key_and_expectation(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message) as info:
        read_calibration(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_file_is_a_calibration_error(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="cannot read calibration file"):
        read_calibration(tmp_path / "absent.yaml")
