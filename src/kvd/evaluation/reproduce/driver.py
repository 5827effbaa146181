"""``reproduce``: plan the ablation, estimate it, hand the runs to a backend, report, tabulate."""

from __future__ import annotations

import secrets
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kvd.device import DeviceError, resolve_device
from kvd.evaluation.reproduce.backends import Backend, BackendError, make_backend
from kvd.evaluation.reproduce.estimate import Estimator, SpeedProbe, fmt_s, probe_speed
from kvd.evaluation.reproduce.plan import ReproduceConfig, RunSpec, describe_training, make_plan
from kvd.evaluation.reproduce.results import remake_figures, remake_table
from kvd.evaluation.reproduce.task import RunOutcome, RunTask, read_progress

PlatformFactory = Callable[[], Any]
Key = tuple[str, str, int]


def _log(msg: str) -> None:
    print(msg, file=sys.stdout, flush=True)


@dataclass
class ReproduceResult:
    """What :func:`reproduce` did and wrote (runs as ``(target, variant, seed)``).

    Attributes:
        trained: Runs trained (or resumed) by this call.
        skipped_training: Runs already trained.
        tested: Runs tested by this call.
        skipped_testing: Runs already tested with the same model and settings.
        failed: Runs that raised (or whose worker died more often than retried), with the error.
        files: Table and figures written.
        steps_per_s: Measured training speed of the runs trained here.
        outcomes: What each run of this call reported (node, device, attempt ...).
    """

    trained: list[Key] = field(default_factory=list)
    skipped_training: list[Key] = field(default_factory=list)
    tested: list[Key] = field(default_factory=list)
    skipped_testing: list[Key] = field(default_factory=list)
    failed: list[tuple[Key, str]] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    steps_per_s: dict[Key, float] = field(default_factory=dict)
    outcomes: dict[Key, RunOutcome] = field(default_factory=dict)


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".kvd_write_test_{secrets.token_hex(4)}"
        probe.write_text("ok", encoding="utf-8")
        probe.unlink()
    except OSError as exc:
        raise BackendError(f"cannot write to --out {out}: {exc}") from exc


def _probe_device(config: ReproduceConfig) -> str:
    """The device the driver's speed probe runs on (a Ray driver may have no GPU)."""
    try:
        return resolve_device(config.device)
    except DeviceError:
        if config.backend != "ray":
            raise
        _log(f"speed probe on this machine's CPU (device {config.device!r} is the workers')")
        return "cpu"


def _plan_lines(plan: list[RunSpec]) -> list[str]:
    """One line per (target, variant): its sizing and the state of each seed."""
    lines: list[str] = []
    seen: dict[tuple[str, str], list[RunSpec]] = {}
    for spec in plan:
        seen.setdefault((spec.target, spec.variant), []).append(spec)
    for specs in seen.values():
        states = ", ".join(f"seed {s.seed} {'done' if s.finished else s.state}" for s in specs)
        lines.append(f"{describe_training(specs[0].config)} [{states}]")
    return lines


class _Monitor:
    """The driver's view while runs execute: counts, remaining estimate, progress lines."""

    def __init__(
        self,
        todo: list[RunSpec],
        est: Estimator,
        session: str,
        res: ReproduceResult,
        every_s: float,
    ) -> None:
        self.pending = {str(s.run_dir): s for s in todo}
        self.est, self.session, self.res, self.every_s = est, session, res, every_s
        self.done = self.failed = 0
        self.t0 = time.perf_counter()

    def running(self) -> dict[RunSpec, dict[str, Any]]:
        """The pending runs a worker of this call has started, with their progress files."""
        out = {}
        for spec in self.pending.values():
            prog = read_progress(spec.run_dir)
            if prog and prog.get("session") == self.session and prog.get("phase") != "done":
                out[spec] = prog
        return out

    def counts(self) -> str:
        running = self.running()
        waiting = [s for s in self.pending.values() if s not in running]
        return (
            f"running {len(running)}, done {self.done}, failed {self.failed}, waiting "
            f"{len(waiting)}; remaining {self.est.text(waiting, running)}"
        )

    def on_done(self, task: RunTask, o: RunOutcome) -> None:
        spec = self.pending.pop(task.run_dir)
        key, res = spec.key, self.res
        self.done += 1
        res.outcomes[key] = o
        parts = []
        tested = o.test_s if o.summary is not None else None
        self.est.finished(spec, o.done_before, o.train_s if o.trained else 0.0, tested)
        if o.trained:
            res.trained.append(key)
            res.steps_per_s[key] = o.rate
            start = f" from step {o.resumed_from}" if o.resumed_from else ""
            parts.append(f"trained{start} in {fmt_s(o.train_s)} ({o.rate:.1f} steps/s)")
        else:
            res.skipped_training.append(key)
        if o.summary is not None:
            res.tested.append(key)
            m = o.summary["metrics"]
            parts.append(
                f"SR {m['sr_pct']['mean']:.0f} %, length {m['episode_length']['mean']:.1f}, "
                f"movement {m['movement_distance_mm']['mean']:.0f} mm"
            )
        else:
            res.skipped_testing.append(key)
        node = o.node.get("host", "?") + (f"/{o.node['node'][:8]}" if o.node.get("node") else "")
        retry = f", start {o.attempt}" if o.attempt > 1 else ""
        _log(
            f"{spec.tag}: done: {'; '.join(parts) or 'nothing to do'}; on {node} "
            f"({o.device}{retry}) | {self.counts()}"
        )

    def on_failed(self, task: RunTask, error: str) -> None:
        spec = self.pending.pop(task.run_dir)
        self.failed += 1
        self.res.failed.append((spec.key, error))
        _log(f"{spec.tag}: FAILED: {error} | {self.counts()}")

    def on_poll(self) -> None:
        running = self.running()
        detail = []
        for spec, prog in running.items():
            if prog.get("phase") == "testing":
                detail.append(f"{spec.name} testing")
                continue
            rate = prog.get("learn_steps_per_s")
            speed = f" {rate:.1f} steps/s" if rate else ""
            # A worker that died (and waits for Ray's retry) stops writing its progress.
            age = time.time() - float(prog.get("time", time.time()))
            stale = f", no news for {fmt_s(age)}" if age > max(60.0, 6 * self.every_s) else ""
            steps = f"{prog.get('steps', 0)}/{spec.config.run.steps}"
            detail.append(f"{spec.name} {steps}{speed}{stale}")
        where = f" ({'; '.join(detail)})" if detail else ""
        _log(f"[{fmt_s(time.perf_counter() - self.t0)}] {self.counts()}{where}")


