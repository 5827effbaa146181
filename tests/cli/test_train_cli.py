"""``kvd train``: a config file with dotted overrides and shortcuts; ``--resume`` starts from the
saved run config, not the defaults; ``kvd export-policy`` writes the policy, its config and a
model card naming the recipe."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from kvd.agents.run_folder import RunFolder
from kvd.agents.train import InitError, resolve_init
from kvd.cli.main import main
from kvd.config import RandomizationConfig, TrainConfig, dumps, from_dict, load, to_dict
from tests.helpers import legacy_config_json, make_legacy_run, tiny_config

PAPER_KVD_LSA = Path(__file__).resolve().parents[2] / "configs" / "paper" / "kvd-LSA.yaml"


def printed(capsys, *argv: str) -> TrainConfig:
    """The config ``kvd train ARGV --print-config`` prints (YAML), read back."""
    capsys.readouterr()
    assert main(["train", *argv, "--print-config"]) == 0, capsys.readouterr().err
    return from_dict(TrainConfig, yaml.safe_load(capsys.readouterr().out))


def refused(capsys, *argv: str) -> str:
    """``kvd train ARGV`` fails with exit 2 and one line on stderr; that line."""
    capsys.readouterr()
    assert main(["train", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kvd train: ") and err.count("\n") == 1, err
    return err


def changed(config: TrainConfig, changes: dict[str, Any]) -> TrainConfig:
    """``config`` with settings by dotted path (``{"sac.batch_size": 32}``)."""
    data = to_dict(config)
    for path, value in changes.items():
        *parents, name = path.split(".")
        node = data
        for part in parents:
            node = node[part]
        node[name] = value
    return from_dict(TrainConfig, data)


def new_config(data: dict[str, Any]) -> TrainConfig:
    return from_dict(TrainConfig, data)


@pytest.fixture
def run(tmp_path):
    saved = new_config(
        {
            "env": {
                "task": {"target": "BCA"},
                "observation": {"variant": "pc+eo"},
                "knowledge": {"tip_source": "oracle", "tip_noise_px": 2.0},
                "camera": {"binned_noise": True},
            },
            "sac": {"batch_size": 128},
            "run": {"steps": 80_000, "eval_every": 5000, "eval_episodes": 20},
        }
    )
    RunFolder(tmp_path).write_config(saved)
    return tmp_path, saved


# ----------------------------------------------------------------------------- resume


def test_resume_without_options_is_the_saved_run(run, capsys):
    out, saved = run
    assert printed(capsys, "--out", str(out), "--resume") == saved


def test_resume_with_steps_extends_and_keeps_the_rest(run, capsys):
    out, saved = run
    cfg = printed(capsys, "--out", str(out), "--resume", "--steps", "150000", "--no-progress")
    assert cfg == changed(saved, {"run.steps": 150_000, "run.progress": False})


def test_resume_keeps_a_changed_setting_so_train_can_refuse_it(run, capsys):
    out, saved = run
    cfg = printed(capsys, "--out", str(out), "--resume", "--sac.batch_size", "32")
    assert cfg == changed(saved, {"sac.batch_size": 32})
    cfg = printed(capsys, "--out", str(out), "--resume", "--env.knowledge.tip_noise_px", "1.0")
    assert cfg == changed(saved, {"env.knowledge.tip_noise_px": 1.0})


def test_resume_keeps_a_setting_given_at_its_default_value(run, capsys):
    # Settings count even when they equal the default (LSA, 64, 0): train() then refuses them
    # instead of silently resuming the saved BCA / 128 / 2 px run.
    out, saved = run
    assert printed(capsys, "--out", str(out), "--resume", "--target", "LSA").target == "LSA"
    cfg = printed(capsys, "--out", str(out), "--resume", "--sac.batch_size", "64")
    assert cfg.sac.batch_size == 64
    cfg = printed(capsys, "--out", str(out), "--resume", "--env.knowledge.tip_noise_px", "0")
    assert cfg.env.knowledge.tip_noise_px == 0.0


def test_resume_with_env_and_feature_settings(tmp_path, capsys):
    saved = new_config(
        {
            "env": {"observation": {"variant": "kvd"}, "phantoms": {"seeds": [0, 10]}},
            "sac": {"normalize_features": True, "feature_projection": 0},
        }
    )
    RunFolder(tmp_path).write_config(saved)
    resume = ("--out", str(tmp_path), "--resume")
    same = ("--env.phantoms.seeds", "[0,10]", "--sac.normalize_features", "true")
    assert printed(capsys, *resume, *same) == saved
    cfg = printed(capsys, *resume, "--env.camera.binned_noise", "true")
    assert cfg == changed(saved, {"env.camera.binned_noise": True})
    err = refused(capsys, *resume, "--sac.feature_projection", "64")
    assert "choose normalize_features or feature_projection" in err


def test_a_config_from_an_older_version_resumes_as_saved(tmp_path, capsys):
    d = legacy_config_json(tiny_config(variant="pc", total_steps=20_000))
    del d["normalize_features"], d["feature_projection"]  # written before these options
    RunFolder(tmp_path).legacy_config_file.write_text(json.dumps(d))
    cfg = printed(capsys, "--out", str(tmp_path), "--resume")
    assert cfg == from_dict(TrainConfig, d)
    assert cfg.env.observation.variant == "pc" and cfg.run.steps == 20_000
    assert cfg.sac.feature_projection == 0 and cfg.sac.normalize_features is False


def test_an_old_run_folder_loads_exports_and_resumes(tmp_path, capsys):
    from kvd.agents.loading import load_policy
    from kvd.agents.train import train
    from kvd.envs.testing import FakePlatform

    cfg = tiny_config(
        variant="state",
        total_steps=60,
        checkpoint_every=60,
        learning_starts=20,
        batch_size=8,
        net_arch=(8, 8),
        buffer_size=200,
        progress=False,
    )
    train(cfg, tmp_path / "new", platform_factory=FakePlatform)
    old = make_legacy_run(tmp_path / "new", tmp_path / "old")
    folder = RunFolder(old)
    assert not folder.config_file.exists() and folder.legacy_config_file.is_file()
    assert load_policy(old).config == cfg  # the flat config.json reads as the run's config

    # Export: the policy, its config (the recipe, in the current schema) and the model card.
    capsys.readouterr()
    pt = tmp_path / "export" / "nav.pt"
    pt.parent.mkdir()
    assert main(["export-policy", str(old), "--out", str(pt)]) == 0, capsys.readouterr().err
    assert load(pt.with_suffix(".yaml")) == cfg == load_policy(pt).config
    assert "`kvd train --config nav.yaml`" in pt.with_suffix(".md").read_text()
    recipe = "configs/models/nav_state.yaml"
    card = tmp_path / "export" / "card.md"
    argv = ["export-policy", str(old), "--out", str(pt), "--card", str(card)]
    assert main([*argv, "--config-file", recipe]) == 0
    assert f"`kvd train --config {recipe}`" in card.read_text()

    # Resume with another setting: refused, naming the difference; nothing is trained.
    err = refused(capsys, "--out", str(old), "--resume", "--sac.batch_size", "16")
    assert "started with another config" in err and "sac.batch_size: 8 -> 16" in err
    assert not folder.config_file.exists()  # refused before anything was written
    # Resume with more steps: it continues from the old run's checkpoint (on the sim).
    assert main(["train", "--out", str(old), "--resume", "--steps", "100"]) == 0
    assert "trained 100 steps (resumed from step 60)" in capsys.readouterr().out
    assert folder.read_config() == changed(cfg, {"run.steps": 100})  # now as config.yaml
    assert folder.config_file.is_file() and folder.latest_checkpoint()[0] == 60


def test_resume_of_a_folder_without_config_gives_the_cli_config(tmp_path, capsys):
    cfg = printed(capsys, "--out", str(tmp_path), "--resume", "--target", "LCA")
    assert cfg.target == "LCA" and cfg.run.steps == 150_000


# ----------------------------------------------------------------------------- new runs


def test_new_run_takes_the_documented_defaults(tmp_path, capsys):
    cfg = printed(capsys, "--out", str(tmp_path / "new"))
    assert cfg == TrainConfig()
    assert (cfg.target, cfg.env.observation.variant) == ("LSA", "kvd")
    assert (cfg.run.steps, cfg.run.eval_every, cfg.run.eval_episodes) == (150_000, 10_000, 5)
    assert (cfg.env.knowledge.tip_source, cfg.env.knowledge.tip_noise_px) == ("oracle", 0.0)
    norm = printed(
        capsys, "--sac.normalize_features", "true", "--sac.feature_projection", "0"
    )  # --out is not needed to print
    assert norm.sac.normalize_features and norm.sac.feature_projection == 0


def test_shortcuts_equal_the_dotted_settings(capsys):
    short = printed(
        capsys,
        *("--target", "LCA", "--variant", "state", "--steps", "500", "--seed", "3"),
        *("--device", "cpu", "--no-progress", "--init-from", "parent.zip"),
    )
    dotted = printed(
        capsys,
        *("--env.task.target", "LCA", "--env.observation.variant", "state"),
        *("--run.steps", "500", "--run.seed", "3", "--run.device", "cpu"),
        *("--run.progress", "false", "--run.init_from", "parent.zip"),
    )
    assert short == dotted
    assert (short.target, short.env.observation.variant, short.run.steps) == ("LCA", "state", 500)
    assert (short.run.seed, short.run.progress, short.run.init_from) == (3, False, "parent.zip")
    # On a config file: the shortcuts as the dotted form, both on top of the file.
    paper = ("--config", str(PAPER_KVD_LSA))
    a = printed(capsys, *paper, "--target", "LSA", "--variant", "kvd", "--steps", "300")
    assert a == printed(capsys, *paper, "--run.steps", "300")
    assert a == changed(load(PAPER_KVD_LSA), {"run.steps": 300})
    assert printed(capsys, *paper, "--target", "BCA").target == "BCA"
    assert printed(capsys, "--target", "random").target == "any"


def test_print_config_prints_yaml_that_loads_back_equal(tmp_path, capsys):
    argv = ("--config", str(PAPER_KVD_LSA), "--sac.net_arch", "[64,64]", "--seed", "2")
    capsys.readouterr()
    assert main(["train", *argv, "--print-config"]) == 0
    text = capsys.readouterr().out
    f = tmp_path / "printed.yaml"
    f.write_text(text)
    cfg = load(f)
    assert text == dumps(cfg)
    assert cfg == changed(load(PAPER_KVD_LSA), {"sac.net_arch": [64, 64], "run.seed": 2})
    assert main(["train", "--config", str(f), "--print-config"]) == 0
    assert capsys.readouterr().out == text  # the printed file gives the same run


def test_a_paper_config_file_trains_and_the_run_folder_keeps_the_resolved_config(tmp_path, capsys):
    argv = [
        *("--config", str(PAPER_KVD_LSA), "--run.steps", "300", "--sac.batch_size", "8"),
        # tiny: the test encoder on 40 px frames, small networks and replay, short episodes
        *("--env.observation.encoder", "test-cnn", "--env.observation.width_px", "40"),
        *("--env.observation.height_px", "40", "--env.task.max_episode_steps", "20"),
        *("--sac.learning_starts", "50", "--sac.buffer_size", "1000", "--sac.net_arch", "[32,32]"),
        *("--run.checkpoint_every", "0", "--run.eval_every", "0", "--no-progress"),
    ]
    asked = printed(capsys, *argv)
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), *argv]) == 0, capsys.readouterr().err
    assert "trained 300 steps" in capsys.readouterr().out
    folder = RunFolder(out)
    assert folder.read_config() == asked and folder.final_model.is_file()
    assert (asked.target, asked.env.observation.variant) == ("LSA", "kvd")
    assert (asked.run.steps, asked.sac.batch_size) == (300, 8)


# Every per-setting option of the old `kvd train` and (the first) setting it became.
OLD_FLAGS = [
    (["--batch-size", "32"], "sac.batch_size"),
    (["--buffer-size", "1000"], "sac.buffer_size"),
    (["--learning-starts", "50"], "sac.learning_starts"),
    (["--train-freq", "4"], "sac.train_freq"),
    (["--gradient-steps", "2"], "sac.gradient_steps"),
    (["--checkpoint-every", "100"], "run.checkpoint_every"),
    (["--eval-every", "100"], "run.eval_every"),
    (["--eval-episodes", "3"], "run.eval_episodes"),
    (["--n-envs", "2"], "run.n_envs"),
    (["--demos", "40"], "run.demo_episodes"),
    (["--encoder", "resnet18"], "env.observation.encoder"),
    (["--encoder-weights", "w.pth"], "env.observation.encoder_weights"),
    (["--obs-size", "64"], "env.observation.width_px"),
    (["--tip-source", "detector"], "env.knowledge.tip_source"),
    (["--tip-noise-px", "1.0"], "env.knowledge.tip_noise_px"),
    (["--binned-noise"], "env.camera.binned_noise"),
    (["--normalize-features"], "sac.normalize_features"),
    (["--project-features", "64"], "sac.feature_projection"),
    (["--timeout-terminal"], "sac.timeout_terminal"),
    (["--phantom-seeds", "0", "9"], "env.phantoms.seeds"),
    (["--phantom-repeat", "4"], "env.phantoms.repeat"),
    (["--remaining", "geodesic"], "env.task.remaining"),
    (["--slack-margin", "20"], "env.task.slack_margin_mm"),
    (["--success-region", "section"], "env.task.success_region"),
    (["--target-weights", "1", "2", "3"], "env.task.target_weights"),
    (["--state-heading"], "env.observation.state_features"),
    (["--state-slack"], "env.observation.state_features"),
    (["--state-near-target"], "env.observation.state_features"),
    (["--state-path-ahead"], "env.observation.state_features"),
]


@pytest.mark.parametrize(("flag", "setting"), OLD_FLAGS, ids=[f[0][0] for f in OLD_FLAGS])
def test_every_old_flag_fails_naming_the_new_setting(flag, setting, tmp_path, capsys):
    err = refused(capsys, "--out", str(tmp_path / "r"), "--variant", "state", *flag)
    assert f"{flag[0]} is a setting now: --{setting}" in err
    assert not tmp_path.joinpath("r").exists()


def test_unknown_settings_are_refused_with_a_suggestion(tmp_path, capsys):
    err = refused(capsys, "--out", str(tmp_path), "--sac.bach_size", "3")
    assert "unknown setting --sac.bach_size" in err and "did you mean --sac.batch_size" in err
    assert "--sac.batch_size" in refused(capsys, "--sac.batch_size")  # no value
    assert "unknown option --frobnicate" in refused(capsys, "--frobnicate", "1")


def test_train_errors_are_one_line_not_a_traceback(run, tmp_path, capsys):
    folder, _ = run  # a config.yaml but no checkpoint
    assert "kvd train: --resume: no checkpoint" in refused(capsys, "--out", str(folder), "--resume")
    err = refused(capsys, "--out", str(tmp_path / "new"), "--sac.batch_size", "0")
    assert "SACConfig.batch_size must be an int >= 1, got 0" in err
    missing = ["--env.observation.encoder", "resnet18"]
    missing += ["--env.observation.encoder_weights", str(tmp_path / "none.pth")]
    err = refused(capsys, "--out", str(tmp_path / "new"), *missing)
    assert "kvd train: encoder 'resnet18' needs" in err
    assert not RunFolder(tmp_path / "new").has_config()
    # A checkpoint (its two files, empty) but another variant: train() refuses it, in one line
    # (after the warning that the checkpoint is damaged).
    RunFolder(folder).checkpoint_dir.mkdir()
    RunFolder(folder).checkpoint_model(100).touch()
    RunFolder(folder).checkpoint_buffer(100).touch()
    assert main(["train", "--out", str(folder), "--resume", "--variant", "pc"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert all(line.startswith("kvd train: ") for line in lines) and len(lines) <= 2, lines
    assert "damaged, skipped" in lines[0] and "started with another config" in lines[-1]
    assert "env.observation.variant: 'pc+eo' -> 'pc'" in lines[-1]
    RunFolder(folder).config_file.write_text("{not: yaml: at all")
    err = refused(capsys, "--out", str(folder), "--resume")
    assert "config.yaml is not a readable config file: expected" in err and "line 1" in err


def test_train_failures_inside_training_keep_their_traceback(tmp_path, monkeypatch):
    import kvd.agents.train

    def fails(*args, **kwargs):
        raise FileNotFoundError("a file went missing mid-run")

    monkeypatch.setattr(kvd.agents.train, "train", fails)
    with pytest.raises(FileNotFoundError, match="mid-run"):
        main(["train", "--out", str(tmp_path), "--variant", "state"])


def test_phantoms_target_any_and_randomize_options(tmp_path, capsys):
    pool = tmp_path / "pool"
    out = ("--out", str(tmp_path / "r"))
    argv = (*out, "--target", "any", "--phantoms", "random:0-50")
    cfg = printed(
        capsys, *argv, "--pool", str(pool), "--randomize", "wire", "--env.phantoms.repeat", "4"
    )
    assert cfg.target == "any"
    phantoms = cfg.env.phantoms
    assert phantoms.seeds == (0, 50) and phantoms.pool == str(pool.resolve())
    assert phantoms.repeat == 4
    rand = cfg.env.randomization
    assert rand == RandomizationConfig.groups(["wire"])
    assert rand.wire and not (rand.camera or rand.tip or rand.start)
    assert printed(capsys, *argv, "--randomize").env.randomization == RandomizationConfig.standard()
    # A run saved with these options resumes as itself; a changed one is kept for train() to refuse.
    RunFolder(tmp_path / "r").write_config(cfg)
    assert printed(capsys, *out, "--resume") == cfg
    other = printed(capsys, *out, "--resume", "--phantoms", "arch-II")
    assert other.env.phantoms.name == "arch-II" and other.env.phantoms.seeds is None
    assert other.env.phantoms.pool is None
    for bad, message in (
        (["--phantoms", "random:9000-10500"], "reserved for independent checks"),
        (["--pool", str(pool)], "--pool belongs to --phantoms"),
        (["--phantoms", "arch-II", "--pool", str(pool)], "--pool belongs to --phantoms"),
    ):
        assert message in refused(capsys, "--out", str(tmp_path / "x"), *bad)


def test_state_features_and_target_weights_settings(tmp_path, capsys):
    from kvd.config import BASE_STATE_FEATURES

    heading = f"[{','.join((*BASE_STATE_FEATURES, 'tip_heading'))}]"
    argv = ("--target", "any", "--variant", "state", "--env.observation.state_features", heading)
    cfg = printed(capsys, *argv, "--env.task.target_weights", "[1,2,3]")
    assert cfg.env.observation.state_features == (*BASE_STATE_FEATURES, "tip_heading")
    assert cfg.env.task.target_weights == (1.0, 2.0, 3.0)
    plain = printed(capsys, "--target", "any", "--variant", "state")
    assert plain.env.observation.state_features == BASE_STATE_FEATURES
    err = refused(capsys, "--target", "LCA", "--env.task.target_weights", "[1,1,1]")
    assert "target_weights belongs to target: any" in err
    err = refused(capsys, "--variant", "kvd", "--env.observation.state_features", heading)
    assert "does not observe" in err
    assert "unknown" in refused(
        capsys, "--variant", "state", "--env.observation.state_features", "[tip,no_such]"
    )


def test_remaining_slack_success_region_and_timeout_settings(capsys):
    geodesic = ("--variant", "state", "--env.task.remaining", "geodesic")
    assert printed(capsys, *geodesic).env.task.remaining == "geodesic"
    assert printed(capsys).env.task.remaining == "path"
    slack = printed(capsys, *geodesic, "--env.task.slack_margin_mm", "20")
    assert slack.env.task.slack_margin_mm == 20.0
    assert "needs remaining: geodesic" in refused(capsys, "--env.task.slack_margin_mm", "20")
    feature = ("--env.observation.state_features", "[tip,slack]")
    assert printed(capsys, *geodesic, *feature).env.observation.state_features == ("tip", "slack")
    assert "needs task.remaining: geodesic" in refused(capsys, "--variant", "state", *feature)
    terminal = printed(capsys, "--sac.timeout_terminal", "true")
    assert terminal.sac.timeout_terminal and not printed(capsys).sac.timeout_terminal
    section = printed(capsys, "--env.task.success_region", "section")
    assert section.env.task.success_region == "section"
    assert printed(capsys).env.task.success_region == "point"


def test_demo_episodes_setting(capsys):
    cfg = printed(capsys, "--variant", "state", "--run.demo_episodes", "40")
    assert cfg.run.demo_episodes == 40
    assert printed(capsys, "--variant", "state").run.demo_episodes == 0
    assert "RunConfig.demo_episodes" in refused(capsys, "--run.demo_episodes", "-1")


# ----------------------------------------------------------------------------- init-from


def _parent_run(tmp_path: Path) -> Path:
    """A run folder of the state variant on seeds 0-39 with a (fake) 5-step checkpoint."""
    parent = RunFolder(tmp_path / "parent")
    parent.checkpoint_dir.mkdir(parents=True)
    parent.checkpoint_model(5).write_bytes(b"PK")
    cfg = new_config({"env": {"observation": {"variant": "state"}, "phantoms": {"seeds": [0, 40]}}})
    parent.write_config(cfg)
    return parent.checkpoint_model(5)


def test_init_from_option_resolves_the_path_records_the_lineage_and_the_card_says_it(
    tmp_path, monkeypatch, capsys
):
    from kvd.agents.export import model_card

    start = _parent_run(tmp_path)
    monkeypatch.chdir(tmp_path)
    argv = (
        "--out",
        "child",
        "--variant",
        "state",
        "--init-from",
        "parent/checkpoints/sac_5_steps.zip",
    )
    cfg = resolve_init(printed(capsys, *argv))  # what train() saves as the run's config
    assert cfg.run.init_from == str(start.resolve()) and cfg.run.init_phantom_seeds == ((0, 40),)
    card = model_card(cfg, tmp_path / "p.pt", num_timesteps=5, source="x", evaluation={})
    assert "fine-tuned from it" in card and "seeds 0-39" in card
    assert "`kvd train --config p.yaml`" in card  # the recipe: the config saved beside the .pt
    named = model_card(
        cfg, tmp_path / "p.pt", num_timesteps=5, source="x", evaluation={},
        config_file="configs/models/nav_any.yaml",
    )  # fmt: skip
    assert "`kvd train --config configs/models/nav_any.yaml`" in named
    plain = printed(capsys, "--out", "other", "--variant", "state")
    assert plain.run.init_from is None and resolve_init(plain) == plain
    assert "fresh (trained from scratch)" in model_card(
        plain, tmp_path / "p.pt", num_timesteps=5, source="x", evaluation={}
    )


def test_resume_of_a_fine_tuning_run_does_not_need_its_starting_weights(tmp_path, capsys):
    start = _parent_run(tmp_path)
    argv = ("--out", str(tmp_path / "child"), "--variant", "state", "--init-from", str(start))
    child = resolve_init(printed(capsys, *argv))
    RunFolder(tmp_path / "child").write_config(child)
    start.unlink()  # moved away since the run started
    assert printed(capsys, *argv, "--resume") == child
    assert printed(capsys, "--out", str(tmp_path / "child"), "--resume") == child
    with pytest.raises(InitError, match="not an SB3 .zip"):  # a new start needs them
        resolve_init(printed(capsys, *argv))
    new = ("--out", str(tmp_path / "new"), "--variant", "state", "--init-from", str(start))
    assert "init_from" in refused(capsys, *new) and not RunFolder(tmp_path / "new").has_config()
