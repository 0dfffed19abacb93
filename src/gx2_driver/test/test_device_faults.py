"""The driver over a real pseudo-terminal: bad bytes never become samples, frames are REP-103."""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gx2_driver import protocol as p
from gx2_driver.device import Gx2ConfigError, Gx2Device, Gx2Sample
from gx2_driver.emulator import Faults, Gx2Emulator, make_source, static_source
from inalign_core.rotation import quat_to_euler

SPEED = 5.0


def test_a_bad_checksum_costs_that_record_only(run_pair: Any) -> None:
    run = run_pair(n_samples=500, speed=SPEED, faults=Faults(corrupt_every=25))
    run.assert_truth()
    idx = run.cycle_indices()
    missing = np.setdiff1d(np.arange(idx[-1] + 1), idx)
    # Exactly every 25th record is gone, and nothing else.
    assert len(missing) >= 15
    assert np.all(np.diff(missing) == 25)
    assert run.stats.missed_cycles == len(missing)
    # Each damaged record counted once (the last may have come after the last sample).
    assert run.stats.checksum_errors - len(missing) in (0, 1)
    assert run.stats.reconnects == 0
    assert "disconnected" not in run.kinds()


def test_every_record_after_a_garbage_burst_is_recovered(run_pair: Any) -> None:
    faults = Faults(garbage_every=10, garbage_bytes=40, seed=1)
    run = run_pair(n_samples=400, speed=SPEED, faults=faults)
    run.assert_truth()
    idx = run.cycle_indices()
    np.testing.assert_array_equal(idx, np.arange(len(idx)))  # not one record lost
    assert run.stats.bytes_skipped >= 30 * (run.emulator.garbage_bursts - 2)
    assert run.stats.resyncs >= run.emulator.garbage_bursts - 2
    assert run.stats.reconnects == 0


def test_truncated_records_are_skipped_without_reopening(run_pair: Any) -> None:
    run = run_pair(n_samples=400, speed=SPEED, faults=Faults(truncate_every=20, seed=2))
    run.assert_truth()
    idx = run.cycle_indices()
    missing = np.setdiff1d(np.arange(idx[-1] + 1), idx)
    assert len(missing) >= 15
    assert np.all(np.diff(missing) == 20)
    assert run.stats.reconnects == 0


def test_offline_garbage_and_truncation_deliver_every_intact_record_and_true_counts(
    tmp_path: Path,
) -> None:
    # Every record after 200 bytes of garbage rich in header bytes, every other record cut
    # short; in this seed's stream one false record (a good checksum by chance) comes up.
    faults = Faults(
        already_streaming=0xCB, garbage_every=1, garbage_bytes=200, truncate_every=2, seed=16
    )
    emulator = Gx2Emulator(tmp_path / "gx2", faults=faults)
    samples: list[Gx2Sample] = []
    device = Gx2Device(str(tmp_path / "gx2"), on_sample=samples.append)
    for k, data in enumerate(emulator.offline(600)):
        device.feed(data, host_time=k * 0.01)
    truth = next(static_source())
    for s in samples:
        np.testing.assert_allclose(s.accel_m_s2, truth.accel_m_s2, rtol=1e-6, atol=1e-6)
    # Cycle k carries timer k x period: the intact records are the odd cycles, every one.
    cycles = [round(s.device_time_s * 100.0) for s in samples]
    assert cycles == list(range(1, 600, 2))
    stats = device.stats
    assert stats.false_records >= 1
    assert stats.gaps == stats.missed_cycles == len(cycles) - 1
    # No damaged record was due right after a good one (garbage comes first each time):
    # only a burst beginning with the record's header byte could count here.
    assert stats.checksum_errors <= emulator.stats.garbage_bursts // 100
    assert emulator.stats.truncated == 300


def test_nan_magnetometer_fields_are_flagged_not_delivered(run_pair: Any) -> None:
    run = run_pair(n_samples=300, speed=SPEED, faults=Faults(nan_mag_every=6))
    run.assert_truth()
    flagged = [s for s in run.samples if s.mag_invalid]
    assert len(flagged) >= 40
    assert all(s.mag_t is None for s in flagged)
    assert all(s.mag_t is not None for s in run.samples if not s.mag_invalid)
    assert run.stats.mag_invalid == len(flagged)
    np.testing.assert_array_equal(run.cycle_indices(), np.arange(len(run.samples)))


