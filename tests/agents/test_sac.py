"""SAC smoke runs per ablation variant (tiny, on the fake platform) and resume."""

import csv
import dataclasses
import json

import pytest
import yaml

from kvd.agents.run_folder import RunFolder
from kvd.agents.train import InitError, ResumeError, init_weights, resolve_init, train
from kvd.config import VARIANT_NAMES, VARIANTS, ConfigError, TrainConfig, dumps, from_dict, load
from kvd.envs.testing import FakePlatform
from tests.helpers import legacy_config_json, tiny_config


def tiny(**changes):
    """:func:`tiny_config` of a 300-step run without a progress bar."""
    return tiny_config(**{"total_steps": 300, "progress": False, **changes})


@pytest.mark.parametrize("variant", VARIANT_NAMES)
def test_smoke_run_per_variant(variant, tmp_path):
    extra = {"eval_every": 150, "eval_episodes": 1} if variant == "kvd" else {}
    cfg = tiny(variant=variant, **extra)
    res = train(cfg, tmp_path, platform_factory=FakePlatform)
    folder = RunFolder(tmp_path)
    assert res.num_timesteps == 300 and res.final_model == folder.final_model
    assert folder.final_model.is_file()
    assert folder.read_config() == cfg  # the resolved config.yaml is the run asked for
    if extra:
        assert folder.evaluations.is_file()
    with open(folder.monitor_files()[0]) as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    assert len(rows) >= 300 // 20 and {"r", "l", "is_success"} <= set(rows[0])
    assert any(folder.tensorboard_dir.rglob("events.out.tfevents*"))


def test_variant_table_flags():
    v = VARIANTS["kvd"]
    assert (v.observation, v.reward, v.policy) == ("explicit", "pnr", "MlpPolicy")
    b = VARIANTS["baseline"]
    assert (b.observation, b.reward, b.policy) == ("raw", "euclidean", "CnnPolicy")
    cfg = tiny(variant="pc+eo")
    assert cfg.variant is VARIANTS["pc+eo"] and cfg.env.observation.variant == "pc+eo"
    assert cfg.variant.observation == "explicit" and cfg.variant.reward == "euclidean"
    with pytest.raises(ConfigError, match="variant"):
        tiny(variant="pc+xx")


def test_config_round_trips_through_yaml_and_the_run_folder(tmp_path):
    cfg = tiny(variant="pc+pnr", env={"phantom_seeds": (0, 10), "tip_noise_px": 2.0})
    assert cfg.env.phantoms.seeds == (0, 10) and cfg.env.knowledge.tip_noise_px == 2.0
    folder = RunFolder(tmp_path)
    folder.write_config(cfg)
    assert folder.config_file.read_text() == dumps(cfg)
    assert folder.read_config() == cfg == load(folder.config_file)
    # The flat config.json of a run before schema 2 reads as the same config.
    folder.config_file.unlink()
    flat = legacy_config_json(cfg)
    flat["env"]["tip_noise_px"] = 2.0
    folder.legacy_config_file.write_text(json.dumps(flat))
    assert folder.read_config() == cfg


