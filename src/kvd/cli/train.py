"""`kvd train`: SAC training of one ablation variant on the sim, with checkpoints and resume."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from kvd.agents.sac import TrainConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd train`` command."""
    from kvd.agents.variants import ALL_VARIANT_NAMES
    from kvd.cli.options import add_device_option

    p = subparsers.add_parser(
        "train",
        help="train SAC (variants: baseline, pc, pc+eo, pc+pnr, kvd, kvd+state, state)",
        description="Train SAC on the simulated bench. Writes config.json, monitor CSV, "
        "TensorBoard logs, evaluations and checkpoints (model + replay buffer) under --out.",
    )
    p.add_argument(
        "--target",
        choices=["LSA", "LCA", "BCA", "any", "random"],
        help="default: LSA; any: drawn per episode, one policy for all three (random: the same)",
    )
    p.add_argument("--variant", choices=ALL_VARIANT_NAMES, help="default: kvd")
    p.add_argument("--steps", type=int, help="total env steps of the run (default: 150000)")
    p.add_argument("--seed", type=int, help="default: 0")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last checkpoint with the run's config.json; --steps N extends "
        "the run, any other option that differs from the saved run is refused",
    )
    p.add_argument("--encoder", help="default: efficientnet-lite0")
    p.add_argument("--encoder-weights", help="weights file of the encoder")
    p.add_argument("--obs-size", type=int, help="observation side, px")
    for name in (
        "batch-size",
        "buffer-size",
        "learning-starts",
        "train-freq",
        "gradient-steps",
        "checkpoint-every",
        "eval-every",
        "eval-episodes",
    ):
        p.add_argument(f"--{name}", type=int, help=f"default: {DEFAULTS[name.replace('-', '_')]}")
    p.add_argument("--n-envs", type=int, help="> 1: SubprocVecEnv (default: 1)")
    p.add_argument("--tip-source", choices=["oracle", "detector"], help="default: oracle")
    p.add_argument("--tip-noise-px", type=float, help="oracle noise, full-res px (default: 0)")
    p.add_argument(
        "--phantom-seeds",
        type=int,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="draw a random phantom per episode from seeds [LOW, HIGH), built in memory "
        "(--phantoms random:LOW-HIGH keeps them in a pool on disk)",
    )
    p.add_argument(
        "--phantoms",
        metavar="SPEC",
        help="training anatomies, one drawn per episode: random:LOW-HIGH (Phantom.random seeds "
        "LOW..HIGH-1, built into the phantom pool --pool first, or read from it), pool:DIR "
        "(every phantom of a `kvd phantoms build` pool) or a named phantom (default: arch-I). "
        "Seeds 10000-99999 are reserved for independent checks and refused",
    )
    p.add_argument(
        "--pool",
        metavar="DIR",
        help="phantom pool of --phantoms random:LOW-HIGH (default: $KVD_PHANTOM_POOL or "
        "~/.cache/kvd/phantoms)",
    )
    p.add_argument(
        "--phantom-repeat",
        type=int,
        metavar="N",
        help="episodes in a row on one drawn phantom (default: 1; bringing in a new phantom "
        "costs ~0.3-0.5 s at reset here, a loaded one ~0.03 s)",
    )
    p.add_argument(
        "--randomize",
        nargs="*",
        choices=("wire", "start", "camera", "tip", "all"),
        metavar="GROUP",
        help="domain randomization drawn per episode: wire (tip angle 30-60 deg, tip length, "
        "stiffness, friction), start (sheath pose, insertion), camera (look, pose jitter), "
        "tip (detector noise, dropped detections), or all (the default without GROUP); "
        "docs/generalization.md gives the ranges",
    )
    p.add_argument(
        "--state-heading",
        action="store_true",
        default=None,
        help="add where the tip points (measured on the frame around the tip) to the "
        "knowledge state vector (variants with the state; what a policy for many anatomies "
        "needs to know which way its tip faces)",
    )
    p.add_argument(
        "--state-slack",
        action="store_true",
        default=None,
        help="with --remaining geodesic: add the slack (wire fed in that did not bring the tip "
        "closer through the lumen, mm / 100) to the knowledge state vector",
    )
    p.add_argument(
        "--state-near-target",
        action="store_true",
        default=None,
        help="add the tip -> target offset at a finer scale (mm / 10, clipped to +-2) to the "
        "knowledge state vector: the last millimetres decide an episode",
    )
    p.add_argument(
        "--state-path-ahead",
        action="store_true",
        default=None,
        help="add the tip -> BDA-star path 20 and 40 mm ahead (mm / 40) to the knowledge state "
        "vector: the turn ahead, which the explicit observation draws",
    )
    p.add_argument(
        "--success-region",
        choices=("point", "section"),
        help="what the tip must come within delta of: point (paper, default: the target point "
        "on the branch's centre line) or section (the target's cross-section of the lumen, so "
        "a tip riding the wall of a branch wider than delta counts; docs/generalization.md)",
    )
    p.add_argument(
        "--remaining",
        choices=("path", "geodesic"),
        help="what the path-navigation reward and the state count as the way left: path "
        "(paper, default: along the path planned at reset, from its point nearest the tip) or "
        "geodesic (through the vessel lumen to the target, so a wrong branch costs the way "
        "back out)",
    )
    p.add_argument(
        "--slack-margin",
        type=float,
        metavar="MM",
        help="with --remaining geodesic: count the wire fed in beyond MM that did not bring the "
        "tip closer (pushing into a stall) as way left too (default: off)",
    )
    p.add_argument(
        "--demos",
        type=int,
        metavar="N",
        help="put N episodes of the ground-truth scripted controller, run through the "
        "training env, into the replay buffer before learning starts (saved as OUT/demos.npz; "
        "default: 0, the paper's SAC)",
    )
    p.add_argument(
        "--init-from",
        metavar="CHECKPOINT",
        help="start from the weights of another run's SB3 .zip (RUN/checkpoints/sac_N_steps.zip, "
        "final_model.zip or eval/best_model.zip; the same variant and state options): fine-tune "
        "it under this run's settings, e.g. another --success-region or reward. The replay "
        "buffer starts empty; kvd eval also refuses the phantoms that run trained on",
    )
    p.add_argument(
        "--target-weights",
        type=float,
        nargs=3,
        metavar=("LSA", "LCA", "BCA"),
        help="with --target any: how often each target is drawn (default: equally)",
    )
    p.add_argument(
        "--binned-noise",
        action="store_true",
        default=None,
        help="sim camera noise per pixel of the 2448 px sensor, so the smaller training render "
        "is a binned frame (what the image variants see on full-resolution frames)",
    )
    p.add_argument(
        "--normalize-features",
        action="store_true",
        default=None,
        help="standardize the policy inputs (BatchNorm, pre-trained-CNN variants) instead of "
        "projecting them",
    )
    p.add_argument(
        "--timeout-terminal",
        action="store_true",
        default=None,
        help="treat the step limit as the end of the episode in SAC's targets (no bootstrapping "
        "past it; SB3's default bootstraps, which pays a policy that expects to miss for leaving "
        "the movement range: docs/generalization.md)",
    )
    p.add_argument(
        "--project-features",
        type=int,
        metavar="K",
        help="feed the policy the first K principal components of the encoder features, "
        "fitted when learning starts (pre-trained-CNN variants; default 128; 0: off)",
    )
    p.add_argument("--no-progress", action="store_true")
    add_device_option(p)  # not part of the run's config: a run may resume on another device
    p.set_defaults(func=_train)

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
        "--card",
        type=Path,
        default=None,
        help="write the model card (training command, phantoms, randomization) here; "
        "default: OUT with .md, unless that file exists",
    )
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


