"""The env a policy trains and runs in: the navigation env, its frozen encoder, SB3's Monitor."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym

from kvd.agents.encoders import EncoderWrapper, FrozenEncoder
from kvd.agents.run_folder import RunFolder, trim_partial_last_line
from kvd.config import EnvConfig, TrainConfig
from kvd.envs import StateOnlyWrapper
from kvd.envs import make as make_nav_env

#: Builds the platform an env drives (tests: a fake); None: the sim of the config.
PlatformFactory = Callable[[], Any]


def policy_env(
    config: EnvConfig,
    *,
    platform: Any = None,
    device: str = "cpu",
    nav_wrapper: Callable[[gym.Env], gym.Env] | None = None,
    **kwargs: Any,
) -> gym.Env:
    """The env as a policy of ``config``'s variant sees it: the navigation env
    (:func:`kvd.envs.make`) and, for the pre-trained-CNN variants, the frozen encoder.

    Args:
        config: The env.
        platform: The platform to drive; None: the sim.
        device: Torch device of the encoder and of the env's FR-UNet / YOLOv8.
        nav_wrapper: Wraps the nav env itself, below the encoder (e.g. to record its own
            observations, as the operator console does for demonstrations).
        **kwargs: More keywords of :func:`kvd.envs.make` (``knowledge``, ``render_mode``).
    """
    env = make_nav_env(config, platform=platform, device=device, state_only=False, **kwargs)
    if nav_wrapper is not None:
        env = nav_wrapper(env)
    variant = config.variant
    if not variant.image:
        env = StateOnlyWrapper(env)
    elif variant.pretrained_cnn:
        obs = config.observation
        env = EncoderWrapper(env, FrozenEncoder(obs.encoder, obs.encoder_weights, device=device))
    return env


def make_env(
    config: TrainConfig,
    *,
    platform_factory: PlatformFactory | None = None,
    monitor_file: str | Path | None = None,
    append_monitor: bool = False,
    device: str = "cpu",
    nav_wrapper: Callable[[gym.Env], gym.Env] | None = None,
) -> gym.Env:
    """The training env of a run: :func:`policy_env` in SB3's Monitor (CSV).

    Args:
        config: The run.
        platform_factory: Builds the platform (tests: a fake); None: the sim from config.
        monitor_file: Monitor CSV path (``.monitor.csv`` appended by SB3); None: no file.
        append_monitor: Continue an existing CSV (resume).
        device: Torch device of the frozen encoder and of the env's FR-UNet / YOLOv8.
        nav_wrapper: Wraps the nav env itself, below the encoder.
    """
    import torch
    from stable_baselines3.common.monitor import Monitor

    torch.set_num_threads(1)  # one thread per process: two OpenMP threads thrash here
    platform = None if platform_factory is None else platform_factory()
    env = policy_env(config.env, platform=platform, device=device, nav_wrapper=nav_wrapper)
    return Monitor(
        env,
        filename=None if monitor_file is None else str(monitor_file),
        info_keywords=("is_success",),
        override_existing=not append_monitor,
    )


def vec_env(
    config: TrainConfig,
    folder: RunFolder,
    factory: PlatformFactory | None,
    resume: bool,
    device: str = "cpu",
) -> Any:
    """The run's ``run.n_envs`` training envs (one process each when more than one)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    folder.monitor_dir.mkdir(parents=True, exist_ok=True)
    n = config.run.n_envs
    if resume:  # a kill can cut the last row of a monitor CSV; appending would garble it
        for i in range(n):
            trim_partial_last_line(Path(f"{folder.monitor_prefix(i)}.monitor.csv"))
    fns: list[Callable[[], gym.Env]] = [
        functools.partial(
            make_env,
            config,
            platform_factory=factory,
            monitor_file=folder.monitor_prefix(i),
            append_monitor=resume,
            device=device,
        )
        for i in range(n)
    ]
    return SubprocVecEnv(fns) if n > 1 else DummyVecEnv(fns)
