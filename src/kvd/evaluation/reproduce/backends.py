"""Where the runs of a plan execute: this machine (in-process or a process pool) or Ray.

Both backends take the same :class:`~kvd.evaluation.reproduce.task.RunTask` list and report
each run's :class:`~kvd.evaluation.reproduce.task.RunOutcome` (or its error) to the driver;
neither schedules anything itself beyond handing the tasks over. The Ray backend makes each run
one Ray task with the resources it asks for and Ray's own retries (``max_retries``) for workers
and nodes that die: the retried task resumes from the run's last checkpoint.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import math
import os
import secrets
import shutil
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Any

from kvd.constants import RAY_INSTALL, THREAD_ENV
from kvd.evaluation.reproduce.task import RunOutcome, RunTask, node_info, run_task, worker_init

OnDone = Callable[[RunTask, RunOutcome], None]
OnFailed = Callable[[RunTask, str], None]
OnPoll = Callable[[], None]
WRITE_CHECK_DIR = ".kvd_write_check"


class BackendError(RuntimeError):
    """The backend cannot start: Ray missing, no usable node, ``--out`` not writable or not
    shared (one line, for the CLI)."""


def one_line(exc: BaseException) -> str:
    """``Type: message`` on one line (the cause of a Ray task error, not its traceback)."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = " ".join(str(exc).split()) or repr(exc)
    return f"{type(exc).__name__}: {text[:500]}"


class Backend(ABC):
    """Runs tasks and reports what became of each."""

    #: Runs that execute at once (for the time estimate).
    slots: int = 1

    def start(self, out: Path) -> None:  # noqa: B027 - optional hook
        """Connect and check the workers can write to ``out``."""

    def stop(self) -> None:  # noqa: B027 - optional hook
        """Release what :meth:`start` took."""

    @abstractmethod
    def run(
        self,
        tasks: list[RunTask],
        on_done: OnDone,
        on_failed: OnFailed,
        on_poll: OnPoll,
        poll_s: float,
    ) -> None:
        """Run every task; ``on_poll`` every ``poll_s`` seconds while some are left."""


class LocalBackend(Backend):
    """This machine: in this process (``jobs`` 1, with progress bars) or ``jobs`` spawned
    processes, one thread each."""

    def __init__(self, jobs: int = 1) -> None:
        self.jobs = jobs
        self.slots = jobs

    def run(
        self,
        tasks: list[RunTask],
        on_done: OnDone,
        on_failed: OnFailed,
        on_poll: OnPoll,
        poll_s: float,
    ) -> None:
        if self.jobs == 1:
            for task in tasks:
                try:
                    outcome = run_task(task)
                except Exception as exc:  # one failed run does not end the others
                    on_failed(task, one_line(exc))
                else:
                    on_done(task, outcome)
            return
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(
            self.jobs, mp_context=mp.get_context("spawn"), initializer=worker_init
        ) as ex:
            futures = {ex.submit(run_task, task): task for task in tasks}
            pending = set(futures)
            try:
                while pending:
                    finished, pending = cf.wait(
                        pending, timeout=poll_s, return_when="FIRST_COMPLETED"
                    )
                    for f in finished:
                        try:
                            outcome = f.result()
                        except Exception as exc:
                            on_failed(futures[f], one_line(exc))
                        else:
                            on_done(futures[f], outcome)
                    if pending:
                        on_poll()
            except BaseException:
                for f in pending:
                    f.cancel()
                raise


def import_ray() -> Any:
    """The ``ray`` module, or :class:`BackendError` with the install line."""
    try:
        import ray
    except ImportError as exc:
        raise BackendError(
            f"--backend ray needs Ray, which is not installed: {RAY_INSTALL}"
        ) from exc
    return ray


def _check_node(out: str, token: str) -> dict[str, Any]:
    """On one node: does it see the driver's file in ``out``, and can it write there?"""
    info = node_info()
    folder = Path(out) / WRITE_CHECK_DIR
    theirs = folder / f"driver-{token}"
    info["sees_driver"] = theirs.is_file() and theirs.read_text(encoding="utf-8") == token
    info["error"] = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"node-{info['node']}-{token}").write_text(token, encoding="utf-8")
    except OSError as exc:
        info["error"] = one_line(exc)
    return info


