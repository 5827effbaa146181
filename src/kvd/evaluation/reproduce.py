"""The paper's experiments in one call: train and test every (target, variant), table, figures."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kvd.agents.variants import ALL_VARIANT_NAMES, VARIANT_NAMES
from kvd.atomic import write_json, write_text
from kvd.evaluation.metrics import episode_metrics, summarize
from kvd.evaluation.plots import load_monitor, plot_training_curves, plot_trajectories
from kvd.evaluation.rollout import PlatformTap, Trajectory, to_jsonable
from kvd.evaluation.tables import ablation_table, metrics_table

TARGETS = ("LSA", "LCA", "BCA")
# Training budgets of the paper ("Experiments"): env steps per target.
PAPER_STEPS = {"LSA": 150_000, "LCA": 300_000, "BCA": 300_000}
TEST_DIR = "test"  # inside a run folder; "eval/" is the training-time EvalCallback's

PlatformFactory = Callable[[], Any]


def _log(msg: str) -> None:
    print(msg, file=sys.stdout, flush=True)


# ----------------------------------------------------------------------------- evaluation


#: The shipped tip detector is accurate (~1 px) on full-resolution 2448x2048 frames; on
#: 1224 px frames it now and then jumps to other wire features, below ~800 px it misses.
DETECTOR_FRAME_PX = (2448, 2048)


def _sim_platform(env_cfg: Any, tip: str = "oracle") -> Any:
    """The sim platform a policy trained on: the env config's phantom, camera and range
    (rendered at least at the detector's frame size when the detector finds the tip)."""
    from kvd.phantom import Phantom
    from kvd.sim import SimPlatform

    w, h = env_cfg.render_width_px, env_cfg.render_height_px
    if tip == "detector" and w < DETECTOR_FRAME_PX[0]:
        w, h = DETECTOR_FRAME_PX
    camera = env_cfg.camera(w, h)
    return SimPlatform(Phantom.named(env_cfg.phantom), camera=camera, limits=env_cfg.limits)


def evaluate_policy(
    policy_path: str | Path,
    out_dir: str | Path,
    *,
    target: str | None = None,
    episodes: int = 20,
    tip: str = "oracle",
    first_seed: int = 0,
    platform_factory: PlatformFactory | None = None,
    progress: bool = True,
    binned_noise: bool | None = None,
    segmenter: str = "oracle",
) -> dict[str, Any]:
    """Test a trained policy: ``episodes`` deterministic episodes with reset seeds
    ``first_seed .. first_seed + episodes - 1`` on the platform it trained on.

    Writes under ``out_dir``: ``metrics.json`` (summary, per-episode metrics, meta),
    ``metrics.md`` (markdown table), ``trajectories/episode_NNN.json`` and ``background.png``
    (the first camera frame, for the trajectory figure).

    Args:
        policy_path: ``kvd train`` run folder or model zip.
        out_dir: Output folder.
        target: ``LSA``/``LCA``/``BCA``; None: the policy's training target.
        episodes: Test episodes (paper: 20).
        tip: ``"oracle"`` (sim ground truth, fast) or ``"detector"`` (YOLOv8 + tracker).
        first_seed: Reset seed of the first episode.
        platform_factory: Builds the platform (tests: a fake); None: the sim of the policy's
            env config (phantom, camera size, movement range).
        progress: Show a tqdm bar over the episodes.
        binned_noise: Sim camera noise binned from the full-resolution sensor
            (``NavEnvConfig.binned_noise``) or not; None: as the policy trained.
        segmenter: ``"oracle"`` (the sim's lumen mask) or ``"frunet"`` (the shipped FR-UNet).

    Returns:
        The summary written to ``metrics.json``.

    Raises:
        ValueError: Bad ``tip``/``episodes``/``segmenter``/target, or an any-target policy
            evaluated without ``target``.
    """
    from tqdm import tqdm

    from kvd.evaluation.rollout import load_policy, make_run_env, run_episode

    if tip not in ("oracle", "detector"):
        raise ValueError(f"evaluate_policy: tip must be 'oracle' or 'detector', got {tip!r}")
    if segmenter not in ("oracle", "frunet"):
        raise ValueError(
            f"evaluate_policy: segmenter must be 'oracle' or 'frunet', got {segmenter!r}"
        )
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"evaluate_policy: episodes must be an int >= 1, got {episodes!r}")
    policy = load_policy(policy_path)
    tc = policy.config
    target = target or (tc.target if tc.target in TARGETS else None)
    if target not in TARGETS:
        raise ValueError(
            f"evaluate_policy: target must be one of {TARGETS}, got {target!r} (an any-target "
            "policy needs a target)"
        )
    env_cfg = tc.env_config()
    if binned_noise is not None:
        env_cfg = dataclasses.replace(env_cfg, binned_noise=binned_noise)
    platform = platform_factory() if platform_factory is not None else _sim_platform(env_cfg, tip)
    tap = PlatformTap(platform)
    seg_weights = None
    if segmenter == "frunet":
        from kvd.perception.segmentation.infer import DEFAULT_WEIGHTS

        seg_weights = str(DEFAULT_WEIGHTS)
    env = make_run_env(policy, tap, target=target, tip_source=tip, segmenter_weights=seg_weights)
    out = Path(out_dir)
    (out / "trajectories").mkdir(parents=True, exist_ok=True)
    meta = {
        "policy": str(policy_path),
        "model_path": str(policy.model_path),
        "num_timesteps": int(policy.model.num_timesteps),
        "variant": tc.variant,
        "trained_target": tc.target,
        "target": target,
        "tip": tip,
        "segmenter": segmenter,
        "binned_noise": env_cfg.binned_noise,
        "seeds": [first_seed, first_seed + episodes - 1],
    }

    def save_background(traj: Trajectory, frame: np.ndarray | None) -> None:
        if frame is not None and not (out / "background.png").exists():
            import cv2

            cv2.imwrite(str(out / "background.png"), frame)

    trajs: list[Trajectory] = []
    bar = tqdm(range(episodes), desc=f"test {tc.variant} {target}", disable=not progress)
    try:
        for i in bar:
            seed = first_seed + i
            traj = run_episode(
                env, policy, seed=seed, on_reset=save_background, meta={**meta, "seed": seed}
            )
            traj.save(out / "trajectories" / f"episode_{i:03d}.json")
            trajs.append(traj)
            bar.set_postfix(reached=f"{sum(t.success for t in trajs)}/{len(trajs)}")
    finally:
        env.close()
    summary = summarize([episode_metrics(t) for t in trajs])
    summary["meta"] = meta
    write_json(out / "metrics.json", to_jsonable(summary), indent=1)
    title = f"# {tc.variant} on {target} ({tip} tip, {episodes} episodes)\n\n"
    write_text(out / "metrics.md", title + metrics_table(summary))
    return summary