def reproduce(
    config: ReproduceConfig,
    out_dir: str | Path,
    *,
    platform_factory: PlatformFactory | None = None,
    estimate_only: bool = False,
    backend: Backend | None = None,
) -> ReproduceResult:
    """Train and test every (target, variant, seed), then write the table and the figures.

    Layout (:mod:`kvd.evaluation.reproduce.plan`): ``out_dir/TARGET/VARIANT/seed_S/`` is the
    ``kvd train`` run folder with its test episodes in ``test/``; ``out_dir/table.md``,
    ``out_dir/results.json`` and the figures beside them. A run whose final model matches its
    config is not retrained; one with a checkpoint is resumed (also when Ray retries a run whose
    worker died); a test with the same model, episodes and tip source is not rerun. A run that
    fails is reported and the others go on.

    Args:
        config: What to run, and on which backend.
        out_dir: Output folder (on a cluster: a folder every node mounts at the same path).
        platform_factory: Platform builder for training and testing (tests); None: the sim.
        estimate_only: Print the plan and the time estimate (after connecting to the backend
            and checking it can write ``out_dir``), then return without training.
        backend: Use this backend instead of the one ``config`` names (tests).

    Raises:
        BackendError: Ray missing, no usable node, ``out_dir`` not writable or not shared.
        kvd.device.DeviceError: The local backend's device is not present here.
        ValueError: A run folder holds a finished run of another config.
    """
    out = Path(out_dir).resolve()  # workers elsewhere do not share this process's cwd
    be = backend if backend is not None else make_backend(config)  # Ray missing: say so first
    probe_device = _probe_device(config)
    _check_writable(out)
    res = ReproduceResult()
    plan = make_plan(config, out)
    for line in _plan_lines(plan):
        _log(line)
    todo = [s for s in plan if not s.finished]
    for s in plan:
        if s.finished:
            res.skipped_training.append(s.key)
            res.skipped_testing.append(s.key)
    try:
        be.start(out)
        probes: dict[str, SpeedProbe] = {}
        to_train = [s for s in todo if s.state != "done"]
        if config.probe_steps and to_train:
            for spec in to_train:
                if spec.variant in probes:
                    continue
                _log(f"speed probe: {spec.variant} ({config.probe_steps} steps) ...")
                p = probe_speed(spec.config, config.probe_steps, platform_factory, probe_device)
                probes[spec.variant] = p
                _log(
                    f"speed probe: {spec.variant}: {1 / p.env_step_s:.1f} env steps/s "
                    f"collecting, {1 / p.train_step_s:.2f} steps/s learning"
                )
        est = Estimator(probes, be.slots, config.episodes)
        if probes:
            par = f" with {be.slots} at once" if be.slots > 1 else ""
            _log(
                f"estimated time for {len(todo)} runs (training and tests){par}: "
                f"{est.text(todo, {})} (from the speed probe on this machine)"
            )
        elif to_train:
            _log("no speed probe (probe_steps 0): no time estimate")
        if estimate_only:
            return res
        if not todo:
            _log(f"all {len(plan)} runs are trained and tested")
        session = secrets.token_hex(6)
        local_one = config.backend == "local" and config.jobs == 1
        every_s = min(5.0, config.poll_s / 2)
        tasks = [
            RunTask(
                tag=s.tag,
                target=s.target,
                seed=s.seed,
                config=s.config,
                run_dir=str(s.run_dir),
                episodes=config.episodes,
                tip=config.tip,
                device=config.device,
                session=session,
                progress=config.progress and local_one,
                progress_every_s=every_s,
                log_to_file=config.backend == "ray",
                platform_factory=platform_factory,
            )
            for s in todo
        ]
        mon = _Monitor(todo, est, session, res, every_s)
        if tasks:
            be.run(tasks, mon.on_done, mon.on_failed, mon.on_poll, config.poll_s)
    finally:
        be.stop()
    try:
        res.files = remake_table(out, quiet=False) + remake_figures(out)
    except FileNotFoundError:  # every run failed before its test
        res.files = []
    if res.failed:
        _log(
            f"{len(res.failed)} run{'s' * (len(res.failed) > 1)} failed: "
            + "; ".join(f"{' '.join(map(str, k))}: {e}" for k, e in res.failed)
            + " (run the same command again: finished runs are kept, the others resume)"
        )
    return res
