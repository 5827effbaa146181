"""Scripted demonstrations in a training run's replay buffer (``kvd train --demos N``).

The ground-truth scripted controller (:func:`kvd.experts.scripted.drive_to_target`) reaches
targets the generalist misses: it pulls back out of a wrong branch and tries another
rotation instead of feeding a stalled wire. Its moves are sent through the run's own env
(:class:`kvd.experts.scripted.RelayedWire`), so each one is an ordinary transition of the env the
policy learns in (the same observation, action scaling, reward and episode end), and the
transitions go into SAC's replay buffer before learning starts: the critic sees returns
that recoveries earn from the first update on, and SAC then learns on its own. SB3 has no
demonstration buffer (its replay buffer is first-in first-out; the demonstrations age out
like any other transitions after ``buffer_size`` steps).

Demonstration episodes are drawn like training ones (phantom from the run's pool, target,
randomization), from reset seeds of their own stream, and saved as ``OUT/demos.npz`` as
they are collected, so an interrupted collection goes on where it stopped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kvd.atomic import atomic_write
from kvd.experts.scripted import RelayedWire, ScriptedConfig, StopDriving, drive_to_target
from kvd.seeds import DEMO_EPISODE_SEED

__all__ = [
    "DEMO_SEED_OFFSET",
    "Demonstrations",
    "add_to_replay_buffer",
    "collect_scripted",
    "load_or_collect",
]

#: Reset seeds of demonstration episodes: ``seed + DEMO_SEED_OFFSET + i`` (``kvd.seeds``).
DEMO_SEED_OFFSET = DEMO_EPISODE_SEED

#: What each move records, then the per-transition episode index.
_STEP_FIELDS = ("observations", "next_observations", "actions", "rewards", "terminated")
_FIELDS = (*_STEP_FIELDS, "episode")


@dataclass
class Demonstrations:
    """Transitions of scripted episodes, in the env's own spaces.

    Attributes:
        observations: (N, ...) observation before each move.
        next_observations: (N, ...) observation after it (the episode's last one included).
        actions: (N, 2) the moves as the env's normalized actions.
        rewards: (N,) the env's rewards.
        terminated: (N,) the move ended the episode (success or out of range); a truncation
            at the step limit is not a termination.
        episode: (N,) index of the episode each transition belongs to.
        successes: (E,) whether each episode reached its target.
        targets: (E,) each episode's target.
        seeds: (E,) each episode's reset seed.
    """

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    episode: np.ndarray
    successes: np.ndarray
    targets: np.ndarray
    seeds: np.ndarray

    @property
    def episodes(self) -> int:
        return len(self.successes)

    def __len__(self) -> int:
        return len(self.actions)

    def summary(self) -> str:
        per = []
        for t in sorted(set(self.targets.tolist())):
            sel = self.targets == t
            per.append(f"{t} {int(self.successes[sel].sum())}/{int(sel.sum())}")
        return (
            f"{self.episodes} scripted episodes, {len(self)} transitions, "
            f"reached: {', '.join(per) or '-'}"
        )

    def save(self, path: str | Path) -> None:
        with atomic_write(path) as handle:
            np.savez_compressed(handle, **{k: getattr(self, k) for k in self._names()})

    @classmethod
    def load(cls, path: str | Path) -> Demonstrations:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in cls._names() if k not in z.files]
            if missing:
                raise ValueError(f"{path}: not a kvd demonstrations file (no {missing})")
            return cls(**{k: z[k] for k in cls._names()})

    @classmethod
    def empty(cls, obs_shape: tuple[int, ...], obs_dtype: Any, action_dim: int) -> Demonstrations:
        return cls(
            observations=np.zeros((0, *obs_shape), obs_dtype),
            next_observations=np.zeros((0, *obs_shape), obs_dtype),
            actions=np.zeros((0, action_dim), np.float32),
            rewards=np.zeros(0, np.float32),
            terminated=np.zeros(0, bool),
            episode=np.zeros(0, np.int32),
            successes=np.zeros(0, bool),
            targets=np.zeros(0, "<U3"),
            seeds=np.zeros(0, np.int64),
        )

    @staticmethod
    def _names() -> tuple[str, ...]:
        return (*_FIELDS, "successes", "targets", "seeds")

    def head(self, episodes: int) -> Demonstrations:
        """The first ``episodes`` episodes."""
        keep = self.episode < episodes
        parts = {k: getattr(self, k)[keep] for k in _FIELDS}
        tail = {k: getattr(self, k)[:episodes] for k in ("successes", "targets", "seeds")}
        return Demonstrations(**parts, **tail)

    def extend(self, other: Demonstrations) -> Demonstrations:
        """Both sets of episodes in one (``other``'s episode indices shifted after ours)."""
        parts = {k: np.concatenate([getattr(self, k), getattr(other, k)]) for k in self._names()}
        parts["episode"] = np.concatenate([self.episode, other.episode + self.episodes])
        return Demonstrations(**parts)


def _nav_env(env: Any) -> Any:
    nav = env.unwrapped
    platform = getattr(nav, "platform", None)
    # The controller reads the ground truth and the phantom's vessels and rehearses on a
    # copy of the bench (state / set_state): what SimPlatform has.
    needs = ("ground_truth", "state", "set_state")
    if not all(hasattr(platform, n) for n in needs) or not hasattr(
        getattr(platform, "phantom", None), "vessels"
    ):
        raise ValueError(
            "scripted demonstrations need the sim platform (ground truth and phantom), not "
            f"{type(platform).__name__}"
        )
    return nav


def _one_episode(env: Any, seed: int, scripted_config: Any) -> Demonstrations:
    """One scripted episode through ``env``: its moves are the env's steps."""
    import gymnasium as gym

    nav = _nav_env(env)
    space = env.observation_space
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(
            f"scripted demonstrations need a Box observation space, got {type(space).__name__}"
        )
    obs, info = env.reset(seed=int(seed))
    target = str(info["target"])
    max_t = nav.config.task.max_translation_mm
    max_r = nav.config.task.max_rotation_deg
    rows: dict[str, list[Any]] = {k: [] for k in _STEP_FIELDS}
    end = {"success": False, "over": False}

    def send(t_mm: float, r_deg: float) -> dict[str, Any]:
        if end["over"]:
            raise StopDriving
        action = np.clip(np.array([t_mm / max_t, r_deg / max_r]), -1.0, 1.0).astype(np.float32)
        nonlocal obs
        new_obs, reward, terminated, truncated, step_info = env.step(action)
        for k, v in zip(_STEP_FIELDS, (obs, new_obs, action, reward, terminated), strict=True):
            rows[k].append(v)
        obs = new_obs
        if terminated or truncated:
            end["over"] = True
            end["success"] = bool(step_info.get("is_success"))
        return {
            "translation_mm": step_info.get("translation_mm"),
            "rotation_deg": step_info.get("rotation_deg"),
            "stalled": step_info.get("stalled"),
            "refused": step_info.get("out_of_range"),
            "motor_time_ms": step_info.get("motor_time_ms"),
        }

    def on_step(step: int, report: Any, distance_mm: float) -> None:
        if end["over"]:
            raise StopDriving

    if scripted_config is None and nav.config.task.success_region != "point":
        # the teacher counts arrival as the env does
        scripted_config = ScriptedConfig(success_region=nav.config.task.success_region)
    try:
        drive_to_target(RelayedWire(nav.platform, send), target, scripted_config, on_step=on_step)
    except StopDriving:
        pass
    shape, dtype = space.shape, space.dtype
    n = len(rows["actions"])
    return Demonstrations(
        observations=np.asarray(rows["observations"], dtype).reshape(n, *shape),
        next_observations=np.asarray(rows["next_observations"], dtype).reshape(n, *shape),
        actions=np.asarray(rows["actions"], np.float32).reshape(n, 2),
        rewards=np.asarray(rows["rewards"], np.float32),
        terminated=np.asarray(rows["terminated"], bool),
        episode=np.zeros(n, np.int32),
        successes=np.array([end["success"]]),
        targets=np.array([target], "<U3"),
        seeds=np.array([int(seed)], np.int64),
    )


def collect_scripted(
    env: Any,
    episodes: int,
    seed: int,
    *,
    scripted_config: Any = None,
    start: Demonstrations | None = None,
    on_episode: Callable[[Demonstrations], None] | None = None,
    progress: bool = True,
) -> Demonstrations:
    """Run the scripted controller for ``episodes`` episodes of ``env`` and keep every move.

    Args:
        env: A run's env (:func:`kvd.agents.envs.make_env`) on the sim platform; a Box
            observation space (the state vector, or an encoder's features).
        episodes: How many episodes in all (``start``'s included).
        seed: Run seed; episode ``i`` resets with ``seed + DEMO_SEED_OFFSET + i``.
        scripted_config: A :class:`kvd.experts.scripted.ScriptedConfig` (None: the default, with
            the env's ``success_region``).
        start: Episodes already collected (an interrupted collection); they are kept.
        on_episode: Called with everything collected so far after each episode (saving).
        progress: tqdm bar.

    Returns:
        The demonstrations (episodes cut at the env's step limit, as training episodes are).
    """
    from tqdm import tqdm

    if not (isinstance(episodes, int) and episodes >= 0):
        raise ValueError(f"episodes must be an int >= 0, got {episodes!r}")
    space = env.observation_space
    demos = start or Demonstrations.empty(space.shape, space.dtype, 2)
    done = demos.episodes
    with tqdm(
        total=episodes, initial=min(done, episodes), unit="episode", desc="scripted demos",
        disable=not progress, dynamic_ncols=True,
    ) as bar:  # fmt: skip
        for i in range(done, episodes):
            demos = demos.extend(_one_episode(env, seed + DEMO_SEED_OFFSET + i, scripted_config))
            if on_episode is not None:
                on_episode(demos)
            bar.update(1)
            bar.set_postfix(reached=f"{demos.successes.mean():.0%}", steps=len(demos))
    return demos


def load_or_collect(
    path: str | Path,
    env_factory: Callable[[], Any],
    episodes: int,
    seed: int,
    progress: bool = True,
) -> Demonstrations:
    """The run's demonstrations: ``path`` when it holds ``episodes`` of them, else collected
    (going on from what ``path`` holds) and saved there after every episode. A file whose
    episodes were drawn for another run seed is collected anew."""
    path = Path(path)
    start = Demonstrations.load(path) if path.exists() else None
    if start is not None:
        expected = seed + DEMO_SEED_OFFSET + np.arange(start.episodes)
        if not np.array_equal(start.seeds, expected):  # another run's file: not reused
            print(f"{path}: demonstrations of another run seed, collected again")
            start = None
    if start is not None and start.episodes >= episodes:
        return start.head(episodes)
    env = env_factory()
    try:
        demos = collect_scripted(
            env, episodes, seed, start=start, on_episode=lambda d: d.save(path), progress=progress
        )
    finally:
        env.close()
    return demos


def add_to_replay_buffer(buffer: Any, demos: Demonstrations, timeout_terminal: bool = False) -> int:
    """Write the demonstrations into an SB3 ``ReplayBuffer`` (before learning starts).

    An episode's last move that did not terminate it is a truncation: it is stored as not
    done (SAC bootstraps past it), or as done with ``timeout_terminal``
    (``TrainConfig.timeout_terminal``, for a buffer without timeout handling).

    With ``n_envs`` envs each buffer row holds ``n_envs`` transitions; the demonstrations fill
    rows in that order and a last partial row is dropped. Returns the transitions written.

    Raises:
        ValueError: Observation or action shapes differ from the buffer's, or they would not fit.
    """
    n_envs = buffer.n_envs
    if tuple(demos.observations.shape[1:]) != tuple(buffer.obs_shape):
        raise ValueError(
            f"demonstrations have observations of shape {demos.observations.shape[1:]}, the "
            f"replay buffer {buffer.obs_shape}: they were collected for another env"
        )
    if demos.actions.shape[1:] != (buffer.action_dim,):
        raise ValueError(
            f"demonstrations have {demos.actions.shape[1:]} actions, the buffer {buffer.action_dim}"
        )
    rows = len(demos) // n_envs
    if rows >= buffer.buffer_size:
        raise ValueError(
            f"{len(demos)} demonstration transitions do not fit a replay buffer of "
            f"{buffer.buffer_size} x {n_envs}: collect fewer episodes or enlarge buffer_size"
        )
    done = np.asarray(demos.terminated, dtype=bool).copy()
    if timeout_terminal:
        last = np.append(demos.episode[1:] != demos.episode[:-1], True)  # an episode's last move
        done |= last
    for r in range(rows):
        sl = slice(r * n_envs, (r + 1) * n_envs)
        buffer.add(
            demos.observations[sl],
            demos.next_observations[sl],
            demos.actions[sl],
            demos.rewards[sl],
            done[sl],
            [{} for _ in range(n_envs)],
        )
    return rows * n_envs
