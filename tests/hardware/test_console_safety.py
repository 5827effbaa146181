"""Issue 33 items 4, 5 and 9 against the console emulator on 127.0.0.1.

4: a forged line injected before a real MOVE made it look refused, and one flipped bit
wedged the link. 5: keyless connections locked the real client out. 9: the move cache never
evicted, and a STOP waited for the running MOVE.
"""

from __future__ import annotations

import socket
import threading
import time

import pytest

from kvd.hardware.console import ConsoleClient, ConsoleConfig
from kvd.hardware.console_emulator import ConsoleEmulator
from kvd.hardware.errors import ReplyMismatchError
from kvd.hardware.faults import InjectingProxy


def _config(emu: ConsoleEmulator, key_file, **kw) -> ConsoleConfig:
    fast = dict(reply_timeout_s=1.0, move_timeout_s=3.0, reconnect_attempts=3)
    fast.update(backoff_initial_s=0.01, backoff_max_s=0.05)
    return ConsoleConfig(**{"port": emu.port, "key_file": str(key_file), **fast, **kw})


def test_an_injected_line_cannot_make_an_executed_move_look_refused(console_key):
    with ConsoleEmulator(key_file=console_key, time_scale=0.01) as emu:
        # Lines of a connection: 1 HELLO, 2 STATUS (connect), 3 MOVE 1, 4 MOVE 2.
        proxy = InjectingProxy(emu.port, inject_before=4)
        client = ConsoleClient(_config(emu, console_key, port=proxy.port))
        client.connect()
        first = client.move(1.0, 0.0)
        second = client.move(1.0, 0.0)  # the forged STOP closes the link; resent, executed once
        assert proxy.injected == 1
        assert first.translation_mm == second.translation_mm == pytest.approx(1.0)
        assert emu.executions == 2 and emu.position_mm == pytest.approx(2.0)
        assert client.accumulated_translation_mm == pytest.approx(2.0)
        assert client.reconnects == 1
        client.disconnect()
        proxy.close()


class _FlipOnce:
    """Wraps a socket; flips one bit in the next line sent that contains ``marker``."""

    def __init__(self, sock: socket.socket, marker: bytes) -> None:
        self.sock, self.marker, self.done = sock, marker, False

    def sendall(self, data: bytes) -> None:
        if not self.done and self.marker in data:
            self.done = True
            i = data.index(self.marker) + 1
            data = data[:i] + bytes([data[i] ^ 0x04]) + data[i + 1 :]
        self.sock.sendall(data)

    def __getattr__(self, name: str):
        return getattr(self.sock, name)


def test_one_flipped_bit_does_not_wedge_the_link(console_key):
    with ConsoleEmulator(key_file=console_key, time_scale=0.01) as emu:
        client = ConsoleClient(_config(emu, console_key))
        client.connect()
        client.move(1.0, 0.0)
        client._sock = _FlipOnce(client._sock, b"MOVE 2 ")
        report = client.move(2.0, 0.0)  # refused by the console: closed, resent, executed
        assert report.translation_mm == pytest.approx(2.0)
        assert client.stop()  # later lines, STOP included, go through
        assert client.status().position_mm == pytest.approx(3.0)
        assert emu.executions == 2 and client.accumulated_translation_mm == pytest.approx(3.0)
        client.disconnect()


class _WrongAmountConsole(ConsoleEmulator):
    """Reports the other sign of what it executed (a reply that answers another command)."""

    def _run_move(self, t_mm, r_deg, reader, held):
        (kind, fields), closed = super()._run_move(t_mm, r_deg, reader, held)
        return (kind, (-fields[0], *fields[1:])), closed


def test_the_client_refuses_a_reply_whose_executed_amount_its_command_cannot_make(console_key):
    with _WrongAmountConsole(key_file=console_key, time_scale=0.01) as emu:
        client = ConsoleClient(_config(emu, console_key))
        client.connect()
        with pytest.raises(ReplyMismatchError, match="other sign"):
            client.move(3.0, 0.0)
        # Not booked from the reply: the guard follows the console's odometry.
        assert client.accumulated_translation_mm == pytest.approx(emu.position_mm)
        assert emu.position_mm == pytest.approx(3.0)
        client.disconnect()


