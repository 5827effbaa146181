"""Table I metrics of the paper: pure functions on recorded trajectories (lists of step infos)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from kvd.evaluation.rollout import Trajectory

Step = Mapping[str, Any]


def _num(step: Step, key: str) -> float:
    """A numeric step field; missing or None (JSON null for NaN) counts as 0."""
    v = step.get(key)
    return 0.0 if v is None else float(v)


def success(steps: Sequence[Step]) -> bool:
    """SR: the episode succeeded if its last step reached the target (tip within delta of it,
    the env's ``is_success``) before the step limit."""
    return bool(steps and steps[-1].get("is_success", False))


def episode_reward(steps: Sequence[Step]) -> float:
    """Episode reward: the sum of the step rewards."""
    return float(sum(_num(s, "reward") for s in steps))


def episode_length(steps: Sequence[Step]) -> int:
    """Episode length: the number of actions taken (steps)."""
    return len(steps)


def movement_distance_mm(steps: Sequence[Step], *, commanded: bool = False) -> float:
    """Movement distance (mm): the total absolute translation of the episode.

    Args:
        steps: Step infos.
        commanded: Sum the commanded translation (``commanded_translation_mm``, what the
            policy asked for, also for refused moves) instead of the executed one
            (``translation_mm``, what the robot did; 0 for a refused move).
    """
    key = "commanded_translation_mm" if commanded else "translation_mm"
    return float(sum(abs(_num(s, key)) for s in steps))


def retracement_distance_mm(steps: Sequence[Step]) -> float:
    """Retracement distance (mm): the total backward (negative) executed translation."""
    return float(sum(max(-_num(s, "translation_mm"), 0.0) for s in steps))


@dataclass(frozen=True)
class BoundaryDistance:
    """Mean distance from the tip to the nearest vessel wall over an episode.

    Attributes:
        px: Full-resolution camera px (the paper's unit, 2448 px wide frames).
        mm: Millimetres (through the calibration).
        ndt: Normalized by the local vessel size (the NDT value at the tip, 1 on the centre
            line, 0 at the wall).
    """

    px: float
    mm: float
    ndt: float


def boundary_distance(steps: Sequence[Step]) -> BoundaryDistance:
    """Boundary distance: the mean over the tip positions after each step (the start position,
    the same for every policy, is left out) of ``tip_boundary_px`` (full-res px),
    ``tip_boundary_mm`` and ``tip_ndt``. A tip outside the segmented lumen counts as 0.
    An episode without steps gives NaN."""
    if not steps:
        nan = float("nan")
        return BoundaryDistance(nan, nan, nan)
    return BoundaryDistance(
        px=float(np.mean([_num(s, "tip_boundary_px") for s in steps])),
        mm=float(np.mean([_num(s, "tip_boundary_mm") for s in steps])),
        ndt=float(np.mean([_num(s, "tip_ndt") for s in steps])),
    )


@dataclass(frozen=True)
class ProcedureTime:
    """Procedure time of an episode, split into robot and computer time.

    Attributes:
        total_s: ``motor_s + compute_s``, to set beside the paper's autonomous times on the
            ALLVAS robot (44.9 s LCA, 70.4 s BCA).
        motor_s: Sum of the motor times T_P + T_R of the executed moves (the robot model's
            timing; a refused move takes 0).
        compute_s: Perception and planning: segmentation and BDA-star at reset, tip detection,
            observation and policy per step (with a :class:`~kvd.evaluation.PlatformTap` the
            time spent inside the platform, i.e. simulated physics and rendering, is left out;
            without one it is included, an upper bound).
    """

    total_s: float
    motor_s: float
    compute_s: float


def procedure_time(trajectory: Trajectory) -> ProcedureTime:
    """Procedure time (s) of a recorded episode (see :class:`ProcedureTime`); the same
    definition as :meth:`Trajectory.summary`, which it reads."""
    s = trajectory.summary()
    return ProcedureTime(s["procedure_time_s"], s["motor_time_ms"] / 1e3, s["compute_ms"] / 1e3)


@dataclass(frozen=True)
class EpisodeMetrics:
    """The Table I metrics of one test episode (see the functions of this module)."""

    success: bool
    episode_reward: float
    episode_length: int
    movement_distance_mm: float
    commanded_movement_distance_mm: float
    boundary_distance_px: float
    boundary_distance_mm: float
    boundary_distance_ndt: float
    retracement_distance_mm: float
    procedure_time_s: float
    motor_time_s: float
    compute_time_s: float
    final_distance_to_target_px: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def episode_metrics(trajectory: Trajectory) -> EpisodeMetrics:
    """All metrics of one recorded test episode."""
    steps = trajectory.steps
    b = boundary_distance(steps)
    t = procedure_time(trajectory)
    last = steps[-1] if steps else trajectory.reset_info
    final = last.get("distance_to_target_px")
    return EpisodeMetrics(
        success=success(steps),
        episode_reward=episode_reward(steps),
        episode_length=episode_length(steps),
        movement_distance_mm=movement_distance_mm(steps),
        commanded_movement_distance_mm=movement_distance_mm(steps, commanded=True),
        boundary_distance_px=b.px,
        boundary_distance_mm=b.mm,
        boundary_distance_ndt=b.ndt,
        retracement_distance_mm=retracement_distance_mm(steps),
        procedure_time_s=t.total_s,
        motor_time_s=t.motor_s,
        compute_time_s=t.compute_s,
        final_distance_to_target_px=float("nan") if final is None else float(final),
    )


# Name of every aggregated metric: ``sr_pct`` plus the numeric EpisodeMetrics fields.
METRIC_NAMES: tuple[str, ...] = ("sr_pct",) + tuple(
    f.name for f in fields(EpisodeMetrics) if f.name != "success"
)


def mean_std(values: Iterable[float]) -> tuple[float, float]:
    """Mean and population standard deviation (ddof = 0) of the finite values (NaN if none)."""
    a = np.array([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return float("nan"), float("nan")
    return float(a.mean()), float(a.std())


def summarize(episodes: Sequence[EpisodeMetrics]) -> dict[str, Any]:
    """Mean and std over test episodes of every metric, JSON-ready.

    SR % is 100 x the fraction of successful episodes (its std is that of the 0/100
    per-episode values). All other metrics are averaged over all episodes, successful or not,
    as the paper's table does.

    Returns:
        ``{"n_episodes": N, "metrics": {name: {"mean": m, "std": s}}, "episodes": [...]}``
        with names :data:`METRIC_NAMES`.
    """
    out: dict[str, dict[str, float]] = {}
    for name in METRIC_NAMES:
        if name == "sr_pct":
            vals = [100.0 * e.success for e in episodes]
        else:
            vals = [float(getattr(e, name)) for e in episodes]
        m, s = mean_std(vals)
        out[name] = {"mean": m, "std": s}
    return {
        "n_episodes": len(episodes),
        "metrics": out,
        "episodes": [e.to_dict() for e in episodes],
    }
