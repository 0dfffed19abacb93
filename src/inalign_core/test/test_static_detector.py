"""Tests of the GLRT stationarity detector: statistics, thresholds, streaming, real rests."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from inalign_core import simulate
from inalign_core.imu import ImuSample, NoiseModel, deg_s_to_rad_s, mg_to_m_s2
from inalign_core.static_detector import (
    GlrtConfig,
    RestPeriod,
    StaticDetection,
    StaticDetectorError,
    StreamingStaticDetector,
    WindowDecision,
    detect_static,
    glrt_statistic,
    glrt_threshold,
)
from inalign_core.types import FloatArray

G = 9.80665


def static_record(
    n: int, rate_hz: float, sigma_g: float, sigma_a: float, seed: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A tilted unit at rest: white Gaussian noise only."""
    rng = np.random.default_rng(seed)
    up_b = np.array([0.3, -0.2, 0.93])
    up_b /= np.linalg.norm(up_b)
    stamps = 50.0 + np.arange(n) / rate_hz
    gyro = sigma_g * rng.standard_normal((n, 3))
    accel = G * up_b + sigma_a * rng.standard_normal((n, 3))
    return stamps, gyro, accel


def stream(
    config: GlrtConfig,
    stamps: FloatArray,
    gyro: FloatArray,
    accel: FloatArray,
    chunks: list[int],
) -> StaticDetection:
    """Run the streaming detector over the record in the given chunk sizes (then the rest)."""
    det = StreamingStaticDetector(config)
    stats: list[FloatArray] = []
    windows: list[npt.NDArray[np.bool_]] = []
    flags: list[npt.NDArray[np.bool_]] = []
    rests: list[RestPeriod] = []
    i = 0
    for k in [*chunks, stamps.size]:
        k = min(k, stamps.size - i)
        if k <= 0:
            break
        if k == 1:
            u = det.add(ImuSample(float(stamps[i]), gyro[i], accel[i]))
        else:
            u = det.update(stamps[i : i + k], gyro[i : i + k], accel[i : i + k])
        assert u.statistic.size == k
        assert u.flags_start_index == sum(f.size for f in flags)
        stats.append(u.statistic)
        windows.append(u.window_static)
        flags.append(u.static)
        rests.extend(u.rest_periods)
        i += k
    end = det.finish()
    flags.append(end.static)
    rests.extend(end.rest_periods)
    return StaticDetection(
        stamps,
        np.concatenate(stats),
        np.concatenate(windows),
        np.concatenate(flags),
        tuple(rests),
    )


def assert_identical(a: StaticDetection, b: StaticDetection) -> None:
    assert np.array_equal(a.statistic, b.statistic, equal_nan=True)
    assert np.array_equal(a.window_static, b.window_static)
    assert np.array_equal(a.static, b.static)
    assert a.rest_periods == b.rest_periods


# --- the statistic and its threshold ------------------------------------------------------------


def test_statistic_at_rest_is_chi_square_with_6w_minus_2_dof() -> None:
    w, rate, sigma_g, sigma_a = 20, 100.0, 0.01, 0.02
    _, gyro, accel = static_record(20 * 20_000, rate, sigma_g, sigma_a, seed=1)
    config = GlrtConfig(window=w, sigma_gyro_rad_s=sigma_g, sigma_accel_m_s2=sigma_a, threshold=1.0)
    t = glrt_statistic(gyro, accel, config)[::w]  # disjoint windows: independent
    assert np.mean(w * t) == pytest.approx(6 * w - 2, rel=0.01)
    assert np.var(w * t) == pytest.approx(2 * (6 * w - 2), rel=0.05)
    # The threshold for a 1 % false alarm is exceeded by 1 % of the windows at rest.
    exceed = np.mean(t >= glrt_threshold(w, 0.01))
    assert exceed == pytest.approx(0.01, abs=0.003)


