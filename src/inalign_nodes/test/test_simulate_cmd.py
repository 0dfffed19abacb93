"""`inalign simulate`: the new scenario, the magnetic residual and disturbance options, the
reported calibration file, one-line refusals."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from inalign_core.simulate import SensorErrorModel, make_scenario, simulate
from inalign_nodes import cli
from inalign_nodes.calibration_io import read_calibration

# A short stop-turn-go: 10 s of rest, then two cycles (drive 2 m, stop, turn, stop, drive 3 m...)
SHORT = ["--duration", "50", "--rest", "10", "--rate", "50", "--seed", "3"]


def _truth(bag: Path) -> dict[str, Any]:
    """The simulator's truth metadata, from the bag's metadata.yaml (rosbag2 custom_data)."""
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    truth: dict[str, Any] = json.loads(info["custom_data"]["inalign.truth"])
    return truth


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(["simulate", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_calibration_out_is_the_reported_calibration_that_read_calibration_loads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag, cal_path = tmp_path / "bag", tmp_path / "cal.yaml"
    code, out, err = _run(
        capsys, "stop-turn-go", "-o", str(bag), *SHORT, "--calibration-out", str(cal_path)
    )
    assert code == 0, err
    assert f"calibration {cal_path}" in out
    cal = read_calibration(cal_path)
    # The core, asked independently for the same unit, reports the same calibration.
    sc = make_scenario("stop-turn-go", duration_s=50.0, rest_s=10.0, rate_hz=50.0)
    errors = simulate(sc, "gx2", seed=3).sensor_errors
    reported, exact = errors.reported_calibration(), errors.calibration()
    for name in ("mag_hard_iron_t", "mag_soft_iron", "gyro_bias_rad_s", "accel_matrix"):
        np.testing.assert_array_equal(getattr(cal, name), getattr(reported, name))
    # ... which is not the exact one (the gx2 residuals, 0.3 µT): that stays in the bag.
    assert np.abs(cal.mag_hard_iron_t - exact.mag_hard_iron_t).max() > 1e-8
    truth = _truth(bag)["sensor_errors"]
    np.testing.assert_array_equal(
        truth["exact_calibration"]["mag"]["hard_iron_t"], exact.mag_hard_iron_t
    )
    assert truth["calibration"]["mag"]["hard_iron_t"] == cal.mag_hard_iron_t.tolist()
    assert cal_path.read_text().startswith(
        "# inalign simulate (stop-turn-go, imu gx2, seed 3): the reported"
    )


def test_a_replay_takes_the_calibration_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag, cal_path = tmp_path / "bag", tmp_path / "cal.yaml"
    argv = ["stop-turn-go", "-o", str(bag), *SHORT, "--calibration-out", str(cal_path)]
    assert _run(capsys, *argv)[0] == 0
    params = tmp_path / "params.yaml"
    params.write_text(
        "alignment_node:\n  ros__parameters:\n    min_static_s: 5.0\n    max_static_s: 9.0\n"
    )
    out_dir = tmp_path / "out"
    argv = ["replay", str(bag), "-o", str(out_dir), "--params", str(params)]
    code = cli.main([*argv, "--calibration", str(cal_path)])
    _, err = capsys.readouterr()
    assert code == 0, err
    assert json.loads((out_dir / "alignment.json").read_text())["status"] == "aligned"


def test_residual_and_disturbance_options_reach_the_simulation_in_si_units(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    code, _, err = _run(
        capsys,
        *("static", "-o", str(bag), "--duration", "5", "--seed", "8", "--imu", "tactical"),
        *("--mag-residual-hard-iron", "1.5", "--mag-residual-soft-iron", "0.02"),
        *("--mag-disturbance", "0.8", "--mag-disturbance-tau", "20"),
    )
    assert code == 0, err
    truth = _truth(bag)
    field = truth["magnetic_field"]
    assert (field["disturbance_sigma_t"], field["disturbance_tau_s"]) == (0.8e-6, 20.0)
    assert truth["sensor_model"]["name"] == "tactical"
    assert truth["sensor_model"]["mag_residual_hard_iron_sigma_t"] == 1.5e-6
    # The same draws as the core with that model and scenario.
    model = dataclasses.replace(
        SensorErrorModel.tactical(),
        mag_residual_hard_iron_sigma_t=1.5e-6,
        mag_residual_soft_iron_sigma=0.02,
    )
    sc = make_scenario(
        "static", duration_s=5.0, mag_disturbance_sigma_t=0.8e-6, mag_disturbance_tau_s=20.0
    )
    assert truth["sensor_errors"] == json.loads(json.dumps(simulate(sc, model, seed=8).errors))


def test_stop_turn_go_bag_reports_its_exact_rest_windows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    assert (
        _run(capsys, "stop-turn-go", "-o", str(bag), *SHORT, "--turn", "-90", "--stop", "3")[0] == 0
    )
    truth = _truth(bag)
    assert truth["scenario"]["turn_deg"] == -90.0 and truth["scenario"]["stop_s"] == 3.0
    sc = make_scenario(
        "stop-turn-go", duration_s=50.0, rest_s=10.0, rate_hz=50.0, turn_deg=-90.0, stop_s=3.0
    )
    expected = [[sc.t0_s + a, sc.t0_s + b] for a, b in sc.rest_windows_s()]
    assert truth["rest_windows"] == expected
    # 10 s rest, then drive 2 m (4 s), stop 3, turn 4 s, stop 3, drive 3 m (6 s), stop 3 ...
    assert [round(w[0] - sc.t0_s, 9) for w in expected[:4]] == [0.0, 14.0, 21.0, 30.0]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--mag-residual-hard-iron", "-1"], "--mag-residual-hard-iron must be a number >= 0"),
        (["--mag-disturbance", "nan"], "--mag-disturbance must be a number >= 0"),
        (["--mag-disturbance-tau", "0"], "--mag-disturbance-tau must be a number > 0"),
        (["--ideal", "--mag-residual-soft-iron", "0.01"], "drop --mag-residual-soft-iron"),
    ],
)
def test_bad_magnetic_options_are_one_line_exit_1_and_no_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    bag = tmp_path / "bag"
    code, _, err = _run(capsys, "static", "-o", str(bag), "--duration", "1", *extra)
    assert code == 1
    assert err.count("\n") == 1 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_calibration_out_is_refused_where_it_would_clash(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "bag"
    existing = tmp_path / "cal.yaml"
    existing.write_text("mag: {}\n")
    code, _, err = _run(
        capsys, "static", "-o", str(bag), "--duration", "1", "--calibration-out", str(existing)
    )
    assert code == 1 and err.count("\n") == 1 and "exists already" in err
    assert existing.read_text() == "mag: {}\n"  # left alone
    inside = bag / "cal.yaml"
    code, _, err = _run(
        capsys, "static", "-o", str(bag), "--duration", "1", "--calibration-out", str(inside)
    )
    assert code == 1 and err.count("\n") == 1 and "outside the bag" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.yaml"]  # no bag, no staging
