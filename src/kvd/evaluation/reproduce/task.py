"""One run of the plan, as every backend executes it: train unless done, test unless tested.

A task decides what to do from the run folder when it starts, not from the driver's plan, so a
task started again after its worker or node died resumes from the last checkpoint (kvd's own
``train(resume=True)``) and a finished run is never trained again. It leaves beside the run:
``progress.json`` (phase, steps, measured speed, node; rewritten every few seconds) and
``attempts.jsonl`` (one line per start: when, where, from which step).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from kvd.agents.run_folder import RunFolder
from kvd.agents.train import train
from kvd.atomic import write_json
from kvd.device import resolve_device
from kvd.evaluation.policy_eval import evaluate_policy
from kvd.evaluation.reproduce.plan import TEST_DIR, is_tested, training_state

PROGRESS_FILE = "progress.json"
ATTEMPTS_FILE = "attempts.jsonl"
WORKER_LOG = "worker.log"


def _log(msg: str) -> None:
    print(msg, file=sys.stdout, flush=True)


def node_info() -> dict[str, Any]:
    """Where this process runs: host name, pid and, inside Ray, the node id and IP."""
    info: dict[str, Any] = {"host": socket.gethostname(), "pid": os.getpid(), "node": None}
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ctx = ray.get_runtime_context()
        info["node"] = ctx.get_node_id()
        with contextlib.suppress(Exception):  # not in every Ray release
            info["ip"] = ray.util.get_node_ip_address()
    return info


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write then rename (``kvd.atomic``), so a reader (the driver, on another node) never
    sees half a file; not fsynced: progress is rewritten every few seconds."""
    write_json(path, data, indent=None, fsync=False)


