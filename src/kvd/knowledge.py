"""The Knowledge stage: vessel mask, NDT, guidewire tip and BDA-star path, from camera frames only."""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from kvd.perception.tip import TipDetection, TipDetector, TipTracker, TrackerSmoothing
from kvd.planning import BDAStarPlanner, PlannedPath, PlannerConfig, geodesic_distance_field

MIN_FRAME_PX = 8


class KnowledgeInputError(ValueError):
    """A frame, target or scale the knowledge stage cannot work from (wrong dtype or shape,
    empty, not finite); nothing was computed from it."""


class NoTipError(RuntimeError):
    """No guidewire tip in the first frame of an episode: nothing to plan from."""


def check_frame(frame: Any) -> np.ndarray:
    """``frame`` as the mono uint8 (H, W) image the knowledge stage reads.

    Raises:
        KnowledgeInputError: Not a numpy array, not 2-D, smaller than 8x8 px, or not uint8
            (the message says how to convert a colour or float frame).
    """
    if not isinstance(frame, np.ndarray):
        raise KnowledgeInputError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.ndim == 3 and frame.shape[2] in (3, 4):
        raise KnowledgeInputError(
            f"frame must be mono (H, W), got a colour frame of shape {frame.shape}: convert it "
            "with kvd.hardware.camera.to_mono8"
        )
    if frame.ndim != 2:
        raise KnowledgeInputError(f"frame must be a mono (H, W) image, got shape {frame.shape}")
    if min(frame.shape) < MIN_FRAME_PX:
        raise KnowledgeInputError(
            f"frame must be at least {MIN_FRAME_PX}x{MIN_FRAME_PX} px, got {frame.shape[1]}x"
            f"{frame.shape[0]}"
        )
    if frame.dtype != np.uint8:
        raise KnowledgeInputError(
            f"frame must be uint8 (0-255 gray levels), got {frame.dtype}: convert it with "
            "kvd.hardware.camera.to_mono8"
        )
    return frame


