"""The settings of one training run: the env, SAC, and the run itself (what ``kvd train`` takes).

An experiment is a YAML file of a :class:`TrainConfig` (``configs/``); ``kvd train --config FILE``
loads it with dotted overrides (``--sac.learning_rate 1e-4``) and the run folder keeps the
resolved config with its :data:`SCHEMA_VERSION`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from kvd.config.env import EnvConfig
from kvd.config.variants import Variant
from kvd.validation import spec, validate

#: Version of the config layout; files of an older one are migrated when read
#: (:func:`kvd.config.migrate.upgrade`). 1: the flat ``config.json`` of runs before 2026-12-25.
SCHEMA_VERSION = 2

#: SAC keywords that kvd sets itself (from the variant, the run or the env) and a config may not.
MANAGED_SAC_KEYWORDS = (
    "policy",
    "env",
    "seed",
    "device",
    "tensorboard_log",
    "verbose",
    "_init_setup_model",
)


@dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic (stable-baselines3 ``SAC``) and its networks.

    The fields are SB3's keyword arguments of the same names (with kvd's defaults);
    ``kwargs`` passes any other SB3 ``SAC`` keyword through unchanged (``tau``, ``ent_coef``,
    ``target_entropy``, ``use_sde`` ...).

    Attributes:
        learning_rate: Adam learning rate.
        buffer_size: Replay capacity (transitions).
        learning_starts: Random-action steps before learning.
        batch_size: SAC batch.
        train_freq: Env steps between updates.
        gradient_steps: Gradient steps per update.
        gamma: Discount.
        net_arch: Hidden layers of actor and critics.
        timeout_terminal: The step limit ends the episode in SAC's targets (no bootstrapping
            past it; SB3 bootstraps by default, which pays a policy that expects to miss for
            leaving the movement range).
        normalize_features: Standardize the policy's inputs (BatchNorm, pre-trained-CNN
            variants) instead of projecting them.
        feature_projection: Feed the policy the first K principal components of the encoder
            features, fitted when learning starts (pre-trained-CNN variants; 0: off).
        kwargs: Further SB3 ``SAC`` keywords.
    """

    learning_rate: float = spec(3e-4, gt=0, lt=1)
    buffer_size: int = spec(100_000, ge=1, integer=True)
    learning_starts: int = spec(1000, ge=0, integer=True)
    batch_size: int = spec(64, ge=1, integer=True)
    train_freq: int = spec(1, ge=1, integer=True)
    gradient_steps: int = spec(1, ge=1, integer=True)
    gamma: float = spec(0.99, gt=0, le=1)
    net_arch: tuple[int, ...] = spec((256, 256), ge=1, integer=True)
    timeout_terminal: bool = spec(False, choices=(False, True))
    normalize_features: bool = spec(False, choices=(False, True))
    feature_projection: int = spec(128, ge=0, integer=True)
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)
        if self.normalize_features and self.feature_projection:
            raise ValueError(
                "SACConfig: choose normalize_features or feature_projection (set it to 0)"
            )
        if not isinstance(self.kwargs, dict):
            raise ValueError(f"SACConfig.kwargs must be a mapping, got {self.kwargs!r}")
        typed = {f.name for f in dataclasses.fields(self)} - {"kwargs"}
        clash = sorted(set(self.kwargs) & (typed | set(MANAGED_SAC_KEYWORDS)))
        if clash:
            raise ValueError(
                f"SACConfig.kwargs: {clash} are set by their own fields or by kvd, not in kwargs"
            )


@dataclass(frozen=True)
class RunConfig:
    """The run: length, seed, evaluations, checkpoints and what it starts from.

    Attributes:
        steps: Env steps of the whole run (paper: 150k LSA, 300k LCA and BCA).
        seed: Seed of SAC and of the episode draws.
        checkpoint_every: Steps between checkpoints (model + replay buffer); 0: none.
        eval_every: Steps between evaluations during training; 0: none.
        eval_episodes: Episodes per evaluation.
        n_envs: Parallel envs (one process each when > 1).
        demo_episodes: Episodes of the ground-truth scripted controller put into the replay
            buffer before learning starts (sim only); 0: none (the paper's SAC).
        init_from: An SB3 ``.zip`` of another run whose weights start this one (fine-tuning);
            None: fresh weights.
        init_phantom_seeds: The ``Phantom.random`` seed ranges the weights of ``init_from`` were
            trained on; filled from its run when the run starts, and refused by evaluations.
        progress: Show a progress bar.
        device: Torch device (``cpu``, ``cuda``, ``cuda:N``, ``auto``); a run may resume on
            another.
    """

    steps: int = spec(150_000, ge=1, integer=True)
    seed: int = spec(0, ge=0, integer=True)
    checkpoint_every: int = spec(5000, ge=0, integer=True)
    eval_every: int = spec(10_000, ge=0, integer=True)
    eval_episodes: int = spec(5, ge=1, integer=True)
    n_envs: int = spec(1, ge=1, integer=True)
    demo_episodes: int = spec(0, ge=0, integer=True)
    init_from: str | None = None
    init_phantom_seeds: tuple[tuple[int, int], ...] | None = None
    progress: bool = True
    device: str = "cpu"

    def __post_init__(self) -> None:
        validate(self)
        seeds = self.init_phantom_seeds
        if seeds is not None:
            try:
                ranges = tuple(sorted({(int(lo), int(hi)) for lo, hi in seeds}))
            except (TypeError, ValueError):
                ranges = ((0, 0),)
            if any(lo >= hi for lo, hi in ranges):
                raise ValueError(
                    f"RunConfig.init_phantom_seeds must be (low, high) ranges, got {seeds!r}"
                )
            object.__setattr__(self, "init_phantom_seeds", ranges)
            if self.init_from is None and ranges:
                raise ValueError("RunConfig.init_phantom_seeds belongs to init_from")


