"""A stand-in operator for console trials on the sim: the scripted controller, driving through the page.

:func:`kvd.sim.scripted.drive_to_target` reads the simulator's ground truth (where a person
would look at the live view) and decides each move; here every move goes out through a
``send`` function instead of ``platform.move``: the control link's ``move`` command, or a
sequence of key taps in a browser. So the moves take the path an operator's do (the
console's env step, the platform's guard, the trial record), which is what the MSC trials of
the efficiency comparison need when no person is at hand.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kvd.platform import Calibration, MotionReport

#: ``send(translation_mm, rotation_deg) -> report``: the console's move report (a dict with
#: ``translation_mm``, ``rotation_deg``, ``stalled``, ``refused``, ``motor_time_ms``).
Send = Callable[[float, float], dict[str, Any]]


class StopDriving(Exception):
    """Raised by a callback to end the drive early (e.g. the tip is in the branch)."""


class ConsoleWire:
    """What :func:`kvd.sim.scripted.drive_to_target` needs of a platform, with the moves sent
    through the console.

    Args:
        sim: The session's :class:`kvd.sim.SimPlatform` (ground truth, phantom, limits).
        send: Sends one move through the console and returns its report.
    """

    def __init__(self, sim: Any, send: Send) -> None:
        self.sim = sim
        self.send = send
        self.moves = 0

    @property
    def phantom(self) -> Any:
        return self.sim.phantom

    @property
    def rehearsal_platform(self) -> Any:
        """The sim itself: the scripted controller rehearses its moves there (and puts the
        sim back), then sends the chosen ones through the console."""
        return self.sim

    @property
    def calibration(self) -> Calibration:
        return self.sim.calibration

    @property
    def limits(self) -> Any:
        return self.sim.limits

    @property
    def accumulated_translation_mm(self) -> float:
        return float(self.sim.accumulated_translation_mm)

    def ground_truth(self) -> Any:
        return self.sim.ground_truth()

    def capture(self) -> Any:
        return self.sim.capture()

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        r = self.send(float(translation_mm), float(rotation_deg))
        self.moves += 1
        return MotionReport(
            commanded_translation_mm=float(translation_mm),
            commanded_rotation_deg=float(rotation_deg),
            translation_mm=float(r.get("translation_mm") or 0.0),
            rotation_deg=float(r.get("rotation_deg") or 0.0),
            push_time_ms=float(r.get("motor_time_ms") or 0.0),
            rotate_time_ms=0.0,
            stalled=bool(r.get("stalled")),
            refused=bool(r.get("refused")),
            message=str(r.get("message") or ""),
        )


def drive(
    sim: Any,
    target: str,
    send: Send,
    *,
    on_step: Callable[[int, MotionReport, float], None] | None = None,
    config: Any = None,
) -> tuple[Any, int]:
    """Drive the console's running manual trial toward ``target`` with the scripted controller.

    Args:
        sim: The session's sim platform.
        target: LSA, LCA or BCA.
        send: Sends one move through the console (see :data:`Send`).
        on_step: ``(step, report, distance_mm)`` after each move; raise :class:`StopDriving`
            to end early.
        config: A :class:`kvd.sim.scripted.ScriptedConfig`.

    Returns:
        ``(ScriptedResult or None when stopped early, moves sent)``.
    """
    from kvd.sim.scripted import drive_to_target

    wire = ConsoleWire(sim, send)
    try:
        return drive_to_target(wire, target, config, on_step=on_step), wire.moves
    except StopDriving:
        return None, wire.moves