def load_trajectories(test_dir: str | Path) -> list[Trajectory]:
    """The episodes an evaluation wrote (``trajectories/episode_*.json``), in order."""
    files = sorted((Path(test_dir) / "trajectories").glob("episode_*.json"))
    return [Trajectory.load(f) for f in files]


# ----------------------------------------------------------------------------- reproduce


@dataclass(frozen=True)
class ReproduceConfig:
    """The ablation to reproduce.

    Attributes:
        targets: Targets (rows of Table I are grouped by target).
        variants: Ablation variants (``kvd.agents.VARIANT_NAMES``).
        steps_scale: Training budget as a fraction of the paper's (150k LSA, 300k LCA/BCA).
        steps: Training steps of every run (overrides ``steps_scale``); None: scaled budget.
        episodes: Test episodes per (target, variant) (paper: 20).
        seed: Training seed of every run.
        tip: Tip source of the test episodes: ``"oracle"`` or ``"detector"``.
        train_overrides: ``TrainConfig`` fields for every run (e.g. tiny nets in tests).
        baseline_overrides: ``TrainConfig`` fields for the baseline only (its CnnPolicy on raw
            frames costs far more per gradient step: batch, train_freq, obs size ...).
        probe_steps: Env steps of the speed probe per variant before the up-front estimate
            (half without, half with gradient updates); 0 skips the probe. The first steps
            carry one-off costs (segmentation, encoder tracing): 40 steps estimated 5h40m
            for what 200 put at 2h34m.
        progress: Show tqdm bars while training and testing (one run at a time only).
        jobs: Runs trained and tested at once, each in its own process with one thread
            (on this 2-core machine: 2). With more than one, the tqdm bars are replaced by a
            progress line per running run every ``poll_s`` seconds.
        poll_s: Seconds between those progress lines.
    """

    targets: tuple[str, ...] = TARGETS
    variants: tuple[str, ...] = VARIANT_NAMES
    steps_scale: float = 1.0
    steps: int | None = None
    episodes: int = 20
    seed: int = 0
    tip: str = "oracle"
    train_overrides: dict[str, Any] = field(default_factory=dict)
    baseline_overrides: dict[str, Any] = field(default_factory=dict)
    probe_steps: int = 200
    progress: bool = True
    jobs: int = 1
    poll_s: float = 60.0

    def __post_init__(self) -> None:
        bad = [t for t in self.targets if t not in TARGETS]
        if not self.targets or bad:
            raise ValueError(f"ReproduceConfig.targets must be some of {TARGETS}, got {bad}")
        bad = [v for v in self.variants if v not in ALL_VARIANT_NAMES]
        if not self.variants or bad:
            raise ValueError(
                f"ReproduceConfig.variants must be some of {ALL_VARIANT_NAMES}, got {bad}"
            )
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
        for name in ("target", "variant", "total_steps"):
            if name in self.train_overrides or name in self.baseline_overrides:
                raise ValueError(f"ReproduceConfig overrides must not set {name!r}")

    def total_steps(self, target: str) -> int:
        """Training steps of a run on ``target``."""
        if self.steps is not None:
            return self.steps
        return max(int(round(PAPER_STEPS[target] * self.steps_scale)), 1)

    def train_config(self, target: str, variant: str) -> Any:
        """The ``TrainConfig`` of one (target, variant) run."""
        from kvd.agents.sac import TrainConfig

        extra = self.baseline_overrides if variant == "baseline" else {}
        return TrainConfig(
            target=target,
            variant=variant,
            total_steps=self.total_steps(target),
            seed=self.seed,
            progress=self.progress and self.jobs == 1,
            **{**self.train_overrides, **extra},
        )


