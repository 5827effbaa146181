"""Table I metrics on hand-made trajectories, each against a hand-computed value."""

from __future__ import annotations

import math

import pytest

from kvd.evaluation import (
    METRIC_NAMES,
    Trajectory,
    boundary_distance,
    episode_length,
    episode_metrics,
    episode_reward,
    movement_distance_mm,
    procedure_time,
    retracement_distance_mm,
    success,
    summarize,
)


def _step(t_cmd, t_exec, reward, boundary_px, boundary_mm, ndt, motor_ms, compute_ms, ok=False):
    return {
        "commanded_translation_mm": t_cmd,
        "translation_mm": t_exec,
        "reward": reward,
        "tip_boundary_px": boundary_px,
        "tip_boundary_mm": boundary_mm,
        "tip_ndt": ndt,
        "motor_time_ms": motor_ms,
        "compute_ms": compute_ms,
        "policy_ms": 10.0,
        "step_ms": compute_ms + 5.0,
        "is_success": ok,
        "distance_to_target_px": 30.0 if ok else 200.0,
        "tip_px": [1.0, 2.0],
    }


def _traj() -> Trajectory:
    # Push 20, pull back 5 (stalled at 4 executed), a refused push of 20 (0 executed), push 10.
    steps = [
        _step(20.0, 20.0, -1.0, 40.0, 2.0, 0.5, 1000.0, 100.0),
        _step(-5.0, -4.0, -2.0, 20.0, 1.0, 0.25, 300.0, 100.0),
        _step(20.0, 0.0, -0.5, 60.0, 3.0, 0.75, 0.0, 100.0),
        _step(10.0, 10.0, 50.0, 0.0, 0.0, 0.0, 600.0, 100.0, ok=True),
    ]
    return Trajectory(
        reset_info={"compute_ms": 500.0, "reset_ms": 800.0, "tip_px": [0, 0]}, steps=steps
    )


def test_each_metric_against_hand_computed_values():
    traj = _traj()
    s = traj.steps
    assert success(s) and not success(s[:3]) and not success([])
    assert episode_reward(s) == pytest.approx(46.5)
    assert episode_length(s) == 4
    assert movement_distance_mm(s) == pytest.approx(34.0)  # 20 + 4 + 0 + 10 executed
    assert movement_distance_mm(s, commanded=True) == pytest.approx(55.0)  # 20 + 5 + 20 + 10
    assert retracement_distance_mm(s) == pytest.approx(4.0)  # only the executed pull-back
    b = boundary_distance(s)
    assert (b.px, b.mm, b.ndt) == pytest.approx((30.0, 1.5, 0.375))
    t = procedure_time(traj)
    # motor 1.9 s; compute: reset 0.5 s + 4 x 0.1 s steps + 4 x 0.01 s policy = 0.94 s
    assert t.motor_s == pytest.approx(1.9) and t.compute_s == pytest.approx(0.94)
    assert t.total_s == pytest.approx(2.84)


def test_episode_metrics_and_missing_values():
    m = episode_metrics(_traj())
    assert m.success and m.episode_length == 4 and m.final_distance_to_target_px == 30.0
    assert m.retracement_distance_mm == pytest.approx(4.0)
    assert m.procedure_time_s == pytest.approx(2.84)
    # JSON null (NaN on save) and missing keys count as 0; no steps: NaN boundary distance.
    assert movement_distance_mm([{"translation_mm": None}, {}]) == 0.0
    assert math.isnan(boundary_distance([]).px)


def test_summary_mean_std_over_episodes():
    ok = episode_metrics(_traj())
    failed = Trajectory(
        reset_info={"compute_ms": 0.0},
        steps=[_step(20.0, 20.0, -10.0, 10.0, 0.5, 0.1, 1000.0, 0.0)],
    )
    s = summarize([ok, episode_metrics(failed)])
    assert s["n_episodes"] == 2 and set(s["metrics"]) == set(METRIC_NAMES)
    m = s["metrics"]
    assert m["sr_pct"]["mean"] == pytest.approx(50.0) and m["sr_pct"]["std"] == pytest.approx(50.0)
    assert m["episode_length"]["mean"] == pytest.approx(2.5)
    assert m["episode_length"]["std"] == pytest.approx(1.5)  # ddof 0
    assert m["movement_distance_mm"]["mean"] == pytest.approx(27.0)
    assert m["boundary_distance_px"]["mean"] == pytest.approx(20.0)
    assert len(s["episodes"]) == 2 and s["episodes"][1]["success"] is False
