"""SimPlatform: the Platform contract, robot limits, motor times, determinism, ground truth."""

import numpy as np
import pytest

from kvd.platform import Platform
from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms
from kvd.sim import AppearanceConfig, CameraConfig, SimPlatform, StartJitterConfig

SMALL = CameraConfig(width_px=306, height_px=256)


@pytest.fixture(scope="module")
def phantom():
    from kvd.phantom import Phantom

    return Phantom.default()


@pytest.fixture(scope="module")
def plat(phantom):
    return SimPlatform(phantom=phantom, camera=SMALL)


def _drive(p, actions):
    return [p.move(t, r) for t, r in actions]


ACTIONS = [(10.0, 30.0), (15.0, -60.0), (-5.0, 90.0), (20.0, 0.0), (8.0, -45.0)]


def test_is_a_platform_and_captures_frames(plat):
    assert isinstance(plat, Platform)
    plat.reset(seed=0)
    frame = plat.capture()
    assert frame.dtype == np.uint8 and frame.shape == (256, 306)
    assert plat.calibration.width_px == 306


def test_same_seed_and_actions_give_the_same_trial(plat):
    plat.reset(seed=7, rotation_deg=20.0)
    _drive(plat, ACTIONS)
    a = plat.ground_truth()
    frame_a = plat.capture()
    plat.reset(seed=7, rotation_deg=20.0)
    _drive(plat, ACTIONS)
    b = plat.ground_truth()
    np.testing.assert_array_equal(a.wire_mm, b.wire_mm)
    np.testing.assert_array_equal(frame_a, plat.capture())
    plat.reset(seed=8, rotation_deg=20.0)
    _drive(plat, ACTIONS)
    assert not np.allclose(plat.ground_truth().tip_mm, a.tip_mm, atol=1e-3)


def test_reset_retracts_to_the_start_with_jitter_inside_bounds(phantom):
    p = SimPlatform(phantom=phantom, camera=SMALL, jitter=StartJitterConfig(2.0, 10.0))
    starts = []
    for seed in range(6):
        p.reset(seed=seed, rotation_deg=30.0)
        assert p.accumulated_translation_mm == 0.0
        assert abs(p.rod.inserted_mm - p.start_inserted_mm) <= 2.0 + 1e-9
        assert abs(p.rod.rotation_deg - 30.0) <= 10.0 + 1e-9
        starts.append(p.rod.inserted_mm)
    assert len({round(s, 6) for s in starts}) == 6
    p.move(20.0, 0.0)
    p.reset(seed=0)
    assert p.rod.inserted_mm == pytest.approx(starts[0])


def test_no_jitter_resets_exactly(phantom):
    p = SimPlatform(phantom=phantom, camera=SMALL, jitter=StartJitterConfig(0.0, 0.0))
    p.reset(seed=1, rotation_deg=45.0)
    assert p.rod.inserted_mm == pytest.approx(p.start_inserted_mm)
    assert p.rod.rotation_deg == pytest.approx(45.0)


def test_motion_report_motor_times_follow_the_robot_formulas(phantom):
    motor = MotorConfig(push_rpm=800.0, rotate_rpm=500.0)
    p = SimPlatform(phantom=phantom, camera=SMALL, motor=motor)
    p.reset(seed=0)
    acc = 0.0
    for t, r in ACTIONS:
        rep = p.move(t, r)
        assert not rep.refused
        assert rep.commanded_translation_mm == t and rep.commanded_rotation_deg == r
        assert rep.push_time_ms == pytest.approx(translation_time_ms(rep.translation_mm, motor))
        assert rep.rotate_time_ms == pytest.approx(rotation_time_ms(rep.rotation_deg, motor))
        assert rep.rotation_deg == pytest.approx(r)
        assert rep.tip_advance_mm is not None and np.isfinite(rep.tip_advance_mm)
        assert "max_penetration_mm" in rep.extra
        acc += rep.translation_mm
    assert p.accumulated_translation_mm == pytest.approx(acc)
    assert acc == pytest.approx(sum(t for t, _ in ACTIONS), abs=1e-6)


def test_moves_outside_the_range_are_refused_and_nothing_moves(phantom):
    lim = ActionLimits(forward_range_mm=12.0, backward_range_mm=5.0)
    p = SimPlatform(phantom=phantom, camera=SMALL, limits=lim)
    p.reset(seed=0)
    assert not p.move(8.0, 0.0).refused
    before = p.ground_truth()
    rep = p.move(8.0, 45.0)  # would reach 16 mm > d_f
    assert rep.refused and "outside the movement range" in rep.message
    assert rep.translation_mm == 0.0 and rep.rotation_deg == 0.0 and rep.motor_time_ms == 0.0
    np.testing.assert_array_equal(p.ground_truth().wire_mm, before.wire_mm)
    assert p.accumulated_translation_mm == pytest.approx(8.0)
    assert p.move(-14.0, 0.0).refused  # would reach -6 mm < -d_b
    assert not p.move(-13.0, 0.0).refused
    assert p.accumulated_translation_mm == pytest.approx(-5.0)


@pytest.mark.parametrize(
    ("t", "r", "match"),
    [
        (20.5, 0.0, "S = 20"),
        (-21.0, 0.0, "S = 20"),
        (0.0, 91.0, "R = 90"),
        (float("nan"), 0.0, "finite"),
    ],
)
def test_commands_beyond_the_step_limits_raise(plat, t, r, match):
    plat.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        plat.move(t, r)
    assert plat.accumulated_translation_mm == 0.0


def test_ground_truth_is_consistent_with_the_image(plat):
    plat.reset(seed=3)
    _drive(plat, ACTIONS[:3])
    gt = plat.ground_truth()
    cal = plat.calibration
    np.testing.assert_allclose(gt.tip_mm, gt.wire_mm[-1])
    np.testing.assert_allclose(gt.tip_px, cal.mm_to_px(gt.tip_mm[:2]))
    np.testing.assert_allclose(gt.wire_px, cal.mm_to_px(gt.wire_mm[:, :2]))
    assert np.linalg.norm(gt.tip_direction) == pytest.approx(1.0)
    assert gt.lumen_mask.shape == (256, 306)
    u, v = np.floor(gt.wire_px).astype(int).T
    assert gt.lumen_mask[v, u].all()  # the wire lies in the projected lumen
    frame = plat.capture().astype(int)
    bg = plat.camera.background().astype(int)
    assert (frame[v, u] < bg[v, u] - 30).mean() > 0.9  # and it is drawn there, dark


def test_appearance_config_draws_a_look_per_seed(phantom):
    p = SimPlatform(phantom=phantom, camera=SMALL, appearance=AppearanceConfig())
    p.reset(seed=1)
    bg1, cal1 = p.camera.background().copy(), p.calibration
    p.reset(seed=2)
    assert not np.array_equal(p.camera.background(), bg1) and p.calibration != cal1
    p.reset(seed=1)
    np.testing.assert_array_equal(p.camera.background(), bg1)
    assert p.calibration == cal1
