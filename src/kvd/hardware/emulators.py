"""Bench emulators for tests and dry runs: robot firmware on a pty, console TCP server, sim frames.

The console emulator lives in :mod:`kvd.hardware.console_emulator` and is re-exported here.
"""

from __future__ import annotations

import math
import os
import random
import select
import threading
import time
import tty
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any

from kvd.hardware import protocol as proto
from kvd.hardware.base import logger
from kvd.hardware.console_emulator import ConsoleEmulator
from kvd.hardware.errors import ChecksumError
from kvd.hardware.faults import FaultInjection
from kvd.hardware.wire_models import KinematicWire, SimFrameSource, SimWire, WireModel
from kvd.robot import ActionLimits, MotorConfig

__all__ = [
    "ConsoleEmulator",
    "FaultInjection",
    "KinematicWire",
    "RobotEmulator",
    "SimFrameSource",
    "SimWire",
    "WireModel",
]


@dataclass
class _Motion:
    key: tuple[object, ...]  # the command frame's (command, seq, fields): its cache key
    seq: int
    command: str
    amount: float
    motor_ms: float
    start_s: float
    duration_s: float


class RobotEmulator(FaultInjection):
    """The feeding-robot firmware on a pseudo-terminal, speaking KVD2 (or KVD1) like the board.

    Open :attr:`port` with pyserial (``SerialRobot``) exactly like a USB serial device. Motors
    run in speed mode for the commanded time (scaled by ``time_scale``); the wire moves by the
    distance the *true* motor parameters give, so a wrong eps on the host shows up as a wrong
    distance, as on the bench. A firmware watchdog stops a motion when the host sends nothing
    for ``watchdog_ms``.

    Defence in depth: the firmware checks every MOVE / ROT against its own copy of the limits
    (S, R and the range [-d_b, d_f] of its odometry), and the distance the commanded motor time
    would run (by the true motor parameters) against both S / R and the commanded amount, so a
    host bug (or a host whose guard was bypassed) cannot move the wire 80 mm in one step.
    Refusals are ``ERR`` code 6; :attr:`executed` counts the motions actually started.

    Args:
        wire: What the motors move (default :class:`KinematicWire`).
        motor: The robot's true motor parameters.
        time_scale: Wall time per motor time (0.01: motions run 100x faster).
        watchdog_ms: Firmware watchdog period.
        name: Firmware name returned by PING.
        protocol: Frame version this firmware speaks, ``"KVD2"`` or ``"KVD1"``.
        limits: The firmware's own S, R, d_f, d_b (default: the paper's).
        travel_tolerance: How far (fraction) the distance of the motor time may exceed the
            commanded amount, or S / R (calibration differences between host and robot).
        seed: Seed of the random bit flips of ``garble_rx_next``.
    """

    def __init__(
        self,
        wire: WireModel | None = None,
        motor: MotorConfig | None = None,
        *,
        time_scale: float = 1.0,
        watchdog_ms: float = 500.0,
        name: str = "kvd-emulator-1.0",
        protocol: str = proto.DEFAULT_VERSION,
        limits: ActionLimits | None = None,
        travel_tolerance: float = 0.1,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not (math.isfinite(time_scale) and 0 < time_scale <= 10):
            raise ValueError(f"RobotEmulator.time_scale must be in (0, 10], got {time_scale!r}")
        if not (math.isfinite(travel_tolerance) and 0 <= travel_tolerance <= 1):
            raise ValueError(
                f"RobotEmulator.travel_tolerance must be in [0, 1], got {travel_tolerance!r}"
            )
        self.protocol = proto.check_version(protocol)
        self.limits = limits or ActionLimits()
        self.travel_tolerance = travel_tolerance
        self.executed = 0  # MOVE / ROT motions started
        self.refused_limits = 0  # MOVE / ROT refused by the firmware's own limits
        self.replies_garbled = 0  # replies corrupted by garble_next
        self.rx_garbled = 0  # received chunks corrupted by garble_rx_next
        self.garbled_accepted = 0  # frames decoded from a corrupted chunk that the host never sent
        self.garbled_executed = 0  # ... of which motions were started (must stay 0)
        self._rng = random.Random(seed)
        self._clean_reader = proto.FrameReader(protocol)
        self._clean_recent: deque[proto.Frame] = deque(maxlen=16)
        self._tainted = False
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
        # Replies of MOVE / ROT frames, keyed by the whole frame (command, seq, fields), so
        # only a byte-identical resend is answered from it; PING and ZERO clear it.
        self._cache: OrderedDict[tuple[object, ...], bytes] = OrderedDict()
        self._reader = proto.FrameReader(protocol)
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
                self._reply(self._frame("ERR", motion.seq, code, "motor fault"), motion.key)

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
                data = self._garble_rx(data) if data else data
                for item in self._reader.feed(data) if data else []:
                    if isinstance(item, ChecksumError):
                        self._reply(self._frame("NAK", 0, proto.CODE_BAD_FRAME, "bad frame"))
                    else:
                        self._last_rx_s = time.monotonic()
                        self.received.append(item)
                        forged = self._tainted and item not in self._clean_recent
                        self.garbled_accepted += int(forged)
                        started = self.executed
                        self._safe(self._handle, item)
                        self.garbled_executed += int(forged and self.executed > started)
                self._safe(self._tick, time.monotonic())

    def _garble_rx(self, data: bytes) -> bytes:
        """Line noise on the host -> robot direction (``garble_rx_next``): flip 1-3 bits."""
        for frame in self._clean_reader.feed(data):  # what the host really sent
            if isinstance(frame, proto.Frame):
                self._clean_recent.append(frame)
        if self.garble_rx_next <= 0:
            self._tainted = False
            return data
        self.garble_rx_next -= 1
        self.rx_garbled += 1
        self._tainted = True
        noisy = bytearray(data)
        for _ in range(self._rng.randint(1, 3)):
            noisy[self._rng.randrange(len(noisy))] ^= 1 << self._rng.randrange(8)
        return bytes(noisy)

    def _frame(self, command: str, seq: int, *fields: object) -> bytes:
        return proto.encode_frame(command, seq, *fields, version=self.protocol)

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
            self._reply(self._frame("ERR", seq, proto.CODE_MOTOR_FAULT, str(exc)[:60]))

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
        true_amount = math.copysign(self._travel(motion.command, elapsed_ms), motion.amount)
        if motion.command == "MOVE":
            self.position_mm += motion.amount * fraction
            self.wire.translate(true_amount)
        else:
            self.rotation_deg += motion.amount * fraction
            self.wire.rotate(true_amount)
        motion.amount *= fraction
        return motion

    def _travel(self, command: str, motor_ms: float) -> float:
        """How far (mm or deg, unsigned) ``motor_ms`` of the motor moves the wire, by the true
        motor parameters at the set rpm."""
        m = self.motor
        if command == "MOVE":
            speed = 2 * math.pi * self._push_rpm * m.reduction_ratio
            return motor_ms * speed * (m.wheel_radius_mm + m.wheel_correction_mm) / 60000.0
        return motor_ms * 360.0 * self._rotate_rpm * m.reduction_ratio * m.gear_ratio / 60000.0

    def _limit_violation(self, command: str, amount: float, motor_ms: float) -> str | None:
        """Why the firmware's own limits refuse a motion, or None (defence in depth)."""
        lim, tol = self.limits, self.travel_tolerance
        step = lim.max_translation_mm if command == "MOVE" else lim.max_rotation_deg
        unit = "mm" if command == "MOVE" else "deg"
        travel = self._travel(command, motor_ms)
        if abs(amount) > step * (1 + 1e-9):
            return f"{command} {amount:.3f} {unit} exceeds the step limit {step:g}"
        if travel > step * (1 + tol) or travel > abs(amount) * (1 + tol) + 1e-3 * step:
            return (
                f"{command} motor time {motor_ms:.1f} ms runs {travel:.3f} {unit}, not {amount:.3f}"
            )
        if command == "MOVE" and not lim.in_range(self.position_mm + amount):
            return (
                f"MOVE to {self.position_mm + amount:.3f} mm leaves the range "
                f"[-{lim.backward_range_mm:g}, {lim.forward_range_mm:g}]"
            )
        return None

    def _done(self, motion: _Motion, code: int) -> None:
        frame = self._frame("DONE", motion.seq, float(motion.motor_ms), float(motion.amount), code)
        self._reply(frame, motion.key)

    def _handle(self, frame: proto.Frame) -> None:
        cmd, seq = frame.command, frame.seq
        key = _cache_key(frame)
        if cmd in ("MOVE", "ROT") and key in self._cache:
            self._reply(self._cache[key])  # a host retry: repeat, do not move again
            return
        if cmd in ("PING", "ZERO"):
            # A new host session (PING) or a new range (ZERO): no reply of before answers it.
            self._cache.clear()
        if cmd == "PING":
            self._reply(self._frame("PONG", seq, self.name, self.protocol[3:]))
        elif cmd == "STAT":
            self._reply(
                self._frame(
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
            self._reply(self._frame("ACK", seq))
        elif cmd in ("MOVE", "ROT"):
            self._start_motion(frame)
        elif cmd == "SPEED":
            try:
                push, rot = frame.float_field(0), frame.float_field(1)
            except ChecksumError:
                push = rot = -1.0
            if self._motion is not None:
                self._reply(self._frame("ERR", seq, proto.CODE_BUSY, "motor running"))
            elif not (push > 0 and rot > 0):
                self._reply(self._frame("ERR", seq, proto.CODE_BAD_ARGUMENT, "rpm must be > 0"))
            else:
                self._push_rpm, self._rotate_rpm = push, rot
                self._reply(self._frame("ACK", seq))
        elif cmd == "ZERO":
            if self._motion is not None:  # zeroing mid-motion would shift the range
                self._reply(self._frame("ERR", seq, proto.CODE_BUSY, "motor running"))
            else:
                self.position_mm = self.rotation_deg = 0.0
                self._reply(self._frame("ACK", seq))
        elif cmd == "CLR":
            self.state, self.fault_code = "I", proto.CODE_OK
            self._reply(self._frame("ACK", seq))
        else:
            self._reply(self._frame("ERR", seq, proto.CODE_UNKNOWN_COMMAND, f"unknown {cmd}"))

    def _start_motion(self, frame: proto.Frame) -> None:
        seq, key = frame.seq, _cache_key(frame)
        try:
            amount, motor_ms = frame.float_field(0), frame.float_field(1)
            valid = math.isfinite(amount) and 0 <= motor_ms <= 600_000
        except ChecksumError:
            amount = motor_ms = 0.0
            valid = False
        if self.state == "F":
            self._reply(self._frame("ERR", seq, proto.CODE_FAULT_STATE, "fault latched"), key)
        elif self._motion is not None:
            self._reply(self._frame("ERR", seq, proto.CODE_BUSY, "motor running"), key)
        elif not valid:
            self._reply(self._frame("ERR", seq, proto.CODE_BAD_ARGUMENT, "bad amount or ms"), key)
        elif (why := self._limit_violation(frame.command, amount, motor_ms)) is not None:
            self.refused_limits += 1
            logger.warning("robot emulator refused %s seq %d: %s", frame.command, seq, why)
            self._reply(self._frame("ERR", seq, proto.CODE_LIMIT, why), key)
        else:
            self.executed += 1
            now = time.monotonic()
            motion = _Motion(
                key, seq, frame.command, amount, motor_ms, now, motor_ms / 1000.0 * self.time_scale
            )
            self._reply(
                self._frame("ACK", seq), key
            )  # sent before the motor runs, so mute_during_motion lets it pass
            self._motion = motion
            self._tick(now)

    def _reply(self, frame: bytes, cache_key: tuple[object, ...] | None = None) -> None:
        if cache_key is not None:
            self._cache[cache_key] = frame
            self._cache.move_to_end(cache_key)
            while len(self._cache) > 64:
                self._cache.popitem(last=False)
        if self.mute or (self.mute_during_motion and self._motion is not None):
            return
        if self.drop_next > 0:
            self.drop_next -= 1
            return
        if self.garble_next > 0:
            self.garble_next -= 1
            self.replies_garbled += 1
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


def _cache_key(frame: proto.Frame) -> tuple[object, ...]:
    """What a resend of ``frame`` repeats exactly: command, seq and every field."""
    return (frame.command, frame.seq, *frame.fields)
