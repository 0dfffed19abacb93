"""NavigationSession: which raw samples reach the Navigator."""

from __future__ import annotations

import math

import numpy as np

from inalign_core.alignment import Aligner, AlignerConfig
from inalign_core.imu import NoiseModel
from inalign_core.pipeline import SAME_STAMP_S, NavigationSession, NavSessionConfig
from inalign_core.simulate import make_scenario, simulate


def test_the_alignments_last_sample_is_ignored_even_a_float_step_later() -> None:
    scenario = make_scenario("static-pendulum", duration_s=14.0, rest_s=12.0)
    sim = simulate(scenario, imu="gx2", seed=2)
    lat = math.radians(scenario.lat_deg)
    noise = NoiseModel.gx2()
    aligner = Aligner(
        AlignerConfig(lat_rad=lat, h_m=scenario.height_m, min_static_s=5.0, max_static_s=8.0),
        noise,
    )
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned and result.window_end_s is not None
    session = NavigationSession(
        result, noise, config=NavSessionConfig(lat_rad=lat, h_m=scenario.height_m)
    )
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
