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


#: Around the point where the wire leaves the introducer sheath, detections are taken for
#: the wire's proximal end, not its tip (see :meth:`TipDetector.set_sheath`), mm. The wire
#: cannot be pulled back to less than ``RodConfig.min_inserted_mm`` (5 mm) out of the sheath.
SHEATH_RADIUS_MM = 3.0


class TipDetector(abc.ABC):
    """Finds the guidewire tip in a mono camera frame.

    Attributes:
        sheath_px: (2,) image point where the wire leaves the introducer sheath, or None
            (see :meth:`set_sheath`).
        sheath_radius_px: Radius around ``sheath_px`` in which candidates are rejected, px.
    """

    sheath_px: np.ndarray | None = None
    sheath_radius_px: float = 0.0

    def set_sheath(self, sheath_px: np.ndarray | None, radius_px: float) -> None:
        """Tell the detector where the wire leaves the sheath (None: unknown).

        In the image the wire has two ends, the tip and the point where it comes out of the
        sheath, and both look like "the end of a thin dark (or light) curve": a detector that
        ranks candidates drops those within ``radius_px`` of ``sheath_px``. The bench knows
        the point (``Platform.sheath_px``: fixed on a real bench, projected in the sim).
        Detectors that do not rank candidates ignore it.
        """
        if sheath_px is None:
            self.sheath_px, self.sheath_radius_px = None, 0.0
            return
        xy = np.asarray(sheath_px, dtype=np.float64).reshape(-1)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"sheath_px must be 2 finite numbers, got {sheath_px!r}")
        if not (np.isfinite(radius_px) and radius_px > 0):
            raise ValueError(f"sheath radius must be > 0 px, got {radius_px!r}")
        self.sheath_px, self.sheath_radius_px = xy, float(radius_px)

    def near_sheath(self, point_px: np.ndarray) -> bool:
        """True when ``point_px`` lies within the sheath radius (always False without one)."""
        if self.sheath_px is None:
            return False
        return bool(np.hypot(*(np.asarray(point_px) - self.sheath_px)) < self.sheath_radius_px)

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
