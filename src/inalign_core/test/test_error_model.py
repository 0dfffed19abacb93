"""Tests of the ENU phi-angle error model and its discretisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from inalign_core import earth, ekf
from inalign_core import error_model as em
from inalign_core import rotation as rot
from inalign_core.imu import NoiseModel, gauss_markov_discrete
from inalign_core.strapdown import Strapdown
from inalign_core.types import FloatArray


def van_loan(F: FloatArray, Qc: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact ``Phi = expm(F dt)`` and ``Qd = int_0^dt Phi(s) Qc Phi(s)^T ds`` (C. F. Van Loan,
    "Computing integrals involving the matrix exponential", IEEE TAC 23(3), 1978): the
    reference the series are tested against."""
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -F
    M[:n, n:] = Qc
    M[n:, n:] = F.T
    E = scipy.linalg.expm(M * dt)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, 0.5 * (Qd + Qd.T)


def _model(
    *, scale_factors: bool = False, bias_model: em.BiasModel = "random_walk"
) -> em.ErrorModel:
    noise = em.ProcessNoise.from_noise_model(NoiseModel.gx2())
    return em.ErrorModel(noise, scale_factors=scale_factors, bias_model=bias_model)


# --- an independent nonlinear model: the ENU mechanization equations ---------------------


def _nav_rates(
    C: FloatArray, v: FloatArray, lat: float, h: float, w_b: FloatArray, f_b: FloatArray
) -> tuple[FloatArray, FloatArray, float, float, float]:
    """Time derivatives of C_nb, v, lat, lon, h (Titterton & Weston eq. 3.17, 3.22)."""
    rm, rn = (float(r) for r in earth.radii(lat))
    w_ie = earth.earth_rate_enu(lat)
    w_en = earth.transport_rate_enu(lat, h, v)
    C_dot = C @ rot.skew(w_b) - rot.skew(w_ie + w_en) @ C
    v_dot = C @ f_b - np.cross(2.0 * w_ie + w_en, v) + earth.gravity_enu(lat, h)
    return C_dot, v_dot, v[1] / (rm + h), v[0] / ((rn + h) * math.cos(lat)), float(v[2])


def _error_rate(
    x: FloatArray,
    C: FloatArray,
    v: FloatArray,
    lat: float,
    h: float,
    w_b: FloatArray,
    f_b: FloatArray,
) -> FloatArray:
    """d/dt of the error state, from the true and the perturbed (computed) solutions.

    The computed solution is built from the error definitions: dN = (rm + h) dlat,
    dE = (rn + h) cos(lat) dlon, C_computed = exp(-[phi x]) C_true, corrected sensor
    = true + residual bias (+ diag(true) residual scale).
    """
    rm, rn = (float(r) for r in earth.radii(lat))
    lat_c = lat + x[1] / (rm + h)
    dlon = x[0] / ((rn + h) * math.cos(lat))
    h_c = h + x[2]
    v_c = v + x[3:6]
    C_c = rot.rotvec_to_dcm(-x[6:9]) @ C
    w_c = w_b + x[9:12]
    f_c = f_b + x[12:15]
    if x.shape[0] == em.N_WITH_SCALE:
        w_c = w_c + w_b * x[15:18]
        f_c = f_c + f_b * x[18:21]
    C_dot, v_dot, lat_dot, lon_dot, h_dot = _nav_rates(C, v, lat, h, w_b, f_b)
    Cc_dot, vc_dot, latc_dot, lonc_dot, hc_dot = _nav_rates(C_c, v_c, lat_c, h_c, w_c, f_c)
    eps = 1e-6
    drm = (float(earth.radii(lat + eps)[0]) - float(earth.radii(lat - eps)[0])) / (2 * eps)
    drn = (float(earth.radii(lat + eps)[1]) - float(earth.radii(lat - eps)[1])) / (2 * eps)
    out = np.zeros(x.shape[0])
    out[1] = (drm * lat_dot + h_dot) * (lat_c - lat) + (rm + h) * (latc_dot - lat_dot)
    k_e = (rn + h) * math.cos(lat)
    k_e_dot = (drn * lat_dot + h_dot) * math.cos(lat) - (rn + h) * math.sin(lat) * lat_dot
    out[0] = k_e_dot * dlon + k_e * (lonc_dot - lon_dot)
    out[2] = hc_dot - h_dot
    out[3:6] = vc_dot - v_dot
    # E = C_c C^T = exp(-[phi x]) => dE/dt = -[phi_dot x] to first order.
    E_dot = Cc_dot @ C.T + C_c @ C_dot.T
    A = 0.5 * (E_dot - E_dot.T)
    out[6:9] = -np.array([A[2, 1], A[0, 2], A[1, 0]])
    return out


