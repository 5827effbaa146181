"""`kvd train`: SAC training of one run on the simulated bench, from a config file with dotted
overrides; `kvd export-policy`: a trained actor as one small file.

An experiment is a config file (``configs/``: the paper's Table I runs, the recipe of every shipped
model, experiments); ``kvd train --config FILE --section.field VALUE`` overrides any setting, and a
few common ones have shortcuts (``--target``, ``--variant``, ``--steps`` ...).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from kvd.atomic import write_text
from kvd.config import (
    VARIANT_NAMES,
    ConfigError,
    RandomizationConfig,
    TrainConfig,
    dumps,
    load,
    parse,
    to_dict,
)
from kvd.config.io import split_overrides
from kvd.config.migrate import LEGACY_ENV_KEYS, LEGACY_STATE_FLAGS, LEGACY_TRAIN_KEYS
from kvd.constants import ANY_TARGET, TARGET_ALIASES, TARGETS

#: Shortcut options and the setting each one sets.
SHORTCUTS = {
    "target": "env.task.target",
    "variant": "env.observation.variant",
    "steps": "run.steps",
    "seed": "run.seed",
    "init_from": "run.init_from",
    "device": "run.device",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``kvd train`` and ``kvd export-policy``."""
    p = subparsers.add_parser(
        "train",
        help="train SAC from a config file (configs/) with dotted overrides",
        description="Train SAC on the simulated bench. The run is a config (kvd.config."
        "TrainConfig: env, sac, run): --config FILE (YAML, configs/), any setting overridden "
        "as --section.field VALUE (e.g. --sac.learning_rate 1e-4 --env.task.success_region "
        "section), common ones by the shortcuts below. Writes the resolved config.yaml, "
        "monitor CSVs, TensorBoard logs, evaluations and checkpoints under --out.",
        epilog="Settings: `kvd train --print-config` prints every one with its value; "
        "docs/training.md explains them.",
    )
    p.add_argument("--config", type=Path, metavar="FILE", help="a TrainConfig YAML (configs/)")
    p.add_argument("--out", type=Path, help="run folder (required unless --print-config)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last checkpoint with its saved config; "
        "--steps N extends it, any other setting that differs is refused",
    )
    p.add_argument(
        "--target",
        choices=[*TARGETS, ANY_TARGET, *TARGET_ALIASES],
        help="env.task.target (any: drawn per episode, one policy for all three)",
    )
    p.add_argument("--variant", choices=VARIANT_NAMES, help="env.observation.variant")
    p.add_argument("--steps", type=int, help="run.steps: env steps of the whole run")
    p.add_argument("--seed", type=int, help="run.seed")
    p.add_argument(
        "--phantoms",
        metavar="SPEC",
        help="env.phantoms: random:LOW-HIGH (Phantom.random seeds LOW..HIGH-1, one drawn per "
        "episode, kept in the pool --pool), pool:DIR (every phantom of a `kvd phantoms build` "
        "pool) or a named phantom (arch-I, arch-II, arch-III, bovine). Seeds 10000-99999 are "
        "reserved for independent checks and refused",
    )
    p.add_argument(
        "--pool",
        metavar="DIR",
        help="env.phantoms.pool of --phantoms random:LOW-HIGH (default: $KVD_PHANTOM_POOL or "
        "~/.cache/kvd/phantoms)",
    )
    p.add_argument(
        "--randomize",
        nargs="*",
        choices=("wire", "start", "camera", "tip", "all"),
        metavar="GROUP",
        help="env.randomization: the standard domain randomization of these groups (wire, "
        "start, camera, tip; none given: all)",
    )
    p.add_argument("--init-from", metavar="ZIP", help="run.init_from: start from these weights")
    p.add_argument("--no-progress", action="store_true", help="run.progress false")
    p.add_argument(
        "--device",
        help="run.device: cpu, cuda, cuda:N or auto (a run may resume on another device)",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the resolved config as YAML and exit (nothing is trained)",
    )
    p.set_defaults(func=_train, accepts_settings=True)

    x = subparsers.add_parser(
        "export-policy",
        help="write a trained policy's actor as a small .pt file (what kvd demo ships)",
        description="Export the actor of a `kvd train` run (or SB3 .zip with its run's config) "
        "with the run's config as one .pt file (float16), for `kvd run/eval/demo --policy`; "
        "writes the config beside it (OUT.yaml) and a model card (OUT.md).",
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
        help="write the model card here; default: OUT with .md, unless that file exists",
    )
    x.add_argument(
        "--config-file",
        default=None,
        help="the recipe the card names (e.g. configs/models/nav_any.yaml); default: OUT.yaml",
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


# ----------------------------------------------------------------------------- the config


def _legacy_flag_paths() -> dict[str, str]:
    """The options of the old flag-per-setting ``kvd train`` and the setting each became."""
    paths = {k: ".".join(v) for k, v in LEGACY_TRAIN_KEYS.items()}
    paths.update({k: "env." + ".".join(v) for k, v in LEGACY_ENV_KEYS.items()})
    paths.update({k: "env.observation.state_features" for k in LEGACY_STATE_FLAGS})
    paths.update(
        {
            "obs_size": "env.observation.width_px VALUE --env.observation.height_px",
            "demos": "run.demo_episodes",
            "phantom_seeds": "env.phantoms.seeds",
            "phantom_repeat": "env.phantoms.repeat",
            "slack_margin": "env.task.slack_margin_mm",
            "project_features": "sac.feature_projection",
            "total_steps": "run.steps",
        }
    )
    return {k.replace("_", "-"): v for k, v in paths.items() if k not in SHORTCUTS}


def settings_of(extra: list[str]) -> list[str]:
    """The ``--section.field VALUE`` settings among the arguments argparse did not know.

    Raises:
        ConfigError: An argument that is no setting (an option of the old CLI says where its
            setting went).
    """
    legacy = _legacy_flag_paths()
    for arg in extra:
        name = arg[2:].split("=", 1)[0] if arg.startswith("--") else ""
        if name and "." not in name:
            if name in legacy:
                raise ConfigError(
                    f"--{name} is a setting now: --{legacy[name]} VALUE (or in the --config "
                    "file; `kvd train --print-config` lists every setting)"
                )
            raise ConfigError(f"unknown option --{name} (settings are --section.field VALUE)")
    split_overrides(extra)  # malformed settings fail here
    return extra


def _phantoms(spec: str | None, pool: str | None) -> dict[str, Any]:
    """``env.phantoms`` of ``--phantoms SPEC [--pool DIR]`` (empty without ``--phantoms``)."""
    if spec is None:
        if pool is not None:
            raise ConfigError("--pool belongs to --phantoms random:LOW-HIGH")
        return {}
    from kvd.phantom.pool import default_pool_dir, parse_phantoms

    try:
        chosen = parse_phantoms(spec, pool)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if chosen.seeds is None:
        if pool is not None:
            raise ConfigError("--pool belongs to --phantoms random:LOW-HIGH")
        return {"name": chosen.name, "seeds": None, "pool": None}
    folder = chosen.folder or default_pool_dir()
    return {"seeds": list(chosen.seeds), "pool": str(Path(folder).resolve())}


def build_config(
    args: argparse.Namespace, settings: list[str], base: TrainConfig | None = None
) -> TrainConfig:
    """The run's config: ``base`` (else ``--config``, else the defaults), the shortcuts, then
    the settings.

    Raises:
        ConfigError: An unreadable file, an unknown setting, or a config that does not
            validate (the message names the setting).
    """
    if base is None:
        base = load(args.config) if args.config is not None else TrainConfig()
    data = to_dict(base)
    for option, path in SHORTCUTS.items():
        value = getattr(args, option, None)
        if value is not None:
            node = data
            *parents, name = path.split(".")
            for part in parents:
                node = node[part]
            node[name] = str(value) if option == "init_from" else value
    if args.no_progress:
        data["run"]["progress"] = False
    data["env"]["phantoms"].update(_phantoms(args.phantoms, args.pool))
    if args.randomize is not None:
        groups = args.randomize or ["all"]
        try:
            data["env"]["randomization"] = to_dict(RandomizationConfig.groups(groups))
        except ValueError as exc:
            raise ConfigError(f"--randomize: {exc}") from None
    config = parse(TrainConfig, data, settings)
    pool = config.env.phantoms.pool
    if pool == "default":  # the user's phantom pool, named in a shared config file
        from kvd.phantom.pool import default_pool_dir

        phantoms = dataclasses.replace(config.env.phantoms, pool=str(default_pool_dir().resolve()))
        config = dataclasses.replace(config, env=config.env.replace(phantoms=phantoms))
    return config


def resume_config(args: argparse.Namespace, settings: list[str]) -> TrainConfig:
    """The config of ``kvd train --resume``: the run's saved config with what the command line
    gives on top (``train`` refuses anything that differs from the saved run but ``run.steps``,
    ``run.progress`` and ``run.device``), so ``kvd train --out RUN --resume`` continues a killed
    run as it was started.
    """
    from kvd.agents.run_folder import RunFolder

    folder = RunFolder(args.out)
    if not folder.has_config():
        return build_config(args, settings)  # train() says there is nothing to resume
    saved = folder.read_config()
    if args.config is not None:
        return build_config(args, settings)
    ns = argparse.Namespace(**vars(args))
    init = args.init_from
    if init is not None and str(Path(init).resolve()) == saved.run.init_from:
        ns.init_from = None  # the run's own starting weights, given again
    return build_config(ns, settings, base=saved)


def prepare_phantoms(config: TrainConfig) -> int:
    """Build the phantoms of a run's pool that are missing (2 worker processes, a bar).

    Returns 0, 130 when interrupted, 2 when a phantom failed its checks.
    """
    phantoms = config.env.phantoms
    if not phantoms.pool or phantoms.seeds is None:
        return 0
    from kvd.phantom.pool import PhantomPool

    lo, hi = phantoms.seeds
    report = PhantomPool(phantoms.pool).build(range(lo, hi), jobs=2, progress=config.run.progress)
    if report.interrupted:
        print("kvd train: interrupted while building the phantoms", file=sys.stderr)
        return 130
    if report.failed:
        print(f"kvd train: phantoms failed their checks: {report.failed}", file=sys.stderr)
        return 2
    return 0


def _train(args: argparse.Namespace) -> int:
    from kvd.cli.options import device_or_exit

    # The user's mistakes end in one line; anything raised once training runs keeps its
    # traceback. So the config, the weights file and the device are checked before training.
    try:
        settings = settings_of(list(getattr(args, "settings", []) or []))
        config = resume_config(args, settings) if args.resume else build_config(args, settings)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"kvd train: {exc}", file=sys.stderr)
        return 2
    try:
        from kvd.envs.observables import select

        select(config.env.observation.state_features)
    except ValueError as exc:
        print(f"kvd train: env.observation.state_features: {exc}", file=sys.stderr)
        return 2
    if args.print_config:
        sys.stdout.write(dumps(config))
        return 0
    if args.out is None:
        print("kvd train: --out RUN_FOLDER is required (or --print-config)", file=sys.stderr)
        return 2
    args.device = config.run.device
    device = device_or_exit(args, "train")
    if device is None:
        return 2
    from kvd.agents.encoders import ENCODERS, resolve_weights
    from kvd.agents.train import InitError, ResumeError, train

    obs = config.env.observation
    try:
        if config.variant.pretrained_cnn:
            if obs.encoder not in ENCODERS:
                raise ValueError(
                    f"env.observation.encoder must be one of {sorted(ENCODERS)}, got {obs.encoder!r}"
                )
            resolve_weights(ENCODERS[obs.encoder], obs.encoder_weights)
        if config.algorithm == "dagger" and config.dagger.backend == "ray":
            import importlib.util

            from kvd.constants import RAY_INSTALL

            if importlib.util.find_spec("ray") is None:
                raise ValueError(
                    f"dagger.backend ray needs Ray, which is not installed: {RAY_INSTALL}"
                )
    except (ValueError, FileNotFoundError) as exc:
        print(f"kvd train: {exc}", file=sys.stderr)
        return 2
    for line in config.env.randomization.describe():
        print(f"randomized per episode: {line}")
    status = prepare_phantoms(config)
    if status:
        return status
    _report_warnings()
    try:
        res = train(config, args.out, resume=args.resume, device=device)
    except (ResumeError, InitError) as exc:  # nothing to resume, settings that differ from
        # the run's, or starting weights that do not fit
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
    from kvd.agents.export import config_json, export_policy
    from kvd.agents.loading import load_policy
    from kvd.agents.run_folder import RunFolder

    if args.out.suffix != ".pt":
        print(f"kvd export-policy: --out must end in .pt, got {args.out}", file=sys.stderr)
        return 2
    source = args.policy
    evaluation: dict = {}
    if args.best and args.validated:
        print("kvd export-policy: give --best or --validated, not both", file=sys.stderr)
        return 2
    if args.validated:
        record = RunFolder(args.policy).selection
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
        source = RunFolder(args.policy).checkpoint_model(steps)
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
        best = RunFolder(args.policy).best_checkpoint() if args.policy.is_dir() else None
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
            config_json(loaded.config),
            args.out,
            source=str(loaded.model_path),
            evaluation=evaluation,
            half=not args.float32,
        )
    except ValueError as exc:
        print(f"kvd export-policy: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) from {loaded.model_path}")
    from kvd.config import save

    recipe = save(loaded.config, out.with_suffix(".yaml"))  # the recipe travels with the .pt
    print(f"wrote its config {recipe} (`kvd train --config {recipe}` trains it again)")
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
            config_file=args.config_file or recipe.name,
        )
        write_text(card, text)
        print(f"wrote the model card {card}")
    return 0
