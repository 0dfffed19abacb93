"""Tests of the Navigator: static alignment physics, honest covariances, feedback, inputs."""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import pytest

from inalign_core import earth
from inalign_core import error_model as em
from inalign_core import navigation as nav
from inalign_core import rotation as rot
from inalign_core.imu import NoiseModel
from inalign_core.simulate import exact_imu, make_scenario
from inalign_core.strapdown import NavState, integrate_rates
from inalign_core.types import FloatArray

BoolArray = npt.NDArray[np.bool_]

LAT = math.radians(45.0)
LON = math.radians(9.0)
H = 100.0
Q_TRUE = rot.euler_to_quat(0.02, -0.01, 0.7)


@dataclass
class Static:
    """Signals of a unit at rest: ideal plus biases and white noise."""

    stamps: FloatArray
    gyro: FloatArray
    accel: FloatArray
    mag: FloatArray
    gyro_bias: FloatArray
    accel_bias: FloatArray


def _field_enu(declination_rad: float, inclination_rad: float) -> FloatArray:
    ch = math.cos(inclination_rad)
    return 5e-5 * np.array(
        [ch * math.sin(declination_rad), ch * math.cos(declination_rad), -math.sin(inclination_rad)]
    )


def _static(
    rng: np.random.Generator | None,
    noise: NoiseModel,
    *,
    duration_s: float,
    rate_hz: float,
    gyro_bias: FloatArray | None = None,
    accel_bias: FloatArray | None = None,
    q_true: FloatArray = Q_TRUE,
    field_enu: FloatArray | None = None,
    mag_noise_t: float = 0.0,
) -> Static:
    n = round(duration_s * rate_hz) + 1
    stamps = 50.0 + np.arange(n) / rate_hz
    C = rot.quat_to_dcm(q_true)
    g = float(earth.gravity(LAT, H))
    bg = np.zeros(3) if gyro_bias is None else gyro_bias
    ba = np.zeros(3) if accel_bias is None else accel_bias
    gyro = np.tile(C.T @ earth.earth_rate_enu(LAT) + bg, (n, 1))
    accel = np.tile(C.T @ np.array([0.0, 0.0, g]) + ba, (n, 1))
    m_n = _field_enu(0.0, math.radians(60.0)) if field_enu is None else field_enu
    mag = np.tile(C.T @ m_n, (n, 1))
    if rng is not None:
        gyro += rng.normal(size=(n, 3)) * noise.gyro_white_std_rad_s(1.0 / rate_hz)
        accel += rng.normal(size=(n, 3)) * noise.accel_white_std_m_s2(1.0 / rate_hz)
        mag += rng.normal(0.0, mag_noise_t, (n, 3)) if mag_noise_t > 0.0 else 0.0
    return Static(stamps, gyro, accel, mag, bg, ba)


def _initial(
    noise: NoiseModel,
    *,
    phi0: FloatArray,
    att_sd: FloatArray,
    stamp: float = 50.0,
    q_true: FloatArray = Q_TRUE,
) -> nav.NavInitialState:
    """Initial state whose attitude carries the phi-angle error ``phi0``."""
    return nav.NavInitialState(
        stamp_s=stamp,
        q_enu_flu=rot.quat_multiply(rot.rotvec_to_quat(-phi0), q_true),
        lat_rad=LAT,
        lon_rad=LON,
        h_m=H,
        attitude_cov_rad2=att_sd**2,
        gyro_bias_cov=noise.gyro_bias_sigma_rad_s**2,
        accel_bias_cov=noise.accel_bias_sigma_m_s2**2,
    )


def _phi_error(q_true: FloatArray, q_computed: FloatArray) -> FloatArray:
    """Phi angle of a computed attitude: C_true = exp([phi x]) C_computed."""
    return rot.quat_to_rotvec(rot.quat_multiply(q_true, rot.quat_conjugate(q_computed)))


def _east_gyro_bias_sd(P: FloatArray, q: FloatArray) -> float:
    c_east = rot.quat_to_dcm(q)[0]  # the east row of C_enu_flu
    return math.sqrt(float(c_east @ P[em.GYRO_BIAS, em.GYRO_BIAS] @ c_east))


