"""The emulator speaks the GX2 protocol byte for byte (raw host on its pseudo-terminal)."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gx2_driver import protocol as p
from gx2_driver.emulator import DeviceStrings, Faults, Gx2Emulator, main, static_source
from gx2_driver.frames import flu_to_frd


class Host:
    """The other end of the terminal: writes commands, collects checksummed replies."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.parser = p.StreamParser()
        self.frames: list[p.Frame] = []

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def read_until(
        self, done: Callable[[list[p.Frame]], bool], timeout_s: float = 3.0
    ) -> list[p.Frame]:
        deadline = time.monotonic() + timeout_s
        while not done(self.frames) and time.monotonic() < deadline:
            ready, _, _ = select.select([self.fd], [], [], 0.01)
            if ready:
                try:
                    data = os.read(self.fd, 4096)
                except OSError:
                    break
                self.frames += self.parser.feed(data, time.monotonic())
        return self.frames

    def take(self, command: int, n: int = 1, timeout_s: float = 3.0) -> list[p.Frame]:
        frames = self.read_until(lambda fs: sum(f.command == command for f in fs) >= n, timeout_s)
        return [f for f in frames if f.command == command][:n]

    def close(self) -> None:
        os.close(self.fd)


Emulated = Callable[..., tuple[Gx2Emulator, Host]]


@pytest.fixture
def emulated(tmp_path: Path) -> Iterator[Emulated]:
    made: list[tuple[Gx2Emulator, Host]] = []

    def make(**kwargs: Any) -> tuple[Gx2Emulator, Host]:
        kwargs.setdefault("speed", 5.0)
        emulator = Gx2Emulator(tmp_path / "gx2", **kwargs)
        emulator.start()
        host = Host(tmp_path / "gx2")
        made.append((emulator, host))
        return emulator, host

    yield make
    for emulator, host in made:
        host.close()
        emulator.stop()


def _ticks(frame: p.Frame) -> int:
    r = p.decode(frame.data)
    ticks = getattr(r, "ticks", None)
    assert isinstance(ticks, int)
    return ticks


def _record(frame: p.Frame) -> p.InertialRecord:
    r = p.decode(frame.data)
    assert isinstance(r, p.InertialRecord)
    return r


def test_identifier_strings_are_16_right_justified_ascii_characters(emulated: Emulated) -> None:
    _emulator, host = emulated()
    for selector in range(4):
        host.send(p.encode_read_identifier(selector))
    host.send(p.encode_read_firmware())
    replies = host.take(0xEA, 4)
    strings = DeviceStrings()
    expected = [strings.model_number, strings.serial_number, strings.model_name, strings.options]
    for selector, (frame, text) in enumerate(zip(replies, expected, strict=True)):
        assert frame.data[1] == selector
        assert frame.data[2:18] == text.encode().rjust(16, b" ")
    (fw,) = host.take(0xE9)
    assert p.decode(fw.data) == p.FirmwareReply(strings.firmware)


def test_polled_commands_are_answered_one_per_cycle(emulated: Emulated) -> None:
    _emulator, host = emulated()
    host.send(p.encode_poll(0xC2) * 3)
    replies = host.take(0xC2, 3)
    assert np.all(np.diff([_ticks(f) for f in replies]) == 196_608)  # 100 Hz: 384 x 512
    r = _record(replies[0])
    # Level, at rest: (0, 0, -1) g in the device's z-down frame (docs/gx2-protocol.md §11.3).
    assert r.accel_g is not None
    np.testing.assert_allclose(r.accel_g, np.array([0.0, 0.0, -1.0]), atol=2e-3)


def test_the_streamed_record_precedes_the_polled_reply_of_its_cycle(emulated: Emulated) -> None:
    _emulator, host = emulated()
    host.send(p.encode_set_continuous(0xCB))
    frames = host.take(0xC4)
    start = host.frames
    assert [f.command for f in start[:2]] == [0xCB, 0xC4]
    assert _ticks(start[0]) == _ticks(start[1])
    assert p.decode(frames[0].data) == p.ContinuousModeReply(0xCB, _ticks(start[0]))
    host.send(p.encode_poll(0xC2))
    (reply,) = host.take(0xC2)
    i = host.frames.index(reply)
    assert host.frames[i - 1].command == 0xCB
    assert _ticks(host.frames[i - 1]) == _ticks(reply)
    streamed = [_ticks(f) for f in host.frames if f.command == 0xCB]
    assert np.all(np.diff(streamed) == 196_608)  # evenly spaced, no gaps