def test_resume_continues_step_count_and_replay(tmp_path):
    import numpy as np
    from stable_baselines3 import SAC

    every = {"checkpoint_every": 100, "eval_every": 50, "eval_episodes": 1}
    folder = RunFolder(tmp_path)
    cfg = tiny(variant="kvd", total_steps=250, **every)
    train(cfg, tmp_path, platform_factory=FakePlatform)  # "killed" after its 200-step checkpoint
    npz = folder.evaluations
    assert np.load(npz)["timesteps"].tolist() == [50, 100, 150, 200, 250]
    steps, model_zip, buf = folder.latest_checkpoint()
    assert (steps, model_zip, buf) == (
        200,
        folder.checkpoint_model(200),
        folder.checkpoint_buffer(200),
    )
    # Every model zip stays; only the newest replay buffer (they are ~1 GB on real runs).
    ckpts = folder.checkpoint_dir
    assert {p.name for p in ckpts.glob("sac_*_steps.zip")} == {
        "sac_100_steps.zip",
        "sac_200_steps.zip",
    }
    assert [p.name for p in ckpts.glob("*.pkl")] == ["sac_replay_buffer_200_steps.pkl"]
    m = SAC.load(model_zip)
    m.load_replay_buffer(buf)
    assert m.num_timesteps == 200 and m.replay_buffer.size() == 200
    res = train(tiny(variant="kvd", **every), tmp_path, resume=True, platform_factory=FakePlatform)
    assert res.resumed_from == 200 and res.num_timesteps == 300
    # The evaluations before the checkpoint are kept; the one after it (250) is redone.
    d = np.load(npz)
    assert d["timesteps"].tolist() == [50, 100, 150, 200, 250, 300]
    assert d["results"].shape == d["successes"].shape == (6, 1)
    assert folder.latest_checkpoint()[0] == 300
    with pytest.raises(ResumeError, match="another config.*env.observation.variant: 'kvd' -> 'pc'"):
        train(tiny(variant="pc", **every), tmp_path, resume=True, platform_factory=FakePlatform)
    # Extending to fewer steps than the checkpoint would write a total below the model's.
    with pytest.raises(ResumeError, match="below the newest checkpoint"):
        train(
            tiny(variant="kvd", **{**every, "total_steps": 250}),
            tmp_path,
            resume=True,
            platform_factory=FakePlatform,
        )
    # The saved config is the extended run's (a refused resume writes nothing).
    assert folder.read_config() == tiny(variant="kvd", **every)


def test_feature_normalization_learns_the_statistics_and_holds_them_in_test_mode(tmp_path):
    import numpy as np
    import torch
    from stable_baselines3 import SAC

    from kvd.agents.envs import make_env
    from kvd.agents.policies import NormalizedFeatures

    cfg = tiny(variant="kvd+state", normalize_features=True, feature_projection=0)
    res = train(cfg, tmp_path, platform_factory=FakePlatform)
    m = SAC.load(res.final_model)
    ext = m.policy.actor.features_extractor
    assert isinstance(ext, NormalizedFeatures)
    # The running mean moved from 0 towards the mean of the observations.
    env = make_env(cfg, platform_factory=FakePlatform)
    env.action_space.seed(0)
    obs = [env.reset(seed=0)[0]]
    for _ in range(100):
        o, _, te, tr, _ = env.step(env.action_space.sample())
        obs.append(o if not (te or tr) else env.reset()[0])
    obs = np.asarray(obs, dtype=np.float32)
    mean = torch.as_tensor(obs.mean(0))
    start_gap = mean.norm()
    assert (ext.norm.running_mean - mean).norm() < 0.5 * start_gap
    # Test mode: an action does not depend on what else is in the batch.
    m.policy.set_training_mode(False)
    x = torch.as_tensor(obs[:4])
    with torch.no_grad():
        alone = m.policy.actor(x[:1], deterministic=True)
        batch = m.policy.actor(x, deterministic=True)[:1]
    np.testing.assert_allclose(alone.numpy(), batch.numpy(), atol=1e-6)
    # Old runs (no such fields in their flat config.json) neither normalized nor projected.
    old = from_dict(TrainConfig, {"net_arch": [8], "env": {}})
    assert old.sac.normalize_features is False and old.sac.feature_projection == 0


def test_best_checkpoint_prefers_success_then_reward(tmp_path):
    import numpy as np

    folder = RunFolder(tmp_path)
    assert folder.best_checkpoint() is None
    folder.eval_dir.mkdir()
    folder.checkpoint_dir.mkdir()
    np.savez(
        folder.evaluations,
        timesteps=np.array([100, 200, 300, 400]),
        results=np.array([[-5.0, -5.0], [-50.0, -40.0], [-10.0, -20.0], [-1.0, -1.0]]),
        successes=np.array([[1, 0], [1, 1], [1, 1], [0, 0]], dtype=bool),
        ep_lengths=np.ones((4, 2)),
    )
    for n in (100, 200, 300):  # no checkpoint at 400: not a candidate
        folder.checkpoint_model(n).write_bytes(b"")
    steps, path, sr, reward = folder.best_checkpoint()
    assert (steps, sr, reward) == (300, 1.0, -15.0)  # 200 and 300 both 100%: 300 has more reward
    assert path == folder.checkpoint_model(300)
    assert [row[0] for row in folder.evaluated_checkpoints()] == [100, 200, 300]


