"""The knowledge state vector as a registry of named observables, each defined once.

An observable computes a few entries from what the knowledge stage knows at a step (tip, path,
target, the robot's own counts; :class:`StateView`). ``ObservationConfig.state_features`` picks
observables by name; the state vector is their entries in that order, each scaled to roughly
[-1, 1] and clipped to :data:`STATE_BOUND`. To add a state feature: one entry in
:data:`OBSERVABLES` and a test (``tests/envs/test_observables.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Every state entry is clipped to +-this.
STATE_BOUND = 5.0
#: How far past the path point nearest the tip the ``path_ahead`` observable looks (mm).
PATH_AHEAD_MM = (20.0, 40.0)


@dataclass(frozen=True)
class StateView:
    """What an observable may read at a step (frame px unless the name says otherwise).

    Attributes:
        tip_px: The tracked tip.
        tip_delta_px: Tip displacement of the last step.
        target_px: The episode's target.
        path_px: The BDA-star path planned at reset, start to target.
        path_index: Index of the path point nearest the tip.
        frame_size_px: (width, height) of the frame.
        mm_per_px: Frame calibration.
        remaining_px: The way left (``TaskConfig.remaining``), full-res px.
        remaining_total_px: The way left at reset, full-res px.
        accumulated_mm: Translation executed since reset.
        forward_range_mm: d_f.
        backward_range_mm: d_b.
        max_translation_mm: S.
        last_action: The last action, [-1, 1]^2.
        steps: Steps taken.
        max_episode_steps: T.
        lookahead_mm: How far along the path ``path_dir`` looks.
        heading: Where the tip points (``needs: heading``).
        slack_mm: Fed wire that did not bring the tip closer (``needs: slack``).
    """

    tip_px: np.ndarray
    tip_delta_px: np.ndarray
    target_px: np.ndarray
    path_px: np.ndarray
    path_index: int
    frame_size_px: np.ndarray
    mm_per_px: float
    remaining_px: float
    remaining_total_px: float
    accumulated_mm: float
    forward_range_mm: float
    backward_range_mm: float
    max_translation_mm: float
    last_action: np.ndarray
    steps: int
    max_episode_steps: int
    lookahead_mm: float
    heading: np.ndarray = field(default_factory=lambda: np.zeros(2))
    slack_mm: float = 0.0

    def path_ahead(self, distance_mm: float) -> np.ndarray:
        """The path point ``distance_mm`` past the one nearest the tip (the path's last point at
        most); the path's points are 8-connected pixel steps, so index ~ px along it."""
        path, j = self.path_px, self.path_index
        return path[min(j + max(int(round(distance_mm / self.mm_per_px)), 1), len(path) - 1)]


@dataclass(frozen=True)
class Observable:
    """One named piece of the state vector.

    Attributes:
        name: The name configs select it by.
        entries: Names of its entries, in order.
        compute: ``view -> values`` (as many as ``entries``), scaled to about [-1, 1].
        needs: Measurements the env must make for it each step: ``heading`` (the tip heading
            from the frame), ``slack`` (needs ``remaining: geodesic``).
        doc: What it is, in one line.
    """

    name: str
    entries: tuple[str, ...]
    compute: Callable[[StateView], Any]
    needs: frozenset[str] = frozenset()
    doc: str = ""


def _path_dir(v: StateView) -> np.ndarray:
    direction = v.path_ahead(v.lookahead_mm) - v.path_px[v.path_index]
    norm = float(np.hypot(*direction))
    return direction / norm if norm > 0 else np.zeros(2)


def _inserted(v: StateView) -> list[float]:
    span = v.forward_range_mm + v.backward_range_mm
    return [2.0 * (v.accumulated_mm + v.backward_range_mm) / span - 1.0]


def _ahead(v: StateView) -> np.ndarray:
    return np.concatenate(
        [
            np.clip((v.path_ahead(d) - v.tip_px) * v.mm_per_px / 40.0, -2.0, 2.0)
            for d in PATH_AHEAD_MM
        ]
    )


