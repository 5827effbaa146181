"""``kvd train --resume``: the saved run config is the starting point, not the CLI defaults."""

from __future__ import annotations

import dataclasses

import pytest

from kvd.agents.sac import TrainConfig
from kvd.cli.main import build_parser
from kvd.cli.train import _config, resume_config


def _args(*argv: str):
    return build_parser().parse_args(["train", *argv])


@pytest.fixture
def run(tmp_path):
    saved = TrainConfig(
        target="BCA",
        variant="pc+eo",
        total_steps=80_000,
        eval_every=5000,
        eval_episodes=20,
        batch_size=128,
        env={"tip_source": "oracle", "tip_noise_px": 2.0, "binned_noise": True},
    )
    (tmp_path / "config.json").write_text(saved.to_json())
    return tmp_path, saved


def test_resume_without_options_is_the_saved_run(run):
    out, saved = run
    cfg = resume_config(_args("--out", str(out), "--resume"))
    assert cfg == saved


def test_resume_with_steps_extends_and_keeps_the_rest(run):
    out, saved = run
    cfg = resume_config(_args("--out", str(out), "--resume", "--steps", "150000", "--no-progress"))
    assert cfg == dataclasses.replace(saved, total_steps=150_000, progress=False)


def test_resume_keeps_a_changed_option_so_train_can_refuse_it(run):
    out, saved = run
    cfg = resume_config(_args("--out", str(out), "--resume", "--batch-size", "32"))
    assert cfg.batch_size == 32 and cfg.target == "BCA" and cfg.env == saved.env
    cfg = resume_config(_args("--out", str(out), "--resume", "--tip-noise-px", "1.0"))
    assert cfg.env == {**saved.env, "tip_noise_px": 1.0}


def test_resume_keeps_an_option_given_at_its_default_value(run):
    # Typed options count even when they equal the CLI default (LSA, 64, oracle): train()
    # then refuses them instead of silently resuming the saved BCA / 128 run.
    out, saved = run
    assert resume_config(_args("--out", str(out), "--resume", "--target", "LSA")).target == "LSA"
    cfg = resume_config(_args("--out", str(out), "--resume", "--batch-size", "64"))
    assert cfg.batch_size == 64
    cfg = resume_config(_args("--out", str(out), "--resume", "--tip-noise-px", "0"))
    assert cfg.env["tip_noise_px"] == 0.0


def test_resume_with_env_and_feature_options(tmp_path):
    saved = TrainConfig(
        variant="kvd",
        normalize_features=True,
        feature_projection=0,
        env={"tip_source": "oracle", "tip_noise_px": 0.0, "phantom_seeds": (0, 10)},
    )
    (tmp_path / "config.json").write_text(saved.to_json())
    same = [
        "--out",
        str(tmp_path),
        "--resume",
        "--phantom-seeds",
        "0",
        "10",
        "--normalize-features",
    ]
    assert resume_config(_args(*same)) == saved
    cfg = resume_config(_args("--out", str(tmp_path), "--resume", "--binned-noise"))
    assert cfg.env == {**saved.env, "binned_noise": True}
    with pytest.raises(ValueError, match="do not fit the run"):
        resume_config(_args("--out", str(tmp_path), "--resume", "--project-features", "64"))


def test_a_config_from_an_older_version_resumes_as_saved(tmp_path):
    import json

    d = json.loads(TrainConfig(variant="pc", total_steps=20_000).to_json())
    del d["normalize_features"], d["feature_projection"]  # written before these options
    (tmp_path / "config.json").write_text(json.dumps(d))
    cfg = resume_config(_args("--out", str(tmp_path), "--resume"))
    assert cfg.variant == "pc" and cfg.total_steps == 20_000 and cfg.feature_projection == 0


