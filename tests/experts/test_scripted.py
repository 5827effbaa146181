"""Scripted ground-truth controller: reaches the branches, and needs rotation to do so."""

import numpy as np
import pytest

from kvd.experts.scripted import (
    ScriptedConfig,
    drive_to_target,
    target_path_mm,
    tolerance_mm,
    vessel_at,
)
from kvd.sim import CameraConfig, SimPlatform, StartJitterConfig
from kvd.sim.camera import fit_calibration

SMALL = CameraConfig(width_px=612, height_px=512)
TARGETS = ("LSA", "LCA", "BCA")


@pytest.fixture(scope="module")
def plat():
    from kvd.phantom import Phantom

    return SimPlatform(phantom=Phantom.default(), camera=SMALL)


def test_tolerance_is_the_papers_delta_at_full_resolution(plat):
    full = fit_calibration(plat.phantom, CameraConfig())
    assert tolerance_mm(plat.calibration, ScriptedConfig()) == pytest.approx(40.0 * full.mm_per_px)


def test_target_path_runs_from_the_aorta_to_the_target(plat):
    for target in TARGETS:
        path, radius = target_path_mm(plat.phantom, target)
        np.testing.assert_allclose(path[-1], plat.phantom.targets_mm[target], atol=1e-6)
        assert (radius > 0.5).all() and len(path) == len(radius)
        assert np.linalg.norm(path[0] - plat.phantom.start_position_mm) < 20.0


@pytest.mark.parametrize("target", TARGETS)
def test_reaches_each_branch_on_the_default_phantom(plat, target):
    plat.reset(seed=0)
    res = drive_to_target(plat, target)
    assert res.success, f"{target}: {res.final_distance_mm:.1f} mm after {res.steps} moves"
    assert res.final_distance_mm <= res.tolerance_mm
    tip = res.tip_mm[-1]
    assert np.linalg.norm(tip[:2] - plat.phantom.targets_mm[target][:2]) <= res.tolerance_mm
    assert len(res.tip_px) == res.steps + 1 and len(res.reports) == res.steps
    assert not any(r.refused for r in res.reports)


def test_branch_entered_by_pushing_depends_on_tip_orientation():
    from kvd.phantom import Phantom

    p = SimPlatform(phantom=Phantom.default(), camera=SMALL, jitter=StartJitterConfig(0.0, 0.0))
    final = {}
    for rotation_deg in (0.0, 90.0, 180.0, 270.0):
        p.reset(seed=0, rotation_deg=rotation_deg)
        for _ in range(24):
            assert p.move(8.0, 0.0).rotation_deg == 0.0
        final[rotation_deg] = vessel_at(p.phantom, p.ground_truth().tip_mm)
    assert len(set(final.values())) >= 2, final


def test_push_pull_only_controller_never_rotates(plat):
    plat.reset(seed=0)
    res = drive_to_target(plat, "LCA", ScriptedConfig(rotate=False, max_steps=60))
    assert res.steps > 0 and all(r.rotation_deg == 0.0 for r in res.reports)


def test_config_rejects_bad_slack():
    with pytest.raises(ValueError, match="slack_mm"):
        ScriptedConfig(slack_mm=50.0, max_slack_mm=40.0)
    with pytest.raises(ValueError, match="rehearsal_rotations_deg"):
        ScriptedConfig(rehearsal_rotations_deg=())
    with pytest.raises(ValueError, match="max_retries"):
        ScriptedConfig(max_retries=-1)


def test_bench_state_round_trip_replays_the_same_moves(plat):
    # The rehearsing controller relies on this: a saved bench state, restored, gives the
    # same motion for the same moves.
    plat.reset(seed=0)
    plat.move(12.0, 0.0)
    saved = plat.state()
    first = [plat.move(6.0, 40.0) for _ in range(3)]
    tip_a = plat.ground_truth().tip_mm.copy()
    plat.set_state(saved)
    again = [plat.move(6.0, 40.0) for _ in range(3)]
    np.testing.assert_allclose(plat.ground_truth().tip_mm, tip_a, atol=1e-9)
    assert [r.translation_mm for r in first] == [r.translation_mm for r in again]
    with pytest.raises(ValueError, match="state"):
        plat.rod.set_state({"_pos": np.zeros(3)})


def _reached(rotate: bool) -> set[tuple[str, str]]:
    """(phantom, target) pairs the controller reaches on arch-I and random phantoms 0..9."""
    from kvd.phantom import Phantom

    reached = set()
    for seed in [None, *range(10)]:
        phantom = Phantom.default() if seed is None else Phantom.random(seed)
        p = SimPlatform(phantom=phantom, camera=SMALL)
        for target in TARGETS:
            p.reset(seed=0 if seed is None else 1)
            if drive_to_target(p, target, ScriptedConfig(rotate=rotate)).success:
                reached.add((str(seed), target))
    return reached


@pytest.mark.slow
def test_without_rotation_some_branch_is_missed():
    # Branch choice depends on the tip: with push/pull only (retract-and-retry still on),
    # some branches the rotating controller reaches are missed.
    with_rotation = _reached(rotate=True)
    without = _reached(rotate=False)
    assert {("None", t) for t in TARGETS} <= with_rotation
    assert with_rotation - without, f"push/pull alone reached {sorted(without)}"
    assert len(without) < len(with_rotation)


@pytest.mark.slow
@pytest.mark.parametrize("target", TARGETS)
def test_reaches_each_branch_on_most_random_phantoms(target):
    from kvd.phantom import Phantom

    reached = []
    for seed in range(10):
        p = SimPlatform(phantom=Phantom.random(seed), camera=SMALL)
        p.reset(seed=1)
        if drive_to_target(p, target).success:
            reached.append(seed)
    assert len(reached) >= 8, f"{target} reached on random phantoms {reached} only"


def test_section_region_counts_a_tip_beside_the_centre_line_at_the_target_depth(plat):
    from kvd.experts.scripted import _Driver

    with pytest.raises(ValueError, match="success_region"):
        ScriptedConfig(success_region="disc")
    point = _Driver(plat, "BCA", ScriptedConfig())
    section = _Driver(plat, "BCA", ScriptedConfig(success_region="section"))
    tol, goal = section.tol, section.goal
    v = plat.phantom.vessels["BCA"]
    i = int(np.argmin(np.abs(section.locator.arclength["BCA"] - section.locator.target_s)))
    radius = float(v.radius_mm[i])
    assert radius > tol  # the BCA is wider than delta: the reason for the region
    axis = v.centerline_mm[i + 1, :2] - v.centerline_mm[i - 1, :2]
    axis /= np.linalg.norm(axis)
    normal = np.array([-axis[1], axis[0], 0.0])
    beside = goal + normal * (radius - 0.5)  # on the wall side, at the target depth
    assert section.distance(beside) > tol
    assert section.section_distance(beside) == pytest.approx(0.0, abs=0.3)
    assert section.arrived(beside, section.distance(beside))
    assert not point.arrived(beside, point.distance(beside))
    short = goal - np.array([*axis, 0.0]) * 2.0 * tol  # on the centre line, short of it
    assert not section.arrived(short, section.distance(short))
    assert section.arrived(goal, 0.0) and point.arrived(goal, 0.0)
