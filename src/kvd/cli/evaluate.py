"""`kvd eval`, `kvd reproduce`, `kvd table`, `kvd plot-trajectories`: the paper's experiments."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kvd.agents.run_folder import RunFolder
from kvd.config import PAPER_VARIANTS, VARIANT_NAMES
from kvd.constants import ANY_TARGET
from kvd.constants import TARGETS as _TARGETS
from kvd.seeds import RESERVED_PHANTOM_SEEDS, VALIDATION_EPISODE_SEED, reserved

# The baseline's SB3 CnnPolicy on raw 80x80x3 frames costs an order of magnitude more per
# gradient step than the MLP on encoder features: one update per 4 env steps keeps the same
# env-step budget and CathSim's input affordable.
_BASELINE_BATCH = 64
_BASELINE_TRAIN_FREQ = 4


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the top-level ``kvd eval``, ``kvd reproduce``, ``kvd table``, ``kvd plot-trajectories``."""
    from kvd.cli.options import add_device_option

    p = subparsers.add_parser(
        "eval",
        help="test a trained policy (deterministic, seeds 0..N-1): Table I metrics; "
        "--phantoms random:LOW-HIGH: on unseen anatomies",
        description="Run N test episodes of a trained policy on the sim (reset seeds "
        "FIRST_SEED..FIRST_SEED+N-1, deterministic actions) and write metrics.json, metrics.md "
        "and the trajectories (JSON) under --out. With --phantoms random:LOW-HIGH: one "
        "episode per phantom Phantom.random(LOW..HIGH-1) and target (refused if the policy "
        "trained on any of them); SR per target with a 95%% Wilson interval, SR per arch type, "
        "movement over the BDA-star path length, retraction, and a picture of every failed "
        "episode under --out/failures/.",
    )
    p.add_argument(
        "--policy",
        required=True,
        type=Path,
        help="`kvd train` run folder, SB3 .zip, or exported .pt",
    )
    p.add_argument("--target", choices=_TARGETS, default=None, help="default: the policy's")
    p.add_argument(
        "--targets",
        nargs="+",
        choices=_TARGETS,
        default=None,
        help="several targets (an any-target policy, or a folder of nav_T.pt files with "
        "--phantoms); default: the policy's target, all three for an any-target policy",
    )
    p.add_argument("--episodes", type=int, default=None, help="default: 20 (without --phantoms)")
    p.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="reset seed of the first episode (with --phantoms: of every episode)",
    )
    p.add_argument("--tip", choices=("oracle", "detector"), default="oracle")
    p.add_argument(
        "--segmenter",
        choices=("oracle", "frunet"),
        default="oracle",
        help="vessel map: the sim's lumen mask (default) or the shipped FR-UNet",
    )
    p.add_argument(
        "--phantoms",
        metavar="random:LOW-HIGH",
        default=None,
        help="test on the unseen anatomies Phantom.random(LOW..HIGH-1) (or pool:DIR), one "
        "episode per phantom and target",
    )
    p.add_argument(
        "--pool", default=None, help="with --phantoms random:...: load them from this pool"
    )
    p.add_argument(
        "--success-region",
        choices=("point", "section"),
        default=None,
        help="what ends an episode: the tip within delta of the target point or of its "
        "cross-section of the lumen (default: the policy's own; with --phantoms: section, "
        "the count away from the training phantom; both are reported, exactly with point)",
    )
    p.add_argument(
        "--arch-types",
        nargs="+",
        choices=("I", "II", "III", "bovine"),
        default=None,
        help="with --phantoms: only the phantoms of these arch types",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="default: POLICY_RUN/test (POLICY_RUN/test_T per target; with --phantoms: "
        "POLICY_RUN/generalization)",
    )
    p.add_argument(
        "--binned-noise",
        choices=("on", "off"),
        default=None,
        help="sim camera noise binned from the 2448 px sensor or not (default: as trained)",
    )
    p.add_argument("--no-progress", action="store_true")
    add_device_option(p)
    p.set_defaults(func=_eval)

    p = subparsers.add_parser(
        "reproduce",
        help="train and test the paper's ablation; Table I, training curves, trajectories",
        description="Train (paper budgets 150k LSA, 300k LCA/BCA times --steps-scale, or "
        "--steps) and test every (target, variant), skipping what is already trained and "
        "tested (a partial training resumes from its checkpoint); write table.md, "
        "TARGET_training_curves.png and TARGET_trajectories.png under --out. With --seeds, "
        "one run per seed and Table I over seeds; with --backend ray, each run is a Ray task "
        "(docs/cluster.md).",
    )
    p.add_argument("--targets", nargs="+", choices=_TARGETS, default=list(_TARGETS))
    p.add_argument("--variants", nargs="+", choices=VARIANT_NAMES, default=list(PAPER_VARIANTS))
    p.add_argument("--steps-scale", type=float, default=1.0)
    p.add_argument("--steps", type=int, default=None, help="steps of every run (overrides scale)")
    p.add_argument("--episodes", type=int, default=20, help="test episodes per run")
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, default=None, help="one training seed (default 0)")
    seeds.add_argument(
        "--seeds", type=int, nargs="+", default=None, help="training seeds: one run per seed"
    )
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
        help="local backend: runs trained at once, one process and thread each (2 on a 2-core "
        "machine)",
    )
    p.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: this machine (--jobs); ray: one Ray task per run (pip install -e '.[ray]')",
    )
    p.add_argument(
        "--address",
        default=None,
        help="ray: the cluster to join (auto: the one `ray start` began here, or HOST:PORT); "
        "default: $RAY_ADDRESS, else a new Ray instance on this machine",
    )
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="ray: CPUs a run reserves")
    p.add_argument(
        "--gpus-per-run",
        type=float,
        default=0.0,
        help="ray: GPUs a run reserves (0.5: two runs per GPU); > 0 makes --device default auto",
    )
    p.add_argument(
        "--max-retries",
        type=int,
        default=3,
        help="ray: restarts of a run whose worker or node died (it resumes from its checkpoint)",
    )
    p.add_argument(
        "--status-every",
        type=float,
        default=60.0,
        metavar="S",
        help="seconds between status lines (running / done / failed, remaining time)",
    )
    add_device_option(p, default=None)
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
    p.add_argument(
        "--first-seed", type=int, default=None, help=f"default: {VALIDATION_EPISODE_SEED}"
    )
    p.add_argument("--target", choices=_TARGETS, default=None, help="default: the policy's")
    p.add_argument("--tip", choices=("oracle", "detector"), default="oracle")
    p.add_argument(
        "--phantoms",
        default=None,
        metavar="random:LOW-HIGH",
        help="validate on these unseen anatomies instead (one episode per phantom and target; "
        "all three targets for a --target any run); keep them apart from your test seeds",
    )
    p.add_argument("--pool", type=Path, default=None, help="load --phantoms from this pool")
    p.add_argument(
        "--arch-types",
        nargs="+",
        default=None,
        help="with --phantoms: only these (I II III bovine)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_select)

    p = subparsers.add_parser(
        "table",
        help="remake Table I (table.md) from a `kvd reproduce` folder, or print a `kvd eval`; "
        "--trials: the MSC-vs-KVD efficiency table and figure of `kvd console` trials",
        description="Remake table.md and results.json of a `kvd reproduce` folder: Table I "
        "(over seeds, with mean ± std and a 95% interval, when the folder holds several), the "
        "paper's ordering claims checked per seed and overall, and where each run ran. "
        "With --trials: the efficiency comparison of `kvd console` trials.",
    )
    p.add_argument("run_dir", type=Path, nargs="?")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="only these seeds")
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
    from kvd.cli.options import device_or_exit
    from kvd.evaluation.policy_eval import evaluate_policy
    from kvd.evaluation.tables import metrics_table

    if args.target is not None and args.targets is not None:
        print("kvd eval: give --target or --targets, not both", file=sys.stderr)
        return 2
    device = device_or_exit(args, "eval")
    if device is None:
        return 2
    base = args.policy if args.policy.is_dir() else args.policy.parent
    try:
        if args.phantoms is not None:
            return _eval_phantoms(args, base)
        if args.pool is not None or args.arch_types is not None:
            raise ValueError("--pool and --arch-types belong to --phantoms")
        targets = args.targets or ([args.target] if args.target else None)
        if targets is None and args.policy.exists():
            from kvd.evaluation.generalization import trained_target

            try:
                any_target = trained_target(args.policy) == ANY_TARGET
            except (FileNotFoundError, ValueError):
                any_target = False  # not a policy: evaluate_policy says what is wrong
            targets = list(_TARGETS) if any_target else [None]
        targets = targets or [None]
        for target in targets:
            out = args.out or base / "test"
            if len(targets) > 1:
                out = (args.out or base) / f"test_{target}"
            s = evaluate_policy(
                args.policy,
                out,
                target=target,
                episodes=20 if args.episodes is None else args.episodes,
                tip=args.tip,
                segmenter=args.segmenter,
                first_seed=args.first_seed,
                progress=not args.no_progress,
                binned_noise=None if args.binned_noise is None else args.binned_noise == "on",
                device=device,
                success_region=args.success_region,
            )
            if len(targets) > 1:
                print(f"## {target}")
            print(metrics_table(s))
            print(f"wrote {out / 'metrics.json'}, {out / 'metrics.md'} and {out / 'trajectories'}/")
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd eval: {exc}", file=sys.stderr)
        return 2
    return 0


