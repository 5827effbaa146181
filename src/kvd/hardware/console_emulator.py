"""A master-slave console emulator on TCP: KVDC2 (authenticated) or, explicitly, KVDC1."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import OrderedDict, deque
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
_Command = tuple[str, int, tuple[str, ...]]


class _Closed(Exception):
    """The session ends: the peer left, the emulator stops, or a line failed authentication."""


class _LineReader:
    """Complete lines of one connection, polled with a timeout (an over-long line as is)."""

    def __init__(
        self,
        conn: socket.socket,
        buffer: bytearray,
        limit: int,
        stop: threading.Event,
        channel: auth.SecureChannel | None = None,
    ) -> None:
        self.conn, self.buffer, self.limit, self.stop = conn, buffer, limit, stop
        self.channel = channel  # the session's (KVDC2), None before it or in KVDC1

    def poll(self, timeout_s: float) -> bytes | None:
        """The next line, or None when none came within ``timeout_s``.

        Raises:
            _Closed: The peer closed the connection, or the emulator is stopping.
        """
        deadline = time.monotonic() + timeout_s
        while not self.stop.is_set():
            end = self.buffer.find(b"\n")
            if end >= 0:
                line = bytes(self.buffer[: end + 1])
                del self.buffer[: end + 1]
                return line
            if len(self.buffer) > self.limit:
                line = bytes(self.buffer)
                self.buffer.clear()
                return line
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.conn.settimeout(min(0.05, max(remaining, 1e-4)))
            try:
                data = self.conn.recv(4096)
            except TimeoutError:
                continue
            except OSError as exc:
                raise _Closed("connection error") from exc
            if not data:
                raise _Closed("closed by the peer")
            self.buffer.extend(data)
        raise _Closed("emulator stopping")


class ConsoleEmulator(FaultInjection):
    """A master-slave console speaking KVDC2 (or KVDC1 when asked), one session at a time.

    KVDC2: every connection gets the challenge of :mod:`kvd.hardware.auth` at once, in its
    own thread, so a silent or slow peer never holds up another; a peer that sends no AUTH
    line within ``handshake_timeout_s`` is closed. A client with the wrong key gets ``DENIED``
    after a delay that grows with that peer address's failed handshakes (``backoff_initial_s``
    doubled per failure up to ``backoff_max_s``; reset by its next good handshake); the delay
    holds only that connection, never the challenge of the next. At most
    ``max_pending_handshakes`` connections wait in their handshake; a new one beyond that
    closes the oldest. After the handshake every line must carry the session's MAC and the
    next sequence number; a forged, replayed, reordered or malformed line is logged in
    :attr:`refused`, never executed, and closes the connection **without a reply**: a signed
    refusal naming the seq the line claimed would let a forged line answer the real client's
    next request, and the client's next seq would be refused from then on (issue 33, item 4).
    The client reconnects and resends; the move cache keeps that from moving twice.

    MOVE runs rotation, then translation, for the motor times of :mod:`kvd.robot` scaled by
    ``time_scale``, within the console's own limits (defence in depth). Lines that arrive
    during a MOVE are read as it runs: a STOP ends it at once (the MOVE is answered with what
    was executed and code 12, then the STOP), other commands are answered after it. Replies to
    executed moves (same HELLO token and move id; the seq in KVDC1) are kept for the last
    ``move_cache_size`` moves, so a client's resend after a reconnect does not move twice.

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
        backoff_initial_s: Delay of the ``DENIED`` after a peer's first failed handshake.
        backoff_max_s: Cap of that delay.
        handshake_timeout_s: How long a connection may take to send its AUTH line (default
            1 s: a client answers a challenge in milliseconds).
        move_cache_size: Executed moves whose replies are kept (default 256).
        max_pending_handshakes: Connections that may wait in their handshake at once.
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
        backoff_initial_s: float = 0.2,
        backoff_max_s: float = 5.0,
        handshake_timeout_s: float = 1.0,
        move_cache_size: int = 256,
        max_pending_handshakes: int = 16,
    ) -> None:
        super().__init__()
        if key_file is not None:
            key = auth.load_key(key_file)
        if not insecure_kvdc1 and (key is None or len(key) != auth.KEY_BYTES):
            raise ValueError(
                "ConsoleEmulator speaks KVDC2 and needs the bench key (key= or key_file=, "
                f"`{auth.KEYGEN_HINT}`), or insecure_kvdc1=True"
            )
        if not (0 <= backoff_initial_s <= backoff_max_s and math.isfinite(backoff_max_s)):
            raise ValueError("ConsoleEmulator: need 0 <= backoff_initial_s <= backoff_max_s")
        if not (math.isfinite(handshake_timeout_s) and 0 < handshake_timeout_s <= 60):
            raise ValueError(
                f"ConsoleEmulator.handshake_timeout_s must be in (0, 60], got {handshake_timeout_s!r}"
            )
        if not 1 <= move_cache_size <= 1_000_000:
            raise ValueError(
                f"ConsoleEmulator.move_cache_size must be in [1, 1e6], got {move_cache_size}"
            )
        if not 1 <= max_pending_handshakes <= 1024:
            raise ValueError(
                "ConsoleEmulator.max_pending_handshakes must be in [1, 1024], "
                f"got {max_pending_handshakes}"
            )
        self.key = None if insecure_kvdc1 else key
        self.protocol = CONSOLE_PROTOCOL if insecure_kvdc1 else auth.PROTOCOL
        self.wire = wire or KinematicWire()
        self.motor = motor or MotorConfig()
        self.limits = limits or ActionLimits()
        self.time_scale = time_scale
        self.host, self.port, self.name = host, port, name
        self.backoff_initial_s, self.backoff_max_s = backoff_initial_s, backoff_max_s
        self.handshake_timeout_s = handshake_timeout_s
        self.move_cache_size = move_cache_size
        self.max_pending_handshakes = max_pending_handshakes
        self.drop_connection_next = 0  # close the connection on the next N commands, unexecuted
        self.drop_after_execute_next = 0  # execute the next N MOVEs, then close without replying
        self.received: list[str] = []
        self.refused: list[tuple[str, str]] = []  # (reason, line) of every refused line
        self.denied_handshakes = 0
        self.closed_for_failures = 0  # connections closed for a line that failed authentication
        self.timed_out_handshakes = 0  # connections closed for sending no AUTH in time
        self.evicted_handshakes = 0  # closed because max_pending_handshakes others came after
        self.executions = 0
        self.stopped_moves = 0  # MOVEs a STOP (or a lost link) ended before they were done
        self.moving = False  # a MOVE is running now
        self.state, self.fault_code = "idle", 0
        self.position_mm = self.rotation_deg = 0.0
        self._cache: OrderedDict[tuple[str, str], tuple[str, tuple[object, ...]]] = OrderedDict()
        self._peer_failures: dict[str, int] = {}  # failed handshakes since the peer's last good one
        self._lock = threading.Lock()  # the handshake bookkeeping above and _pending
        self._session_lock = threading.Lock()  # one session at a time
        self._pending: deque[socket.socket] = deque()  # connections in their handshake
        self._server: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._workers: list[threading.Thread] = []
        self._stop = threading.Event()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> tuple[str, int]:
        """Bind, listen, start the server thread; returns (host, port)."""
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        server = socket.socket(family, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((self.host, self.port))
        server.listen(16)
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
        """Stop the server and connection threads and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for worker in self._workers:
            worker.join(timeout=2.0)
        self._workers.clear()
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

    def backoff_for(self, peer: str) -> float:
        """The delay of the ``DENIED`` to the next failed handshake from address ``peer``."""
        failures = self._peer_failures.get(peer, 0)
        if failures == 0:
            return 0.0
        return min(self.backoff_max_s, self.backoff_initial_s * 2.0 ** (failures - 1))

    @property
    def backoff_s(self) -> float:
        """The longest of those delays over all peers (0 when no peer failed)."""
        with self._lock:
            return max((self.backoff_for(p) for p in self._peer_failures), default=0.0)

    # -- server ------------------------------------------------------------------------------
    def _serve(self) -> None:
        assert self._server is not None
        while not self._stop.is_set():
            try:
                conn, peer = self._server.accept()
            except (TimeoutError, OSError):
                continue
            self._workers = [w for w in self._workers if w.is_alive()]
            worker = threading.Thread(
                target=self._connection, args=(conn, peer[0]), name="kvd-console-conn", daemon=True
            )
            self._workers.append(worker)
            worker.start()

    def _connection(self, conn: socket.socket, peer: str) -> None:
        with conn:
            buffer = bytearray()
            if self.key is None:
                logger.warning(KVDC1_WARNING.format(where=f"from {peer}"))
                if self._acquire_session():
                    try:
                        self._session(conn, None, buffer)
                    finally:
                        self._session_lock.release()
                return
            self._enter_handshake(conn)
            try:
                channel = self._handshake(conn, buffer, peer)
            finally:
                with self._lock:
                    if conn in self._pending:
                        self._pending.remove(conn)
            if channel is not None and self._acquire_session():
                try:
                    self._session(conn, channel, buffer)
                finally:
                    self._session_lock.release()

    def _enter_handshake(self, conn: socket.socket) -> None:
        """Count ``conn`` among the waiting handshakes; close the oldest beyond the cap."""
        with self._lock:
            self._pending.append(conn)
            while len(self._pending) > self.max_pending_handshakes:
                oldest = self._pending.popleft()
                self.evicted_handshakes += 1
                try:
                    oldest.shutdown(socket.SHUT_RDWR)  # its thread sees the close and ends
                except OSError:
                    pass

    def _acquire_session(self) -> bool:
        while not self._session_lock.acquire(timeout=0.05):
            if self._stop.is_set():
                return False
        return True

    def _wait(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.005)

    def _handshake(
        self, conn: socket.socket, buffer: bytearray, peer: str
    ) -> auth.SecureChannel | None:
        assert self.key is not None
        server_nonce = auth.new_nonce()  # the challenge goes out at once, whoever failed before
        if not self._send(conn, f"{auth.PROTOCOL} CHALLENGE {server_nonce}\n".encode("ascii")):
            return None
        reader = _LineReader(conn, buffer, auth.MAX_LINE_BYTES, self._stop)
        try:
            line = reader.poll(self.handshake_timeout_s)
        except _Closed:
            return None  # gone: nothing to answer
        if line is None:
            with self._lock:
                self.timed_out_handshakes += 1
            return None  # silent: closed fast, it held up nobody
        parts = line.decode("ascii", "replace").split()
        ok = (
            len(parts) == 4
            and parts[:2] == [auth.PROTOCOL, "AUTH"]
            and auth.is_hex(parts[2], 2 * auth.NONCE_BYTES)
            and auth.is_hex(parts[3], auth.MAC_HEX_DIGITS)
            and auth.proofs_match(parts[3], auth.client_proof(self.key, server_nonce, parts[2]))
        )
        if not ok:
            with self._lock:
                self.denied_handshakes += 1
                delay = self.backoff_for(peer)
                self._peer_failures[peer] = self._peer_failures.get(peer, 0) + 1
                self.refused.append(("handshake", line.decode("ascii", "replace").strip()))
            logger.warning(
                "console emulator: handshake from %s failed (wrong key or not KVDC2); "
                "DENIED after %.2f s",
                peer,
                delay,
            )
            self._wait(delay)  # slows this peer's next try; holds only this connection
            self._send(conn, f"{auth.PROTOCOL} DENIED authentication_failed\n".encode("ascii"))
            return None
        client_nonce = parts[2]
        session_key, session_id = auth.session_secrets(self.key, server_nonce, client_nonce)
        proof = auth.server_proof(self.key, server_nonce, client_nonce, session_id)
        if not self._send(conn, f"{auth.PROTOCOL} WELCOME {session_id} {proof}\n".encode("ascii")):
            return None
        with self._lock:
            self._peer_failures.pop(peer, None)
        return auth.SecureChannel(session_key, session_id, "S")

    def _session(
        self, conn: socket.socket, channel: auth.SecureChannel | None, buffer: bytearray
    ) -> None:
        limit = MAX_LINE_BYTES if channel is None else auth.MAX_LINE_BYTES
        reader = _LineReader(conn, buffer, limit, self._stop, channel)
        held: deque[_Command] = deque()  # read during a MOVE, answered after it
        token = ""
        try:
            while True:
                if held:
                    command, seq, fields = held.popleft()
                else:
                    received = self._receive(reader, 0.05)
                    if received is None:
                        continue
                    command, seq, fields = received
                if command == "HELLO":
                    token = fields[0] if fields else ""
                answer = self._answer(
                    token, command, seq, fields, channel is not None, reader, held
                )
                if answer is None:
                    return  # injected: executed, connection dropped before the reply
                self._reply(conn, channel, seq, *answer)
        except _Closed:
            return

    def _receive(self, reader: _LineReader, timeout_s: float) -> _Command | None:
        """The next authentic command, or None when no line came in ``timeout_s``.

        Raises:
            _Closed: The connection ends (peer gone, stopping, a line that failed
                authentication, or an injected drop).
        """
        line = reader.poll(timeout_s)
        if line is None:
            return None
        self.received.append(line.decode("ascii", "replace").strip())
        if self.drop_connection_next > 0:
            self.drop_connection_next -= 1
            raise _Closed("injected drop")
        try:
            return self._open(line, reader.channel)
        except AuthenticationError as exc:
            self.refused.append((exc.reason, line.decode("ascii", "replace").strip()))
            self.closed_for_failures += 1
            logger.warning(
                "console emulator refused a line (%s), connection closed: %s", exc.reason, exc
            )
            raise _Closed(exc.reason) from exc
        except ChecksumError:
            return None  # KVDC1: not a line of the protocol

    def _reply(
        self,
        conn: socket.socket,
        channel: auth.SecureChannel | None,
        seq: int,
        kind: str,
        fields: tuple[object, ...],
    ) -> None:
        if self.mute or (self.drop_next > 0):
            self.drop_next = max(0, self.drop_next - 1)
            return
        if self.reply_delay_s > 0:
            time.sleep(self.reply_delay_s)
        line = (
            encode_console_line(kind, seq, *fields)
            if channel is None
            else channel.seal(encode_payload(kind, seq, *fields))
        )
        if not self._send(conn, line):
            raise _Closed("send failed")

    @staticmethod
    def _send(conn: socket.socket, data: bytes) -> bool:
        try:
            conn.sendall(data)
            return True
        except OSError:
            return False

    @staticmethod
    def _open(line: bytes, channel: auth.SecureChannel | None) -> _Command:
        if channel is None:
            return parse_console_line(line)
        seq, payload = channel.open(line)
        parts = payload.split(" ")
        return parts[0], seq, tuple(parts[1:])

    def _answer(
        self,
        token: str,
        command: str,
        seq: int,
        fields: tuple[str, ...],
        secure: bool,
        reader: _LineReader,
        held: deque[_Command],
    ) -> tuple[str, tuple[object, ...]] | None:
        move_id = str(seq)
        if secure and command == "MOVE":
            move_id, fields = (fields[0] if fields else ""), fields[1:]
        key = (token, move_id)
        if command == "MOVE" and key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        if command == "HELLO":
            return "OK", (self.name,)
        if command == "STOP":
            return "OK", ()
        if command == "STATUS":
            state = "moving" if self.moving else self.state
            return "OK", (state, self.position_mm, self.rotation_deg, self.fault_code)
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
        reply, closed = self._run_move(t_mm, r_deg, reader, held)
        self._cache[key] = reply
        while len(self._cache) > self.move_cache_size:
            self._cache.popitem(last=False)
        if closed is not None:
            raise closed  # the link went during the move: stopped; the reply waits in the cache
        if self.drop_after_execute_next > 0:
            self.drop_after_execute_next -= 1
            return None
        return reply

    def _run_move(
        self, t_mm: float, r_deg: float, reader: _LineReader, held: deque[_Command]
    ) -> tuple[tuple[str, tuple[object, ...]], _Closed | None]:
        """Rotate then translate for their motor times, reading lines meanwhile: a STOP (or a
        link that goes) ends the motion where it is. Returns the MOVE's reply and the
        :class:`_Closed` that ended the link during it, if one did."""
        t_p, t_r = translation_time_ms(t_mm, self.motor), rotation_time_ms(r_deg, self.motor)
        start = time.monotonic()
        end = start + (t_p + t_r) / 1000.0 * self.time_scale
        code, closed = proto.CODE_OK, None
        self.moving = True
        try:
            while (now := time.monotonic()) < end and code == proto.CODE_OK:
                try:
                    received = self._receive(reader, min(0.002, end - now))
                except _Closed as exc:
                    code, closed = proto.CODE_WATCHDOG, exc
                    break
                if received is None:
                    continue
                held.append(received)
                if received[0] == "STOP":
                    code = proto.CODE_STOPPED
            scale = self.time_scale
            elapsed_ms = (time.monotonic() - start) * 1000.0 / scale if scale > 0 else math.inf
        finally:
            self.moving = False
        r_frac = 1.0 if code == proto.CODE_OK or t_r <= 0 else min(1.0, elapsed_ms / t_r)
        t_frac = (
            1.0 if code == proto.CODE_OK or t_p <= 0 else min(1.0, max(0.0, elapsed_ms - t_r) / t_p)
        )
        r_exec = self.wire.rotate(r_deg * r_frac)
        t_exec = self.wire.translate(t_mm * t_frac)
        self.executions += 1
        self.stopped_moves += int(code != proto.CODE_OK)
        self.position_mm += t_exec
        self.rotation_deg += r_exec
        fields = (float(t_exec), float(r_exec), float(t_p * t_frac), float(r_frac * t_r), code)
        return ("OK", fields), closed