# The `kvd train` options that make the TrainConfig, with their defaults. The parser's own
# defaults are None, so that `--resume` can tell an option the user gave from one left out.
# They repeat TrainConfig's field defaults (a test checks they agree) because importing
# kvd.agents.sac, which imports torch, would make `kvd --help` slow.
DEFAULTS: dict[str, Any] = {
    "target": "LSA",
    "variant": "kvd",
    "steps": 150_000,
    "seed": 0,
    "encoder": "efficientnet-lite0",
    "encoder_weights": None,
    "obs_size": None,
    "batch_size": 64,
    "buffer_size": 100_000,
    "learning_starts": 1000,
    "train_freq": 1,
    "gradient_steps": 1,
    "checkpoint_every": 5000,
    "eval_every": 10_000,
    "eval_episodes": 5,
    "n_envs": 1,
    "demos": 0,
    "init_from": None,
    "tip_source": "oracle",
    "tip_noise_px": 0.0,
    "phantom_seeds": None,
    "phantoms": None,
    "pool": None,
    "phantom_repeat": None,
    "randomize": None,
    "binned_noise": False,
    "state_heading": False,
    "state_slack": False,
    "state_near_target": False,
    "state_path_ahead": False,
    "target_weights": None,
    "remaining": "path",
    "success_region": "point",
    "slack_margin": None,
    "normalize_features": False,
    "timeout_terminal": False,
    "project_features": None,
}
# Option -> the TrainConfig field it sets; the ones not here go into TrainConfig.env.
_FIELD = {
    "steps": "total_steps",
    "obs_size": "obs_size_px",
    "project_features": "feature_projection",
    "demos": "demo_episodes",
}
_ENV_OPTIONS = (
    "tip_source",
    "tip_noise_px",
    "phantom_seeds",
    "binned_noise",
    "state_heading",
    "state_slack",
    "state_near_target",
    "state_path_ahead",
    "target_weights",
    "remaining",
    "success_region",
    "slack_margin",
    "phantoms",
    "pool",
    "phantom_repeat",
    "randomize",
)
# The env keys each of the newer env options sets (absent: the NavEnvConfig default).
_ENV_KEYS = {
    "phantoms": ("phantom", "phantom_seeds", "phantom_pool"),
    "pool": ("phantom_pool",),
    "phantom_repeat": ("phantom_repeat",),
    "randomize": ("randomization",),
    "remaining": ("remaining",),
    "success_region": ("success_region",),
    "slack_margin": ("slack_margin_mm",),
    "state_slack": ("state_slack",),
    "state_near_target": ("state_near_target",),
    "state_path_ahead": ("state_path_ahead",),
}


