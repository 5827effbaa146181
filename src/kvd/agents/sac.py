"""SAC training of the paper's ablation variants, with logs, checkpoints and resume."""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import re
import shutil
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from kvd.agents.encoders import DEFAULT_ENCODER, ENCODERS, EncoderWrapper, FrozenEncoder
from kvd.agents.variants import EXTRA_VARIANT_NAMES, VARIANT_NAMES
from kvd.atomic import atomic_write, remove_stale_temp_files, write_text
from kvd.envs import STATE_OPTIONS, TARGETS, GuidewireNavEnv, NavEnvConfig

logger = logging.getLogger("kvd.agents")


@dataclass(frozen=True)
class Variant:
    """One row of the paper's ablation: which of PC, EO and PNR are on.

    Attributes:
        name: Variant name.
        pretrained_cnn: PC: frozen pre-trained encoder + MlpPolicy; else SB3's CnnPolicy.
        explicit_observation: EO: the explicit observation; else raw frames.
        path_reward: PNR: the path navigation reward; else the Euclidean baseline reward.
        obs_size_px: Default side of the (square) observation image.
        knowledge_state: Also feed the policy the knowledge state vector
            (``NavEnvConfig.knowledge_state``).
        image: The policy sees the image (through the CNN); ``False`` with
            ``knowledge_state``: the state vector alone (MlpPolicy).
    """

    name: str
    pretrained_cnn: bool
    explicit_observation: bool
    path_reward: bool
    obs_size_px: int
    knowledge_state: bool = False
    image: bool = True

    @property
    def observation(self) -> str:
        return "explicit" if self.explicit_observation else "raw"

    @property
    def reward(self) -> str:
        return "pnr" if self.path_reward else "euclidean"

    @property
    def policy(self) -> str:
        return "MlpPolicy" if self.pretrained_cnn or not self.image else "CnnPolicy"


VARIANTS: dict[str, Variant] = {
    # baseline: raw frames at CathSim's 80x80, CnnPolicy, Euclidean reward.
    v.name: v
    for v in (
        Variant("baseline", False, False, False, 80),
        Variant("pc", True, False, False, 128),
        Variant("pc+eo", True, True, False, 128),
        Variant("pc+pnr", True, False, True, 128),
        Variant("kvd", True, True, True, 128),
        # Not in the paper: kvd plus the knowledge state vector beside the CNN features.
        # Measured here without the feature projection, kvd's policy stayed open-loop (the
        # same pushes and turns whatever the image showed: 50% SR on LSA after 25k steps);
        # the state gives the tip, path and target offsets exactly. With the projection
        # (TrainConfig.feature_projection) kvd itself learns closed-loop control.
        Variant("kvd+state", True, True, True, 128, knowledge_state=True),
        # Not in the paper: the knowledge state vector alone (no image, no CNN), with PNR.
        # The same knowledge stage (segmentation, tip detection, BDA-star) feeds it; it
        # learns ~4x faster per step here and its steps cost ~4x less (no encoder).
        Variant("state", False, False, True, 128, knowledge_state=True, image=False),
    )
}
assert tuple(VARIANTS) == VARIANT_NAMES + EXTRA_VARIANT_NAMES


