"""Perception on a bench that looks different: before and after fine-tuning on 10 labelled frames.

A stand-in for a user's own bench: the sim camera in the held-out ``foreign`` style
(``kvd.sim.camera.FOREIGN_APPEARANCE``: dark surround, tinted block, dyed lumen, a wire
lighter than the lumen, side light, blur, noise; never in the training randomization).
10 frames of it (10 random phantoms, wire driven by random moves through the rod sim) are
the user's labelled data: their labels come from the simulator's ground truth and are
written in the import formats (PNG masks, COCO, LabelMe, CVAT; YOLO, COCO boxes, LabelMe /
CVAT points) next to a ``kvd bench record``-style manifest, then read back through the
importers and the validator, as a user's exports would be. 50 frames of 50 other phantoms
in the same style are held out. The shipped FR-UNet and YOLOv8 weights are scored on them,
fine-tuned from the shipped weights on the 10 imported frames (nothing chosen on the
held-out frames), and scored again.

    OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE NUMBA_NUM_THREADS=1 nice -n 10 \
        python -m benchmarks.adaptation --out runs/adaptation

Prints ``key: value`` lines: ``dice_before``, ``dice_after``, ``cldice_*``,
``tip_median_px_*``, ``tip_p95_px_*``, ``tip_miss_*``, ``seg_finetune_s``,
``tip_finetune_s``, ``finetune_s`` (wall) and ``*_cpu_s`` (CPU seconds of the process: the
wall time on an idle core), and the import checks. The ``tip_*_sheath`` keys score the same
frames with the sheath point given to the detector (``BenchConfig.sheath_px`` on a bench:
candidates at the wire's proximal end are dropped). The fine-tuned weights stay in
``OUT/seg/frunet.pt`` and ``OUT/tip/tip_yolov8n.pt`` (for ``benchmarks.adaptation_nav``).
Phantom seeds 7000-7009 (labelled) and 7100-7149 (held out): below the reserved 10000-99999.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

LABELLED_SEED0 = 7000
HELD_OUT_SEED0 = 7100
BOX_MM = 4.0


def foreign_frame(phantom_seed: int, rng: np.random.Generator) -> tuple:
    """One foreign-style frame of ``Phantom.random(phantom_seed)`` after random moves:
    (frame, lumen mask, tip px, mm per px, calibration, sheath px)."""
    from kvd.phantom import Phantom
    from kvd.sim import SimPlatform, foreign_style

    plat = SimPlatform(Phantom.random(phantom_seed), appearance=foreign_style())
    cal = None
    for _ in range(20):
        plat.reset(seed=int(rng.integers(2**31)), rotation_deg=float(rng.uniform(-180, 180)))
        for _ in range(int(rng.integers(1, 12))):
            t = rng.uniform(0.2, 1.0) * plat.limits.max_translation_mm
            plat.move(float(t), float(rng.uniform(-1, 1) * plat.limits.max_rotation_deg))
        gt = plat.ground_truth()
        cal = plat.calibration
        tip = np.asarray(gt.tip_px, np.float64)
        margin = 40
        if margin <= tip[0] < cal.width_px - margin and margin <= tip[1] < cal.height_px - margin:
            frame = plat.capture()
            return frame, np.array(gt.lumen_mask, bool), tip, cal.mm_per_px, cal, plat.sheath_px
    raise RuntimeError(f"phantom {phantom_seed}: no frame with the tip inside the image")


def render_set(seeds: range, seed: int, desc: str) -> list[tuple]:
    """Foreign-style frames of the given phantoms (one each)."""
    from tqdm import tqdm

    from kvd.sim.camera import clear_cache

    rng = np.random.default_rng([seed, 99])
    out = []
    for s in tqdm(seeds, desc=desc, unit="frame"):
        out.append(foreign_frame(int(s), rng))
        clear_cache()
    return out


def write_user_folder(folder: Path, frames: list[tuple]) -> dict[str, Path]:
    """The labelled frames as a user would have them: a recording and label exports."""
    from kvd.hardware.recording import FrameRecording
    from kvd.perception.labels import (
        write_coco,
        write_cvat,
        write_labelme,
        write_png_mask,
        write_yolo,
    )

    if folder.exists():  # an earlier (interrupted) run's recording would be appended to
        shutil.rmtree(folder)
    images = folder / "images"
    with FrameRecording(images, frames[0][4], {"kind": "sim", "style": "foreign"}) as rec:
        for f in frames:
            rec.write(f[0])
    names = [e["file"] for e in rec.entries[-len(frames) :]]
    sizes = [(f[0].shape[1], f[0].shape[0]) for f in frames]
    masks = {n: f[1] for n, f in zip(names, frames, strict=True)}
    boxes = {
        n: [np.array([f[2] - BOX_MM / f[3] / 2, f[2] + BOX_MM / f[3] / 2])]
        for n, f in zip(names, frames, strict=True)
    }
    tips = {n: f[2] for n, f in zip(names, frames, strict=True)}
    paths = {
        "coco": write_coco(
            folder / "coco.json", list(zip(names, sizes, strict=True)), masks, boxes
        ),
        "cvat": write_cvat(folder / "cvat.xml", list(zip(names, sizes, strict=True)), masks, tips),
        "png": folder / "masks",
        "labelme": folder / "labelme",
        "yolo": folder / "yolo",
    }
    for n, size in zip(names, sizes, strict=True):
        stem = Path(n).stem
        write_png_mask(masks[n], folder / "masks" / f"{stem}.png")
        write_labelme(folder / "labelme" / f"{stem}.json", n, size, masks[n], tips[n])
        write_yolo(folder / "yolo" / f"{stem}.txt", boxes[n], size)
    return paths


def check_imports(folder: Path, paths: dict[str, Path], frames: list[tuple]) -> dict[str, float]:
    """Read every export back through the importers; compare with the ground truth."""
    from kvd.perception.labels import load_masks, load_tips
    from kvd.perception.segmentation import dice

    images = folder / "images"
    truth = {f"frame_{i:06d}": f for i, f in enumerate(frames)}
    out: dict[str, float] = {}
    for fmt in ("png", "coco", "labelme", "cvat"):
        rep = load_masks(images, paths[fmt], fmt)
        rep.raise_if_errors(f"{fmt} masks")
        d = [dice(it.mask, truth[it.image_path.stem][1]) for it in rep.items]
        out[f"import_{fmt}_mask_dice_min"] = float(min(d)) if len(d) == len(frames) else 0.0
    for fmt in ("yolo", "coco", "labelme", "cvat"):
        rep = load_tips(images, paths[fmt], fmt)
        rep.raise_if_errors(f"{fmt} tips")
        e = [np.hypot(*(it.tip_px - truth[it.image_path.stem][2])) for it in rep.items]
        out[f"import_{fmt}_tip_err_max_px"] = float(max(e)) if len(e) == len(frames) else 1e9
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/adaptation"))
    p.add_argument("--labelled", type=int, default=10, help="labelled (training) frames")
    p.add_argument("--held-out", type=int, default=50, help="held-out frames")
    p.add_argument(
        "--held-out-seed0",
        type=int,
        default=HELD_OUT_SEED0,
        help="first held-out phantom seed (another set checks what was tuned on the default one)",
    )
    p.add_argument(
        "--tip-weights",
        type=Path,
        default=None,
        help="score these fine-tuned tip weights as 'after' instead of fine-tuning",
    )
    p.add_argument("--seg-epochs", type=int, default=10)
    p.add_argument("--seg-iterations", type=int, default=40, help="steps per epoch")
    p.add_argument("--tip-epochs", type=int, default=15)
    p.add_argument("--mining-epochs", type=int, default=0, help="hard-negative round; 0: none")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--parts",
        nargs="+",
        choices=("seg", "tip"),
        default=["seg", "tip"],
        help="measure FR-UNet, the tip detector or both",
    )
    args = p.parse_args(argv)
    # Checked before anything is rendered: the held-out set must not overlap the labelled one
    # nor reach the reserved seeds (its last phantom is held_out_seed0 + held_out - 1).
    if not LABELLED_SEED0 + args.labelled <= args.held_out_seed0 <= 10000 - args.held_out:
        p.error(
            "--held-out-seed0: the held-out phantoms must follow the labelled ones, below 10000"
        )
    if args.tip_weights is not None and "tip" not in args.parts:
        p.error("--tip-weights scores the tip detector: add 'tip' to --parts")

    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    from kvd.perception.labels import folder_mm_per_px, load_masks, load_tips, read_mono
    from kvd.perception.segmentation import VesselSegmenter, evaluate_segmentation
    from kvd.perception.segmentation.finetune import SegFinetuneConfig, finetune_segmenter
    from kvd.perception.tip import FrameSample, YoloTipDetector
    from kvd.perception.tip.finetune import (
        TipFinetuneConfig,
        finetune_tip_detector,
        labelled_samples,
    )
    from kvd.perception.tip.train import evaluate_tip_detector

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    res: dict[str, float | str] = {}
    t0 = time.perf_counter()
    user = render_set(range(LABELLED_SEED0, LABELLED_SEED0 + args.labelled), args.seed, "labelled")
    seeds = range(args.held_out_seed0, args.held_out_seed0 + args.held_out)
    held = render_set(seeds, args.seed, "held out")
    res["render_s"] = time.perf_counter() - t0
    folder = out / "user"
    paths = write_user_folder(folder, user)
    res.update(check_imports(folder, paths, user))

    held_seg = [(f[0], f[1]) for f in held]
    held_tip = [
        [FrameSample(f[0], f[2], np.zeros((0, 2)), f[3], f"sim:{i}")] for i, f in enumerate(held)
    ]
    # The same frames with the bench's sheath point (``BenchConfig.sheath_px`` on a real
    # bench): the detector then drops candidates at the wire's proximal end.
    held_tip_sheath = [
        [FrameSample(f[0], f[2], np.zeros((0, 2)), f[3], f"sim:{i}", sheath_px=f[5])]
        for i, f in enumerate(held)
    ]

    def score(prefix: str, seg_weights: Path | None, tip_weights: Path | None) -> None:
        if "seg" in args.parts:
            seg = evaluate_segmentation(
                VesselSegmenter(seg_weights), frames=held_seg, progress=True
            )
            res[f"dice_{prefix}"] = seg["seg_dice"]
            res[f"dice_min_{prefix}"] = seg["seg_dice_min"]
            res[f"cldice_{prefix}"] = seg["seg_cldice"]
        if "tip" in args.parts:
            det = YoloTipDetector(tip_weights)
            for suffix, samples in (("", held_tip), ("_sheath", held_tip_sheath)):
                tip = evaluate_tip_detector(det, samples, use_tracker=False, total=len(samples))
                res[f"tip_median_px_{prefix}{suffix}"] = tip["tip_median_px"]
                res[f"tip_p95_px_{prefix}{suffix}"] = tip["tip_p95_px"]
                res[f"tip_miss_{prefix}{suffix}"] = tip["tip_miss_rate"]

    score("before", None, None)

    # Fine-tuning reads the user's folder through the importers, as `kvd perception train-*`.
    images = folder / "images"
    seg_weights = tip_weights = None
    res["seg_finetune_s"] = res["seg_finetune_cpu_s"] = 0.0
    res["tip_finetune_s"] = res["tip_finetune_cpu_s"] = 0.0
    if "seg" in args.parts:
        masks = load_masks(images, paths["coco"])
        masks.raise_if_errors()
        train_seg = [(read_mono(it.image_path), it.mask) for it in masks.items]
        t1, c1 = time.perf_counter(), time.process_time()
        seg_cfg = SegFinetuneConfig(
            init="shipped",
            epochs=args.seg_epochs,
            iterations_per_epoch=args.seg_iterations,
            val_fraction=0.0,
            seed=args.seed,
        )
        seg_sum = finetune_segmenter(
            seg_cfg, train_seg, out / "seg", data_note="benchmarks.adaptation"
        )
        res["seg_finetune_s"] = time.perf_counter() - t1
        res["seg_finetune_cpu_s"] = time.process_time() - c1
        res["seg_train_loss_before"] = seg_sum["train_loss_before"]
        res["seg_train_loss_after"] = seg_sum["train_loss_after"]
        seg_weights = Path(seg_sum["weights"])
    if "tip" in args.parts and args.tip_weights is not None:
        tip_weights = args.tip_weights
    elif "tip" in args.parts:
        tips = load_tips(images, paths["yolo"])
        tips.raise_if_errors()
        mm = folder_mm_per_px(images)
        assert mm is not None
        t2, c2 = time.perf_counter(), time.process_time()
        tip_cfg = TipFinetuneConfig(
            init="shipped",
            epochs=args.tip_epochs,
            mining_epochs=args.mining_epochs,
            val_fraction=0.0,
            seed=args.seed,
        )
        tip_sum = finetune_tip_detector(
            tip_cfg,
            labelled_samples(tips.items, mm),
            out / "tip",
            data_note="benchmarks.adaptation",
        )
        res["tip_finetune_s"] = time.perf_counter() - t2
        res["tip_finetune_cpu_s"] = time.process_time() - c2
        res["tip_hard_negatives"] = float(tip_sum["hard_negatives"])
        tip_weights = Path(tip_sum["weights"])
    res["finetune_s"] = res["seg_finetune_s"] + res["tip_finetune_s"]  # type: ignore[operator]
    # CPU seconds of this process: what the wall time would be on an idle core (the wall
    # time on a shared machine is mostly waiting).
    res["finetune_cpu_s"] = res["seg_finetune_cpu_s"] + res["tip_finetune_cpu_s"]  # type: ignore[operator]

    score("after", seg_weights, tip_weights)
    res["seg_weights"] = str(seg_weights)
    res["tip_weights"] = str(tip_weights)
    res["total_s"] = time.perf_counter() - t0
    (out / "adaptation.json").write_text(json.dumps(res, indent=1) + "\n")
    for k, v in res.items():
        print(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
