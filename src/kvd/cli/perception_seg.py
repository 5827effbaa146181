"""`kvd perception train-seg | eval-seg | segment`: FR-UNet vessel segmentation commands."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from kvd.cli.perception_labels import add_mask_args, load_checked


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the segmentation subcommands to the ``kvd perception`` group."""
    from kvd.cli.options import add_device_option

    p = subparsers.add_parser(
        "train-seg",
        help="train FR-UNet on sim frames, or fine-tune it on your labelled frames "
        "(--images DIR --masks ...); resumes from --out",
        description="Without --images DIR: train FR-UNet on simulated frames (random phantoms, "
        "randomized appearance, wire at random insertions), then score it on 20 frames of unseen "
        "phantoms. With --images DIR --masks SRC: fine-tune (--from shipped, the default) or "
        "train (--from scratch) on your labelled frames, holding out --val-fraction of them for "
        "Dice / clDice; --mix-sim F draws that share of the patches from sim frames. Writes "
        "frunet.pt (use it as --seg-weights), frunet.md (model card) and eval.json. A killed run "
        "continues from its last checkpoint when restarted with the same --out.",
    )
    p.add_argument("--out", type=Path, default=Path("runs/seg"), help="output folder")
    p.add_argument(
        "--images",
        default="10",
        help="a folder of your frames (fine-tuning), or the number of sim training frames",
    )
    add_mask_args(p, required=False)
    p.add_argument(
        "--from",
        dest="init",
        default="shipped",
        help="labelled frames: start from 'shipped' weights, 'scratch', or a weights file",
    )
    p.add_argument("--val-fraction", type=float, default=0.2, help="labelled frames held out")
    p.add_argument(
        "--mix-sim", type=float, default=0.0, help="labelled: share of patches from sim frames"
    )
    p.add_argument("--skip-invalid", action="store_true", help="use only the valid label files")
    p.add_argument("--epochs", type=int, default=None, help="default: 12 (sim), 10 (labelled)")
    p.add_argument("--iterations", type=int, default=40, help="steps per epoch")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--patch", type=int, default=96, help="patch side in working px")
    p.add_argument("--base-channels", type=int, default=8, help="FR-UNet width (32 published)")
    p.add_argument(
        "--lr", type=float, default=None, help="default: 2e-3 (sim, scratch), 5e-4 (from weights)"
    )
    p.add_argument("--working-width", type=int, default=612, help="working width in px")
    p.add_argument("--eval-frames", type=int, default=20)
    p.add_argument("--frame-scale", type=float, default=1.0, help="render at this x 2448x2048")
    add_device_option(p)
    p.set_defaults(func=_train)

    e = subparsers.add_parser(
        "eval-seg",
        help="Dice / clDice / ms of FR-UNet weights on held-out sim frames or a labelled folder",
    )
    e.add_argument("--weights", type=Path, default=None, help="weights file (default: shipped)")
    e.add_argument("--images", type=Path, default=None, help="a folder of labelled frames")
    add_mask_args(e, required=False)
    e.add_argument("--skip-invalid", action="store_true", help="use only the valid label files")
    e.add_argument("--frames", type=int, default=20, help="sim frames (without --images)")
    e.add_argument("--frame-scale", type=float, default=1.0)
    e.add_argument("--json", type=Path, default=None, help="also write the figures here")
    e.add_argument(
        "--all-components",
        action="store_true",
        help="keep every DTI component (default: only the largest, the connected vessel tree)",
    )
    add_device_option(e)
    e.set_defaults(func=_eval)

    s = subparsers.add_parser("segment", help="segment one image file, write the mask as PNG")
    s.add_argument("image", type=Path)
    s.add_argument("--weights", type=Path, default=None)
    s.add_argument("--out", type=Path, default=None, help="mask PNG (default: IMAGE.mask.png)")
    s.set_defaults(func=_segment)


def _set_torch_threads() -> None:
    import os

    import torch

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))


def _labelled_pairs(args: argparse.Namespace, images: Path) -> list:
    from kvd.perception.labels import read_mono

    if args.masks is None:
        raise SystemExit("kvd perception: --images DIR needs --masks (the vessel labels)")
    report = load_checked("mask", images, args.masks, args.mask_format, args.skip_invalid)
    return [(read_mono(it.image_path), it.mask) for it in report.items]


