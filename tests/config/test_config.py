"""Experiment settings as data: files, dotted overrides, validation, migration of old runs."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from kvd.config import (
    PAPER_VARIANTS,
    ConfigError,
    EnvConfig,
    RunConfig,
    SACConfig,
    TaskConfig,
    TrainConfig,
    dumps,
    from_dict,
    load,
    parse,
    save,
    to_dict,
)
from kvd.config.migrate import flat_overrides, legacy_env_config, upgrade

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "src" / "kvd" / "assets" / "models"
#: configs/models/NAME.yaml -> the shipped policy whose recipe it is.
RECIPES = {
    "nav_any": "any/nav_any.pt",
    "kvd_LSA": "kvd/nav_LSA.pt",
    "kvd_LCA": "kvd/nav_LCA.pt",
    "kvd_BCA": "kvd/nav_BCA.pt",
    "state_LSA": "nav_LSA.pt",
    "state_LCA": "nav_LCA.pt",
    "state_BCA": "nav_BCA.pt",
}


def test_the_config_package_imports_without_torch():
    code = "import sys, kvd.config; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_yaml_and_json_round_trip(tmp_path):
    cfg = parse(
        TrainConfig,
        None,
        ["--env.task.target", "BCA", "--sac.net_arch", "[64,64]", "--env.phantoms.seeds", "[0,10]"],
    )
    assert (
        cfg.target == "BCA" and cfg.sac.net_arch == (64, 64) and cfg.env.phantoms.seeds == (0, 10)
    )
    for name in ("c.yaml", "c.json"):
        assert load(save(cfg, tmp_path / name)) == cfg
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg
    assert "schema_version: 2" in dumps(cfg)


def test_overrides_are_typed_and_errors_name_the_setting():
    with pytest.raises(ConfigError, match="did you mean --sac.batch_size"):
        parse(TrainConfig, None, ["--sac.batchsize", "32"])
    with pytest.raises(ConfigError, match="TaskConfig.success_region must be None or one of"):
        parse(TrainConfig, None, ["--env.task.success_region", "disc"])
    with pytest.raises(ConfigError, match="SACConfig.gamma"):
        parse(TrainConfig, None, ["--sac.gamma", "1.5"])
    with pytest.raises(ConfigError, match="has no value"):
        parse(TrainConfig, None, ["--run.steps"])
    with pytest.raises(ConfigError, match="reserved for independent checks"):
        parse(TrainConfig, None, ["--env.phantoms.seeds", "[10000,10010]"])
    cfg = parse(TrainConfig, {"env": {"observation": {"variant": "state"}}})  # no schema: current
    assert cfg.env.observation.variant == "state"
    from kvd.envs import GuidewireNavEnv
    from kvd.envs.testing import FakePlatform

    bad = EnvConfig(observation={"variant": "state", "state_features": ["tipp"]})
    with pytest.raises(ValueError, match="unknown state features"):
        GuidewireNavEnv(bad, platform=FakePlatform())


def test_sac_keywords_pass_through_but_not_over_kvds_own():
    sac = SACConfig(kwargs={"tau": 0.01, "ent_coef": "auto_0.1"})
    assert sac.kwargs["tau"] == 0.01
    with pytest.raises(ValueError, match="set by their own fields or by kvd"):
        SACConfig(kwargs={"batch_size": 3})
    with pytest.raises(ValueError, match="set by their own fields or by kvd"):
        SACConfig(kwargs={"seed": 3})


def test_cross_field_rules_live_in_the_config_once():
    with pytest.raises(ValueError, match="slack_margin_mm needs remaining: geodesic"):
        TaskConfig(slack_margin_mm=20.0)
    with pytest.raises(ValueError, match="target_weights belongs to target: any"):
        TaskConfig(target_weights=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="does not observe the knowledge state"):
        EnvConfig(observation={"variant": "kvd", "state_features": ["tip"]})
    with pytest.raises(ValueError, match="init_phantom_seeds belongs to init_from"):
        RunConfig(init_phantom_seeds=((0, 10),))
    assert TaskConfig(target="random").target == "any"  # the old name is an alias


def test_every_config_file_loads_and_the_paper_files_say_what_their_names_say():
    files = sorted((ROOT / "configs").rglob("*.yaml"))
    assert len(files) >= 15 + len(RECIPES)
    for f in files:
        load(f)
    for variant in PAPER_VARIANTS:
        for target in ("LSA", "LCA", "BCA"):
            cfg = load(ROOT / "configs" / "paper" / f"{variant}-{target}.yaml")
            assert (cfg.env.observation.variant, cfg.target) == (variant, target)
            assert cfg.run.steps == (150_000 if target == "LSA" else 300_000)
            assert cfg.env.task.success_region == "point"  # the paper's criterion


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_each_shipped_model_has_its_recipe_as_a_config_file(name):
    torch = pytest.importorskip("torch")
    payload = torch.load(MODELS / RECIPES[name], map_location="cpu", weights_only=True)
    shipped = from_dict(TrainConfig, payload["config"])  # a schema-1 config, migrated
    recipe = load(ROOT / "configs" / "models" / f"{name}.yaml")
    if recipe.env.phantoms.pool is not None:  # "default": the user's pool, not the trainer's
        assert recipe.env.phantoms.pool == "default" and shipped.env.phantoms.pool
        env = shipped.env.replace(phantoms={"pool": "default"})
        shipped = dataclasses.replace(shipped, env=env)
    assert recipe.same_run(shipped)


def test_a_flat_config_json_of_schema_1_migrates():
    old = {
        "target": "random",
        "variant": "state",
        "total_steps": 200000,
        "seed": 1,
        "batch_size": 64,
        "net_arch": [256, 256],
        "obs_size_px": None,
        "feature_projection": 128,
        "env": {
            "phantom_seeds": [0, 600],
            "phantom_pool": "/somewhere/pool",
            "phantom_repeat": 4,
            "remaining": "geodesic",
            "state_heading": True,
            "state_slack": True,
            "success_region": "section",
            "tip_source": "oracle",
        },
    }
    new = from_dict(TrainConfig, json.loads(json.dumps(old)))
    assert new.target == "any" and new.env.observation.variant == "state"
    assert new.run.steps == 200000 and new.run.seed == 1
    assert new.env.phantoms.seeds == (0, 600) and new.env.phantoms.repeat == 4
    assert new.env.observation.state_features[-2:] == ("tip_heading", "slack")
    assert new.env.task.success_region == "section" and new.env.task.remaining == "geodesic"
    assert upgrade(upgrade(old)) == upgrade(old)  # idempotent
    with pytest.raises(ConfigError, match="not known"):
        from_dict(TrainConfig, {**old, "env": {"no_such_field": 1}})
    with pytest.raises(ConfigError, match="newer than this kvd reads"):
        from_dict(TrainConfig, {"schema_version": 99})


def test_old_flat_env_keywords_still_build_an_env_config():
    cfg = legacy_env_config(
        target="LCA", knowledge_state=True, state_heading=True, tip_noise_px=2.0
    )
    assert cfg.observation.variant == "kvd+state" and cfg.task.target == "LCA"
    assert cfg.observation.state_features[-1] == "tip_heading" and cfg.knowledge.tip_noise_px == 2.0
    assert flat_overrides({"target": "BCA", "knowledge": {"tip_source": "detector"}}) == {
        "task": {"target": "BCA"},
        "knowledge": {"tip_source": "detector"},
    }
    with pytest.raises(ValueError, match="unknown env setting 'bogus'"):
        flat_overrides({"bogus": 1})


def test_section_is_the_default_away_from_the_paper_phantom_and_point_stays_on_it():
    assert EnvConfig().task.success_region == "point"  # the paper's Table I setting
    assert EnvConfig(task={"target": "LCA"}).task.success_region == "point"
    assert EnvConfig(task={"target": "any"}).task.success_region == "section"
    assert EnvConfig(phantoms={"seeds": (0, 10)}).task.success_region == "section"
    chosen = EnvConfig(task={"target": "any", "success_region": "point"})
    assert chosen.task.success_region == "point"  # a setting given stays
    old = from_dict(TrainConfig, {"target": "any", "env": {"phantom_seeds": [0, 10]}})
    assert old.env.task.success_region == "point"  # runs before schema 2 ended at the point
    for name in ("paper/kvd-BCA", "paper/baseline-LSA"):
        assert load(ROOT / "configs" / f"{name}.yaml").env.task.success_region == "point"
