"""A byte-exact 3DM-GX2 on a pseudo-terminal, streaming a scenario, with fault injection.

The emulator behaves as ``docs/gx2-protocol.md`` (§9, §13) says a GX2 does:

* power-up in polled mode (or streaming the EEPROM 0xFCA6 record), divider from EEPROM
  0xFCA2, timer counting 384 x divider ticks per cycle, biases zero;
* one calculation cycle every divider / 51200 s of device time (``speed`` times faster in
  wall time); each cycle emits the streamed record first, then at most one queued polled
  reply; 0xCD answers after its sampling time; 0xFA answers nothing; unknown bytes and
  commands with a wrong confirm key are ignored;
* the 115200-baud link carries 11,520 bytes per device second: a streamed record that does
  not fit is dropped (counted), a polled reply waits for the next cycle;
* an EEPROM write to 0xFCA2 takes effect at once (unconfirmed on real hardware).

Sensor values come from a sample source in REP-103 axes (FLU body, ENU world, SI units) and
are converted to the device's FRD / NED axes and g / gauss on the wire. ``static`` is built
in (level, x axis north, exact gravity and Earth rate, no noise); every scenario name of
:mod:`inalign_core.simulate` is played through the simulator (``simulated-static`` is its
``static``); when a simulated record ends, its last sample is held.

Run it in-process (:class:`Gx2Emulator`, a thread) or as ``gx2_emulator --link PATH
--scenario NAME`` (:func:`main`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import struct
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gx2_driver import protocol as p
from gx2_driver import startup
from gx2_driver.frames import euler_from_m, flu_to_frd, m_from_q_enu_flu
from inalign_core import earth
from inalign_core.rotation import euler_to_quat, quat_to_dcm
from inalign_core.types import FloatArray


class EmulatorError(RuntimeError):
    """The emulator cannot be set up as asked (bad scenario, link path, fault option)."""


# --------------------------------------------------------------------------------------------
# Sample sources
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SourceSample:
    """What the sensors feel at one instant, REP-103 axes, SI units.

    Attributes
    ----------
    t_s : time since the scenario started, s
    gyro_rad_s : (3,) angular rate, body FLU, rad/s
    accel_m_s2 : (3,) specific force, body FLU, m/s²
    mag_t : (3,) magnetic field, body FLU, T
    q_enu_flu : (4,) attitude [w, x, y, z]
    """

    t_s: float
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_t: FloatArray
    q_enu_flu: FloatArray


SampleSource = Iterator[SourceSample]

BUILTIN_SCENARIOS = ("static",)
_SIMULATED_ALIASES = {"simulated-static": "static"}


def static_source(
    rate_hz: float = 100.0,
    lat_deg: float = 45.0,
    height_m: float = 100.0,
    yaw_deg: float = 90.0,
    field_t: float = 50e-6,
) -> SampleSource:
    """A level unit at rest, x axis at ``yaw_deg`` (REP-103: 90° = north), no sensor errors.

    Gravity is WGS-84 normal gravity, the gyros feel Earth rate, and the magnetic field is a
    dipole field of ``field_t`` with inclination ``atan(2 tan lat)`` and no declination.
    """
    lat = math.radians(lat_deg)
    q = euler_to_quat(0.0, 0.0, math.radians(yaw_deg))
    c_flu_enu = quat_to_dcm(q).T
    incl = math.atan(2.0 * math.tan(lat))
    field_enu = field_t * np.array([0.0, math.cos(incl), -math.sin(incl)])
    accel = c_flu_enu @ np.array([0.0, 0.0, float(earth.gravity(lat, height_m))])
    gyro = c_flu_enu @ earth.earth_rate_enu(lat)
    mag = c_flu_enu @ field_enu
    k = 0
    while True:
        yield SourceSample(k / rate_hz, gyro, accel, mag, q)
        k += 1


def simulated_source(
    scenario: str,
    rate_hz: float = 100.0,
    seed: int = 0,
    imu: str = "gx2",
    ideal: bool = False,
    overrides: Mapping[str, float] | None = None,
) -> SampleSource:
    """Samples of :mod:`inalign_core.simulate` scenario ``scenario`` at ``rate_hz``.

    ``overrides`` replaces fields of the scenario (``rest_s``, ``duration_s``, ...), as
    ``inalign simulate --rest --duration`` does, so both give the same samples.
    """
    from inalign_core import simulate as sim

    name = _SIMULATED_ALIASES.get(scenario, scenario)
    try:
        sc = sim.make_scenario(name, rate_hz=rate_hz, **dict(overrides or {}))
        chunks = sim.iter_simulation(sc, imu, seed, ideal, chunk_samples=2000)
        for chunk in chunks:
            t = chunk.stamps - sc.t0_s
            for i in range(t.shape[0]):
                yield SourceSample(
                    float(t[i]),
                    chunk.gyro_rad_s[i],
                    chunk.accel_m_s2[i],
                    chunk.mag_t[i],
                    chunk.truth.q_enu_flu[i],
                )
    except sim.SimulationError as exc:
        raise EmulatorError(str(exc)) from exc


def scenario_names() -> list[str]:
    """Every scenario the emulator can play."""
    try:
        from inalign_core.simulate import SCENARIOS
    except ImportError:
        return list(BUILTIN_SCENARIOS)
    simulated = [n for n in SCENARIOS if n not in BUILTIN_SCENARIOS]
    return [*BUILTIN_SCENARIOS, *simulated, *_SIMULATED_ALIASES]


def make_source(
    scenario: str,
    rate_hz: float = 100.0,
    seed: int = 0,
    imu: str = "gx2",
    ideal: bool = False,
    overrides: Mapping[str, float] | None = None,
) -> SampleSource:
    """The sample source of a scenario name (see :func:`scenario_names`).

    ``overrides``: fields of a simulated scenario to replace (see :func:`simulated_source`).
    """
    if scenario == "static":
        if overrides:
            raise EmulatorError(
                "the built-in static scenario has no rest or duration to set; use simulated-static"
            )
        return static_source(rate_hz)
    names = scenario_names()
    if scenario not in names:
        raise EmulatorError(f"unknown scenario {scenario!r}; choose one of {', '.join(names)}")
    source = simulated_source(scenario, rate_hz, seed, imu, ideal, overrides)
    # Fail now, not in the emulator's thread, if the scenario or IMU model is invalid.
    first = next(source)

    def chained() -> SampleSource:
        yield first
        yield from source

    return chained()


# --------------------------------------------------------------------------------------------
# Device model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Faults:
    """Faults to inject. Counts select every N-th streamed record (0 = never).

    Attributes
    ----------
    corrupt_every : send every N-th record with a wrong checksum
    garbage_every, garbage_bytes : before every N-th record, a burst of this many random bytes
        in which about every fourth byte is a record header
    truncate_every : send only the first part of every N-th record
    stall_at_s, stall_s : send nothing from device time ``stall_at_s`` on for ``stall_s``
        (the timer keeps counting)
    already_streaming : record the device streams from power-up (EEPROM 0xFCA6), 0 = none
    unplug_at_s, unplug_s : at device time ``unplug_at_s`` remove the link and close the
        terminal; after ``unplug_s`` of device time a new terminal appears at the link and the
        device powers up again (timer from 0, polled mode, EEPROM kept)
    wrap_after_s : start the timer this long before its 2³² wrap
    nan_mag_every : every N-th record carries NaN magnetometer fields
    jitter_s : delay each cycle's write by a random 0..jitter_s wall seconds, and every 50th
        by three times that (USB and scheduling latency; the device's timing is unchanged)
    seed : seed of the garbage, truncation and jitter draws
    """

    corrupt_every: int = 0
    garbage_every: int = 0
    garbage_bytes: int = 32
    truncate_every: int = 0
    stall_at_s: float | None = None
    stall_s: float = 0.0
    already_streaming: int = 0
    unplug_at_s: float | None = None
    unplug_s: float = 1.0
    wrap_after_s: float | None = None
    nan_mag_every: int = 0
    jitter_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("corrupt_every", "garbage_every", "truncate_every", "nan_mag_every"):
            if getattr(self, name) < 0:
                raise EmulatorError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.garbage_bytes < 1:
            raise EmulatorError(f"garbage_bytes must be >= 1, got {self.garbage_bytes}")
        if self.already_streaming and self.already_streaming not in p.SAMPLE_RECORDS:
            raise EmulatorError(f"0x{self.already_streaming:02X} is not a streamable record")
        if not 0.0 <= self.jitter_s < 1.0:
            raise EmulatorError(f"jitter_s must be in [0, 1) s, got {self.jitter_s}")
        if self.wrap_after_s is not None and not 0.0 < self.wrap_after_s < 218.0:
            raise EmulatorError(f"wrap_after_s must be in (0, 218) s, got {self.wrap_after_s}")


@dataclass(frozen=True)
class DeviceStrings:
    """The 0xEA identifier strings and the 0xE9 firmware number the emulator reports.

    A real 3DM-GX2's name and model strings are unconfirmed; these are placeholders in the
    format of the Inertia-Link's (right-justified ASCII, at most 16 characters).
    """

    model_number: str = "4250"
    serial_number: str = "9999"
    model_name: str = "3DM-GX2 EMU"
    options: str = "5g 300d/s"
    firmware: int = 2113


@dataclass
class EmulatorStats:
    """What the emulator has sent and done (read from any thread)."""

    cycles: int = 0
    records_sent: int = 0
    records_dropped: int = 0
    replies_sent: int = 0
    bytes_written: int = 0
    bytes_lost: int = 0
    corrupted: int = 0
    garbage_bursts: int = 0
    truncated: int = 0
    nan_mag: int = 0
    unplugs: int = 0
    power_ups: int = 0
    commands: int = 0
    ignored_bytes: int = 0
    plugged_at: float = 0.0
    """``time.monotonic()`` when the current terminal appeared at the link."""


# Raw A/D scale factors of 0xC1 (a 16-bit code centred at 32768); the GX2's real ones are
# per-unit calibration constants, these only make the numbers look plausible.
_RAW_CODES_PER_G = 6553.6
_RAW_CODES_PER_RAD_S = 6257.0
# 0xD1 codes of about 25 °C: accel board (V - 0.5) x 100, ADXRS61x gyros (V - 2.5) / 0.009 + 25.
_TEMPERATURE_CODES = (931, 3103, 3103, 3103)
_HEADER_BYTES = bytes(sorted(p.REPLY_LENGTH))


def _false_frame_start(data: bytes, junk_len: int) -> int | None:
    """Index in ``data[:junk_len]`` where a reply with a good checksum starts, if any.

    Only replies that end inside ``data`` are checked: the rest of the stream is unknown.
    """
    for i in range(junk_len):
        length = p.REPLY_LENGTH.get(data[i])
        if length is not None and i + length <= len(data) and p.checksum_ok(data[i : i + length]):
            return i
    return None


class Gx2Emulator:
    """A GX2 on a pseudo-terminal; ``link`` becomes a symlink to its slave side.

    Parameters
    ----------
    link : path of the symlink the driver opens (replaced if it exists)
    source : sample source (default: :func:`static_source` at ``rate_hz``)
    rate_hz : rate at power-up (EEPROM divider 51200 / rate)
    speed : device seconds per wall second
    faults : faults to inject
    strings : identifier strings and firmware number
    on_write : called after each streamed record is written with (record, ticks,
        ``time.perf_counter()``) (benchmarks measure latency from it)
    start_on_stream : the scenario begins with the first streamed record (a unit switched on
        just as the driver asks for data; until then it reads the scenario's first sample),
        so that what a driver records does not depend on how long it took to connect
    """

    def __init__(
        self,
        link: str | os.PathLike[str],
        source: SampleSource | None = None,
        rate_hz: float = 100.0,
        speed: float = 1.0,
        faults: Faults | None = None,
        strings: DeviceStrings | None = None,
        on_write: Callable[[int, int, float], None] | None = None,
        start_on_stream: bool = False,
    ) -> None:
        if not speed > 0.0:
            raise EmulatorError(f"speed must be positive, got {speed}")
        try:
            divider = p.divider_for_rate(rate_hz)
        except p.ProtocolError as exc:
            raise EmulatorError(str(exc)) from exc
        self.link = Path(link)
        self.speed = speed
        self.faults = faults or Faults()
        self.strings = strings or DeviceStrings()
        self.stats = EmulatorStats()
        self.command_log: deque[bytes] = deque(maxlen=1000)
        """The last 1000 commands executed (a request per entry), oldest first."""
        self._source = source if source is not None else static_source(rate_hz)
        self._on_write = on_write
        self._eeprom: dict[int, int] = {
            p.EEPROM_DIVIDER: divider,
            p.EEPROM_STARTUP_STREAM: self.faults.already_streaming,
        }
        self._rng = np.random.default_rng(self.faults.seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_name = ""
        self._lock = threading.Lock()
        # Scenario state, kept across power cycles; its time counts in integer ticks so that it
        # stays exact over hours.
        self._t_ticks = 0
        self._start_on_stream = start_on_stream
        self._scenario_t0: float | None = None if start_on_stream else 0.0
        self._current: SourceSample = next(self._source)
        self._next: SourceSample | None = None
        self._exhausted = False
        self._stream_index = 0
        self._junk = b""
        self._unplugged_until: float | None = None
        self._unplug_done = False
        self._first_power_up = True
        self._sink: Callable[[bytes], None] | None = None
        self._power_up()

    # -------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Create the terminal and the link, and start the device thread."""
        if self._thread is not None:
            raise EmulatorError("the emulator is already running")
        self._open_terminal()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="gx2-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the device thread, close the terminal and remove the link."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self._close_terminal()

    def offline(self, cycles: int) -> Iterator[bytes]:
        """What the device writes in each of ``cycles`` calculation cycles, computed at once,
        with no terminal and no clock (offline tests of the parser and driver). The device
        streams only what it streams from power-up (``Faults.already_streaming``); the
        unplug fault needs a terminal and is refused here."""
        if self._thread is not None:
            raise EmulatorError("the emulator is running on its terminal")
        if self.faults.unplug_at_s is not None:
            raise EmulatorError("an unplug needs a terminal: not available offline")
        written: list[bytes] = []
        self._sink = written.append
        try:
            for _ in range(cycles):
                period = self.divider / p.CYCLE_BASE_HZ
                self._t_ticks += p.TICKS_PER_DIVIDER * self.divider
                self._cycle(period)
                yield b"".join(written)
                written.clear()
        finally:
            self._sink = None

    def __enter__(self) -> Gx2Emulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def streaming(self) -> int:
        """The record streamed now (0 = polled mode)."""
        return self._streaming

    @property
    def divider(self) -> int:
        """The calculation-cycle divider in effect."""
        return min(max(self._eeprom[p.EEPROM_DIVIDER], p.DIVIDER_MIN), p.DIVIDER_MAX)

    @property
    def gyro_bias_frd(self) -> FloatArray:
        """Gyro bias correction now applied, rad/s, body FRD."""
        return self._gyro_bias.copy()

    @property
    def unplugged(self) -> bool:
        """Whether the device is unplugged (no terminal at the link) right now."""
        return self._unplugged_until is not None

    def _open_terminal(self) -> None:
        master, slave = os.openpty()
        # Raw, so that the slave's line discipline neither echoes the stream back to us nor
        # mangles bytes before the driver has opened and configured the port.
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.slave_name = os.ttyname(slave)
        tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        try:
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.link)
        except OSError as exc:
            self._close_terminal()
            raise EmulatorError(f"cannot create the link {self.link}: {exc}") from exc
        self.stats.plugged_at = time.monotonic()

    def _close_terminal(self) -> None:
        with contextlib.suppress(OSError):
            if self.link.is_symlink() and os.readlink(self.link) == self.slave_name:
                self.link.unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    def _power_up(self) -> None:
        if self._first_power_up and self.faults.wrap_after_s is not None:
            self._ticks = p.TIMER_MODULUS - round(self.faults.wrap_after_s * p.TICKS_PER_S)
        else:
            self._ticks = 0
        self._first_power_up = False
        self._streaming = self._eeprom.get(p.EEPROM_STARTUP_STREAM, 0) & 0xFF
        if self._streaming not in p.SAMPLE_RECORDS:
            self._streaming = 0
        self._accel_bias = np.zeros(3)
        self._gyro_bias = np.zeros(3)
        self._inbuf = bytearray()
        self._replies: deque[Callable[[int, SourceSample], bytes]] = deque()
        self._capture: tuple[int, list[FloatArray]] | None = None
        self._m_prev: FloatArray | None = None
        self._tokens = 0.0
        self._junk = b""
        self.stats.power_ups += 1

    # ------------------------------------------------------------------------- the cycle

    def _run(self) -> None:
        next_wall = time.monotonic()
        while not self._stop.is_set():
            period = self.divider / p.CYCLE_BASE_HZ
            next_wall += period / self.speed
            delay = next_wall - time.monotonic()
            if delay > 0.0:
                if self._stop.wait(delay):
                    break
            elif delay < -1.0:
                # More than a second late (the host was suspended): do not replay it all.
                next_wall = time.monotonic()
            self._t_ticks += p.TICKS_PER_DIVIDER * self.divider
            with self._lock:
                self._cycle(period)

    @property
    def _t_s(self) -> float:
        return self._t_ticks / p.TICKS_PER_S

    def _sample_at(self, t_s: float) -> SourceSample:
        while not self._exhausted:
            if self._next is None:
                try:
                    self._next = next(self._source)
                except StopIteration:
                    self._exhausted = True
                    break
            if self._next.t_s > t_s + 1e-6:
                break
            self._current, self._next = self._next, None
        return self._current

    def _cycle(self, period: float) -> None:
        faults = self.faults
        if self._unplugged_until is not None:
            if self._t_s < self._unplugged_until:
                return
            self._unplugged_until = None
            self._open_terminal()
            self._power_up()
        if (
            faults.unplug_at_s is not None
            and not self._unplug_done
            and self._t_s >= faults.unplug_at_s
        ):
            self._unplug_done = True
            self.stats.unplugs += 1
            self._close_terminal()
            self._unplugged_until = self._t_s + faults.unplug_s
            return
        self.stats.cycles += 1
        self._read_commands()
        period_ticks = p.TICKS_PER_DIVIDER * self.divider
        self._ticks += period_ticks
        ticks = self._ticks % p.TIMER_MODULUS
        if self._scenario_t0 is None and self._streaming:
            self._scenario_t0 = self._t_s
        t0 = self._scenario_t0
        sample = self._sample_at(0.0 if t0 is None else self._t_s - t0)
        capacity = p.LINK_BYTES_PER_S * period
        self._tokens = min(self._tokens + capacity, capacity + 2 * max(p.REPLY_LENGTH.values()))
        stalled = (
            faults.stall_at_s is not None
            and faults.stall_at_s <= self._t_s < faults.stall_at_s + faults.stall_s
        )
        if self._capture is not None:
            due, gyros = self._capture
            gyros.append(self._wire_gyro(sample, bias=False))
            if self._ticks >= due:
                bias: FloatArray = np.mean(gyros, axis=0)
                self._gyro_bias = bias
                self._capture = None
                self._queue(
                    lambda t, _s: p.encode_reply(p.BiasReply(p.Command.CAPTURE_GYRO_BIAS, bias, t))
                )
        if stalled:
            return
        out = bytearray()
        record = b""
        if self._streaming:
            record = self._stream_record(sample, ticks, period)
            if len(record) > self._tokens:
                self.stats.records_dropped += 1
                record = b""
            else:
                self._tokens -= len(record)
        if self._junk:
            junk = self._clean_junk(self._junk, record)
            self._junk = b""
            out += junk
        out += record
        if self._replies:
            reply = self._replies[0](ticks, sample)
            if len(reply) <= self._tokens or not out:
                self._replies.popleft()
                self._tokens -= len(reply)
                out += reply
                self.stats.replies_sent += 1
        if out:
            if faults.jitter_s > 0.0:
                late = faults.jitter_s * (3.0 if self.stats.cycles % 50 == 0 else 1.0)
                time.sleep(late * float(self._rng.random()))
            self._write(bytes(out))
        if record:
            self.stats.records_sent += 1
            if self._on_write is not None:
                self._on_write(record[0], ticks, time.perf_counter())

    def _clean_junk(self, junk: bytes, following: bytes) -> bytes:
        # Junk that happens to contain a reply with a good checksum is not junk: no receiver
        # could tell it from data. Shorten it until it contains none.
        while junk:
            start = _false_frame_start(junk + following, len(junk))
            if start is None:
                break
            junk = junk[:start] + junk[start + 1 :]
        return junk

    def _write(self, data: bytes) -> None:
        if self._sink is not None:
            self._sink(data)
            self.stats.bytes_written += len(data)
            return
        if self._master is None:
            return
        try:
            n = os.write(self._master, data)
        except OSError:  # EAGAIN: the buffer is full
            n = 0
        self.stats.bytes_written += n
        # Nobody reads the terminal and its buffer is full: the bytes are lost, as on a wire.
        self.stats.bytes_lost += len(data) - n

    # ------------------------------------------------------------------- wire quantities

    def _wire_gyro(self, s: SourceSample, bias: bool = True) -> FloatArray:
        gyro = flu_to_frd(s.gyro_rad_s)
        return gyro - self._gyro_bias if bias else gyro

    def _wire_accel_g(self, s: SourceSample) -> FloatArray:
        return flu_to_frd(s.accel_m_s2) / p.STANDARD_GRAVITY_M_S2 - self._accel_bias

    def _data_record(
        self, command: int, s: SourceSample, ticks: int, period: float, nan_mag: bool = False
    ) -> bytes:
        accel = self._wire_accel_g(s)
        gyro = self._wire_gyro(s)
        mag = np.full(3, np.nan) if nan_mag else flu_to_frd(s.mag_t) / p.TESLA_PER_GAUSS
        m = m_from_q_enu_flu(s.q_enu_flu)
        fields: dict[str, FloatArray] = {}
        if command == p.Command.RAW:
            fields = {
                "raw_accel": 32768.0 + accel * _RAW_CODES_PER_G,
                "raw_gyro": 32768.0 + gyro * _RAW_CODES_PER_RAD_S,
            }
        elif command in (p.Command.DELTA_ANGLE_VELOCITY, p.Command.DELTA_ANGLE_VELOCITY_MAG):
            fields = {"delta_angle_rad": gyro * period, "delta_velocity_g_s": accel * period}
            if command == p.Command.DELTA_ANGLE_VELOCITY_MAG:
                fields["mag_gauss"] = mag
        elif command == p.Command.ORIENTATION:
            fields = {"m_matrix": m}
        elif command == p.Command.ORIENTATION_UPDATE:
            prev = self._m_prev if self._m_prev is not None else m
            fields = {"update_matrix": m @ prev.T}
        elif command == p.Command.MAG:
            fields = {"mag_gauss": mag}
        elif command in (p.Command.EULER, p.Command.EULER_RATE):
            fields = {"euler_rad": euler_from_m(m)}
            if command == p.Command.EULER_RATE:
                fields["gyro_rad_s"] = gyro
        else:
            fields = {"accel_g": accel, "gyro_rad_s": gyro}
            if command in (0xCB, 0xCC, 0xD2):
                fields["mag_gauss"] = mag
            if command in (0xC8, 0xCC):
                fields["m_matrix"] = m
        return p.encode_reply(p.InertialRecord(command, ticks, **fields))

    def _stream_record(self, s: SourceSample, ticks: int, period: float) -> bytes:
        faults = self.faults
        n = self._stream_index
        self._stream_index += 1

        def hit(every: int) -> bool:
            return every > 0 and n % every == every - 1

        has_mag = self._streaming in (0xC7, 0xCB, 0xCC, 0xD2, 0xD3)
        nan_mag = has_mag and hit(faults.nan_mag_every)
        if nan_mag:
            self.stats.nan_mag += 1
        record = self._data_record(self._streaming, s, ticks, period, nan_mag)
        self._m_prev = m_from_q_enu_flu(s.q_enu_flu)
        if hit(faults.garbage_every):
            self.stats.garbage_bursts += 1
            burst = self._rng.integers(0, 256, faults.garbage_bytes, dtype=np.uint8)
            headers = self._rng.choice(np.frombuffer(_HEADER_BYTES, np.uint8), burst.size)
            burst = np.where(np.arange(burst.size) % 4 == 1, np.uint8(record[0]), burst)
            burst = np.where(np.arange(burst.size) % 4 == 3, headers, burst)
            self._junk += burst.tobytes()
        if hit(faults.corrupt_every):
            self.stats.corrupted += 1
            # Sent with the next record's bytes, so a false reply inside can be ruled out.
            self._junk += record[:-1] + bytes([record[-1] ^ 0x5A])
            return b""
        if hit(faults.truncate_every):
            self.stats.truncated += 1
            self._junk += record[: int(self._rng.integers(1, len(record)))]
            return b""
        return record

    # ---------------------------------------------------------------------- commands

    def _read_commands(self) -> None:
        if self._master is None:
            return
        with contextlib.suppress(OSError):  # EAGAIN: nothing to read
            self._inbuf += os.read(self._master, 4096)
        buf = self._inbuf
        i = 0
        while i < len(buf):
            length = p.REQUEST_LENGTH.get(buf[i])
            if length is None:
                self.stats.ignored_bytes += 1
                i += 1
                continue
            if len(buf) - i < length:
                break
            self._execute(bytes(buf[i : i + length]))
            i += length
        del buf[:i]

    def _queue(self, build: Callable[[int, SourceSample], bytes]) -> None:
        self._replies.append(build)

    def _execute(self, req: bytes) -> None:
        self.stats.commands += 1
        self.command_log.append(req)
        cmd = req[0]
        key = req[1:3]
        if cmd == p.Command.STOP_CONTINUOUS:
            self._streaming = 0
        elif cmd == p.Command.SET_CONTINUOUS:
            if key != p.KEY or (req[3] != 0 and req[3] not in p.SAMPLE_RECORDS):
                return
            record = req[3]
            self._streaming = record
            self._queue(lambda t, _s: p.encode_reply(p.ContinuousModeReply(record, t)))
        elif cmd in (p.Command.WRITE_ACCEL_BIAS, p.Command.WRITE_GYRO_BIAS):
            expected = p.KEY_ACCEL_BIAS if cmd == p.Command.WRITE_ACCEL_BIAS else p.KEY_GYRO_BIAS
            if key != expected:
                return
            bias = np.array(struct.unpack(">3f", req[3:15]), dtype=np.float64)
            if cmd == p.Command.WRITE_ACCEL_BIAS:
                self._accel_bias = bias
            else:
                self._gyro_bias = bias
            self._queue(lambda t, _s: p.encode_reply(p.BiasReply(cmd, bias, t)))
        elif cmd == p.Command.CAPTURE_GYRO_BIAS:
            if key != p.KEY:
                return
            ms = int.from_bytes(req[3:5], "big")
            self._capture = (self._ticks + round(ms * p.TICKS_PER_S / 1000), [])
        elif cmd == p.Command.SAVE_BIAS:
            if key != p.KEY:
                return
            quantity = int.from_bytes(req[3:5], "big")
            quantity = quantity if quantity in (1, 2) else 0xFFFF
            self._queue(lambda t, _s: p.encode_reply(p.SaveBiasReply(quantity, t)))
        elif cmd == p.Command.TEMPERATURES:
            self._queue(lambda t, _s: p.encode_reply(p.TemperatureReply(_TEMPERATURE_CODES, t)))
        elif cmd == p.Command.WRITE_EEPROM:
            if key != p.KEY or req[3] != 0:
                return
            address = int.from_bytes(req[4:6], "big")
            value = int.from_bytes(req[6:8], "big")
            self._eeprom[address] = value
            self._queue(lambda _t, _s: p.encode_reply(p.EepromReply(p.Command.WRITE_EEPROM, value)))
        elif cmd == p.Command.READ_EEPROM:
            if req[1] != 0:
                return
            value = self._eeprom.get(int.from_bytes(req[2:4], "big"), 0)
            self._queue(lambda _t, _s: p.encode_reply(p.EepromReply(p.Command.READ_EEPROM, value)))
        elif cmd == p.Command.FIRMWARE:
            version = self.strings.firmware
            self._queue(lambda _t, _s: p.encode_reply(p.FirmwareReply(version)))
        elif cmd == p.Command.IDENTIFIER:
            strings = {
                p.Identifier.MODEL_NUMBER: self.strings.model_number,
                p.Identifier.SERIAL_NUMBER: self.strings.serial_number,
                p.Identifier.MODEL_NAME: self.strings.model_name,
                p.Identifier.OPTIONS: self.strings.options,
            }
            selector = req[1]
            if selector not in strings:
                return
            text = strings[p.Identifier(selector)]
            self._queue(lambda _t, _s: p.encode_reply(p.IdentifierReply(selector, text)))
        elif cmd == p.Command.BUILT_IN_TEST:
            return  # reply length unconfirmed: consume and say nothing
        else:
            period = self.divider / p.CYCLE_BASE_HZ
            self._queue(lambda t, s: self._data_record(cmd, s, t, period))


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def _record(text: str) -> int:
    try:
        value = int(text, 16) if not text.isdigit() or text.lower().startswith("0x") else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a record byte: {text!r}") from None
    if value not in p.SAMPLE_RECORDS:
        names = ", ".join(f"0x{r:02X}" for r in sorted(p.SAMPLE_RECORDS))
        raise argparse.ArgumentTypeError(f"0x{value:02X} cannot be streamed ({names})")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``gx2_emulator`` command line."""
    ap = argparse.ArgumentParser(
        prog="gx2_emulator",
        description="A byte-exact MicroStrain 3DM-GX2 on a pseudo-terminal, with fault injection.",
    )
    ap.add_argument("--link", required=True, help="path that becomes a symlink to the terminal")
    ap.add_argument("--scenario", default="static", help="static (built in) or a simulator name")
    ap.add_argument("--rate", type=float, default=100.0, help="rate at power-up, Hz (100)")
    ap.add_argument("--speed", type=float, default=1.0, help="device seconds per wall second")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulation and the faults")
    ap.add_argument("--imu", default="gx2", help="simulator sensor-error preset (gx2)")
    ap.add_argument("--ideal", action="store_true", help="simulated sensors without errors")
    ap.add_argument("--duration", type=float, default=None, help="exit after this many wall s")
    ap.add_argument(
        "--start-on-stream",
        action="store_true",
        help="the scenario begins with the first streamed record, not with the terminal",
    )
    ap.add_argument(
        "--rest", type=float, default=None, metavar="S", help="simulated scenario: initial rest, s"
    )
    ap.add_argument(
        "--sim-duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated scenario: length, s (then its last sample is held)",
    )
    f = ap.add_argument_group("faults")
    f.add_argument("--corrupt-every", type=int, default=0, metavar="N")
    f.add_argument("--garbage-every", type=int, default=0, metavar="N")
    f.add_argument("--garbage-bytes", type=int, default=32, metavar="N")
    f.add_argument("--truncate-every", type=int, default=0, metavar="N")
    f.add_argument("--stall-at", type=float, default=None, metavar="S")
    f.add_argument("--stall-for", type=float, default=0.0, metavar="S")
    f.add_argument(
        "--already-streaming", type=_record, nargs="?", const=0xCB, default=0, metavar="RECORD"
    )
    f.add_argument("--unplug-at", type=float, default=None, metavar="S")
    f.add_argument("--unplug-for", type=float, default=1.0, metavar="S")
    f.add_argument("--wrap-after", type=float, default=None, metavar="S")
    f.add_argument("--nan-mag-every", type=int, default=0, metavar="N")
    f.add_argument("--jitter", type=float, default=0.0, metavar="S")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``gx2_emulator``; runs until SIGINT/SIGTERM or ``--duration``."""
    args = build_parser().parse_args(argv)
    done = startup.stop_event()
    if done.is_set():
        return 0
    try:
        faults = Faults(
            corrupt_every=args.corrupt_every,
            garbage_every=args.garbage_every,
            garbage_bytes=args.garbage_bytes,
            truncate_every=args.truncate_every,
            stall_at_s=args.stall_at,
            stall_s=args.stall_for,
            already_streaming=args.already_streaming,
            unplug_at_s=args.unplug_at,
            unplug_s=args.unplug_for,
            wrap_after_s=args.wrap_after,
            nan_mag_every=args.nan_mag_every,
            jitter_s=args.jitter,
            seed=args.seed,
        )
        overrides = {
            field: value
            for field, value in (("rest_s", args.rest), ("duration_s", args.sim_duration))
            if value is not None
        }
        source = make_source(args.scenario, args.rate, args.seed, args.imu, args.ideal, overrides)
        emulator = Gx2Emulator(
            args.link, source, args.rate, args.speed, faults, start_on_stream=args.start_on_stream
        )
        emulator.start()
    except EmulatorError as exc:
        print(f"gx2_emulator: {exc}", file=sys.stderr)
        return 2
    print(
        f"gx2_emulator: {args.link} -> {emulator.slave_name} ({args.scenario}, "
        f"{args.rate:g} Hz, speed {args.speed:g})",
        flush=True,
    )
    try:
        done.wait(args.duration)
    finally:
        emulator.stop()
    s = emulator.stats
    print(
        f"gx2_emulator: {s.records_sent} records sent, {s.records_dropped} dropped for the "
        f"link budget, {s.replies_sent} replies",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "BUILTIN_SCENARIOS",
    "DeviceStrings",
    "EmulatorError",
    "EmulatorStats",
    "Faults",
    "Gx2Emulator",
    "SampleSource",
    "SourceSample",
    "main",
    "make_source",
    "scenario_names",
    "simulated_source",
    "static_source",
]
