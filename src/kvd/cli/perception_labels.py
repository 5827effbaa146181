"""`kvd perception check-labels` / `label`: validate a labelled folder; label frames in a browser."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``check-labels`` and ``label`` to the ``perception`` group."""
    c = subparsers.add_parser(
        "check-labels",
        help="validate vessel masks / tip labels of a folder of frames, file by file",
        description="Read the labels the way train-seg / train-tip / eval-* do and report every "
        "problem of every file (missing image, empty mask, box outside the frame, wrong class, "
        "size mismatch, unreadable file, several tips). Exit 1 when any file has an error.",
    )
    c.add_argument("--images", type=Path, required=True, help="folder of frames")
    add_mask_args(c, required=False)
    add_tip_args(c, required=False)
    c.set_defaults(func=_check)

    lab = subparsers.add_parser(
        "label",
        help="label frames in a local web page: click the tip, paint the vessel mask",
        description="Serve a minimal labelling page on 127.0.0.1 for the frames in DIR. The "
        "vessel mask starts from the FR-UNet prediction (--seg-weights, default: shipped); "
        "click the tip, paint (left button) or erase (right button) the mask, save. Writes "
        "DIR/masks/*.png and DIR/labels/*.txt (YOLO), the formats train-seg / train-tip read.",
    )
    lab.add_argument("dir", type=Path, help="folder of frames (e.g. from `kvd bench record`)")
    lab.add_argument("--port", type=int, default=8765)
    lab.add_argument("--host", default="127.0.0.1", help="bind address (default: local only)")
    lab.add_argument("--seg-weights", type=Path, default=None, help="FR-UNet for the first mask")
    lab.add_argument("--box-mm", type=float, default=4.0, help="tip box side written, mm")
    lab.add_argument("--mm-per-px", type=float, default=None, help="default: DIR/manifest.json")
    lab.add_argument("--no-browser", action="store_true", help="do not open a browser")
    lab.set_defaults(func=_label)


def add_mask_args(p: argparse.ArgumentParser, required: bool) -> None:
    """``--masks`` and ``--mask-format``."""
    p.add_argument(
        "--masks",
        type=Path,
        required=required,
        default=None,
        help="vessel labels: folder of PNG masks or LabelMe .json, a COCO .json or a CVAT .xml",
    )
    p.add_argument(
        "--mask-format",
        choices=("png", "coco", "labelme", "cvat"),
        default=None,
        help="default: detected from --masks",
    )


def add_tip_args(p: argparse.ArgumentParser, required: bool) -> None:
    """``--labels`` and ``--label-format``."""
    p.add_argument(
        "--labels",
        type=Path,
        required=required,
        default=None,
        help="tip labels: folder of YOLO .txt or LabelMe .json, a COCO .json or a CVAT .xml",
    )
    p.add_argument(
        "--label-format",
        choices=("yolo", "coco", "labelme", "cvat"),
        default=None,
        help="default: detected from --labels",
    )


def print_report(report: Any, what: str, file: Any = None) -> None:
    """Every issue, then the one-line summary."""
    out = file or sys.stdout
    for issue in report.issues:
        print(f"  {issue}", file=out)
    print(f"{what}: {report.summary()}", file=out)


def load_checked(kind: str, images: Path, source: Path, fmt: str | None, skip_invalid: bool) -> Any:
    """Load masks (``kind`` "mask") or tips ("tip"), print the issues, and stop with a one-line
    error (``SystemExit``) when a file has an error and ``skip_invalid`` is False."""
    from kvd.perception.labels import load_masks, load_tips

    try:
        loader = load_masks if kind == "mask" else load_tips
        report = loader(images, source, fmt)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"kvd perception: {exc}") from exc
    print_report(report, "vessel masks" if kind == "mask" else "tip labels")
    if report.errors and not skip_invalid:
        raise SystemExit(
            f"kvd perception: {len(report.errors)} label file(s) with errors (listed above): fix "
            "them, or pass --skip-invalid to use only the valid ones"
        )
    if not report.items:
        raise SystemExit(f"kvd perception: no usable labelled frame in {source}")
    return report


def _check(args: argparse.Namespace) -> int:
    from kvd.perception.labels import load_masks, load_tips

    if args.masks is None and args.labels is None:
        print("kvd perception check-labels: give --masks and/or --labels", file=sys.stderr)
        return 2
    bad = False
    for kind, source, fmt in (
        ("mask", args.masks, args.mask_format),
        ("tip", args.labels, args.label_format),
    ):
        if source is None:
            continue
        try:
            report = (load_masks if kind == "mask" else load_tips)(args.images, source, fmt)
        except (FileNotFoundError, ValueError) as exc:
            print(f"kvd perception check-labels: {exc}", file=sys.stderr)
            return 2
        print_report(report, "vessel masks" if kind == "mask" else "tip labels")
        bad |= bool(report.errors)
    return 1 if bad else 0


def _label(args: argparse.Namespace) -> int:
    from kvd.perception.label_app import LabelAppConfig, serve

    try:
        config = LabelAppConfig(
            folder=args.dir,
            seg_weights=args.seg_weights,
            box_mm=args.box_mm,
            mm_per_px=args.mm_per_px,
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd perception label: {exc}", file=sys.stderr)
        return 2
    return serve(config, host=args.host, port=args.port, open_browser=not args.no_browser)
