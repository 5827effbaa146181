"""The one interface between the world (simulated or real bench) and everything that thinks.

The env, the knowledge stage and evaluation talk to a :class:`Platform` only. The sim
platform (:mod:`kvd.sim.platform`) and the bench platform (:mod:`kvd.hardware.platform`)
implement it. Units are in the names: mm, deg, ms, px.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Calibration:
    """Maps the camera image plane to the phantom/bench plane (orthographic top camera).

    Pixel coordinates: origin at the top-left pixel corner, x right, y down.
    Plane coordinates in mm: x right, y up (cranial), so a point (x_mm, y_mm) is at
    ``u = (x_mm - origin_x_mm) / mm_per_px``, ``v = (origin_y_mm - y_mm) / mm_per_px``.

    Attributes:
        mm_per_px: Size of one pixel on the phantom plane.
        origin_mm: Plane coordinates (x, y) of the top-left image corner.
        width_px: Image width.
        height_px: Image height.
    """

    mm_per_px: float
    origin_mm: tuple[float, float]
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        if not self.mm_per_px > 0:
            raise ValueError(f"Calibration.mm_per_px must be > 0, got {self.mm_per_px}")
        if self.width_px < 1 or self.height_px < 1:
            raise ValueError(
                f"Calibration image size must be >= 1 px, got {self.width_px}x{self.height_px}"
            )

    def mm_to_px(self, xy_mm: np.ndarray) -> np.ndarray:
        """Plane points (..., 2 or 3) in mm -> pixel coordinates (..., 2) as float."""
        p = np.asarray(xy_mm, dtype=np.float64)
        u = (p[..., 0] - self.origin_mm[0]) / self.mm_per_px
        v = (self.origin_mm[1] - p[..., 1]) / self.mm_per_px
        return np.stack([u, v], axis=-1)

    def px_to_mm(self, uv_px: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) -> plane points (..., 2) in mm."""
        q = np.asarray(uv_px, dtype=np.float64)
        x = self.origin_mm[0] + q[..., 0] * self.mm_per_px
        y = self.origin_mm[1] - q[..., 1] * self.mm_per_px
        return np.stack([x, y], axis=-1)

    def scaled(self, factor: float) -> Calibration:
        """Calibration of the same view resized by ``factor`` (e.g. 0.25 for a 4x smaller image)."""
        return Calibration(
            mm_per_px=self.mm_per_px / factor,
            origin_mm=self.origin_mm,
            width_px=max(1, round(self.width_px * factor)),
            height_px=max(1, round(self.height_px * factor)),
        )


@dataclass(frozen=True)
class MotionReport:
    """What one ``Platform.move`` actually did.

    Attributes:
        commanded_translation_mm: Translation asked for (+ pushes wire in).
        commanded_rotation_deg: Rotation asked for (+ counter-clockwise seen from the proximal end).
        translation_mm: Translation executed at the robot (after safety refusal/limits).
        rotation_deg: Rotation executed at the robot.
        push_time_ms: Motor time T_P of the push-pull motor.
        rotate_time_ms: Motor time T_R of the rotation motor.
        stalled: True when the wire did not follow (buckled, blocked) during the move.
        tip_advance_mm: Net displacement of the tip along the wire's path, if known (sim).
        refused: True when safety refused the move (nothing moved).
        interrupted: True when a STOP ended the move before it was done (or before it began):
            the executed amounts say how much ran; a caller that loops over moves (a
            retraction) ends there.
        message: Human-readable note (why refused/stalled), empty when all is well.
        extra: Platform-specific diagnostics (e.g. max penetration, segment stretch).
    """

    commanded_translation_mm: float
    commanded_rotation_deg: float
    translation_mm: float
    rotation_deg: float
    push_time_ms: float
    rotate_time_ms: float
    stalled: bool = False
    tip_advance_mm: float | None = None
    refused: bool = False
    message: str = ""
    extra: dict[str, float] = field(default_factory=dict)
    interrupted: bool = False

    @property
    def motor_time_ms(self) -> float:
        """Total motor time of this move (the serial robot runs the two motors one after the other)."""
        return self.push_time_ms + self.rotate_time_ms


class Platform(abc.ABC):
    """A guidewire-navigation bench: a camera over a phantom and a feeding robot.

    Use it as a context manager; ``close()`` stops the motors on real hardware.
    """

    @property
    @abc.abstractmethod
    def calibration(self) -> Calibration:
        """Camera calibration (mm per px and image frame)."""

    @abc.abstractmethod
    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        """Retract the wire to its start (inserted length at the access point) and set its
        initial rotation. The sim platform also uses ``seed`` for its jitter and noise."""

    @abc.abstractmethod
    def capture(self) -> np.ndarray:
        """One mono uint8 camera frame of shape (height_px, width_px)."""

    @abc.abstractmethod
    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Rotate then translate the wire at the robot (rotation first, as a surgeon steers
        the tip before advancing), and report what was executed."""

    @property
    @abc.abstractmethod
    def accumulated_translation_mm(self) -> float:
        """Signed sum of executed translations since the last reset."""

    @property
    def sheath_px(self) -> np.ndarray | None:
        """(2,) image point (x, y) px where the wire leaves the introducer sheath, or None
        when the bench does not know it. The tip detector uses it to tell the tip from the
        wire's other visible end (:meth:`kvd.perception.tip.TipDetector.set_sheath`)."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the devices (stop motors, close ports)."""

    def __enter__(self) -> Platform:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PlatformWrapper(Platform):
    """A :class:`Platform` around another one that changes a part of it (like
    ``gymnasium.Wrapper``): everything it does not override goes to :attr:`inner`.

    ``reset``, ``capture``, ``move``, ``calibration``, ``accumulated_translation_mm``,
    ``sheath_px`` and ``close`` are forwarded; so is any other attribute of the wrapped
    platform (``phantom``, ``ground_truth``, ``config``, ``odometry_mm`` ...). A subclass
    overrides what it changes and calls ``self.inner`` for the rest.

    Args:
        inner: The platform to wrap.
    """

    def __init__(self, inner: Platform) -> None:
        self.inner = inner

    def __getattr__(self, name: str) -> Any:
        # Only reached for names this class and its subclass do not define.
        if name == "inner":  # not set yet (unpickling, a failed __init__): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def unwrapped(self) -> Platform:
        """The innermost platform (the sim or the bench)."""
        inner = self.inner
        return inner.unwrapped if isinstance(inner, PlatformWrapper) else inner

    @property
    def calibration(self) -> Calibration:
        return self.inner.calibration

    @property
    def accumulated_translation_mm(self) -> float:
        return self.inner.accumulated_translation_mm

    @property
    def sheath_px(self) -> np.ndarray | None:
        return self.inner.sheath_px

    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        self.inner.reset(seed, rotation_deg=rotation_deg)

    def capture(self) -> np.ndarray:
        return self.inner.capture()

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        return self.inner.move(translation_mm, rotation_deg)

    def close(self) -> None:
        self.inner.close()
