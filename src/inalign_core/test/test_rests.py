"""Navigation after the alignment at every later rest: found, aided, recovered, never faked."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest

from inalign_core import earth
from inalign_core import navigation as nav
from inalign_core.alignment import Aligner, AlignerConfig, AlignmentResult
from inalign_core.imu import NoiseModel
from inalign_core.navigation import NavOutput
from inalign_core.pipeline import NavigationSession, NavSessionConfig
from inalign_core.rotation import euler_to_quat, quat_multiply, quat_to_euler
from inalign_core.simulate import Simulation, make_scenario, simulate
from inalign_core.types import FloatArray


@dataclass
class Run:
    """A simulated record aligned and navigated as the strapdown node does it."""

    sim: Simulation
    result: AlignmentResult
    session: NavigationSession
    out: NavOutput

    def truth_index(self, stamps: FloatArray) -> np.ndarray:
        return np.searchsorted(self.sim.stamps, stamps)

    def horizontal_error_m(self) -> FloatArray:
        """|position error| (E, N) at each output, in the frame the alignment chose: without
        a magnetometer odom starts at the chosen yaw, and the truth is turned into it."""
        k0 = int(np.searchsorted(self.sim.stamps, self.out.stamp_s[0])) - 1
        truth = self.sim.truth.pos_enu_m[self.truth_index(self.out.stamp_s)]
        truth = truth - self.sim.truth.pos_enu_m[k0]
        if self.result.heading_reference == "none":
            assert self.result.q_enu_flu is not None
            turn = (
                quat_to_euler(self.result.q_enu_flu)[2]
                - quat_to_euler(self.sim.truth.q_enu_flu[k0])[2]
            )
            c, s = math.cos(turn), math.sin(turn)
            truth = truth @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return np.asarray(np.hypot(*(self.out.pos_enu_m - truth)[:, :2].T))

    def distance_m(self) -> FloatArray:
        """Horizontal distance travelled since the navigation's start, at each output."""
        pos = self.sim.truth.pos_enu_m[:, :2]
        step = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
        along = step[self.truth_index(self.out.stamp_s)]
        return np.asarray(along - along[0])


UNTOLD_DECLINATION_DEG = 2.0
"""The true declination of the simulated field; the filters are told 0."""


@functools.cache
def navigate(scenario: str, use_mag: bool, seed: int, duration_s: float, mode: str = "full") -> Run:
    """A record as a user meets it: the calibration the magnetometer calibration reported
    (residual hard and soft iron), a declination the filter is not told, and (stop-turn-go)
    an indoor field disturbance."""
    sc = make_scenario(scenario, duration_s=duration_s, declination_deg=UNTOLD_DECLINATION_DEG)
    sim = simulate(sc, imu="gx2", seed=seed)
    noise = NoiseModel.gx2()
    calibration = sim.sensor_errors.reported_calibration()
    site = {"lat_rad": math.radians(sc.lat_deg), "h_m": sc.height_m, "use_mag": use_mag}
    aligner = Aligner(AlignerConfig(mode=mode, **site), noise, calibration)  # type: ignore[arg-type]
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned, result
    session = NavigationSession(
        result,
        noise,
        calibration,
        NavSessionConfig(mode=mode, **site),  # type: ignore[arg-type]
    )
    t, w, f, m = aligner.leftover()
    out = session.process(t, w, f, m if use_mag else None)
    return Run(sim, result, session, out)


def _rest_ends(run: Run) -> list[int]:
    """Output index at the end of each rest of 2 s or more after the navigation's start."""
    start = float(run.sim.stamps[0])
    ends = [
        start + b
        for a, b in run.sim.scenario.rest_windows_s()
        if start + a > run.out.stamp_s[0] and b - a >= 2.0
    ]
    return [int(np.searchsorted(run.out.stamp_s, end)) - 1 for end in ends]


@pytest.mark.parametrize("use_mag", [True, False])
def test_every_rest_of_ten_minutes_of_stop_turn_go_brings_the_speed_back(use_mag: bool) -> None:
    # Ten minutes of drives of 2-4 m, each followed by a 5 s stop, a quarter turn to the
    # left and another stop: 48 rests after the 120 s alignment.
    run = navigate("stop-turn-go", use_mag, seed=3, duration_s=600.0)
    ends = _rest_ends(run)
    assert len(ends) == 48
    speed = np.linalg.norm(run.out.vel_enu_m_s[ends], axis=1)
    assert speed.max() <= 0.05, speed
    # After 8 moves (24 m): a few per cent of the way, not the tens of per cent that came
    # from taking a drive the detector missed for a rest.
    error = run.horizontal_error_m()[ends]
    distance = run.distance_m()[ends]
    assert distance[15] == pytest.approx(24.0, rel=0.01)
    assert error[15] <= 0.05 * distance[15]
    # The last round like the first: the error does not grow with the rests behind it.
    assert error[-1] <= 0.05 * distance[-1]
    assert run.session.navigator.stats.rest_refused > 0  # the drives' false rests were caught


