"""KVDC2: key files, the handshake, and refusal of forged, replayed and reordered lines."""

from __future__ import annotations

import os
import socket

import pytest

from kvd.hardware import auth
from kvd.hardware.console import ConsoleClient, ConsoleConfig, encode_console_line
from kvd.hardware.console_emulator import ConsoleEmulator
from kvd.hardware.errors import AuthenticationError, KeyFileError, PortNotFoundError


def _config(emu: ConsoleEmulator, key_file, **kw) -> ConsoleConfig:
    fast = dict(reply_timeout_s=0.3, move_timeout_s=0.5, reconnect_attempts=2)
    return ConsoleConfig(port=emu.port, key_file=str(key_file), **{**fast, **kw})


class RawClient:
    """A client that does the KVDC2 handshake itself and then sends whatever a test wants."""

    def __init__(self, port: int, key: bytes) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.file = self.sock.makefile("rb")
        challenge = self.readline().split()
        server_nonce, client_nonce = challenge[2], auth.new_nonce()
        proof = auth.client_proof(key, server_nonce, client_nonce)
        self.send(f"KVDC2 AUTH {client_nonce} {proof}\n".encode())
        self.welcome = self.readline()
        session_key, session_id = auth.session_secrets(key, server_nonce, client_nonce)
        self.channel = auth.SecureChannel(session_key, session_id, "C")  # seals, and opens replies

    def send(self, line: bytes) -> None:
        self.sock.sendall(line)

    def readline(self) -> str:
        return self.file.readline().decode()

    def reply(self) -> tuple[str, ...]:
        """The console's next line, authenticated (it signs its refusals too)."""
        _, payload = self.channel.open(self.file.readline())
        return tuple(payload.split(" "))

    def close(self) -> None:
        self.file.close()
        self.sock.close()


@pytest.fixture
def key(console_key):
    return auth.load_key(console_key)


def test_key_file_is_256_random_bits_readable_by_its_owner_only(tmp_path):
    path = auth.generate_key_file(tmp_path / "k.key")
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    text = path.read_text().strip()
    assert len(text) == 64 and int(text, 16) >= 0
    assert auth.load_key(path) != auth.load_key(auth.generate_key_file(tmp_path / "k2.key"))
    with pytest.raises(FileExistsError):
        auth.generate_key_file(path)


def test_a_world_readable_key_is_refused_with_chmod_600(console_key, console_emulator):
    os.chmod(console_key, 0o644)
    with pytest.raises(KeyFileError, match=f"chmod 600 {console_key}"):
        auth.load_key(console_key)
    client = ConsoleClient(_config(console_emulator, console_key))
    with pytest.raises(KeyFileError, match="chmod 600"):
        client.connect()
    with pytest.raises(KeyFileError, match="chmod 600"):
        ConsoleEmulator(key_file=console_key)
    assert console_emulator.received == []
    os.chmod(console_key, 0o600)
    (console_key.parent / "bad.key").write_text("not a key\n")
    os.chmod(console_key.parent / "bad.key", 0o600)
    with pytest.raises(KeyFileError, match="64 hex digits.*kvd bench keygen"):
        auth.load_key(console_key.parent / "bad.key")


def test_handshake_succeeds_with_the_right_key(console, console_emulator):
    assert console.console_name == console_emulator.name
    report = console.move(4.0, 10.0)
    assert report.translation_mm == pytest.approx(4.0)
    assert console_emulator.executions == 1 and console_emulator.refused == []


def test_handshake_fails_with_a_wrong_key(tmp_path, console_emulator):
    wrong = auth.generate_key_file(tmp_path / "other.key")
    client = ConsoleClient(_config(console_emulator, wrong))
    with pytest.raises(AuthenticationError, match="refused the key"):
        client.connect()
    assert not client.is_connected
    assert console_emulator.denied_handshakes == 1  # refused once: no retry with a wrong key
    assert console_emulator.executions == 0
    assert console_emulator.backoff_s > 0  # the next connection waits


def test_the_client_refuses_a_console_that_does_not_hold_the_key(tmp_path, console_key):
    other = auth.load_key(auth.generate_key_file(tmp_path / "other.key"))
    with ConsoleEmulator(key=other) as impostor:
        with pytest.raises(AuthenticationError):
            ConsoleClient(_config(impostor, console_key)).connect()


def _closed_without_reply(raw: RawClient) -> bool:
    """The console closed the connection and sent nothing after the refused line."""
    return raw.file.readline() == b""