def test_a_device_already_streaming_at_open_is_silenced_and_reconfigured(
    run_pair: Any,
) -> None:
    # It streams 0xC8 from power-up and has filled the terminal's buffer before the driver
    # opens the port; the driver wants 0xCC.
    run = run_pair(
        n_samples=150,
        speed=SPEED,
        faults=Faults(already_streaming=0xC8),
        before_driver_s=1.0,
        record=0xCC,
    )
    assert {s.record for s in run.samples} == {0xCC}
    run.assert_truth()
    assert run.stats.reconnects == 0
    assert run.stats.checksum_errors == 0
    # The sheet's order: stop streaming before any polled command, start 0xCC last.
    assert run.commands[0] == b"\xfa"
    assert run.commands[1][0] == 0xEA
    assert [c for c in run.commands if c[0] == 0xC4] == [bytes.fromhex("c4 c1 29 cc")]


def test_level_unit_pointing_north_reads_plus_g_on_z_and_yaw_plus_90(run_pair: Any) -> None:
    run = run_pair(n_samples=50, speed=SPEED, record=0xCC)
    for s in run.samples:
        assert s.frame == "flu"
        np.testing.assert_allclose(s.accel_m_s2, [0.0, 0.0, 9.806], atol=0.01)
        assert s.orientation is not None
        np.testing.assert_allclose(quat_to_euler(s.orientation), [0, 0, math.pi / 2], atol=1e-6)


def test_device_frame_mode_keeps_frd_and_ned(run_pair: Any) -> None:
    run = run_pair(n_samples=20, speed=SPEED, record=0xCC, use_enu_frame=False)
    s = run.samples[-1]
    assert s.frame == "frd"
    np.testing.assert_allclose(s.accel_m_s2, [0.0, 0.0, -9.806], atol=0.01)
    assert s.orientation is not None
    np.testing.assert_allclose(np.abs(s.orientation), [1.0, 0.0, 0.0, 0.0], atol=1e-6)


def test_delta_records_become_rates(run_pair: Any) -> None:
    run = run_pair(n_samples=30, speed=SPEED, record=0xD3)
    run.assert_truth()


