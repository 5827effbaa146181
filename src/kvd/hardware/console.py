"""TCP line-protocol client for a master-slave console (as the paper drove the ALLVAS robot)."""

from __future__ import annotations

import math
import secrets
import socket
import time
from dataclasses import dataclass

from kvd.hardware.base import (
    CommandLog,
    DriverStatus,
    MotionDriver,
    SafetyGuard,
    defer_sigint,
    logger,
)
from kvd.hardware.errors import (
    ChecksumError,
    HardwareError,
    PortNotFoundError,
    ReplyTimeoutError,
    RobotFaultError,
)
from kvd.platform import MotionReport
from kvd.robot import ActionLimits

CONSOLE_PROTOCOL = "KVDC1"
MAX_LINE_BYTES = 256


def encode_console_line(command: str, seq: int, *fields: object) -> bytes:
    """``KVDC1 <command> <seq> [<field> ...]\\n``; floats with 3 decimals, no spaces in fields."""
    parts = [CONSOLE_PROTOCOL, command, str(seq)]
    for value in fields:
        text = f"{value:.3f}" if isinstance(value, float) else str(value)
        parts.append(text.replace(" ", "_").replace("\n", "_"))
    return (" ".join(parts) + "\n").encode("ascii", errors="replace")


def parse_console_line(line: bytes) -> tuple[str, int, tuple[str, ...]]:
    """Split one line into (command, seq, fields).

    Raises:
        ChecksumError: Not a ``KVDC1`` line or malformed.
    """
    try:
        parts = line.decode("ascii").strip().split(" ")
    except UnicodeDecodeError as exc:
        raise ChecksumError(f"console line is not ASCII: {line!r}") from exc
    if len(parts) < 3 or parts[0] != CONSOLE_PROTOCOL:
        raise ChecksumError(f"not a {CONSOLE_PROTOCOL} line: {line!r}")
    try:
        seq = int(parts[2])
    except ValueError as exc:
        raise ChecksumError(f"console line seq is not an integer: {line!r}") from exc
    return parts[1], seq, tuple(parts[3:])


@dataclass(frozen=True)
class ConsoleConfig:
    """Where the console listens and how patiently to talk to it.

    Attributes:
        host: Console address.
        port: Console TCP port.
        connect_timeout_s: Timeout of one connection attempt.
        reply_timeout_s: Longest wait for a reply to HELLO / STATUS / STOP.
        move_timeout_s: Longest wait for a MOVE to be executed and acknowledged.
        reconnect_attempts: Connection attempts before giving up (first one included).
        backoff_initial_s: Delay before the second attempt; doubled each time.
        backoff_max_s: Cap of the delay between attempts.
    """

    host: str = "127.0.0.1"
    port: int = 5555
    connect_timeout_s: float = 2.0
    reply_timeout_s: float = 2.0
    move_timeout_s: float = 30.0
    reconnect_attempts: int = 5
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("ConsoleConfig.host must be a non-empty host name or address")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"ConsoleConfig.port must be in [1, 65535], got {self.port}")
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


def backoff_delays_s(config: ConsoleConfig) -> list[float]:
    """Delays before attempts 2..N: initial, doubled each time, capped at ``backoff_max_s``."""
    return [
        min(config.backoff_max_s, config.backoff_initial_s * 2.0**k)
        for k in range(config.reconnect_attempts - 1)
    ]