def test_stop_byte_ends_streaming_without_a_reply(emulated: Emulated) -> None:
    emulator, host = emulated(faults=Faults(already_streaming=0xC2))
    host.take(0xC2, 5)
    host.send(p.encode_stop_continuous())
    deadline = time.monotonic() + 2.0
    while emulator.streaming and time.monotonic() < deadline:
        time.sleep(0.01)
    assert emulator.streaming == 0
    n = len(host.read_until(lambda fs: False, timeout_s=0.2))
    assert len(host.read_until(lambda fs: False, timeout_s=0.2)) == n
    assert {f.command for f in host.frames} == {0xC2}


def test_wrong_confirm_keys_and_unknown_bytes_are_ignored(emulated: Emulated) -> None:
    emulator, host = emulated()
    host.send(b"\x75\xb4\xfe" + b"\xc4\x00\x00\xcb" + p.encode_read_identifier(2))
    (reply,) = host.take(0xEA)
    assert p.decode(reply.data) == p.IdentifierReply(2, DeviceStrings().model_name)
    assert [f.command for f in host.frames] == [0xEA]
    assert emulator.streaming == 0
    assert emulator.stats.ignored_bytes >= 3


def test_gyro_bias_capture_answers_after_its_sampling_time(emulated: Emulated) -> None:
    _emulator, host = emulated(speed=10.0)
    host.send(p.encode_set_continuous(0xCB))
    host.take(0xCB, 3)
    before = _ticks(host.frames[-1])
    host.send(p.encode_capture_gyro_bias(500))
    (reply,) = host.take(0xCD, timeout_s=5.0)
    r = p.decode(reply.data)
    assert isinstance(r, p.BiasReply)
    assert _ticks(reply) - before >= 0.5 * p.TICKS_PER_S - 196_608
    # At rest the gyros feel only Earth rate, so that is the bias captured (device FRD axes).
    truth = next(static_source())
    np.testing.assert_allclose(r.bias, flu_to_frd(truth.gyro_rad_s), rtol=1e-5)
    later = _record(host.take(0xCB, len(host.frames) + 3)[-1])
    assert later.gyro_rad_s is not None
    np.testing.assert_allclose(later.gyro_rad_s, 0.0, atol=1e-9)


def test_eeprom_divider_write_changes_the_rate_at_once(emulated: Emulated) -> None:
    _emulator, host = emulated()
    host.send(p.encode_write_eeprom(p.EEPROM_DIVIDER, 1024))
    (write,) = host.take(0xE4)
    assert write.data == bytes.fromhex("e4 04 00 00 e8")  # the sheet's 50 Hz example
    host.send(p.encode_read_eeprom(p.EEPROM_DIVIDER))
    (read,) = host.take(0xE5)
    assert p.decode(read.data) == p.EepromReply(0xE5, 1024)
    host.send(p.encode_set_continuous(0xC2))
    streamed = host.take(0xC2, 5)
    assert np.all(np.diff([_ticks(f) for f in streamed]) == 384 * 1024)


def test_records_beyond_the_link_budget_are_dropped(emulated: Emulated) -> None:
    # 0xCC (79 bytes) at 301 Hz would need 23,800 B/s of a 11,520 B/s link.
    emulator, host = emulated(rate_hz=301.0)
    host.send(p.encode_set_continuous(0xCC))
    records = host.take(0xCC, 200, timeout_s=5.0)
    ticks = np.array([_ticks(f) for f in records])
    span_s = (ticks[-1] - ticks[0]) / p.TICKS_PER_S
    assert (len(records) - 1) * 79 / span_s <= p.LINK_BYTES_PER_S * 1.01
    assert emulator.stats.records_dropped > 0


def test_already_streaming_device_sends_without_being_asked(emulated: Emulated) -> None:
    _emulator, host = emulated(faults=Faults(already_streaming=0xC8))
    assert len(host.take(0xC8, 3)) == 3


def test_stall_sends_nothing_while_the_timer_runs_on(emulated: Emulated) -> None:
    _emulator, host = emulated(faults=Faults(already_streaming=0xC2, stall_at_s=0.5, stall_s=1.0))
    ticks = np.array([_ticks(f) for f in host.take(0xC2, 150, timeout_s=5.0)])
    gaps = np.diff(ticks) // 196_608
    assert sorted(set(gaps.tolist())) == [1, gaps.max()]
    assert gaps.max() == pytest.approx(100, abs=1)


def test_timer_wraps_at_two_to_the_32(emulated: Emulated) -> None:
    _emulator, host = emulated(faults=Faults(already_streaming=0xC2, wrap_after_s=0.3))
    ticks = np.array([_ticks(f) for f in host.take(0xC2, 60, timeout_s=5.0)])
    steps = np.diff(ticks) % p.TIMER_MODULUS
    assert np.all(steps == 196_608)
    assert np.sum(np.diff(ticks) < 0) == 1


