"""A short run of the `state` variant on a 3-phantom pool with --target any learns something:
after 1000 steps its deterministic policy gets further along the BDA-star path than random
actions do (same phantoms, targets and episode seeds)."""

from __future__ import annotations

import numpy as np

from kvd.agents.envs import make_env
from kvd.agents.loading import load_policy
from kvd.agents.run_folder import RunFolder
from kvd.agents.train import train
from kvd.config import TrainConfig, from_dict
from kvd.evaluation.rollout import run_episode


def _remaining_and_return(env, policy, seeds):
    remaining, returns = [], []
    for seed in seeds:
        traj = run_episode(env, policy, seed=seed)
        remaining.append(traj.steps[-1]["path_remaining_px"] / traj.reset_info["path_length_px"])
        returns.append(traj.total_reward)
    return float(np.mean(remaining)), float(np.mean(returns))


def test_any_target_state_policy_beats_random_actions(phantom_pool, tmp_path):
    cfg = from_dict(
        TrainConfig,
        {
            "env": {
                "phantoms": {"seeds": [0, 3], "pool": str(phantom_pool.folder)},
                "task": {"target": "any", "max_episode_steps": 25},
                "observation": {"variant": "state"},
            },
            "sac": {
                "learning_starts": 300,
                "train_freq": 2,
                "batch_size": 64,
                "net_arch": [64, 64],
                "learning_rate": 1e-3,
                "buffer_size": 5000,
            },
            "run": {
                "steps": 1000,
                "checkpoint_every": 0,
                "eval_every": 0,
                "progress": False,
                "seed": 0,
            },
        },
    )
    train(cfg, tmp_path / "run")
    assert RunFolder(tmp_path / "run").read_config() == cfg
    policy = load_policy(tmp_path / "run")
    env = make_env(cfg)
    seeds = range(100, 106)
    targets = {run_episode(env, policy, seed=s, max_steps=1).reset_info["target"] for s in seeds}
    assert targets == {"LSA", "LCA", "BCA"}  # the test episodes cover all three targets
    rng = np.random.default_rng(0)
    trained = _remaining_and_return(env, policy, seeds)
    random = _remaining_and_return(env, lambda obs: rng.uniform(-1, 1, 2), seeds)
    env.close()
    # Measured here: remaining path 0.26 vs 0.76 of its length, return -229 vs -350.
    assert trained[0] < random[0] - 0.2
    assert trained[1] > random[1]
