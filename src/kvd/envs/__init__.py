"""The KVD navigation env, its observation models and reward terms; gymnasium registration.

Registered ids (all take ``NavEnvConfig`` fields as keyword overrides, and ``platform=``):

- ``kvd/GuidewireNav-v0``: explicit observation + path navigation reward (the KVD setting).
- ``kvd/GuidewireNavRaw-v0``: raw frames + Euclidean reward (the CathSim-style baseline).
- ``kvd/GuidewireNavExplicit-v0``: explicit observation + Euclidean reward.
- ``kvd/GuidewireNavRawPNR-v0``: raw frames + path navigation reward.
- ``kvd/GuidewireNavState-v0``: the KVD setting plus the knowledge state vector
  (``Dict(image=..., state=...)``, not in the paper; see ``NavEnvConfig.knowledge_state``).
"""

from kvd.envs.nav_env import (
    REWARD_MODELS,
    STATE_AHEAD_FEATURES,
    STATE_FEATURES,
    STATE_HEADING_FEATURES,
    STATE_NEAR_FEATURES,
    STATE_OPTIONS,
    STATE_SLACK_FEATURES,
    TARGETS,
    ActionError,
    GuidewireNavEnv,
    NavEnvConfig,
    state_feature_names,
)
from kvd.envs.observations import OBSERVATION_MODELS, ExplicitMarks, explicit_observation
from kvd.registration import ENV_IDS, register_envs

register_envs()  # also done by `import kvd`; kept so importing kvd.envs alone suffices

__all__ = [
    "ENV_IDS",
    "ActionError",
    "OBSERVATION_MODELS",
    "REWARD_MODELS",
    "STATE_AHEAD_FEATURES",
    "STATE_FEATURES",
    "STATE_HEADING_FEATURES",
    "STATE_NEAR_FEATURES",
    "STATE_OPTIONS",
    "STATE_SLACK_FEATURES",
    "TARGETS",
    "ExplicitMarks",
    "GuidewireNavEnv",
    "NavEnvConfig",
    "explicit_observation",
    "state_feature_names",
]