@dataclass(frozen=True)
class TrainConfig:
    """One SAC training run.

    Attributes:
        target: ``"LSA"``, ``"LCA"``, ``"BCA"`` or ``"any"`` (drawn per episode: one policy
            for all three; ``"random"`` is the old name, stored as ``"any"``).
        variant: A key of :data:`VARIANTS`.
        total_steps: Env steps of the whole run (paper: 150k LSA, 300k LCA/BCA).
        seed: Seed of SAC and of the episode draws.
        encoder: Encoder registry name (PC variants).
        encoder_weights: Encoder weights file; None looks it up.
        obs_size_px: Observation side; None takes the variant's.
        batch_size: SAC batch (one gradient step at 256 costs ~70 ms here; 64: ~29 ms).
        buffer_size: Replay capacity (feature vectors: ~1.3 kB each at 1280-d).
        learning_starts: Random-action steps before learning.
        train_freq: Env steps between updates.
        gradient_steps: Gradient steps per update.
        learning_rate: Adam learning rate.
        net_arch: Hidden layers of actor and critics.
        gamma: Discount.
        timeout_terminal: Treat the end of an episode at the step limit as terminal in SAC's
            targets (no bootstrapping past it). Off by default (SB3's choice, and what the
            shipped policies were trained with): a truncation then bootstraps from the last
            state, so a missed episode's value extrapolates to the infinite-horizon
            ``r / (1 - gamma)``, about 100 steps of the shaping reward, while leaving the
            movement range ends the episode for ``R_bp``, the shaping of the steps left
            (``NavEnvConfig.boundary_penalty``): a policy that expects to miss is paid to
            push or pull out of the range. The state variants observe the time
            (``time``), so with the step limit terminal their problem is a finite-horizon
            one (Pardo et al. 2018, "Time limits in reinforcement learning").
        normalize_features: Standardize the policy's input entries (BatchNorm1d without
            affine, running statistics in test mode); pre-trained-CNN variants only. Off by
            default: measured on LSA, every image variant trained with it stayed at 0% SR
            after 8k steps (it blows the near-constant feature entries up to unit variance),
            while kvd without it had 40-70% evaluation SR at 5k-10k steps.
        feature_projection: Project the policy's input onto its first ``k`` principal
            components (``k`` = this, at most the input size; 0: off), pre-trained-CNN
            variants only: a fixed linear map (:class:`ProjectedFeatures`) fitted once on the
            replay buffer's random-action observations when learning starts, then frozen and
            saved with the policy. On by default: measured on LSA (kvd, seed 0, 20-episode
            evaluations), evaluation SR 65/80/85/95/80% at 5k-25k steps with it, against
            40/70/30/10/40% (10 episodes) with the raw 1280 features; runs saved before the
            option load without it.
        checkpoint_every: Steps between checkpoints (model + replay buffer); 0 disables.
        eval_every: Steps between evaluations; 0 disables.
        eval_episodes: Episodes per evaluation.
        n_envs: Parallel envs (SubprocVecEnv when > 1).
        demo_episodes: Episodes of the ground-truth scripted controller, run through the
            run's own env and put into the replay buffer before learning starts
            (:mod:`kvd.agents.demos`; saved as ``demos.npz``); 0: none (the paper's SAC).
            Needs the sim platform.
        env: Extra ``NavEnvConfig`` fields (e.g. ``{"tip_source": "detector"}``). Its
            ``phantom_seeds`` are the run's training phantoms (``kvd eval --phantoms`` refuses
            them); seeds 10000-99999 are refused (reserved for independent checks).
            ``randomization`` is stored as a dict.
        progress: Show the tqdm bar.
        init_from: An SB3 ``.zip`` of another ``kvd train`` run (a checkpoint, its final or
            best model) whose weights start this run: actor, critics, target critics, their
            optimizers and the entropy coefficient (:func:`init_weights`); the replay buffer
            starts empty and the step count at 0. Fine-tuning under another env setting
            (success region, reward, phantoms). None: fresh weights.
        init_phantom_seeds: The ``Phantom.random`` seed ranges ``[low, high)`` the weights of
            ``init_from`` were trained on (its run's and its own parents'), read from its
            run's ``config.json`` when left None. ``kvd eval --phantoms`` refuses them as it
            refuses this run's own (:func:`training_seed_ranges`).
    """

    target: str = "LSA"
    variant: str = "kvd"
    total_steps: int = 150_000
    seed: int = 0
    encoder: str = DEFAULT_ENCODER
    encoder_weights: str | None = None
    obs_size_px: int | None = None
    batch_size: int = 64
    buffer_size: int = 100_000
    learning_starts: int = 1000
    train_freq: int = 1
    gradient_steps: int = 1
    learning_rate: float = 3e-4
    net_arch: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    timeout_terminal: bool = False
    normalize_features: bool = False
    feature_projection: int = 128
    checkpoint_every: int = 5000
    eval_every: int = 10_000
    eval_episodes: int = 5
    n_envs: int = 1
    demo_episodes: int = 0
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    progress: bool = True
    init_from: str | None = None
    init_phantom_seeds: tuple[tuple[int, int], ...] | None = None

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(
                f"TrainConfig.variant must be one of {sorted(VARIANTS)}, got {self.variant!r}"
            )
        if self.target == "random":
            object.__setattr__(self, "target", "any")
        if self.target not in (*TARGETS, "any"):
            raise ValueError(
                f"TrainConfig.target must be one of {(*TARGETS, 'any')}, got {self.target!r}"
            )
        if self.encoder not in ENCODERS:
            raise ValueError(
                f"TrainConfig.encoder must be one of {sorted(ENCODERS)}, got {self.encoder!r}"
            )
        ints = {
            "total_steps": 1,
            "batch_size": 1,
            "buffer_size": 1,
            "learning_starts": 0,
            "train_freq": 1,
            "gradient_steps": 1,
            "checkpoint_every": 0,
            "eval_every": 0,
            "eval_episodes": 1,
            "n_envs": 1,
            "feature_projection": 0,
            "demo_episodes": 0,
        }
        for name, lo in ints.items():
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= lo):
                raise ValueError(f"TrainConfig.{name} must be an int >= {lo}, got {v!r}")
        if self.obs_size_px is not None and not 16 <= self.obs_size_px <= 1024:
            raise ValueError(
                f"TrainConfig.obs_size_px must be in [16, 1024], got {self.obs_size_px!r}"
            )
        if self.normalize_features and self.feature_projection:
            raise ValueError(
                "TrainConfig: choose normalize_features or feature_projection (set it to 0)"
            )
        if not (0 < self.learning_rate < 1 and 0 < self.gamma <= 1):
            raise ValueError("TrainConfig.learning_rate must be in (0, 1) and gamma in (0, 1]")
        env_cfg = NavEnvConfig(**self.env)  # unknown or invalid env fields fail here, not mid-run
        for name in STATE_OPTIONS:
            flag = "--" + name.replace("_", "-")
            if getattr(env_cfg, name) and not VARIANTS[self.variant].knowledge_state:
                raise ValueError(
                    f"TrainConfig: {name} ({flag}) adds to the knowledge state vector, which "
                    f"the {self.variant!r} variant does not observe (use state or kvd+state)"
                )
        if "randomization" in self.env:  # one form (a dict), so saved and new configs compare
            env = {**self.env, "randomization": env_cfg.randomization.to_dict()}
            object.__setattr__(self, "env", env)
        self._init_lineage()
        if env_cfg.phantom_seeds is not None:
            from kvd.phantom.pool import check_training_seeds

            try:
                check_training_seeds(*env_cfg.phantom_seeds)
            except ValueError as exc:
                raise ValueError(f"TrainConfig.env['phantom_seeds']: {exc}") from None

    def _init_lineage(self) -> None:
        """Check ``init_from`` and, unless given, fill ``init_phantom_seeds`` from its run's
        config (refusing weights that cannot fit this run: :func:`check_init_fits`)."""
        if self.init_from is None:
            if self.init_phantom_seeds:
                raise ValueError("TrainConfig.init_phantom_seeds belongs to init_from")
            object.__setattr__(self, "init_phantom_seeds", None)
            return
        object.__setattr__(self, "init_from", str(Path(self.init_from).resolve()))
        seeds = self.init_phantom_seeds
        if seeds is None:
            parent = run_config_of(self.init_from)
            check_init_fits(self, parent, self.init_from)
            seeds = tuple(training_seed_ranges(parent))
        try:
            ranges = tuple(sorted({(int(lo), int(hi)) for lo, hi in seeds}))
        except (TypeError, ValueError):
            ranges = ((0, 0),)
        if any(lo >= hi for lo, hi in ranges):
            raise ValueError(
                f"TrainConfig.init_phantom_seeds must be (low, high) ranges, got {seeds!r}"
            )
        object.__setattr__(self, "init_phantom_seeds", ranges)

    def env_config(self) -> NavEnvConfig:
        """The env configuration this run trains on."""
        v = VARIANTS[self.variant]
        side = self.obs_size_px or v.obs_size_px
        return NavEnvConfig(
            **{
                "target": self.target,
                "observation": v.observation,
                "reward": v.reward,
                "obs_width_px": side,
                "obs_height_px": side,
                "knowledge_state": v.knowledge_state,
                **self.env,
            }
        )

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        d = json.loads(text)
        d["net_arch"] = tuple(d["net_arch"])
        d.setdefault("normalize_features", False)  # runs from before the options: none
        d.setdefault("feature_projection", 0)
        d.setdefault("demo_episodes", 0)
        for k, v in d[
            "env"
        ].items():  # JSON has no tuples; the config compares equal only with them
            if isinstance(v, list):
                d["env"][k] = tuple(v)
        if d.get("init_phantom_seeds") is not None:
            d["init_phantom_seeds"] = tuple(tuple(r) for r in d["init_phantom_seeds"])
        return cls(**d)


