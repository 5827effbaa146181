"""Perception commands on a labelled folder, the labelling page, and --seg-weights /
--tip-weights reaching the pipeline of `kvd run` and `kvd demo` (and BenchConfig)."""

from __future__ import annotations

import base64
import shutil

import cv2
import numpy as np
import pytest

from kvd.cli.main import main
from kvd.perception.labels import write_png_mask, write_yolo
from kvd.perception.weights import SHIPPED_SEG_WEIGHTS, SHIPPED_TIP_WEIGHTS, resolve_weights


@pytest.fixture
def labelled(tmp_path):
    from kvd.perception.segmentation import synthetic_frame

    rng = np.random.default_rng(0)
    images = tmp_path / "images"
    images.mkdir()
    for i in range(3):
        img, mask = synthetic_frame(rng, 96, 128)
        cv2.imwrite(str(images / f"f{i}.png"), img)
        write_png_mask(mask, tmp_path / "masks" / f"f{i}.png")
        write_yolo(tmp_path / "yolo" / f"f{i}.txt", [np.array([[40, 40], [50, 50]])], (128, 96))
    return tmp_path


def test_check_labels_reports_and_exits_1_on_errors(labelled, capsys):
    args = ["perception", "check-labels", "--images", str(labelled / "images")]
    assert (
        main([*args, "--masks", str(labelled / "masks"), "--labels", str(labelled / "yolo")]) == 0
    )
    assert "3 labelled frames (png), 0 error(s)" in capsys.readouterr().out
    (labelled / "yolo" / "f1.txt").write_text("3 0.5 0.5 0.1 0.1\n")
    assert main([*args, "--labels", str(labelled / "yolo")]) == 1
    out = capsys.readouterr().out
    assert "f1.txt: wrong-class" in out and "1 error(s)" in out


