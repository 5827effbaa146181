"""The tip-detector interface: a frame in, the guidewire tip in pixels (or None) out."""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TipDetection:
    """One guidewire-tip detection in full-resolution frame pixels.

    Attributes:
        tip_px: (2,) float tip position (u, v): origin at the top-left pixel corner, x right,
            y down (the convention of :class:`kvd.platform.Calibration`).
        confidence: Detector confidence in [0, 1]; 0 for a position the tracker held over a
            missed frame.
        box_px: (4,) float box (u0, v0, u1, v1) the detector found, or None.
        held: True when the tracker repeated its last position because the detector missed.
    """

    tip_px: np.ndarray
    confidence: float
    box_px: np.ndarray | None = None
    held: bool = False

    def __post_init__(self) -> None:
        tip = np.asarray(self.tip_px, dtype=np.float64).reshape(-1)
        if tip.shape != (2,) or not np.all(np.isfinite(tip)):
            raise ValueError(f"TipDetection.tip_px must be 2 finite numbers, got {self.tip_px!r}")
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"TipDetection.confidence must be in [0, 1], got {self.confidence}")
        object.__setattr__(self, "tip_px", tip)
        if self.box_px is not None:
            box = np.asarray(self.box_px, dtype=np.float64).reshape(-1)
            if box.shape != (4,):
                raise ValueError(f"TipDetection.box_px must have 4 numbers, got {self.box_px!r}")
            object.__setattr__(self, "box_px", box)


class TipDetector(abc.ABC):
    """Finds the guidewire tip in a mono camera frame."""

    @abc.abstractmethod
    def detect(self, frame: np.ndarray, hint_px: np.ndarray | None = None) -> TipDetection | None:
        """Detect the tip.

        Args:
            frame: uint8 (H, W) mono camera frame.
            hint_px: (2,) where the tip was last seen (e.g. from a tracker), so the detector can
                search a window around it first; None searches the whole frame.

        Returns:
            The detection, or None when no tip is found.
        """
