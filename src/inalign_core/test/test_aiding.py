"""Tests of the measurement models: each innovation must equal H x for a known error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inalign_core import aiding, earth
from inalign_core import error_model as em
from inalign_core import rotation as rot
from inalign_core.types import FloatArray

LAT = math.radians(52.0)


def _field_enu(
    declination_rad: float, inclination_rad: float, strength_t: float = 5e-5
) -> FloatArray:
    """Earth's field in ENU: horizontal part towards magnetic north, dipping by the inclination."""
    ch = math.cos(inclination_rad)
    return strength_t * np.array(
        [ch * math.sin(declination_rad), ch * math.cos(declination_rad), -math.sin(inclination_rad)]
    )


def _computed(C_true: FloatArray, phi: FloatArray) -> FloatArray:
    """Computed attitude carrying the phi-angle error: C_true = exp([phi x]) C_computed."""
    return rot.rotvec_to_dcm(-phi) @ C_true


def test_zupt_innovation_is_the_velocity_error() -> None:
    x = np.zeros(em.N_BASE)
    x[em.VEL] = [0.03, -0.02, 0.01]
    meas = aiding.zero_velocity(np.zeros(3) + x[em.VEL], 0.01)
    np.testing.assert_array_equal(meas.innovation, meas.H @ x)
    np.testing.assert_array_equal(meas.R, np.eye(3) * 1e-4)
    assert meas.H.shape == (3, em.N_BASE)


def test_position_hold_innovation_is_the_position_error() -> None:
    hold = np.array([3.0, -4.0, 1.0])
    x = np.zeros(em.N_WITH_SCALE)
    x[em.POS] = [0.5, 0.25, -0.125]
    meas = aiding.position_hold(hold + x[em.POS], hold, 0.1, em.N_WITH_SCALE)
    np.testing.assert_allclose(meas.innovation, meas.H @ x, atol=1e-15)


def test_zaru_removes_earth_rate_at_rest() -> None:
    C = rot.euler_to_dcm(np.array([0.2, -0.1, 2.5]))
    gyro_at_rest = C.T @ earth.earth_rate_enu(LAT)  # an ideal gyro on a static unit
    meas = aiding.zero_angular_rate(gyro_at_rest, C, LAT, 1e-3)
    np.testing.assert_allclose(meas.innovation, 0.0, atol=1e-18)


@pytest.mark.parametrize("n_states", [em.N_BASE, em.N_WITH_SCALE])
def test_zaru_innovation_matches_h_times_error(n_states: int) -> None:
    rng = np.random.default_rng(3)
    C_true = rot.euler_to_dcm(np.array([0.3, 0.2, -1.0]))
    x = np.zeros(n_states)
    x[em.ATT] = rng.normal(0.0, 0.003, 3)
    x[em.GYRO_BIAS] = rng.normal(0.0, 1e-3, 3)
    w_true = C_true.T @ earth.earth_rate_enu(LAT)
    corrected = w_true + x[em.GYRO_BIAS]
    if n_states == em.N_WITH_SCALE:
        x[em.GYRO_SCALE] = rng.normal(0.0, 0.01, 3)
        corrected = corrected + w_true * x[em.GYRO_SCALE]
    meas = aiding.zero_angular_rate(corrected, _computed(C_true, x[em.ATT]), LAT, 1e-3, n_states)
    # The attitude coupling is Earth rate times phi (~2e-7 rad/s here): the residual of
    # the linear model must be far below it (second order, ~w_ie |phi|^2).
    att_part = meas.H[:, em.ATT] @ x[em.ATT]
    assert np.max(np.abs(att_part)) > 1e-7
    residual = meas.innovation - meas.H @ x
    assert np.max(np.abs(residual)) < 0.02 * np.max(np.abs(att_part))


def test_magnetic_heading_innovation_is_computed_minus_magnetic_yaw() -> None:
    decl = math.radians(3.0)
    m_n = _field_enu(decl, math.radians(67.0))
    C_true = rot.euler_to_dcm(np.array([0.05, -0.03, 0.7]))
    m_b = C_true.T @ m_n
    zero = aiding.magnetic_heading(m_b, C_true, decl, 0.03)
    assert zero.innovation[0] == pytest.approx(0.0, abs=1e-12)
    # Computed yaw 2 degrees larger than the true one: innovation +2 degrees.
    yaw_err = math.radians(2.0)
    C_c = rot.euler_to_dcm(np.array([0.0, 0.0, yaw_err])) @ C_true
    meas = aiding.magnetic_heading(m_b, C_c, decl, 0.03)
    assert meas.innovation[0] == pytest.approx(yaw_err, rel=1e-9)
    # The same error as a phi angle (C_c = exp(-[phi x]) C_true, phi = -yaw_err * up).
    x = np.zeros(em.N_BASE)
    x[em.ATT] = [0.0, 0.0, -yaw_err]
    assert float((meas.H @ x)[0]) == pytest.approx(yaw_err, rel=1e-3)
    # Without the declination, "north" is magnetic north and the innovation grows by it.
    no_decl = aiding.magnetic_heading(m_b, C_true, 0.0, 0.03)
    assert no_decl.innovation[0] == pytest.approx(-decl, abs=1e-12)