def _train(args: argparse.Namespace) -> int:
    from kvd.cli.options import device_or_exit

    device = device_or_exit(args, "perception train-seg")
    if device is None:
        return 2
    _set_torch_threads()
    images = Path(args.images)
    if images.is_dir() or not str(args.images).isdigit():
        if not images.is_dir():
            raise SystemExit(f"kvd perception train-seg: --images {images}: no such folder")
        return _finetune(args, images)
    from kvd.perception.segmentation.dataset import PatchConfig
    from kvd.perception.segmentation.train import SegTrainConfig, train_segmenter

    config = SegTrainConfig(
        images=int(args.images),
        epochs=args.epochs or 12,
        iterations_per_epoch=args.iterations,
        batch_size=args.batch_size,
        patch=PatchConfig(patch_px=args.patch),
        base_channels=args.base_channels,
        learning_rate=args.lr or 2e-3,
        working_width_px=args.working_width,
        seed=args.seed,
        eval_frames=args.eval_frames,
        frame_scale=args.frame_scale,
    )
    summary = train_segmenter(config, args.out, device=device)
    for key in ("seg_dice", "seg_cldice", "seg_dice_min", "seg_ms", "final_epoch_loss"):
        if key in summary:
            print(f"{key}: {summary[key]:.4f}")
    print(f"wrote {summary['weights']}, {summary['checkpoint']} and {args.out / 'eval.json'}")
    return 0


def _finetune(args: argparse.Namespace, images: Path) -> int:
    from kvd.perception.labels import split_indices
    from kvd.perception.segmentation.dataset import PatchConfig
    from kvd.perception.segmentation.finetune import SegFinetuneConfig, finetune_segmenter

    try:
        config = SegFinetuneConfig(
            init=args.init,
            epochs=args.epochs or 10,
            iterations_per_epoch=args.iterations,
            batch_size=args.batch_size,
            patch=PatchConfig(patch_px=args.patch),
            learning_rate=args.lr,
            base_channels=args.base_channels,
            working_width_px=args.working_width,
            val_fraction=args.val_fraction,
            mix_sim=args.mix_sim,
            seed=args.seed,
        )
    except ValueError as exc:
        raise SystemExit(f"kvd perception train-seg: {exc}") from exc
    if config.init not in ("shipped", "scratch") and not Path(config.init).is_file():
        raise SystemExit(f"kvd perception train-seg: --from {config.init}: no such weights file")
    pairs = _labelled_pairs(args, images)
    train_idx, val_idx = split_indices(len(pairs), config.val_fraction, config.seed)
    print(f"{len(train_idx)} frames for training, {len(val_idx)} held out")
    try:
        summary = finetune_segmenter(
            config,
            [pairs[i] for i in train_idx],
            args.out,
            val=[pairs[i] for i in val_idx],
            data_note=f"Frames: `{images}`, labels: `{args.masks}`.",
        )
    except ValueError as exc:
        raise SystemExit(f"kvd perception train-seg: {exc}") from exc
    for key in ("train_loss_before", "train_loss_after", "seg_dice", "seg_cldice", "seg_dice_min"):
        if key in summary:
            print(f"{key}: {summary[key]:.4f}")
    print(f"wrote {summary['weights']}, {args.out / 'frunet.md'} and {args.out / 'eval.json'}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from kvd.cli.options import device_or_exit

    device = device_or_exit(args, "perception eval-seg")
    if device is None:
        return 2
    _set_torch_threads()
    from kvd.perception.segmentation.dataset import eval_seeds
    from kvd.perception.segmentation.infer import VesselSegmenter, evaluate_segmentation

    try:
        seg = VesselSegmenter(
            args.weights, device=device, keep_largest_component=not args.all_components
        )
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"kvd perception eval-seg: {exc}") from exc
    if args.images is not None:
        metrics = evaluate_segmentation(
            seg, frames=_labelled_pairs(args, args.images), progress=True
        )
    else:
        metrics = evaluate_segmentation(
            seg, seeds=eval_seeds(args.frames), frame_scale=args.frame_scale, progress=True
        )
    print(f"weights: {seg.weights_path}")
    for key, value in metrics.items():
        print(f"{key}: {value:.4f}")
    if args.json is not None:
        from kvd.atomic import write_text

        write_text(args.json, json.dumps(metrics, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _segment(args: argparse.Namespace) -> int:
    _set_torch_threads()
    import cv2

    from kvd.perception.segmentation.infer import VesselSegmenter

    frame = cv2.imread(str(args.image), cv2.IMREAD_GRAYSCALE)
    if frame is None:
        raise SystemExit(f"cannot read image {args.image}")
    mask = VesselSegmenter(args.weights).segment(frame)
    out = args.out or args.image.with_suffix(".mask.png")
    cv2.imwrite(str(out), mask.astype("uint8") * 255)
    print(f"wrote {out}")
    return 0
