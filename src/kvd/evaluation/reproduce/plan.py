"""The plan of a reproduce call: which (target, variant, seed) runs, their configs, their folders.

Every backend runs the same plan into the same layout: ``OUT/TARGET/VARIANT/seed_S/`` is the
``kvd train`` run folder of one run (config, monitor CSV, checkpoints, final model) with its
test episodes in ``test/``. A folder from before seeds, ``OUT/TARGET/VARIANT/`` holding a run
of seed S itself, is still used for seed S (resumed, skipped, tabled).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kvd.agents.run_folder import RunFolder
from kvd.config import SCHEMA_VERSION, ConfigError, TrainConfig, from_dict
from kvd.config.migrate import LEGACY_TRAIN_KEYS, legacy_env
from kvd.config.variants import PAPER_VARIANTS, VARIANT_NAMES
from kvd.constants import TARGETS
from kvd.device import DeviceError, check_device_spec
from kvd.envs.observables import entry_names

# Training budgets of the paper ("Experiments"): env steps per target.
PAPER_STEPS = {"LSA": 150_000, "LCA": 300_000, "BCA": 300_000}
TEST_DIR = "test"  # inside a run folder; "eval/" is the training-time EvalCallback's
BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class ReproduceConfig:
    """The ablation to reproduce, and how to run it.

    Attributes:
        targets: Targets (rows of Table I are grouped by target).
        variants: Ablation variants (``kvd.config.VARIANT_NAMES``; default the paper's five).
        steps_scale: Training budget as a fraction of the paper's (150k LSA, 300k LCA/BCA).
        steps: Training steps of every run (overrides ``steps_scale``); None: scaled budget.
        episodes: Test episodes per run (paper: 20).
        seeds: Training seeds: one run per (target, variant, seed).
        tip: Tip source of the test episodes: ``"oracle"`` or ``"detector"``.
        train_overrides: ``TrainConfig`` settings for every run (e.g. tiny nets in tests), by
            dotted path (``"sac.batch_size"``, ``"env.task.max_episode_steps"``) or by the
            flat names of schema 1 (``"batch_size"``, ``"obs_size_px"``, ``"env": {flat env
            fields or sections}``): :func:`nested_overrides`.
        baseline_overrides: The same for the baseline only (its CnnPolicy on raw frames costs
            far more per gradient step: batch, train_freq, obs size ...).
        probe_steps: Env steps of the speed probe per variant before the up-front estimate
            (half without, half with gradient updates); 0 skips the probe. The first steps
            carry one-off costs (segmentation, encoder tracing), so a short probe overestimates.
        progress: Show tqdm bars while training and testing (one local run at a time only).
        jobs: Local backend: runs trained and tested at once, each in its own process with
            one thread (at most the CPU cores).
        poll_s: Seconds between the status lines (running / done / failed, remaining time).
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` for every run; resolved where the run
            executes (a Ray worker's GPU, not the driver's).
        backend: ``"local"`` (this machine: in-process, or ``jobs`` processes) or ``"ray"``
            (one Ray task per run, on the cluster at ``ray_address``).
        ray_address: Ray cluster to join (``"auto"``: the one ``ray start`` began on this
            machine; ``"HOST:PORT"``); None: the one ``RAY_ADDRESS`` names, else a new Ray
            instance on this machine.
        cpus_per_run: Ray: CPUs a run reserves (a run itself uses one torch thread).
        gpus_per_run: Ray: GPUs a run reserves (fractions share a GPU between runs).
        max_retries: Ray: times a run whose worker or node died is started again (it
            resumes from its last checkpoint); errors raised by the run are not retried.
    """

    targets: tuple[str, ...] = TARGETS
    variants: tuple[str, ...] = PAPER_VARIANTS
    steps_scale: float = 1.0
    steps: int | None = None
    episodes: int = 20
    seeds: tuple[int, ...] = (0,)
    tip: str = "oracle"
    train_overrides: dict[str, Any] = field(default_factory=dict)
    baseline_overrides: dict[str, Any] = field(default_factory=dict)
    probe_steps: int = 200
    progress: bool = True
    jobs: int = 1
    poll_s: float = 60.0
    device: str = "cpu"
    backend: str = "local"
    ray_address: str | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    max_retries: int = 3

    def __post_init__(self) -> None:
        bad = [t for t in self.targets if t not in TARGETS]
        if not self.targets or bad:
            raise ValueError(f"ReproduceConfig.targets must be some of {TARGETS}, got {bad}")
        bad = [v for v in self.variants if v not in VARIANT_NAMES]
        if not self.variants or bad:
            raise ValueError(f"ReproduceConfig.variants must be some of {VARIANT_NAMES}, got {bad}")
        if not (math.isfinite(self.steps_scale) and 0 < self.steps_scale <= 10):
            raise ValueError(
                f"ReproduceConfig.steps_scale must be in (0, 10], got {self.steps_scale!r}"
            )
        if self.steps is not None and not (isinstance(self.steps, int) and self.steps >= 1):
            raise ValueError(f"ReproduceConfig.steps must be an int >= 1, got {self.steps!r}")
        if not (isinstance(self.episodes, int) and 1 <= self.episodes <= 10_000):
            raise ValueError(
                f"ReproduceConfig.episodes must be an int in [1, 10000], got {self.episodes!r}"
            )
        seeds = self.seeds
        if (
            not seeds
            or not all(isinstance(s, int) and s >= 0 for s in seeds)
            or len(set(seeds)) != len(seeds)
        ):
            raise ValueError(f"ReproduceConfig.seeds must be distinct ints >= 0, got {seeds!r}")
        if self.tip not in ("oracle", "detector"):
            raise ValueError(
                f"ReproduceConfig.tip must be 'oracle' or 'detector', got {self.tip!r}"
            )
        if not (isinstance(self.probe_steps, int) and 0 <= self.probe_steps <= 10_000):
            raise ValueError(
                f"ReproduceConfig.probe_steps must be an int in [0, 10000], got {self.probe_steps!r}"
            )
        if not (isinstance(self.jobs, int) and 1 <= self.jobs <= 64):
            raise ValueError(f"ReproduceConfig.jobs must be an int in [1, 64], got {self.jobs!r}")
        if not (math.isfinite(self.poll_s) and self.poll_s > 0):
            raise ValueError(f"ReproduceConfig.poll_s must be > 0, got {self.poll_s!r}")
        try:
            check_device_spec(self.device)
        except DeviceError as exc:
            raise ValueError(f"ReproduceConfig.{exc}") from exc
        if self.backend not in BACKENDS:
            raise ValueError(
                f"ReproduceConfig.backend must be one of {BACKENDS}, got {self.backend!r}"
            )
        if self.backend == "ray" and self.jobs != 1:
            raise ValueError(
                "ReproduceConfig.jobs is for backend 'local'; with backend 'ray', the cluster's "
                "resources and cpus_per_run / gpus_per_run set how many run at once"
            )
        if self.backend != "ray" and self.ray_address is not None:
            raise ValueError("ReproduceConfig.ray_address needs backend 'ray'")
        if not (math.isfinite(self.cpus_per_run) and 0 < self.cpus_per_run <= 1024):
            raise ValueError(
                f"ReproduceConfig.cpus_per_run must be in (0, 1024], got {self.cpus_per_run!r}"
            )
        if not (math.isfinite(self.gpus_per_run) and 0 <= self.gpus_per_run <= 64):
            raise ValueError(
                f"ReproduceConfig.gpus_per_run must be in [0, 64], got {self.gpus_per_run!r}"
            )
        if self.gpus_per_run and self.backend != "ray":
            raise ValueError("ReproduceConfig.gpus_per_run needs backend 'ray' (local: --device)")
        if self.gpus_per_run and self.device == "cpu":
            raise ValueError(
                "ReproduceConfig: gpus_per_run > 0 with device 'cpu' reserves GPUs no run uses; "
                "set device to 'cuda' or 'auto'"
            )
        if not (isinstance(self.max_retries, int) and 0 <= self.max_retries <= 100):
            raise ValueError(
                f"ReproduceConfig.max_retries must be an int in [0, 100], got {self.max_retries!r}"
            )
        for what, overrides in (
            ("train_overrides", self.train_overrides),
            ("baseline_overrides", self.baseline_overrides),
        ):
            try:
                nested = nested_overrides(overrides)
            except ValueError as exc:
                raise ValueError(f"ReproduceConfig.{what}: {exc}") from None
            for path in _PLAN_SETS:
                if _get(nested, path) is not _MISSING:
                    name = ".".join(path)
                    raise ValueError(
                        f"ReproduceConfig.{what} must not set {name!r} (the plan does)"
                    )
        for variant in dict.fromkeys((self.variants[0], *self.variants)):
            if variant == "baseline" or variant == self.variants[0]:
                self.train_config(self.targets[0], variant)  # overrides that do not validate

    def total_steps(self, target: str) -> int:
        """Training steps of a run on ``target``."""
        if self.steps is not None:
            return self.steps
        return max(int(round(PAPER_STEPS[target] * self.steps_scale)), 1)

    def train_config(self, target: str, variant: str, seed: int | None = None) -> TrainConfig:
        """The ``TrainConfig`` of one (target, variant, seed) run (seed None: the first).

        Raises:
            ValueError: The overrides do not make a valid config (the message names the setting).
        """
        data: dict[str, Any] = {"schema_version": SCHEMA_VERSION}
        merge(data, nested_overrides(self.train_overrides))
        if variant == "baseline":
            merge(data, nested_overrides(self.baseline_overrides))
        merge(
            data,
            {
                "env": {"task": {"target": target}, "observation": {"variant": variant}},
                "run": {
                    "steps": self.total_steps(target),
                    "seed": self.seeds[0] if seed is None else seed,
                    "progress": self.progress and self.jobs == 1 and self.backend == "local",
                },
            },
        )
        try:
            return from_dict(TrainConfig, data)
        except ConfigError as exc:
            raise ValueError(f"ReproduceConfig: {target} {variant}: {exc}") from None


# The settings the plan gives every run itself (overrides may not).
_PLAN_SETS = (
    ("env", "task", "target"),
    ("env", "observation", "variant"),
    ("run", "steps"),
    ("run", "seed"),
)
_MISSING = object()


def _get(data: Mapping[str, Any], path: tuple[str, ...]) -> Any:
    node: Any = data
    for part in path:
        if not isinstance(node, Mapping) or part not in node:
            return _MISSING
        node = node[part]
    return node


def merge(into: dict[str, Any], more: Mapping[str, Any]) -> dict[str, Any]:
    """Merge the nested dict ``more`` into ``into`` (in place, ``more`` wins; returns ``into``)."""
    for key, value in more.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            merge(into[key], value)
        else:
            into[key] = copy.deepcopy(dict(value) if isinstance(value, Mapping) else value)
    return into


def nested_overrides(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``TrainConfig`` settings as the nested dict of the config's plain data.

    A key is a dotted path (``"sac.batch_size"``, ``"env.task.max_episode_steps"``), a section
    (``"sac": {...}``), or a flat name of schema 1 (``"batch_size"``, ``"total_steps"``:
    :data:`kvd.config.migrate.LEGACY_TRAIN_KEYS`; ``"obs_size_px"``: the observation's width
    and height; ``"env"``: a dict of flat env fields of schema 1 or of env sections).

    Raises:
        ValueError: A key that is none of these.
    """
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        if key == "env" and isinstance(value, Mapping):
            merge(out, {"env": _env_overrides(value)})
        elif key in ("sac", "run") and isinstance(value, Mapping):
            merge(out, {key: dict(value)})
        elif key == "obs_size_px":
            merge(out, {"env": {"observation": {"width_px": value, "height_px": value}}})
        elif key in LEGACY_TRAIN_KEYS or "." in key:
            path = LEGACY_TRAIN_KEYS[key] if key in LEGACY_TRAIN_KEYS else tuple(key.split("."))
            node = out
            for part in path[:-1]:
                node = node.setdefault(part, {})
            node[path[-1]] = copy.deepcopy(value)
        else:
            raise ValueError(
                f"unknown setting {key!r}: give a dotted path (sac.batch_size, "
                "env.task.target ...) or a schema-1 TrainConfig field"
            )
    return out


def _env_overrides(env: Mapping[str, Any]) -> dict[str, Any]:
    """Env settings, flat schema-1 fields (``max_episode_steps``, ``state_heading`` ...) or
    sections (``task: {...}``), as env sections."""
    sections = {"phantoms", "task", "observation", "knowledge", "camera", "randomization"}
    nested = {k: v for k, v in env.items() if k in sections}
    flat = {k: v for k, v in env.items() if k not in sections}
    out = legacy_env(flat, "kvd") if flat else {}  # raises on an unknown field
    out.get("observation", {}).pop("variant", None)  # the run's own variant decides
    if not out.get("observation"):
        out.pop("observation", None)
    return merge(out, {k: dict(v) if isinstance(v, Mapping) else v for k, v in nested.items()})


def saved_config(run_dir: Path) -> TrainConfig | None:
    """The ``TrainConfig`` of the run in ``run_dir`` (``config.yaml``, or an older
    ``config.json``), or None."""
    folder = RunFolder(run_dir)
    return folder.read_config() if folder.has_config() else None


def _saved_seed(run_dir: Path) -> int | None:
    try:
        return RunFolder(run_dir).read_config().run.seed
    except (OSError, ValueError):  # no config, or one that does not read (ConfigError)
        return None


def run_folder(out: Path, target: str, variant: str, seed: int) -> Path:
    """Where the run of (target, variant, seed) lives under ``out``: ``TARGET/VARIANT/seed_S``,
    or ``TARGET/VARIANT`` when that folder holds a run of this seed from before seeds."""
    cell = Path(out) / target / variant
    return cell if _saved_seed(cell) == seed else cell / f"seed_{seed}"


def training_state(run_dir: Path, config: Any) -> str:
    """``"done"`` (final model of this very config), ``"resume"`` (a checkpoint to continue
    from) or ``"fresh"`` (nothing usable yet).

    Raises:
        ValueError: The folder holds a finished run of another config and no checkpoint to
            extend it from (choose another output folder).
    """
    folder = RunFolder(run_dir)
    saved = saved_config(run_dir)
    final = folder.final_model
    if saved is not None and final.is_file():
        # How the run was shown and where it ran do not change what it trained.
        keep = {"progress": config.run.progress, "device": config.run.device}
        if dataclasses.replace(saved, run=dataclasses.replace(saved.run, **keep)) == config:
            return "done"
    if folder.latest_checkpoint() is not None:
        return "resume"
    if final.is_file():
        raise ValueError(
            f"{run_dir} holds a finished run of another config and no checkpoint to extend it "
            f"from: {saved}; use another --out"
        )
    return "fresh"


def is_tested(test_dir: Path, run_dir: Path, episodes: int, tip: str) -> bool:
    """Whether ``test_dir`` holds a test of the run's current final model with these settings."""
    f, model = test_dir / "metrics.json", RunFolder(run_dir).final_model
    if not (f.is_file() and model.is_file()) or f.stat().st_mtime < model.stat().st_mtime:
        return False
    saved = json.loads(f.read_text(encoding="utf-8"))
    meta = saved.get("meta", {})
    tested = meta.get("model_path")
    return (
        tested is not None
        and Path(tested).resolve() == model.resolve()
        and meta.get("tip") == tip
        and saved.get("n_episodes") == episodes
    )


@dataclass(frozen=True, eq=False)  # hashed by identity: its TrainConfig holds dicts
class RunSpec:
    """One run of the plan, as the driver sees it before anything starts.

    Attributes:
        index: 1-based position in the plan.
        total: Runs in the plan.
        target: Target.
        variant: Variant.
        seed: Training seed.
        config: Its ``TrainConfig``.
        run_dir: Its run folder (absolute).
        state: :func:`training_state` at plan time (a worker checks again when it starts).
        tested: Whether its test is already there.
    """

    index: int
    total: int
    target: str
    variant: str
    seed: int
    config: TrainConfig
    run_dir: Path
    state: str
    tested: bool

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.target, self.variant, self.seed)

    @property
    def name(self) -> str:
        return f"{self.target} {self.variant} seed {self.seed}"

    @property
    def tag(self) -> str:
        return f"[{self.index}/{self.total}] {self.name}"

    @property
    def finished(self) -> bool:
        """Trained and tested: nothing to run."""
        return self.state == "done" and self.tested


def make_plan(config: ReproduceConfig, out: Path) -> list[RunSpec]:
    """Every (target, variant, seed) run of ``config`` under ``out``, in table order
    (target, then variant, then seed).

    Raises:
        ValueError: A run folder holds a finished run of another config.
    """
    keys = [(t, v, s) for t in config.targets for v in config.variants for s in config.seeds]
    plan = []
    for i, (t, v, s) in enumerate(keys, 1):
        cfg = config.train_config(t, v, s)
        run_dir = run_folder(out, t, v, s)
        state = training_state(run_dir, cfg)
        tested = state == "done" and is_tested(
            run_dir / TEST_DIR, run_dir, config.episodes, config.tip
        )
        plan.append(RunSpec(i, len(keys), t, v, s, cfg, run_dir, state, tested))
    return plan


def describe_training(config: TrainConfig) -> str:
    """One line saying how a run was sized (policy, input, batch, update ratio, buffer)."""
    v, obs, sac = config.variant, config.env.observation, config.sac
    n_state = len(entry_names(obs.state_features)) * obs.state_history
    w, h = obs.size_px
    state = f" + {n_state}-entry knowledge state" if v.knowledge_state else ""
    if not v.image:
        net, inputs = "knowledge state vector, no image", f"{n_state} entries"
    elif v.pretrained_cnn:
        norm = ", inputs standardized" if sac.normalize_features else ""
        if sac.feature_projection:
            norm = f", first {sac.feature_projection} principal components"
        net, inputs = f"frozen {obs.encoder}{norm}", f"{w}x{h}x3{state}"
    else:
        net, inputs = "NatureCNN on raw frames", f"{w}x{h}x3"
    return (
        f"{v.name}: SB3 {v.policy} ({net}), {config.run.steps} steps on "
        f"{config.target}, input {inputs}, batch {sac.batch_size}, "
        f"{sac.gradient_steps} gradient step(s) per {sac.train_freq} env step(s), "
        f"buffer {sac.buffer_size}, learning starts {sac.learning_starts}, "
        f"net {list(sac.net_arch)}"
    )