class RayBackend(Backend):
    """One Ray task per run, ``num_cpus=cpus_per_run``, ``num_gpus=gpus_per_run``, retried
    ``max_retries`` times when its worker or node dies (not when the run raises).

    Args:
        address: Cluster to join (``"auto"``: the one ``ray start`` began on this machine,
            ``"HOST:PORT"``); None: the cluster ``RAY_ADDRESS`` names, else a new Ray instance
            on this machine (never a cluster found by chance).
        cpus_per_run: CPUs a run reserves.
        gpus_per_run: GPUs a run reserves.
        max_retries: Restarts of a run whose worker died.
        check_timeout_s: Seconds the nodes get to answer the write check.
    """

    def __init__(
        self,
        address: str | None = None,
        cpus_per_run: float = 1.0,
        gpus_per_run: float = 0.0,
        max_retries: int = 3,
        check_timeout_s: float = 120.0,
    ) -> None:
        self.address = address
        self.cpus_per_run, self.gpus_per_run = cpus_per_run, gpus_per_run
        self.max_retries = max_retries
        self.check_timeout_s = check_timeout_s
        self.ray = import_ray()
        self._started = False

    def start(self, out: Path) -> None:
        ray = self.ray
        if not ray.is_initialized():
            address = self.address or os.environ.get("RAY_ADDRESS") or "local"
            try:
                ray.init(address=address, log_to_driver=False, include_dashboard=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = "a new local instance" if address == "local" else address
                raise BackendError(f"cannot start Ray ({where}): {one_line(exc)}") from exc
            self._started = True
        nodes = self.usable_nodes()
        if not nodes:
            raise BackendError(
                f"no node of the Ray cluster has {self.cpus_per_run:g} CPU"
                + (f" and {self.gpus_per_run:g} GPU" if self.gpus_per_run else "")
                + f" for a run (cluster resources: {ray.cluster_resources()}); lower "
                "--cpus-per-run / --gpus-per-run or add nodes"
            )
        self.slots = max(sum(self._runs_on(n) for n in nodes), 1)
        self.check_writable(out, nodes)

    def stop(self) -> None:
        if self._started:
            self.ray.shutdown()
            self._started = False

    def _runs_on(self, node: dict[str, Any]) -> int:
        res = node.get("Resources", {})
        n = math.floor(res.get("CPU", 0.0) / self.cpus_per_run + 1e-9)
        if self.gpus_per_run:
            n = min(n, math.floor(res.get("GPU", 0.0) / self.gpus_per_run + 1e-9))
        return n

    def usable_nodes(self) -> list[dict[str, Any]]:
        """The alive nodes with room for at least one run."""
        return [n for n in self.ray.nodes() if n.get("Alive") and self._runs_on(n) >= 1]

    def check_writable(self, out: Path, nodes: list[dict[str, Any]]) -> None:
        """Check that every usable node sees what this machine writes in ``out`` and can
        write there itself.

        Raises:
            BackendError: A node cannot write, does not see this machine's files (``out`` is
                not on a filesystem shared at the same path), or does not answer.
        """
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        ray = self.ray
        token = secrets.token_hex(8)
        folder = Path(out) / WRITE_CHECK_DIR
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"driver-{token}").write_text(token, encoding="utf-8")
        check = ray.remote(_check_node)
        refs = {
            check.options(
                num_cpus=0,
                scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False),
            ).remote(str(out), token): n
            for n in nodes
        }
        shared = "; --out must be a folder that every node mounts at the same path (NFS, ...): see docs/cluster.md"
        try:
            try:
                answers = ray.get(list(refs), timeout=self.check_timeout_s)
            except ray.exceptions.GetTimeoutError as exc:
                raise BackendError(
                    f"Ray nodes did not answer the write check of {out} within "
                    f"{self.check_timeout_s:.0f} s"
                ) from exc
            except ray.exceptions.RayError as exc:  # kvd not importable on a node, ...
                raise BackendError(
                    f"write check of {out} failed on a node: {one_line(exc)}"
                ) from exc
            for ans, node in zip(answers, refs.values(), strict=True):
                where = f"node {node['NodeID'][:8]} ({node.get('NodeManagerAddress', '?')})"
                if ans["error"]:
                    raise BackendError(f"{where} cannot write to {out}: {ans['error']}{shared}")
                if not ans["sees_driver"]:
                    raise BackendError(
                        f"{where} does not see the files this machine writes in {out}{shared}"
                    )
                if not (folder / f"node-{ans['node']}-{token}").is_file():
                    raise BackendError(
                        f"this machine does not see the file {where} wrote in {out}{shared}"
                    )
        finally:
            with contextlib.suppress(OSError):
                shutil.rmtree(folder)

    def run(
        self,
        tasks: list[RunTask],
        on_done: OnDone,
        on_failed: OnFailed,
        on_poll: OnPoll,
        poll_s: float,
    ) -> None:
        ray = self.ray
        remote = ray.remote(run_task).options(
            num_cpus=self.cpus_per_run,
            num_gpus=self.gpus_per_run,
            max_retries=self.max_retries,
            retry_exceptions=False,  # a run that raises would raise again
            runtime_env={"env_vars": THREAD_ENV},
        )
        refs = {remote.remote(task): task for task in tasks}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=poll_s)
                if ready and pending:  # collect whatever else is done
                    more, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
                    ready += more
                for ref in ready:
                    try:
                        outcome = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # raised, or died max_retries + 1 times
                        on_failed(refs[ref], one_line(exc))
                    else:
                        on_done(refs[ref], outcome)
                if pending:
                    on_poll()
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise


def make_backend(config: Any) -> Backend:
    """The backend a ``ReproduceConfig`` asks for.

    Raises:
        BackendError: ``ray`` without Ray installed.
    """
    if config.backend == "ray":
        return RayBackend(
            config.ray_address, config.cpus_per_run, config.gpus_per_run, config.max_retries
        )
    return LocalBackend(config.jobs)
