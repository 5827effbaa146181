"""Checkpoint selection on validation episodes."""

import json
import shutil

import numpy as np
import pytest

from kvd.envs.testing import FakePlatform
from kvd.evaluation.selection import select_checkpoint, selection_table
from tests.helpers import train_tiny_policy


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny run with three checkpoints (copies of the final model) and evaluations."""
    out = train_tiny_policy(tmp_path_factory.mktemp("select") / "run")
    (out / "checkpoints").mkdir(exist_ok=True)
    for n in (10, 20, 30):
        shutil.copy(out / "final_model.zip", out / "checkpoints" / f"sac_{n}_steps.zip")
    (out / "eval").mkdir(exist_ok=True)
    np.savez(
        out / "eval" / "evaluations.npz",
        timesteps=np.array([10, 20, 30]),
        results=np.array([[-1.0, -1.0], [-9.0, -9.0], [-5.0, -5.0]]),
        successes=np.array([[1, 1], [0, 0], [1, 0]], dtype=bool),
        ep_lengths=np.ones((3, 2)),
    )
    return out


def test_validates_the_top_checkpoints_and_records_the_choice(run):
    chosen, scores = select_checkpoint(
        run, top=2, episodes=2, first_seed=500, platform_factory=FakePlatform, progress=False
    )
    # Ranked by the periodic evaluation: 10 (100%), then 30 (50%); 20 (0%) is left out.
    assert [c.steps for c in scores] == [10, 30]
    # The same model twice: equal validation scores, so the later step wins the tie.
    assert scores[0].val_sr == scores[1].val_sr and scores[0].val_reward == scores[1].val_reward
    assert chosen.steps == 30 and chosen.path.name == "sac_30_steps.zip"
    record = json.loads((run / "validation" / "selection.json").read_text())
    assert record["chosen"]["steps"] == 30 and record["seeds"] == [500, 501]
    summary = json.loads((run / "validation" / "sac_10_steps" / "metrics.json").read_text())
    assert summary["meta"]["seeds"] == [500, 501] and summary["n_episodes"] == 2
    assert "30 (chosen)" in selection_table(chosen, scores)


def test_finished_validations_are_reused_and_other_seeds_rerun(run, monkeypatch):
    import os

    import kvd.evaluation.policy_eval as policy_eval

    kw = dict(top=1, episodes=2, platform_factory=FakePlatform, progress=False)
    select_checkpoint(run, first_seed=700, **kw)
    f = run / "validation" / "sac_10_steps" / "metrics.json"
    real = policy_eval.evaluate_policy
    calls = []

    def counting(*args, **kwargs):
        calls.append(kwargs["first_seed"])
        return real(*args, **kwargs)

    monkeypatch.setattr(policy_eval, "evaluate_policy", counting)
    select_checkpoint(run, first_seed=700, **kw)
    assert calls == []  # reused
    select_checkpoint(run, first_seed=800, episodes=1, top=1, platform_factory=FakePlatform)
    assert calls == [800]
    assert json.loads(f.read_text())["meta"]["seeds"] == [800, 800]
    assert sorted(p.name for p in (f.parent / "trajectories").iterdir()) == ["episode_000.json"]
    # A checkpoint rewritten after its validation (the run trained again) is validated again.
    zip_path = run / "checkpoints" / "sac_10_steps.zip"
    later = f.stat().st_mtime + 10
    os.utime(zip_path, (later, later))
    select_checkpoint(run, first_seed=800, episodes=1, top=1, platform_factory=FakePlatform)
    assert calls == [800, 800]
    assert json.loads((run / "validation" / "selection.json").read_text())["target"] == "LSA"


def test_a_run_without_evaluations_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint with a periodic evaluation"):
        select_checkpoint(tmp_path)
    with pytest.raises(ValueError, match="top"):
        select_checkpoint(tmp_path, top=0)


def test_cli_reports_a_run_without_evaluations(tmp_path, capsys):
    from kvd.cli.main import main

    assert main(["select-checkpoint", str(tmp_path)]) == 2
    assert "no checkpoint with a periodic evaluation" in capsys.readouterr().err


def test_export_policy_takes_the_validated_checkpoint(run, tmp_path):
    import torch

    from kvd.cli.main import main

    out = tmp_path / "nav.pt"
    select_checkpoint(run, top=2, episodes=1, platform_factory=FakePlatform, progress=False)
    assert main(["export-policy", str(run), "--validated", "--out", str(out)]) == 0
    payload = torch.load(out, weights_only=False)
    assert payload["evaluation"]["selection"]["steps"] == 30
    assert payload["source"].endswith("sac_30_steps.zip")
    assert main(["export-policy", str(run), "--validated", "--best", "--out", str(out)]) == 2
    assert main(["export-policy", str(tmp_path), "--validated", "--out", str(out)]) == 2


def test_the_table_does_not_round_a_difference_away():
    from pathlib import Path

    from kvd.evaluation.selection import CheckpointScore, format_pct

    assert [format_pct(x) for x in (1.0, 0.995, 0.96, 0.975, 0.0)] == [
        "100",
        "99.5",
        "96",
        "97.5",
        "0",
    ]
    a = CheckpointScore(100, Path("a.zip"), 1.0, -5.0, 0.995, -50.0, 15.0)
    b = CheckpointScore(200, Path("b.zip"), 1.0, -5.0, 1.0, -52.0, 14.0)
    table = selection_table(b, [a, b])
    assert "| 100 | 100 | 99.5 |" in table and "| 200 (chosen) | 100 | 100 |" in table
    assert "section" not in table  # arch-I validations measure the policy's own success only
    assert a.to_dict()["val_sr_section"] is None


def test_selection_on_unseen_phantoms_scores_every_target_and_is_reused(
    run, phantom_pool, monkeypatch
):
    import os

    import kvd.evaluation.generalization as generalization

    for zip_path in (run / "checkpoints").glob("sac_*_steps.zip"):
        os.utime(zip_path, (1e9, 1e9))  # older than any validation written below
    kw = dict(top=2, phantom_seeds=[1], pool_dir=phantom_pool.folder, progress=False)
    chosen, scores = select_checkpoint(run, target="LCA", **kw)
    assert [c.steps for c in scores] == [10, 30]
    # One episode on phantom 1 per candidate: the rate is 0 or 1, the tie-break the movement.
    assert all(c.val_sr in (0.0, 1.0) and c.val_reward < 0 for c in scores)
    # the run ends its episodes on the point: both regions are measured, the section contains it
    assert all(c.val_sr_point == c.val_sr and c.val_sr_section >= c.val_sr for c in scores)
    assert "validation point / section %" in selection_table(chosen, scores)
    record = json.loads((run / "validation" / "selection.json").read_text())
    assert record["chosen"]["val_sr_section"] == chosen.val_sr_section
    assert record["phantom_seeds"] == [1] and record["target"] == "LCA"
    assert record["chosen"]["steps"] == chosen.steps == 30  # equal scores: the later step
    report = run / "validation" / "phantoms" / "sac_10_steps" / "report.json"
    assert json.loads(report.read_text())["summary"]["targets"].keys() == {"LCA"}
    calls = []
    monkeypatch.setattr(
        generalization, "evaluate_on_phantoms", lambda *a, **k: calls.append(a) or None
    )
    select_checkpoint(run, target="LCA", **kw)
    assert calls == []  # finished validations are reused


def test_cli_selection_on_phantoms_refuses_reserved_seeds(run, capsys):
    from kvd.cli.main import main

    assert main(["select-checkpoint", str(run), "--phantoms", "random:10000-10010"]) == 2
    assert "reserved" in capsys.readouterr().err
    assert main(["select-checkpoint", str(run), "--arch-types", "I"]) == 2
    assert "belong to --phantoms" in capsys.readouterr().err
