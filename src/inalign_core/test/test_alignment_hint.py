"""The reason of a rest the static detector ended: a hint when the noise model, not motion,
is the likely cause (:func:`inalign_core.alignment.noise_model_hint`)."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from inalign_core.alignment import HINT_MIN_SAMPLES, Aligner, AlignerConfig, noise_model_hint
from inalign_core.imu import NoiseModel
from inalign_core.simulate import make_scenario, simulate

GX2 = NoiseModel.gx2()
RATE_HZ = 285.714
# What the Aligner hands over at that rate: a 0.2 s detector window, then 0.45 s of
# rejected windows.
SAMPLES = 187


def _white(
    gyro_ratio: float, accel_ratio: float, n: int = SAMPLES, seed: int = 7
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples at rest whose white noise has these variances over the GX2 model's.

    Returns stamps (N,), gyro (N, 3) with a turn-on bias, accel (N, 3) tilted by about 2°.
    """
    rng = np.random.default_rng(seed)
    sigma_gyro = GX2.gyro_arw_rad_sqrt_s * math.sqrt(RATE_HZ * gyro_ratio)
    sigma_accel = GX2.accel_vrw_m_s_sqrt_s * math.sqrt(RATE_HZ * accel_ratio)
    gyro = np.radians([0.2, 0.12, -0.23]) + rng.standard_normal((n, 3)) * sigma_gyro
    accel = np.array([0.3, -0.2, 9.8] + rng.standard_normal((n, 3)) * sigma_accel)
    return np.arange(n) / RATE_HZ, gyro, accel


def _ratio(hint: str, sensor: str) -> float:
    match = re.search(rf"{sensor}: ([0-9.]+) times the variance", hint)
    assert match is not None, hint
    return float(match.group(1))


def test_white_noise_above_the_model_names_the_sensor_its_parameter_and_inalign_allan() -> None:
    # As BROAD's IMU against the GX2 model: a much quieter gyro, a noisier accelerometer.
    _, gyro, accel = _white(gyro_ratio=0.01, accel_ratio=2.7)
    hint = noise_model_hint(gyro, accel, GX2, RATE_HZ)
    assert hint.startswith("; the samples there look static")
    assert "`inalign allan`" in hint and "accel_vrw_m_s_sqrt_h" in hint
    assert "gyro:" not in hint
    assert _ratio(hint, "accelerometer") == pytest.approx(2.7, rel=0.2)
    assert "\n" not in hint


def test_both_sensors_noisier_than_the_model_are_both_named() -> None:
    _, gyro, accel = _white(gyro_ratio=4.0, accel_ratio=3.0)
    hint = noise_model_hint(gyro, accel, GX2, RATE_HZ)
    assert _ratio(hint, "gyro") == pytest.approx(4.0, rel=0.2)
    assert _ratio(hint, "accelerometer") == pytest.approx(3.0, rel=0.2)
    assert "gyro_arw_deg_sqrt_h" in hint and "accel_vrw_m_s_sqrt_h" in hint


@pytest.mark.parametrize(("gyro_ratio", "accel_ratio"), [(1.0, 1.0), (0.01, 1.5), (1.5, 0.5)])
def test_noise_the_model_accounts_for_gets_no_hint(gyro_ratio: float, accel_ratio: float) -> None:
    _, gyro, accel = _white(gyro_ratio, accel_ratio)
    assert noise_model_hint(gyro, accel, GX2, RATE_HZ) == ""


@pytest.mark.parametrize(
    "motion",
    [
        "a slow swing",  # inside the quiet bounds, not white
        "a push building up",  # inside the quiet bounds, not white
        "a steady turn",  # no variance at all, but a rate
        "shaking",  # white, but far beyond a hand held still
    ],
)
def test_motion_gets_no_hint_even_from_a_sensor_noisier_than_the_model(motion: str) -> None:
    t, gyro, accel = _white(gyro_ratio=0.01, accel_ratio=2.7)
    assert noise_model_hint(gyro, accel, GX2, RATE_HZ) != ""  # without the motion
    if motion == "a slow swing":
        gyro[:, 0] += math.radians(1.5) * np.sin(2.0 * math.pi * t)
    elif motion == "a push building up":
        accel[:, 0] += 0.3 * t / t[-1]
    elif motion == "a steady turn":
        gyro[:, 2] += math.radians(3.0)
    else:
        accel += np.random.default_rng(3).normal(0.0, 0.3, accel.shape)
    assert noise_model_hint(gyro, accel, GX2, RATE_HZ) == ""


def test_too_few_samples_to_judge_get_no_hint() -> None:
    _, gyro, accel = _white(gyro_ratio=0.01, accel_ratio=4.0, n=HINT_MIN_SAMPLES)
    assert noise_model_hint(gyro, accel, GX2, RATE_HZ) != ""
    assert noise_model_hint(gyro[:-1], accel[:-1], GX2, RATE_HZ) == ""


@pytest.mark.parametrize("rate_hz", [100.0, RATE_HZ])
def test_a_rest_cut_short_by_a_model_quieter_than_the_sensor_fails_with_the_hint(
    rate_hz: float,
) -> None:
    # A simulated GX2 against a model of a gyro ten times noisier and an accelerometer
    # 1.8 times quieter than it: the detector finds rest, then loses it at rest.
    model = dataclasses.replace(
        GX2,
        gyro_arw_rad_sqrt_s=GX2.gyro_arw_rad_sqrt_s * 10.0,
        accel_vrw_m_s_sqrt_s=GX2.accel_vrw_m_s_sqrt_s / 1.8,
    )
    scenario = make_scenario("static", duration_s=40.0, rate_hz=rate_hz)
    sim = simulate(scenario, imu="gx2", seed=1)
    cfg = AlignerConfig(lat_rad=math.radians(scenario.lat_deg), h_m=scenario.height_m)
    aligner = Aligner(cfg, model)
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t) or aligner.finish()
    assert result.status == "failed"
    # Each rest is cut short, and each attempt says why; so does the final reason.
    assert result.failed_attempts == len(result.failures) >= 2
    first = result.failures[0].reason
    assert first.startswith("motion detected at ")
    assert "at least 10 s needed; the samples there look static" in first
    for reason in (first, result.reason):
        assert "`inalign allan`" in reason
        assert _ratio(reason, "accelerometer") == pytest.approx(1.8**2, rel=0.3)


@pytest.mark.parametrize("rate_hz", [100.0, RATE_HZ])
@pytest.mark.parametrize("scenario", ["static-pendulum", "stop-and-go"])
def test_real_motion_after_a_short_rest_fails_without_the_hint(
    scenario: str, rate_hz: float
) -> None:
    truth = make_scenario(scenario, rest_s=5.0, duration_s=12.0, rate_hz=rate_hz)
    sim = simulate(truth, imu="gx2", seed=2)
    cfg = AlignerConfig(lat_rad=math.radians(truth.lat_deg), h_m=truth.height_m)
    aligner = Aligner(cfg, GX2)
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t) or aligner.finish()
    assert result.status == "failed"
    first = result.failures[0].reason
    assert first.startswith("motion detected at ")
    assert first.endswith("of rest; at least 10 s needed"), first
    assert all("inalign allan" not in f.reason for f in result.failures), result.failures
    assert "inalign allan" not in result.reason
