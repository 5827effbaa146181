"""A stand-in operator for console trials on the sim: the scripted controller, driving through the page.

:func:`kvd.experts.scripted.drive_to_target` reads the simulator's ground truth (where a person
would look at the live view) and decides each move; here every move goes out through a
``send`` function instead of ``platform.move``: the control link's ``move`` command, or a
sequence of key taps in a browser. So the moves take the path an operator's do (the
console's env step, the platform's guard, the trial record), which is what the MSC trials of
the efficiency comparison need when no person is at hand.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kvd.experts.scripted import RelayedWire as ConsoleWire
from kvd.experts.scripted import Send, StopDriving, drive_to_target
from kvd.platform import MotionReport

__all__ = ["ConsoleWire", "Send", "StopDriving", "drive"]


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
        config: A :class:`kvd.experts.scripted.ScriptedConfig`.

    Returns:
        ``(ScriptedResult or None when stopped early, moves sent)``.
    """
    wire = ConsoleWire(sim, send)
    try:
        return drive_to_target(wire, target, config, on_step=on_step), wire.moves
    except StopDriving:
        return None, wire.moves
