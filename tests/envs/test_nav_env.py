"""The navigation env: checkers on every id, determinism, EO pixels, boundary, truncation."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from kvd.config import BASE_STATE_FEATURES, EnvConfig
from kvd.config.migrate import legacy_env_config
from kvd.envs import ENV_IDS, entry_names, make, sim_camera
from kvd.envs.testing import FakePlatform

STATE_FEATURES = entry_names(BASE_STATE_FEATURES)
STATE_HEADING_FEATURES = entry_names(["tip_heading"])
STATE_SLACK_FEATURES = entry_names(["slack"])
STATE_NEAR_FEATURES = entry_names(["near_target"])
STATE_AHEAD_FEATURES = entry_names(["path_ahead"])


def state_feature_names(heading=False, slack=False, near=False, ahead=False):
    """The entries of the base state vector with the old flags' observables appended."""
    extra = [
        n
        for n, on in zip(
            ("tip_heading", "slack", "near_target", "path_ahead"),
            (heading, slack, near, ahead),
            strict=True,
        )
        if on
    ]
    return entry_names([*BASE_STATE_FEATURES, *extra])


def nav_env(config=None, *, platform=None, knowledge=None, render_mode=None, **flat):
    """The env of ``config``, or of the schema-1 flat keywords (the old tests' spelling)."""
    cfg = config if config is not None else legacy_env_config(**flat)
    return make(
        cfg, platform=platform, knowledge=knowledge, render_mode=render_mode, state_only=False
    )


@pytest.fixture(scope="module")
def sim_platform():
    from kvd.phantom import Phantom
    from kvd.sim import CameraConfig, SimPlatform

    cfg = EnvConfig()
    return SimPlatform(
        Phantom.default(),
        camera=CameraConfig(
            width_px=cfg.camera.render_width_px, height_px=cfg.camera.render_height_px
        ),
        limits=cfg.task.limits,
    )


@pytest.mark.parametrize("env_id", sorted(ENV_IDS))
def test_checkers_on_registered_ids(env_id, sim_platform):
    env = gym.make(env_id, platform=sim_platform, observation={"width_px": 64, "height_px": 48})
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info["distance_to_target_px"] > legacy_env_config().task.success_distance_px


def test_sim_episode_info_and_same_seed_determinism(sim_platform):
    def rollout(seed):
        env = nav_env(platform=sim_platform, target="LCA")
        env.action_space.seed(seed)
        obs, info = env.reset(seed=seed)
        out = [(obs, info["tip_px"], info["initial_rotation_deg"])]
        for _ in range(4):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            out.append((obs, info["tip_px"], r))
            if term or trunc:
                break
        return out, info

    a, info = rollout(7)
    b, _ = rollout(7)
    c, _ = rollout(8)
    for (oa, ta, xa), (ob, tb, xb) in zip(a, b, strict=True):
        assert np.array_equal(oa, ob) and np.allclose(ta, tb) and xa == xb
    assert not np.array_equal(a[0][0], c[0][0])  # another seed: another trial
    for key in (
        "tip_px",
        "tip_mm",
        "distance_to_target_px",
        "distance_to_path_px",
        "tip_ndt",
        "tip_boundary_px",
        "translation_mm",
        "rotation_deg",
        "push_time_ms",
        "rotate_time_ms",
        "is_success",
        "reward_path_deviation",
        "reward_path_remaining",
    ):
        assert key in info
    assert np.isfinite(info["distance_to_path_px"]) and 0.0 <= info["tip_ndt"] <= 1.0


