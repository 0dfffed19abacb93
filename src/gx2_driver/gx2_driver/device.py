"""A 3DM-GX2 on a serial port: opening sequence, reader thread, SI/FLU samples, reconnection.

:class:`Gx2Device` owns the port in one thread. It opens it at 115200 8N1, runs the opening
sequence (stop streaming, settle, flush, identifier strings, firmware, data-rate divider,
continuous mode), then turns every streamed record into a :class:`Gx2Sample` in SI units and
REP-103 axes, stamped through :class:`~gx2_driver.timesync.DeviceClock`. A bad checksum costs
that record only: the parser moves on one byte and the port stays open. The port is reopened,
with back-off and the whole opening sequence, only when it fails (EIO, EOF, the device
vanished) or no valid record has arrived for ``stall_reopen_s``.

No ROS here: the node publishes what the callbacks deliver.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import serial

from gx2_driver import protocol as p
from gx2_driver.frames import frd_to_flu, q_enu_flu_from_m, q_ned_frd_from_m
from gx2_driver.timesync import DeviceClock, TickUnwrapper
from inalign_core.types import FloatArray

TimestampSource = Literal["device", "device_fixed", "host"]


class Gx2Error(Exception):
    """Base class of the errors of a GX2 device."""


class Gx2ConfigError(Gx2Error, ValueError):
    """A device option no GX2 can honour (record, rate, timestamp source...)."""


class Gx2TimeoutError(Gx2Error, TimeoutError):
    """The device did not answer a command in time."""


class Gx2UnsupportedDeviceError(Gx2Error):
    """The port answers, but its identifier names a device this driver does not speak to."""


class Gx2NotConnectedError(Gx2Error):
    """A command needs a connected, streaming device and there is none."""


@dataclass(frozen=True)
class DeviceIdentity:
    """What the device says it is (0xEA strings, 0xE9 firmware, EEPROM divider)."""

    model_name: str
    model_number: str
    serial_number: str
    options: str
    firmware: int
    divider: int

    @property
    def hardware_id(self) -> str:
        """``name_model-serial``, the ROS 1 driver's hardware id."""
        return f"{self.model_name}_{self.model_number}-{self.serial_number}"


@dataclass(frozen=True)
class Gx2Sample:
    """One streamed record in SI units.

    Axes are body FLU / world ENU (REP-103) by default, or the device's own FRD / NED with
    ``use_enu_frame=False`` (``frame`` says which).

    Attributes
    ----------
    stamp : host-time stamp of the measurement, s (strictly increasing)
    record : the streamed record's command byte
    accel_m_s2 : (3,) specific force, m/s²
    gyro_rad_s : (3,) angular rate, rad/s
    mag_t : (3,) magnetic field, tesla; None when the record carries none or it is invalid
    mag_invalid : the record carries mag fields but they are NaN (the device had no fresh
        value): do not publish a magnetic-field message for this sample
    orientation : (4,) the device's own attitude estimate ``q_enu_flu`` (or ``q_ned_frd``),
        [w, x, y, z], when the record carries the orientation matrix; else None
    ticks : the device timer, u32
    device_time_s : unwrapped device time since the connection was opened, s
    host_time : host clock when the record's last byte was read, s
    dt_s : the calculation-cycle period, s (delta records are divided by it)
    frame : "flu" or "frd"
    """

    stamp: float
    record: int
    accel_m_s2: FloatArray
    gyro_rad_s: FloatArray
    mag_t: FloatArray | None
    mag_invalid: bool
    orientation: FloatArray | None
    ticks: int
    device_time_s: float
    host_time: float
    dt_s: float
    frame: str


@dataclass(frozen=True)
class Gx2Event:
    """Something the node may log or show in diagnostics.

    ``kind`` is one of: connected, disconnected, open_failed, stall, stall_end, gap,
    checksum_error, time_reset, rate, invalid_sample, gyro_bias, callback_error, fatal.
    ``level`` is "info", "warn" or "error".
    """

    kind: str
    level: str
    message: str


