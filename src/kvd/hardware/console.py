"""TCP client for a master-slave console (as the paper drove the ALLVAS robot): KVDC2, or KVDC1.

KVDC2 (the default) authenticates both ends with the bench's pre-shared key and every line
with an HMAC (:mod:`kvd.hardware.auth`); KVDC1 has no authentication and is only spoken when
``ConsoleConfig.insecure_kvdc1`` says so, with a warning on every connect.
"""

from __future__ import annotations

import math
import secrets
import socket
import sys
import threading
import time
from dataclasses import dataclass

from kvd.hardware import auth
from kvd.hardware import protocol as proto
from kvd.hardware.base import (
    CommandLog,
    DriverStatus,
    MotionDriver,
    check_executed,
    defer_sigint,
    logger,
)
from kvd.hardware.errors import (
    AuthenticationError,
    ChecksumError,
    HardwareError,
    KeyFileError,
    PortNotFoundError,
    ReplyMismatchError,
    ReplyTimeoutError,
    RobotFaultError,
)
from kvd.platform import MotionReport
from kvd.robot import ActionLimits

CONSOLE_PROTOCOL = "KVDC1"
MAX_LINE_BYTES = 256
KVDC1_WARNING = (
    "WARNING: console link {where} speaks KVDC1: no authentication, no integrity check; "
    "anyone who can reach the port can move the wire. Use KVDC2 (console.key_file)."
)


def _field_text(value: object) -> str:
    text = f"{value:.3f}" if isinstance(value, float) else str(value)
    return text.replace(" ", "_").replace("\n", "_").replace("\r", "_")


def encode_payload(command: str, *fields: object) -> str:
    """``<command> [<field> ...]``; floats with 3 decimals, no spaces inside fields."""
    text = " ".join([command, *(_field_text(f) for f in fields)])
    return text.encode("ascii", errors="replace").decode("ascii")


def encode_console_line(command: str, seq: int, *fields: object) -> bytes:
    """KVDC1: ``KVDC1 <command> <seq> [<field> ...]\\n``."""
    return f"{CONSOLE_PROTOCOL} {encode_payload(command, seq, *fields)}\n".encode("ascii")


def parse_console_line(line: bytes) -> tuple[str, int, tuple[str, ...]]:
    """KVDC1: split one line into (command, seq, fields).

    Raises:
        ChecksumError: Not a ``KVDC1`` line or malformed.
    """
    try:
        parts = line.decode("ascii").strip().split(" ")
    except UnicodeDecodeError as exc:
        raise ChecksumError(f"console line is not ASCII: {line!r}") from exc
    if len(parts) < 3 or parts[0] != CONSOLE_PROTOCOL:
        raise ChecksumError(f"not a {CONSOLE_PROTOCOL} line: {line!r}")
    return parts[1], _seq(parts[2], line), tuple(parts[3:])


def parse_payload(payload: str) -> tuple[str, int, tuple[str, ...]]:
    """KVDC2 replies: ``OK|ERR <request seq> [<field> ...]`` -> (kind, request seq, fields).

    Raises:
        ChecksumError: Malformed.
    """
    parts = payload.split(" ")
    if len(parts) < 2:
        raise ChecksumError(f"console reply needs '<OK|ERR> <seq>': {payload!r}")
    return parts[0], _seq(parts[1], payload), tuple(parts[2:])


def _seq(text: str, line: object) -> int:
    if not (text.isdigit() and text.isascii() and len(text) <= 12):
        raise ChecksumError(f"console line seq is not an integer: {line!r}")
    return int(text)