def test_explicit_observation_marks_the_tip_and_target():
    kw = dict(platform=FakePlatform(), obs_width_px=80, obs_height_px=64)
    raw_env = nav_env(observation="raw", **kw)
    eo_env = nav_env(observation="explicit", **kw)
    raw, _ = raw_env.reset(seed=5)
    eo, info = eo_env.reset(seed=5)
    marks = eo_env.config.observation.marks
    scale = np.array([80 / 160, 64 / 128])
    for point, rgb, alpha in (
        (info["tip_px"], marks.tip_rgb, marks.tip_alpha),
        (info["target_px"], marks.target_rgb, marks.target_alpha),
    ):
        x, y = np.floor(point * scale).astype(int)
        want = np.rint((1 - alpha) * raw[y, x] + alpha * np.array(rgb, float)).astype(np.uint8)
        assert np.array_equal(eo[y, x], want)
    # a path point half-way, away from tip and target, is marked with C3
    mid = eo_env.path.resampled_px[len(eo_env.path.resampled_px) // 2] * scale
    x, y = np.floor(mid).astype(int)
    want = np.rint(
        (1 - marks.path_alpha) * raw[y, x] + marks.path_alpha * np.array(marks.path_rgb, float)
    )
    assert np.array_equal(eo[y, x], want.astype(np.uint8))
    assert (np.abs(eo.astype(int) - raw).sum(axis=2) > 0).mean() < 0.3


def test_any_target_draws_all_three_and_the_observation_marks_the_drawn_one():
    kw = dict(platform=FakePlatform(), obs_width_px=80, obs_height_px=64, knowledge_state=True)
    env = nav_env(target="any", **kw)
    raw_env = nav_env(observation="raw", **{k: v for k, v in kw.items() if k != "knowledge_state"})
    marks = env.config.observation.marks
    scale = np.array([80 / 160, 64 / 128])
    plat = env.platform
    all_px = {
        t: plat.calibration.mm_to_px(np.asarray(plat.phantom.targets_mm[t])[:2])
        for t in ("LSA", "LCA", "BCA")
    }
    drawn = {}
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        raw, _ = raw_env.reset(seed=seed)
        t = info["target"]
        drawn.setdefault(t, seed)
        np.testing.assert_allclose(info["target_px"], all_px[t])
        for name, px in all_px.items():
            x, y = np.floor(px * scale).astype(int)
            blend = np.rint(
                (1 - marks.target_alpha) * raw[y, x]
                + marks.target_alpha * np.array(marks.target_rgb, float)
            ).astype(np.uint8)
            # The drawn target is marked; the other two are not.
            assert np.array_equal(obs["image"][y, x], blend) == (name == t), (seed, name)
        # The state vector's target offset points at the drawn target.
        s = dict(zip(STATE_FEATURES, obs["state"], strict=True))
        mm = plat.calibration.mm_per_px
        want = (all_px[t] - info["tip_px"]) * mm / 100.0
        assert (s["to_target_x"], s["to_target_y"]) == pytest.approx(tuple(want), abs=1e-5)
    assert set(drawn) == {"LSA", "LCA", "BCA"}
    # A reset option picks the target; the rest of the episode's draws stay the same.
    seed = drawn["LSA"]
    _, a = env.reset(seed=seed)
    _, b = env.reset(seed=seed, options={"target": "BCA"})
    assert (a["target"], b["target"]) == ("LSA", "BCA")
    assert a["initial_rotation_deg"] == b["initial_rotation_deg"]
    np.testing.assert_allclose(a["tip_px"], b["tip_px"])
    with pytest.raises(ValueError, match="target"):
        env.reset(seed=0, options={"target": "AORTA"})


def test_boundary_penalty_terminates_without_moving():
    plat = FakePlatform()
    env = nav_env(platform=plat, backward_range_mm=5.0, boundary_penalty=-33.0)
    _, info0 = env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.array([-1.0, 0.5], dtype=np.float32))
    assert term and not trunc and r == -33.0 and info["out_of_range"]
    assert info["translation_mm"] == 0.0 and plat.accumulated_translation_mm == 0.0
    assert np.allclose(info["tip_px"], info0["tip_px"])
    # a move inside the range is executed
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([-0.2, 0.0], dtype=np.float32))
    assert not term and info["translation_mm"] == pytest.approx(-4.0)


