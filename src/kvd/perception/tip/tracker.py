"""Tip tracker: smooths detections, bridges missed frames and gives the detector a search hint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kvd.perception.tip.base import TipDetection, TipDetector


@dataclass(frozen=True)
class TrackerSmoothing:
    """Alpha-beta filter gains on the tip position in px (one frame per time step).

    Attributes:
        alpha: Weight of a new measurement in the position update, (0, 1]; 1 disables smoothing.
        beta: Gain of the velocity update, [0, 1); 0 keeps a constant-position model. The wire
            moves in discrete robot actions, not smoothly, so the default does not extrapolate.
        gate_px: A measurement farther than this from the prediction re-initialises the filter
            at the measurement: a robot action moved the tip, and smoothing across the jump
            would only lag behind it. About three times the detector's jitter (~1-2 px for
            the refined YOLO detector), so only jitter is smoothed.
    """

    alpha: float = 0.6
    beta: float = 0.0
    gate_px: float = 6.0

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"TrackerSmoothing.alpha must be in (0, 1], got {self.alpha}")
        if not 0.0 <= self.beta < 1.0:
            raise ValueError(f"TrackerSmoothing.beta must be in [0, 1), got {self.beta}")
        if not self.gate_px > 0.0:
            raise ValueError(f"TrackerSmoothing.gate_px must be > 0, got {self.gate_px}")


class TipTracker:
    """Tracks the tip over a frame sequence with any :class:`TipDetector`.

    Args:
        detector: The detector; it gets the last tracked position as ``hint_px``.
        max_missed: Consecutive missed frames over which the last position is held (reported
            with ``held=True`` and confidence 0); one more miss and the track is lost, the
            update returns None and the next search is over the full frame. >= 0.
        smoothing: Alpha-beta gains (``TrackerSmoothing``), or a float taken as ``alpha``.
    """

    def __init__(
        self,
        detector: TipDetector,
        max_missed: int = 2,
        smoothing: TrackerSmoothing | float = TrackerSmoothing(),
    ) -> None:
        if int(max_missed) != max_missed or max_missed < 0:
            raise ValueError(f"TipTracker.max_missed must be an integer >= 0, got {max_missed}")
        self.detector = detector
        self.max_missed = int(max_missed)
        if not isinstance(smoothing, TrackerSmoothing):
            smoothing = TrackerSmoothing(alpha=float(smoothing))
        self.smoothing = smoothing
        self.reset()

    def reset(self) -> None:
        """Forget the track (call at every episode start)."""
        self._pos: np.ndarray | None = None
        self._vel = np.zeros(2)
        self._missed = 0
        self._last: TipDetection | None = None

    @property
    def lost(self) -> bool:
        """True when there is no track (after reset, or after more than ``max_missed`` misses)."""
        return self._pos is None

    @property
    def position_px(self) -> np.ndarray | None:
        """The current tracked tip position, or None when lost."""
        return None if self._pos is None else self._pos.copy()

    def update(self, frame: np.ndarray) -> TipDetection | None:
        """Detect in ``frame`` and update the track.

        Returns:
            The smoothed detection; the held last position while fewer than ``max_missed`` + 1
            frames in a row were missed; None once the track is lost.
        """
        hint = None if self._pos is None else self._pos + self._vel
        det = self.detector.detect(frame, hint_px=hint)
        if det is None:
            return self._miss()
        self._missed = 0
        z = det.tip_px
        if self._pos is None:
            self._pos, self._vel = z.copy(), np.zeros(2)
        else:
            pred = self._pos + self._vel
            r = z - pred
            if float(np.hypot(*r)) > self.smoothing.gate_px:
                self._pos, self._vel = z.copy(), np.zeros(2)
            else:
                self._pos = pred + self.smoothing.alpha * r
                self._vel = self._vel + self.smoothing.beta * r
        self._last = TipDetection(self._pos.copy(), det.confidence, det.box_px)
        return self._last

    def _miss(self) -> TipDetection | None:
        if self._pos is None:
            return None
        self._missed += 1
        if self._missed > self.max_missed:
            self.reset()
            return None
        self._vel = np.zeros(2)  # do not coast on a stale velocity through a gap
        box = None if self._last is None else self._last.box_px
        return TipDetection(self._pos.copy(), 0.0, box, held=True)
