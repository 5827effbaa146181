"""``kvd train --resume``: the saved run config is the starting point, not the CLI defaults."""

from __future__ import annotations

import dataclasses

import pytest

from kvd.agents.sac import TrainConfig
from kvd.cli.main import build_parser
from kvd.cli.train import resume_config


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


def test_resume_of_a_folder_without_config_gives_the_cli_config(tmp_path):
    cfg = resume_config(_args("--out", str(tmp_path), "--resume", "--target", "LCA"))
    assert cfg.target == "LCA" and cfg.total_steps == 150_000
