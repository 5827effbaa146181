"""`kvd eval`, `kvd reproduce`, `kvd table`, `kvd plot-trajectories`: the paper's experiments."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

_TARGETS = ("LSA", "LCA", "BCA")
# The baseline's SB3 CnnPolicy costs ~0.4 s per gradient step at 80x80x3 and batch 64 on this
# CPU (measured under load) against ~0.03 s for the MLP on encoder features: one update per
# 4 env steps keeps the same env-step budget and CathSim's input within a few hours at 0.1x.
_BASELINE_BATCH = 64
_BASELINE_TRAIN_FREQ = 4


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd eval``, ``kvd reproduce``, ``kvd table``, ``kvd plot-trajectories``."""
    from kvd.agents.variants import ALL_VARIANT_NAMES, VARIANT_NAMES

    p = subparsers.add_parser(
        "eval",
        help="test a trained policy (deterministic, seeds 0..N-1): Table I metrics",
        description="Run N test episodes of a trained policy on the sim (reset seeds "
        "FIRST_SEED..FIRST_SEED+N-1, deterministic actions) and write metrics.json, metrics.md "
        "and the trajectories (JSON) under --out.",
    )
    p.add_argument(
        "--policy",
        required=True,
        type=Path,
        help="`kvd train` run folder, SB3 .zip, or exported .pt",
    )
    p.add_argument("--target", choices=_TARGETS, default=None, help="default: the policy's")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--tip", choices=("oracle", "detector"), default="oracle")
    p.add_argument("--out", type=Path, default=None, help="default: POLICY_RUN/test")
    p.add_argument(
        "--binned-noise",
        choices=("on", "off"),
        default=None,
        help="sim camera noise binned from the 2448 px sensor or not (default: as trained)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_eval)

    p = subparsers.add_parser(
        "reproduce",
        help="train and test the paper's ablation; Table I, training curves, trajectories",
        description="Train (paper budgets 150k LSA, 300k LCA/BCA times --steps-scale, or "
        "--steps) and test every (target, variant), skipping what is already trained and "
        "tested (a partial training resumes from its checkpoint); write table.md, "
        "TARGET_training_curves.png and TARGET_trajectories.png under --out.",
    )
    p.add_argument("--targets", nargs="+", choices=_TARGETS, default=list(_TARGETS))
    p.add_argument("--variants", nargs="+", choices=ALL_VARIANT_NAMES, default=list(VARIANT_NAMES))
    p.add_argument("--steps-scale", type=float, default=1.0)
    p.add_argument("--steps", type=int, default=None, help="steps of every run (overrides scale)")
    p.add_argument("--episodes", type=int, default=20, help="test episodes per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tip", choices=("oracle", "detector"), default="oracle")
    p.add_argument("--out", type=Path, default=Path("runs/reproduce"))
    p.add_argument("--checkpoint-every", type=int, default=5000)
    p.add_argument("--eval-every", type=int, default=0, help="training-time evaluations")
    p.add_argument("--baseline-batch-size", type=int, default=_BASELINE_BATCH)
    p.add_argument(
        "--baseline-train-freq",
        type=int,
        default=_BASELINE_TRAIN_FREQ,
        help="env steps per gradient step of the baseline (the others: 1)",
    )
    p.add_argument("--baseline-obs-size", type=int, default=None, help="default: 80 (CathSim)")
    p.add_argument("--probe-steps", type=int, default=200, help="speed probe; 0: none")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs trained at once, one process and thread each (2 on a 2-core machine)",
    )
    p.add_argument(
        "--estimate-only", action="store_true", help="print the plan and time estimate, stop"
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_reproduce)

    p = subparsers.add_parser(
        "select-checkpoint",
        help="choose a run's checkpoint on validation episodes (seeds apart from the test)",
        description="Validate the TOP checkpoints of a `kvd train` run (ranked by the periodic "
        "evaluation) on EPISODES episodes from FIRST_SEED on, and choose the highest success "
        "rate (then reward, then the later step). Writes RUN/validation/selection.json; "
        "finished validations are reused.",
    )
    p.add_argument("run_dir", type=Path, help="`kvd train` run folder")
    p.add_argument("--top", type=int, default=5, help="candidates validated")
    p.add_argument("--episodes", type=int, default=100, help="validation episodes each")
    p.add_argument("--first-seed", type=int, default=None, help="default: 20000")
    p.add_argument("--target", choices=_TARGETS, default=None, help="default: the policy's")
    p.add_argument("--tip", choices=("oracle", "detector"), default="oracle")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_select)

    p = subparsers.add_parser(
        "table",
        help="remake Table I (table.md) from a `kvd reproduce` folder, or print a `kvd eval`; "
        "--trials: the MSC-vs-KVD efficiency table and figure of `kvd console` trials",
    )
    p.add_argument("run_dir", type=Path, nargs="?")
    p.add_argument(
        "--trials",
        type=Path,
        nargs="+",
        default=None,
        metavar="DIR",
        help="`kvd console` session folders (or folders of them): write efficiency.md/.png",
    )
    p.add_argument("--out", type=Path, default=None, help="--trials: output folder")
    p.set_defaults(func=_table)

    p = subparsers.add_parser(
        "plot-trajectories",
        help="remake the trajectory figures and training curves from saved runs",
    )
    p.add_argument("run_dir", type=Path, help="`kvd reproduce` folder or `kvd eval` --out")
    p.add_argument("--no-curves", action="store_true", help="only the trajectory figures")
    p.add_argument("--window", type=int, default=50, help="smoothing, episodes")
    p.set_defaults(func=_plot)


