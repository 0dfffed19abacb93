"""Tests of the simulator: exact kinematics, the scenarios' physics, the sensor error model."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import special

from inalign_core import earth
from inalign_core.coarse import coarse_alignment
from inalign_core.imu import Calibration
from inalign_core.rotation import (
    quat_conjugate,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
)
from inalign_core.simulate import (
    SCENARIOS,
    SENSOR_MODELS,
    Scenario,
    SensorErrorModel,
    SensorErrors,
    SimulationError,
    exact_imu,
    iter_simulation,
    make_scenario,
    simulate,
)
from inalign_core.types import FloatArray

DEG = math.pi / 180.0
MOVING = [
    *("pendulum", "static-pendulum", "turns", "stop-and-go", "stop-turn-go", "tumble"),
    "six-position",
]
WITH_REST = [
    *("static", "static-pendulum", "turns", "stop-and-go", "stop-turn-go", "tumble"),
    "six-position",
]


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=np.float64)


def _fibonacci_sphere(n: int) -> FloatArray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _rest_mask(sim_stamps: FloatArray, window: tuple[float, float]) -> FloatArray:
    return np.asarray((sim_stamps >= window[0]) & (sim_stamps <= window[1]))


# --- exact signals ---------------------------------------------------------------------------


def test_at_rest_specific_force_is_normal_gravity_and_rate_is_earth_rate() -> None:
    sc = make_scenario("static", duration_s=10.0, lat_deg=-33.9, height_m=1500.0, yaw_deg=-120.0)
    sim = simulate(sc, ideal=True)
    lat = sc.lat_deg * DEG
    g = float(earth.gravity(lat, sc.height_m))
    q_b_n = quat_conjugate(sim.truth.q_enu_flu)
    np.testing.assert_allclose(np.linalg.norm(sim.accel_m_s2, axis=1), g, rtol=1e-13)
    # Specific force points up (reaction to gravity), Earth rate is [0, Ω cos φ, Ω sin φ].
    np.testing.assert_allclose(sim.accel_m_s2, quat_rotate(q_b_n, [0.0, 0.0, g]), atol=1e-12)
    expected_rate = quat_rotate(
        q_b_n, [0.0, earth.OMEGA_E * math.cos(lat), earth.OMEGA_E * math.sin(lat)]
    )
    np.testing.assert_allclose(sim.gyro_rad_s, expected_rate, rtol=0.0, atol=1e-18)
    np.testing.assert_allclose(np.linalg.norm(sim.gyro_rad_s, axis=1), earth.OMEGA_E, rtol=1e-14)


@pytest.mark.parametrize("name", MOVING)
def test_ideal_signals_equal_local_frame_equations_on_differentiated_truth(name: str) -> None:
    # Independent route: differentiate the reported truth (q_enu_flu, v_enu in the local
    # frame) numerically and apply the local-level-frame equations (Groves §5.4):
    # ω_ib^b = C_b^n (ω_ie^n + ω_en^n) + ω_nb^b, f^b = C_b^n (v̇^n + (2ω_ie^n + ω_en^n) × v^n - g^n).
    sc = make_scenario(name, lat_deg=60.0)
    t = np.linspace(0.3, sc.duration_s - 0.3, 400)
    h = 1e-3
    stencil = [exact_imu(sc, t + j * h) for j in (-2, -1, 0, 1, 2)]

    def derivative(values: list[FloatArray]) -> FloatArray:
        return (values[0] - 8.0 * values[1] + 8.0 * values[3] - values[4]) / (12.0 * h)

    c = stencil[2]
    q_dot = derivative([s.q_enu_flu for s in stencil])
    rate_nb_b = 2.0 * quat_multiply(quat_conjugate(c.q_enu_flu), q_dot)[:, 1:]
    v_dot = derivative([s.vel_enu_m_s for s in stencil])
    w_ie = earth.earth_rate_enu(c.lat_rad)
    w_en = earth.transport_rate_enu(c.lat_rad, c.h_m, c.vel_enu_m_s)
    q_b_n = quat_conjugate(c.q_enu_flu)
    gyro = quat_rotate(q_b_n, w_ie + w_en) + rate_nb_b
    f_n = v_dot + np.cross(2.0 * w_ie + w_en, c.vel_enu_m_s) - earth.gravity_enu(c.lat_rad, c.h_m)
    accel = quat_rotate(q_b_n, f_n)
    np.testing.assert_allclose(c.gyro_rad_s, gyro, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(c.accel_m_s2, accel, rtol=0.0, atol=1e-8)
    # The velocity is the time derivative of the geodetic position.
    rm, rn = earth.radii(c.lat_rad)
    vel_geo = np.stack(
        [
            derivative([s.lon_rad for s in stencil]) * (rn + c.h_m) * np.cos(c.lat_rad),
            derivative([s.lat_rad for s in stencil]) * (rm + c.h_m),
            derivative([s.h_m for s in stencil]),
        ],
        axis=-1,
    )
    np.testing.assert_allclose(c.vel_enu_m_s, vel_geo, rtol=0.0, atol=2e-5)
    # The motion is not trivial (rotation or acceleration).
    assert np.abs(rate_nb_b).max() + np.abs(v_dot).max() > 0.1


@pytest.mark.parametrize("name", WITH_REST)
def test_rest_windows_are_exactly_at_rest_and_end_when_motion_starts(name: str) -> None:
    sc = SCENARIOS[name]()
    sim = simulate(sc, ideal=True)
    assert sim.rest_windows, "a scenario with rest must report its rest windows"
    for window in sim.rest_windows:
        k = _rest_mask(sim.stamps, window)
        assert k.sum() >= 2
        assert np.all(sim.truth.vel_enu_m_s[k] == 0.0)
        assert np.all(sim.truth.pos_enu_m[k] == sim.truth.pos_enu_m[k][0])
        assert np.all(sim.truth.q_enu_flu[k] == sim.truth.q_enu_flu[k][0])
        q_b_n = quat_conjugate(sim.truth.q_enu_flu[k])
        np.testing.assert_allclose(
            sim.gyro_rad_s[k],
            quat_rotate(q_b_n, earth.earth_rate_enu(sim.truth.lat_rad[k])),
            atol=1e-18,
        )
        g = earth.gravity(sim.truth.lat_rad[k], sim.truth.h_m[k])
        np.testing.assert_allclose(np.linalg.norm(sim.accel_m_s2[k], axis=1), g, rtol=1e-13)
        # Half a second after the window ends, the unit moves (the window is maximal).
        after = window[1] + 0.5
        if after < sim.stamps[-1]:
            j = int(np.searchsorted(sim.stamps, after))
            moving = np.linalg.norm(sim.truth.vel_enu_m_s[j]) + np.linalg.norm(
                sim.gyro_rad_s[j] - sim.gyro_rad_s[k][-1]
            )
            assert moving > 1e-4


def test_static_pendulum_rests_for_rest_s_then_swings() -> None:
    sc = make_scenario("static-pendulum", rest_s=30.0, duration_s=60.0)
    sim = simulate(sc, ideal=True)
    assert sim.rest_windows == [(sc.t0_s, sc.t0_s + 30.0)]
    roll = quat_to_euler(sim.truth.q_enu_flu)[:, 0]
    before = sim.stamps <= sc.t0_s + 30.0
    assert np.all(roll[before] == roll[0])
    swing = sim.stamps > sc.t0_s + 30.0 + sc.ramp_s
    np.testing.assert_allclose(np.abs(roll[swing]).max(), sc.amplitude_deg * DEG, rtol=1e-4)


# --- pendulum physics ------------------------------------------------------------------------


def test_pendulum_feels_no_specific_force_along_the_swing_tangent() -> None:
    # For a free simple pendulum the arm's tension is the only non-gravitational force: the
    # specific force is along the arm (body z), never along the tangent (body y).
    sc = make_scenario("pendulum", duration_s=20.0, amplitude_deg=30.0, lat_deg=52.0)
    sim = simulate(sc, ideal=True)
    free = sim.stamps > sc.t0_s + sc.ramp_s
    g = float(earth.gravity(sc.lat_deg * DEG, sc.height_m))
    assert np.abs(sim.accel_m_s2[free, 1]).max() < 1e-6 * g
    # Meanwhile the swing is large and the tension varies (so body y would see it if the
    # axes were wrong).
    assert np.abs(quat_to_euler(sim.truth.q_enu_flu)[free, 0]).max() > 29.0 * DEG
    assert np.ptp(sim.accel_m_s2[free, 2]) > 0.2 * g


def _zero_crossing_period(stamps: FloatArray, x: FloatArray) -> float:
    idx = np.nonzero((x[:-1] < 0.0) & (x[1:] >= 0.0))[0]
    crossings = stamps[idx] - x[idx] * (stamps[idx + 1] - stamps[idx]) / (x[idx + 1] - x[idx])
    return float(np.mean(np.diff(crossings)))


def test_pendulum_period_follows_arm_length() -> None:
    arm = 0.8
    g = float(earth.gravity(45.0 * DEG, 100.0))
    t_small = 2.0 * math.pi * math.sqrt(arm / g)
    for amplitude_deg in (1.0, 25.0):
        sc = make_scenario("pendulum", arm_length_m=arm, amplitude_deg=amplitude_deg)
        sim = simulate(sc, ideal=True)
        free = sim.stamps > sc.t0_s + sc.ramp_s
        roll = quat_to_euler(sim.truth.q_enu_flu)[free, 0]
        period = _zero_crossing_period(sim.stamps[free], roll)
        a = amplitude_deg * DEG
        # Large-amplitude period 4 K(sin²(A/2)) / ω0 and its series 1 + A²/16 + 11 A⁴/3072.
        exact = 4.0 * float(special.ellipk(math.sin(a / 2.0) ** 2)) * math.sqrt(arm / g)
        np.testing.assert_allclose(period, exact, rtol=1e-6)
        np.testing.assert_allclose(period, t_small * (1 + a**2 / 16 + 11 * a**4 / 3072), rtol=1e-5)
        assert sc.swing_period_s == pytest.approx(exact, rel=1e-12)
    # At 1° the small-angle formula 2π sqrt(L/g) holds to 2e-5.
    small = make_scenario("pendulum", arm_length_m=arm, amplitude_deg=1.0)
    assert small.swing_period_s == pytest.approx(t_small, rel=3e-5)


def test_pendulum_swings_in_roll_about_body_x() -> None:
    sc = make_scenario("pendulum", duration_s=10.0, yaw_deg=70.0)
    sim = simulate(sc, ideal=True)
    free = sim.stamps > sc.t0_s + sc.ramp_s
    rpy = quat_to_euler(sim.truth.q_enu_flu)[free]
    assert np.abs(rpy[:, 0]).max() > 0.99 * sc.amplitude_deg * DEG
    assert np.abs(rpy[:, 1]).max() < 1.5 * sc.pitch_amplitude_deg * DEG
    # The sensor moves across the swing axis (east-north direction at yaw + 90°), not along.
    pos = sim.truth.pos_enu_m[free]
    along = np.array([math.cos(70.0 * DEG), math.sin(70.0 * DEG), 0.0])
    assert np.abs(pos @ along).max() < 1e-9
    assert np.abs(pos[:, :2]).max() > 0.1


# --- other scenarios -------------------------------------------------------------------------


def test_six_position_rests_with_each_axis_up_and_down() -> None:
    sim = simulate("six-position", ideal=True)
    assert len(sim.rest_windows) == 6
    ups = []
    for window in sim.rest_windows:
        assert window[1] - window[0] >= 10.0
        k = _rest_mask(sim.stamps, window)
        ups.append(_unit(sim.accel_m_s2[k].mean(axis=0)))
    ups_arr = np.array(ups)
    # Each hold has one body axis along the vertical, and the six holds cover ±x, ±y, ±z.
    np.testing.assert_allclose(np.abs(ups_arr).max(axis=1), 1.0, atol=1e-12)
    found = {(int(np.argmax(np.abs(u))), int(np.sign(u[np.argmax(np.abs(u))]))) for u in ups_arr}
    assert found == {(axis, sign) for axis in range(3) for sign in (-1, 1)}


def test_tumble_sweeps_gravity_and_field_over_the_whole_sphere() -> None:
    sim = simulate("tumble", ideal=True)
    directions = _fibonacci_sphere(300)
    for v in (sim.accel_m_s2, sim.mag_t):
        closest = (directions @ _unit(v).T).max(axis=1)
        assert np.degrees(np.arccos(closest.min())) < 30.0
    assert np.degrees(np.linalg.norm(sim.gyro_rad_s, axis=1)).max() < 40.0  # slow


def test_turns_drive_a_closed_square_with_quarter_turns() -> None:
    sc = make_scenario("turns", rest_s=5.0, duration_s=5.0 + 4 * (4.0 + 4.0) + 0.01)
    sim = simulate(sc, ideal=True)
    np.testing.assert_allclose(sim.truth.pos_enu_m[-1], 0.0, atol=1e-9)
    yaw = np.unwrap(quat_to_euler(sim.truth.q_enu_flu)[:, 2])
    np.testing.assert_allclose(yaw[-1] - yaw[0], 4 * 90.0 * DEG, atol=1e-9)
    # Side of the square is the drive length; the drive goes along the body x axis.
    k = int(np.argmax(np.linalg.norm(sim.truth.vel_enu_m_s, axis=1)))
    forward = quat_rotate(sim.truth.q_enu_flu[k], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(_unit(sim.truth.vel_enu_m_s[k]), forward, atol=1e-6)
    assert np.linalg.norm(sim.truth.pos_enu_m, axis=1).max() == pytest.approx(
        2.0 * math.sqrt(2.0), rel=1e-6
    )


def test_stop_and_go_stops_are_one_drive_length_apart() -> None:
    sim = simulate("stop-and-go", ideal=True)
    assert len(sim.rest_windows) >= 3
    stops = np.array([sim.truth.pos_enu_m[_rest_mask(sim.stamps, w)][0] for w in sim.rest_windows])
    np.testing.assert_allclose(np.linalg.norm(np.diff(stops, axis=0), axis=1), 2.0, rtol=1e-9)


def test_stop_turn_go_drives_the_pattern_stops_and_turns_left() -> None:
    sc = SCENARIOS["stop-turn-go"]()
    sim = simulate(sc, ideal=True)
    windows = sim.rest_windows
    # The initial rest, then two stops per cycle: 24 cycles in the default 10 minutes.
    assert windows[0] == (sc.t0_s, sc.t0_s + sc.rest_s)
    assert len(windows) == 1 + 2 * 24
    lengths = np.diff(np.array(windows[1:-1]), axis=1)[:, 0]
    np.testing.assert_allclose(lengths, sc.stop_s, rtol=0.0, atol=1e-9)
    assert windows[-1][1] == sim.stamps[-1]  # it ends at rest
    first = [int(np.searchsorted(sim.stamps, w[0])) for w in windows]
    pos = sim.truth.pos_enu_m[first]
    yaw = np.unwrap(quat_to_euler(sim.truth.q_enu_flu)[:, 2])[first]
    # Between consecutive rests the unit either drove forward (no turn) or turned left in
    # place, by turns: drives of 2, 3, 4, 3, 4, 3, 2, 3 m and quarter turns.
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    turn = np.diff(yaw)
    drives = np.resize([2.0, 3.0, 4.0, 3.0, 4.0, 3.0, 2.0, 3.0], 24)
    np.testing.assert_allclose(step[0::2], drives, rtol=1e-12)
    np.testing.assert_allclose(step[1::2], 0.0, atol=1e-12)
    # A drive does not turn the unit: its yaw in the local frame changes only by the
    # meridian convergence, -Δλ sin φ (a few 1e-7 rad over metres).
    lon, lat = sim.truth.lon_rad[first], sim.truth.lat_rad[first]
    convergence = -np.diff(lon)[0::2] * np.sin(lat[:-1:2])
    np.testing.assert_allclose(turn[0::2], convergence, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(turn[1::2], 90.0 * DEG, rtol=0.0, atol=1e-12)
    # Each drive goes along the heading it had at its start (positions are in the start's
    # tangent frame, yaw in the local frame: they differ by the convergence, < 1e-6 rad).
    heading = np.stack([np.cos(yaw[0:-1:2]), np.sin(yaw[0:-1:2])], axis=-1)
    np.testing.assert_allclose(_unit(np.diff(pos, axis=0)[0::2, :2]), heading, atol=1e-5)
    # Eight legs close the path: halfway, 2 m behind the start (2 - 4 m along the first
    # heading, 3 - 3 m across it); back at the start every 8 cycles, and at the end, having
    # turned 24 quarter turns.
    np.testing.assert_allclose(pos[8, :2], -2.0 * heading[0], atol=1e-5)
    np.testing.assert_allclose(pos[[16, 32, 48]], 0.0, atol=1e-9)
    np.testing.assert_allclose(sim.truth.pos_enu_m[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(yaw[-1] - yaw[0], 24 * 90.0 * DEG, atol=1e-9)


def test_stop_turn_go_is_cut_at_its_duration_with_exact_rests() -> None:
    sc = make_scenario("stop-turn-go", rest_s=10.0, duration_s=52.0, turn_deg=-45.0)
    sim = simulate(sc, ideal=True)
    assert sim.stamps.shape == (5200,)
    # 10 s rest, drive 2 m (4 s), stop 5, turn (4 s), stop 5, drive 3 m (6 s), stop 5, turn,
    # stop 5, drive 4 m (8 s, cut at 52 s after 4 s of it).
    starts = [w[0] - sc.t0_s for w in sim.rest_windows]
    np.testing.assert_allclose(starts, [0.0, 14.0, 23.0, 34.0, 43.0], atol=1e-9)
    yaw = np.unwrap(quat_to_euler(sim.truth.q_enu_flu)[:, 2])
    # Two right turns (and the meridian convergence of the 6 m from the start, < 1e-6 rad).
    np.testing.assert_allclose(yaw[-1] - yaw[0], -90.0 * DEG, rtol=0.0, atol=1e-5)
    assert np.linalg.norm(sim.truth.vel_enu_m_s[-1]) > 0.5  # cut in the middle of a drive


def test_magnetometer_reads_the_dipole_field_in_body_axes() -> None:
    # Level, x pointing north (yaw 90°), declination 10° east: body y points west.
    sc = make_scenario(
        "static",
        duration_s=1.0,
        roll_deg=0.0,
        pitch_deg=0.0,
        yaw_deg=90.0,
        declination_deg=10.0,
        lat_deg=45.0,
    )
    sim = simulate(sc, ideal=True)
    inc = math.atan(2.0)  # tan I = 2 tan 45°
    f = 50e-6
    expected = f * np.array(
        [math.cos(inc) * math.cos(10 * DEG), -math.cos(inc) * math.sin(10 * DEG), -math.sin(inc)]
    )
    np.testing.assert_allclose(sim.mag_t, np.broadcast_to(expected, sim.mag_t.shape), atol=1e-18)


def test_metadata_declination_is_the_true_one_a_filter_told_zero_errs_by_it() -> None:
    sc = make_scenario("static", duration_s=1.0, yaw_deg=20.0, declination_deg=7.5)
    sim = simulate(sc, ideal=True)
    field = json.loads(json.dumps(sim.metadata()))["magnetic_field"]
    assert field["true_declination_deg"] == 7.5
    np.testing.assert_array_equal(field["earth_enu_t"], sc.field_enu_t)
    f, m = sim.accel_m_s2.mean(axis=0), sim.mag_t.mean(axis=0)
    true_yaw = float(quat_to_euler(sim.truth.q_enu_flu[0])[2])
    told = coarse_alignment(f, m, declination_rad=math.radians(field["true_declination_deg"]))
    told_zero = coarse_alignment(f, m, declination_rad=0.0)
    assert float(told.yaw_rad) == pytest.approx(true_yaw, abs=1e-12)
    # Magnetic north taken for true north: the ENU yaw is too large by the east declination.
    assert float(told_zero.yaw_rad) - true_yaw == pytest.approx(7.5 * DEG, abs=1e-12)


# --- local field disturbance -----------------------------------------------------------------


def _disturbed(name: str = "static", **fields: float) -> Scenario:
    return make_scenario(name, mag_disturbance_sigma_t=1e-6, mag_disturbance_tau_s=5.0, **fields)


def test_field_disturbance_has_its_sigma_and_correlation_time() -> None:
    sigma, tau = 1e-6, 5.0
    sc = _disturbed(duration_s=4000.0, rate_hz=10.0)
    d = simulate(sc, ideal=True, seed=1).truth.mag_disturbance_enu_t
    np.testing.assert_allclose(d.std(axis=0), sigma, rtol=0.1)
    np.testing.assert_allclose(np.abs(d.mean(axis=0)), 0.0, atol=0.15 * sigma)
    lag = int(tau * sc.rate_hz)
    x = d - d.mean(axis=0)
    rho = (x[:-lag] * x[lag:]).mean(axis=0) / (x * x).mean(axis=0)
    np.testing.assert_allclose(rho, math.exp(-1.0), atol=0.1)
    # Over ten correlation times it has forgotten where it was.
    far = 10 * lag
    rho_far = (x[:-far] * x[far:]).mean(axis=0) / (x * x).mean(axis=0)
    np.testing.assert_allclose(rho_far, 0.0, atol=0.1)


def test_truth_field_is_the_earth_field_plus_the_disturbance_in_enu() -> None:
    sc = _disturbed("stop-turn-go", duration_s=200.0, rest_s=20.0)
    sim = simulate(sc, _noise_free(SensorErrorModel.gx2()), seed=3)
    q_b_n = quat_conjugate(sim.truth.q_enu_flu)
    d = sim.truth.mag_disturbance_enu_t
    np.testing.assert_allclose(
        sim.truth.mag_t, quat_rotate(q_b_n, sc.field_enu_t + d), rtol=0.0, atol=1e-18
    )
    # exact_imu knows the Earth field only; the exact calibration recovers the field at the
    # sensor, disturbance included.
    earth_only = exact_imu(sc, np.arange(sc.n_samples) / sc.rate_hz)
    np.testing.assert_array_equal(earth_only.mag_disturbance_enu_t, 0.0)
    np.testing.assert_allclose(
        sim.truth.mag_t - earth_only.mag_t, quat_rotate(q_b_n, d), rtol=0.0, atol=1e-18
    )
    calibrated = sim.sensor_errors.calibration().apply_mag(sim.mag_t)
    np.testing.assert_allclose(calibrated, sim.truth.mag_t, rtol=0.0, atol=1e-18)
    # It moves during the run, rests included (it is the place's field changing).
    rest = _rest_mask(sim.stamps, sim.rest_windows[0])
    assert np.ptp(d[rest], axis=0).min() > 0.1e-6


def test_field_disturbance_is_the_same_for_any_chunking() -> None:
    sc = _disturbed("stop-turn-go", duration_s=25.0, rest_s=5.0, rate_hz=50.0)
    whole = simulate(sc, "gx2", seed=11)
    for size in (1, 37, 777):
        chunks = list(iter_simulation(sc, "gx2", seed=11, chunk_samples=size))
        for name in ("mag_t", "gyro_rad_s"):
            np.testing.assert_array_equal(
                np.concatenate([getattr(ch, name) for ch in chunks]), getattr(whole, name)
            )
        for name in ("mag_t", "mag_disturbance_enu_t"):
            np.testing.assert_array_equal(
                np.concatenate([getattr(ch.truth, name) for ch in chunks]),
                getattr(whole.truth, name),
            )
    assert np.ptp(whole.truth.mag_disturbance_enu_t, axis=0).min() > 0.0


def test_field_disturbance_draws_from_its_own_stream() -> None:
    # The same seed with and without a disturbance: the same unit, the same noise; only the
    # field differs, by the disturbance seen through the soft iron.
    model = dataclasses.replace(SensorErrorModel.gx2(), mag_quantization_t=0.0)
    clean = make_scenario("static-pendulum", duration_s=30.0, rest_s=10.0)
    a = simulate(clean, model, seed=21)
    b = simulate(dataclasses.replace(clean, mag_disturbance_sigma_t=0.3e-6), model, seed=21)
    assert a.errors == b.errors
    for name in ("gyro_rad_s", "accel_m_s2", "gyro_bias_rad_s", "accel_bias_m_s2"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    d_body = quat_rotate(quat_conjugate(b.truth.q_enu_flu), b.truth.mag_disturbance_enu_t)
    np.testing.assert_allclose(
        b.mag_t - a.mag_t, d_body @ b.sensor_errors.mag_soft_iron.T, rtol=0.0, atol=1e-19
    )
    assert np.abs(d_body).max() > 0.1e-6
    np.testing.assert_array_equal(a.truth.mag_disturbance_enu_t, 0.0)


def test_stop_turn_go_is_indoors_other_scenarios_have_no_disturbance() -> None:
    sim = simulate("stop-turn-go", "gx2", seed=0)
    d = sim.truth.mag_disturbance_enu_t
    # σ 0.3 µT over 60 s: ten minutes hold only about ten correlation times, so the
    # spread of one run is σ only roughly.
    assert 0.1e-6 < float(np.sqrt(np.mean(d**2))) < 0.6e-6
    meta = sim.metadata()["magnetic_field"]
    assert (meta["disturbance_sigma_t"], meta["disturbance_tau_s"]) == (0.3e-6, 60.0)
    for name in ("static", "tumble", "six-position", "stop-and-go"):
        assert SCENARIOS[name]().mag_disturbance_sigma_t == 0.0


# --- sensor errors ---------------------------------------------------------------------------


def test_ideal_has_no_errors_at_all() -> None:
    sc = make_scenario("pendulum", duration_s=5.0)
    for sim in (simulate(sc, "gx2", seed=3, ideal=True), simulate(sc, "ideal", seed=3)):
        assert np.array_equal(sim.gyro_rad_s, sim.truth.gyro_rad_s)
        assert np.array_equal(sim.accel_m_s2, sim.truth.accel_m_s2)
        assert np.array_equal(sim.mag_t, sim.truth.mag_t)
        assert np.all(sim.gyro_bias_rad_s == 0.0)
        assert np.all(sim.accel_bias_m_s2 == 0.0)
        e = sim.errors
        assert e["gyro"]["bias_rad_s"] == [0.0, 0.0, 0.0]
        assert e["accel"]["error_matrix"] == np.eye(3).tolist()
        assert e["mag"]["hard_iron_t"] == [0.0, 0.0, 0.0]


def test_same_seed_reproduces_and_other_seed_differs() -> None:
    sc = make_scenario("static-pendulum", rest_s=5.0, duration_s=10.0)
    a, b, c = simulate(sc, seed=7), simulate(sc, seed=7), simulate(sc, seed=8)
    for name in ("gyro_rad_s", "accel_m_s2", "mag_t", "gyro_bias_rad_s"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
        assert not np.array_equal(getattr(a, name), getattr(c, name))
    assert a.errors == b.errors != c.errors


def test_chunked_generation_equals_whole_record() -> None:
    sc = make_scenario("turns", duration_s=40.0, rest_s=5.0)
    whole = simulate(sc, "gx2", seed=11)
    chunks = list(iter_simulation(sc, "gx2", seed=11, chunk_samples=777))
    assert len(chunks) == math.ceil(sc.n_samples / 777)
    for name in (
        "stamps",
        "gyro_rad_s",
        "accel_m_s2",
        "mag_t",
        "gyro_bias_rad_s",
        "accel_bias_m_s2",
    ):
        np.testing.assert_array_equal(
            np.concatenate([getattr(ch, name) for ch in chunks]), getattr(whole, name)
        )
    np.testing.assert_array_equal(
        np.concatenate([ch.truth.q_enu_flu for ch in chunks]), whole.truth.q_enu_flu
    )


def test_stamps_start_at_t0_and_are_spaced_by_the_sample_period() -> None:
    sc = make_scenario("static", duration_s=3.0, rate_hz=50.0, t0_s=1234.5)
    sim = simulate(sc)
    assert sim.stamps.shape == (150,)
    assert sim.stamps[0] == 1234.5
    np.testing.assert_allclose(np.diff(sim.stamps), 0.02, rtol=1e-9)


@pytest.mark.parametrize(
    ("preset", "gyro_deg_s", "accel_mg"),
    [("gx2", (0.1, 0.3), (2.5, 7.5)), ("tactical", (0.5 / 3600, 1.5 / 3600), (0.05, 0.15))],
)
def test_turn_on_biases_lie_in_the_preset_ranges(
    preset: str, gyro_deg_s: tuple[float, float], accel_mg: tuple[float, float]
) -> None:
    sc = make_scenario("static", duration_s=0.1)
    gyro, accel = [], []
    for seed in range(40):
        e = simulate(sc, preset, seed=seed).sensor_errors
        gyro.append(np.abs(e.gyro_bias_rad_s) / DEG)
        accel.append(np.abs(e.accel_bias_m_s2) / 9.80665e-3)
    g, a = np.array(gyro), np.array(accel)
    assert g.min() >= gyro_deg_s[0] * (1 - 1e-12) and g.max() <= gyro_deg_s[1] * (1 + 1e-12)
    assert a.min() >= accel_mg[0] * (1 - 1e-12) and a.max() <= accel_mg[1] * (1 + 1e-12)
    # The range is used, not a single value, and both signs occur.
    assert np.ptp(g) > 0.5 * (gyro_deg_s[1] - gyro_deg_s[0])


def test_gx2_gyro_bias_is_fifty_to_a_hundred_times_earth_rate() -> None:
    e = SensorErrorModel.gx2()
    rms = math.sqrt(
        sum(x**3 for x in (e.gyro_bias_range_rad_s[1], -e.gyro_bias_range_rad_s[0]))
        / (3 * (e.gyro_bias_range_rad_s[1] - e.gyro_bias_range_rad_s[0]))
    )
    assert 40.0 < rms / earth.OMEGA_E < 100.0


def test_measurements_carry_the_reported_errors_with_the_stated_signs() -> None:
    # raw = M true + bias(t) + white noise: removing the reported bias path and M leaves
    # zero-mean noise whose spread is ARW sqrt(rate) (VRW for the accelerometer).
    sc = make_scenario("static", duration_s=60.0)
    sim = simulate(sc, "gx2", seed=5)
    e = sim.sensor_errors
    for raw, true, matrix, bias, density in (
        (
            sim.gyro_rad_s,
            sim.truth.gyro_rad_s,
            e.gyro_matrix,
            sim.gyro_bias_rad_s,
            e.gyro_arw_rad_sqrt_s,
        ),
        (
            sim.accel_m_s2,
            sim.truth.accel_m_s2,
            e.accel_matrix,
            sim.accel_bias_m_s2,
            e.accel_vrw_m_s_sqrt_s,
        ),
    ):
        noise = raw - true @ matrix.T - bias
        sigma = density * math.sqrt(sc.rate_hz)
        n = noise.shape[0]
        assert np.all(np.abs(noise.mean(axis=0)) < 5.0 * sigma / math.sqrt(n))
        np.testing.assert_allclose(noise.std(axis=0), sigma, rtol=0.05)
        # The bias dominates the mean of the raw-minus-true difference (sign check).
        np.testing.assert_allclose(
            (raw - true).mean(axis=0),
            bias.mean(axis=0) + (true @ (matrix - np.eye(3)).T).mean(0),
            atol=5.0 * sigma / math.sqrt(n),
        )
    # The reported turn-on bias is the constant part of the bias path.
    gm = sim.gyro_bias_rad_s - e.gyro_bias_rad_s
    np.testing.assert_allclose(gm[0], e.gyro_gm_initial_rad_s, rtol=1e-12)


def _noise_free(model: SensorErrorModel) -> SensorErrorModel:
    """The model without magnetometer noise and quantisation (exact comparisons)."""
    return dataclasses.replace(model, mag_noise_t=0.0, mag_quantization_t=0.0)


def test_reported_calibration_leaves_the_drawn_residual_hard_and_soft_iron() -> None:
    # Independent route: the simulator's raw readings through the reported calibration
    # must give R true + r, with R and r the drawn residuals, in every orientation.
    sc = make_scenario("tumble", duration_s=40.0, rate_hz=50.0)
    sim = simulate(sc, _noise_free(SensorErrorModel.gx2()), seed=2)
    e = sim.sensor_errors
    reported, exact = e.reported_calibration(), e.calibration()
    corrected = reported.apply_mag(sim.mag_t)
    expected = sim.truth.mag_t @ e.mag_residual_soft_iron.T + e.mag_residual_hard_iron_t
    np.testing.assert_allclose(corrected, expected, rtol=0.0, atol=1e-18)
    # The residuals are there (0.3 µT, 0.5 % σ), and the exact calibration has none.
    assert 0.05e-6 < np.abs(corrected - sim.truth.mag_t).max() < 3e-6
    np.testing.assert_allclose(exact.apply_mag(sim.mag_t), sim.truth.mag_t, atol=1e-18)
    # Gyro and accelerometer: no residual, the exact sections.
    for name in ("gyro_bias_rad_s", "gyro_matrix", "accel_bias_m_s2", "accel_matrix"):
        np.testing.assert_array_equal(getattr(reported, name), getattr(exact, name))


def test_reported_calibration_with_hard_iron_residual_only_is_off_by_that_offset() -> None:
    model = dataclasses.replace(_noise_free(SensorErrorModel.gx2()), mag_residual_soft_iron_sigma=0)
    sim = simulate(make_scenario("tumble", duration_s=20.0, rate_hz=50.0), model, seed=9)
    r = sim.sensor_errors.mag_residual_hard_iron_t
    offset = sim.sensor_errors.reported_calibration().apply_mag(sim.mag_t) - sim.truth.mag_t
    np.testing.assert_allclose(offset, np.broadcast_to(r, offset.shape), rtol=0.0, atol=1e-18)
    assert np.linalg.norm(r) > 0.05e-6


@pytest.mark.parametrize(
    ("preset", "hard_iron_t", "soft_iron"), [("gx2", 0.3e-6, 0.005), ("tactical", 0.1e-6, 0.001)]
)
def test_calibration_residuals_have_the_preset_sigmas(
    preset: str, hard_iron_t: float, soft_iron: float
) -> None:
    model = SENSOR_MODELS[preset]()
    draws = [model.draw(np.random.default_rng(seed)) for seed in range(300)]
    r = np.array([e.mag_residual_hard_iron_t for e in draws])
    soft = np.array([e.mag_residual_soft_iron for e in draws])
    # 900 values each: the sample σ scatters by 1/sqrt(2 n) = 2.4 %, 8 % is 3.3 of that.
    np.testing.assert_allclose(np.sqrt(np.mean(r**2)), hard_iron_t, rtol=0.08)
    diagonal = soft[:, [0, 1, 2], [0, 1, 2]] - 1.0
    np.testing.assert_allclose(np.sqrt(np.mean(diagonal**2)), soft_iron, rtol=0.08)
    off = soft[:, [0, 0, 1], [1, 2, 2]]
    np.testing.assert_allclose(np.sqrt(np.mean(off**2)), soft_iron / math.sqrt(2.0), rtol=0.08)
    np.testing.assert_array_equal(soft, np.transpose(soft, (0, 2, 1)))


def test_without_residuals_the_reported_calibration_is_the_exact_one() -> None:
    model = dataclasses.replace(
        SensorErrorModel.gx2(), mag_residual_hard_iron_sigma_t=0.0, mag_residual_soft_iron_sigma=0.0
    )
    e = model.draw(np.random.default_rng(4))
    assert e.to_dict()["calibration"] == e.to_dict()["exact_calibration"]
    ideal = simulate(make_scenario("static", duration_s=1.0), "ideal").errors
    assert ideal["calibration"] == ideal["exact_calibration"] == Calibration().to_dict()


def test_residual_sigmas_change_only_the_reported_calibration() -> None:
    # The residuals are what the calibration leaves, not errors of the readings: with other
    # residual sigmas a seed gives the same unit and the same record.
    sc = make_scenario("tumble", duration_s=20.0, rate_hz=50.0)
    gx2 = SensorErrorModel.gx2()
    larger = dataclasses.replace(
        gx2, mag_residual_hard_iron_sigma_t=2e-6, mag_residual_soft_iron_sigma=0.03
    )
    a, b = simulate(sc, gx2, seed=12), simulate(sc, larger, seed=12)
    for name in ("gyro_rad_s", "accel_m_s2", "mag_t"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    ea, eb = a.errors, b.errors
    for key in ("gyro", "accel", "exact_calibration"):
        assert ea[key] == eb[key]
    for key in ("hard_iron_t", "soft_iron_distortion", "noise_t"):
        assert ea["mag"][key] == eb["mag"][key]
    assert ea["calibration"]["gyro"] == eb["calibration"]["gyro"]
    # The same normal draws, scaled by the sigmas.
    np.testing.assert_allclose(
        b.sensor_errors.mag_residual_hard_iron_t,
        a.sensor_errors.mag_residual_hard_iron_t * (2e-6 / 0.3e-6),
        rtol=1e-12,
    )
    assert ea["calibration"]["mag"] != eb["calibration"]["mag"]


def test_truth_metadata_reports_the_reported_and_the_exact_calibration() -> None:
    sim = simulate(make_scenario("static", duration_s=1.0), "gx2", seed=6)
    errors = json.loads(json.dumps(sim.metadata(), allow_nan=False))["sensor_errors"]
    reported = Calibration.from_dict(errors["calibration"])
    exact = Calibration.from_dict(errors["exact_calibration"])
    e = sim.sensor_errors
    np.testing.assert_array_equal(
        reported.mag_hard_iron_t, e.reported_calibration().mag_hard_iron_t
    )
    np.testing.assert_array_equal(reported.mag_soft_iron, e.reported_calibration().mag_soft_iron)
    np.testing.assert_array_equal(exact.mag_hard_iron_t, e.mag_hard_iron_t)
    np.testing.assert_allclose(exact.mag_soft_iron @ e.mag_soft_iron, np.eye(3), atol=1e-15)
    np.testing.assert_array_equal(errors["mag"]["residual_hard_iron_t"], e.mag_residual_hard_iron_t)
    assert not np.allclose(reported.mag_hard_iron_t, exact.mag_hard_iron_t, rtol=0.0, atol=1e-8)


def test_exact_calibration_from_the_errors_recovers_the_true_signals() -> None:
    sc = make_scenario("tumble", duration_s=40.0, rate_hz=50.0)
    model = dataclasses.replace(
        SensorErrorModel.gx2(),
        gyro_arw_rad_sqrt_s=0.0,
        accel_vrw_m_s_sqrt_s=0.0,
        gyro_bias_instability_rad_s=0.0,
        accel_bias_instability_m_s2=0.0,
        mag_noise_t=0.0,
        gyro_quantization_rad_s=0.0,
        accel_quantization_m_s2=0.0,
        mag_quantization_t=0.0,
    )
    sim = simulate(sc, model, seed=2)
    cal = sim.sensor_errors.calibration()
    np.testing.assert_allclose(cal.apply_gyro(sim.gyro_rad_s), sim.truth.gyro_rad_s, atol=1e-15)
    np.testing.assert_allclose(cal.apply_accel(sim.accel_m_s2), sim.truth.accel_m_s2, atol=1e-12)
    np.testing.assert_allclose(cal.apply_mag(sim.mag_t), sim.truth.mag_t, atol=1e-18)
    # The distortions were really there, and the soft iron is symmetric near identity.
    soft = sim.sensor_errors.mag_soft_iron
    np.testing.assert_array_equal(soft, soft.T)
    assert 0.0 < np.abs(soft - np.eye(3)).max() < 0.2
    assert np.abs(sim.mag_t - sim.truth.mag_t).max() > 1e-7
    assert np.abs(sim.accel_m_s2 - sim.truth.accel_m_s2).max() > 1e-3


def test_gauss_markov_bias_has_its_sigma_and_correlation_time() -> None:
    sigma, tau = 1e-3, 5.0
    model = dataclasses.replace(
        SensorErrorModel.ideal(), gyro_bias_instability_rad_s=sigma, gyro_bias_tau_s=tau
    )
    sc = make_scenario("static", duration_s=4000.0, rate_hz=10.0)
    bias = simulate(sc, model, seed=1).gyro_bias_rad_s
    np.testing.assert_allclose(bias.std(axis=0), sigma, rtol=0.1)
    lag = int(tau * sc.rate_hz)
    x = bias - bias.mean(axis=0)
    rho = (x[:-lag] * x[lag:]).mean(axis=0) / (x * x).mean(axis=0)
    np.testing.assert_allclose(rho, math.exp(-1.0), atol=0.1)


def test_rate_random_walk_variance_grows_linearly() -> None:
    rrw = 1e-4
    model = dataclasses.replace(SensorErrorModel.ideal(), gyro_rrw_rad_s_sqrt_s=rrw)
    sc = make_scenario("static", duration_s=100.0, rate_hz=10.0)
    ends = np.array([simulate(sc, model, seed=s).gyro_bias_rad_s[-1] for s in range(200)])
    np.testing.assert_allclose(ends.var(), rrw**2 * (sc.n_samples - 1) / sc.rate_hz, rtol=0.15)


def test_quantisation_rounds_to_the_step() -> None:
    step = 1e-3
    model = dataclasses.replace(SensorErrorModel.ideal(), accel_quantization_m_s2=step)
    sim = simulate(make_scenario("pendulum", duration_s=4.0), model)
    counts = sim.accel_m_s2 / step
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.abs(sim.accel_m_s2 - sim.truth.accel_m_s2).max() <= 0.5 * step * (1 + 1e-9)


def test_truth_metadata_is_json_serialisable_and_complete() -> None:
    sim = simulate("static-pendulum", "gx2", seed=4)
    text = json.dumps(sim.metadata(), allow_nan=False)
    back = json.loads(text)
    assert back["seed"] == 4
    assert back["scenario"]["name"] == "static-pendulum"
    assert back["rest_windows"] == [[1000.0, 1120.0]]
    errors = back["sensor_errors"]
    np.testing.assert_array_equal(errors["gyro"]["bias_rad_s"], sim.sensor_errors.gyro_bias_rad_s)
    np.testing.assert_array_equal(errors["accel"]["bias_m_s2"], sim.sensor_errors.accel_bias_m_s2)
    np.testing.assert_allclose(
        np.array(errors["calibration"]["gyro"]["matrix"])
        @ np.array(errors["gyro"]["error_matrix"]),
        np.eye(3),
        atol=1e-15,
    )
    assert back["swing_period_s"] == pytest.approx(sim.scenario.swing_period_s)
    assert back["magnetic_field"]["inclination_deg"] == pytest.approx(
        math.degrees(math.atan(2.0 * math.tan(45.0 * DEG)))
    )


def test_given_sensor_errors_are_used_as_they_are() -> None:
    bias = np.array([1e-3, -2e-3, 3e-3])
    errors = SensorErrors(model="custom", gyro_bias_rad_s=bias)
    sim = simulate(make_scenario("static", duration_s=1.0), errors, seed=0)
    np.testing.assert_allclose(
        sim.gyro_rad_s - sim.truth.gyro_rad_s, np.broadcast_to(bias, (100, 3)), atol=1e-18
    )
    assert sim.errors["model"] == "custom"


def test_invalid_requests_raise_simulation_error() -> None:
    with pytest.raises(SimulationError, match="unknown scenario"):
        make_scenario("loop")
    with pytest.raises(SimulationError, match="unknown scenario"):
        Scenario("loop")
    with pytest.raises(SimulationError, match="duration_s"):
        make_scenario("static", duration_s=-1.0)
    with pytest.raises(SimulationError, match="lat_deg"):
        make_scenario("static", lat_deg=90.0)
    with pytest.raises(SimulationError, match="no_such_field"):
        make_scenario("static", no_such_field=1.0)
    with pytest.raises(SimulationError, match="unknown sensor model"):
        simulate(make_scenario("static", duration_s=1.0), "navigation-grade")
    with pytest.raises(SimulationError, match="must be finite"):
        SensorErrorModel("bad", gyro_arw_rad_sqrt_s=-1.0)


def test_one_hour_at_100_hz_is_generated_in_bounded_chunks() -> None:
    sc = make_scenario("static-pendulum", duration_s=3600.0)
    n = 0
    last_stamp = 0.0
    for chunk in iter_simulation(sc, "gx2", seed=0, chunk_samples=120_000):
        assert chunk.stamps.shape[0] <= 120_000
        assert np.all(np.isfinite(chunk.gyro_rad_s)) and np.all(np.isfinite(chunk.accel_m_s2))
        n += chunk.stamps.shape[0]
        last_stamp = float(chunk.stamps[-1])
    assert n == 360_000
    assert last_stamp == pytest.approx(sc.t0_s + 3600.0 - 0.01)
