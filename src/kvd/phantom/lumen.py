"""Lumen SDF of a vessel tree: union of tapered tubes, branches joined by a smooth minimum."""

from __future__ import annotations

import math

import numba
import numpy as np

from kvd.phantom.geometry import Vessel
from kvd.phantom.sdf import SDFGrid

# The kernel works on straight segments: a polyline simplification of the centerline that
# keeps every sample within this distance of its segment (and the radius within it of the
# linear interpolation), at most _SEGMENT_MAX_MM long. Fewer, longer segments cost less,
# since the cost is dominated by the sphere of reach around each segment.
_SEGMENT_TOL_MM = 0.02
_SEGMENT_MAX_MM = 12.0


@numba.njit(cache=True, nogil=True)
def _tube_min_into(
    out: np.ndarray,
    origin: np.ndarray,
    spacing: float,
    pts: np.ndarray,
    rad: np.ndarray,
    band: float,
) -> None:
    """out = min(out, tube SDF) over voxels within ``radius + band`` of each segment.

    Each segment contributes the distance to the segment minus the linearly interpolated
    radius at the closest point (a round-ended, tapered capsule); the minimum over segments
    is the tube with hemispherical caps at both ends. Hand-written because it visits only
    the voxels near each segment (a narrow band), which no library call does.
    """
    nx, ny, nz = out.shape
    inv = 1.0 / spacing
    for s in range(pts.shape[0] - 1):
        ax, ay, az = pts[s, 0], pts[s, 1], pts[s, 2]
        bx, by, bz = pts[s + 1, 0], pts[s + 1, 1], pts[s + 1, 2]
        ra, rb = rad[s], rad[s + 1]
        reach = max(ra, rb) + band
        i0 = max(0, int(math.floor((min(ax, bx) - reach - origin[0]) * inv)))
        i1 = min(nx - 1, int(math.ceil((max(ax, bx) + reach - origin[0]) * inv)))
        j0 = max(0, int(math.floor((min(ay, by) - reach - origin[1]) * inv)))
        j1 = min(ny - 1, int(math.ceil((max(ay, by) + reach - origin[1]) * inv)))
        ex, ey, ez = bx - ax, by - ay, bz - az
        l2 = ex * ex + ey * ey + ez * ez
        inv_l2 = 1.0 / l2 if l2 > 0.0 else 0.0
        exy2 = ex * ex + ey * ey
        inv_exy2 = 1.0 / exy2 if exy2 > 0.0 else 0.0
        zlo, zhi = min(az, bz), max(az, bz)
        for i in range(i0, i1 + 1):
            px = origin[0] + spacing * i - ax
            for j in range(j0, j1 + 1):
                py = origin[1] + spacing * j - ay
                # Distance in the xy plane to the segment's projection bounds the 3D distance
                # from below: it culls the column or narrows its z range.
                txy = min(1.0, max(0.0, (px * ex + py * ey) * inv_exy2))
                qx, qy = px - txy * ex, py - txy * ey
                dxy2 = qx * qx + qy * qy
                if dxy2 >= reach * reach:
                    continue
                half = math.sqrt(reach * reach - dxy2)
                k0 = max(0, int(math.floor((zlo - half - origin[2]) * inv)))
                k1 = min(nz - 1, int(math.ceil((zhi + half - origin[2]) * inv)))
                for k in range(k0, k1 + 1):
                    pz = origin[2] + spacing * k - az
                    t = (px * ex + py * ey + pz * ez) * inv_l2
                    t = min(1.0, max(0.0, t))
                    dx = px - t * ex
                    dy = py - t * ey
                    dz = pz - t * ez
                    d = math.sqrt(dx * dx + dy * dy + dz * dz) - (ra + t * (rb - ra))
                    if d < out[i, j, k]:
                        out[i, j, k] = d


@numba.njit(cache=True, nogil=True)
def _simplify(pts: np.ndarray, rad: np.ndarray, tol: float, max_len: float) -> np.ndarray:
    """Indices of a greedy polyline simplification (each sample within ``tol`` of its segment,
    radius within ``tol`` of linear interpolation, segments at most ``max_len`` long)."""
    n = pts.shape[0]
    keep = [0]
    a = 0
    while a < n - 1:
        b = a + 1
        while b + 1 < n:
            c = b + 1
            e = pts[c] - pts[a]
            length = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
            if length > max_len:
                break
            ok = True
            for m in range(a + 1, c):
                w = pts[m] - pts[a]
                t = (w[0] * e[0] + w[1] * e[1] + w[2] * e[2]) / (length * length)
                t = min(1.0, max(0.0, t))
                dx, dy, dz = w[0] - t * e[0], w[1] - t * e[1], w[2] - t * e[2]
                r_lin = rad[a] + t * (rad[c] - rad[a])
                if dx * dx + dy * dy + dz * dz > tol * tol or abs(rad[m] - r_lin) > tol:
                    ok = False
                    break
            if not ok:
                break
            b = c
        keep.append(b)
        a = b
    return np.array(keep)