def test_new_run_takes_the_documented_defaults(tmp_path):
    cfg = _config(_args("--out", str(tmp_path / "new")))
    assert cfg == TrainConfig(
        target="LSA",
        variant="kvd",
        total_steps=150_000,
        eval_every=10_000,
        eval_episodes=5,
        env={"tip_source": "oracle", "tip_noise_px": 0.0},
    )
    norm = _config(_args("--out", str(tmp_path / "new"), "--normalize-features"))
    assert norm.normalize_features and norm.feature_projection == 0


def test_resume_of_a_folder_without_config_gives_the_cli_config(tmp_path):
    cfg = resume_config(_args("--out", str(tmp_path), "--resume", "--target", "LCA"))
    assert cfg.target == "LCA" and cfg.total_steps == 150_000


def test_cli_defaults_agree_with_train_config():
    from kvd.cli.train import _ENV_OPTIONS, _FIELD, DEFAULTS

    fields = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    for option, value in DEFAULTS.items():
        if option in _ENV_OPTIONS or option == "project_features":
            continue  # env keys; the projection default depends on --normalize-features
        assert fields[_FIELD.get(option, option)] == value, option


def test_train_errors_are_one_line_not_a_traceback(run, tmp_path, capsys):
    from kvd.cli.main import main

    folder, _ = run  # a config.json but no checkpoint
    assert main(["train", "--out", str(folder), "--resume"]) == 2
    assert "kvd train: --resume: no checkpoint" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "new"), "--batch-size", "0"]) == 2
    assert "kvd train: TrainConfig.batch_size" in capsys.readouterr().err
    missing = ["--encoder", "resnet18", "--encoder-weights", str(tmp_path / "none.pth")]
    assert main(["train", "--out", str(tmp_path / "new"), *missing]) == 2
    assert "kvd train: encoder 'resnet18' needs" in capsys.readouterr().err
    assert not (tmp_path / "new" / "config.json").exists()
    # A checkpoint (its two files) but another variant: train() refuses it, in one line.
    ckpts = folder / "checkpoints"
    ckpts.mkdir()
    (ckpts / "sac_100_steps.zip").touch()
    (ckpts / "sac_replay_buffer_100_steps.pkl").touch()
    assert main(["train", "--out", str(folder), "--resume", "--variant", "pc"]) == 2
    assert "started with another config" in capsys.readouterr().err
    (folder / "config.json").write_text("{not json")
    assert main(["train", "--out", str(folder), "--resume"]) == 2
    assert "cannot read the run's" in capsys.readouterr().err


def test_train_failures_inside_training_keep_their_traceback(tmp_path, monkeypatch):
    import kvd.agents.sac
    from kvd.cli.main import main

    def fails(*args, **kwargs):
        raise FileNotFoundError("a file went missing mid-run")

    monkeypatch.setattr(kvd.agents.sac, "train", fails)
    with pytest.raises(FileNotFoundError, match="mid-run"):
        main(["train", "--out", str(tmp_path), "--variant", "state"])


