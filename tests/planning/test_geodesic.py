import numpy as np
import pytest

from kvd.planning import PlanningError, geodesic_distance_field


def _y_mask() -> np.ndarray:
    """A trunk up the middle (x = 20) that forks at y = 20 into a left and a right arm."""
    m = np.zeros((60, 60), dtype=bool)
    m[20:58, 18:23] = True  # trunk, x 18-22, y 20-57
    for k in range(16):  # two diagonal arms up from (20, 20)
        m[19 - k : 22 - k, 18 - k : 23 - k] = True
        m[19 - k : 22 - k, 18 + k : 23 + k] = True
    return m


def test_straight_vessel_gives_the_distance_along_it():
    m = np.zeros((9, 40), dtype=bool)
    m[3:6, 2:38] = True
    f = geodesic_distance_field(m, np.array([2.5, 4.5]))
    assert f[4, 2] == 0.0
    np.testing.assert_allclose(f[4, 2:38], np.arange(36), atol=1e-9)


def test_a_point_in_the_other_branch_counts_the_way_back_through_the_fork():
    m = _y_mask()
    target = np.array([5.0, 5.0])  # top of the left arm
    f = geodesic_distance_field(m, target)
    right_top = (5, 35)  # (y, x): top of the right arm, 30 px from the target as the crow flies
    fork = (20, 20)
    assert f[right_top] > 1.25 * 30.0  # down the right arm to the fork, then up the left one
    # the way from the right arm's top passes the fork: at least its distance plus the climb
    assert f[right_top] >= f[fork] + 0.8 * np.hypot(15, 15)
    trunk = (50, 20)
    assert f[trunk] == pytest.approx(f[fork] + 30.0, abs=1.0)  # straight down the trunk


def test_pixels_off_the_vessel_take_the_nearest_vessel_pixel_plus_the_gap():
    m = np.zeros((9, 40), dtype=bool)
    m[3:6, 2:38] = True
    f = geodesic_distance_field(m, np.array([2.0, 4.0]))
    assert f[8, 10] == pytest.approx(f[5, 10] + 3.0)
    assert np.isfinite(f).all()


def test_a_piece_not_connected_to_the_target_is_infinitely_far():
    m = np.zeros((9, 40), dtype=bool)
    m[3:6, 2:15] = True
    m[3:6, 25:38] = True
    f = geodesic_distance_field(m, np.array([3.0, 4.0]))
    assert np.isfinite(f[4, 2:15]).all() and np.isinf(f[4, 25:38]).all()


def test_target_just_off_the_vessel_starts_at_its_nearest_vessel_pixel():
    m = np.zeros((9, 40), dtype=bool)
    m[3:6, 2:38] = True
    f = geodesic_distance_field(m, np.array([10.0, 7.0]))
    assert f[5, 10] == 0.0


def test_bad_input_is_refused():
    with pytest.raises(PlanningError, match="empty"):
        geodesic_distance_field(np.zeros((5, 5), bool), np.array([1.0, 1.0]))
    m = np.ones((5, 5), bool)
    with pytest.raises(PlanningError, match="off the"):
        geodesic_distance_field(m, np.array([7.0, 1.0]))
