"""Calibration fits: magnetometer ellipsoid, multi-position accelerometer, gyro bias at rest."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from inalign_core import earth
from inalign_core.alignment import Aligner, AlignerConfig
from inalign_core.calibration import (
    CalibrationFitError,
    drop_repeats,
    fit_ellipsoid,
    gyro_bias_at_rest,
    multi_position,
    sphere_coverage,
)
from inalign_core.imu import Calibration, NoiseModel, mg_to_m_s2
from inalign_core.rotation import euler_to_dcm, quat_to_euler
from inalign_core.simulate import (
    SensorErrorModel,
    SensorErrors,
    Simulation,
    make_scenario,
    simulate,
)
from inalign_core.types import FloatArray

LAT_RAD = math.radians(45.0)
G_SIM = float(earth.gravity(LAT_RAD, 100.0))  # the simulator's default site


def _shared_dir() -> Path:
    here = Path(__file__).resolve()
    root = next(p for p in here.parents if (p / "Makefile").exists())
    return (root / ".." / "shared").resolve()


def _uniform_directions(n: int, seed: int) -> FloatArray:
    v = np.random.default_rng(seed).standard_normal((n, 3))
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), dtype=np.float64)


# --- coverage -------------------------------------------------------------------------------


def test_coverage_of_the_whole_sphere_is_one_and_of_a_hemisphere_one_half() -> None:
    # Equal-area cells: random directions over the sphere fill them all; z > 0 exactly half.
    d = _uniform_directions(20000, 1)
    assert sphere_coverage(d) == 1.0
    assert sphere_coverage(d[d[:, 2] > 0.0]) == 0.5
    assert sphere_coverage(7.3 * d[d[:, 0] > 0.0]) == pytest.approx(0.5, abs=0.05)  # any length


def test_coverage_of_a_horizontal_circle_is_one_band() -> None:
    az = np.linspace(0.0, 2.0 * math.pi, 1000)
    circle = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=1)
    assert sphere_coverage(circle) == pytest.approx(1.0 / 6.0)


# --- magnetometer ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tumble() -> Simulation:
    return simulate("tumble", seed=3)


def test_ellipsoid_fit_recovers_simulated_hard_iron(tumble: Simulation) -> None:
    sim = tumble
    errors = sim.sensor_errors
    fit = fit_ellipsoid(sim.mag_t)
    assert np.linalg.norm(errors.mag_hard_iron_t) > 1e-6  # there is something to find
    np.testing.assert_allclose(fit.hard_iron_t, errors.mag_hard_iron_t, atol=0.2e-6)
    assert fit.stats.coverage > 0.95


def test_ellipsoid_fit_undoes_the_soft_iron_up_to_scale(tumble: Simulation) -> None:
    # corrected = W (S true): W S must be a multiple of the identity.
    sim = tumble
    errors = sim.sensor_errors
    fit = fit_ellipsoid(sim.mag_t)
    product = fit.soft_iron @ errors.mag_soft_iron
    np.testing.assert_allclose(product / np.mean(np.diag(product)), np.eye(3), atol=1e-3)
    np.testing.assert_allclose(fit.soft_iron, fit.soft_iron.T, atol=1e-15)


def test_corrected_field_strength_is_constant(tumble: Simulation) -> None:
    sim = tumble
    errors = sim.sensor_errors
    fit = fit_ellipsoid(sim.mag_t)
    # The noise-free raw field through the fitted correction: constant within 0.3 %.
    clean = sim.truth.mag_t @ errors.mag_soft_iron.T + errors.mag_hard_iron_t
    strength = np.linalg.norm(fit.apply(clean), axis=1)
    assert np.max(np.abs(strength / strength.mean() - 1.0)) < 0.003
    # With the sensor noise (0.1 µT of 50 µT), the scatter is the noise alone.
    assert fit.stats.scatter_before > 0.01
    assert fit.stats.scatter_after < 0.003
    # The scale keeps the mean strength of the raw field about the fitted centre.
    raw = sim.mag_t
    kept = np.mean(np.linalg.norm(raw - fit.hard_iron_t, axis=1))
    assert fit.stats.strength_mean_after_t == pytest.approx(kept, rel=1e-4)


def test_turns_about_the_vertical_are_refused() -> None:
    sim = simulate(make_scenario("turns", duration_s=60.0), seed=1)
    with pytest.raises(CalibrationFitError, match="cover"):
        fit_ellipsoid(sim.mag_t)


def test_a_unit_that_did_not_turn_is_refused() -> None:
    sim = simulate(make_scenario("static", duration_s=20.0), seed=1)
    with pytest.raises(CalibrationFitError, match="not turned"):
        fit_ellipsoid(sim.mag_t)


def test_samples_in_microtesla_are_refused(tumble: Simulation) -> None:
    with pytest.raises(CalibrationFitError, match="tesla"):
        fit_ellipsoid(tumble.mag_t * 1e6)


def test_repeated_readings_are_dropped() -> None:
    m = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [np.nan, 0, 0], [1.0, 2.0, 4.0], [1, 2, 3]])
    np.testing.assert_array_equal(drop_repeats(m), [[1, 2, 3], [1, 2, 4], [1, 2, 3]])


def test_real_xio_recording_field_strength_scatter_drops() -> None:
    path = _shared_dir() / "data" / "real" / "xio_fusion" / "sensor_data.csv"
    if not path.exists():
        pytest.skip(f"real data not available ({path} missing: /work/shared is absent)")
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    mag_t = drop_repeats(data[:, 7:10] * 1e-6)  # µT -> T
    # Mostly level, with yaw turns and tilts up to ~60°: a cap, refused by default...
    with pytest.raises(CalibrationFitError, match="cover"):
        fit_ellipsoid(mag_t)
    # ...and still improved when the user accepts the low coverage (4.8 % -> 4.55 %; with a
    # cap the ellipsoid's axes are poorly determined, hence the refusal by default).
    fit = fit_ellipsoid(mag_t, min_coverage=0.2)
    assert fit.stats.scatter_before > 0.04
    assert fit.stats.scatter_after < fit.stats.scatter_before


# --- accelerometer --------------------------------------------------------------------------


def _rest_means(sim: Simulation, trim_s: float = 0.5) -> np.ndarray:
    means = []
    for start, end in sim.rest_windows:
        inside = (sim.stamps >= start + trim_s) & (sim.stamps <= end - trim_s)
        means.append(sim.accel_m_s2[inside].mean(axis=0))
    return np.array(means)


@pytest.fixture(scope="module")
def six_position() -> tuple[SensorErrors, np.ndarray]:
    # Turn-on errors of the GX2 class with a stable bias (the method assumes one constant
    # bias; the preset's 0.5 mg Gauss-Markov drift would move it between holds).
    drawn = SensorErrorModel.gx2().draw(np.random.default_rng(11))
    errors = dataclasses.replace(
        drawn, accel_bias_instability_m_s2=0.0, accel_gm_initial_m_s2=np.zeros(3)
    )
    sim = simulate("six-position", imu=errors, seed=11)
    return errors, _rest_means(sim)


def test_six_positions_give_bias_and_scale_factors(
    six_position: tuple[SensorErrors, np.ndarray],
) -> None:
    errors, means = six_position
    fit = multi_position(means, G_SIM)
    assert fit.orientations == 6
    assert not fit.misalignment_estimated
    np.testing.assert_allclose(fit.bias_m_s2, errors.accel_bias_m_s2, atol=float(mg_to_m_s2(0.5)))
    np.testing.assert_allclose(fit.scale_factors, errors.accel_scale, atol=500e-6)
    # The errors were worth correcting: mg-level bias, 0.1 %-level scale.
    assert np.max(np.abs(errors.accel_bias_m_s2)) > float(mg_to_m_s2(2.0))


def test_fewer_than_six_orientations_are_refused(
    six_position: tuple[SensorErrors, np.ndarray],
) -> None:
    _, means = six_position
    with pytest.raises(CalibrationFitError, match="5 distinct"):
        multi_position(means[:5], G_SIM)
    # Seven rests, but the seventh in the first one's orientation (tilted 10°).
    tilt = euler_to_dcm(np.array([math.radians(10.0), 0.0, 0.0]))
    again = np.vstack([means[:5], means[:1] @ tilt.T, means[:1]])
    with pytest.raises(CalibrationFitError, match="5 distinct"):
        multi_position(again, G_SIM)


def test_orientations_in_one_hemisphere_are_refused() -> None:
    az = np.arange(6) * math.pi / 3.0
    tilt = math.radians(40.0)
    up = np.stack([math.sin(tilt) * np.cos(az), math.sin(tilt) * np.sin(az), np.full(6, 1.0)])
    up[2] *= math.cos(tilt)
    with pytest.raises(CalibrationFitError, match="do not determine"):
        multi_position(G_SIM * up.T + 0.05, G_SIM)


def test_twelve_orientations_also_give_the_misalignment() -> None:
    rng = np.random.default_rng(4)
    error_matrix = (
        np.eye(3)
        + np.diag([2e-3, -1e-3, 3e-3])
        + np.array([[0.0, 1e-3, -2e-3], [0.5e-3, 0.0, 1e-3], [1.5e-3, -1e-3, 0.0]])
    )
    bias = np.array([0.05, -0.03, 0.07])
    rpy = np.stack(
        [rng.uniform(-math.pi, math.pi, 12), rng.uniform(-1.4, 1.4, 12), np.zeros(12)], axis=1
    )
    f_true = np.einsum("kji,j->ki", euler_to_dcm(rpy), [0.0, 0.0, G_SIM])
    means = f_true @ error_matrix.T + bias + rng.normal(0.0, 1e-4, (12, 3))  # 10 µg per rest
    fit = multi_position(means, G_SIM)
    assert fit.misalignment_estimated
    np.testing.assert_allclose(fit.bias_m_s2, bias, atol=float(mg_to_m_s2(0.1)))
    # Magnitudes fix the matrix up to a rotation: A M must be orthogonal.
    am = fit.matrix @ error_matrix
    np.testing.assert_allclose(am.T @ am, np.eye(3), atol=2e-4)
    np.testing.assert_allclose(fit.matrix, fit.matrix.T, atol=1e-15)


# --- gyro -----------------------------------------------------------------------------------


def _rests_with_earth_rate(rpy: np.ndarray, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c_enu_flu = euler_to_dcm(rpy)
    w_ie = earth.earth_rate_enu(LAT_RAD)
    rate = np.einsum("kji,j->ki", c_enu_flu, w_ie) + bias
    up = np.einsum("kji,j->ki", c_enu_flu, [0.0, 0.0, 1.0])
    return rate, up


def test_gyro_bias_removes_the_vertical_earth_rate() -> None:
    # Three faces up, each at two headings 180° apart: the horizontal Earth rate cancels, the
    # vertical part (Ω sin lat along each up axis) does not and must be removed.
    half = math.pi / 2.0
    faces = [(0.0, 0.0), (half, 0.0), (0.0, -half)]
    rpy = np.array([(r, p, y) for r, p in faces for y in (0.3, 0.3 + math.pi)])
    bias = np.array([2e-3, -3e-3, 1e-3])
    rate, up = _rests_with_earth_rate(rpy, bias)
    estimate, unresolved = gyro_bias_at_rest(rate, up, np.ones(6), LAT_RAD)
    np.testing.assert_allclose(estimate, bias, atol=1e-12)
    vertical = earth.OMEGA_E * math.sin(LAT_RAD)
    assert np.max(np.abs(rate.mean(axis=0) - bias)) > 0.3 * vertical  # the naive mean is off
    assert unresolved == pytest.approx(earth.OMEGA_E * math.cos(LAT_RAD))


def test_gyro_bias_error_stays_within_the_horizontal_earth_rate() -> None:
    rng = np.random.default_rng(8)
    rpy = rng.uniform(-math.pi, math.pi, (7, 3)) * np.array([1.0, 0.5, 1.0])
    bias = np.array([-1e-3, 4e-3, 2e-3])
    rate, up = _rests_with_earth_rate(rpy, bias)
    estimate, unresolved = gyro_bias_at_rest(rate, 3.0 * up, rng.uniform(100, 900, 7), LAT_RAD)
    assert np.linalg.norm(estimate - bias) <= unresolved * (1.0 + 1e-9)


# --- the effect on alignment ----------------------------------------------------------------


def _heading_error_deg(calibration: Calibration, sim: Simulation) -> float:
    config = AlignerConfig(mode="full", lat_rad=LAT_RAD, h_m=100.0, max_static_s=30.0)
    aligner = Aligner(config, NoiseModel.gx2(), calibration)
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    if result is None:
        result = aligner.finish()
    assert result.aligned, result.reason
    assert result.q_enu_flu is not None and result.window_end_s is not None
    k = int(np.searchsorted(sim.stamps, result.window_end_s))
    truth = sim.truth.q_enu_flu[k]
    error = math.degrees(float(quat_to_euler(result.q_enu_flu)[2] - quat_to_euler(truth)[2]))
    return abs((error + 180.0) % 360.0 - 180.0)


def test_fitted_magnetometer_calibration_aligns_as_well_as_the_true_one() -> None:
    # One simulated unit (2 µT hard iron, 2 % soft iron), tumbled for the fit, then aligned
    # at the rest of a static-pendulum run; the calibrations differ only in the mag section.
    errors = SensorErrorModel.gx2().draw(np.random.default_rng(103))
    fit = fit_ellipsoid(simulate("tumble", imu=errors, seed=7).mag_t)
    pendulum = simulate(make_scenario("static-pendulum", duration_s=40.0, rest_s=35.0), errors, 8)
    true = errors.calibration()
    fitted = dataclasses.replace(true, mag_hard_iron_t=fit.hard_iron_t, mag_soft_iron=fit.soft_iron)
    uncorrected = dataclasses.replace(true, mag_hard_iron_t=np.zeros(3), mag_soft_iron=np.eye(3))
    err_true = _heading_error_deg(true, pendulum)
    err_fitted = _heading_error_deg(fitted, pendulum)
    err_none = _heading_error_deg(uncorrected, pendulum)
    assert err_fitted <= 1.5 * err_true
    assert err_none > 1.0  # iron errors of this size cost degrees of heading
    assert err_fitted < 0.1 * err_none