# --- static alignment physics -------------------------------------------------------------


def test_level_error_equals_horizontal_accel_bias_over_g() -> None:
    # PSINS static floor (ENU): phi_E = -bias_N / g, phi_N = bias_E / g. The filter gives
    # the bias the prior-weighted share (sigma_b / g)^2 / sigma_tilt^2 of the whole tilt
    # residual, initial tilt error included: a wide tilt prior makes that share negligible.
    noise = NoiseModel.gx2()
    ba = np.array([0.03, -0.05, 0.02])
    data = _static(None, noise, duration_s=60.0, rate_hz=100.0, accel_bias=ba)
    init = _initial(noise, phi0=np.radians([1.5, -1.0, 0.0]), att_sd=np.radians([20.0, 20.0, 5.0]))
    navigator = nav.Navigator(init, noise, nav.NavConfig(zaru_when_static=False))
    out = navigator.process(
        data.stamps, data.gyro, data.accel, None, np.ones(len(data.stamps), bool)
    )
    phi = _phi_error(Q_TRUE, out.q_enu_flu[-1])
    bias_n = rot.quat_to_dcm(Q_TRUE) @ ba
    g = float(earth.gravity(LAT, H))
    np.testing.assert_allclose(phi[:2], [-bias_n[1] / g, bias_n[0] / g], rtol=0.01)
    # The vertical bias is observed through the vertical velocity.
    sd_up = math.sqrt(navigator.covariance[14, 14])
    assert navigator.accel_bias_m_s2[2] == pytest.approx(ba[2], abs=3.0 * sd_up)
    assert sd_up < 0.1 * noise.accel_bias_sigma_m_s2[2]


def test_static_zupt_never_claims_roll_pitch_better_than_accel_bias_over_g() -> None:
    noise = NoiseModel.gx2()
    rng = np.random.default_rng(5)
    data = _static(
        rng, noise, duration_s=60.0, rate_hz=100.0, accel_bias=np.array([0.04, -0.02, 0.03])
    )
    init = _initial(noise, phi0=np.radians([1.0, -1.0, 3.0]), att_sd=np.radians([2.0, 2.0, 10.0]))
    navigator = nav.Navigator(init, noise, nav.NavConfig(zaru_when_static=False))
    out = navigator.process(
        data.stamps, data.gyro, data.accel, None, np.ones(len(data.stamps), bool)
    )
    g = float(earth.gravity(LAT, H))
    floor = noise.accel_bias_sigma_m_s2[0] / g
    roll_pitch_sd = np.sqrt(np.diag(out.pose_cov[-1])[3:5])
    # The posterior of a tilt with a 2 deg prior and a bias/g of 0.29 deg is 0.98 of the floor.
    assert np.all(roll_pitch_sd > 0.95 * floor)
    P = navigator.covariance
    accel_h_sd = np.sqrt(np.diag(P)[em.ACCEL_BIAS][:2])
    assert np.all(accel_h_sd > 0.95 * noise.accel_bias_sigma_m_s2[:2])
    # Nor heading from the ZUPTs (the GX2 gyro bias buries Earth rate).
    assert math.sqrt(out.pose_cov[-1][5, 5]) > 0.99 * math.radians(10.0)


def test_gyrocompassing_with_a_tactical_gyro_stops_at_the_east_bias_floor() -> None:
    # A static window cannot tell the east gyro bias from a heading error (phi_U =
    # -bias_E / (w_ie cos lat)): the filter must keep the east bias near its prior and the
    # heading uncertainty at or above that floor.
    noise = NoiseModel.tactical()
    rng = np.random.default_rng(11)
    data = _static(rng, noise, duration_s=120.0, rate_hz=50.0)
    init = _initial(noise, phi0=np.radians([0.05, 0.05, 2.0]), att_sd=np.radians([0.5, 0.5, 20.0]))
    navigator = nav.Navigator(init, noise, nav.NavConfig(filter_rate_hz=10.0))
    out = navigator.process(
        data.stamps, data.gyro, data.accel, None, np.ones(len(data.stamps), bool)
    )
    P = navigator.covariance
    prior_east = _east_gyro_bias_sd(
        np.diag(np.r_[np.zeros(9), noise.gyro_bias_sigma_rad_s**2, np.zeros(3)]), out.q_enu_flu[-1]
    )
    sd_east = _east_gyro_bias_sd(P, out.q_enu_flu[-1])
    assert sd_east > 0.9 * prior_east
    yaw_floor = prior_east / (earth.OMEGA_E * math.cos(LAT))
    yaw_sd = math.sqrt(out.pose_cov[-1][5, 5])
    assert yaw_sd > 0.9 * yaw_floor
    # ... and it does gyrocompass: the heading uncertainty fell from its 20 deg prior.
    assert yaw_sd < math.radians(15.0)