def _given(args: argparse.Namespace) -> dict[str, Any]:
    """The TrainConfig options given on the command line (not left at their defaults)."""
    return {k: getattr(args, k) for k in DEFAULTS if getattr(args, k, None) is not None}


def _config(args: argparse.Namespace) -> TrainConfig:
    from kvd.agents.sac import TrainConfig

    a = {**DEFAULTS, **_given(args)}
    env: dict = {"tip_source": a["tip_source"], "tip_noise_px": a["tip_noise_px"]}
    if a["phantom_seeds"] is not None:
        env["phantom_seeds"] = tuple(a["phantom_seeds"])
    if a["binned_noise"]:
        env["binned_noise"] = True
    if a["state_heading"]:
        env["state_heading"] = True
    if a["remaining"] != "path":
        env["remaining"] = a["remaining"]
    if a["success_region"] != "point":
        env["success_region"] = a["success_region"]
    if a["state_slack"]:
        if a["remaining"] != "geodesic":
            raise ValueError("--state-slack belongs to --remaining geodesic")
        env["state_slack"] = True
    if a["state_near_target"]:
        env["state_near_target"] = True
    if a["state_path_ahead"]:
        env["state_path_ahead"] = True
    if a["slack_margin"] is not None:
        if a["remaining"] != "geodesic":
            raise ValueError("--slack-margin belongs to --remaining geodesic")
        env["slack_margin_mm"] = float(a["slack_margin"])
    if a["target_weights"] is not None:
        if a["target"] not in ("any", "random"):
            raise ValueError("--target-weights belongs to --target any")
        env["target_weights"] = tuple(a["target_weights"])
    env.update(_phantom_env(a["phantoms"], a["pool"], a["phantom_seeds"]))
    if a["phantom_repeat"] not in (None, 1):
        env["phantom_repeat"] = a["phantom_repeat"]
    if a["randomize"] is not None:
        from kvd.envs.randomization import RandomizationConfig

        env["randomization"] = RandomizationConfig.groups(a["randomize"] or ["all"]).to_dict()
    if a["project_features"] is None:
        a["project_features"] = 0 if a["normalize_features"] else TrainConfig.feature_projection
    fields = {_FIELD.get(k, k): v for k, v in a.items() if k not in _ENV_OPTIONS}
    return TrainConfig(**fields, env=env, progress=not args.no_progress)


