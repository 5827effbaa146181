"""Knowledge stage: vessel map cache, tip tracking and BDA-star path from frames."""

import numpy as np
import pytest

from kvd.envs.testing import FakePlatform
from kvd.knowledge import Knowledge, build_vessel_map, clear_map_cache, knowledge_for_frame
from kvd.perception.tip import OracleTipDetector
from kvd.planning.synthetic import arch_mask


class _MaskSegmenter:
    def __init__(self, mask):
        self.mask, self.calls = mask, 0

    def segment(self, frame):
        self.calls += 1
        return self.mask


def test_knowledge_for_frame_plans_from_tip_to_target():
    v = arch_mask((128, 160))
    frame = np.where(v.mask, 170, 215).astype(np.uint8)
    res = knowledge_for_frame(frame, v.targets_px["LSA"], _MaskSegmenter(v.mask), tip_px=v.start_px)
    assert res.path is not None and res.tip is not None
    assert np.hypot(*(res.path.points_px[0] - np.array(v.start_px))) < 3
    assert np.hypot(*(res.path.points_px[-1] - np.array(v.targets_px["LSA"]))) < 3
    assert res.vessels.mask[res.path.points_px[:, 1], res.path.points_px[:, 0]].all()
    no_tip = knowledge_for_frame(frame, v.targets_px["LSA"], _MaskSegmenter(v.mask))
    assert no_tip.tip is None and no_tip.path is None


def test_vessel_map_is_cached_by_key():
    clear_map_cache()
    v = arch_mask((64, 80))
    frame = np.zeros((64, 80), np.uint8)
    seg = _MaskSegmenter(v.mask)
    a = build_vessel_map(frame, seg, key="arch-x")
    b = build_vessel_map(frame, seg, key="arch-x")
    c = build_vessel_map(frame, seg, key=None)
    assert a is b and c is not a and seg.calls == 2


def test_knowledge_episode_with_oracles():
    plat = FakePlatform()
    k = Knowledge("oracle", OracleTipDetector(plat), platform=plat, smoothing=1.0)
    plat.reset(seed=0)
    frame = plat.capture()
    target = plat.calibration.mm_to_px(plat.phantom.targets_mm["BCA"][:2])
    res = k.reset(frame, target, key="fake")
    assert np.allclose(res.tip.tip_px, plat.ground_truth().tip_px)
    assert res.path.length_px > 100
    plat.move(10.0, 0.0)
    det = k.update(plat.capture())
    assert det is not None and np.hypot(*(det.tip_px - plat.ground_truth().tip_px)) < 1e-6
    with pytest.raises(ValueError, match="platform"):
        Knowledge("oracle", OracleTipDetector(plat))