# A static alignment with ideal sensors from a 2 deg initial tilt, ZUPT and ZARU at 20 Hz;
# prints the tilt error left, deg. Run as a script so that the same source can run as plain
# Python (NUMBA_DISABLE_JIT=1), where one function of it can be replaced.
_LEVELING = """
import math, sys
import numpy as np
from inalign_core import earth, ekf, rotation as rot
from inalign_core.imu import NoiseModel
from inalign_core.navigation import NavConfig, NavInitialState, Navigator

if sys.argv[1] == "flipped":
    correct = ekf.rotate_by_phi
    ekf.rotate_by_phi = lambda w, x, y, z, px, py, pz: correct(w, x, y, z, -px, -py, -pz)
lat, rate, n = math.radians(45.0), 100.0, 801
q_true = rot.euler_to_quat(0.05, -0.03, 1.1)
C = rot.quat_to_dcm(q_true)
phi0 = np.radians([2.0, -1.5, 0.0])
noise = NoiseModel.gx2()
initial = NavInitialState(
    stamp_s=0.0,
    q_enu_flu=rot.quat_multiply(rot.rotvec_to_quat(-phi0), q_true),
    lat_rad=lat,
    lon_rad=0.0,
    h_m=0.0,
    attitude_cov_rad2=np.radians([3.0, 3.0, 5.0]) ** 2,
    gyro_bias_cov=noise.gyro_bias_sigma_rad_s**2,
    accel_bias_cov=noise.accel_bias_sigma_m_s2**2,
)
navigator = Navigator(initial, noise, NavConfig(filter_rate_hz=20.0, mag_heading=False))
gyro = np.tile(C.T @ earth.earth_rate_enu(lat), (n, 1))
accel = np.tile(C.T @ np.array([0.0, 0.0, float(earth.gravity(lat, 0.0))]), (n, 1))
out = navigator.process(np.arange(n) / rate, gyro, accel, None, np.ones(n, bool))
phi = rot.quat_to_rotvec(rot.quat_multiply(q_true, rot.quat_conjugate(out.q_enu_flu[-1])))
print(math.degrees(float(np.max(np.abs(phi[:2])))))
"""