def test_default_boundary_penalty_is_never_better_than_standing_still():
    # Leaving the range earns the current step cost times the steps left: what standing
    # still until truncation would earn (undiscounted), so retracting out of range never pays.
    env = nav_env(platform=FakePlatform(), backward_range_mm=5.0, max_episode_steps=10)
    env.reset(seed=0)
    _, r_still, *_ = env.step(np.zeros(2, dtype=np.float32))  # step 1: stay
    _, r_out, term, _, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))  # step 2: out
    assert term and info["out_of_range"]
    assert r_still < 0.0
    assert r_out == pytest.approx(9 * r_still)  # steps 2..10 of standing still
    assert r_out == info["reward_boundary"]


def test_truncation_at_the_step_limit_and_success():
    env = nav_env(platform=FakePlatform(), max_episode_steps=3)
    env.reset(seed=1)
    flags = [env.step(np.zeros(2, dtype=np.float32))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    env = nav_env(platform=FakePlatform(), success_distance_px=1e6)
    env.reset(seed=1)
    _, r, term, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert term and info["is_success"] and r == 50.0


def test_action_scaling_and_pnr_reward_in_info():
    plat = FakePlatform()
    env = nav_env(platform=plat)
    env.reset(seed=2)
    _, r, _, _, info = env.step(np.array([0.25, -0.5], dtype=np.float32))
    assert info["commanded_translation_mm"] == pytest.approx(5.0)
    assert info["commanded_rotation_deg"] == pytest.approx(-45.0)
    expected = -(np.exp(0.005 * info["distance_to_path_px"]) + 0.01 * info["path_remaining_px"])
    assert r == pytest.approx(expected)


def test_config_validation_names_the_field():
    from kvd.config import ObservationConfig, PhantomsConfig, TaskConfig

    with pytest.raises(ValueError, match="ObservationConfig.variant"):
        ObservationConfig(variant="depth")
    with pytest.raises(ValueError, match="TaskConfig.success_distance_px"):
        TaskConfig(success_distance_px=0.0)
    with pytest.raises(ValueError, match="PhantomsConfig.seeds"):
        PhantomsConfig(seeds=(5, 5))
    with pytest.raises(ValueError, match="no variant observes depth"):
        legacy_env_config(observation="depth")


def test_random_target_and_oracle_noise_in_frame_px():
    env = nav_env(platform=FakePlatform(), target="random")
    assert env.config.task.target == "any"  # the old name is an alias
    names = {env.reset(seed=s)[1]["target"] for s in range(12)}
    assert names == {"LSA", "LCA", "BCA"}
    plat = FakePlatform()
    env = nav_env(platform=plat, tip_noise_px=2448.0 / 160 * 3.0)  # 3 frame px
    err = []
    for s in range(10):
        _, info = env.reset(seed=s)
        err.append(np.hypot(*(info["tip_px"] - plat.ground_truth().tip_px)))
    assert 1.0 < np.median(err) < 8.0


@pytest.mark.slow
def test_phantom_drawn_per_episode():
    env = nav_env(phantom_seeds=(0, 3), render_width_px=306, render_height_px=256)
    seen = set()
    for s in range(4):
        obs, info = env.reset(seed=s)
        seen.add(env.platform.phantom.name)
        assert env.observation_space.contains(obs) and np.isfinite(info["distance_to_path_px"])
    assert len(seen) >= 2


def test_knowledge_state_vector_matches_the_step(sim_platform):

    env = nav_env(platform=sim_platform, target="LSA", knowledge_state=True)
    obs, info0 = env.reset(seed=5)
    assert set(obs) == {"image", "state"} and obs["state"].shape == (len(STATE_FEATURES),)
    s0 = dict(zip(STATE_FEATURES, obs["state"], strict=True))
    assert s0["tip_dx"] == s0["tip_dy"] == s0["last_translation"] == s0["time"] == 0.0
    assert s0["path_remaining"] == pytest.approx(1.0, abs=0.02)
    obs, _, _, _, info = env.step(np.array([0.5, -0.25], dtype=np.float32))
    s = dict(zip(STATE_FEATURES, obs["state"], strict=True))
    cal = sim_platform.calibration
    cfg = env.config
    moved_mm = (info["tip_px"] - info0["tip_px"]) * cal.mm_per_px / cfg.task.max_translation_mm
    assert (s["tip_dx"], s["tip_dy"]) == pytest.approx(tuple(moved_mm), abs=1e-5)
    to_target = (info["target_px"] - info["tip_px"]) * cal.mm_per_px / 100.0
    assert (s["to_target_x"], s["to_target_y"]) == pytest.approx(tuple(to_target), abs=1e-5)
    span = cfg.task.forward_range_mm + cfg.task.backward_range_mm
    inserted = 2 * (info["accumulated_translation_mm"] + cfg.task.backward_range_mm) / span - 1
    assert s["inserted"] == pytest.approx(inserted, abs=1e-5)
    assert (s["last_translation"], s["last_rotation"]) == pytest.approx((0.5, -0.25))
    assert s["time"] == pytest.approx(1 / cfg.task.max_episode_steps)
    assert np.hypot(s["path_dir_x"], s["path_dir_y"]) == pytest.approx(1.0, abs=1e-5)
    assert s["path_remaining"] < s0["path_remaining"]  # a push up the descending aorta
    # Only the image goes to the image channel: the same frame as without the state.
    plain = nav_env(platform=sim_platform, target="LSA")
    img, _ = plain.reset(seed=5)
    obs2, _ = env.reset(seed=5)
    np.testing.assert_array_equal(obs2["image"], img)


def test_binned_noise_reaches_the_sim_camera():
    cfg = legacy_env_config(binned_noise=True)
    assert sim_camera(cfg).sensor_width_px == cfg.camera.reference_width_px
    assert sim_camera(cfg, 2448, 2048).binning == 1.0  # the detector's full-res frames
    assert sim_camera(legacy_env_config()).sensor_width_px is None
    env = nav_env(binned_noise=True, render_width_px=306, render_height_px=256)
    camera = env.platform.camera
    assert camera.noise_sigma == pytest.approx(camera.appearance.noise_sigma * 306 / 2448)
    from kvd.evaluation.reproduce import _sim_platform

    small = legacy_env_config(binned_noise=True, render_width_px=306, render_height_px=256)
    assert _sim_platform(small).camera.config.sensor_width_px == 2448  # `kvd eval`'s platform
    with pytest.raises(ValueError, match="binned_noise"):
        legacy_env_config(binned_noise="yes")


def test_state_heading_appends_where_the_tip_points(sim_platform):

    env = nav_env(platform=sim_platform, target="LSA", knowledge_state=True, state_heading=True)
    assert env.state_features == (*STATE_FEATURES, *STATE_HEADING_FEATURES)
    obs, _ = env.reset(seed=5)
    assert obs["state"].shape == (len(STATE_FEATURES) + 2,) and env.observation_space.contains(obs)
    plain = nav_env(platform=sim_platform, target="LSA", knowledge_state=True)
    base, _ = plain.reset(seed=5)
    np.testing.assert_array_equal(obs["state"][: len(STATE_FEATURES)], base["state"])
    for _ in range(3):
        obs, *_ = env.step(np.array([0.6, 0.2], dtype=np.float32))
        gt = sim_platform.ground_truth()
        want = np.array([gt.tip_direction[0], -gt.tip_direction[1]])  # px y points down
        heading = obs["state"][-2:]
        assert np.hypot(*heading) > 0.3
        assert float(heading @ want) / np.hypot(*heading) / np.hypot(*want) > 0.8


def test_target_weights_set_how_often_each_target_is_drawn():
    kw = dict(platform=FakePlatform(), obs_width_px=32, obs_height_px=32, target="any")
    only_bca = nav_env(target_weights=(0.0, 0.0, 1.0), **kw)
    assert {only_bca.reset(seed=s)[1]["target"] for s in range(10)} == {"BCA"}
    skewed = nav_env(target_weights=(1, 1, 8), **kw)
    drawn = [skewed.reset(seed=s)[1]["target"] for s in range(60)]
    assert drawn.count("BCA") > 30 and {"LSA", "LCA"} & set(drawn)
    for bad in [(1, 1), (1, -1, 1), (0, 0, 0), (1, float("nan"), 1)]:
        with pytest.raises(ValueError, match="target_weights"):
            legacy_env_config(target="any", target_weights=bad)


def test_remaining_geodesic_pays_the_way_through_the_lumen(sim_platform):
    import math

    with pytest.raises(ValueError, match="remaining"):
        legacy_env_config(remaining="euclid")
    plain = nav_env(platform=sim_platform, target="LCA", knowledge_state=True)
    _, info = plain.reset(seed=3)
    assert "geodesic_remaining_px" not in info
    assert info["remaining_px"] == info["path_remaining_px"]
    env = nav_env(platform=sim_platform, target="LCA", knowledge_state=True, remaining="geodesic")
    obs, info = env.reset(seed=3)
    assert info["remaining_px"] == info["geodesic_remaining_px"]
    assert obs["state"][STATE_FEATURES.index("path_remaining")] == pytest.approx(1.0)
    # the straight way through the lumen is no longer than the centred BDA-star path
    assert (
        0.7 * info["path_remaining_px"] < info["geodesic_remaining_px"] <= info["path_remaining_px"]
    )
    start = info["geodesic_remaining_px"]
    obs, reward, terminated, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
    assert not terminated and info["geodesic_remaining_px"] < start - 50  # 20 mm pushed in
    cfg = env.config
    want = -(
        math.exp(cfg.task.w1 * info["distance_to_path_px"])
        + cfg.task.w2 * info["geodesic_remaining_px"]
    )
    assert reward == pytest.approx(want)
    assert obs["state"][STATE_FEATURES.index("path_remaining")] == pytest.approx(
        info["geodesic_remaining_px"] / start, abs=1e-6
    )


def test_slack_counts_wire_fed_into_a_stall_as_way_left(sim_platform):
    for bad in (dict(slack_margin_mm=20.0), dict(remaining="geodesic", slack_margin_mm=-1.0)):
        with pytest.raises(ValueError, match="slack_margin_mm"):
            legacy_env_config(**bad)
    env = nav_env(
        platform=sim_platform,
        target="LCA",
        knowledge_state=True,
        remaining="geodesic",
        slack_margin_mm=5.0,
    )
    _, info = env.reset(seed=3)
    assert info["slack_mm"] == 0.0 and info["remaining_px"] == info["geodesic_remaining_px"]
    start = info["geodesic_remaining_px"]
    for _ in range(14):  # straight pushes: past the LCA the tip runs into the ascending aorta
        _, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        if terminated or truncated:
            break
        k = info["distance_to_target_px"] / info["distance_to_target_mm"]  # full-res px per mm
        progress_mm = (start - info["geodesic_remaining_px"]) / k
        assert info["slack_mm"] == pytest.approx(info["accumulated_translation_mm"] - progress_mm)
        excess = max(0.0, info["slack_mm"] - 5.0) * k
        assert info["remaining_px"] == pytest.approx(info["geodesic_remaining_px"] + excess)
    assert info["slack_mm"] > 30  # the pushes did not all bring the tip closer


def test_state_slack_appends_the_slack_to_the_state(sim_platform):

    with pytest.raises(ValueError, match="'slack' needs task.remaining: geodesic"):
        # the slack is measured through the lumen
        legacy_env_config(knowledge_state=True, state_slack=True)
    env = nav_env(
        platform=sim_platform,
        target="LCA",
        knowledge_state=True,
        remaining="geodesic",
        state_heading=True,
        state_slack=True,
    )
    names = (*STATE_FEATURES, *STATE_HEADING_FEATURES, *STATE_SLACK_FEATURES)
    assert env.state_features == names == state_feature_names(True, True)
    obs, info = env.reset(seed=3)
    assert obs["state"].shape == (len(names),) and env.observation_space.contains(obs)
    assert obs["state"][-1] == 0.0 and "slack_mm" in info
    # without a margin the slack is observed only: the reward's way left is the geodesic one
    assert info["remaining_px"] == info["geodesic_remaining_px"]
    for _ in range(14):  # past the LCA the tip runs into the ascending aorta: slack grows
        obs, _, terminated, truncated, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        assert obs["state"][-1] == pytest.approx(info["slack_mm"] / 100.0, abs=1e-6)
        assert info["remaining_px"] == info["geodesic_remaining_px"]
        if terminated or truncated:
            break
    assert obs["state"][-1] > 0.3


def test_state_near_target_appends_the_offset_to_the_target_at_a_finer_scale(sim_platform):

    env = nav_env(platform=sim_platform, target="LSA", knowledge_state=True, state_near_target=True)
    assert env.state_features == state_feature_names(near=True)
    assert env.state_features[-2:] == STATE_NEAR_FEATURES
    obs, _ = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    i = STATE_FEATURES.index("to_target_x")
    for _ in range(8):
        state = obs["state"]
        coarse, fine = state[i : i + 2], state[-2:]
        # ten times the coarse offset, clipped: far away it saturates, near it resolves
        np.testing.assert_allclose(fine, np.clip(10.0 * coarse, -2.0, 2.0), atol=1e-5)
        obs, _, terminated, truncated, _ = env.step(np.array([0.8, 0.1], dtype=np.float32))
        if terminated or truncated:
            break


def test_state_path_ahead_appends_the_path_past_the_nearest_point(sim_platform):
    from kvd.envs.observables import PATH_AHEAD_MM

    env = nav_env(
        platform=sim_platform,
        target="LCA",
        knowledge_state=True,
        state_near_target=True,
        state_path_ahead=True,
    )
    names = state_feature_names(near=True, ahead=True)
    assert env.state_features == names and names[-4:] == STATE_AHEAD_FEATURES
    obs, info = env.reset(seed=5)
    assert obs["state"].shape == (len(names),) and env.observation_space.contains(obs)
    mm = sim_platform.calibration.mm_per_px
    seen = []
    for _ in range(12):
        tip, path, j = env._tip, env._path_px, int(info["path_index"])
        for i, far in enumerate(PATH_AHEAD_MM):
            point = path[min(j + int(round(far / mm)), len(path) - 1)]
            want = np.clip((point - tip) * mm / 40.0, -2.0, 2.0)
            np.testing.assert_allclose(
                obs["state"][-4 + 2 * i : -2 + 2 * i or None], want, atol=1e-5
            )
        seen.append(obs["state"][-4:].copy())
        obs, _, terminated, truncated, info = env.step(np.array([0.8, 0.1], dtype=np.float32))
        if terminated or truncated:
            break
    # the far point lies farther from the tip than the near one, until the path's end
    assert np.linalg.norm(seen[0][2:]) > np.linalg.norm(seen[0][:2]) > 0.2
    assert np.ptp(np.array(seen), axis=0).max() > 0.1  # it follows the tip along the path


def test_success_region_section_counts_a_tip_on_the_wall_at_the_target_depth():
    from kvd.phantom import Phantom
    from kvd.platform import MotionReport
    from kvd.sim import CameraConfig, SimPlatform

    with pytest.raises(ValueError, match="success_region"):
        legacy_env_config(success_region="disc")
    cfg = legacy_env_config()
    platform = SimPlatform(
        Phantom.default(),
        camera=CameraConfig(
            width_px=cfg.camera.render_width_px, height_px=cfg.camera.render_height_px
        ),
        limits=cfg.task.limits,
    )
    env = nav_env(platform=platform, target="BCA", success_region="section")
    _, info = env.reset(seed=2)
    assert info["success_point"] is False and info["success_section"] is False
    # the region contains the paper's disc: never farther from the section than the point
    assert info["distance_to_section_px"] <= info["distance_to_target_px"]
    delta = env.config.task.success_distance_px
    section = env.section  # in mm on the camera plane
    to_mm = env.platform.calibration.mm_per_px / env._to_full  # full-res px -> mm
    axis, half = section.axis, section.half_width_mm / to_mm
    assert np.hypot(*axis) == pytest.approx(1.0)
    # the BCA's lumen is wider than delta: the reason for the option
    assert delta < half <= 1.5 * delta
    normal = np.array([-axis[1], axis[0]])
    target = env._target.copy()
    to_frame = 1.0 / env._to_full

    def at(offset_full_px):
        env._tip = target + np.asarray(offset_full_px) * to_frame
        return env._measure()

    wall = at(normal * (half - 4.0))  # beside the centre line, inside the lumen
    assert wall["distance_to_target_px"] > delta and wall["success_point"] is False
    assert wall["distance_to_section_px"] == pytest.approx(0.0, abs=1e-6)
    assert wall["success_section"] is True
    short = at(-axis * 1.5 * delta)  # on the centre line, short of the target depth
    assert short["distance_to_section_px"] == pytest.approx(1.5 * delta)
    assert short["success_point"] is False and short["success_section"] is False
    centre = at(axis * 0.5 * delta)
    assert centre["success_point"] is True and centre["success_section"] is True
    # the region contains the point's disc, also where the chord is short (a map whose target
    # pixel lies off the mask has no width there)
    env.section = dataclasses.replace(section, half_width_mm=0.0)
    for r in (0.2, 0.6, 0.95):
        for a in np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False):
            m = at(r * delta * np.array([np.cos(a), np.sin(a)]))
            assert m["success_point"] and m["success_section"], (r, a)
    env.section = section
    # the episode ends on the configured region
    env._tip = target + normal * (half - 4.0) * to_frame
    platform.move = lambda t, r: MotionReport(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # nothing moves
    env.knowledge.update = lambda frame: None  # no new detection: the tip stays where it is
    _, _, terminated, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert terminated and info["is_success"] and info["success_point"] is False


def test_state_history_stacks_the_last_states_newest_first(sim_platform):
    base = legacy_env_config(target="LCA", knowledge_state=True)
    cfg = dataclasses.replace(
        base, observation=dataclasses.replace(base.observation, state_history=3)
    )
    env = nav_env(cfg, platform=sim_platform)
    n = len(STATE_FEATURES)
    assert env.state_features[:n] == STATE_FEATURES
    assert env.state_features[n] == f"{STATE_FEATURES[0]}@-1" and len(env.state_features) == 3 * n
    obs, _ = env.reset(seed=3)
    assert obs["state"].shape == (3 * n,) and env.observation_space.contains(obs)
    s = obs["state"].reshape(3, n)
    assert (s[0] == s[1]).all() and (s[0] == s[2]).all()  # a reset repeats its first state
    states = [s[0]]
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5, 0.3], dtype=np.float32))
        states.insert(0, obs["state"][:n])
        expected = (states + [states[-1]] * 2)[:3]  # the reset's state fills the rest
        np.testing.assert_array_equal(obs["state"].reshape(3, n), np.stack(expected))
    with pytest.raises(ValueError, match="state_history"):
        dataclasses.replace(
            legacy_env_config(),
            observation=dataclasses.replace(base.observation, variant="kvd", state_history=2),
        )
