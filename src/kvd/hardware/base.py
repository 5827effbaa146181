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

from kvd.hardware.errors import SafetyLimitError
from kvd.platform import MotionReport
from kvd.robot import ActionLimits

logger = logging.getLogger("kvd.hardware")

# Float round-off on actions scaled from [-1, 1] must not trip the per-step limit.
_STEP_TOLERANCE = 1e-9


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

    Implementations check every command with a :class:`SafetyGuard` before sending it, stop the
    motors on any error, and report what was executed.
    """

    guard: SafetyGuard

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

    def __enter__(self: _Driver) -> _Driver:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()