def test_train_seg_refuses_bad_labels_in_one_line(labelled, tmp_path, capsys):
    write_png_mask(np.zeros((96, 128), bool), labelled / "masks" / "f2.png")
    argv = [
        "perception",
        "train-seg",
        "--images",
        str(labelled / "images"),
        "--masks",
        str(labelled / "masks"),
        "--out",
        str(tmp_path / "seg"),
    ]
    with pytest.raises(SystemExit, match="1 label file\\(s\\) with errors"):
        main(argv)
    assert "f2.png: empty-mask" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="needs --masks"):
        main(argv[:4] + ["--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="no such folder"):
        main(["perception", "train-seg", "--images", str(tmp_path / "nope")])


def test_eval_seg_on_a_labelled_folder(labelled, capsys):
    rc = main(
        [
            "perception",
            "eval-seg",
            "--images",
            str(labelled / "images"),
            "--masks",
            str(labelled / "masks"),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and "seg_dice:" in out and "n_frames: 3.0000" in out


def test_eval_tip_needs_the_scale_of_a_labelled_folder(labelled):
    pytest.importorskip("ultralytics")
    with pytest.raises(SystemExit, match="scale is unknown"):
        main(
            [
                "perception",
                "eval-tip",
                "--images",
                str(labelled / "images"),
                "--labels",
                str(labelled / "yolo"),
            ]
        )


def test_weights_precedence_option_then_bench_config_then_shipped(tmp_path):
    from kvd.hardware.config import bench_config_from_dict

    seg, tip = tmp_path / "seg.pt", tmp_path / "tip.pt"
    shutil.copyfile(SHIPPED_SEG_WEIGHTS, seg)
    shutil.copyfile(SHIPPED_TIP_WEIGHTS, tip)
    bench = bench_config_from_dict({"seg_weights": str(seg), "tip_weights": str(tip)})
    w = resolve_weights(bench_config=bench)
    assert (w.seg, w.tip, w.seg_source) == (seg, tip, "bench config")
    w = resolve_weights(seg=SHIPPED_SEG_WEIGHTS, bench_config=bench)
    assert (w.seg, w.seg_source, w.tip) == (SHIPPED_SEG_WEIGHTS, "option", tip)
    w = resolve_weights()
    assert (w.seg, w.tip, w.tip_source) == (SHIPPED_SEG_WEIGHTS, SHIPPED_TIP_WEIGHTS, "shipped")
    with pytest.raises(FileNotFoundError, match="--tip-weights: no such weights file"):
        resolve_weights(tip=tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="seg_weights in bench.yaml"):
        resolve_weights(bench_config=bench_config_from_dict({"seg_weights": "nope.pt"}))
    with pytest.raises(ValueError, match="seg_weights"):
        bench_config_from_dict({"seg_weights": ""})


def test_labelling_page_serves_the_prediction_and_saves_the_labels(tmp_path):
    pytest.importorskip("fastapi")
    from fastapi.testclient import TestClient

    from kvd.perception.label_app import LabelAppConfig, create_app
    from kvd.perception.labels import load_masks, load_tips

    cv2.imwrite(str(tmp_path / "a.png"), np.full((60, 80), 200, np.uint8))

    class Box:  # stands in for FR-UNet: the first mask the page shows
        def segment(self, frame):
            m = np.zeros(frame.shape, bool)
            m[10:20, 10:30] = True
            return m

    client = TestClient(create_app(LabelAppConfig(tmp_path, mm_per_px=0.2), Box()))
    assert client.get("/api/frames").json() == [
        {"name": "a.png", "mask_saved": False, "tip_saved": False}
    ]
    shown = cv2.imdecode(np.frombuffer(client.get("/api/mask/a.png").content, np.uint8), 0)
    assert (shown > 0).sum() == 200
    painted = np.zeros((60, 80, 4), np.uint8)  # a canvas export: RGBA, painted = opaque
    painted[30:40, 30:50, 0] = painted[30:40, 30:50, 3] = 255
    data = base64.b64encode(cv2.imencode(".png", painted)[1].tobytes()).decode()
    r = client.post(
        "/api/label/a.png",
        json={"mask_png": f"data:image/png;base64,{data}", "tip_px": [41.5, 35.0]},
    )
    assert r.status_code == 200 and len(r.json()["written"]) == 2
    (item,) = load_masks(tmp_path, tmp_path / "masks").items
    assert item.mask.sum() == 200 and item.mask[35, 40]
    (tip,) = load_tips(tmp_path, tmp_path / "labels").items
    np.testing.assert_allclose(tip.tip_px, [41.5, 35.0], atol=1e-3)
    np.testing.assert_allclose(tip.box_px[1] - tip.box_px[0], [20.0, 20.0], atol=1e-3)  # 4 mm
    assert client.get("/api/tip/a.png").json()["tip_px"] == pytest.approx([41.5, 35.0], abs=1e-3)
    assert client.get("/api/frame/../secret.png").status_code == 404
    assert client.post("/api/label/a.png", json={"tip_px": [500, 5]}).status_code == 400
    assert "canvas" in client.get("/").text


def test_run_takes_the_bench_configs_weights_unless_given(tmp_path):
    import argparse

    from kvd.cli.run import _env_overrides
    from kvd.hardware.config import bench_config_from_dict

    seg, tip = tmp_path / "seg.pt", tmp_path / "tip.pt"
    shutil.copyfile(SHIPPED_SEG_WEIGHTS, seg)
    shutil.copyfile(SHIPPED_TIP_WEIGHTS, tip)
    bench = bench_config_from_dict({"seg_weights": str(seg), "tip_weights": str(tip)})
    args = argparse.Namespace(
        seg_weights=None, tip_weights=None, tip="yolo", segmenter="frunet", initial_rotation_deg=0.0
    )
    o = _env_overrides(args, "LSA", 10, bench)
    assert (o["segmenter_weights"], o["detector_weights"]) == (str(seg), str(tip))
    args.tip_weights = SHIPPED_TIP_WEIGHTS
    o = _env_overrides(args, "LSA", 10, bench)
    assert (o["segmenter_weights"], o["detector_weights"]) == (str(seg), str(SHIPPED_TIP_WEIGHTS))
