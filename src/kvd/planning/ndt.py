"""Boundary distance and the normalized distance transform (NDT, paper eq. 1) of a vessel mask."""

from __future__ import annotations

from typing import Literal

import cv2
import numba
import numpy as np

from kvd.config.env import NDT_METHODS
from kvd.planning.mask import PlanningError, as_vessel_mask

NDTMethod = Literal["local", "paper"]

# A pixel is a medial-axis candidate when no 8-neighbour's inscribed disc swallows its own,
# i.e. D rises towards every neighbour by less than this fraction of the step length. EDT is
# 1-Lipschitz, so off-axis pixels rise at ~1 (>= cos 22.5 deg = 0.92 on the 8 directions).
_MEDIAL_MAX_SLOPE = 0.8
# Each disc is painted this much larger than its radius (with its radius as the value), so
# one- and two-pixel burrs on a jagged wall, which lie just outside every large inscribed
# disc, take the local vessel radius instead of being tiny vessels of their own (H = 1).
_DISC_GROWTH_PX = 2.0


def boundary_distance(mask: np.ndarray) -> np.ndarray:
    """Euclidean distance (px) from each vessel pixel centre to the nearest non-vessel pixel centre.

    OpenCV's exact (``DIST_MASK_PRECISE``) transform: measured here ~6x faster than SciPy's
    ``distance_transform_edt`` on a 2448x2048 mask, with the same values. Pixels outside the
    image count as vessel, so a vessel cut by the image border is not walled there.

    Args:
        mask: Binary vessel mask (bool or integer, non-zero = vessel), shape ``(H, W)``.

    Returns:
        ``(H, W)`` float32, 0 outside the vessel and >= 1 inside.
    """
    m = as_vessel_mask(mask)
    return _distance(m)


def _distance(m: np.ndarray) -> np.ndarray:
    return cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


@numba.njit(cache=True, nogil=True)
def _local_thickness(dist: np.ndarray, max_slope: float, growth: float) -> np.ndarray:
    """Radius of the largest inscribed disc covering each pixel (0 where uncovered).

    Hand-written (numba) because neither OpenCV nor scikit-image offers a local-thickness
    map: discs (value ``r``, painted out to ``r + growth``) are drawn only at medial-axis
    candidates, row span by row span, so the cost is ~(medial-axis length) x (disc area)
    with a branch-free inner loop.
    """
    h, w = dist.shape
    out = np.zeros((h, w), dtype=np.float32)
    inv_sqrt2 = 1.0 / np.sqrt(2.0)
    for y in range(h):
        for x in range(w):
            r = dist[y, x]
            if r <= 0.0:
                continue
            medial = True
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= h:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if (dx == 0 and dy == 0) or xx < 0 or xx >= w:
                        continue
                    rise = dist[yy, xx] - r
                    if dx != 0 and dy != 0:
                        rise *= inv_sqrt2
                    if rise >= max_slope:
                        medial = False
                        break
                if not medial:
                    break
            if not medial:
                continue
            # Paint |p - q| <= r + growth (background pixels are masked out by the caller).
            ri = int(r + growth)
            r2 = (r + growth) * (r + growth)
            for dy in range(-ri, ri + 1):
                yy = y + dy
                if yy < 0 or yy >= h:
                    continue
                half = int(np.sqrt(max(r2 - dy * dy, 0.0)))
                x0 = max(x - half, 0)
                x1 = min(x + half, w - 1)
                row = out[yy]
                for xx in range(x0, x1 + 1):
                    row[xx] = max(row[xx], r)  # branch-free, so LLVM vectorizes it
    return out


