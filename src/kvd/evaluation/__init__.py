"""Evaluation: test-mode rollouts, recorded trajectories, Table I metrics, tables and figures."""

from kvd.evaluation.metrics import (
    METRIC_NAMES,
    BoundaryDistance,
    EpisodeMetrics,
    ProcedureTime,
    boundary_distance,
    episode_length,
    episode_metrics,
    episode_reward,
    mean_std,
    movement_distance_mm,
    procedure_time,
    retracement_distance_mm,
    success,
    summarize,
)
from kvd.evaluation.rollout import (
    PlatformTap,
    Retraction,
    StepEvent,
    Trajectory,
    find_tap,
    policy_action,
    record_step,
    retract,
    run_episode,
    start_episode,
    to_jsonable,
)
from kvd.evaluation.tables import (
    TABLE_COLUMNS,
    Column,
    ablation_table,
    format_mean_std,
    metrics_table,
)

# Plots and the reproduce driver import matplotlib / SB3: import them from their modules
# (kvd.evaluation.plots, kvd.evaluation.reproduce). Loading a trained policy is
# kvd.agents.loading's (load_policy, make_run_env).
__all__ = [
    "METRIC_NAMES",
    "TABLE_COLUMNS",
    "BoundaryDistance",
    "Column",
    "EpisodeMetrics",
    "ProcedureTime",
    "ablation_table",
    "boundary_distance",
    "episode_length",
    "episode_metrics",
    "episode_reward",
    "format_mean_std",
    "mean_std",
    "metrics_table",
    "movement_distance_mm",
    "procedure_time",
    "retracement_distance_mm",
    "success",
    "summarize",
    "PlatformTap",
    "Retraction",
    "StepEvent",
    "Trajectory",
    "find_tap",
    "policy_action",
    "record_step",
    "retract",
    "run_episode",
    "start_episode",
    "to_jsonable",
]