class ConsoleClient(MotionDriver):
    """Sends translation/rotation commands to a master-slave console over TCP.

    A MOVE is resent with the same (session, seq) after a reconnect; the console answers a seq it
    already executed from its cache, so a dropped connection never doubles a move.

    Args:
        config: Console address and timeouts.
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
        self.config = config
        self.guard = SafetyGuard(limits or ActionLimits())
        self.log = log or CommandLog()
        self.session = secrets.token_hex(4)
        self._sock: socket.socket | None = None
        self._buffer = bytearray()
        self._seq = 0
        self.console_name = ""
        self.reconnects = 0

    # -- link --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect with exponential backoff and say HELLO.

        Raises:
            PortNotFoundError: No connection after ``reconnect_attempts`` tries.
        """
        self._open_socket()
        self.guard.zero()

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
                reply = self._exchange("HELLO", (self.session,), self.config.reply_timeout_s)
            except (OSError, ReplyTimeoutError, ChecksumError) as exc:
                last = exc
                self._close_socket()
                continue
            self.console_name = reply[0] if reply else ""
            self.log.record(self.device_name, "event", f"connected to {self.console_name!r}")
            return
        raise PortNotFoundError(
            f"cannot reach the console at {self.config.host}:{self.config.port} after "
            f"{len(delays)} attempts: {last}"
        )

    def _close_socket(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def disconnect(self) -> None:
        """Stop (best effort) and close the connection."""
        if self._sock is None:
            return
        self.stop()
        self._close_socket()
        self.log.record(self.device_name, "event", "close")

    @property
    def is_connected(self) -> bool:
        return self._sock is not None

    # -- commands ----------------------------------------------------------------------------
    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Ask the console to rotate then translate; it replies once both are done.

        Raises:
            SafetyLimitError: Refused before anything was sent.
            ReplyTimeoutError, RobotFaultError: After a STOP was sent.
        """
        self._require_link()
        self.guard.check(translation_mm, rotation_deg)
        try:
            fields = self._request(
                "MOVE", (float(translation_mm), float(rotation_deg)), self.config.move_timeout_s
            )
            if len(fields) < 4:
                raise ChecksumError(f"console MOVE reply needs 4 fields, got {fields}")
            t_mm, r_deg, t_p, t_r = (float(f) for f in fields[:4])
        except BaseException:
            self.stop()
            raise
        self.guard.commit(t_mm, r_deg)
        return MotionReport(
            commanded_translation_mm=translation_mm,
            commanded_rotation_deg=rotation_deg,
            translation_mm=t_mm,
            rotation_deg=r_deg,
            push_time_ms=t_p,
            rotate_time_ms=t_r,
        )

    def stop(self) -> bool:
        """Send STOP; never raises."""
        if self._sock is None:
            return False
        try:
            self._exchange("STOP", (), self.config.reply_timeout_s)
            return True
        except Exception as exc:  # last line of defence: log, do not mask the original error
            logger.warning("console STOP not acknowledged: %s", exc)
            return False

    def status(self) -> DriverStatus:
        """Query state and odometry."""
        self._require_link()
        fields = self._request("STATUS", (), self.config.reply_timeout_s)
        try:
            return DriverStatus(fields[0], float(fields[1]), float(fields[2]), int(fields[3]))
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
        """One exchange; on a dropped connection reconnect and resend the same seq once."""
        self._seq += 1
        seq = self._seq
        try:
            return self._exchange(command, fields, timeout_s, seq)
        except (ConnectionError, OSError) as exc:
            if isinstance(exc, TimeoutError):
                raise
            self.log.record(self.device_name, "event", f"connection lost ({exc}); reconnecting")
            self.reconnects += 1
            self._open_socket()
            return self._exchange(command, fields, timeout_s, seq)

    def _exchange(
        self, command: str, fields: tuple[object, ...], timeout_s: float, seq: int | None = None
    ) -> tuple[str, ...]:
        if seq is None:
            self._seq += 1
            seq = self._seq
        assert self._sock is not None
        line = encode_console_line(command, seq, *fields)
        with defer_sigint():
            self._sock.sendall(line)
        self.log.record(self.device_name, "tx", line.decode())
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._read_line(deadline, command, seq)
            try:
                kind, rseq, rfields = parse_console_line(reply)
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
                raise RobotFaultError(f"console error {code}: {' '.join(rfields[1:])}", code)

    def _read_line(self, deadline: float, command: str, seq: int) -> bytes:
        assert self._sock is not None
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                line = bytes(self._buffer[: end + 1])
                del self._buffer[: end + 1]
                return line
            if len(self._buffer) > MAX_LINE_BYTES:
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
