"""Tests of the Allan deviation and of the noise parameters read from it."""

from __future__ import annotations

import math

import allantools
import numpy as np
import pytest
from scipy.signal import lfilter

from inalign_core import imu
from inalign_core.allan import (
    BIAS_INSTABILITY_FACTOR,
    AllanError,
    accel_report,
    allan_deviation,
    cluster_sizes,
    fit_allan,
    gauss_markov_allan_variance,
    gauss_markov_from_minimum,
    gyro_report,
    noise_model_from_allan,
)
from inalign_core.types import FloatArray

RATE_HZ = 100.0
HOUR = 360_000  # samples in one hour at 100 Hz


def white(rng: np.random.Generator, density: float, n: int, rate_hz: float = RATE_HZ) -> FloatArray:
    """White rate noise of density ``density`` (unit·√s): per-sample σ = density √rate."""
    return density * math.sqrt(rate_hz) * rng.standard_normal((n, 3))


def gauss_markov(rng: np.random.Generator, sigma: float, tau_s: float, n: int) -> FloatArray:
    """First-order Gauss-Markov bias, stationary from the first sample (exact recursion)."""
    phi, var_w = imu.gauss_markov_discrete(sigma, tau_s, 1.0 / RATE_HZ)
    drive = math.sqrt(float(var_w)) * rng.standard_normal((n, 3))
    drive[0] = sigma * rng.standard_normal(3)
    return np.asarray(lfilter([1.0], [1.0, -float(phi)], drive, axis=0))


def test_cluster_times_are_log_spaced_integers_up_to_a_ninth_of_the_record() -> None:
    m = cluster_sizes(HOUR)
    assert m[0] == 1.0 and m[-1] == HOUR // 9
    assert np.all(m == np.round(m)) and np.all(np.diff(m) > 0)
    # about 10 per decade once the integers stop crowding
    assert 40 <= m.size <= 50


def test_agrees_with_allantools_oadev_at_every_tau() -> None:
    rng = np.random.default_rng(10)
    n = 60_000
    data = white(rng, 2e-3, n) + gauss_markov(rng, 5e-4, 20.0, n) + 0.01  # offset too
    curve = allan_deviation(data, RATE_HZ, points_per_decade=12)
    for axis in range(3):
        taus, adev, _, _ = allantools.oadev(
            data[:, axis], rate=RATE_HZ, data_type="freq", taus=curve.tau_s
        )
        np.testing.assert_allclose(taus, curve.tau_s, rtol=1e-12)
        np.testing.assert_allclose(curve.adev[:, axis], adev, rtol=5e-3)


def test_agrees_with_allantools_at_285_hz_with_explicit_clusters() -> None:
    rng = np.random.default_rng(11)
    rate = 285.714
    data = white(rng, 1e-4, 30_000, rate)[:, 0] + 3e-3  # a 1-D record is one axis
    m = np.array([1, 2, 3, 7, 30, 100, 285, 1000, 3000])
    curve = allan_deviation(data, rate, cluster_m=m)
    assert curve.adev.shape == (m.size, 1)
    _, adev, _, _ = allantools.oadev(data, rate=rate, data_type="freq", taus=m / rate)
    np.testing.assert_allclose(curve.adev[:, 0], adev, rtol=5e-3)


def test_recovers_white_noise_from_one_hour() -> None:
    rng = np.random.default_rng(12)
    arw = imu.arw_deg_sqrt_h_to_rad_sqrt_s(0.5)
    curve = allan_deviation(white(rng, float(arw), HOUR), RATE_HZ)
    fit = fit_allan(curve)
    np.testing.assert_allclose(fit.white_noise, arw, rtol=0.05)
    np.testing.assert_allclose(gyro_report(fit).arw_deg_sqrt_h, 0.5, rtol=0.05)
    # White noise keeps falling: no floor inside the record, no random walk.
    assert not np.any(fit.floor_reached)
    assert np.all(np.isnan(fit.rate_random_walk))
    # σ(τ) = N / √τ along the whole curve, within the scatter of the estimate
    np.testing.assert_allclose(curve.adev[:, 0] * np.sqrt(curve.tau_s), arw, rtol=0.3)


