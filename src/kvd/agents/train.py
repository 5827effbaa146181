"""The SAC training loop of a run: model, starting weights, demonstrations, callbacks, resume."""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import shutil
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kvd.agents.callbacks import (
    FitProjectionCallback,
    ProgressCallback,
    ReplayCheckpointCallback,
    SafeEvalCallback,
)
from kvd.agents.demos import add_to_replay_buffer, load_or_collect
from kvd.agents.envs import PlatformFactory, make_env, vec_env
from kvd.agents.policies import ProjectedFeatures, policy_kwargs
from kvd.agents.run_folder import Checkpoint, RunFolder, checkpoint_damage, training_seed_ranges
from kvd.agents.safe_load import custom_objects, load_sac
from kvd.atomic import atomic_write, remove_stale_temp_files
from kvd.config import ConfigError, TrainConfig, to_dict
from kvd.config.train import RESUMABLE_RUN_FIELDS
from kvd.device import resolve_device
from kvd.seeds import TRAINING_EVAL_EPISODE_SEED

logger = logging.getLogger("kvd.agents")


class InitError(ValueError):
    """``init_from`` cannot start the run: no such run's zip, or weights that do not fit."""


class ResumeError(ValueError):
    """``train(resume=True)`` cannot continue the run: no checkpoint, or another config."""


@dataclass(frozen=True)
class TrainResult:
    """What a run left behind.

    Attributes:
        out_dir: Run folder.
        num_timesteps: Steps done in total (including those before a resume).
        resumed_from: Step count of the checkpoint resumed from, or None.
        final_model: Path of the saved final model.
        skipped_checkpoints: Newer checkpoints a resume skipped because they were damaged,
            one line each (also logged as warnings when found).
    """

    out_dir: Path
    num_timesteps: int
    resumed_from: int | None
    final_model: Path
    skipped_checkpoints: tuple[str, ...] = ()


# What decides the networks' inputs and shapes: weights trained under other values do not fit
# (or, for the pre-trained-CNN variants, whose observations are all encoder features of one
# size, would load and mean something else).
def _fit_key(config: TrainConfig) -> dict[str, Any]:
    obs, sac = config.env.observation, config.sac
    return {
        "variant": obs.variant,
        "encoder": obs.encoder,
        "encoder_weights": obs.encoder_weights,
        "observation size": obs.size_px,
        "state_features": obs.state_features,
        "binned_noise": config.env.camera.binned_noise,
        "net_arch": sac.net_arch,
        "normalize_features": sac.normalize_features,
        "feature_projection": sac.feature_projection,
    }


def check_init_fits(config: TrainConfig, parent: TrainConfig, where: str | Path) -> None:
    """Refuse starting ``config`` from weights of the run ``parent`` when its observation or
    networks differ (variant, encoder, observation size, state features, net sizes, feature
    map).

    Raises:
        InitError: Names each setting that differs, with both values.
    """
    mine, theirs = _fit_key(config), _fit_key(parent)
    diff = [f"{k} {theirs[k]!r} (this run: {mine[k]!r})" for k in mine if mine[k] != theirs[k]]
    if diff:
        raise InitError(
            f"init_from: the weights in {where} were trained with "
            + "; ".join(diff)
            + ": they do not fit this run's networks"
        )


def run_config_of(model_zip: str | Path) -> TrainConfig:
    """The config of the ``kvd train`` run an SB3 ``.zip`` belongs to.

    Raises:
        InitError: No such ``.zip``, or no readable config where a run keeps it (without it
            nothing says which phantoms the weights have seen).
    """
    p = Path(model_zip)
    if p.suffix != ".zip" or not p.is_file():
        raise InitError(
            f"init_from: {p} is not an SB3 .zip of a `kvd train` run (give RUN/checkpoints/"
            "sac_N_steps.zip, RUN/final_model.zip or RUN/eval/best_model.zip; it is read when "
            "a run starts, not when it resumes)"
        )
    try:
        return RunFolder.of_model(p).read_config()
    except (FileNotFoundError, ConfigError) as exc:
        raise InitError(f"init_from: {exc}") from None


