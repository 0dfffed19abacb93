"""Device timer -> host time: unwrapping, jitter rejection, drift, steps, restarts."""

from __future__ import annotations

import numpy as np
import pytest

from gx2_driver.protocol import TICKS_PER_S, TIMER_MODULUS
from gx2_driver.timesync import DeviceClock, TickUnwrapper

PERIOD_TICKS = 196_608  # 100 Hz: 384 x 512


def _simulate(
    n: int,
    start_ticks: int = 0,
    drift: float = 0.0,
    seed: int = 0,
    spikes: bool = True,
    host_epoch: float = 1.7e9,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """u32 ticks, true host time of each measurement, host receive time with latency jitter."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    ticks = (start_ticks + k * PERIOD_TICKS) % TIMER_MODULUS
    true_host = host_epoch + k * (PERIOD_TICKS / TICKS_PER_S) * (1.0 + drift)
    latency = 0.002 + rng.exponential(0.001, n)
    if spikes:
        # Scheduling: every so often the reader runs 5-40 ms late, and the records that
        # piled up meanwhile arrive in one read.
        late = rng.random(n) < 0.02
        latency[late] += rng.uniform(0.005, 0.040, late.sum())
        receive = np.maximum.accumulate(true_host + latency)
    else:
        receive = true_host + latency
    return ticks, true_host, receive


def _stamps(clock: DeviceClock, ticks: np.ndarray, receive: np.ndarray) -> np.ndarray:
    return np.array([clock.stamp(int(t), float(h)) for t, h in zip(ticks, receive, strict=True)])


def test_unwrapper_counts_past_two_to_the_32() -> None:
    u = TickUnwrapper()
    start = TIMER_MODULUS - 2 * PERIOD_TICKS
    raw = [(start + i * PERIOD_TICKS) % TIMER_MODULUS for i in range(5)]
    total = [u.unwrap(t) for t in raw]
    assert np.all(np.diff(total) == PERIOD_TICKS)
    assert u.wraps == 1


def test_stamps_keep_10ms_spacing_within_0_2ms_despite_host_jitter() -> None:
    ticks, _, receive = _simulate(6000)
    stamps = _stamps(DeviceClock(), ticks, receive)
    steps = np.diff(stamps)
    assert np.all(steps > 0.0)
    np.testing.assert_allclose(steps, 0.01, atol=2e-4)
    # Receive-time stamping would have been far off: the jitter is real.
    assert np.max(np.abs(np.diff(receive) - 0.01)) > 5e-3


def test_stamps_converge_to_measurement_time_plus_the_smallest_latency() -> None:
    ticks, true_host, receive = _simulate(6000, seed=3)
    stamps = _stamps(DeviceClock(), ticks, receive)
    error = stamps - true_host
    # The minimum latency is 2 ms; after the first seconds the stamps sit there, not at the
    # mean latency (about 3.6 ms with the spikes).
    np.testing.assert_allclose(error[1000:], 0.002, atol=5e-4)


def test_stamps_are_continuous_across_the_timer_wrap() -> None:
    start = TIMER_MODULUS - 300 * PERIOD_TICKS  # wraps after 3 s
    ticks, _, receive = _simulate(1000, start_ticks=start, seed=1)
    clock = DeviceClock()
    stamps = _stamps(clock, ticks, receive)
    assert clock.wraps == 1
    assert clock.resets == 0
    np.testing.assert_allclose(np.diff(stamps), 0.01, atol=2e-4)


def test_a_clock_rate_error_of_100_ppm_is_tracked() -> None:
    ticks, true_host, receive = _simulate(30000, drift=1e-4, seed=2, spikes=False)
    clock = DeviceClock()
    stamps = _stamps(clock, ticks, receive)
    np.testing.assert_allclose(stamps[-5000:] - true_host[-5000:], 0.002, atol=5e-4)
    np.testing.assert_allclose(clock.drift, 1e-4, rtol=0.2)


def test_time_offset_shifts_every_stamp() -> None:
    ticks, _, receive = _simulate(500, seed=4)
    plain = _stamps(DeviceClock(), ticks, receive)
    shifted = _stamps(DeviceClock(time_offset=-0.04), ticks, receive)
    np.testing.assert_allclose(shifted - plain, -0.04, atol=1e-6)  # float64 at 1.7e9 s


def test_a_host_clock_step_forward_is_followed_once_it_persists() -> None:
    ticks, true_host, receive = _simulate(1500, seed=5, spikes=False)
    receive[500:] += 5.0
    true_host[500:] += 5.0
    clock = DeviceClock()
    stamps = _stamps(clock, ticks, receive)
    assert clock.resets == 1
    np.testing.assert_allclose(stamps[:500] - true_host[:500], 0.002, atol=2e-3)
    # Confirmed after three late blocks (3 s), then followed, not slewed over minutes.
    np.testing.assert_allclose(stamps[900:] - true_host[900:], 0.002, atol=2e-3)


def test_a_host_clock_step_back_is_followed_at_once() -> None:
    ticks, true_host, receive = _simulate(1000, seed=8, spikes=False)
    receive[500:] -= 5.0
    true_host[500:] -= 5.0
    clock = DeviceClock()
    stamps = _stamps(clock, ticks, receive)
    assert clock.resets == 1
    np.testing.assert_allclose(stamps[500:] - true_host[500:], 0.002, atol=2e-3)


def test_a_reader_that_was_not_scheduled_for_2_s_changes_no_stamp_spacing() -> None:
    # The records of 2 s pile up in the terminal and are read in one go afterwards.
    ticks, true_host, receive = _simulate(1500, seed=9, spikes=False)
    frozen = (true_host > true_host[600]) & (true_host < true_host[600] + 2.0)
    receive[frozen] = true_host[600] + 2.0 + 1e-5 * np.arange(frozen.sum())
    clock = DeviceClock()
    stamps = _stamps(clock, ticks, receive)
    assert clock.resets == 0
    np.testing.assert_allclose(np.diff(stamps), 0.01, atol=2e-4)
    np.testing.assert_allclose(stamps[1000:] - true_host[1000:], 0.002, atol=5e-4)


def test_a_device_restart_keeps_stamps_increasing() -> None:
    ticks, _, receive = _simulate(600, start_ticks=50 * TICKS_PER_S, seed=6, spikes=False)
    ticks[300:] = np.arange(300) * PERIOD_TICKS  # timer back to zero
    clock = DeviceClock()
    stamps = _stamps(clock, ticks, receive)
    assert clock.resets == 1
    assert np.all(np.diff(stamps) > 0.0)
    np.testing.assert_allclose(np.diff(stamps)[310:], 0.01, atol=2e-4)


def test_time_scale_maps_a_fast_emulator_onto_its_own_timeline() -> None:
    # Device time runs 5x faster than the host: stamps keep the device's 10 ms spacing.
    ticks, _, receive = _simulate(2000, seed=7, spikes=False)
    receive = receive[0] + (receive - receive[0]) / 5.0
    stamps = _stamps(DeviceClock(time_scale=5.0), ticks, receive)
    np.testing.assert_allclose(np.diff(stamps), 0.01, atol=2e-4)


def test_device_fixed_stamps_are_the_device_time_from_the_first_sample() -> None:
    # follow_host=False (timestamp_source device_fixed): the offset of the first sample is
    # held, so host jitter and a host clock running 100 ppm apart reach no stamp.
    ticks, _, receive = _simulate(6000, drift=1e-4)
    stamps = _stamps(DeviceClock(follow_host=False), ticks, receive)
    device = np.arange(6000) * (PERIOD_TICKS / TICKS_PER_S)
    np.testing.assert_allclose(stamps - stamps[0], device, rtol=0.0, atol=1e-6)
    assert stamps[0] == pytest.approx(receive[0], abs=1e-6)
    # The filter does follow the host: over the minute its stamps gain the 6 ms of drift.
    followed = _stamps(DeviceClock(), ticks, receive)
    assert abs((followed[-1] - followed[0]) - device[-1]) > 5e-3
