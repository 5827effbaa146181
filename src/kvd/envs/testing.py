"""A tiny fake platform (a 2D point wire in a drawn arch mask) for fast env and agent tests."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from kvd.planning.synthetic import arch_mask
from kvd.platform import Calibration, MotionReport, Platform
from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms


@dataclass(frozen=True)
class FakeGroundTruth:
    """The subset of ``kvd.sim.GroundTruth`` the oracles read."""

    tip_mm: np.ndarray
    tip_px: np.ndarray
    lumen_mask: np.ndarray


@dataclass
class FakePhantom:
    """What the env needs of a phantom: a name and targets in mm."""

    name: str
    targets_mm: dict[str, np.ndarray]


class FakePlatform(Platform):
    """The tip is a point with a heading: rotation turns the heading, translation moves the
    point along it, stopping at the vessel wall (stalled). Not physics: a test double.

    Args:
        width_px: Frame width; height is ``0.8 * width_px``.
        mm_per_px: Scale of the fake camera.
        limits: Movement range and per-step limits.
        noise_sigma: Gray-level noise of frames (drawn from the reset seed).
    """

    def __init__(
        self,
        width_px: int = 160,
        mm_per_px: float = 1.5,
        limits: ActionLimits | None = None,
        noise_sigma: float = 2.0,
    ) -> None:
        h = int(round(0.8 * width_px))
        vessels = arch_mask((h, width_px))
        self.limits = limits or ActionLimits()
        self.motor = MotorConfig()
        self._mask = vessels.mask
        self._cal = Calibration(mm_per_px, (0.0, h * mm_per_px), width_px, h)
        self._start_px = np.array(vessels.start_px) - np.array([0.0, 2.0])
        self.phantom = FakePhantom(
            name=f"fake-{width_px}",
            targets_mm={
                k: np.array([*self._cal.px_to_mm(np.array(v)), 0.0])
                for k, v in vessels.targets_px.items()
            },
        )
        self._background = np.where(self._mask, 170, 215).astype(np.uint8)
        self._noise_sigma = noise_sigma
        self.reset(seed=0)

    @property
    def calibration(self) -> Calibration:
        return self._cal

    @property
    def accumulated_translation_mm(self) -> float:
        return self._accumulated_mm

    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        rng = np.random.default_rng(seed)
        self._tip = self._start_px + rng.uniform(-1.0, 1.0, size=2)
        self._heading_deg = 90.0 + rotation_deg  # 90 deg: up the image (cranial)
        self._accumulated_mm = 0.0
        self._rng = np.random.default_rng(rng.integers(2**63))

    def capture(self) -> np.ndarray:
        img = self._background.copy()
        cv2.circle(img, (int(self._tip[0]), int(self._tip[1])), 2, 20, -1)
        noise = self._rng.normal(0.0, self._noise_sigma, img.shape)
        return np.clip(img + noise, 0, 255).astype(np.uint8)

    def _inside(self, p: np.ndarray) -> bool:
        x, y = int(math.floor(p[0])), int(math.floor(p[1]))
        h, w = self._mask.shape
        return 0 <= x < w and 0 <= y < h and bool(self._mask[y, x])

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        t, r = float(translation_mm), float(rotation_deg)
        if not self.limits.in_range(self._accumulated_mm + t):
            return MotionReport(t, r, 0.0, 0.0, 0.0, 0.0, refused=True, message="out of range")
        # The tip's heading swings with rotation like a curved tip seen from above.
        self._heading_deg += r
        a = math.radians(self._heading_deg)
        step = np.array([math.cos(a), -math.sin(a)]) * math.copysign(0.5, t)
        n = int(abs(t) / self._cal.mm_per_px / 0.5)
        start = self._tip.copy()
        stalled = False
        for _ in range(n):
            nxt = self._tip + step
            if not self._inside(nxt):
                stalled = True
                break
            self._tip = nxt
        self._accumulated_mm += t
        return MotionReport(
            t,
            r,
            t,
            r,
            translation_time_ms(t, self.motor),
            rotation_time_ms(r, self.motor),
            stalled=stalled,
            tip_advance_mm=float(np.hypot(*(self._tip - start))) * self._cal.mm_per_px,
        )

    def ground_truth(self) -> FakeGroundTruth:
        tip_mm = np.array([*self._cal.px_to_mm(self._tip), 0.0])
        return FakeGroundTruth(tip_mm=tip_mm, tip_px=self._tip.copy(), lumen_mask=self._mask)
