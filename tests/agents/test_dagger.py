"""DAgger: the planner's labels, the student's regression, the run folder, resume."""

import dataclasses
import json

import numpy as np
import pytest

from kvd.agents.run_folder import RunFolder
from kvd.config import TrainConfig, from_dict

pytest.importorskip("stable_baselines3")


def _config(**run):
    return from_dict(
        TrainConfig,
        {
            "schema_version": 2,
            "algorithm": "dagger",
            "env": {
                "task": {"target": "LSA", "max_episode_steps": 4, "success_region": "section"},
                "observation": {"variant": "state"},
            },
            "sac": {"net_arch": [16, 16], "buffer_size": 100, "learning_starts": 0},
            "run": {"progress": False, "eval_every": 1, "eval_episodes": 1, **run},
            "dagger": {"rounds": 2, "episodes": 1, "epochs": 3, "batch_size": 4, "workers": 1},
        },
    )


def test_labels_are_the_planners_actions_and_the_student_regresses_on_them(tmp_path):
    from kvd.agents.dagger import label_episodes
    from kvd.agents.train import train

    cfg = _config()
    data = label_episodes(cfg, [7], beta=1.0, student_zip=None)
    n = len(data["obs"])
    assert 1 <= n <= 4 and data["actions"].shape == (n, 2) and data["executed"].all()
    assert np.abs(data["actions"]).max() <= 1.0
    res = train(cfg, tmp_path)
    folder = RunFolder(tmp_path)
    progress = json.loads((tmp_path / "dagger" / "progress.json").read_text())["rounds"]
    assert [r["round"] for r in progress] == [0, 1] and progress[0]["beta"] == 1.0
    assert res.num_timesteps == progress[-1]["labels"] == progress[-1]["timesteps"]
    # Each round's student is a checkpoint with its evaluation: select-checkpoint can choose.
    rows = folder.evaluated_checkpoints()
    assert [r[0] for r in rows] == [p["timesteps"] for p in progress]
    assert folder.read_config().algorithm == "dagger" and res.final_model.is_file()
    episodes = json.loads((tmp_path / "dagger" / "round_0.json").read_text())
    assert len(episodes) == 1 and episodes[0]["target"] == "LSA"
    from kvd.cli.main import main

    assert main(["export-policy", str(tmp_path), "--out", str(tmp_path / "student.pt")]) == 0
    card = (tmp_path / "student.md").read_text()
    assert "DAgger from the privileged lookahead planner" in card
    assert f"on {res.num_timesteps} labelled states" in card and "SAC from its own" not in card


def test_one_round_on_a_three_phantom_pool_raises_agreement_on_held_out_states(tmp_path):
    import dataclasses

    import torch

    from kvd.agents.dagger import collect_round, fit_actor, label_episodes
    from kvd.agents.envs import make_env
    from kvd.agents.run_folder import RunFolder
    from kvd.agents.train import make_model

    base = _config()
    cfg = dataclasses.replace(
        base,
        env=base.env.replace(phantoms={"seeds": (0, 3)}, task={"max_episode_steps": 5}),
        dagger=dataclasses.replace(base.dagger, episodes=3, epochs=150, batch_size=16),
    )
    train = collect_round(cfg, 0, None, progress=False)
    held = label_episodes(cfg, [123_456], beta=1.0, student_zip=None)  # states of another seed
    env = make_env(cfg)
    model = make_model(cfg, env, RunFolder(tmp_path), "cpu")

    def err():
        with torch.no_grad():
            x = torch.as_tensor(held["obs"])
            pred = model.policy.actor(x, deterministic=True).numpy()
        return float(np.mean((pred - held["actions"]) ** 2))

    before = err()
    fit_actor(model, train["obs"], train["actions"], cfg)
    assert err() < before


def test_a_killed_run_resumes_after_its_last_round(tmp_path):
    import dataclasses

    from kvd.agents.train import ResumeError, train

    one = _config()
    one = dataclasses.replace(one, dagger=dataclasses.replace(one.dagger, rounds=1))
    train(one, tmp_path)
    res = train(_config(), tmp_path, resume=True)  # two rounds: continues with the second
    progress = json.loads((tmp_path / "dagger" / "progress.json").read_text())["rounds"]
    assert [r["round"] for r in progress] == [0, 1] and res.resumed_from == progress[0]["timesteps"]
    other = dataclasses.replace(_config(), env=_config().env.replace(task={"target": "BCA"}))
    with pytest.raises(ResumeError, match="another config"):
        train(other, tmp_path, resume=True)


def test_ray_tasks_collect_the_same_labels_as_this_process(tmp_path):
    import dataclasses

    ray = pytest.importorskip("ray")
    from kvd.agents.dagger import collect_round
    from kvd.agents.envs import make_env
    from kvd.agents.train import make_model

    base = _config()
    one = dataclasses.replace(base, dagger=dataclasses.replace(base.dagger, episodes=3))
    student = tmp_path / "student.zip"  # untrained: round 1 mixes its actions and the planner's
    make_model(one, make_env(one), RunFolder(tmp_path), "cpu").save(student)
    on_ray = dataclasses.replace(one, dagger=dataclasses.replace(one.dagger, backend="ray"))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        theirs = collect_round(on_ray, 1, str(student), progress=False)
    finally:
        ray.shutdown()
    ours = collect_round(one, 1, str(student), progress=False)
    for key in ("obs", "actions", "executed", "episode"):
        np.testing.assert_array_equal(theirs[key], ours[key])
    assert theirs["episodes"] == ours["episodes"] and len(ours["episodes"]) == 3
    assert not ours["executed"].all()  # beta 0.5: the student drove some steps
    # a run may resume on another backend: where the labels are collected is not the run
    assert on_ray.same_run(one)


def test_runs_of_different_seeds_share_no_episode():
    from kvd.agents.dagger import round_seeds

    def seeds(run_seed):
        cfg = _config(seed=run_seed)
        cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, episodes=60))
        return {s for k in range(4) for s in round_seeds(cfg, k)}

    assert len(seeds(0)) == 240  # no two episodes of a run share a seed either
    assert not seeds(0) & seeds(1)