def test_projected_features_fit_pca_of_the_data():
    import numpy as np
    import torch
    from gymnasium import spaces

    from kvd.agents.policies import ProjectedFeatures

    rng = np.random.default_rng(0)
    # Data in a 2-d subspace of R^6 around an offset: two components keep all of it.
    basis = np.linalg.qr(rng.normal(size=(6, 2)))[0].T
    x = 10.0 + rng.normal(size=(500, 2)) * [3.0, 1.0] @ basis
    ext = ProjectedFeatures(spaces.Box(-np.inf, np.inf, (6,), np.float32), k=2)
    assert not ext.fitted
    ext.fit(x)
    assert ext.fitted
    y = ext(torch.as_tensor(x, dtype=torch.float32)).numpy()
    assert y.shape == (500, 2)
    np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(y.var(0, ddof=1).mean(), 1.0, rtol=1e-3)
    assert y.var(0)[0] / y.var(0)[1] == pytest.approx(9.0, rel=0.2)  # not whitened
    # The projection loses nothing of data in the fitted subspace: it inverts linearly.
    back = y * float(ext.proj_scale) @ ext.proj_components.numpy() + ext.proj_mean.numpy()
    np.testing.assert_allclose(back, x, atol=1e-3)
    assert ProjectedFeatures(spaces.Box(-1, 1, (6,), np.float32), k=7).features_dim == 6
    with pytest.raises(ValueError, match="k must be"):
        ProjectedFeatures(spaces.Box(-1, 1, (6,), np.float32), k=0)


def test_feature_projection_is_fitted_when_learning_starts_and_survives_resume(tmp_path):
    from stable_baselines3 import SAC

    from kvd.agents.policies import ProjectedFeatures

    cfg = tiny(variant="kvd", feature_projection=4, checkpoint_every=150)
    res = train(cfg, tmp_path, platform_factory=FakePlatform)
    m = SAC.load(res.final_model)
    exts = [x for x in m.policy.modules() if isinstance(x, ProjectedFeatures)]
    assert len(exts) == 3 and all(e.fitted for e in exts)  # actor, critic, target critic
    assert m.policy.actor.features_dim == 4
    for e in exts[1:]:
        assert e.proj_components.equal(exts[0].proj_components)
    # It was fitted on the random-action steps only: later steps did not refit it.
    fitted = exts[0].proj_mean.clone()
    more = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, steps=450))
    res2 = train(more, tmp_path, resume=True, platform_factory=FakePlatform)
    assert res2.resumed_from == 300 and res2.num_timesteps >= 450
    m2 = SAC.load(res2.final_model)
    assert m2.policy.actor.features_extractor.proj_mean.equal(fitted)
    with pytest.raises(ConfigError, match="normalize_features or feature_projection"):
        tiny(variant="kvd", feature_projection=4, normalize_features=True)


def test_restore_evaluations_keeps_history_best_and_counter(tmp_path):
    import numpy as np
    from stable_baselines3.common.callbacks import EvalCallback

    from kvd.agents.train import restore_evaluations

    npz = tmp_path / "evaluations.npz"
    results = np.array([[-5.0, -7.0], [-1.0, -1.0], [-3.0, -3.0]])
    np.savez(
        npz,
        timesteps=[100, 200, 300],
        results=results,
        ep_lengths=np.full((3, 2), 10),
        successes=np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0]]),
    )
    ev = EvalCallback(gym_env(), eval_freq=100)
    assert restore_evaluations(ev, npz, upto_step=200) == 2
    assert ev.evaluations_timesteps == [100, 200] and ev.evaluations_successes[1] == [1.0, 1.0]
    assert ev.best_mean_reward == -1.0 and ev.last_mean_reward == -1.0 and ev.n_calls == 200
    # The 300 entry is dropped, but had it been the best, best_model.zip would hold it.
    results[2] = [0.0, 0.0]
    np.savez(
        npz,
        timesteps=[100, 200, 300],
        results=results,
        ep_lengths=np.full((3, 2), 10),
        successes=np.ones((3, 2)),
    )
    ev = EvalCallback(gym_env(), eval_freq=100)
    restore_evaluations(ev, npz, upto_step=200, n_envs=2)
    assert ev.best_mean_reward == 0.0 and ev.n_calls == 100
    # Arrays that do not line up: moved aside, with a warning, not a crash.
    np.savez(
        npz,
        timesteps=[100, 200],
        results=results[:2],
        ep_lengths=np.full((2, 2), 10),
        successes=np.ones((1, 2)),
    )
    ev = EvalCallback(gym_env(), eval_freq=100)
    with pytest.warns(UserWarning, match="do not line up"):
        assert restore_evaluations(ev, npz, upto_step=200) == 0
    assert not npz.exists() and (tmp_path / "evaluations_before_resume.npz").is_file()
    assert ev.evaluations_timesteps == []