def test_magnetic_heading_innovation_is_wrapped() -> None:
    m_n = _field_enu(math.radians(179.0), math.radians(60.0))
    meas = aiding.magnetic_heading(m_n, np.eye(3), math.radians(-179.0), 0.03)
    assert meas.innovation[0] == pytest.approx(math.radians(2.0), abs=1e-12)


def _mag_innovation(m_b: FloatArray, C_c: FloatArray, decl: float) -> float:
    return float(aiding.magnetic_heading(m_b, C_c, decl, 0.03).innovation[0])


@pytest.mark.parametrize("seed", range(6))
def test_magnetic_heading_corrects_heading_only_with_the_exact_yaw_derivative(seed: int) -> None:
    rng = np.random.default_rng(seed)
    decl = rng.uniform(-0.3, 0.3)
    incl = rng.uniform(-1.2, 1.2)
    m_n = _field_enu(decl, incl)
    rpy = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(-np.pi, np.pi)])
    C_true = rot.euler_to_dcm(rpy)
    m_b = C_true.T @ m_n + rng.normal(0.0, 1e-7, 3)
    # A computed attitude away from the truth, then left perturbations of it by -delta
    # (what a phi error of +delta does): d innovation / d delta, numerically.
    C0 = _computed(C_true, rng.normal(0.0, 0.05, 3))
    meas = aiding.magnetic_heading(m_b, C0, decl, 0.03)
    step = 1e-6
    H_num = np.zeros(3)
    for i in range(3):
        d = np.zeros(3)
        d[i] = step
        H_num[i] = (
            _mag_innovation(m_b, _computed(C0, d), decl)
            - _mag_innovation(m_b, _computed(C0, -d), decl)
        ) / (2 * step)
    H = meas.H[0]
    assert H[8] == pytest.approx(H_num[2], rel=1e-6)  # the yaw error's, exact
    # Heading only: no tilt columns (the level is the accelerometer's), and the magnetic
    # reference's error enters like the yaw.
    np.testing.assert_array_equal(H[em.ATT][:2], 0.0)
    assert H[em.MAG_BIAS] == -1.0 and np.count_nonzero(H) == 2
    # The tilt does turn the projected field, by tan(I) per radian (I the field's dip in
    # the computed frame): that share of the heading error is counted in the reference's
    # sigma (alignment.Aligner), not fed to the tilt.
    m = C0 @ m_b
    assert np.linalg.norm(H_num[:2]) == pytest.approx(abs(m[2]) / np.hypot(m[0], m[1]), rel=1e-5)


def test_the_reference_error_estimate_shifts_magnetic_north() -> None:
    m_n = _field_enu(0.0, math.radians(60.0))
    C = rot.euler_to_dcm(np.array([0.0, 0.0, 0.4]))
    plain = aiding.magnetic_heading(C.T @ m_n, C, 0.0, 0.03)
    shifted = aiding.magnetic_heading(C.T @ m_n, C, 0.0, 0.03, mag_bias_rad=0.02)
    assert shifted.innovation[0] - plain.innovation[0] == pytest.approx(0.02, rel=1e-9)


def test_magnetic_heading_refuses_a_vertical_field() -> None:
    with pytest.raises(aiding.AidingError, match="vertical"):
        aiding.magnetic_heading(np.array([1e-9, 0.0, -5e-5]), np.eye(3), 0.0, 0.03)
    with pytest.raises(aiding.AidingError, match="vertical"):
        aiding.magnetic_heading(np.zeros(3), np.eye(3), 0.0, 0.03)


def test_bad_inputs_raise_aiding_error() -> None:
    with pytest.raises(aiding.AidingError, match="shape"):
        aiding.zero_velocity(np.zeros(2), 0.01)
    with pytest.raises(aiding.AidingError, match="sigma_m_s"):
        aiding.zero_velocity(np.zeros(3), 0.0)
    with pytest.raises(aiding.AidingError, match="n_states"):
        aiding.zero_velocity(np.zeros(3), 0.01, 9)
