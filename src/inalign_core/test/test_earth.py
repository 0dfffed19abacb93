"""Tests of the WGS-84 Earth model against published values and independent geometry."""

from __future__ import annotations

import numpy as np
import pytest

from inalign_core import earth
from inalign_core.rotation import dcm_to_rotvec
from inalign_core.types import FloatArray

LAT45 = np.deg2rad(45.0)


def _enu_axes_in_ecef(lat: float, lon: float) -> FloatArray:
    """Columns east, north, up built from the ellipsoid normal (independent of earth.py)."""
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    return np.column_stack([east, north, up])


# --- constants and gravity ----------------------------------------------------------------


def test_derived_constants() -> None:
    assert pytest.approx(6356752.314245, abs=1e-6) == earth.B
    assert pytest.approx(6.69437999014e-3, rel=1e-11) == earth.E2


def test_normal_gravity_at_equator_and_poles_is_the_published_value() -> None:
    assert float(earth.gravity(0.0, 0.0)) == pytest.approx(9.7803253359, abs=1e-9)
    assert float(earth.gravity(np.pi / 2, 0.0)) == pytest.approx(9.8321849378, abs=1e-9)
    assert float(earth.gravity(-np.pi / 2, 0.0)) == pytest.approx(9.8321849378, abs=1e-9)


def test_normal_gravity_matches_somigliana_original_form() -> None:
    # Somigliana (1929) as first written: (a γe cos²φ + b γp sin²φ) / sqrt(a² cos²φ + b² sin²φ).
    lat = np.linspace(-np.pi / 2, np.pi / 2, 181)
    a, b = earth.A, earth.B
    c2, s2 = np.cos(lat) ** 2, np.sin(lat) ** 2
    expected = (a * earth.GAMMA_E * c2 + b * earth.GAMMA_P * s2) / np.sqrt(a**2 * c2 + b**2 * s2)
    np.testing.assert_allclose(earth.gravity(lat, 0.0), expected, rtol=1e-14)
    assert float(earth.gravity(LAT45, 0.0)) == pytest.approx(9.8061978, abs=1e-7)


def test_gravity_flattening_obeys_clairaut_theorem() -> None:
    # Clairaut: f + (γp - γe)/γe = 5/2 m to first order in the flattening.
    g_eq, g_pole = (float(g) for g in earth.gravity(np.array([0.0, np.pi / 2]), 0.0))
    m = earth.OMEGA_E**2 * earth.A**2 * earth.B / earth.GM
    assert earth.F + (g_pole - g_eq) / g_eq == pytest.approx(2.5 * m, abs=3 * earth.F**2)


def test_free_air_gradient_is_minus_3086_micro_gal_per_metre() -> None:
    dh = 1.0
    grad = (earth.gravity(LAT45, dh) - earth.gravity(LAT45, -dh)) / (2 * dh)
    assert float(grad) == pytest.approx(-3.086e-6, abs=1e-9)
    # Steeper at the equator (the f and m terms outweigh the weaker γ0), both near 3.08e-6.
    g_eq = (earth.gravity(0.0, dh) - earth.gravity(0.0, -dh)) / (2 * dh)
    g_po = (earth.gravity(np.pi / 2, dh) - earth.gravity(np.pi / 2, -dh)) / (2 * dh)
    assert -3.10e-6 < float(g_eq) < float(g_po) < -3.07e-6


def test_gravity_height_curvature_matches_inverse_square_law() -> None:
    # The second-order term 3 γ h²/a² is that of γ a²/(a+h)²: compare the second difference.
    h = 10_000.0
    g0, gp, gm = earth.gravity(LAT45, 0.0), earth.gravity(LAT45, h), earth.gravity(LAT45, -h)
    curvature = float((gp - 2 * g0 + gm) / h**2)
    assert curvature == pytest.approx(6 * float(g0) / earth.A**2, rel=1e-9)


def test_gravity_is_vectorised_and_gravity_enu_points_down() -> None:
    lat = np.linspace(-1.5, 1.5, 7)
    h = np.full((2, 7), 100.0)
    assert earth.gravity(lat, h).shape == (2, 7)
    g_enu = earth.gravity_enu(lat, 0.0)
    assert g_enu.shape == (7, 3)
    np.testing.assert_array_equal(g_enu[:, :2], 0.0)
    np.testing.assert_allclose(-g_enu[:, 2], earth.gravity(lat, 0.0))


# --- rates and radii ----------------------------------------------------------------------


def test_earth_rate_enu_is_earth_axis_seen_in_local_frame() -> None:
    for lat, lon in [(0.0, 0.0), (LAT45, 1.0), (-0.9, -2.0), (1.3, 3.0)]:
        expected = _enu_axes_in_ecef(lat, lon).T @ [0.0, 0.0, earth.OMEGA_E]
        np.testing.assert_allclose(earth.earth_rate_enu(lat), expected, atol=1e-20)


def test_radii_at_45_degrees_match_published_and_closed_forms() -> None:
    rm, rn = earth.radii(LAT45)
    assert float(rm) == pytest.approx(6367381.8, abs=0.05)
    assert float(rn) == pytest.approx(6388838.3, abs=0.05)
    a, b = earth.A, earth.B
    c2, s2 = np.cos(LAT45) ** 2, np.sin(LAT45) ** 2
    assert float(rn) == pytest.approx(a**2 / np.sqrt(a**2 * c2 + b**2 * s2), rel=1e-14)
    assert float(rm) == pytest.approx((a * b) ** 2 / (a**2 * c2 + b**2 * s2) ** 1.5, rel=1e-14)


