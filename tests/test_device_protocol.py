"""The wire format: framing, CRC-32, resynchronisation, limits (docs/protocol.md)."""

from __future__ import annotations

import re
import struct
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.device import protocol as p
from pipeline.device.virtual import VirtualLedController

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def frames_of(events):
    return [e for e in events if isinstance(e, p.Frame)]


def drain(parser: p.FrameParser, data: bytes) -> list:
    """Feed, then let every stalled candidate expire, as an idle line does."""
    events = parser.feed(data, now=0.0)
    t = 1.0
    while parser.pending:
        events += parser.expire(now=t)
        t += 1.0
    return events


def test_frame_layout_is_little_endian_with_crc_over_version_to_payload():
    raw = p.encode_frame(0x1234, p.Command.SHOW, b"\x05\x00")
    assert raw[:2] == b"\xa5\x5a"
    assert raw[2] == 1 and raw[3:5] == b"\x34\x12" and raw[5] == 0x12 and raw[6:8] == b"\x02\x00"
    assert raw[8:10] == b"\x05\x00"
    assert struct.unpack("<I", raw[10:])[0] == zlib.crc32(raw[2:10])
    assert len(raw) == p.HEADER_SIZE + 2 + p.CRC_SIZE


@given(seq=st.integers(0, 0xFFFF), command=st.sampled_from(list(p.Command)),
       payload=st.binary(max_size=300))
@settings(max_examples=60, deadline=None)
def test_round_trip(seq, command, payload):
    parser = p.FrameParser()
    events = parser.feed(p.encode_frame(seq, command, payload))
    assert events == [p.Frame(seq, command, payload)]
    assert parser.pending == 0


def test_byte_at_a_time_and_back_to_back():
    frames = [p.encode_frame(i, p.Command.INFO, bytes(range(i))) for i in range(5)]
    parser = p.FrameParser()
    got = []
    for byte in b"".join(frames):
        got += parser.feed(bytes([byte]))
    assert [f.seq for f in frames_of(got)] == list(range(5))


def test_bad_crc_is_reported_and_the_next_frame_still_parses():
    bad = bytearray(p.encode_frame(7, p.Command.STATUS, b"abc"))
    bad[9] ^= 0xFF
    good = p.encode_frame(8, p.Command.STATUS)
    events = p.FrameParser().feed(bytes(bad) + good)
    assert isinstance(events[0], p.BadFrame) and events[0].code == p.ErrorCode.BAD_CRC and events[0].seq == 7
    assert frames_of(events) == [p.Frame(8, p.Command.STATUS, b"")]


def test_too_long_frame_is_refused_at_the_header_and_parsing_resyncs():
    header = p.SYNC + struct.pack("<BHBH", 1, 9, p.Command.UPLOAD_PATTERN, p.MAX_PAYLOAD + 1)
    good = p.encode_frame(10, p.Command.INFO)
    events = p.FrameParser().feed(header + b"\x00" * 50 + good)
    assert events[0] == p.BadFrame(9, p.Command.UPLOAD_PATTERN, p.MAX_PAYLOAD + 1, 1,
                                   p.ErrorCode.FRAME_TOO_LONG)
    assert frames_of(events) == [p.Frame(10, p.Command.INFO, b"")]


def test_a_device_limit_below_the_protocol_maximum_is_enforced():
    events = p.FrameParser(max_payload=16).feed(p.encode_frame(1, p.Command.INFO, b"x" * 17))
    assert [e.code for e in events] == [p.ErrorCode.FRAME_TOO_LONG]


def test_stalled_partial_frame_expires_and_releases_the_frame_inside_it():
    # a fake header claiming 200 bytes swallows a real frame until the line goes idle
    fake = p.SYNC + struct.pack("<BHBH", 1, 3, p.Command.INFO, 200)
    good = p.encode_frame(4, p.Command.ALL_OFF)
    parser = p.FrameParser()
    assert parser.feed(fake + good, now=0.0) == []
    assert parser.expire(now=0.05) == []  # not idle long enough yet
    assert frames_of(parser.expire(now=0.5)) == [p.Frame(4, p.Command.ALL_OFF, b"")]


def test_expire_on_an_idle_empty_line_does_nothing():
    parser = p.FrameParser()
    assert parser.expire(now=100.0) == []


@given(garbage=st.binary(max_size=400), seq=st.integers(0, 0xFFFF), payload=st.binary(max_size=64),
       cut=st.integers(0, 80))
@settings(max_examples=300, deadline=None)
def test_fuzz_garbage_and_truncated_frames_never_crash_and_the_frame_is_found(garbage, seq, payload, cut):
    truncated = p.encode_frame(seq ^ 0x5555, p.Command.SET_LEDS, payload)[:cut]
    good = p.encode_frame(seq, p.Command.CHECKSUM, payload)
    events = drain(p.FrameParser(), garbage + truncated + good)  # no pause before the good frame
    assert p.Frame(seq, p.Command.CHECKSUM, payload) in frames_of(events)
    assert all(isinstance(e, p.Frame | p.BadFrame) for e in events)


@given(data=st.lists(st.binary(max_size=200), max_size=20))
@settings(max_examples=200, deadline=None)
def test_fuzz_random_chunks_never_crash_and_the_buffer_stays_bounded(data):
    parser = p.FrameParser(max_payload=128)
    for i, chunk in enumerate(data):
        parser.feed(chunk, now=float(i))
        assert parser.pending < p.HEADER_SIZE + 128 + p.CRC_SIZE  # at most one incomplete candidate


def test_describe_error_covers_every_code():
    for code in p.ErrorCode:
        assert "{" not in p.describe_error(code, 12)
    assert "unknown error code 0x7f" in p.describe_error(0x7F, 0)


def test_slot_bitmap_round_trip():
    assert p.slots_from_bitmap(p.slot_bitmap(20, [0, 9, 19]), 20) == [0, 9, 19]
    assert len(p.slot_bitmap(64, [])) == 8


def test_the_hex_examples_in_the_protocol_doc_are_what_the_encoder_and_the_device_write():
    pattern = r"<!-- example (\w+) seq=(\d+) payload=([0-9a-f]*) -->\n```\n([0-9a-f ]+)\n```"
    examples = re.findall(pattern, DOC.read_text())
    assert len(examples) == 16, "docs/protocol.md lost its examples"
    for name, seq, payload, hexbytes in examples:
        assert p.encode_frame(int(seq), p.Command[name], bytes.fromhex(payload)).hex(" ") == hexbytes, name
    device = VirtualLedController(4, firmware="lumistage-virtual 1.0")
    for request, reply in zip(examples[0::2], examples[1::2], strict=True):
        assert device.receive(bytes.fromhex(request[3])).hex(" ") == reply[3], request[0]


def test_encode_rejects_a_payload_the_length_field_cannot_hold():
    with pytest.raises(ValueError):
        p.encode_frame(0, p.Command.INFO, bytes(0x10000))
