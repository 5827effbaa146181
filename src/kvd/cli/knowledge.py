"""`kvd knowledge`: segment -> detect -> plan on one frame, and draw what was found."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kvd knowledge``."""
    p = subparsers.add_parser(
        "knowledge",
        help="segment, detect the tip and plan BDA-star vs A* on one frame; write a picture",
        description=(
            "Runs the knowledge stage of KVD on one frame: FR-UNet vessel segmentation, "
            "YOLOv8 tip detection, NDT and BDA-star planning to the target, and writes a "
            "picture (image, segmentation contour, NDT heat map, A* and BDA-star paths, tip, "
            "target). SOURCE is a phantom (arch-I, arch-II, arch-III, bovine, random:SEED, or "
            "a saved phantom .npz: a simulated frame is taken) or a camera image file "
            "(then --target-px is needed)."
        ),
    )
    p.add_argument("source", metavar="PHANTOM_OR_IMAGE")
    p.add_argument("--target", default="LSA", choices=["LSA", "LCA", "BCA"])
    p.add_argument(
        "--target-px",
        nargs=2,
        type=float,
        metavar=("X", "Y"),
        help="target pixel (required for an image; overrides the phantom's target)",
    )
    p.add_argument(
        "--tip-px",
        nargs=2,
        type=float,
        metavar=("X", "Y"),
        help="use this tip position instead of detecting it",
    )
    p.add_argument(
        "--segmenter",
        default="frunet",
        choices=["frunet", "oracle"],
        help="frunet (shipped weights) or oracle (sim ground truth; sim only)",
    )
    p.add_argument(
        "--tip",
        default="yolo",
        choices=["yolo", "oracle"],
        help="yolo (shipped weights) or oracle (sim ground truth; sim only)",
    )
    p.add_argument("--seg-weights", type=Path, default=None, help="FR-UNet weights file")
    p.add_argument("--tip-weights", type=Path, default=None, help="YOLOv8 tip weights file")
    p.add_argument("--boundary-weight", type=float, default=2.0, help="BDA-star w (paper: 2)")
    p.add_argument("--mm-per-px", type=float, default=None, help="image scale (images only)")
    p.add_argument(
        "--insert-mm",
        type=float,
        default=60.0,
        help="sim: push the wire this far before taking the frame",
    )
    p.add_argument("--seed", type=int, default=0, help="sim: episode seed")
    p.add_argument("--out", type=Path, default=Path("kvd_out/knowledge"))
    p.set_defaults(func=run)


def _phantom_from(source: str):
    from kvd.phantom import Phantom

    m = re.fullmatch(r"random:(\d+)", source)
    if m:
        return Phantom.random(int(m.group(1)))
    if source.endswith(".npz") or Path(source).is_file():
        return Phantom.load(source)
    return Phantom.named(source)


def _sim_frame(args: argparse.Namespace):
    from kvd.sim import SimPlatform

    platform = SimPlatform(phantom=_phantom_from(args.source))
    platform.reset(seed=args.seed)
    remaining = float(args.insert_mm)
    while remaining > 1e-6:
        step = min(remaining, platform_limits(platform))
        platform.move(step, 0.0)
        remaining -= step
    frame = platform.capture()
    cal = platform.calibration
    target_px = cal.mm_to_px(platform.phantom.targets_mm[args.target][:2])
    return platform, frame, target_px, cal.mm_per_px


def platform_limits(platform) -> float:
    """Largest single push the platform accepts."""
    limits = getattr(platform, "limits", None)
    return float(getattr(limits, "max_translation_mm", 20.0))


def _image_frame(args: argparse.Namespace):
    import cv2

    frame = cv2.imread(str(args.source), cv2.IMREAD_GRAYSCALE)
    if frame is None:
        raise SystemExit(f"kvd knowledge: cannot read image {args.source}")
    if args.target_px is None:
        raise SystemExit("kvd knowledge: an image needs --target-px X Y")
    return None, frame, np.asarray(args.target_px, dtype=float), args.mm_per_px