def gym_env():
    import gymnasium as gym

    return gym.make("Pendulum-v1")


def _with_phantom_seeds(folder: RunFolder, seeds: tuple[int, int]) -> None:
    """Rewrite a run's config as if it had trained on ``Phantom.random`` seeds ``seeds`` (the
    fake platform has one phantom)."""
    cfg = folder.read_config()
    phantoms = dataclasses.replace(cfg.env.phantoms, seeds=seeds)
    folder.write_config(dataclasses.replace(cfg, env=cfg.env.replace(phantoms=phantoms)))


def test_init_from_starts_a_new_run_from_another_runs_weights(tmp_path, capsys):
    import functools
    from types import SimpleNamespace

    import torch
    from stable_baselines3 import SAC

    from kvd.evaluation.generalization import check_unseen

    parent = tmp_path / "parent"
    base = {"variant": "state", "checkpoint_every": 100, "total_steps": 200}
    train(tiny(**base), parent, platform_factory=FakePlatform)
    _with_phantom_seeds(RunFolder(parent), (0, 3))
    start = RunFolder(parent).checkpoint_model(200)

    # learning_starts past the run's end: no gradient step, so the weights stay the loaded ones.
    child_changes = {**base, "total_steps": 60, "learning_starts": 100, "checkpoint_every": 0}
    child_cfg = tiny(**child_changes, init_from=str(start))
    assert child_cfg.run.init_phantom_seeds is None  # filled from the parent when it starts
    resolved = resolve_init(child_cfg)
    assert resolved.run.init_phantom_seeds == ((0, 3),)
    assert resolved.run.init_from == str(start.resolve())
    assert from_dict(TrainConfig, yaml.safe_load(dumps(resolved))) == resolved
    res = train(child_cfg, tmp_path / "child", platform_factory=FakePlatform)
    assert res.num_timesteps == 60  # a new run: its own step count
    assert RunFolder(tmp_path / "child").read_config() == resolved  # the lineage is saved
    said = dataclasses.replace(
        child_cfg, run=dataclasses.replace(child_cfg.run, steps=10, progress=True)
    )
    capsys.readouterr()
    train(said, tmp_path / "said", platform_factory=FakePlatform)
    assert f"starting weights: {start.resolve()} (trained on random:0-3)" in capsys.readouterr().out
    fresh = train(tiny(**child_changes), tmp_path / "fresh", platform_factory=FakePlatform)
    p, c, f = (SAC.load(x) for x in (start, res.final_model, fresh.final_model))
    for name, value in p.policy.state_dict().items():
        assert torch.equal(value, c.policy.state_dict()[name]), name
    assert not all(
        torch.equal(v, f.policy.state_dict()[k]) for k, v in p.policy.state_dict().items()
    )
    assert p.log_ent_coef.item() != 0.0  # trained, so its entropy coefficient is not 1
    assert c.log_ent_coef.item() == pytest.approx(p.log_ent_coef.item())
    for opt in ("actor.optimizer", "critic.optimizer", "ent_coef_optimizer"):
        sa = functools.reduce(getattr, opt.split("."), p).state_dict()["state"]
        sb = functools.reduce(getattr, opt.split("."), c).state_dict()["state"]
        assert sa.keys() == sb.keys() and all(
            torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa
        ), opt

    # The evaluation refuses the phantoms the starting weights were trained on.
    loaded = RunFolder(tmp_path / "child").read_config()
    with pytest.raises(ValueError, match="started from"):
        check_unseen({"child": SimpleNamespace(config=loaded)}, [2, 50])
    check_unseen({"child": SimpleNamespace(config=loaded)}, [3, 50])

    # Another variant's weights do not fit: the configs say so before anything is written,
    # and the spaces would (a model of another observation).
    with pytest.raises(InitError, match="variant 'state'"):
        resolve_init(tiny(variant="kvd", total_steps=20, init_from=str(start)))
    with pytest.raises(InitError, match="variant 'state'"):
        train(
            tiny(variant="kvd", total_steps=20, init_from=str(start)),
            tmp_path / "refused",
            platform_factory=FakePlatform,
        )
    assert not RunFolder(tmp_path / "refused").has_config()
    other = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, device="cpu")
    with pytest.raises(InitError, match="observation_space"):
        init_weights(other, start)
    with pytest.raises(InitError, match="not an SB3 .zip"):
        resolve_init(tiny(init_from=str(tmp_path / "nope.zip")))
    with pytest.raises(InitError, match="would overwrite"):
        train(tiny(**base, init_from=str(start)), parent, platform_factory=FakePlatform)
    lone = tmp_path / "lone" / "model.zip"
    lone.parent.mkdir()
    lone.write_bytes(start.read_bytes())
    with pytest.raises(InitError, match="no config.yaml"):
        resolve_init(tiny(init_from=str(lone)))


