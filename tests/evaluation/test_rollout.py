"""Test-mode rollouts on a fake env, the platform tap, retraction and policy loading."""

from __future__ import annotations

import dataclasses
import json
import math

import gymnasium as gym
import numpy as np
import pytest

from kvd.agents.loading import load_policy, make_run_env, resolve_policy_files
from kvd.agents.run_folder import RunFolder
from kvd.config import EnvConfig
from kvd.envs import GuidewireNavEnv
from kvd.envs.testing import FakePlatform
from kvd.evaluation import PlatformTap, Trajectory, retract, run_episode
from kvd.robot import ActionLimits, MotorConfig, translation_time_ms
from tests.helpers import make_legacy_run, train_tiny_policy


class LineEnv(gym.Env):
    """A point on a line: action[0] moves it, success at ``goal``; infos like the nav env's."""

    def __init__(self, goal: float = 2.5, max_steps: int = 10) -> None:
        self.observation_space = gym.spaces.Box(-100, 100, (1,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (2,), dtype=np.float32)
        self.goal, self.max_steps = goal, max_steps

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = 0.0, 0
        return np.array([self.x], np.float32), {"tip_px": np.array([self.x, 0.0])}

    def step(self, action):
        self.x += float(action[0])
        self.t += 1
        success = self.x >= self.goal
        info = {
            "tip_px": np.array([self.x, 0.0]),
            "distance_to_target_px": abs(self.goal - self.x),
            "translation_mm": float(action[0]),
            "rotation_deg": float(action[1]),
            "motor_time_ms": 100.0,
            "is_success": success,
            "nan_value": float("nan"),
        }
        return np.array([self.x], np.float32), -1.0, success, self.t >= self.max_steps, info


class RecordingPolicy:
    """An SB3-like policy that remembers the ``deterministic`` flags it was called with."""

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)
        self.flags: list[bool] = []

    def predict(self, obs, deterministic=False):
        self.flags.append(deterministic)
        return self.action, None


def test_run_episode_records_steps_until_success(tmp_path):
    policy = RecordingPolicy([1.0, -0.5])
    seen = []
    traj = run_episode(LineEnv(), policy, on_step=lambda e: seen.append((e.step, e.reward)))
    assert policy.flags == [True, True, True]  # test mode: deterministic by default
    assert traj.n_steps == 3 and traj.success and seen == [(1, -1.0), (2, -1.0), (3, -1.0)]
    assert [s["step"] for s in traj.steps] == [1, 2, 3]
    assert traj.steps[-1]["terminated"] and not traj.steps[0]["terminated"]
    assert traj.steps[0]["action"] == [1.0, -0.5]
    s = traj.summary()
    assert s["motor_time_ms"] == 300.0 and s["translation_travel_mm"] == 3.0
    assert s["rotation_travel_deg"] == 1.5 and s["total_reward"] == -3.0
    assert s["procedure_time_s"] == pytest.approx((300.0 + s["compute_ms"]) / 1000.0)
    assert s["compute_ms"] >= s["policy_ms"] > 0.0
    path = traj.save(tmp_path / "t.json")
    raw = json.loads(path.read_text())  # plain JSON: arrays as lists, NaN as null
    assert raw["steps"][0]["nan_value"] is None and raw["reset"]["tip_px"] == [0.0, 0.0]
    assert raw["summary"]["success"] is True
    back = Trajectory.load(path)
    assert back.steps == raw["steps"] and back.summary()["steps"] == 3


def test_run_episode_stops_at_truncation_or_max_steps_and_accepts_callables():
    traj = run_episode(LineEnv(max_steps=4), lambda obs: np.array([0.1, 0.0]))
    assert traj.n_steps == 4 and not traj.success and traj.steps[-1]["truncated"]
    assert run_episode(LineEnv(), lambda obs: np.zeros(2), max_steps=2).n_steps == 2


def test_on_reset_can_abort_before_the_first_action():
    policy = RecordingPolicy([1.0, 0.0])

    def refuse(traj, frame):
        assert traj.n_steps == 0 and "reset_ms" in traj.reset_info
        raise RuntimeError("tip not where expected")

    with pytest.raises(RuntimeError, match="not where"):
        run_episode(LineEnv(), policy, on_reset=refuse)
    assert policy.flags == []  # nothing acted


