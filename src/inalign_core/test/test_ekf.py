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


def _update(
    P: FloatArray,
    H: FloatArray,
    R: FloatArray,
    z: FloatArray,
    M: FloatArray | None = None,
    gate: float = math.inf,
) -> tuple[int, float, FloatArray]:
    """One update of P (in place) by the compiled kernel; its outcome, NIS and the estimate."""
    x = np.zeros(P.shape[0])
    cross = np.zeros((P.shape[0], z.shape[0])) if M is None else M
    outcome, nis = ekf.update(P, x, H, R, z, cross, M is not None, gate, np.eye(3))
    return outcome, nis, x


def _apply(P: FloatArray, meas: aiding.Measurement, gate: float = math.inf) -> int:
    return _update(P, meas.H, meas.R, meas.innovation, gate=gate)[0]


def test_repeated_scalar_observations_match_the_closed_form_variance() -> None:
    # A random constant observed n times with noise variance r: P_n = 1 / (1/P0 + n/r).
    P0, r = 4.0, 0.25
    P = np.array([[P0]])
    for _ in range(10):
        _update(P, np.array([[1.0]]), np.array([[r]]), np.array([0.1]))
    assert P[0, 0] == pytest.approx(1.0 / (1.0 / P0 + 10 / r), rel=1e-12)