def resolve_init(config: TrainConfig) -> TrainConfig:
    """``config`` with ``run.init_from`` made absolute and ``run.init_phantom_seeds`` filled
    from its run (refusing weights that cannot fit: :func:`check_init_fits`); unchanged
    without ``init_from``.

    Raises:
        InitError: The weights' run is unreadable or its networks differ.
    """
    run = config.run
    if run.init_from is None:
        return config
    path = str(Path(run.init_from).resolve())
    seeds = run.init_phantom_seeds
    if seeds is None:
        parent = run_config_of(path)
        check_init_fits(config, parent, path)
        seeds = tuple(training_seed_ranges(parent))
    return dataclasses.replace(
        config, run=dataclasses.replace(run, init_from=path, init_phantom_seeds=tuple(seeds))
    )


def make_model(config: TrainConfig, env: Any, folder: RunFolder, device: str = "cpu") -> Any:
    """A fresh SAC for ``env`` with the run's settings (TensorBoard under the run's ``tb/``),
    its networks on ``device``. ``sac.kwargs`` go to SB3 unchanged."""
    from stable_baselines3 import SAC

    sac = config.sac
    return SAC(
        config.variant.policy,
        env,
        learning_rate=sac.learning_rate,
        buffer_size=sac.buffer_size,
        learning_starts=sac.learning_starts,
        batch_size=sac.batch_size,
        gamma=sac.gamma,
        replay_buffer_kwargs={"handle_timeout_termination": not sac.timeout_terminal},
        train_freq=sac.train_freq,
        gradient_steps=sac.gradient_steps,
        policy_kwargs=policy_kwargs(config),
        tensorboard_log=str(folder.tensorboard_dir),
        seed=config.run.seed,
        device=device,
        verbose=0,
        **dict(sac.kwargs),
    )


def init_weights(model: Any, model_zip: str | Path, device: str = "cpu") -> None:
    """Load the weights of another run's SB3 ``.zip`` into a fresh SAC ``model``: the policy
    (actor, critics, target critics, a fitted feature projection), the optimizers' states and
    the entropy coefficient. Not the replay buffer (its rewards and episode ends were those of
    the other run's env) and not the step count.

    Raises:
        InitError: The file's observation or action space, or its networks, differ from the
            model's (another variant, state options or ``net_arch``), or it does not load.
    """
    from stable_baselines3.common.save_util import load_from_zip_file
    from stable_baselines3.common.utils import get_device

    try:
        data, params, variables = load_from_zip_file(
            model_zip, device=get_device(device), custom_objects=custom_objects(model_zip)
        )
    except Exception as exc:  # SB3 / zipfile / torch raise a zoo of errors for broken files
        raise InitError(f"init_from: {model_zip} does not load: {exc!r}") from None
    for key in ("observation_space", "action_space"):
        theirs, ours = (data or {}).get(key), getattr(model, key)
        if theirs != ours:
            raise InitError(
                f"init_from: {model_zip} was trained with the {key} {theirs}, this run has "
                f"{ours}: give a checkpoint of the same variant and state options"
            )
    try:
        model.set_parameters(params, exact_match=True, device=device)
    except (RuntimeError, ValueError, KeyError) as exc:  # torch: size mismatch / missing keys
        raise InitError(
            f"init_from: the networks in {model_zip} do not fit this run's ({exc})"
        ) from None
    # SAC saves its entropy coefficient as a tensor outside the state dicts; without it the
    # coefficient would restart at 1 and the first updates would drown the loaded policy.
    for name, value in (variables or {}).items():
        if value is None:
            continue
        with torch.no_grad():
            getattr(model, name).copy_(value.to(getattr(model, name).device))


