"""The live view: a camera frame at viewing size with switchable overlays, as a JPEG.

The marks are the explicit observation's (:func:`kvd.envs.observations.explicit_observation`
and its ``disc_mask``: tip red, target green, BDA-star path blue, at the viewing radii of
:mod:`kvd.evaluation.video`; the path and target discs are kept per trial, as they do not
move), the tip trail is drawn as ``kvd run``'s frames draw it, and the segmentation contour
is the outline of the knowledge stage's vessel mask.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from kvd.config import ExplicitMarks
from kvd.envs.observations import disc_mask, explicit_observation, resize_gray_to_rgb
from kvd.evaluation.video import PATH_RADIUS_PX, TARGET_RADIUS_PX, TIP_RADIUS_PX

#: Overlay names the page can switch.
OVERLAYS = ("contour", "path", "tip", "target")
CONTOUR_RGB = (0, 220, 255)
TRAIL_RGB = (255, 220, 0)
_MARKS = ExplicitMarks(
    tip_radius_px=TIP_RADIUS_PX, target_radius_px=TARGET_RADIUS_PX, path_radius_px=PATH_RADIUS_PX
)
_NONE = np.zeros((0, 2))


@dataclass(frozen=True, eq=False)
class ViewFrame:
    """One published frame and what the knowledge stage knew when it was taken.

    All points are in pixels of ``frame`` (the platform's camera frame).

    Attributes:
        seq: Increasing frame number.
        frame: Mono uint8 (H, W) camera frame.
        tip_px: Tracked tip, or None (no trial yet, or the tip is lost).
        trail_px: (K, 2) tip positions of the trial so far.
        path_px: (M, 2) BDA-star path of the trial, or empty.
        target_px: Target of the selected or running trial, or None.
        contours_px: Outlines of the vessel mask (each (N, 2)), empty before segmentation.
    """

    seq: int
    frame: np.ndarray
    tip_px: np.ndarray | None = None
    trail_px: np.ndarray = field(default_factory=lambda: _NONE)
    path_px: np.ndarray = field(default_factory=lambda: _NONE)
    target_px: np.ndarray | None = None
    contours_px: tuple[np.ndarray, ...] = ()


def mask_contours(mask: np.ndarray, tolerance_px: float = 1.0) -> tuple[np.ndarray, ...]:
    """Outlines of a boolean mask as polylines (x, y) in its pixels, simplified to
    ``tolerance_px`` (the page redraws them at every frame)."""
    found, _ = cv2.findContours(
        np.asarray(mask, dtype=np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE
    )
    out = []
    for c in found:
        if len(c) < 3:
            continue
        c = cv2.approxPolyDP(c, tolerance_px, True)
        out.append(c.reshape(-1, 2).astype(np.float64) + 0.5)  # pixel centres
    return tuple(out)


# Path and target discs of the current trial at the current view size: drawn once, blended
# into every frame (the path has ~1000 points: drawing its discs per frame is slow).
_LAYER_CACHE: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()


def _static_masks(view: ViewFrame, shape: tuple[int, int], scale: np.ndarray) -> tuple:
    path, target = view.path_px, view.target_px
    key = (
        shape,
        path.shape,
        hashlib.sha1(np.ascontiguousarray(path).tobytes()).hexdigest(),
        None if target is None else tuple(np.round(target, 3)),
    )
    if key not in _LAYER_CACHE:
        path_mask = disc_mask(shape, path * scale, _MARKS.path_radius_px)
        target_mask = (
            np.zeros(shape, bool)
            if target is None
            else disc_mask(shape, np.asarray(target).reshape(1, 2) * scale, _MARKS.target_radius_px)
        )
        _LAYER_CACHE[key] = (path_mask, target_mask)
        while len(_LAYER_CACHE) > 8:
            _LAYER_CACHE.popitem(last=False)
    return _LAYER_CACHE[key]


def _blend(img: np.ndarray, mask: np.ndarray, rgb: tuple, alpha: float) -> None:
    # The explicit observation's I' = (1 - a) I + a C inside a mark (of the unmarked image:
    # the path is blended first and the target over it, as explicit_observation does).
    blended = (1.0 - alpha) * img[mask].astype(np.float32) + alpha * np.asarray(rgb, np.float32)
    img[mask] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)


def render_view(view: ViewFrame, width_px: int, overlays: frozenset[str]) -> np.ndarray:
    """The frame at ``width_px`` (never enlarged) with the chosen overlays, RGB uint8."""
    h, w = view.frame.shape[:2]
    s = min(1.0, width_px / w)
    vw, vh = max(16, round(w * s)), max(16, round(h * s))
    scale = np.array([vw / w, vh / h])
    img = resize_gray_to_rgb(view.frame, vw, vh)
    if "contour" in overlays and view.contours_px:
        lines = [np.round(c * scale).astype(np.int32).reshape(-1, 1, 2) for c in view.contours_px]
        cv2.polylines(img, lines, True, CONTOUR_RGB, 1, cv2.LINE_AA)
    show_path = "path" in overlays and len(view.path_px) > 0
    show_target = "target" in overlays and view.target_px is not None
    if show_path or show_target:
        path_mask, target_mask = _static_masks(view, (vh, vw), scale)
        if show_target:
            path_mask = path_mask & ~target_mask
        if show_path:
            _blend(img, path_mask, _MARKS.path_rgb, _MARKS.path_alpha)
        if show_target:
            _blend(img, target_mask, _MARKS.target_rgb, _MARKS.target_alpha)
    if "tip" in overlays and len(view.trail_px) > 1:
        trail = np.round(np.asarray(view.trail_px) * scale).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [trail], False, TRAIL_RGB, 1, cv2.LINE_AA)
    if "tip" in overlays and view.tip_px is not None:
        img = explicit_observation(
            img, np.asarray(view.tip_px).reshape(1, 2) * scale, _NONE, _NONE, _MARKS
        )
    return img


def encode_jpeg(image_rgb: np.ndarray, quality: int = 80) -> bytes:
    """RGB uint8 image -> JPEG bytes."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:  # cv2 only fails here on an empty image
        raise ValueError(f"JPEG encoding failed for an image of shape {image_rgb.shape}")
    return buf.tobytes()