def _phantom_env(spec: str | None, pool: str | None, seeds: Any) -> dict[str, Any]:
    """The env fields of ``--phantoms SPEC [--pool DIR]`` (empty without ``--phantoms``)."""
    if spec is None:
        if pool is not None:
            raise ValueError("--pool belongs to --phantoms random:LOW-HIGH")
        return {}
    if seeds is not None:
        raise ValueError("give --phantoms or --phantom-seeds, not both")
    from kvd.phantom.pool import default_pool_dir, parse_phantoms

    chosen = parse_phantoms(spec, pool)
    if chosen.seeds is None:
        if pool is not None:
            raise ValueError("--pool belongs to --phantoms random:LOW-HIGH")
        return {} if chosen.name == "arch-I" else {"phantom": chosen.name}
    folder = chosen.folder or default_pool_dir()
    return {"phantom_seeds": chosen.seeds, "phantom_pool": str(Path(folder).resolve())}


def prepare_phantoms(config: TrainConfig) -> int:
    """Build the phantoms of a run's pool that are missing (2 worker processes, a bar).

    Returns 0, 130 when interrupted, 2 when a phantom failed its checks.
    """
    folder = config.env.get("phantom_pool")
    if not folder:
        return 0
    from kvd.phantom.pool import PhantomPool

    lo, hi = config.env["phantom_seeds"]
    report = PhantomPool(folder).build(range(lo, hi), jobs=2, progress=config.progress)
    if report.interrupted:
        print("kvd train: interrupted while building the phantoms", file=sys.stderr)
        return 130
    if report.failed:
        print(f"kvd train: phantoms failed their checks: {report.failed}", file=sys.stderr)
        return 2
    return 0