def describe_training(config: Any) -> str:
    """One line saying how a run was sized (policy, input, batch, update ratio, buffer)."""
    from kvd.agents.sac import VARIANTS

    v = VARIANTS[config.variant]
    side = config.obs_size_px or v.obs_size_px
    from kvd.envs import STATE_FEATURES

    state = f" + {len(STATE_FEATURES)}-entry knowledge state" if v.knowledge_state else ""
    if not v.image:
        net, inputs = "knowledge state vector, no image", f"{len(STATE_FEATURES)} entries"
    elif v.pretrained_cnn:
        norm = ", inputs standardized" if config.normalize_features else ""
        if config.feature_projection:
            norm = f", first {config.feature_projection} principal components"
        net, inputs = f"frozen {config.encoder}{norm}", f"{side}x{side}x3{state}"
    else:
        net, inputs = "NatureCNN on raw frames", f"{side}x{side}x3"
    return (
        f"{config.variant}: SB3 {v.policy} ({net}), {config.total_steps} steps on "
        f"{config.target}, input {inputs}, batch {config.batch_size}, "
        f"{config.gradient_steps} gradient step(s) per {config.train_freq} env step(s), "
        f"buffer {config.buffer_size}, learning starts {config.learning_starts}, "
        f"net {list(config.net_arch)}"
    )


@dataclass(frozen=True)
class SpeedProbe:
    """Measured cost of one env step before learning starts and with updates, seconds."""

    env_step_s: float
    train_step_s: float

    def estimate_s(self, done: int, total: int, learning_starts: int) -> float:
        """Seconds to train from step ``done`` to ``total``."""
        collect = max(min(learning_starts, total) - done, 0)
        learn = max(total - max(done, learning_starts), 0)
        return collect * self.env_step_s + (learn * self.train_step_s if learn else 0.0)