def run(args: argparse.Namespace) -> int:
    """Run the knowledge stage on one frame and write the picture."""
    from kvd.knowledge import OracleSegmenter, knowledge_for_frame
    from kvd.planning import PlannerConfig, PlanningError

    is_image = Path(args.source).suffix.lower() in IMAGE_SUFFIXES
    platform, frame, target_px, mm_per_px = (_image_frame if is_image else _sim_frame)(args)
    if args.target_px is not None:
        target_px = np.asarray(args.target_px, dtype=float)
    if platform is None and "oracle" in (args.segmenter, args.tip):
        raise SystemExit("kvd knowledge: the oracle segmenter/tip need a simulated phantom")

    if args.segmenter == "oracle":
        segmenter = OracleSegmenter(platform)
    else:
        from kvd.perception.segmentation import VesselSegmenter

        segmenter = VesselSegmenter(args.seg_weights)
    detector = None
    if args.tip_px is None:
        if args.tip == "oracle":
            from kvd.perception.tip import OracleTipDetector

            detector = OracleTipDetector(platform)
        else:
            from kvd.perception.tip import YoloTipDetector

            detector = YoloTipDetector(args.tip_weights)
    config = PlannerConfig(boundary_weight=args.boundary_weight)
    try:
        result = knowledge_for_frame(
            frame,
            target_px,
            segmenter,
            detector,
            tip_px=args.tip_px,
            planner_config=config,
            mm_per_px=mm_per_px,
        )
    except PlanningError as exc:
        raise SystemExit(f"kvd knowledge: planning failed: {exc}") from exc
    if result.tip is None:
        raise SystemExit("kvd knowledge: no guidewire tip found in the frame (try --tip-px)")
    astar = result.vessels.planner.plan(
        result.tip.tip_px, target_px, mm_per_px=mm_per_px, boundary_weight=0.0
    )
    args.out.mkdir(parents=True, exist_ok=True)
    name = Path(args.source).stem if is_image else args.source.replace(":", "_")
    out = args.out / f"knowledge_{name}_{args.target}.png"
    draw_knowledge(frame, result, astar, out)
    tip = result.tip.tip_px
    print(f"tip: ({tip[0]:.1f}, {tip[1]:.1f}) px, confidence {result.tip.confidence:.2f}")
    for label, path in (("bda-star", result.path), ("a-star", astar)):
        assert path is not None
        length = f"{path.length_px:.0f} px" + (
            f" = {path.length_mm:.1f} mm" if path.length_mm is not None else ""
        )
        print(
            f"{label}: length {length}, boundary distance mean {path.mean_boundary_px:.1f} px, "
            f"min {path.min_boundary_px:.1f} px"
        )
    print(f"wrote {out}")
    return 0


def draw_knowledge(frame: np.ndarray, result, astar, out: Path) -> None:
    """Two panels: the frame with the mask contour and both paths; the NDT heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mask = result.vessels.mask
    h, w = frame.shape[:2]
    fig, axes = plt.subplots(1, 2, figsize=(14, 14 * h / w / 2 + 0.8), constrained_layout=True)
    axes[0].imshow(frame, cmap="gray", vmin=0, vmax=255)
    axes[0].contour(mask.astype(np.uint8), levels=[0.5], colors="cyan", linewidths=0.8)
    axes[0].set_title("frame, segmentation contour, paths")
    im = axes[1].imshow(result.vessels.ndt, cmap="inferno", vmin=0, vmax=1)
    fig.colorbar(im, ax=axes[1], shrink=0.8, label="NDT H")
    axes[1].set_title("normalized distance transform")
    for ax in axes:
        ax.plot(
            *astar.points_px.T,
            "--",
            color="orange",
            lw=1.5,
            label=f"A* ({astar.mean_boundary_px:.0f} px from wall)",
        )
        ax.plot(
            *result.path.points_px.T,
            "-",
            color="lime",
            lw=1.5,
            label=f"BDA-star ({result.path.mean_boundary_px:.0f} px from wall)",
        )
        ax.plot(*result.tip.tip_px, "o", color="red", ms=7, label="tip")
        ax.plot(*result.target_px, "*", color="yellow", ms=14, mec="k", label="target")
        ax.set_axis_off()
    axes[0].legend(loc="lower left", fontsize=8)
    fig.savefig(out, dpi=90)
    plt.close(fig)
