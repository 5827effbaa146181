"""``kvd sim``: the simulated bench from the command line (scripted demo)."""

from __future__ import annotations

import argparse
from pathlib import Path

TARGET_COLOURS = {"LSA": "tab:orange", "LCA": "tab:green", "BCA": "tab:blue"}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``demo`` to the ``kvd sim`` group."""
    demo = subparsers.add_parser(
        "demo",
        help="drive the wire into LSA, LCA and BCA with the scripted controller; plot and video",
    )
    demo.add_argument("--out", type=Path, default=Path("kvd_out/sim_demo"), help="output folder")
    demo.add_argument(
        "--phantom",
        default="arch-I",
        help="a named phantom (arch-I, arch-II, arch-III, bovine) or random:SEED",
    )
    demo.add_argument("--gif", action="store_true", help="write a GIF instead of an MP4")
    demo.add_argument("--seed", type=int, default=0, help="episode seed (start jitter, noise)")
    demo.add_argument("--width-px", type=int, default=2448, help="camera width")
    demo.add_argument("--height-px", type=int, default=2048, help="camera height")
    demo.add_argument(
        "--video-width-px", type=int, default=612, help="width of the downscaled video frames"
    )
    demo.add_argument("--max-steps", type=int, default=400, help="moves per target at most")
    demo.set_defaults(func=_demo)


def load_phantom(spec: str):
    """'arch-I' (or another name) or 'random:SEED' -> Phantom."""
    from kvd.phantom import Phantom

    if spec.startswith("random:"):
        try:
            seed = int(spec.split(":", 1)[1])
        except ValueError:
            raise SystemExit(f"--phantom random:SEED needs an integer seed, got {spec!r}") from None
        return Phantom.random(seed)
    return Phantom.named(spec)


def _demo(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from kvd.experts.scripted import ScriptedConfig, drive_to_target
    from kvd.sim import CameraConfig, SimPlatform

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    phantom = load_phantom(args.phantom)
    print(f"phantom {phantom.name}; building the simulator (first run compiles numba kernels)")
    platform = SimPlatform(
        phantom=phantom, camera=CameraConfig(width_px=args.width_px, height_px=args.height_px)
    )
    scale = min(1.0, args.video_width_px / args.width_px)
    video_size = (max(16, round(args.width_px * scale)), max(16, round(args.height_px * scale)))
    cfg = ScriptedConfig(max_steps=args.max_steps)
    results = {}
    frames: list[np.ndarray] = []
    for target in ("LSA", "LCA", "BCA"):
        platform.reset(seed=args.seed)
        first = platform.capture()

        def keep(frame: np.ndarray, label: str) -> None:
            small = cv2.resize(frame, video_size, interpolation=cv2.INTER_AREA)
            cv2.putText(small, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 0, 2, cv2.LINE_AA)
            frames.append(small)

        keep(first, f"{target}: start")

        def on_step(step: int, report: object, dist_mm: float, target: str = target) -> None:
            keep(platform.capture(), f"{target}: step {step + 1}, {dist_mm:.1f} mm to go")

        res = drive_to_target(platform, target, cfg, on_step=on_step)
        results[target] = res
        outcome = "reached" if res.success else "missed"
        print(
            f"{target}: {outcome} in {res.steps} moves, final distance {res.final_distance_mm:.1f} mm "
            f"(tolerance {res.tolerance_mm:.1f} mm), {res.retractions} retractions"
        )
    platform.reset(seed=args.seed)
    png = out / "trajectories.png"
    _plot(png, platform.capture(), platform.calibration, phantom, results)
    video = out / ("sim_demo.gif" if args.gif else "sim_demo.mp4")
    _write_video(video, frames)
    print(f"wrote {png}")
    print(f"wrote {video}")
    return 0 if all(r.success for r in results.values()) else 1


def _plot(path: Path, frame, calibration, phantom, results) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = frame.shape
    fig, ax = plt.subplots(figsize=(8, 8 * h / w), dpi=120)
    ax.imshow(frame, cmap="gray", vmin=0, vmax=255)
    for target, res in results.items():
        colour = TARGET_COLOURS[target]
        label = f"{target} ({'reached' if res.success else 'missed'}, {res.steps} moves)"
        ax.plot(res.tip_px[:, 0], res.tip_px[:, 1], "-", color=colour, lw=1.5, label=label)
        g = calibration.mm_to_px(phantom.targets_mm[target][:2])
        ax.plot(g[0], g[1], "*", color=colour, ms=14, mec="k", mew=0.8)
    start = calibration.mm_to_px(phantom.start_position_mm[:2])
    ax.plot(start[0], start[1], "ko", ms=6, label="sheath")
    ax.set_axis_off()
    ax.legend(loc="lower left", fontsize=8, framealpha=0.85)
    ax.set_title(f"scripted controller on {phantom.name} (stars: targets)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _write_video(path: Path, frames) -> None:
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=80, loop=0)
        return
    import cv2

    h, w = frames[0].shape
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter.fourcc(*"mp4v"), 12.0, (w, h), isColor=False
    )
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a video writer for {path}")
    try:
        for f in frames:
            writer.write(f)
    finally:
        writer.release()
