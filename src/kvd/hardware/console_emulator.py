"""A master-slave console emulator on TCP: KVDC2 (authenticated) or, explicitly, KVDC1."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from kvd.hardware import auth
from kvd.hardware import protocol as proto
from kvd.hardware.base import logger
from kvd.hardware.console import (
    CONSOLE_PROTOCOL,
    KVDC1_WARNING,
    MAX_LINE_BYTES,
    encode_console_line,
    encode_payload,
    parse_console_line,
)
from kvd.hardware.errors import AuthenticationError, ChecksumError
from kvd.hardware.faults import FaultInjection
from kvd.hardware.wire_models import KinematicWire, WireModel
from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms

LOOPBACK = ("127.0.0.1", "::1", "localhost")
_REFUSAL_CODES = {
    "forged": proto.CODE_UNAUTHENTICATED,
    "malformed": proto.CODE_UNAUTHENTICATED,
    "replayed": proto.CODE_REPLAYED,
    "out-of-order": proto.CODE_REPLAYED,
}


class ConsoleEmulator(FaultInjection):
    """A master-slave console speaking KVDC2 (or KVDC1 when asked), one client at a time.

    KVDC2: every connection starts with the challenge-response handshake of
    :mod:`kvd.hardware.auth`; a client with the wrong key gets ``DENIED``. After it every line
    must carry the session's MAC and the next sequence number; a forged, replayed, reordered
    or malformed line is refused with an ``ERR`` (code 20 or 21), logged in :attr:`refused`,
    and never executed. ``max_failures`` refusals close the connection, and each failed
    handshake or closed connection doubles a delay (``backoff_initial_s`` up to
    ``backoff_max_s``) before the next connection's challenge.

    MOVE is executed synchronously (rotation, then translation) for the motor times of
    :mod:`kvd.robot` scaled by ``time_scale``, within the console's own limits (defence in
    depth). Replies to a move already executed (same HELLO token and move id; the seq in
    KVDC1) come from a cache, so a client's resend after a reconnect does not move twice.

    Args:
        wire: What the console moves (default :class:`KinematicWire`).
        motor: Motor parameters for the reported motor times.
        key: The bench key (KVDC2); or give ``key_file``.
        key_file: File holding the key (checked like the client's: mode 0600).
        insecure_kvdc1: Speak the unauthenticated KVDC1 (a warning is logged per connect).
        time_scale: Wall time per motor time.
        host: Address to bind (127.0.0.1 unless told otherwise).
        port: Port to bind, 0 for an ephemeral one.
        name: Console name returned by HELLO.
        limits: The console's own per-step limits and movement range.
        max_failures: Refused lines before the connection is closed.
        backoff_initial_s: First delay after a failed handshake or a closed connection.
        backoff_max_s: Cap of that delay.
    """

    def __init__(
        self,
        wire: WireModel | None = None,
        motor: MotorConfig | None = None,
        *,
        key: bytes | None = None,
        key_file: str | Path | None = None,
        insecure_kvdc1: bool = False,
        time_scale: float = 1.0,
        host: str = "127.0.0.1",
        port: int = 0,
        name: str = "kvd-console-emulator",
        limits: ActionLimits | None = None,
        max_failures: int = 3,
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
    ) -> None:
        super().__init__()
        if key_file is not None:
            key = auth.load_key(key_file)
        if not insecure_kvdc1 and (key is None or len(key) != auth.KEY_BYTES):
            raise ValueError(
                "ConsoleEmulator speaks KVDC2 and needs the bench key (key= or key_file=, "
                f"`{auth.KEYGEN_HINT}`), or insecure_kvdc1=True"
            )
        if not 1 <= max_failures <= 100:
            raise ValueError(
                f"ConsoleEmulator.max_failures must be in [1, 100], got {max_failures}"
            )
        if not (0 <= backoff_initial_s <= backoff_max_s and math.isfinite(backoff_max_s)):
            raise ValueError("ConsoleEmulator: need 0 <= backoff_initial_s <= backoff_max_s")
        self.key = None if insecure_kvdc1 else key
        self.protocol = CONSOLE_PROTOCOL if insecure_kvdc1 else auth.PROTOCOL
        self.wire = wire or KinematicWire()
        self.motor = motor or MotorConfig()
        self.limits = limits or ActionLimits()
        self.time_scale = time_scale
        self.host, self.port, self.name = host, port, name
        self.max_failures = max_failures
        self.backoff_initial_s, self.backoff_max_s = backoff_initial_s, backoff_max_s
        self.drop_connection_next = 0  # close the connection on the next N commands, unexecuted
        self.drop_after_execute_next = 0  # execute the next N MOVEs, then close without replying
        self.received: list[str] = []
        self.refused: list[tuple[str, str]] = []  # (reason, line) of every refused line
        self.denied_handshakes = 0
        self.closed_for_failures = 0
        self.executions = 0
        self.handshake_timeout_s = 5.0
        self.state, self.fault_code = "idle", 0
        self.position_mm = self.rotation_deg = 0.0
        self._cache: dict[tuple[str, str], tuple[str, tuple[object, ...]]] = {}
        self._bad_in_a_row = 0  # failed handshakes / closed connections since the last good one
        self._server: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> tuple[str, int]:
        """Bind, listen, start the server thread; returns (host, port)."""
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        server = socket.socket(family, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((self.host, self.port))
        server.listen(1)
        server.settimeout(0.05)
        self._server = server
        self.port = server.getsockname()[1]
        if self.host not in LOOPBACK:
            logger.warning(
                "console emulator listens on %s:%d, reachable from other machines (%s)",
                self.host,
                self.port,
                self.protocol,
            )
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._serve, name="kvd-console-emulator", daemon=True
        )
        self._thread.start()
        return self.host, self.port

    def close(self) -> None:
        """Stop the server thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._server is not None:
            self._server.close()
            self._server = None

    def __enter__(self) -> ConsoleEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def inject_fault(self, code: int = proto.CODE_MOTOR_FAULT) -> None:
        """Latch a fault: MOVE is answered with ERR until CLEAR."""
        self.state, self.fault_code = "fault", code

    @property
    def backoff_s(self) -> float:
        """The delay the next connection waits for its challenge."""
        if self._bad_in_a_row == 0:
            return 0.0
        return min(self.backoff_max_s, self.backoff_initial_s * 2.0 ** (self._bad_in_a_row - 1))

    # -- server ------------------------------------------------------------------------------
    def _serve(self) -> None:
        assert self._server is not None
        while not self._stop.is_set():
            try:
                conn, peer = self._server.accept()
            except (TimeoutError, OSError):
                continue
            with conn:
                conn.settimeout(0.05)
                buffer = bytearray()
                if self.key is None:
                    logger.warning(KVDC1_WARNING.format(where=f"from {peer[0]}"))
                    self._session(conn, None, buffer)
                else:
                    channel = self._handshake(conn, buffer)
                    if channel is not None:
                        self._session(conn, channel, buffer)

    def _lines(
        self, conn: socket.socket, buffer: bytearray, limit: int, timeout_s: float | None = None
    ) -> Iterator[bytes]:
        """Yield received lines (an over-long one as is, to be refused); ends on close, stop,
        or after ``timeout_s`` without a line."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._stop.is_set():
            if deadline is not None and time.monotonic() > deadline:
                return
            while (end := buffer.find(b"\n")) >= 0:
                line = bytes(buffer[: end + 1])
                del buffer[: end + 1]
                yield line
            if len(buffer) > limit:
                line = bytes(buffer)
                buffer.clear()
                yield line
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buffer.extend(data)

    def _wait(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.005)

    def _handshake(self, conn: socket.socket, buffer: bytearray) -> auth.SecureChannel | None:
        assert self.key is not None
        self._wait(self.backoff_s)
        server_nonce = auth.new_nonce()
        if not self._send(conn, f"{auth.PROTOCOL} CHALLENGE {server_nonce}\n".encode("ascii")):
            return None
        line = next(
            iter(self._lines(conn, buffer, auth.MAX_LINE_BYTES, self.handshake_timeout_s)), b""
        )
        if not line:
            return None  # silent or gone: the next client may connect
        parts = line.decode("ascii", "replace").split()
        ok = (
            len(parts) == 4
            and parts[:2] == [auth.PROTOCOL, "AUTH"]
            and auth.is_hex(parts[2], 2 * auth.NONCE_BYTES)
            and auth.is_hex(parts[3], auth.MAC_HEX_DIGITS)
            and auth.proofs_match(parts[3], auth.client_proof(self.key, server_nonce, parts[2]))
        )
        if not ok:
            self.denied_handshakes += 1
            self._bad_in_a_row += 1
            self.refused.append(("handshake", line.decode("ascii", "replace").strip()))
            logger.warning(
                "console emulator: handshake failed (wrong key or not KVDC2); next connection "
                "waits %.2f s",
                self.backoff_s,
            )
            try:
                conn.sendall(f"{auth.PROTOCOL} DENIED authentication_failed\n".encode("ascii"))
            except OSError:
                pass
            return None
        client_nonce = parts[2]
        session_key, session_id = auth.session_secrets(self.key, server_nonce, client_nonce)
        proof = auth.server_proof(self.key, server_nonce, client_nonce, session_id)
        try:
            conn.sendall(f"{auth.PROTOCOL} WELCOME {session_id} {proof}\n".encode("ascii"))
        except OSError:
            return None
        self._bad_in_a_row = 0
        return auth.SecureChannel(session_key, session_id, "S")

    def _session(
        self, conn: socket.socket, channel: auth.SecureChannel | None, buffer: bytearray
    ) -> None:
        token = ""
        failures = 0
        limit = MAX_LINE_BYTES if channel is None else auth.MAX_LINE_BYTES
        for line in self._lines(conn, buffer, limit):
            self.received.append(line.decode("ascii", "replace").strip())
            if self.drop_connection_next > 0:
                self.drop_connection_next -= 1
                return
            try:
                command, seq, fields = self._open(line, channel)
            except AuthenticationError as exc:
                failures += 1
                self.refused.append((exc.reason, line.decode("ascii", "replace").strip()))
                logger.warning("console emulator refused a line (%s): %s", exc.reason, exc)
                assert channel is not None
                code = _REFUSAL_CODES.get(exc.reason, proto.CODE_UNAUTHENTICATED)
                refusal = encode_payload("ERR", _claimed_seq(line), code, exc.reason)
                if not self._send(conn, channel.seal(refusal)):
                    return
                if failures >= self.max_failures:
                    self.closed_for_failures += 1
                    self._bad_in_a_row += 1
                    logger.warning(
                        "console emulator: %d refused lines, connection closed", failures
                    )
                    return
                continue
            except ChecksumError:
                continue  # KVDC1: not a line of the protocol
            if command == "HELLO":
                token = fields[0] if fields else ""
            answer = self._answer(token, command, seq, fields, channel is not None)
            if answer is None:
                return  # injected: executed, connection dropped before the reply
            kind, rfields = answer
            if self.mute or (self.drop_next > 0):
                self.drop_next = max(0, self.drop_next - 1)
                continue
            if self.reply_delay_s > 0:
                time.sleep(self.reply_delay_s)
            reply = (
                encode_console_line(kind, seq, *rfields)
                if channel is None
                else channel.seal(encode_payload(kind, seq, *rfields))
            )
            if not self._send(conn, reply):
                return

    @staticmethod
    def _send(conn: socket.socket, data: bytes) -> bool:
        try:
            conn.sendall(data)
            return True
        except OSError:
            return False

    @staticmethod
    def _open(line: bytes, channel: auth.SecureChannel | None) -> tuple[str, int, tuple[str, ...]]:
        if channel is None:
            return parse_console_line(line)
        seq, payload = channel.open(line)
        parts = payload.split(" ")
        return parts[0], seq, tuple(parts[1:])

    def _answer(
        self, token: str, command: str, seq: int, fields: tuple[str, ...], secure: bool
    ) -> tuple[str, tuple[object, ...]] | None:
        move_id = str(seq)
        if secure and command == "MOVE":
            move_id, fields = (fields[0] if fields else ""), fields[1:]
        key = (token, move_id)
        if command == "MOVE" and key in self._cache:
            return self._cache[key]
        if command == "HELLO":
            return "OK", (self.name,)
        if command == "STOP":
            return "OK", ()
        if command == "STATUS":
            return "OK", (self.state, self.position_mm, self.rotation_deg, self.fault_code)
        if command == "CLEAR":
            self.state, self.fault_code = "idle", 0
            return "OK", ()
        if command != "MOVE":
            return "ERR", (proto.CODE_UNKNOWN_COMMAND, f"unknown_{command}")
        if self.state == "fault":
            return "ERR", (proto.CODE_FAULT_STATE, "fault_latched")
        try:
            t_mm, r_deg = float(fields[0]), float(fields[1])
        except (IndexError, ValueError):
            return "ERR", (proto.CODE_BAD_ARGUMENT, "bad_fields")
        lim = self.limits
        if not (math.isfinite(t_mm) and math.isfinite(r_deg)):
            return "ERR", (proto.CODE_BAD_ARGUMENT, "not_finite")
        if abs(t_mm) > lim.max_translation_mm * (1 + 1e-9) or abs(r_deg) > lim.max_rotation_deg * (
            1 + 1e-9
        ):
            return "ERR", (proto.CODE_LIMIT, "step_limit")
        if not lim.in_range(self.position_mm + t_mm):
            return "ERR", (proto.CODE_LIMIT, "movement_range")
        t_p, t_r = translation_time_ms(t_mm, self.motor), rotation_time_ms(r_deg, self.motor)
        end = time.monotonic() + (t_p + t_r) / 1000.0 * self.time_scale
        while time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.002)
        r_exec = self.wire.rotate(r_deg)
        t_exec = self.wire.translate(t_mm)
        self.executions += 1
        self.position_mm += t_exec
        self.rotation_deg += r_exec
        reply: tuple[str, tuple[object, ...]] = (
            "OK",
            (float(t_exec), float(r_exec), float(t_p), float(t_r)),
        )
        self._cache[key] = reply
        if self.drop_after_execute_next > 0:
            self.drop_after_execute_next -= 1
            return None
        return reply


def _claimed_seq(line: bytes) -> int:
    """The seq a refused line claims (so its sender can match the refusal), or 0."""
    try:
        return auth.parse_sealed_line(line)[0]
    except AuthenticationError:
        return 0
