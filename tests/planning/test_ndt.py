"""Tests of the boundary distance, local thickness and normalized distance transform."""

from __future__ import annotations

import numpy as np
import pytest

from kvd.planning import (
    PlanningError,
    as_vessel_mask,
    boundary_distance,
    local_thickness,
    normalized_distance_transform,
)
from kvd.planning.synthetic import arch_mask, tube_mask

WIDTHS_PX = (3, 10, 40, 120)


def _centre_rows(mask: np.ndarray) -> np.ndarray:
    rows = np.flatnonzero(mask.any(axis=1))
    mid = 0.5 * (rows[0] + rows[-1])
    return rows[np.abs(rows - mid) <= 0.5]  # one row (odd width) or the two middle ones


@pytest.mark.parametrize("method", ["local", "paper"])
@pytest.mark.parametrize("width_px", WIDTHS_PX)
def test_ndt_range_wall_and_centreline(width_px: int, method: str) -> None:
    mask = tube_mask(width_px, shape=(200, 520))
    h = normalized_distance_transform(mask, method)
    assert h.shape == mask.shape and h.dtype == np.float32
    assert h.min() >= 0.0 and h.max() <= 1.0
    assert np.all(h[~mask] == 0.0)
    # Away from the tube ends (where the paper's disc kernel hangs over the end).
    cols = slice(150, 370)
    centre = h[_centre_rows(mask)][:, cols]
    assert centre.min() >= 0.9, (width_px, method, centre.min())
    rows = np.flatnonzero(mask.any(axis=1))
    edge = h[[rows[0], rows[-1]]][:, cols]
    # Local: edge pixels sit half a pixel inside the wall, H = 0.5 / (radius - 0.5) there.
    # Paper: D = 1 over (max D times the ~half of the disc that lies inside the tube).
    bound = min(0.5, 1.0 / (0.5 * width_px)) if method == "local" else 2.5 / (0.5 * width_px)
    assert edge.max() <= min(0.9, bound), (width_px, method, edge.max())


def test_ndt_monotone_from_wall_to_centre() -> None:
    mask = tube_mask(40, shape=(200, 400))
    h = normalized_distance_transform(mask)
    rows = np.flatnonzero(mask.any(axis=1))
    profile = h[rows[0] : rows[0] + 20, 200]
    assert np.all(np.diff(profile) > 0)


def test_local_ndt_normalizes_thin_and_wide_vessels_in_one_image() -> None:
    mask = np.zeros((400, 600), dtype=bool)
    mask[40:50, 50:550] = True  # 10 px wide
    mask[150:350, 50:550] = True  # 200 px wide
    h_local = normalized_distance_transform(mask, "local")
    h_paper = normalized_distance_transform(mask, "paper")
    assert h_local[44:46, 200:400].min() >= 0.9
    assert h_local[249:251, 200:400].min() >= 0.9
    # The literal form scales a thin vessel by its share of the wide vessel's disc (~pi/4).
    thin_paper = float(np.median(h_paper[44:46, 200:400]))
    assert 0.6 < thin_paper < 0.9, thin_paper


def test_ndt_high_on_every_branch_centreline() -> None:
    vessels = arch_mask((512, 512))
    h = normalized_distance_transform(vessels.mask)
    for name, (x, y) in vessels.targets_px.items():
        window = h[round(y) - 2 : round(y) + 3, round(x) - 2 : round(x) + 3]
        assert window.max() >= 0.9, name
    x, y = vessels.start_px
    assert h[round(y) - 2 : round(y) + 3, round(x) - 2 : round(x) + 3].max() >= 0.9


def test_boundary_distance_and_local_thickness_across_a_tube() -> None:
    mask = tube_mask(41, shape=(120, 300))
    d = boundary_distance(mask)
    assert np.all(d[~mask] == 0.0)
    rows = np.flatnonzero(mask.any(axis=1))
    assert d[rows[0], 150] == pytest.approx(1.0)
    assert d[rows[20], 150] == pytest.approx(21.0)
    lt = local_thickness(mask, d)
    assert np.all(lt[mask] >= d[mask])
    assert np.all(lt[~mask] == 0.0)
    # The same radius from wall to wall: the disc centred on the axis covers the whole width.
    assert np.allclose(lt[rows, 150], 21.0)


def test_mask_accepts_bool_and_uint8_255() -> None:
    mask = tube_mask(10, shape=(64, 128))
    h_bool = normalized_distance_transform(mask)
    h_255 = normalized_distance_transform(mask.astype(np.uint8) * 255)
    assert np.array_equal(h_bool, h_255)


@pytest.mark.parametrize(
    ("mask", "message"),
    [
        (np.zeros((32, 32), dtype=bool), "empty"),
        (np.ones((32, 32), dtype=np.float32), "dtype"),
        (np.ones((4, 32, 32), dtype=bool), "2-D"),
        ([[1, 1], [1, 1]], "numpy array"),
    ],
)
def test_bad_masks_raise_planning_error(mask: object, message: str) -> None:
    with pytest.raises(PlanningError, match=message):
        normalized_distance_transform(mask)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=message):  # PlanningError is a ValueError
        as_vessel_mask(mask)  # type: ignore[arg-type]


def test_bad_method_and_dist_shape() -> None:
    mask = tube_mask(10, shape=(64, 128))
    with pytest.raises(PlanningError, match="method"):
        normalized_distance_transform(mask, "gauss")  # type: ignore[arg-type]
    with pytest.raises(PlanningError, match="shape"):
        normalized_distance_transform(mask, dist=np.zeros((3, 3), np.float32))


def test_burrs_on_the_wall_stay_near_zero() -> None:
    mask = tube_mask(40, shape=(160, 400))
    top = int(np.flatnonzero(mask.any(axis=1))[0])
    cols = np.arange(40, 360, 16)
    mask[top - 1, cols] = True  # one-pixel burrs
    mask[top - 1, cols + 5] = True  # two-pixel burrs
    mask[top - 2, cols + 5] = True
    h = normalized_distance_transform(mask)
    assert h[top - 1, cols].max() <= 0.1
    assert h[top - 2 : top, cols + 5].max() <= 0.1
    assert h[mask].max() == pytest.approx(1.0)


def test_uncovered_pixels_take_their_neighbours_radius() -> None:
    from kvd.planning.ndt import _fill_uncovered

    m = np.ones((5, 6), dtype=np.uint8)
    m[:, 5] = 0
    lt = np.full((5, 6), 7.0, dtype=np.float32)
    lt[:, 5] = 0.0
    lt[2, 2] = 9.0
    lt[0, 0] = lt[0, 1] = lt[1, 0] = lt[1, 1] = 0.0  # two passes needed for (0, 0)
    _fill_uncovered(lt, m)
    assert lt[1, 1] == 9.0 and lt[0, 1] == 7.0 and lt[0, 0] == 9.0
    assert np.all(lt[:, 5] == 0.0)
