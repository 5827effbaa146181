"""Explicit observation: pixels follow the paper's blending formula."""

import numpy as np
import pytest

from kvd.envs.observations import ExplicitMarks, disc_mask, explicit_observation


def _blend(value, rgb, alpha):
    return np.rint((1 - alpha) * value + alpha * np.asarray(rgb, float)).astype(np.uint8)


def test_pixels_at_tip_target_path_and_elsewhere():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    marks = ExplicitMarks(tip_radius_px=2.0, target_radius_px=3.0, path_radius_px=1.0)
    tip, target = np.array([10.5, 20.5]), np.array([40.5, 5.5])
    path = np.array([[10.5, 20.5], [20.5, 20.5], [30.5, 10.5], [40.5, 5.5]])
    out = explicit_observation(img, tip, target, path, marks)
    # tip pixel (x=10, y=20): case 1 wins over the path point at the same place
    assert np.array_equal(out[20, 10], _blend(img[20, 10], marks.tip_rgb, marks.tip_alpha))
    # target pixel: case 2 (also on the path)
    assert np.array_equal(out[5, 40], _blend(img[5, 40], marks.target_rgb, marks.target_alpha))
    # a path point away from tip and target: case 3
    assert np.array_equal(out[10, 30], _blend(img[10, 30], marks.path_rgb, marks.path_alpha))
    # far from everything: unchanged
    assert np.array_equal(out[35, 2], img[35, 2])
    # radius: the pixel centre 2.0 px from the tip is inside R1 = 2, 3 px away is not the tip
    assert np.array_equal(out[22, 10], _blend(img[22, 10], marks.tip_rgb, marks.tip_alpha))
    assert not np.array_equal(out[23, 10], _blend(img[23, 10], marks.tip_rgb, marks.tip_alpha))
    assert out.dtype == np.uint8 and out.shape == img.shape


def test_disc_mask_counts_pixel_centres():
    m = disc_mask((9, 9), np.array([[4.5, 4.5]]), 1.0)
    assert m.sum() == 5  # the centre pixel and its 4 neighbours
    assert not disc_mask((9, 9), np.array([[100.0, 100.0]]), 3.0).any()


def test_marks_validation_names_field():
    with pytest.raises(ValueError, match="tip_alpha"):
        ExplicitMarks(tip_alpha=1.5)
    with pytest.raises(ValueError, match="path_radius_px"):
        ExplicitMarks(path_radius_px=0.0)
