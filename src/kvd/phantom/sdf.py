"""Lumen signed-distance field on a voxel grid, with trilinear lookups (value and gradient).

Sign convention: the value is the signed distance in mm to the lumen wall, **negative inside
the lumen**, positive in the wall/outside. Its gradient points outward (toward the wall), so a
wire node of radius ``a`` touches the wall when ``phi(x) > -a``.

Samples sit at voxel centres ``origin_mm + spacing_mm * (i, j, k)``. Points outside the grid
read as far outside the lumen (``OUTSIDE_MM``) with a gradient pointing back to the grid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike

OUTSIDE_MM = 10.0


@numba.njit(cache=True, fastmath=True, nogil=True)
def sdf_lookup(
    values: np.ndarray, origin: np.ndarray, inv_spacing: float, x: float, y: float, z: float
) -> tuple[float, float, float, float]:
    """Trilinear value and gradient of a voxel-centred SDF at one point (mm).

    Returns ``(phi, dphi_dx, dphi_dy, dphi_dz)``. Written by hand because it runs in the
    innermost loop of the rod solver (numba-compiled); SciPy's interpolators cannot be
    called from numba code.
    """
    nx, ny, nz = values.shape
    fx = (x - origin[0]) * inv_spacing
    fy = (y - origin[1]) * inv_spacing
    fz = (z - origin[2]) * inv_spacing
    if fx < 0.0 or fy < 0.0 or fz < 0.0 or fx > nx - 1.0 or fy > ny - 1.0 or fz > nz - 1.0:
        # Outside the grid: push back toward its centre.
        cx = 0.5 * (nx - 1) - fx
        cy = 0.5 * (ny - 1) - fy
        cz = 0.5 * (nz - 1) - fz
        n = np.sqrt(cx * cx + cy * cy + cz * cz) + 1e-12
        return OUTSIDE_MM, -cx / n, -cy / n, -cz / n
    i = min(int(fx), nx - 2)
    j = min(int(fy), ny - 2)
    k = min(int(fz), nz - 2)
    tx = fx - i
    ty = fy - j
    tz = fz - k
    c000 = values[i, j, k]
    c100 = values[i + 1, j, k]
    c010 = values[i, j + 1, k]
    c110 = values[i + 1, j + 1, k]
    c001 = values[i, j, k + 1]
    c101 = values[i + 1, j, k + 1]
    c011 = values[i, j + 1, k + 1]
    c111 = values[i + 1, j + 1, k + 1]
    c00 = c000 + (c100 - c000) * tx
    c10 = c010 + (c110 - c010) * tx
    c01 = c001 + (c101 - c001) * tx
    c11 = c011 + (c111 - c011) * tx
    c0 = c00 + (c10 - c00) * ty
    c1 = c01 + (c11 - c01) * ty
    phi = c0 + (c1 - c0) * tz
    # Analytic derivatives of the trilinear interpolant.
    dx0 = (c100 - c000) + ((c110 - c010) - (c100 - c000)) * ty
    dx1 = (c101 - c001) + ((c111 - c011) - (c101 - c001)) * ty
    gx = (dx0 + (dx1 - dx0) * tz) * inv_spacing
    gy = ((c10 - c00) + ((c11 - c01) - (c10 - c00)) * tz) * inv_spacing
    gz = (c1 - c0) * inv_spacing
    return phi, gx, gy, gz


@numba.njit(cache=True, nogil=True)
def _bspline2(u: float, n: int) -> tuple[int, float, float, float, float, float, float]:
    """Quadratic B-spline stencil along one axis: first index, weights, derivatives (voxel units).

    ``u`` is the coordinate in voxel units; the stencil covers voxels ``i0 - 1 .. i0 + 1``
    around the nearest centre ``i0`` (second derivatives are 1, -2, 1).
    """
    i0 = int(np.floor(u + 0.5))
    i0 = min(max(i0, 1), n - 2)
    t = u - i0
    a = 0.5 - t
    b = 0.5 + t
    return i0 - 1, 0.5 * a * a, 0.75 - t * t, 0.5 * b * b, -a, -2.0 * t, b


@numba.njit(cache=True, fastmath=True, nogil=True)
def sdf_lookup_smooth(
    values: np.ndarray, origin: np.ndarray, inv_spacing: float, x: float, y: float, z: float
) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """Quadratic B-spline value, gradient and Hessian of a voxel-centred SDF at one point (mm).

    Returns ``(phi, gx, gy, gz, hxx, hyy, hzz, hxy, hxz, hyz)``. Unlike the trilinear
    :func:`sdf_lookup`, the gradient is continuous (the field is C1) and the Hessian carries
    the wall curvature, which a Newton contact solve needs: without it the model is softer
    than the wall tangentially and the iterates of a node pressed on a curved wall cycle.
    The B-spline approximates rather than interpolates; on a signed distance its bias is
    about ``spacing^2 / 8`` times the mean curvature sum (a few micrometres for vessels of a
    few mm at 0.5 mm voxels), and it is exact for planes. Hand-written for the same reason
    as :func:`sdf_lookup` (numba inner loop). Outside the grid it reads ``OUTSIDE_MM``.
    """
    nx, ny, nz = values.shape
    fx = (x - origin[0]) * inv_spacing
    fy = (y - origin[1]) * inv_spacing
    fz = (z - origin[2]) * inv_spacing
    if fx < 0.0 or fy < 0.0 or fz < 0.0 or fx > nx - 1.0 or fy > ny - 1.0 or fz > nz - 1.0:
        cx = 0.5 * (nx - 1) - fx
        cy = 0.5 * (ny - 1) - fy
        cz = 0.5 * (nz - 1) - fz
        n = np.sqrt(cx * cx + cy * cy + cz * cz) + 1e-12
        return OUTSIDE_MM, -cx / n, -cy / n, -cz / n, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    i, wx0, wx1, wx2, dx0, dx1, dx2 = _bspline2(fx, nx)
    j, wy0, wy1, wy2, dy0, dy1, dy2 = _bspline2(fy, ny)
    k, wz0, wz1, wz2, dz0, dz1, dz2 = _bspline2(fz, nz)
    wx = (wx0, wx1, wx2)
    wy = (wy0, wy1, wy2)
    wz = (wz0, wz1, wz2)
    dx = (dx0, dx1, dx2)
    dy = (dy0, dy1, dy2)
    dz = (dz0, dz1, dz2)
    ddw = (1.0, -2.0, 1.0)
    phi = gx = gy = gz = hxx = hyy = hzz = hxy = hxz = hyz = 0.0
    for a in range(3):
        for b in range(3):
            s0 = 0.0  # sums along z of value, first and second z-derivative weights
            s1 = 0.0
            s2 = 0.0
            for c in range(3):
                v = values[i + a, j + b, k + c]
                s0 += wz[c] * v
                s1 += dz[c] * v
                s2 += ddw[c] * v
            wxy = wx[a] * wy[b]
            phi += wxy * s0
            gx += dx[a] * wy[b] * s0
            gy += wx[a] * dy[b] * s0
            gz += wxy * s1
            hxx += ddw[a] * wy[b] * s0
            hyy += wx[a] * ddw[b] * s0
            hzz += wxy * s2
            hxy += dx[a] * dy[b] * s0
            hxz += dx[a] * wy[b] * s1
            hyz += wx[a] * dy[b] * s1
    h2 = inv_spacing * inv_spacing
    return (
        phi,
        gx * inv_spacing,
        gy * inv_spacing,
        gz * inv_spacing,
        hxx * h2,
        hyy * h2,
        hzz * h2,
        hxy * h2,
        hxz * h2,
        hyz * h2,
    )


@numba.njit(cache=True, nogil=True)
def _lookup_many(values, origin, inv_spacing, pts, out_phi, out_grad):
    for n in range(pts.shape[0]):
        phi, gx, gy, gz = sdf_lookup(values, origin, inv_spacing, pts[n, 0], pts[n, 1], pts[n, 2])
        out_phi[n] = phi
        out_grad[n, 0] = gx
        out_grad[n, 1] = gy
        out_grad[n, 2] = gz


@dataclass
class SDFGrid:
    """A voxel-centred lumen SDF (mm), negative inside the lumen.

    Attributes:
        values: float32 array (nx, ny, nz) of signed distances in mm.
        origin_mm: (3,) position of the centre of voxel (0, 0, 0).
        spacing_mm: Voxel edge length (mm).
    """

    values: np.ndarray
    origin_mm: np.ndarray
    spacing_mm: float

    def __post_init__(self) -> None:
        self.values = np.ascontiguousarray(self.values, dtype=np.float32)
        self.origin_mm = np.asarray(self.origin_mm, dtype=np.float64).reshape(3)
        if self.values.ndim != 3 or min(self.values.shape) < 2:
            raise ValueError(
                f"SDFGrid.values must be 3D with >= 2 voxels per axis, got {self.values.shape}"
            )
        if not self.spacing_mm > 0:
            raise ValueError(f"SDFGrid.spacing_mm must be > 0, got {self.spacing_mm}")

    @property
    def inv_spacing(self) -> float:
        return 1.0 / float(self.spacing_mm)

    @property
    def extent_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) corners of the sampled box (voxel centres)."""
        upper = self.origin_mm + self.spacing_mm * (np.array(self.values.shape) - 1)
        return self.origin_mm.copy(), upper

    def query(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) and gradient (N, 3) at points (N, 3) in mm."""
        pts = np.ascontiguousarray(np.atleast_2d(points_mm), dtype=np.float64)
        if pts.shape[-1] != 3:
            raise ValueError(f"points_mm must have shape (N, 3), got {pts.shape}")
        phi = np.empty(len(pts))
        grad = np.empty((len(pts), 3))
        _lookup_many(self.values, self.origin_mm, self.inv_spacing, pts, phi, grad)
        return phi, grad

    @classmethod
    def from_function(
        cls,
        fn: Callable[[np.ndarray], np.ndarray],
        lower_mm: ArrayLike,
        upper_mm: ArrayLike,
        spacing_mm: float,
    ) -> SDFGrid:
        """Sample a vectorised signed-distance function ``fn(points (N, 3)) -> (N,)`` on a grid.

        Handy for tests and simple analytic phantoms (a straight tube, a blind end).
        """
        lower = np.asarray(lower_mm, dtype=np.float64)
        upper = np.asarray(upper_mm, dtype=np.float64)
        shape = np.maximum(2, np.ceil((upper - lower) / spacing_mm).astype(int) + 1)
        axes = [lower[d] + spacing_mm * np.arange(shape[d]) for d in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        values = np.asarray(fn(grid), dtype=np.float32).reshape(tuple(shape))
        return cls(values=values, origin_mm=lower, spacing_mm=spacing_mm)