def read_progress(run_dir: Path) -> dict[str, Any] | None:
    """A run's ``progress.json``, or None (absent or being replaced)."""
    try:
        return json.loads((run_dir / PROGRESS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


RATE_WARMUP_STEPS = 20
"""Learning steps not timed by :class:`ProgressFileCallback` (one-off costs of the first updates)."""
RATE_MIN_STEPS = 100
"""Learning steps :class:`ProgressFileCallback` times before it reports a speed."""


class ProgressFileCallback(BaseCallback):
    """Rewrite ``progress.json`` at most every ``every_s`` seconds with the step count and the
    learning speed this attempt measured (env steps per second since learning started or since
    the resume, whichever is later): what the driver's remaining estimate is made of.

    The speed is measured from ``RATE_WARMUP_STEPS`` after learning starts (the first updates
    carry one-off costs, e.g. fitting the principal components) and reported only once
    ``RATE_MIN_STEPS`` have been timed: a speed from a handful of steps once made the estimate
    jump to 15 h for a run that took 18 min.

    Args:
        path: The file.
        base: Fields written every time (session, attempt, node ...).
        learning_starts: The run's random-action steps.
        every_s: Seconds between writes.
    """

    def __init__(
        self, path: Path, base: dict[str, Any], learning_starts: int, every_s: float
    ) -> None:
        super().__init__()
        self.path, self.base = path, base
        self.learning_starts, self.every_s = learning_starts, every_s
        self._last = -float("inf")
        self._learn0: tuple[int, float] | None = None

    def _on_step(self) -> bool:
        now = time.perf_counter()
        n = int(self.num_timesteps)
        if self._learn0 is None and n >= self.learning_starts + RATE_WARMUP_STEPS:
            self._learn0 = (n, now)
        if now - self._last >= self.every_s:
            self._last = now
            rate = None
            if (
                self._learn0 is not None
                and n - self._learn0[0] >= RATE_MIN_STEPS
                and now > self._learn0[1]
            ):
                rate = (n - self._learn0[0]) / (now - self._learn0[1])
            fields = {"phase": "training", "steps": n, "learn_steps_per_s": rate}
            write_json_atomic(self.path, {**self.base, **fields, "time": time.time()})
        return True


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run (picklable; paths absolute).

    Attributes:
        tag: ``[i/N] TARGET VARIANT seed S`` for log lines.
        target: Target.
        seed: Training seed.
        config: The run's ``TrainConfig``.
        run_dir: Run folder.
        episodes: Test episodes.
        tip: Test tip source.
        device: Device spec, resolved in the worker (``kvd.device.resolve_device``).
        session: Id of the reproduce call (progress from earlier calls is not counted).
        progress: tqdm bars (one local run at a time only).
        progress_every_s: Seconds between ``progress.json`` writes.
        log_to_file: Send the task's output to ``run_dir/worker.log`` (Ray workers).
        platform_factory: Platform builder (tests); None: the sim.
    """

    tag: str
    target: str
    seed: int
    config: Any
    run_dir: str
    episodes: int
    tip: str
    device: str
    session: str
    progress: bool = False
    progress_every_s: float = 5.0
    log_to_file: bool = False
    platform_factory: Callable[[], Any] | None = None


@dataclass(frozen=True)
class RunOutcome:
    """What one task did.

    Attributes:
        target: Target.
        variant: Variant.
        seed: Seed.
        trained: Whether it trained (from scratch or from a checkpoint).
        resumed_from: Step of the checkpoint it continued from, or None.
        train_s: Seconds of training.
        rate: Env steps per second of that training.
        test_s: Seconds of testing.
        summary: The test summary (``metrics.json``), or None when the test was already there.
        attempt: Which start of this run within the reproduce call (2: one retry).
        device: The torch device it ran on.
        node: :func:`node_info` of the worker.
    """

    target: str
    variant: str
    seed: int
    trained: bool
    resumed_from: int | None
    train_s: float
    rate: float
    test_s: float
    summary: dict[str, Any] | None
    attempt: int
    device: str
    node: dict[str, Any]

    @property
    def done_before(self) -> int:
        return self.resumed_from or 0


def _attempt(run_dir: Path, session: str, entry: dict[str, Any]) -> int:
    """Append this start to ``attempts.jsonl``; its number within the session."""
    f = run_dir / ATTEMPTS_FILE
    n = 1
    with contextlib.suppress(OSError):
        for line in f.read_text(encoding="utf-8").splitlines():
            with contextlib.suppress(ValueError):
                n += json.loads(line).get("session") == session
    with f.open("a", encoding="utf-8") as fh:
        fh.write(json.dumps({**entry, "session": session, "attempt": n}) + "\n")
    return n


def run_task(task: RunTask) -> RunOutcome:
    """Train (unless done) and test (unless tested) one run; see the module docstring.

    Raises:
        kvd.device.DeviceError: The device is not present on this worker.
        ValueError: The run folder holds a finished run of another config.
    """
    run_dir = Path(task.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if not task.log_to_file:
        return _run(task, run_dir)
    with (run_dir / WORKER_LOG).open("a", encoding="utf-8") as log:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            return _run(task, run_dir)


def _run(task: RunTask, run_dir: Path) -> RunOutcome:
    cfg = task.config
    steps = cfg.run.steps
    node = node_info()
    device = resolve_device(task.device)
    state = training_state(run_dir, cfg)  # now, not at plan time: a retry resumes
    folder = RunFolder(run_dir)
    ck = folder.latest_checkpoint() if state == "resume" else None
    done = ck[0] if ck else (steps if state == "done" else 0)
    entry = {"time": time.time(), **node, "device": device, "state": state, "steps": done}
    attempt = _attempt(run_dir, task.session, entry)
    base = {"session": task.session, "attempt": attempt, "total_steps": steps, **node}
    progress_path = run_dir / PROGRESS_FILE

    def phase(name: str, **extra: Any) -> None:
        write_json_atomic(progress_path, {**base, "phase": name, **extra, "time": time.time()})

    trained, dt, rate = False, 0.0, 0.0
    if state == "done":
        _log(f"{task.tag}: trained ({steps} steps), skipping training")
    else:
        phase("training", steps=done, learn_steps_per_s=None)
        where = f" on {device}" + (f", attempt {attempt}" if attempt > 1 else "")
        _log(
            f"{task.tag}: training {steps} steps"
            + (f" (resuming from {done})" if ck else "")
            + f"{where} -> {run_dir}"
        )
        callback = ProgressFileCallback(
            progress_path, base, cfg.sac.learning_starts, task.progress_every_s
        )
        t0 = time.perf_counter()
        train(
            cfg,
            run_dir,
            resume=ck is not None,
            platform_factory=task.platform_factory,
            device=device,
            extra_callbacks=[callback],
        )
        dt = time.perf_counter() - t0
        trained, rate = True, (steps - done) / max(dt, 1e-9)
    summary, t_test = None, time.perf_counter()
    test_dir = run_dir / TEST_DIR
    if is_tested(test_dir, run_dir, task.episodes, task.tip):
        _log(f"{task.tag}: tested ({task.episodes} episodes), skipping testing")
    else:
        phase("testing", steps=steps)
        _log(f"{task.tag}: testing {task.episodes} episodes ({task.tip} tip) -> {test_dir}")
        summary = evaluate_policy(
            folder.final_model,
            test_dir,
            target=task.target,
            episodes=task.episodes,
            tip=task.tip,
            platform_factory=task.platform_factory,
            progress=task.progress,
            device=device,
        )
    test_s = time.perf_counter() - t_test
    phase("done", steps=steps)
    return RunOutcome(
        task.target,
        cfg.variant.name,
        task.seed,
        trained,
        ck[0] if ck else None,
        dt,
        rate,
        test_s,
        summary,
        attempt,
        device,
        node,
    )


def outcome_dict(outcome: RunOutcome) -> dict[str, Any]:
    """JSON-ready form (without the test summary) for ``reproduce_runs.json``."""
    d = asdict(outcome)
    d.pop("summary")
    return d


def worker_init() -> None:
    """One thread per worker, set before torch or numba start their pools (FINDINGS.md)."""
    for k, v in (("OMP_NUM_THREADS", "1"), ("OMP_WAIT_POLICY", "PASSIVE")):
        os.environ.setdefault(k, v)
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