def test_tap_forwards_records_frames_and_splits_platform_time():
    inner = FakePlatform()
    tap = PlatformTap(inner)
    assert tap.phantom is inner.phantom and tap.calibration == inner.calibration
    assert callable(tap.ground_truth)  # the oracle tip detector needs it
    cfg = EnvConfig(task={"max_episode_steps": 3}, observation={"width_px": 32, "height_px": 32})
    env = GuidewireNavEnv(cfg, platform=tap)
    frames = []
    traj = run_episode(
        env,
        lambda obs: np.array([0.5, 0.1]),
        seed=1,
        on_reset=lambda t, f: frames.append(f),
        on_step=lambda e: frames.append(e.frame),
    )
    assert len(frames) == traj.n_steps + 1 and all(f.shape == (128, 160) for f in frames)
    assert frames[-1] is tap.last_frame and not np.array_equal(frames[0], frames[-1])
    for rec in [traj.reset_info, *traj.steps]:
        assert rec["platform_ms"] >= 0.0 and rec["compute_ms"] >= 0.0
    assert traj.steps[-1]["accumulated_translation_mm"] == pytest.approx(
        inner.accumulated_translation_mm
    )


def test_retract_returns_to_the_start_in_steps_of_at_most_s():
    platform = FakePlatform(limits=ActionLimits(max_translation_mm=20.0))
    platform.reset(seed=0)
    for t in (20.0, 20.0, 7.0, -2.0):
        platform.move(t, 0.0)
    res = retract(platform, 20.0)
    assert res.complete and platform.accumulated_translation_mm == 0.0
    assert res.moves == 3 and res.translation_mm == pytest.approx(-45.0)
    expected = sum(translation_time_ms(t, MotorConfig()) for t in (20.0, 20.0, 5.0))
    assert res.motor_time_ms == pytest.approx(expected)
    assert retract(platform, 20.0).moves == 0  # already at the start
    with pytest.raises(ValueError, match="max_step_mm"):
        retract(platform, 0.0)


def test_retract_reports_a_platform_that_does_not_move():
    class Stuck(FakePlatform):
        def move(self, translation_mm, rotation_deg):
            report = super().move(0.0, 0.0)
            return dataclasses.replace(report, refused=True, message="clamped")

    platform = Stuck()
    platform._accumulated_mm = 12.0
    res = retract(platform, 20.0)
    assert not res.complete and res.moves == 1 and res.message == "clamped"
    assert res.remaining_mm == 12.0


def test_retract_ends_at_a_move_a_stop_interrupted():
    # STOP at 11.25 mm in: the move in progress ends early, and no further move is sent.
    class Stopped(FakePlatform):
        def move(self, translation_mm, rotation_deg):
            self.moves = getattr(self, "moves", 0) + 1
            report = super().move(translation_mm / 2, rotation_deg)  # cut half-way
            return dataclasses.replace(report, interrupted=True, message="stopped after 2 mm")

    platform = Stopped()
    platform._accumulated_mm = 11.25
    res = retract(platform, 4.0)
    assert platform.moves == 1 and res.moves == 1
    assert res.interrupted and not res.complete and "STOP" in res.message
    assert res.remaining_mm == pytest.approx(9.25)


def test_a_platform_wrapper_forwards_everything_it_does_not_override():
    from kvd.platform import PlatformWrapper

    inner = FakePlatform()
    wrapper = PlatformWrapper(inner)
    wrapper.reset(seed=3)
    report = wrapper.move(5.0, 10.0)
    assert report.translation_mm == inner.accumulated_translation_mm == 5.0
    assert wrapper.accumulated_translation_mm == 5.0 and wrapper.calibration == inner.calibration
    assert wrapper.capture().shape == (128, 160) and wrapper.phantom is inner.phantom
    assert PlatformTap(wrapper).unwrapped is inner  # through two layers
    with pytest.raises(AttributeError):
        _ = wrapper.no_such_attribute


