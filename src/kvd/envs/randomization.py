"""Domain randomization of the navigation env: the draws of one episode and the tip perturbation.

What is randomized is :class:`kvd.config.RandomizationConfig`; each field perturbs one thing
per episode, drawn from the episode seed (``env.np_random``); all are off by default. The
values of one episode are a :class:`Draw`, also put into the reset ``info``
(``info["randomization"]``).

Four independent streams (wire, start, camera, tip) come from one ``SeedSequence`` of the
episode, so turning one group on does not change what another draws.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kvd.config.appearance import Appearance
from kvd.config.randomization import RandomizationConfig, Range
from kvd.perception.tip import TipDetection, TipDetector


@dataclass(frozen=True)
class Draw:
    """The randomized values of one episode (None: that group is off)."""

    rod: dict[str, float] | None = None
    start_position_mm: np.ndarray | None = None
    start_direction: np.ndarray | None = None
    appearance: Any = None
    tip_noise_px: float = 0.0
    tip_dropout: float = 0.0
    tip_seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        """JSON-able summary for the reset ``info``."""
        out: dict[str, Any] = {}
        if self.rod is not None:
            out["rod"] = dict(self.rod)
        if self.start_position_mm is not None:
            out["start_position_mm"] = self.start_position_mm.tolist()
            out["start_direction"] = (
                None if self.start_direction is None else self.start_direction.tolist()
            )
        if self.appearance is not None:
            out["appearance"] = dataclasses.asdict(self.appearance)
        if self.tip_noise_px or self.tip_dropout:
            out["tip_noise_px"] = self.tip_noise_px
            out["tip_dropout"] = self.tip_dropout
        return out


def draw(
    config: RandomizationConfig,
    rng: np.random.Generator,
    *,
    base_rod: Any,
    phantom: Any,
) -> Draw:
    """The randomized values of one episode.

    Args:
        config: What to randomize.
        rng: The episode's generator (one integer is drawn from it).
        base_rod: The platform's own ``RodConfig`` the wire values replace.
        phantom: The episode's phantom (its aorta and start pose), or None.
    """
    wire_rng, start_rng, camera_rng, tip_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(int(rng.integers(2**63))).spawn(4)
    )
    c = config
    rod = None
    if c.wire or c.start_insertion_mm:
        rod = {}
        if c.tip_angle_deg is not None:
            rod["tip_angle_deg"] = float(wire_rng.uniform(*c.tip_angle_deg))
        if c.tip_length_mm is not None:
            rod["tip_curve_length_mm"] = float(wire_rng.uniform(*c.tip_length_mm))
        if c.shaft_stiffness_scale is not None:
            k = _log_uniform(wire_rng, c.shaft_stiffness_scale)
            rod["shaft_bending_stiffness_nmm2"] = base_rod.shaft_bending_stiffness_nmm2 * k
        if c.tip_stiffness_scale is not None:
            k = _log_uniform(wire_rng, c.tip_stiffness_scale)
            rod["tip_bending_stiffness_nmm2"] = base_rod.tip_bending_stiffness_nmm2 * k
        if c.friction_coefficient is not None:
            rod["friction_coefficient"] = float(wire_rng.uniform(*c.friction_coefficient))
        if c.start_insertion_mm:
            d = float(start_rng.uniform(-1.0, 1.0)) * c.start_insertion_mm
            lo = base_rod.min_inserted_mm + 1.0
            rod["initial_inserted_mm"] = max(base_rod.initial_inserted_mm + d, lo)
    position = direction = None
    if (c.start_depth_mm or c.start_tilt_deg) and phantom is not None:
        position, direction = _start_pose(phantom, c, start_rng)
    appearance = None
    if c.camera:
        a = c.appearance.sample(camera_rng) if c.appearance is not None else Appearance()
        shift = camera_rng.uniform(-1.0, 1.0, size=2) * c.camera_shift_mm
        scale = 1.0 + float(camera_rng.uniform(-1.0, 1.0)) * c.camera_scale
        appearance = dataclasses.replace(
            a, shift_mm=(float(shift[0]), float(shift[1])), scale=scale
        )
    noise = float(tip_rng.uniform(*c.tip_noise_px)) if c.tip_noise_px is not None else 0.0
    return Draw(
        rod=rod,
        start_position_mm=position,
        start_direction=direction,
        appearance=appearance,
        tip_noise_px=noise,
        tip_dropout=c.tip_dropout,
        tip_seed=int(tip_rng.integers(2**63)),
    )


def _log_uniform(rng: np.random.Generator, pair: Range) -> float:
    return float(math.exp(rng.uniform(math.log(pair[0]), math.log(pair[1]))))


def _start_pose(
    phantom: Any, c: RandomizationConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The sheath moved along the aorta's centerline and its direction tilted."""
    aorta = phantom.vessels["aorta"]
    depth = float(phantom.params.get("start_depth_mm", 0.0))
    s = max(depth + float(rng.uniform(-1.0, 1.0)) * c.start_depth_mm, 0.0)
    position = aorta.point_at(s)
    direction = aorta.point_at(s + 1.0) - position
    direction /= np.linalg.norm(direction)
    tilt = math.radians(float(rng.uniform(0.0, c.start_tilt_deg)))
    azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
    if tilt > 0:
        # Two unit vectors normal to the direction; tilt toward their combination.
        helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0, 0])
        u = np.cross(direction, helper)
        u /= np.linalg.norm(u)
        v = np.cross(direction, u)
        normal = math.cos(azimuth) * u + math.sin(azimuth) * v
        direction = math.cos(tilt) * direction + math.sin(tilt) * normal
    return position, direction / np.linalg.norm(direction)


class PerturbedTipDetector(TipDetector):
    """Adds Gaussian noise to another detector's tips and drops some detections.

    The first detection after :meth:`begin` is never dropped (an episode needs a start tip).

    Args:
        inner: The detector (oracle or YOLOv8).
    """

    def __init__(self, inner: TipDetector) -> None:
        self.inner = inner
        self.noise_px = 0.0
        self.dropout = 0.0
        self._rng = np.random.default_rng(0)
        self._first = True

    def begin(self, noise_px: float, dropout: float, seed: int) -> None:
        """Start an episode: noise sigma (frame px), drop probability, seed."""
        self.noise_px = float(noise_px)
        self.dropout = float(dropout)
        self._rng = np.random.default_rng(seed)
        self._first = True

    def set_sheath(self, sheath_px: np.ndarray | None, radius_px: float) -> None:
        super().set_sheath(sheath_px, radius_px)
        self.inner.set_sheath(sheath_px, radius_px)

    def detect(self, frame: np.ndarray, hint_px: np.ndarray | None = None) -> TipDetection | None:
        det = self.inner.detect(frame, hint_px)
        # Draw both numbers every frame, so the noise sequence does not depend on the drops.
        u = float(self._rng.uniform())
        noise = self._rng.normal(0.0, 1.0, size=2) * self.noise_px
        first, self._first = self._first, False
        if det is None or (not first and u < self.dropout):
            return None
        if self.noise_px > 0:
            h, w = np.shape(frame)[:2]
            tip = np.clip(det.tip_px + noise, 0.0, [w - 1e-6, h - 1e-6])
            det = TipDetection(tip, det.confidence, det.box_px)
        return det
