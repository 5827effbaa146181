"""Settings of the operator console and the policies it offers."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from kvd.console.motion import ChunkConfig
from kvd.seeds import TRAINING_EVAL_EPISODE_SEED


class ConsoleError(Exception):
    """A command the session cannot carry out now (said to the page, nothing moved)."""


@dataclass(frozen=True)
class ConsoleConfig:
    """Behaviour of the console.

    Attributes:
        jog_translation_mm: Push/pull of one operator increment at full speed.
        jog_rotation_deg: Rotation of one operator increment at full speed.
        default_speed: Speed fraction the page starts with (the increments scale with it).
        repeat_delay_s: A held input repeats its increment after this long (a tap moves once).
        hold_timeout_s: Held input not refreshed by the page for this long counts as released.
        live_fps: Frames per second taken while nothing moves (0: frames only after moves).
        view_width_px: Width of the live view's JPEG frames.
        jpeg_quality: JPEG quality of the live view.
        manual_max_steps: Step limit of a manual trial (and of the rest of a taken-over one).
        first_seed: Reset seed of the first trial; trial i uses ``first_seed + i - 1``.
        chunk: How moves are cut for STOP and paced on the sim.
        trail_max: Tip positions kept for the trail.
    """

    jog_translation_mm: float = 4.0
    jog_rotation_deg: float = 30.0
    default_speed: float = 0.5
    repeat_delay_s: float = 0.35
    hold_timeout_s: float = 0.35
    live_fps: float = 10.0
    view_width_px: int = 1224
    jpeg_quality: int = 80
    manual_max_steps: int = 5000
    first_seed: int = 0
    chunk: ChunkConfig = field(default_factory=ChunkConfig)
    trail_max: int = 2000

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("jog_translation_mm", 0.0, 100.0),
            ("jog_rotation_deg", 0.0, 360.0),
            ("default_speed", 0.0, 1.0),
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and lo < v <= hi):
                raise ValueError(f"ConsoleConfig.{name} must be in ({lo:g}, {hi:g}], got {v!r}")
        for name in ("repeat_delay_s", "hold_timeout_s", "live_fps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 100):
                raise ValueError(f"ConsoleConfig.{name} must be in [0, 100], got {v!r}")
        for name, lo, hi in (
            ("view_width_px", 64, 8192),
            ("jpeg_quality", 10, 100),
            ("manual_max_steps", 1, 100000),
            ("trail_max", 2, 100000),
        ):
            v = getattr(self, name)
            if not (isinstance(v, int) and lo <= v <= hi):
                raise ValueError(f"ConsoleConfig.{name} must be an int in [{lo}, {hi}], got {v!r}")
        top = TRAINING_EVAL_EPISODE_SEED  # trials are test episodes (kvd.seeds)
        if not (isinstance(self.first_seed, int) and 0 <= self.first_seed < top):
            raise ValueError(
                f"ConsoleConfig.first_seed must be in [0, {top}) (the test episodes' seeds; the "
                f"others are the training evaluations' and validation's), got {self.first_seed!r}"
            )


@dataclass(frozen=True)
class PolicyChoice:
    """A policy the page offers for autonomous trials.

    Attributes:
        name: Shown on the page and stored with the trial.
        paths: Policy file or run folder per target; key ``"*"`` serves every target.
    """

    name: str
    paths: dict[str, Path]

    def path_for(self, target: str) -> Path:
        p = self.paths.get(target, self.paths.get("*"))
        if p is None:
            raise ConsoleError(f"policy {self.name!r} has no policy for {target}")
        return p