#: How a run learns: SAC from the reward (the paper), or DAgger from a privileged planner.
ALGORITHMS = ("sac", "dagger")


@dataclass(frozen=True)
class DAggerConfig:
    """Distillation of the privileged lookahead planner (:mod:`kvd.experts.lookahead`) into the
    policy by DAgger (Ross, Gordon and Bagnell 2011): roll the current student out (the
    planner's action taken instead with probability ``beta``, decaying per round), label every
    visited state with the planner's action, aggregate, retrain the student's actor by
    supervised regression on all labels so far; repeat.

    Attributes:
        rounds: Collect-and-retrain rounds (round 0 rolls the planner out alone).
        episodes: Episodes collected per round.
        beta: Probability of executing the planner's action in round 1 (round 0: 1).
        beta_decay: ``beta`` is multiplied by this each round after the first.
        epochs: Passes over the aggregated data per retraining.
        batch_size: Minibatch of the regression.
        learning_rate: Adam learning rate of the regression.
        workers: Processes collecting episodes (one env and planner each; with ``ray``:
            how many Ray tasks run at once at most).
        backend: ``processes`` (this machine) or ``ray`` (one Ray task per two episodes, on
            this machine or the cluster ``ray_address`` names; needs ``pip install -e ".[ray]"``).
        ray_address: Cluster to join (``auto``, ``HOST:PORT``); None: the one ``RAY_ADDRESS``
            names, else a new Ray instance on this machine.
        planner: Settings of the planner (``kvd.experts.lookahead.LookaheadConfig`` fields).
    """

    rounds: int = spec(4, ge=1, le=100, integer=True)
    episodes: int = spec(40, ge=1, le=10_000, integer=True)  # a round's seed stride
    beta: float = spec(0.5, ge=0, le=1)
    beta_decay: float = spec(0.5, ge=0, le=1)
    epochs: int = spec(30, ge=1, integer=True)
    batch_size: int = spec(256, ge=1, integer=True)
    learning_rate: float = spec(1e-3, gt=0, lt=1)
    workers: int = spec(2, ge=1, le=1024, integer=True)
    backend: str = spec("processes", choices=("processes", "ray"))
    ray_address: str | None = None
    planner: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)
        if not isinstance(self.planner, dict):
            raise ValueError(f"DAggerConfig.planner must be a mapping, got {self.planner!r}")

    def beta_of(self, round_index: int) -> float:
        """The probability of executing the planner's action in round ``round_index``."""
        return 1.0 if round_index == 0 else self.beta * self.beta_decay ** (round_index - 1)


#: Run fields that may differ when a run is resumed (``run.steps`` extends it; so does
#: ``dagger.rounds`` a DAgger run).
RESUMABLE_RUN_FIELDS = ("steps", "progress", "device")
#: DAgger fields that may differ when a run is resumed (how many rounds, and where the
#: labels are collected: the labels do not depend on it).
RESUMABLE_DAGGER_FIELDS = ("rounds", "workers", "backend", "ray_address")


@dataclass(frozen=True)
class TrainConfig:
    """One training run: the env it trains in, how it learns, and the run.

    Attributes:
        schema_version: Layout version of the file it was read from (:data:`SCHEMA_VERSION`).
        algorithm: ``sac`` (the paper: SAC from the reward) or ``dagger`` (distil the
            privileged planner into the policy; ``dagger`` settings, the networks of ``sac``).
        env: The env (phantoms, task, observation, knowledge, camera, randomization).
        sac: SAC and its networks (with ``dagger``: the networks and the policy saved).
        run: Steps, seed, evaluations, checkpoints, starting weights, device.
        dagger: The distillation, with ``algorithm: dagger``.
    """

    schema_version: int = SCHEMA_VERSION
    algorithm: str = spec("sac", choices=ALGORITHMS)
    env: EnvConfig = field(default_factory=EnvConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    run: RunConfig = field(default_factory=RunConfig)
    dagger: DAggerConfig = field(default_factory=DAggerConfig)

    def __post_init__(self) -> None:
        if self.schema_version != SCHEMA_VERSION:
            raise ValueError(
                f"TrainConfig.schema_version must be {SCHEMA_VERSION}, got "
                f"{self.schema_version!r} (read older files with kvd.config.load_train_config)"
            )
        validate(self)
        for name, cls in (
            ("env", EnvConfig),
            ("sac", SACConfig),
            ("run", RunConfig),
            ("dagger", DAggerConfig),
        ):
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, cls(**value))
            elif not isinstance(value, cls):
                raise ValueError(f"TrainConfig.{name} must be a {cls.__name__}, got {value!r}")

    @property
    def variant(self) -> Variant:
        """The observation variant's definition (``env.observation.variant``)."""
        return self.env.variant

    @property
    def target(self) -> str:
        """The task's target (``env.task.target``)."""
        return self.env.task.target

    def same_run(self, other: TrainConfig) -> bool:
        """Whether ``other`` describes this run, up to :data:`RESUMABLE_RUN_FIELDS` and
        :data:`RESUMABLE_DAGGER_FIELDS`."""
        keep = {k: getattr(self.run, k) for k in RESUMABLE_RUN_FIELDS}
        keep_dagger = {k: getattr(self.dagger, k) for k in RESUMABLE_DAGGER_FIELDS}
        other = dataclasses.replace(
            other,
            run=dataclasses.replace(other.run, **keep),
            dagger=dataclasses.replace(other.dagger, **keep_dagger),
        )
        return other == self
