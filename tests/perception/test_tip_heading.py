"""The tip heading measured on the frame: direction, foreshortening, blank discs, bad input."""

import numpy as np
import pytest

from kvd.perception.tip.heading import tip_heading


def _frame_with_wire(tip, direction, length=30.0, wire=15, lumen=155, shape=(80, 100)):
    """A lumen-grey frame with a 3 px wide wire ending at ``tip``, pointing along ``direction``."""
    h, w = shape
    img = np.full(shape, lumen, dtype=np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.asarray(direction, float) / np.hypot(*direction)
    rel = np.stack([xx - tip[0], yy - tip[1]], axis=-1)
    along = rel @ d  # negative behind the tip
    across = np.abs(rel @ np.array([-d[1], d[0]]))
    img[(along <= 0) & (along >= -length) & (across <= 1.5)] = wire
    return img


@pytest.mark.parametrize("angle_deg", [0, 37, 90, 155, -120])
def test_heading_points_from_the_wire_to_the_tip(angle_deg):
    a = np.radians(angle_deg)
    d = np.array([np.cos(a), np.sin(a)])
    tip = np.array([50.0, 40.0])
    v = tip_heading(_frame_with_wire(tip, d), tip, radius_px=9.0)
    assert np.hypot(*v) == pytest.approx(1.0, abs=0.15)  # in the image plane: full length
    assert float(v @ d) / np.hypot(*v) > np.cos(np.radians(8))


def test_a_light_wire_on_a_dark_lumen_is_seen_too():
    tip, d = np.array([50.0, 40.0]), np.array([0.0, -1.0])
    v = tip_heading(_frame_with_wire(tip, d, wire=230, lumen=60), tip, radius_px=9.0)
    assert v[1] < -0.8 and abs(v[0]) < 0.2


def test_a_foreshortened_tip_gives_a_shorter_vector():
    # A tip pointing out of the image plane shows only a short stub of wire in the disc.
    tip, d = np.array([50.0, 40.0]), np.array([1.0, 0.0])
    full = tip_heading(_frame_with_wire(tip, d), tip, radius_px=9.0)
    stub = tip_heading(_frame_with_wire(tip, d, length=3.0), tip, radius_px=9.0)
    assert np.hypot(*stub) < 0.6 * np.hypot(*full)
    assert stub[0] > 0


def test_no_wire_no_heading_and_the_mask_limits_the_search():
    tip = np.array([50.0, 40.0])
    blank = np.full((80, 100), 155, np.uint8)
    assert np.array_equal(tip_heading(blank, tip, 9.0), np.zeros(2))
    assert np.array_equal(tip_heading(blank, np.array([500.0, 500.0]), 9.0), np.zeros(2))
    img = _frame_with_wire(tip, np.array([1.0, 0.0]))
    mask = np.zeros(img.shape, bool)  # nothing is vessel: nothing counts as wire
    assert np.array_equal(tip_heading(img, tip, 9.0, mask, mask_margin_px=0), np.zeros(2))


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="radius_px"):
        tip_heading(np.zeros((10, 10)), np.array([5.0, 5.0]), 1.0)
    with pytest.raises(ValueError, match="frame"):
        tip_heading(np.zeros(10), np.array([5.0, 5.0]), 3.0)


def test_on_the_sim_the_heading_follows_the_wires_tip():
    from kvd.perception.tip.heading import HEADING_RADIUS_MM
    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform

    plat = SimPlatform(Phantom.default(), camera=CameraConfig(width_px=306, height_px=256))
    plat.reset(seed=0, rotation_deg=30.0)
    errors = []
    for _ in range(6):
        plat.move(12.0, 40.0)
        gt = plat.ground_truth()
        v = tip_heading(plat.capture(), gt.tip_px, HEADING_RADIUS_MM / plat.calibration.mm_per_px)
        want = np.array([gt.tip_direction[0], -gt.tip_direction[1]])  # mm y up, px y down
        if np.hypot(*want) > 0.5 and np.hypot(*v) > 0.3:
            cos = float(v @ want) / np.hypot(*v) / np.hypot(*want)
            errors.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    assert len(errors) >= 4 and np.median(errors) < 25.0
