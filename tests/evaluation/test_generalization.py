"""Evaluation on unseen anatomies: Wilson intervals, policy sets, the leak check, the report."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest

from kvd.agents.run_folder import RunFolder
from kvd.config.migrate import flat_overrides
from kvd.evaluation.generalization import (
    ENDINGS,
    EpisodeRecord,
    GeneralizationReport,
    check_unseen,
    episode_ending,
    evaluate_on_phantoms,
    policy_paths,
    reached,
    wilson_interval,
)
from tests.helpers import train_tiny_policy


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        # By hand: p = k/n, z = 1.96, centre = (p + z^2/2n) / (1 + z^2/n),
        # half width = z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n).
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (98, 100, 0.9300, 0.9945),
        (1, 3, 0.0615, 0.7923),
    ],
)
def test_wilson_interval_against_hand_computed_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)


def test_wilson_interval_edges():
    lo, hi = wilson_interval(0, 0)
    assert lo != lo and hi != hi  # NaN without episodes
    with pytest.raises(ValueError):
        wilson_interval(4, 3)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return train_tiny_policy(tmp_path_factory.mktemp("run"))


def _with_config(run, tmp_path, **changes):
    """A copy of a run folder whose config has ``changes`` (env settings by flat field name:
    ``target``, ``success_region``, ``phantom_seeds`` ...)."""
    out = tmp_path / "run_copy"
    shutil.copytree(run, out)
    folder = RunFolder(out)
    cfg = folder.read_config()
    env = cfg.env.replace(**flat_overrides(changes))
    folder.write_config(dataclasses.replace(cfg, env=env))
    return out


def test_policy_sets(tiny_run, tmp_path):
    from kvd.cli.main import main

    folder = tmp_path / "set"
    folder.mkdir()
    assert main(["export-policy", str(tiny_run), "--out", str(folder / "nav_LSA.pt")]) == 0
    assert (folder / "nav_LSA.md").is_file()  # the model card
    assert policy_paths(folder, ["LSA"]) == {"LSA": folder / "nav_LSA.pt"}
    with pytest.raises(FileNotFoundError, match="nav_LCA.pt"):
        policy_paths(folder, ["LSA", "LCA"])
    with pytest.raises(ValueError, match="trained on LSA only"):
        policy_paths(tiny_run, ["LSA", "BCA"])
    generalist = _with_config(tiny_run, tmp_path, target="any")
    assert main(["export-policy", str(generalist), "--out", str(folder / "nav_any.pt")]) == 0
    card = (folder / "nav_any.md").read_text()
    assert "every target" in card and "task.target: any" in card and "randomization**: off" in card
    assert (
        "Demonstrations**: none" in card
        and "Success**: the tip within delta of the target point" in card
    )
    section = _with_config(tiny_run, tmp_path / "s", success_region="section")
    assert main(["export-policy", str(section), "--out", str(tmp_path / "section.pt")]) == 0
    assert "task.success_region: section" in (tmp_path / "section.md").read_text()
    assert "cross-section of the lumen" in (tmp_path / "section.md").read_text()
    assert policy_paths(folder, ["LSA", "BCA"]) == {
        t: folder / "nav_any.pt" for t in ("LSA", "BCA")
    }
    assert set(policy_paths(generalist, ["LSA", "LCA", "BCA"])) == {"LSA", "LCA", "BCA"}


def test_eval_refuses_the_training_phantoms(tiny_run, tmp_path, capsys):
    from kvd.agents.loading import load_policy
    from kvd.cli.main import main

    trained = _with_config(tiny_run, tmp_path, phantom_seeds=(0, 3))
    with pytest.raises(ValueError, match="trained on phantoms random:0-3"):
        check_unseen({"p": load_policy(trained)}, [2, 3, 4])
    check_unseen({"p": load_policy(trained)}, [3, 4])  # outside: fine
    rc = main(["eval", "--policy", str(trained), "--phantoms", "random:2-4", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "trained on phantoms random:0-3" in err and err.count("\n") == 1


def test_evaluation_report_and_failure_pictures(tiny_run, phantom_pool, tmp_path):
    out = tmp_path / "gen"
    report = evaluate_on_phantoms(
        {"LSA": tiny_run, "LCA": tiny_run},
        [1],
        out,
        pool_dir=phantom_pool.folder,
        progress=False,
    )
    assert [(r.seed, r.target) for r in report.records] == [(1, "LSA"), (1, "LCA")]
    for r in report.records:
        assert (out / r.trajectory).is_file()
        assert r.arch_type == phantom_pool.arch_types()[1]
        assert r.path_length_mm > 50 and r.movement_ratio == pytest.approx(
            r.movement_mm / r.path_length_mm
        )
        # A 40-step policy with 20-step episodes: every failure has its picture.
        assert (r.picture is not None) == (not r.success)
        if r.picture:
            assert (out / r.picture).stat().st_size > 0
        assert (r.ending == "reached") == r.success and r.ending in ENDINGS
    lines = dict(line.split(": ", 1) for line in report.lines())
    for key in (
        "sr_LSA",
        "sr_low_LCA",
        f"sr_type_{report.records[0].arch_type}",
        "movement_ratio_LSA",
        "retraction_mm_LCA",
        "failed_LSA",
        "failed_LSA_by",
        "sr_point_LSA",
        "sr_section_LCA",
    ):
        assert key in lines, key
    for r in report.records:
        # the env ends these episodes on the point; the section's region contains it
        assert r.reached_point == r.success
        assert r.reached_section is not None and (r.reached_section or not r.success)
    saved = json.loads((out / "report.json").read_text())
    assert len(saved["episodes"]) == 2 and "SR %" in (out / "report.md").read_text()
    # the same policy with the cross-section ending its episodes
    section = evaluate_on_phantoms(
        {"LSA": tiny_run},
        [1],
        tmp_path / "section",
        pool_dir=phantom_pool.folder,
        success_region="section",
        progress=False,
    )
    (rec,) = section.records
    assert rec.success == rec.reached_section and section.meta["success_region"] == "section"
    assert rec.success == report.records[0].reached_section  # what the point run said of it
    with pytest.raises(ValueError, match="success_region"):
        evaluate_on_phantoms({"LSA": tiny_run}, [1], tmp_path / "x", success_region="disc")


def test_report_summary_by_target_and_arch_type():
    recs = [
        EpisodeRecord(s, a, t, ok, 10, 150.0, 100.0, 1.5, r, 0.0)
        for s, a, t, ok, r in [
            (1, "I", "LSA", True, 0.0),
            (2, "II", "LSA", False, 10.0),
            (1, "I", "BCA", True, 4.0),
            (3, "bovine", "BCA", True, 2.0),
        ]
    ]
    s = GeneralizationReport(recs).summary()
    assert s["targets"]["LSA"]["sr"] == 0.5 and s["targets"]["LSA"]["failed_seeds"] == [2]
    assert s["targets"]["BCA"]["retraction_mm"] == 3.0
    assert s["arch_types"]["I"] == {
        "successes": 2,
        "n": 2,
        "phantoms": 1,
        "sr": 1.0,
        "wilson_low": pytest.approx(wilson_interval(2, 2)[0]),
    }
    assert "III" not in s["arch_types"]


def test_episode_endings_say_how_a_failure_ended():
    assert episode_ending(True, {"out_of_range": True}) == "reached"
    push = {"out_of_range": True, "commanded_translation_mm": 17.0}
    assert episode_ending(False, push) == "pushed_out"
    assert episode_ending(False, {**push, "commanded_translation_mm": -5.0}) == "pulled_out"
    assert episode_ending(False, {"out_of_range": False}) == "timed_out"
    recs = [
        EpisodeRecord(1, "I", "LCA", False, 30, 400.0, 150.0, 2.7, 0.0, 35.0, ending="pushed_out"),
        EpisodeRecord(2, "I", "LCA", False, 50, 200.0, 150.0, 1.3, 5.0, 8.0, ending="timed_out"),
        EpisodeRecord(3, "I", "LCA", False, 28, 380.0, 150.0, 2.5, 0.0, 30.0, ending="pushed_out"),
        EpisodeRecord(4, "I", "LCA", True, 12, 160.0, 150.0, 1.1, 0.0, 3.0, ending="reached"),
    ]
    report = GeneralizationReport(recs)
    assert report.summary()["targets"]["LCA"]["failure_endings"] == {
        "pushed_out": 2,
        "timed_out": 1,
    }
    assert "failed_LCA_by: pushed_out=2 timed_out=1" in report.lines()
    assert "- LCA: 1 2 3 (pushed out 2, timed out 1)" in report.markdown()


def test_reached_by_region_and_its_rates():
    steps = [{"success_point": False, "success_section": False}]
    steps.append({"success_point": False, "success_section": True})
    assert reached(steps, "section") is True and reached(steps, "point") is False
    # a trajectory recorded before the flags were measured says nothing
    assert reached([{"distance_to_target_px": 90.0}], "section") is None
    assert reached([], "point") is None
    recs = [
        EpisodeRecord(
            1,
            "I",
            "BCA",
            False,
            50,
            200.0,
            150.0,
            1.3,
            5.0,
            5.5,
            "",
            None,
            "timed_out",
            reached_point=False,
            reached_section=True,
        ),
        EpisodeRecord(
            2,
            "I",
            "BCA",
            True,
            12,
            160.0,
            150.0,
            1.1,
            0.0,
            3.0,
            "",
            None,
            "reached",
            reached_point=True,
            reached_section=True,
        ),
    ]
    v = GeneralizationReport(recs).summary()["targets"]["BCA"]
    assert v["sr"] == 0.5 and v["sr_point"] == 0.5 and v["sr_section"] == 1.0
    lines = GeneralizationReport(recs).lines()
    assert "sr_section_BCA: 1.000" in lines and "sr_point_BCA: 0.500" in lines
    old = [EpisodeRecord(3, "I", "BCA", True, 9, 150.0, 150.0, 1.0, 0.0, 2.0)]
    assert not any(line.startswith("sr_section") for line in GeneralizationReport(old).lines())


def test_evaluate_policy_ends_episodes_on_the_region_asked_for(tiny_run, tmp_path):
    from kvd.envs.testing import FakePlatform
    from kvd.evaluation.policy_eval import evaluate_policy

    s = evaluate_policy(
        tiny_run,
        tmp_path / "test",
        target="LSA",
        episodes=1,
        platform_factory=FakePlatform,
        progress=False,
        success_region="section",
    )
    assert s["meta"]["success_region"] == "section"
    own = evaluate_policy(
        tiny_run, tmp_path / "own", target="LSA", episodes=1, platform_factory=FakePlatform,
        progress=False,
    )  # fmt: skip
    assert own["meta"]["success_region"] == "point"
