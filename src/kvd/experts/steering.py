"""How a base rotation turns the wire's curved tip: a free-space model whose sign is learned."""

from __future__ import annotations

import math

import numpy as np


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` scaled to length 1 (returned as is when it is ~0)."""
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


def rotate(v: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """``v`` turned by ``angle_rad`` about the unit ``axis`` (Rodrigues)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


class Steering:
    """Predicts the tip after a base rotation and learns the rotation's sign.

    Free-space model: a base rotation turns the curved tip about the shaft axis just
    proximal to the bend. The sign convention is learned from the first rotations instead of
    being hard-coded, so the controller works with either handedness of the rod.
    """

    def __init__(self) -> None:
        self.sign = -1.0  # first guess; corrected by the first observed rotations
        self._votes = 0.0

    @staticmethod
    def shaft(wire_mm: np.ndarray, back_mm: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
        """(point where the bent tip starts, shaft direction there)."""
        seg = np.linalg.norm(np.diff(wire_mm, axis=0), axis=1)
        from_tip = np.concatenate([[0.0], np.cumsum(seg[::-1])])[::-1]
        i = int(np.searchsorted(-from_tip, -back_mm))  # first node within back_mm of the tip
        i = min(max(i, 1), len(wire_mm) - 1)
        j = max(0, i - 4)
        return wire_mm[i], unit(wire_mm[i] - wire_mm[j])

    def final_approach(
        self,
        tip_mm: np.ndarray,
        wire_mm: np.ndarray,
        goal: np.ndarray,
        max_deg: float,
        max_mm: float,
    ) -> tuple[float, float]:
        """(rotation_deg, translation_mm) that bring the tip nearest the goal.

        The bent tip swings about the shaft axis when the base turns, and moves along the
        axis when the wire is fed.
        """
        base, axis = self.shaft(wire_mm)
        best = (0.0, 0.0, math.inf)
        for a in np.linspace(-max_deg, max_deg, 37):
            p = base + rotate(tip_mm - base, axis, math.radians(self.sign * a))
            t = float(np.clip((goal - p) @ axis, -max_mm, max_mm))
            miss = float(np.linalg.norm(p + t * axis - goal)) + 1e-3 * abs(a) / max_deg
            if miss < best[2]:
                best = (float(a), t, miss)
        return best[0], best[1]

    def best_rotation(
        self, tip_dir: np.ndarray, axis: np.ndarray, goal_dir: np.ndarray, max_deg: float
    ) -> tuple[float, float, float]:
        """(rotation_deg, predicted alignment, current alignment) for the best angle."""
        best, best_cos = 0.0, float(tip_dir @ goal_dir)
        for a in np.linspace(-max_deg, max_deg, 37):
            cos = float(rotate(tip_dir, axis, math.radians(self.sign * a)) @ goal_dir)
            if cos > best_cos + 1e-9:
                best, best_cos = float(a), cos
        return best, best_cos, float(tip_dir @ goal_dir)

    def observe(
        self, before: np.ndarray, after: np.ndarray, axis: np.ndarray, rotation_deg: float
    ) -> None:
        """Update the sign from a rotation's effect on the tip direction."""
        if abs(rotation_deg) < 5:
            return
        plus = rotate(before, axis, math.radians(rotation_deg))
        minus = rotate(before, axis, math.radians(-rotation_deg))
        vote = float(after @ plus) - float(after @ minus)
        self._votes = 0.7 * self._votes + vote
        self.sign = 1.0 if self._votes >= 0 else -1.0
