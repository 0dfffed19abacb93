"""3DM-GX2 wire protocol: command encoders, reply codecs, the checksum and a stream parser.

Source of every byte layout: ``docs/gx2-protocol.md`` §3-§8, itself from the "3DM-GX2 Data
Communications Protocol" manual v1.19. Offsets are 0-based; every multi-byte value is
big-endian; floats are IEEE-754 single precision; every reply ends with a 16-bit sum of all
its preceding bytes. Quantities stay in the device's units and axes here (g, rad/s,
gauss, body FRD, earth NED); :mod:`gx2_driver.frames` converts them.

This module imports no ROS and does no I/O.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from inalign_core.types import FloatArray

BAUDRATE = 115200
# 8N1 puts 10 bits on the line per byte.
LINK_BYTES_PER_S = BAUDRATE // 10
TICKS_PER_S = 19_660_800
# The calculation cycle is divider / 51200 s and the timer runs at 19,660,800 Hz = 384 x 51200.
CYCLE_BASE_HZ = 51_200
TICKS_PER_DIVIDER = TICKS_PER_S // CYCLE_BASE_HZ
DIVIDER_MIN = 170
DIVIDER_MAX = 51_200
DIVIDER_DEFAULT = 512
TIMER_MODULUS = 1 << 32
STANDARD_GRAVITY_M_S2 = 9.80665
TESLA_PER_GAUSS = 1e-4
EEPROM_DIVIDER = 0xFCA2
EEPROM_STARTUP_STREAM = 0xFCA6
# "Confirm intent" keys that guard commands which change the device's state.
KEY = b"\xc1\x29"
KEY_ACCEL_BIAS = b"\xb7\x44"
KEY_GYRO_BIAS = b"\x12\xa5"
IDENTIFIER_LENGTH = 16


class Command(IntEnum):
    """Command bytes of the GX2 (DCP v1.19); a reply echoes its command byte."""

    RAW = 0xC1
    ACCEL_RATE = 0xC2
    DELTA_ANGLE_VELOCITY = 0xC3
    SET_CONTINUOUS = 0xC4
    ORIENTATION = 0xC5
    ORIENTATION_UPDATE = 0xC6
    MAG = 0xC7
    ACCEL_RATE_ORIENTATION = 0xC8
    WRITE_ACCEL_BIAS = 0xC9
    WRITE_GYRO_BIAS = 0xCA
    ACCEL_RATE_MAG = 0xCB
    ACCEL_RATE_MAG_ORIENTATION = 0xCC
    CAPTURE_GYRO_BIAS = 0xCD
    EULER = 0xCE
    EULER_RATE = 0xCF
    SAVE_BIAS = 0xD0
    TEMPERATURES = 0xD1
    STAB_ACCEL_RATE_MAG = 0xD2
    DELTA_ANGLE_VELOCITY_MAG = 0xD3
    WRITE_EEPROM = 0xE4
    READ_EEPROM = 0xE5
    FIRMWARE = 0xE9
    IDENTIFIER = 0xEA
    STOP_CONTINUOUS = 0xFA
    BUILT_IN_TEST = 0xFB


class Identifier(IntEnum):
    """Selector byte of the 0xEA identifier-string command."""

    MODEL_NUMBER = 0
    SERIAL_NUMBER = 1
    MODEL_NAME = 2
    OPTIONS = 3


# Total reply length in bytes, echo byte and checksum included (docs/gx2-protocol.md §4).
REPLY_LENGTH: dict[int, int] = {
    0xC1: 31,
    0xC2: 31,
    0xC3: 31,
    0xC4: 8,
    0xC5: 43,
    0xC6: 43,
    0xC7: 19,
    0xC8: 67,
    0xC9: 19,
    0xCA: 19,
    0xCB: 43,
    0xCC: 79,
    0xCD: 19,
    0xCE: 19,
    0xCF: 31,
    0xD0: 9,
    0xD1: 15,
    0xD2: 43,
    0xD3: 43,
    0xE4: 5,
    0xE5: 5,
    0xE9: 7,
    0xEA: 20,
}

# Total request length in bytes, command byte included. 0xFB's reply is unconfirmed, so the
# emulator consumes its request and answers nothing.
REQUEST_LENGTH: dict[int, int] = {
    **{c: 1 for c in (0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC8, 0xCB, 0xCC, 0xCE, 0xCF)},
    **{c: 1 for c in (0xD1, 0xD2, 0xD3, 0xE9, 0xFA)},
    0xC4: 4,
    0xC9: 15,
    0xCA: 15,
    0xCD: 5,
    0xD0: 5,
    0xE4: 8,
    0xE5: 4,
    0xEA: 2,
    0xFB: 4,
}

# Records that carry accelerometer and gyro data and may therefore be streamed as samples.
SAMPLE_RECORDS: frozenset[int] = frozenset({0xC2, 0xC3, 0xC8, 0xCB, 0xCC, 0xD2, 0xD3})

# Float fields of the data records (name, number of f32), in wire order after the echo byte;
# each record ends with the 32-bit timer and the checksum.
RECORD_FIELDS: dict[int, tuple[tuple[str, int], ...]] = {
    0xC1: (("raw_accel", 3), ("raw_gyro", 3)),
    0xC2: (("accel_g", 3), ("gyro_rad_s", 3)),
    0xC3: (("delta_angle_rad", 3), ("delta_velocity_g_s", 3)),
    0xC5: (("m_matrix", 9),),
    0xC6: (("update_matrix", 9),),
    0xC7: (("mag_gauss", 3),),
    0xC8: (("accel_g", 3), ("gyro_rad_s", 3), ("m_matrix", 9)),
    0xCB: (("accel_g", 3), ("gyro_rad_s", 3), ("mag_gauss", 3)),
    0xCC: (("accel_g", 3), ("gyro_rad_s", 3), ("mag_gauss", 3), ("m_matrix", 9)),
    0xCE: (("euler_rad", 3),),
    0xCF: (("euler_rad", 3), ("gyro_rad_s", 3)),
    0xD2: (("accel_g", 3), ("gyro_rad_s", 3), ("mag_gauss", 3)),
    0xD3: (("delta_angle_rad", 3), ("delta_velocity_g_s", 3), ("mag_gauss", 3)),
}
_BIAS_RECORDS = (0xC9, 0xCA, 0xCD)


class ProtocolError(ValueError):
    """Bytes that are not a well-formed GX2 reply or arguments no GX2 command accepts."""


class ChecksumError(ProtocolError):
    """A reply whose 16-bit checksum does not match its contents."""


def checksum(data: bytes | bytearray | memoryview) -> int:
    """16-bit checksum of a reply: the sum of its bytes modulo 65536.

    Parameters
    ----------
    data : the reply bytes before the checksum (echo byte first)

    Returns
    -------
    int in [0, 65535]; sent high byte first.
    """
    return sum(data) & 0xFFFF


def with_checksum(body: bytes | bytearray) -> bytes:
    """Append the big-endian checksum to a reply body."""
    return bytes(body) + checksum(body).to_bytes(2, "big")


def checksum_ok(frame: bytes | bytearray | memoryview) -> bool:
    """Whether the last two bytes of ``frame`` are the checksum of the bytes before them."""
    if len(frame) < 3:
        return False
    return checksum(frame[:-2]) == (frame[-2] << 8 | frame[-1])


# --------------------------------------------------------------------------------------------
# Commands (host to device). No header, length or checksum is sent on the wired link.
# --------------------------------------------------------------------------------------------


def _u16(value: int, name: str) -> bytes:
    if not 0 <= value <= 0xFFFF:
        raise ProtocolError(f"{name} must fit in 16 bits, got {value}")
    return value.to_bytes(2, "big")


def encode_poll(command: int) -> bytes:
    """A single-byte polled request (0xC1-0xC3, 0xC5-0xC8, 0xCB, 0xCC, 0xCE-0xD3, 0xE9)."""
    if REQUEST_LENGTH.get(command) != 1 or command == Command.STOP_CONTINUOUS:
        raise ProtocolError(f"0x{command:02X} is not a single-byte polled command")
    return bytes([command])


def encode_set_continuous(record: int) -> bytes:
    """``C4 C1 29 cc``: stream ``record`` every cycle, or stop streaming when it is 0."""
    if record != 0 and record not in RECORD_FIELDS:
        raise ProtocolError(f"0x{record:02X} is not a data record that can be streamed")
    return bytes([Command.SET_CONTINUOUS]) + KEY + bytes([record])


def encode_stop_continuous() -> bytes:
    """``FA``: stop continuous mode; the device sends no reply."""
    return bytes([Command.STOP_CONTINUOUS])


def encode_capture_gyro_bias(sampling_ms: int) -> bytes:
    """``CD C1 29 tH tL``: average the gyros for ``sampling_ms`` and store the bias."""
    if not 1 <= sampling_ms <= 0xFFFF:
        raise ProtocolError(f"gyro-bias sampling time must be 1..65535 ms, got {sampling_ms}")
    return bytes([Command.CAPTURE_GYRO_BIAS]) + KEY + _u16(sampling_ms, "sampling time")


def encode_write_eeprom(address: int, value: int) -> bytes:
    """``E4 C1 29 00 aH aL vH vL``: write one EEPROM word."""
    return (
        bytes([Command.WRITE_EEPROM])
        + KEY
        + b"\x00"
        + _u16(address, "EEPROM address")
        + _u16(value, "EEPROM value")
    )


def encode_read_eeprom(address: int) -> bytes:
    """``E5 00 aH aL``: read one EEPROM word."""
    return bytes([Command.READ_EEPROM, 0]) + _u16(address, "EEPROM address")


def encode_read_firmware() -> bytes:
    """``E9``: read the firmware version number."""
    return bytes([Command.FIRMWARE])


def encode_read_identifier(selector: int) -> bytes:
    """``EA ss``: read identifier string ``ss`` (see :class:`Identifier`)."""
    if selector not in tuple(Identifier):
        raise ProtocolError(f"identifier selector must be 0..3, got {selector}")
    return bytes([Command.IDENTIFIER, selector])


def _encode_bias(command: int, key: bytes, bias: npt.ArrayLike) -> bytes:
    values = np.asarray(bias, dtype=np.float64).reshape(-1)
    if values.shape != (3,):
        raise ProtocolError(f"a bias has 3 components, got shape {values.shape}")
    return bytes([command]) + key + struct.pack(">3f", *values)


def encode_write_accel_bias(bias_g: npt.ArrayLike) -> bytes:
    """``C9 B7 44`` + 3 floats: accelerometer bias correction, g, body FRD."""
    return _encode_bias(Command.WRITE_ACCEL_BIAS, KEY_ACCEL_BIAS, bias_g)


def encode_write_gyro_bias(bias_rad_s: npt.ArrayLike) -> bytes:
    """``CA 12 A5`` + 3 floats: gyro bias correction, rad/s, body FRD."""
    return _encode_bias(Command.WRITE_GYRO_BIAS, KEY_GYRO_BIAS, bias_rad_s)


def divider_for_rate(rate_hz: float) -> int:
    """The calculation-cycle divider giving the closest rate to ``rate_hz`` (51200 / divider)."""
    if not rate_hz > 0.0:
        raise ProtocolError(f"rate must be positive, got {rate_hz} Hz")
    divider = round(CYCLE_BASE_HZ / rate_hz)
    if not DIVIDER_MIN <= divider <= DIVIDER_MAX:
        raise ProtocolError(
            f"rate {rate_hz} Hz is outside the GX2's range "
            f"{CYCLE_BASE_HZ / DIVIDER_MAX:.0f}..{CYCLE_BASE_HZ / DIVIDER_MIN:.1f} Hz"
        )
    return divider


def rate_for_divider(divider: int) -> float:
    """Output rate, Hz, of calculation-cycle divider ``divider``."""
    return CYCLE_BASE_HZ / divider


# --------------------------------------------------------------------------------------------
# Replies (device to host)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InertialRecord:
    """A data record (0xC1-0xC3, 0xC5-0xC8, 0xCB, 0xCC, 0xCE, 0xCF, 0xD2, 0xD3).

    Only the fields the record carries are set; all are in device units and axes.

    Attributes
    ----------
    command : the record's echo byte
    ticks : device timer, u32, 19,660,800 ticks/s
    accel_g : (3,) specific force, g, body FRD
    gyro_rad_s : (3,) angular rate, rad/s, body FRD
    mag_gauss : (3,) magnetic field, gauss, body FRD; NaN when the device has no fresh value
    m_matrix : (3, 3) orientation matrix M with v_FRD = M @ v_NED
    update_matrix : (3, 3) orientation update C with M_end = C @ M_start
    delta_angle_rad : (3,) angle increment over the cycle, rad, FRD
    delta_velocity_g_s : (3,) velocity increment over the cycle, g·s, FRD
    euler_rad : (3,) roll, pitch, yaw of M (aerospace ZYX), rad
    raw_accel, raw_gyro : (3,) A/D codes, 0..65535
    """

    command: int
    ticks: int
    accel_g: FloatArray | None = None
    gyro_rad_s: FloatArray | None = None
    mag_gauss: FloatArray | None = None
    m_matrix: FloatArray | None = None
    update_matrix: FloatArray | None = None
    delta_angle_rad: FloatArray | None = None
    delta_velocity_g_s: FloatArray | None = None
    euler_rad: FloatArray | None = None
    raw_accel: FloatArray | None = None
    raw_gyro: FloatArray | None = None


@dataclass(frozen=True)
class ContinuousModeReply:
    """0xC4 reply: the record now streamed (0 = streaming stopped) and the timer."""

    record: int
    ticks: int


@dataclass(frozen=True)
class BiasReply:
    """0xC9 / 0xCA / 0xCD reply: the bias now applied (g or rad/s, FRD) and the timer."""

    command: int
    bias: FloatArray
    ticks: int


@dataclass(frozen=True)
class SaveBiasReply:
    """0xD0 reply: the quantity saved (1 accel, 2 gyro, 0xFFFF invalid) and the timer."""

    quantity: int
    ticks: int


@dataclass(frozen=True)
class TemperatureReply:
    """0xD1 reply: 12-bit A/D codes of the accel board and the three gyro sensors."""

    codes: tuple[int, int, int, int]
    ticks: int


@dataclass(frozen=True)
class EepromReply:
    """0xE4 / 0xE5 reply: the word stored at (0xE4) or read from (0xE5) the address."""

    command: int
    value: int


@dataclass(frozen=True)
class FirmwareReply:
    """0xE9 reply: the firmware version number (encoding unconfirmed; 2113 ~ 2.1.13)."""

    version: int


@dataclass(frozen=True)
class IdentifierReply:
    """0xEA reply: selector and the 16-character string with its padding removed."""

    selector: int
    text: str


Reply = (
    InertialRecord
    | ContinuousModeReply
    | BiasReply
    | SaveBiasReply
    | TemperatureReply
    | EepromReply
    | FirmwareReply
    | IdentifierReply
)


def _float_fields(command: int) -> tuple[tuple[str, int], ...]:
    return RECORD_FIELDS[command]


def decode(frame: bytes | bytearray | memoryview) -> Reply:
    """Decode one complete reply, echo byte first and checksum last.

    Raises
    ------
    ProtocolError
        Unknown echo byte or wrong length for it.
    ChecksumError
        The checksum does not match.
    """
    frame = bytes(frame)
    if not frame:
        raise ProtocolError("empty reply")
    command = frame[0]
    length = REPLY_LENGTH.get(command)
    if length is None:
        raise ProtocolError(f"0x{command:02X} is not a GX2 reply")
    if len(frame) != length:
        raise ProtocolError(f"reply 0x{command:02X} has {len(frame)} bytes, expected {length}")
    if not checksum_ok(frame):
        raise ChecksumError(
            f"reply 0x{command:02X}: checksum 0x{frame[-2] << 8 | frame[-1]:04X}, "
            f"computed 0x{checksum(frame[:-2]):04X}"
        )
    if command in RECORD_FIELDS:
        layout = _float_fields(command)
        n = sum(count for _, count in layout)
        values = np.array(struct.unpack_from(f">{n}f", frame, 1), dtype=np.float64)
        ticks = int.from_bytes(frame[1 + 4 * n : 5 + 4 * n], "big")
        fields: dict[str, FloatArray] = {}
        i = 0
        for name, count in layout:
            part = values[i : i + count]
            fields[name] = part.reshape(3, 3) if count == 9 else part
            i += count
        return InertialRecord(command, ticks, **fields)
    if command in _BIAS_RECORDS:
        bias = np.array(struct.unpack_from(">3f", frame, 1), dtype=np.float64)
        return BiasReply(command, bias, int.from_bytes(frame[13:17], "big"))
    if command == Command.SET_CONTINUOUS:
        return ContinuousModeReply(frame[1], int.from_bytes(frame[2:6], "big"))
    if command == Command.SAVE_BIAS:
        return SaveBiasReply(int.from_bytes(frame[1:3], "big"), int.from_bytes(frame[3:7], "big"))
    if command == Command.TEMPERATURES:
        codes = struct.unpack_from(">4H", frame, 1)
        return TemperatureReply(
            (codes[0], codes[1], codes[2], codes[3]), int.from_bytes(frame[9:13], "big")
        )
    if command in (Command.WRITE_EEPROM, Command.READ_EEPROM):
        return EepromReply(command, int.from_bytes(frame[1:3], "big"))
    if command == Command.FIRMWARE:
        return FirmwareReply(int.from_bytes(frame[1:5], "big"))
    # 0xEA: the strings are right-justified with leading spaces.
    text = frame[2:18].decode("ascii", errors="replace").strip(" \x00")
    return IdentifierReply(frame[1], text)


def _floats(values: FloatArray | None, count: int, name: str) -> list[float]:
    if values is None:
        raise ProtocolError(f"field {name} is required by this record")
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    if flat.shape != (count,):
        raise ProtocolError(f"field {name} needs {count} values, got {flat.size}")
    return [float(v) for v in flat]


def _u32(ticks: int) -> bytes:
    return (ticks % TIMER_MODULUS).to_bytes(4, "big")


def encode_reply(reply: Reply) -> bytes:
    """Bytes a GX2 sends for ``reply``, checksum included (the emulator's side)."""
    if isinstance(reply, InertialRecord):
        if reply.command not in RECORD_FIELDS:
            raise ProtocolError(f"0x{reply.command:02X} is not a data record")
        values: list[float] = []
        for name, count in _float_fields(reply.command):
            values += _floats(getattr(reply, name), count, name)
        body = bytes([reply.command]) + struct.pack(f">{len(values)}f", *values)
        return with_checksum(body + _u32(reply.ticks))
    if isinstance(reply, BiasReply):
        body = bytes([reply.command]) + struct.pack(">3f", *_floats(reply.bias, 3, "bias"))
        return with_checksum(body + _u32(reply.ticks))
    if isinstance(reply, ContinuousModeReply):
        return with_checksum(bytes([Command.SET_CONTINUOUS, reply.record]) + _u32(reply.ticks))
    if isinstance(reply, SaveBiasReply):
        body = bytes([Command.SAVE_BIAS]) + _u16(reply.quantity, "quantity")
        return with_checksum(body + _u32(reply.ticks))
    if isinstance(reply, TemperatureReply):
        body = bytes([Command.TEMPERATURES]) + struct.pack(">4H", *reply.codes)
        return with_checksum(body + _u32(reply.ticks))
    if isinstance(reply, EepromReply):
        return with_checksum(bytes([reply.command]) + _u16(reply.value, "EEPROM word"))
    if isinstance(reply, FirmwareReply):
        return with_checksum(bytes([Command.FIRMWARE]) + reply.version.to_bytes(4, "big"))
    text = reply.text.encode("ascii")
    if len(text) > IDENTIFIER_LENGTH:
        raise ProtocolError(f"identifier {reply.text!r} is longer than 16 characters")
    return with_checksum(bytes([Command.IDENTIFIER, reply.selector]) + text.rjust(16, b" "))


# --------------------------------------------------------------------------------------------
# Stream parser
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """A reply found in the byte stream, its checksum verified.

    Attributes
    ----------
    data : the complete reply, echo byte first
    host_time : host clock value passed with the bytes that completed it, s
    """

    data: bytes
    host_time: float

    @property
    def command(self) -> int:
        """The reply's echo byte."""
        return self.data[0]


@dataclass
class ParserCounters:
    """Everything a :class:`StreamParser` has seen, for diagnostics.

    Attributes
    ----------
    frames : replies returned (checksum good and, for the followed record, in the stream)
    checksum_errors : replies due at that point of the stream (right after a good one) whose
        checksum failed: a corrupted or truncated reply. A header byte met while skipping
        bytes that starts no good reply is a false start, counted in ``bytes_skipped`` only
    bytes_skipped : bytes discarded while looking for the next good reply
    resyncs : runs of discarded bytes, i.e. times the parser lost and regained the framing
    false_records : records of the followed stream with a good checksum whose timer did not
        fit the stream and that no following record confirmed: bytes that summed right by
        chance (1 in 65536 of the false starts), dropped
    """

    frames: int = 0
    checksum_errors: int = 0
    bytes_skipped: int = 0
    resyncs: int = 0
    false_records: int = 0


# How far a record's timer may be from one period after the record before it, in periods.
STREAM_TOLERANCE = 0.25
# Bytes a record waiting for confirmation may wait for the next record of the stream.
CONFIRM_WITHIN = 1024


@dataclass
class _Held:
    """A record of the followed stream waiting for the next one to confirm it: where it is in
    the buffer, its timer and frame, what was found after it (held back with it), and the
    parser's state before it, to go back to should it prove false."""

    start: int
    end: int
    ticks: int
    frame: Frame
    after: list[Frame]
    counters: ParserCounters
    skipping: bool
    in_step: bool


@dataclass
class StreamParser:
    """Finds replies in a byte stream and verifies their checksums.

    A byte is taken as the start of a reply when it is an accepted echo byte; once the reply's
    full length has arrived its checksum decides: good, the reply is returned and the parser
    moves past it; bad, the parser moves on **one byte** and tries again from there. Bytes
    that start no good reply are skipped and counted. The serial port is never reopened for
    this; nothing but :meth:`feed` consumes bytes.

    A 16-bit sum lets one false start in 65536 through, and garbage full of header bytes
    makes many. So the streamed record, once :meth:`follow` names it, must also fit the
    stream: its timer advances by about one period (within :data:`STREAM_TOLERANCE`) from
    the last record accepted. One that does not (the first after a reset, the first after a
    gap, or bytes that summed right by chance) is held back, with whatever follows it, until
    a record of the stream confirms it: that one's timer advances from the held record's by
    about one period, or by whole cycles of the device's timer within a second (records
    missing in between, or a device streaming at another rate than its divider was read
    as). A record that neither confirms it nor goes on from the stream before it (by the
    same rule) is taken for a false one and skipped. One that goes on from the stream
    before it, or none within :data:`CONFIRM_WITHIN` bytes, shows the held record false:
    the parser goes back to it and moves on one byte, so a false record can swallow neither
    the start of a true one nor the replies after it.

    Parameters
    ----------
    headers : the echo bytes accepted (default: every known reply). Narrowing them to what
        can arrive (the streamed record and the replies of outstanding requests) makes false
        starts inside garbage rarer.
    """

    headers: Iterable[int] | None = None
    counters: ParserCounters = field(default_factory=ParserCounters)

    def __post_init__(self) -> None:
        self._buf = bytearray()
        self._scan = 0  # where the next feed goes on (beyond 0 only while a record is held)
        self._skipping = False
        self._in_step = True
        self._lengths = [0] * 256
        self._record = -1
        self._period = 0
        self._last_ticks: int | None = None
        self._held: _Held | None = None
        self.set_headers(self.headers)

    def set_headers(self, headers: Iterable[int] | None) -> None:
        """Change the accepted echo bytes (``None``: every known reply)."""
        accepted = REPLY_LENGTH.keys() if headers is None else set(headers)
        unknown = [h for h in accepted if h not in REPLY_LENGTH]
        if unknown:
            raise ProtocolError(f"not GX2 replies: {', '.join(f'0x{h:02X}' for h in unknown)}")
        self._lengths = [REPLY_LENGTH[b] if b in accepted else 0 for b in range(256)]

    def follow(self, record: int, period_ticks: int) -> None:
        """Check every ``record`` against the stream's timer (see the class); the timer
        history starts over, as after :meth:`reset`."""
        if record not in SAMPLE_RECORDS:
            raise ProtocolError(f"0x{record:02X} is not a streamable record")
        if not 0 < period_ticks < TIMER_MODULUS // 2:
            raise ProtocolError(f"period of {period_ticks} ticks is not a GX2 cycle")
        self._record = record
        self._period = period_ticks
        self._last_ticks = None

    @property
    def pending(self) -> int:
        """Bytes held back: the start of a reply still arriving, or a record (and what came
        after it) waiting for confirmation."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes and the stream's timer (after the port was flushed or
        reopened: the device may have restarted); keep the counters."""
        self._buf.clear()
        self._scan = 0
        self._skipping = False
        self._in_step = True
        self._last_ticks = None
        self._held = None

    def _skip(self) -> None:
        self.counters.bytes_skipped += 1
        self._in_step = False
        if not self._skipping:
            self._skipping = True
            self.counters.resyncs += 1

    def _fits(self, ticks: int, after: int) -> bool:
        """Whether timer ``ticks`` is about one period after timer ``after``."""
        step = (ticks - after) % TIMER_MODULUS
        return abs(step - self._period) <= self._period * STREAM_TOLERANCE

    def _confirms(self, ticks: int, held: int) -> bool:
        """Whether a record with timer ``ticks`` confirms the held record (timer ``held``).

        Beyond one period, the step must be exact: the timer counts 384 ticks per unit of
        the divider, so records are a whole number of units apart, at least one cycle at the
        fastest rate (170 units) and at most one second (51200). A random step is that in
        about 12 cases of a million.
        """
        if self._fits(ticks, held):
            return True
        units, rest = divmod((ticks - held) % TIMER_MODULUS, TICKS_PER_DIVIDER)
        return rest == 0 and DIVIDER_MIN <= units <= DIVIDER_MAX

    def _drop_held(self, held: _Held) -> int:
        """The held record was false: back to the state before it, one byte past its start."""
        self._held = None
        counters = self.counters
        for name, value in vars(held.counters).items():
            setattr(counters, name, value)
        counters.false_records += 1
        self._skipping = held.skipping
        self._in_step = held.in_step
        self._skip()
        return held.start + 1

    def _out_of_step(
        self, i: int, end: int, ticks: int, frame: Frame, out: list[Frame]
    ) -> int | None:
        """A record that does not fit the stream before it, or comes while one is held: where
        the parse goes on, or None when it is to be accepted (the held one it confirms, and
        what came after that, are in ``out`` then)."""
        held = self._held
        counters = self.counters
        if held is None:
            self._held = _Held(
                i,
                end,
                ticks,
                frame,
                [],
                ParserCounters(**vars(counters)),
                self._skipping,
                self._in_step,
            )
            self._skipping = False
            self._in_step = True
            return end
        if self._confirms(ticks, held.ticks):
            self._held = None
            out.append(held.frame)
            out += held.after
            counters.frames += 1 + len(held.after)
            return None
        last = self._last_ticks
        if last is not None and self._confirms(ticks, last):
            # This one goes on from the stream before: the held one was false.
            return self._drop_held(held)
        # This one, or both: the held one waits for a record that fits.
        counters.false_records += 1
        self._skip()
        return i + 1

    def feed(self, data: bytes | bytearray, host_time: float = 0.0) -> list[Frame]:
        """Add bytes and return the replies they complete, in stream order.

        Parameters
        ----------
        data : bytes as read from the port (any chunking)
        host_time : host time of the read, s; stamped on the replies it completes
        """
        buf = self._buf
        buf += data
        lengths = self._lengths
        record = self._record
        period = self._period
        tolerance = period * STREAM_TOLERANCE
        counters = self.counters
        out: list[Frame] = []
        n = len(buf)
        i = self._scan
        while i < n:
            held = self._held
            if held is not None and i - held.end > CONFIRM_WITHIN:
                i = self._drop_held(held)
                continue
            length = lengths[buf[i]]
            if length == 0:
                self._skip()
                i += 1
                continue
            if n - i < length:
                break
            end = i + length
            if sum(buf[i : end - 2]) & 0xFFFF != (buf[end - 2] << 8 | buf[end - 1]):
                if self._in_step:
                    counters.checksum_errors += 1
                self._skip()
                i += 1
                continue
            frame = Frame(bytes(buf[i:end]), host_time)
            if buf[i] == record:
                ticks = buf[end - 6] << 24 | buf[end - 5] << 16 | buf[end - 4] << 8 | buf[end - 3]
                last = self._last_ticks
                if (
                    held is not None
                    or last is None
                    or abs((ticks - last) % TIMER_MODULUS - period) > tolerance
                ):
                    going_on = self._out_of_step(i, end, ticks, frame, out)
                    if going_on is not None:
                        i = going_on
                        continue
                self._last_ticks = ticks
            elif held is not None:
                held.after.append(frame)
                self._skipping = False
                self._in_step = True
                i = end
                continue
            out.append(frame)
            counters.frames += 1
            self._skipping = False
            self._in_step = True
            i = end
        # Bytes before a held record are done with; the held record and what follows it
        # stay until it is confirmed or dropped.
        keep = i if self._held is None else self._held.start
        del buf[:keep]
        self._scan = i - keep
        if self._held is not None:
            self._held.start -= keep
            self._held.end -= keep
        return out