def test_recovers_a_bias_instability_floor_on_gauss_markov_noise() -> None:
    rng = np.random.default_rng(13)
    density, sigma, tau_c = 1e-4, 1e-4, 300.0
    data = white(rng, density, HOUR) + gauss_markov(rng, sigma, tau_c, HOUR)
    fit = fit_allan(allan_deviation(data, RATE_HZ))
    # Theory: σ² = N²/T + σ_GM² g(T/τc); its minimum (before the GM bump) over a fine grid.
    t = np.logspace(-1, math.log10(HOUR / RATE_HZ / 9), 4000)
    theory = np.sqrt(density**2 / t + sigma**2 * gauss_markov_allan_variance(t / tau_c))
    b_theory = theory.min() / BIAS_INSTABILITY_FACTOR
    t_theory = t[np.argmin(theory)]
    assert np.all(fit.floor_reached)
    np.testing.assert_allclose(fit.bias_instability, b_theory, rtol=0.2)
    assert np.all(
        (fit.bias_instability_tau_s > t_theory / 2) & (fit.bias_instability_tau_s < t_theory * 2)
    )
    np.testing.assert_allclose(fit.white_noise, density, rtol=0.05)


def test_random_walk_gives_a_plus_half_slope_and_its_coefficient() -> None:
    rng = np.random.default_rng(14)
    density, k = 1e-3, 1e-3  # crossover at √3 N / K = 1.7 s
    walk = np.cumsum(k / math.sqrt(RATE_HZ) * rng.standard_normal((HOUR, 3)), axis=0)
    curve = allan_deviation(white(rng, density, HOUR) + walk, RATE_HZ)
    # Slope of the log curve (averaged over the axes: long-τ estimates scatter) beyond 10 s.
    long = curve.tau_s > 10.0
    slope = np.polyfit(np.log(curve.tau_s[long]), np.log(curve.adev[long]).mean(axis=1), 1)[0]
    assert slope == pytest.approx(0.5, abs=0.15)
    fit = fit_allan(curve)
    # One hour holds few independent long clusters: K scatters by about 10 % (1 σ).
    np.testing.assert_allclose(fit.rate_random_walk, k, rtol=0.3)
    np.testing.assert_allclose(fit.white_noise, density, rtol=0.05)


def test_gauss_markov_from_an_exact_minimum_is_recovered() -> None:
    # White + GM curves with a minimum (ρ = N²/(σ² τc) below 0.127) at T/τc = 0.2 ... 0.9;
    # feed the exact minimum.
    for density, sigma, tau_c in [(1e-4, 1e-4, 30.0), (1.5e-4, 1e-4, 20.0), (1e-4, 5e-5, 50.0)]:
        # The local minimum lies below T = 1.01 τc (the curve falls again beyond the bump).
        t = np.logspace(-2, 0, 200_001) * tau_c
        curve = np.sqrt(density**2 / t + sigma**2 * gauss_markov_allan_variance(t / tau_c))
        i = int(np.argmin(curve))
        assert 0 < i < t.size - 1
        assert 0.2 < t[i] / tau_c < 1.0
        got_sigma, got_tau = gauss_markov_from_minimum(density, float(curve[i]), float(t[i]))
        assert got_tau == pytest.approx(tau_c, rel=1e-3)
        assert got_sigma == pytest.approx(sigma, rel=1e-3)


