"""Evaluation: test-mode rollouts of trained policies, recorded trajectories, policy loading."""

from kvd.evaluation.rollout import (
    LoadedPolicy,
    PlatformTap,
    Retraction,
    StepEvent,
    Trajectory,
    find_tap,
    load_policy,
    make_run_env,
    policy_action,
    resolve_policy_files,
    retract,
    run_episode,
    to_jsonable,
)

__all__ = [
    "LoadedPolicy",
    "PlatformTap",
    "Retraction",
    "StepEvent",
    "Trajectory",
    "find_tap",
    "load_policy",
    "make_run_env",
    "policy_action",
    "resolve_policy_files",
    "retract",
    "run_episode",
    "to_jsonable",
]