def test_phantoms_target_any_and_randomize_options(tmp_path, capsys):
    from kvd.cli.main import main
    from kvd.envs.randomization import RandomizationConfig

    pool = tmp_path / "pool"
    argv = ["--out", str(tmp_path / "r"), "--target", "any", "--phantoms", "random:0-50"]
    cfg = _config(_args(*argv, "--pool", str(pool), "--randomize", "wire", "--phantom-repeat", "4"))
    assert cfg.target == "any"
    assert cfg.env["phantom_seeds"] == (0, 50) and cfg.env["phantom_pool"] == str(pool.resolve())
    assert cfg.env["phantom_repeat"] == 4
    rand = RandomizationConfig.from_any(cfg.env["randomization"])
    assert rand.wire and not (rand.camera or rand.tip or rand.start)
    assert _config(_args(*argv, "--randomize")).env["randomization"] == (
        RandomizationConfig.standard().to_dict()
    )
    assert _config(_args("--out", str(tmp_path / "r"), "--target", "random")).target == "any"
    # A run saved with these options resumes as itself; a changed one is kept for train() to refuse.
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text(cfg.to_json())
    assert resume_config(_args("--out", str(tmp_path / "r"), "--resume")) == cfg
    other = resume_config(_args("--out", str(tmp_path / "r"), "--resume", "--phantoms", "arch-II"))
    assert other.env.get("phantom") == "arch-II" and "phantom_seeds" not in other.env
    for bad, message in (
        (["--phantoms", "random:9000-10500"], "reserved for independent checks"),
        (["--phantoms", "random:0-9", "--phantom-seeds", "0", "9"], "not both"),
        (["--pool", str(pool)], "--pool belongs to --phantoms"),
    ):
        assert main(["train", "--out", str(tmp_path / "x"), *bad]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err


def test_state_heading_and_target_weights_go_into_the_env_config_and_the_command(tmp_path):
    from kvd.agents.export import train_command

    argv = "--target any --variant state --state-heading --target-weights 1 2 3".split()
    cfg = _config(_args("--out", str(tmp_path), *argv))
    assert cfg.env["state_heading"] is True and cfg.env["target_weights"] == (1.0, 2.0, 3.0)
    cfg.env_config()  # a valid NavEnvConfig
    command = train_command(cfg)
    assert "--state-heading" in command and "--target-weights 1 2 3" in command
    assert "state_heading" not in _config(_args("--out", str(tmp_path), "--target", "any")).env
    with pytest.raises(ValueError, match="--target any"):
        _config(_args("--out", str(tmp_path), "--target", "LCA", "--target-weights", "1", "1", "1"))


def test_remaining_geodesic_goes_into_the_env_config_and_the_command(tmp_path):
    from kvd.agents.export import train_command

    cfg = _config(_args("--out", str(tmp_path), "--variant", "state", "--remaining", "geodesic"))
    assert cfg.env["remaining"] == "geodesic" and cfg.env_config().remaining == "geodesic"
    assert "--remaining geodesic" in train_command(cfg)
    default = _config(_args("--out", str(tmp_path), "--remaining", "path"))
    assert "remaining" not in default.env and "--remaining" not in train_command(default)
    argv = ("--variant", "state", "--remaining", "geodesic", "--slack-margin", "20")
    slack = _config(_args("--out", str(tmp_path), *argv))
    assert slack.env["slack_margin_mm"] == 20.0 and slack.env_config().slack_margin_mm == 20.0
    assert "--remaining geodesic --slack-margin 20" in train_command(slack)
    with pytest.raises(ValueError, match="--remaining geodesic"):
        _config(_args("--out", str(tmp_path), "--slack-margin", "20"))
    seen = _config(_args("--out", str(tmp_path), *argv[:4], "--state-slack"))
    assert seen.env["state_slack"] is True and seen.env_config().state_slack
    assert "--remaining geodesic --state-slack" in train_command(seen)
    assert "state_slack" not in slack.env and "--state-slack" not in train_command(slack)
    with pytest.raises(ValueError, match="--remaining geodesic"):
        _config(_args("--out", str(tmp_path), "--state-slack"))
    near = _config(_args("--out", str(tmp_path), "--variant", "state", "--state-near-target"))
    assert near.env_config().state_near_target and "--state-near-target" in train_command(near)
    ahead = _config(_args("--out", str(tmp_path), "--variant", "state", "--state-path-ahead"))
    assert ahead.env_config().state_path_ahead and "--state-path-ahead" in train_command(ahead)
    assert "state_path_ahead" not in near.env
    with pytest.raises(ValueError, match="does not observe"):
        _config(_args("--out", str(tmp_path), "--variant", "kvd", "--state-path-ahead"))
    terminal = _config(_args("--out", str(tmp_path), "--timeout-terminal"))
    assert terminal.timeout_terminal and "--timeout-terminal" in train_command(terminal)
    assert not near.timeout_terminal and "--timeout-terminal" not in train_command(near)
    with pytest.raises(ValueError, match="does not observe"):
        _config(_args("--out", str(tmp_path), "--variant", "kvd", "--state-near-target"))
    section = _config(
        _args("--out", str(tmp_path), "--variant", "kvd", "--success-region", "section")
    )
    assert section.env_config().success_region == "section"
    assert "--success-region section" in train_command(section)
    assert "success_region" not in near.env and "--success-region" not in train_command(near)


def test_demos_option_sets_the_episodes_and_the_command_says_it(tmp_path):
    from kvd.agents.export import train_command

    cfg = _config(_args("--out", str(tmp_path), "--variant", "state", "--demos", "40"))
    assert cfg.demo_episodes == 40 and "--demos 40" in train_command(cfg)
    default = _config(_args("--out", str(tmp_path), "--variant", "state"))
    assert default.demo_episodes == 0 and "--demos" not in train_command(default)
    with pytest.raises(ValueError, match="demo_episodes"):
        _config(_args("--out", str(tmp_path), "--demos", "-1"))


def test_state_heading_needs_a_variant_that_sees_the_state(tmp_path):
    with pytest.raises(ValueError, match="does not observe"):
        _config(_args("--out", str(tmp_path), "--variant", "kvd", "--state-heading"))


def test_init_from_option_resolves_the_path_records_the_lineage_and_the_card_says_it(
    tmp_path, monkeypatch
):
    from kvd.agents.export import model_card, train_command

    parent = tmp_path / "parent"
    (parent / "checkpoints").mkdir(parents=True)
    (parent / "checkpoints" / "sac_5_steps.zip").write_bytes(b"PK")
    parent_cfg = TrainConfig(variant="state", env={"phantom_seeds": (0, 40)})
    (parent / "config.json").write_text(parent_cfg.to_json())
    monkeypatch.chdir(tmp_path)
    cfg = _config(
        _args(
            "--out",
            "child",
            "--variant",
            "state",
            "--init-from",
            "parent/checkpoints/sac_5_steps.zip",
        )
    )
    zip_path = str((parent / "checkpoints" / "sac_5_steps.zip").resolve())
    assert cfg.init_from == zip_path and cfg.init_phantom_seeds == ((0, 40),)
    assert f"--init-from {zip_path}" in train_command(cfg)
    card = model_card(cfg, tmp_path / "p.pt", num_timesteps=5, source="x", evaluation={})
    assert "fine-tuned from it" in card and "seeds 0-39" in card
    plain = _config(_args("--out", "other", "--variant", "state"))
    assert plain.init_from is None and "--init-from" not in train_command(plain)
    assert "fresh (trained from scratch)" in model_card(
        plain, tmp_path / "p.pt", num_timesteps=5, source="x", evaluation={}
    )


def test_resume_of_a_fine_tuning_run_does_not_need_its_starting_weights(tmp_path, monkeypatch):
    parent = tmp_path / "parent"
    (parent / "checkpoints").mkdir(parents=True)
    start = parent / "checkpoints" / "sac_5_steps.zip"
    start.write_bytes(b"PK")
    (parent / "config.json").write_text(
        TrainConfig(variant="state", env={"phantom_seeds": (0, 40)}).to_json()
    )
    argv = ("--out", str(tmp_path / "child"), "--variant", "state", "--init-from", str(start))
    child = _config(_args(*argv))
    (tmp_path / "child").mkdir()
    (tmp_path / "child" / "config.json").write_text(child.to_json())
    start.unlink()  # moved away since the run started
    assert resume_config(_args(*argv, "--resume")) == child
    assert resume_config(_args("--out", str(tmp_path / "child"), "--resume")) == child
    with pytest.raises(ValueError, match="not an SB3 .zip"):  # a new start needs them
        _config(_args(*argv))
