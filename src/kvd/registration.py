"""Gymnasium ids of the kvd envs, registered when ``kvd`` is imported (no torch, no env code).

Gymnasium's convention is that importing a package registers its ids, so
``import gymnasium as gym, kvd; gym.make("kvd/GuidewireNav-v0")`` works. The entry points
are strings: the env module (and what it imports) loads only when an env is made.
"""

from __future__ import annotations

#: Registered ids and the ``NavEnvConfig`` fields each sets (see :mod:`kvd.envs`).
ENV_IDS: dict[str, dict[str, object]] = {
    "kvd/GuidewireNav-v0": {"observation": "explicit", "reward": "pnr"},
    "kvd/GuidewireNavRaw-v0": {"observation": "raw", "reward": "euclidean"},
    "kvd/GuidewireNavExplicit-v0": {"observation": "explicit", "reward": "euclidean"},
    "kvd/GuidewireNavRawPNR-v0": {"observation": "raw", "reward": "pnr"},
    "kvd/GuidewireNavState-v0": {
        "observation": "explicit",
        "reward": "pnr",
        "knowledge_state": True,
    },
}


def register_envs() -> bool:
    """Register :data:`ENV_IDS` with gymnasium (once); False when gymnasium is not installed."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # the core install has no gymnasium (it comes with kvd[learn])
        return False
    for env_id, kwargs in ENV_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="kvd.envs.nav_env:GuidewireNavEnv",
                kwargs=dict(kwargs),
                max_episode_steps=None,  # the env truncates itself (max_episode_steps)
            )
    return True