def test_flat_floor_maps_to_tau_of_the_floor_and_plain_white_to_no_correlation() -> None:
    # A floor with hardly any white noise: τc ≈ T_min, σ ≈ 1.7 σ_min.
    s, tc = gauss_markov_from_minimum(1e-9, 1e-4, 50.0)
    assert tc == pytest.approx(50.0 / 1.0102, rel=1e-3)
    assert s == pytest.approx(
        1e-4 / math.sqrt(float(gauss_markov_allan_variance(np.array(1.0102)))), rel=1e-3
    )
    # Half the variance white at the minimum: white meeting random walk, τc not visible.
    s, tc = gauss_markov_from_minimum(math.sqrt(0.5 * 50.0) * 1e-4, 1e-4, 50.0)
    assert math.isinf(tc)
    assert s == pytest.approx(1e-4 / BIAS_INSTABILITY_FACTOR)


def test_noise_model_and_reports_carry_the_fit_in_si_and_conventional_units() -> None:
    rng = np.random.default_rng(15)
    n = HOUR // 4
    gyro = white(rng, 2e-4, n) + gauss_markov(rng, 5e-5, 100.0, n)
    accel = white(rng, 2e-3, n) + gauss_markov(rng, 2e-4, 100.0, n)
    g_fit = fit_allan(allan_deviation(gyro, RATE_HZ))
    a_fit = fit_allan(allan_deviation(accel, RATE_HZ))
    model = noise_model_from_allan(
        g_fit, a_fit, gyro_bias_sigma_rad_s=1e-3, accel_bias_sigma_m_s2=0.05
    )
    np.testing.assert_array_equal(model.gyro_arw_rad_sqrt_s, g_fit.white_noise)
    np.testing.assert_array_equal(model.gyro_bias_instability_rad_s, g_fit.gauss_markov_sigma)
    np.testing.assert_array_equal(model.gyro_bias_tau_s, g_fit.correlation_time_s)
    np.testing.assert_array_equal(model.accel_vrw_m_s_sqrt_s, a_fit.white_noise)
    np.testing.assert_array_equal(model.accel_bias_sigma_m_s2, 0.05)
    np.testing.assert_array_equal(
        model.gyro_rrw_rad_s_sqrt_s, np.nan_to_num(g_fit.rate_random_walk)
    )
    gr, ar = gyro_report(g_fit), accel_report(a_fit)
    # 2e-4 rad/√s = 0.6875 deg/√h; 2e-3 m/s/√s = 0.12 m/s/√h
    np.testing.assert_allclose(gr.arw_deg_sqrt_h, 2e-4 * 60 * 180 / math.pi, rtol=0.05)
    np.testing.assert_allclose(ar.vrw_m_s_sqrt_h, 0.12, rtol=0.05)
    np.testing.assert_allclose(
        gr.bias_instability_deg_h, g_fit.bias_instability * 3600 * 180 / math.pi, rtol=1e-12
    )
    np.testing.assert_allclose(
        ar.bias_instability_mg, a_fit.bias_instability / 9.80665e-3, rtol=1e-12
    )
    np.testing.assert_allclose(
        gr.rrw_deg_h_sqrt_h, g_fit.rate_random_walk * 3600 * 60 * 180 / math.pi, rtol=1e-12
    )


def test_one_hour_at_285_hz_is_analysed() -> None:
    rng = np.random.default_rng(16)
    rate = 285.714
    n = int(rate * 3600)
    fit = fit_allan(allan_deviation(white(rng, 1e-4, n, rate), rate))
    np.testing.assert_allclose(fit.white_noise, 1e-4, rtol=0.05)


def test_bad_records_raise_clear_errors() -> None:
    with pytest.raises(AllanError, match="too short"):
        allan_deviation(np.zeros((5, 3)), RATE_HZ)
    with pytest.raises(AllanError, match="NaN"):
        allan_deviation(np.array([0.0, np.nan] * 50), RATE_HZ)
    with pytest.raises(AllanError, match="sample_rate_hz"):
        allan_deviation(np.zeros(100), 0.0)
    with pytest.raises(AllanError, match="constant"):
        fit_allan(allan_deviation(np.ones((1000, 3)), RATE_HZ))
