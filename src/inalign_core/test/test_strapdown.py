"""Tests of the strapdown mechanization on exact IMU data with known solutions."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

from inalign_core import earth
from inalign_core import rotation as rot
from inalign_core.strapdown import (
    NavState,
    Strapdown,
    StrapdownError,
    integrate_increments,
    integrate_rates,
    rates_to_increments,
)
from inalign_core.types import FloatArray

LAT45 = math.radians(45.0)


def _attitude_error_rad(q: FloatArray, q_ref: FloatArray) -> FloatArray:
    """Rotation angle between attitudes, shape (...)."""
    d = rot.quat_to_rotvec(rot.quat_multiply(q, rot.quat_conjugate(q_ref)))
    angle: FloatArray = np.linalg.norm(d, axis=-1)
    return angle


def _stationary_imu(q_enu_flu: FloatArray, lat: float, h: float) -> tuple[FloatArray, FloatArray]:
    """Exact body rate and specific force of an IMU fixed to the Earth (Earth rate, gravity)."""
    C_bn = rot.quat_to_dcm(q_enu_flu).T
    return C_bn @ earth.earth_rate_enu(lat), C_bn @ -earth.gravity_enu(lat, h)


# --- stationary -------------------------------------------------------------------------


@pytest.mark.parametrize("rpy_deg", [(0.0, 0.0, 0.0), (10.0, -20.0, 135.0), (-170.0, 60.0, -45.0)])
def test_stationary_hour_at_45_degrees_stays_put(rpy_deg: tuple[float, float, float]) -> None:
    q0 = rot.euler_to_quat(*np.deg2rad(rpy_deg))
    w_b, f_b = _stationary_imu(q0, LAT45, 100.0)
    dt, n = 0.1, 36_000
    traj = integrate_increments(
        NavState(q0, np.zeros(3), LAT45, 0.3, 100.0),
        np.tile(w_b * dt, (n, 1)),
        np.tile(f_b * dt, (n, 1)),
        dt,
    )
    assert traj.q_enu_flu.shape == (n + 1, 4)
    assert traj.stamp_s[-1] == pytest.approx(3600.0)
    assert np.rad2deg(_attitude_error_rad(traj.q_enu_flu, q0)).max() < 1e-6
    assert np.abs(traj.v_enu).max() < 1e-6
    assert np.abs(traj.enu_m).max() < 1e-3


def test_stationary_hour_from_rates_with_irregular_stamps() -> None:
    q0 = rot.euler_to_quat(0.2, 0.1, -2.0)
    w_b, f_b = _stationary_imu(q0, LAT45, 0.0)
    n = 36_001
    rng = np.random.default_rng(0)
    stamps = 1000.0 + np.cumsum(rng.uniform(0.05, 0.15, n))
    traj = integrate_rates(
        NavState(q0, np.zeros(3), LAT45, 0.0, 0.0),
        stamps,
        np.tile(w_b, (n, 1)),
        np.tile(f_b, (n, 1)),
    )
    np.testing.assert_array_equal(traj.stamp_s, stamps)
    assert np.rad2deg(_attitude_error_rad(traj.q_enu_flu, q0)).max() < 1e-6
    assert np.abs(traj.v_enu).max() < 1e-6
    assert np.abs(traj.enu_m).max() < 1e-3


# --- transport rate and Coriolis ----------------------------------------------------------


def test_constant_eastward_drive_follows_the_parallel() -> None:
    # Level, heading east at 20 m/s along the 45° parallel: in ENU, v and the attitude are
    # constant, so the exact IMU output is constant too (ω_ib = ω_ie + ω_en, and f = the
    # Coriolis/centripetal reaction minus gravity).
    v = np.array([20.0, 0.0, 0.0])
    h = 50.0
    q0 = rot.euler_to_quat(0.0, 0.0, 0.0)
    C_bn = rot.quat_to_dcm(q0).T
    w_ie = earth.earth_rate_enu(LAT45)
    w_en = earth.transport_rate_enu(LAT45, h, v)
    f_n = np.cross(2 * w_ie + w_en, v) - earth.gravity_enu(LAT45, h)
    dt, n = 0.1, 36_000
    traj = integrate_increments(
        NavState(q0, v, LAT45, 0.0, h),
        np.tile(C_bn @ (w_ie + w_en) * dt, (n, 1)),
        np.tile(C_bn @ f_n * dt, (n, 1)),
        dt,
    )
    _, rn = earth.radii(LAT45)
    lon_true = v[0] * traj.stamp_s / ((float(rn) + h) * math.cos(LAT45))
    lla_true = np.column_stack([np.full(n + 1, LAT45), lon_true, np.full(n + 1, h)])
    assert np.abs(traj.v_enu - v).max() < 1e-6
    assert np.rad2deg(_attitude_error_rad(traj.q_enu_flu, q0)).max() < 1e-6
    enu_true = earth.lla_to_enu(lla_true, lla_true[0])
    assert np.abs(traj.enu_m - enu_true).max() < 1e-3
    assert traj.enu_m[-1, 0] == pytest.approx(72_000.0, rel=1e-3)


# --- coning -------------------------------------------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def _coning(t: FloatArray, beta: float, omega: float) -> tuple[FloatArray, FloatArray]:
    """Classic coning: attitude (..., 4) and body rate over the nav frame (..., 3)."""
    c, s = math.cos(beta / 2), math.sin(beta / 2)
    q = np.stack(
        [np.full_like(t, c), np.zeros_like(t), s * np.cos(omega * t), s * np.sin(omega * t)],
        axis=-1,
    )
    w = np.stack(
        [
            np.full_like(t, -2 * omega * s * s),
            -omega * math.sin(beta) * np.sin(omega * t),
            omega * math.sin(beta) * np.cos(omega * t),
        ],
        axis=-1,
    )
    return q, w


def test_coning_body_rate_is_the_derivative_of_the_attitude() -> None:
    # Guards the analytic reference itself: q' = ½ q ⊗ [0, ω].
    t = np.linspace(0.0, 1.0, 11)
    beta, omega, eps = 0.3, 5.0, 1e-6
    q, w = _coning(t, beta, omega)
    dq = (_coning(t + eps, beta, omega)[0] - _coning(t - eps, beta, omega)[0]) / (2 * eps)
    w_quat = np.concatenate([np.zeros((t.size, 1)), w], axis=-1)
    np.testing.assert_allclose(dq, 0.5 * rot.quat_multiply(q, w_quat), atol=1e-8)


def _exact_increments_fixed_point(
    t_edges: FloatArray, q_of_t: FloatArray, w_nb_of_t: FloatArray, lat: float, h: float
) -> tuple[FloatArray, FloatArray]:
    """Gauss-Legendre integrals of ω_ib and f over each interval, IMU turning at a fixed point.

    ``q_of_t`` and ``w_nb_of_t`` are given at the quadrature nodes, shape (N, 8, 4) / (N, 8, 3).
    """
    half = 0.5 * np.diff(t_edges)[:, None]
    C_bn = np.swapaxes(rot.quat_to_dcm(q_of_t), -1, -2)
    w_ib = w_nb_of_t + C_bn @ earth.earth_rate_enu(lat)
    f_b = C_bn @ -earth.gravity_enu(lat, h)
    dth = np.einsum("k,nkj->nj", _GL_W, w_ib) * half
    dv = np.einsum("k,nkj->nj", _GL_W, f_b) * half
    return dth, dv


def _quadrature_nodes(t_edges: FloatArray) -> FloatArray:
    """Gauss-Legendre nodes of each interval, shape (N, 8)."""
    mid = 0.5 * (t_edges[1:] + t_edges[:-1])
    half = 0.5 * np.diff(t_edges)
    nodes: FloatArray = mid[:, None] + half[:, None] * _GL_X[None, :]
    return nodes


def _coning_run(dt: float, duration_s: float) -> tuple[float, float]:
    """Largest attitude error (rad) and speed (m/s) over a coning run sampled at ``dt``."""
    beta, omega = math.radians(2.0), 2 * math.pi * 2.0  # 2° half-cone angle at 2 Hz
    n = round(duration_s / dt)
    t_edges: FloatArray = np.arange(n + 1, dtype=np.float64) * dt
    q_nodes, w_nodes = _coning(_quadrature_nodes(t_edges), beta, omega)
    dth, dv = _exact_increments_fixed_point(t_edges, q_nodes, w_nodes, LAT45, 0.0)
    q_true, _ = _coning(t_edges, beta, omega)
    traj = integrate_increments(NavState(q_true[0], np.zeros(3), LAT45, 0.0, 0.0), dth, dv, dt)
    err = _attitude_error_rad(traj.q_enu_flu, q_true)
    return float(err.max()), float(np.linalg.norm(traj.v_enu, axis=1).max())


def test_coning_motion_reproduces_the_analytic_attitude() -> None:
    err_rad, speed = _coning_run(0.01, 60.0)
    # Without the coning correction the attitude drifts Ω(1 - cos β)(Ωdt)²/6 ≈ 2e-5 rad/s,
    # i.e. 1.2e-3 rad here; Savage's two-sample correction leaves a 4th-order residual.
    assert err_rad < 1e-5
    # Gravity turning in the body frame must not leak into velocity beyond what the residual
    # tilt explains (g · err · T ≈ 2e-3 m/s).
    assert speed < 3e-3


def test_coning_residual_converges_at_fourth_order() -> None:
    coarse, _ = _coning_run(0.01, 30.0)
    fine, _ = _coning_run(0.005, 30.0)
    # Halving the step: a 4th-order residual shrinks 16 times, an uncorrected one 4 times.
    assert coarse / fine > 12.0


# --- sculling against an independent ODE solution ----------------------------------------


def _reference_solution(
    w_b: Callable[[float], tuple[float, float, float]],
    f_b: Callable[[float], tuple[float, float, float]],
    y0: FloatArray,
    duration_s: float,
) -> FloatArray:
    """Solve the continuous ENU navigation equations with DOP853 (tight tolerances).

    State ``[q(4), v_enu(3), lat, lon, h]``; q' = ½ q⊗ω_ib - ½ ω_in⊗q,
    v' = C f - (2ω_ie + ω_en) × v + g, and the geodetic position rates (Groves §5.4).
    """
    a, e2, om = earth.A, earth.E2, earth.OMEGA_E

    def rhs(t: float, y: FloatArray) -> list[float]:
        q0, q1, q2, q3, ve, vn, vu, lat, _, h = (float(x) for x in y)
        wx, wy, wz = w_b(t)
        fx, fy, fz = f_b(t)
        sl, cl = math.sin(lat), math.cos(lat)
        w2 = 1.0 - e2 * sl * sl
        rn = a / math.sqrt(w2)
        rm = rn * (1.0 - e2) / w2
        ie_n, ie_u = om * cl, om * sl
        en_e, en_n = -vn / (rm + h), ve / (rn + h)
        en_u = en_n * sl / cl
        ie, iu, ii = en_e, ie_n + en_n, ie_u + en_u  # ω_in
        # ½ q ⊗ [0, ω_b] - ½ [0, ω_in] ⊗ q
        dq = (
            0.5 * (-q1 * wx - q2 * wy - q3 * wz) - 0.5 * (-ie * q1 - iu * q2 - ii * q3),
            0.5 * (q0 * wx + q2 * wz - q3 * wy) - 0.5 * (ie * q0 + iu * q3 - ii * q2),
            0.5 * (q0 * wy - q1 * wz + q3 * wx) - 0.5 * (-ie * q3 + iu * q0 + ii * q1),
            0.5 * (q0 * wz + q1 * wy - q2 * wx) - 0.5 * (ie * q2 - iu * q1 + ii * q0),
        )
        C = rot.quat_to_dcm(np.array([q0, q1, q2, q3]))
        f_n = C @ np.array([fx, fy, fz])
        c = (en_e, 2 * ie_n + en_n, 2 * ie_u + en_u)
        g = float(earth.gravity(lat, h))
        return [
            *dq,
            float(f_n[0]) - (c[1] * vu - c[2] * vn),
            float(f_n[1]) - (c[2] * ve - c[0] * vu),
            float(f_n[2]) - (c[0] * vn - c[1] * ve) - g,
            vn / (rm + h),
            ve / ((rn + h) * cl),
            vu,
        ]

    sol = solve_ivp(rhs, (0.0, duration_s), y0, method="DOP853", rtol=1e-12, atol=1e-13)
    assert sol.success
    end: FloatArray = sol.y[:, -1]
    return end


_SCULL_A, _SCULL_B, _SCULL_W = 0.1, 5.0, 2 * math.pi * 5.0  # rad, m/s², rad/s
_SCULL_T = 10.0


def _scull_rate(t: float) -> tuple[float, float, float]:
    return (_SCULL_A * _SCULL_W * math.cos(_SCULL_W * t), 0.0, 0.0)


def _scull_force(t: float) -> tuple[float, float, float]:
    return (0.0, _SCULL_B * math.sin(_SCULL_W * t), 9.8)


def _scull_increments(dt: float) -> tuple[FloatArray, FloatArray]:
    n = round(_SCULL_T / dt)
    t = np.arange(n + 1, dtype=np.float64) * dt
    dth = np.zeros((n, 3))
    dth[:, 0] = _SCULL_A * np.diff(np.sin(_SCULL_W * t))
    dv = np.zeros((n, 3))
    dv[:, 1] = -_SCULL_B / _SCULL_W * np.diff(np.cos(_SCULL_W * t))
    dv[:, 2] = 9.8 * dt
    return dth, dv


def test_classic_sculling_matches_the_continuous_solution() -> None:
    # Roll oscillation in phase with a lateral acceleration: the rectified specific force
    # ½AB drives the vertical velocity to about 2.2 m/s in 10 s; the sculling term captures it.
    q0 = rot.euler_to_quat(0.0, 0.0, 0.4)
    start = NavState(q0, np.zeros(3), LAT45, 0.0, 0.0)
    truth = _reference_solution(
        _scull_rate, _scull_force, np.r_[q0, np.zeros(3), LAT45, 0.0, 0.0], _SCULL_T
    )
    assert truth[6] > 2.0
    errors = []
    for dt in (0.01, 0.005):
        traj = integrate_increments(start, *_scull_increments(dt), dt)
        q_true = truth[0:4] / np.linalg.norm(truth[0:4])
        assert float(_attitude_error_rad(traj.q_enu_flu[-1], q_true)) < 1e-9
        errors.append(float(np.abs(traj.v_enu[-1] - truth[4:7]).max()))
        np.testing.assert_allclose(traj.lla[-1, 2], truth[9], atol=1e-2)
    # Without the sculling term the error is 0.04 m/s here (2nd order); with it, 4th order.
    assert errors[0] < 2e-3
    assert errors[0] / errors[1] > 8.0


# --- Schuler ------------------------------------------------------------------------------


def _tilted_static_run(lat: float, tilt_rv: list[float], hours: float) -> tuple[FloatArray, ...]:
    q_true = rot.euler_to_quat(0.0, 0.0, 0.3)
    w_b, f_b = _stationary_imu(q_true, lat, 0.0)
    dt = 0.1
    n = round(hours * 3600 / dt)
    q0 = rot.quat_multiply(rot.rotvec_to_quat(tilt_rv), q_true)
    traj = integrate_increments(
        NavState(q0, np.zeros(3), lat, 0.0, 0.0),
        np.tile(w_b * dt, (n, 1)),
        np.tile(f_b * dt, (n, 1)),
        dt,
        hold_height=True,
    )
    return traj.stamp_s, traj.v_enu


def test_tilt_makes_velocity_oscillate_with_the_schuler_period() -> None:
    # At the equator a tilt about north stays in the east Schuler loop (no Foucault coupling).
    tilt = 1e-4
    t, v = _tilted_static_run(0.0, [0.0, tilt, 0.0], hours=4.0)
    ve = v[:, 0]
    i = np.nonzero(np.diff(np.sign(ve[1:])) != 0)[0] + 1
    crossings = t[i] - ve[i] * (t[i + 1] - t[i]) / (ve[i + 1] - ve[i])
    assert crossings.size >= 4
    period_s = 2.0 * float(np.mean(np.diff(crossings)))
    assert period_s / 60.0 == pytest.approx(84.4, rel=0.01)
    g = float(earth.gravity(0.0, 0.0))
    omega_s = math.sqrt(g / earth.A)
    assert period_s == pytest.approx(2 * math.pi / omega_s, rel=1e-4)
    # Amplitude of the velocity error: g·tilt/ω_s.
    assert float(np.abs(ve).max()) == pytest.approx(g * tilt / omega_s, rel=1e-3)
    assert float(np.abs(v[:, 1]).max()) < 1e-6


def test_schuler_oscillation_precesses_at_the_foucault_rate_at_45_degrees() -> None:
    # v_E + i v_N = A sin(ω_s t) exp(-i Ω sinL t) + slow terms: two lines at ω_s ∓ Ω sinL.
    t, v = _tilted_static_run(LAT45, [1e-4, 0.0, 0.0], hours=4.0)
    ts = t[::200]
    vc = (v[::200, 0] + 1j * v[::200, 1]).astype(np.complex128)
    tn = ts / ts[-1]

    def misfit(w: FloatArray) -> float:
        M = np.column_stack(
            [np.exp(1j * w[0] * ts), np.exp(-1j * w[1] * ts), np.ones_like(ts), tn, tn**2, tn**3]
        )
        coef, *_ = np.linalg.lstsq(M, vc, rcond=None)
        return float(np.sum(np.abs(M @ coef - vc) ** 2))

    rm, rn = earth.radii(LAT45)
    omega_s = math.sqrt(float(earth.gravity(LAT45, 0.0)) / math.sqrt(float(rm) * float(rn)))
    grid = np.linspace(0.92 * omega_s, 1.08 * omega_s, 9)
    start = min((misfit(np.array([a, b])), a, b) for a in grid for b in grid)
    fit = minimize(misfit, [start[1], start[2]], method="Nelder-Mead", options={"xatol": 1e-10})
    w1, w2 = fit.x
    assert 2 * math.pi / (0.5 * (w1 + w2)) / 60 == pytest.approx(84.4, rel=0.01)
    assert 0.5 * (w1 + w2) == pytest.approx(omega_s, rel=0.005)
    assert 0.5 * (w2 - w1) == pytest.approx(earth.OMEGA_E * math.sin(LAT45), rel=0.02)


# --- interfaces ---------------------------------------------------------------------------


def _random_motion(n: int, seed: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    rng = np.random.default_rng(seed)
    dt = rng.uniform(0.005, 0.015, n)
    dth = rng.normal(0.0, 0.01, (n, 3))
    dv = rng.normal(0.0, 0.05, (n, 3)) + np.array([0.0, 0.0, 9.8]) * dt[:, None]
    return dth, dv, dt


def test_streaming_updates_match_the_batch() -> None:
    dth, dv, dt = _random_motion(500, seed=1)
    q0 = rot.euler_to_quat(0.1, 0.2, 0.3)
    batch = integrate_increments(
        NavState(q0, np.array([1.0, 2.0, 0.1]), 0.5, 0.1, 10.0), dth, dv, dt
    )
    sd = Strapdown(q0, [1.0, 2.0, 0.1], 0.5, 0.1, 10.0)
    for k in range(dth.shape[0]):
        sd.update(dth[k], dv[k], float(dt[k]))
    np.testing.assert_allclose(sd.q_enu_flu, batch.q_enu_flu[-1], atol=1e-15)
    np.testing.assert_allclose(sd.v_enu, batch.v_enu[-1], atol=1e-12)
    np.testing.assert_allclose(sd.lla, batch.lla[-1], atol=1e-12)
    np.testing.assert_allclose(sd.enu_m, batch.enu_m[-1], atol=1e-6)
    assert sd.stamp_s == pytest.approx(batch.stamp_s[-1])


def test_streaming_rates_match_the_batch_and_the_increments() -> None:
    rng = np.random.default_rng(2)
    n = 300
    stamps = 5.0 + np.cumsum(rng.uniform(0.005, 0.015, n))
    gyro = rng.normal(0, 0.5, (n, 3))
    accel = rng.normal(0, 1.0, (n, 3)) + np.array([0.0, 0.0, 9.8])
    state = NavState(np.array([1.0, 0, 0, 0]), np.zeros(3), 0.7, 0.0, 0.0)
    batch = integrate_rates(state, stamps, gyro, accel)
    sd = Strapdown.from_state(state)
    for k in range(n):
        sd.update_rates(float(stamps[k]), gyro[k], accel[k])
    np.testing.assert_allclose(sd.q_enu_flu, batch.q_enu_flu[-1], atol=1e-15)
    np.testing.assert_allclose(sd.v_enu, batch.v_enu[-1], atol=1e-12)
    assert sd.stamp_s == stamps[-1]
    dth, dv, dt = rates_to_increments(stamps, gyro, accel)
    np.testing.assert_allclose(dth[0], 0.5 * (gyro[0] + gyro[1]) * (stamps[1] - stamps[0]))
    again = integrate_increments(state, dth, dv, dt, stamp0_s=float(stamps[0]))
    np.testing.assert_allclose(again.v_enu, batch.v_enu, atol=1e-15)
    np.testing.assert_allclose(again.stamp_s, batch.stamp_s)


def test_hold_height_keeps_height_and_zeroes_vertical_velocity() -> None:
    dth, dv, dt = _random_motion(200, seed=3)
    traj = integrate_increments(
        NavState(np.array([1.0, 0, 0, 0]), np.zeros(3), 0.3, 0.0, 123.0),
        dth,
        dv,
        dt,
        hold_height=True,
    )
    np.testing.assert_array_equal(traj.lla[:, 2], 123.0)
    np.testing.assert_array_equal(traj.v_enu[1:, 2], 0.0)


def test_apply_correction_removes_known_errors() -> None:
    q_true = rot.euler_to_quat(0.1, -0.2, 1.0)
    phi = np.array([1e-3, -2e-3, 5e-3])
    # Computed attitude per the phi-angle convention: C_true = (I + [phi×]) C_computed.
    q_comp = rot.quat_multiply(rot.rotvec_to_quat(-phi), q_true)
    C_true, C_comp = rot.quat_to_dcm(q_true), rot.quat_to_dcm(q_comp)
    np.testing.assert_allclose(C_true, (np.eye(3) + rot.skew(phi)) @ C_comp, atol=1e-4)
    lla_true = np.array([LAT45, 0.2, 30.0])
    dpos = np.array([3.0, -4.0, 0.5])
    lla_comp = earth.enu_to_lla(dpos, lla_true)
    v_true, dv = np.array([1.0, 2.0, 3.0]), np.array([0.1, -0.2, 0.05])
    sd = Strapdown(q_comp, v_true + dv, *lla_comp, lla0=lla_true)
    sd.apply_correction(dpos, dv, phi)
    assert float(_attitude_error_rad(sd.q_enu_flu, q_true)) < 1e-15
    np.testing.assert_allclose(sd.v_enu, v_true, atol=1e-15)
    np.testing.assert_allclose(sd.enu_m, 0.0, atol=1e-5)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda sd: sd.update([0, 0, 0], [0, 0, 0], 0.0), "dt_s must be finite and > 0"),
        (lambda sd: sd.update([0, math.nan, 0], [0, 0, 0], 0.01), "dtheta_rad must be finite"),
        (lambda sd: sd.update([0, 0], [0, 0, 0], 0.01), r"dtheta_rad must have shape \(3,\)"),
        (
            lambda sd: sd.integrate(np.zeros((3, 3)), np.zeros((3, 3)), [0.1, -0.1, 0.1]),
            "dt_s must be finite and > 0; row 1",
        ),
        (lambda sd: sd.integrate(np.zeros((3, 3)), np.zeros((2, 3)), 0.1), "same shape"),
        (
            lambda sd: sd.integrate_rates([0.0, 0.1, 0.1], np.zeros((3, 3)), np.zeros((3, 3))),
            "stamp differences must be finite and > 0; row 1",
        ),
        (
            lambda sd: sd.integrate(np.full((2, 3), np.inf), np.zeros((2, 3)), 0.1),
            "dtheta_rad has a non-finite value at row 0",
        ),
    ],
)
def test_bad_input_is_rejected_with_a_clear_error(call: object, message: str) -> None:
    sd = Strapdown([1.0, 0, 0, 0], [0, 0, 0], 0.5, 0.0, 0.0)
    with pytest.raises(StrapdownError, match=message):
        call(sd)  # type: ignore[operator]


def test_repeated_rate_stamp_is_rejected_and_state_kept() -> None:
    sd = Strapdown([1.0, 0, 0, 0], [0, 0, 0], 0.5, 0.0, 0.0)
    sd.update_rates(1.0, [0, 0, 0], [0, 0, 9.8])
    sd.update_rates(1.1, [0, 0, 0], [0, 0, 9.8])
    before = sd.state
    with pytest.raises(StrapdownError, match="stamp_s must increase"):
        sd.update_rates(1.1, [0, 0, 0], [0, 0, 9.8])
    np.testing.assert_array_equal(sd.v_enu, before.v_enu)
    sd.update_rates(1.2, [0, 0, 0], [0, 0, 9.8])  # continues from the last good sample
    assert sd.stamp_s == 1.2


def test_streaming_continues_a_batch_of_rates_seamlessly() -> None:
    rng = np.random.default_rng(4)
    n = 200
    stamps = np.cumsum(rng.uniform(0.005, 0.015, n))
    gyro = rng.normal(0, 0.5, (n, 3))
    accel = rng.normal(0, 1.0, (n, 3))
    state = NavState(np.array([1.0, 0, 0, 0]), np.zeros(3), 0.7, 0.0, 0.0)
    whole = integrate_rates(state, stamps, gyro, accel)
    sd = Strapdown.from_state(state)
    sd.integrate_rates(stamps[:120], gyro[:120], accel[:120])
    for k in range(120, n):
        sd.update_rates(float(stamps[k]), gyro[k], accel[k])
    np.testing.assert_allclose(sd.q_enu_flu, whole.q_enu_flu[-1], atol=1e-15)
    np.testing.assert_allclose(sd.v_enu, whole.v_enu[-1], atol=1e-12)


def test_forget_history_restarts_coning_and_sculling_memory() -> None:
    dth, dv, dt = _random_motion(50, seed=5)
    sd = Strapdown([1.0, 0, 0, 0], [0, 0, 0], 0.5, 0.0, 0.0)
    sd.integrate(dth[:40], dv[:40], dt[:40])
    fresh = Strapdown.from_state(sd.state)
    sd.forget_history()
    sd.integrate(dth[40:], dv[40:], dt[40:])
    fresh.integrate(dth[40:], dv[40:], dt[40:])
    np.testing.assert_array_equal(sd.q_enu_flu, fresh.q_enu_flu)
    np.testing.assert_array_equal(sd.v_enu, fresh.v_enu)