def probe_speed(
    config: Any, steps: int, platform_factory: PlatformFactory | None = None
) -> SpeedProbe:
    """Time ``steps // 2`` random-action env steps, then ``steps // 2`` steps with the run's
    update schedule (batch, train_freq, gradient_steps), on a throw-away model."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from kvd.agents.sac import make_env, make_model

    half = max(steps // 2, 1)
    n_learn = max(half, 3 * config.train_freq)  # at least a few updates
    probe = dataclasses.replace(
        config,
        learning_starts=half,
        buffer_size=max(half + n_learn + 1, 64),
        checkpoint_every=0,
        eval_every=0,
        progress=False,
    )
    env = DummyVecEnv([functools.partial(make_env, probe, platform_factory=platform_factory)])
    try:
        with tempfile.TemporaryDirectory() as tmp:
            model = make_model(probe, env, Path(tmp))
            model.tensorboard_log = None
            t0 = time.perf_counter()
            model.learn(half)
            t1 = time.perf_counter()
            model.learn(n_learn, reset_num_timesteps=False)
            t2 = time.perf_counter()
    finally:
        env.close()
    return SpeedProbe((t1 - t0) / half, (t2 - t1) / n_learn)


def _fmt_s(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    h, rem = divmod(int(round(seconds)), 3600)
    return f"{h}h{rem // 60:02d}m" if h else f"{rem // 60}m{rem % 60:02d}s"


def _saved_config(run_dir: Path) -> Any:
    from kvd.agents.sac import TrainConfig

    f = run_dir / "config.json"
    return TrainConfig.from_json(f.read_text(encoding="utf-8")) if f.is_file() else None


def training_state(run_dir: Path, config: Any) -> str:
    """``"done"`` (final model of this very config), ``"resume"`` (a checkpoint to continue
    from) or ``"fresh"`` (nothing usable yet).

    Raises:
        ValueError: The folder holds a finished run of another config and no checkpoint to
            extend it from (choose another output folder).
    """
    from kvd.agents.sac import latest_checkpoint

    saved = _saved_config(run_dir)
    final = run_dir / "final_model.zip"
    if saved is not None and final.is_file():
        if dataclasses.replace(saved, progress=config.progress) == config:
            return "done"
    if latest_checkpoint(run_dir) is not None:
        return "resume"
    if final.is_file():
        raise ValueError(
            f"{run_dir} holds a finished run of another config and no checkpoint to extend it "
            f"from: {saved}; use another --out"
        )
    return "fresh"


def _tested(test_dir: Path, run_dir: Path, episodes: int, tip: str) -> bool:
    """Whether ``test_dir`` holds a test of the run's current final model with these settings."""
    f, model = test_dir / "metrics.json", run_dir / "final_model.zip"
    if not (f.is_file() and model.is_file()) or f.stat().st_mtime < model.stat().st_mtime:
        return False
    saved = json.loads(f.read_text(encoding="utf-8"))
    meta = saved.get("meta", {})
    return (
        meta.get("model_path") == str(model)
        and meta.get("tip") == tip
        and saved.get("n_episodes") == episodes
    )


@dataclass
class ReproduceResult:
    """What :func:`reproduce` did and wrote.

    Attributes:
        trained: ``(target, variant)`` runs trained (or resumed) by this call.
        skipped_training: Runs already trained.
        tested: Runs tested by this call.
        skipped_testing: Runs already tested with the same model and settings.
        files: Table and figures written.
        steps_per_s: Measured training speed of the runs trained here.
    """

    trained: list[tuple[str, str]] = field(default_factory=list)
    skipped_training: list[tuple[str, str]] = field(default_factory=list)
    tested: list[tuple[str, str]] = field(default_factory=list)
    skipped_testing: list[tuple[str, str]] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    steps_per_s: dict[tuple[str, str], float] = field(default_factory=dict)


def makespan(seconds: list[float], jobs: int) -> float:
    """Wall time of runs of these durations on ``jobs`` workers, longest first to the least
    loaded worker (what :func:`reproduce` does, in its order, is close to this)."""
    load = [0.0] * max(jobs, 1)
    for d in sorted(seconds, reverse=True):
        load[load.index(min(load))] += d
    return max(load)