def _leveling_error_deg(*args: str, env: dict[str, str] | None = None) -> float:
    done = subprocess.run(
        [sys.executable, "-c", _LEVELING, *args],
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    return float(done.stdout.strip().splitlines()[-1])


def test_static_alignment_levels_the_unit_compiled_and_as_plain_python() -> None:
    # After 8 s of ZUPT/ZARU the tilt error is the prior-weighted share of the (zero) bias
    # floor; the compiled kernels and the same source run as Python agree.
    compiled = _leveling_error_deg("as-is")
    plain = _leveling_error_deg("as-is", env={"NUMBA_DISABLE_JIT": "1"})
    assert compiled < 0.02
    assert plain == pytest.approx(compiled, rel=1e-9, abs=1e-12)


def test_flipped_attitude_feedback_sign_makes_the_alignment_fail() -> None:
    # The one place where the attitude feedback is applied (ekf.rotate_by_phi), its sign
    # flipped: the tilt error does not go.
    assert _leveling_error_deg("flipped", env={"NUMBA_DISABLE_JIT": "1"}) > 1.0


def test_magnetometer_heading_aligns_yaw_to_the_reference_and_leaves_the_tilt() -> None:
    noise = NoiseModel.gx2()
    rng = np.random.default_rng(2)
    decl, incl = math.radians(4.0), math.radians(62.0)
    data = _static(
        rng,
        noise,
        duration_s=30.0,
        rate_hz=100.0,
        field_enu=_field_enu(decl, incl),
        mag_noise_t=2e-7,
    )
    init = _initial(noise, phi0=np.radians([0.5, -0.5, 12.0]), att_sd=np.radians([2.0, 2.0, 20.0]))
    # The reference's error a random constant here (a Gauss-Markov one drifts, and its
    # increments, seen by the readings, say a little about its value).
    reference = math.radians(2.0)
    cfg = nav.NavConfig(
        declination_rad=decl,
        mag_sigma_rad=math.radians(2.0),
        mag_bias_sigma_rad=reference,
        mag_bias_tau_s=math.inf,
    )
    navigator = nav.Navigator(init, noise, cfg)
    static = np.ones(len(data.stamps), bool)
    out = navigator.process(data.stamps, data.gyro, data.accel, data.mag, static)
    yaw_err = _phi_error(Q_TRUE, out.q_enu_flu[-1])[2]
    yaw_sd = math.sqrt(out.pose_cov[-1][5, 5])
    assert abs(yaw_err) < 3.0 * yaw_sd
    assert navigator.accepted["mag_heading"] == pytest.approx(300, abs=2)
    # 300 readings alone would give 2 deg / sqrt(300) = 0.12 deg: the magnetic reference's
    # own error, which every reading shares, is the floor (less the little the Earth rate
    # tells of a 20 deg heading error through the tilt in 30 s).
    assert 0.99 * reference < yaw_sd < 1.05 * reference
    # The updates correct the heading only: the tilt is that of the same run without them.
    blind = nav.Navigator(init, noise, cfg)
    out_blind = blind.process(data.stamps, data.gyro, data.accel, None, static)
    tilt = _phi_error(Q_TRUE, out.q_enu_flu[-1])[:2]
    tilt_blind = _phi_error(Q_TRUE, out_blind.q_enu_flu[-1])[:2]
    # (The 12 deg the readings take out of the heading turn the tilt a little through
    # the Earth rate.)
    np.testing.assert_allclose(tilt, tilt_blind, atol=math.radians(0.01))
    # Without the declination the heading is off by it.
    wrong = nav.Navigator(init, noise, replace(cfg, declination_rad=0.0))
    out_wrong = wrong.process(data.stamps, data.gyro, data.accel, data.mag, static)
    assert _phi_error(Q_TRUE, out_wrong.q_enu_flu[-1])[2] == pytest.approx(-decl, abs=3.0 * yaw_sd)


# --- Monte Carlo consistency of the closed loop ------------------------------------------


def test_closed_loop_static_alignment_matches_a_200_run_monte_carlo() -> None:
    """ZUPT + ZARU alignment, GX2 noise, 200 runs of 60 s (10 Hz samples, 1 Hz filter) with
    random initial attitude errors, turn-on biases and white noise. Attitude and bias errors
    must match the reported standard deviations within 15 %; velocity and position errors
    may only be smaller (a ZUPT's noise is a modelling allowance that a simulated unit at
    exact rest lacks)."""
    noise = NoiseModel.gx2()
    rng = np.random.default_rng(77)
    runs, rate = 200, 10.0
    att_sd = np.radians([1.0, 1.0, 5.0])
    cfg = nav.NavConfig(filter_rate_hz=1.0, max_gap_s=0.5)
    errors = np.zeros((runs, em.N_BASE))
    variances = np.zeros((runs, em.N_BASE))
    for run in range(runs):
        bg = rng.normal(0.0, noise.gyro_bias_sigma_rad_s)
        ba = rng.normal(0.0, noise.accel_bias_sigma_m_s2)
        data = _static(rng, noise, duration_s=60.0, rate_hz=rate, gyro_bias=bg, accel_bias=ba)
        init = _initial(noise, phi0=rng.normal(0.0, att_sd), att_sd=att_sd)
        navigator = nav.Navigator(init, noise, cfg)
        out = navigator.process(
            data.stamps, data.gyro, data.accel, None, np.ones(len(data.stamps), bool)
        )
        errors[run] = np.r_[
            out.pos_enu_m[-1],
            out.vel_enu_m_s[-1],
            _phi_error(Q_TRUE, out.q_enu_flu[-1]),
            navigator.gyro_bias_rad_s - bg,
            navigator.accel_bias_m_s2 - ba,
            navigator.mag_bias_rad,  # no magnetometer: never observed
        ]
        variances[run] = np.diag(navigator.covariance)
    ratio = np.sqrt(np.mean(errors**2, axis=0) / np.mean(variances, axis=0))
    consistent = np.r_[em.ATT.start : em.ATT.stop, em.GYRO_BIAS.start : em.GYRO_BIAS.stop, 12, 13]

    np.testing.assert_allclose(ratio[consistent], 1.0, atol=0.15)
    assert np.all(ratio[:6] < 1.15)
    # The vertical accelerometer bias is observed through the ZUPT velocity: conservative.
    assert ratio[14] < 1.15


# --- outputs and inputs ------------------------------------------------------------------


def _moving_record() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    scenario = make_scenario("static-pendulum", duration_s=12.0, rest_s=4.0, rate_hz=100.0)
    t = np.arange(scenario.n_samples) / scenario.rate_hz
    truth = exact_imu(scenario, t)
    static = t < scenario.rest_s - 0.5
    return scenario.t0_s + t, truth.gyro_rad_s, truth.accel_m_s2, truth.mag_t, static


def _moving_navigator(stamp0: float, config: nav.NavConfig | None = None) -> nav.Navigator:
    scenario = make_scenario("static-pendulum", duration_s=12.0, rest_s=4.0, rate_hz=100.0)
    truth0 = exact_imu(scenario, np.array([0.0]))
    noise = NoiseModel.gx2()
    init = nav.NavInitialState(
        stamp_s=stamp0,
        q_enu_flu=truth0.q_enu_flu[0],
        lat_rad=float(truth0.lat_rad[0]),
        lon_rad=float(truth0.lon_rad[0]),
        h_m=float(truth0.h_m[0]),
        attitude_cov_rad2=np.radians([0.5, 0.5, 2.0]) ** 2,
        gyro_bias_cov=noise.gyro_bias_sigma_rad_s**2,
        accel_bias_cov=noise.accel_bias_sigma_m_s2**2,
    )
    return nav.Navigator(init, noise, config or nav.NavConfig(mag_heading=False))


def test_navigation_follows_an_exact_pendulum_swing() -> None:
    stamps, gyro, accel, mag, static = _moving_record()
    scenario = make_scenario("static-pendulum", duration_s=12.0, rest_s=4.0, rate_hz=100.0)
    truth = exact_imu(scenario, stamps - stamps[0])
    out = _moving_navigator(stamps[0]).process(stamps, gyro, accel, mag, static)
    att_err = np.degrees(np.linalg.norm(_phi_error(truth.q_enu_flu, out.q_enu_flu), axis=1))
    assert np.max(att_err) < 0.01
    assert np.max(np.linalg.norm(out.pos_enu_m - truth.pos_enu_m, axis=1)) < 0.01
    # Body velocity is the ENU velocity in FLU.
    v_b = rot.quat_rotate(rot.quat_conjugate(out.q_enu_flu), out.vel_enu_m_s)
    np.testing.assert_allclose(out.vel_body_m_s, v_b, atol=1e-12)
    # The body rate relative to ENU is the gyro minus Earth (and transport) rate.
    np.testing.assert_allclose(
        out.omega_body_rad_s,
        gyro - rot.quat_rotate(rot.quat_conjugate(out.q_enu_flu), earth.earth_rate_enu(LAT)),
        atol=1e-6,
    )


@pytest.mark.parametrize(
    "config",
    [
        nav.NavConfig(mag_heading=False),
        # Covariance at 10 Hz while moving, a rest inside the motion, heading updates.
        nav.NavConfig(moving_filter_rate_hz=10.0, mag_rate_hz=1.0),
    ],
    ids=["imu-rate", "moving-10hz"],
)
def test_batch_chunks_and_single_steps_give_identical_outputs(config: nav.NavConfig) -> None:
    stamps, gyro, accel, mag, static = _moving_record()
    static = static.copy()
    static[702:760] = True
    whole_navigator = _moving_navigator(stamps[0], config)
    whole = whole_navigator.process(stamps, gyro, accel, mag, static)
    chunked = _moving_navigator(stamps[0], config)
    parts = []
    edges = [0, 1, 7, 150, 151, 355, 600, 703, 833, len(stamps)]
    for a, b in itertools.pairwise(edges):
        parts.append(chunked.process(stamps[a:b], gyro[a:b], accel[a:b], mag[a:b], static[a:b]))
    stepper = _moving_navigator(stamps[0], config)
    steps, bias_after = [], []
    for k in range(800):
        steps.append(stepper.step(stamps[k], gyro[k], accel[k], mag[k], bool(static[k])))
        bias_after.append(stepper.accel_bias_m_s2)
    # One by one, a sample's accelerometer bias is the Navigator's after it (what the live
    # node publishes with it); in blocks, each sample still gets its own.
    stepped_bias = [s.accel_bias_m_s2[0] for s in steps if s is not None]
    np.testing.assert_array_equal(
        stepped_bias, [b for s, b in zip(steps, bias_after, strict=True) if s is not None]
    )
    assert np.ptp(whole.accel_bias_m_s2, axis=0).max() > 1e-6  # the filter moves it
    names = ("q_enu_flu", "pos_enu_m", "vel_enu_m_s", "vel_body_m_s", "omega_body_rad_s")
    for name in (*names, "pose_cov", "twist_cov", "accel_bias_m_s2"):
        joined = np.concatenate([getattr(p, name) for p in parts])
        np.testing.assert_array_equal(joined, getattr(whole, name))
        stepped = np.concatenate([getattr(s, name) for s in steps if s is not None])
        np.testing.assert_array_equal(stepped, getattr(whole, name)[:800])
    assert chunked.stats == whole_navigator.stats
    np.testing.assert_array_equal(chunked.covariance, whole_navigator.covariance)


def test_covariance_published_between_epochs_while_moving_follows_the_imu_rate_filter() -> None:
    stamps, gyro, accel, mag, static = _moving_record()
    moving = ~static
    reference = _moving_navigator(stamps[0]).process(stamps, gyro, accel, mag, static)
    at_10_hz = _moving_navigator(
        stamps[0], nav.NavConfig(mag_heading=False, moving_filter_rate_hz=10.0)
    ).process(stamps, gyro, accel, mag, static)
    for name, limit in (("pose_cov", 0.01), ("twist_cov", 0.06)):
        sd_ref = np.sqrt(np.diagonal(getattr(reference, name), axis1=1, axis2=2))[moving]
        sd = np.sqrt(np.diagonal(getattr(at_10_hz, name), axis1=1, axis2=2))[moving]
        # Every sample, not just the epochs: the epoch covariance is carried to each sample
        # (held, it would be up to 14 % low by the next epoch on this swing).
        assert np.max(np.abs(sd / sd_ref - 1.0)) < limit, name


def test_a_rest_starting_inside_a_moving_interval_gets_no_motion_in_its_zero_rate_update() -> None:
    # A level unit turning about the vertical at 0.5 rad/s stops at sample 195; the rest
    # flag (as from a detector, one sample late) comes at 196, in the middle of a 0.1 s
    # moving interval. The first zero-rate update must average rest samples only.
    noise = NoiseModel.gx2()
    rate_hz, n_turn, n = 100.0, 195, 400
    t = np.arange(n) / rate_hz
    yaw = 0.5 * np.minimum(t, t[n_turn])
    turning = np.arange(n) < n_turn
    w_ie = earth.earth_rate_enu(LAT)
    gyro = np.column_stack(
        [
            np.cos(yaw) * w_ie[0] + np.sin(yaw) * w_ie[1],
            -np.sin(yaw) * w_ie[0] + np.cos(yaw) * w_ie[1],
            np.full(n, w_ie[2]) + 0.5 * turning,
        ]
    )
    accel = np.tile([0.0, 0.0, float(earth.gravity(LAT, H))], (n, 1))
    static = np.arange(n) > n_turn
    init = _initial(
        noise,
        phi0=np.zeros(3),
        att_sd=np.radians([0.5, 0.5, 2.0]),
        stamp=0.0,
        q_true=np.array([1.0, 0.0, 0.0, 0.0]),
    )
    navigator = nav.Navigator(
        init, noise, nav.NavConfig(moving_filter_rate_hz=10.0, mag_heading=False)
    )
    navigator.process(t, gyro, accel, None, static)
    assert navigator.rejected == {}
    assert navigator.accepted["zaru"] == n - n_turn - 1
    np.testing.assert_allclose(navigator.gyro_bias_rad_s, 0.0, atol=1e-6)


def test_one_long_covariance_step_while_moving_matches_steps_at_the_imu_rate() -> None:
    stamps, gyro, accel, mag, static = _moving_record()
    moving = ~static
    full = _moving_navigator(stamps[0]).process(stamps, gyro, accel, mag, static)
    nav_coarse = _moving_navigator(
        stamps[0], nav.NavConfig(mag_heading=False, moving_filter_rate_hz=2.0)
    )
    coarse = nav_coarse.process(stamps, gyro, accel, mag, static)
    # Static samples still run at 100 Hz; the 8.5 s of motion take 17 steps instead of 850.
    assert nav_coarse.stats.filter_steps - np.count_nonzero(static) < 20
    last = int(np.flatnonzero(moving)[-1])
    sd_full = np.sqrt(np.diag(full.pose_cov[last]))
    sd_coarse = np.sqrt(np.diag(coarse.pose_cov[last]))
    np.testing.assert_allclose(sd_coarse, sd_full, rtol=0.02)


def test_output_covariances_are_symmetric_positive_definite() -> None:
    stamps, gyro, accel, mag, static = _moving_record()
    out = _moving_navigator(stamps[0]).process(stamps, gyro, accel, mag, static)
    for cov in (out.pose_cov[::50], out.twist_cov[::50]):
        np.testing.assert_array_equal(cov, np.swapaxes(cov, 1, 2))
        assert np.all(np.linalg.eigvalsh(cov) > 0.0)
    # The angular-velocity variance includes the white noise of one sample (ARW^2 / dt).
    white = NoiseModel.gx2().gyro_arw_rad_sqrt_s ** 2 * 100.0
    assert np.all(np.diagonal(out.twist_cov, axis1=1, axis2=2)[:, 3:6] > white)


def test_bad_samples_are_dropped_and_counted() -> None:
    noise = NoiseModel.gx2()
    data = _static(None, noise, duration_s=2.0, rate_hz=100.0)
    t = data.stamps.copy()
    gyro = data.gyro.copy()
    t = np.r_[t[:1] - 1.0, t]  # before the initial state
    gyro = np.r_[gyro[:1], gyro]
    accel = np.r_[data.accel[:1], data.accel]
    gyro[10] = np.nan
    t[20] = t[19]  # duplicate
    t[30] = t[28]  # backwards
    t[100:] += 0.5  # a gap
    init = _initial(
        noise, phi0=np.zeros(3), att_sd=np.radians([1.0, 1.0, 5.0]), stamp=float(data.stamps[0])
    )
    navigator = nav.Navigator(
        init, noise, nav.NavConfig(zupt_when_static=False, zaru_when_static=False)
    )
    out = navigator.process(t, gyro, accel)
    stats = navigator.stats
    assert (stats.before_start, stats.non_finite, stats.non_monotonic, stats.gaps) == (1, 1, 2, 1)
    assert len(out) == len(t) - 4 == stats.samples
    assert np.all(np.diff(out.stamp_s) > 0.0)
    # The covariance grew over the gap although nothing was integrated across it.
    k = int(np.searchsorted(out.stamp_s, t[100]))
    assert out.pose_cov[k][5, 5] > out.pose_cov[k - 1][5, 5]


def test_scale_factor_states_keep_the_covariance_positive_definite() -> None:
    noise = NoiseModel.gx2()
    rng = np.random.default_rng(4)
    data = _static(rng, noise, duration_s=20.0, rate_hz=100.0)
    init = _initial(noise, phi0=np.radians([0.5, 0.5, 2.0]), att_sd=np.radians([1.0, 1.0, 5.0]))
    navigator = nav.Navigator(init, noise, nav.NavConfig(scale_factors=True))
    assert navigator.n_states == em.N_WITH_SCALE
    navigator.process(data.stamps, data.gyro, data.accel, None, np.ones(len(data.stamps), bool))
    P = navigator.covariance
    np.linalg.cholesky(P)
    # At rest the gyro scale factors see only Earth rate: they stay at their prior.
    np.testing.assert_allclose(np.sqrt(np.diag(P)[em.GYRO_SCALE]), 0.01, rtol=1e-3)


def test_invalid_inputs_raise_navigation_error() -> None:
    noise = NoiseModel.gx2()
    init = _initial(noise, phi0=np.zeros(3), att_sd=np.radians([1.0, 1.0, 5.0]))
    with pytest.raises(nav.NavigationError, match="filter_rate_hz"):
        nav.NavConfig(filter_rate_hz=0.0)
    navigator = nav.Navigator(init, noise)
    with pytest.raises(nav.NavigationError, match="gyro_rad_s"):
        navigator.process(np.zeros(3), np.zeros((2, 3)), np.zeros((3, 3)))
    bad = nav.NavInitialState(
        stamp_s=0.0,
        q_enu_flu=Q_TRUE,
        lat_rad=LAT,
        lon_rad=LON,
        h_m=H,
        attitude_cov_rad2=np.array([1.0, -1.0, 1.0]),
        gyro_bias_cov=np.ones(3),
        accel_bias_cov=np.ones(3),
    )
    with pytest.raises(nav.NavigationError, match="positive definite"):
        nav.Navigator(bad, noise)


def test_readings_are_integrated_with_the_bias_and_scale_estimates_removed() -> None:
    # Unaided (no rest), the Navigator's attitude and velocity are the strapdown's over the
    # readings corrected by its estimates: (raw - bias) / (1 + scale).
    rng = np.random.default_rng(8)
    n, rate = 400, 100.0
    t = 10.0 + np.arange(n) / rate
    gyro = rng.normal(0.0, 0.3, (n, 3))
    accel = rng.normal(0.0, 0.5, (n, 3)) + np.array([0.0, 0.0, 9.8])
    bg, ba = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.01, 0.03])
    sg, sa = np.array([1e-3, 0.0, -2e-3]), np.array([0.0, 5e-4, 1e-3])
    q0 = rot.euler_to_quat(0.3, 0.1, -1.0)
    initial = nav.NavInitialState(
        stamp_s=t[0],
        q_enu_flu=q0,
        lat_rad=0.4,
        lon_rad=0.0,
        h_m=0.0,
        attitude_cov_rad2=np.full(3, 1e-4),
        gyro_bias_cov=np.full(3, 1e-6),
        accel_bias_cov=np.full(3, 1e-4),
        gyro_bias_rad_s=bg,
        accel_bias_m_s2=ba,
        gyro_scale=sg,
        accel_scale=sa,
    )
    navigator = nav.Navigator(initial, NoiseModel.gx2(), nav.NavConfig(scale_factors=True))
    out = navigator.process(t, gyro, accel)
    reference = integrate_rates(
        NavState(q0, np.zeros(3), 0.4, 0.0, 0.0), t, (gyro - bg) / (1 + sg), (accel - ba) / (1 + sa)
    )
    np.testing.assert_allclose(out.q_enu_flu, reference.q_enu_flu, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.vel_enu_m_s, reference.v_enu, rtol=0, atol=1e-11)
    np.testing.assert_allclose(out.pos_enu_m, reference.enu_m, rtol=0, atol=1e-10)
    assert navigator.accepted == {} and navigator.stats.filter_steps > 300
