"""Oracle tip detector: the simulator's ground-truth tip, optionally with pixel noise."""

from __future__ import annotations

from typing import Any

import numpy as np

from kvd.perception.tip.base import TipDetection, TipDetector


class OracleTipDetector(TipDetector):
    """Reads the tip from ``platform.ground_truth()`` (sim only) for fast RL training.

    Args:
        platform: A platform with ``ground_truth()`` returning an object with ``tip_px`` (the
            :class:`kvd.sim.SimPlatform`).
        noise_px: Standard deviation of isotropic Gaussian noise added to each coordinate, px.
        rng: Generator for the noise; a fresh unseeded one if None.
    """

    def __init__(
        self, platform: Any, noise_px: float = 0.0, rng: np.random.Generator | None = None
    ) -> None:
        if not (np.isfinite(noise_px) and noise_px >= 0.0):
            raise ValueError(f"OracleTipDetector.noise_px must be >= 0, got {noise_px}")
        if not hasattr(platform, "ground_truth"):
            raise TypeError("OracleTipDetector needs a platform with ground_truth() (the sim)")
        self.platform = platform
        self.noise_px = float(noise_px)
        self.rng = rng if rng is not None else np.random.default_rng()

    def detect(self, frame: np.ndarray, hint_px: np.ndarray | None = None) -> TipDetection | None:
        """Ground-truth tip plus noise; None when the tip lies outside the frame."""
        tip = np.asarray(self.platform.ground_truth().tip_px, dtype=np.float64).copy()
        if self.noise_px > 0.0:
            tip += self.rng.normal(0.0, self.noise_px, size=2)
        h, w = np.shape(frame)[:2]
        if not (0.0 <= tip[0] < w and 0.0 <= tip[1] < h):
            return None
        return TipDetection(tip_px=tip, confidence=1.0, box_px=None)