def run_config_of(model_zip: str | Path) -> TrainConfig:
    """The ``TrainConfig`` of the ``kvd train`` run an SB3 ``.zip`` belongs to: its
    ``config.json`` next to it or one folder up (``checkpoints/``, ``eval/``).

    Raises:
        InitError: No such ``.zip``, or no readable ``config.json`` where a run keeps it
            (without it nothing says which phantoms the weights have seen).
    """
    p = Path(model_zip)
    if p.suffix != ".zip" or not p.is_file():
        raise InitError(
            f"init_from: {p} is not an SB3 .zip of a `kvd train` run (give RUN/checkpoints/"
            "sac_N_steps.zip, RUN/final_model.zip or RUN/eval/best_model.zip; it is read when "
            "a run starts, not when it resumes)"
        )
    for cfg in (p.parent / "config.json", p.parent.parent / "config.json"):
        if cfg.is_file():
            try:
                return TrainConfig.from_json(cfg.read_text(encoding="utf-8"))
            except (ValueError, TypeError, KeyError) as exc:
                raise InitError(
                    f"init_from: {cfg} is not a `kvd train` config.json: {exc}"
                ) from None
    raise InitError(
        f"init_from: no config.json next to {p} or one folder up: without its run's config "
        "nothing says which phantoms these weights were trained on"
    )


# What decides the networks' inputs and shapes: weights trained under other values do not fit
# (or, for the pre-trained-CNN variants, whose observations are all encoder features of one
# size, would load and mean something else).
_INIT_MUST_MATCH = (
    "variant",
    "encoder",
    "encoder_weights",
    "obs_size_px",
    "net_arch",
    "normalize_features",
    "feature_projection",
)
_INIT_ENV_MUST_MATCH = (*STATE_OPTIONS, "binned_noise")


def check_init_fits(config: TrainConfig, parent: TrainConfig, where: str | Path) -> None:
    """Refuse starting ``config`` from weights of the run ``parent`` when its observation or
    networks differ (variant, encoder, observation size, net sizes, feature map, state
    entries).

    Raises:
        InitError: Names each setting that differs, with both values.
    """
    diff = [
        f"{k} {getattr(parent, k)!r} (this run: {getattr(config, k)!r})"
        for k in _INIT_MUST_MATCH
        if getattr(parent, k) != getattr(config, k)
    ]
    diff += [
        f"env {k} {parent.env.get(k, False)!r} (this run: {config.env.get(k, False)!r})"
        for k in _INIT_ENV_MUST_MATCH
        if bool(parent.env.get(k, False)) != bool(config.env.get(k, False))
    ]
    if diff:
        raise InitError(
            f"init_from: the weights in {where} were trained with "
            + "; ".join(diff)
            + ": they do not fit this run's networks"
        )


def training_seed_ranges(config: Any) -> list[tuple[int, int]]:
    """Every ``Phantom.random`` seed range ``[low, high)`` the weights of a run (a
    ``TrainConfig`` or its JSON dict) have been trained on: the run's own phantoms and those
    of the runs it was initialized from (``init_from``)."""
    get = config.get if isinstance(config, dict) else functools.partial(getattr, config)
    env = get("env", None) or {}
    ranges = [] if env.get("phantom_seeds") is None else [tuple(env["phantom_seeds"])]
    ranges += [tuple(r) for r in (get("init_phantom_seeds", None) or ())]
    return sorted({(int(lo), int(hi)) for lo, hi in ranges})