def test_injected_faults_are_all_caught_by_the_checksum(emulated: Emulated) -> None:
    faults = Faults(
        already_streaming=0xCB, corrupt_every=7, garbage_every=5, truncate_every=11, seed=3
    )
    emulator, host = emulated(faults=faults)
    records = host.take(0xCB, 100, timeout_s=5.0)
    truth = next(static_source())
    for frame in records:
        r = _record(frame)
        assert r.accel_g is not None
        accel_m_s2 = r.accel_g * p.STANDARD_GRAVITY_M_S2
        np.testing.assert_allclose(accel_m_s2, flu_to_frd(truth.accel_m_s2), rtol=1e-6)
    assert host.parser.counters.checksum_errors >= emulator.stats.corrupted - 1
    assert host.parser.counters.resyncs > 0


def test_nan_magnetometer_fields_on_every_nth_record(emulated: Emulated) -> None:
    _emulator, host = emulated(faults=Faults(already_streaming=0xCB, nan_mag_every=4))
    mags = [_record(f).mag_gauss for f in host.take(0xCB, 40)]
    assert all(m is not None for m in mags)
    nan = [bool(np.isnan(np.asarray(m)).all()) for m in mags]
    assert 9 <= sum(nan) <= 11
    good = [m for m, bad in zip(mags, nan, strict=True) if not bad]
    assert all(np.isfinite(np.asarray(m)).all() for m in good)


def test_unplug_removes_the_link_and_a_new_terminal_appears(
    emulated: Emulated, tmp_path: Path
) -> None:
    emulator, host = emulated(faults=Faults(already_streaming=0xC2, unplug_at_s=1.0, unplug_s=1.0))
    host.read_until(lambda fs: emulator.unplugged, timeout_s=3.0)
    assert not (tmp_path / "gx2").exists()
    deadline = time.monotonic() + 3.0
    while emulator.unplugged and time.monotonic() < deadline:
        time.sleep(0.01)
    assert (tmp_path / "gx2").is_symlink()
    assert emulator.stats.power_ups == 2
    # The device powered up again: a fresh host sees its stream with the timer from zero.
    again = Host(tmp_path / "gx2")
    try:
        frames = again.take(0xC2, 3)
        assert _ticks(frames[0]) < 2 * p.TICKS_PER_S
    finally:
        again.close()


def test_command_line_rejects_an_unknown_scenario_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--link", str(tmp_path / "gx2"), "--scenario", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "unknown scenario 'nope'" in err[0]


def test_console_script_serves_a_gx2_on_the_link(tmp_path: Path) -> None:
    link = tmp_path / "gx2"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gx2_driver.emulator", "--link", str(link), "--duration", "5"],
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline().decode()
        assert str(link) in banner
        host = Host(link)
        try:
            host.send(p.encode_read_identifier(2))
            (reply,) = host.take(0xEA)
            assert p.decode(reply.data) == p.IdentifierReply(2, DeviceStrings().model_name)
        finally:
            host.close()
    finally:
        proc.terminate()
        proc.wait(5)
    assert proc.returncode == 0
    assert not link.exists()


def _clock_source(rate_hz: float = 100.0) -> Iterator[Any]:
    """A level unit at rest whose x specific force is its scenario time (m/s², in g/10)."""
    from gx2_driver.emulator import SourceSample

    base = next(static_source(rate_hz))
    k = 0
    while True:
        t = k / rate_hz
        accel = base.accel_m_s2 + np.array([t, 0.0, 0.0])
        yield SourceSample(t, base.gyro_rad_s, accel, base.mag_t, base.q_enu_flu)
        k += 1


@pytest.mark.parametrize("start_on_stream", [True, False])
def test_the_scenario_can_begin_with_the_stream(emulated: Emulated, start_on_stream: bool) -> None:
    # A host that connects 0.3 s late (1.5 device seconds at speed 5) sees the scenario from
    # its first sample only with start_on_stream; by default the device's time ran meanwhile.
    _emulator, host = emulated(source=_clock_source(), start_on_stream=start_on_stream)
    time.sleep(0.3)
    host.send(p.encode_set_continuous(0xCB))
    first = _record(host.take(0xCB)[0])
    assert first.accel_g is not None
    scenario_t = first.accel_g[0] * 9.80665  # device x is body x
    if start_on_stream:
        assert scenario_t == pytest.approx(0.0, abs=1e-3)
    else:
        assert scenario_t > 1.0