@dataclass
class _Job:
    """Train (unless done) and test (unless tested) one (target, variant); picklable."""

    tag: str
    target: str
    config: Any
    state: str
    run_dir: Path
    episodes: int
    tip: str
    progress: bool
    platform_factory: PlatformFactory | None

    def __call__(self) -> dict[str, Any]:
        from kvd.agents.sac import latest_checkpoint, train

        cfg, run_dir = self.config, self.run_dir
        r: dict[str, Any] = {"trained": False, "rate": 0.0, "dt": 0.0, "done": 0, "summary": None}
        if self.state == "done":
            _log(f"{self.tag}: trained ({cfg.total_steps} steps), skipping training")
        else:
            ck = latest_checkpoint(run_dir) if self.state == "resume" else None
            done = ck[0] if ck else 0
            _log(
                f"{self.tag}: training {cfg.total_steps} steps"
                + (f" (resuming from {done})" if ck else "")
                + f" -> {run_dir}"
            )
            t0 = time.perf_counter()
            train(cfg, run_dir, resume=ck is not None, platform_factory=self.platform_factory)
            dt = time.perf_counter() - t0
            rate = (cfg.total_steps - done) / max(dt, 1e-9)
            r.update(trained=True, rate=rate, dt=dt, done=done)
        test_dir = run_dir / TEST_DIR
        if _tested(test_dir, run_dir, self.episodes, self.tip):
            _log(f"{self.tag}: tested ({self.episodes} episodes), skipping testing")
            return r
        _log(f"{self.tag}: testing {self.episodes} episodes ({self.tip} tip) -> {test_dir}")
        r["summary"] = evaluate_policy(
            run_dir / "final_model.zip",
            test_dir,
            target=self.target,
            episodes=self.episodes,
            tip=self.tip,
            platform_factory=self.platform_factory,
            progress=self.progress,
        )
        return r


def _worker_init() -> None:
    import os

    # One thread per worker, set before torch or numba start their pools (FINDINGS.md).
    for k, v in (("OMP_NUM_THREADS", "1"), ("OMP_WAIT_POLICY", "PASSIVE")):
        os.environ.setdefault(k, v)
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def _steps_logged(run_dir: Path) -> int:
    """Env steps of the finished training episodes in a run's monitor CSVs (progress lines)."""
    total = 0
    for f in (run_dir / "monitor").glob("*.monitor.csv"):
        try:
            lines = f.read_text(encoding="utf-8").splitlines()[2:]
            total += sum(int(line.split(",")[1]) for line in lines if line)
        except (OSError, ValueError, IndexError):
            continue
    return total


def _started_since(job: _Job, wall: float) -> bool:
    f = job.run_dir / "config.json"
    return job.state != "done" and f.is_file() and f.stat().st_mtime >= wall


def _run_parallel(
    jobs: list[_Job], n: int, poll_s: float, record: Callable[[str, str, str, dict], None]
) -> None:
    """Run the jobs ``n`` at a time in spawned processes; log progress every ``poll_s``."""
    import concurrent.futures as cf
    import multiprocessing as mp

    t0, wall0 = time.perf_counter(), time.time()
    with cf.ProcessPoolExecutor(
        n, mp_context=mp.get_context("spawn"), initializer=_worker_init
    ) as ex:
        futures = {ex.submit(job): job for job in jobs}
        pending = set(futures)
        try:
            while pending:
                finished, pending = cf.wait(pending, timeout=poll_s, return_when="FIRST_COMPLETED")
                for f in finished:
                    job = futures[f]
                    record(job.target, job.config.variant, job.tag, f.result())
                # Started here: train() wrote config.json after this call began (the
                # executor marks one queued job "running" ahead of time).
                running = [futures[f] for f in pending if _started_since(futures[f], wall0)]
                line = ", ".join(
                    f"{j.target} {j.config.variant} "
                    f"{_steps_logged(j.run_dir)}/{j.config.total_steps}"
                    for j in running
                )
                if pending and line:
                    _log(f"[{_fmt_s(time.perf_counter() - t0)}] training: {line}")
        except BaseException:
            for f in pending:
                f.cancel()
            raise