@numba.njit(cache=True, nogil=True)
def _smooth_min_into(out: np.ndarray, other: np.ndarray, k: float, lo: np.ndarray) -> None:
    """out[box] = smin(out[box], other) with the polynomial smooth minimum of width k.

    ``other`` covers the box of ``out`` starting at voxel ``lo``.
    """
    ox, oy, oz = other.shape
    for i in range(ox):
        for j in range(oy):
            for m in range(oz):
                a = out[lo[0] + i, lo[1] + j, lo[2] + m]
                b = other[i, j, m]
                if k > 0.0:
                    h = min(1.0, max(0.0, 0.5 + 0.5 * (b - a) / k))
                    d = b * (1.0 - h) + a * h - k * h * (1.0 - h)
                else:
                    d = min(a, b)
                out[lo[0] + i, lo[1] + j, lo[2] + m] = d


def _segments(vessel: Vessel) -> tuple[np.ndarray, np.ndarray]:
    idx = _simplify(vessel.centerline_mm, vessel.radius_mm, _SEGMENT_TOL_MM, _SEGMENT_MAX_MM)
    return np.ascontiguousarray(vessel.centerline_mm[idx]), np.ascontiguousarray(
        vessel.radius_mm[idx]
    )


def vessel_bounds(vessels: dict[str, Vessel]) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners (mm) of the box holding every vessel tube."""
    lo = np.min(
        [np.min(v.centerline_mm - v.radius_mm[:, None], axis=0) for v in vessels.values()], axis=0
    )
    hi = np.max(
        [np.max(v.centerline_mm + v.radius_mm[:, None], axis=0) for v in vessels.values()], axis=0
    )
    return lo, hi


def build_lumen_sdf(
    vessels: dict[str, Vessel],
    spacing_mm: float = 0.5,
    margin_mm: float = 3.0,
    band_mm: float = 3.0,
    smooth_k_mm: float = 1.0,
) -> SDFGrid:
    """Voxel SDF of the lumen of a vessel tree (negative inside), float32.

    Args:
        vessels: Vessel tree; parents must come before their children.
        spacing_mm: Voxel size.
        margin_mm: Free space around the tubes' bounding box.
        band_mm: Values are exact up to this distance outside the lumen and clamped to it
            beyond (inside the lumen they are exact everywhere).
        smooth_k_mm: Width of the smooth minimum that fillets each ostium.
    """
    lo, hi = vessel_bounds(vessels)
    lo = lo - margin_mm
    hi = hi + margin_mm
    shape = tuple(int(n) for n in np.ceil((hi - lo) / spacing_mm).astype(int) + 1)
    # Tubes are exact up to band + k, so the smooth minimum sees true values wherever its
    # result can fall below the final clamp at ``band_mm`` (no seams at the branch boxes).
    fill = band_mm + smooth_k_mm
    values = np.full(shape, fill, dtype=np.float32)
    origin = lo.astype(np.float64)
    roots = [v for v in vessels.values() if v.parent is None]
    for v in roots:
        pts, rad = _segments(v)
        _tube_min_into(values, origin, float(spacing_mm), pts, rad, fill)
    for v in vessels.values():
        if v.parent is None:
            continue
        pts, rad = _segments(v)
        reach = float(np.max(rad)) + fill
        b_lo = np.maximum(0, np.floor((pts.min(axis=0) - reach - origin) / spacing_mm).astype(int))
        b_hi = np.minimum(
            np.array(shape) - 1,
            np.ceil((pts.max(axis=0) + reach - origin) / spacing_mm).astype(int),
        )
        local = np.full(tuple(b_hi - b_lo + 1), fill, dtype=np.float32)
        _tube_min_into(local, origin + spacing_mm * b_lo, float(spacing_mm), pts, rad, fill)
        _smooth_min_into(values, local, float(smooth_k_mm), b_lo.astype(np.int64))
    np.minimum(values, band_mm, out=values)
    return SDFGrid(values=values, origin_mm=origin, spacing_mm=float(spacing_mm))
