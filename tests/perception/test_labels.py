"""Label import: every format round-trips from ground truth; the validator names each mistake."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from kvd.perception.labels import (
    fill_polygons,
    load_masks,
    load_tips,
    mask_polygons,
    split_indices,
    write_coco,
    write_cvat,
    write_labelme,
    write_png_mask,
    write_yolo,
)
from kvd.perception.segmentation import synthetic_frame

W, H = 120, 100


def _truth(n=4, seed=0):
    """Frames with hole-free vessel masks (as a lumen tree is) and a tip inside each."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        img, mask = synthetic_frame(rng, H, W)
        if mask_polygons(mask)[1]:  # crossing tubes can close a hole: not a lumen tree
            continue
        ys, xs = np.nonzero(mask)
        k = int(rng.integers(len(xs)))
        out.append((img, mask, np.array([xs[k] + 0.5, ys[k] + 0.5]) + rng.uniform(-0.4, 0.4, 2)))
    return out


@pytest.fixture
def user(tmp_path):
    """A folder as a user would have it: frames plus every export format."""
    truth = _truth()
    images = tmp_path / "images"
    images.mkdir()
    names = [f"frame_{i:06d}.png" for i in range(len(truth))]
    for n, (img, _, _) in zip(names, truth, strict=True):
        cv2.imwrite(str(images / n), img)
    sizes = [(W, H)] * len(truth)
    masks = {n: t[1] for n, t in zip(names, truth, strict=True)}
    tips = {n: t[2] for n, t in zip(names, truth, strict=True)}
    boxes = {n: [np.array([t - 3.0, t + 3.0])] for n, t in tips.items()}
    src = {
        "coco": write_coco(
            tmp_path / "coco.json", list(zip(names, sizes, strict=True)), masks, boxes
        ),
        "cvat": write_cvat(
            tmp_path / "cvat.xml", list(zip(names, sizes, strict=True)), masks, tips
        ),
        "png": tmp_path / "masks",
        "labelme": tmp_path / "labelme",
        "yolo": tmp_path / "yolo",
    }
    for n in names:
        stem = n[:-4]
        write_png_mask(masks[n], tmp_path / "masks" / f"{stem}.png")
        write_labelme(tmp_path / "labelme" / f"{stem}.json", n, (W, H), masks[n], tips[n])
        write_yolo(tmp_path / "yolo" / f"{stem}.txt", boxes[n], (W, H))
    return images, src, dict(zip([n[:-4] for n in names], truth, strict=True))


@pytest.mark.parametrize("fmt", ["png", "coco", "labelme", "cvat"])
def test_mask_formats_round_trip(user, fmt):
    images, src, truth = user
    report = load_masks(images, src[fmt])  # the format is detected
    assert report.format == fmt and not report.issues, [str(i) for i in report.issues]
    assert len(report.items) == len(truth)
    for item in report.items:
        assert np.array_equal(item.mask, truth[item.image_path.stem][1])


@pytest.mark.parametrize("fmt", ["yolo", "coco", "labelme", "cvat"])
def test_tip_formats_round_trip(user, fmt):
    images, src, truth = user
    report = load_tips(images, src[fmt])
    assert report.format == fmt and not report.issues, [str(i) for i in report.issues]
    assert len(report.items) == len(truth)
    for item in report.items:
        np.testing.assert_allclose(item.tip_px, truth[item.image_path.stem][2], atol=2e-3)
        if fmt in ("yolo", "coco"):  # boxes keep their size
            np.testing.assert_allclose(item.box_px[1] - item.box_px[0], [6.0, 6.0], atol=2e-3)


def test_polygon_outlines_fill_back_to_the_same_pixels():
    for seed in range(5):
        ((_, mask, _),) = _truth(1, seed)
        polys, holes = mask_polygons(mask)
        assert holes == 0 and np.array_equal(fill_polygons(polys, mask.shape), mask)


def test_coco_keeps_a_mask_with_a_hole_as_rle(tmp_path):
    mask = np.zeros((H, W), bool)
    mask[20:80, 20:100] = True
    mask[40:60, 50:70] = False  # a hole: no polygon format holds it
    cv2.imwrite(str(tmp_path / "a.png"), np.full((H, W), 128, np.uint8))
    write_coco(tmp_path / "c.json", [("a.png", (W, H))], {"a.png": mask})
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["annotations"][0]["iscrowd"] == 1
    (item,) = load_masks(tmp_path, tmp_path / "c.json").items
    assert np.array_equal(item.mask, mask)


def _problems(report):
    return {(i.file.split("/")[-1].split("#")[0], i.problem, i.severity) for i in report.issues}


