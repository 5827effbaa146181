"""Scripted demonstrations (``run.demo_episodes``): collected through the run's own env,
saved, reused, and written into SAC's replay buffer before learning starts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer

from kvd.agents import demos as demos_mod
from kvd.agents.demos import (
    DEMO_SEED_OFFSET,
    Demonstrations,
    add_to_replay_buffer,
    collect_scripted,
)
from kvd.agents.envs import make_env
from kvd.agents.run_folder import RunFolder
from kvd.agents.train import ResumeError, train
from kvd.config import ConfigError, TrainConfig, from_dict
from kvd.envs.testing import FakePlatform
from tests.helpers import legacy_config_json, tiny_config

# The state variant on arch-I, LSA: the scripted controller reaches it in ~14 moves (< 1 s).
STATE_LSA = {
    "variant": "state",
    "target": "LSA",
    "total_steps": 120,
    "progress": False,
    "env": {"max_episode_steps": 30},
}


def state_lsa(**changes) -> TrainConfig:
    return tiny_config(**{**STATE_LSA, **changes})


def with_run(config: TrainConfig, **run) -> TrainConfig:
    """``config`` with these ``run`` fields."""
    return dataclasses.replace(config, run=dataclasses.replace(config.run, **run))


@pytest.fixture(scope="module")
def lsa_demos() -> Demonstrations:
    env = make_env(state_lsa())
    try:
        return collect_scripted(env, 2, seed=5, progress=False)
    finally:
        env.close()


def test_scripted_episodes_are_the_envs_own_transitions(lsa_demos):
    d = lsa_demos
    assert d.episodes == 2 and d.successes.all() and set(d.targets) == {"LSA"}
    assert d.seeds.tolist() == [5 + DEMO_SEED_OFFSET, 6 + DEMO_SEED_OFFSET]
    assert len(d) == len(d.observations) == len(d.rewards) == len(d.terminated)
    assert np.abs(d.actions).max() <= 1.0 and d.actions.dtype == np.float32
    # Each episode ends on the move that reached the target, a termination.
    for e in range(2):
        ends = d.terminated[d.episode == e]
        assert ends[-1] and not ends[:-1].any()
    # Consecutive transitions chain: one's next observation is the next one's observation.
    first = d.episode == 0
    np.testing.assert_array_equal(d.next_observations[first][:-1], d.observations[first][1:])
    # The same reset seed and the recorded actions give the same rewards in a fresh env.
    env = make_env(state_lsa())
    obs, _ = env.reset(seed=int(d.seeds[0]))
    np.testing.assert_allclose(obs, d.observations[0], atol=1e-6)
    rewards = [env.step(a)[1] for a in d.actions[first]]
    env.close()
    np.testing.assert_allclose(rewards, d.rewards[first], rtol=1e-5, atol=1e-4)


def test_save_load_head_extend_round_trip(lsa_demos, tmp_path):
    path = tmp_path / "demos.npz"
    lsa_demos.save(path)
    back = Demonstrations.load(path)
    for f in dataclasses.fields(Demonstrations):
        np.testing.assert_array_equal(getattr(back, f.name), getattr(lsa_demos, f.name))
    one = back.head(1)
    assert one.episodes == 1 and len(one) == int((back.episode == 0).sum())
    again = one.extend(back.head(1))
    assert again.episodes == 2 and again.episode.max() == 1 and len(again) == 2 * len(one)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a kvd demonstrations file"):
        Demonstrations.load(tmp_path / "other.npz")


def test_add_to_replay_buffer_writes_every_transition_and_checks_shapes(lsa_demos):
    env = make_env(state_lsa())
    space, actions = env.observation_space, env.action_space
    env.close()
    buf = ReplayBuffer(500, space, actions, n_envs=1)
    n = add_to_replay_buffer(buf, lsa_demos)
    assert n == len(lsa_demos) == buf.pos
    np.testing.assert_array_equal(buf.observations[:n, 0], lsa_demos.observations)
    np.testing.assert_array_equal(buf.actions[:n, 0], lsa_demos.actions)
    np.testing.assert_array_equal(buf.dones[:n, 0], lsa_demos.terminated)
    two = ReplayBuffer(500, space, actions, n_envs=2)
    assert add_to_replay_buffer(two, lsa_demos) == len(lsa_demos) // 2 * 2
    with pytest.raises(ValueError, match="do not fit"):
        add_to_replay_buffer(ReplayBuffer(10, space, actions, n_envs=1), lsa_demos)
    import gymnasium as gym

    other = gym.spaces.Box(-1, 1, (space.shape[0] + 1,), np.float32)
    with pytest.raises(ValueError, match="another env"):
        add_to_replay_buffer(ReplayBuffer(500, other, actions, n_envs=1), lsa_demos)


def test_demonstrations_need_the_sim_platform():
    env = make_env(state_lsa(), platform_factory=FakePlatform)
    with pytest.raises(ValueError, match="sim platform"):
        collect_scripted(env, 1, seed=0, progress=False)
    env.close()


def test_a_run_with_demos_starts_from_them_and_reuses_the_saved_file(tmp_path, monkeypatch):
    cfg = state_lsa(demo_episodes=1, checkpoint_every=100)
    run = RunFolder(tmp_path / "run")
    train(cfg, run.root)
    saved = Demonstrations.load(run.demos)
    assert saved.episodes == 1 and saved.successes.all()
    from stable_baselines3.common.save_util import load_from_pkl

    buf = load_from_pkl(run.checkpoint_buffer(100))
    n = len(saved)
    np.testing.assert_array_equal(buf.observations[:n, 0], saved.observations)
    np.testing.assert_array_equal(buf.actions[:n, 0], saved.actions)
    assert buf.pos == n + 100  # the demonstrations, then the run's own 100 steps

    # A fresh start in the same folder (killed before its first checkpoint) collects nothing.
    def no_collecting(*args, **kwargs):
        raise AssertionError("demonstrations collected again")

    monkeypatch.setattr(demos_mod, "collect_scripted", no_collecting)
    again = RunFolder(tmp_path / "again")
    again.root.mkdir()
    saved.save(again.demos)
    train(with_run(cfg, steps=60, checkpoint_every=0), again.root)
    with pytest.raises(AssertionError, match="collected again"):  # a folder without the file
        train(with_run(cfg, steps=60, checkpoint_every=0), tmp_path / "new")
    with pytest.raises(AssertionError, match="collected again"):  # another seed's file
        train(with_run(cfg, steps=60, seed=1), again.root)
    # Cut short before the first checkpoint: --resume says how to go on without losing them.
    with pytest.raises(ResumeError, match="without --resume.*demos.npz"):
        train(cfg, again.root, resume=True)


def test_config_refuses_negative_demos_and_old_configs_load_without_them():
    with pytest.raises(ConfigError, match="demo_episodes"):
        state_lsa(demo_episodes=-1)
    cfg = state_lsa(demo_episodes=3)
    d = legacy_config_json(cfg)  # the flat config.json of a run before schema 2
    assert from_dict(TrainConfig, d) == cfg
    del d["demo_episodes"]  # written before the option
    assert from_dict(TrainConfig, d) == with_run(cfg, demo_episodes=0)


def test_timeout_terminal_marks_an_episodes_last_move_done(lsa_demos):
    env = make_env(state_lsa())
    space, actions = env.observation_space, env.action_space
    env.close()
    cut = lsa_demos.head(1)  # an episode cut before its last move: it ends in a truncation
    keep = np.arange(len(cut)) < len(cut) - 1
    truncated = dataclasses.replace(
        cut,
        **{f: getattr(cut, f)[keep] for f in demos_mod._FIELDS},
    ).extend(lsa_demos.head(1))
    ends = np.append(truncated.episode[1:] != truncated.episode[:-1], True)
    assert ends.sum() == 2 and not truncated.terminated[ends][0]
    for timeout_terminal in (False, True):
        buf = ReplayBuffer(500, space, actions, n_envs=1, handle_timeout_termination=False)
        n = add_to_replay_buffer(buf, truncated, timeout_terminal=timeout_terminal)
        want = truncated.terminated | (ends if timeout_terminal else False)
        np.testing.assert_array_equal(buf.dones[:n, 0], want)
