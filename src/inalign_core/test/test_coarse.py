"""Tests of coarse alignment: leveling, magnetic heading, double-vector alignment, floors."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from inalign_core import earth
from inalign_core.coarse import (
    CoarseAlignmentError,
    alignment_floors,
    analytic_alignment,
    coarse_alignment,
    level,
    magnetic_yaw,
    triad,
)
from inalign_core.imu import NoiseModel, deg_h_to_rad_s, mg_to_m_s2
from inalign_core.rotation import (
    dcm_to_quat,
    dcm_to_rotvec,
    euler_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_dcm,
    quat_to_euler,
    quat_to_rotvec,
)
from inalign_core.types import FloatArray

LAT = math.radians(45.0)
G = float(earth.gravity(LAT, 0.0))
FIELD_T = 48e-6
INCLINATION = math.radians(62.0)


def field_enu(declination_rad: float = 0.0) -> FloatArray:
    """Earth field in ENU: horizontal part towards magnetic north, dipping down by I."""
    h = FIELD_T * math.cos(INCLINATION)
    return np.array(
        [
            h * math.sin(declination_rad),
            h * math.cos(declination_rad),
            -FIELD_T * math.sin(INCLINATION),
        ]
    )


def body(q_enu_flu: FloatArray, v_enu: FloatArray) -> FloatArray:
    """Vector(s) of the ENU frame seen in the body: C_enu_flu^T v."""
    c = quat_to_dcm(q_enu_flu)
    return np.asarray(np.einsum("...ji,...j->...i", c, np.broadcast_to(v_enu, c.shape[:-1])))


def ideal_static(
    q_enu_flu: FloatArray, declination_rad: float = 0.0
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact specific force, Earth rate and field of a unit at rest at LAT."""
    f = body(q_enu_flu, np.array([0.0, 0.0, G]))
    w = body(q_enu_flu, earth.earth_rate_enu(LAT))
    m = body(q_enu_flu, field_enu(declination_rad))
    return f, w, m


def angle_between(q1: FloatArray, q2: FloatArray) -> FloatArray:
    """Rotation angle of q1 ⊗ q2*, rad (sign of the quaternions irrelevant)."""
    return np.asarray(
        np.linalg.norm(quat_to_rotvec(quat_multiply(q1, quat_conjugate(q2))), axis=-1)
    )


