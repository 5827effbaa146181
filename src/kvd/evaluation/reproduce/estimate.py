"""How long a reproduce call takes: a speed probe up front, then the speeds the runs measure."""

from __future__ import annotations

import dataclasses
import functools
import math
import statistics
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from kvd.agents.envs import make_env
from kvd.agents.run_folder import RunFolder
from kvd.agents.train import make_model
from kvd.config import TrainConfig
from kvd.evaluation.reproduce.plan import RunSpec

PlatformFactory = Callable[[], Any]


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
    config: TrainConfig,
    steps: int,
    platform_factory: PlatformFactory | None = None,
    device: str = "cpu",
) -> SpeedProbe:
    """Time ``steps // 2`` random-action env steps, then ``steps // 2`` steps with the run's
    update schedule (batch, train_freq, gradient_steps), on a throw-away model."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    half = max(steps // 2, 1)
    n_learn = max(half, 3 * config.sac.train_freq)  # at least a few updates
    probe = dataclasses.replace(
        config,
        sac=dataclasses.replace(
            config.sac, learning_starts=half, buffer_size=max(half + n_learn + 1, 64)
        ),
        run=dataclasses.replace(config.run, checkpoint_every=0, eval_every=0, progress=False),
    )
    make = functools.partial(make_env, probe, platform_factory=platform_factory, device=device)
    env = DummyVecEnv([make])
    try:
        with tempfile.TemporaryDirectory() as tmp:
            model = make_model(probe, env, RunFolder(tmp), device)
            model.tensorboard_log = None
            t0 = time.perf_counter()
            model.learn(half)
            t1 = time.perf_counter()
            model.learn(n_learn, reset_num_timesteps=False)
            t2 = time.perf_counter()
    finally:
        env.close()
    return SpeedProbe((t1 - t0) / half, (t2 - t1) / n_learn)


def makespan(seconds: Iterable[float], jobs: int, busy: Iterable[float] = ()) -> float:
    """Wall time of runs of these durations on ``jobs`` workers, longest first to the least
    loaded worker; ``busy`` are the seconds the runs in progress still need, one worker each."""
    load = sorted(busy, reverse=True)[: max(jobs, 1)]
    load += [0.0] * (max(jobs, 1) - len(load))
    for d in sorted(seconds, reverse=True):
        load[load.index(min(load))] += d
    return max(load)


def fmt_s(seconds: float) -> str:
    """``"2h05m"`` / ``"4m10s"``; ``"?"`` for NaN."""
    if not math.isfinite(seconds):
        return "?"
    h, rem = divmod(int(round(seconds)), 3600)
    return f"{h}h{rem // 60:02d}m" if h else f"{rem // 60}m{rem % 60:02d}s"


@dataclass
class Estimator:
    """The time left for a plan: runs in progress from the speed they measure themselves,
    runs waiting from what the runs of their variant measured (else the probe).

    Attributes:
        probes: Speed per variant (the probe, then replaced by finished runs' speeds).
        slots: Runs that execute at once.
        episodes: Test episodes per run (tests are bounded by full-length episodes).
        measured: Seconds per learning step measured by runs of each variant (finished and
            in progress; their median is used).
        tests: Seconds the finished runs' tests took, per variant.
    """

    probes: dict[str, SpeedProbe]
    slots: int
    episodes: int
    measured: dict[str, list[float]] = field(default_factory=dict)
    tests: dict[str, list[float]] = field(default_factory=dict)

    def test_s(self, spec: RunSpec) -> float:
        """The test's seconds: what the variant's tests took so far, else an upper bound
        (every episode to the step limit at the probe's speed)."""
        if spec.tested:
            return 0.0
        if self.tests.get(spec.variant):
            return statistics.median(self.tests[spec.variant])
        p = self.probes.get(spec.variant)
        if p is None:
            return 0.0
        return self.episodes * spec.config.env.task.max_episode_steps * p.env_step_s

    def _learn_s(self, variant: str) -> float | None:
        got = [s for s in self.measured.get(variant, []) if math.isfinite(s) and s > 0]
        if got:
            return statistics.median(got)
        p = self.probes.get(variant)
        return p.train_step_s if p is not None and math.isfinite(p.train_step_s) else None

    def finished(
        self, spec: RunSpec, done_before: int, train_s: float, test_s: float | None = None
    ) -> None:
        """A run trained from step ``done_before`` to the end in ``train_s`` seconds (0: it
        was trained before) and was tested in ``test_s`` (None: not tested here)."""
        if test_s is not None:
            self.tests.setdefault(spec.variant, []).append(test_s)
        cfg = spec.config
        prior = self.probes.get(spec.variant)
        steps = cfg.run.steps - done_before
        if steps <= 0 or train_s <= 0:
            return
        env_s = prior.env_step_s if prior else train_s / steps
        ls = cfg.sac.learning_starts
        collect = max(min(ls, cfg.run.steps) - done_before, 0)
        learn = max(cfg.run.steps - max(done_before, ls), 0)
        if learn:  # a run that never learned says nothing about the learning speed
            learn_s = max((train_s - collect * env_s) / learn, env_s)
            self.probes[spec.variant] = SpeedProbe(env_s, learn_s)
            self.measured.setdefault(spec.variant, []).append(learn_s)
        elif prior is None:
            self.probes[spec.variant] = SpeedProbe(env_s, float("nan"))

    def remaining(
        self, waiting: Iterable[RunSpec], running: Mapping[RunSpec, dict[str, Any]]
    ) -> tuple[float, int]:
        """``(seconds, untimed)``: the makespan of what is left and how many runs could not be
        timed (a variant with no speed yet). ``running`` maps each run in progress to its
        ``progress.json`` (steps, learning speed, phase)."""
        busy, untimed = [], 0
        live: dict[str, list[float]] = {}
        for spec, prog in running.items():
            rate = prog.get("learn_steps_per_s")
            if rate:
                live.setdefault(spec.variant, []).append(1.0 / rate)
        for spec, prog in running.items():
            cfg, steps = spec.config, int(prog.get("steps", 0))
            rate = prog.get("learn_steps_per_s")
            left = 0.0
            if prog.get("phase") == "training":
                if rate and steps >= cfg.sac.learning_starts:
                    left = (cfg.run.steps - steps) / rate
                else:
                    est = self._estimate(spec, steps, live)
                    if est is None:
                        untimed += 1
                        continue
                    left = est
            busy.append(left + self.test_s(spec))
        rest = []
        for spec in waiting:
            start = self._checkpoint_steps(spec)
            est = self._estimate(spec, start, live)
            if est is None:
                untimed += 1
                continue
            rest.append(est + self.test_s(spec))
        return makespan(rest, self.slots, busy), untimed

    def _estimate(self, spec: RunSpec, done: int, live: Mapping[str, list[float]]) -> float | None:
        if spec.state == "done":
            return 0.0
        p = self.probes.get(spec.variant)
        learn_s = self._learn_s(spec.variant)
        if live.get(spec.variant) and not self.measured.get(spec.variant):
            learn_s = statistics.median(live[spec.variant])  # measured by runs in progress
        if p is None or learn_s is None:
            return None
        cfg = spec.config
        return SpeedProbe(p.env_step_s, learn_s).estimate_s(
            done, cfg.run.steps, cfg.sac.learning_starts
        )

    @staticmethod
    def _checkpoint_steps(spec: RunSpec) -> int:
        ck = RunFolder(spec.run_dir).latest_checkpoint() if spec.state != "done" else None
        return ck[0] if ck else 0

    def text(self, waiting: Iterable[RunSpec], running: Mapping[RunSpec, dict[str, Any]]) -> str:
        """The remaining time as text, naming the runs of variants not yet timed."""
        seconds, untimed = self.remaining(waiting, running)
        text = fmt_s(seconds)
        if untimed:
            text += f" + {untimed} run{'s' * (untimed > 1)} of variants not yet timed"
        return text