def test_bias_within_the_tolerance_keeps_the_false_alarm_rate() -> None:
    w, rate, sigma_g, sigma_a = 20, 100.0, 0.01, 0.02
    _, gyro, accel = static_record(20 * 20_000, rate, sigma_g, sigma_a, seed=2)
    bias = np.array([0.012, -0.01, 0.02])  # |b| = 2.5 σ_g, unknown to the detector
    accel_bias = 0.05 * accel / np.linalg.norm(accel, axis=1, keepdims=True)  # along gravity
    gamma = glrt_threshold(w, 0.01)
    tolerant = GlrtConfig(
        window=w,
        sigma_gyro_rad_s=sigma_g,
        sigma_accel_m_s2=sigma_a,
        threshold=gamma,
        gyro_bias_tolerance_rad_s=float(np.linalg.norm(bias)),
        gravity_tolerance_m_s2=0.05,
    )
    t = glrt_statistic(gyro + bias, accel + accel_bias, tolerant)[::w]
    assert np.mean(t >= gamma) <= 0.01 + 0.003
    # Without the tolerances, these rest windows would nearly all be called motion.
    strict = GlrtConfig(window=w, sigma_gyro_rad_s=sigma_g, sigma_accel_m_s2=sigma_a, threshold=1)
    assert np.mean(glrt_statistic(gyro + bias, accel + accel_bias, strict)[::w] >= gamma) > 0.9


def test_threshold_and_tolerances_from_the_noise_model() -> None:
    noise = NoiseModel.gx2()
    cfg = GlrtConfig.from_noise_model(noise, 100.0, window_s=0.2)
    assert cfg.window == 20
    # ARW 3.5 deg/√h at 100 Hz: 3.5/60 deg/√s × 10 = 0.583 deg/s per sample.
    assert math.degrees(cfg.sigma_gyro_rad_s) == pytest.approx(3.5 / 60 * 10, rel=1e-12)
    assert cfg.threshold == pytest.approx(glrt_threshold(20, 1e-3))
    # 2 σ of a 0.2 deg/s per-axis turn-on bias, as a norm over three axes; 2 × 5 mg.
    assert math.degrees(cfg.gyro_bias_tolerance_rad_s) == pytest.approx(0.4 * math.sqrt(3))
    assert cfg.gravity_tolerance_m_s2 == pytest.approx(mg_to_m_s2(10.0))
    wider = GlrtConfig.from_noise_model(noise, 100.0, window_s=0.2, margin=1.5)
    assert wider.threshold == pytest.approx(1.5 * cfg.threshold)
    known = GlrtConfig.from_noise_model(
        noise, 100.0, gyro_bias_rad_s=[0.001, 0.0, 0.0], gyro_bias_sigma_rad_s=1e-5
    )
    assert known.gyro_bias_tolerance_rad_s == pytest.approx(2e-5 * math.sqrt(3))
    np.testing.assert_array_equal(known.gyro_bias_rad_s, [0.001, 0.0, 0.0])


# --- decisions: windows, hysteresis, minimum duration -----------------------------------------


