"""GX2 protocol: the reference's worked packets, command bytes, and the fuzzed stream parser."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from gx2_driver import protocol as p

# Worked replies of docs/gx2-protocol.md §3.5 and §7 (built there from the manual's rules).
SHEET_C2 = bytes.fromhex(
    "c2 00 00 00 00 00 00 00 00 bf 80 00 00 00 00 00 00 00 00 00 00 00 00 00 00 00 03 00 00 02 04"
)
SHEET_C4 = bytes.fromhex("c4 c8 00 00 12 34 01 d2")
SHEET_EA = bytes.fromhex("ea 02 20 20 20 20 49 6e 65 72 74 69 61 2d 4c 69 6e 6b 05 f3")
SHEET_CD = bytes.fromhex("cd 3a 83 12 6f bb 03 12 6f 3a 03 12 6f 00 4c 4b 40 04 df")
SHEET_E4_50HZ = bytes.fromhex("e4 04 00 00 e8")


def test_sheet_c2_packet_decodes_to_minus_one_g_on_z_and_timer_196608() -> None:
    r = p.decode(SHEET_C2)
    assert isinstance(r, p.InertialRecord)
    np.testing.assert_array_equal(r.accel_g, [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(r.gyro_rad_s, [0.0, 0.0, 0.0])
    assert r.ticks == 196608
    assert p.checksum(SHEET_C2[:-2]) == 0x0204


def test_sheet_c4_ea_cd_e4_packets_decode() -> None:
    c4 = p.decode(SHEET_C4)
    assert c4 == p.ContinuousModeReply(record=0xC8, ticks=0x1234)
    ea = p.decode(SHEET_EA)
    assert ea == p.IdentifierReply(selector=2, text="Inertia-Link")
    cd = p.decode(SHEET_CD)
    assert isinstance(cd, p.BiasReply)
    np.testing.assert_allclose(cd.bias, [0.001, -0.002, 0.0005], rtol=1e-7)
    assert cd.ticks == 5_000_000
    assert p.decode(SHEET_E4_50HZ) == p.EepromReply(0xE4, 1024)


def test_encoding_the_sheet_contents_gives_the_sheet_bytes() -> None:
    c2 = p.InertialRecord(0xC2, 196608, accel_g=np.array([0, 0, -1.0]), gyro_rad_s=np.zeros(3))
    assert p.encode_reply(c2) == SHEET_C2
    assert p.encode_reply(p.ContinuousModeReply(0xC8, 0x1234)) == SHEET_C4
    assert p.encode_reply(p.IdentifierReply(2, "Inertia-Link")) == SHEET_EA
    cd = p.BiasReply(0xCD, np.array([0.001, -0.002, 0.0005]), 5_000_000)
    assert p.encode_reply(cd) == SHEET_CD
    assert p.encode_reply(p.EepromReply(0xE4, 1024)) == SHEET_E4_50HZ


def test_command_bytes_match_the_manual() -> None:
    assert p.encode_capture_gyro_bias(10_000) == bytes.fromhex("cd c1 29 27 10")  # ROS 1's 10 s
    assert p.encode_write_eeprom(0xFCA2, 1024) == bytes.fromhex("e4 c1 29 00 fc a2 04 00")
    assert p.encode_read_eeprom(0xFCA2) == bytes.fromhex("e5 00 fc a2")
    assert p.encode_set_continuous(0xC8) == bytes.fromhex("c4 c1 29 c8")
    assert p.encode_set_continuous(0) == bytes.fromhex("c4 c1 29 00")
    assert p.encode_stop_continuous() == b"\xfa"
    assert p.encode_read_identifier(3) == b"\xea\x03"
    assert p.encode_poll(0xCB) == b"\xcb"
    assert p.encode_write_gyro_bias([0, 0, 0])[:3] == bytes.fromhex("ca 12 a5")
    assert len(p.encode_write_accel_bias([0, 0, 0])) == 15


def test_checksum_rolls_over_at_65536() -> None:
    body = bytes([0xFF]) * 300  # 76500 = 65536 + 10964
    assert p.checksum(body) == 76500 - 65536
    assert p.checksum_ok(p.with_checksum(body))


def test_divider_follows_51200_over_rate_and_rejects_the_impossible() -> None:
    assert p.divider_for_rate(100.0) == 512
    assert p.divider_for_rate(50.0) == 1024
    assert p.rate_for_divider(170) == pytest.approx(301.18, abs=0.01)
    with pytest.raises(p.ProtocolError, match="outside"):
        p.divider_for_rate(400.0)
    with pytest.raises(p.ProtocolError, match="outside"):
        p.divider_for_rate(0.5)


def test_decode_rejects_bad_checksum_wrong_length_and_unknown_echo() -> None:
    bad = bytearray(SHEET_C2)
    bad[10] ^= 0x01
    with pytest.raises(p.ChecksumError):
        p.decode(bytes(bad))
    with pytest.raises(p.ProtocolError, match="expected 31"):
        p.decode(SHEET_C2[:-1])
    with pytest.raises(p.ProtocolError, match="not a GX2 reply"):
        p.decode(b"\x42\x00\x42")


def test_every_data_record_layout_fills_its_reply_length_with_the_timer_last() -> None:
    rng = np.random.default_rng(1)
    for command, layout in p.RECORD_FIELDS.items():
        n_floats = sum(count for _, count in layout)
        # echo + floats + u32 timer + u16 checksum = the reply length of the sheet's table
        assert 1 + 4 * n_floats + 4 + 2 == p.REPLY_LENGTH[command]
        fields = {
            name: rng.normal(size=(3, 3) if count == 9 else count).astype(np.float32).astype(float)
            for name, count in layout
        }
        wire = p.encode_reply(p.InertialRecord(command, 0x01020304, **fields))
        assert wire[-6:-2] == bytes.fromhex("01020304")
        back = p.decode(wire)
        assert isinstance(back, p.InertialRecord)
        assert back.ticks == 0x01020304
        for name, value in fields.items():
            np.testing.assert_array_equal(getattr(back, name), value)


def test_orientation_matrix_is_sent_row_major() -> None:
    m = np.arange(9.0).reshape(3, 3)
    wire = p.encode_reply(p.InertialRecord(0xC5, 0, m_matrix=m))
    assert wire[1:5] == bytes.fromhex("00000000")  # M11 = 0
    assert wire[5:9] == bytes.fromhex("3f800000")  # M12 = 1.0
    assert wire[13:17] == bytes.fromhex("40400000")  # M21 = 3.0


# ---------------------------------------------------------------------------- the parser

_COMMANDS = sorted(p.REPLY_LENGTH)


@st.composite
def good_records(draw: st.DrawFn) -> bytes:
    command = draw(st.sampled_from(_COMMANDS))
    body = draw(
        st.binary(min_size=p.REPLY_LENGTH[command] - 3, max_size=p.REPLY_LENGTH[command] - 3)
    )
    return p.with_checksum(bytes([command]) + body)


@st.composite
def junk(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["garbage", "corrupt", "truncated"]))
    if kind == "garbage":
        # Garbage rich in header bytes (every GX2 echo byte), so false starts are common.
        return draw(
            st.lists(
                st.one_of(st.sampled_from(_COMMANDS), st.integers(0, 255)), min_size=1, max_size=90
            ).map(bytes)
        )
    record = draw(good_records())
    if kind == "corrupt":
        at = draw(st.integers(1, len(record) - 1))
        flip = draw(st.integers(1, 255))
        return record[:at] + bytes([record[at] ^ flip]) + record[at + 1 :]
    return record[: draw(st.integers(1, len(record) - 1))]


@st.composite
def streams(draw: st.DrawFn) -> tuple[list[tuple[str, bytes]], list[int]]:
    segments = draw(
        st.lists(
            st.one_of(
                good_records().map(lambda b: ("record", b)), junk().map(lambda b: ("junk", b))
            ),
            max_size=25,
        )
    )
    # Zeros at the end: not a header, and no reply sums to zero, so every candidate resolves.
    segments.append(("junk", bytes(max(p.REPLY_LENGTH.values()))))
    total = sum(len(b) for _, b in segments)
    cuts = draw(st.lists(st.integers(0, total), max_size=12))
    return segments, sorted(cuts)


def _feed_in_chunks(parser: p.StreamParser, data: bytes, cuts: list[int]) -> list[p.Frame]:
    frames: list[p.Frame] = []
    bounds = [0, *cuts, len(data)]
    for a, b in itertools.pairwise(bounds):
        frames += parser.feed(data[a:b], host_time=float(a))
    return frames


def _junk_contains_a_valid_reply(segments: list[tuple[str, bytes]]) -> bool:
    """True when bytes outside the intact records happen to form a reply with a good sum."""
    data = b"".join(b for _, b in segments)
    pos = 0
    for kind, b in segments:
        if kind == "junk":
            for i in range(pos, pos + len(b)):
                length = p.REPLY_LENGTH.get(data[i])
                if length and i + length <= len(data) and p.checksum_ok(data[i : i + length]):
                    return True
        pos += len(b)
    return False


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=10))
def test_random_bytes_never_raise_and_only_checksummed_replies_come_out(
    data: bytes, cuts: list[int]
) -> None:
    parser = p.StreamParser()
    frames = _feed_in_chunks(parser, data, sorted(c for c in cuts if c <= len(data)))
    for f in frames:
        assert len(f.data) == p.REPLY_LENGTH[f.command]
        assert p.checksum_ok(f.data)
        p.decode(f.data)
    c = parser.counters
    assert sum(len(f.data) for f in frames) + c.bytes_skipped + parser.pending == len(data)
    assert c.frames == len(frames)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(streams())
def test_every_intact_record_after_garbage_is_recovered_and_no_damaged_one_escapes(
    drawn: tuple[list[tuple[str, bytes]], list[int]],
) -> None:
    segments, cuts = drawn
    assume(not _junk_contains_a_valid_reply(segments))
    data = b"".join(b for _, b in segments)
    parser = p.StreamParser()
    frames = _feed_in_chunks(parser, data, cuts)
    assert [f.data for f in frames] == [b for kind, b in segments if kind == "record"]
    # Every run of junk between records is one resynchronisation, and every byte of it is
    # counted as skipped.
    runs = sum(
        1
        for i, (kind, _) in enumerate(segments)
        if kind == "junk" and (i == 0 or segments[i - 1][0] != "junk")
    )
    assert parser.counters.resyncs == runs
    assert parser.counters.bytes_skipped == sum(len(b) for kind, b in segments if kind == "junk")
    assert parser.pending == 0


@settings(max_examples=200, deadline=None)
@given(st.lists(good_records(), min_size=1, max_size=10), st.data())
def test_a_corrupted_record_costs_only_itself(records: list[bytes], data: st.DataObject) -> None:
    victim = data.draw(st.integers(0, len(records) - 1))
    bad = bytearray(records[victim])
    bad[-1] ^= data.draw(st.integers(1, 255))
    segments = [("record", r) for r in records]
    segments[victim] = ("junk", bytes(bad))
    segments.append(("junk", bytes(80)))
    assume(not _junk_contains_a_valid_reply(segments))
    parser = p.StreamParser()
    frames = parser.feed(b"".join(b for _, b in segments))
    assert [f.data for f in frames] == records[:victim] + records[victim + 1 :]
    assert parser.counters.checksum_errors >= 1


def test_accepted_headers_can_be_narrowed_to_what_is_expected() -> None:
    parser = p.StreamParser(headers={0xC2})
    assert parser.feed(SHEET_C4 + SHEET_C2) == [p.Frame(SHEET_C2, 0.0)]
    assert parser.counters.bytes_skipped == len(SHEET_C4)
    with pytest.raises(p.ProtocolError, match="0x42"):
        parser.set_headers({0x42})


def test_frames_carry_the_host_time_of_the_read_that_completed_them() -> None:
    parser = p.StreamParser()
    assert parser.feed(SHEET_C2[:20], host_time=1.0) == []
    assert parser.feed(SHEET_C2[20:] + SHEET_C4, host_time=2.0) == [
        p.Frame(SHEET_C2, 2.0),
        p.Frame(SHEET_C4, 2.0),
    ]


# ------------------------------------------------------------- records that fit the stream

PERIOD = p.TICKS_PER_DIVIDER * p.DIVIDER_DEFAULT  # 100 Hz


def _cb(ticks: int, accel: tuple[float, float, float] = (0.01, -0.02, -1.0)) -> bytes:
    """A 0xCB record: a level unit's readings at device timer ``ticks``."""
    record = p.InertialRecord(
        0xCB,
        ticks % p.TIMER_MODULUS,
        np.array(accel),
        np.array([1e-3, -2e-3, 5e-4]),
        mag_gauss=np.array([0.2, 0.0, 0.4]),
    )
    return p.encode_reply(record)


