"""Shared test settings: a tiny SAC configuration and a tiny trained policy on the fake platform."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from kvd.agents.run_folder import RunFolder
from kvd.config import SCHEMA_VERSION, TrainConfig, from_dict
from kvd.evaluation.reproduce.plan import merge, nested_overrides

# Tiny SAC settings (test-cnn encoder, 40 px observations) that train in seconds, by the flat
# field names of schema 1 (what ReproduceConfig.train_overrides and tiny_config read).
TINY_TRAIN: dict[str, Any] = dict(
    batch_size=32,
    learning_starts=50,
    train_freq=4,
    encoder="test-cnn",
    obs_size_px=40,
    net_arch=(32, 32),
    buffer_size=1000,
    checkpoint_every=0,
    eval_every=0,
    env={"max_episode_steps": 20},
)


def tiny_config(**changes: Any) -> TrainConfig:
    """:data:`TINY_TRAIN` with ``changes`` (flat schema-1 names or dotted paths) as a
    :class:`kvd.config.TrainConfig`."""
    data: dict[str, Any] = {"schema_version": SCHEMA_VERSION}
    merge(data, nested_overrides(TINY_TRAIN))
    merge(data, nested_overrides(changes))
    return from_dict(TrainConfig, data)


def _tiny_policy_config(max_episode_steps: int, variant: str) -> TrainConfig:
    return tiny_config(
        variant=variant,
        total_steps=40,
        batch_size=8,
        learning_starts=20,
        net_arch=(8, 8),
        buffer_size=100,
        progress=False,
        env={"max_episode_steps": max_episode_steps},
    )


def train_tiny_policy(out: Path, max_episode_steps: int = 20, variant: str = "kvd") -> Path:
    """A 40-step SAC run folder on the fake platform (enough to load and run a policy); its
    config is ``config.yaml`` (:meth:`RunFolder.write_config`)."""
    from kvd.agents.train import train
    from kvd.envs.testing import FakePlatform

    cfg = _tiny_policy_config(max_episode_steps, variant)
    train(cfg, out, platform_factory=FakePlatform)
    assert RunFolder(out).config_file.is_file()
    return out


def legacy_config_json(config: TrainConfig) -> dict[str, Any]:
    """``config`` in the flat schema-1 layout of ``config.json`` (runs before schema 2)."""
    env, sac, run = config.env, config.sac, config.run
    obs, task = env.observation, env.task
    flat_env: dict[str, Any] = {"max_episode_steps": task.max_episode_steps}
    if env.phantoms.seeds is not None:
        flat_env["phantom_seeds"] = list(env.phantoms.seeds)
    return {
        "target": task.target,
        "variant": obs.variant,
        "encoder": obs.encoder,
        "encoder_weights": obs.encoder_weights,
        "obs_size_px": obs.width_px,
        "total_steps": run.steps,
        "seed": run.seed,
        "batch_size": sac.batch_size,
        "buffer_size": sac.buffer_size,
        "learning_starts": sac.learning_starts,
        "train_freq": sac.train_freq,
        "gradient_steps": sac.gradient_steps,
        "learning_rate": sac.learning_rate,
        "net_arch": list(sac.net_arch),
        "gamma": sac.gamma,
        "timeout_terminal": sac.timeout_terminal,
        "normalize_features": sac.normalize_features,
        "feature_projection": sac.feature_projection,
        "checkpoint_every": run.checkpoint_every,
        "eval_every": run.eval_every,
        "eval_episodes": run.eval_episodes,
        "n_envs": run.n_envs,
        "demo_episodes": run.demo_episodes,
        "progress": run.progress,
        "env": flat_env,
    }


def make_legacy_run(run: Path, out: Path) -> Path:
    """A copy of the run folder ``run`` as a run from before schema 2 wrote it: its config as the
    flat ``config.json`` (no ``config.yaml``), the models as they are."""
    import shutil

    shutil.copytree(run, out)
    folder = RunFolder(out)
    config = folder.read_config()
    folder.config_file.unlink()
    folder.legacy_config_file.write_text(json.dumps(legacy_config_json(config)), "utf-8")
    return out


def fuzz_examples(share: float) -> int:
    """Examples for a fuzz test: ``share`` of the hypothesis profile's ``max_examples``
    (default profile 100, ``HYPOTHESIS_PROFILE=slow`` 5000; tests/conftest.py)."""
    from hypothesis import settings

    return max(5, round(share * settings().max_examples))
