"""The driver over a real pseudo-terminal: stalls, unplug and re-plug, stamps across the wrap.

These run at real speed (``--speed 1``): they are about time.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gx2_driver.device import Gx2Sample
from gx2_driver.emulator import Faults


def _first_after_gap(samples: list[Gx2Sample], gap_s: float = 0.5) -> int | None:
    """Index of the first sample received more than ``gap_s`` after the one before it."""
    for i in range(1, len(samples)):
        if samples[i].host_time - samples[i - 1].host_time > gap_s:
            return i
    return None


def _samples_after_gap(samples: list[Gx2Sample]) -> int:
    i = _first_after_gap(samples)
    return 0 if i is None else len(samples) - i


def test_a_stall_is_counted_and_streaming_resumes_without_reopening(run_pair: Any) -> None:
    faults = Faults(stall_at_s=0.8, stall_s=1.2)
    run = run_pair(
        timeout_s=8.0,
        faults=faults,
        stall_timeout_s=0.5,
        until=lambda s: len(s) > 5 and s[-1].device_time_s - s[0].device_time_s > 2.6,
    )
    run.assert_truth()
    assert run.stats.stalls == 1
    assert run.stats.reconnects == 0
    assert "stall" in run.kinds()
    assert "stall_end" in run.kinds()
    idx = run.cycle_indices()
    gaps = np.diff(idx)
    assert np.sum(gaps > 1) == 1  # one hole, the stall (about 120 cycles)
    assert 110 <= gaps.max() <= 130
    assert np.all(np.diff([s.stamp for s in run.samples]) > 0.0)


def test_data_comes_back_within_2_s_after_the_device_reappears_and_its_loss_is_counted(
    run_pair: Any,
) -> None:
    faults = Faults(unplug_at_s=1.0, unplug_s=1.5)
    run = run_pair(
        timeout_s=10.0,
        faults=faults,
        until=lambda s: _samples_after_gap(s) >= 50,
    )
    run.assert_truth()
    assert run.stats.reconnects == 1
    assert "disconnected" in run.kinds()
    first_after = _first_after_gap(run.samples)
    assert first_after is not None
    assert run.arrivals[first_after] - run.emulator.plugged_at < 2.0
    # The records of the time between (about 2 s at 100 Hz) count as one gap, by the clock
    # of this test, within what the reader's scheduling can add at either end.
    silent_s = run.arrivals[first_after] - run.arrivals[first_after - 1]
    lost = round(silent_s / 0.01) - 1
    assert run.stats.gaps == 1
    assert abs(run.stats.missed_cycles - lost) <= 5 + 0.05 * lost, (run.stats, lost)
    # The device powered up again (timer from zero) and the driver re-ran the opening sequence.
    assert run.emulator.power_ups == 2
    assert run.samples[first_after].device_time_s < 2.0
    stamps = np.array([s.stamp for s in run.samples])
    assert np.all(np.diff(stamps) > 0.0)
    assert run.stats.checksum_errors == 0


def test_stamps_are_10ms_apart_and_continuous_across_the_timer_wrap(run_pair: Any) -> None:
    # The timer wraps 1.5 s after power-up; writes reach the host 0-4 ms late, every 50th
    # cycle up to 12 ms late.
    faults = Faults(wrap_after_s=1.5, jitter_s=0.004, seed=5)
    run = run_pair(
        timeout_s=8.0,
        faults=faults,
        until=lambda s: len(s) >= 300,
    )
    run.assert_truth()
    ticks = np.array([s.ticks for s in run.samples])
    assert np.sum(np.diff(ticks) < 0) == 1  # the wrap happened in the middle
    np.testing.assert_array_equal(run.cycle_indices(), np.arange(len(run.samples)))
    stamps = np.array([s.stamp for s in run.samples])
    steps = np.diff(stamps)
    assert np.all(steps > 0.0)
    np.testing.assert_allclose(steps, 0.01, atol=2e-4)
    # Host receive times did jitter; the stamps did not follow them.
    receive = np.diff([s.host_time for s in run.samples])
    assert np.max(np.abs(receive - 0.01)) > 2e-3
    assert run.stats.time_resets == 0


def test_host_timestamps_follow_the_receive_time(run_pair: Any) -> None:
    run = run_pair(n_samples=50, speed=5.0, timestamp_source="host")
    stamps = np.array([s.stamp for s in run.samples])
    host = np.array([s.host_time for s in run.samples])
    assert np.all(np.diff(stamps) > 0.0)
    np.testing.assert_allclose(stamps, host, atol=1e-3)