def spiky_record(spikes: list[tuple[float, float]]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """20 s at rest (100 Hz) with rotations of 20 deg/s during the given (start, end) s."""
    stamps, gyro, accel = static_record(2000, 100.0, 0.01, 0.02, seed=4)
    t = stamps - stamps[0]
    for a, b in spikes:
        gyro[(t >= a) & (t < b), 2] += deg_s_to_rad_s(20.0)
    return stamps, gyro, accel


CFG = GlrtConfig(
    window=10,
    sigma_gyro_rad_s=0.01,
    sigma_accel_m_s2=0.02,
    threshold=glrt_threshold(10, 1e-4),
    min_rest_s=1.0,
    max_gap_s=0.25,
)


def test_a_brief_spike_does_not_split_a_rest() -> None:
    stamps, gyro, accel = spiky_record([(10.0, 10.1)])
    det = detect_static(stamps, gyro, accel, CFG)
    assert not np.all(det.window_static[CFG.window - 1 :])  # the spike is seen ...
    assert len(det.rest_periods) == 1  # ... and bridged
    assert det.rest_periods[0].start_index == 0 and det.rest_periods[0].end_index == 1999
    assert np.all(det.static)


def test_motion_longer_than_the_gap_splits_the_rest_and_short_rests_are_dropped() -> None:
    stamps, gyro, accel = spiky_record([(8.0, 9.0), (9.6, 12.0)])
    det = detect_static(stamps, gyro, accel, CFG)
    t0 = stamps[0]
    # Rests: 0 ... ~8 and ~12 ... 20; the 0.6 s pause at 9.0-9.6 is shorter than min_rest_s.
    assert [(round(r.start_stamp - t0), round(r.end_stamp - t0)) for r in det.rest_periods] == [
        (0, 8),
        (12, 20),
    ]
    first, second = det.rest_periods
    # A window is at rest only if all its samples are: the rest ends at the last sample
    # before the motion and starts at the first after it.
    assert first.end_stamp - t0 == pytest.approx(7.99, abs=1e-9)
    assert second.start_stamp - t0 == pytest.approx(12.0, abs=1e-9)
    assert not np.any(det.static[(stamps - t0 > 8.0) & (stamps - t0 < 12.0)])


@pytest.mark.parametrize(("rate_deg_s", "moving"), [(5.0, True), (3.0, True), (0.3, False)])
def test_a_turn_about_the_vertical_is_motion_once_above_the_bias_tolerance(
    rate_deg_s: float, moving: bool
) -> None:
    # Gravity does not change in the body: only the gyro term can see it. The GX2 detector
    # tolerates 0.69 deg/s of unknown constant offset; a turn is seen once it exceeds that by
    # about 1.6 σ_g (0.58 deg/s per sample over W = 20 samples), a slower one is taken as bias.
    stamps, gyro, accel = static_record(1000, 100.0, float(deg_s_to_rad_s(0.5)), 0.02, seed=5)
    gyro += deg_s_to_rad_s(rate_deg_s) * accel / np.linalg.norm(accel, axis=1, keepdims=True)
    cfg = GlrtConfig.from_noise_model(NoiseModel.gx2(), 100.0)
    det = detect_static(stamps, gyro, accel, cfg)
    assert (det.rest_periods == ()) is moving
    assert np.mean(det.window_static[cfg.window - 1 :]) == pytest.approx(
        0.0 if moving else 1.0, abs=0.02
    )


# --- streaming equals batch ---------------------------------------------------------------------


def test_streaming_gives_the_batch_decisions_for_any_chunking() -> None:
    sim = simulate.simulate(simulate.make_scenario("stop-and-go", duration_s=60.0), "gx2", seed=7)
    cfg = GlrtConfig.from_noise_model(NoiseModel.gx2(), sim.scenario.rate_hz)
    batch = detect_static(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, cfg)
    assert len(batch.rest_periods) >= 4
    rng = np.random.default_rng(0)
    chunkings = [
        [1] * 3500,  # sample by sample through the first rest and two stops
        list(rng.integers(1, 40, 400)),
        list(rng.integers(1, 2000, 20)),
        [cfg.window - 1, cfg.window, cfg.window + 1, 7, 8, 9],
        [],  # all at once
    ]
    for chunks in chunkings:
        got = stream(cfg, sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, [int(c) for c in chunks])
        assert_identical(got, batch)


def test_samples_one_by_one_get_the_decisions_of_blocks() -> None:
    sim = simulate.simulate(simulate.make_scenario("stop-and-go", duration_s=30.0), "gx2", seed=3)
    cfg = GlrtConfig.from_noise_model(NoiseModel.gx2(), sim.scenario.rate_hz)
    statistic, whole = WindowDecision(cfg).update(sim.gyro_rad_s, sim.accel_m_s2)
    mixed = WindowDecision(cfg)
    got: list[bool] = []
    k = 0
    # One by one through the first window and beyond, a block in between (its statistics
    # show the windows the samples before left), one by one on, a block again.
    for size in [1] * (cfg.window + 30) + [57] + [1] * 400 + [50]:
        if size == 1:
            one, flag = mixed.update(sim.gyro_rad_s[k : k + 1], sim.accel_m_s2[k : k + 1])
            np.testing.assert_array_equal(one, statistic[k : k + 1])
            got.extend(flag)
        else:
            block, flags = mixed.update(sim.gyro_rad_s[k : k + size], sim.accel_m_s2[k : k + size])
            np.testing.assert_array_equal(block, statistic[k : k + size])
            got.extend(flags)
        k += size
    assert 0 < sum(got) < len(got)
    np.testing.assert_array_equal(got, whole[:k])


def test_streaming_reports_a_rest_as_soon_as_it_lasts_the_minimum() -> None:
    stamps, gyro, accel = spiky_record([(12.0, 20.0)])
    det = StreamingStaticDetector(CFG)
    seen_at = None
    for i in range(stamps.size):
        det.update(stamps[i : i + 1], gyro[i : i + 1], accel[i : i + 1])
        if seen_at is None and det.rest_started_at is not None:
            seen_at = stamps[i] - stamps[0]
    # A sample's flag is known once the last window containing it is in: W - 1 samples later.
    assert seen_at == pytest.approx(CFG.min_rest_s + (CFG.window - 1) / 100.0, abs=0.011)
    assert not det.window_static  # moving at the end
    assert det.samples_seen == stamps.size


def test_simulated_rests_are_found_with_the_gx2_noise_model() -> None:
    sim = simulate.simulate("stop-and-go", "gx2", seed=8)
    cfg = GlrtConfig.from_noise_model(NoiseModel.gx2(), sim.scenario.rate_hz)
    found = detect_static(sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, cfg).rest_periods
    truth = sim.rest_windows
    assert len(found) == len(truth)
    for rest, (start, end) in zip(found, truth, strict=True):
        # The whole true rest is covered; the smooth (septic) stops and starts make the last
        # and first moments of motion too gentle for GX2 noise, so rests grow a little.
        assert rest.start_stamp <= start + 1e-9 and rest.end_stamp >= end - 1e-9
        assert rest.start_stamp > start - 0.4 and rest.end_stamp < end + 0.4


# --- bad input ------------------------------------------------------------------------------------


def test_bad_input_raises_clear_errors() -> None:
    stamps, gyro, accel = static_record(100, 100.0, 0.01, 0.02, seed=9)
    with pytest.raises(StaticDetectorError, match="backwards"):
        detect_static(stamps[::-1], gyro, accel, CFG)
    bad = gyro.copy()
    bad[5, 1] = np.nan
    with pytest.raises(StaticDetectorError, match="NaN"):
        detect_static(stamps, bad, accel, CFG)
    with pytest.raises(StaticDetectorError, match="expected"):
        detect_static(stamps, gyro[:, :2], accel, CFG)
    det = StreamingStaticDetector(CFG)
    det.update(stamps[50:], gyro[50:], accel[50:])
    with pytest.raises(StaticDetectorError, match="between calls"):
        det.update(stamps[:10], gyro[:10], accel[:10])
    with pytest.raises(StaticDetectorError, match="window"):
        GlrtConfig(window=1, sigma_gyro_rad_s=0.01, sigma_accel_m_s2=0.02, threshold=8.0)
    with pytest.raises(StaticDetectorError, match="sigma_gyro"):
        GlrtConfig(window=10, sigma_gyro_rad_s=0.0, sigma_accel_m_s2=0.02, threshold=8.0)
    with pytest.raises(StaticDetectorError, match="false_alarm"):
        glrt_threshold(10, 1.5)


def test_a_record_shorter_than_a_window_has_no_rest() -> None:
    stamps, gyro, accel = static_record(5, 100.0, 0.01, 0.02, seed=10)
    det = detect_static(stamps, gyro, accel, CFG)
    assert np.all(np.isnan(det.statistic)) and not np.any(det.static)
    assert_identical(stream(CFG, stamps, gyro, accel, [1, 1, 1]), det)


# --- real data: BROAD trials (myon aktos-t MEMS IMU, 285.714 Hz) -------------------------------


def _shared_dir() -> Path:
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "Makefile").is_file():
            return parent.parent / "shared"
    return here.parents[3].parent / "shared"


