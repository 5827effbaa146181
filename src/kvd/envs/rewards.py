"""Reward terms of the navigation env: small pure functions on pixel distances (paper units).

All distances are pixels of the full-resolution camera frame (the paper's 2448x2048), so
the paper's weights (w1 = 0.005, w2 = 0.01, delta = 40 px) keep their meaning when the env
renders smaller frames.
"""

from __future__ import annotations

import math

import numpy as np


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
    raise ValueError(f"reward model must be 'pnr' or 'euclidean', got {model!r}")


def step_reward(
    model: str,
    *,
    success: bool,
    out_of_range: bool,
    success_reward: float,
    boundary_penalty: float,
    distance_to_path_px: float,
    remaining_px: float,
    distance_to_target_px: float,
    w1: float,
    w2: float,
    euclidean_weight: float,
) -> tuple[float, dict[str, float]]:
    """Paper's r(t): R_s on success, else R_bp out of range, else the continuous terms.

    Both reward models share the terminal cases, so the ablation varies the shaping only.

    Returns:
        ``(reward, terms)``; every term name of both models is present (0 when unused).
    """
    terms = {
        "reward_success": 0.0,
        "reward_boundary": 0.0,
        "reward_path_deviation": 0.0,
        "reward_path_remaining": 0.0,
        "reward_euclidean": 0.0,
    }
    if success:
        terms["reward_success"] = float(success_reward)
    elif out_of_range:
        terms["reward_boundary"] = float(boundary_penalty)
    else:
        terms.update(
            continuous_reward(
                model,
                distance_to_path_px=distance_to_path_px,
                remaining_px=remaining_px,
                distance_to_target_px=distance_to_target_px,
                w1=w1,
                w2=w2,
                euclidean_weight=euclidean_weight,
            )
        )
    return float(sum(terms.values())), terms