@pytest.mark.parametrize("mode", ["coarse", "paper"])
@pytest.mark.parametrize("use_mag", [True, False])
def test_full_mode_beats_navigation_without_aiding(mode: str, use_mag: bool) -> None:
    # Paper and coarse modes do not aid after the alignment: the simplest baseline. Over
    # the first 8 moves full mode must do far better, and without aiding the speed at the
    # rests grows.
    full = navigate("stop-turn-go", use_mag, seed=3, duration_s=600.0)
    free = navigate("stop-turn-go", use_mag, seed=3, duration_s=280.0, mode=mode)
    ends = _rest_ends(free)
    assert len(ends) == 16
    free_speed = np.linalg.norm(free.out.vel_enu_m_s[ends], axis=1)
    assert free_speed[-1] > free_speed[0] > 0.05
    full_error = full.horizontal_error_m()[_rest_ends(full)[15]]
    assert 10.0 * full_error < free.horizontal_error_m()[ends[15]]
    assert not free.session.navigator.accepted  # no aiding at all


@pytest.mark.parametrize("mode", ["coarse", "paper", "full"])
@pytest.mark.parametrize("use_mag", [True, False])
def test_the_heading_of_a_real_magnetometer_is_within_its_sigma(mode: str, use_mag: bool) -> None:
    # The declination the filter is not told, the residual iron and the indoor disturbance
    # are in the magnetic reference's own error: the heading sigma covers them. Without
    # the magnetometer the heading is the chosen one.
    run = navigate("stop-turn-go", use_mag, seed=3, duration_s=280.0, mode=mode)
    result = run.result
    assert result.q_enu_flu is not None and result.attitude_cov_rad2 is not None
    assert result.window_end_s is not None
    k = int(np.searchsorted(run.sim.stamps, result.window_end_s))
    yaw = quat_to_euler(result.q_enu_flu)[2]
    sigma = math.sqrt(result.attitude_cov_rad2[2, 2])
    if use_mag:
        assert result.heading_reference == "magnetic"
        error = math.remainder(yaw - quat_to_euler(run.sim.truth.q_enu_flu[k])[2], math.tau)
        assert abs(error) <= 3.0 * sigma
        assert sigma >= math.radians(1.0)  # the 2 deg reference error is not averaged away
    else:
        assert result.heading_reference == "none"
        # The frame (initial_yaw_deg, default 0), moved only by the gyro drift over the
        # window in paper mode (which does not estimate the vertical gyro bias).
        assert abs(yaw) <= 3.0 * sigma + 1e-6


def _at_rest(stamp: float, velocity: FloatArray, velocity_var: float) -> nav.Navigator:
    noise = NoiseModel.gx2()
    initial = nav.NavInitialState(
        stamp_s=stamp,
        q_enu_flu=euler_to_quat(0.01, -0.02, 0.4),
        lat_rad=math.radians(45.0),
        lon_rad=0.0,
        h_m=0.0,
        vel_enu_m_s=velocity,
        velocity_cov=velocity_var,
        attitude_cov_rad2=np.radians([0.3, 0.3, 2.0]) ** 2,
        gyro_bias_cov=1e-8,
        accel_bias_cov=noise.accel_bias_sigma_m_s2**2,
        level_from_accel=True,  # as after an alignment
    )
    config = nav.NavConfig(rest_check=True, mag_heading=False)
    return nav.Navigator(initial, noise, config)


