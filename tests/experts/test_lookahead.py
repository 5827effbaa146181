"""The lookahead planner: reaches the arch-I targets in the env's budget, keeps the limits, leaves
the bench as it was, and pulls back out of a wrong branch."""

import numpy as np
import pytest

from kvd.experts.lookahead import (
    LookaheadConfig,
    LookaheadPlanner,
    action_to_move,
    run_episode,
)
from kvd.experts.scripted import ScriptedConfig, drive_to_target
from kvd.phantom.navigation import Locator
from kvd.robot import ActionLimits
from kvd.sim import CameraConfig, SimPlatform

SMALL = CameraConfig(width_px=612, height_px=512)
ENV_LIMITS = ActionLimits()  # S 20 mm, R 90 deg, range [-20, 400] mm: the env's


@pytest.fixture(scope="module")
def plat():
    from kvd.phantom import Phantom

    return SimPlatform(phantom=Phantom.default(), camera=SMALL)


@pytest.mark.parametrize("target", ["LSA", "LCA", "BCA"])
def test_reaches_each_arch_i_target_within_the_envs_budget(plat, target):
    plat.reset(seed=0)
    res = run_episode(plat, target, LookaheadPlanner(), limits=ENV_LIMITS, max_steps=50)
    assert res.steps_section is not None, f"{target}: closest {res.closest_section_mm:.1f} mm"
    assert res.steps_point is not None, f"{target}: closest {res.closest_point_mm:.1f} mm"
    assert res.steps_section <= res.steps_point <= 50
    assert not res.out_of_range
    # the tip ends within delta of the point, in the image plane (the paper's criterion)
    goal = plat.phantom.targets_mm[target]
    assert np.linalg.norm(res.tip_mm[res.steps_point][:2] - goal[:2]) <= res.tolerance_mm


def test_episodes_are_reproducible_from_the_reset_seed(plat):
    runs = []
    for _ in range(2):
        plat.reset(seed=3)
        res = run_episode(plat, "LCA", LookaheadPlanner(), limits=ENV_LIMITS, max_steps=50)
        runs.append((res.translations_mm, res.rotations_deg, res.tip_mm))
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    np.testing.assert_array_equal(runs[0][2], runs[1][2])


def test_a_decision_leaves_the_bench_as_it_was_and_depends_on_it_only(plat):
    plat.reset(seed=1)
    for _ in range(7):
        plat.move(20.0, 0.0)
    tip, acc = plat.ground_truth().tip_mm.copy(), plat.accumulated_translation_mm
    planner = LookaheadPlanner()
    a1 = planner.act(plat, "LCA", limits=ENV_LIMITS, steps_left=43)
    assert planner.last_rehearsed > 0
    np.testing.assert_array_equal(plat.ground_truth().tip_mm, tip)
    assert plat.accumulated_translation_mm == acc
    a2 = LookaheadPlanner().act(plat, "LCA", limits=ENV_LIMITS, steps_left=43)
    np.testing.assert_array_equal(a1, a2)
    assert a1.dtype == np.float32 and a1.shape == (2,) and np.abs(a1).max() <= 1.0


def test_keeps_tighter_limits_and_the_movement_range():
    from kvd.phantom import Phantom

    limits = ActionLimits(
        max_translation_mm=10.0,
        max_rotation_deg=45.0,
        forward_range_mm=120.0,
        backward_range_mm=5.0,
    )
    p = SimPlatform(phantom=Phantom.default(), camera=SMALL)
    p.reset(seed=0)
    res = run_episode(p, "LSA", LookaheadPlanner(), limits=limits, max_steps=30)
    t = np.asarray(res.translations_mm)
    assert (
        len(t) == 30 and not res.out_of_range
    )  # the range ends before the target: no move leaves it
    assert np.abs(t).max() <= 10.0 + 1e-5 and np.abs(res.rotations_deg).max() <= 45.0 + 1e-5
    acc = np.cumsum(t)
    assert acc.max() <= 120.0 + 1e-5 and acc.min() >= -5.0 - 1e-5
    assert acc.max() >= 100.0  # and it does feed toward the target up to there


def test_pulls_back_out_of_a_wrong_branch_and_reaches_the_target(plat):
    plat.reset(seed=0)
    drive_to_target(plat, "LSA", ScriptedConfig(success_region="section"))
    loc = Locator(plat.phantom, "BCA", 4.0)
    assert loc.where(plat.ground_truth().tip_mm).status == "wrong"  # in the LSA, off the way
    planner = LookaheadPlanner()
    t_mm, _ = action_to_move(planner.act(plat, "BCA", limits=ENV_LIMITS, steps_left=50), ENV_LIMITS)
    assert t_mm < 0  # out first
    res = run_episode(plat, "BCA", planner, limits=ENV_LIMITS, max_steps=50, regions=("section",))
    assert res.steps_section is not None, f"closest {res.closest_section_mm:.1f} mm"
    assert res.retraction_mm > 20.0


def test_feeds_a_wedged_tip_in_small_steps_instead_of_leaving_the_target_branch():
    # On this type III arch the tip wedges 20 mm into the LCA, where a 10 or 20 mm push throws
    # it back out into the aorta. Scored there by its distance alone, leaving looked better
    # than the wedge, and the planner cycled between the two for the whole episode (closest
    # 17 mm to the section); small pushes get it through.
    from kvd.phantom import Phantom

    plat = SimPlatform(phantom=Phantom.random(5013), camera=SMALL)
    plat.reset(seed=0)
    planner = LookaheadPlanner()
    res = run_episode(plat, "LCA", planner, limits=ENV_LIMITS, max_steps=50, regions=("section",))
    assert res.steps_section is not None, f"closest {res.closest_section_mm:.1f} mm"
    assert min(t for t in res.translations_mm if t > 0) <= 4.0 + 1e-6


def test_action_scaling_is_the_envs():
    assert action_to_move(np.array([0.5, -1.0], np.float32), ENV_LIMITS) == (10.0, -90.0)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        action_to_move(np.array([1.5, 0.0]), ENV_LIMITS)


def test_rejects_bad_arguments(plat):
    planner = LookaheadPlanner()
    with pytest.raises(ValueError, match="region"):
        planner.act(plat, "LSA", limits=ENV_LIMITS, steps_left=5, region="disc")
    with pytest.raises(ValueError, match="steps_left"):
        planner.act(plat, "LSA", limits=ENV_LIMITS, steps_left=0)
    with pytest.raises(ValueError, match="exceed the platform"):
        planner.act(plat, "LSA", limits=ActionLimits(max_translation_mm=40.0), steps_left=5)
    with pytest.raises(ValueError, match="unknown target"):
        planner.act(plat, "RCA", limits=ENV_LIMITS, steps_left=5)
    with pytest.raises(TypeError, match="SimPlatform"):
        planner.act(object(), "LSA", limits=ENV_LIMITS, steps_left=5)
    with pytest.raises(ValueError, match="rollout_moves"):
        LookaheadConfig(rollout_moves=-1)
    with pytest.raises(ValueError, match="pushes_mm"):
        LookaheadConfig(pushes_mm=())