BROAD = _shared_dir() / "data" / "real" / "broad"
# Initial rest ends (s after the first stamp) and all rests listed in the data README.
BROAD_TRIALS = {
    "05_undisturbed_slow_rotation_with_breaks_B": [
        (0.0, 34.8),
        (68.6, 75.5),
        (101.4, 124.2),
        (147.1, 157.1),
        (178.9, 207.2),
    ],
    "09_undisturbed_fast_rotation_with_breaks_B": [
        (0.0, 29.8),
        (59.6, 70.1),
        (97.4, 107.8),
        (136.7, 145.1),
        (167.0, 188.0),
    ],
    "14_undisturbed_slow_translation_with_breaks_B": [
        (0.0, 41.7),
        (73.1, 81.5),
        (103.4, 113.3),
        (133.7, 144.1),
        (165.5, 193.9),
    ],
}
BROAD_RATE_HZ = 285.714

# The sensor's noise, as a user would write it from a static log: per-sample standard
# deviations measured in the first 30 s of trial 05 (gyro 0.099, 0.083, 0.101 deg/s; accel
# 0.043, 0.047, 0.070 m/s²) as white-noise densities; turn-on gyro bias σ 0.2 deg/s (the
# README's rest bias is about +0.20, +0.12, -0.23 deg/s, uncalibrated here); accel bias σ 5 mg.
BROAD_NOISE = NoiseModel(
    gyro_arw_rad_sqrt_s=deg_s_to_rad_s(np.array([0.099, 0.083, 0.101])) / math.sqrt(BROAD_RATE_HZ),
    gyro_bias_instability_rad_s=np.zeros(3),
    gyro_bias_tau_s=np.full(3, math.inf),
    accel_vrw_m_s_sqrt_s=np.array([0.043, 0.047, 0.070]) / math.sqrt(BROAD_RATE_HZ),
    accel_bias_instability_m_s2=np.zeros(3),
    accel_bias_tau_s=np.full(3, math.inf),
    gyro_bias_sigma_rad_s=deg_s_to_rad_s(0.2),
    accel_bias_sigma_m_s2=mg_to_m_s2(5.0),
)


