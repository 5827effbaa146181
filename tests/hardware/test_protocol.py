"""KVD1 frames: encoding, checksum, decoding, and the stream reader's resync."""

from __future__ import annotations

import pytest

from kvd.hardware import protocol as proto
from kvd.hardware.errors import ChecksumError


def test_crc8_matches_the_smbus_check_value():
    # The published check value of CRC-8/SMBUS over "123456789".
    assert proto.crc8(b"123456789") == 0xF4


def test_round_trip_keeps_command_seq_and_fields():
    raw = proto.encode_frame("MOVE", 42, -12.5, 745.123)
    assert raw.startswith(b"$KVD1,MOVE,42,-12.500,745.123*") and raw.endswith(b"\n")
    frame = proto.decode_frame(raw)
    assert (frame.command, frame.seq) == ("MOVE", 42)
    assert frame.float_field(0) == pytest.approx(-12.5)
    assert frame.float_field(1) == pytest.approx(745.123)
    assert frame.encode() == raw


def test_separators_inside_a_field_cannot_shift_fields():
    frame = proto.decode_frame(proto.encode_frame("ERR", 3, 10, "over,current*hot"))
    assert frame.fields == ("10", "over;current;hot")


@pytest.mark.parametrize(
    "mutate",
    [
        lambda b: b.replace(b"MOVE", b"MOVF"),  # body changed, crc kept
        lambda b: b[:-3] + b"00\n" if not b.endswith(b"00\n") else b[:-3] + b"01\n",
        lambda b: b.replace(b"KVD1", b"KVD2"),
        lambda b: b[1:],  # no '$'
        lambda b: b.split(b"*")[0] + b"\n",  # no checksum
    ],
)
def test_corrupt_frames_are_rejected(mutate):
    raw = proto.encode_frame("MOVE", 1, 1.0, 60.0)
    with pytest.raises(ChecksumError):
        proto.decode_frame(mutate(raw))


def test_other_protocol_version_is_rejected_even_with_valid_crc():
    body = b"KVD2,PING,1"
    raw = b"$" + body + b"*" + f"{proto.crc8(body):02X}".encode() + b"\n"
    with pytest.raises(ChecksumError, match="version"):
        proto.decode_frame(raw)


def test_every_single_bit_flip_is_detected():
    raw = proto.encode_frame("DONE", 7, 582.274, 10.0, 0)
    for i in range(1, len(raw) - 4):  # body bytes
        for bit in range(8):
            bad = raw[:i] + bytes([raw[i] ^ (1 << bit)]) + raw[i + 1 :]
            if bad[i : i + 1] in (b"$", b"\n"):
                continue  # those re-frame the stream; the reader test covers them
            with pytest.raises(ChecksumError):
                proto.decode_frame(bad)


def test_reader_resyncs_after_garbage_and_partial_frames():
    a = proto.encode_frame("ACK", 1)
    b = proto.encode_frame("DONE", 1, 10.0, 2.0, 0)
    reader = proto.FrameReader()
    stream = b"\x00noise" + a[:7] + b + a  # a partial frame cut by a new '$'
    items = []
    for i in range(0, len(stream), 5):  # arrives in small chunks
        items.extend(reader.feed(stream[i : i + 5]))
    frames = [x for x in items if isinstance(x, proto.Frame)]
    errors = [x for x in items if isinstance(x, ChecksumError)]
    assert [f.command for f in frames] == ["DONE", "ACK"]
    assert any("partial" in str(e) for e in errors)
    assert any("garbage" in str(e) for e in errors)


def test_reader_drops_an_overlong_frame():
    reader = proto.FrameReader()
    out = reader.feed(b"$" + b"A" * (proto.MAX_FRAME_BYTES + 5))
    assert len(out) == 1 and isinstance(out[0], ChecksumError)
    assert [f.command for f in reader.feed(proto.encode_frame("ACK", 2))] == ["ACK"]


def test_encode_validates_arguments():
    with pytest.raises(ValueError, match="seq"):
        proto.encode_frame("ACK", 70000)
    with pytest.raises(ValueError, match="command"):
        proto.encode_frame("ack", 1)
