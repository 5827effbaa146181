"""Tests of kvd.perception.tip: dataset labels, offline YOLO training, tracker, oracle, weights."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from kvd.perception.tip import (
    CropConfig,
    OracleTipDetector,
    SyntheticConfig,
    TipDetection,
    TipDetector,
    TipTracker,
    TrackerSmoothing,
    crop_window,
    make_crops,
    parse_yolo_label,
    synthetic_frame,
    synthetic_frames,
    write_yolo_dataset,
    yolo_label,
)


# ------------------------------------------------------------------ dataset
def test_crop_window_maps_points_exactly():
    frame = np.full((300, 400), 200, np.uint8)
    frame[150, 250] = 0  # pixel (u=250, v=150) covers [250, 251) x [150, 151)
    for factor in (1, 2, 4):
        crop, origin = crop_window(frame, np.array([260.3, 140.7]), 64, factor)
        assert crop.shape == (64, 64)
        p = (np.array([250.5, 150.5]) - origin) / factor
        v, u = np.unravel_index(np.argmin(crop), crop.shape)
        assert abs(u + 0.5 - p[0]) <= 0.5 and abs(v + 0.5 - p[1]) <= 0.5
    # a window hanging off the frame is padded with the (light) border, not black
    crop, _ = crop_window(frame, np.array([5.0, 5.0]), 64, 1)
    assert crop.min() == 200 or crop.min() == 0 and crop.mean() > 190


def test_yolo_labels_match_ground_truth(tmp_path):
    cfg = CropConfig(crop_px=128, coarse_factor=2, fine_per_frame=2, coarse_per_frame=1)
    frames = list(synthetic_frames(6, seed=3, config=SyntheticConfig(width_px=384, height_px=384)))
    yaml_path = write_yolo_dataset(tmp_path / "ds", frames, cfg, val_fraction=0.3, seed=1)
    text = yaml_path.read_text()
    assert "train: images/train" in text and "0: tip" in text
    rng = np.random.default_rng(1)
    # regenerate the crops with the same rng sequence and compare label -> px with the truth
    checked = 0
    for i, s in enumerate(frames):
        split = "val" if rng.random() < 0.3 else "train"
        for j, c in enumerate(make_crops(s, cfg, rng)):
            stem = f"f{i:05d}_{j}"
            lab = (tmp_path / "ds" / "labels" / split / f"{stem}.txt").read_text().strip()
            img = cv2.imread(str(tmp_path / "ds" / "images" / split / f"{stem}.png"), 0)
            np.testing.assert_array_equal(img, c.image)
            if c.tip_px is None:
                assert lab == ""
                assert np.max(np.abs(s.tip_px - c.origin_px - cfg.crop_px / 2)) > cfg.crop_px / 2
                continue
            centre, side = parse_yolo_label(lab, cfg.crop_px)
            # normalised centre back to frame px lands on the ground-truth tip
            assert np.all(np.abs(centre * c.factor + c.origin_px - s.tip_px) <= 0.5)
            assert side == pytest.approx(cfg.box_mm / s.mm_per_px / c.factor, rel=1e-4)
            checked += 1
    assert checked >= 12


def test_label_centre_back_to_frame_px_within_half_px():
    rng = np.random.default_rng(0)
    cfg = CropConfig(crop_px=128, coarse_factor=4)
    for _ in range(20):
        s = synthetic_frame(rng, SyntheticConfig(width_px=600, height_px=500))
        for factor in (1, 4):
            centre = s.tip_px + rng.uniform(-150, 150, 2)
            crop, origin = crop_window(s.frame, centre, cfg.crop_px, factor)
            tip_c = (s.tip_px - origin) / factor
            line = yolo_label(tip_c, 10.0, cfg.crop_px)
            back, _ = parse_yolo_label(line, cfg.crop_px)
            assert np.all(np.abs(back * factor + origin - s.tip_px) <= 0.5)


def test_negative_crops_hold_no_tip():
    rng = np.random.default_rng(5)
    cfg = CropConfig(crop_px=128, fine_per_frame=1, coarse_per_frame=0, negative_fraction=2.0)
    s = synthetic_frame(rng, SyntheticConfig(width_px=800, height_px=800))
    crops = make_crops(s, cfg, rng)
    assert sum(c.tip_px is None for c in crops) in (0, 2)  # 0 only if the wire is short
    assert crops[0].tip_px is not None


# ------------------------------------------------------------------ training (offline)
def test_tiny_offline_training_makes_no_network_calls(tmp_path, monkeypatch):
    pytest.importorskip("ultralytics")
    code = f"""