def test_forged_replayed_and_reordered_lines_are_refused_and_nothing_moves(console_emulator, key):
    # Forged: the MAC made with another key. Refused, not executed, connection closed with no
    # reply (a signed refusal naming the claimed seq could answer the real client's request).
    raw = RawClient(console_emulator.port, key)
    assert raw.welcome.startswith("KVDC2 WELCOME")
    raw.send(raw.channel.seal("HELLO attacker"))
    assert raw.reply()[0] == "OK"
    other = auth.SecureChannel(os.urandom(32), raw.channel.session_id, "C")
    other.sent_seq = raw.channel.sent_seq
    raw.send(other.seal("MOVE 1 10.000 0.000"))
    assert _closed_without_reply(raw) and console_emulator.executions == 0
    raw.close()

    # A real MOVE runs once; its replay is refused.
    raw = RawClient(console_emulator.port, key)
    move = raw.channel.seal("MOVE 1 3.000 0.000")
    raw.send(move)
    assert raw.reply()[0] == "OK" and console_emulator.executions == 1
    raw.send(move)
    assert _closed_without_reply(raw) and console_emulator.executions == 1
    raw.close()

    # Reordered: seq 2 arrives before seq 1: refused, closed; nothing of it ran.
    raw = RawClient(console_emulator.port, key)
    first, second = raw.channel.seal("STATUS"), raw.channel.seal("MOVE 2 3.000 0.000")
    raw.send(second + first)
    assert _closed_without_reply(raw) and console_emulator.executions == 1
    raw.close()
    assert [r for r, _ in console_emulator.refused] == ["forged", "replayed", "out-of-order"]
    assert console_emulator.closed_for_failures == 3
    assert console_emulator.wire.inserted_mm == pytest.approx(3.0)


def test_an_unauthenticated_or_garbled_line_is_refused(console_emulator, key):
    raw = RawClient(console_emulator.port, key)
    raw.send(encode_console_line("MOVE", 1, 10.0, 0.0))  # KVDC1 at a KVDC2 console
    assert _closed_without_reply(raw)
    raw.close()
    raw = RawClient(console_emulator.port, key)
    line = raw.channel.seal("MOVE 1 5.000 0.000")
    raw.send(line.replace(b"5.000", b"9.000"))  # payload changed in transit
    assert _closed_without_reply(raw)
    raw.close()
    assert console_emulator.executions == 0
    assert [r for r, _ in console_emulator.refused] == ["malformed", "forged"]


class ForgingConsole(ConsoleEmulator):
    """A console whose replies are tampered with on the way (a MAC digit changed)."""

    forge = False
    forge_next = 0

    def _send(self, conn, data):  # type: ignore[override]
        if (self.forge or self.forge_next) and data.startswith(b"KVDC2 ") and b" OK " in data:
            self.forge_next = max(0, self.forge_next - 1)
            data = data[:-10] + (b"0" if data[-10:-9] != b"0" else b"1") + data[-9:]
        return super()._send(conn, data)


def test_a_forged_move_reply_is_refused_and_the_move_is_not_doubled(console_key):
    with ForgingConsole(key_file=console_key, time_scale=0.01) as emu:
        client = ConsoleClient(_config(emu, console_key))
        client.connect()
        emu.forge_next = 1
        report = client.move(5.0, 0.0)  # reply refused; new session; answered from the cache
        assert report.translation_mm == pytest.approx(5.0)
        assert (client.auth_failures, client.reconnects, emu.executions) == (1, 1, 1)
        assert emu.wire.inserted_mm == pytest.approx(5.0)
        client.disconnect()


def test_the_client_refuses_forged_replies_and_closes_after_repeated_ones(console_key):
    with ForgingConsole(key_file=console_key, time_scale=0.01) as emu:
        client = ConsoleClient(_config(emu, console_key, max_auth_failures=2))
        client.connect()
        emu.forge = True
        # A refused reply drops the session: the client reconnects and asks again, and gives
        # up for good at the second refusal.
        with pytest.raises(AuthenticationError, match="2 console lines failed.*link closed"):
            client.status()
        assert client.reconnects == 1 and client.auth_failures == 2
        assert not client.is_connected


def test_kvdc1_only_behind_the_explicit_option_with_a_warning_on_every_connect(capsys):
    with ConsoleEmulator(insecure_kvdc1=True, time_scale=0.01) as emu:
        config = ConsoleConfig(port=emu.port, insecure_kvdc1=True, reply_timeout_s=0.3)
        client = ConsoleClient(config)
        client.connect()
        emu.drop_connection_next = 1
        client.move(1.0, 0.0)  # reconnects once
        assert client.reconnects == 1 and emu.executions == 1
        client.disconnect()
    err = capsys.readouterr().err
    assert err.count("speaks KVDC1: no authentication") == 2
    with pytest.raises(ValueError, match="needs the bench key"):
        ConsoleEmulator()


def test_a_kvdc2_client_does_not_fall_back_to_a_kvdc1_console(console_key):
    with ConsoleEmulator(insecure_kvdc1=True) as emu:
        client = ConsoleClient(_config(emu, console_key, reply_timeout_s=0.1))
        with pytest.raises(PortNotFoundError, match="insecure_kvdc1"):
            client.connect()
        assert emu.executions == 0
