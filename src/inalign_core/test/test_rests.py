"""Navigation after the alignment at every later rest: found, aided, recovered, never faked."""

from __future__ import annotations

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
from inalign_core.rotation import euler_to_quat, quat_to_euler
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


def navigate(scenario: str, use_mag: bool, seed: int, duration_s: float) -> Run:
    sc = make_scenario(scenario, duration_s=duration_s)
    sim = simulate(sc, imu="gx2", seed=seed)
    noise = NoiseModel.gx2()
    calibration = sim.sensor_errors.calibration()
    site = {"lat_rad": math.radians(sc.lat_deg), "h_m": sc.height_m, "use_mag": use_mag}
    aligner = Aligner(AlignerConfig(**site), noise, calibration)  # type: ignore[arg-type]
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned, result
    session = NavigationSession(
        result,
        noise,
        calibration,
        NavSessionConfig(**site),  # type: ignore[arg-type]
    )
    t, w, f, m = aligner.leftover()
    out = session.process(t, w, f, m if use_mag else None)
    return Run(sim, result, session, out)


@pytest.mark.parametrize("use_mag", [True, False])
def test_every_rest_after_motion_brings_the_speed_back(use_mag: bool) -> None:
    run = navigate("stop-and-go", use_mag, seed=3, duration_s=120.0)
    start = float(run.sim.stamps[0])
    speed = np.linalg.norm(run.out.vel_enu_m_s, axis=1)
    rests = [
        (start + a, start + b)
        for a, b in run.sim.scenario.rest_windows_s()
        if start + a > run.out.stamp_s[0] and b - a >= 2.0
    ]
    assert len(rests) >= 9
    at_end = []
    for _, end in rests:
        k = int(np.searchsorted(run.out.stamp_s, end)) - 1
        at_end.append(float(speed[k]))
    assert max(at_end) <= 0.05, at_end
    # Eight moves of 2 m: the horizontal error is a few per cent of the way, not its
    # double (each rest used to turn the next move into a tilt).
    k8 = int(np.searchsorted(run.out.stamp_s, rests[7][1])) - 1
    distance = run.distance_m()[k8]
    assert distance == pytest.approx(16.0, rel=0.01)
    assert run.horizontal_error_m()[k8] <= 0.05 * distance
    assert run.session.navigator.stats.rest_refused > 0  # the drives' false rests were caught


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


def _readings(q: FloatArray, n: int, accel_enu: FloatArray | None = None) -> tuple[FloatArray, ...]:
    """Ideal readings of a unit at attitude q (at 45 deg north), optionally accelerating."""
    from inalign_core.rotation import quat_to_dcm

    C = quat_to_dcm(q)
    lat = math.radians(45.0)
    f_n = np.array([0.0, 0.0, float(earth.gravity(lat, 0.0))])
    f_n = f_n + (accel_enu if accel_enu is not None else 0.0)
    gyro = np.tile(C.T @ earth.earth_rate_enu(lat), (n, 1))
    return gyro, np.tile(C.T @ f_n, (n, 1))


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


def test_a_slow_acceleration_the_detector_misses_is_not_taken_for_rest() -> None:
    # 0.2 m/s^2 east: |f| changes by 0.2 mg, which no static detector can see; the flags
    # say rest. The specific force does not: no zero-velocity update, the velocity follows
    # the acceleration (until a recovery would take the rest as lasting).
    navigator = _at_rest(0.0, np.zeros(3), 1e-4)
    n = 80
    t = np.arange(n) * 0.01
    accel_enu = np.array([0.2, 0.0, 0.0])
    gyro, accel = _readings(navigator.q_enu_flu, n, accel_enu)
    out = navigator.process(t, gyro, accel, None, np.ones(n, bool))
    assert navigator.stats.rest_refused >= 70
    assert "zupt" not in navigator.accepted
    np.testing.assert_allclose(out.vel_enu_m_s[-1], accel_enu * t[-1], atol=2e-3)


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