def local_thickness(mask: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Local vessel radius (px): the radius of the largest inscribed disc covering each pixel.

    This is the local-thickness map of Hildebrand and Rueegsegger (1997), computed from
    disc centres on the medial axis of the distance transform. It equals ``D`` on the
    centreline and stays at the vessel's own radius across its width, so thin and wide
    vessels (and a thin branch leaving a wide aorta) each get their own scale. Each disc
    reaches 2 px beyond its radius, so burrs of a jagged wall take the radius of the vessel
    they sit on rather than their own.

    Args:
        mask: Binary vessel mask, shape ``(H, W)``.
        dist: Its :func:`boundary_distance`, if already computed.

    Returns:
        ``(H, W)`` float32, 0 outside the vessel, >= ``D`` inside.
    """
    m = as_vessel_mask(mask)
    d = _distance(m) if dist is None else _check_dist(dist, m)
    lt = _local_thickness(d, _MEDIAL_MAX_SLOPE, _DISC_GROWTH_PX)
    lt[m == 0] = 0.0
    _fill_uncovered(lt, m)
    np.maximum(lt, d, out=lt)  # L >= D by definition (each pixel's own disc covers it)
    return lt


def _fill_uncovered(lt: np.ndarray, m: np.ndarray, max_passes: int = 8) -> None:
    """Give vessel pixels no painted disc reaches the largest radius of their 8-neighbours.

    A guard: with the disc growth no such pixel was found on the masks tried (uphill chains
    of D end at a medial candidate whose grown disc covers them), but one left alone would
    get L = D and so H = 1 right at the wall.
    """
    ys, xs = np.nonzero((lt == 0) & (m != 0))
    if len(ys) == 0:
        return
    pad = np.pad(lt, 1)
    for _ in range(max_passes):
        best = np.zeros(len(ys), dtype=lt.dtype)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                np.maximum(best, pad[ys + 1 + dy, xs + 1 + dx], out=best)
        pad[ys + 1, xs + 1] = best
        keep = best == 0
        if not keep.any():
            break
        ys, xs = ys[keep], xs[keep]
    lt[...] = pad[1:-1, 1:-1]


def normalized_distance_transform(
    mask: np.ndarray, method: NDTMethod = "local", *, dist: np.ndarray | None = None
) -> np.ndarray:
    """Normalized distance transform H of a vessel mask: 0 at the wall, 1 on the centreline.

    ``method="local"`` (default): ``H = (D - 1/2) / (L - 1/2)``, clipped to [0, 1], with
    ``D`` the :func:`boundary_distance` and ``L`` the :func:`local_thickness` (radius of
    the largest inscribed disc covering the pixel). The paper's eq. 1 divides ``D`` by a
    "convolution of the mask with a kernel built from max D", which is loose; the intent,
    a per-vessel normalization so that thin and wide vessels alike reach 1 on their
    centreline, is met exactly by dividing by the local radius. The half pixel puts the
    wall where the lumen edge lies, half a pixel beyond the centre of the last vessel pixel,
    so a 1-px wide vessel still has H = 1 and the edge pixels of a wide one are near 0.

    ``method="paper"``: the literal form, ``H = D / (I * K)``, read with ``K`` a disc of
    radius ``max D`` whose weights sum to ``1 / max D`` (a mean filter times ``max D``).
    On the centreline of the widest vessel H = 1; on a straight vessel much thinner than
    the widest it tends to pi/4 (the fraction of the disc the vessel fills scales with its
    width, as does ``D``); it depends on the neighbourhood (bends, other vessels nearby).

    Args:
        mask: Binary vessel mask (bool or integer, non-zero = vessel), shape ``(H, W)``.
        method: ``"local"`` or ``"paper"``.
        dist: Its :func:`boundary_distance`, if already computed.

    Returns:
        ``(H, W)`` float32 in [0, 1], exactly 0 outside the vessel.

    Raises:
        PlanningError: Bad mask (see :func:`kvd.planning.mask.as_vessel_mask`) or method.
    """
    if method not in NDT_METHODS:
        raise PlanningError(f"method must be one of {NDT_METHODS}, got {method!r}")
    m = as_vessel_mask(mask)
    d = _distance(m) if dist is None else _check_dist(dist, m)
    num: np.ndarray
    den: np.ndarray
    if method == "local":
        lt = local_thickness(m, d)
        num = d - 0.5
        den = lt - 0.5
    else:
        d_max = float(d.max())
        radius = max(1, round(d_max))
        kernel = cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)
        ).astype(np.float32)
        kernel *= d_max / kernel.sum()
        num = d
        # filter2D switches to a DFT for large kernels, so this stays fast for wide vessels.
        den = cv2.filter2D(m.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REPLICATE)
    h = np.zeros_like(d)
    inside = m != 0
    np.divide(num, den, out=h, where=inside & (den > 0))
    np.clip(h, 0.0, 1.0, out=h)
    h[~inside] = 0.0
    return h


def _check_dist(dist: np.ndarray, m: np.ndarray) -> np.ndarray:
    if not isinstance(dist, np.ndarray) or dist.shape != m.shape:
        shape = getattr(dist, "shape", None)
        raise PlanningError(f"dist must be an array of the mask's shape {m.shape}, got {shape}")
    return np.ascontiguousarray(dist, dtype=np.float32)
