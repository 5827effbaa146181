"""`kvd perception train-tip` / `eval-tip`: record sim data, train and evaluate the YOLOv8 tip detector."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

# Phantom seeds: training and evaluation draw from disjoint ranges.
TRAIN_PHANTOM_SEED0 = 10_000
EVAL_PHANTOM_SEED0 = 90_000


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-tip`` and ``eval-tip`` to the ``perception`` group."""
    from kvd.cli.options import add_device_option

    p = subparsers.add_parser(
        "train-tip", help="record sim frames on random phantoms and train the YOLOv8 tip model"
    )
    p.add_argument("--out", type=Path, default=Path("runs/tip"), help="output folder")
    p.add_argument("--epochs", type=int, default=20, help="training epochs")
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

    e = subparsers.add_parser("eval-tip", help="tip error and miss rate on held-out phantoms")
    e.add_argument("--weights", type=Path, default=None, help="weights (default: shipped)")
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


def _train(args: argparse.Namespace) -> int:
    from kvd.cli.options import device_or_exit

    device = device_or_exit(args, "perception train-tip")
    if device is None:
        return 2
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
        epochs=args.epochs,
        imgsz=args.imgsz,
        batch=args.batch,
        seed=args.seed,
        time_h=args.hours,
        device=device,
    )
    weights = train_tip_model(data_yaml, out, cfg)
    print(f"weights: {weights}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from kvd.cli.options import device_or_exit

    device = device_or_exit(args, "perception eval-tip")
    if device is None:
        return 2
    from kvd.perception.tip.dataset import SimDriveConfig, sim_episodes
    from kvd.perception.tip.train import evaluate_tip_detector
    from kvd.perception.tip.yolo import YoloTipConfig, YoloTipDetector

    det = YoloTipDetector(args.weights, YoloTipConfig(refine=args.refine, device=device))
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
    for k, v in res.items():
        print(f"{k}: {v:.4g}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        from kvd.atomic import write_json

        write_json(args.json, res, indent=1)
        print(f"wrote {args.json}")
    return 0