def restore_evaluations(evaluator: Any, npz: Path, upto_step: int, n_envs: int = 1) -> int:
    """Give a resumed run's ``EvalCallback`` the evaluations made before the resume point.

    SB3's callback starts with empty lists and rewrites ``evaluations.npz`` from them at its
    first evaluation, which would drop the whole history before the resume; its
    ``best_mean_reward`` starts at -inf, so that first evaluation would overwrite
    ``best_model.zip`` however poor; and its call counter starts at 0, so the evaluations
    would fall at resume step + k * eval_every. Here the entries up to ``upto_step`` are kept
    (later ones were made by the steps that are lost, and are redone at the same steps),
    ``best_mean_reward`` is the best of the whole file (that is the model in
    ``best_model.zip``) and the counter continues from ``upto_step``. A file whose arrays do
    not line up is moved aside to ``evaluations_before_resume.npz`` with a warning.

    Returns the number of entries kept.
    """
    evaluator.n_calls = upto_step // max(n_envs, 1)
    if not npz.is_file():
        return 0
    import zipfile

    aside = npz.with_name("evaluations_before_resume.npz")
    try:
        with np.load(npz) as f:
            d = {k: np.asarray(f[k]) for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # cut short in place
        shutil.move(npz, aside)
        warnings.warn(
            f"{npz} is unreadable ({exc}); moved to {aside}, the evaluations start anew",
            stacklevel=2,
        )
        return 0
    ts = d.get("timesteps", np.zeros(0))
    names = ("results", "ep_lengths", "successes")
    if any(k not in d or len(d[k]) != len(ts) for k in names):
        shutil.move(npz, aside)
        warnings.warn(
            f"{npz}: arrays { ({k: len(d[k]) for k in d}) } do not line up; moved to {aside}, "
            "the evaluations start anew",
            stacklevel=2,
        )
        return 0
    keep = ts <= upto_step
    evaluator.evaluations_timesteps = ts[keep].tolist()
    evaluator.evaluations_results = d["results"][keep].tolist()
    evaluator.evaluations_length = d["ep_lengths"][keep].tolist()
    evaluator.evaluations_successes = d["successes"][keep].tolist()
    if len(ts):
        evaluator.best_mean_reward = float(d["results"].mean(axis=1).max())
    if keep.any():
        evaluator.last_mean_reward = float(d["results"][keep][-1].mean())
    return int(keep.sum())


def train(
    config: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    platform_factory: PlatformFactory | None = None,
    device: str | None = None,
    extra_callbacks: Sequence[Any] = (),
) -> TrainResult:
    """Train (or resume) one SAC run; files go into the run folder (:class:`RunFolder`).

    Writes the resolved ``config.yaml``, the Monitor CSVs (episode reward, length, success),
    TensorBoard logs, checkpoints (model + replay buffer), evaluations, ``final_model.zip``
    and, with ``run.demo_episodes``, ``demos.npz``.

    Args:
        config: The run; on resume the saved config must describe the same run (up to
            ``run.steps``, ``run.progress`` and ``run.device``).
        out_dir: Run folder.
        resume: Continue from the newest checkpoint: weights, optimizer, replay buffer, step
            count and the evaluations made up to it (:func:`restore_evaluations`); only the
            steps since that checkpoint are lost.
        platform_factory: Platform builder for tests; None: the sim.
        device: Torch device of SAC, the frozen encoder and the env's networks (resolved,
            :func:`kvd.device.resolve_device`); None: ``run.device`` resolved.
        extra_callbacks: More SB3 callbacks for the run (``kvd reproduce``'s progress file).

    Raises:
        ResumeError: ``resume`` without a checkpoint, with a config that describes another
            run, or with ``run.steps`` below the newest checkpoint.
        InitError: ``init_from`` weights that do not load or fit, or that lie in ``out_dir``.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    device = resolve_device(config.run.device if device is None else device)
    folder = RunFolder(out_dir)
    out = folder.root
    run = config.run
    if (
        run.init_from is not None
        and not resume
        and out.resolve() in Path(run.init_from).resolve().parents
    ):
        raise InitError(
            f"init_from: {run.init_from} lies in the run folder {out}, which the new run "
            "would overwrite: fine-tune into another --out"
        )
    if config.algorithm == "dagger":
        return _train_dagger(config, folder, resume, platform_factory, device)
    ckpt, skipped = folder.resume_checkpoint() if resume else (None, [])
    for line in skipped:
        logger.warning("--resume: %s", line)
    if resume:
        if ckpt is None and not skipped:
            kept = (
                "; run the same command without --resume to start it: the scripted "
                "demonstrations collected so far (demos.npz) are kept"
                if folder.demos.exists()
                else ""
            )
            raise ResumeError(
                f"--resume: no checkpoint (model + replay buffer) in {folder.checkpoint_dir}{kept}"
            )
        saved = folder.read_config()
        if not saved.same_run(config):
            raise ResumeError(
                f"--resume: the run in {out} was started with another config "
                f"(only {', '.join('run.' + f for f in RESUMABLE_RUN_FIELDS)} may change): "
                f"{_differences(saved, config)}"
            )
        if ckpt is None:
            raise ResumeError(
                f"--resume: no intact checkpoint (model + replay buffer) in "
                f"{folder.checkpoint_dir} ({len(skipped)} damaged: {'; '.join(skipped)})"
            )
        if run.steps < ckpt[0]:
            raise ResumeError(
                f"--resume: run.steps={run.steps} is below the newest checkpoint "
                f"({ckpt[0]} steps) of the run in {out}: the run is already past it"
            )
    else:
        config = resolve_init(config)
        run = config.run
    folder.write_config(config)
    if resume:
        for stale_dir in (folder.checkpoint_dir, folder.eval_dir):
            for stale in remove_stale_temp_files(stale_dir):
                logger.warning("--resume: removed %s, left by a write that was cut short", stale)
    env = vec_env(config, folder, platform_factory, resume, device)
    if ckpt is not None:
        model, ckpt = _load_checkpoint(folder, env, ckpt, skipped, device)
        # New episode draws after the resume point, reproducible from (seed, step).
        env.seed(run.seed + model.num_timesteps)
    else:
        model = make_model(config, env, folder, device)
        if run.init_from is not None:
            try:
                init_weights(model, run.init_from, device)
            except InitError:
                env.close()
                raise
            if run.progress:
                ranges = run.init_phantom_seeds or ()
                seeds = ", ".join(f"random:{lo}-{hi}" for lo, hi in ranges) or "no random phantoms"
                print(f"starting weights: {run.init_from} (trained on {seeds})")
        if run.demo_episodes:
            _add_demonstrations(model, config, folder, platform_factory, device)
    callbacks: list[Any] = list(extra_callbacks)
    callbacks.append(ProgressCallback(run.steps, disable=not run.progress))
    if policy_kwargs(config).get("features_extractor_class") is ProjectedFeatures:
        callbacks.append(FitProjectionCallback())
    if run.checkpoint_every:
        callbacks.append(ReplayCheckpointCallback(run.checkpoint_every, folder))
    if run.eval_every:
        from stable_baselines3.common.vec_env import DummyVecEnv

        eval_env = DummyVecEnv(
            [functools.partial(make_env, config, platform_factory=platform_factory, device=device)]
        )
        # evaluation episodes differ from training ones (kvd.seeds)
        eval_env.seed(TRAINING_EVAL_EPISODE_SEED + run.seed)
        evaluator = SafeEvalCallback(
            eval_env,
            eval_freq=max(run.eval_every // run.n_envs, 1),
            n_eval_episodes=run.eval_episodes,
            log_path=str(folder.eval_dir),
            best_model_save_path=str(folder.eval_dir),
            deterministic=True,
            verbose=0,
        )
        if ckpt is not None:
            restore_evaluations(evaluator, folder.evaluations, ckpt[0], run.n_envs)
        callbacks.append(evaluator)
    remaining = run.steps - model.num_timesteps
    if remaining > 0:
        model.learn(
            remaining,
            callback=callbacks,
            reset_num_timesteps=ckpt is None,
            tb_log_name="sac",
        )
    with atomic_write(folder.final_model) as handle:
        model.save(handle)
    env.close()
    return TrainResult(
        out,
        int(model.num_timesteps),
        None if ckpt is None else ckpt[0],
        folder.final_model,
        tuple(skipped),
    )


def _train_dagger(
    config: TrainConfig,
    folder: RunFolder,
    resume: bool,
    platform_factory: PlatformFactory | None,
    device: str,
) -> TrainResult:
    """``algorithm: dagger``: distil the planner into a student of the run's variant
    (:mod:`kvd.agents.dagger`)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from kvd.agents.dagger import train_dagger

    out = folder.root
    if resume:
        if not folder.has_config():
            raise ResumeError(f"--resume: no run in {out}")
        saved = folder.read_config()
        if not saved.same_run(config):
            raise ResumeError(
                f"--resume: the run in {out} was started with another config: "
                f"{_differences(saved, config)}"
            )
    else:
        config = resolve_init(config)
    folder.write_config(config)
    env = DummyVecEnv(
        [functools.partial(make_env, config, platform_factory=platform_factory, device=device)]
    )
    model = make_model(config, env, folder, device)
    if config.run.init_from is not None and not resume:
        init_weights(model, config.run.init_from, device)
    model, resumed_from = train_dagger(
        config, folder, resume=resume, model=model, platform_factory=platform_factory
    )
    with atomic_write(folder.final_model) as handle:
        model.save(handle)
    env.close()
    return TrainResult(out, int(model.num_timesteps), resumed_from, folder.final_model, ())


def _differences(a: TrainConfig, b: TrainConfig) -> str:
    """The settings where two configs differ, ``path: a -> b``."""

    def flat(d: Any, prefix: str = "") -> dict[str, Any]:
        if isinstance(d, dict):
            out: dict[str, Any] = {}
            for k, v in d.items():
                out.update(flat(v, f"{prefix}{k}."))
            return out
        return {prefix[:-1]: d}

    fa, fb = flat(to_dict(a)), flat(to_dict(b))
    keys = sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))
    return "; ".join(f"{k}: {fa.get(k)!r} -> {fb.get(k)!r}" for k in keys) or "none"