def test_radii_at_equator_and_pole() -> None:
    rm, rn = earth.radii(np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(rn, [earth.A, earth.A**2 / earth.B], rtol=1e-14)
    np.testing.assert_allclose(rm, [earth.B**2 / earth.A, earth.A**2 / earth.B], rtol=1e-14)


@pytest.mark.parametrize(
    ("lat", "v_enu"),
    [(LAT45, [30.0, 0.0, 0.0]), (-0.3, [0.0, -50.0, 0.0]), (1.2, [20.0, 40.0, 3.0])],
)
def test_transport_rate_is_rotation_rate_of_the_moving_local_frame(
    lat: float, v_enu: list[float]
) -> None:
    lla0 = np.array([lat, 0.4, 200.0])
    dt = 0.1
    ends = earth.enu_to_lla(np.outer([-dt, dt], v_enu), lla0)
    C_before = _enu_axes_in_ecef(ends[0, 0], ends[0, 1])
    C_after = _enu_axes_in_ecef(ends[1, 0], ends[1, 1])
    omega = dcm_to_rotvec(C_before.T @ C_after) / (2 * dt)
    rate = earth.transport_rate_enu(lat, lla0[2], v_enu)
    np.testing.assert_allclose(omega, rate, atol=1e-10 * float(np.linalg.norm(rate)) + 1e-16)


# --- coordinates --------------------------------------------------------------------------


def test_ecef_of_reference_points() -> None:
    np.testing.assert_allclose(earth.lla_to_ecef(0.0, 0.0, 0.0), [earth.A, 0, 0], atol=1e-9)
    np.testing.assert_allclose(
        earth.lla_to_ecef(0.0, np.pi / 2, 10.0), [0, earth.A + 10, 0], atol=1e-9
    )
    np.testing.assert_allclose(earth.lla_to_ecef(np.pi / 2, 0.3, 0.0), [0, 0, earth.B], atol=1e-9)
    np.testing.assert_allclose(
        earth.ecef_to_lla([0.0, 0.0, -earth.B - 5.0]), [-np.pi / 2, 0.0, 5.0], atol=1e-9
    )


def test_ecef_lla_round_trip_random() -> None:
    rng = np.random.default_rng(0)
    n = 10_000
    lat = rng.uniform(-np.pi / 2, np.pi / 2, n)
    lon = rng.uniform(-np.pi, np.pi, n)
    h = rng.uniform(-1e4, 1e5, n)
    lla = earth.ecef_to_lla(earth.lla_to_ecef(lat, lon, h))
    np.testing.assert_allclose(lla[:, 0], lat, atol=1e-14)
    np.testing.assert_allclose(lla[:, 1], lon, atol=1e-14)
    np.testing.assert_allclose(lla[:, 2], h, atol=1e-8)


def test_ecef_to_lla_height_is_distance_along_the_normal() -> None:
    lat, lon = 0.8, -1.2
    surface = earth.lla_to_ecef(lat, lon, 0.0)
    up = _enu_axes_in_ecef(lat, lon)[:, 2]
    np.testing.assert_allclose(
        earth.ecef_to_lla(surface + 1234.5 * up), [lat, lon, 1234.5], atol=1e-8
    )


def test_enu_round_trip() -> None:
    lla0 = np.array([LAT45, 0.2, 150.0])
    enu = np.random.default_rng(1).uniform(-5e4, 5e4, (1000, 3))
    back = earth.lla_to_enu(earth.enu_to_lla(enu, lla0), lla0)
    np.testing.assert_allclose(back, enu, atol=1e-8)
    np.testing.assert_allclose(earth.lla_to_enu(lla0, lla0), 0.0, atol=1e-9)


def test_small_geodetic_offsets_map_to_metres_via_radii() -> None:
    lat0, lon0, h0 = LAT45, 0.2, 150.0
    rm, rn = (float(r) for r in earth.radii(lat0))
    dlat, dlon, dh = 1e-6, 2e-6, 3.0
    enu = earth.lla_to_enu(
        np.array([[lat0 + dlat, lon0, h0], [lat0, lon0 + dlon, h0], [lat0, lon0, h0 + dh]]),
        np.array([lat0, lon0, h0]),
    )
    north = (rm + h0) * dlat
    east = (rn + h0) * np.cos(lat0) * dlon
    assert enu[0, 1] == pytest.approx(north, rel=1e-5)
    assert enu[1, 0] == pytest.approx(east, rel=1e-5)
    np.testing.assert_allclose(enu[2], [0.0, 0.0, dh], atol=1e-9)
    # The tangent plane leaves the curved surface: up drops by d²/(2R).
    assert enu[0, 2] == pytest.approx(-(north**2) / (2 * (rm + h0)), rel=1e-3)
    assert enu[1, 2] == pytest.approx(-(east**2) / (2 * (rn + h0)), rel=1e-3)


def test_wrong_shapes_are_rejected() -> None:
    with pytest.raises(ValueError, match="lla0"):
        earth.lla_to_enu(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="xyz_m"):
        earth.ecef_to_lla(np.zeros(2))
