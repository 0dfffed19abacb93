"""Real data: alignment and navigation on the three BROAD trials against their optical truth.

The user's workflow: `inalign allan --latitude` on the first 30 s of rest of one trial gives
the noise parameters of that IMU (a myon aktos-t, not a GX2) and the site, `inalign replay
--params` aligns every trial with that file as it was written (and with `use_mag: false`
added, without the magnetometer). Roll and pitch at the end of the initial rest are compared
with the optical truth and with the simplest baseline, the mean of the accelerometer over
the same window; the gyro bias with the mean rate over the window; the speed in
odometry/ins at the end of every later rest (found in the optical truth) with zero.
Data: Laidig, Caruso, Cereatti, Seel, "BROAD — A Benchmark for Robust Inertial Orientation
Estimation", Data 6(7), 2021, doi:10.3390/data6070072 (CC BY 4.0).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from support import shared_data

from inalign_core.rotation import (
    quat_conjugate,
    quat_from_xyzw,
    quat_multiply,
    quat_to_dcm,
    quat_to_rotvec,
)
from inalign_nodes import cli, report_cmd
from inalign_nodes.bagio import ImuBagReader

TRIALS = (
    "05_undisturbed_slow_rotation_with_breaks_B",
    "09_undisturbed_fast_rotation_with_breaks_B",
    "14_undisturbed_slow_translation_with_breaks_B",
)
BERLIN_LATITUDE_DEG = 52.5


@pytest.fixture(scope="module")
def params(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = shared_data("real", "broad", TRIALS[0])
    out = tmp_path_factory.mktemp("allan") / "allan"
    argv = ["allan", str(bag), "-o", str(out), "--max-duration", "30"]
    assert cli.main([*argv, "--latitude", str(BERLIN_LATITUDE_DEG)]) == 0
    return out / "noise.yaml"


@pytest.fixture(scope="module")
def replays(params: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """`inalign replay` of a trial in a mode, with or without the magnetometer (cached)."""
    root = tmp_path_factory.mktemp("replays")
    doc = yaml.safe_load(params.read_text())
    doc["/**"]["ros__parameters"]["use_mag"] = False
    no_mag = root / "no_mag.yaml"
    no_mag.write_text(yaml.safe_dump(doc))
    done: dict[tuple[str, str, bool], Path] = {}

    def replay(trial: str, mode: str, use_mag: bool) -> Path:
        key = (trial, mode, use_mag)
        if key not in done:
            out = root / f"{trial[:2]}-{mode}-{'mag' if use_mag else 'no-mag'}"
            argv = ["replay", str(shared_data("real", "broad", trial)), "-o", str(out)]
            argv += ["--mode", mode, "--params", str(params if use_mag else no_mag)]
            assert cli.main(argv) == 0
            done[key] = out
        return done[key]

    return replay


def _up_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


@pytest.mark.parametrize("trial", TRIALS)
@pytest.mark.parametrize("mode", ["paper", "full"])
@pytest.mark.parametrize("use_mag", [True, False])
def test_the_level_is_the_mean_levelings_within_its_sigma(
    trial: str, mode: str, use_mag: bool, replays: Any
) -> None:
    doc = json.loads((replays(trial, mode, use_mag) / "alignment.json").read_text())
    assert doc["status"] == "aligned", doc["reason"]
    assert doc["heading_reference"] == ("magnetic" if use_mag else "none")
    start, end = doc["static_window"]["start"], doc["static_window"]["end"]
    with ImuBagReader(shared_data("real", "broad", trial)) as reader:
        truth = min(reader.poses(), key=lambda pose: abs(pose[0] - end))
        accel = [b.accel_m_s2[(b.stamps >= start) & (b.stamps <= end)] for b in reader.blocks()]
    assert abs(truth[0] - end) < 0.05
    estimate = quat_from_xyzw(doc["attitude"]["quaternion_xyzw"])
    # The body coordinates of ENU up: the estimate's, the truth's, the mean specific force's.
    up_true = quat_to_dcm(truth[2])[2]
    tilt_error = _up_angle_deg(quat_to_dcm(estimate)[2], up_true)
    mean_leveling_error = _up_angle_deg(np.concatenate(accel).mean(axis=0), up_true)
    assert tilt_error <= mean_leveling_error + 0.02
    error = np.degrees(quat_to_rotvec(quat_multiply(truth[2], quat_conjugate(estimate))))
    sigma = np.array(doc["attitude"]["stddev_deg"])
    assert np.all(np.abs(error[:2]) <= 3.0 * sigma[:2]), (error, sigma)


def _later_rests(trial: str, after_s: float) -> list[tuple[float, float]]:
    """Rests of 2 s or more after ``after_s`` in the optical truth: over 0.5 s the marker
    moves less than 3 mm and turns less than 0.5 deg."""
    with ImuBagReader(shared_data("real", "broad", trial)) as reader:
        poses = list(reader.poses())
    t = np.array([p[0] for p in poses])
    position = np.array([p[1] for p in poses])
    attitude = np.array([p[2] for p in poses])
    k = max(1, round(0.5 / float(np.median(np.diff(t)))))
    moved = np.linalg.norm(position[k:] - position[:-k], axis=1)
    turned = np.linalg.norm(
        quat_to_rotvec(quat_multiply(attitude[k:], quat_conjugate(attitude[:-k]))), axis=1
    )
    still = np.r_[np.zeros(k, bool), (moved < 0.003) & (turned < math.radians(0.5))]
    edges = np.flatnonzero(np.diff(np.r_[0, still.astype(int), 0]))
    runs = [(t[a], t[b - 1]) for a, b in zip(edges[::2], edges[1::2], strict=True)]
    return [(a, b) for a, b in runs if b - a >= 2.0 and a > after_s]


@pytest.mark.parametrize("trial", TRIALS)
@pytest.mark.parametrize("use_mag", [True, False])
def test_full_mode_speed_is_back_by_the_end_of_every_later_rest(
    trial: str, use_mag: bool, replays: Any
) -> None:
    out = replays(trial, "full", use_mag)
    doc = json.loads((out / "alignment.json").read_text())
    rests = _later_rests(trial, doc["static_window"]["end"] + 1.0)
    assert len(rests) >= 4
    t, twist = report_cmd.read_topics(out / "bag", {"/odometry/ins": [43, 44, 45]})["/odometry/ins"]
    ends = np.searchsorted(t, [end for _, end in rests]) - 1
    speed = np.linalg.norm(twist[ends], axis=1)
    assert np.all(speed <= 0.05), speed


@pytest.mark.parametrize("trial", TRIALS)
def test_full_mode_levels_within_half_a_degree_and_finds_the_gyro_bias(
    trial: str, params: Path, tmp_path: Path
) -> None:
    bag = shared_data("real", "broad", trial)
    out = tmp_path / "out"
    assert cli.main(["replay", str(bag), "-o", str(out), "--params", str(params)]) == 0
    doc = json.loads((out / "alignment.json").read_text())
    assert doc["status"] == "aligned" and doc["mode"] == "full"
    assert doc["parameters"]["latitude_deg"] == BERLIN_LATITUDE_DEG
    start, end = doc["static_window"]["start"], doc["static_window"]["end"]
    assert end - start > 20.0, doc["reason"]
    with ImuBagReader(bag) as reader:
        truth = min(reader.poses(), key=lambda pose: abs(pose[0] - end))
        assert abs(truth[0] - end) < 0.05
        rates = [b.gyro_rad_s[(b.stamps >= start) & (b.stamps <= end)] for b in reader.blocks()]
    estimate = quat_from_xyzw(doc["attitude"]["quaternion_xyzw"])
    error = np.degrees(quat_to_rotvec(quat_multiply(truth[2], quat_conjugate(estimate))))
    assert np.all(np.abs(error[:2]) <= 0.5), error
    rest_mean = np.concatenate(rates).mean(axis=0)
    bias = np.array(doc["gyro_bias_rad_s"])
    assert np.all(np.abs(bias - rest_mean) <= 0.05 * np.abs(rest_mean)), (bias, rest_mean)


def test_the_report_of_fast_rotations_shows_no_euler_jumps(
    params: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Trial 09 turns at up to 1000 deg/s through pitch near -90 deg: Euler angles jump by
    # 360 deg and blow up there, the attitude error and yaw against the truth must not.
    bag = shared_data("real", "broad", TRIALS[1])
    runs = []
    for mode in ("coarse", "full"):
        runs.append(tmp_path / mode)
        argv = ["replay", str(bag), "-o", str(runs[-1]), "--params", str(params)]
        assert cli.main([*argv, "--mode", mode]) == 0
    figures: dict[str, Any] = {}
    save = report_cmd._save

    def keep(fig: Any, path: Path, *args: Any, **kwargs: Any) -> None:
        save(fig, path, *args, **kwargs)
        figures[path.name] = fig

    monkeypatch.setattr(report_cmd, "_save", keep)
    assert cli.main(["report", *map(str, runs), "-o", str(tmp_path / "report")]) == 0
    yaw = {line.get_label(): line for line in figures["attitude.png"].axes[2].get_lines()}
    truth = yaw["truth"]
    for mode in ("coarse", "full"):
        near = np.interp(yaw[mode].get_xdata(), truth.get_xdata(), truth.get_ydata())
        assert np.all(np.abs(yaw[mode].get_ydata() - near) <= 180.0), mode
    # The three plotted error components are the vector of the angle between estimate and
    # truth, 2 acos |<q_est, q_true>| (an independent formula), at every plotted instant.
    doc = json.loads((runs[0] / "alignment.json").read_text())
    t_end = doc["static_window"]["end"]
    parts = [
        next(line for line in ax.get_lines() if line.get_label() == "coarse")
        for ax in figures["errors.png"].axes[:3]
    ]
    t = parts[0].get_xdata() + t_end
    error = np.column_stack([line.get_ydata() for line in parts])[t > t_end]
    est = report_cmd.read_topics(runs[0] / "bag", {"/imu/data": [3, 0, 1, 2]})["/imu/data"]
    poses = report_cmd.read_topics(bag, {"/truth/pose": [6, 3, 4, 5]})["/truth/pose"]
    q_est = est[1][np.searchsorted(est[0], t[t > t_end])]
    q_true = poses[1][np.searchsorted(poses[0], t[t > t_end])]
    dot = np.clip(np.abs(np.sum(q_est * q_true, axis=1)), 0.0, 1.0)
    angle = np.degrees(2.0 * np.arccos(dot))
    assert error.shape[0] > 10_000
    np.testing.assert_allclose(np.linalg.norm(error, axis=1), angle, atol=1e-3)


def test_with_the_default_gx2_noise_trial_05_says_the_noise_model_may_not_fit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Against the GX2 model this IMU's gyro is far quieter and its accelerometer noisier:
    # the detector loses the first rest within seconds, with nothing moving. The attempts
    # that fail so say it, and so does the summary of the rest that aligns after them.
    bag = shared_data("real", "broad", TRIALS[0])
    out = tmp_path / "out"
    assert cli.main(["replay", str(bag), "-o", str(out)]) == 0
    doc = json.loads((out / "alignment.json").read_text())
    assert doc["failed_attempts"] >= 1
    reason = doc["failures"][0]["reason"]
    assert reason.startswith("motion detected at ") and "at least 10 s needed" in reason
    assert "; the samples there look static, but noisier than the noise model" in reason
    assert "accelerometer:" in reason and "gyro:" not in reason
    assert "`inalign allan` on a recording of it at rest" in reason
    summary = capsys.readouterr().out
    assert f"{doc['failed_attempts']} earlier attempts failed (" in summary
    assert (
        "noisier than the noise model: the model may not fit this IMU; `inalign allan`" in summary
    )
