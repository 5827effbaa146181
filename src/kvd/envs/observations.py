"""Observation models of the navigation env: the raw frame, or the paper's explicit observation."""

from __future__ import annotations

import math

import cv2
import numpy as np

from kvd.config.env import ExplicitMarks

OBSERVATION_MODELS = ("raw", "explicit")


def resize_gray_to_rgb(frame: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Mono (H, W) uint8 frame -> (height_px, width_px, 3) uint8, area-averaged."""
    small = cv2.resize(np.asarray(frame), (width_px, height_px), interpolation=cv2.INTER_AREA)
    return np.repeat(small[:, :, None], 3, axis=2)


def disc_mask(shape: tuple[int, int], centers_px: np.ndarray, radius_px: float) -> np.ndarray:
    """Pixels whose centre ``(x + 0.5, y + 0.5)`` lies within ``radius_px`` of any centre.

    Args:
        shape: (H, W).
        centers_px: (K, 2) points (x, y) in px (origin at the top-left pixel corner).
        radius_px: Disc radius.
    """
    h, w = shape
    out = np.zeros((h, w), dtype=bool)
    c = np.asarray(centers_px, dtype=np.float64).reshape(-1, 2)
    r = float(radius_px)
    # Each disc touches only its bounding box: loop over points, not over the image.
    for cx, cy in c:
        x0, x1 = max(int(math.floor(cx - r)), 0), min(int(math.ceil(cx + r)) + 1, w)
        y0, y1 = max(int(math.floor(cy - r)), 0), min(int(math.ceil(cy + r)) + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        xs = np.arange(x0, x1) + 0.5 - cx
        ys = np.arange(y0, y1) + 0.5 - cy
        out[y0:y1, x0:x1] |= xs[None, :] ** 2 + ys[:, None] ** 2 <= r * r
    return out


def explicit_observation(
    image_rgb: np.ndarray,
    tip_px: np.ndarray,
    target_px: np.ndarray,
    path_px: np.ndarray,
    marks: ExplicitMarks,
) -> np.ndarray:
    """The paper's explicit observation I' of an RGB image (all points in the image's px).

    ``I' = (1 - a_i) I + a_i C_i`` inside the tip disc (i = 1), else the target disc (2),
    else any path-point disc (3); ``I`` elsewhere. The cases are tried in that order, so the
    tip is drawn over the target and both over the path, each blended with the original I.

    Returns:
        New uint8 (H, W, 3) image (rounded to nearest).
    """
    img = np.asarray(image_rgb)
    shape = img.shape[:2]
    out = img.copy()
    src = img.astype(np.float32)
    layers = (
        (disc_mask(shape, path_px, marks.path_radius_px), marks.path_rgb, marks.path_alpha),
        (disc_mask(shape, target_px, marks.target_radius_px), marks.target_rgb, marks.target_alpha),
        (disc_mask(shape, tip_px, marks.tip_radius_px), marks.tip_rgb, marks.tip_alpha),
    )
    for m, rgb, a in layers:  # later layers win: the formula's first case has precedence
        blended = (1.0 - a) * src[m] + a * np.asarray(rgb, dtype=np.float32)
        out[m] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
    return out