@cache
def read_broad(name: str) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Stamps, gyro and accel of /imu/data_raw of one BROAD bag."""
    bag = BROAD / name
    if not bag.is_dir():
        pytest.skip(f"BROAD data not found at {bag} (needs the shared data folder)")
    rosbags = pytest.importorskip("rosbags.highlevel")
    from rosbags.typesys import Stores, get_typestore

    stamps, gyro, accel = [], [], []
    with rosbags.AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic == "/imu/data_raw"]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamps.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
            w, a = msg.angular_velocity, msg.linear_acceleration
            gyro.append((w.x, w.y, w.z))
            accel.append((a.x, a.y, a.z))
    return np.array(stamps), np.array(gyro), np.array(accel)


@pytest.mark.parametrize("name", list(BROAD_TRIALS))
def test_broad_rests_are_found_with_one_parameter_set(name: str) -> None:
    stamps, gyro, accel = read_broad(name)
    cfg = GlrtConfig.from_noise_model(BROAD_NOISE, BROAD_RATE_HZ)  # defaults otherwise
    rests = detect_static(stamps, gyro, accel, cfg).rest_periods
    listed = BROAD_TRIALS[name]
    t0 = stamps[0]
    # End of the initial rest (where alignment would stop) within 0.5 s of the listed time.
    assert rests[0].start_index == 0
    assert rests[0].end_stamp - t0 == pytest.approx(listed[0][1], abs=0.5)
    # Every listed rest is found once, with both ends near the listed ones (the README's
    # simple rule, |ω| < 1.5 deg/s and a 2 % accel-norm spread, is a different detector).
    assert len(rests) == len(listed)
    for rest, (start, end) in zip(rests, listed, strict=True):
        assert rest.start_stamp - t0 == pytest.approx(start, abs=0.75)
        assert rest.end_stamp - t0 == pytest.approx(end, abs=0.75)


def test_broad_streaming_equals_batch() -> None:
    stamps, gyro, accel = read_broad("09_undisturbed_fast_rotation_with_breaks_B")
    cfg = GlrtConfig.from_noise_model(BROAD_NOISE, BROAD_RATE_HZ)
    chunks = [int(c) for c in np.random.default_rng(1).integers(1, 600, 200)]
    batch = detect_static(stamps, gyro, accel, cfg)
    assert_identical(stream(cfg, stamps, gyro, accel, chunks), batch)
