"""Whole-frame tip search: the wire's proximal end (where it leaves the sheath) is not the tip,
and a tip the coarse view misses is looked for at finer scales."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kvd.perception.tip import SHEATH_RADIUS_MM, FrameSample, TipDetection, TipDetector

SHEATH = np.array([800.0, 1800.0])
TIP = np.array([1500.0, 400.0])


class _Recorder(TipDetector):
    """Returns a fixed tip and records the sheath it was given at each call."""

    def __init__(self) -> None:
        self.seen: list[np.ndarray | None] = []

    def detect(self, frame, hint_px=None):
        self.seen.append(None if self.sheath_px is None else self.sheath_px.copy())
        return TipDetection(TIP, 0.9)


def test_set_sheath_validates_and_clears():
    det = _Recorder()
    assert not det.near_sheath(SHEATH)  # no sheath: nothing is near it
    det.set_sheath(SHEATH, 30.0)
    assert det.near_sheath(SHEATH + [20.0, 0.0]) and not det.near_sheath(SHEATH + [31.0, 0.0])
    with pytest.raises(ValueError, match="sheath_px"):
        det.set_sheath([1.0, np.nan], 30.0)
    with pytest.raises(ValueError, match="radius"):
        det.set_sheath(SHEATH, 0.0)
    det.set_sheath(None, 0.0)
    assert det.sheath_px is None and not det.near_sheath(SHEATH)


HALF = 12.0  # half side of the fake network's boxes, px


def _fake_net(det, boxes_at):
    """A stand-in for the detector network: a full-resolution crop answers with a box at its
    centre; any other (downscaled) view with ``boxes_at(view) -> [(frame point, conf)]``."""

    def predict(img, k=1):
        h, w = img.shape[:2]
        if (h, w) == (det.config.crop_px, det.config.crop_px):  # fine stage: a crop
            c = np.array([w / 2, h / 2])
            return [(np.r_[c - HALF, c + HALF], 0.8)]
        f, seen = boxes_at(img)
        return [(np.r_[p / f - HALF, p / f + HALF], c) for p, c in seen][:k]

    return predict


def _fake_yolo(monkeypatch, fine_stage: bool):
    """A YoloTipDetector whose network answers with two boxes: the wire's proximal end (the
    more confident one) and the tip; a full-resolution crop answers with a box at its centre."""
    pytest.importorskip("ultralytics")
    from kvd.perception.tip.yolo import YoloTipConfig, YoloTipDetector

    det = YoloTipDetector(config=YoloTipConfig(fine_stage=fine_stage))
    both = [(SHEATH, 0.7), (TIP, 0.5)]
    monkeypatch.setattr(
        det, "_predict", _fake_net(det, lambda img: (det.config.coarse_factor, both))
    )
    return det


@pytest.mark.parametrize("fine_stage", [False, True])
def test_yolo_drops_the_candidate_at_the_sheath(monkeypatch, fine_stage):
    det = _fake_yolo(monkeypatch, fine_stage)
    frame = np.full((2048, 2448), 128, np.uint8)
    without = det.detect(frame)
    assert without is not None and np.hypot(*(without.tip_px - SHEATH)) < 2  # the trap
    det.set_sheath(SHEATH, SHEATH_RADIUS_MM / 0.1)
    with_prior = det.detect(frame)
    assert with_prior is not None and np.hypot(*(with_prior.tip_px - TIP)) < 2


def test_yolo_finds_nothing_rather_than_the_sheath(monkeypatch):
    det = _fake_yolo(monkeypatch, True)
    det.config = dataclasses.replace(det.config, candidates=1, fallback_factors=())
    inner = det._predict

    def only_sheath(img, k=1):
        return inner(img, 1)  # the coarse view sees only the proximal end

    monkeypatch.setattr(det, "_predict", only_sheath)
    det.set_sheath(SHEATH, 30.0)
    assert det.detect(np.full((2048, 2448), 128, np.uint8)) is None


def test_evaluation_gives_each_frame_its_sheath():
    from kvd.perception.tip.train import evaluate_tip_detector

    frame = np.zeros((64, 64), np.uint8)
    samples = [
        FrameSample(frame, TIP, np.zeros((0, 2)), 0.1, sheath_px=SHEATH),
        FrameSample(frame, TIP, np.zeros((0, 2)), 0.1),
    ]
    det = _Recorder()
    res = evaluate_tip_detector(det, [samples], use_tracker=False)
    assert res["tip_miss_rate"] == 0.0
    assert np.allclose(det.seen[0], SHEATH) and det.seen[1] is None


def test_sim_platform_knows_its_sheath_and_the_env_passes_it_on():
    from kvd.config.migrate import legacy_env_config
    from kvd.envs import GuidewireNavEnv
    from kvd.evaluation.rollout import PlatformTap
    from kvd.phantom import Phantom
    from kvd.sim import SimPlatform

    plat = SimPlatform(Phantom.named("arch-I"))
    plat.reset(seed=0)
    gt = plat.ground_truth()
    assert np.allclose(plat.sheath_px, gt.wire_px[0], atol=1e-6)
    assert np.allclose(PlatformTap(plat).sheath_px, plat.sheath_px)
    cfg = legacy_env_config(observation="raw", obs_width_px=40, obs_height_px=32)
    env = GuidewireNavEnv(cfg, platform=plat)
    try:
        env.reset(seed=0)
        det = env.knowledge.tracker.detector
        cal = env.platform.calibration
        assert np.allclose(det.sheath_px, env.platform.sheath_px)
        assert det.sheath_radius_px == pytest.approx(SHEATH_RADIUS_MM / cal.mm_per_px)
    finally:
        env.close()


def test_bench_config_sheath_px(tmp_path):
    from kvd.hardware.config import BenchConfig, CalibrationConfig

    cfg = BenchConfig(sheath_px=(100.0, 200.0))
    assert cfg.sheath_px == (100.0, 200.0)
    with pytest.raises(ValueError, match="sheath_px"):
        BenchConfig(calibration=CalibrationConfig(width_px=640, height_px=480), sheath_px=(700, 10))


def test_fallback_factors_default_and_validation():
    pytest.importorskip("ultralytics")
    from kvd.perception.tip.yolo import YoloTipConfig

    assert YoloTipConfig().fallback_factors == (3, 2, 1)
    assert YoloTipConfig(coarse_factor=2).fallback_factors == (1,)
    assert YoloTipConfig(coarse_factor=1).fallback_factors == ()
    with pytest.raises(ValueError, match="fallback_factors"):
        YoloTipConfig(fallback_factors=(4,))


@pytest.mark.parametrize("fallback", [None, ()])
def test_finer_whole_frame_search_when_the_coarse_view_sees_only_the_sheath(monkeypatch, fallback):
    pytest.importorskip("ultralytics")
    from kvd.perception.tip.dataset import shrink_frame
    from kvd.perception.tip.yolo import YoloTipConfig, YoloTipDetector

    det = YoloTipDetector(config=YoloTipConfig(fallback_factors=fallback))
    frame = np.full((2048, 2448), 128, np.uint8)
    factor_of = {shrink_frame(frame, f).shape: f for f in (1, 2, 3, 4)}

    def boxes_at(img):
        f = factor_of[img.shape[:2]]
        return f, [(SHEATH, 0.7)] + ([(TIP, 0.2)] if f == 3 else [])  # 4x, 2x: the sheath end

    monkeypatch.setattr(det, "_predict", _fake_net(det, boxes_at))
    det.set_sheath(SHEATH, 30.0)
    found = det.detect(frame)
    if fallback == ():
        assert found is None
    else:
        assert found is not None and np.hypot(*(found.tip_px - TIP)) < 2
        assert det.last_fallback
