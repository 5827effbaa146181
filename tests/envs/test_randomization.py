"""Domain randomization: each field changes what it says, an episode seed gives one draw, and
an env without it draws exactly what it drew before."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kvd.config.migrate import legacy_env_config
from kvd.config.randomization import GROUPS, RandomizationConfig
from kvd.envs import make
from kvd.envs.randomization import PerturbedTipDetector
from kvd.envs.testing import FakePlatform
from kvd.perception.tip import TipDetection


def nav_env(*, platform=None, **flat):
    """The env of schema-1 flat keywords (the old tests' spelling)."""
    return make(legacy_env_config(**flat), platform=platform, state_only=False)


@pytest.fixture(scope="module")
def platform():
    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform

    return SimPlatform(Phantom.default(), camera=CameraConfig(width_px=306, height_px=256))


def _env(platform, **fields):
    return nav_env(platform=platform, randomization=RandomizationConfig(**fields))


@pytest.mark.parametrize(
    ("field", "values", "rod_field"),
    [
        ("tip_angle_deg", (30.0, 60.0), "tip_angle_deg"),
        ("tip_length_mm", (8.0, 16.0), "tip_curve_length_mm"),
        ("friction_coefficient", (0.04, 0.15), "friction_coefficient"),
        ("shaft_stiffness_scale", (0.5, 2.0), "shaft_bending_stiffness_nmm2"),
        ("tip_stiffness_scale", (0.5, 2.0), "tip_bending_stiffness_nmm2"),
    ],
)
def test_each_wire_field_draws_a_new_guidewire(platform, field, values, rod_field):
    base = platform.rod.config
    env = _env(platform, **{field: values})
    got = {}
    for seed in (1, 2, 1):
        env.reset(seed=seed)
        cfg = platform.rod.config
        got.setdefault(seed, getattr(cfg, rod_field))
        assert getattr(cfg, rod_field) == got[seed]  # the same seed: the same wire
        lo, hi = values
        if field.endswith("_scale"):
            lo, hi = lo * getattr(base, rod_field), hi * getattr(base, rod_field)
        assert lo <= getattr(cfg, rod_field) <= hi
        # Only this property changes.
        others = {k: v for k, v in vars(cfg).items() if k != rod_field}
        assert others == {k: v for k, v in vars(base).items() if k != rod_field}
    assert got[1] != got[2]
    env.close()
    platform.set_wire(base)  # the module's platform back to the nominal wire


def test_start_pose_moves_and_tilts_the_sheath(platform):
    phantom = platform.phantom
    env = _env(platform, start_depth_mm=5.0, start_tilt_deg=3.0, start_insertion_mm=5.0)
    starts = []
    for seed in range(3):
        _, info = env.reset(seed=seed)
        r = info["randomization"]
        p, d = np.array(r["start_position_mm"]), np.array(r["start_direction"])
        assert not np.allclose(p, phantom.start_position_mm)
        assert np.linalg.norm(p - phantom.start_position_mm) <= 5.0 + 1e-6
        assert phantom.lumen_distance(p[None])[0] < -2.0
        tilt = math.degrees(math.acos(np.clip(d @ phantom.start_direction, -1, 1)))
        assert tilt <= 3.0 + 0.5  # plus the aorta's own turn over the shift
        assert abs(r["rod"]["initial_inserted_mm"] - platform.rod.config.initial_inserted_mm) < 1e-9
        starts.append(p)
    assert not np.allclose(starts[0], starts[1])
    env.close()
    platform.set_wire(env._world.base_rod)


def test_camera_look_and_pose_change_the_frame_and_calibration(platform):
    from kvd.sim.camera import AppearanceConfig

    look = AppearanceConfig(shift_mm=0.0, scale=(1.0, 1.0))
    env = _env(platform, appearance=look, camera_shift_mm=2.0, camera_scale=0.02)
    plain = nav_env(platform=platform)
    nominal = platform.camera.calibration
    obs_a, info_a = env.reset(seed=4)
    cal = platform.calibration
    assert cal.origin_mm != nominal.origin_mm and cal.mm_per_px != nominal.mm_per_px
    assert abs(cal.mm_per_px / nominal.mm_per_px - 1) <= 0.021
    # The target pixel and the vessel map follow the moved camera.
    target_mm = platform.phantom.targets_mm["LSA"][:2]
    np.testing.assert_allclose(info_a["target_px"], cal.mm_to_px(target_mm))
    mask = env.knowledge.vessels.mask
    assert np.array_equal(mask, platform.ground_truth().lumen_mask)
    obs_b, _ = env.reset(seed=4)
    assert np.array_equal(obs_a, obs_b)  # the same seed: the same look and pose
    obs_c, _ = env.reset(seed=5)
    assert not np.array_equal(obs_a, obs_c)
    platform.set_appearance(type(platform.camera.appearance)())
    obs_plain, _ = plain.reset(seed=4)
    assert not np.array_equal(obs_a, obs_plain)


def test_tip_noise_and_dropout():
    plat = FakePlatform()
    noisy = nav_env(platform=plat, randomization=RandomizationConfig(tip_noise_px=(40.0, 40.0)))
    err = []
    for seed in range(8):
        _, info = noisy.reset(seed=seed)
        assert info["randomization"]["tip_noise_px"] == 40.0
        err.append(np.hypot(*(info["tip_px"] - plat.ground_truth().tip_px)))
    # 40 full-res px on a 160 px frame is 2.6 px per axis: the median error ~3 px.
    assert 1.0 < np.median(err) < 8.0
    drop = nav_env(platform=plat, randomization=RandomizationConfig(tip_dropout=0.9))
    lost = []
    for seed in range(3):
        _, info = drop.reset(seed=seed)
        assert info["tip_detected"]  # never at the first frame: an episode needs its start
        for _ in range(10):
            lost.append(not drop.step(np.array([0.1, 0.0], np.float32))[4]["tip_detected"])
    # The tracker holds a missed tip for two frames, then loses it until the next detection.
    assert np.mean(lost) > 0.3


def test_perturbed_detector_keeps_the_first_detection():
    class Fixed:
        def detect(self, frame, hint_px=None):
            return TipDetection(np.array([10.0, 10.0]), 1.0)

    det = PerturbedTipDetector(Fixed())  # type: ignore[arg-type]
    det.begin(noise_px=0.0, dropout=0.9, seed=0)
    frame = np.zeros((20, 20), np.uint8)
    assert det.detect(frame) is not None
    assert sum(det.detect(frame) is None for _ in range(50)) > 30


def test_off_by_default_draws_what_it_drew_before():
    # An env with randomization (drawn after everything else) keeps the episode's other draws,
    # and one without it draws exactly as before: same target, rotation, start.
    kw = dict(platform=FakePlatform(), target="any")
    plain = nav_env(**kw)
    tip = nav_env(**kw, randomization=RandomizationConfig(tip_noise_px=(0.0, 0.0)))
    for seed in range(5):
        _, a = plain.reset(seed=seed)
        _, b = tip.reset(seed=seed)
        assert (a["target"], a["initial_rotation_deg"], a["platform_seed"]) == (
            b["target"],
            b["initial_rotation_deg"],
            b["platform_seed"],
        )
        assert "randomization" not in a and "randomization" in b
    assert not RandomizationConfig().enabled


def test_needs_the_sim_for_wire_and_camera():
    env = nav_env(
        platform=FakePlatform(), randomization=RandomizationConfig(friction_coefficient=(0.1, 0.2))
    )
    with pytest.raises(ValueError, match="sim platform"):
        env.reset(seed=0)


def test_config_validation_groups_and_json_round_trip():
    for bad, match in (
        ({"tip_angle_deg": (60.0, 30.0)}, "tip_angle_deg"),
        ({"tip_dropout": 1.5}, "tip_dropout"),
        ({"camera_scale": -0.1}, "camera_scale"),
        ({"tip_noise_px": 3.0}, "tip_noise_px"),
    ):
        with pytest.raises(ValueError, match=match):
            RandomizationConfig(**bad)
    from kvd.sim.camera import AppearanceConfig

    with pytest.raises(ValueError, match="camera_shift_mm"):
        RandomizationConfig(appearance=AppearanceConfig())  # its pose part is not 0
    std = RandomizationConfig.standard()
    assert std.wire and std.start and std.camera and std.tip
    only = RandomizationConfig.groups(["wire", "tip"])
    assert only.wire and only.tip and not only.start and not only.camera
    assert RandomizationConfig.groups(["all"]) == std
    for group, names in GROUPS.items():
        assert all(hasattr(std, n) for n in names), group
    again = RandomizationConfig.from_any(json.loads(json.dumps(std.to_dict())))
    assert again == std
    from kvd.config import TrainConfig, from_dict, to_dict

    cfg = TrainConfig(env={"randomization": std})
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg  # a saved run resumes as the same run
    assert len(std.describe()) == 13