def _keyless_get(port: int) -> None:
    with socket.create_connection(("127.0.0.1", port), timeout=2.0) as s:
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")


def test_keyless_peers_cannot_lock_out_the_real_client(console_key):
    """Default backoff (0.2 s doubling to 5 s): five keyless `GET /` lines, then the client."""
    with ConsoleEmulator(key_file=console_key, time_scale=0.01) as emu:
        for _ in range(5):
            _keyless_get(emu.port)
        deadline = time.monotonic() + 2.0
        while emu.denied_handshakes < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.denied_handshakes == 5 and emu.backoff_s > 1.0
        client = ConsoleClient(_config(emu, console_key, reconnect_attempts=1))
        client.connect()  # the challenge is never delayed
        assert client.move(1.0, 0.0).translation_mm == pytest.approx(1.0)
        client.disconnect()


def test_a_silent_connection_does_not_hold_the_console(console_key):
    with ConsoleEmulator(key_file=console_key, time_scale=0.01, handshake_timeout_s=5.0) as emu:
        silent = socket.create_connection(("127.0.0.1", emu.port))
        try:
            client = ConsoleClient(_config(emu, console_key, reconnect_attempts=1))
            client.connect()  # served while the silent peer still waits in its handshake
            client.move(1.0, 0.0)
            client.disconnect()
        finally:
            silent.close()
        assert emu.executions == 1


def test_a_silent_peer_is_timed_out_fast(console_key):
    with ConsoleEmulator(key_file=console_key, handshake_timeout_s=0.2) as emu:
        silent = socket.create_connection(("127.0.0.1", emu.port), timeout=2.0)
        try:
            assert silent.makefile("rb").readline().startswith(b"KVDC2 CHALLENGE")
            assert silent.recv(100) == b""  # closed after handshake_timeout_s
        finally:
            silent.close()
        assert emu.timed_out_handshakes == 1


def test_the_backoff_is_per_peer(console_key):
    with ConsoleEmulator(key_file=console_key) as emu:
        with socket.create_connection(
            ("127.0.0.1", emu.port), timeout=2.0, source_address=("127.0.0.2", 0)
        ) as s:
            s.sendall(b"GET /\n")
            s.makefile("rb").readline()
            deadline = time.monotonic() + 2.0
            while emu.denied_handshakes < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
        assert emu.backoff_for("127.0.0.2") > 0
        assert emu.backoff_for("127.0.0.1") == 0.0


def test_the_move_cache_evicts_old_moves(console_key):
    with ConsoleEmulator(key_file=console_key, time_scale=0.001, move_cache_size=8) as emu:
        client = ConsoleClient(_config(emu, console_key))
        client.connect()
        for k in range(20):
            client.move(0.5 if k % 2 == 0 else -0.5, 0.0)
        assert len(emu._cache) == 8
        emu.drop_after_execute_next = 1  # the newest move's resend still comes from the cache
        client.move(0.5, 0.0)
        assert emu.executions == 21 and client.reconnects == 1
        client.disconnect()


def test_a_stop_ends_the_running_move_at_once(console_key):
    """A 20 mm MOVE at motor speed (about 1.5 s): STOP from another thread ends it part-way."""
    with ConsoleEmulator(key_file=console_key, time_scale=1.0) as emu:
        client = ConsoleClient(_config(emu, console_key, move_timeout_s=10.0))
        client.connect()
        reports = []
        worker = threading.Thread(target=lambda: reports.append(client.move(20.0, 0.0)))
        worker.start()
        deadline = time.monotonic() + 2.0
        while not emu.moving and time.monotonic() < deadline:
            time.sleep(0.005)
        assert emu.moving
        time.sleep(0.1)
        assert client.stop()
        worker.join(timeout=10.0)
        (report,) = reports
        assert report.interrupted and 0.0 < report.translation_mm < 20.0
        assert emu.stopped_moves == 1
        assert emu.position_mm == pytest.approx(report.translation_mm, abs=1e-3)
        assert client.accumulated_translation_mm == pytest.approx(report.translation_mm, abs=1e-3)
        assert client.status().state == "idle"  # the STOP's own reply was read and skipped
        client.disconnect()
