"""Wrappers of the navigation env: the state vector alone, frozen-encoder features, a phantom drawn
per episode.

Small classes in Gymnasium's manner; what they compose is :func:`kvd.envs.make`.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from kvd.phantom import Phantom
from kvd.phantom.pool import PhantomPool


class StateOnlyWrapper(gym.ObservationWrapper):
    """Keep only the ``state`` entry of a ``Dict(image=..., state=...)`` observation."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if not (isinstance(space, gym.spaces.Dict) and "state" in space.spaces):
            raise ValueError(f"StateOnlyWrapper needs a Dict observation with 'state', got {space}")
        self.observation_space = space["state"]

    def observation(self, observation: Any) -> Any:
        return observation["state"]


class ImageEncoder(Protocol):
    """What :class:`EncoderWrapper` needs of an encoder (``kvd.agents.encoders.FrozenEncoder``)."""

    @property
    def feature_dim(self) -> int: ...

    def encode(self, image: np.ndarray) -> np.ndarray: ...


class EncoderWrapper(gym.ObservationWrapper):
    """Replace image observations by a frozen encoder's pooled features (once per step), so
    the replay buffer stores feature vectors and SB3 sees a plain Box.

    A ``Dict(image=..., state=...)`` observation becomes the features followed by the state.

    Args:
        env: Env with (H, W, 3) uint8 image observations, or a Dict with such an ``image``
            and a flat float ``state``.
        encoder: The frozen encoder.
    """

    def __init__(self, env: gym.Env, encoder: ImageEncoder) -> None:
        super().__init__(env)
        space = env.observation_space
        self._state_dim = 0
        if isinstance(space, gym.spaces.Dict) and set(space.spaces) == {"image", "state"}:
            state = space["state"]
            if not (isinstance(state, gym.spaces.Box) and len(state.shape) == 1):
                raise ValueError(f"EncoderWrapper needs a flat Box 'state', got {state}")
            self._state_dim = int(state.shape[0])
            space = space["image"]
        if not (
            isinstance(space, gym.spaces.Box)
            and space.dtype == np.uint8
            and space.shape[-1:] == (3,)
        ):
            raise ValueError(f"EncoderWrapper needs (H, W, 3) uint8 observations, got {space}")
        self.encoder = encoder
        d = self.encoder.feature_dim + self._state_dim
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (d,), dtype=np.float32)

    def observation(self, observation: Any) -> np.ndarray:
        if self._state_dim:
            features = self.encoder.encode(observation["image"])
            return np.concatenate([features, np.asarray(observation["state"], np.float32)])
        return self.encoder.encode(observation)


class PhantomSampling(gym.Wrapper):
    """Draw the episode's anatomy, ``Phantom.random(seed)`` with ``seed`` in
    ``PhantomsConfig.seeds``, at reset; keep the last few loaded (an LRU cache).

    The seed is drawn from the env's own generator before anything else of the episode (the
    env then draws the target, rotation and randomization from the same generator), and a
    reset with a seed always draws anew; ``PhantomsConfig.repeat`` episodes in a row share one.
    The phantoms come from ``PhantomsConfig.pool`` when set (built there when missing), else
    are built in memory.

    Args:
        env: A :class:`kvd.envs.GuidewireNavEnv` (unwrapped or not) on the sim.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        nav = env.unwrapped
        cfg = nav.config.phantoms  # type: ignore[attr-defined]
        if cfg.seeds is None:
            raise ValueError("PhantomSampling needs PhantomsConfig.seeds (low, high)")
        self._cfg = cfg
        self._pool: Any = None
        self._uses = 0
        self._worlds: OrderedDict[int, Any] = OrderedDict()
        self._use(int(cfg.seeds[0]))

    @property
    def phantom_seed(self) -> int | None:
        """The seed of the current phantom."""
        return self.env.unwrapped.phantom_seed  # type: ignore[attr-defined]

    def _load(self, seed: int) -> Any:
        if self._cfg.pool is None:
            return Phantom.random(seed)
        if self._pool is None:
            self._pool = PhantomPool(self._cfg.pool)
        return self._pool.load(seed)

    def _use(self, seed: int) -> None:
        nav = self.env.unwrapped
        if seed in self._worlds:
            self._worlds.move_to_end(seed)
            world = self._worlds[seed]
        else:
            world = nav.sim_world(self._load(seed))  # type: ignore[attr-defined]
            self._worlds[seed] = world
            while len(self._worlds) > self._cfg.cache_size:
                self._worlds.popitem(last=False)
        nav.use_world(world, phantom_seed=seed)  # type: ignore[attr-defined]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        nav = self.env.unwrapped
        if seed is not None:
            gym.Env.reset(nav, seed=seed)  # seeds the env's generator, as its own reset would
            self._uses = 0
        elif self._uses >= self._cfg.repeat:
            self._uses = 0
        if self._uses == 0:
            lo, hi = self._cfg.seeds
            self._use(int(nav.np_random.integers(lo, hi)))
        self._uses += 1
        return self.env.reset(seed=None, options=options)
