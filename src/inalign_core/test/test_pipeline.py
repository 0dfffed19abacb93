"""NavigationSession: which raw samples reach the Navigator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inalign_core.alignment import Aligner, AlignerConfig, AlignmentResult
from inalign_core.imu import Calibration, NoiseModel
from inalign_core.pipeline import SAME_STAMP_S, NavigationSession, NavSessionConfig, reinitialise
from inalign_core.rotation import quat_conjugate, quat_multiply, quat_to_rotvec
from inalign_core.simulate import Simulation, make_scenario, simulate


def _aligned(duration_s: float, seed: int) -> tuple[Simulation, AlignmentResult, NoiseModel]:
    """A simulated static-pendulum run (12 s of rest first) and its alignment."""
    scenario = make_scenario("static-pendulum", duration_s=duration_s, rest_s=12.0)
    sim = simulate(scenario, imu="gx2", seed=seed)
    noise = NoiseModel.gx2()
    aligner = Aligner(
        AlignerConfig(
            lat_rad=math.radians(scenario.lat_deg),
            h_m=scenario.height_m,
            min_static_s=5.0,
            max_static_s=8.0,
        ),
        noise,
    )
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned and result.window_end_s is not None
    return sim, result, noise


def _session_config(sim: Simulation, mode: str = "full") -> NavSessionConfig:
    scenario = sim.scenario
    return NavSessionConfig(
        mode=mode, lat_rad=math.radians(scenario.lat_deg), h_m=scenario.height_m
    )


def test_the_alignments_last_sample_is_ignored_even_a_float_step_later() -> None:
    sim, result, noise = _aligned(14.0, seed=2)
    assert result.window_end_s is not None
    session = NavigationSession(result, noise, config=_session_config(sim))
    k = int(np.searchsorted(sim.stamps, result.window_end_s))
    assert sim.stamps[k] == result.window_end_s
    # The window's last sample as a live node gets it back from a message: its stamp in
    # integer nanoseconds, then a float again, one float64 step (2.4e-7 s) from the original.
    end = result.window_end_s
    echoed = np.nextafter(end, math.inf)
    assert 0.0 < echoed - end < SAME_STAMP_S
    before = np.array([end - 0.01, end, echoed])
    out = session.process(
        before, np.tile(sim.gyro_rad_s[k], (3, 1)), np.tile(sim.accel_m_s2[k], (3, 1)), None
    )
    assert len(out) == 0
    assert session.navigator.stats.before_start == 3
    # The next sample starts navigation.
    out = session.process(
        sim.stamps[k + 1 : k + 3],
        sim.gyro_rad_s[k + 1 : k + 3],
        sim.accel_m_s2[k + 1 : k + 3],
        sim.mag_t[k + 1 : k + 3],
    )
    np.testing.assert_array_equal(out.stamp_s, sim.stamps[k + 1 : k + 3])
    assert session.navigator.stats.before_start == 3


@pytest.mark.parametrize("mode", ["full", "coarse"])
@pytest.mark.parametrize("calibrated", [False, True])
def test_samples_one_by_one_navigate_as_one_block(mode: str, calibrated: bool) -> None:
    sim, result, noise = _aligned(20.0, seed=3)
    calibration = (
        Calibration(
            gyro_bias_rad_s=np.array([1e-4, -2e-4, 3e-4]),
            accel_matrix=np.array([[1.001, 0.002, 0.0], [0.0, 0.999, 0.001], [0.0, 0.0, 1.0]]),
            mag_hard_iron_t=np.array([1e-6, 0.0, -2e-6]),
        )
        if calibrated
        else None
    )
    config = _session_config(sim, mode)
    whole, single = (NavigationSession(result, noise, calibration, config) for _ in range(2))
    k0 = int(np.searchsorted(sim.stamps, result.window_end_s)) - 2  # the last two, and the end
    t = sim.stamps[k0 : k0 + 900].copy()
    w = sim.gyro_rad_s[k0 : k0 + 900].copy()
    f = sim.accel_m_s2[k0 : k0 + 900].copy()
    m = sim.mag_t[k0 : k0 + 900].copy()
    w[100, 1] = np.nan  # dropped
    f[200, 2] = np.inf
    t[300] = t[299]  # a stamp that does not increase
    t[400:] += 0.5  # a gap
    m[500:520] = np.nan  # no magnetometer
    m[600, 0] = np.nan
    # One by one, as a live node gives them; those without a magnetometer reading (None)
    # are the block's NaN rows.
    parts = [
        single.process(
            t[k : k + 1], w[k : k + 1], f[k : k + 1], None if 700 <= k < 710 else m[k : k + 1]
        )
        for k in range(t.shape[0])
    ]
    m[700:710] = np.nan
    expected = whole.process(t, w, f, m)
    for name in (
        "stamp_s",
        "q_enu_flu",
        "pos_enu_m",
        "vel_body_m_s",
        "pose_cov",
        "twist_cov",
        "accel_bias_m_s2",
    ):
        got = np.concatenate([getattr(part, name) for part in parts])
        np.testing.assert_array_equal(got, getattr(expected, name), err_msg=name)
    assert single.navigator.stats == whole.navigator.stats
    assert single.static_samples == whole.static_samples
    if mode == "full":
        assert 0 < single.static_samples < t.shape[0]
    stats = single.navigator.stats
    assert stats.before_start == 3 and stats.non_finite == 2 and stats.non_monotonic == 1
    np.testing.assert_array_equal(single.navigator.covariance, whole.navigator.covariance)
    np.testing.assert_array_equal(single.navigator.gyro_bias_rad_s, whole.navigator.gyro_bias_rad_s)


def test_a_newer_result_takes_over_at_the_present_where_the_unit_is_without_going_back() -> None:
    # Aligned at the first rest, driven 2 m, then aligned again at the next stop: the
    # session from the second result starts where the first had the unit.
    scenario = make_scenario("stop-and-go", duration_s=36.0, rest_s=12.0, stop_s=10.0)
    sim = simulate(scenario, imu="gx2", seed=5)
    noise = NoiseModel.gx2()
    site = {"lat_rad": math.radians(scenario.lat_deg), "h_m": scenario.height_m}
    config = AlignerConfig(min_static_s=5.0, max_static_s=6.0, **site)  # type: ignore[arg-type]
    first = Aligner(config, noise).add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert first is not None and first.aligned
    t0 = float(sim.stamps[0])
    stop = sim.stamps >= t0 + 16.5  # the second stop, from its start
    second = Aligner(config, noise).add(
        sim.stamps[stop], sim.gyro_rad_s[stop], sim.accel_m_s2[stop], sim.mag_t[stop]
    )
    assert second is not None and second.aligned and second.window_end_s is not None
    session = NavigationSession(result=first, noise=noise, config=_session_config(sim), track_s=5.0)
    present = second.window_end_s + 0.3  # the newer result arrives while navigating
    now = sim.stamps <= present
    session.process(sim.stamps[now], sim.gyro_rad_s[now], sim.accel_m_s2[now], sim.mag_t[now])
    assert session.navigator.stamp_s == float(sim.stamps[now][-1])
    buffered = now & (sim.stamps > present - 5.0)
    samples = (sim.stamps[buffered], sim.gyro_rad_s[buffered], sim.accel_m_s2[buffered])
    newer, out, change = reinitialise(session, second, *samples, sim.mag_t[buffered])
    assert len(out) == 0  # nothing after the present yet: nothing published twice
    assert change.samples == int(np.count_nonzero(buffered & (sim.stamps > second.window_end_s)))
    assert change.result_s == second.window_end_s and change.present_s == session.navigator.stamp_s

    # Where the unit is (2 m from the start) carries over: not back to the origin.
    old_pos, _ = session.position_at(change.present_s)
    new_pos, new_cov = newer.position_at(change.present_s)
    assert float(np.linalg.norm(old_pos[0:2])) > 1.5
    assert float(np.linalg.norm(new_pos - old_pos)) < 0.05
    np.testing.assert_allclose(change.position_change_m, new_pos - old_pos, atol=1e-12)
    # ... with its uncertainty: the new result says nothing about where the unit is.
    _, old_cov = session.position_at(second.window_end_s)
    assert np.all(np.diag(new_cov) >= np.diag(old_cov))
    # The attitude is the newer result's (at rest the same at the present, but for what the
    # new session's first updates over those 0.3 s move it: a few hundredths of a degree).
    assert second.q_enu_flu is not None
    expected = quat_to_rotvec(
        quat_multiply(second.q_enu_flu, quat_conjugate(session.navigator.q_enu_flu))
    )
    assert change.attitude_change_rad == pytest.approx(float(np.linalg.norm(expected)), abs=1e-3)

    # From the present on, the newer session publishes: its stamps follow the earlier ones.
    later = (sim.stamps > present) & (sim.stamps <= present + 1.0)
    nxt = newer.process(
        sim.stamps[later], sim.gyro_rad_s[later], sim.accel_m_s2[later], sim.mag_t[later]
    )
    np.testing.assert_array_equal(nxt.stamp_s, sim.stamps[later])
    assert nxt.stamp_s[0] > session.navigator.stamp_s