def test_a_simulated_motion_arrives_as_the_simulator_made_it(run_pair: Any) -> None:
    sim = pytest.importorskip("inalign_core.simulate")
    record = sim.simulate(sim.make_scenario("pendulum", duration_s=10.0), ideal=True)
    source = make_source("pendulum", 100.0, ideal=True)
    run = run_pair(n_samples=300, speed=SPEED, record=0xCC, emulator_source=source)
    assert len(run.samples) >= 300
    for s in run.samples:
        k = round(s.device_time_s * 100.0)  # cycle k plays the simulator's sample k
        np.testing.assert_allclose(s.accel_m_s2, record.accel_m_s2[k], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(s.gyro_rad_s, record.gyro_rad_s[k], rtol=1e-6, atol=1e-6)
        assert s.orientation is not None
        dot = abs(float(np.dot(s.orientation, record.truth.q_enu_flu[k])))
        assert dot == pytest.approx(1.0, abs=1e-6)


def test_requested_rate_is_written_to_eeprom_and_read_back(run_pair: Any) -> None:
    run = run_pair(n_samples=40, speed=SPEED, emulator_rate_hz=100.0, record=0xC2, rate_hz=50.0)
    assert run.emulator_divider == 1024
    assert run.stats.identity is not None
    assert run.stats.identity.divider == 1024
    ticks = np.array([s.device_time_s for s in run.samples]) * p.TICKS_PER_S
    np.testing.assert_allclose(np.diff(ticks), 384 * 1024, atol=1e-3)
    assert all(s.dt_s == pytest.approx(0.02) for s in run.samples)


def test_the_divider_is_not_rewritten_when_it_already_matches(run_pair: Any) -> None:
    run = run_pair(n_samples=20, speed=SPEED, emulator_rate_hz=50.0, rate_hz=50.0)
    assert not any(e.kind == "rate" for e in run.events)
    assert run.emulator_divider == 1024


def test_gyro_bias_capture_returns_earth_rate_in_flu(run_pair: Any) -> None:
    result: dict[str, np.ndarray] = {}

    def capture(device: Gx2Device, _emulator: object) -> None:
        result["bias"] = device.capture_gyro_bias(2.0)

    run = run_pair(
        n_samples=10**6, speed=10.0, during=capture, until=lambda s: "bias" in result and len(s) > 0
    )
    # Level, x north at 45°N: Earth rate is (Ω cos φ, 0, Ω sin φ) in FLU.
    omega = 7.2921151467e-5 * math.cos(math.radians(45.0))
    np.testing.assert_allclose(result["bias"], [omega, 0.0, omega], rtol=1e-5, atol=1e-12)
    assert run.samples


def _scripted_gx2(master: int, stop: threading.Event) -> None:
    """A GX2 that answers the opening sequence and, on 0xC4, sends its acknowledgement
    between streamed records in one write, as a slow reader would find them."""
    period = 196_608
    inbuf = b""

    def record(k: int) -> bytes:
        accel = np.array([0.0, 0.0, -1.0])
        return p.encode_reply(
            p.InertialRecord(0xCB, k * period, accel, np.zeros(3), mag_gauss=np.zeros(3))
        )

    k = 0
    streaming = False
    while not stop.is_set():
        ready, _, _ = select.select([master], [], [], 0.01)
        if ready:
            inbuf += os.read(master, 256)
        while inbuf:
            n = p.REQUEST_LENGTH.get(inbuf[0], 1)
            if len(inbuf) < n:
                break
            req, inbuf = inbuf[:n], inbuf[n:]
            if req[0] == 0xEA:
                os.write(master, p.encode_reply(p.IdentifierReply(req[1], "3DM-GX2")))
            elif req[0] == 0xE9:
                os.write(master, p.encode_reply(p.FirmwareReply(2113)))
            elif req[0] == 0xE5:
                os.write(master, p.encode_reply(p.EepromReply(0xE5, 512)))
            elif req[0] == 0xC4:
                burst = record(k + 1) + p.encode_reply(
                    p.ContinuousModeReply(0xCB, (k + 1) * period)
                )
                os.write(master, burst + record(k + 2) + record(k + 3))
                k += 3
                streaming = True
        if streaming:
            k += 1
            os.write(master, record(k))
            time.sleep(0.01)


def test_records_read_together_with_the_start_acknowledgement_are_kept(tmp_path: Path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    link = tmp_path / "gx2"
    link.symlink_to(os.ttyname(slave))
    stop = threading.Event()
    device_thread = threading.Thread(target=_scripted_gx2, args=(master, stop), daemon=True)
    device_thread.start()
    samples: list[Gx2Sample] = []
    device = Gx2Device(str(link), on_sample=samples.append)
    device.start()
    try:
        deadline = time.monotonic() + 5.0
        while len(samples) < 10 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        device.stop()
        stop.set()
        device_thread.join(2.0)
        os.close(master)
        os.close(slave)
    ticks = [s.ticks // 196_608 for s in samples]
    assert ticks[:10] == list(range(1, 11))


def test_impossible_options_are_refused_with_the_reason() -> None:
    with pytest.raises(Gx2ConfigError, match="cannot be streamed"):
        Gx2Device("/dev/null", record=0xC5)
    with pytest.raises(Gx2ConfigError, match="B/s"):
        Gx2Device("/dev/null", record=0xCC, rate_hz=200.0)
    with pytest.raises(Gx2ConfigError, match="outside"):
        Gx2Device("/dev/null", rate_hz=1000.0)
    with pytest.raises(Gx2ConfigError, match="timestamp_source"):
        Gx2Device("/dev/null", timestamp_source="gps")  # type: ignore[arg-type]
    assert p.REPLY_LENGTH[0xCC] * 145 < p.LINK_BYTES_PER_S  # 145 Hz of 0xCC does fit
