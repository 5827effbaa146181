"""Building the navigation env with its wrappers: what ``gym.make("kvd/GuidewireNav-v1")`` and the
training and evaluation code call."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from kvd.config.env import EnvConfig
from kvd.envs.nav_env import GuidewireNavEnv
from kvd.envs.wrappers import PhantomSampling, StateOnlyWrapper


def make(
    config: EnvConfig | None = None,
    *,
    platform: Any = None,
    knowledge: Any = None,
    phantom: Any = None,
    render_mode: str | None = None,
    device: str = "cpu",
    state_only: bool | None = None,
) -> gym.Env:
    """The navigation env of ``config``: :class:`GuidewireNavEnv`, with
    :class:`PhantomSampling` when ``phantoms.seeds`` draws the anatomy per episode and
    :class:`StateOnlyWrapper` for the variants without an image (``state_only`` overrides).

    The frozen encoder of the pre-trained-CNN variants is added by the agents
    (:func:`kvd.agents.envs.make_env`), which own the torch models.
    """
    config = EnvConfig() if config is None else config
    env: gym.Env = GuidewireNavEnv(
        config,
        platform=platform,
        knowledge=knowledge,
        phantom=phantom,
        render_mode=render_mode,
        device=device,
    )
    if platform is None and phantom is None and config.phantoms.seeds is not None:
        env = PhantomSampling(env)
    if (not config.variant.image) if state_only is None else state_only:
        env = StateOnlyWrapper(env)
    return env


def make_registered(
    config: EnvConfig | None = None,
    *,
    variant: str = "kvd",
    platform: Any = None,
    knowledge: Any = None,
    render_mode: str | None = None,
    device: str = "cpu",
    **sections: Any,
) -> gym.Env:
    """Entry point of the registered ids: ``variant`` from the id, ``sections`` merged into
    ``config`` (``gym.make("kvd/GuidewireNav-v1", task={"target": "BCA"})``)."""
    config = EnvConfig() if config is None else config
    observation = {"variant": variant, **dict(sections.pop("observation", None) or {})}
    config = config.replace(observation=observation, **sections)
    return make(
        config, platform=platform, knowledge=knowledge, render_mode=render_mode, device=device
    )
