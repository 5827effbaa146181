"""KVD2 / KVD1 frames: encoding, checksums, decoding, and the stream reader's resync."""

from __future__ import annotations

import itertools

import pytest

from kvd.hardware import protocol as proto
from kvd.hardware.errors import ChecksumError


def test_crc8_matches_the_smbus_check_value():
    # The published check value of CRC-8/SMBUS over "123456789".
    assert proto.crc8(b"123456789") == 0xF4


@pytest.mark.parametrize(
    "data, crc",
    [(b"123456789", 0x29B1), (b"", 0xFFFF), (b"A", 0xB915)],  # the CCITT-FALSE catalogue
)
def test_crc16_ccitt_false_known_answers(data, crc):
    assert proto.crc16(data) == crc


def test_two_bit_errors_crc8_misses_crc16_catches():
    # The figure: every 2-bit error of this 27-byte payload, against CRC-8 and CRC-16.
    payload = b"KVD1,MOVE,42,12.500,300.000"
    bits = 8 * len(payload)
    missed8, missed16 = [], 0
    for i, j in itertools.combinations(range(bits), 2):
        bad = bytearray(payload)
        bad[i // 8] ^= 1 << (i % 8)
        bad[j // 8] ^= 1 << (j % 8)
        missed8 += [bytes(bad)] if proto.crc8(bytes(bad)) == proto.crc8(payload) else []
        missed16 += proto.crc16(bytes(bad)) == proto.crc16(payload)
    assert len(missed8) == 89 and missed16 == 0
    # One of them is a valid MOVE frame of another seq: KVD1 takes it, KVD2 refuses it.
    bad = b"KVD1,MOVE,52,12.500,300.002"
    assert bad in missed8
    kvd1 = proto.encode_frame("MOVE", 42, 12.5, 300.0, version="KVD1")
    assert proto.decode_frame(kvd1.replace(payload, bad), "KVD1").seq == 52
    kvd2 = proto.encode_frame("MOVE", 42, 12.5, 300.0)
    flipped = kvd2.replace(b"MOVE,42", b"MOVE,52").replace(b"300.000", b"300.002")
    with pytest.raises(ChecksumError, match="checksum mismatch"):
        proto.decode_frame(flipped)


@pytest.mark.parametrize("version, digits", [("KVD2", 4), ("KVD1", 2)])
def test_round_trip_keeps_command_seq_and_fields(version, digits):
    raw = proto.encode_frame("MOVE", 42, -12.5, 745.123, version=version)
    head = f"${version},MOVE,42,-12.500,745.123*".encode()
    assert raw.startswith(head) and raw.endswith(b"\n") and len(raw) == len(head) + digits + 1
    frame = proto.decode_frame(raw, version)
    assert (frame.command, frame.seq, frame.version) == ("MOVE", 42, version)
    assert frame.float_field(0) == pytest.approx(-12.5)
    assert frame.float_field(1) == pytest.approx(745.123)
    assert frame.encode() == raw


def test_a_link_refuses_the_other_version_and_says_which_it_got():
    with pytest.raises(ChecksumError, match="device speaks KVD1.*robot.protocol"):
        proto.decode_frame(proto.encode_frame("ACK", 1, version="KVD1"))
    with pytest.raises(ChecksumError, match="device speaks KVD2"):
        proto.decode_frame(proto.encode_frame("ACK", 1), "KVD1")
    with pytest.raises(ValueError, match="protocol version"):
        proto.encode_frame("ACK", 1, version="KVD9")


@pytest.mark.parametrize("text", ["nan", "inf", "1e3", "1_0", " 1", "", "0x10", "--1"])
def test_numeric_fields_are_plain_decimals(text):
    frame = proto.Frame("MOVE", 1, (text, "1"))
    with pytest.raises(ChecksumError, match="not a number"):
        frame.float_field(0)


def test_separators_inside_a_field_cannot_shift_fields():
    frame = proto.decode_frame(proto.encode_frame("ERR", 3, 10, "over,current*hot"))
    assert frame.fields == ("10", "over;current;hot")


@pytest.mark.parametrize(
    "mutate",
    [
        lambda b: b.replace(b"MOVE", b"MOVF"),  # body changed, crc kept
        lambda b: b[:-3] + b"00\n" if not b.endswith(b"00\n") else b[:-3] + b"01\n",
        lambda b: b.replace(b"KVD2", b"KVD1"),
        lambda b: b[1:],  # no '$'
        lambda b: b.split(b"*")[0] + b"\n",  # no checksum
    ],
)
def test_corrupt_frames_are_rejected(mutate):
    raw = proto.encode_frame("MOVE", 1, 1.0, 60.0)
    with pytest.raises(ChecksumError):
        proto.decode_frame(mutate(raw))


def test_other_protocol_version_is_rejected_even_with_valid_crc():
    body = b"KVD3,PING,1"
    raw = b"$" + body + b"*" + f"{proto.crc16(body):04X}".encode() + b"\n"
    with pytest.raises(ChecksumError, match="version"):
        proto.decode_frame(raw)


@pytest.mark.parametrize("version", proto.VERSIONS)
def test_every_single_bit_flip_is_detected(version):
    raw = proto.encode_frame("DONE", 7, 582.274, 10.0, 0, version=version)
    for i in range(1, len(raw) - 1):  # everything but '$' and the newline
        for bit in range(8):
            bad = raw[:i] + bytes([raw[i] ^ (1 << bit)]) + raw[i + 1 :]
            if bad[i : i + 1] in (b"$", b"\n"):
                continue  # those re-frame the stream; the reader test covers them
            with pytest.raises(ChecksumError):
                proto.decode_frame(bad, version)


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