@dataclass(frozen=True)
class Gx2Stats:
    """Counters over the device object's life (every connection), and the current
    connection's state. ``gaps`` and ``missed_cycles`` include the records a reconnection
    cost (the cycles between the last record before it and the first after it)."""

    connected: bool
    records: int
    samples: int
    checksum_errors: int
    bytes_skipped: int
    resyncs: int
    false_records: int
    reconnects: int
    open_failures: int
    stalls: int
    gaps: int
    missed_cycles: int
    mag_invalid: int
    invalid_samples: int
    queue_drops: int
    time_resets: int
    time_sync_offset_s: float
    rate_hz: float
    expected_rate_hz: float
    identity: DeviceIdentity | None
    last_error: str


_STREAMABLE = p.SAMPLE_RECORDS
# The most one read takes: 0.36 s of the port at 115200 baud.
READ_SIZE = 4096
_ID_ORDER = (p.Identifier.MODEL_NAME, p.Identifier.MODEL_NUMBER, p.Identifier.SERIAL_NUMBER)
_UNSUPPORTED_NAMES = ("GX3", "GX4", "GX5", "CX5", "CV5", "CV7", "GQ7")


def _is_identifier(selector: int) -> Callable[[p.Reply], bool]:
    def match(reply: p.Reply) -> bool:
        return isinstance(reply, p.IdentifierReply) and reply.selector == selector

    return match


class _Stalled(Gx2Error):
    """No valid record for ``stall_reopen_s``: reopen the port."""