def _following(period: int = PERIOD) -> p.StreamParser:
    parser = p.StreamParser(headers={0xCB})
    parser.follow(0xCB, period)
    return parser


def _ticks(frames: list[p.Frame]) -> list[int]:
    return [int(p.decode(f.data).ticks) // PERIOD for f in frames]  # type: ignore[union-attr]


def _overlapping_false_record(true_record: bytes) -> bytes:
    """Bytes that, followed by ``true_record``, start a 0xCB with a good checksum ending inside
    it: a false record that would swallow the head of the true one."""
    length = p.REPLY_LENGTH[0xCB]
    for k in range(10, length - 2):  # k bytes of ours, then the first length - k of the record
        target = true_record[length - k - 2] << 8 | true_record[length - k - 1]
        need = (target - 0xCB - sum(true_record[: length - k - 2])) % 65536
        if need <= 255 * (k - 1):
            fill = [need // (k - 1)] * (k - 1)
            fill[0] += need - sum(fill)
            false = bytes([0xCB, *fill])
            assert p.checksum_ok((false + true_record)[:length])
            return false
    raise AssertionError("no overlap gives a good checksum for this record")


def test_a_record_with_a_good_checksum_and_a_timer_from_nowhere_is_dropped() -> None:
    forged = _cb(123_456_789, accel=(0.0, 0.0, -1.0))  # plausible values, checksum good
    stream = b"".join(_cb(k * PERIOD) for k in range(1, 6)) + forged
    stream += b"".join(_cb(k * PERIOD) for k in range(6, 11))
    parser = _following()
    frames = parser.feed(stream)
    assert _ticks(frames) == list(range(1, 11))
    c = parser.counters
    assert (c.false_records, c.checksum_errors) == (1, 0)
    assert (c.bytes_skipped, c.resyncs) == (len(forged), 1)


def test_a_false_record_cannot_swallow_the_true_record_it_overlaps() -> None:
    records = [_cb(k * PERIOD) for k in range(1, 11)]
    false = _overlapping_false_record(records[5])
    stream = b"".join(records[:5]) + false + b"".join(records[5:])
    parser = _following()
    frames = [f for i in range(0, len(stream), 7) for f in parser.feed(stream[i : i + 7])]
    assert _ticks(frames) == list(range(1, 11))
    assert parser.counters.false_records == 1
    assert parser.counters.bytes_skipped == len(false)


def test_after_a_gap_the_next_record_confirms_the_first_one_and_nothing_is_lost() -> None:
    cycles = [1, 2, 3, 9, 10, 11, 40, 41]
    garbage = bytes(range(0, 0xC0, 3))  # no header byte in it
    stream = b"".join(_cb(k * PERIOD) + (garbage if k == 9 else b"") for k in cycles)
    parser = _following()
    frames = [f for i in range(0, len(stream), 43) for f in parser.feed(stream[i : i + 43])]
    assert _ticks(frames) == cycles
    c = parser.counters
    assert (c.false_records, c.checksum_errors) == (0, 0)
    assert (c.bytes_skipped, c.resyncs) == (len(garbage), 1)
    assert parser.pending == 0


def test_a_device_at_another_rate_than_its_divider_still_delivers_every_record() -> None:
    for actual in (PERIOD // 2, 2 * PERIOD, 3 * PERIOD):
        stream = b"".join(_cb(k * actual) for k in range(1, 30))
        parser = _following(PERIOD)
        frames = parser.feed(stream) + parser.feed(_cb(30 * actual))
        got = [int(p.decode(f.data).ticks) // actual for f in frames]  # type: ignore[union-attr]
        assert got[:29] == list(range(1, 30)), actual  # the 30th may wait for a 31st
        assert parser.counters.false_records == 0


def test_checksum_errors_count_damaged_records_not_header_bytes_inside_garbage() -> None:
    rng = np.random.default_rng(3)
    stream = b""
    damaged = in_step = 0
    for k in range(1, 200):
        record = bytearray(_cb(k * PERIOD))
        if k % 10 == 0:
            record[20] ^= 0x5A
            damaged += 1
            # One right after garbage is part of what is skipped: no record was due there.
            in_step += (k - 1) % 7 != 0
        stream += bytes(record)
        if k % 7 == 0:  # garbage where every other byte is the record's header
            burst = rng.integers(0, 0xC0, 40, dtype=np.uint8)
            burst[1::2] = 0xCB
            stream += burst.tobytes()
    parser = _following()
    frames = parser.feed(stream) + parser.feed(_cb(200 * PERIOD))
    assert len(frames) == 200 - damaged
    assert parser.counters.false_records == 0
    assert in_step == 16
    assert parser.counters.checksum_errors == in_step


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.one_of(st.just(None), junk()), min_size=1, max_size=25),
    st.lists(st.integers(0, 3000), max_size=12),
)
def test_a_followed_stream_recovers_every_intact_record_and_counts_every_skipped_byte(
    plan: list[bytes | None], cuts: list[int]
) -> None:
    # None: the next cycle's record; junk: that cycle's record is lost and junk takes its
    # place. Two records close the stream, so that the last intact one is confirmed.
    segments: list[tuple[str, bytes]] = []
    for k, item in enumerate([*plan, None, None], start=1):
        segments.append(("record", _cb(k * PERIOD)) if item is None else ("junk", item))
    segments.append(("junk", bytes(max(p.REPLY_LENGTH.values()))))
    assume(not _junk_contains_a_valid_reply(segments))
    data = b"".join(b for _, b in segments)
    parser = _following()
    frames = _feed_in_chunks(parser, data, sorted(c for c in cuts if c <= len(data)))
    assert [f.data for f in frames] == [b for kind, b in segments if kind == "record"]
    runs = sum(
        1
        for i, (kind, _) in enumerate(segments)
        if kind == "junk" and (i == 0 or segments[i - 1][0] != "junk")
    )
    assert parser.counters.resyncs == runs
    assert parser.counters.bytes_skipped == sum(len(b) for kind, b in segments if kind == "junk")
    assert parser.counters.false_records == 0
    assert parser.pending == 0