def check_point(name: str, point: Any) -> np.ndarray:
    """A pixel position as 2 finite float64 numbers (within a million px of the frame).

    Raises:
        KnowledgeInputError: Not 2 finite numbers, or absurdly far off.
    """
    try:
        p = np.asarray(point, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise KnowledgeInputError(f"{name} must be 2 numbers (x, y) px, got {point!r}") from exc
    if p.shape != (2,) or not np.isfinite(p).all() or np.abs(p).max() > 1e6:
        raise KnowledgeInputError(f"{name} must be 2 finite numbers (x, y) px, got {point!r}")
    return p


def check_scale(mm_per_px: float | None) -> float | None:
    """``mm_per_px`` if it is None or a finite number > 0.

    Raises:
        KnowledgeInputError: NaN, infinite, zero or negative (a calibration gone wrong).
    """
    if mm_per_px is None:
        return None
    try:
        value = float(mm_per_px)
    except (TypeError, ValueError) as exc:
        raise KnowledgeInputError(f"mm_per_px must be a number, got {mm_per_px!r}") from exc
    if not (math.isfinite(value) and value > 0):
        raise KnowledgeInputError(
            f"mm_per_px must be a finite number > 0, got {mm_per_px!r}: check the calibration"
        )
    return value


class Segmenter(Protocol):
    """Anything that turns a mono frame into a boolean vessel mask (e.g. ``VesselSegmenter``)."""

    def segment(self, frame: np.ndarray) -> np.ndarray: ...


class OracleSegmenter:
    """The simulator's projected lumen as the vessel mask (sim only; for fast RL training).

    Args:
        platform: A platform with ``ground_truth()`` (the :class:`kvd.sim.SimPlatform`).
    """

    def __init__(self, platform: Any) -> None:
        if not hasattr(platform, "ground_truth"):
            raise TypeError("OracleSegmenter needs a platform with ground_truth() (the sim)")
        self.platform = platform

    def segment(self, frame: np.ndarray) -> np.ndarray:
        """Ground-truth lumen mask; checked to have the frame's shape."""
        mask = np.asarray(self.platform.ground_truth().lumen_mask, dtype=bool)
        if mask.shape != np.shape(frame)[:2]:
            raise ValueError(
                f"oracle lumen mask {mask.shape} does not match the frame {np.shape(frame)[:2]}"
            )
        return mask


@dataclass(frozen=True, eq=False)
class VesselMap:
    """A segmented view: the mask and a planner holding its NDT and boundary distances.

    Attributes:
        mask: bool (H, W) vessel mask.
        planner: BDA-star planner over ``mask`` (``planner.ndt``, ``planner.boundary_px``).
    """

    mask: np.ndarray
    planner: BDAStarPlanner
    _geodesic: dict[tuple[int, int], np.ndarray] = field(default_factory=dict, repr=False)

    def geodesic_field(self, target_px: np.ndarray) -> np.ndarray:
        """Lumen geodesic distance (px) of every pixel to ``target_px`` (cached per target pixel).

        See :func:`kvd.planning.geodesic_distance_field`.
        """
        t = np.asarray(target_px, dtype=np.float64).reshape(2)
        key = (int(np.floor(t[0])), int(np.floor(t[1])))
        if key not in self._geodesic:
            if len(self._geodesic) >= 3:  # the three branches; bounds memory at full res
                self._geodesic.pop(next(iter(self._geodesic)))
            self._geodesic[key] = geodesic_distance_field(self.mask, t)
        return self._geodesic[key]

    def geodesic_at(self, point_px: np.ndarray, target_px: np.ndarray) -> float:
        """Lumen geodesic distance (px) from ``point_px`` to ``target_px`` (clamped to the image)."""
        f = self.geodesic_field(target_px)
        h, w = f.shape
        x = min(max(int(np.floor(point_px[0])), 0), w - 1)
        y = min(max(int(np.floor(point_px[1])), 0), h - 1)
        return float(f[y, x])

    @property
    def ndt(self) -> np.ndarray:
        """Normalized distance transform (H, W) in [0, 1], 0 outside the vessel."""
        return self.planner.ndt

    def boundary_at(self, point_px: np.ndarray) -> tuple[float, float]:
        """``(ndt, boundary distance in px)`` at the pixel holding ``point_px`` (0, 0 outside)."""
        h, w = self.mask.shape
        x, y = int(np.floor(point_px[0])), int(np.floor(point_px[1]))
        if not (0 <= x < w and 0 <= y < h):
            return 0.0, 0.0
        return float(self.planner.ndt[y, x]), float(self.planner.boundary_px[y, x])


@dataclass(frozen=True, eq=False)
class KnowledgeResult:
    """Everything the knowledge stage knows about one frame.

    Attributes:
        vessels: The vessel map (mask, NDT).
        tip: The tip detection, or None when no tip was found.
        path: BDA-star path from the tip to the target, or None without a tip.
        target_px: (2,) the target the path leads to.
    """

    vessels: VesselMap
    tip: TipDetection | None
    path: PlannedPath | None
    target_px: np.ndarray


# Vessel maps are the expensive part (segmentation + NDT: ~0.1-1 s); keep a few, by key.
_MAP_CACHE: OrderedDict[Hashable, VesselMap] = OrderedDict()
_MAP_CACHE_SIZE = 16


def clear_map_cache() -> None:
    """Forget all cached vessel maps (e.g. after retraining the segmenter)."""
    _MAP_CACHE.clear()


def build_vessel_map(
    frame: np.ndarray,
    segmenter: Segmenter,
    planner_config: PlannerConfig | None = None,
    *,
    key: Hashable | None = None,
) -> VesselMap:
    """Segment ``frame`` and build its planner; cached under ``key`` when one is given.

    Args:
        frame: uint8 (H, W) mono frame.
        segmenter: The segmenter.
        planner_config: BDA-star settings.
        key: Cache key (sim: phantom name and calibration; bench: the session); None: no cache.
    """
    frame = check_frame(frame)
    config = planner_config or PlannerConfig()
    full_key = None if key is None else (key, np.shape(frame)[:2], config)
    if full_key is not None and full_key in _MAP_CACHE:
        _MAP_CACHE.move_to_end(full_key)
        return _MAP_CACHE[full_key]
    mask = np.asarray(segmenter.segment(frame), dtype=bool)
    vmap = VesselMap(mask=mask, planner=BDAStarPlanner(mask, config))
    if full_key is not None:
        _MAP_CACHE[full_key] = vmap
        while len(_MAP_CACHE) > _MAP_CACHE_SIZE:
            _MAP_CACHE.popitem(last=False)
    return vmap


def knowledge_for_frame(
    frame: np.ndarray,
    target_px: np.ndarray | tuple[float, float],
    segmenter: Segmenter,
    tip_detector: TipDetector | None = None,
    *,
    tip_px: np.ndarray | tuple[float, float] | None = None,
    planner_config: PlannerConfig | None = None,
    mm_per_px: float | None = None,
    key: Hashable | None = None,
) -> KnowledgeResult:
    """One-shot knowledge of a single frame: mask, NDT, tip and the path tip -> target.

    Args:
        frame: uint8 (H, W) mono frame.
        target_px: (x, y) target in the frame's pixels.
        segmenter: Vessel segmenter.
        tip_detector: Finds the tip when ``tip_px`` is not given.
        tip_px: A known tip position (x, y) px; overrides the detector.
        planner_config: BDA-star settings.
        mm_per_px: Image scale, for ``path.length_mm``.
        key: Vessel-map cache key, if the view is reused.

    Returns:
        The result; ``tip`` and ``path`` are None when no tip is known.
    """
    mm_per_px = check_scale(mm_per_px)
    target = check_point("target_px", target_px)
    vessels = build_vessel_map(frame, segmenter, planner_config, key=key)
    if tip_px is not None:
        tip: TipDetection | None = TipDetection(check_point("tip_px", tip_px), 1.0)
    elif tip_detector is not None:
        tip = tip_detector.detect(frame)
    else:
        tip = None
    path = None if tip is None else vessels.planner.plan(tip.tip_px, target, mm_per_px=mm_per_px)
    return KnowledgeResult(vessels=vessels, tip=tip, path=path, target_px=target)


class Knowledge:
    """Per-episode knowledge from frames: cached vessel map, tracked tip, planned path.

    The same code runs on the sim and the bench: it sees frames only (the oracle segmenter
    and tip detector read the sim's ground truth instead of the pixels, for speed).

    Args:
        segmenter: A segmenter, or ``"oracle"`` for the sim's lumen mask (needs ``platform``).
        tip_detector: The tip detector (oracle or YOLOv8); wrapped in a :class:`TipTracker`.
        planner_config: BDA-star settings (paper: w = 2).
        platform: The platform, needed by ``"oracle"``.
        max_missed: Tracker: frames over which a missed tip is held.
        smoothing: Tracker smoothing gains; None: the tracker's default.
    """

    def __init__(
        self,
        segmenter: Segmenter | Literal["oracle"],
        tip_detector: TipDetector,
        planner_config: PlannerConfig | None = None,
        *,
        platform: Any = None,
        max_missed: int = 2,
        smoothing: TrackerSmoothing | float | None = None,
    ) -> None:
        if isinstance(segmenter, str):
            if segmenter != "oracle":
                raise ValueError(f"segmenter must be a Segmenter or 'oracle', got {segmenter!r}")
            if platform is None:
                raise ValueError("segmenter='oracle' needs the platform (platform=...)")
            segmenter = OracleSegmenter(platform)
        self.segmenter: Segmenter = segmenter
        self.planner_config = planner_config or PlannerConfig()
        self.tracker = TipTracker(
            tip_detector, max_missed=max_missed, smoothing=smoothing or TrackerSmoothing()
        )
        self.vessels: VesselMap | None = None
        self.path: PlannedPath | None = None
        self.target_px: np.ndarray | None = None

    def reset(
        self,
        frame: np.ndarray,
        target_px: np.ndarray | tuple[float, float],
        *,
        key: Hashable | None = None,
        mm_per_px: float | None = None,
        sheath_px: np.ndarray | None = None,
        sheath_radius_px: float | None = None,
    ) -> KnowledgeResult:
        """Start an episode: vessel map (cached by ``key``), tip, path from the tip to the target.

        ``sheath_px`` (where the wire leaves the sheath, ``Platform.sheath_px``) goes to the
        tip detector with ``sheath_radius_px`` (:meth:`TipDetector.set_sheath`); None: unknown.

        Raises:
            KnowledgeInputError: A frame, target or scale it cannot work from.
            NoTipError: No tip found in the first frame (nothing to plan from; a RuntimeError).
            kvd.planning.PlanningError: Tip or target off the vessels, or not connected.
        """
        mm_per_px = check_scale(mm_per_px)
        target = check_point("target_px", target_px)
        self.vessels = build_vessel_map(frame, self.segmenter, self.planner_config, key=key)
        self.target_px = target
        if sheath_px is not None and sheath_radius_px is None:
            raise KnowledgeInputError("Knowledge.reset: sheath_px needs sheath_radius_px")
        set_sheath = getattr(self.tracker.detector, "set_sheath", None)  # duck-typed detectors
        if set_sheath is not None:
            set_sheath(
                None if sheath_px is None else check_point("sheath_px", sheath_px),
                sheath_radius_px or 0.0,
            )
        self.tracker.reset()
        tip = self.tracker.update(frame)
        if tip is None:
            raise NoTipError("no guidewire tip found in the first frame of the episode")
        self.path = self.vessels.planner.plan(tip.tip_px, self.target_px, mm_per_px=mm_per_px)
        return KnowledgeResult(self.vessels, tip, self.path, self.target_px)

    def update(self, frame: np.ndarray) -> TipDetection | None:
        """Locate the tip in a new frame (tracked); None when the track is lost.

        Raises:
            KnowledgeInputError: Not a mono uint8 frame.
        """
        return self.tracker.update(check_frame(frame))