def _add_demonstrations(
    model: Any,
    config: TrainConfig,
    folder: RunFolder,
    platform_factory: PlatformFactory | None,
    device: str,
) -> None:
    """Scripted episodes into a new model's replay buffer (``demos.npz``, collected once:
    a run restarted before its first checkpoint reuses them; a resumed run has them in its
    checkpointed buffer)."""
    run = config.run
    demos = load_or_collect(
        folder.demos,
        functools.partial(make_env, config, platform_factory=platform_factory, device=device),
        run.demo_episodes,
        run.seed,
        progress=run.progress,
    )
    n = add_to_replay_buffer(
        model.replay_buffer, demos, timeout_terminal=config.sac.timeout_terminal
    )
    if run.progress:
        print(f"replay buffer starts with {n} demonstration transitions ({demos.summary()})")


def _load_checkpoint(
    folder: RunFolder, env: Any, ckpt: Checkpoint, skipped: list[str], device: str = "cpu"
) -> tuple[Any, Checkpoint]:
    """SAC model and replay buffer of ``ckpt``; a checkpoint that fails to load (damage the
    cheap checks of :func:`checkpoint_damage` missed) is reported in ``skipped`` and the next
    older intact one is tried.

    Raises:
        ResumeError: No checkpoint loads.
    """

    candidates = [c for c in folder.checkpoints() if c[0] <= ckpt[0]]
    for steps, model_zip, buffer_pkl in candidates:
        if steps != ckpt[0] and checkpoint_damage(model_zip, buffer_pkl) is not None:
            continue  # already reported by resume_checkpoint
        try:
            model = load_sac(model_zip, env=env, device=device)
            model.load_replay_buffer(buffer_pkl)
        except Exception as exc:  # SB3 / pickle / torch raise a zoo of errors for broken files
            line = f"checkpoint at {steps} steps does not load, skipped: {exc!r}"
            logger.warning("--resume: %s", line)
            skipped.append(line)
            continue
        return model, (steps, model_zip, buffer_pkl)
    raise ResumeError(
        f"--resume: no checkpoint in {folder.checkpoint_dir} loads: {'; '.join(skipped)}"
    )
