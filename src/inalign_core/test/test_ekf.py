"""Tests of the error-state EKF: update algebra, gating, feedback signs, long-run covariance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inalign_core import aiding, earth, ekf
from inalign_core import error_model as em
from inalign_core import rotation as rot
from inalign_core.imu import NoiseModel
from inalign_core.types import FloatArray


def _random_spd(n: int, rng: np.random.Generator) -> FloatArray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def _measurement(H: FloatArray, R: FloatArray, z: FloatArray) -> aiding.Measurement:
    return aiding.Measurement("test", z, H, R)


def test_repeated_scalar_observations_match_the_closed_form_variance() -> None:
    # A random constant observed n times with noise variance r: P_n = 1 / (1/P0 + n/r).
    P0, r = 4.0, 0.25
    f = ekf.ErrorStateEkf(np.array([[P0]]))
    for _ in range(10):
        f.update(_measurement(np.array([[1.0]]), np.array([[r]]), np.array([0.1])))
    assert f.P[0, 0] == pytest.approx(1.0 / (1.0 / P0 + 10 / r), rel=1e-12)


def test_update_equals_the_information_form_posterior() -> None:
    rng = np.random.default_rng(1)
    n = em.N_BASE
    P0 = _random_spd(n, rng)
    H = rng.normal(size=(3, n))
    R = _random_spd(3, rng)
    z = rng.normal(size=3)
    f = ekf.ErrorStateEkf(P0)
    result = f.update(_measurement(H, R, z), gate=False)
    R_inv = np.linalg.inv(R)
    P_post = np.linalg.inv(np.linalg.inv(P0) + H.T @ R_inv @ H)
    np.testing.assert_allclose(f.P, P_post, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f.x, P_post @ H.T @ R_inv @ z, rtol=1e-9, atol=1e-12)
    S = H @ P0 @ H.T + R
    assert result.nis == pytest.approx(float(z @ np.linalg.solve(S, z)), rel=1e-12)
    assert result.accepted


def test_update_with_correlated_noise_equals_gaussian_conditioning() -> None:
    # Error e and measurement noise v jointly Gaussian with E[e v^T] = M; z = H e + v.
    # Conditioning gives mean (P H^T + M) S^-1 z and covariance P - (P H^T + M) S^-1 (.)^T
    # with S = H P H^T + H M + M^T H^T + R.
    rng = np.random.default_rng(9)
    n, m = em.N_BASE, 3
    joint = _random_spd(n + m, rng)
    P0, M, R = joint[:n, :n], joint[:n, n:], joint[n:, n:]
    H = rng.normal(size=(m, n))
    z = rng.normal(size=m)
    f = ekf.ErrorStateEkf(P0)
    f.predict(np.eye(n), np.zeros((n, n)))
    f.update(aiding.Measurement("corr", z, H, R, M), gate=False)
    S = H @ P0 @ H.T + H @ M + M.T @ H.T + R
    G = P0 @ H.T + M
    np.testing.assert_allclose(f.x, G @ np.linalg.solve(S, z), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f.P, P0 - G @ np.linalg.solve(S, G.T), rtol=1e-8, atol=1e-10)
    # The correlation is with the last prediction's noise: only the first update may use it.
    with pytest.raises(ekf.EkfError, match="first update after a predict"):
        f.update(aiding.Measurement("corr", z, H, R, M), gate=False)


def test_gate_thresholds_are_the_published_chi_square_quantiles() -> None:
    f = ekf.ErrorStateEkf(np.eye(3), gate_probability=0.9999)
    # chi-square table, P = 0.9999: 15.137 (1 dof), 18.421 (2 dof), 21.108 (3 dof).
    assert f.gate_threshold(1) == pytest.approx(15.137, abs=1e-3)
    assert f.gate_threshold(2) == pytest.approx(18.421, abs=1e-3)
    assert f.gate_threshold(3) == pytest.approx(21.108, abs=1e-3)


def test_gate_rejects_the_expected_fraction_of_consistent_measurements() -> None:
    rng = np.random.default_rng(7)
    n_trials = 20000
    P0 = np.diag([1.0, 2.0, 0.5])
    R = np.eye(3) * 0.1
    S = P0 + R
    L = np.linalg.cholesky(S)
    f = ekf.ErrorStateEkf(P0, gate_probability=0.95)
    rejected = 0
    for _ in range(n_trials):
        f.P = P0.copy()
        f.reset_state()
        if not f.update(_measurement(np.eye(3), R, L @ rng.normal(size=3))).accepted:
            rejected += 1
    # 5 % expected; binomial sigma = sqrt(0.05 * 0.95 / n) = 0.15 %.
    assert rejected / n_trials == pytest.approx(0.05, abs=0.006)
    assert f.rejected["test"] == rejected
    assert f.accepted["test"] == n_trials - rejected


def test_rejected_measurement_leaves_the_filter_unchanged() -> None:
    P0 = np.eye(em.N_BASE)
    f = ekf.ErrorStateEkf(P0)
    outlier = aiding.zero_velocity(np.array([100.0, 0.0, 0.0]), 0.01)
    result = f.update(outlier)
    assert not result.accepted
    assert result.nis > result.threshold
    np.testing.assert_array_equal(f.P, P0)
    np.testing.assert_array_equal(f.x, 0.0)
    assert f.rejected == {"zupt": 1}


def test_correct_attitude_removes_a_phi_error_exactly() -> None:
    rng = np.random.default_rng(2)
    q_true = rot.euler_to_quat(0.3, -0.4, 2.0)
    phi = rng.normal(0.0, 0.2, 3)
    # Computed attitude with C_true = exp([phi x]) C_computed.
    q_computed = rot.quat_multiply(rot.rotvec_to_quat(-phi), q_true)
    q_fixed = ekf.correct_attitude(q_computed, phi)
    np.testing.assert_allclose(rot.quat_to_dcm(q_fixed), rot.quat_to_dcm(q_true), atol=1e-14)


def test_feed_back_restores_the_true_state_from_a_known_error() -> None:
    lat, lon, h = math.radians(48.0), math.radians(11.0), 520.0
    q_true = rot.euler_to_quat(0.1, 0.2, -1.0)
    v_true = np.array([3.0, -1.0, 0.2])
    bg_true = np.array([1e-3, -2e-3, 5e-4])
    ba_true = np.array([0.05, -0.02, 0.03])
    x = np.zeros(em.N_BASE)
    x[em.POS] = [2.0, -3.0, 0.5]
    x[em.VEL] = [0.1, 0.05, -0.02]
    x[em.ATT] = [0.01, -0.02, 0.05]
    x[em.GYRO_BIAS] = [2e-4, -1e-4, 3e-4]
    x[em.ACCEL_BIAS] = [0.01, 0.02, -0.01]
    rm, rn = (float(r) for r in earth.radii(lat))
    state = ekf.CorrectedState(
        q_enu_flu=rot.quat_multiply(rot.rotvec_to_quat(-x[em.ATT]), q_true),
        v_enu_m_s=v_true + x[em.VEL],
        lat_rad=lat + x[1] / (rm + h),
        lon_rad=lon + x[0] / ((rn + h) * math.cos(lat)),
        h_m=h + x[2],
        gyro_bias_rad_s=bg_true - x[em.GYRO_BIAS],
        accel_bias_m_s2=ba_true - x[em.ACCEL_BIAS],
    )
    ekf.feed_back(x, state)
    np.testing.assert_allclose(
        rot.quat_to_dcm(state.q_enu_flu), rot.quat_to_dcm(q_true), atol=1e-14
    )
    np.testing.assert_allclose(state.v_enu_m_s, v_true, atol=1e-15)
    enu = earth.lla_to_enu(
        np.array([state.lat_rad, state.lon_rad, state.h_m]), np.array([lat, lon, h])
    )
    np.testing.assert_allclose(enu, 0.0, atol=1e-5)
    np.testing.assert_allclose(state.gyro_bias_rad_s, bg_true, atol=1e-18)
    np.testing.assert_allclose(state.accel_bias_m_s2, ba_true, atol=1e-16)


def test_covariance_stays_symmetric_positive_definite_over_a_million_steps() -> None:
    # 10^6 filter steps at 100 Hz (2.8 h) on a static unit with GX2 noise: predict every
    # step, ZUPT every 20th, ZARU every 100th, magnetometer heading every 200th.
    noise = NoiseModel.gx2()
    model = em.ErrorModel(em.ProcessNoise.from_noise_model(noise))
    lat = math.radians(45.0)
    C = rot.euler_to_dcm(np.array([0.02, -0.01, 0.8]))
    g = float(earth.gravity(lat, 0.0))
    F = model.system_matrix(C, np.array([0.0, 0.0, g]), np.zeros(3), lat, 0.0)
    Phi, Qd = em.discretize(F, model.noise_density(C), 0.01)
    P0 = np.diag(
        np.r_[
            np.full(3, 1e-2),
            np.full(3, 1e-4),
            np.array([1e-4, 1e-4, 1e-2]),
            noise.gyro_bias_sigma_rad_s**2,
            noise.accel_bias_sigma_m_s2**2,
        ]
    )
    f = ekf.ErrorStateEkf(P0)
    zupt = aiding.zero_velocity(np.zeros(3), 0.01)
    gyro_rest = C.T @ earth.earth_rate_enu(lat)
    zaru = aiding.zero_angular_rate(gyro_rest, C, lat, float(noise.gyro_white_std_rad_s(0.01)[0]))
    m_b = C.T @ np.array([0.0, 2e-5, -4.5e-5])
    mag = aiding.magnetic_heading(m_b, C, 0.0, math.radians(3.0))
    n_steps = 1_000_000
    min_eig = math.inf
    for k in range(1, n_steps + 1):
        f.predict(Phi, Qd)
        if k % 20 == 0:
            if k % 100 == 0:
                f.update(zaru)
            f.update(zupt)
            if k % 200 == 0:
                f.update(mag)
            f.reset_state()
        if k % 100_000 in (0, 5):  # after an update, and after predictions only
            assert np.array_equal(f.P, f.P.T)
            min_eig = min(min_eig, float(np.linalg.eigvalsh(f.P)[0]))
            np.linalg.cholesky(f.P)
    assert min_eig > 0.0
    assert sum(f.rejected.values()) == 0
    # The vertical accelerometer bias is observed; the horizontal ones are not (tilt takes
    # them): their variance stays at the prior (within the random-walk growth).
    sd = np.sqrt(np.diag(f.P))
    sigma_ba = noise.accel_bias_sigma_m_s2
    assert sd[em.ACCEL_BIAS][2] < 0.05 * sigma_ba[2]
    np.testing.assert_array_less(0.95 * sigma_ba[:2], sd[em.ACCEL_BIAS][:2])


def test_invalid_covariances_and_measurements_raise_ekf_error() -> None:
    with pytest.raises(ekf.EkfError, match="positive definite"):
        ekf.ErrorStateEkf(np.diag([1.0, -1.0]))
    with pytest.raises(ekf.EkfError, match="symmetric"):
        ekf.ErrorStateEkf(np.array([[1.0, 0.5], [0.0, 1.0]]))
    f = ekf.ErrorStateEkf(np.eye(em.N_BASE))
    with pytest.raises(ekf.EkfError, match="not finite"):
        f.update(aiding.zero_velocity(np.array([np.nan, 0.0, 0.0]), 0.01))
    with pytest.raises(ekf.EkfError, match="do not match"):
        f.update(aiding.zero_velocity(np.zeros(3), 0.01, em.N_WITH_SCALE))