# ----------------------------------------------------------------------------- policy files


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return train_tiny_policy(tmp_path_factory.mktemp("run"), max_episode_steps=10)


def test_load_policy_from_a_run_folder_or_zip(run_dir, tmp_path):
    pol = load_policy(run_dir)
    assert pol.model_path == run_dir / "final_model.zip"
    assert pol.config.env.observation.encoder == "test-cnn"
    assert pol.config.env.task.max_episode_steps == 10
    ckpt = run_dir / "checkpoints"
    ckpt.mkdir(exist_ok=True)
    (ckpt / "sac_20_steps.zip").write_bytes((run_dir / "final_model.zip").read_bytes())
    zip_path, folder = resolve_policy_files(ckpt / "sac_20_steps.zip")
    assert zip_path == ckpt / "sac_20_steps.zip" and folder.root == run_dir  # config one up
    env = make_run_env(pol, FakePlatform(), max_episode_steps=2)
    traj = run_episode(env, pol, seed=0)
    assert traj.n_steps <= 2 and env.observation_space.shape == (16,)
    assert all(-1.0 <= a <= 1.0 for s in traj.steps for a in s["action"])


def test_a_run_folder_of_the_old_layout_loads_and_runs(run_dir, tmp_path):
    legacy = make_legacy_run(run_dir, tmp_path / "legacy")
    folder = RunFolder(legacy)
    assert folder.legacy_config_file.is_file() and not folder.config_file.is_file()
    pol = load_policy(legacy)
    assert pol.config == load_policy(run_dir).config  # schema 1 upgraded to the same config
    traj = run_episode(make_run_env(pol, FakePlatform(), max_episode_steps=2), pol, seed=0)
    assert 1 <= traj.n_steps <= 2


def test_policy_errors_say_what_is_missing(run_dir, tmp_path):
    config_text = RunFolder(run_dir).config_file.read_text()
    with pytest.raises(FileNotFoundError, match="policy not found"):
        load_policy(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no config.yaml"):
        load_policy(tmp_path)
    (tmp_path / "config.yaml").write_text(config_text)
    with pytest.raises(FileNotFoundError, match="has no model"):
        load_policy(tmp_path)
    lonely = tmp_path / "sub" / "m.zip"
    lonely.parent.mkdir()
    lonely.write_bytes((run_dir / "final_model.zip").read_bytes())
    (tmp_path / "config.yaml").unlink()
    with pytest.raises(FileNotFoundError, match=r"no config.yaml \(or config.json\) next to"):
        load_policy(lonely)
    with pytest.raises(ValueError, match="not an SB3 .zip"):
        load_policy(run_dir / "config.yaml")
    (lonely.parent / "config.json").write_text('{"variant": "kvd", "bogus": 1}')
    with pytest.raises(ValueError, match="not a valid `kvd train` config"):
        load_policy(lonely)
    (lonely.parent / "config.json").unlink()
    (lonely.parent / "config.yaml").write_text(
        "env:\n  task:\n    target: XYZ\nschema_version: 2\n"
    )
    with pytest.raises(ValueError, match="not a valid `kvd train` config"):
        load_policy(lonely)
    (lonely.parent / "config.yaml").write_text(config_text)
    lonely.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a loadable SB3 SAC model"):
        load_policy(lonely)


def test_run_env_must_match_the_policy_observation(run_dir):
    pol = load_policy(run_dir)
    baseline = pol.config.env.replace(
        observation={"variant": "baseline", "width_px": None, "height_px": None}
    )
    pol.config = dataclasses.replace(pol.config, env=baseline)  # raw 80x80 frames
    with pytest.raises(ValueError, match="does not match the policy"):
        make_run_env(pol, FakePlatform())


def test_summary_of_an_empty_trajectory_is_finite():
    s = Trajectory(reset_info={"reset_ms": 5.0, "distance_to_target_px": 10.0}).summary()
    assert s["steps"] == 0 and not s["success"] and s["final_distance_to_target_px"] == 10.0
    assert math.isclose(s["procedure_time_s"], 0.005)