def canonical_attitudes() -> FloatArray:
    """The 24 axis-aligned attitudes (signed permutation matrices, det +1), as quaternions,
    plus a few with pitch exactly ±90° and yaw/roll off the axes."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            c = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs, strict=True)):
                c[row, col] = s
            if np.linalg.det(c) > 0.0:
                mats.append(c)
    assert len(mats) == 24
    extra = euler_to_quat(
        np.radians([0.0, 30.0, -120.0, 45.0]),
        np.radians([90.0, -90.0, 90.0, -90.0]),
        np.radians([10.0, 200.0, -75.0, 0.0]),
    )
    return np.concatenate([dcm_to_quat(np.array(mats)), extra])


def random_attitudes(n: int, seed: int) -> FloatArray:
    q = np.random.default_rng(seed).standard_normal((n, 4))
    return np.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True))


# --- leveling and magnetic heading ------------------------------------------------------------


def test_level_of_canonical_orientations() -> None:
    # z up -> level; nose down (x points down, f_x = -g) -> pitch +90°; right side down
    # (y points up, f_y = +g) -> roll +90°; upside down -> roll 180°.
    rp = level(np.array([[0.0, 0.0, G], [-G, 0.0, 0.0], [0.0, G, 0.0], [0.0, 0.0, -G]]))
    np.testing.assert_allclose(
        np.degrees(rp), [[0.0, 0.0], [0.0, 90.0], [90.0, 0.0], [180.0, 0.0]], atol=1e-12
    )


def test_yaw_zero_when_x_points_east_and_90_when_north() -> None:
    m_east_facing = body(euler_to_quat(0.0, 0.0, 0.0), field_enu())
    m_north_facing = body(euler_to_quat(0.0, 0.0, math.pi / 2), field_enu())
    assert float(magnetic_yaw(m_east_facing, 0.0, 0.0)) == pytest.approx(0.0, abs=1e-12)
    assert float(magnetic_yaw(m_north_facing, 0.0, 0.0)) == pytest.approx(math.pi / 2, abs=1e-12)


@pytest.mark.parametrize("declination_deg", [0.0, 9.5, -14.0])
def test_coarse_alignment_exact_on_canonical_attitudes(declination_deg: float) -> None:
    d = math.radians(declination_deg)
    q = canonical_attitudes()
    f, _, m = ideal_static(q, d)
    result = coarse_alignment(f, m, declination_rad=d)
    assert np.max(angle_between(result.q_enu_flu, q)) < 1e-9


def test_coarse_alignment_exact_on_random_attitudes() -> None:
    q = random_attitudes(1000, seed=1)
    f, _, m = ideal_static(q)
    result = coarse_alignment(f, m)
    assert np.max(angle_between(result.q_enu_flu, q)) < 1e-9
    rpy = quat_to_euler(q)
    np.testing.assert_allclose(result.roll_rad, rpy[:, 0], atol=1e-9)
    np.testing.assert_allclose(result.pitch_rad, rpy[:, 1], atol=1e-9)
    np.testing.assert_allclose(result.yaw_rad, rpy[:, 2], atol=1e-9)
    np.testing.assert_allclose(result.inclination_rad, INCLINATION, atol=1e-12)


def test_declination_converts_magnetic_to_true_north() -> None:
    q = random_attitudes(200, seed=2)
    d = math.radians(11.0)
    f, _, m = ideal_static(q, d)
    with_d = coarse_alignment(f, m, declination_rad=d)
    without = coarse_alignment(f, m)
    assert np.max(angle_between(with_d.q_enu_flu, q)) < 1e-9
    # Ignoring an east declination puts ENU yaw D too far counter-clockwise (compass heading
    # = magnetic heading = true heading - D), whatever the tilt.
    diff = np.angle(np.exp(1j * (without.yaw_rad - with_d.yaw_rad)))
    np.testing.assert_allclose(diff, d, atol=1e-9)
    compass_true = np.mod(90.0 - np.degrees(with_d.yaw_rad), 360.0)
    compass_mag = np.mod(90.0 - np.degrees(without.yaw_rad), 360.0)
    np.testing.assert_allclose(np.mod(compass_true - compass_mag, 360.0), 11.0, atol=1e-7)


def test_tilt_error_equals_horizontal_accel_bias_over_g() -> None:
    rng = np.random.default_rng(3)
    q = random_attitudes(300, seed=4)
    f, _, m = ideal_static(q)
    bias_b = rng.uniform(-1.0, 1.0, (300, 3)) * mg_to_m_s2(10.0)
    est = coarse_alignment(f + bias_b, m)

    # Exact geometry: the estimated up direction is (g u + b)/|g u + b|.
    roll, pitch = est.roll_rad, est.pitch_rad
    up_est = np.stack(
        [-np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)], axis=-1
    )
    up_true = f / G
    b_par = np.sum(bias_b * up_true, axis=-1)
    b_perp = np.linalg.norm(bias_b - b_par[:, None] * up_true, axis=-1)
    tilt = np.arctan2(
        np.linalg.norm(np.cross(up_est, up_true), axis=-1), np.sum(up_est * up_true, -1)
    )
    np.testing.assert_allclose(tilt, np.arctan2(b_perp, G + b_par), rtol=0, atol=1e-12)

    # PSINS first-order form: phi_E = -bias_N / g, phi_N = bias_E / g (bias in ENU).
    bias_n = np.einsum("nij,nj->ni", quat_to_dcm(q), bias_b)
    c_true, c_est = quat_to_dcm(q), quat_to_dcm(est.q_enu_flu)
    phi = dcm_to_rotvec(c_true @ np.swapaxes(c_est, -1, -2))
    predicted = np.stack([-bias_n[:, 1] / G, bias_n[:, 0] / G], axis=-1)
    level_size = np.linalg.norm(predicted, axis=-1)
    # First order in bias/g: the remainder is the level times (vertical bias / g, from the
    # length of g + bias, plus the heading error the tilt causes, from composing rotations).
    err = np.linalg.norm(phi[:, :2] - predicted, axis=-1)
    second_order = np.linalg.norm(bias_b, axis=-1) / G + np.abs(phi[:, 2])
    assert np.all(err <= 2.0 * level_size * second_order + 1e-15)
    assert np.median(level_size) > 0.003  # biases of several mg: the check is not vacuous


def test_bad_static_data_raise_clear_errors() -> None:
    with pytest.raises(CoarseAlignmentError, match="zero"):
        level(np.zeros(3))
    with pytest.raises(CoarseAlignmentError, match="NaN"):
        level(np.array([0.0, np.nan, G]))
    with pytest.raises(CoarseAlignmentError, match="horizontal"):
        coarse_alignment(np.array([0.0, 0.0, G]), np.array([0.0, 0.0, -FIELD_T]))
    with pytest.raises(CoarseAlignmentError, match="shape"):
        level(np.zeros(2))


# --- double-vector alignment --------------------------------------------------------------------


def test_triad_is_exact_on_random_attitudes() -> None:
    q = random_attitudes(1000, seed=5)
    f, w, _ = ideal_static(q)
    up = np.broadcast_to([0.0, 0.0, G], f.shape)
    rate = np.broadcast_to(earth.earth_rate_enu(LAT), f.shape)
    c = triad(up, rate, f, w)
    assert np.max(angle_between(dcm_to_quat(c), q)) < 1e-9


def test_analytic_alignment_exact_with_ideal_data_for_a_tactical_gyro() -> None:
    q_all = np.concatenate([canonical_attitudes(), random_attitudes(100, seed=6)])
    f_all, w_all, _ = ideal_static(q_all)
    for q, f, w in zip(q_all, f_all, w_all, strict=True):
        result = analytic_alignment(f, w, LAT, NoiseModel.tactical(), duration_s=300.0)
        assert result.usable, result.reason
        assert result.q_enu_flu is not None
        assert float(angle_between(result.q_enu_flu, q)) < 1e-9


def test_analytic_heading_error_equals_east_gyro_bias_over_horizontal_earth_rate() -> None:
    q = euler_to_quat(0.02, -0.03, math.radians(37.0))
    f, w, _ = ideal_static(q)
    w_h = earth.OMEGA_E * math.cos(LAT)
    for bias_deg_h in ([1.0, 0.0, 0.0], [1.0, 0.4, -0.7], [-0.6, -0.5, 2.0]):  # E, N, U
        bias_enu = deg_h_to_rad_s(np.array(bias_deg_h))
        result = analytic_alignment(
            f, w + body(q, bias_enu), LAT, NoiseModel.tactical(), duration_s=300.0
        )
        assert result.usable, result.reason
        assert result.q_enu_flu is not None
        phi = dcm_to_rotvec(quat_to_dcm(q) @ quat_to_dcm(result.q_enu_flu).T)
        # The measured horizontal rate points atan2(ε_E, ω_h + ε_N) east of north, and that
        # is taken as north: a pure heading error, with gravity (primary) keeping the level.
        assert phi[2] == pytest.approx(-math.atan2(bias_enu[0], w_h + bias_enu[1]), abs=1e-9)
        assert np.hypot(phi[0], phi[1]) < 1e-12
        # PSINS first-order floor -ε_E / (ω_ie cos L).
        assert phi[2] == pytest.approx(-bias_enu[0] / w_h, rel=0.05)


def test_analytic_alignment_unusable_for_a_gx2_class_gyro() -> None:
    f, w, _ = ideal_static(euler_to_quat(0.0, 0.0, 0.3))
    result = analytic_alignment(f, w, LAT, NoiseModel.gx2(), duration_s=60.0)
    assert not result.usable
    assert result.q_enu_flu is None
    assert "unusable" in result.reason and "magnetometer" in result.reason
    # 0.2 deg/s against 10.6 deg/h: Earth rate is buried about 68 times.
    assert result.gyro_error_rad_s / result.earth_rate_horizontal_rad_s == pytest.approx(
        68, rel=0.02
    )


@pytest.mark.parametrize(("bias_deg_h", "usable"), [(1.0, True), (3.3, True), (3.8, False)])
def test_usability_boundary_is_three_sigma_of_gyro_error(bias_deg_h: float, usable: bool) -> None:
    # ω_ie cos 45° = 10.63 deg/h: 3 σ crosses it at 3.54 deg/h (white noise negligible here).
    noise = NoiseModel.from_conventional_units(
        gyro_arw_deg_sqrt_h=0.001,
        gyro_bias_instability_deg_h=0.01,
        gyro_bias_tau_s=3600.0,
        accel_vrw_m_s_sqrt_h=0.03,
        accel_bias_instability_mg=0.05,
        accel_bias_tau_s=3600.0,
        gyro_bias_sigma_deg_h=bias_deg_h,
        accel_bias_sigma_mg=1.0,
    )
    f, w, _ = ideal_static(euler_to_quat(0.0, 0.0, 1.0))
    result = analytic_alignment(f, w, LAT, noise, duration_s=600.0)
    assert result.usable is usable
    assert (result.q_enu_flu is not None) is usable


def test_analytic_alignment_rejects_rate_inconsistent_with_earth_rate() -> None:
    f, w, _ = ideal_static(euler_to_quat(0.0, 0.0, 0.0))
    moving = w + deg_h_to_rad_s(np.array([0.0, 0.0, 60.0]))
    result = analytic_alignment(f, moving, LAT, NoiseModel.tactical(), duration_s=300.0)
    assert not result.usable
    assert "Earth rate" in result.reason


def test_analytic_alignment_unusable_near_the_pole() -> None:
    lat = math.radians(89.99)
    f = np.array([0.0, 0.0, G])
    w = earth.earth_rate_enu(lat)
    result = analytic_alignment(f, w, lat, NoiseModel.tactical(), duration_s=300.0)
    assert not result.usable


def test_floors_match_the_published_limits() -> None:
    # Level floor = bias / g: 1 mg -> 0.057°; heading floor = bias / (w_ie cos L): 1 deg/h
    # at 45° -> 5.4°.
    floors = alignment_floors(NoiseModel.tactical(), LAT, duration_s=300.0, gravity_m_s2=9.80665)
    assert math.degrees(floors.level_floor_rad) == pytest.approx(0.0573, abs=5e-4)
    assert math.degrees(floors.heading_floor_rad) == pytest.approx(5.39, abs=0.02)
    gx2 = alignment_floors(NoiseModel.gx2(), LAT, duration_s=300.0, gravity_m_s2=9.80665)
    assert gx2.heading_floor_rad > 1.0  # no gyrocompass heading at all
    assert math.degrees(gx2.level_floor_rad) == pytest.approx(0.286, abs=2e-3)  # 5 mg
