"""Tests of the rotation conventions and conversions, against geometry and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from inalign_core import rotation as rot
from inalign_core.types import FloatArray

N_RANDOM = 10_000
TOL = 1e-12


def _random_quats(n: int = N_RANDOM, seed: int = 1) -> FloatArray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[:, :1] < 0.0, -1.0, 1.0)


def _same_rotation(p: FloatArray, q: FloatArray) -> FloatArray:
    """Largest component difference between quaternions, up to the sign ambiguity."""
    diff: FloatArray = np.minimum(np.abs(p - q).max(axis=-1), np.abs(p + q).max(axis=-1))
    return diff


# --- conversions round trip --------------------------------------------------------------


def test_quat_dcm_round_trip_random() -> None:
    q = _random_quats()
    np.testing.assert_allclose(rot.dcm_to_quat(rot.quat_to_dcm(q)), q, atol=TOL)


def test_dcm_is_orthonormal_with_unit_determinant() -> None:
    C = rot.quat_to_dcm(_random_quats())
    np.testing.assert_allclose(
        C @ np.swapaxes(C, -1, -2), np.broadcast_to(np.eye(3), C.shape), atol=TOL
    )
    np.testing.assert_allclose(np.linalg.det(C), 1.0, atol=TOL)


def test_rotvec_quat_round_trip_random() -> None:
    q = _random_quats()
    rv = rot.quat_to_rotvec(q)
    assert np.all(np.linalg.norm(rv, axis=-1) <= np.pi + TOL)
    np.testing.assert_allclose(rot.rotvec_to_quat(rv), q, atol=TOL)


def test_rotvec_dcm_round_trip_random() -> None:
    q = _random_quats()
    C = rot.quat_to_dcm(q)
    rv = rot.dcm_to_rotvec(C)
    np.testing.assert_allclose(rot.rotvec_to_dcm(rv), C, atol=TOL)


def test_euler_round_trip_random() -> None:
    q = _random_quats()
    rpy = rot.quat_to_euler(q)
    assert np.all(np.abs(rpy[:, 1]) <= np.pi / 2)
    assert np.all(_same_rotation(rot.euler_to_quat(rpy[:, 0], rpy[:, 1], rpy[:, 2]), q) < TOL)
    C = rot.quat_to_dcm(q)
    np.testing.assert_allclose(rot.euler_to_dcm(rot.dcm_to_euler(C)), C, atol=TOL)


def test_euler_angles_recovered_in_principal_range() -> None:
    rng = np.random.default_rng(2)
    rpy = np.column_stack(
        [
            rng.uniform(-np.pi, np.pi, N_RANDOM),
            rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, N_RANDOM),
            rng.uniform(-np.pi, np.pi, N_RANDOM),
        ]
    )
    np.testing.assert_allclose(rot.dcm_to_euler(rot.euler_to_dcm(rpy)), rpy, atol=1e-11)
    np.testing.assert_allclose(
        rot.quat_to_euler(rot.euler_to_quat(rpy[:, 0], rpy[:, 1], rpy[:, 2])), rpy, atol=1e-11
    )


def test_euler_to_quat_and_euler_to_dcm_agree() -> None:
    rng = np.random.default_rng(3)
    rpy = rng.uniform(-4.0, 4.0, (N_RANDOM, 3))
    q = rot.euler_to_quat(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    np.testing.assert_allclose(rot.quat_to_dcm(q), rot.euler_to_dcm(rpy), atol=TOL)


def test_xyzw_round_trip_and_order() -> None:
    q = _random_quats(100)
    xyzw = rot.quat_to_xyzw(q)
    np.testing.assert_array_equal(xyzw[:, 3], q[:, 0])
    np.testing.assert_array_equal(xyzw[:, :3], q[:, 1:])
    np.testing.assert_array_equal(rot.quat_from_xyzw(xyzw), q)


def test_functions_keep_leading_dimensions() -> None:
    q = _random_quats(24).reshape(2, 3, 4, 4)
    assert rot.quat_to_dcm(q).shape == (2, 3, 4, 3, 3)
    assert rot.dcm_to_quat(rot.quat_to_dcm(q)).shape == (2, 3, 4, 4)
    assert rot.quat_to_rotvec(q).shape == (2, 3, 4, 3)
    assert rot.quat_to_euler(q).shape == (2, 3, 4, 3)
    assert rot.skew(np.zeros((5, 3))).shape == (5, 3, 3)
    assert rot.quat_rotate(q, np.ones(3)).shape == (2, 3, 4, 3)
    assert rot.dcm_to_quat(np.eye(3)).shape == (4,)


def test_wrong_shape_is_rejected_with_a_clear_error() -> None:
    with pytest.raises(rot.RotationShapeError, match=r"\(\.\.\., 4\)"):
        rot.quat_to_dcm(np.zeros(3))
    with pytest.raises(rot.RotationShapeError, match=r"3, 3"):
        rot.dcm_to_quat(np.zeros((3, 4)))
    with pytest.raises(rot.RotationShapeError, match="zero"):
        rot.quat_normalize(np.zeros(4))


# --- algebra ------------------------------------------------------------------------------


def test_skew_matches_cross_product() -> None:
    rng = np.random.default_rng(4)
    v, u = rng.normal(size=(2, 100, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rot.skew(v), u), np.cross(v, u), atol=TOL)


def test_quat_rotate_is_sandwich_product_and_dcm() -> None:
    q = _random_quats(1000)
    v = np.random.default_rng(5).normal(size=(1000, 3))
    v_quat = np.concatenate([np.zeros((1000, 1)), v], axis=-1)
    sandwich = rot.quat_multiply(rot.quat_multiply(q, v_quat), rot.quat_conjugate(q))
    np.testing.assert_allclose(sandwich[:, 0], 0.0, atol=TOL)
    np.testing.assert_allclose(rot.quat_rotate(q, v), sandwich[:, 1:], atol=TOL)
    np.testing.assert_allclose(
        rot.quat_rotate(q, v), np.einsum("nij,nj->ni", rot.quat_to_dcm(q), v), atol=TOL
    )


def test_composition_chains_frames_like_matrices() -> None:
    q_ab, q_bc = _random_quats(1000, seed=6), _random_quats(1000, seed=7)
    C_ac = rot.quat_to_dcm(q_ab) @ rot.quat_to_dcm(q_bc)
    np.testing.assert_allclose(rot.quat_to_dcm(rot.quat_multiply(q_ab, q_bc)), C_ac, atol=TOL)


def test_conjugate_is_inverse_and_normalize_gives_unit_norm() -> None:
    q = _random_quats(100)
    ident = rot.quat_multiply(q, rot.quat_conjugate(q))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (100, 1)), atol=TOL)
    np.testing.assert_allclose(np.linalg.norm(rot.quat_normalize(3.0 * q), axis=-1), 1.0)


# --- canonical REP-103 cases --------------------------------------------------------------

E, N, U = np.eye(3)


def test_yaw_90_points_body_x_north() -> None:
    q = rot.euler_to_quat(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(rot.quat_rotate(q, [1.0, 0, 0]), N, atol=TOL)
    np.testing.assert_allclose(rot.quat_rotate(q, [0, 1.0, 0]), -E, atol=TOL)


def test_yaw_zero_points_body_x_east() -> None:
    np.testing.assert_allclose(rot.euler_to_dcm([0.0, 0.0, 0.0]) @ [1.0, 0, 0], E, atol=TOL)


def test_roll_90_points_body_y_up() -> None:
    q = rot.euler_to_quat(np.pi / 2, 0.0, 0.0)
    np.testing.assert_allclose(rot.quat_rotate(q, [0, 1.0, 0]), U, atol=TOL)
    np.testing.assert_allclose(rot.quat_rotate(q, [0, 0, 1.0]), -N, atol=TOL)


def test_positive_pitch_points_nose_down() -> None:
    C = rot.euler_to_dcm([0.0, np.pi / 2, 0.0])
    np.testing.assert_allclose(C @ [1.0, 0, 0], -U, atol=TOL)


def test_euler_order_is_yaw_then_pitch_then_roll() -> None:
    roll, pitch, yaw = 0.3, -0.4, 1.1
    qx = rot.rotvec_to_quat([roll, 0, 0])
    qy = rot.rotvec_to_quat([0, pitch, 0])
    qz = rot.rotvec_to_quat([0, 0, yaw])
    expected = rot.quat_multiply(qz, rot.quat_multiply(qy, qx))
    np.testing.assert_allclose(rot.euler_to_quat(roll, pitch, yaw), expected, atol=TOL)


def test_rotvec_about_up_is_yaw() -> None:
    np.testing.assert_allclose(
        rot.quat_to_euler(rot.rotvec_to_quat([0, 0, 0.7])), [0, 0, 0.7], atol=TOL
    )


def test_rotation_by_pi_round_trips() -> None:
    for axis in (E, N, U, np.array([1.0, 1.0, 0]) / np.sqrt(2)):
        C = rot.rotvec_to_dcm(np.pi * axis)
        rv = rot.dcm_to_rotvec(C)
        np.testing.assert_allclose(np.linalg.norm(rv), np.pi, atol=TOL)
        np.testing.assert_allclose(rot.rotvec_to_dcm(rv), C, atol=TOL)


# --- gimbal lock --------------------------------------------------------------------------


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gimbal_lock_angles_reproduce_the_dcm(pitch: float) -> None:
    rng = np.random.default_rng(8)
    rpy = np.column_stack(
        [rng.uniform(-np.pi, np.pi, 1000), np.full(1000, pitch), rng.uniform(-np.pi, np.pi, 1000)]
    )
    C = rot.euler_to_dcm(rpy)
    # Round off the matrix so its (2,1), (2,2) entries are rounding noise, as a real DCM's.
    C = rot.quat_to_dcm(rot.dcm_to_quat(C))
    out = rot.dcm_to_euler(C)
    np.testing.assert_allclose(out[:, 1], pitch, atol=1e-7)
    np.testing.assert_allclose(rot.euler_to_dcm(out), C, atol=TOL)
    q = rot.dcm_to_quat(C)
    np.testing.assert_allclose(rot.euler_to_dcm(rot.quat_to_euler(q)), C, atol=TOL)


def test_gimbal_lock_returns_zero_roll_and_combined_yaw() -> None:
    C = rot.euler_to_dcm([0.0, np.pi / 2, 0.5]) @ rot.euler_to_dcm([0.2, 0.0, 0.0])
    C[2, 1], C[2, 2] = 3e-17, -2e-17  # rounding noise, not a roll angle
    out = rot.dcm_to_euler(C)
    np.testing.assert_allclose(out, [0.0, np.pi / 2, 0.5 - 0.2], atol=TOL)


@pytest.mark.parametrize("offset", [1e-5, 1e-8, 1e-11, -1e-9])
def test_near_gimbal_lock_angles_reproduce_the_dcm(offset: float) -> None:
    rng = np.random.default_rng(9)
    rpy = np.column_stack(
        [rng.uniform(-3, 3, 200), np.full(200, np.pi / 2 - offset), rng.uniform(-3, 3, 200)]
    )
    C = rot.euler_to_dcm(rpy)
    np.testing.assert_allclose(rot.euler_to_dcm(rot.dcm_to_euler(C)), C, atol=TOL)


# --- small angles -------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-15, 1e-10, 1e-6, 9.9e-5, 1.01e-4, 1e-3])
def test_small_rotvec_is_accurate(angle: float) -> None:
    axis = np.array([0.36, -0.48, 0.8])
    rv = angle * axis
    q = rot.rotvec_to_quat(rv)
    # Reference by half-angle formula in extended precision.
    half = np.longdouble(angle) / 2
    expected = np.concatenate([[np.cos(half)], np.sin(half) * axis.astype(np.longdouble)])
    np.testing.assert_allclose(q, expected.astype(np.float64), rtol=1e-15, atol=1e-300)
    back = rot.quat_to_rotvec(q)
    np.testing.assert_allclose(back, rv, rtol=1e-14, atol=1e-300)


def test_rotvec_matches_first_order_dcm_for_tiny_angles() -> None:
    rv = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(rot.rotvec_to_dcm(rv), np.eye(3) + rot.skew(rv), atol=1e-17)


# --- independent reference: scipy ---------------------------------------------------------


def test_matches_scipy_rotation() -> None:
    r = Rotation.random(N_RANDOM, random_state=10)
    q = rot.quat_from_xyzw(r.as_quat())
    np.testing.assert_allclose(rot.quat_to_dcm(q), r.as_matrix(), atol=TOL)
    assert np.all(_same_rotation(rot.dcm_to_quat(r.as_matrix()), q) < TOL)
    np.testing.assert_allclose(rot.quat_to_rotvec(q), r.as_rotvec(), atol=1e-11)
    np.testing.assert_allclose(
        rot.rotvec_to_dcm(r.as_rotvec()),
        Rotation.from_rotvec(r.as_rotvec()).as_matrix(),
        atol=TOL,
    )
    # Intrinsic z-y'-x'' (capital letters) with angles yaw, pitch, roll is Rz Ry Rx.
    ypr = r.as_euler("ZYX")
    np.testing.assert_allclose(rot.quat_to_euler(q), ypr[:, ::-1], atol=1e-11)
    np.testing.assert_allclose(
        rot.euler_to_dcm(ypr[:, ::-1]), Rotation.from_euler("ZYX", ypr).as_matrix(), atol=TOL
    )
    p = rot.quat_from_xyzw(Rotation.random(N_RANDOM, random_state=11).as_quat())
    pq_scipy = (Rotation.from_quat(rot.quat_to_xyzw(p)) * r).as_quat()
    assert np.all(_same_rotation(rot.quat_multiply(p, q), rot.quat_from_xyzw(pq_scipy)) < TOL)
    v = np.random.default_rng(12).normal(size=(N_RANDOM, 3))
    np.testing.assert_allclose(rot.quat_rotate(q, v), r.apply(v), atol=TOL)
