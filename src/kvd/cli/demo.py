"""``kvd demo``: the whole KVD pipeline with the shipped models, on the simulated bench.

Per target: FR-UNet segments the first frame, BDA-star plans the path, the YOLOv8 detector
(with the tracker) finds the tip in every frame, and the shipped SAC policy acts (test mode,
deterministic) until the tip is within delta of the target or the step limit. Writes the
explicit-observation video with the tip trail, the trajectory figure, the metrics table and
the recorded trajectories.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kvd.constants import TARGETS

MODELS_DIR = Path(__file__).resolve().parents[1] / "assets" / "models"
#: The paper's 5 MP camera. The shipped detector was trained on crops of such frames: at
#: 2448 px its error stays ~1 px, at 1224 px it jumps to other wire features now and then
#: (measured: 6 of 35 steps > 40 px off on LCA), below ~800 px it misses the tip.
DEMO_WIDTH_PX, DEMO_HEIGHT_PX = 2448, 2048


#: The shipped policy sets: ``state`` (knowledge-state vector, one policy per target, trained on
#: arch-I, ``kvd/assets/models``), ``kvd`` (the paper's image policy: explicit observation
#: through frozen EfficientNet-Lite0, trained with binned sensor noise, ``kvd/assets/models/kvd``)
#: and ``any`` (one knowledge-state policy for all three targets, trained on 600 random arches
#: with domain randomization: the one for other anatomies, ``kvd/assets/models/any``).
POLICY_SETS = {"state": MODELS_DIR, "kvd": MODELS_DIR / "kvd", "any": MODELS_DIR / "any"}


def shipped_policy_path(target: str, folder: Path | None = None, policies: str = "state") -> Path:
    """Where the navigation policy of ``target`` lives: in ``folder`` when given, else in the
    shipped set ``policies`` (see :data:`POLICY_SETS`). A folder's ``nav_any.pt`` (a policy
    trained with ``--target any``) serves every target; else ``nav_T.pt`` serves T."""
    if folder is None and policies not in POLICY_SETS:
        raise ValueError(f"policies must be one of {sorted(POLICY_SETS)}, got {policies!r}")
    base = folder or POLICY_SETS[policies]
    generalist = base / "nav_any.pt"
    return generalist if generalist.is_file() else base / f"nav_{target}.pt"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd demo`` command."""
    p = subparsers.add_parser(
        "demo",
        help="the whole KVD pipeline with the shipped models: navigate to LSA, LCA and BCA",
        description=(
            "Run KVD in test mode on the simulated bench with the shipped models: FR-UNet "
            "segmentation of the first frame, BDA-star planning, YOLOv8 tip detection on "
            "every frame and the trained SAC policy acting. Writes demo.mp4 (or .gif), "
            "trajectories.png, metrics.md/.json and trajectories/ under --out."
        ),
    )
    p.add_argument("--target", choices=(*TARGETS, "all"), default="all")
    p.add_argument("--phantom", default="arch-I", help="arch-I (default) or random:SEED ...")
    p.add_argument("--out", type=Path, default=Path("kvd_out/demo"), help="output folder")
    p.add_argument(
        "--policies",
        choices=sorted(POLICY_SETS),
        default=None,
        help="shipped navigation policies: any (default: one knowledge-state policy for all "
        "three targets, trained on 600 random arches, for arch-I and --phantom random:SEED "
        "alike), state (knowledge-state vector, one per target, trained on arch-I only) or kvd "
        "(the paper's image policy, explicit observation through a frozen CNN, arch-I)",
    )
    p.add_argument(
        "--policy-dir",
        type=Path,
        default=None,
        help="folder with nav_LSA.pt, nav_LCA.pt, nav_BCA.pt, or nav_any.pt for all three "
        "(instead of --policies)",
    )
    p.add_argument(
        "--policy",
        type=Path,
        default=None,
        help="one policy (.pt, .zip or `kvd train` run folder) trained with --target any, for "
        "every target (instead of --policies)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="default: the policy's (50)")
    p.add_argument("--seed", type=int, default=0, help="episode seed (start rotation, jitter)")
    p.add_argument("--tip", choices=("yolo", "oracle"), default="yolo")
    p.add_argument("--segmenter", choices=("frunet", "oracle"), default="frunet")
    from kvd.perception.weights import add_weight_arguments

    add_weight_arguments(p)
    p.add_argument(
        "--appearance",
        choices=("nominal", "training", "foreign"),
        default="nominal",
        help="the sim camera's look: nominal, a random draw of the training randomization per "
        "episode, or the held-out foreign style (use fine-tuned --seg/--tip-weights there)",
    )
    p.add_argument("--width-px", type=int, default=DEMO_WIDTH_PX, help="camera width")
    p.add_argument("--height-px", type=int, default=DEMO_HEIGHT_PX, help="camera height")
    p.add_argument("--video-width-px", type=int, default=612, help="width of the video frames")
    p.add_argument("--gif", action="store_true", help="write demo.gif instead of demo.mp4")
    p.add_argument("--quiet", action="store_true", help="no progress line per step")
    from kvd.cli.options import add_device_option

    add_device_option(p)
    p.set_defaults(func=_demo)


@dataclass
class DemoConfig:
    """One ``kvd demo`` run (the command's options)."""

    targets: tuple[str, ...] = TARGETS
    phantom: str = "arch-I"
    out: Path = Path("kvd_out/demo")
    policy_dir: Path | None = None
    policy: Path | None = None
    policies: str = "any"
    max_steps: int | None = None
    seed: int = 0
    tip: str = "yolo"
    segmenter: str = "frunet"
    width_px: int = DEMO_WIDTH_PX
    height_px: int = DEMO_HEIGHT_PX
    video_width_px: int = 612
    gif: bool = False
    verbose: bool = True
    device: str = "cpu"  # a resolved torch device (kvd.device.resolve_device)
    seg_weights: Path | None = None
    tip_weights: Path | None = None
    appearance: str = "nominal"


@dataclass
class DemoResult:
    """What a demo did: per-target outcome, files, and seconds per stage.

    ``seconds`` keys: ``setup`` (phantom, simulator, numba compile), ``models`` (loading the
    policies, encoder, detector, segmenter), ``knowledge`` (per episode start: segmentation,
    first detection, planning), ``perception`` (per step: detection, observation, encoding),
    ``policy``, ``physics`` (sim moves and rendering), ``outputs`` (video, figure, tables),
    ``total``.
    """

    success: dict[str, bool] = field(default_factory=dict)
    steps: dict[str, int] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    trajectories: dict[str, Any] = field(default_factory=dict)


class DemoError(Exception):
    """A missing model or bad option, found before anything moved."""


def _log(cfg: DemoConfig, text: str) -> None:
    if cfg.verbose:
        print(text, flush=True)


def run_demo(cfg: DemoConfig) -> DemoResult:
    """Run the demo; see the module docstring. Raises :class:`DemoError` on setup problems."""
    from kvd.agents.loading import load_policy, make_run_env
    from kvd.cli.run import _progress_line
    from kvd.cli.sim import load_phantom
    from kvd.envs import sim_camera
    from kvd.evaluation.metrics import episode_metrics, summarize
    from kvd.evaluation.plots import plot_trajectories
    from kvd.evaluation.rollout import PlatformTap, run_episode
    from kvd.evaluation.video import FrameRecorder, write_video
    from kvd.sim import SimPlatform

    t_start = time.perf_counter()
    res = DemoResult()
    sec = dict.fromkeys(
        ("setup", "models", "knowledge", "perception", "policy", "physics", "outputs"), 0.0
    )
    if cfg.width_px < 800 and cfg.tip == "yolo":
        raise DemoError(
            f"--width-px {cfg.width_px}: the shipped tip detector needs frames >= 800 px wide "
            f"(default {DEMO_WIDTH_PX})"
        )
    try:
        if cfg.policy is not None:
            from kvd.evaluation.generalization import policy_paths

            paths = policy_paths(cfg.policy, cfg.targets)
        else:
            paths = {t: shipped_policy_path(t, cfg.policy_dir, cfg.policies) for t in cfg.targets}
    except (ValueError, FileNotFoundError) as exc:  # an unknown set, a single-target policy
        raise DemoError(str(exc)) from exc
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise DemoError(
            "navigation policy not found: "
            + ", ".join(missing)
            + (
                " (train one with `kvd train --variant state --target T --out runs/T` and "
                "`kvd export-policy runs/T --out nav_T.pt`, or one for all targets with "
                "--target any exported as nav_any.pt, then pass --policy-dir)"
                if cfg.policy_dir is not None
                else " (a shipped file is missing: reinstall kvd)"
            )
        )
    t0 = time.perf_counter()
    policies = {}
    by_file: dict[Path, Any] = {}  # one any-target policy file serves several targets
    for t, p in paths.items():
        try:
            policies[t] = by_file[p] if p in by_file else load_policy(p, cfg.device)
        except (FileNotFoundError, ValueError) as exc:
            raise DemoError(str(exc)) from exc
        by_file[p] = policies[t]
    sec["models"] += time.perf_counter() - t0

    try:
        phantom = load_phantom(cfg.phantom)
    except (KeyError, ValueError) as exc:
        raise DemoError(f"--phantom {cfg.phantom!r}: {exc}") from exc
    first = policies[cfg.targets[0]].config.env
    for t, pol in policies.items():  # one sim bench for all targets: the first policy's
        env_t = pol.config.env
        bench_t = (env_t.camera.binned_noise, env_t.task.limits)
        if bench_t != (first.camera.binned_noise, first.task.limits):
            _log(
                cfg,
                f"warning: the {t} policy was trained with another camera noise or movement "
                f"range than the {cfg.targets[0]} policy; the demo's one sim bench uses the "
                f"{cfg.targets[0]} policy's",
            )
    from kvd.perception.weights import resolve_weights

    try:
        weights = resolve_weights(cfg.seg_weights, cfg.tip_weights)
    except FileNotFoundError as exc:
        raise DemoError(str(exc)) from exc
    camera = sim_camera(first, cfg.width_px, cfg.height_px)  # the policy's noise model
    look = None
    if cfg.appearance != "nominal":
        from kvd.sim import appearance_style

        look = appearance_style(cfg.appearance)
    tap = PlatformTap(
        SimPlatform(phantom, camera=camera, limits=first.task.limits, appearance=look)
    )
    if cfg.tip == "yolo" or cfg.segmenter == "frunet":
        _log(cfg, weights.describe())
    _log(cfg, f"kvd demo: phantom {phantom.name}, camera {cfg.width_px}x{cfg.height_px} px")

    out = cfg.out
    (out / "trajectories").mkdir(parents=True, exist_ok=True)
    rec = FrameRecorder(None, cfg.video_width_px, keep=True)
    summaries: dict[str, dict[str, Any]] = {}
    ends: list[int] = []  # index of each episode's last video frame
    for target in cfg.targets:
        policy = policies[target]
        env_cfg = policy.config.env
        overrides: dict[str, Any] = {
            "target": target,
            "tip_source": "detector" if cfg.tip == "yolo" else "oracle",
            "detector_weights": str(weights.tip),
            "segmenter_weights": str(weights.seg) if cfg.segmenter == "frunet" else None,
        }
        if cfg.max_steps is not None:
            overrides["max_episode_steps"] = cfg.max_steps
        if str(cfg.phantom).startswith("random:"):
            overrides["success_region"] = "section"  # the count away from the training phantom
        t0 = time.perf_counter()
        env = make_run_env(policy, tap, device=cfg.device, **overrides)
        sec["models"] += time.perf_counter() - t0
        max_steps = cfg.max_steps or env_cfg.task.max_episode_steps
        rec.trail = []
        unwrapped = env.unwrapped
        _log(
            cfg,
            f"{target}: policy {policy.model_path.name} ({policy.config.variant.name}, "
            f"{policy.model.num_timesteps} training steps)",
        )

        def on_reset(traj: Any, frame: Any, target: str = target, un: Any = unwrapped) -> None:
            info = traj.reset_info
            _log(
                cfg,
                f"{target}: segmented, tip found, BDA-star path {un.path.length_px:.0f} px "
                f"({info.get('compute_ms', info['reset_ms']) / 1000:.1f} s)",
            )
            rec.add(frame, info, un.path.resampled_px, f"{target}: start")

        def on_step(event: Any, target: str = target, un: Any = unwrapped, n: int = max_steps):
            if cfg.verbose:
                print(f"{target} {_progress_line(event, n)}", flush=True)
            d = event.record["distance_to_target_px"]
            rec.add(
                event.frame,
                event.record,
                un.path.resampled_px,
                f"{target}: step {event.step}, {d:.0f} px",
            )

        try:
            traj = run_episode(
                env,
                policy,
                deterministic=True,
                on_step=on_step,
                on_reset=on_reset,
                seed=cfg.seed,
                meta={
                    "policy": str(policy.model_path),
                    "variant": policy.config.variant.name,
                    "target": target,
                    "demo": True,
                },
            )
        finally:
            env.close()
        ends.append(len(rec.frames) - 1)
        ri = traj.reset_info
        sec["knowledge"] += ri.get("compute_ms", 0.0) / 1000
        sec["physics"] += ri.get("platform_ms", 0.0) / 1000
        for s in traj.steps:
            sec["perception"] += s.get("compute_ms", 0.0) / 1000
            sec["policy"] += s.get("policy_ms", 0.0) / 1000
            sec["physics"] += s.get("platform_ms", 0.0) / 1000
        res.success[target] = bool(traj.success)
        res.steps[target] = traj.n_steps
        res.trajectories[target] = traj
        traj.save(out / "trajectories" / f"{target}.json")
        summaries[target] = summarize([episode_metrics(traj)])
        _log(
            cfg,
            f"{target}: {'reached' if traj.success else 'NOT reached'} in {traj.n_steps} steps, "
            f"{traj.steps[-1]['distance_to_target_px']:.0f} px from the target"
            if traj.steps
            else f"{target}: no step made",
        )

    t0 = time.perf_counter()
    tap.reset(seed=cfg.seed)
    background = tap.capture()
    table = demo_table(res, summaries, {t: policies[t].config.variant.name for t in cfg.targets})
    from kvd.atomic import write_json, write_text

    write_text(
        out / "metrics.md",
        f"# kvd demo on {phantom.name} ({cfg.tip} tip, {cfg.segmenter} segmentation)\n\n" + table,
    )
    write_json(out / "metrics.json", {t: summaries[t] for t in cfg.targets}, indent=2)
    res.files["metrics"] = out / "metrics.md"
    res.files["trajectories"] = plot_trajectories(
        {t: [res.trajectories[t]] for t in cfg.targets},
        background,
        out / "trajectories.png",
        title=f"kvd demo on {phantom.name}",
    )
    video = write_video(rec.frames, out / ("demo.gif" if cfg.gif else "demo.mp4"))
    if video is not None:
        res.files["video"] = video
    last = [rec.frames[i] for i in ends if i >= 0]
    if last:
        import cv2

        still = out / "demo.png"
        cv2.imwrite(str(still), np.concatenate(last, axis=1))
        res.files["still"] = still
    sec["outputs"] += time.perf_counter() - t0
    sec["total"] = time.perf_counter() - t_start
    sec["setup"] = max(
        sec["total"] - sum(v for k, v in sec.items() if k not in ("setup", "total")), 0.0
    )  # what is left: building the sim, numba compile, env construction
    res.seconds = sec
    return res


def demo_table(
    res: DemoResult, summaries: dict[str, dict[str, Any]], variants: dict[str, str]
) -> str:
    """One row per target: reached, steps and the Table I metrics of its single episode."""
    cols = (
        ("Episode reward", "episode_reward", 1),
        ("Movement (mm)", "movement_distance_mm", 1),
        ("Boundary (mm)", "boundary_distance_mm", 2),
        ("Boundary (NDT)", "boundary_distance_ndt", 2),
        ("Retracement (mm)", "retracement_distance_mm", 1),
        ("Procedure time (s)", "procedure_time_s", 1),
    )
    head = ["Target", "Policy", "Reached", "Steps", *(c[0] for c in cols)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for t, summary in summaries.items():
        m = summary["metrics"]
        cells = [t, variants[t], "yes" if res.success[t] else "no", str(res.steps[t])]
        cells += [f"{m[key]['mean']:.{d}f}" for _, key, d in cols]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "One test episode per target (deterministic policy). Boundary: mean distance of the "
        "tip to the vessel wall; NDT: normalized by the local vessel size (1 on the centre "
        "line). Procedure time: motor times T_P + T_R of the executed moves plus perception, "
        "planning and policy time."
    )
    return "\n".join(lines) + "\n"


def _demo(args: argparse.Namespace) -> int:
    targets = TARGETS if args.target == "all" else (args.target,)
    given = [
        o
        for o, v in (
            ("--policies", args.policies),
            ("--policy-dir", args.policy_dir),
            ("--policy", args.policy),
        )
        if v is not None
    ]
    if len(given) > 1:
        print(
            f"kvd demo: give one of --policies, --policy-dir, --policy, not both ({' and '.join(given)})",
            file=sys.stderr,
        )
        return 2
    if args.max_steps is not None and not 1 <= args.max_steps <= 100_000:
        print(
            f"kvd demo: --max-steps must be in [1, 100000], got {args.max_steps}", file=sys.stderr
        )
        return 2
    from kvd.cli.options import device_or_exit

    device = device_or_exit(args, "demo")
    if device is None:
        return 2
    cfg = DemoConfig(
        targets=targets,
        phantom=args.phantom,
        out=args.out,
        policy_dir=args.policy_dir,
        policy=args.policy,
        policies=args.policies or "any",
        max_steps=args.max_steps,
        seed=args.seed,
        tip=args.tip,
        segmenter=args.segmenter,
        width_px=args.width_px,
        height_px=args.height_px,
        video_width_px=args.video_width_px,
        gif=args.gif,
        verbose=not args.quiet,
        device=device,
        seg_weights=args.seg_weights,
        tip_weights=args.tip_weights,
        appearance=args.appearance,
    )
    try:
        res = run_demo(cfg)
    except DemoError as exc:
        print(f"kvd demo: {exc}", file=sys.stderr)
        return 2
    print()
    print(res.files["metrics"].read_text(encoding="utf-8"))
    reached = sum(res.success.values())
    print(
        f"reached {reached}/{len(targets)} targets in {res.seconds['total']:.0f} s "
        f"(setup {res.seconds['setup']:.1f} s, segmentation+planning "
        f"{res.seconds['knowledge']:.1f} s, detection+encoding {res.seconds['perception']:.1f} s, "
        f"policy {res.seconds['policy']:.1f} s, physics {res.seconds['physics']:.1f} s)"
    )
    print(f"wrote under {cfg.out}:")
    for name in ("video", "trajectories", "metrics", "still"):
        if name in res.files:
            print(f"  {name}: {res.files[name]}")
    print(f"  trajectories/: {', '.join(f'{t}.json' for t in targets)}, metrics.json")
    return 0 if reached == len(targets) else 1
