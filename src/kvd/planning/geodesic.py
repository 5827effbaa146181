"""Geodesic distance to a target through the vessel lumen of a mask (the way a wire must go)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.graph import MCP_Geometric

from kvd.planning.mask import PlanningError, as_vessel_mask


def geodesic_distance_field(mask: np.ndarray, target_px: np.ndarray) -> np.ndarray:
    """Length (px) of the shortest path inside the vessel from every pixel to ``target_px``.

    scikit-image's minimum-cost-path search (``MCP_Geometric``, 8-connected, unit cost per
    px, diagonal steps sqrt 2) from the target over the mask: ~45 ms on a 612x512 frame.
    Unlike the straight-line distance, or the distance along a path planned once, it counts
    a tip in a wrong branch as the way back out of that branch plus the way on. A pixel
    outside the vessel (a tip detected on the wall) gets the value of its nearest vessel
    pixel plus the distance to it, so the field is finite wherever the vessel is connected
    to the target; vessel pieces not connected to it stay ``inf``.

    Args:
        mask: Binary vessel mask ``(H, W)``.
        target_px: (x, y) target, inside the vessel (or within the nearest vessel pixel).

    Returns:
        ``(H, W)`` float32 distances in px (a 2448x2048 field is 20 MiB).

    Raises:
        PlanningError: An empty mask, or a target off the image.
    """
    m = as_vessel_mask(mask).astype(bool)
    if not m.any():
        raise PlanningError("geodesic_distance_field: the vessel mask is empty")
    h, w = m.shape
    x, y = (float(v) for v in np.asarray(target_px, dtype=np.float64).reshape(2))
    if not (0.0 <= x < w and 0.0 <= y < h):
        raise PlanningError(f"geodesic_distance_field: target {(x, y)} is off the {w}x{h} image")
    # Nearest vessel pixel of every pixel (itself inside): for the target and for the fill.
    outside_dist, (iy, ix) = ndimage.distance_transform_edt(~m, return_indices=True)
    start = (int(iy[int(y), int(x)]), int(ix[int(y), int(x)]))
    cost = np.where(m, 1.0, np.inf)
    field, _ = MCP_Geometric(cost, fully_connected=True).find_costs([start])
    field = np.where(m, field, field[iy, ix] + outside_dist)
    return np.asarray(field, dtype=np.float32)
