"""Shared pieces of the bench drivers: the motion-driver ABC, safety guard, command log, SIGINT deferral."""

from __future__ import annotations

import abc
import contextlib
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from kvd.hardware.errors import ReplyMismatchError, SafetyLimitError
from kvd.platform import MotionReport
from kvd.robot import ActionLimits

logger = logging.getLogger("kvd.hardware")

# Float round-off on actions scaled from [-1, 1] must not trip the per-step limit.
_STEP_TOLERANCE = 1e-9
#: Devices report mm and deg with 3 decimals: amounts this close count as equal.
REPORTED_RESOLUTION = 5e-3
#: How much (fraction of the command) an executed amount may exceed it (encoder overshoot).
EXECUTED_TOLERANCE = 0.05


def check_executed(what: str, commanded: float, executed: float) -> None:
    """Refuse a reply whose executed amount its command cannot have made.

    A motor run for a command moves at most that far, in its direction: an executed amount of
    the other sign, or beyond ``commanded`` by more than :data:`EXECUTED_TOLERANCE` (plus the
    3-decimal rounding), answers another command (a stale retry cache of an earlier session,
    a misrouted or forged reply).

    Raises:
        ReplyMismatchError: Names the command, both amounts and why.
    """
    slack = REPORTED_RESOLUTION + EXECUTED_TOLERANCE * abs(commanded)
    if not math.isfinite(executed):
        why = "is not finite"
    elif abs(executed) > REPORTED_RESOLUTION and executed * commanded <= 0:
        why = "has the other sign" if commanded else "moved on a zero command"
    elif abs(executed) > abs(commanded) + slack:
        why = "exceeds the command"
    else:
        return
    raise ReplyMismatchError(
        f"{what}: the device reports {executed:+.3f} executed for {commanded:+.3f} commanded, "
        f"which {why}: the reply answers another command; not booked, motors stopped"
    )


class SafetyGuard:
    """Checks every command against the per-step limits (S, R) and the range [-d_b, d_f].

    It refuses, never clips: a command outside the limits raises :class:`SafetyLimitError`
    before anything is sent to the device.

    Args:
        limits: The paper's S, R, d_f, d_b.
    """

    def __init__(self, limits: ActionLimits) -> None:
        self.limits = limits
        self.accumulated_translation_mm = 0.0
        self.accumulated_rotation_deg = 0.0

    def check_step(self, translation_mm: float, rotation_deg: float) -> None:
        """Raise ``SafetyLimitError(kind="step")`` when one step exceeds S or R or is not finite."""
        if not (math.isfinite(translation_mm) and math.isfinite(rotation_deg)):
            raise SafetyLimitError(
                f"refused: non-finite command ({translation_mm!r} mm, {rotation_deg!r} deg)", "step"
            )
        s = self.limits.max_translation_mm
        if abs(translation_mm) > s + _STEP_TOLERANCE:
            raise SafetyLimitError(
                f"refused: translation {translation_mm:.3f} mm exceeds the per-step limit S = {s} mm",
                "step",
            )
        r = self.limits.max_rotation_deg
        if abs(rotation_deg) > r + _STEP_TOLERANCE:
            raise SafetyLimitError(
                f"refused: rotation {rotation_deg:.3f} deg exceeds the per-step limit R = {r} deg",
                "step",
            )

    def check_range(self, translation_mm: float) -> None:
        """Raise ``SafetyLimitError(kind="range")`` when the move would leave [-d_b, d_f]."""
        after = self.accumulated_translation_mm + translation_mm
        if not self.limits.in_range(after):
            raise SafetyLimitError(
                f"refused: accumulated translation would be {after:.3f} mm, outside "
                f"[-{self.limits.backward_range_mm}, {self.limits.forward_range_mm}] mm "
                f"(now {self.accumulated_translation_mm:.3f} mm)",
                "range",
            )

    def check(self, translation_mm: float, rotation_deg: float) -> None:
        """Per-step limits first, then the movement range."""
        self.check_step(translation_mm, rotation_deg)
        self.check_range(translation_mm)

    def commit(self, translation_mm: float, rotation_deg: float) -> None:
        """Book what the device reported as executed."""
        self.accumulated_translation_mm += translation_mm
        self.accumulated_rotation_deg += rotation_deg

    def zero(self) -> None:
        """Make the current position the start (after a reset)."""
        self.accumulated_translation_mm = 0.0
        self.accumulated_rotation_deg = 0.0