def test_init_from_refuses_weights_of_another_observation_and_carries_the_lineage(tmp_path):
    # pc and kvd both observe 16 encoder features here: only the parent's config tells them apart.
    def fake_run(name, legacy=False, **kw):
        folder = RunFolder(tmp_path / name)
        folder.checkpoint_dir.mkdir(parents=True)
        folder.checkpoint_model(5).write_bytes(b"PK")
        cfg = resolve_init(tiny(**kw))
        if legacy:  # a run from before schema 2: its flat config.json
            assert cfg.run.init_from is None
            folder.legacy_config_file.write_text(json.dumps(legacy_config_json(cfg)))
        else:
            folder.write_config(cfg)
        return str(folder.checkpoint_model(5))

    pc = fake_run("pc", variant="pc")
    with pytest.raises(InitError, match="variant 'pc' \\(this run: 'kvd'\\)"):
        resolve_init(tiny(variant="kvd", init_from=pc))
    heading = fake_run("heading", variant="state", env={"state_heading": True})
    with pytest.raises(InitError, match="state_features .*'tip_heading'"):
        resolve_init(tiny(variant="state", init_from=heading))
    # A grandchild: the parent's own phantoms and those its weights started from (the
    # grandparent an old run with a flat config.json).
    grandparent = fake_run(
        "grandparent", legacy=True, variant="state", env={"phantom_seeds": (100, 200)}
    )
    parent = fake_run(
        "parent", variant="state", env={"phantom_seeds": (0, 40)}, init_from=grandparent
    )
    child = resolve_init(tiny(variant="state", init_from=parent))
    assert child.run.init_phantom_seeds == ((0, 40), (100, 200))
    with pytest.raises(ConfigError, match="init_phantom_seeds"):
        tiny(variant="state", init_from=parent, init_phantom_seeds=((5, 5),))


@pytest.mark.parametrize("timeout_terminal", [False, True])
def test_timeout_terminal_ends_the_episode_at_the_step_limit_in_sacs_targets(
    timeout_terminal, tmp_path
):
    from stable_baselines3.common.save_util import load_from_pkl

    cfg = tiny(
        variant="state",
        timeout_terminal=timeout_terminal,
        total_steps=100,
        checkpoint_every=100,
        env={"max_episode_steps": 4},
    )
    train(cfg, tmp_path, platform_factory=FakePlatform)
    folder = RunFolder(tmp_path)
    assert folder.read_config().sac.timeout_terminal is timeout_terminal
    buf = load_from_pkl(folder.checkpoint_buffer(100))
    ends = buf.dones[: buf.pos, 0] > 0  # every episode end, truncations included
    truncated = buf.timeouts[: buf.pos, 0] > 0
    counted = ends & ~truncated  # the ends SAC does not bootstrap past
    assert ends.sum() >= 100 // 4 // 2  # 4-step episodes: many end at the limit
    if timeout_terminal:
        assert not truncated.any() and counted.sum() == ends.sum()
    else:
        assert truncated.any() and counted.sum() < ends.sum()