PlatformFactory = Callable[[], Any]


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


class NormalizedFeatures(BaseFeaturesExtractor):
    """SB3 features extractor that standardizes each input entry (BatchNorm1d, no affine).

    The frozen encoder's pooled features carry a large constant part (norm ~46 against ~4
    for what changes between frames, measured on efficientnet-lite0 EO features) that
    swamps the first layer. SB3's SAC keeps BatchNorm running statistics in step with the
    target critic, and test mode uses the running statistics.
    """

    def __init__(self, observation_space: gym.spaces.Box) -> None:
        n = int(observation_space.shape[0])
        super().__init__(observation_space, features_dim=n)
        self.norm = nn.BatchNorm1d(n, affine=False, momentum=0.01)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.norm(observations.float())


class ProjectedFeatures(BaseFeaturesExtractor):
    """SB3 features extractor: a fixed (untrained) projection onto ``k`` principal components.

    ``(x - mean) @ components.T / scale``: centred, projected onto the top-``k`` principal
    directions of the observations it was fitted on, and divided by one common scale so the
    mean variance of the outputs is 1 (per-entry whitening would blow low-variance directions
    up to unit variance, as :class:`NormalizedFeatures` does). The statistics are buffers: they
    are saved and loaded with the policy, and gradients never change them. Until
    :meth:`fit` the map keeps the first ``k`` input entries.

    Why: the frozen encoder's 1280 pooled features vary along few directions (the first 128
    principal components hold 99% of the variance of explicit observations, and predict the
    tip, path and target offsets as well as all 1280 entries; measured with
    ``python -m benchmarks.encoder_probe``), and a 128-d input shrinks the first layer of
    actor and critics tenfold.
    """

    def __init__(self, observation_space: gym.spaces.Box, k: int = 128) -> None:
        n = int(observation_space.shape[0])
        if k < 1:
            raise ValueError(f"ProjectedFeatures: k must be >= 1, got {k}")
        k = min(k, n)
        super().__init__(observation_space, features_dim=k)
        self.proj_mean: torch.Tensor
        self.proj_components: torch.Tensor
        self.proj_scale: torch.Tensor
        self.proj_fitted: torch.Tensor
        self.register_buffer("proj_mean", torch.zeros(n))
        self.register_buffer("proj_components", torch.eye(k, n))
        self.register_buffer("proj_scale", torch.ones(()))
        self.register_buffer("proj_fitted", torch.zeros((), dtype=torch.bool))

    @property
    def fitted(self) -> bool:
        return bool(self.proj_fitted)

    def fit(self, observations: np.ndarray) -> None:
        """Fit mean, components and scale to ``(N, n)`` observations (N >= 2)."""
        x = np.asarray(observations, np.float64).reshape(-1, self.proj_mean.shape[0])
        if len(x) < 2:
            raise ValueError("ProjectedFeatures.fit needs at least 2 observations")
        mean = x.mean(0)
        _, sv, vt = np.linalg.svd(x - mean, full_matrices=False)
        k = self.features_dim
        comps = np.zeros((k, x.shape[1]))
        comps[: min(k, len(vt))] = vt[:k]
        var = (sv[:k] ** 2).sum() / (len(x) - 1) / k
        with torch.no_grad():
            self.proj_mean.copy_(torch.from_numpy(mean))
            self.proj_components.copy_(torch.from_numpy(comps))
            self.proj_scale.fill_(float(np.sqrt(max(var, 1e-12))))
            self.proj_fitted.fill_(True)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = observations.float() - self.proj_mean
        return (x @ self.proj_components.T) / self.proj_scale


def fit_projections(model: Any) -> int:
    """Fit every :class:`ProjectedFeatures` of an SB3 model on its replay buffer so far.

    Actor, critic and target critic get the same map. Returns the observations used.
    """
    buf = model.replay_buffer
    n = buf.buffer_size if buf.full else buf.pos
    obs = buf.observations[:n].reshape(-1, buf.observations.shape[-1])
    for m in model.policy.modules():
        if isinstance(m, ProjectedFeatures):
            m.fit(obs)
    return len(obs)


def policy_kwargs(config: TrainConfig) -> dict[str, Any]:
    """The SB3 ``policy_kwargs`` of a run (net sizes; feature normalization or projection)."""
    kwargs: dict[str, Any] = {"net_arch": list(config.net_arch)}
    if VARIANTS[config.variant].pretrained_cnn:
        if config.normalize_features:
            kwargs["features_extractor_class"] = NormalizedFeatures
        elif config.feature_projection:
            kwargs["features_extractor_class"] = ProjectedFeatures
            kwargs["features_extractor_kwargs"] = {"k": config.feature_projection}
    return kwargs