_ALL = (
    Observable("tip", ("tip_x", "tip_y"), lambda v: 2.0 * v.tip_px / v.frame_size_px - 1.0,
               doc="tip position, frame -> [-1, 1]"),
    Observable("tip_delta", ("tip_dx", "tip_dy"),
               lambda v: v.tip_delta_px * v.mm_per_px / v.max_translation_mm,
               doc="tip displacement of the last step, mm / S"),
    Observable("to_path", ("to_path_x", "to_path_y"),
               lambda v: np.clip((v.path_px[v.path_index] - v.tip_px) * v.mm_per_px / 10.0, -3.0, 3.0),
               doc="tip -> nearest path point, mm / 10 (clipped to +-3)"),
    Observable("path_dir", ("path_dir_x", "path_dir_y"), _path_dir,
               doc="unit direction from the nearest path point to the look-ahead point"),
    Observable("to_target", ("to_target_x", "to_target_y"),
               lambda v: (v.target_px - v.tip_px) * v.mm_per_px / 100.0,
               doc="tip -> target, mm / 100"),
    Observable("path_remaining", ("path_remaining",),
               lambda v: [v.remaining_px / v.remaining_total_px],
               doc="the way left over the way at reset"),
    Observable("inserted", ("inserted",), _inserted,
               doc="accumulated translation, [-d_b, d_f] -> [-1, 1]"),
    Observable("last_action", ("last_translation", "last_rotation"), lambda v: v.last_action,
               doc="the last action, [-1, 1]"),
    Observable("time", ("time",), lambda v: [v.steps / v.max_episode_steps],
               doc="step / T"),
    Observable("tip_heading", ("tip_heading_x", "tip_heading_y"), lambda v: v.heading,
               frozenset({"heading"}),
               doc="where the tip points, measured on the frame (unit direction x in-plane part)"),
    Observable("slack", ("slack",), lambda v: [v.slack_mm / 100.0], frozenset({"slack"}),
               doc="wire fed in that did not bring the tip closer through the lumen, mm / 100"),
    Observable("near_target", ("near_target_x", "near_target_y"),
               lambda v: np.clip((v.target_px - v.tip_px) * v.mm_per_px / 10.0, -2.0, 2.0),
               doc="tip -> target at a finer scale, mm / 10 (clipped to +-2)"),
    Observable("path_ahead", ("ahead_20_x", "ahead_20_y", "ahead_40_x", "ahead_40_y"), _ahead,
               doc="tip -> the path 20 and 40 mm past its point nearest the tip, mm / 40 (+-2)"),
)  # fmt: skip
#: The observables by name.
OBSERVABLES: dict[str, Observable] = {o.name: o for o in _ALL}


def select(names: Sequence[str]) -> tuple[Observable, ...]:
    """The observables of ``names``, in that order.

    Raises:
        ValueError: An unknown name (the message lists the known ones).
    """
    unknown = [n for n in names if n not in OBSERVABLES]
    if unknown:
        raise ValueError(f"unknown state features {unknown}: known are {tuple(OBSERVABLES)}")
    return tuple(OBSERVABLES[n] for n in names)


def entry_names(names: Sequence[str]) -> tuple[str, ...]:
    """The state vector's entry names for the observables ``names``."""
    return tuple(e for o in select(names) for e in o.entries)


def state_vector(observables: Sequence[Observable], view: StateView) -> np.ndarray:
    """The state vector of ``view``: the observables' entries, clipped to :data:`STATE_BOUND`."""
    parts = [np.asarray(o.compute(view), dtype=np.float64).reshape(-1) for o in observables]
    state = np.concatenate(parts) if parts else np.zeros(0)
    return np.clip(state, -STATE_BOUND, STATE_BOUND).astype(np.float32)
