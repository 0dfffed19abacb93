"""The compiled filter epoch and outputs against the numpy code they replace."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from inalign_core import aot, ekf, filter_kernels, strapdown
from inalign_core import navigation as nav
from inalign_core.imu import NoiseModel
from inalign_core.simulate import make_scenario, simulate
from inalign_core.types import FloatArray

OUTPUTS = (
    "q_enu_flu",
    "pos_enu_m",
    "vel_enu_m_s",
    "vel_body_m_s",
    "omega_body_rad_s",
    "pose_cov",
    "twist_cov",
    "accel_bias_m_s2",
)


# Navigator configurations both codes are compared in: the IMU-rate filter, 10 Hz while
# moving with declination, scale-factor states with position hold and a ZARU floor.
CONFIGS = [
    nav.NavConfig(),
    nav.NavConfig(moving_filter_rate_hz=10.0, mag_rate_hz=1.0, declination_rad=0.1),
    nav.NavConfig(scale_factors=True, position_hold_when_static=True, zaru_sigma_floor_rad_s=1e-4),
]
CONFIG_IDS = ["imu-rate", "moving-10hz", "scale-factors-hold"]


@pytest.fixture(scope="module")
def record() -> tuple[FloatArray, ...]:
    """20 s of noisy gx2 data: 8 s at rest, then a pendulum swing (a wrong rest flag inside)."""
    sim = simulate(
        make_scenario("static-pendulum", duration_s=20.0, rest_s=8.0, rate_hz=100.0),
        imu="gx2",
        seed=3,
    )
    static = np.zeros(sim.stamps.shape[0], dtype=bool)
    static[:750] = True
    static[1500:1600] = True  # swinging: the gates reject most of these updates
    tr = sim.truth
    lla = np.array([tr.lat_rad[0], tr.lon_rad[0], tr.h_m[0]])
    return sim.stamps, sim.gyro_rad_s, sim.accel_m_s2, sim.mag_t, static, tr.q_enu_flu[0], lla


@pytest.fixture
def compiled() -> Iterator[None]:
    if filter_kernels.load() is None:
        pytest.skip("numba is not installed")
    yield
    strapdown.use_compiled("auto")


def _navigator(record: tuple[FloatArray, ...], config: nav.NavConfig, code: str) -> nav.Navigator:
    stamps, _, _, _, _, q0, lla = record
    noise = NoiseModel.gx2()
    strapdown.use_compiled(code)
    init = nav.NavInitialState(
        stamp_s=float(stamps[0]),
        q_enu_flu=q0,
        lat_rad=float(lla[0]),
        lon_rad=float(lla[1]),
        h_m=float(lla[2]),
        attitude_cov_rad2=np.radians([0.5, 0.5, 2.0]) ** 2,
        gyro_bias_cov=noise.gyro_bias_sigma_rad_s**2,
        accel_bias_cov=noise.accel_bias_sigma_m_s2**2,
    )
    return nav.Navigator(init, noise, config)


@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_compiled_epochs_and_outputs_equal_the_numpy_code(
    record: tuple[FloatArray, ...], config: nav.NavConfig, compiled: None
) -> None:
    stamps, gyro, accel, mag, static = record[:5]
    runs = {}
    for code in ("python", "compiled"):
        navigator = _navigator(record, config, code)
        runs[code] = (navigator, navigator.process(stamps, gyro, accel, mag, static))
    (ref, out_ref), (fast, out_fast) = runs["python"], runs["compiled"]
    assert fast._kernels is not None and ref._kernels is None
    # The same updates accepted and rejected by the gates, every one.
    assert fast.ekf.accepted == ref.ekf.accepted
    assert fast.ekf.rejected == ref.ekf.rejected
    assert sum(ref.ekf.rejected.values()) > 0 and ref.ekf.accepted["zupt"] > 700
    assert fast.stats == ref.stats
    for name in OUTPUTS:
        a, b = getattr(out_ref, name), getattr(out_fast, name)
        # Rounding only: products summed in another order; the position is a difference
        # of ECEF coordinates, whose last bit is 1e-9 m.
        atol = 1e-8 if name == "pos_enu_m" else 1e-12 * np.max(np.abs(a))
        np.testing.assert_allclose(b, a, rtol=1e-11, atol=atol, err_msg=name)
    np.testing.assert_allclose(fast.ekf.P, ref.ekf.P, rtol=1e-10, atol=1e-12 * np.max(ref.ekf.P))
    np.testing.assert_allclose(fast.gyro_bias_rad_s, ref.gyro_bias_rad_s, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(fast.accel_bias_m_s2, ref.accel_bias_m_s2, rtol=1e-10, atol=1e-16)


def _troubled(record: tuple[FloatArray, ...]) -> tuple[FloatArray, ...]:
    """The record with a short gap (within the compiled prediction), a long one (beyond it),
    a NaN reading, a stamp going back and 1 s without magnetometer."""
    stamps, gyro, accel, mag, static = (np.array(a) for a in record[:5])
    stamps[1000:] += 0.5
    stamps[1400:] += 3.0
    stamps[1700:] += 0.3
    gyro[1100] = np.nan
    stamps[1200] = stamps[1199] - 0.001
    mag[800:900] = np.nan
    return stamps, gyro, accel, mag, static


@pytest.mark.parametrize("chunk", [2000, 37, 1])
@pytest.mark.parametrize("troubled", [False, True], ids=["clean", "troubled"])
@pytest.mark.parametrize(
    "config",
    [
        *CONFIGS,
        # Rest epochs every other sample: the samples after a change between rest and
        # motion hold the covariance of the epoch that change closed.
        nav.NavConfig(filter_rate_hz=50.0, moving_filter_rate_hz=10.0, mag_rate_hz=2.0),
    ],
    ids=[*CONFIG_IDS, "rest-50hz"],
)
def test_the_compiled_batch_equals_the_compiled_epochs_bit_for_bit(
    record: tuple[FloatArray, ...],
    config: nav.NavConfig,
    troubled: bool,
    chunk: int,
    compiled: None,
) -> None:
    # filter_kernels.navigate runs the whole batch (strapdown runs, epochs, outputs) in one
    # call; the reference is the Python sample loop calling the compiled epoch and outputs.
    stamps, gyro, accel, mag, static = _troubled(record) if troubled else record[:5]
    runs = []
    for whole_batch in (False, True):
        navigator = _navigator(record, config, "compiled")
        assert navigator._navigate_compiled
        navigator._navigate_compiled = whole_batch
        step = 2000 if not whole_batch else chunk
        outs = [
            navigator.process(
                stamps[a : a + step],
                gyro[a : a + step],
                accel[a : a + step],
                mag[a : a + step],
                static[a : a + step],
            )
            for a in range(0, stamps.shape[0], step)
        ]
        out = outs[0]
        for more in outs[1:]:
            out = nav.concatenate_outputs(out, more)
        runs.append((navigator, out))
    (ref, out_ref), (fast, out_fast) = runs
    assert fast.stats == ref.stats
    if troubled:
        assert (ref.stats.gaps, ref.stats.non_finite, ref.stats.non_monotonic) == (3, 1, 1)
    assert fast.ekf.accepted == ref.ekf.accepted and fast.ekf.rejected == ref.ekf.rejected
    for name in ("stamp_s", *OUTPUTS):
        np.testing.assert_array_equal(getattr(out_fast, name), getattr(out_ref, name), name)
    np.testing.assert_array_equal(fast.ekf.P, ref.ekf.P)
    assert fast._strapdown.mechanization_state() == ref._strapdown.mechanization_state()
    assert (fast._bg, fast._ba, fast._prev) == (ref._bg, ref._ba, ref._prev)


def test_long_filter_steps_keep_the_sample_loop(
    record: tuple[FloatArray, ...], compiled: None
) -> None:
    # Moving epochs every 2 s are beyond the compiled prediction's order-3 series.
    navigator = _navigator(record, nav.NavConfig(moving_filter_rate_hz=0.5), "compiled")
    assert navigator._kernels is not None and not navigator._navigate_compiled
    assert _navigator(record, nav.NavConfig(), "python")._navigate_compiled is False


def test_a_vertical_field_is_counted_as_unusable_by_both(
    record: tuple[FloatArray, ...], compiled: None
) -> None:
    stamps, gyro, accel, _, static = record[:5]
    vertical = np.tile([0.0, 0.0, 5e-5], (stamps.shape[0], 1))
    counts = []
    for code in ("python", "compiled"):
        navigator = _navigator(record, nav.NavConfig(), code)
        navigator.process(stamps[:300], gyro[:300], accel[:300], vertical[:300], static[:300])
        counts.append(navigator.stats.mag_unusable)
    assert counts[0] == counts[1] > 20


def test_a_broken_covariance_raises_the_same_error_in_both(
    record: tuple[FloatArray, ...], compiled: None
) -> None:
    stamps, gyro, accel, mag, static = record[:5]
    messages = []
    for code in ("python", "compiled"):
        navigator = _navigator(record, nav.NavConfig(), code)
        navigator.process(stamps[:10], gyro[:10], accel[:10], mag[:10], static[:10])
        navigator.ekf.P = -navigator.ekf.P
        with pytest.raises(ekf.EkfError) as caught:
            navigator.process(stamps[10:20], gyro[10:20], accel[10:20], mag[10:20], static[10:20])
        messages.append(str(caught.value))
    assert messages[0] == messages[1]
    assert "not positive definite" in messages[0]


def test_warm_up_compiles_every_kernel(compiled: None) -> None:
    kernels = filter_kernels.load()
    assert kernels is not None
    before = {name: getattr(k, "fallbacks", 0) for name, k in vars(kernels).items()}
    assert filter_kernels.warm_up()
    for name, kernel in vars(kernels).items():
        if isinstance(kernel, aot.Checked):
            # Built ahead of time: the warm-up's calls have the built argument types.
            assert kernel.fallbacks == before[name], name
        else:
            assert kernel.signatures, name
    jit = filter_kernels.jit_kernels()
    filter_kernels.exercise(jit, strapdown.jit_mechanize())
    for name, kernel in vars(jit).items():
        assert kernel.signatures, name


def test_compiled_glrt_statistic_is_the_numpy_one_bit_for_bit(
    record: tuple[FloatArray, ...], compiled: None
) -> None:
    from inalign_core import static_detector as sdet

    _, gyro, accel = record[:3]
    config = sdet.GlrtConfig(
        window=12,
        sigma_gyro_rad_s=1e-3,
        sigma_accel_m_s2=1e-2,
        threshold=3.0,
        gyro_bias_rad_s=np.array([1e-3, -2e-3, 5e-4]),
        gyro_bias_tolerance_rad_s=1e-3,
        gravity_m_s2=9.80,
        gravity_tolerance_m_s2=0.01,
    )
    expected = sdet.glrt_statistic(gyro, accel, config)
    assert np.ptp(expected) > 100.0  # rest and swing
    strapdown.use_compiled("compiled")
    decision = sdet.WindowDecision(config)
    got = np.concatenate(
        [decision.update(gyro[a : a + 37], accel[a : a + 37])[0] for a in range(0, 2000, 37)]
    )
    np.testing.assert_array_equal(got[11:], expected[:1989])


@pytest.mark.parametrize("troubled", [False, True], ids=["clean", "troubled"])
@pytest.mark.parametrize("config", CONFIGS, ids=CONFIG_IDS)
def test_the_built_kernels_give_the_jits_numbers_bit_for_bit(
    record: tuple[FloatArray, ...],
    config: nav.NavConfig,
    troubled: bool,
    built: filter_kernels.Kernels,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    stamps, gyro, accel, mag, static = _troubled(record) if troubled else record[:5]
    handed_on = [k.fallbacks for k in vars(built).values()]
    runs = []
    for kernels, mechanize in (
        (built, strapdown.compiled_kernel()),
        (filter_kernels.jit_kernels(), strapdown.jit_mechanize()),
    ):
        monkeypatch.setattr(filter_kernels, "load", lambda kernels=kernels: kernels)
        monkeypatch.setattr(strapdown._KERNEL, "compiled", mechanize)
        navigator = _navigator(record, config, "compiled")
        assert navigator._kernels is kernels
        out = []
        for a in range(0, stamps.shape[0], 300):  # whole batches and the Python loop's gaps
            b = a + 300
            out.append(navigator.process(stamps[a:b], gyro[a:b], accel[a:b], mag[a:b], static[a:b]))
        runs.append((navigator, out))
    (fast, out_fast), (jit, out_jit) = runs
    assert [k.fallbacks for k in vars(built).values()] == handed_on, (
        "a call went to the JIT: its argument types were not the built ones"
    )
    for name in ("stamp_s", *OUTPUTS):
        a = np.concatenate([getattr(o, name) for o in out_jit])
        b = np.concatenate([getattr(o, name) for o in out_fast])
        np.testing.assert_array_equal(b, a, err_msg=name)
    np.testing.assert_array_equal(fast.ekf.P, jit.ekf.P)
    assert fast.stats == jit.stats and fast.ekf.accepted == jit.ekf.accepted
