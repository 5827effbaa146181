"""Fuzzing the console link: KVDC1 lines, KVDC2 sealed lines (forged MACs, replays, reorders),
and the console emulator behind them. Nothing unauthenticated is ever executed."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kvd.hardware import auth
from kvd.hardware.console import parse_console_line, parse_payload
from kvd.hardware.console_emulator import ConsoleEmulator
from kvd.hardware.errors import AuthenticationError, ChecksumError
from tests.hardware.test_console_auth import RawClient
from tests.helpers import fuzz_examples

KEY = bytes(range(32))
payloads = st.text(st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=40)


def _channels() -> tuple[auth.SecureChannel, auth.SecureChannel]:
    session_key, session_id = auth.session_secrets(KEY, "a" * 32, "b" * 32)
    return auth.SecureChannel(session_key, session_id, "C"), auth.SecureChannel(
        session_key, session_id, "S"
    )


@settings(max_examples=fuzz_examples(3.0))
@given(line=st.binary(max_size=300))
def test_fuzz_kvdc1_parser_takes_any_bytes(line):
    try:
        command, seq, fields = parse_console_line(line)
    except ChecksumError as exc:
        assert str(exc)
    else:
        assert isinstance(seq, int) and seq >= 0


@settings(max_examples=fuzz_examples(3.0))
@given(line=st.binary(max_size=600))
def test_fuzz_random_lines_never_authenticate(line):
    _, console = _channels()
    with pytest.raises(AuthenticationError):
        console.open(line)
    with pytest.raises(AuthenticationError):
        console.open(b"KVDC2 1 MOVE 1 20.000 0.000 " + line[:64].hex().encode()[:64] + b"\n")
    assert console.received_seq == 0


@settings(max_examples=fuzz_examples(1.5))
@given(payload=payloads, data=st.data())
def test_fuzz_any_change_to_a_sealed_line_is_refused(payload, data):
    client, console = _channels()
    line = client.seal(payload)
    i = data.draw(st.integers(0, len(line) - 2))  # not the newline
    new = data.draw(st.integers(0, 255).filter(lambda b: b != line[i]))
    forged = line[:i] + bytes([new]) + line[i + 1 :]
    with pytest.raises(AuthenticationError) as info:
        console.open(forged)
    assert info.value.reason in ("forged", "malformed", "out-of-order", "replayed")
    assert console.open(line) == (1, payload)  # the real line still goes through


@settings(max_examples=fuzz_examples(1.5))
@given(payloads=st.lists(payloads, min_size=1, max_size=6), data=st.data())
def test_fuzz_replayed_and_reordered_lines_are_accepted_once_in_order(payloads, data):
    client, console = _channels()
    lines = [client.seal(p) for p in payloads]
    delivery = data.draw(st.lists(st.sampled_from(lines), max_size=20))
    accepted = []
    for line in delivery:
        try:
            accepted.append(console.open(line))
        except AuthenticationError as exc:
            assert exc.reason in ("replayed", "out-of-order")
    # Exactly the in-order prefix of what was sent, each line once.
    assert accepted == [(k + 1, p) for k, p in enumerate(payloads[: len(accepted)])]


@settings(max_examples=fuzz_examples(3.0))
@given(payload=st.text(max_size=80))
def test_fuzz_reply_payloads_parse_or_fail_cleanly(payload):
    try:
        kind, seq, fields = parse_payload(payload)
    except ChecksumError as exc:
        assert str(exc)
    else:
        assert isinstance(seq, int)


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    key_file = auth.generate_key_file(tmp_path_factory.mktemp("key") / "bench.key")
    emu = ConsoleEmulator(key_file=key_file, time_scale=0.001, backoff_initial_s=0.0)
    with emu:
        yield emu, auth.load_key(key_file)


@settings(max_examples=fuzz_examples(0.3))
@given(
    lines=st.lists(st.binary(max_size=200).map(lambda b: b.replace(b"\n", b"")), max_size=4),
    move=st.tuples(st.floats(-20, 20), st.floats(-90, 90)),
)
def test_fuzz_the_console_executes_no_forged_line(console, lines, move):
    emu, key = console
    before = emu.executions
    for line in [*lines, None]:
        raw = RawClient(emu.port, key)  # each refused line closes its connection
        try:
            if line is None:
                forged = auth.SecureChannel(os.urandom(32), raw.channel.session_id, "C")
                line = forged.seal(f"MOVE 1 {move[0]:.3f} {move[1]:.3f}")[:-1]
            raw.send(line + b"\n")
            assert raw.file.readline() == b""  # closed, and no reply that names a seq
        finally:
            raw.close()
    assert emu.executions == before