def _eval_phantoms(args: argparse.Namespace, base: Path) -> int:
    """``kvd eval --phantoms``: the leak-proof evaluation on unseen random phantoms."""
    from kvd.evaluation.generalization import (
        evaluate_on_phantoms,
        policy_paths,
        trained_target,
    )

    if args.episodes is not None:
        raise ValueError("--phantoms runs one episode per phantom and target; drop --episodes")
    seeds, folder = phantom_seeds_of(args, "run kvd eval without --phantoms")
    targets = args.targets or ([args.target] if args.target else None)
    if targets is None:
        single = args.policy.is_file() or RunFolder(args.policy).has_config()
        trained = trained_target(args.policy) if single else ANY_TARGET
        targets = list(_TARGETS) if trained == ANY_TARGET else [trained]
    paths = policy_paths(args.policy, targets)
    if reserved(seeds):
        r0, r1 = RESERVED_PHANTOM_SEEDS
        print(f"note: seeds {r0}-{r1 - 1} are for independent checks only", file=sys.stderr)
    out = args.out or base / "generalization"
    report = evaluate_on_phantoms(
        paths,
        seeds,
        out,
        tip=args.tip,
        segmenter=args.segmenter,
        episode_seed=args.first_seed,
        pool_dir=folder,
        success_region=args.success_region or "section",
        progress=not args.no_progress,
        log=lambda line: print(line, file=sys.stderr),
    )
    print(report.markdown())
    print(
        f"wrote {out / 'report.md'}, {out / 'report.json'}, {out / 'trajectories'}/ and {out / 'failures'}/"
    )
    return 0