@pytest.mark.parametrize("scale_factors", [False, True])
def test_system_matrix_matches_numerical_linearisation_of_the_mechanization(
    scale_factors: bool,
) -> None:
    model = _model(scale_factors=scale_factors)
    n = model.n_states
    C = rot.euler_to_dcm(np.array([0.3, -0.2, 2.0]))
    v = np.array([40.0, -25.0, 3.0])
    lat, h = 0.8, 500.0
    w_b = np.array([0.3, -0.1, 0.2])
    f_b = np.array([1.0, -2.0, 9.5])
    F = model.system_matrix(C, C @ f_b, v, lat, h, omega_ib_flu_rad_s=w_b, f_flu_m_s2=f_b)
    steps = np.r_[np.full(3, 10.0), np.full(3, 1e-2), np.full(3, 1e-5), np.full(3, 1e-5)]
    steps = np.r_[steps, np.full(3, 1e-4), np.full(n - 15, 1e-5)]
    F_num = np.zeros((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = steps[j]
        F_num[:, j] = (
            _error_rate(e, C, v, lat, h, w_b, f_b) - _error_rate(-e, C, v, lat, h, w_b, f_b)
        ) / (2.0 * steps[j])
    # Entries span 1e-12 (transport-rate terms) to 10 (specific force): compare each
    # relative to itself, with an absolute floor at the finite-difference noise: 1e-12,
    # and the rounding of the rates (their scale per row: position 50 m/s, velocity
    # 10 m/s², the rest 1) over the column's step, which differs with the host's BLAS.
    scale = np.r_[np.full(3, 50.0), np.full(3, 10.0), np.ones(n - 6)]
    floor = 1e-12 + 100.0 * np.finfo(float).eps * scale[:, None] / steps[None, :]
    np.testing.assert_array_less(np.abs(F - F_num), floor + 1e-3 * np.abs(F_num))


def test_static_error_dynamics_oscillate_at_the_schuler_frequency() -> None:
    lat = math.radians(45.0)
    C = rot.euler_to_dcm(np.array([0.0, 0.0, 0.3]))
    g = float(earth.gravity(lat, 0.0))
    F = _model().system_matrix(C, np.array([0.0, 0.0, g]), np.zeros(3), lat, 0.0)
    eig = np.linalg.eigvals(F[:9, :9])
    rm, rn = (float(r) for r in earth.radii(lat))
    w_schuler = math.sqrt(g / math.sqrt(rm * rn))  # 84.4 min period
    im = np.abs(eig.imag)
    # Earth rate splits the Schuler pair into sqrt(w_s^2 + w_f^2) +- w_f, with the
    # Foucault rate w_f = w_ie sin(lat) (Titterton & Weston §12.3.4).
    w_f = earth.OMEGA_E * math.sin(lat)
    for expected in (math.hypot(w_schuler, w_f) + w_f, math.hypot(w_schuler, w_f) - w_f):
        assert np.min(np.abs(im - expected)) < 0.05 * w_f
    # Vertical channel: the free-air gradient makes a real pair +-sqrt(2 g / R).
    w_vertical = math.sqrt(2.0 * g / math.sqrt(rm * rn))
    assert np.min(np.abs(eig.real - w_vertical)) < 0.01 * w_vertical


def _realistic_pair(moving: bool) -> tuple[FloatArray, FloatArray]:
    model = _model(scale_factors=False)
    C = rot.euler_to_dcm(np.array([0.1, -0.05, 1.2]))
    if moving:
        f_n = np.array([0.8, -0.5, 9.9])
        v = np.array([15.0, -4.0, 0.2])
    else:
        f_n = np.array([0.0, 0.0, 9.80])
        v = np.zeros(3)
    F = model.system_matrix(C, f_n, v, 0.7, 100.0)
    return F, model.noise_density(C)


def _max_rel_q_error(Qa: FloatArray, Qb: FloatArray) -> float:
    """Largest error of Qa against Qb, each entry relative to sqrt(Qb_ii Qb_jj) (states with
    no noise, zero in both, left out)."""
    d = np.sqrt(np.outer(np.diag(Qb), np.diag(Qb)))
    driven = d > 0.0
    assert np.all(Qa[~driven] == Qb[~driven])
    return float(np.max(np.abs(Qa - Qb)[driven] / d[driven]))


@pytest.mark.parametrize("moving", [False, True])
def test_second_order_series_matches_van_loan_at_the_filter_rate(moving: bool) -> None:
    F, Qc = _realistic_pair(moving)
    Phi, Qd = em.discretize(F, Qc, 0.01, order=2)
    Phi_ref, Qd_ref = van_loan(F, Qc, 0.01)
    assert np.max(np.abs(Phi - Phi_ref)) < 1e-5 * np.max(np.abs(Phi_ref))
    assert _max_rel_q_error(Qd, Qd_ref) < 1e-5


@pytest.mark.parametrize("moving", [False, True])
def test_third_order_series_matches_van_loan_over_one_second(moving: bool) -> None:
    F, Qc = _realistic_pair(moving)
    Phi, Qd = em.discretize(F, Qc, 1.0, order=3)
    Phi_ref, Qd_ref = van_loan(F, Qc, 1.0)
    assert np.max(np.abs(Phi - Phi_ref)) < 1e-4 * np.max(np.abs(Phi_ref))
    assert _max_rel_q_error(Qd, Qd_ref) < 1e-5
    # ... while the second-order series misses the position <- bias (g dt^3 / 6) chain.
    Phi2, _ = em.discretize(F, Qc, 1.0, order=2)
    assert np.max(np.abs(Phi2 - Phi_ref)) > 1e-2 * np.max(np.abs(Phi_ref))


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("dt", [1.7, 60.0, 3600.0])
def test_a_long_step_is_the_exact_solution_doubled_up(moving: bool, dt: float) -> None:
    # A gap in the data: one prediction over the whole of it (series of dt / 2^k doubled k
    # times) against the matrix exponential.
    F, Qc = _realistic_pair(moving)
    n = F.shape[0]
    Phi, Qd = np.empty((n, n)), np.empty((n, n))
    em.discretize_kernel(F, Qc, dt, Phi, Qd)
    Phi_ref, Qd_ref = van_loan(F, Qc, dt)
    # Each doubling adds the series' rounding: 12 of them over the hour.
    limit = 1e-4 if dt <= 60.0 else 5e-4
    assert np.max(np.abs(Phi - Phi_ref)) < 1e-5 * np.max(np.abs(Phi_ref))
    assert _max_rel_q_error(Qd, Qd_ref) < limit
    P = np.eye(n) * 1e-4
    P_ref = Phi_ref @ P @ Phi_ref.T + Qd_ref
    ekf.predict(P, F, Qc, dt)
    assert _max_rel_q_error(P, P_ref) < limit
    np.testing.assert_array_equal(P, P.T)


def test_van_loan_reproduces_the_exact_gauss_markov_discretisation() -> None:
    model = _model(bias_model="gauss_markov")
    noise = NoiseModel.gx2()
    F, Qc = _realistic_pair(moving=False)
    F[em.GYRO_BIAS, em.GYRO_BIAS] = model.system_matrix(
        np.eye(3), np.zeros(3), np.zeros(3), 0.7, 0.0
    )[em.GYRO_BIAS, em.GYRO_BIAS]
    Qc[em.GYRO_BIAS, em.GYRO_BIAS] = model.noise_density(np.eye(3))[em.GYRO_BIAS, em.GYRO_BIAS]
    dt = 7.0
    Phi, Qd = van_loan(F, Qc, dt)
    phi_ref, var_ref = gauss_markov_discrete(
        noise.gyro_bias_instability_rad_s, noise.gyro_bias_tau_s, dt
    )
    np.testing.assert_allclose(np.diag(Phi)[em.GYRO_BIAS], phi_ref, rtol=1e-12)
    np.testing.assert_allclose(np.diag(Qd)[em.GYRO_BIAS], var_ref, rtol=1e-10)


@pytest.mark.parametrize("dt", [0.01, 0.5])
def test_gyro_noise_cross_covariance_matches_the_exact_integral(dt: float) -> None:
    # E[w v^T] = (1/dt) int_0^dt expm(F s) ds G q, the integral from the block exponential
    # expm([[F, I], [0, 0]] dt) = [[expm(F dt), int_0^dt expm(F s) ds], [0, I]].
    model = _model()
    F, _ = _realistic_pair(moving=True)
    C = rot.euler_to_dcm(np.array([0.1, -0.05, 1.2]))
    n = F.shape[0]
    block = np.zeros((2 * n, 2 * n))
    block[:n, :n] = F
    block[:n, n:] = np.eye(n)
    integral = scipy.linalg.expm(block * dt)[:n, n:]
    Gq = np.zeros((n, 3))
    Gq[em.ATT] = -C * (NoiseModel.gx2().gyro_arw_rad_sqrt_s ** 2)[None, :]
    exact = integral @ Gq / dt
    M = model.gyro_noise_cross_covariance(F, C, dt)
    scale = np.max(np.abs(exact), axis=1, keepdims=True)
    rows = scale[:, 0] > 0.0
    np.testing.assert_allclose(M[rows] / scale[rows], exact[rows] / scale[rows], atol=1e-5)
    np.testing.assert_array_equal(M[~rows], 0.0)


def test_gauss_markov_bias_forgets_its_prior_but_random_walk_keeps_it() -> None:
    noise = NoiseModel.gx2()
    sigma0 = noise.accel_bias_sigma_m_s2[0]
    sigma_bi = noise.accel_bias_instability_m_s2[0]
    tau = noise.accel_bias_tau_s[0]
    out = {}
    models: tuple[em.BiasModel, ...] = ("random_walk", "gauss_markov")
    for bias_model in models:
        model = _model(bias_model=bias_model)
        F = model.system_matrix(np.eye(3), np.zeros(3), np.zeros(3), 0.7, 0.0)
        Qc = model.noise_density(np.eye(3))
        sub = em.ACCEL_BIAS
        Phi, Qd = van_loan(F[sub, sub], Qc[sub, sub], 1.0)
        P = np.eye(3) * sigma0**2
        for _ in range(1000):
            P = Phi @ P @ Phi.T + Qd
        out[bias_model] = math.sqrt(P[0, 0])
    # Gauss-Markov: after 10 tau the variance is the stationary sigma^2 of the instability.
    assert out["gauss_markov"] == pytest.approx(sigma_bi, rel=0.01)
    # Random walk with the same driving noise: prior plus 2 sigma^2 t / tau.
    assert out["random_walk"] == pytest.approx(
        math.sqrt(sigma0**2 + 2.0 * sigma_bi**2 * 1000.0 / tau), rel=1e-9
    )


def test_anisotropic_white_noise_is_rotated_into_the_navigation_frame() -> None:
    noise = em.ProcessNoise(
        gyro_arw_rad_sqrt_s=np.array([1e-3, 2e-3, 4e-3]),
        accel_vrw_m_s_sqrt_s=np.array([1e-2, 3e-2, 5e-2]),
    )
    model = em.ErrorModel(noise)
    C = rot.euler_to_dcm(np.array([0.4, -0.7, 2.1]))
    Q = model.noise_density(C)
    for block, psd in (
        (em.ATT, noise.gyro_arw_rad_sqrt_s**2),
        (em.VEL, noise.accel_vrw_m_s_sqrt_s**2),
    ):
        # The body axes (columns of C) are the eigenvectors, the per-axis PSDs the eigenvalues.
        for axis in range(3):
            np.testing.assert_allclose(
                Q[block, block] @ C[:, axis], psd[axis] * C[:, axis], atol=1e-18
            )


def test_invalid_noise_and_steps_raise_a_specific_error() -> None:
    with pytest.raises(em.ErrorModelError, match="gyro_arw_rad_sqrt_s"):
        em.ProcessNoise(
            gyro_arw_rad_sqrt_s=np.array([-1.0, 0.0, 0.0]), accel_vrw_m_s_sqrt_s=np.zeros(3)
        )
    with pytest.raises(em.ErrorModelError, match="tau"):
        em.ProcessNoise(
            gyro_arw_rad_sqrt_s=np.zeros(3),
            accel_vrw_m_s_sqrt_s=np.zeros(3),
            gyro_bias_tau_s=np.zeros(3),
        )
    F, Qc = _realistic_pair(moving=False)
    with pytest.raises(em.ErrorModelError, match="positive"):
        em.discretize(F, Qc, 0.0)
    with pytest.raises(em.ErrorModelError, match="bias_model"):
        em.ErrorModel(em.ProcessNoise.from_noise_model(NoiseModel.gx2()), bias_model="constant")  # type: ignore[arg-type]
    with pytest.raises(em.ErrorModelError, match="scale-factor"):
        _model(scale_factors=True).system_matrix(np.eye(3), np.zeros(3), np.zeros(3), 0.0, 0.0)


def test_predicted_errors_match_a_monte_carlo_of_the_nonlinear_strapdown() -> None:
    """200 free-inertial runs of 60 s (static unit, 10 Hz increments) with random initial
    attitude and velocity errors, random turn-on biases and white sensor noise: the spread
    of the strapdown's position, velocity and attitude errors must match the error model's
    propagated covariance within 15 %."""
    rng = np.random.default_rng(20240611)
    runs, rate, duration = 200, 10.0, 60.0
    n_inc = int(duration * rate)
    dt = 1.0 / rate
    arw = math.radians(0.5) / 60.0  # 0.5 deg/sqrt(h)
    vrw = 0.1 / 60.0  # 0.1 m/s/sqrt(h)
    sigma_bg = math.radians(36.0) / 3600.0  # 36 deg/h
    sigma_ba = 2e-3 * 9.80665  # 2 mg
    att_sd = np.radians([0.5, 0.5, 2.0])
    vel_sd = 0.05
    lat, lon, h = math.radians(45.0), math.radians(9.0), 100.0
    q_true = rot.euler_to_quat(0.02, -0.01, 0.7)
    C = rot.quat_to_dcm(q_true)
    g = float(earth.gravity(lat, h))
    w_b = C.T @ earth.earth_rate_enu(lat)
    f_b = C.T @ np.array([0.0, 0.0, g])

    errors = np.zeros((runs, 9))
    for run in range(runs):
        bg = rng.normal(0.0, sigma_bg, 3)
        ba = rng.normal(0.0, sigma_ba, 3)
        phi0 = rng.normal(0.0, att_sd)
        v0 = rng.normal(0.0, vel_sd, 3)
        dth = (w_b + bg) * dt + rng.normal(0.0, arw * math.sqrt(dt), (n_inc, 3))
        dv = (f_b + ba) * dt + rng.normal(0.0, vrw * math.sqrt(dt), (n_inc, 3))
        q0 = rot.quat_multiply(rot.rotvec_to_quat(-phi0), q_true)
        traj = Strapdown(q0, v0, lat, lon, h).integrate(dth, dv, dt)
        phi = rot.quat_to_rotvec(rot.quat_multiply(q_true, rot.quat_conjugate(traj.q_enu_flu[-1])))
        errors[run] = np.r_[traj.enu_m[-1], traj.v_enu[-1], phi]

    model = em.ErrorModel(
        em.ProcessNoise(gyro_arw_rad_sqrt_s=np.full(3, arw), accel_vrw_m_s_sqrt_s=np.full(3, vrw))
    )
    F = model.system_matrix(C, np.array([0.0, 0.0, g]), np.zeros(3), lat, h)
    Phi, Qd = em.discretize(F, model.noise_density(C), 1.0, order=3)
    P0 = np.diag(
        np.r_[
            np.full(3, 1e-12),
            np.full(3, vel_sd**2),
            att_sd**2,
            np.full(3, sigma_bg**2),
            np.full(3, sigma_ba**2),
            [1e-4],
        ]
    )
    for _ in range(int(duration)):
        ekf.predict_discrete(P0, Phi, Qd)
    predicted = np.sqrt(np.diag(P0)[:9])
    observed = np.sqrt(np.mean(errors**2, axis=0))
    # 200 runs estimate a standard deviation to about 5 % (1 sigma).
    np.testing.assert_allclose(observed / predicted, 1.0, atol=0.15)
