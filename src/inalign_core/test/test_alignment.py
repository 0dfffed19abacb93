"""The Aligner on simulated GX2-class data: accuracy against the static floors, honest σ."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from scipy import stats

from inalign_core import earth
from inalign_core.alignment import Aligner, AlignerConfig, AlignmentResult, AlignmentState
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.rotation import quat_conjugate, quat_multiply, quat_to_dcm, quat_to_rotvec
from inalign_core.simulate import Simulation, make_scenario, simulate

REST_S = 60.0


@dataclass
class Case:
    """One simulated alignment and what the truth says about it."""

    sim: Simulation
    result: AlignmentResult
    index: int  # sample of the window end

    @property
    def attitude_error_rad(self) -> np.ndarray:
        """phi angle (E, N, U) of the estimate: q_true = rotvec(phi) ⊗ q_est."""
        assert self.result.q_enu_flu is not None
        q_true = self.sim.truth.q_enu_flu[self.index]
        return quat_to_rotvec(quat_multiply(q_true, quat_conjugate(self.result.q_enu_flu)))

    @property
    def effective_accel_bias_m_s2(self) -> np.ndarray:
        """What the accelerometer reads at rest minus the true specific force (FLU)."""
        f_true = self.sim.truth.accel_m_s2[self.index]
        errors = self.sim.sensor_errors
        return errors.accel_matrix @ f_true - f_true + self.sim.accel_bias_m_s2[self.index]

    @property
    def level_floor_rad(self) -> float:
        """|horizontal accelerometer bias| / g: what no static alignment can remove."""
        C = quat_to_dcm(self.sim.truth.q_enu_flu[self.index])
        b_enu = C @ self.effective_accel_bias_m_s2
        g = float(np.linalg.norm(self.sim.truth.accel_m_s2[self.index]))
        return float(np.hypot(b_enu[0], b_enu[1]) / g)


def _mag_only(calibration: Calibration) -> Calibration:
    """The true magnetometer calibration, supplied at start as in the paper (biases left)."""
    return Calibration(
        mag_hard_iron_t=calibration.mag_hard_iron_t, mag_soft_iron=calibration.mag_soft_iron
    )


def run_case(
    seed: int,
    mode: str = "full",
    *,
    rest_s: float = REST_S,
    rate_hz: float = 100.0,
    config: dict[str, float] | None = None,
    match_mag_noise: bool = False,
) -> Case:
    rng = np.random.default_rng(1000 + seed)
    lat = float(rng.uniform(-60.0, 65.0))
    scenario = make_scenario(
        "static",
        duration_s=rest_s + 0.5,
        rate_hz=rate_hz,
        lat_deg=lat,
        height_m=float(rng.uniform(0.0, 500.0)),
        roll_deg=float(rng.uniform(-20.0, 20.0)),
        pitch_deg=float(rng.uniform(-20.0, 20.0)),
        yaw_deg=float(rng.uniform(-180.0, 180.0)),
    )
    sim = simulate(scenario, imu="gx2", seed=seed)
    extra = dict(config or {})
    if match_mag_noise:
        # the filter's heading noise = the simulated magnetometer's, at this site's field
        horizontal_t = float(np.hypot(*scenario.field_enu_t[:2]))
        extra["mag_sigma_rad"] = sim.sensor_errors.mag_noise_t / horizontal_t
    cfg = AlignerConfig(
        mode=mode,
        lat_rad=math.radians(lat),
        h_m=scenario.height_m,
        min_static_s=10.0,
        max_static_s=rest_s,
        **extra,
    )
    aligner = Aligner(cfg, NoiseModel.gx2(), _mag_only(sim.sensor_errors.calibration()))
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t) or aligner.finish()
    assert result.aligned, result.reason
    assert result.window_end_s is not None
    index = int(np.searchsorted(sim.stamps, result.window_end_s))
    return Case(sim, result, index)


def test_level_error_equals_the_horizontal_bias_floor_and_sigma_is_honest() -> None:
    ratios = []
    for seed in range(12):
        case = run_case(seed, "full" if seed % 2 else "paper")
        error = float(np.hypot(*case.attitude_error_rad[:2]))
        floor = case.level_floor_rad
        assert error <= 1.2 * floor + math.radians(0.02), (seed, error, floor)
        assert case.result.attitude_cov_rad2 is not None
        # σ of the horizontal tilt (the norm's two components), to compare with |bias| / g
        sigma = math.sqrt(float(np.trace(case.result.attitude_cov_rad2[:2, :2])))
        ratios.append(floor / sigma)
    # The static window cannot see a horizontal accelerometer bias: σ must not pretend it can.
    assert math.sqrt(float(np.mean(np.square(ratios)))) <= 1.5


@pytest.mark.parametrize("mode", ["coarse", "paper", "full"])
@pytest.mark.parametrize("use_mag", [True, False])
def test_the_level_is_the_accelerometers_in_every_mode(mode: str, use_mag: bool) -> None:
    # The baseline no static filter may lose to: the up-vector of the window's mean
    # specific force. GX2 errors, drifting accelerometer bias included.
    floor = float(NoiseModel.gx2().accel_bias_sigma_m_s2[0]) / 9.80665
    for seed in range(3):
        case = run_case(seed, mode, rest_s=30.0, config={"use_mag": use_mag})
        result = case.result
        assert result.q_enu_flu is not None and result.attitude_cov_rad2 is not None
        assert result.window_start_s is not None and result.window_end_s is not None
        sim = case.sim
        window = (sim.stamps >= result.window_start_s) & (sim.stamps <= result.window_end_s)
        mean = sim.accel_m_s2[window].mean(axis=0)
        up = quat_to_dcm(result.q_enu_flu)[2]  # ENU up in body axes
        departure = math.degrees(math.acos(min(1.0, float(up @ mean) / np.linalg.norm(mean))))
        assert departure <= 0.03, (seed, departure)
        # Never better than a horizontal accelerometer bias allows.
        sigma = np.sqrt(np.diag(result.attitude_cov_rad2)[:2])
        assert np.all(sigma >= 0.9 * floor), (seed, np.degrees(sigma))


def test_full_mode_heading_and_biases_within_their_sigmas() -> None:
    gyro_errors = []
    for seed in range(8):
        case = run_case(seed)
        result = case.result
        assert result.attitude_cov_rad2 is not None and result.gyro_bias_rad_s is not None
        assert result.gyro_bias_cov is not None and result.accel_bias_m_s2 is not None
        heading_error = abs(case.attitude_error_rad[2])
        assert heading_error <= 3.0 * math.sqrt(result.attitude_cov_rad2[2, 2]), seed
        gyro_error = result.gyro_bias_rad_s - case.sim.gyro_bias_rad_s[case.index]
        gyro_sigma = np.sqrt(np.diag(result.gyro_bias_cov))
        assert np.all(np.abs(gyro_error) <= 3.0 * gyro_sigma), (seed, gyro_error, gyro_sigma)
        gyro_errors.append(gyro_error)
        # The vertical accelerometer bias is observable at rest (gravity is known).
        C = quat_to_dcm(case.sim.truth.q_enu_flu[case.index])
        up_true = (C @ case.effective_accel_bias_m_s2)[2]
        up_estimated = (C @ result.accel_bias_m_s2)[2]
        assert abs(up_estimated - up_true) <= 1e-3 * 9.80665, seed
    # 60 s of zero-rate updates against ARW 3.5 deg/√h: σ ≈ 0.006-0.0075 deg/s per axis,
    # the Cramér-Rao limit for a constant in white noise; the RMS over seeds stays below 0.01.
    rms = np.degrees(np.sqrt(np.mean(np.square(gyro_errors), axis=0)))
    assert np.all(rms <= 0.01), rms


def test_attitude_nees_over_many_seeds_is_inside_its_95_percent_interval() -> None:
    runs = 100
    nees = []
    # The simulated magnetometer is calibrated exactly: its heading reference has no bias;
    # the filter is told its true noise (0.1 µT per sample over the site's horizontal field).
    config = {"mag_heading_bias_sigma_rad": 1e-6}
    for seed in range(runs):
        case = run_case(seed, rest_s=30.0, rate_hz=50.0, config=config, match_mag_noise=True)
        assert case.result.attitude_cov_rad2 is not None
        e = case.attitude_error_rad
        nees.append(float(e @ np.linalg.solve(case.result.attitude_cov_rad2, e)))
    low = stats.chi2.ppf(0.025, 3 * runs) / runs
    high = stats.chi2.ppf(0.975, 3 * runs) / runs
    assert low <= float(np.mean(nees)) <= high, (np.mean(nees), low, high)


def test_coarse_mode_gives_the_coarse_attitude_and_prior_biases() -> None:
    case = run_case(3, "coarse")
    result = case.result
    assert result.gyro_bias_rad_s is not None and result.gyro_bias_cov is not None
    np.testing.assert_array_equal(result.gyro_bias_rad_s, np.zeros(3))
    np.testing.assert_allclose(
        np.sqrt(np.diag(result.gyro_bias_cov)), NoiseModel.gx2().gyro_bias_sigma_rad_s
    )
    assert result.q_enu_flu is not None and result.coarse_q_enu_flu is not None
    np.testing.assert_array_equal(result.q_enu_flu, result.coarse_q_enu_flu)
    assert float(np.hypot(*case.attitude_error_rad[:2])) <= 1.2 * case.level_floor_rad + 3.5e-4


def _static(seconds: float, rate: float = 100.0, g: float = 9.80665) -> tuple[np.ndarray, ...]:
    n = int(seconds * rate)
    t = 1000.0 + np.arange(n) / rate
    rng = np.random.default_rng(4)
    gyro = rng.normal(0.0, 1e-3, (n, 3))
    accel = np.tile([0.0, 0.0, g], (n, 1)) + rng.normal(0.0, 0.01, (n, 3))
    mag = np.tile([20e-6, 0.0, -40e-6], (n, 1))
    return t, gyro, accel, mag


def test_motion_before_the_minimum_rest_fails_with_a_reason() -> None:
    t, gyro, accel, mag = _static(8.0)
    gyro[500:] += 1.0  # the unit starts turning after 5 s of rest
    aligner = Aligner(AlignerConfig(min_static_s=6.0, max_static_s=20.0, coarse_s=2.0))
    result = aligner.add(t, gyro, accel, mag) or aligner.finish()
    assert result.status == "failed"
    assert "motion detected" in result.reason and "at least 6 s needed" in result.reason
    assert result.q_enu_flu is None and result.gyro_bias_rad_s is None
    assert aligner.state is AlignmentState.FAILED


def test_missing_magnetometer_fails_when_heading_needs_it() -> None:
    t, gyro, accel, _ = _static(10.0)
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=8.0, coarse_s=2.0))
    result = aligner.add(t, gyro, accel, None) or aligner.finish()
    assert result.status == "failed" and result.bad_input
    assert "no magnetometer samples" in result.reason


@pytest.mark.parametrize("mode", ["coarse", "paper", "full"])
@pytest.mark.parametrize("yaw_deg", [0.0, -35.0])
def test_without_magnetometer_the_heading_is_a_frame(mode: str, yaw_deg: float) -> None:
    t, gyro, accel, _ = _static(10.0)
    cfg = AlignerConfig(
        mode=mode,
        min_static_s=5.0,
        max_static_s=8.0,
        coarse_s=2.0,
        use_mag=False,
        initial_yaw_rad=math.radians(yaw_deg),
    )
    aligner = Aligner(cfg)
    result = aligner.add(t, gyro, accel, None) or aligner.finish()
    assert result.aligned and result.heading_reference == "none"
    assert result.attitude_cov_rad2 is not None and result.gyro_bias_cov is not None
    doc = result.to_dict()
    attitude: Any = doc["attitude"]
    assert doc["heading_reference"] == "none" and attitude["heading_deg"] is None
    # The chosen yaw, held with no linearisation about an unknown one: its sigma is what
    # the window's gyro drift allows (the vertical gyro bias, which paper mode does not
    # estimate, over the window), not 180 deg.
    yaw_sd = math.sqrt(result.attitude_cov_rad2[2, 2])
    if mode == "paper":
        assert result.window_end_s is not None and result.window_start_s is not None
        duration = result.window_end_s - result.window_start_s
        drift = float(NoiseModel.gx2().gyro_bias_sigma_rad_s[2]) * duration
        assert attitude["yaw_deg"] == pytest.approx(yaw_deg, abs=math.degrees(3.0 * yaw_sd))
        assert yaw_sd < 1.1 * drift
    else:
        assert attitude["yaw_deg"] == pytest.approx(yaw_deg, abs=0.05)
        assert yaw_sd < math.radians(0.05)
    # The Earth rate was removed along a chosen north: the horizontal gyro bias is uncertain
    # by the horizontal Earth rate at least.
    assert result.q_enu_flu is not None
    up = quat_to_dcm(result.q_enu_flu)[2]
    horizontal = np.eye(3) - np.outer(up, up)
    w_n = earth.OMEGA_E * math.cos(cfg.lat_rad)
    sd = np.sqrt(np.linalg.eigvalsh(horizontal @ result.gyro_bias_cov @ horizontal)[1:])
    assert np.all(sd >= w_n)


def test_accelerometer_in_g_instead_of_m_s2_is_bad_input() -> None:
    t, gyro, accel, mag = _static(10.0)
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=8.0, coarse_s=2.0))
    result = aligner.add(t, gyro, accel / 9.80665, mag) or aligner.finish()
    assert result.status == "failed" and result.bad_input
    assert "not in m/s^2" in result.reason


def test_bad_samples_are_counted_and_never_used() -> None:
    t, gyro, accel, mag = _static(12.0)
    accel[100] = np.nan
    gyro[200] = np.inf
    accel[300] = [0.0, 0.0, 500.0]
    t[400] = t[399]  # duplicate stamp
    cfg = AlignerConfig(min_static_s=5.0, max_static_s=10.0, coarse_s=2.0, mode="paper")
    aligner = Aligner(cfg)
    result = aligner.add(t, gyro, accel, mag) or aligner.finish()
    counts = aligner.counts
    assert (counts.non_finite, counts.out_of_range, counts.non_monotonic) == (2, 1, 1)
    assert result.aligned
    assert result.q_enu_flu is not None and np.all(np.isfinite(result.q_enu_flu))


def test_a_gap_in_the_data_ends_the_window() -> None:
    t, gyro, accel, mag = _static(20.0)
    t[1200:] += 1.0  # one second without samples after 12 s
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=30.0, coarse_s=2.0))
    result = aligner.add(t, gyro, accel, mag) or aligner.finish()
    assert aligner.counts.gaps == 1
    assert result.aligned and "gap in the data" in result.reason
    assert result.window_end_s is not None and result.window_end_s < t[1200]


def test_result_does_not_depend_on_how_the_samples_are_chunked() -> None:
    sim = simulate(make_scenario("static-pendulum", duration_s=20.0, rest_s=15.0), seed=2)
    cfg = AlignerConfig(min_static_s=5.0, max_static_s=30.0, coarse_s=2.0, lat_rad=0.785398)

    def align(chunk: int) -> AlignmentResult:
        aligner = Aligner(cfg)
        for i in range(0, len(sim.stamps), chunk):
            part = slice(i, i + chunk)
            aligner.add(
                sim.stamps[part], sim.gyro_rad_s[part], sim.accel_m_s2[part], sim.mag_t[part]
            )
        return aligner.finish()

    whole, single = align(len(sim.stamps)), align(1)
    assert whole.aligned and single.aligned
    assert whole.window_end_s == single.window_end_s
    assert whole.rate_hz == single.rate_hz
    assert whole.q_enu_flu is not None and single.q_enu_flu is not None
    np.testing.assert_array_equal(whole.q_enu_flu, single.q_enu_flu)
    assert whole.gyro_bias_cov is not None and single.gyro_bias_cov is not None
    np.testing.assert_array_equal(whole.gyro_bias_cov, single.gyro_bias_cov)


def test_alignment_json_follows_the_design_schema() -> None:
    case = run_case(5, rest_s=20.0)
    doc = case.result.to_dict()
    assert set(doc) >= {
        "status",
        "reason",
        "mode",
        "static_window",
        "attitude",
        "coarse",
        "gyro_bias_rad_s",
        "gyro_bias_stddev_rad_s",
        "accel_bias_m_s2",
        "accel_bias_stddev_m_s2",
        "samples",
        "rate_hz",
    }
    attitude = doc["attitude"]
    assert isinstance(attitude, dict)
    assert attitude["heading_deg"] == pytest.approx((90.0 - attitude["yaw_deg"]) % 360.0)
    x, y, z, w = attitude["quaternion_xyzw"]
    assert case.result.q_enu_flu is not None
    np.testing.assert_allclose([w, x, y, z], case.result.q_enu_flu)
    assert doc["rate_hz"] == pytest.approx(100.0)


def test_leftover_samples_are_the_raw_readings_for_the_navigation() -> None:
    sim = simulate(make_scenario("static-pendulum", duration_s=16.0, rest_s=12.0), seed=3)
    calibration = Calibration(gyro_bias_rad_s=np.array([0.01, -0.02, 0.003]))
    cfg = AlignerConfig(min_static_s=5.0, max_static_s=30.0, coarse_s=2.0, lat_rad=0.785398)
    aligner = Aligner(cfg, calibration=calibration)
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned and result.window_end_s is not None
    t, gyro, accel, mag = aligner.leftover()
    first = int(np.searchsorted(sim.stamps, t[0]))
    assert t[0] > result.window_end_s
    np.testing.assert_array_equal(t, sim.stamps[first:])
    np.testing.assert_array_equal(gyro, sim.gyro_rad_s[first:])  # not bias-corrected twice
    np.testing.assert_array_equal(accel, sim.accel_m_s2[first:])
    np.testing.assert_array_equal(mag, sim.mag_t[first:])


def _feed(cfg: AlignerConfig, chunk: int, *arrays: np.ndarray) -> tuple[Aligner, AlignmentResult]:
    aligner = Aligner(cfg)
    t = arrays[0]
    for i in range(0, t.shape[0], chunk):
        aligner.add(*(a[i : i + chunk] for a in arrays))
    return aligner, aligner.finish()


def test_a_gap_fails_its_attempt_and_the_rest_after_it_aligns_whatever_the_chunking() -> None:
    t, gyro, accel, mag = _static(20.0)
    t[300:] += 1.0  # one second lost after 3 s of rest
    cfg = AlignerConfig(min_static_s=5.0, max_static_s=30.0, coarse_s=2.0)
    results = []
    for chunk in (t.shape[0], 100, 7):
        aligner, result = _feed(cfg, chunk, t, gyro, accel, mag)
        assert result.aligned and result.reason == "end of data"
        assert result.failed_attempts == aligner.failed_attempts == 1
        (failure,) = result.failures
        assert failure.reason.startswith(f"gap in the data at {t[300]:.3f} s after 2.")
        assert failure.window_end_s is not None and failure.window_end_s < t[300]
        # The new window starts at the gap: the 17 s of rest after it.
        assert result.window_start_s == t[300]
        assert aligner.counts.gaps == 1 and aligner.counts.in_window == result.samples
        results.append(result)
    for other in results[1:]:
        assert other.window_end_s == results[0].window_end_s
        assert other.q_enu_flu is not None and results[0].q_enu_flu is not None
        np.testing.assert_array_equal(other.q_enu_flu, results[0].q_enu_flu)
    doc = results[0].to_dict()
    assert doc["failed_attempts"] == 1
    assert doc["failures"] == [
        {
            "reason": results[0].failures[0].reason,
            "static_window": {
                "start": results[0].failures[0].window_start_s,
                "end": results[0].failures[0].window_end_s,
            },
            "samples": results[0].failures[0].samples,
        }
    ]


def test_rests_too_short_each_fail_once_and_the_end_says_the_last_reason_and_the_count() -> None:
    t, gyro, accel, mag = _static(20.0)
    for start in (300, 700, 1100):  # three rests of 3 s, each ended by a turn of 1 s
        gyro[start : start + 100] += 1.0
    gyro[1100:] += 1.0
    cfg = AlignerConfig(min_static_s=5.0, max_static_s=30.0, coarse_s=2.0)
    aligner, result = _feed(cfg, 100, t, gyro, accel, mag)
    assert result.status == "failed" and not result.bad_input
    assert result.failed_attempts == 3 and len(result.failures) == 3
    assert all("motion detected" in f.reason for f in result.failures)
    assert result.reason == f"{result.failures[-1].reason} (the last of 3 failed attempts)"
    assert result.window_end_s == result.failures[-1].window_end_s
    assert aligner.state is AlignmentState.FAILED


def test_no_rest_at_all_ends_at_the_end_of_the_data_without_an_attempt() -> None:
    t, gyro, accel, mag = _static(10.0)
    gyro += np.sin(np.arange(t.shape[0]) / 10.0)[:, None]  # never still
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=30.0, coarse_s=2.0))
    assert aligner.add(t, gyro, accel, mag) is None
    result = aligner.finish()
    assert result.reason == "no rest found in the data" and result.failed_attempts == 0


def test_a_failure_another_rest_cannot_mend_ends_the_alignment_at_once() -> None:
    t, gyro, accel, _ = _static(20.0)
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=8.0, coarse_s=2.0))
    result = aligner.add(t, gyro, accel, None)
    assert result is not None and result.bad_input and "no magnetometer" in result.reason
    assert aligner.state is AlignmentState.FAILED and result.failed_attempts == 1


@pytest.mark.parametrize("equal", [True, False])
def test_stamps_that_do_not_increase_are_said_first_when_the_alignment_fails(equal: bool) -> None:
    t, gyro, accel, mag = _static(10.0)
    # All equal, or frozen after the first second (a rest of 0.8 s before it).
    t[:] = 1000.0 if equal else t
    t[100:] = t[99]
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=8.0, coarse_s=2.0))
    result = aligner.add(t, gyro, accel, mag) or aligner.finish()
    assert result.status == "failed" and result.bad_input
    assert aligner.counts.non_monotonic == (999 if equal else 900)
    if equal:
        assert result.reason == (
            "999 of 1000 stamps do not increase (all equal 1000.000 s): such samples are "
            "dropped; no rest found in the data"
        )
    else:
        assert result.reason.startswith(
            "900 of 1000 stamps do not increase: such samples are dropped; end of data after 0."
        )


def test_duplicated_samples_still_align() -> None:
    t, gyro, accel, mag = _static(10.0)
    twice = [np.repeat(a, 2, axis=0) for a in (t, gyro, accel, mag)]
    aligner = Aligner(AlignerConfig(min_static_s=5.0, max_static_s=8.0, coarse_s=2.0))
    result = aligner.add(*twice) or aligner.finish()
    assert result.aligned and aligner.counts.non_monotonic == t.shape[0]
