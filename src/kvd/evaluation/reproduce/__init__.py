"""The paper's experiments in one call: train and test every (target, variant, seed) on this
machine or a Ray cluster, then Table I (over seeds), the ordering claims and the figures.

Modules: :mod:`~kvd.evaluation.reproduce.plan` (the runs, their configs and folders),
:mod:`~kvd.evaluation.reproduce.task` (one run, as every backend executes it),
:mod:`~kvd.evaluation.reproduce.backends` (local processes or Ray tasks),
:mod:`~kvd.evaluation.reproduce.estimate` (speed probe, remaining time),
:mod:`~kvd.evaluation.reproduce.results` (table, claims, figures from the run folders) and
:mod:`~kvd.evaluation.reproduce.driver` (:func:`reproduce`). Names load on first use, so
``kvd table`` does not import the training stack's backends.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "TARGETS": "plan",
    "PAPER_STEPS": "plan",
    "TEST_DIR": "plan",
    "ReproduceConfig": "plan",
    "RunSpec": "plan",
    "make_plan": "plan",
    "run_folder": "plan",
    "training_state": "plan",
    "describe_training": "plan",
    "SpeedProbe": "estimate",
    "Estimator": "estimate",
    "probe_speed": "estimate",
    "makespan": "estimate",
    "RunTask": "task",
    "RunOutcome": "task",
    "run_task": "task",
    "Backend": "backends",
    "BackendError": "backends",
    "LocalBackend": "backends",
    "RayBackend": "backends",
    "collect_runs": "results",
    "collect_results": "results",
    "remake_table": "results",
    "remake_figures": "results",
    "ReproduceResult": "driver",
    "reproduce": "driver",
}
# Testing a policy lives in kvd.evaluation.policy_eval; kept here for older imports.
_POLICY_EVAL = ("evaluate_policy", "load_trajectories", "sim_platform", "DETECTOR_FRAME_PX")

__all__ = [*_LAZY, *_POLICY_EVAL]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"kvd.evaluation.reproduce.{_LAZY[name]}"), name)
    if name in _POLICY_EVAL or name == "_sim_platform":
        module = importlib.import_module("kvd.evaluation.policy_eval")
        return getattr(module, "sim_platform" if name == "_sim_platform" else name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
