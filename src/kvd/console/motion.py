"""The console's platform wrapper: moves cut into short chunks so STOP acts at once, paced on the sim.

Every move of the console (operator increments, policy steps, retraction) goes through
:class:`StoppablePlatform`, wrapped around the session's platform. It does not replace the
platform's safety guard: each chunk is a plain ``Platform.move`` of the wrapped platform,
checked by its per-step limits and movement range, and a move that would leave the range is
handed over whole, so the guard refuses it whole (as Algorithm 1 expects) instead of
executing the part that still fits.

Why chunks: a serial robot's move blocks until the motor is done (about 1.2 s for the
paper's S = 20 mm with the default motor), and its driver is not made to be interrupted from
another thread. Cut into chunks of ``chunk_mm`` / ``chunk_deg`` (rotation first, then
translation, as ``Platform.move`` does it), a STOP waits at most one chunk's motor time.
On the sim, ``time_scale`` sleeps each chunk's motor time, so the simulated bench takes the
robot's time and the console's wall times mean what they mean on the bench.

A STOP ends every motion: the move in progress after its chunk, and everything after it
until the session clears the interrupt (the operator's next command): a move then returns at
once, ``interrupted``, so a retraction (``kvd.evaluation.retract``, which ends on an
interrupted move) stops too. A reset retracts through the same chunks before it resets the
wrapped platform, so the retraction before a trial stops as well.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

from kvd.evaluation.rollout import retract
from kvd.platform import MotionReport, Platform, PlatformWrapper
from kvd.robot import ActionLimits


@dataclass(frozen=True)
class ChunkConfig:
    """How the console cuts and paces moves.

    Attributes:
        chunk_mm: Largest translation of one chunk; 0 sends translations whole.
        chunk_deg: Largest rotation of one chunk; 0 sends rotations whole.
        time_scale: Sleep ``time_scale`` x the motor time after each chunk (the sim: 1 takes
            the robot's time, 0 runs as fast as the physics); a real bench takes its own time
            and uses 0.
    """

    chunk_mm: float = 2.0
    chunk_deg: float = 10.0
    time_scale: float = 0.0

    def __post_init__(self) -> None:
        for name in ("chunk_mm", "chunk_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 100):
                raise ValueError(f"ChunkConfig.{name} must be in [0, 100] (0: whole), got {v!r}")
        if not (math.isfinite(self.time_scale) and 0 <= self.time_scale <= 100):
            raise ValueError(f"ChunkConfig.time_scale must be in [0, 100], got {self.time_scale!r}")


def _pieces(total: float, chunk: float) -> list[float]:
    """``total`` cut into equal pieces of at most ``chunk`` (``[total]`` for chunk 0)."""
    if total == 0.0:
        return []
    if chunk <= 0 or abs(total) <= chunk:
        return [total]
    n = math.ceil(abs(total) / chunk - 1e-9)
    return [total / n] * n


def combine_reports(
    translation_mm: float,
    rotation_deg: float,
    parts: list[MotionReport],
    note: str = "",
    *,
    interrupted: bool = False,
) -> MotionReport:
    """One :class:`MotionReport` of a move executed as ``parts`` (executed amounts, motor times
    and tip advance summed; stalled if any part stalled; refused only if nothing ran;
    interrupted if a STOP ended it or any part)."""
    if not parts:
        return MotionReport(
            translation_mm, rotation_deg, 0.0, 0.0, 0.0, 0.0, message=note, interrupted=interrupted
        )
    refused = all(p.refused for p in parts)
    messages = [m for m in dict.fromkeys(p.message for p in parts) if m]
    if note:
        messages.append(note)
    advances = [p.tip_advance_mm for p in parts]
    extra: dict[str, float] = {}
    for p in parts:
        for k, v in p.extra.items():
            extra[k] = max(extra.get(k, -math.inf), float(v))
    extra["chunks"] = float(len(parts))
    return MotionReport(
        commanded_translation_mm=translation_mm,
        commanded_rotation_deg=rotation_deg,
        translation_mm=float(sum(p.translation_mm for p in parts)),
        rotation_deg=float(sum(p.rotation_deg for p in parts)),
        push_time_ms=float(sum(p.push_time_ms for p in parts)),
        rotate_time_ms=float(sum(p.rotate_time_ms for p in parts)),
        stalled=any(p.stalled for p in parts),
        tip_advance_mm=None if any(a is None for a in advances) else float(sum(advances)),  # type: ignore[arg-type]
        refused=refused,
        message="; ".join(messages),
        extra=extra,
        interrupted=interrupted or any(p.interrupted for p in parts),
    )


class MotionStopped(RuntimeError):
    """A STOP came before a reset's retraction was done; nothing more moved."""


class StoppablePlatform(PlatformWrapper):
    """A :class:`Platform` whose moves stop at the next chunk once ``interrupt`` is set.

    While ``interrupt`` is set nothing moves at all: a move returns at once with
    ``interrupted`` set and nothing executed, so a loop of moves (a retraction) ends at the
    STOP instead of running on unpaced. The session clears it when the operator acts again.

    Args:
        inner: The session's platform (sim or bench).
        limits: The movement range the console works in (the env's, which is the platform's).
        config: Chunk sizes and pacing.
        interrupt: Set by STOP (or a take-over) from another thread; the move in progress
            ends after its current chunk, and its report says how much was done.
        on_chunk: Called after every chunk but the last (the live view takes a frame).
    """

    def __init__(
        self,
        inner: Platform,
        limits: ActionLimits,
        config: ChunkConfig | None = None,
        *,
        interrupt: threading.Event | None = None,
        on_chunk: Callable[[], None] | None = None,
    ) -> None:
        super().__init__(inner)
        self.limits = limits
        self.config = config or ChunkConfig()
        self.interrupt = interrupt or threading.Event()
        self.on_chunk = on_chunk
        self.rotation_deg = 0.0  # executed rotation since the last reset (readout)
        self.last_report: MotionReport | None = None  # of the last move (the session reads it)

    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        """Retract what is inserted, chunk by chunk (a STOP ends it), then reset the wrapped
        platform (which on the bench has nothing left to retract).

        Raises:
            MotionStopped: A STOP came before or during the retraction.
        """
        if self.interrupt.is_set():
            raise MotionStopped("STOP: the reset did not start")
        if abs(self.inner.accumulated_translation_mm) > 1e-6:
            r = retract(self, self.limits.max_translation_mm)
            if r.interrupted:
                raise MotionStopped(
                    f"STOP during the retraction of the reset ({r.remaining_mm:+.1f} mm left)"
                )
        self.inner.reset(seed, rotation_deg=rotation_deg)
        self.rotation_deg = rotation_deg

    def _wait(self, report: MotionReport) -> bool:
        """Pace one chunk; True when STOP came (during the wait or before)."""
        scale = self.config.time_scale
        if scale > 0 and report.motor_time_ms > 0:
            return self.interrupt.wait(scale * report.motor_time_ms / 1000.0)
        return self.interrupt.is_set()

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Rotate then translate, chunk by chunk, until done or interrupted.

        A move whose translation would leave the movement range goes to the wrapped platform
        whole: its guard refuses it and nothing moves. While ``interrupt`` is set, nothing
        moves and the report says ``interrupted``.
        """
        report = self._move(float(translation_mm), float(rotation_deg))
        self.last_report = report
        return report

    def _move(self, t: float, r: float) -> MotionReport:
        if self.interrupt.is_set():
            return MotionReport(
                t, r, 0.0, 0.0, 0.0, 0.0, interrupted=True, message="not started: STOP"
            )
        if not (math.isfinite(t) and math.isfinite(r)):
            return self.inner.move(t, r)  # the platform's own error for a bad command
        if not self.limits.in_range(self.inner.accumulated_translation_mm + t):
            return self.inner.move(t, r)
        cfg = self.config
        steps = [(0.0, p) for p in _pieces(r, cfg.chunk_deg)]
        steps += [(p, 0.0) for p in _pieces(t, cfg.chunk_mm)]
        if not steps:
            return self.inner.move(0.0, 0.0)
        parts: list[MotionReport] = []
        note, stopped = "", False
        for i, (ct, cr) in enumerate(steps):
            report = self.inner.move(ct, cr)
            parts.append(report)
            self.rotation_deg += report.rotation_deg
            if report.refused:
                break
            stopped = self._wait(report) or report.interrupted
            if stopped:
                if i < len(steps) - 1:
                    note = (
                        f"stopped after {sum(p.translation_mm for p in parts):+.1f} of "
                        f"{t:+.1f} mm, {sum(p.rotation_deg for p in parts):+.0f} of {r:+.0f} deg"
                    )
                break
            if i < len(steps) - 1 and self.on_chunk is not None:
                self.on_chunk()
        if len(parts) == 1 and not note:
            return dataclasses.replace(parts[0], interrupted=True) if stopped else parts[0]
        return combine_reports(t, r, parts, note, interrupted=stopped)
