"""`kvd perception train-tip` / `eval-tip`: record sim data, train and evaluate the YOLOv8 tip detector."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from kvd.cli import perception_common as shared
from kvd.cli.options import add_device_option
from kvd.cli.perception_labels import add_tip_args
from kvd.seeds import TIP_EVAL_PHANTOM_SEED

# Phantom seeds of the detector's own data: training 8000 + 1000 * seed (below the range
# 10000-99999 kept for independent checks), evaluation in the perception evaluation's set
# (``kvd.perception.segmentation.dataset.EVAL_SEED_BASE`` = 9,000,000 and up).
TRAIN_PHANTOM_SEED0 = 8_000
EVAL_PHANTOM_SEED0 = TIP_EVAL_PHANTOM_SEED


TRAIN_TIP_HELP = """\
record sim frames on random phantoms and train the YOLOv8 tip model, or fine-tune it on your
labelled frames (--images DIR --labels ...)
"""
TRAIN_TIP_DESCRIPTION = """\
Without --images: record sim frames on random phantoms and train YOLOv8n from scratch. With
--images DIR --labels SRC: fine-tune the shipped detector (--from shipped, the default; or
scratch, or a weights file) on crops of your labelled frames, holding out --val-fraction of
them for the px error and miss rate; --mix-sim F makes that share of the training frames
simulated. Writes tip_yolov8n.pt (use it as --tip-weights), tip_yolov8n.md (model card) and
eval.json; a killed run resumes from --out. Offline (ultralytics, AGPL-3.0).
"""  # argparse joins the lines


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-tip`` and ``eval-tip`` to the ``perception`` group."""
    p = shared.add_train_parser(
        subparsers, "train-tip", Path("runs/tip"), TRAIN_TIP_HELP, TRAIN_TIP_DESCRIPTION
    )
    p.add_argument("--images", type=Path, default=None, help="a folder of your labelled frames")
    add_tip_args(p, required=False)
    shared.add_labelled_run_args(p, "share of training frames from sim")
    _add_mm_per_px(p)
    shared.add_skip_invalid(p)
    p.add_argument(
        "--mining-epochs",
        type=int,
        default=0,
        help="labelled: epochs of a second round with the first round's false detections as "
        "negatives (default 0: none; measured harmful so far, see docs/perception_adaptation.md)",
    )
    p.add_argument("--epochs", type=int, default=None, help="default: 20 (sim), 15 (labelled)")
    p.add_argument("--frames", type=int, default=400, help="sim frames to record")
    p.add_argument("--seed", type=int, default=0, help="seed of phantoms, actions and training")
    p.add_argument("--imgsz", type=int, default=192, help="network input (crop) size, px")
    p.add_argument("--batch", type=int, default=16, help="batch size")
    p.add_argument("--moves", type=int, default=19, help="moves per episode (one per phantom)")
    p.add_argument(
        "--hours", type=float, default=None, help="wall-time budget (overrides --epochs)"
    )
    p.add_argument(
        "--dataset", type=Path, default=None, help="reuse this data.yaml instead of recording"
    )
    add_device_option(p)
    p.set_defaults(func=_train)

    e = subparsers.add_parser(
        "eval-tip", help="tip error and miss rate on held-out phantoms or a labelled folder"
    )
    e.add_argument("--weights", type=Path, default=None, help="weights (default: shipped)")
    e.add_argument("--images", type=Path, default=None, help="a folder of labelled frames")
    add_tip_args(e, required=False)
    _add_mm_per_px(e)
    shared.add_skip_invalid(e)
    e.add_argument("--phantoms", type=int, default=10, help="held-out phantoms")
    e.add_argument("--episodes", type=int, default=2, help="episodes per phantom")
    e.add_argument("--moves", type=int, default=10, help="moves per episode")
    e.add_argument("--seed", type=int, default=0, help="seed of the held-out phantoms and actions")
    e.add_argument("--no-tracker", action="store_true", help="detect each frame without hint")
    e.add_argument(
        "--refine",
        action="store_true",
        help="move the box centre to the dark wire-ridge end (off by default: measured worse)",
    )
    e.add_argument("--json", type=Path, default=None, help="also write the figures here")
    add_device_option(e)
    e.set_defaults(func=_eval)


def _add_mm_per_px(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mm-per-px", type=float, default=None, help="frame scale (default: DIR/manifest.json)"
    )