import os, socket, sys
os.environ["YOLO_CONFIG_DIR"] = {str(tmp_path / "cfg")!r}
calls = []
def refuse(*a, **k):
    calls.append(a)
    raise OSError("network disabled in test")
socket.socket.connect = refuse
socket.getaddrinfo = refuse
import numpy as np
from kvd.perception.tip import CropConfig, SyntheticConfig, synthetic_frames, write_yolo_dataset
from kvd.perception.tip.train import TrainConfig, train_tip_model
from kvd.perception.tip.yolo import YoloTipDetector, YoloTipConfig
frames = synthetic_frames(6, seed=1, config=SyntheticConfig(width_px=256, height_px=256))
y = write_yolo_dataset({str(tmp_path / "ds")!r}, frames, CropConfig(crop_px=128, coarse_factor=2),
                       val_fraction=0.3)
w = train_tip_model(y, {str(tmp_path / "out")!r}, TrainConfig(epochs=1, imgsz=128, batch=8))
det = YoloTipDetector(w, YoloTipConfig(crop_px=128, coarse_factor=2))
det.detect(np.full((300, 300), 200, np.uint8))
from ultralytics.utils import USER_CONFIG_DIR
assert os.path.exists(os.path.join(str(USER_CONFIG_DIR), "Arial.ttf"))
assert str(USER_CONFIG_DIR).startswith({str(tmp_path / "cfg")!r}), USER_CONFIG_DIR
print("CALLS", len(calls), "WEIGHTS", w)
"""
    env = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PATH": "/usr/bin:/bin"}
    env["HOME"] = str(tmp_path / "home")  # nothing from the real user config dir
    r = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "CALLS 0 " in r.stdout, r.stdout[-2000:]
    assert Path(r.stdout.split("WEIGHTS ")[1].strip()).is_file()


# ------------------------------------------------------------------ tracker
class _Scripted(TipDetector):
    """Returns pre-set positions (None = miss) and records the hints it got."""

    def __init__(self, positions):
        self.positions = list(positions)
        self.hints = []

    def detect(self, frame, hint_px=None):
        self.hints.append(None if hint_px is None else np.array(hint_px))
        p = self.positions.pop(0)
        return None if p is None else TipDetection(np.array(p, float), 0.9)


def test_tracker_smooths_small_jitter_and_follows_jumps():
    rng = np.random.default_rng(0)
    truth = np.array([500.0, 400.0])
    noisy = [truth + rng.normal(0, 2.0, 2) for _ in range(200)]
    tr = TipTracker(_Scripted(noisy), smoothing=TrackerSmoothing(alpha=0.3, gate_px=20))
    out = np.array([tr.update(None).tip_px for _ in range(200)])
    raw_err = np.linalg.norm(np.array(noisy)[50:] - truth, axis=1).mean()
    trk_err = np.linalg.norm(out[50:] - truth, axis=1).mean()
    assert trk_err < 0.7 * raw_err
    # a jump beyond the gate is taken at once (a robot action moved the tip)
    tr2 = TipTracker(_Scripted([[100, 100], [300, 100]]), smoothing=0.3)
    tr2.update(None)
    np.testing.assert_allclose(tr2.update(None).tip_px, [300, 100])


def test_tracker_holds_missed_frames_then_reports_lost():
    det = _Scripted([[10, 20], None, None, None, [50, 60]])
    tr = TipTracker(det, max_missed=2)
    assert tr.lost
    first = tr.update(None)
    assert not tr.lost and not first.held
    for _ in range(2):
        held = tr.update(None)
        assert held is not None and held.held and held.confidence == 0.0
        np.testing.assert_allclose(held.tip_px, [10, 20])
        assert not tr.lost
    assert tr.update(None) is None and tr.lost
    again = tr.update(None)
    np.testing.assert_allclose(again.tip_px, [50, 60])
    # the hint is the tracked position while tracking, None when lost
    assert det.hints[0] is None
    np.testing.assert_allclose(det.hints[1], [10, 20])
    assert det.hints[4] is None
    tr.reset()
    assert tr.lost


def test_tracker_validates():
    with pytest.raises(ValueError, match="max_missed"):
        TipTracker(_Scripted([]), max_missed=-1)
    with pytest.raises(ValueError, match="alpha"):
        TrackerSmoothing(alpha=0.0)


# ------------------------------------------------------------------ oracle
def test_oracle_noise_statistics():
    plat = SimpleNamespace(ground_truth=lambda: SimpleNamespace(tip_px=np.array([1000.0, 800.0])))
    frame = np.zeros((2048, 2448), np.uint8)
    exact = OracleTipDetector(plat).detect(frame)
    np.testing.assert_array_equal(exact.tip_px, [1000.0, 800.0])
    det = OracleTipDetector(plat, noise_px=3.0, rng=np.random.default_rng(0))
    pts = np.array([det.detect(frame).tip_px for _ in range(4000)])
    err = pts - [1000.0, 800.0]
    assert np.all(np.abs(err.mean(axis=0)) < 0.2)
    np.testing.assert_allclose(err.std(axis=0), 3.0, rtol=0.06)
    assert abs(np.corrcoef(err.T)[0, 1]) < 0.06
    off = SimpleNamespace(ground_truth=lambda: SimpleNamespace(tip_px=np.array([-5.0, 10.0])))
    assert OracleTipDetector(off).detect(frame) is None
    with pytest.raises(ValueError, match="noise_px"):
        OracleTipDetector(plat, noise_px=-1.0)


def test_detection_validates():
    with pytest.raises(ValueError, match="confidence"):
        TipDetection(np.zeros(2), 1.5)
    with pytest.raises(ValueError, match="tip_px"):
        TipDetection(np.zeros(3), 0.5)


def test_no_ultralytics_import_for_interface():
    code = (
        "import sys; import kvd.perception.tip as t; "
        "from kvd.perception.tip import TipTracker, OracleTipDetector; "
        "assert 'ultralytics' not in sys.modules and 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_weights_named():
    pytest.importorskip("ultralytics")
    from kvd.perception.tip.yolo import YoloTipDetector

    with pytest.raises(FileNotFoundError, match="nope.pt"):
        YoloTipDetector("/nonexistent/nope.pt")


# ------------------------------------------------------------------ shipped weights on the sim
def test_shipped_weights_find_tip_on_held_out_sim_frames():
    pytest.importorskip("ultralytics")
    from kvd.cli.perception_tip import EVAL_PHANTOM_SEED0
    from kvd.perception.tip.dataset import SimDriveConfig, sim_episodes
    from kvd.perception.tip.yolo import DEFAULT_WEIGHTS, YoloTipDetector

    assert DEFAULT_WEIGHTS.is_file(), f"shipped weights missing: {DEFAULT_WEIGHTS}"
    det = YoloTipDetector()
    drive = SimDriveConfig(
        phantom_seeds=(EVAL_PHANTOM_SEED0 + 777,),
        episodes_per_phantom=1,
        moves_per_episode=4,
        push_fraction=1.0,
        seed=7,
    )
    (episode,) = list(sim_episodes(drive))
    assert len(episode) >= 4
    tracker = TipTracker(det)
    errors = []
    for s in episode:
        out = tracker.update(s.frame)
        assert out is not None and not out.held
        errors.append(float(np.hypot(*(out.tip_px - s.tip_px))))
    # and a cold full-frame search (no hint) on the last frame
    cold = det.detect(episode[-1].frame)
    assert cold is not None
    errors.append(float(np.hypot(*(cold.tip_px - episode[-1].tip_px))))
    assert np.median(errors) < 4.0 and max(errors) < 10.0, errors


def test_train_tip_keeps_its_phantoms_out_of_the_reserved_seeds(tmp_path):
    from kvd.cli.main import main
    from kvd.cli.perception_tip import EVAL_PHANTOM_SEED0, TRAIN_PHANTOM_SEED0

    assert TRAIN_PHANTOM_SEED0 + 1000 + 999 < 10_000 and EVAL_PHANTOM_SEED0 >= 9_000_000
    with pytest.raises(SystemExit, match="10000-99999 are kept for independent checks"):
        main(["perception", "train-tip", "--out", str(tmp_path / "tip"), "--seed", "2"])
    assert not (tmp_path / "tip").exists()