def make_env(
    config: TrainConfig,
    *,
    platform_factory: PlatformFactory | None = None,
    monitor_file: str | Path | None = None,
    append_monitor: bool = False,
    device: str = "cpu",
    nav_wrapper: Callable[[gym.Env], gym.Env] | None = None,
) -> gym.Env:
    """The training env of a run: nav env, optional frozen encoder, SB3 Monitor (CSV).

    Args:
        config: The run.
        platform_factory: Builds the platform (tests: a fake); None: the sim from config.
        monitor_file: Monitor CSV path (``.monitor.csv`` appended by SB3); None: no file.
        append_monitor: Continue an existing CSV (resume).
        device: Torch device of the frozen encoder and of the env's FR-UNet / YOLOv8.
        nav_wrapper: Wraps the nav env itself, below the encoder (e.g. to record its own
            observations, as the operator console does for demonstrations).
    """
    import torch
    from stable_baselines3.common.monitor import Monitor

    torch.set_num_threads(1)  # one thread per process: two OpenMP threads thrash here
    platform = None if platform_factory is None else platform_factory()
    env: gym.Env = GuidewireNavEnv(config.env_config(), platform=platform, device=device)
    if nav_wrapper is not None:
        env = nav_wrapper(env)
    variant = VARIANTS[config.variant]
    if not variant.image:
        env = StateOnlyWrapper(env)
    elif variant.pretrained_cnn:
        encoder = FrozenEncoder(config.encoder, config.encoder_weights, device=device)
        env = EncoderWrapper(env, encoder)
    return Monitor(
        env,
        filename=None if monitor_file is None else str(monitor_file),
        info_keywords=("is_success",),
        override_existing=not append_monitor,
    )


def _vec_env(
    config: TrainConfig,
    out_dir: Path,
    factory: PlatformFactory | None,
    resume: bool,
    device: str = "cpu",
):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    (out_dir / "monitor").mkdir(parents=True, exist_ok=True)
    if resume:  # a kill can cut the last row of a monitor CSV; appending would garble it
        for i in range(config.n_envs):
            trim_partial_last_line(out_dir / "monitor" / f"train_{i}.monitor.csv")
    fns: list[Callable[[], gym.Env]] = [
        functools.partial(
            make_env,
            config,
            platform_factory=factory,
            monitor_file=out_dir / "monitor" / f"train_{i}",
            append_monitor=resume,
            device=device,
        )
        for i in range(config.n_envs)
    ]
    return SubprocVecEnv(fns) if config.n_envs > 1 else DummyVecEnv(fns)


def trim_partial_last_line(path: Path) -> bool:
    """Cut a text file back to its last newline (a row a killed process left half-written).

    Returns whether anything was cut.
    """
    if not path.is_file():
        return False
    with path.open("rb+") as handle:
        size = handle.seek(0, os.SEEK_END)
        if size == 0:
            return False
        handle.seek(size - 1)
        if handle.read(1) == b"\n":
            return False
        # Read back in blocks until the last newline (rows are short).
        pos = size
        while pos > 0:
            start = max(0, pos - 4096)
            handle.seek(start)
            block = handle.read(pos - start)
            cut = block.rfind(b"\n")
            if cut >= 0:
                handle.truncate(start + cut + 1)
                break
            pos = start
        else:
            handle.truncate(0)
    logger.warning("--resume: cut a half-written last row off %s", path)
    return True


def make_model(config: TrainConfig, env: Any, out_dir: Path, device: str = "cpu") -> Any:
    """A fresh SAC for ``env`` with the run's settings (TensorBoard under ``out_dir/tb``), its
    networks on ``device``."""
    from stable_baselines3 import SAC

    v = VARIANTS[config.variant]
    return SAC(
        v.policy,
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        gamma=config.gamma,
        replay_buffer_kwargs={"handle_timeout_termination": not config.timeout_terminal},
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        policy_kwargs=policy_kwargs(config),
        tensorboard_log=str(out_dir / "tb"),
        seed=config.seed,
        device=device,
        verbose=0,
    )


def init_weights(model: Any, model_zip: str | Path, device: str = "cpu") -> None:
    """Load the weights of another run's SB3 ``.zip`` into a fresh SAC ``model``: the policy
    (actor, critics, target critics, a fitted feature projection), the optimizers' states and
    the entropy coefficient. Not the replay buffer (its rewards and episode ends were those of
    the other run's env) and not the step count.

    Raises:
        InitError: The file's observation or action space, or its networks, differ from the
            model's (another variant, state options or ``net_arch``), or it does not load.
    """
    from stable_baselines3.common.save_util import load_from_zip_file
    from stable_baselines3.common.utils import get_device

    try:
        data, params, variables = load_from_zip_file(model_zip, device=get_device(device))
    except Exception as exc:  # SB3 / zipfile / torch raise a zoo of errors for broken files
        raise InitError(f"init_from: {model_zip} does not load: {exc!r}") from None
    for key in ("observation_space", "action_space"):
        theirs, ours = (data or {}).get(key), getattr(model, key)
        if theirs != ours:
            raise InitError(
                f"init_from: {model_zip} was trained with the {key} {theirs}, this run has "
                f"{ours}: give a checkpoint of the same variant and state options"
            )
    try:
        model.set_parameters(params, exact_match=True, device=device)
    except (RuntimeError, ValueError, KeyError) as exc:  # torch: size mismatch / missing keys
        raise InitError(
            f"init_from: the networks in {model_zip} do not fit this run's ({exc})"
        ) from None
    # SAC saves its entropy coefficient as a tensor outside the state dicts; without it the
    # coefficient would restart at 1 and the first updates would drown the loaded policy.
    for name, value in (variables or {}).items():
        if value is None:
            continue
        with torch.no_grad():
            getattr(model, name).copy_(value.to(getattr(model, name).device))


_CKPT = re.compile(r"sac_(\d+)_steps\.zip$")