def _labelled_samples(args: argparse.Namespace, images: Path) -> list:
    from kvd.perception.labels import folder_mm_per_px
    from kvd.perception.tip.finetune import labelled_samples

    report = shared.load_labels("tip", args, images)
    try:
        mm = folder_mm_per_px(images, args.mm_per_px)
    except ValueError as exc:
        raise SystemExit(f"kvd perception: --mm-per-px: {exc}") from exc
    if mm is None:
        raise SystemExit(
            f"kvd perception: the frames' scale is unknown: {images} has no manifest.json with a "
            "calibration (`kvd bench record` writes one); pass --mm-per-px"
        )
    return labelled_samples(report.items, mm)


def _finetune(args: argparse.Namespace) -> int:
    from kvd.perception.tip.finetune import TipFinetuneConfig, finetune_tip_detector

    config = shared.or_exit(
        "train-tip",
        lambda: TipFinetuneConfig(
            **shared.labelled_fields(args, epochs=15),
            mining_epochs=args.mining_epochs,
            imgsz=args.imgsz,
            batch=args.batch,
            time_h=args.hours,
        ),
    )
    note = f"Frames: `{args.images}`, labels: `{args.labels}`."
    summary = shared.run_labelled(
        "train-tip",
        config,
        _labelled_samples(args, args.images),
        lambda train, val: finetune_tip_detector(config, train, args.out, val=val, data_note=note),
        (FileNotFoundError, ValueError),
    )
    shared.print_figures(
        summary, ("tip_median_px", "tip_p95_px", "tip_miss_rate", "train_seconds"), ".4g"
    )
    shared.print_written(summary, args.out / "tip_yolov8n.md", args.out)
    return 0


@shared.with_device("train-tip")
def _train(args: argparse.Namespace, device: str) -> int:
    if args.images is not None:
        return _finetune(args)
    from kvd.perception.tip.dataset import (
        CropConfig,
        SimDriveConfig,
        flatten,
        sim_episodes,
        write_yolo_dataset,
    )
    from kvd.perception.tip.train import TrainConfig, train_tip_model

    n_phantoms = max(1, math.ceil(args.frames / (args.moves + 1)))
    seed0 = TRAIN_PHANTOM_SEED0 + 1000 * args.seed
    if not (0 <= seed0 and seed0 + n_phantoms <= 10_000):
        raise SystemExit(
            f"kvd perception train-tip: --seed {args.seed} would train on phantoms {seed0}.."
            f"{seed0 + n_phantoms - 1}; training stays below 10000 (10000-99999 are kept for "
            "independent checks): use --seed 0 or 1"
        )
    drive = SimDriveConfig(
        phantom_seeds=tuple(range(seed0, seed0 + n_phantoms)),
        episodes_per_phantom=1,
        moves_per_episode=args.moves,
        seed=args.seed,
    )
    out = Path(args.out)
    if args.dataset is not None:
        data_yaml = Path(args.dataset)
    else:
        crop = CropConfig(crop_px=args.imgsz)
        data_yaml = write_yolo_dataset(
            out / "dataset", flatten(sim_episodes(drive)), crop, seed=args.seed, total=None
        )
    print(f"dataset: {data_yaml}")
    cfg = TrainConfig(
        epochs=args.epochs or 20,
        imgsz=args.imgsz,
        batch=args.batch,
        seed=args.seed,
        time_h=args.hours,
        device=device,
    )
    weights = train_tip_model(data_yaml, out, cfg)
    print(f"weights: {weights}")
    return 0


@shared.with_device("eval-tip")
def _eval(args: argparse.Namespace, device: str) -> int:
    from kvd.perception.tip.dataset import SimDriveConfig, sim_episodes
    from kvd.perception.tip.train import evaluate_tip_detector
    from kvd.perception.tip.yolo import YoloTipConfig, YoloTipDetector

    det = shared.or_exit(
        "eval-tip",
        lambda: YoloTipDetector(args.weights, YoloTipConfig(refine=args.refine, device=device)),
        (FileNotFoundError, ValueError),
    )
    if args.images is not None:
        frames = _labelled_samples(args, args.images)
        # independent labelled frames: each one searched on its own (no tracker across them)
        res = evaluate_tip_detector(
            det, [[s] for s in frames], use_tracker=False, total=len(frames)
        )
        return _print_eval(res, args)
    seed0 = EVAL_PHANTOM_SEED0 + 1000 * args.seed
    drive = SimDriveConfig(
        phantom_seeds=tuple(range(seed0, seed0 + args.phantoms)),
        episodes_per_phantom=args.episodes,
        moves_per_episode=args.moves,
        seed=args.seed + 1,
    )
    res = evaluate_tip_detector(
        det, sim_episodes(drive), use_tracker=not args.no_tracker, total=drive.n_episodes
    )
    return _print_eval(res, args)


def _print_eval(res: dict, args: argparse.Namespace) -> int:
    shared.print_figures(res, fmt=".4g")
    shared.write_figures(args.json, res)
    return 0
