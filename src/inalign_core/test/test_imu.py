"""Tests of the IMU calibration file, its application, and the noise unit conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inalign_core import earth, imu
from inalign_core.imu import Calibration, CalibrationError, ImuSample, NoiseModel

# --- unit conversions against hand-computed numbers ---------------------------------------


def test_arw_one_deg_sqrt_h_is_pi_over_10800_rad_sqrt_s() -> None:
    assert float(imu.arw_deg_sqrt_h_to_rad_sqrt_s(1.0)) == pytest.approx(
        math.pi / 180 / 60, rel=1e-15
    )
    assert float(imu.arw_deg_sqrt_h_to_rad_sqrt_s(3.5)) == pytest.approx(
        1.0181087303300256e-3, rel=1e-14
    )
    assert float(imu.arw_rad_sqrt_s_to_deg_sqrt_h(1.0181087303300256e-3)) == pytest.approx(3.5)


def test_vrw_conversion_divides_by_sixty() -> None:
    assert float(imu.vrw_m_s_sqrt_h_to_m_s_sqrt_s(0.12)) == pytest.approx(0.002, rel=1e-15)
    assert float(imu.vrw_m_s_sqrt_s_to_m_s_sqrt_h(0.002)) == pytest.approx(0.12, rel=1e-15)


def test_earth_rate_is_15_04_deg_per_hour() -> None:
    assert float(imu.rad_s_to_deg_h(earth.OMEGA_E)) == pytest.approx(15.041067, abs=1e-6)
    assert float(imu.deg_h_to_rad_s(1.0)) == pytest.approx(4.84813681109536e-6, rel=1e-14)
    assert float(imu.deg_h_to_rad_s(3600.0)) == pytest.approx(float(imu.deg_s_to_rad_s(1.0)))


def test_milli_g_uses_standard_gravity() -> None:
    assert float(imu.mg_to_m_s2(1.0)) == pytest.approx(9.80665e-3, rel=1e-15)
    assert float(imu.m_s2_to_mg(9.80665)) == pytest.approx(1000.0, rel=1e-15)


def test_rate_random_walk_and_noise_density_conversions() -> None:
    assert float(imu.rrw_deg_h_sqrt_h_to_rad_s_sqrt_s(1.0)) == pytest.approx(
        4.84813681109536e-6 / 60.0, rel=1e-14
    )
    # 1 deg/s/√Hz = 1 deg/√s = 60 deg/√h.
    assert float(imu.arw_from_rate_noise_density(1.0)) == pytest.approx(
        float(imu.arw_deg_sqrt_h_to_rad_sqrt_s(60.0)), rel=1e-15
    )
    assert float(imu.vrw_from_accel_noise_density(100.0)) == pytest.approx(9.80665e-4, rel=1e-15)


def test_gauss_markov_driving_noise_is_two_sigma_squared_over_tau() -> None:
    assert float(imu.gauss_markov_driving_psd(2.0, 10.0)) == pytest.approx(0.8)
    assert float(imu.gauss_markov_driving_psd(2.0, math.inf)) == 0.0
    np.testing.assert_allclose(imu.gauss_markov_driving_psd([1.0, 2.0], [1.0, 4.0]), [2.0, 2.0])


def test_gauss_markov_discrete_matches_continuous_psd_for_small_steps() -> None:
    sigma, tau, dt = 0.3, 50.0, 0.01
    phi, var_w = imu.gauss_markov_discrete(sigma, tau, dt)
    assert float(phi) == pytest.approx(math.exp(-dt / tau), rel=1e-15)
    q = float(imu.gauss_markov_driving_psd(sigma, tau))
    assert float(var_w) == pytest.approx(q * dt, rel=1e-3)


def test_gauss_markov_process_keeps_its_steady_state_sigma() -> None:
    sigma, tau, dt = 0.5, 2.0, 0.1
    phi, var_w = imu.gauss_markov_discrete(sigma, tau, dt)
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, sigma, 4000)  # 4000 independent chains
    for _ in range(200):
        x = float(phi) * x + rng.normal(0.0, math.sqrt(float(var_w)), x.size)
    assert float(np.std(x)) == pytest.approx(sigma, rel=0.05)


def test_white_rate_noise_from_arw_integrates_to_arw_sqrt_t() -> None:
    model = NoiseModel.gx2()
    dt, n = 0.01, 1000
    std = model.gyro_white_std_rad_s(dt)
    rng = np.random.default_rng(4)
    angle = (rng.normal(size=(2000, n, 3)) * std).sum(axis=1) * dt
    expected = model.gyro_arw_rad_sqrt_s * math.sqrt(n * dt)
    np.testing.assert_allclose(angle.std(axis=0), expected, rtol=0.06)


# --- noise model --------------------------------------------------------------------------


def test_gx2_preset_matches_the_datasheet_class() -> None:
    model = NoiseModel.gx2()
    np.testing.assert_allclose(model.gyro_bias_sigma_rad_s, np.deg2rad(0.2), rtol=1e-14)
    np.testing.assert_allclose(model.accel_bias_sigma_m_s2, 5e-3 * 9.80665, rtol=1e-14)
    np.testing.assert_allclose(imu.arw_rad_sqrt_s_to_deg_sqrt_h(model.gyro_arw_rad_sqrt_s), 3.5)
    vrw_h = imu.vrw_m_s_sqrt_s_to_m_s_sqrt_h(model.accel_vrw_m_s_sqrt_s)
    assert np.all((vrw_h >= 0.1) & (vrw_h <= 0.2))
    # The point of the GX2 numbers: the gyro bias buries Earth rate (0.2 deg/s is about 68 x
    # w_ie cos 45°; docs/gx2-protocol.md §14).
    assert np.all(model.gyro_bias_sigma_rad_s > 50 * earth.OMEGA_E * math.cos(math.pi / 4))


def test_tactical_preset_can_sense_earth_rate() -> None:
    model = NoiseModel.tactical()
    assert np.all(model.gyro_bias_sigma_rad_s < 0.1 * earth.OMEGA_E)
    assert np.all(model.gyro_arw_rad_sqrt_s < NoiseModel.gx2().gyro_arw_rad_sqrt_s)


def test_noise_model_scalars_broadcast_to_three_axes_and_psd_adds_rrw() -> None:
    one = np.ones(())  # a 0-d array is used for the three axes
    model = NoiseModel(
        gyro_arw_rad_sqrt_s=1e-3 * one,
        gyro_bias_instability_rad_s=np.array([1e-4, 2e-4, 3e-4]),
        gyro_bias_tau_s=100.0 * one,
        accel_vrw_m_s_sqrt_s=2e-3 * one,
        accel_bias_instability_m_s2=1e-3 * one,
        accel_bias_tau_s=math.inf * one,
        gyro_bias_sigma_rad_s=1e-3 * one,
        accel_bias_sigma_m_s2=0.05 * one,
        gyro_rrw_rad_s_sqrt_s=1e-6 * one,
    )
    assert model.gyro_arw_rad_sqrt_s.shape == (3,)
    np.testing.assert_allclose(
        model.gyro_bias_driving_psd(), 2 * np.array([1e-4, 2e-4, 3e-4]) ** 2 / 100 + 1e-12
    )
    np.testing.assert_array_equal(model.accel_bias_driving_psd(), 0.0)
    np.testing.assert_allclose(model.accel_white_std_m_s2(0.01), 0.02)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("gyro_arw_rad_sqrt_s", -1.0, "gyro_arw_rad_sqrt_s: expected finite values >= 0"),
        ("gyro_bias_tau_s", 0.0, "gyro_bias_tau_s: expected > 0"),
        ("accel_vrw_m_s_sqrt_s", [1.0, 2.0], "accel_vrw_m_s_sqrt_s: expected a number or 3"),
        ("accel_bias_sigma_m_s2", math.nan, "accel_bias_sigma_m_s2: NaN"),
    ],
)
def test_noise_model_rejects_bad_values(field: str, value: object, message: str) -> None:
    kwargs: dict[str, object] = {
        "gyro_arw_rad_sqrt_s": 1e-3,
        "gyro_bias_instability_rad_s": 1e-4,
        "gyro_bias_tau_s": 100.0,
        "accel_vrw_m_s_sqrt_s": 1e-3,
        "accel_bias_instability_m_s2": 1e-3,
        "accel_bias_tau_s": 100.0,
        "gyro_bias_sigma_rad_s": 1e-3,
        "accel_bias_sigma_m_s2": 1e-2,
    }
    kwargs[field] = value
    with pytest.raises(imu.NoiseModelError, match=message):
        NoiseModel(**kwargs)  # type: ignore[arg-type]


# --- sample -------------------------------------------------------------------------------


def test_imu_sample_is_immutable() -> None:
    s = ImuSample(stamp=1.5, gyro_rad_s=np.zeros(3), accel_m_s2=np.array([0.0, 0, 9.8]))
    assert s.mag_t is None
    with pytest.raises(AttributeError):
        s.stamp = 2.0  # type: ignore[misc]


# --- calibration --------------------------------------------------------------------------


def test_default_calibration_is_identity() -> None:
    cal = Calibration()
    raw = np.random.default_rng(6).normal(size=(10, 3))
    np.testing.assert_array_equal(cal.apply_gyro(raw), raw)
    np.testing.assert_array_equal(cal.apply_accel(raw), raw)
    np.testing.assert_array_equal(cal.apply_mag(raw), raw)


def test_calibration_undoes_a_known_sensor_error_model() -> None:
    # Sensor: raw = S @ true + b. The calibration with matrix S^-1 and bias b recovers true.
    S = np.array([[1.01, 0.002, -0.001], [0.0, 0.99, 0.003], [0.001, 0.0, 1.02]])
    b = np.array([0.1, -0.2, 0.05])
    true = np.random.default_rng(7).normal(size=(2, 50, 3))
    raw = true @ S.T + b
    cal = Calibration(accel_bias_m_s2=b, accel_matrix=np.linalg.inv(S))
    np.testing.assert_allclose(cal.apply_accel(raw), true, atol=1e-14)
    np.testing.assert_allclose(cal.apply_accel(raw[0, 0]), true[0, 0], atol=1e-14)


def test_apply_uses_matrix_after_bias_subtraction() -> None:
    cal = Calibration(
        gyro_bias_rad_s=np.array([1.0, 2.0, 3.0]), gyro_matrix=np.diag([2.0, 3.0, 4.0])
    )
    np.testing.assert_allclose(cal.apply_gyro([2.0, 2.0, 2.0]), [2.0, 0.0, -4.0])
    swap_xy = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]])
    mag = Calibration(mag_hard_iron_t=np.array([1e-6, 0, 0]), mag_soft_iron=swap_xy)
    np.testing.assert_allclose(mag.apply_mag([3e-6, 5e-6, 7e-6]), [5e-6, 2e-6, 7e-6])


def test_apply_rejects_wrong_shape() -> None:
    with pytest.raises(CalibrationError, match=r"gyro readings must have shape \(\.\.\., 3\)"):
        Calibration().apply_gyro(np.zeros((4, 2)))