def checkpoints(out_dir: str | Path) -> list[tuple[int, Path, Path]]:
    """``(steps, model zip, replay buffer pkl)`` of every checkpoint with both files, newest
    first (whether they are intact is :func:`checkpoint_damage`'s question)."""
    found = []
    for p in (Path(out_dir) / "checkpoints").glob("sac_*_steps.zip"):
        m = _CKPT.search(p.name)
        buf = p.with_name(f"sac_replay_buffer_{m.group(1)}_steps.pkl") if m else None
        if m and buf is not None and buf.is_file():
            found.append((int(m.group(1)), p, buf))
    return sorted(found, reverse=True)


def latest_checkpoint(out_dir: str | Path) -> tuple[int, Path, Path] | None:
    """``(steps, model zip, replay buffer pkl)`` of the newest checkpoint with both files, or
    None (:func:`resume_checkpoint` also checks that they are intact)."""
    found = checkpoints(out_dir)
    return found[0] if found else None


def checkpoint_damage(model_zip: Path, buffer_pkl: Path) -> str | None:
    """Why a checkpoint cannot be resumed from (truncated or foreign files), or None.

    Cheap checks, without loading: the zip's central directory and member CRCs
    (``ZipFile.testzip``) with SB3's ``data`` member, and the pickle's final STOP opcode
    (a truncated pickle lacks it). Runs written before kvd wrote checkpoints atomically
    can hold such files under a checkpoint's name.
    """
    import zipfile

    try:
        with zipfile.ZipFile(model_zip) as archive:
            bad = archive.testzip()
            if bad is not None:
                return f"{model_zip.name}: member {bad!r} fails its CRC"
            if "data" not in archive.namelist():
                return f"{model_zip.name}: truncated, or not an SB3 model (no 'data' member)"
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"{model_zip.name}: not a complete zip ({exc})"
    try:
        with buffer_pkl.open("rb") as handle:
            size = handle.seek(0, os.SEEK_END)
            if size < 2:
                return f"{buffer_pkl.name}: empty"
            handle.seek(-1, os.SEEK_END)
            if handle.read(1) != b".":  # pickle's STOP opcode ends every complete pickle
                return f"{buffer_pkl.name}: truncated (no pickle STOP at the end)"
    except OSError as exc:
        return f"{buffer_pkl.name}: {exc}"
    return None


def resume_checkpoint(out_dir: str | Path) -> tuple[tuple[int, Path, Path] | None, list[str]]:
    """The newest intact checkpoint of a run, and what was wrong with the newer ones skipped.

    Returns:
        ``((steps, model zip, replay buffer pkl) or None, [one line per skipped checkpoint])``.
    """
    skipped: list[str] = []
    for ckpt in checkpoints(out_dir):
        damage = checkpoint_damage(ckpt[1], ckpt[2])
        if damage is None:
            return ckpt, skipped
        skipped.append(f"checkpoint at {ckpt[0]} steps is damaged, skipped: {damage}")
    return None, skipped


def evaluated_checkpoints(out_dir: str | Path) -> list[tuple[int, Path, float, float]]:
    """Every checkpoint of a run with a periodic evaluation at its step:
    ``(steps, model zip, success rate, mean reward)``, in step order.

    The evaluations are ``eval/evaluations.npz`` (episodes seeded apart from the training and
    test ones); empty without it or without SB3's ``successes``.
    """
    import numpy as np

    out = Path(out_dir)
    f = out / "eval" / "evaluations.npz"
    if not f.is_file():
        return []
    with np.load(f) as d:
        if "successes" not in d:
            return []
        steps, rewards, succ = d["timesteps"], d["results"], d["successes"]
        rows = []
        for n, r, s in zip(steps, rewards, succ, strict=True):
            z = out / "checkpoints" / f"sac_{int(n)}_steps.zip"
            if z.is_file():
                rows.append((int(n), z, float(np.mean(s)), float(np.mean(r))))
    return sorted(rows, key=lambda t: t[0])


def best_checkpoint(out_dir: str | Path) -> tuple[int, Path, float, float] | None:
    """The checkpoint with the highest evaluation success rate of a run (ties: higher mean
    reward, then the later one): ``(steps, model zip, success rate, mean reward)``.

    Uses the periodic evaluations at the steps where a checkpoint was saved
    (:func:`evaluated_checkpoints`); None without both. SB3's own ``eval/best_model.zip`` is
    the best by mean reward, which can prefer a policy that fails fewer steps' worth of
    reward over one that reaches the target more often. Several checkpoints often tie at
    100% on a few evaluation episodes; :func:`kvd.evaluation.selection.select_checkpoint`
    separates them on more episodes.
    """
    rows = evaluated_checkpoints(out_dir)
    if not rows:
        return None
    return max(rows, key=lambda t: (t[2], t[3], t[0]))


class InitError(ValueError):
    """``init_from`` cannot start the run: no such run's zip, or weights that do not fit."""


class ResumeError(ValueError):
    """``train(resume=True)`` cannot continue the run: no checkpoint, or another config."""


@dataclass(frozen=True)
class TrainResult:
    """What a run left behind.

    Attributes:
        out_dir: Run folder.
        num_timesteps: Steps done in total (including those before a resume).
        resumed_from: Step count of the checkpoint resumed from, or None.
        final_model: Path of the saved final model.
        skipped_checkpoints: Newer checkpoints a resume skipped because they were damaged,
            one line each (also logged as warnings when found).
    """

    out_dir: Path
    num_timesteps: int
    resumed_from: int | None
    final_model: Path
    skipped_checkpoints: tuple[str, ...] = ()


