"""The KVD navigation env: the episode loop, the task, the observables, the wrappers.

- :class:`GuidewireNavEnv` (``nav_env``): Algorithm 1's loop over any Platform.
- :mod:`kvd.envs.task`: success regions, reward, termination.
- :mod:`kvd.envs.observables`: the knowledge state vector's named observables.
- :mod:`kvd.envs.wrappers`: state-only, frozen-encoder features, phantom drawn per episode.
- :func:`make`: the env of an :class:`kvd.config.EnvConfig` with its wrappers.

Registered ids (:data:`ENV_IDS`, one variant each): ``kvd/GuidewireNav-v1`` (kvd),
``kvd/GuidewireNavRaw-v1`` (baseline), ``kvd/GuidewireNavExplicit-v1`` (pc+eo),
``kvd/GuidewireNavRawPNR-v1`` (pc+pnr), ``kvd/GuidewireNavState-v1`` (kvd+state),
``kvd/GuidewireNavStateOnly-v1`` (state).
"""

from kvd.config.env import EnvConfig, ExplicitMarks
from kvd.constants import TARGETS
from kvd.envs.factory import make
from kvd.envs.nav_env import ActionError, GuidewireNavEnv, checked_action, sim_camera
from kvd.envs.observables import OBSERVABLES, STATE_BOUND, entry_names
from kvd.envs.observations import OBSERVATION_MODELS, explicit_observation
from kvd.envs.task import REWARD_MODELS
from kvd.envs.wrappers import EncoderWrapper, PhantomSampling, StateOnlyWrapper
from kvd.registration import ENV_IDS, register_envs

register_envs()  # also done by `import kvd`; kept so importing kvd.envs alone suffices

__all__ = [
    "ENV_IDS",
    "OBSERVABLES",
    "OBSERVATION_MODELS",
    "REWARD_MODELS",
    "STATE_BOUND",
    "TARGETS",
    "ActionError",
    "EncoderWrapper",
    "EnvConfig",
    "ExplicitMarks",
    "GuidewireNavEnv",
    "PhantomSampling",
    "StateOnlyWrapper",
    "checked_action",
    "entry_names",
    "explicit_observation",
    "make",
    "sim_camera",
]
