"""Fine-tuning on labelled frames: the loss on the given frames falls, runs resume, cards are written."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")

from kvd.perception.segmentation import synthetic_frame  # noqa: E402
from kvd.perception.segmentation.dataset import PatchConfig  # noqa: E402
from kvd.perception.segmentation.finetune import (  # noqa: E402
    SegFinetuneConfig,
    finetune_segmenter,
)


def _pairs(n, seed=0):
    rng = np.random.default_rng(seed)
    return [synthetic_frame(rng, 96, 128) for _ in range(n)]


TINY = dict(
    init="scratch",
    epochs=2,
    iterations_per_epoch=12,
    batch_size=4,
    patch=PatchConfig(patch_px=32),
    base_channels=4,
    working_width_px=128,
    learning_rate=5e-3,
)


def test_a_few_steps_lower_the_loss_on_the_given_frames(tmp_path):
    train, val = _pairs(3), _pairs(1, seed=9)
    s = finetune_segmenter(SegFinetuneConfig(**TINY), train, tmp_path / "run", val, progress=False)
    assert s["train_loss_after"] < s["train_loss_before"]
    assert s["n_train"] == 3 and s["n_val"] == 1 and 0.0 <= s["seg_dice"] <= 1.0
    card = (tmp_path / "run" / "frunet.md").read_text()
    assert "scratch" in card or "random initialisation" in card
    assert "seg_dice" in card and "SHA-256" in card
    assert json.loads((tmp_path / "run" / "eval.json").read_text())["n_val"] == 1

    # Fine-tuning from those weights (a path) starts where they left off (fp16 storage).
    cfg = SegFinetuneConfig(
        **{**TINY, "init": s["weights"], "epochs": 1, "iterations_per_epoch": 1}
    )
    s2 = finetune_segmenter(cfg, train, tmp_path / "more", progress=False)
    assert s2["train_loss_before"] == pytest.approx(s["train_loss_after"], rel=0.02)


def test_a_run_resumes_and_refuses_other_frames(tmp_path, monkeypatch):
    import kvd.perception.segmentation.finetune as ft

    train = _pairs(2)
    cfg = SegFinetuneConfig(**{**TINY, "iterations_per_epoch": 6})
    full = finetune_segmenter(cfg, train, tmp_path / "full", progress=False)
    real, calls = ft.train_iterations, []

    def killed_in_epoch_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ft, "train_iterations", killed_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        finetune_segmenter(cfg, train, tmp_path / "killed", progress=False)
    assert not (tmp_path / "killed" / "frunet.pt").exists()
    monkeypatch.setattr(ft, "train_iterations", real)
    resumed = finetune_segmenter(cfg, train, tmp_path / "killed", progress=False)
    np.testing.assert_allclose(resumed["loss_history"], full["loss_history"], rtol=1e-4)
    assert resumed["train_loss_before"] == full["train_loss_before"]
    with pytest.raises(ValueError, match="different run"):
        finetune_segmenter(cfg, _pairs(2, seed=5), tmp_path / "full", progress=False)


def test_mix_sim_draws_that_share_of_patches_from_sim():
    from kvd.perception.segmentation.dataset import PatchSampler
    from kvd.perception.segmentation.finetune import MixedSampler

    ones = PatchSampler(
        [np.ones((40, 40), np.float32)], [np.ones((40, 40), np.float32)], PatchConfig(32, 0.0, 0.0)
    )
    zeros = PatchSampler(
        [np.zeros((40, 40), np.float32)],
        [np.zeros((40, 40), np.float32)],
        PatchConfig(32, 0.0, 0.0),
    )
    x, _ = MixedSampler(ones, zeros, 0.25).sample(np.random.default_rng(0), 400)
    assert abs((x[:, 0, 0, 0] == 0).mean() - 0.25) < 0.06
    with pytest.raises(ValueError, match="mix_sim"):
        SegFinetuneConfig(mix_sim=1.0)


def test_labelled_tip_dataset_has_the_tip_where_the_label_says(tmp_path):
    from kvd.perception.tip import FrameSample, parse_yolo_label
    from kvd.perception.tip.finetune import TipFinetuneConfig, write_labelled_dataset

    rng = np.random.default_rng(0)
    frames = []
    for i in range(3):
        img = np.full((400, 500), 190, np.uint8)
        tip = rng.uniform([100, 100], [400, 300])
        cv2.line(img, (0, 200), tuple(int(v) for v in tip), 40, 6)
        frames.append(FrameSample(img, tip, np.zeros((0, 2)), 0.1, f"label:{i}", box_px=30.0))
    cfg = TipFinetuneConfig(crops_per_frame=3, negatives_per_frame=2, imgsz=128)
    yaml_path = write_labelled_dataset(tmp_path / "ds", frames[:2], frames[2:], cfg)
    assert "val: images/val" in yaml_path.read_text()
    labels = sorted((tmp_path / "ds" / "labels" / "train").glob("*.txt"))
    assert len(labels) == 2 * (3 + 3 + 2)
    boxes = [t.read_text().strip() for t in labels]
    assert sum(not b for b in boxes) == 4  # the negatives
    for path, text in zip(labels, boxes, strict=True):
        if not text:
            continue
        centre, side = parse_yolo_label(text, 128)
        crop = cv2.imread(str(path).replace("labels", "images").replace(".txt", ".png"), 0)
        # the wire ends at the box centre: dark there, and the box keeps the labelled 30 px
        # (fine crops) or 30 / 4 px (coarse crops)
        assert side == pytest.approx(30.0, abs=0.01) or side == pytest.approx(7.5, abs=0.01)
        u, v = np.clip(centre.astype(int), 0, 127)
        assert crop[max(v - 4, 0) : v + 5, max(u - 4, 0) : u + 5].min() < 120


@pytest.mark.slow
def test_tip_fine_tuning_runs_resumes_and_writes_a_card(tmp_path):
    pytest.importorskip("ultralytics")
    from kvd.perception.tip import SyntheticConfig, synthetic_frames
    from kvd.perception.tip.finetune import TipFinetuneConfig, finetune_tip_detector

    frames = list(synthetic_frames(4, seed=1, config=SyntheticConfig(width_px=384, height_px=384)))
    labelled = [
        f.__class__(f.frame, f.tip_px, np.zeros((0, 2)), f.mm_per_px, "label:x") for f in frames
    ]
    cfg = TipFinetuneConfig(epochs=1, crops_per_frame=2, negatives_per_frame=1, batch=8)
    s = finetune_tip_detector(cfg, labelled[:3], tmp_path / "tip", val=labelled[3:])
    assert (tmp_path / "tip" / "tip_yolov8n.pt").is_file() and "tip_median_px" in s
    assert "Started from" in (tmp_path / "tip" / "tip_yolov8n.md").read_text()
    with pytest.raises(ValueError, match="another tip run"):
        finetune_tip_detector(cfg, labelled[1:], tmp_path / "tip")
