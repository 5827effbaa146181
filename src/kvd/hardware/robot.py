"""Serial driver of the custom feeding robot (push-pull + rotation motor) over the KVD2 / KVD1 frames."""

from __future__ import annotations

import math
import secrets
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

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
    ChecksumError,
    HardwareError,
    PortNotFoundError,
    ReplyTimeoutError,
    RobotFaultError,
)
from kvd.platform import MotionReport
from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms

PYSERIAL_HINT = 'pip install "kvd[bench]"  (or: pip install "pyserial>=3.5")'
_STATES = {"I": "idle", "M": "moving", "F": "fault"}


@dataclass(frozen=True)
class RobotConfig:
    """Serial link and motor parameters of the feeding robot.

    Attributes:
        port: Serial device, e.g. ``/dev/ttyUSB0`` or ``COM3`` (an emulator prints its pty).
        baud: Baud rate.
        motor: rpm, reduction ratio d, wheel radius r, correction eps, gear ratio c.
        reply_timeout_ms: Longest wait for an ACK / STAT / PONG reply.
        done_margin_ms: Extra time past the motor time before a missing DONE is an error.
        poll_interval_ms: Period of the STAT heartbeat polls sent while a motor runs.
        watchdog_ms: During a motion, no valid reply for this long stops the motors.
        retries: Resends of a command whose reply was garbled or lost before giving up.
        protocol: Frame version the firmware speaks: ``"KVD2"`` (CRC-16, the default) or
            ``"KVD1"`` (CRC-8, firmware from before KVD2).
    """

    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    motor: MotorConfig = field(default_factory=MotorConfig)
    reply_timeout_ms: float = 200.0
    done_margin_ms: float = 500.0
    poll_interval_ms: float = 50.0
    watchdog_ms: float = 300.0
    retries: int = 1
    protocol: str = proto.DEFAULT_VERSION

    def __post_init__(self) -> None:
        if self.protocol not in proto.VERSIONS:
            raise ValueError(
                f"RobotConfig.protocol must be one of {proto.VERSIONS}, got {self.protocol!r}"
            )
        if not self.port:
            raise ValueError("RobotConfig.port must be a non-empty device path")
        if not 300 <= self.baud <= 4_000_000:
            raise ValueError(f"RobotConfig.baud must be in [300, 4000000], got {self.baud}")
        for name, low, high in (
            ("reply_timeout_ms", 1.0, 60_000.0),
            ("done_margin_ms", 0.0, 60_000.0),
            ("poll_interval_ms", 1.0, 10_000.0),
            ("watchdog_ms", 1.0, 60_000.0),
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ValueError(f"RobotConfig.{name} must be in [{low}, {high}], got {value!r}")
        if self.watchdog_ms <= self.poll_interval_ms:
            raise ValueError(
                f"RobotConfig.watchdog_ms ({self.watchdog_ms}) must exceed poll_interval_ms "
                f"({self.poll_interval_ms}), or every heartbeat would look late"
            )
        if not 0 <= self.retries <= 5:
            raise ValueError(f"RobotConfig.retries must be in [0, 5], got {self.retries}")


def wheel_correction_from_measurement(
    commanded_mm: float, measured_mm: float, motor: MotorConfig
) -> float:
    """The correction eps that makes T_P match a measured move.

    The robot ran the push-pull motor for T_P(commanded) computed with the current eps, so the
    wire moved ``measured = commanded (r + eps_true) / (r + eps)``; solving for eps_true.

    Args:
        commanded_mm: Distance commanded (sign ignored), > 0.
        measured_mm: Distance the wire actually moved (by ruler or camera), > 0.
        motor: The motor config used for the commanded move.

    Returns:
        The new ``wheel_correction_mm``.
    """
    if not (math.isfinite(commanded_mm) and abs(commanded_mm) > 0):
        raise ValueError(f"commanded_mm must be a finite non-zero distance, got {commanded_mm!r}")
    if not (math.isfinite(measured_mm) and abs(measured_mm) > 0):
        raise ValueError(f"measured_mm must be a finite non-zero distance, got {measured_mm!r}")
    effective_radius = (motor.wheel_radius_mm + motor.wheel_correction_mm) * (
        abs(measured_mm) / abs(commanded_mm)
    )
    return effective_radius - motor.wheel_radius_mm


class SerialRobot(MotionDriver):
    """The feeding robot behind a serial port (pyserial), with safety checks and a watchdog.

    Every command waits for its ACK (resent ``retries`` times when garbled or lost); while a motor
    runs the host polls STAT every ``poll_interval_ms`` and stops the motors when no reply comes
    for ``watchdog_ms``. Any exception, Ctrl-C included, sends STOP before it propagates. Each
    connection starts its seqs at a random number, so a firmware that still holds replies of an
    earlier session cannot answer this one's commands from them.

    Args:
        config: Port, baud, motor parameters and timeouts.
        limits: As :class:`MotionDriver`.
        log: As :class:`MotionDriver`.
    """

    device_name = "robot"

    def __init__(
        self, config: RobotConfig, limits: ActionLimits | None = None, log: CommandLog | None = None
    ) -> None:
        super().__init__(limits, log)
        self.config = config
        self._serial: Any = None  # serial.Serial once connected (pyserial is optional)
        self._reader = proto.FrameReader(config.protocol)
        self.frames_sent = 0
        self._pending: deque[proto.Frame] = deque()
        self._seq = 0
        self.firmware = ""

    # -- link --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the port, PING the firmware, set the motor speeds, and zero the odometry if it
        reads zero; a non-zero odometry (the wire is in) is kept as the inserted length (see
        :meth:`zero_odometry`).

        Raises:
            PortNotFoundError: The port does not exist or cannot be opened.
            ReplyTimeoutError: The firmware does not answer.
        """
        try:
            import serial
        except ImportError as exc:  # optional dependency
            raise ImportError(f"the serial robot needs pyserial: {PYSERIAL_HINT}") from exc
        try:
            self._serial = serial.Serial(self.config.port, self.config.baud, timeout=0.005)
        except (serial.SerialException, OSError) as exc:
            raise PortNotFoundError(
                f"cannot open serial port {self.config.port!r} at {self.config.baud} baud: {exc}"
            ) from exc
        self._serial.reset_input_buffer()
        self._reader.clear()
        self._pending.clear()
        self._seq = secrets.randbelow(proto.MAX_SEQ)  # a fresh session: seqs from a random one
        self.log.record(self.device_name, "event", f"open {self.config.port}")
        pong = self._request("PING", (), {"PONG"})
        self.firmware = pong.fields[0] if pong.fields else ""
        motor = self.config.motor
        self._request("SPEED", (motor.push_rpm, motor.rotate_rpm), {"ACK"})
        if self._start_at_device_odometry():
            self._request("ZERO", (), {"ACK"})  # also the rotation and its round-off

    def zero_odometry(self) -> None:
        """The operator's confirmation that the wire is at the start: ZERO the firmware's
        odometry (and so its range [-d_b, d_f]) and the host's. The firmware refuses it while a
        motor runs (:class:`RobotFaultError`, code 3)."""
        self._require_link()
        self._request("ZERO", (), {"ACK"})
        self.guard.zero()
        self.log.record(self.device_name, "event", "odometry zeroed by the operator")

    def disconnect(self) -> None:
        """Stop the motors (best effort) and close the port."""
        if self._serial is None:
            return
        self.stop()
        try:
            self._serial.close()
        finally:
            self._serial = None
            self.log.record(self.device_name, "event", "close")

    @property
    def is_connected(self) -> bool:
        return self._serial is not None

    # -- commands ----------------------------------------------------------------------------
    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Rotate then translate, each as one timed motor run.

        Raises:
            SafetyLimitError: Refused before anything moved (step limits or range).
            ReplyTimeoutError, ChecksumError, RobotFaultError: The motors were stopped first.
        """
        self._require_link()
        self.guard.check(translation_mm, rotation_deg)
        motor = self.config.motor
        t_r = rotation_time_ms(rotation_deg, motor)
        t_p = translation_time_ms(translation_mm, motor)
        done_r = self._run_motor("ROT", rotation_deg, t_r) if rotation_deg != 0.0 else None
        rot_exec = rotation_deg if done_r is None else done_r[1]
        self.guard.commit(0.0, rot_exec)
        notes = []
        if done_r is not None and done_r[2] != proto.CODE_OK:
            notes.append(f"rotation stopped early (code {done_r[2]})")
        trans_exec = 0.0
        if translation_mm != 0.0 and not notes:
            try:
                done_p = self._run_motor("MOVE", translation_mm, t_p)
            except BaseException:
                # The motion was cut short (error, Ctrl-C) after the wire may have moved:
                # book what the robot's odometry says, so a retraction brings it home.
                self._book_from_odometry()
                raise
            trans_exec = done_p[1]
            if done_p[2] != proto.CODE_OK:
                notes.append(f"translation stopped early (code {done_p[2]})")
        self.guard.commit(trans_exec, 0.0)
        return MotionReport(
            commanded_translation_mm=translation_mm,
            commanded_rotation_deg=rotation_deg,
            translation_mm=trans_exec,
            rotation_deg=rot_exec,
            push_time_ms=t_p,
            rotate_time_ms=t_r,
            stalled=bool(notes),
            message="; ".join(notes),
        )

    def stop(self) -> bool:
        """Send STOP and wait briefly for its ACK; never raises."""
        if self._serial is None:
            return False
        for _ in range(self.config.retries + 1):
            try:
                seq = self._next_seq()
                self._write(self._frame("STOP", seq))
                self._await(seq, {"ACK"}, self.config.reply_timeout_ms)
                return True
            except Exception as exc:  # stop is the last line of defence: log, try again
                logger.warning("STOP not acknowledged: %s", exc)
        return False

    def status(self) -> DriverStatus:
        """Query state, odometry and fault code."""
        self._require_link()
        return self._parse_status(self._request("STAT", (), {"STAT"}))

    def clear_fault(self) -> None:
        """Clear a latched fault on the robot (after the cause was fixed)."""
        self._require_link()
        self._request("CLR", (), {"ACK"})

    def home(self) -> MotionReport:
        """Retract by the accumulated translation, in steps of at most S, and zero the range."""
        self._require_link()
        step = self.guard.limits.max_translation_mm
        total_mm = 0.0
        while abs(self.guard.accumulated_translation_mm) > 1e-6:
            chunk = -math.copysign(
                min(step, abs(self.guard.accumulated_translation_mm)),
                self.guard.accumulated_translation_mm,
            )
            report = self.move(chunk, 0.0)
            total_mm += report.translation_mm
            if report.translation_mm == 0.0:
                raise RobotFaultError("home: the robot executed no translation; stopping")
        self._request("ZERO", (), {"ACK"})
        self.guard.zero()
        return MotionReport(
            0.0, 0.0, total_mm, 0.0, translation_time_ms(total_mm, self.config.motor), 0.0
        )

    def calibrate_wheel_correction(
        self,
        commanded_mm: float,
        measure: Callable[[MotionReport], float],
        *,
        return_back: bool = True,
    ) -> float:
        """Measure eps: push ``commanded_mm``, ask ``measure`` how far the wire really moved.

        Args:
            commanded_mm: Distance to command, within S and the movement range.
            measure: Called with the move's report, returns the measured distance in mm (from a
                ruler reading typed by the user, or from the camera).
            return_back: Pull the same motor time back afterwards.

        Returns:
            The corrected ``wheel_correction_mm``; the driver's config is not changed.
        """
        report = self.move(commanded_mm, 0.0)
        measured_mm = float(measure(report))
        if return_back:
            self.move(-report.translation_mm, 0.0)
        return wheel_correction_from_measurement(
            report.translation_mm, measured_mm, self.config.motor
        )

    # -- internals ---------------------------------------------------------------------------
    def _require_link(self) -> None:
        if self._serial is None:
            raise HardwareError("robot is not connected: call connect() first")

    def _next_seq(self) -> int:
        self._seq = self._seq % proto.MAX_SEQ + 1  # 0 is reserved for unsolicited NAKs
        return self._seq

    def _frame(self, command: str, seq: int, *fields: object) -> bytes:
        return proto.encode_frame(command, seq, *fields, version=self.config.protocol)

    def _write(self, frame: bytes) -> None:
        assert self._serial is not None
        with defer_sigint():
            self._serial.write(frame)
            self._serial.flush()
        self.frames_sent += 1
        self.log.record(self.device_name, "tx", frame.decode("ascii", "replace"))

    def _read_frames(self, timeout_s: float) -> None:
        """Read what arrives within ``timeout_s`` into the pending queue (garbage is logged)."""
        assert self._serial is not None
        end = time.monotonic() + timeout_s
        while True:
            data = self._serial.read(1)
            if data:
                data += self._serial.read(self._serial.in_waiting)
                for item in self._reader.feed(data):
                    if isinstance(item, ChecksumError):
                        self.log.record(self.device_name, "rx", str(item), error="checksum")
                        self._pending.append(proto.Frame("GARBLED", 0, (str(item),)))
                    else:
                        self.log.record(self.device_name, "rx", item.encode().decode())
                        self._pending.append(item)
                return
            if time.monotonic() >= end:
                return

    def _await(self, seq: int, expect: set[str], timeout_ms: float) -> proto.Frame:
        """The reply to ``seq`` with a command in ``expect``; ERR raises RobotFaultError."""
        deadline = time.monotonic() + timeout_ms / 1000.0
        nak = None
        while True:
            while self._pending:
                frame = self._pending.popleft()
                if frame.command == "GARBLED":
                    raise ChecksumError(
                        f"garbled reply while waiting for seq {seq}: {frame.fields}"
                    )
                if frame.command == "NAK":
                    # The firmware could not decode a frame: this command, or (one burst of
                    # line noise can cut a frame in two) the previous try of it. Its seq is 0,
                    # so wait for the real reply; none in time means this one was lost.
                    nak = frame
                    continue
                if frame.seq != seq:
                    continue  # a late reply to an earlier command
                if frame.command == "ERR":
                    code = frame.int_field(0) if frame.fields else 0
                    text = frame.fields[1] if len(frame.fields) > 1 else ""
                    raise RobotFaultError(f"robot fault {code}: {text}", code)
                if frame.command in expect:
                    return frame
            remaining = deadline - time.monotonic()
            if remaining <= 0 and nak is not None:
                raise ChecksumError(f"the robot could not decode seq {seq} (NAK {nak.fields})")
            if remaining <= 0:
                raise ReplyTimeoutError(
                    f"no {'/'.join(sorted(expect))} reply to seq {seq} within {timeout_ms:.0f} ms"
                )
            self._read_frames(min(remaining, 0.02))

    def _request(
        self,
        command: str,
        fields: tuple[object, ...],
        expect: set[str],
        seq: int | None = None,
        stop_on_error: bool = True,
    ) -> proto.Frame:
        """Send one command, resend it (same seq, so the firmware does not redo it) on a
        garbled or missing reply, then stop the motors and raise."""
        seq = self._next_seq() if seq is None else seq
        frame = self._frame(command, seq, *fields)
        error: HardwareError | None = None
        for attempt in range(self.config.retries + 1):
            try:
                self._write(frame)
                return self._await(seq, expect, self.config.reply_timeout_ms)
            except (ChecksumError, ReplyTimeoutError) as exc:
                error = exc
                self.log.record(self.device_name, "event", f"retry {attempt + 1}: {exc}")
            except BaseException:
                if stop_on_error:
                    self.stop()
                raise
        if stop_on_error:
            self.stop()
        assert error is not None
        raise type(error)(
            f"{command} seq {seq}: {error} (after {self.config.retries + 1} tries; motors stopped)"
        )

    def _run_motor(self, command: str, amount: float, motor_ms: float) -> tuple[float, float, int]:
        """Run one motor for ``motor_ms``; returns (elapsed_ms, executed amount, stop code).

        Raises:
            ReplyMismatchError: The DONE reports an amount this command cannot have made.
        """
        seq = self._next_seq()
        try:
            reply = self._request(
                command, (float(amount), float(motor_ms)), {"ACK", "DONE"}, seq, stop_on_error=False
            )
            if reply.command == "DONE":  # a resend after a lost ACK can be answered by DONE
                done = reply.float_field(0), reply.float_field(1), reply.int_field(2)
            else:
                done = self._await_done(seq, command, amount, motor_ms)
            check_executed(f"{command} seq {seq}", amount, done[1])
            return done
        except BaseException:
            self.stop()
            raise

    def _await_done(
        self, seq: int, command: str, amount: float, motor_ms: float
    ) -> tuple[float, float, int]:
        cfg = self.config
        now = time.monotonic()
        deadline = now + (motor_ms + cfg.done_margin_ms) / 1000.0
        last_rx = now
        next_poll = now + cfg.poll_interval_ms / 1000.0
        resent = False
        # The ACK may already have been followed by DONE: look at what is buffered first.
        self._pending.appendleft(proto.Frame("ACK", seq))
        while True:
            while self._pending:
                frame = self._pending.popleft()
                if frame.command == "GARBLED":
                    continue  # does not count as a sign of life
                last_rx = time.monotonic()
                if frame.seq == seq and frame.command == "DONE":
                    return frame.float_field(0), frame.float_field(1), frame.int_field(2)
                if frame.seq == seq and frame.command == "ERR":
                    code = frame.int_field(0) if frame.fields else 0
                    raise RobotFaultError(
                        f"robot fault {code} during {command}: "
                        f"{frame.fields[1] if len(frame.fields) > 1 else ''}",
                        code,
                    )
                if frame.command == "STAT" and frame.fields and frame.fields[0] != "M":
                    if frame.fields[0] == "F":
                        raise RobotFaultError(
                            f"robot in fault state during {command}", frame.int_field(3)
                        )
                    if not resent:
                        # Motor idle but no DONE seen (garbled or lost): the same seq makes the
                        # firmware repeat its cached DONE instead of moving again.
                        resent = True
                        self._write(self._frame(command, seq, float(amount), float(motor_ms)))
            now = time.monotonic()
            if now - last_rx > cfg.watchdog_ms / 1000.0:
                raise ReplyTimeoutError(
                    f"watchdog: no reply for {cfg.watchdog_ms:.0f} ms during {command} seq {seq}; motors stopped"
                )
            if now > deadline:
                raise ReplyTimeoutError(
                    f"no DONE for {command} seq {seq} within {motor_ms + cfg.done_margin_ms:.0f} ms; motors stopped"
                )
            if now >= next_poll:
                self._write(self._frame("STAT", self._next_seq()))
                next_poll = now + cfg.poll_interval_ms / 1000.0
            self._read_frames(min(0.01, max(0.0, next_poll - now)))

    @staticmethod
    def _parse_status(frame: proto.Frame) -> DriverStatus:
        return DriverStatus(
            state=_STATES.get(frame.fields[0] if frame.fields else "", "unknown"),
            position_mm=frame.float_field(1),
            rotation_deg=frame.float_field(2),
            fault_code=frame.int_field(3),
        )