def _select(args: argparse.Namespace) -> int:
    from kvd.evaluation.selection import (
        VALIDATION_FIRST_SEED,
        format_pct,
        select_checkpoint,
        selection_table,
    )

    first = VALIDATION_FIRST_SEED if args.first_seed is None else args.first_seed
    phantom_seeds, pool_dir = None, None
    if args.phantoms is not None:
        try:
            phantom_seeds, pool_dir = _validation_phantoms(args)
        except ValueError as exc:
            print(f"kvd select-checkpoint: {exc}", file=sys.stderr)
            return 2
    elif args.pool is not None or args.arch_types is not None:
        print(
            "kvd select-checkpoint: --pool and --arch-types belong to --phantoms", file=sys.stderr
        )
        return 2
    if first < 20 and phantom_seeds is None:  # `kvd eval` tests on seeds 0..19 by default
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
            phantom_seeds=phantom_seeds,
            pool_dir=pool_dir,
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"kvd select-checkpoint: {exc}", file=sys.stderr)
        return 2
    print(selection_table(chosen, scores), end="")
    print(f"chosen: {chosen.path} (validation success {format_pct(chosen.val_sr)}%)")
    print(f"wrote {args.run_dir / 'validation' / 'selection.json'}")
    return 0


def phantom_seeds_of(args: argparse.Namespace, named_hint: str) -> tuple[list[int], Path | None]:
    """The phantom seeds of ``--phantoms random:LOW-HIGH | pool:DIR [--pool] [--arch-types]``
    and the pool folder they load from (None: built in memory).

    Raises:
        ValueError: A named phantom (``named_hint`` says what to do instead), or no phantom of
            the asked types.
    """
    from kvd.evaluation.generalization import select_seeds
    from kvd.phantom.pool import PhantomPool, parse_phantoms

    chosen = parse_phantoms(args.phantoms, args.pool)
    if chosen.seeds is None:
        raise ValueError(
            f"--phantoms {args.phantoms}: give random:LOW-HIGH or pool:DIR (for a named phantom, "
            f"{named_hint})"
        )
    seeds = chosen.seed_list
    if args.arch_types is not None:
        pool = None if chosen.folder is None else PhantomPool(chosen.folder)
        lo, hi = chosen.seeds
        seeds = select_seeds(lo, hi - lo, args.arch_types, pool=pool, limit=hi - lo)
        if not seeds:
            raise ValueError(f"no phantom of types {args.arch_types} among {chosen.describe()}")
    return seeds, None if chosen.folder is None else Path(chosen.folder)