def reproduce(
    config: ReproduceConfig,
    out_dir: str | Path,
    *,
    platform_factory: PlatformFactory | None = None,
    estimate_only: bool = False,
) -> ReproduceResult:
    """Train and test every (target, variant), then write the table and the figures.

    Layout: ``out_dir/TARGET/VARIANT/`` is the ``kvd train`` run folder (config, monitor CSV,
    checkpoints, final model) with the test episodes in its ``test/``; ``out_dir/table.md``,
    ``out_dir/results.json``, ``out_dir/TARGET_training_curves.png`` and
    ``out_dir/TARGET_trajectories.png``. A run whose final model matches its config is not
    retrained; one with a checkpoint is resumed; a test with the same model, episodes and tip
    source is not rerun.

    Args:
        config: What to run.
        out_dir: Output folder.
        platform_factory: Platform builder for training and testing (tests); None: the sim.
        estimate_only: Print the plan and the time estimate, then return without training.
    """
    from kvd.agents.sac import latest_checkpoint

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = ReproduceResult()
    runs = [(t, v) for t in config.targets for v in config.variants]
    plan: dict[tuple[str, str], tuple[Any, str]] = {}
    for t, v in runs:
        cfg = config.train_config(t, v)
        plan[(t, v)] = (cfg, training_state(out / t / v, cfg))
    for t, v in runs:
        _log(describe_training(plan[(t, v)][0]) + f" [{plan[(t, v)][1]}]")

    # Up-front estimate: a short speed probe per variant still to train.
    probes: dict[str, SpeedProbe] = {}
    todo = [(k, c) for k, (c, s) in plan.items() if s != "done"]
    if config.probe_steps and todo:
        for (_t, v), cfg in todo:
            if v not in probes:
                _log(f"speed probe: {v} ({config.probe_steps} steps) ...")
                probes[v] = probe_speed(cfg, config.probe_steps, platform_factory)
                p = probes[v]
                _log(
                    f"speed probe: {v}: {1 / p.env_step_s:.1f} env steps/s collecting, "
                    f"{1 / p.train_step_s:.2f} steps/s learning"
                )

    def remaining_estimate() -> str:
        """Time left for the runs not done, from their last checkpoint (a run in progress
        counts what it has done), and how many runs are of a variant with no speed yet."""
        per_run, untimed = [], 0
        for (t, v), (cfg, state) in plan.items():
            if state == "done":
                continue
            if v not in probes or not math.isfinite(probes[v].train_step_s):
                untimed += 1  # no speed yet, or only from a run that never learned
                continue
            ck = latest_checkpoint(out / t / v)  # "fresh" runs write checkpoints as they go
            done = ck[0] if ck else 0
            est = probes[v].estimate_s(done, cfg.total_steps, cfg.learning_starts)
            steps = config.episodes * cfg.env_config().max_episode_steps
            per_run.append(est + steps * probes[v].env_step_s)  # testing: full episodes, a bound
        text = _fmt_s(makespan(per_run, config.jobs))
        if untimed:
            text += f" + {untimed} run{'s' * (untimed > 1)} of variants not yet timed"
        return text

    if probes:
        par = f" with {config.jobs} jobs at once" if config.jobs > 1 else ""
        _log(
            f"estimated time for {len(todo)} training runs and their tests{par}: "
            f"{remaining_estimate()} (from the speed probe)"
        )
    elif todo:
        _log("no speed probe (probe_steps 0): no time estimate")
    if estimate_only:
        return res

    def record(t: str, v: str, tag: str, r: dict[str, Any]) -> None:
        cfg = plan[(t, v)][0]
        if r["trained"]:
            res.steps_per_s[(t, v)] = r["rate"]
            res.trained.append((t, v))
            plan[(t, v)] = (cfg, "done")
            # The measured rate of this run replaces the probe for the variant's next runs.
            prior = probes.get(v)
            env_s = prior.env_step_s if prior else 1.0 / r["rate"]
            ls = cfg.learning_starts
            collect = max(min(ls, cfg.total_steps) - r["done"], 0)
            learn = max(cfg.total_steps - max(r["done"], ls), 0)
            if learn:  # a run that never learned says nothing about the learning speed
                learn_s = max((r["dt"] - collect * env_s) / learn, env_s)
                probes[v] = SpeedProbe(env_s, learn_s)
            elif prior is None:
                probes[v] = SpeedProbe(env_s, float("nan"))
            _log(
                f"{tag}: trained in {_fmt_s(r['dt'])} ({r['rate']:.1f} steps/s); "
                f"remaining estimate {remaining_estimate()}"
            )
        else:
            res.skipped_training.append((t, v))
        if r["summary"] is None:
            res.skipped_testing.append((t, v))
            return
        res.tested.append((t, v))
        m = r["summary"]["metrics"]
        _log(
            f"{tag}: SR {m['sr_pct']['mean']:.0f} %, length {m['episode_length']['mean']:.1f}, "
            f"movement {m['movement_distance_mm']['mean']:.0f} mm"
        )

    jobs = []
    for i, (t, v) in enumerate(runs, 1):
        cfg, state = plan[(t, v)]
        job = _Job(
            f"[{i}/{len(runs)}] {t} {v}",
            t,
            cfg,
            state,
            out / t / v,
            config.episodes,
            config.tip,
            config.progress and config.jobs == 1,
            platform_factory,
        )
        jobs.append(job)
    if config.jobs == 1:
        for job in jobs:
            record(job.target, job.config.variant, job.tag, job())
    else:
        _run_parallel(jobs, config.jobs, config.poll_s, record)
    res.files = remake_table(out, quiet=False) + remake_figures(out)
    return res


