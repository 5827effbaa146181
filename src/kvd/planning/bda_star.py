"""BDA-star (paper eq. 2): A* over vessel pixels with a boundary-distance penalty from the NDT."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numba
import numpy as np

from kvd.config.env import PlannerConfig
from kvd.planning.mask import PlanningError, as_vessel_mask
from kvd.planning.ndt import (
    NDTMethod,
    boundary_distance,
    normalized_distance_transform,
)

# 8-connected moves (dx, dy) and their lengths; the index is stored as each pixel's parent.
_DX = np.array([1, 1, 0, -1, -1, -1, 0, 1], dtype=np.int64)
_DY = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
_LEN = np.array([1.0, math.sqrt(2.0)] * 4, dtype=np.float64)


@dataclass(frozen=True, eq=False)  # eq on array fields would raise; compare fields instead
class PlannedPath:
    """A planned path over the vessel mask, start to goal, in image pixels (x right, y down).

    Attributes:
        points_px: ``(N, 2)`` int64 ``(x, y)`` of the 8-connected pixel path, start first.
        resampled_px: ``(M, 2)`` float64 ``(x, y)`` points every ``spacing_px`` of arc length
            along ``points_px`` (first and last point included, so the last gap may be shorter).
        spacing_px: Arc-length spacing of ``resampled_px``.
        length_px: Length of the pixel path (1 per straight step, sqrt 2 per diagonal one).
        length_mm: ``length_px * mm_per_px`` when a scale was given, else None.
        cost: Total BDA-star cost of the path (equals ``length_px`` at w = 0).
        mean_ndt: Mean NDT over the path pixels.
        min_ndt: Minimum NDT over the path pixels.
        mean_boundary_px: Mean distance to the nearest non-vessel pixel over the path pixels.
        min_boundary_px: Minimum of that distance.
        start_px: ``(x, y)`` the path starts at (after snapping).
        goal_px: ``(x, y)`` the path ends at (after snapping).
        snap_px: How far start and goal were moved to reach the vessel.
        n_expanded: Pixels the search closed (a measure of its work).
    """

    points_px: np.ndarray
    resampled_px: np.ndarray
    spacing_px: float
    length_px: float
    length_mm: float | None
    cost: float
    mean_ndt: float
    min_ndt: float
    mean_boundary_px: float
    min_boundary_px: float
    start_px: tuple[int, int]
    goal_px: tuple[int, int]
    snap_px: tuple[float, float]
    n_expanded: int

    def locate(self, point_px: tuple[float, float] | np.ndarray) -> tuple[float, float]:
        """Distance from a point to the path and how far along the path its foot lies.

        Projects onto the segments of :attr:`points_px` (so arc lengths add up to
        :attr:`length_px`), e.g. to score a tip position against the planned path.

        Args:
            point_px: ``(x, y)`` in px.

        Returns:
            ``(distance_px, along_px)``: distance to the nearest point of the path, and the
            arc length from the path start to that point.
        """
        q = np.asarray(point_px, dtype=np.float64).reshape(2)
        p = self.points_px.astype(np.float64)
        if len(p) == 1:
            return float(np.hypot(*(q - p[0]))), 0.0
        a, ab = p[:-1], np.diff(p, axis=0)
        seg_len2 = np.einsum("ij,ij->i", ab, ab)
        t = np.clip(np.einsum("ij,ij->i", q - a, ab) / seg_len2, 0.0, 1.0)
        dist = np.hypot(*(a + t[:, None] * ab - q).T)
        i = int(np.argmin(dist))
        seg_len = np.sqrt(seg_len2)
        return float(dist[i]), float(seg_len[:i].sum() + t[i] * seg_len[i])


@numba.njit(cache=True, nogil=True)
def _astar(node_cost, h_scale, start, goal, dx, dy, step_len):
    """A* on the 8-connected pixel grid of ``node_cost``, padded with a blocked border.

    ``node_cost <= 0`` marks blocked pixels; ``start``/``goal`` are flat indices into the
    padded array, whose one-pixel border must be blocked (so no bounds checks are needed).
    Moving between neighbours a, b costs ``|ab| * (c_a + c_b) / 2`` (the trapezoid rule
    for the integral of c along the segment). With ``h_scale <= min c`` the Euclidean
    heuristic ``h_scale * |n - goal|`` is admissible and consistent, so the first time the
    goal is popped its cost is optimal. Hand-written (numba, binary heap with lazy deletion)
    because no library A* takes this per-node cost and a pure-Python heapq loop costs
    microseconds per pixel, with ~10^6 vessel pixels in a camera frame; the heap is inlined
    because helper functions returning the grown arrays were ~30% slower and took ~2 s
    longer to compile (measured here).

    Returns:
        (flat indices of the path start..goal, or empty if unreachable; cost; n_expanded).
    """
    h, w = node_cost.shape
    n = h * w
    cost = node_cost.ravel()
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int8)
    closed = np.zeros(n, dtype=np.bool_)
    offset = dy * w + dx
    cap = 1 << 16
    keys = np.empty(cap, dtype=np.float64)
    items = np.empty(cap, dtype=np.int64)
    gy, gx = goal // w, goal % w
    g[start] = 0.0
    keys[0] = 0.0
    items[0] = start
    size = 1
    n_expanded = 0
    found = False
    while size > 0:
        # Pop the smallest key: move the last entry down from the root.
        u = items[0]
        size -= 1
        key = keys[size]
        item = items[size]
        i = 0
        while True:
            c = 2 * i + 1
            if c >= size:
                break
            if c + 1 < size and keys[c + 1] < keys[c]:
                c += 1
            if keys[c] >= key:
                break
            keys[i] = keys[c]
            items[i] = items[c]
            i = c
        if size > 0:
            keys[i] = key
            items[i] = item
        if closed[u]:
            continue
        closed[u] = True
        n_expanded += 1
        if u == goal:
            found = True
            break
        uy, ux = u // w, u % w
        cu = cost[u]
        gu = g[u]
        for k in range(8):
            v = u + offset[k]
            cv = cost[v]
            if cv <= 0.0 or closed[v]:
                continue
            ng = gu + step_len[k] * 0.5 * (cu + cv)
            if ng < g[v]:
                g[v] = ng
                parent[v] = k
                ex = ux + dx[k] - gx
                ey = uy + dy[k] - gy
                f = ng + h_scale * math.sqrt(float(ex * ex + ey * ey))
                # Push (f, v): grow when full, then sift up.
                if size == cap:
                    cap *= 2
                    nk = np.empty(cap, dtype=np.float64)
                    ni = np.empty(cap, dtype=np.int64)
                    nk[:size] = keys[:size]
                    ni[:size] = items[:size]
                    keys = nk
                    items = ni
                j = size
                while j > 0:
                    p = (j - 1) >> 1
                    if keys[p] <= f:
                        break
                    keys[j] = keys[p]
                    items[j] = items[p]
                    j = p
                keys[j] = f
                items[j] = v
                size += 1
    if not found:
        return np.empty(0, dtype=np.int64), np.inf, n_expanded
    count = 1
    v = goal
    while v != start:
        v -= offset[parent[v]]
        count += 1
    path = np.empty(count, dtype=np.int64)
    v = goal
    for i in range(count - 1, -1, -1):
        path[i] = v
        if i > 0:
            v -= offset[parent[v]]
    return path, g[goal], n_expanded


def resample_polyline(points: np.ndarray, spacing_px: float) -> np.ndarray:
    """Points every ``spacing_px`` of arc length along a polyline, both ends included.

    Args:
        points: ``(N, 2)`` polyline vertices.
        spacing_px: Arc-length spacing (> 0).

    Returns:
        ``(M, 2)`` float64; a single point for a zero-length polyline.
    """
    p = np.asarray(points, dtype=np.float64)
    if not spacing_px > 0:
        raise ValueError(f"spacing_px must be > 0, got {spacing_px}")
    seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    if total == 0.0:
        return p[:1].copy()
    n = int(np.floor(total / spacing_px + 1e-9))
    t = np.arange(n + 1) * spacing_px
    if total - t[-1] > 1e-9:
        t = np.append(t, total)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


class BDAStarPlanner:
    """BDA-star over one vessel mask; the distance maps are computed once and reused.

    The paper's eq. 2 reads ``f(n) = g(n) + h(n) + w H(n)``. Taken literally that rewards
    the wall (H is largest on the centreline), while the paper says a larger ``w`` keeps the
    path closer to the centre; so here the boundary term penalizes ``1 - H``, and it is
    charged per unit of path length rather than once per node, so the cost does not depend
    on how many pixels (straight or diagonal steps) a stretch of path takes:

        step cost(a -> b) = |ab| * (1 + w (1 - (H_a + H_b) / 2)),  h(n) = |n - goal|.

    The path cost is thus the integral of ``1 + w (1 - H)`` along the path (trapezoid rule
    per step), which scikit-image's ``MCP_Geometric`` computes exactly for the cost array
    ``1 + w (1 - H)``: the tests check the two agree. Every step costs at least its length
    (``H <= 1``), so the Euclidean heuristic stays admissible; ``w = 0`` is plain A* with
    Euclidean step lengths.

    Args:
        mask: Binary vessel mask (bool or integer, non-zero = vessel), ``(H, W)``.
        config: Planner settings (paper defaults).
        ndt: Precomputed NDT of ``mask`` (e.g. from a cache), else computed here.
        boundary_px: Precomputed boundary distance of ``mask``, else computed here.

    Raises:
        PlanningError: Bad or empty mask, or maps of the wrong shape.
    """

    def __init__(
        self,
        mask: np.ndarray,
        config: PlannerConfig | None = None,
        *,
        ndt: np.ndarray | None = None,
        boundary_px: np.ndarray | None = None,
    ) -> None:
        self.config = config or PlannerConfig()
        self.mask = as_vessel_mask(mask).astype(bool)
        shape = self.mask.shape
        for name, arr in (("ndt", ndt), ("boundary_px", boundary_px)):
            if arr is not None and (not isinstance(arr, np.ndarray) or arr.shape != shape):
                got = getattr(arr, "shape", type(arr).__name__)
                raise PlanningError(f"{name} must have the mask's shape {shape}, got {got}")
        self.boundary_px = (
            boundary_distance(self.mask) if boundary_px is None else boundary_px.astype(np.float32)
        )
        self.ndt = (
            normalized_distance_transform(
                self.mask, cast(NDTMethod, self.config.ndt_method), dist=self.boundary_px
            )
            if ndt is None
            else ndt.astype(np.float32)
        )
        if ndt is not None and not (np.all(np.isfinite(ndt)) and 0 <= ndt.min() <= ndt.max() <= 1):
            raise PlanningError(
                f"ndt must lie in [0, 1], got [{np.nanmin(ndt):g}, {np.nanmax(ndt):g}]"
            )
        self._costs: dict[float, tuple[np.ndarray, float]] = {}
        self._vessel_yx: np.ndarray | None = None

    def node_cost(self, boundary_weight: float | None = None) -> np.ndarray:
        """Cost per unit length ``1 + w (1 - H)`` inside the vessel, 0 (blocked) outside."""
        return self._cost(self._weight(boundary_weight))[0][1:-1, 1:-1]

    def _weight(self, boundary_weight: float | None) -> float:
        if boundary_weight is None:
            return self.config.boundary_weight
        PlannerConfig(boundary_weight=boundary_weight)  # validates the range
        return float(boundary_weight)

    def _cost(self, w: float) -> tuple[np.ndarray, float]:
        if w not in self._costs:
            c = np.zeros((self.mask.shape[0] + 2, self.mask.shape[1] + 2))
            inner = c[1:-1, 1:-1]
            inner[...] = 1.0 + w * (1.0 - self.ndt)
            inner[~self.mask] = 0.0  # blocked; so is the one-pixel border the search relies on
            self._costs = {w: (c, float(inner[self.mask].min()))}  # keep one: they are large
        return self._costs[w]

    def snap(
        self, point_px: tuple[float, float] | np.ndarray, *, name: str = "point"
    ) -> tuple[tuple[int, int], float]:
        """The vessel pixel a start/goal point plans from, and how far it moved.

        Args:
            point_px: ``(x, y)`` in px (may be fractional or outside the image).
            name: ``"start"`` or ``"goal"``, for error messages.

        Returns:
            ``((x, y) int pixel, distance moved in px)``.

        Raises:
            PlanningError: Not two finite numbers, or no vessel pixel within the tolerance.
        """
        p = np.asarray(point_px, dtype=np.float64).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise PlanningError(f"{name} must be two finite numbers (x, y) in px, got {point_px}")
        h, w = self.mask.shape
        xi, yi = int(np.floor(p[0] + 0.5)), int(np.floor(p[1] + 0.5))
        if 0 <= xi < w and 0 <= yi < h and self.mask[yi, xi]:
            return (xi, yi), float(np.hypot(p[0] - xi, p[1] - yi))
        tol = self.config.snap_tolerance_px
        r = int(math.ceil(tol)) + 1
        x0, x1 = max(xi - r, 0), min(xi + r + 1, w)
        y0, y1 = max(yi - r, 0), min(yi + r + 1, h)
        window = self.mask[y0:y1, x0:x1] if x0 < x1 and y0 < y1 else np.zeros((0, 0), bool)
        ys, xs = np.nonzero(window)
        if len(ys):
            d = np.hypot(xs + x0 - p[0], ys + y0 - p[1])
            i = int(np.argmin(d))
            if d[i] <= tol:
                return (int(xs[i] + x0), int(ys[i] + y0)), float(d[i])
        if self._vessel_yx is None:
            self._vessel_yx = np.argwhere(self.mask)
        d_all = np.hypot(self._vessel_yx[:, 1] - p[0], self._vessel_yx[:, 0] - p[1])
        j = int(np.argmin(d_all))
        near = (int(self._vessel_yx[j, 1]), int(self._vessel_yx[j, 0]))
        raise PlanningError(
            f"{name} ({p[0]:.1f}, {p[1]:.1f}) px is outside the vessel: the nearest vessel pixel "
            f"{near} is {d_all[j]:.1f} px away, more than snap_tolerance_px = {tol:g}"
        )

    def plan(
        self,
        start_px: tuple[float, float] | np.ndarray,
        goal_px: tuple[float, float] | np.ndarray,
        *,
        mm_per_px: float | None = None,
        boundary_weight: float | None = None,
    ) -> PlannedPath:
        """Plan the BDA-star path from ``start_px`` to ``goal_px`` (each ``(x, y)`` px).

        Args:
            start_px: Start, e.g. the guidewire tip; snapped into the vessel if just outside.
            goal_px: Goal, e.g. the target in a branch; snapped likewise.
            mm_per_px: Image scale for :attr:`PlannedPath.length_mm` (e.g.
                ``Calibration.mm_per_px``).
            boundary_weight: Overrides ``config.boundary_weight`` for this call (0: plain A*).

        Returns:
            The optimal path under the BDA-star cost.

        Raises:
            PlanningError: Start/goal too far outside the vessel, or not connected to each other.
        """
        if mm_per_px is not None and not (math.isfinite(mm_per_px) and mm_per_px > 0):
            raise PlanningError(f"mm_per_px must be finite and > 0, got {mm_per_px}")
        w = self._weight(boundary_weight)
        (sx, sy), s_move = self.snap(start_px, name="start")
        (gx, gy), g_move = self.snap(goal_px, name="goal")
        cost, h_scale = self._cost(w)
        width = self.mask.shape[1] + 2  # of the padded cost array
        flat, total, n_expanded = _astar(
            cost, h_scale, (sy + 1) * width + sx + 1, (gy + 1) * width + gx + 1, _DX, _DY, _LEN
        )
        if flat.size == 0:
            raise PlanningError(
                f"no vessel connection between start ({sx}, {sy}) px and goal ({gx}, {gy}) px: "
                f"they lie in separate parts of the mask"
            )
        pts = np.stack([flat % width - 1, flat // width - 1], axis=1)
        steps = np.abs(np.diff(pts, axis=0)).sum(axis=1)
        length = float(np.count_nonzero(steps == 1) + math.sqrt(2.0) * np.count_nonzero(steps == 2))
        ndt_on = self.ndt[pts[:, 1], pts[:, 0]]
        bd_on = self.boundary_px[pts[:, 1], pts[:, 0]]
        spacing = self.config.resample_spacing_px
        return PlannedPath(
            points_px=pts,
            resampled_px=resample_polyline(pts, spacing),
            spacing_px=spacing,
            length_px=length,
            length_mm=None if mm_per_px is None else length * mm_per_px,
            cost=float(total),
            mean_ndt=float(ndt_on.mean()),
            min_ndt=float(ndt_on.min()),
            mean_boundary_px=float(bd_on.mean()),
            min_boundary_px=float(bd_on.min()),
            start_px=(sx, sy),
            goal_px=(gx, gy),
            snap_px=(s_move, g_move),
            n_expanded=int(n_expanded),
        )


def plan_path(
    mask: np.ndarray,
    start_px: tuple[float, float] | np.ndarray,
    goal_px: tuple[float, float] | np.ndarray,
    config: PlannerConfig | None = None,
    *,
    mm_per_px: float | None = None,
) -> PlannedPath:
    """One-shot BDA-star: build a :class:`BDAStarPlanner` for ``mask`` and plan once.

    Use the planner class directly to plan several paths over the same mask: the NDT is
    the expensive part and is computed once per planner.
    """
    return BDAStarPlanner(mask, config).plan(start_px, goal_px, mm_per_px=mm_per_px)
