"""Bench emulators for tests and dry runs: robot firmware on a pty, console TCP server, sim frames."""

from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass
from typing import Any

from kvd.hardware import protocol as proto
from kvd.hardware.base import logger
from kvd.hardware.console import encode_console_line, parse_console_line
from kvd.hardware.errors import ChecksumError
from kvd.hardware.wire_models import KinematicWire, SimFrameSource, SimWire, WireModel
from kvd.robot import MotorConfig, rotation_time_ms, translation_time_ms

__all__ = [
    "ConsoleEmulator",
    "KinematicWire",
    "RobotEmulator",
    "SimFrameSource",
    "SimWire",
    "WireModel",
]


@dataclass
class _Motion:
    seq: int
    command: str
    amount: float
    motor_ms: float
    start_s: float
    duration_s: float


class _FaultInjection:
    """Switches the tests flip to break the link; all are read by the emulator thread."""

    def __init__(self) -> None:
        self.garble_next = 0  # corrupt the next N replies
        self.drop_next = 0  # swallow the next N replies
        self.mute = False  # swallow every reply
        self.mute_during_motion = False  # swallow replies while a motor runs (DONE passes)
        self.reply_delay_s = 0.0
        self.split_replies = False  # write each reply in two chunks


class RobotEmulator(_FaultInjection):
    """The feeding-robot firmware on a pseudo-terminal, speaking KVD1 like the real board.

    Open :attr:`port` with pyserial (``SerialRobot``) exactly like a USB serial device. Motors
    run in speed mode for the commanded time (scaled by ``time_scale``); the wire moves by the
    distance the *true* motor parameters give, so a wrong eps on the host shows up as a wrong
    distance, as on the bench. A firmware watchdog stops a motion when the host sends nothing
    for ``watchdog_ms``.

    Args:
        wire: What the motors move (default :class:`KinematicWire`).
        motor: The robot's true motor parameters.
        time_scale: Wall time per motor time (0.01: motions run 100x faster).
        watchdog_ms: Firmware watchdog period.
        name: Firmware name returned by PING.
    """

    def __init__(
        self,
        wire: WireModel | None = None,
        motor: MotorConfig | None = None,
        *,
        time_scale: float = 1.0,
        watchdog_ms: float = 500.0,
        name: str = "kvd-emulator-1.0",
    ) -> None:
        super().__init__()
        if not (math.isfinite(time_scale) and 0 < time_scale <= 10):
            raise ValueError(f"RobotEmulator.time_scale must be in (0, 10], got {time_scale!r}")
        self.wire = wire or KinematicWire()
        self.motor = motor or MotorConfig()
        self.time_scale = time_scale
        self.watchdog_ms = watchdog_ms
        self.name = name
        self.received: list[proto.Frame] = []
        self.state = "I"
        self.fault_code = proto.CODE_OK
        self.position_mm = 0.0
        self.rotation_deg = 0.0
        self._push_rpm = self.motor.push_rpm
        self._rotate_rpm = self.motor.rotate_rpm
        self._motion: _Motion | None = None
        self._cache: dict[int, bytes] = {}
        self._reader = proto.FrameReader()
        self._master = self._slave = -1
        self.port = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_rx_s = time.monotonic()
        self._lock = threading.Lock()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> str:
        """Open the pty, start the firmware thread; returns the port path for pyserial."""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: a byte-exact link like a UART
        self.port = os.ttyname(self._slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="kvd-robot-emulator", daemon=True)
        self._thread.start()
        return self.port

    def close(self) -> None:
        """Stop the thread and close the pty."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    def __enter__(self) -> RobotEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def motors_running(self) -> bool:
        """Whether a motor is running now."""
        return self._motion is not None

    def inject_fault(self, code: int = proto.CODE_MOTOR_FAULT) -> None:
        """Latch a fault: a running motor stops with ERR, MOVE/ROT are refused until CLR."""
        with self._lock:
            self.state = "F"
            self.fault_code = code
            if self._motion is not None:
                motion = self._finish_motion(time.monotonic())
                self._reply(proto.encode_frame("ERR", motion.seq, code, "motor fault"), motion.seq)

    def commands(self, name: str) -> list[proto.Frame]:
        """Received frames of one command name (for tests)."""
        return [f for f in list(self.received) if f.command == name]

    # -- firmware loop -----------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.002)
                data = os.read(self._master, 4096) if ready else b""
            except OSError:
                time.sleep(0.002)  # no client on the slave side yet
                data = b""
            with self._lock:
                for item in self._reader.feed(data) if data else []:
                    if isinstance(item, ChecksumError):
                        self._reply(proto.encode_frame("NAK", 0, proto.CODE_BAD_FRAME, "bad frame"))
                    else:
                        self._last_rx_s = time.monotonic()
                        self.received.append(item)
                        self._safe(self._handle, item)
                self._safe(self._tick, time.monotonic())

    def _safe(self, func: Any, arg: Any) -> None:
        # A failing wire model (e.g. the sim refusing a move) must not kill the firmware thread:
        # report it like a motor fault, as a real board would.
        try:
            func(arg)
        except Exception as exc:
            logger.error("robot emulator: %s", exc)
            self._motion = None
            self.state, self.fault_code = "F", proto.CODE_MOTOR_FAULT
            seq = arg.seq if isinstance(arg, proto.Frame) else 0
            self._reply(proto.encode_frame("ERR", seq, proto.CODE_MOTOR_FAULT, str(exc)[:60]))

    def _tick(self, now: float) -> None:
        motion = self._motion
        if motion is None:
            return
        if now - motion.start_s >= motion.duration_s:
            self._done(self._finish_motion(now), proto.CODE_OK)
        elif now - self._last_rx_s > self.watchdog_ms / 1000.0:
            self._done(self._finish_motion(now), proto.CODE_WATCHDOG)

    def _finish_motion(self, now: float) -> _Motion:
        motion = self._motion
        assert motion is not None
        self._motion = None
        fraction = (
            1.0 if motion.duration_s <= 0 else min(1.0, (now - motion.start_s) / motion.duration_s)
        )
        elapsed_ms = fraction * motion.motor_ms
        motion.motor_ms = elapsed_ms  # now the executed time
        sign = math.copysign(1.0, motion.amount)
        if motion.command == "MOVE":
            self.position_mm += motion.amount * fraction
            true_mm = (
                sign
                * elapsed_ms
                * 2
                * math.pi
                * self._push_rpm
                * self.motor.reduction_ratio
                * (self.motor.wheel_radius_mm + self.motor.wheel_correction_mm)
                / 60000.0
            )
            self.wire.translate(true_mm)
        else:
            self.rotation_deg += motion.amount * fraction
            true_deg = (
                sign
                * elapsed_ms
                * 360.0
                * self._rotate_rpm
                * self.motor.reduction_ratio
                * (self.motor.gear_ratio)
                / 60000.0
            )
            self.wire.rotate(true_deg)
        motion.amount *= fraction
        return motion

    def _done(self, motion: _Motion, code: int) -> None:
        frame = proto.encode_frame(
            "DONE", motion.seq, float(motion.motor_ms), float(motion.amount), code
        )
        self._reply(frame, motion.seq)

    def _handle(self, frame: proto.Frame) -> None:
        cmd, seq = frame.command, frame.seq
        if cmd in ("MOVE", "ROT") and seq in self._cache:
            self._reply(self._cache[seq])  # a host retry: repeat, do not move again
            return
        if cmd == "PING":
            self._reply(proto.encode_frame("PONG", seq, self.name, proto.PROTOCOL_VERSION))
        elif cmd == "STAT":
            self._reply(
                proto.encode_frame(
                    "STAT",
                    seq,
                    "M" if self._motion else self.state,
                    self.position_mm,
                    self.rotation_deg,
                    self.fault_code,
                )
            )
        elif cmd == "STOP":
            if self._motion is not None:
                self._done(self._finish_motion(time.monotonic()), proto.CODE_STOPPED)
            self._reply(proto.encode_frame("ACK", seq))
        elif cmd in ("MOVE", "ROT"):
            self._start_motion(frame)
        elif cmd == "SPEED":
            try:
                push, rot = frame.float_field(0), frame.float_field(1)
            except ChecksumError:
                push = rot = -1.0
            if self._motion is not None:
                self._reply(proto.encode_frame("ERR", seq, proto.CODE_BUSY, "motor running"))
            elif not (push > 0 and rot > 0):
                self._reply(
                    proto.encode_frame("ERR", seq, proto.CODE_BAD_ARGUMENT, "rpm must be > 0")
                )
            else:
                self._push_rpm, self._rotate_rpm = push, rot
                self._reply(proto.encode_frame("ACK", seq))
        elif cmd == "ZERO":
            self.position_mm = self.rotation_deg = 0.0
            self._reply(proto.encode_frame("ACK", seq))
        elif cmd == "CLR":
            self.state, self.fault_code = "I", proto.CODE_OK
            self._reply(proto.encode_frame("ACK", seq))
        else:
            self._reply(
                proto.encode_frame("ERR", seq, proto.CODE_UNKNOWN_COMMAND, f"unknown {cmd}")
            )

    def _start_motion(self, frame: proto.Frame) -> None:
        seq = frame.seq
        try:
            amount, motor_ms = frame.float_field(0), frame.float_field(1)
            valid = math.isfinite(amount) and 0 <= motor_ms <= 600_000
        except ChecksumError:
            valid = False
        if self.state == "F":
            self._reply(
                proto.encode_frame("ERR", seq, proto.CODE_FAULT_STATE, "fault latched"), seq
            )
        elif self._motion is not None:
            self._reply(proto.encode_frame("ERR", seq, proto.CODE_BUSY, "motor running"), seq)
        elif not valid:
            self._reply(
                proto.encode_frame("ERR", seq, proto.CODE_BAD_ARGUMENT, "bad amount or ms"), seq
            )
        else:
            now = time.monotonic()
            motion = _Motion(
                seq, frame.command, amount, motor_ms, now, motor_ms / 1000.0 * self.time_scale
            )
            self._reply(
                proto.encode_frame("ACK", seq), seq
            )  # sent before the motor runs, so mute_during_motion lets it pass
            self._motion = motion
            self._tick(now)

    def _reply(self, frame: bytes, cache_seq: int | None = None) -> None:
        if cache_seq is not None:
            self._cache[cache_seq] = frame
            if len(self._cache) > 64:
                self._cache.pop(next(iter(self._cache)))
        if self.mute or (self.mute_during_motion and self._motion is not None):
            return
        if self.drop_next > 0:
            self.drop_next -= 1
            return
        if self.garble_next > 0:
            self.garble_next -= 1
            middle = len(frame) // 2
            frame = frame[:middle] + bytes([frame[middle] ^ 0x01]) + frame[middle + 1 :]
        if self.reply_delay_s > 0:
            time.sleep(self.reply_delay_s)
        try:
            if self.split_replies:
                os.write(self._master, frame[:5])
                time.sleep(0.003)
                os.write(self._master, frame[5:])
            else:
                os.write(self._master, frame)
        except OSError:
            pass  # the host closed the port; nothing to tell it


class ConsoleEmulator(_FaultInjection):
    """A master-slave console on 127.0.0.1 speaking the KVDC1 line protocol (one client at a time).

    MOVE is executed synchronously (rotation, then translation) for the motor times of
    :mod:`kvd.robot` scaled by ``time_scale``; replies to a (session, seq) already executed
    come from a cache, so a client's resend after a reconnect does not move twice.

    Args:
        wire: What the console moves (default :class:`KinematicWire`).
        motor: Motor parameters for the reported motor times.
        time_scale: Wall time per motor time.
        host: Address to bind; only 127.0.0.1 is meant for tests.
        port: Port to bind, 0 for an ephemeral one.
        name: Console name returned by HELLO.
    """

    def __init__(
        self,
        wire: WireModel | None = None,
        motor: MotorConfig | None = None,
        *,
        time_scale: float = 1.0,
        host: str = "127.0.0.1",
        port: int = 0,
        name: str = "kvd-console-emulator",
    ) -> None:
        super().__init__()
        self.wire = wire or KinematicWire()
        self.motor = motor or MotorConfig()
        self.time_scale = time_scale
        self.host, self.port, self.name = host, port, name
        self.drop_connection_next = (
            0  # close the connection on the next N commands, before executing
        )
        self.drop_after_execute_next = 0  # execute the next N MOVEs, then close without replying
        self.received: list[str] = []
        self.executions = 0
        self.state, self.fault_code = "idle", 0
        self.position_mm = self.rotation_deg = 0.0
        self._cache: dict[tuple[str, int], bytes] = {}
        self._server: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> tuple[str, int]:
        """Bind, listen, start the server thread; returns (host, port)."""
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((self.host, self.port))
        server.listen(1)
        server.settimeout(0.05)
        self._server = server
        self.port = server.getsockname()[1]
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

    def _serve(self) -> None:
        assert self._server is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except (TimeoutError, OSError):
                continue
            with conn:
                conn.settimeout(0.05)
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        buffer = bytearray()
        session = ""
        while not self._stop.is_set():
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buffer.extend(data)
            while (end := buffer.find(b"\n")) >= 0:
                line = bytes(buffer[: end + 1])
                del buffer[: end + 1]
                self.received.append(line.decode("ascii", "replace").strip())
                if self.drop_connection_next > 0:
                    self.drop_connection_next -= 1
                    return
                try:
                    command, seq, fields = parse_console_line(line)
                except ChecksumError:
                    continue
                if command == "HELLO":
                    session = fields[0] if fields else ""
                reply = self._answer(session, command, seq, fields)
                if reply is None:
                    return  # injected: executed, connection dropped before the reply
                if self.mute or (self.drop_next > 0):
                    self.drop_next = max(0, self.drop_next - 1)
                    continue
                if self.reply_delay_s > 0:
                    time.sleep(self.reply_delay_s)
                try:
                    conn.sendall(reply)
                except OSError:
                    return

    def _answer(
        self, session: str, command: str, seq: int, fields: tuple[str, ...]
    ) -> bytes | None:
        key = (session, seq)
        if command == "MOVE" and key in self._cache:
            return self._cache[key]
        if command == "HELLO":
            return encode_console_line("OK", seq, self.name)
        if command == "STOP":
            return encode_console_line("OK", seq)
        if command == "STATUS":
            return encode_console_line(
                "OK", seq, self.state, self.position_mm, self.rotation_deg, self.fault_code
            )
        if command == "CLEAR":
            self.state, self.fault_code = "idle", 0
            return encode_console_line("OK", seq)
        if command != "MOVE":
            return encode_console_line("ERR", seq, proto.CODE_UNKNOWN_COMMAND, f"unknown_{command}")
        if self.state == "fault":
            return encode_console_line("ERR", seq, proto.CODE_FAULT_STATE, "fault_latched")
        try:
            t_mm, r_deg = float(fields[0]), float(fields[1])
        except (IndexError, ValueError):
            return encode_console_line("ERR", seq, proto.CODE_BAD_ARGUMENT, "bad_fields")
        t_p, t_r = translation_time_ms(t_mm, self.motor), rotation_time_ms(r_deg, self.motor)
        end = time.monotonic() + (t_p + t_r) / 1000.0 * self.time_scale
        while time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.002)
        r_exec = self.wire.rotate(r_deg)
        t_exec = self.wire.translate(t_mm)
        self.executions += 1
        self.position_mm += t_exec
        self.rotation_deg += r_exec
        reply = encode_console_line("OK", seq, float(t_exec), float(r_exec), float(t_p), float(t_r))
        self._cache[key] = reply
        if self.drop_after_execute_next > 0:
            self.drop_after_execute_next -= 1
            return None
        return reply
