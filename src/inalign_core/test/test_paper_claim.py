"""The paper's claim: fine alignment at rest makes unaided navigation through a swing drift less.

On `static-pendulum` (rest, then a swing mainly in roll) with a GX2-class unit, navigating
through the swing with no aiding, the position error 10 s after the swing starts is at most
a third with paper-mode fine alignment (zero velocity + position hold) of what it is after
coarse alignment alone, on the mean over 20 seeds.
"""

from __future__ import annotations

import math

import numpy as np

from inalign_core.alignment import Aligner, AlignerConfig
from inalign_core.imu import NoiseModel
from inalign_core.pipeline import NavigationSession, NavSessionConfig
from inalign_core.simulate import make_scenario, simulate

REST_S = 30.0
AFTER_S = 10.0


def _position_error_m(seed: int, mode: str) -> float:
    scenario = make_scenario(
        "static-pendulum", duration_s=REST_S + AFTER_S + 1.0, rest_s=REST_S, yaw_deg=40.0 * seed
    )
    sim = simulate(scenario, imu="gx2", seed=seed)
    lat = math.radians(scenario.lat_deg)
    noise = NoiseModel.gx2()
    cfg = AlignerConfig(
        mode=mode, lat_rad=lat, h_m=scenario.height_m, min_static_s=10.0, max_static_s=REST_S
    )
    aligner = Aligner(cfg, noise)
    result = aligner.add(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t)
    assert result is not None and result.aligned, result
    assert result.window_end_s is not None
    session = NavigationSession(
        result, noise, config=NavSessionConfig(mode=mode, lat_rad=lat, h_m=scenario.height_m)
    )
    out = session.process(*aligner.leftover())
    t_eval = scenario.t0_s + REST_S + AFTER_S
    k = int(np.argmin(np.abs(out.stamp_s - t_eval)))
    i_end = int(np.searchsorted(sim.stamps, result.window_end_s))
    i_eval = int(np.searchsorted(sim.stamps, out.stamp_s[k]))
    truth = sim.truth.pos_enu_m[i_eval] - sim.truth.pos_enu_m[i_end]
    return float(np.linalg.norm(out.pos_enu_m[k] - truth))


def test_paper_mode_fine_alignment_cuts_the_swing_drift_to_a_third_of_coarse() -> None:
    coarse = [_position_error_m(seed, "coarse") for seed in range(20)]
    paper = [_position_error_m(seed, "paper") for seed in range(20)]
    assert float(np.mean(paper)) <= float(np.mean(coarse)) / 3.0, (np.mean(paper), np.mean(coarse))