class CommandLog:
    """Logs every command and reply to the ``kvd.hardware`` logger and, optionally, a JSONL file.

    Args:
        path: JSONL file to append to, or None for logger only.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else None
        self._lock = threading.Lock()
        self._file = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("a", encoding="utf-8")

    def record(self, device: str, direction: str, payload: str, **extra: Any) -> None:
        """One entry; ``direction`` is ``"tx"``, ``"rx"`` or ``"event"``."""
        logger.debug("%s %s %s %s", device, direction, payload.rstrip(), extra or "")
        if self._file is None:
            return
        entry = {
            "t_s": time.time(),
            "device": device,
            "dir": direction,
            "payload": payload.rstrip(),
        }
        entry.update(extra)
        with self._lock:
            self._file.write(json.dumps(entry) + "\n")
            self._file.flush()

    def close(self) -> None:
        """Close the JSONL file."""
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


@contextlib.contextmanager
def defer_sigint() -> Iterator[None]:
    """Hold back Ctrl-C while a frame is being written, then raise it afterwards.

    A KeyboardInterrupt in the middle of a write could leave half a frame on the wire; deferring
    it to the end of the block means the caller's ``except`` can always send a clean STOP.
    Only the main thread can own signal handlers; elsewhere this is a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[object] = []
    previous = signal.signal(signal.SIGINT, lambda *args: received.append(args))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received:
            raise KeyboardInterrupt


@dataclass(frozen=True)
class DriverStatus:
    """What a motion driver reports about itself.

    Attributes:
        state: ``"idle"``, ``"moving"`` or ``"fault"``.
        position_mm: Device odometry of the push-pull axis.
        rotation_deg: Device odometry of the rotation axis.
        fault_code: 0 when healthy (codes in docs/bench_protocol.md).
    """

    state: str
    position_mm: float
    rotation_deg: float
    fault_code: int = 0


_Driver = TypeVar("_Driver", bound="MotionDriver")


class MotionDriver(abc.ABC):
    """A device that moves the wire: the serial robot or the master-slave console.

    Implementations check every command with a :class:`SafetyGuard` before sending it, check
    every executed amount the device reports against its command (:func:`check_executed`),
    stop the motors on any error, and report what was executed.

    Args:
        limits: Per-step limits S, R and movement range [-d_b, d_f] (default: the paper's).
        log: Where to log commands and replies (default: the ``kvd.hardware`` logger only).
    """

    device_name = "device"

    def __init__(self, limits: ActionLimits | None = None, log: CommandLog | None = None) -> None:
        self.guard = SafetyGuard(limits or ActionLimits())
        self.log = log or CommandLog()

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the link and check the device answers."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Stop the motors (best effort) and close the link."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether the link is open."""

    @abc.abstractmethod
    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Rotate, then translate; raise :class:`SafetyLimitError` before moving if refused."""

    @abc.abstractmethod
    def stop(self) -> bool:
        """Stop both motors now; never raises. Returns whether the device acknowledged."""

    @abc.abstractmethod
    def status(self) -> DriverStatus:
        """Query the device state."""

    @property
    def accumulated_translation_mm(self) -> float:
        """Signed sum of executed translations since connect or the last :meth:`zero`."""
        return self.guard.accumulated_translation_mm

    @property
    def accumulated_rotation_deg(self) -> float:
        """Signed sum of executed rotations since connect or the last :meth:`zero`."""
        return self.guard.accumulated_rotation_deg

    def zero(self) -> None:
        """Make the current position the start of the movement range."""
        self.guard.zero()

    def _start_at_device_odometry(self) -> bool:
        """After connecting: start the host's range where the device's odometry says the wire
        is, never silently at zero.

        A device whose odometry is not zero has moved the wire since it was zeroed (a run that
        crashed at +50 mm): zeroing it would shift the device's own range [-d_b, d_f] by that
        much. The host keeps the odometry instead, so the next reset retracts to the true
        start; the operator zeroes it only after checking the wire (``zero_odometry``).

        Returns:
            Whether the odometry reads zero (to the reported 3 decimals).
        """
        position_mm = self.status().position_mm
        self.guard.zero()
        if abs(position_mm) <= REPORTED_RESOLUTION:
            return True
        self.guard.accumulated_translation_mm = position_mm
        text = (
            f"the {self.device_name}'s odometry reads {position_mm:+.3f} mm, not 0: kept as the "
            "inserted length (a reset retracts it); zero it only after checking that the wire "
            "is at the start"
        )
        logger.warning(text)
        self.log.record(self.device_name, "event", text)
        return False

    def _book_from_odometry(self) -> None:
        """Set the accumulated translation to the device's odometry (after a motion cut short,
        or a reply that was not booked); best effort."""
        try:
            position_mm = self.status().position_mm
        except Exception as exc:  # the link may be what failed: keep the host's count
            logger.warning("could not read the odometry after an interrupted move: %s", exc)
            return
        self.guard.commit(position_mm - self.guard.accumulated_translation_mm, 0.0)

    def __enter__(self: _Driver) -> _Driver:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