@dataclass(frozen=True)
class ConsoleConfig:
    """Where the console listens, how to authenticate, and how patiently to talk to it.

    Attributes:
        host: Console address.
        port: Console TCP port.
        key_file: The bench's KVDC2 key (``kvd bench keygen``; mode 0600); relative paths in a
            bench.yaml are relative to that file.
        insecure_kvdc1: Speak the unauthenticated KVDC1 instead (a console that cannot do
            KVDC2); every connect prints a warning.
        connect_timeout_s: Timeout of one connection attempt.
        reply_timeout_s: Longest wait for a reply to HELLO / STATUS / STOP, and for each
            handshake line.
        move_timeout_s: Longest wait for a MOVE to be executed and acknowledged.
        reconnect_attempts: Connection attempts before giving up (first one included).
        backoff_initial_s: Delay before the second attempt; doubled each time.
        backoff_max_s: Cap of the delay between attempts.
        max_auth_failures: Console lines failing authentication (each one drops the session;
            the client reconnects and resends) before the client closes the link for good
            and raises :class:`AuthenticationError`.
    """

    host: str = "127.0.0.1"
    port: int = 5555
    key_file: str | None = None
    insecure_kvdc1: bool = False
    connect_timeout_s: float = 2.0
    reply_timeout_s: float = 2.0
    move_timeout_s: float = 30.0
    reconnect_attempts: int = 5
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0
    max_auth_failures: int = 3

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("ConsoleConfig.host must be a non-empty host name or address")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"ConsoleConfig.port must be in [1, 65535], got {self.port}")
        if self.key_file is not None and not (isinstance(self.key_file, str) and self.key_file):
            raise ValueError(
                f"ConsoleConfig.key_file must be a file path or null, got {self.key_file!r}"
            )
        if not isinstance(self.insecure_kvdc1, bool):
            raise ValueError(
                f"ConsoleConfig.insecure_kvdc1 must be true or false, got {self.insecure_kvdc1!r}"
            )
        for name in ("connect_timeout_s", "reply_timeout_s", "move_timeout_s", "backoff_max_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 3600):
                raise ValueError(f"ConsoleConfig.{name} must be in (0, 3600], got {value!r}")
        if not (
            math.isfinite(self.backoff_initial_s)
            and 0 <= self.backoff_initial_s <= self.backoff_max_s
        ):
            raise ValueError(
                f"ConsoleConfig.backoff_initial_s must be in [0, backoff_max_s], got {self.backoff_initial_s!r}"
            )
        if not 1 <= self.reconnect_attempts <= 100:
            raise ValueError(
                f"ConsoleConfig.reconnect_attempts must be in [1, 100], got {self.reconnect_attempts}"
            )
        if not 1 <= self.max_auth_failures <= 100:
            raise ValueError(
                f"ConsoleConfig.max_auth_failures must be in [1, 100], got {self.max_auth_failures}"
            )

    @property
    def protocol(self) -> str:
        """``"KVDC2"``, or ``"KVDC1"`` with ``insecure_kvdc1``."""
        return CONSOLE_PROTOCOL if self.insecure_kvdc1 else auth.PROTOCOL


def backoff_delays_s(config: ConsoleConfig) -> list[float]:
    """Delays before attempts 2..N: initial, doubled each time, capped at ``backoff_max_s``."""
    return [
        min(config.backoff_max_s, config.backoff_initial_s * 2.0**k)
        for k in range(config.reconnect_attempts - 1)
    ]


class ConsoleClient(MotionDriver):
    """Sends translation/rotation commands to a master-slave console over TCP.

    A MOVE carries a move id (KVDC2; the seq in KVDC1) that stays the same when it is resent
    after a reconnect: the console answers a move it already executed from its cache, so a
    dropped connection never doubles a move. The executed amounts of every MOVE reply are
    checked against the command (:func:`~kvd.hardware.base.check_executed`). :meth:`stop` may
    be called from another thread while a move runs: it sends STOP at once, without waiting
    for the move's reply, and the console ends the move where it is.

    Args:
        config: Console address, key file and timeouts.
        limits: Per-step limits and movement range (the same checks as the serial robot).
        log: Where to log commands and replies.
    """

    device_name = "console"

    def __init__(
        self,
        config: ConsoleConfig,
        limits: ActionLimits | None = None,
        log: CommandLog | None = None,
    ) -> None:
        super().__init__(limits, log)
        self.config = config
        self.session = secrets.token_hex(4)
        self._send_lock = threading.Lock()  # seal + send of one line
        self._exchange_lock = threading.RLock()  # held by the thread waiting for a reply
        self._link_wanted = False  # connect() was called, disconnect() was not
        self._sock: socket.socket | None = None
        self._buffer = bytearray()
        self._seq = 0
        self._move_id = 0
        self._key: bytes | None = None
        self._channel: auth.SecureChannel | None = None
        self.console_name = ""
        self.reconnects = 0
        self.auth_failures = 0  # console lines refused since the client was made

    @property
    def secure(self) -> bool:
        """Whether this client speaks KVDC2."""
        return not self.config.insecure_kvdc1

    @property
    def _where(self) -> str:
        return f"{self.config.host}:{self.config.port}"

    # -- link --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect with exponential backoff, authenticate (KVDC2) and say HELLO.

        Raises:
            KeyFileError: KVDC2 without a usable key file (missing, group/other-readable).
            AuthenticationError: The console refused the key or failed to prove it holds it.
            PortNotFoundError: No connection after ``reconnect_attempts`` tries.
        """
        if self.secure:
            if self.config.key_file is None:
                raise KeyFileError(
                    "console.key_file is not set: KVDC2 needs the bench's key "
                    f"(`{auth.KEYGEN_HINT}`), or set console.insecure_kvdc1: true for a "
                    "console that speaks only the unauthenticated KVDC1"
                )
            self._key = auth.load_key(self.config.key_file)
        self._open_socket()
        self._link_wanted = True
        self._start_at_device_odometry()

    def _open_socket(self) -> None:
        self._close_socket()
        delays = [0.0, *backoff_delays_s(self.config)]
        last: Exception | None = None
        for attempt, delay in enumerate(delays):
            time.sleep(delay)
            try:
                sock = socket.create_connection(
                    (self.config.host, self.config.port), timeout=self.config.connect_timeout_s
                )
            except OSError as exc:
                last = exc
                self.log.record(
                    self.device_name, "event", f"connect attempt {attempt + 1} failed: {exc}"
                )
                continue
            sock.settimeout(0.05)
            self._sock = sock
            self._buffer.clear()
            try:
                if self.secure:
                    self._handshake()
                else:
                    print(KVDC1_WARNING.format(where=self._where), file=sys.stderr)
                    self.log.record(self.device_name, "event", "KVDC1: unauthenticated link")
                reply = self._exchange("HELLO", (self.session,), self.config.reply_timeout_s)
            except AuthenticationError:
                self._close_socket()
                raise  # a wrong key does not get better by retrying
            except (OSError, ReplyTimeoutError, ChecksumError) as exc:
                last = exc
                self._close_socket()
                continue
            self.console_name = reply[0] if reply else ""
            self.log.record(self.device_name, "event", f"connected to {self.console_name!r}")
            return
        raise PortNotFoundError(
            f"cannot reach the console at {self._where} after {len(delays)} attempts: {last}"
        )

    def _handshake(self) -> None:
        """KVDC2 challenge-response; sets the session's :class:`auth.SecureChannel`."""
        assert self._key is not None
        deadline = time.monotonic() + self.config.reply_timeout_s
        try:
            first = self._read_line(deadline, "handshake", 0)
        except ReplyTimeoutError as exc:
            raise ReplyTimeoutError(
                f"no {auth.PROTOCOL} CHALLENGE from the console within "
                f"{self.config.reply_timeout_s:g} s (a console that speaks only KVDC1 needs "
                "console.insecure_kvdc1: true)"
            ) from exc
        challenge = first.decode("ascii", "replace").split()
        if len(challenge) != 3 or challenge[:2] != [auth.PROTOCOL, "CHALLENGE"]:
            raise AuthenticationError(
                f"the console at {self._where} did not start a {auth.PROTOCOL} handshake "
                f"(got {' '.join(challenge)[:60]!r}); a KVDC1-only console needs "
                "console.insecure_kvdc1: true"
            )
        server_nonce = challenge[2]
        if not auth.is_hex(server_nonce, 2 * auth.NONCE_BYTES):
            raise AuthenticationError(f"malformed {auth.PROTOCOL} challenge: {challenge}")
        client_nonce = auth.new_nonce()
        proof = auth.client_proof(self._key, server_nonce, client_nonce)
        with defer_sigint():
            assert self._sock is not None
            self._sock.sendall(f"{auth.PROTOCOL} AUTH {client_nonce} {proof}\n".encode("ascii"))
        deadline = time.monotonic() + self.config.reply_timeout_s
        answer = self._read_line(deadline, "handshake", 0).decode("ascii", "replace").split()
        if answer[:2] == [auth.PROTOCOL, "DENIED"]:
            raise AuthenticationError(
                f"the console at {self._where} refused the key in {self.config.key_file}: "
                "it is not this bench's key"
            )
        session_key, session_id = auth.session_secrets(self._key, server_nonce, client_nonce)
        expected = auth.server_proof(self._key, server_nonce, client_nonce, session_id)
        if not (
            len(answer) == 4
            and answer[:2] == [auth.PROTOCOL, "WELCOME"]
            and auth.proofs_match(answer[2], session_id)
            and auth.proofs_match(answer[3], expected)
        ):
            raise AuthenticationError(
                f"the console at {self._where} did not prove it holds the key "
                f"(wrong key, or not the bench's console): {' '.join(answer)[:60]!r}"
            )
        self._channel = auth.SecureChannel(session_key, session_id, "C")
        self.log.record(self.device_name, "event", f"{auth.PROTOCOL} session {session_id}")

    def _close_socket(self) -> None:
        self._channel = None
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def disconnect(self) -> None:
        """Stop (best effort) and close the connection."""
        if self._sock is None:
            self._link_wanted = False
            return
        self.stop()
        self._link_wanted = False
        self._close_socket()
        self.log.record(self.device_name, "event", "close")

    @property
    def is_connected(self) -> bool:
        return self._sock is not None

    # -- commands ----------------------------------------------------------------------------
    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Ask the console to rotate then translate; it replies once both are done, or when a
        STOP ended the move (the report says ``interrupted`` and how much was done).

        Raises:
            SafetyLimitError: Refused before anything was sent.
            ReplyMismatchError: The reply reports amounts this command cannot have made: not
                booked; the console's odometry (STATUS) is booked instead.
            ReplyTimeoutError, RobotFaultError, AuthenticationError: After a STOP was sent.
        """
        self._require_link()
        self.guard.check(translation_mm, rotation_deg)
        try:
            fields = self._request(
                "MOVE", (float(translation_mm), float(rotation_deg)), self.config.move_timeout_s
            )
            if len(fields) < 4:
                raise ChecksumError(f"console MOVE reply needs 4 fields, got {fields}")
            t_mm, r_deg, t_p, t_r = (_float(f) for f in fields[:4])
            code = int(fields[4]) if len(fields) > 4 and fields[4].isdigit() else proto.CODE_OK
            check_executed("console MOVE translation", translation_mm, t_mm)
            check_executed("console MOVE rotation", rotation_deg, r_deg)
        except ReplyMismatchError:
            self.stop()
            self._book_from_odometry()
            raise
        except BaseException:
            self.stop()
            raise
        self.guard.commit(t_mm, r_deg)
        stopped = code != proto.CODE_OK
        return MotionReport(
            commanded_translation_mm=translation_mm,
            commanded_rotation_deg=rotation_deg,
            translation_mm=t_mm,
            rotation_deg=r_deg,
            push_time_ms=t_p,
            rotate_time_ms=t_r,
            stalled=stopped,
            message=f"console stopped the move (code {code})" if stopped else "",
            interrupted=code == proto.CODE_STOPPED,
        )

    def stop(self) -> bool:
        """Send STOP; never raises.

        From another thread while a move waits for its reply, the STOP line is sent at once and
        not waited for (the move's thread reads the replies). A link that a refused line
        closed is reconnected first, so a STOP always gets through to a console that is up.
        """
        if not self._exchange_lock.acquire(blocking=False):
            try:  # a move in flight on another thread: do not wait behind it
                self._send_line("STOP", ())
                return True
            except Exception as exc:
                logger.warning("console STOP could not be sent: %s", exc)
                return False
        try:
            if self._sock is None:
                if not self._link_wanted:
                    return False
                self._open_socket()
            self._exchange("STOP", (), self.config.reply_timeout_s, locked=True)
            return True
        except Exception as exc:  # last line of defence: log, do not mask the original error
            logger.warning("console STOP not acknowledged: %s", exc)
            return False
        finally:
            self._exchange_lock.release()

    def status(self) -> DriverStatus:
        """Query state and odometry."""
        self._require_link()
        fields = self._request("STATUS", (), self.config.reply_timeout_s)
        try:
            return DriverStatus(fields[0], _float(fields[1]), _float(fields[2]), int(fields[3]))
        except (IndexError, ValueError) as exc:
            raise ChecksumError(f"bad console STATUS reply {fields}") from exc

    def clear_fault(self) -> None:
        """Clear a latched console fault."""
        self._require_link()
        self._request("CLEAR", (), self.config.reply_timeout_s)

    # -- internals ---------------------------------------------------------------------------
    def _require_link(self) -> None:
        if self._sock is None:
            raise HardwareError("console is not connected: call connect() first")

    def _request(
        self, command: str, fields: tuple[object, ...], timeout_s: float
    ) -> tuple[str, ...]:
        """One exchange; on a dropped connection reconnect and resend the same move once."""
        seq: int | None = None
        if self.secure and command == "MOVE":
            self._move_id += 1
            fields = (self._move_id, *fields)  # the console's cache key, kept on a resend
        elif not self.secure:
            self._seq += 1
            seq = self._seq  # KVDC1: the seq is the cache key
        try:
            return self._exchange(command, fields, timeout_s, seq)
        except (ConnectionError, OSError) as exc:
            if isinstance(exc, TimeoutError):
                raise
            self.log.record(self.device_name, "event", f"connection lost ({exc}); reconnecting")
            self.reconnects += 1
            self._open_socket()
            try:
                return self._exchange(command, fields, timeout_s, seq)
            except _LinkTampered as again:
                raise again.error from again

    def _send_line(self, command: str, fields: tuple[object, ...], seq: int | None = None) -> int:
        """Seal (KVDC2) and send one request; returns its seq."""
        with self._send_lock:
            sock = self._sock
            if sock is None:
                raise ConnectionResetError("console connection closed")
            if self.secure:
                assert self._channel is not None
                line = self._channel.seal(encode_payload(command, *fields))
                seq = self._channel.sent_seq
            else:
                if seq is None:
                    self._seq += 1
                    seq = self._seq
                line = encode_console_line(command, seq, *fields)
            with defer_sigint():
                sock.sendall(line)
        self.log.record(self.device_name, "tx", line.decode())
        return seq

    def _exchange(
        self,
        command: str,
        fields: tuple[object, ...],
        timeout_s: float,
        seq: int | None = None,
        *,
        locked: bool = False,
    ) -> tuple[str, ...]:
        if not locked:
            with self._exchange_lock:
                return self._exchange(command, fields, timeout_s, seq, locked=True)
        assert self._sock is not None
        seq = self._send_line(command, fields, seq)
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._read_line(deadline, command, seq)
            try:
                kind, rseq, rfields = self._parse_reply(reply)
            except AuthenticationError as exc:
                # A console line that fails authentication is never acted on. The session's
                # sequence is broken from here on: drop it and let _request reconnect (a new
                # session) and resend; a move already executed is answered from the cache.
                self._tampered(exc)
            except ChecksumError as exc:
                self.log.record(self.device_name, "rx", str(exc), error="parse")
                continue  # resync on the next line
            self.log.record(self.device_name, "rx", reply.decode("ascii", "replace"))
            if rseq != seq:
                continue  # late reply to an earlier command
            if kind == "OK":
                return rfields
            if kind == "ERR":
                code = int(rfields[0]) if rfields and rfields[0].isdigit() else 0
                text = " ".join(rfields[1:])
                if code in (proto.CODE_UNAUTHENTICATED, proto.CODE_REPLAYED):
                    # A console refused *a* line claiming this seq: a forged one slipped in
                    # before ours can be what it refused, so this says nothing about our
                    # request. Drop the session; the resend of the same move id is answered
                    # from the console's cache if it ran (issue 33, item 4).
                    self._tampered(
                        AuthenticationError(
                            f"the console refused a line claiming {command} seq {seq}: {text}",
                            "refused-by-console",
                        )
                    )
                raise RobotFaultError(f"console error {code}: {text}", code)

    def _tampered(self, exc: AuthenticationError) -> None:
        """Count and log ``exc``, drop the session and raise :class:`_LinkTampered`."""
        self._refused_reply(exc)
        self._close_socket()
        raise _LinkTampered(exc) from exc

    def _parse_reply(self, line: bytes) -> tuple[str, int, tuple[str, ...]]:
        if not self.secure:
            return parse_console_line(line)
        assert self._channel is not None
        _, payload = self._channel.open(line)
        return parse_payload(payload)

    def _refused_reply(self, exc: AuthenticationError) -> None:
        """A console line that failed authentication: logged, counted; too many of them close
        the link for good (:class:`AuthenticationError`)."""
        self.auth_failures += 1
        self.log.record(self.device_name, "rx", str(exc), error=f"auth-{exc.reason}")
        logger.warning("console reply refused: %s", exc)
        if self.auth_failures >= self.config.max_auth_failures:
            self._close_socket()
            raise AuthenticationError(
                f"{self.auth_failures} console lines failed authentication; link closed "
                f"(last: {exc})",
                exc.reason,
            )

    def _read_line(self, deadline: float, command: str, seq: int) -> bytes:
        assert self._sock is not None
        limit = auth.MAX_LINE_BYTES if self.secure else MAX_LINE_BYTES
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                line = bytes(self._buffer[: end + 1])
                del self._buffer[: end + 1]
                return line
            if len(self._buffer) > limit:
                self._buffer.clear()
            if time.monotonic() > deadline:
                raise ReplyTimeoutError(f"no console reply to {command} seq {seq} in time")
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                continue
            if not data:
                raise ConnectionResetError("console closed the connection")
            self._buffer.extend(data)


class _LinkTampered(ConnectionResetError):
    """A console reply failed authentication; the connection was dropped (internal)."""

    def __init__(self, error: AuthenticationError) -> None:
        super().__init__(str(error))
        self.error = error


def _float(text: str) -> float:
    """A finite float field of a console reply; else :class:`ChecksumError`."""
    try:
        value = float(text)
    except ValueError as exc:
        raise ChecksumError(f"console reply field is not a number: {text!r}") from exc
    if not math.isfinite(value):
        raise ChecksumError(f"console reply field is not finite: {text!r}")
    return value
