"""Fixtures: an emulated GX2 on a pseudo-terminal with the driver reading it."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gx2_driver.device import Gx2Device, Gx2Event, Gx2Sample, Gx2Stats
from gx2_driver.emulator import EmulatorStats, Faults, Gx2Emulator, SourceSample, static_source


@dataclass
class Run:
    """What one emulator + driver run produced."""

    samples: list[Gx2Sample]
    arrivals: list[float]  # time.monotonic() when each sample was delivered
    events: list[Gx2Event]
    stats: Gx2Stats
    emulator: EmulatorStats
    emulator_divider: int
    commands: list[bytes]
    truth: SourceSample = field(default_factory=lambda: next(static_source()))

    def kinds(self) -> list[str]:
        """The kinds of the events, in order."""
        return [e.kind for e in self.events]

    def assert_truth(self) -> None:
        """Every delivered sample carries the static source's values (float32 on the wire)."""
        assert self.samples, "no samples delivered"
        for s in self.samples:
            np.testing.assert_allclose(s.accel_m_s2, self.truth.accel_m_s2, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(s.gyro_rad_s, self.truth.gyro_rad_s, rtol=1e-6, atol=1e-9)
            if s.mag_t is not None:
                np.testing.assert_allclose(s.mag_t, self.truth.mag_t, rtol=1e-6, atol=1e-12)

    def cycle_indices(self) -> np.ndarray:
        """Cycle number of each delivered sample, counted from the first one."""
        dev = np.array([s.device_time_s for s in self.samples])
        idx: np.ndarray = np.round((dev - dev[0]) / self.samples[0].dt_s).astype(int)
        return idx


@pytest.fixture
def run_pair(tmp_path: Path) -> Iterator[Callable[..., Run]]:
    """Run the emulator and the driver until ``n_samples`` arrived or ``timeout_s`` passed.

    Keyword arguments: ``faults``, ``speed``, ``emulator_rate_hz`` (its power-up rate),
    ``emulator_source``, ``before_driver_s`` (emulator alone first), ``until`` (a predicate on
    the samples list), and any :class:`Gx2Device` option.
    """
    started: list[tuple[Gx2Emulator, Gx2Device]] = []

    def run(
        n_samples: int = 200,
        timeout_s: float = 10.0,
        faults: Faults | None = None,
        speed: float = 1.0,
        emulator_rate_hz: float = 100.0,
        emulator_source: Iterator[SourceSample] | None = None,
        before_driver_s: float = 0.0,
        until: Callable[[list[Gx2Sample]], bool] | None = None,
        during: Callable[[Gx2Device, Gx2Emulator], None] | None = None,
        **device_options: Any,
    ) -> Run:
        link = tmp_path / "gx2"
        samples: list[Gx2Sample] = []
        arrivals: list[float] = []
        events: list[Gx2Event] = []
        lock = threading.Lock()

        def on_sample(s: Gx2Sample) -> None:
            with lock:
                samples.append(s)
                arrivals.append(time.monotonic())

        emulator = Gx2Emulator(
            link, source=emulator_source, rate_hz=emulator_rate_hz, speed=speed, faults=faults
        )
        device_options.setdefault("time_scale", speed)
        device = Gx2Device(str(link), on_sample=on_sample, on_event=events.append, **device_options)
        started.append((emulator, device))
        emulator.start()
        if before_driver_s:
            time.sleep(before_driver_s)
        device.start()
        deadline = time.monotonic() + timeout_s
        try:
            if during is not None:
                assert device.wait_connected(timeout_s), "the driver never connected"
                during(device, emulator)
            while time.monotonic() < deadline:
                with lock:
                    done = until(samples) if until is not None else len(samples) >= n_samples
                if done:
                    break
                time.sleep(0.02)
        finally:
            device.stop()
            emulator.stop()
        return Run(
            list(samples),
            list(arrivals),
            events,
            device.stats,
            emulator.stats,
            emulator.divider,
            list(emulator.command_log),
        )

    yield run
    for emulator, device in started:
        device.stop()
        emulator.stop()