class Gx2Device:
    """A MicroStrain 3DM-GX2 (or Inertia-Link) streaming one record type.

    Parameters
    ----------
    port : serial device path (a symlink is fine)
    baudrate : 115200 is the only rate the GX2 documents
    record : the record to stream: 0xC2, 0xC3, 0xC8, 0xCB (default), 0xCC, 0xD2 or 0xD3
    rate_hz : data rate to program (EEPROM 0xFCA2, written only if it differs, read back);
        None keeps the device's divider
    time_offset : fixed offset added to every stamp, s
    timestamp_source : "device" (device timer through the offset filter), "device_fixed"
        (device timer, the offset taken at the first sample and then held: the device's
        exact spacing, drifting with its clock, for recordings to be reproduced) or "host"
        (receive time: jittery, only for when the device timer cannot be trusted)
    use_enu_frame : True: FLU body / ENU world (REP-103); False: the device's FRD / NED
    on_sample : called in the reader thread with each :class:`Gx2Sample`; keep it short. When
        None, samples go to a bounded queue read with :meth:`get_sample`
    on_event : called in the reader thread with each :class:`Gx2Event`
    stall_timeout_s : no valid record for this long is a stall (counted, reported)
    stall_reopen_s : a stall this long reopens the port
    reconnect_min_s, reconnect_max_s : back-off between attempts to reopen
    settle_s : wait after the stop-streaming byte before the input is flushed
    reply_timeout_s : wait for each polled reply (three tries)
    time_scale : device seconds per host second (the emulator's ``--speed``)
    clock : host clock for receive times and host stamps, s (default ``time.time``)
    queue_size : capacity of the sample queue when there is no ``on_sample``
    """

    def __init__(
        self,
        port: str,
        baudrate: int = p.BAUDRATE,
        record: int = p.Command.ACCEL_RATE_MAG,
        rate_hz: float | None = None,
        time_offset: float = 0.0,
        timestamp_source: TimestampSource = "device",
        use_enu_frame: bool = True,
        on_sample: Callable[[Gx2Sample], None] | None = None,
        on_event: Callable[[Gx2Event], None] | None = None,
        stall_timeout_s: float = 1.0,
        stall_reopen_s: float = 5.0,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 0.5,
        settle_s: float = 0.2,
        reply_timeout_s: float = 0.5,
        time_scale: float = 1.0,
        clock: Callable[[], float] = time.time,
        queue_size: int = 1000,
    ) -> None:
        if record not in _STREAMABLE:
            names = ", ".join(f"0x{r:02X}" for r in sorted(_STREAMABLE))
            raise Gx2ConfigError(f"record 0x{record:02X} cannot be streamed as samples ({names})")
        if timestamp_source not in ("device", "device_fixed", "host"):
            raise Gx2ConfigError(
                "timestamp_source must be 'device', 'device_fixed' or 'host', got "
                f"{timestamp_source!r}"
            )
        if rate_hz is not None:
            try:
                divider = p.divider_for_rate(rate_hz)
            except p.ProtocolError as exc:
                raise Gx2ConfigError(str(exc)) from exc
            need = p.rate_for_divider(divider) * p.REPLY_LENGTH[record]
            if need > p.LINK_BYTES_PER_S:
                raise Gx2ConfigError(
                    f"record 0x{record:02X} at {rate_hz} Hz needs {need:.0f} B/s, more than the "
                    f"{p.LINK_BYTES_PER_S} B/s a 115200-baud link carries"
                )
        if not time_scale > 0.0:
            raise Gx2ConfigError(f"time_scale must be positive, got {time_scale}")
        self.port = port
        self.baudrate = baudrate
        self.record = int(record)
        self.rate_hz = rate_hz
        self.timestamp_source: TimestampSource = timestamp_source
        self.use_enu_frame = use_enu_frame
        self.stall_timeout_s = stall_timeout_s
        self.stall_reopen_s = stall_reopen_s
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.settle_s = settle_s
        self.reply_timeout_s = reply_timeout_s
        self.time_scale = time_scale
        self._on_sample = on_sample
        self._on_event = on_event
        self._clock = clock
        self._queue: queue.Queue[Gx2Sample] = queue.Queue(maxsize=max(1, queue_size))
        self._time = DeviceClock(
            time_offset=time_offset,
            time_scale=time_scale,
            follow_host=timestamp_source == "device",
        )
        self._unwrapper = TickUnwrapper()
        # As while streaming with no request outstanding (the opening sequence widens it).
        self._parser = p.StreamParser(headers={self.record})
        self._stop = threading.Event()
        self._streaming = threading.Event()
        self._thread: threading.Thread | None = None
        self._serial: serial.Serial | None = None
        self._write_lock = threading.Lock()
        self._waiters_lock = threading.Lock()
        self._waiters: dict[int, queue.SimpleQueue[p.Reply]] = {}
        self._waiters_version = 0
        self._headers_version = -1
        self._identity: DeviceIdentity | None = None
        self._period_s = 1.0 / 100.0
        self._period_ticks = p.TICKS_PER_DIVIDER * p.DIVIDER_DEFAULT
        if rate_hz is not None:
            self._period_ticks = p.TICKS_PER_DIVIDER * p.divider_for_rate(rate_hz)
            self._period_s = self._period_ticks / p.TICKS_PER_S
        self._parser.follow(self.record, self._period_ticks)
        self._last_dev_ticks: int | None = None
        self._last_sample_host: float | None = None
        self._last_host_stamp = -math.inf
        self._connections = 0
        self._samples = 0
        self._records = 0
        self._open_failures = 0
        self._stalls = 0
        self._gaps = 0
        self._missed_cycles = 0
        self._mag_invalid = 0
        self._invalid_samples = 0
        self._queue_drops = 0
        self._last_error = ""
        self._rate_hz = 0.0
        self._rate_window_start = 0.0
        self._rate_window_count = 0

    # ---------------------------------------------------------------------------------- API

    @property
    def time_offset(self) -> float:
        """Fixed offset added to every stamp, s (may be changed while running)."""
        return self._time.time_offset

    @time_offset.setter
    def time_offset(self, value: float) -> None:
        self._time.time_offset = float(value)

    @property
    def identity(self) -> DeviceIdentity | None:
        """The connected device's identity (None before the first connection)."""
        return self._identity

    @property
    def connected(self) -> bool:
        """Whether the device is configured and streaming."""
        return self._streaming.is_set()

    @property
    def stats(self) -> Gx2Stats:
        """A snapshot of the counters."""
        c = self._parser.counters
        return Gx2Stats(
            connected=self.connected,
            records=self._records,
            samples=self._samples,
            checksum_errors=c.checksum_errors,
            bytes_skipped=c.bytes_skipped,
            resyncs=c.resyncs,
            false_records=c.false_records,
            reconnects=max(0, self._connections - 1),
            open_failures=self._open_failures,
            stalls=self._stalls,
            gaps=self._gaps,
            missed_cycles=self._missed_cycles,
            mag_invalid=self._mag_invalid,
            invalid_samples=self._invalid_samples,
            queue_drops=self._queue_drops,
            time_resets=self._time.resets,
            time_sync_offset_s=self._time.offset_s,
            rate_hz=self._rate_hz,
            expected_rate_hz=1.0 / self._period_s,
            identity=self._identity,
            last_error=self._last_error,
        )

    def start(self) -> None:
        """Start the reader thread; it connects (and keeps reconnecting) in the background."""
        if self._thread is not None and self._thread.is_alive():
            raise Gx2Error("the device is already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"gx2:{self.port}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 3.0) -> None:
        """Stop streaming (0xFA), close the port and join the reader thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until the device streams (True) or ``timeout_s`` passes (False)."""
        return self._streaming.wait(timeout_s)

    def get_sample(self, timeout_s: float | None = None) -> Gx2Sample | None:
        """Next queued sample (only without ``on_sample``), or None after ``timeout_s``."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def capture_gyro_bias(self, duration_s: float = 10.0) -> FloatArray:
        """Run the device's gyro-bias capture (0xCD); the unit must stand still.

        The device averages its gyros for ``duration_s``, re-initialises its orientation and
        subtracts the bias from every later reading. Streaming continues meanwhile.

        Parameters
        ----------
        duration_s : sampling time, s (0.001..65.535; the manual recommends 10-30;
            docs/gx2-protocol.md §10)

        Returns
        -------
        ndarray (3,): the captured bias, rad/s, body FLU (FRD with ``use_enu_frame=False``)

        Raises
        ------
        Gx2ConfigError : the duration is out of range
        Gx2NotConnectedError : no device is streaming
        Gx2TimeoutError : no reply within the sampling time plus a margin
        """
        ms = round(duration_s * 1000.0)
        if not 1 <= ms <= 0xFFFF:
            raise Gx2ConfigError(
                f"gyro-bias sampling time must be 0.001..65.535 s, got {duration_s}"
            )
        if not self._streaming.is_set():
            raise Gx2NotConnectedError(f"no GX2 streaming on {self.port}")
        reply = self._request(
            p.encode_capture_gyro_bias(ms),
            p.Command.CAPTURE_GYRO_BIAS,
            ms / 1000.0 / self.time_scale + max(2.0, 0.2 * duration_s),
        )
        assert isinstance(reply, p.BiasReply)
        bias = frd_to_flu(reply.bias) if self.use_enu_frame else reply.bias.copy()
        self._emit("gyro_bias", "info", f"gyro bias captured over {duration_s:g} s: {bias} rad/s")
        return bias

    # ------------------------------------------------------------------------ reader thread

    def _emit(self, kind: str, level: str, message: str) -> None:
        if level != "info":
            self._last_error = message
        if self._on_event is not None:
            # A broken handler must not stop the reader thread.
            with contextlib.suppress(Exception):
                self._on_event(Gx2Event(kind, level, message))

    def _run(self) -> None:
        backoff = self.reconnect_min_s
        failure = ""
        while not self._stop.is_set():
            try:
                ser = serial.Serial(
                    self.port,
                    self.baudrate,
                    bytesize=serial.EIGHTBITS,
                    parity=serial.PARITY_NONE,
                    stopbits=serial.STOPBITS_ONE,
                    timeout=0.02,
                    write_timeout=1.0,
                    exclusive=True,
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                self._open_failures += 1
                message = f"cannot open {self.port}: {exc}"
                if message != failure:
                    self._emit("open_failed", "warn", message)
                    failure = message
                self._stop.wait(backoff)
                backoff = min(2.0 * backoff, self.reconnect_max_s)
                continue
            failure = ""
            self._serial = ser
            try:
                self._configure(ser)
                backoff = self.reconnect_min_s
                self._stream(ser)
            except Gx2UnsupportedDeviceError as exc:
                self._emit("fatal", "error", str(exc))
                self._stop.set()
            except (serial.SerialException, OSError, Gx2Error, p.ProtocolError) as exc:
                if not self._stop.is_set():
                    self._emit("disconnected", "warn", f"{self.port}: {exc}")
                    backoff = min(2.0 * backoff, self.reconnect_max_s)
            finally:
                self._streaming.clear()
                self._close(ser)
            if not self._stop.is_set():
                self._stop.wait(self.reconnect_min_s)

    def _close(self, ser: serial.Serial) -> None:
        with self._write_lock:
            self._serial = None
            with contextlib.suppress(serial.SerialException, OSError):
                ser.write(p.encode_stop_continuous())
            with contextlib.suppress(serial.SerialException, OSError):
                ser.close()

    def _write(self, ser: serial.Serial, data: bytes) -> None:
        with self._write_lock:
            ser.write(data)

    def _read(self, ser: serial.Serial) -> bytes:
        """What the port has, waiting up to its timeout for the first byte.

        A record arrives in one piece: taken in one read after one wait (pyserial's read of
        the first byte and then of the rest woke the thread twice per record, with six
        system calls where this makes two).
        """
        fd = ser.fileno()
        if not select.select([fd], [], [], ser.timeout)[0]:
            return b""
        try:
            data = os.read(fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):  # taken by another reader meanwhile
            return b""
        if not data:
            raise serial.SerialException(f"{self.port} is readable but gave no data (unplugged?)")
        return data

    def _transact(
        self,
        ser: serial.Serial,
        request: bytes,
        reply: int,
        match: Callable[[p.Reply], bool] | None = None,
        tries: int = 3,
        deliver_stream: bool = False,
    ) -> p.Reply:
        """Polled request during the opening sequence (the reader thread reads the port)."""
        for _ in range(tries):
            self._write(ser, request)
            deadline = time.monotonic() + self.reply_timeout_s / min(1.0, self.time_scale)
            while time.monotonic() < deadline:
                if self._stop.is_set():
                    raise Gx2Error("stopped")
                data = self._read(ser)
                answer: p.Reply | None = None
                # Every frame of the read is handled, also those after the answer: when
                # streaming starts, records precede and follow the 0xC4 acknowledgement.
                for frame in self._parser.feed(data, self._clock()):
                    if frame.command == reply and answer is None:
                        decoded = p.decode(frame.data)
                        if match is None or match(decoded):
                            answer = decoded
                    elif frame.command == self.record and deliver_stream:
                        self._deliver(frame)
                if answer is not None:
                    return answer
        raise Gx2TimeoutError(
            f"no 0x{reply:02X} reply to {request.hex(' ')} on {self.port} after {tries} tries "
            f"(is it a 3DM-GX2 or Inertia-Link at {self.baudrate} baud?)"
        )

    def _configure(self, ser: serial.Serial) -> None:
        # The device may be streaming already (EEPROM 0xFCA6, or a previous run): silence it
        # before any polled command, then drop whatever was in flight.
        self._write(ser, p.encode_stop_continuous())
        if self._stop.wait(self.settle_s):
            raise Gx2Error("stopped")
        ser.reset_input_buffer()
        self._parser.set_headers(None)
        self._parser.reset()
        strings: dict[int, str] = {}
        for selector in (*_ID_ORDER, p.Identifier.OPTIONS):
            r = self._transact(
                ser,
                p.encode_read_identifier(selector),
                p.Command.IDENTIFIER,
                _is_identifier(selector),
            )
            assert isinstance(r, p.IdentifierReply)
            strings[selector] = r.text
        name = strings[p.Identifier.MODEL_NAME]
        if any(tag in name.upper() for tag in _UNSUPPORTED_NAMES):
            raise Gx2UnsupportedDeviceError(
                f"{self.port} is a {name!r}, not a 3DM-GX2 / Inertia-Link: it speaks another "
                "protocol"
            )
        fw = self._transact(ser, p.encode_read_firmware(), p.Command.FIRMWARE)
        assert isinstance(fw, p.FirmwareReply)
        divider = self._read_divider(ser)
        if self.rate_hz is not None:
            wanted = p.divider_for_rate(self.rate_hz)
            if divider != wanted:
                divider = self._write_divider(ser, wanted)
        self._period_ticks = p.TICKS_PER_DIVIDER * divider
        self._period_s = divider / p.CYCLE_BASE_HZ
        self._parser.follow(self.record, self._period_ticks)
        need = p.REPLY_LENGTH[self.record] / self._period_s
        if need > p.LINK_BYTES_PER_S:
            self._emit(
                "rate",
                "warn",
                f"0x{self.record:02X} at {1 / self._period_s:.1f} Hz needs {need:.0f} B/s, more "
                f"than the link's {p.LINK_BYTES_PER_S} B/s: records will be lost",
            )
        self._identity = DeviceIdentity(
            model_name=name,
            model_number=strings[p.Identifier.MODEL_NUMBER],
            serial_number=strings[p.Identifier.SERIAL_NUMBER],
            options=strings[p.Identifier.OPTIONS],
            firmware=fw.version,
            divider=divider,
        )
        # A new connection may be a power-cycled device whose timer restarted.
        self._time.reset()
        self._unwrapper.reset()
        self._last_dev_ticks = None
        self._transact(
            ser,
            p.encode_set_continuous(self.record),
            p.Command.SET_CONTINUOUS,
            lambda r: isinstance(r, p.ContinuousModeReply) and r.record == self.record,
            deliver_stream=True,
        )
        self._streaming.set()
        self._connections += 1
        self._emit(
            "connected",
            "info",
            f"{self._identity.hardware_id} (firmware {fw.version}, options "
            f"{self._identity.options!r}) on {self.port}: 0x{self.record:02X} at "
            f"{1 / self._period_s:.2f} Hz",
        )

    def _read_divider(self, ser: serial.Serial) -> int:
        r = self._transact(ser, p.encode_read_eeprom(p.EEPROM_DIVIDER), p.Command.READ_EEPROM)
        assert isinstance(r, p.EepromReply)
        return r.value

    def _write_divider(self, ser: serial.Serial, wanted: int) -> int:
        # The manual warns that the first EEPROM write after power-up sometimes fails: write,
        # read back, and try once more (docs/gx2-protocol.md §7).
        for _ in range(2):
            self._transact(
                ser, p.encode_write_eeprom(p.EEPROM_DIVIDER, wanted), p.Command.WRITE_EEPROM
            )
            divider = self._read_divider(ser)
            if divider == wanted:
                self._emit(
                    "rate", "info", f"data-rate divider set to {wanted} ({51200 / wanted:.2f} Hz)"
                )
                return divider
        self._emit("rate", "warn", f"data-rate divider reads {divider} after writing {wanted}")
        return divider

    def _stream(self, ser: serial.Serial) -> None:
        parser = self._parser
        version = -1
        now = time.monotonic()
        last_valid = now
        self._rate_window_start = now
        self._rate_window_count = 0
        stall_after = max(self.stall_timeout_s, 5.0 * self._period_s) / min(1.0, self.time_scale)
        stalled = False
        checksum_errors = parser.counters.checksum_errors
        while not self._stop.is_set():
            if version != self._waiters_version:
                with self._waiters_lock:
                    version = self._waiters_version
                    parser.set_headers({self.record, *self._waiters})
                self._headers_version = version
            data = self._read(ser)
            if self.feed(data, self._clock()):
                last_valid = time.monotonic()
                if stalled:
                    stalled = False
                    self._emit("stall_end", "info", "records arrive again")
            if parser.counters.checksum_errors != checksum_errors:
                n = parser.counters.checksum_errors - checksum_errors
                checksum_errors = parser.counters.checksum_errors
                self._emit("checksum_error", "warn", f"{n} record(s) with a bad checksum skipped")
            now = time.monotonic()
            silent = now - last_valid
            if silent > stall_after and not stalled:
                stalled = True
                self._stalls += 1
                self._emit("stall", "warn", f"no valid record for {silent:.1f} s")
            if silent > self.stall_reopen_s:
                raise _Stalled(f"no valid record for {silent:.1f} s, reopening")
            if now - self._rate_window_start >= 1.0:
                elapsed = (now - self._rate_window_start) * self.time_scale
                self._rate_hz = self._rate_window_count / elapsed
                self._rate_window_start = now
                self._rate_window_count = 0

    def feed(self, data: bytes, host_time: float) -> int:
        """Bytes as read from the port, turned into samples and routed replies: the reader
        thread's path, open to offline use on a device that was never started (its stream
        is then ``record`` at ``rate_hz``, 100 Hz without). Returns how many streamed
        records the bytes completed."""
        records = 0
        for frame in self._parser.feed(data, host_time):
            if frame.command == self.record:
                records += 1
                self._deliver(frame)
            else:
                self._route_reply(frame)
        return records

    def _route_reply(self, frame: p.Frame) -> None:
        with self._waiters_lock:
            waiter = self._waiters.get(frame.command)
        if waiter is not None:
            waiter.put(p.decode(frame.data))

    def _request(self, request: bytes, reply: int, timeout_s: float) -> p.Reply:
        """Polled request while streaming: the reader thread routes the reply here."""
        waiter: queue.SimpleQueue[p.Reply] = queue.SimpleQueue()
        with self._waiters_lock:
            if reply in self._waiters:
                raise Gx2Error(f"a 0x{reply:02X} request is already outstanding")
            self._waiters[reply] = waiter
            self._waiters_version += 1
            version = self._waiters_version
        try:
            # The reader thread must accept the reply's echo byte before the reply can arrive;
            # it looks at least once per read timeout (20 ms).
            deadline = time.monotonic() + 1.0
            while self._headers_version < version and time.monotonic() < deadline:
                time.sleep(0.002)
            with self._write_lock:
                ser = self._serial
                if ser is None:
                    raise Gx2NotConnectedError(f"no GX2 streaming on {self.port}")
                try:
                    ser.write(request)
                except (serial.SerialException, OSError) as exc:
                    raise Gx2NotConnectedError(f"{self.port}: {exc}") from exc
            try:
                return waiter.get(timeout=timeout_s)
            except queue.Empty:
                raise Gx2TimeoutError(
                    f"no 0x{reply:02X} reply on {self.port} within {timeout_s:.1f} s"
                ) from None
        finally:
            with self._waiters_lock:
                del self._waiters[reply]
                self._waiters_version += 1

    # ------------------------------------------------------------------------------ samples

    def _deliver(self, frame: p.Frame) -> None:
        record = p.decode(frame.data)
        assert isinstance(record, p.InertialRecord)
        self._records += 1
        sample = self._to_sample(record, frame.host_time)
        if sample is None:
            return
        self._samples += 1
        self._rate_window_count += 1
        if self._on_sample is None:
            try:
                self._queue.put_nowait(sample)
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._queue.get_nowait()
                self._queue_drops += 1
                self._queue.put_nowait(sample)
            return
        try:
            self._on_sample(sample)
        except Exception as exc:  # the reader thread must survive a broken callback
            self._emit("callback_error", "error", f"on_sample raised {exc!r}")

    def _count_gap(self, missed: int, when: str) -> None:
        self._gaps += 1
        self._missed_cycles += missed
        self._emit("gap", "warn", f"{missed} cycle(s) missing {when}")

    def _to_sample(self, rec: p.InertialRecord, host_time: float) -> Gx2Sample | None:
        total_ticks = self._unwrapper.unwrap(rec.ticks)
        if self._last_dev_ticks is not None:
            cycles = round((total_ticks - self._last_dev_ticks) / self._period_ticks)
            if cycles > 1:
                self._count_gap(cycles - 1, "before this record")
        elif self._last_sample_host is not None:
            # The first record of a new connection: the device's timer may have restarted, so
            # the host clock tells how many cycles the reconnection cost.
            elapsed_s = (host_time - self._last_sample_host) * self.time_scale
            missed = round(elapsed_s / self._period_s) - 1
            if missed > 0:
                self._count_gap(missed, "while the device was reconnected")
        self._last_dev_ticks = total_ticks
        self._last_sample_host = host_time
        dt = self._period_s
        # In floats until the sample's arrays: a dozen fewer numpy calls per record (their
        # fixed cost is most of the reader's time at 100 Hz); the same products.
        g = p.STANDARD_GRAVITY_M_S2
        if rec.accel_g is not None and rec.gyro_rad_s is not None:
            ax, ay, az = rec.accel_g.tolist()
            accel = [ax * g, ay * g, az * g]
            gyro = rec.gyro_rad_s.tolist()
        elif rec.delta_velocity_g_s is not None and rec.delta_angle_rad is not None:
            per_s = g / dt
            accel = [v * per_s for v in rec.delta_velocity_g_s.tolist()]
            gyro = [v / dt for v in rec.delta_angle_rad.tolist()]
        else:  # not reachable for the streamable records
            return None
        if not all(map(math.isfinite, (*accel, *gyro))):
            self._invalid_samples += 1
            self._emit("invalid_sample", "warn", f"non-finite accel/gyro at ticks {rec.ticks}")
            return None
        mag: list[float] | None = None
        mag_invalid = False
        if rec.mag_gauss is not None:
            gauss = rec.mag_gauss.tolist()
            if all(map(math.isfinite, gauss)):
                mag = [v * p.TESLA_PER_GAUSS for v in gauss]
            else:
                mag_invalid = True
                self._mag_invalid += 1
        orientation: FloatArray | None = None
        if self.use_enu_frame:
            # Forward-right-down to forward-left-up: y and z change sign (frames.frd_to_flu).
            accel = [accel[0], -accel[1], -accel[2]]
            gyro = [gyro[0], -gyro[1], -gyro[2]]
            if mag is not None:
                mag = [mag[0], -mag[1], -mag[2]]
            if rec.m_matrix is not None and np.all(np.isfinite(rec.m_matrix)):
                orientation = q_enu_flu_from_m(rec.m_matrix)
        elif rec.m_matrix is not None and np.all(np.isfinite(rec.m_matrix)):
            orientation = q_ned_frd_from_m(rec.m_matrix)
        if self.timestamp_source != "host":
            stamp = self._time.stamp(rec.ticks, host_time)
        else:
            stamp = max(host_time, self._last_host_stamp + 1e-6)
            self._last_host_stamp = stamp
        return Gx2Sample(
            stamp=stamp,
            record=rec.command,
            accel_m_s2=np.array(accel),
            gyro_rad_s=np.array(gyro),
            mag_t=None if mag is None else np.array(mag),
            mag_invalid=mag_invalid,
            orientation=orientation,
            ticks=rec.ticks,
            device_time_s=total_ticks / p.TICKS_PER_S,
            host_time=host_time,
            dt_s=dt,
            frame="flu" if self.use_enu_frame else "frd",
        )
