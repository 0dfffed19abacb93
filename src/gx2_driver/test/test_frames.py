"""FRD/NED -> FLU/ENU conversion checked against gravity and the manual's Euler formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gx2_driver.frames import (
    euler_from_m,
    frd_to_flu,
    m_from_q_enu_flu,
    q_enu_flu_from_m,
    q_ned_frd_from_m,
)
from gx2_driver.protocol import STANDARD_GRAVITY_M_S2
from inalign_core.rotation import quat_normalize, quat_to_dcm, quat_to_euler


def _m_dcp(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Earth-to-body matrix M of the DCP manual: first row cosθcosψ, cosθsinψ, -sinθ."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    r1 = np.array([[1, 0, 0], [0, cr, sr], [0, -sr, cr]])
    r2 = np.array([[cp, 0, -sp], [0, 1, 0], [sp, 0, cp]])
    r3 = np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])
    m: np.ndarray = r1 @ r2 @ r3
    return m


def test_body_vectors_negate_y_and_z() -> None:
    np.testing.assert_array_equal(frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    batch = np.arange(12.0).reshape(4, 3)
    out = frd_to_flu(batch)
    np.testing.assert_array_equal(out[:, 0], batch[:, 0])
    np.testing.assert_array_equal(out[:, 1:], -batch[:, 1:])
    np.testing.assert_array_equal(batch, np.arange(12.0).reshape(4, 3))  # input untouched


def test_a_flat_unit_reads_plus_g_on_z_after_conversion() -> None:
    # A level GX2 at rest reads (0, 0, -1) g in its z-down frame (docs/gx2-protocol.md §11.3).
    accel_flu = frd_to_flu(np.array([0.0, 0.0, -1.0]) * STANDARD_GRAVITY_M_S2)
    np.testing.assert_allclose(accel_flu, [0.0, 0.0, 9.80665])


def test_level_unit_pointing_north_has_enu_yaw_plus_90_degrees() -> None:
    q = q_enu_flu_from_m(np.eye(3))
    np.testing.assert_allclose(quat_to_euler(q), [0.0, 0.0, math.pi / 2], atol=1e-12)
    # Its body x axis points north in ENU.
    np.testing.assert_allclose(quat_to_dcm(q) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("roll_deg", "pitch_deg", "heading_deg"),
    [(0, 0, 30), (10, 0, 0), (0, 15, 0), (-20, 35, 250), (5, -60, 123)],
)
def test_device_euler_angles_map_to_rep103_angles(
    roll_deg: float, pitch_deg: float, heading_deg: float
) -> None:
    # FRD roll (right wing down) is FLU roll; FRD pitch (nose up) is minus FLU pitch
    # (REP-103: positive nose down); the ENU yaw is 90° minus the compass heading.
    m = _m_dcp(*np.radians([roll_deg, pitch_deg, heading_deg]))
    np.testing.assert_allclose(
        np.degrees(euler_from_m(m)), [roll_deg, pitch_deg, (heading_deg + 180) % 360 - 180]
    )
    rpy = np.degrees(quat_to_euler(q_enu_flu_from_m(m)))
    expected_yaw = (90.0 - heading_deg + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(rpy, [roll_deg, -pitch_deg, expected_yaw], atol=1e-9)


def test_converted_accel_and_orientation_agree_about_gravity() -> None:
    # Specific force at rest is M @ (0, 0, -g) in FRD (NED gravity is +z). After conversion it
    # must equal C_enu_flu.T @ (0, 0, +g) for the converted orientation.
    rng = np.random.default_rng(7)
    q_true = quat_normalize(rng.normal(size=(50, 4)))
    m = m_from_q_enu_flu(q_true)
    f_frd = m @ np.array([0.0, 0.0, -STANDARD_GRAVITY_M_S2])
    f_flu = frd_to_flu(f_frd)
    c_enu_flu = quat_to_dcm(q_enu_flu_from_m(m))
    expected = np.einsum("nji,j->ni", c_enu_flu, [0.0, 0.0, STANDARD_GRAVITY_M_S2])
    np.testing.assert_allclose(f_flu, expected, atol=1e-12)
    # And the emulator's inverse gives back the attitude (up to the quaternion's sign).
    q_back = q_enu_flu_from_m(m)
    np.testing.assert_allclose(np.abs(np.sum(q_back * q_true, axis=-1)), 1.0, atol=1e-12)


def test_device_frame_mode_publishes_m_transposed() -> None:
    m = _m_dcp(0.1, -0.2, 0.3)
    np.testing.assert_allclose(quat_to_dcm(q_ned_frd_from_m(m)), m.T, atol=1e-12)