def resume_config(args: argparse.Namespace) -> TrainConfig:
    """The config of ``kvd train --resume``: the run's saved config.json, with the options
    given on the command line on top (``train`` then refuses any that differ from the saved
    run, except ``--steps``, which extends it). So ``kvd train --out RUN --resume`` continues
    a killed run as it was started.

    Raises:
        ValueError: The options given cannot be combined with the saved run's.
    """
    import dataclasses

    from kvd.agents.sac import TrainConfig

    cfg_file = Path(args.out) / "config.json"
    if not cfg_file.exists():
        return _config(args)  # train() says there is nothing to resume
    try:
        saved = TrainConfig.from_json(cfg_file.read_text())
    except (ValueError, TypeError, KeyError) as exc:  # not JSON, or not a TrainConfig's
        raise ValueError(f"--resume: cannot read the run's {cfg_file}: {exc!r}") from exc
    init_from = getattr(args, "init_from", None)
    if init_from is not None and str(Path(init_from).resolve()) == saved.init_from:
        # The run's starting weights, given again: a resume does not read them (they may have
        # moved since), it goes on from the run's own checkpoint.
        args = argparse.Namespace(**{**vars(args), "init_from": None})
    full = _config(args)
    given = _given(args)
    if "normalize_features" in given and "project_features" not in given:
        given["project_features"] = None  # the projection follows --normalize-features
    fields = {
        _FIELD.get(k, k): getattr(full, _FIELD.get(k, k)) for k in given if k not in _ENV_OPTIONS
    }
    env = dict(saved.env)
    for option in (k for k in given if k in _ENV_OPTIONS):
        for key in _ENV_KEYS.get(option, (option,)):
            if key in full.env:
                env[key] = full.env[key]
            elif option in _ENV_KEYS:
                env.pop(key, None)  # back to the NavEnvConfig default
            else:
                env[key] = False
    if "init_from" in fields:  # other starting weights: their lineage, so train() refuses
        fields["init_phantom_seeds"] = None
    try:
        return dataclasses.replace(saved, **fields, env=env, progress=full.progress)
    except ValueError as exc:
        raise ValueError(
            f"--resume: the options given do not fit the run in {args.out} ({saved}): {exc}"
        ) from exc


def _train(args: argparse.Namespace) -> int:
    from kvd.agents.encoders import ENCODERS, resolve_weights
    from kvd.agents.sac import VARIANTS, InitError, ResumeError, train

    # The user's mistakes end in one line; anything raised once training runs keeps its
    # traceback. So the weights file and the device are checked here, before train() starts.
    from kvd.cli.options import device_or_exit

    device = device_or_exit(args, "train")
    if device is None:
        return 2
    try:
        config = resume_config(args) if args.resume else _config(args)
        if VARIANTS[config.variant].pretrained_cnn:
            resolve_weights(ENCODERS[config.encoder], config.encoder_weights)
    except (ValueError, FileNotFoundError) as exc:
        print(f"kvd train: {exc}", file=sys.stderr)
        return 2
    from kvd.envs.randomization import RandomizationConfig

    for line in RandomizationConfig.from_any(config.env.get("randomization")).describe():
        print(f"randomized per episode: {line}")
    status = prepare_phantoms(config)
    if status:
        return status
    _report_warnings()
    try:
        res = train(config, args.out, resume=args.resume, device=device)
    except (ResumeError, InitError) as exc:  # nothing to resume, options that differ from
        # the run's, or --init-from weights that do not fit
        print(f"kvd train: {exc}", file=sys.stderr)
        return 2
    start = "" if res.resumed_from is None else f" (resumed from step {res.resumed_from})"
    print(
        f"trained {res.num_timesteps} steps{start}; wrote {res.out_dir} (final: {res.final_model})"
    )
    return 0


def _report_warnings() -> None:
    """Show the training's warnings (a damaged checkpoint a resume skipped, a file a kill
    cut short) on stderr as they happen, as ``kvd train: ...`` lines."""
    import logging

    class StderrLines(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            print(f"kvd train: {record.getMessage()}", file=sys.stderr)  # sys.stderr of now

    log = logging.getLogger("kvd.agents")
    if not any(type(h).__name__ == "StderrLines" for h in log.handlers):
        log.addHandler(StderrLines(logging.WARNING))
    log.setLevel(logging.WARNING)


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
        from kvd.evaluation.selection import format_pct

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
            f"validated checkpoint: {source} "
            f"(validation success {format_pct(sel['chosen']['val_sr'])}%)"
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
    card = args.card or out.with_suffix(".md")
    if args.card is None and card.exists():
        print(f"kept the existing model card {card} (--card PATH writes a new one)")
    else:
        from kvd.agents.export import model_card

        text = model_card(
            loaded.config,
            out,
            num_timesteps=int(loaded.model.num_timesteps),
            source=str(loaded.model_path),
            evaluation=evaluation,
        )
        card.write_text(text, encoding="utf-8")
        print(f"wrote the model card {card}")
    return 0
