"""The navigation task: where the target is reached, how a step is rewarded, when an episode ends.

Pure functions and one small geometry class, shared by the env and the privileged controllers
(:mod:`kvd.experts`), so that "reached" means the same everywhere.

- Success regions (``TaskConfig.success_region``): ``point``, the paper's: the tip within delta
  of the target point; ``section``: within delta of the target's cross-section of the lumen
  (:class:`TargetSection`), the tip inside the target branch. The section is in mm, on the
  camera plane for the env (the paper measures on the image) and for the scripted controller by
  default.
- Reward (paper eq. for r(t)): R_s on success, else R_bp out of range, else the continuous terms
  of the reward model (``pnr``: ``-(exp(w1 d_path) + w2 remaining)``; ``euclidean``:
  ``-weight d_target``). Distances are full-resolution px, the paper's units.
- Termination: success or leaving the movement range ends an episode; the step limit truncates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The section's chord is at most this many delta wide on each side of the target (a target
#: whose projection overlaps another vessel would otherwise take that vessel's width).
SECTION_HALF_WIDTH_MAX = 1.5
#: The section's direction is that of the branch over this many delta before the target.
SECTION_AXIS_BACK = 2.0
#: Reward models (``Variant.reward``).
REWARD_MODELS = ("pnr", "euclidean")
#: Every reward term in ``info``, whichever model is on (0 when unused).
REWARD_TERMS = (
    "reward_success",
    "reward_boundary",
    "reward_path_deviation",
    "reward_path_remaining",
    "reward_euclidean",
)


# ----------------------------------------------------------------------------- success regions


@dataclass(frozen=True)
class TargetSection:
    """The target's cross-section of the lumen: a chord (2D) or disc (3D) through the target.

    Attributes:
        center_mm: The target point (2 or 3 coordinates, mm).
        axis: Unit vector along the branch at the target.
        half_width_mm: Half the chord's length: the lumen's radius there, at most
            :data:`SECTION_HALF_WIDTH_MAX` delta.
    """

    center_mm: np.ndarray
    axis: np.ndarray
    half_width_mm: float

    @classmethod
    def through(
        cls, center_mm: np.ndarray, along: np.ndarray, radius_mm: float, delta_mm: float
    ) -> TargetSection:
        """The section through ``center_mm`` across the branch running along ``along`` (a
        vector; the branch's direction over about :data:`SECTION_AXIS_BACK` delta before the
        target), ``radius_mm`` wide on each side, capped at :data:`SECTION_HALF_WIDTH_MAX`
        ``delta_mm``."""
        c = np.asarray(center_mm, dtype=np.float64)
        axis = np.asarray(along, dtype=np.float64)
        norm = float(np.linalg.norm(axis))
        axis = axis / norm if norm > 0 else np.eye(len(c))[0]
        return cls(c, axis, min(float(radius_mm), SECTION_HALF_WIDTH_MAX * float(delta_mm)))

    def distance_mm(self, tip_mm: np.ndarray) -> float:
        """Tip to the section, mm (0 on the chord)."""
        d = np.asarray(tip_mm, dtype=np.float64)[: len(self.axis)] - self.center_mm
        along = float(d @ self.axis)
        across = float(np.linalg.norm(d - along * self.axis))
        return float(np.hypot(along, max(0.0, across - self.half_width_mm)))


def axis_start_index(path: np.ndarray, delta: float) -> int:
    """Index of the last point of ``path`` (start to target, any unit) at least
    :data:`SECTION_AXIS_BACK` ``delta`` (same unit) of arclength before its end (0 if none)."""
    steps = np.linalg.norm(np.diff(np.asarray(path, dtype=np.float64), axis=0), axis=1)
    back = np.concatenate([np.cumsum(steps[::-1])[::-1], [0.0]])  # arclength to the end
    far = back >= SECTION_AXIS_BACK * delta
    return int(np.flatnonzero(far)[-1]) if far.any() else 0


# ----------------------------------------------------------------------------- path measures


def nearest_path_point(tip_px: np.ndarray, path_px: np.ndarray) -> tuple[int, float]:
    """Index ``j`` of the path point nearest the tip and its distance ``min_k |x_t - p_k|``.

    Args:
        tip_px: (2,) tip position.
        path_px: (N, 2) path points, start first.
    """
    d = np.hypot(*(np.asarray(path_px, dtype=np.float64) - np.asarray(tip_px).reshape(1, 2)).T)
    j = int(np.argmin(d))
    return j, float(d[j])


def remaining_path_length(path_px: np.ndarray, j: int) -> float:
    """``sum_{k=j}^{N-1} |p_{k+1} - p_k|``: path length from point ``j`` to the goal."""
    p = np.asarray(path_px, dtype=np.float64)[j:]
    if len(p) < 2:
        return 0.0
    return float(np.hypot(*np.diff(p, axis=0).T).sum())


# ----------------------------------------------------------------------------- reward terms


def path_deviation_term(distance_to_path_px: float, w1: float) -> float:
    """``exp(w1 * min_k |x_t - p_k|)``: >= 1, grows with the distance from the path."""
    return math.exp(w1 * distance_to_path_px)


def path_remaining_term(remaining_px: float, w2: float) -> float:
    """``w2 * remaining path length``: shrinks as the tip progresses along the path."""
    return w2 * remaining_px


def euclidean_term(distance_to_target_px: float, weight: float) -> float:
    """``weight * |x_t - g|``: the CathSim-style baseline shaping (negated in the reward)."""
    return weight * distance_to_target_px


def continuous_reward(
    model: str,
    *,
    distance_to_path_px: float,
    remaining_px: float,
    distance_to_target_px: float,
    w1: float,
    w2: float,
    euclidean_weight: float,
) -> dict[str, float]:
    """The per-step (non-terminal) reward terms of a reward model, each already signed.

    Args:
        model: ``"pnr"`` (paper: ``-(exp(w1 d_path) + w2 remaining)``) or ``"euclidean"``
            (``-euclidean_weight * d_target``).

    Returns:
        Named terms; their sum is the step reward.
    """
    if model == "pnr":
        return {
            "reward_path_deviation": -path_deviation_term(distance_to_path_px, w1),
            "reward_path_remaining": -path_remaining_term(remaining_px, w2),
        }
    if model == "euclidean":
        return {"reward_euclidean": -euclidean_term(distance_to_target_px, euclidean_weight)}
    raise ValueError(f"reward model must be one of {REWARD_MODELS}, got {model!r}")


def step_reward(
    model: str,
    *,
    success: bool,
    out_of_range: bool,
    success_reward: float,
    boundary_penalty: float,
    **shaping: float,
) -> tuple[float, dict[str, float]]:
    """Paper's r(t): R_s on success, else R_bp out of range, else the continuous terms.

    Both reward models share the terminal cases, so the ablation varies the shaping only.

    Args:
        shaping: The keywords of :func:`continuous_reward` (distances, weights).

    Returns:
        ``(reward, terms)``; every name of :data:`REWARD_TERMS` is present (0 when unused).
    """
    terms = dict.fromkeys(REWARD_TERMS, 0.0)
    if success:
        terms["reward_success"] = float(success_reward)
    elif out_of_range:
        terms["reward_boundary"] = float(boundary_penalty)
    else:
        terms.update(continuous_reward(model, **shaping))
    return float(sum(terms.values())), terms


# ----------------------------------------------------------------------------- termination


def episode_end(success: bool, out_of_range: bool, steps: int, max_steps: int) -> tuple[bool, bool]:
    """``(terminated, truncated)``: success or leaving the range ends it; the step limit
    truncates an episode that has not ended."""
    terminated = bool(success or out_of_range)
    return terminated, bool(not terminated and steps >= max_steps)
