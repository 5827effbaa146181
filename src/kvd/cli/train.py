"""`kvd train`: SAC training of one ablation variant on the sim, with checkpoints and resume."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from kvd.agents.sac import TrainConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd train`` command."""
    from kvd.agents.variants import ALL_VARIANT_NAMES

    p = subparsers.add_parser(
        "train",
        help="train SAC (variants: baseline, pc, pc+eo, pc+pnr, kvd, kvd+state, state)",
        description="Train SAC on the simulated bench. Writes config.json, monitor CSV, "
        "TensorBoard logs, evaluations and checkpoints (model + replay buffer) under --out.",
    )
    p.add_argument("--target", default="LSA", choices=["LSA", "LCA", "BCA", "random"])
    p.add_argument("--variant", default="kvd", choices=ALL_VARIANT_NAMES)
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="total env steps of the run (default: 150000; with --resume, the saved run's)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last checkpoint; options left at their defaults are taken "
        "from the run's config.json (give --steps to extend the run)",
    )
    p.add_argument("--encoder", default="efficientnet-lite0")
    p.add_argument("--encoder-weights", default=None, help="weights file of the encoder")
    p.add_argument("--obs-size", type=int, default=None, help="observation side, px")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--learning-starts", type=int, default=1000)
    p.add_argument("--train-freq", type=int, default=1)
    p.add_argument("--gradient-steps", type=int, default=1)
    p.add_argument("--checkpoint-every", type=int, default=5000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--n-envs", type=int, default=1, help="> 1: SubprocVecEnv")
    p.add_argument("--tip-source", default="oracle", choices=["oracle", "detector"])
    p.add_argument("--tip-noise-px", type=float, default=0.0, help="oracle noise, full-res px")
    p.add_argument(
        "--phantom-seeds",
        type=int,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="draw a random phantom per episode from seeds [LOW, HIGH)",
    )
    p.add_argument(
        "--binned-noise",
        action="store_true",
        help="sim camera noise per pixel of the 2448 px sensor, so the smaller training render "
        "is a binned frame (what the image variants see on full-resolution frames)",
    )
    p.add_argument(
        "--normalize-features",
        action="store_true",
        help="standardize the policy inputs (BatchNorm, pre-trained-CNN variants) instead of "
        "projecting them",
    )
    p.add_argument(
        "--project-features",
        type=int,
        default=None,
        metavar="K",
        help="feed the policy the first K principal components of the encoder features, "
        "fitted when learning starts (pre-trained-CNN variants; default 128; 0: off)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_train, train_parser=p)

    x = subparsers.add_parser(
        "export-policy",
        help="write a trained policy's actor as a small .pt file (what kvd demo ships)",
        description="Export the actor of a `kvd train` run (or SB3 .zip with its config.json) "
        "with the run's config as one .pt file (float16), for `kvd run/eval/demo --policy`.",
    )
    x.add_argument("policy", type=Path, help="`kvd train` run folder or SB3 .zip")
    x.add_argument("--out", type=Path, required=True, help="output .pt file")
    x.add_argument(
        "--metrics", type=Path, default=None, help="a `kvd eval` metrics.json to store with it"
    )
    x.add_argument("--float32", action="store_true", help="keep float32 weights")
    x.add_argument(
        "--best",
        action="store_true",
        help="run folder: the checkpoint with the highest evaluation success rate "
        "(eval/evaluations.npz), not the final model",
    )
    x.add_argument(
        "--validated",
        action="store_true",
        help="run folder: the checkpoint `kvd select-checkpoint` chose (validation/selection.json)",
    )
    x.set_defaults(func=_export)


def _config(args: argparse.Namespace) -> TrainConfig:
    from kvd.agents.sac import TrainConfig

    env: dict = {"tip_source": args.tip_source, "tip_noise_px": args.tip_noise_px}
    if args.phantom_seeds is not None:
        env["phantom_seeds"] = tuple(args.phantom_seeds)
    if args.binned_noise:
        env["binned_noise"] = True
    return TrainConfig(
        target=args.target,
        variant=args.variant,
        total_steps=TrainConfig.total_steps if args.steps is None else args.steps,
        seed=args.seed,
        encoder=args.encoder,
        encoder_weights=args.encoder_weights,
        obs_size_px=args.obs_size,
        batch_size=args.batch_size,
        buffer_size=args.buffer_size,
        learning_starts=args.learning_starts,
        train_freq=args.train_freq,
        gradient_steps=args.gradient_steps,
        checkpoint_every=args.checkpoint_every,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        n_envs=args.n_envs,
        normalize_features=args.normalize_features,
        feature_projection=(
            (0 if args.normalize_features else TrainConfig.feature_projection)
            if args.project_features is None
            else args.project_features
        ),
        env=env,
        progress=not args.no_progress,
    )


def resume_config(args: argparse.Namespace) -> TrainConfig:
    """The config of ``kvd train --resume``: the run's saved config.json, with the options
    the user changed from their defaults on top (``train`` then refuses any that differ from
    the saved run, except ``--steps``). So ``kvd train --out RUN --resume`` continues a killed
    run as it was started, and ``--steps N`` extends it."""
    import dataclasses

    from kvd.agents.sac import TrainConfig

    given = _config(args)
    cfg_file = Path(args.out) / "config.json"
    if not cfg_file.exists():
        return given  # train() says there is nothing to resume
    saved = TrainConfig.from_json(cfg_file.read_text())
    default = _config(args.train_parser.parse_args(["--out", str(args.out)]))
    merged = {}
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("env", "progress"):
            continue
        value = getattr(given, f.name)
        if f.name == "total_steps" and args.steps is not None:
            merged[f.name] = value
            continue
        merged[f.name] = getattr(saved, f.name) if value == getattr(default, f.name) else value
    env = dict(saved.env)
    for k, v in given.env.items():
        if default.env.get(k) != v:
            env[k] = v
    return dataclasses.replace(saved, **merged, env=env, progress=given.progress)


def _train(args: argparse.Namespace) -> int:
    from kvd.agents.sac import train

    config = resume_config(args) if args.resume else _config(args)
    res = train(config, args.out, resume=args.resume)
    start = "" if res.resumed_from is None else f" (resumed from step {res.resumed_from})"
    print(
        f"trained {res.num_timesteps} steps{start}; wrote {res.out_dir} (final: {res.final_model})"
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from kvd.agents.export import export_policy
    from kvd.evaluation.rollout import load_policy

    if args.out.suffix != ".pt":
        print(f"kvd export-policy: --out must end in .pt, got {args.out}", file=sys.stderr)
        return 2
    source = args.policy
    evaluation: dict = {}
    if args.best and args.validated:
        print("kvd export-policy: give --best or --validated, not both", file=sys.stderr)
        return 2
    if args.validated:
        record = args.policy / "validation" / "selection.json"
        if not args.policy.is_dir():
            print(
                f"kvd export-policy: --validated needs a `kvd train` run folder, got {args.policy}",
                file=sys.stderr,
            )
            return 2
        if not record.is_file():
            print(
                f"kvd export-policy: --validated needs {record}: run "
                f"`kvd select-checkpoint {args.policy}` first",
                file=sys.stderr,
            )
            return 2
        sel = json.loads(record.read_text(encoding="utf-8"))
        steps = int(sel["chosen"]["steps"])
        source = args.policy / "checkpoints" / f"sac_{steps}_steps.zip"
        if not source.is_file() or source.stat().st_mtime > record.stat().st_mtime:
            print(
                f"kvd export-policy: {source} is missing or newer than {record}: run "
                f"`kvd select-checkpoint {args.policy}` again",
                file=sys.stderr,
            )
            return 2
        evaluation["selection"] = {
            "steps": steps,
            "validation_success_rate": sel["chosen"]["val_sr"],
            "validation_seeds": sel["seeds"],
            "validation_target": sel.get("target"),
            "rule": sel["rule"],
        }
        print(
            f"validated checkpoint: {source} (validation success {100 * sel['chosen']['val_sr']:.0f}%)"
        )
    if args.best:
        from kvd.agents.sac import best_checkpoint

        best = best_checkpoint(args.policy) if args.policy.is_dir() else None
        if best is None:
            print(
                f"kvd export-policy: --best needs a run folder with eval/evaluations.npz and "
                f"checkpoints at the evaluated steps: {args.policy}",
                file=sys.stderr,
            )
            return 2
        steps, source, sr, reward = best
        evaluation["selection"] = {"steps": steps, "eval_success_rate": sr, "eval_reward": reward}
        print(f"best checkpoint: {source} (eval success {100 * sr:.0f}%, reward {reward:.1f})")
    try:
        loaded = load_policy(source)
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd export-policy: {exc}", file=sys.stderr)
        return 2
    if args.metrics is not None:
        data = json.loads(args.metrics.read_text(encoding="utf-8"))
        evaluation.update(metrics=data.get("metrics", {}), meta=data.get("meta", {}))
    try:
        out = export_policy(
            loaded.model,
            loaded.config.to_json(),
            args.out,
            source=str(loaded.model_path),
            evaluation=evaluation,
            half=not args.float32,
        )
    except ValueError as exc:
        print(f"kvd export-policy: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) from {loaded.model_path}")
    return 0
