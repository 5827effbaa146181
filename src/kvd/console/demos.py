"""Recorded demonstrations: one Minari episode per console trial (Farama's offline-RL format).

Each trial is written when it ends, with Minari's own API
(:func:`minari.create_dataset_from_buffers` for a dataset's first episode,
:meth:`minari.MinariDataset.update_dataset_from_buffer` after that), into
``SESSION/minari/``: observations, actions, rewards, terminations, truncations and infos
exactly as the nav env (:class:`kvd.envs.GuidewireNavEnv`) returns them, below any frozen
encoder, so imitation and offline-RL code sees the env's own observation space. One
dataset per observation space: ``kvd/GuidewireNav/console-SESSION-v0`` for the explicit
observation, ``kvd/GuidewireNavState/...`` when it carries the knowledge state vector.

Minari needs one set of info keys for every step of an episode, and the env's reset info
has keys a step info lacks (and the other way round). Every info of an episode therefore
carries the union of the keys; a value the env did not give at that step is filled with
NaN (numbers and arrays), -1 (integers), False (flags) or "" (text). The info key
``actor`` says who chose each step's action: ``policy`` or ``operator`` (``reset`` for
the first observation).

Load them with::

    MINARI_DATASETS_PATH=SESSION/minari python -c \\
        "import minari; d = minari.load_dataset('kvd/GuidewireNav/console-SESSION-v0')"

Minari (and h5py for its storage) is an optional dependency: ``pip install "kvd[console]"``.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import threading
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kvd.config import EnvConfig

MINARI_HINT = 'pip install "kvd[console]"  (or: pip install "minari>=0.5" "h5py>=3.8")'

# Environment names of the registered nav env ids, by (observation, reward); a knowledge
# state vector adds "State" (kvd/GuidewireNavState-v1 is the explicit + PNR one).
_ENV_NAMES = {
    ("explicit", "pnr"): "GuidewireNav",
    ("raw", "euclidean"): "GuidewireNavRaw",
    ("explicit", "euclidean"): "GuidewireNavExplicit",
    ("raw", "pnr"): "GuidewireNavRawPNR",
}


def require_minari() -> Any:
    """Import minari (and its HDF5 storage), or raise ImportError with the install line."""
    try:
        import h5py  # noqa: F401 - minari's default storage
        import minari
    except ImportError as exc:
        raise ImportError(
            f"recording demonstrations needs minari and h5py: {MINARI_HINT} "
            "(or run the console with --no-demos)"
        ) from exc
    return minari


def env_name(env_config: EnvConfig) -> str:
    """The env name of a nav env config's variant: its registered id's (``GuidewireNav``,
    ``GuidewireNavState`` ...), or one built the same way for the other combinations."""
    v = env_config.variant
    base = _ENV_NAMES.get((v.observation, v.reward), "GuidewireNavCustom")
    return base + ("State" if v.knowledge_state else "")


def _missing(value: Any) -> Any:
    """The fill value of an info entry the env did not give at a step (same type and shape)."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, np.integer)):
        return -1
    if isinstance(value, str):
        return ""
    a = np.asarray(value)
    if a.dtype.kind in "fc" or a.ndim > 0:
        return np.full(a.shape, np.nan, dtype=np.float64)
    return np.nan


def _leaf(value: Any) -> Any:
    """An info value in a form Minari's HDF5 storage takes (arrays as float/int/bool arrays)."""
    if isinstance(value, (bool, np.bool_, str)):
        return bool(value) if not isinstance(value, str) else value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if value is None:
        return np.nan
    a = np.asarray(value)
    return float(a) if a.ndim == 0 else a


def infos_table(infos: Sequence[dict[str, Any]]) -> dict[str, list[Any]]:
    """Per-step info dicts -> Minari's ``{key: [value per step]}``, over the union of the keys
    (see the module docstring for the fill values). Nested dicts are left out."""
    keys: dict[str, Any] = {}
    for info in infos:
        for k, v in info.items():
            if not isinstance(v, dict) and k not in keys:
                keys[k] = _leaf(v)
    table: dict[str, list[Any]] = {k: [] for k in keys}
    for info in infos:
        for k, example in keys.items():
            table[k].append(_leaf(info[k]) if k in info else _missing(example))
    for k, column in table.items():  # arrays of one key must share a shape
        shapes = {np.shape(v) for v in column}
        if len(shapes) > 1:
            table[k] = [repr(v) for v in column]
    return table