def restore_evaluations(evaluator: Any, npz: Path, upto_step: int, n_envs: int = 1) -> int:
    """Give a resumed run's ``EvalCallback`` the evaluations made before the resume point.

    SB3's callback starts with empty lists and rewrites ``evaluations.npz`` from them at its
    first evaluation, which would drop the whole history before the resume; its
    ``best_mean_reward`` starts at -inf, so that first evaluation would overwrite
    ``best_model.zip`` however poor; and its call counter starts at 0, so the evaluations
    would fall at resume step + k * eval_every. Here the entries up to ``upto_step`` are kept
    (later ones were made by the steps that are lost, and are redone at the same steps),
    ``best_mean_reward`` is the best of the whole file (that is the model in
    ``best_model.zip``) and the counter continues from ``upto_step``. A file whose arrays do
    not line up is moved aside to ``evaluations_before_resume.npz`` with a warning.

    Returns the number of entries kept.
    """
    evaluator.n_calls = upto_step // max(n_envs, 1)
    if not npz.is_file():
        return 0
    import zipfile

    aside = npz.with_name("evaluations_before_resume.npz")
    try:
        with np.load(npz) as f:
            d = {k: np.asarray(f[k]) for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:  # cut short in place
        shutil.move(npz, aside)
        warnings.warn(
            f"{npz} is unreadable ({exc}); moved to {aside}, the evaluations start anew",
            stacklevel=2,
        )
        return 0
    ts = d.get("timesteps", np.zeros(0))
    names = ("results", "ep_lengths", "successes")
    if any(k not in d or len(d[k]) != len(ts) for k in names):
        shutil.move(npz, aside)
        warnings.warn(
            f"{npz}: arrays { ({k: len(d[k]) for k in d}) } do not line up; moved to {aside}, "
            "the evaluations start anew",
            stacklevel=2,
        )
        return 0
    keep = ts <= upto_step
    evaluator.evaluations_timesteps = ts[keep].tolist()
    evaluator.evaluations_results = d["results"][keep].tolist()
    evaluator.evaluations_length = d["ep_lengths"][keep].tolist()
    evaluator.evaluations_successes = d["successes"][keep].tolist()
    if len(ts):
        evaluator.best_mean_reward = float(d["results"].mean(axis=1).max())
    if keep.any():
        evaluator.last_mean_reward = float(d["results"][keep][-1].mean())
    return int(keep.sum())


def train(
    config: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    platform_factory: PlatformFactory | None = None,
    device: str = "cpu",
    extra_callbacks: Sequence[Any] = (),
) -> TrainResult:
    """Train (or resume) one SAC run; files go under ``out_dir``.

    Writes ``config.json``, ``monitor/*.monitor.csv`` (episode reward, length, success),
    TensorBoard logs in ``tb/``, checkpoints (model + replay buffer) in ``checkpoints/``,
    evaluations in ``eval/``, ``final_model.zip`` and, with ``demo_episodes``, ``demos.npz``.

    Args:
        config: The run; on resume the saved ``config.json`` must match it, except
            ``total_steps`` (extend a run) and ``progress``.
        out_dir: Run folder.
        resume: Continue from the newest checkpoint: weights, optimizer, replay buffer, step
            count and the evaluations made up to it (:func:`restore_evaluations`); only the
            steps since that checkpoint are lost.
        platform_factory: Platform builder for tests; None: the sim.
        device: Torch device of SAC, the frozen encoder and the env's networks (a resolved
            string, :func:`kvd.device.resolve_device`); not part of the run's config, so a
            run started on a GPU can be resumed on the CPU and the other way round.
        extra_callbacks: More SB3 callbacks for the run (``kvd reproduce``'s progress file).

    Raises:
        ResumeError: ``resume`` without a checkpoint in ``out_dir``, with a config that
            differs from the saved one (other than ``total_steps``), or with ``total_steps``
            below the newest checkpoint.
        InitError: ``init_from`` weights that do not load or fit, or that lie in ``out_dir``.
    """
    import torch

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    torch.set_num_threads(1)
    out = Path(out_dir)
    if (
        config.init_from is not None
        and not resume
        and out.resolve() in Path(config.init_from).resolve().parents
    ):
        raise InitError(
            f"init_from: {config.init_from} lies in the run folder {out}, which the new run "
            "would overwrite: fine-tune into another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    cfg_file = out / "config.json"
    ckpt, skipped = resume_checkpoint(out) if resume else (None, [])
    for line in skipped:
        logger.warning("--resume: %s", line)
    if resume:
        if ckpt is None and not skipped:
            kept = (
                "; run the same command without --resume to start it: the scripted "
                "demonstrations collected so far (demos.npz) are kept"
                if (out / "demos.npz").exists()
                else ""
            )
            raise ResumeError(
                f"--resume: no checkpoint (model + replay buffer) in {out}/checkpoints{kept}"
            )
        saved = TrainConfig.from_json(cfg_file.read_text())
        same = dataclasses.replace(saved, total_steps=config.total_steps, progress=config.progress)
        if same != config:
            raise ResumeError(
                f"--resume: the run in {out} was started with another config: {saved}"
            )
        if ckpt is None:
            raise ResumeError(
                f"--resume: no intact checkpoint (model + replay buffer) in {out}/checkpoints "
                f"({len(skipped)} damaged: {'; '.join(skipped)})"
            )
        if config.total_steps < ckpt[0]:
            raise ResumeError(
                f"--resume: total_steps={config.total_steps} is below the newest checkpoint "
                f"({ckpt[0]} steps) of the run in {out}: the run is already past it"
            )
    write_text(cfg_file, config.to_json())
    if resume:
        for folder in (out / "checkpoints", out / "eval"):
            for stale in remove_stale_temp_files(folder):
                logger.warning("--resume: removed %s, left by a write that was cut short", stale)
    env = _vec_env(config, out, platform_factory, resume, device)
    if ckpt is not None:
        model, ckpt = _load_checkpoint(out, env, ckpt, skipped, device)
        # New episode draws after the resume point, reproducible from (seed, step).
        env.seed(config.seed + model.num_timesteps)
    else:
        model = make_model(config, env, out, device)
        if config.init_from is not None:
            try:
                init_weights(model, config.init_from, device)
            except InitError:
                env.close()
                raise
            if config.progress:
                ranges = config.init_phantom_seeds or ()
                seeds = ", ".join(f"random:{lo}-{hi}" for lo, hi in ranges) or "no random phantoms"
                print(f"starting weights: {config.init_from} (trained on {seeds})")
        if config.demo_episodes:
            _add_demonstrations(model, config, out, platform_factory, device)
    callbacks: list[Any] = list(extra_callbacks)
    from kvd.agents.callbacks import (
        FitProjectionCallback,
        ProgressCallback,
        ReplayCheckpointCallback,
        SafeEvalCallback,
    )

    callbacks.append(ProgressCallback(config.total_steps, disable=not config.progress))
    if policy_kwargs(config).get("features_extractor_class") is ProjectedFeatures:
        callbacks.append(FitProjectionCallback())
    if config.checkpoint_every:
        callbacks.append(ReplayCheckpointCallback(config.checkpoint_every, out / "checkpoints"))
    if config.eval_every:
        from stable_baselines3.common.vec_env import DummyVecEnv

        eval_env = DummyVecEnv(
            [functools.partial(make_env, config, platform_factory=platform_factory, device=device)]
        )
        eval_env.seed(10_000 + config.seed)  # evaluation episodes differ from training ones
        evaluator = SafeEvalCallback(
            eval_env,
            eval_freq=max(config.eval_every // config.n_envs, 1),
            n_eval_episodes=config.eval_episodes,
            log_path=str(out / "eval"),
            best_model_save_path=str(out / "eval"),
            deterministic=True,
            verbose=0,
        )
        if ckpt is not None:
            npz = out / "eval" / "evaluations.npz"
            restore_evaluations(evaluator, npz, ckpt[0], config.n_envs)
        callbacks.append(evaluator)
    remaining = config.total_steps - model.num_timesteps
    if remaining > 0:
        model.learn(
            remaining,
            callback=callbacks,
            reset_num_timesteps=ckpt is None,
            tb_log_name="sac",
        )
    final = out / "final_model.zip"
    with atomic_write(final) as handle:
        model.save(handle)
    env.close()
    return TrainResult(
        out,
        int(model.num_timesteps),
        None if ckpt is None else ckpt[0],
        final,
        tuple(skipped),
    )


def _add_demonstrations(
    model: Any,
    config: TrainConfig,
    out: Path,
    platform_factory: PlatformFactory | None,
    device: str,
) -> None:
    """Scripted episodes into a new model's replay buffer (``OUT/demos.npz``, collected once:
    a run restarted before its first checkpoint reuses them; a resumed run has them in its
    checkpointed buffer)."""
    from kvd.agents.demos import add_to_replay_buffer, load_or_collect

    demos = load_or_collect(
        out / "demos.npz",
        functools.partial(make_env, config, platform_factory=platform_factory, device=device),
        config.demo_episodes,
        config.seed,
        progress=config.progress,
    )
    n = add_to_replay_buffer(model.replay_buffer, demos, timeout_terminal=config.timeout_terminal)
    if config.progress:
        print(f"replay buffer starts with {n} demonstration transitions ({demos.summary()})")


def _load_checkpoint(
    out: Path, env: Any, ckpt: tuple[int, Path, Path], skipped: list[str], device: str = "cpu"
) -> tuple[Any, tuple[int, Path, Path]]:
    """SAC model and replay buffer of ``ckpt``; a checkpoint that fails to load (damage the
    cheap checks of :func:`checkpoint_damage` missed) is reported in ``skipped`` and the next
    older intact one is tried.

    Raises:
        ResumeError: No checkpoint loads.
    """
    from stable_baselines3 import SAC

    candidates = [c for c in checkpoints(out) if c[0] <= ckpt[0]]
    for steps, model_zip, buffer_pkl in candidates:
        if steps != ckpt[0] and checkpoint_damage(model_zip, buffer_pkl) is not None:
            continue  # already reported by resume_checkpoint
        try:
            model = SAC.load(model_zip, env=env, device=device)
            model.load_replay_buffer(buffer_pkl)
        except Exception as exc:  # SB3 / pickle / torch raise a zoo of errors for broken files
            line = f"checkpoint at {steps} steps does not load, skipped: {exc!r}"
            logger.warning("--resume: %s", line)
            skipped.append(line)
            continue
        return model, (steps, model_zip, buffer_pkl)
    raise ResumeError(f"--resume: no checkpoint in {out}/checkpoints loads: {'; '.join(skipped)}")
