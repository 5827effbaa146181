"""Where the guidewire's tip points, seen in the camera frame around the detected tip.

The tip detector gives a point; which way the bent tip faces decides which branch the next
push enters, and the robot's rotation encoder cannot tell it (the tip's orientation at loading
is unknown and the shaft does not pass rotation on one to one). What an operator looks at is
the last few millimetres of wire behind the tip: this module measures them on the frame.

The wire is the thin line that stands out from the lumen around the tip (darker in the default
look, lighter in some benches'), so the estimate takes the pixels within ``radius_px`` of the
tip whose intensity differs most from the disc's median, and the direction from their
contrast-weighted centroid to the tip. For a straight wire lying in the image plane the
centroid is ``radius_px / 2`` behind the tip; a tip pointing out of the plane is foreshortened,
and the vector's length (the centroid's distance over ``radius_px / 2``, at most 1) says how
much. Hand-written because no image library measures "the direction of a line ending at this
point": it is a weighted centroid in a disc (NumPy).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["HEADING_RADIUS_MM", "tip_heading"]

#: Radius of the disc around the tip that the heading is measured in (the last ~4 mm of wire:
#: shorter than the bent tip, longer than the detector's error).
HEADING_RADIUS_MM = 4.0


def tip_heading(
    frame: np.ndarray,
    tip_px: np.ndarray,
    radius_px: float,
    mask: np.ndarray | None = None,
    *,
    min_contrast: float = 25.0,
    mask_margin_px: int = 2,
) -> np.ndarray:
    """The image-plane direction the tip points in, from the wire pixels behind it.

    Args:
        frame: (H, W) mono frame (any dtype; RGB is averaged).
        tip_px: (2,) tip position (x, y) in frame px.
        radius_px: Radius of the disc the wire is looked for in (frame px, >= 2).
        mask: Optional (H, W) vessel mask: only pixels inside it, grown by
            ``mask_margin_px`` (a segmenter may leave the wire's edge out), count as wire.
        min_contrast: Intensity difference from the disc's median (grey levels of a 0-255
            frame) below which a pixel is not wire.
        mask_margin_px: How far the mask is grown (px) before it is applied.

    Returns:
        (2,) float vector (x, y): unit direction times the in-plane fraction (length <= 1);
        zeros when no wire is seen (the tip outside the frame, a blank disc).

    Raises:
        ValueError: A frame that is not 2-D (or H x W x 3), or a radius below 2 px.
    """
    img = np.asarray(frame)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if img.ndim != 2:
        raise ValueError(f"tip_heading needs an (H, W) frame, got shape {np.shape(frame)}")
    if not (np.isfinite(radius_px) and radius_px >= 2.0):
        raise ValueError(f"tip_heading radius_px must be >= 2, got {radius_px!r}")
    tip = np.asarray(tip_px, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(tip)):
        return np.zeros(2)
    h, w = img.shape
    r = int(np.ceil(radius_px))
    x0, x1 = max(int(np.floor(tip[0])) - r, 0), min(int(np.ceil(tip[0])) + r + 1, w)
    y0, y1 = max(int(np.floor(tip[1])) - r, 0), min(int(np.ceil(tip[1])) + r + 1, h)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return np.zeros(2)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    dx, dy = xx - tip[0], yy - tip[1]
    inside = dx * dx + dy * dy <= radius_px * radius_px
    if mask is not None:
        near = np.asarray(mask, dtype=bool)[y0:y1, x0:x1]
        if mask_margin_px > 0:
            near = ndimage.binary_dilation(near, iterations=int(mask_margin_px))
        inside &= near
    if inside.sum() < 4:
        return np.zeros(2)
    values = img[y0:y1, x0:x1].astype(np.float64)[inside]
    contrast = np.abs(values - np.median(values))
    # The wire is a minority of the disc (a line through its centre): its pixels are the ones
    # that stand out most. Half the strongest contrast separates them from sensor noise.
    wire = contrast >= max(min_contrast, 0.5 * float(contrast.max()))
    if wire.sum() < 2:
        return np.zeros(2)
    weight = contrast[wire]
    cx = float(np.sum(dx[inside][wire] * weight) / weight.sum())
    cy = float(np.sum(dy[inside][wire] * weight) / weight.sum())
    v = -np.array([cx, cy]) / (0.5 * radius_px)
    norm = float(np.hypot(*v))
    return v / norm if norm > 1.0 else v
