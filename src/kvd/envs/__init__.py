"""The KVD navigation env, its observation models and reward terms; gymnasium registration.

Registered ids (all take ``NavEnvConfig`` fields as keyword overrides, and ``platform=``):

- ``kvd/GuidewireNav-v0``: explicit observation + path navigation reward (the KVD setting).
- ``kvd/GuidewireNavRaw-v0``: raw frames + Euclidean reward (the CathSim-style baseline).
- ``kvd/GuidewireNavExplicit-v0``: explicit observation + Euclidean reward.
- ``kvd/GuidewireNavRawPNR-v0``: raw frames + path navigation reward.
- ``kvd/GuidewireNavState-v0``: the KVD setting plus the knowledge state vector
  (``Dict(image=..., state=...)``, not in the paper; see ``NavEnvConfig.knowledge_state``).
"""

from gymnasium.envs.registration import register, registry

from kvd.envs.nav_env import (
    REWARD_MODELS,
    STATE_FEATURES,
    TARGETS,
    ActionError,
    GuidewireNavEnv,
    NavEnvConfig,
)
from kvd.envs.observations import OBSERVATION_MODELS, ExplicitMarks, explicit_observation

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

for _env_id, _kwargs in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="kvd.envs.nav_env:GuidewireNavEnv",
            kwargs=dict(_kwargs),
            max_episode_steps=None,  # the env truncates itself (NavEnvConfig.max_episode_steps)
        )

__all__ = [
    "ENV_IDS",
    "ActionError",
    "OBSERVATION_MODELS",
    "REWARD_MODELS",
    "STATE_FEATURES",
    "TARGETS",
    "ExplicitMarks",
    "GuidewireNavEnv",
    "NavEnvConfig",
    "explicit_observation",
]