def _validation_phantoms(args: argparse.Namespace) -> tuple[list[int], Path | None]:
    """The phantom seeds (and pool) of ``select-checkpoint --phantoms``, refusing the reserved
    seeds."""

    seeds, folder = phantom_seeds_of(args, "run kvd select-checkpoint without --phantoms")
    if reserved(seeds):
        r0, r1 = RESERVED_PHANTOM_SEEDS
        raise ValueError(
            f"seeds {r0}-{r1 - 1} are reserved for independent checks: choosing a checkpoint "
            "on them would tune on the check"
        )
    return seeds, folder


def _reproduce(args: argparse.Namespace) -> int:
    from kvd.evaluation.reproduce import BackendError, ReproduceConfig, reproduce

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
            seeds=tuple(args.seeds) if args.seeds else (args.seed or 0,),
            tip=args.tip,
            train_overrides={
                "checkpoint_every": args.checkpoint_every,
                "eval_every": args.eval_every,
            },
            baseline_overrides=baseline,
            probe_steps=args.probe_steps,
            progress=not args.no_progress,
            jobs=args.jobs,
            poll_s=args.status_every,
            device=args.device or ("auto" if args.gpus_per_run > 0 else "cpu"),
            backend=args.backend,
            ray_address=args.address,
            cpus_per_run=args.cpus_per_run,
            gpus_per_run=args.gpus_per_run,
            max_retries=args.max_retries,
        )
        res = reproduce(cfg, args.out, estimate_only=args.estimate_only)
        if args.estimate_only:
            return 0
    except (FileNotFoundError, ValueError, BackendError) as exc:
        from kvd.device import DeviceError

        msg = f"--{exc}" if isinstance(exc, DeviceError) else _as_options(str(exc))
        print(f"kvd reproduce: {msg}", file=sys.stderr)
        return 2
    failed = f", {len(res.failed)} FAILED" if res.failed else ""
    print(
        f"trained {len(res.trained)} runs (skipped {len(res.skipped_training)}), tested "
        f"{len(res.tested)} (skipped {len(res.skipped_testing)}){failed}; wrote "
        + ", ".join(str(p) for p in res.files)
    )
    return 1 if res.failed else 0


# ReproduceConfig fields -> the `kvd reproduce` options that set them (for its error lines).
_OPTIONS = {
    "steps_scale": "--steps-scale",
    "probe_steps": "--probe-steps",
    "poll_s": "--status-every",
    "ray_address": "--address",
    "cpus_per_run": "--cpus-per-run",
    "gpus_per_run": "--gpus-per-run",
    "max_retries": "--max-retries",
    **{f: f"--{f}" for f in ("steps", "episodes", "seeds", "jobs", "device", "backend")},
}


def _as_options(msg: str) -> str:
    """A ``ReproduceConfig`` error in the words of the command line (``--jobs``, not ``jobs``)."""
    import re

    if not msg.startswith("ReproduceConfig"):
        return msg
    msg = msg.removeprefix("ReproduceConfig.").removeprefix("ReproduceConfig: ")
    pattern = r"(?<![-\w])(" + "|".join(_OPTIONS) + r")\b"
    return re.sub(pattern, lambda m: _OPTIONS[m.group(1)], msg)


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
        remake_table(args.run_dir, quiet=False, seeds=args.seeds)
    except FileNotFoundError as exc:
        print(f"kvd table: {exc}", file=sys.stderr)
        return 2
    return 0


def _plot(args: argparse.Namespace) -> int:
    from kvd.evaluation.policy_eval import load_trajectories
    from kvd.evaluation.reproduce import remake_figures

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