# ----------------------------------------------------------------------------- remaking


def collect_results(out_dir: str | Path) -> dict[str, dict[str, dict[str, Any]]]:
    """``{target: {variant: summary}}`` of the tests saved under a reproduce folder, in the
    paper's order (targets LSA, LCA, BCA; variants baseline .. kvd), then any others."""
    out = Path(out_dir)
    found: dict[str, dict[str, dict[str, Any]]] = {}
    for f in sorted(out.glob(f"*/*/{TEST_DIR}/metrics.json")):
        variant, target = f.parent.parent.name, f.parent.parent.parent.name
        found.setdefault(target, {})[variant] = json.loads(f.read_text(encoding="utf-8"))

    def order(names: Any, pref: tuple[str, ...]) -> list[str]:
        return sorted(names, key=lambda n: (pref.index(n) if n in pref else len(pref), n))

    return {
        t: {v: found[t][v] for v in order(found[t], ALL_VARIANT_NAMES)}
        for t in order(found, TARGETS)
    }


def remake_table(out_dir: str | Path, *, quiet: bool = True) -> list[Path]:
    """Write ``table.md`` and ``results.json`` from the saved tests of a reproduce folder.

    Raises:
        FileNotFoundError: No saved test under ``out_dir``.
    """
    out = Path(out_dir)
    results = collect_results(out)
    if not results:
        raise FileNotFoundError(f"no {TEST_DIR}/metrics.json under {out}/TARGET/VARIANT/")
    lines = ["# Table I (reproduced in simulation)", "", ablation_table(results), "## Runs", ""]
    for t, rows in results.items():
        for v in rows:
            cfg = _saved_config(out / t / v)
            if cfg is not None:
                lines.append(f"- {describe_training(cfg)}")
    any_meta = next(iter(next(iter(results.values())).values())).get("meta", {})
    lines += [
        "",
        f"Test tip source: {any_meta.get('tip', '?')}; reset seeds "
        f"{any_meta.get('seeds', '?')}; deterministic policy.",
        "",
    ]
    table = out / "table.md"
    write_text(table, "\n".join(lines))
    write_json(out / "results.json", to_jsonable(results), indent=1)
    if not quiet:
        print("\n".join(lines))
    _log(f"wrote {table} and {out / 'results.json'}")
    return [table, out / "results.json"]


def remake_figures(out_dir: str | Path, *, curves: bool = True, window: int = 50) -> list[Path]:
    """Write ``TARGET_trajectories.png`` (and ``TARGET_training_curves.png``) per target from
    the saved tests and monitor CSVs of a reproduce folder."""
    import cv2

    out = Path(out_dir)
    written: list[Path] = []
    for target, rows in collect_results(out).items():
        panels = {v: load_trajectories(out / target / v / TEST_DIR) for v in rows}
        bg = None
        for v in rows:
            f = out / target / v / TEST_DIR / "background.png"
            if f.is_file():
                bg = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                break
        p = plot_trajectories(panels, bg, out / f"{target}_trajectories.png", title=target)
        written.append(p)
        if curves:
            monitors = {}
            for v in rows:
                try:
                    monitors[v] = load_monitor(out / target / v)
                except FileNotFoundError:
                    continue
            if monitors:
                title = f"{target} training"
                path = out / f"{target}_training_curves.png"
                written.append(plot_training_curves(monitors, path, title=title, window=window))
    for p in written:
        _log(f"wrote {p}")
    return written