@dataclass
class EpisodeRecord:
    """One trial as the env saw it, collected step by step.

    Attributes:
        seed: The reset seed.
        observations: The reset observation, then one per step.
        actions: One per step (env action space).
        rewards: One per step.
        terminations: One per step.
        truncations: One per step.
        infos: The reset info, then one per step (each with ``actor``).
    """

    seed: int | None = None
    observations: list[Any] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    terminations: list[bool] = field(default_factory=list)
    truncations: list[bool] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)

    def start(self, obs: Any, info: dict[str, Any], seed: int | None) -> None:
        self.seed = seed
        self.observations = [_copy_obs(obs)]
        self.infos = [{**info, "actor": "reset"}]

    def add(
        self,
        obs: Any,
        action: np.ndarray,
        reward: float,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
        actor: str,
    ) -> None:
        self.observations.append(_copy_obs(obs))
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(-1).copy())
        self.rewards.append(float(reward))
        self.terminations.append(bool(terminated))
        self.truncations.append(bool(truncated))
        self.infos.append({**info, "actor": actor})

    @property
    def n_steps(self) -> int:
        return len(self.actions)


def _copy_obs(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {k: np.array(v, copy=True) for k, v in obs.items()}
    return np.array(obs, copy=True)


@contextlib.contextmanager
def _datasets_path(root: Path) -> Iterator[None]:
    # Minari places new datasets under $MINARI_DATASETS_PATH (read when it is called); point
    # it at the session for the call and put the user's setting back afterwards.
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


class DemonstrationWriter:
    """Writes each finished trial as one Minari episode under ``root``.

    Args:
        root: ``SESSION/minari``.
        session_name: Part of every dataset id (``kvd/ENV/console-SESSION-v0``).
        author: Stored in the dataset metadata.
    """

    def __init__(self, root: Path, session_name: str, author: str = "kvd console") -> None:
        self.minari = require_minari()
        self.root = Path(root)
        self.session_name = re.sub(r"[^A-Za-z0-9_]+", "_", session_name)
        self.author = author
        self._spaces: dict[str, Any] = {}  # dataset id -> observation space
        self._lock = threading.Lock()

    def dataset_id(self, name: str, observation_space: Any) -> str:
        """The dataset of an env name and observation space (a new one per distinct space)."""
        base = f"kvd/{name}/console-{self.session_name}"
        i = 0
        while True:
            did = f"{base}{'' if i == 0 else f'-{i}'}-v0"
            known = self._spaces.get(did)
            if known is None or known == observation_space:
                return did
            i += 1

    def write(
        self,
        episode: EpisodeRecord,
        *,
        name: str,
        observation_space: Any,
        action_space: Any,
        env_kwargs: dict[str, Any] | None = None,
        description: str = "",
    ) -> tuple[str, int]:
        """Append ``episode`` to its dataset (created with the first episode).

        Args:
            episode: The trial's steps.
            name: Env name (:func:`env_name`).
            observation_space: The nav env's observation space.
            action_space: The nav env's action space.
            env_kwargs: Keyword arguments of ``gymnasium.make("kvd/NAME-v0", ...)``, written
                into the dataset's description (JSON).
            description: Dataset description (first episode only).

        Returns:
            ``(dataset id, episode index)``.
        """
        from minari.data_collector.episode_buffer import EpisodeBuffer

        if episode.n_steps == 0:
            raise ValueError("a demonstration needs at least one step")
        if isinstance(episode.observations[0], dict):
            keys = episode.observations[0].keys()
            observations: Any = {k: [o[k] for o in episode.observations] for k in keys}
        else:
            observations = list(episode.observations)
        truncations = list(episode.truncations)
        if not (episode.terminations[-1] or truncations[-1]):
            truncations[-1] = True  # stopped by the operator: Minari's convention (truncated)
        buffer = EpisodeBuffer(
            seed=episode.seed,
            observations=observations,
            actions=list(episode.actions),
            rewards=list(episode.rewards),
            terminations=list(episode.terminations),
            truncations=truncations,
            infos=infos_table(episode.infos),
        )
        with self._lock, _datasets_path(self.root), warnings.catch_warnings():
            # Minari warns about metadata a local console session has no use for (code
            # permalink, author e-mail, evaluation env): keep the server's log readable.
            warnings.simplefilter("ignore", UserWarning)
            did = self.dataset_id(name, observation_space)
            path = self.root / did
            if did not in self._spaces and not path.exists():
                # No env spec: Minari would build the env to read it (a sim, or nothing on
                # a bench); the description names the env id and its settings instead.
                dataset = self.minari.create_dataset_from_buffers(
                    dataset_id=did,
                    buffer=[buffer],
                    env=None,
                    observation_space=observation_space,
                    action_space=action_space,
                    algorithm_name="kvd console (operator and policy trials)",
                    author=self.author,
                    description=(
                        f"{description} Env: kvd/{name}-v0 with {json.dumps(env_kwargs or {})}."
                    ).strip(),
                    requirements=["kvd"],
                    jpeg_encoding=False,  # lossless: the marks are a few pixels wide
                )
            else:
                dataset = self.minari.MinariDataset(path / "data")
                dataset.update_dataset_from_buffer([buffer])
            self._spaces[did] = observation_space
            return did, int(dataset.total_episodes) - 1