def _eval(args: argparse.Namespace) -> int:
    from kvd.evaluation.reproduce import evaluate_policy
    from kvd.evaluation.tables import metrics_table

    out = args.out
    if out is None:
        base = args.policy if args.policy.is_dir() else args.policy.parent
        out = base / "test"
    try:
        s = evaluate_policy(
            args.policy,
            out,
            target=args.target,
            episodes=args.episodes,
            tip=args.tip,
            first_seed=args.first_seed,
            progress=not args.no_progress,
            binned_noise=None if args.binned_noise is None else args.binned_noise == "on",
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd eval: {exc}", file=sys.stderr)
        return 2
    print(metrics_table(s))
    print(f"wrote {out / 'metrics.json'}, {out / 'metrics.md'} and {out / 'trajectories'}/")
    return 0


def _select(args: argparse.Namespace) -> int:
    from kvd.evaluation.selection import (
        VALIDATION_FIRST_SEED,
        format_pct,
        select_checkpoint,
        selection_table,
    )

    first = VALIDATION_FIRST_SEED if args.first_seed is None else args.first_seed
    if first < 20:  # `kvd eval` tests on seeds 0..19 by default
        print(
            f"kvd select-checkpoint: warning: seeds {first}..{first + args.episodes - 1} overlap "
            "the default test seeds 0..19 of `kvd eval`: choosing on them biases the test",
            file=sys.stderr,
        )
    try:
        chosen, scores = select_checkpoint(
            args.run_dir,
            top=args.top,
            episodes=args.episodes,
            first_seed=first,
            target=args.target,
            tip=args.tip,
            progress=not args.no_progress,
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd select-checkpoint: {exc}", file=sys.stderr)
        return 2
    print(selection_table(chosen, scores), end="")
    print(f"chosen: {chosen.path} (validation success {format_pct(chosen.val_sr)}%)")
    print(f"wrote {args.run_dir / 'validation' / 'selection.json'}")
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from kvd.evaluation.reproduce import ReproduceConfig, reproduce

    baseline = {"batch_size": args.baseline_batch_size, "train_freq": args.baseline_train_freq}
    if args.baseline_obs_size is not None:
        baseline["obs_size_px"] = args.baseline_obs_size
    try:
        cfg = ReproduceConfig(
            targets=tuple(args.targets),
            variants=tuple(dict.fromkeys(args.variants)),
            steps_scale=args.steps_scale,
            steps=args.steps,
            episodes=args.episodes,
            seed=args.seed,
            tip=args.tip,
            train_overrides={
                "checkpoint_every": args.checkpoint_every,
                "eval_every": args.eval_every,
            },
            baseline_overrides=baseline,
            probe_steps=args.probe_steps,
            progress=not args.no_progress,
            jobs=args.jobs,
        )
        res = reproduce(cfg, args.out, estimate_only=args.estimate_only)
        if args.estimate_only:
            return 0
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd reproduce: {exc}", file=sys.stderr)
        return 2
    print(
        f"trained {len(res.trained)} runs (skipped {len(res.skipped_training)}), tested "
        f"{len(res.tested)} (skipped {len(res.skipped_testing)}); wrote "
        + ", ".join(str(p) for p in res.files)
    )
    return 0


def _table(args: argparse.Namespace) -> int:
    from kvd.evaluation.reproduce import remake_table
    from kvd.evaluation.tables import metrics_table

    if args.trials is not None:
        from kvd.console.trials import write_comparison

        try:
            files = write_comparison(args.trials, args.out)
        except (FileNotFoundError, ValueError) as exc:
            print(f"kvd table: {exc}", file=sys.stderr)
            return 2
        print(files[0].read_text(encoding="utf-8"), end="")
        print("wrote " + ", ".join(str(f) for f in files))
        return 0
    if args.run_dir is None:
        print("kvd table: give a run folder, or --trials DIR", file=sys.stderr)
        return 2
    single = args.run_dir / "metrics.json"
    try:
        if single.is_file():  # a `kvd eval` folder
            print(metrics_table(json.loads(single.read_text(encoding="utf-8"))))
            return 0
        remake_table(args.run_dir, quiet=False)
    except FileNotFoundError as exc:
        print(f"kvd table: {exc}", file=sys.stderr)
        return 2
    return 0


def _plot(args: argparse.Namespace) -> int:
    from kvd.evaluation.reproduce import load_trajectories, remake_figures

    d: Path = args.run_dir
    if (d / "metrics.json").is_file():  # a `kvd eval` folder: one panel
        import cv2

        from kvd.evaluation.plots import plot_trajectories

        meta = json.loads((d / "metrics.json").read_text(encoding="utf-8")).get("meta", {})
        bg_file = d / "background.png"
        bg = cv2.imread(str(bg_file), cv2.IMREAD_GRAYSCALE) if bg_file.is_file() else None
        name = f"{meta.get('variant', '?')} {meta.get('target', '')}".strip()
        p = plot_trajectories({name: load_trajectories(d)}, bg, d / "trajectories.png")
        print(f"wrote {p}")
        return 0
    files = remake_figures(d, curves=not args.no_curves, window=args.window)
    if not files:
        print(
            f"kvd plot-trajectories: no saved tests under {d}/TARGET/VARIANT/test", file=sys.stderr
        )
        return 2
    return 0
