"""Tests of the BDA-star planner: path validity, centring, optimality, errors, snapping."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.graph import MCP_Geometric, route_through_array

from kvd.planning import (
    BDAStarPlanner,
    PlannedPath,
    PlannerConfig,
    PlanningError,
    plan_path,
    resample_polyline,
)
from kvd.planning.synthetic import arch_mask, disconnected_mask, tube_mask

BRANCHES = ("LSA", "LCA", "BCA")


@pytest.fixture(scope="module")
def arch():
    return arch_mask((400, 480))


@pytest.fixture(scope="module")
def planner(arch) -> BDAStarPlanner:
    return BDAStarPlanner(arch.mask)


def _assert_valid(path: PlannedPath, mask: np.ndarray) -> None:
    pts = path.points_px
    assert pts.ndim == 2 and pts.shape[1] == 2 and len(pts) >= 2
    steps = np.abs(np.diff(pts, axis=0))
    assert steps.max() == 1  # 8-connected ...
    assert np.all(steps.sum(axis=1) >= 1)  # ... and never standing still
    assert np.all(mask[pts[:, 1], pts[:, 0]])
    assert tuple(pts[0]) == path.start_px and tuple(pts[-1]) == path.goal_px
    assert len({tuple(p) for p in pts}) == len(pts)  # no pixel visited twice


@pytest.mark.parametrize("branch", BRANCHES)
def test_path_is_8_connected_inside_and_joins_the_points(arch, planner, branch) -> None:
    path = planner.plan(arch.start_px, arch.targets_px[branch], mm_per_px=0.25)
    _assert_valid(path, arch.mask)
    assert np.allclose(path.start_px, arch.start_px, atol=0.5)
    assert np.allclose(path.goal_px, arch.targets_px[branch], atol=0.5)
    steps = np.abs(np.diff(path.points_px, axis=0)).sum(axis=1)
    assert path.length_px == pytest.approx(np.sum(np.where(steps == 2, np.sqrt(2.0), 1.0)))
    assert path.length_mm == pytest.approx(0.25 * path.length_px)
    assert 0.0 <= path.min_ndt <= path.mean_ndt <= 1.0
    assert 1.0 <= path.min_boundary_px <= path.mean_boundary_px


@pytest.mark.parametrize("branch", BRANCHES)
def test_bda_star_keeps_further_from_the_wall_than_a_star(arch, planner, branch) -> None:
    bda = planner.plan(arch.start_px, arch.targets_px[branch])
    astar = planner.plan(arch.start_px, arch.targets_px[branch], boundary_weight=0.0)
    assert bda.mean_boundary_px > 1.5 * astar.mean_boundary_px
    # A* hugs the wall (1 px); BDA-star keeps several px off it even in the thinnest branch.
    assert bda.min_boundary_px >= 3.0 * astar.min_boundary_px
    assert bda.mean_ndt > astar.mean_ndt
    # At a small price in length.
    assert astar.length_px <= bda.length_px <= 1.15 * astar.length_px


def test_larger_weight_centres_the_path_more(arch, planner) -> None:
    goal = arch.targets_px["LCA"]
    means = [planner.plan(arch.start_px, goal, boundary_weight=w).mean_ndt for w in (0, 0.5, 8)]
    assert means[0] < means[1] < means[2]


def test_w0_matches_scikit_image_geometric_shortest_path(arch, planner) -> None:
    costs = np.where(arch.mask, 1.0, np.inf)
    for branch in BRANCHES:
        path = planner.plan(arch.start_px, arch.targets_px[branch], boundary_weight=0.0)
        start = path.start_px[::-1]
        goal = path.goal_px[::-1]
        route, cost = route_through_array(costs, start, goal, fully_connected=True, geometric=True)
        assert path.length_px == pytest.approx(cost, rel=0.01)
        assert path.cost == pytest.approx(path.length_px)


def test_bda_star_cost_is_optimal_against_exact_dijkstra(arch, planner) -> None:
    # MCP_Geometric charges |ab| (c_a + c_b) / 2 per move: exactly the BDA-star step cost.
    costs = planner.node_cost().copy()
    costs[~arch.mask] = np.inf
    mcp = MCP_Geometric(costs, fully_connected=True)
    path0 = planner.plan(arch.start_px, arch.targets_px["BCA"])
    cumulative, _ = mcp.find_costs([path0.start_px[::-1]])
    for branch in BRANCHES:
        path = planner.plan(arch.start_px, arch.targets_px[branch])
        gx, gy = path.goal_px
        assert path.cost == pytest.approx(cumulative[gy, gx], rel=1e-9)
        # The reported cost is the cost of the reported pixels.
        c = costs[path.points_px[:, 1], path.points_px[:, 0]]
        seg = np.hypot(*np.diff(path.points_px, axis=0).T)
        assert path.cost == pytest.approx(np.sum(seg * 0.5 * (c[1:] + c[:-1])), rel=1e-9)


@pytest.mark.parametrize("width_px", [3, 10, 40, 120])
def test_straight_tube_path_runs_on_the_centreline(width_px: int) -> None:
    mask = tube_mask(width_px, shape=(200, 420))
    rows = np.flatnonzero(mask.any(axis=1))
    y = float(rows[len(rows) // 2])
    planner = BDAStarPlanner(mask)
    path = planner.plan((30.0, y), (390.0, y))
    assert np.all(path.points_px[:, 1] == round(y))
    assert path.length_px == pytest.approx(360.0)
    # Away from the tube's square ends, whose corners pull the NDT down.
    middle = np.abs(path.points_px[:, 0] - 210) < 194 - width_px / 2
    mid = path.points_px[middle]
    assert len(mid) > 100
    assert planner.ndt[mid[:, 1], mid[:, 0]].min() >= 0.9


def test_resampled_points_are_evenly_spaced() -> None:
    mask = tube_mask(20, shape=(100, 300))
    planner = BDAStarPlanner(mask, PlannerConfig(resample_spacing_px=7.5))
    path = planner.plan((20, 50), (275, 50))
    d = np.hypot(*np.diff(path.resampled_px, axis=0).T)
    assert np.allclose(d[:-1], 7.5)
    assert 0.0 < d[-1] <= 7.5
    assert np.allclose(path.resampled_px[0], path.points_px[0])
    assert np.allclose(path.resampled_px[-1], path.points_px[-1])
    assert path.spacing_px == 7.5
    line = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 10.0]])
    assert np.allclose(resample_polyline(line, 5.0), [[0, 0], [3, 4], [3, 9], [3, 10]])
    assert resample_polyline(line[:1], 5.0).shape == (1, 2)


def test_points_just_outside_snap_to_the_nearest_vessel_pixel() -> None:
    mask = tube_mask(20, shape=(100, 300))  # rows 40..59, columns 16..283
    planner = BDAStarPlanner(mask)
    path = planner.plan((100.0, 30.0), (290.0, 50.0))
    assert path.start_px == (100, 40)
    assert path.goal_px == (283, 50)
    assert path.snap_px == pytest.approx((10.0, 7.0))
    # Outside the image, too.
    assert planner.snap((-3.0, 50.0), name="start") == ((16, 50), pytest.approx(19.0))


def test_points_too_far_outside_raise_with_the_distance() -> None:
    mask = tube_mask(20, shape=(100, 300))
    planner = BDAStarPlanner(mask, PlannerConfig(snap_tolerance_px=5.0))
    with pytest.raises(PlanningError, match=r"start \(100.0, 30.0\).*10.0 px away.*= 5"):
        planner.plan((100.0, 30.0), (200.0, 50.0))
    with pytest.raises(PlanningError, match=r"goal \(200.0, 95.0\).*36.0 px away"):
        planner.plan((100.0, 50.0), (200.0, 95.0))
    with pytest.raises(PlanningError, match="two finite numbers"):
        planner.plan((np.nan, 50.0), (200.0, 50.0))


def test_disconnected_points_raise_naming_both() -> None:
    mask = disconnected_mask((128, 192), width_px=12)
    with pytest.raises(PlanningError, match=r"start \(20, 32\).*goal \(150, 96\)"):
        plan_path(mask, (20, 32), (150, 96))


@pytest.mark.parametrize(
    ("mask", "message"),
    [
        (np.zeros((32, 32), dtype=np.uint8), "empty"),
        (np.ones((32, 32), dtype=np.float64), "dtype"),
        (np.ones((32,), dtype=bool), "2-D"),
    ],
)
def test_bad_masks_raise(mask: np.ndarray, message: str) -> None:
    with pytest.raises(PlanningError, match=message):
        BDAStarPlanner(mask)


def test_bad_inputs_and_config() -> None:
    mask = tube_mask(10, shape=(64, 128))
    with pytest.raises(PlanningError, match="ndt must have the mask's shape"):
        BDAStarPlanner(mask, ndt=np.zeros((3, 3), np.float32))
    with pytest.raises(PlanningError, match=r"ndt must lie in \[0, 1\]"):
        BDAStarPlanner(mask, ndt=np.full(mask.shape, 1.5, np.float32))
    planner = BDAStarPlanner(mask)
    with pytest.raises(PlanningError, match="mm_per_px"):
        planner.plan((20, 32), (100, 32), mm_per_px=0.0)
    with pytest.raises(ValueError, match="boundary_weight"):
        planner.plan((20, 32), (100, 32), boundary_weight=-1.0)
    for kwargs, field in [
        ({"boundary_weight": float("nan")}, "boundary_weight"),
        ({"snap_tolerance_px": -1.0}, "snap_tolerance_px"),
        ({"resample_spacing_px": 0.0}, "resample_spacing_px"),
        ({"ndt_method": "max"}, "ndt_method"),
    ]:
        with pytest.raises(ValueError, match=f"PlannerConfig.{field}"):
            PlannerConfig(**kwargs)  # type: ignore[arg-type]


def test_start_equal_to_goal_gives_a_one_pixel_path() -> None:
    mask = tube_mask(10, shape=(64, 128))
    path = plan_path(mask, (50, 32), (50, 32))
    assert path.points_px.tolist() == [[50, 32]]
    assert path.length_px == 0.0 and path.cost == 0.0
    assert path.resampled_px.shape == (1, 2)


def test_paper_ndt_method_plans_too(arch) -> None:
    planner = BDAStarPlanner(arch.mask, PlannerConfig(ndt_method="paper"))
    path = planner.plan(arch.start_px, arch.targets_px["LSA"])
    _assert_valid(path, arch.mask)
    astar = planner.plan(arch.start_px, arch.targets_px["LSA"], boundary_weight=0.0)
    assert path.mean_boundary_px > astar.mean_boundary_px


def test_locate_gives_distance_to_the_path_and_arc_length(arch, planner) -> None:
    mask = tube_mask(20, shape=(100, 300))
    path = plan_path(mask, (20, 50), (270, 50))
    assert path.locate((120.0, 44.0)) == pytest.approx((6.0, 100.0))
    assert path.locate((0.0, 50.0)) == pytest.approx((20.0, 0.0))
    assert path.locate((280.0, 50.0)) == pytest.approx((10.0, path.length_px))
    p = planner.plan(arch.start_px, arch.targets_px["BCA"])
    for k in (0, len(p.points_px) // 3, len(p.points_px) - 1):
        d, s = p.locate(p.points_px[k])
        assert d == pytest.approx(0.0, abs=1e-9)
        steps = np.hypot(*np.diff(p.points_px[: k + 1], axis=0).T)
        assert s == pytest.approx(steps.sum())
