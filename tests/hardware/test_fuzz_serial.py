"""Fuzzing the serial link: frame decoder, FrameReader, and the firmware behind them.

Every input ends in a frame or a :class:`ChecksumError`, never another exception, and nothing
that is not a frame the host really sent is executed.
"""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from kvd.hardware import protocol as proto
from kvd.hardware.emulators import RobotEmulator
from kvd.hardware.errors import ChecksumError
from tests.helpers import fuzz_examples

versions = st.sampled_from(proto.VERSIONS)
commands = st.sampled_from(sorted(proto.HOST_COMMANDS | proto.REPLIES))
field_values = st.one_of(
    st.floats(-1e6, 1e6, allow_nan=False),
    st.integers(-(10**6), 10**6),
    st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=12),
)


@st.composite
def frames(draw, version=None):
    """A valid encoded frame and its version."""
    v = draw(versions) if version is None else version
    fields = draw(st.lists(field_values, max_size=5))
    raw = proto.encode_frame(
        draw(commands), draw(st.integers(0, proto.MAX_SEQ)), *fields, version=v
    )
    return raw, v


def _decode(raw: bytes, version: str) -> proto.Frame | ChecksumError:
    try:
        return proto.decode_frame(raw, version)
    except ChecksumError as exc:
        assert str(exc)  # a message a user can read
        return exc


@settings(max_examples=fuzz_examples(3.0))
@given(data=st.binary(max_size=300), version=versions)
def test_fuzz_decoder_takes_any_bytes(data, version):
    _decode(data, version)
    _decode(b"$" + data, version)
    _decode(f"${version},".encode() + data, version)


@settings(max_examples=fuzz_examples(3.0))
@given(frame=frames(version="KVD2"), bits=st.lists(st.integers(0, 10**6), min_size=1, max_size=3))
def test_fuzz_one_to_three_bit_errors_never_pass_kvd2(frame, bits):
    raw, version = frame
    bad = bytearray(raw)
    flipped = {b % (8 * len(raw)) for b in bits}
    for bit in flipped:
        bad[bit // 8] ^= 1 << (bit % 8)
    assert isinstance(_decode(bytes(bad), version), ChecksumError)  # Hamming distance 4


@settings(max_examples=fuzz_examples(3.0))
@given(frame=frames(), data=st.data())
def test_fuzz_mutated_frames_decode_or_fail_cleanly(frame, data):
    raw, version = frame
    i = data.draw(st.integers(0, len(raw)))
    j = data.draw(st.integers(i, min(len(raw), i + 8)))
    bad = raw[:i] + data.draw(st.binary(max_size=8)) + raw[j:]
    out = _decode(bad, version)
    if isinstance(out, proto.Frame) and version == "KVD2":
        assert out.encode() == bad.rstrip(b"\r\n") + b"\n"  # only a frame that is valid as is


@st.composite
def streams(draw):
    """Valid frames of one version with '$'-free garbage between them, cut into chunks."""
    version = draw(versions)
    items = draw(st.lists(frames(version=version), max_size=6))
    garbage = st.binary(max_size=20).map(lambda b: b.replace(b"$", b""))
    parts, sent = [], []
    for raw, _ in items:
        parts.append(draw(garbage))
        parts.append(raw)
        sent.append(proto.decode_frame(raw, version))
    parts.append(draw(garbage).replace(b"\n", b""))
    stream = b"".join(parts)
    cuts = sorted(draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    return version, chunks, sent


@settings(max_examples=fuzz_examples(1.5))
@given(stream=streams())
def test_fuzz_reader_finds_every_frame_however_the_bytes_are_split(stream):
    version, chunks, sent = stream
    reader = proto.FrameReader(version)
    out = []
    for chunk in chunks:
        out += reader.feed(chunk)
        assert len(reader._buffer) <= proto.MAX_FRAME_BYTES  # bounded, whatever arrives
    assert [f for f in out if isinstance(f, proto.Frame)] == sent


@settings(max_examples=fuzz_examples(3.0))
@given(chunks=st.lists(st.binary(max_size=200), max_size=8), version=versions)
def test_fuzz_reader_survives_random_streams(chunks, version):
    reader = proto.FrameReader(version)
    for chunk in chunks:
        for item in reader.feed(chunk):
            assert isinstance(item, (proto.Frame, ChecksumError))
        assert len(reader._buffer) <= proto.MAX_FRAME_BYTES


def _firmware_run(emu: RobotEmulator, data: bytes) -> None:
    """What the emulator's thread does with received bytes, without the pty."""
    for item in emu._reader.feed(data):
        if isinstance(item, proto.Frame):
            emu._safe(emu._handle, item)


@settings(max_examples=fuzz_examples(1.0))
@given(
    data=st.lists(st.binary(max_size=120), max_size=5),
    move=st.tuples(st.floats(-20, 20), st.floats(0, 2000)),
    bits=st.lists(st.integers(0, 10**6), min_size=1, max_size=3),
)
def test_fuzz_firmware_executes_no_noise_and_no_corrupted_move(data, move, bits):
    emu = RobotEmulator(time_scale=0.001)  # not started: frames are handed to it directly
    for chunk in data:
        _firmware_run(emu, chunk)
    raw = bytearray(proto.encode_frame("MOVE", 7, move[0], move[1]))
    for bit in {b % (8 * len(raw)) for b in bits}:
        raw[bit // 8] ^= 1 << (bit % 8)
    _firmware_run(emu, bytes(raw) + b"\n")
    assert emu.executed == 0 and not emu.motors_running
    assert math.isclose(emu.wire.inserted_mm, 0.0)