def test_validator_names_each_mistake_of_each_file(user, tmp_path):
    images, src, truth = user
    stems = sorted(truth)
    # PNG: an empty mask, a mask of another size, a mask without its image
    write_png_mask(np.zeros((H, W), bool), src["png"] / f"{stems[0]}.png")
    write_png_mask(np.ones((H // 2, W), bool), src["png"] / f"{stems[1]}.png")
    write_png_mask(np.ones((H, W), bool), src["png"] / "ghost.png")
    rep = load_masks(images, src["png"])
    probs = _problems(rep)
    assert (f"{stems[0]}.png", "empty-mask", "error") in probs
    assert (f"{stems[1]}.png", "size-mismatch", "error") in probs
    assert ("ghost.png", "missing-image", "error") in probs
    assert len(rep.items) == len(truth) - 2 and len(rep.errors) == 3
    with pytest.raises(ValueError, match="3 file"):
        rep.raise_if_errors()

    # YOLO: a box outside the frame, a wrong class id, two tips, garbage, no image
    yolo = src["yolo"]
    (yolo / f"{stems[0]}.txt").write_text("0 0.98 0.5 0.1 0.1\n")  # reaches past the right edge
    (yolo / f"{stems[1]}.txt").write_text("1 0.5 0.5 0.05 0.05\n")
    (yolo / f"{stems[2]}.txt").write_text("0 0.3 0.3 0.05 0.05\n0 0.6 0.6 0.05 0.05\n")
    (yolo / f"{stems[3]}.txt").write_text("0 0.5 zero 0.1 0.1\n")
    (yolo / "ghost.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    probs = _problems(load_tips(images, yolo))
    assert (f"{stems[0]}.txt", "box-outside", "error") in probs
    assert (f"{stems[1]}.txt", "wrong-class", "error") in probs
    assert (f"{stems[2]}.txt", "several-tips", "error") in probs
    assert (f"{stems[3]}.txt", "unreadable", "error") in probs
    assert ("ghost.txt", "missing-image", "error") in probs

    # COCO: wrong category names, a file name not in the folder, a box outside
    data = json.loads(src["coco"].read_text())
    data["categories"] = [{"id": 1, "name": "catheter"}, {"id": 2, "name": "tip"}]
    data["images"][1]["file_name"] = "missing.png"
    box = next(a for a in data["annotations"] if a["category_id"] == 2 and a["image_id"] == 1)
    box["bbox"] = [-20.0, 5.0, 10.0, 10.0]
    bad = tmp_path / "bad_coco.json"
    bad.write_text(json.dumps(data))
    probs = {p for _, p, _ in _problems(load_masks(images, bad))}
    assert {"wrong-class", "missing-image"} <= probs
    probs = {p for _, p, _ in _problems(load_tips(images, bad))}
    assert {"box-outside", "missing-image"} <= probs

    # LabelMe: a wrong polygon label; an unreadable file; CVAT: not XML
    lm = json.loads((src["labelme"] / f"{stems[2]}.json").read_text())
    lm["shapes"][0]["label"] = "bubble"
    (src["labelme"] / f"{stems[2]}.json").write_text(json.dumps(lm))
    (src["labelme"] / f"{stems[3]}.json").write_text("{not json")
    probs = _problems(load_masks(images, src["labelme"]))
    assert (f"{stems[2]}.json", "wrong-class", "error") in probs
    assert (f"{stems[3]}.json", "unreadable", "error") in probs
    src["cvat"].write_text("<annotations><image")
    assert {p for _, p, _ in _problems(load_masks(images, src["cvat"]))} >= {"unreadable"}


def test_unlabelled_images_are_warnings_and_unknown_sources_errors(user, tmp_path):
    images, src, truth = user
    first = sorted(truth)[0]
    (src["png"] / f"{first}.png").unlink()
    rep = load_masks(images, src["png"])
    assert not rep.errors and (f"{first}.png", "no-label", "warning") in _problems(rep)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="label format"):
        load_masks(images, empty)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_tips(images, tmp_path / "nope.json")


def test_split_holds_out_at_least_one_frame_and_is_seeded():
    train, val = split_indices(10, 0.2, seed=0)
    assert len(val) == 2 and sorted(train + val) == list(range(10))
    assert (train, val) == split_indices(10, 0.2, seed=0)
    assert split_indices(3, 0.1, 0)[1] and split_indices(1, 0.5, 0) == ([0], [])
    assert split_indices(5, 0.0, 0) == ([0, 1, 2, 3, 4], [])
