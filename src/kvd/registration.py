"""Gymnasium ids of the kvd envs, registered when ``kvd`` is imported (no torch, no env code).

Gymnasium's convention is that importing a package registers its ids, so
``import gymnasium as gym, kvd; gym.make("kvd/GuidewireNav-v1")`` works. The entry points
are strings: the env module (and what it imports) loads only when an env is made. Each id is
one observation variant (``kvd.config.VARIANTS``); keywords are sections of
``kvd.config.EnvConfig`` (``task={"target": "BCA"}``), ``config=``, ``platform=``. The ``-v0``
ids (before the converged contact solver and the nested config) are gone: see CHANGELOG.md.
"""

from __future__ import annotations

#: Registered ids and the variant each makes.
ENV_IDS: dict[str, str] = {
    "kvd/GuidewireNav-v1": "kvd",  # explicit observation + path navigation reward
    "kvd/GuidewireNavRaw-v1": "baseline",  # raw frames + Euclidean reward (CathSim-style)
    "kvd/GuidewireNavExplicit-v1": "pc+eo",  # explicit observation + Euclidean reward
    "kvd/GuidewireNavRawPNR-v1": "pc+pnr",  # raw frames + path navigation reward
    "kvd/GuidewireNavState-v1": "kvd+state",  # kvd + the knowledge state vector (Dict obs)
    "kvd/GuidewireNavStateOnly-v1": "state",  # the knowledge state vector alone
}


def register_envs() -> bool:
    """Register :data:`ENV_IDS` with gymnasium (once); False when gymnasium is not installed."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # the core install has no gymnasium (it comes with kvd[learn])
        return False
    for env_id, variant in ENV_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="kvd.envs.factory:make_registered",
                kwargs={"variant": variant},
                max_episode_steps=None,  # the env truncates itself (task.max_episode_steps)
            )
    return True
