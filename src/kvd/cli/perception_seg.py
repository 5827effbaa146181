"""`kvd perception train-seg | eval-seg | segment`: FR-UNet vessel segmentation commands."""

from __future__ import annotations

import argparse
from pathlib import Path

from kvd.cli import perception_common as shared
from kvd.cli.options import add_device_option
from kvd.cli.perception_labels import add_mask_args

TRAIN_SEG_HELP = """\
train FR-UNet on sim frames, or fine-tune it on your labelled frames (--images DIR --masks
...); resumes from --out
"""
TRAIN_SEG_DESCRIPTION = """\
Without --images DIR: train FR-UNet on simulated frames (random phantoms, randomized
appearance, wire at random insertions), then score it on 20 frames of unseen phantoms. With
--images DIR --masks SRC: fine-tune (--from shipped, the default) or train (--from scratch)
on your labelled frames, holding out --val-fraction of them for Dice / clDice; --mix-sim F
draws that share of the patches from sim frames. Writes frunet.pt (use it as --seg-weights),
frunet.md (model card) and eval.json. A killed run continues from its last checkpoint when
restarted with the same --out.
"""  # argparse joins the lines


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the segmentation subcommands to the ``kvd perception`` group."""
    p = shared.add_train_parser(
        subparsers, "train-seg", Path("runs/seg"), TRAIN_SEG_HELP, TRAIN_SEG_DESCRIPTION
    )
    p.add_argument(
        "--images",
        default="10",
        help="a folder of your frames (fine-tuning), or the number of sim training frames",
    )
    add_mask_args(p, required=False)
    shared.add_labelled_run_args(p, "share of patches from sim frames")
    shared.add_skip_invalid(p)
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
    shared.add_skip_invalid(e)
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

    report = shared.load_labels("mask", args, images)
    return [(read_mono(it.image_path), it.mask) for it in report.items]


@shared.with_device("train-seg")
def _train(args: argparse.Namespace, device: str) -> int:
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
    shared.print_figures(
        summary, ("seg_dice", "seg_cldice", "seg_dice_min", "seg_ms", "final_epoch_loss")
    )
    shared.print_written(summary, summary["checkpoint"], args.out)
    return 0


def _finetune(args: argparse.Namespace, images: Path) -> int:
    from kvd.perception.segmentation.dataset import PatchConfig
    from kvd.perception.segmentation.finetune import SegFinetuneConfig, finetune_segmenter

    config = shared.or_exit(
        "train-seg",
        lambda: SegFinetuneConfig(
            **shared.labelled_fields(args, epochs=10),
            iterations_per_epoch=args.iterations,
            batch_size=args.batch_size,
            patch=PatchConfig(patch_px=args.patch),
            learning_rate=args.lr,
            base_channels=args.base_channels,
            working_width_px=args.working_width,
        ),
    )
    if config.init not in ("shipped", "scratch") and not Path(config.init).is_file():
        raise SystemExit(f"kvd perception train-seg: --from {config.init}: no such weights file")
    note = f"Frames: `{images}`, labels: `{args.masks}`."
    summary = shared.run_labelled(
        "train-seg",
        config,
        _labelled_pairs(args, images),
        lambda train, val: finetune_segmenter(config, train, args.out, val=val, data_note=note),
    )
    shared.print_figures(
        summary, ("train_loss_before", "train_loss_after", "seg_dice", "seg_cldice", "seg_dice_min")
    )
    shared.print_written(summary, args.out / "frunet.md", args.out)
    return 0


@shared.with_device("eval-seg")
def _eval(args: argparse.Namespace, device: str) -> int:
    _set_torch_threads()
    from kvd.perception.segmentation.dataset import eval_seeds
    from kvd.perception.segmentation.infer import VesselSegmenter, evaluate_segmentation

    seg = shared.or_exit(
        "eval-seg",
        lambda: VesselSegmenter(
            args.weights, device=device, keep_largest_component=not args.all_components
        ),
        (FileNotFoundError, ValueError),
    )
    if args.images is not None:
        metrics = evaluate_segmentation(
            seg, frames=_labelled_pairs(args, args.images), progress=True
        )
    else:
        metrics = evaluate_segmentation(
            seg, seeds=eval_seeds(args.frames), frame_scale=args.frame_scale, progress=True
        )
    print(f"weights: {seg.weights_path}")
    shared.print_figures(metrics)
    shared.write_figures(args.json, metrics)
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