def _readings(
    q: FloatArray, n: int, accel_enu: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Ideal readings of a unit at attitude q (at 45 deg north), optionally accelerating
    (``accel_enu`` of shape (3,) or (n, 3), m/s²)."""
    from inalign_core.rotation import quat_to_dcm

    C = quat_to_dcm(q)
    lat = math.radians(45.0)
    f_n = np.zeros((n, 3)) + np.array([0.0, 0.0, float(earth.gravity(lat, 0.0))])
    f_n = f_n + (accel_enu if accel_enu is not None else 0.0)
    gyro = np.tile(C.T @ earth.earth_rate_enu(lat), (n, 1))
    return gyro, f_n @ C


def test_a_rest_the_gate_refuses_is_recovered_and_counted() -> None:
    # A velocity off by 0.5 m/s with a covariance that claims 1 mm/s: every ZUPT of the rest
    # fails its gate. After rest_recovery_s the velocity covariance is reset and the rest is
    # aided: the speed is back to nothing within its 2 s.
    navigator = _at_rest(0.0, np.array([0.4, -0.3, 0.0]), 1e-6)
    n = 201
    t = np.arange(n) * 0.01
    gyro, accel = _readings(navigator.q_enu_flu, n)
    out = navigator.process(t, gyro, accel, None, np.ones(n, bool))
    speed = np.linalg.norm(out.vel_enu_m_s, axis=1)
    assert speed[50] > 0.4  # refused, not aided
    assert navigator.stats.recoveries == 1
    assert navigator.rejected["zupt"] >= 90
    assert speed[-1] < 0.01


def test_a_drive_the_detector_misses_is_not_taken_for_rest() -> None:
    # 3 m east in 6 s, the smooth profile of the simulator's drives (peak 0.6 m/s^2), then
    # 2 s still, with the flags saying rest throughout: |f| changes by 2 mg at most, which
    # a static detector's window can miss. The specific force says otherwise, and its
    # residual changes as no tilt error does: no recovery takes the drive for a rest. (Its
    # first and last half second, below 0.2 m/s^2, pass the test of a single epoch: they
    # are aided, which costs a few per cent of the way and some horizontal bias.)
    navigator = _at_rest(0.0, np.zeros(3), 1e-4)
    t = np.arange(801) * 0.01
    u = np.clip(t / 6.0, 0.0, 1.0)
    accel = np.zeros((t.size, 3))
    accel[:, 0] = 3.0 / 36.0 * 420.0 * u**2 * (1.0 - u) ** 2 * (1.0 - 2.0 * u)  # 3 m * S''
    gyro, f = _readings(navigator.q_enu_flu, t.size, accel)
    out = navigator.process(t, gyro, f, None, np.ones(t.size, bool))
    assert navigator.stats.recoveries == 0
    assert navigator.stats.rest_refused >= 400  # of the drive's 600 epochs
    speed = np.linalg.norm(out.vel_enu_m_s, axis=1)
    true_speed = 3.0 / 6.0 * 140.0 * u**3 * (1.0 - u) ** 3
    middle = (t > 1.0) & (t < 4.0)
    assert np.all(speed[middle] >= 0.7 * true_speed[middle])  # followed, never zeroed
    assert out.pos_enu_m[-1, 0] == pytest.approx(3.0, rel=0.05)
    assert speed[-1] < 0.01 and navigator.accepted["zupt"] > 0


def test_a_steady_tilt_the_gate_refuses_is_recovered_and_counted() -> None:
    # The attitude 3 deg off in roll with a covariance that claims 0.3 deg: the specific
    # force fails its test at every epoch of the rest, by a residual that does not change.
    # After rest_tilt_recovery_s (2 s) the tilt and velocity covariances are reset and the
    # rest is aided.
    navigator = _at_rest(0.0, np.zeros(3), 1e-4)
    truth = quat_multiply(euler_to_quat(math.radians(3.0), 0.0, 0.0), navigator.q_enu_flu)
    t = np.arange(401) * 0.01
    gyro, f = _readings(truth, t.size)
    out = navigator.process(t, gyro, f, None, np.ones(t.size, bool))
    speed = np.linalg.norm(out.vel_enu_m_s, axis=1)
    assert speed[150] > 0.5  # refused, not aided: the tilt's g sin(3 deg) for 1.5 s
    assert navigator.stats.recoveries == 1
    assert navigator.stats.rest_refused >= 190
    assert speed[-1] < 0.01


@pytest.mark.parametrize("gap_s", [36.0, 3.0 * 3600.0])
def test_a_rest_after_a_gap_cannot_shrink_where_the_unit_is(gap_s: float) -> None:
    # A strapdown node started 36 s after the result, or a recording whose stamps jump 3 h:
    # whatever happened meanwhile moved the unit by an amount no rest can tell. At rest
    # again, the aiding brings back the velocity and the level, not the position.
    sc = make_scenario("static", duration_s=40.0)
    sim = simulate(sc, imu="gx2", seed=1)
    noise = NoiseModel.gx2()
    site = {"lat_rad": math.radians(sc.lat_deg), "h_m": sc.height_m}
    aligner = Aligner(AlignerConfig(max_static_s=30.0, **site), noise)  # type: ignore[arg-type]
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned and result.window_end_s is not None
    session = NavigationSession(result, noise, config=NavSessionConfig(**site))  # type: ignore[arg-type]
    k = int(np.searchsorted(sim.stamps, result.window_end_s)) + 1
    t = sim.stamps[k : k + 300] + gap_s
    out = session.process(t, sim.gyro_rad_s[k : k + 300], sim.accel_m_s2[k : k + 300])
    assert session.navigator.stats.gaps == 1
    horizontal = np.sqrt(out.pose_cov[:, 0, 0] + out.pose_cov[:, 1, 1])
    assert horizontal[0] > 10.0
    assert np.all(horizontal[1:] >= 0.999 * horizontal[0])
    floor = float(noise.accel_bias_sigma_m_s2[0]) / 9.80665
    assert np.all(np.sqrt(out.pose_cov[-1, [3, 4], [3, 4]]) >= 0.9 * floor)
    assert np.linalg.norm(out.vel_enu_m_s[-1]) < 0.01