def test_update_equals_the_information_form_posterior() -> None:
    rng = np.random.default_rng(1)
    n = em.N_BASE
    P0 = _random_spd(n, rng)
    H = rng.normal(size=(3, n))
    R = _random_spd(3, rng)
    z = rng.normal(size=3)
    P = P0.copy()
    outcome, nis, x = _update(P, H, R, z)
    R_inv = np.linalg.inv(R)
    P_post = np.linalg.inv(np.linalg.inv(P0) + H.T @ R_inv @ H)
    np.testing.assert_allclose(P, P_post, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(x, P_post @ H.T @ R_inv @ z, rtol=1e-9, atol=1e-12)
    S = H @ P0 @ H.T + R
    assert nis == pytest.approx(float(z @ np.linalg.solve(S, z)), rel=1e-12)
    assert outcome == ekf.ACCEPTED


@pytest.mark.parametrize("m", [1, 2, 3])
def test_update_with_correlated_noise_equals_gaussian_conditioning(m: int) -> None:
    # Error e and measurement noise v jointly Gaussian with E[e v^T] = M; z = H e + v.
    # Conditioning gives mean (P H^T + M) S^-1 z and covariance P - (P H^T + M) S^-1 (.)^T
    # with S = H P H^T + H M + M^T H^T + R.
    rng = np.random.default_rng(9 + m)
    n = em.N_BASE
    joint = _random_spd(n + m, rng)
    P0, M, R = joint[:n, :n], joint[:n, n:], joint[n:, n:]
    H = rng.normal(size=(m, n))
    z = rng.normal(size=m)
    P = P0.copy()
    _, _, x = _update(P, H, R, z, np.ascontiguousarray(M))
    S = H @ P0 @ H.T + H @ M + M.T @ H.T + R
    G = P0 @ H.T + M
    np.testing.assert_allclose(x, G @ np.linalg.solve(S, z), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(P, P0 - G @ np.linalg.solve(S, G.T), rtol=1e-8, atol=1e-10)


def test_gate_thresholds_are_the_published_chi_square_quantiles() -> None:
    # chi-square table, P = 0.9999: 15.137 (1 dof), 18.421 (2 dof), 21.108 (3 dof).
    assert ekf.gate_threshold(0.9999, 1) == pytest.approx(15.137, abs=1e-3)
    assert ekf.gate_threshold(0.9999, 2) == pytest.approx(18.421, abs=1e-3)
    assert ekf.gate_threshold(0.9999, 3) == pytest.approx(21.108, abs=1e-3)
    with pytest.raises(ekf.EkfError, match="gate_probability"):
        ekf.gate_threshold(1.0, 3)


def test_gate_rejects_the_expected_fraction_of_consistent_measurements() -> None:
    rng = np.random.default_rng(7)
    n_trials = 20000
    P0 = np.diag([1.0, 2.0, 0.5])
    R = np.eye(3) * 0.1
    L = np.linalg.cholesky(P0 + R)
    gate = ekf.gate_threshold(0.95, 3)
    rejected = 0
    for _ in range(n_trials):
        outcome, _, _ = _update(P0.copy(), np.eye(3), R, L @ rng.normal(size=3), gate=gate)
        rejected += outcome == ekf.REJECTED
    # 5 % expected; binomial sigma = sqrt(0.05 * 0.95 / n) = 0.15 %.
    assert rejected / n_trials == pytest.approx(0.05, abs=0.006)


def test_rejected_measurement_leaves_the_filter_unchanged() -> None:
    P0 = np.eye(em.N_BASE)
    P = P0.copy()
    outlier = aiding.zero_velocity(np.array([100.0, 0.0, 0.0]), 0.01)
    outcome, nis, x = _update(
        P, outlier.H, outlier.R, outlier.innovation, gate=ekf.gate_threshold(0.9999, 3)
    )
    assert outcome == ekf.REJECTED
    assert nis > ekf.gate_threshold(0.9999, 3)
    np.testing.assert_array_equal(P, P0)
    np.testing.assert_array_equal(x, 0.0)


def test_correct_attitude_removes_a_phi_error_exactly() -> None:
    rng = np.random.default_rng(2)
    q_true = rot.euler_to_quat(0.3, -0.4, 2.0)
    phi = rng.normal(0.0, 0.2, 3)
    # Computed attitude with C_true = exp([phi x]) C_computed.
    q_computed = rot.quat_multiply(rot.rotvec_to_quat(-phi), q_true)
    q_fixed = ekf.correct_attitude(q_computed, phi)
    np.testing.assert_allclose(rot.quat_to_dcm(q_fixed), rot.quat_to_dcm(q_true), atol=1e-14)


@pytest.mark.parametrize("n", [em.N_BASE, em.N_WITH_SCALE])
def test_feed_back_restores_the_true_state_from_a_known_error(n: int) -> None:
    lat, lon, h = math.radians(48.0), math.radians(11.0), 520.0
    q_true = rot.euler_to_quat(0.1, 0.2, -1.0)
    v_true = np.array([3.0, -1.0, 0.2])
    bg_true = np.array([1e-3, -2e-3, 5e-4])
    ba_true = np.array([0.05, -0.02, 0.03])
    sg_true = np.array([1e-3, -2e-3, 0.0])
    sa_true = np.array([0.0, 5e-4, -1e-3])
    x = np.zeros(n)
    x[em.POS] = [2.0, -3.0, 0.5]
    x[em.VEL] = [0.1, 0.05, -0.02]
    x[em.ATT] = [0.01, -0.02, 0.05]
    x[em.GYRO_BIAS] = [2e-4, -1e-4, 3e-4]
    x[em.ACCEL_BIAS] = [0.01, 0.02, -0.01]
    if n == em.N_WITH_SCALE:
        x[em.GYRO_SCALE] = [1e-4, 2e-4, -3e-4]
        x[em.ACCEL_SCALE] = [-1e-4, 0.0, 2e-4]
    rm, rn = (float(r) for r in earth.radii(lat))
    q = rot.quat_multiply(rot.rotvec_to_quat(-x[em.ATT]), q_true)
    v = v_true + x[em.VEL]
    lla = np.array([lat + x[1] / (rm + h), lon + x[0] / ((rn + h) * math.cos(lat)), h + x[2]])
    bg, ba = bg_true - x[em.GYRO_BIAS], ba_true - x[em.ACCEL_BIAS]
    sg, sa = sg_true.copy(), sa_true.copy()
    if n == em.N_WITH_SCALE:
        sg, sa = sg_true - x[em.GYRO_SCALE], sa_true - x[em.ACCEL_SCALE]
    x[em.MAG_BIAS] = 0.01
    mag_bias = np.array([0.03 - 0.01])
    ekf.feed_back(x, q, v, lla, bg, ba, sg, sa, mag_bias)
    np.testing.assert_allclose(rot.quat_to_dcm(q), rot.quat_to_dcm(q_true), atol=1e-14)
    np.testing.assert_allclose(v, v_true, atol=1e-15)
    enu = earth.lla_to_enu(lla, np.array([lat, lon, h]))
    np.testing.assert_allclose(enu, 0.0, atol=1e-5)
    np.testing.assert_allclose(bg, bg_true, atol=1e-18)
    np.testing.assert_allclose(ba, ba_true, atol=1e-16)
    np.testing.assert_allclose(sg, sg_true, atol=1e-18)
    np.testing.assert_allclose(sa, sa_true, atol=1e-18)
    assert mag_bias[0] == pytest.approx(0.03, abs=1e-17)
    np.testing.assert_array_equal(x, 0.0)  # the error state is zeroed after the feedback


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
    P = np.diag(
        np.r_[
            np.full(3, 1e-2),
            np.full(3, 1e-4),
            np.array([1e-4, 1e-4, 1e-2]),
            noise.gyro_bias_sigma_rad_s**2,
            noise.accel_bias_sigma_m_s2**2,
            [math.radians(2.0) ** 2],
        ]
    )
    zupt = aiding.zero_velocity(np.zeros(3), 0.01)
    gyro_rest = C.T @ earth.earth_rate_enu(lat)
    zaru = aiding.zero_angular_rate(gyro_rest, C, lat, float(noise.gyro_white_std_rad_s(0.01)[0]))
    m_b = C.T @ np.array([0.0, 2e-5, -4.5e-5])
    mag = aiding.magnetic_heading(m_b, C, 0.0, math.radians(3.0))
    gate3, gate1 = ekf.gate_threshold(0.9999, 3), ekf.gate_threshold(0.9999, 1)
    n_steps = 1_000_000
    min_eig = math.inf
    outcomes = []
    for k in range(1, n_steps + 1):
        ekf.predict_discrete(P, Phi, Qd)
        if k % 20 == 0:
            if k % 100 == 0:
                outcomes.append(_apply(P, zaru, gate3))
            outcomes.append(_apply(P, zupt, gate3))
            if k % 200 == 0:
                outcomes.append(_apply(P, mag, gate1))
        if k % 100_000 in (0, 5):  # after an update, and after predictions only
            assert np.array_equal(P, P.T)
            min_eig = min(min_eig, float(np.linalg.eigvalsh(P)[0]))
            np.linalg.cholesky(P)
    assert min_eig > 0.0
    assert set(outcomes) == {ekf.ACCEPTED}
    # The vertical accelerometer bias is observed; the horizontal ones are not (tilt takes
    # them): their variance stays at the prior (within the random-walk growth).
    sd = np.sqrt(np.diag(P))
    sigma_ba = noise.accel_bias_sigma_m_s2
    assert sd[em.ACCEL_BIAS][2] < 0.05 * sigma_ba[2]
    np.testing.assert_array_less(0.95 * sigma_ba[:2], sd[em.ACCEL_BIAS][:2])


def test_invalid_covariances_and_measurements_are_refused() -> None:
    with pytest.raises(ekf.EkfError, match="positive definite"):
        ekf.check_covariance(np.diag([1.0, -1.0]), 2)
    with pytest.raises(ekf.EkfError, match="symmetric"):
        ekf.check_covariance(np.array([[1.0, 0.5], [0.0, 1.0]]), 2)
    with pytest.raises(ekf.EkfError, match="shape"):
        ekf.check_covariance(np.eye(3), 2)
    P0 = np.eye(em.N_BASE)
    P = P0.copy()
    nan = aiding.zero_velocity(np.array([np.nan, 0.0, 0.0]), 0.01)
    assert _apply(P, nan) == ekf.NOT_FINITE
    broken = -np.eye(em.N_BASE)
    assert _apply(broken, aiding.zero_velocity(np.zeros(3), 0.01)) == ekf.NOT_POSITIVE_DEFINITE
    np.testing.assert_array_equal(P, P0)
    np.testing.assert_array_equal(broken, -np.eye(em.N_BASE))
