"""A tiny end-to-end reproduce run on the fake platform; skip on rerun; remaking from files."""

from __future__ import annotations

import json

import pytest

from kvd.agents.run_folder import RunFolder
from kvd.cli.main import main
from kvd.envs.testing import FakePlatform
from kvd.evaluation.reproduce import ReproduceConfig, SpeedProbe, reproduce, training_state
from tests.helpers import TINY_TRAIN as TINY


def test_tiny_reproduce_writes_table_and_figures_then_skips(tmp_path, capsys):
    cfg = ReproduceConfig(
        targets=("LSA",),
        variants=("baseline", "kvd"),
        steps=200,
        episodes=2,
        train_overrides=TINY,
        baseline_overrides={"sac.batch_size": 16},  # a dotted path; TINY: flat names
        probe_steps=20,
        progress=False,
    )
    res = reproduce(cfg, tmp_path, platform_factory=FakePlatform)
    printed = capsys.readouterr().out
    assert "estimated time for 2 runs (training and tests)" in printed
    assert "baseline: SB3 CnnPolicy (NatureCNN on raw frames)" in printed and "batch 16" in printed
    assert res.trained == [("LSA", "baseline", 0), ("LSA", "kvd", 0)] and not res.skipped_training
    assert res.tested == res.trained and all(r > 0 for r in res.steps_per_s.values())
    assert not res.failed and "done 2, failed 0, waiting 0" in printed
    for v in ("baseline", "kvd"):
        run = tmp_path / "LSA" / v / "seed_0"
        assert (run / "final_model.zip").is_file()
        m = json.loads((run / "test" / "metrics.json").read_text())
        assert m["n_episodes"] == 2 and m["meta"]["variant"] == v and m["meta"]["seeds"] == [0, 1]
        assert len(list((run / "test" / "trajectories").glob("episode_*.json"))) == 2
        assert (run / "test" / "background.png").is_file() and (
            run / "test" / "metrics.md"
        ).is_file()
        lengths = [e["episode_length"] for e in m["episodes"]]
        assert all(1 <= n <= 20 for n in lengths)
        assert m["metrics"]["episode_length"]["mean"] == pytest.approx(sum(lengths) / 2)
    table = (tmp_path / "table.md").read_text()
    assert "| LSA | baseline (n=2) |" in table and "| LSA | kvd (n=2) |" in table
    assert "SR % ↑" in table and "**" in table and "CnnPolicy" in table
    for name in ("LSA_training_curves.png", "LSA_trajectories.png", "results.json"):
        assert (tmp_path / name).stat().st_size > 1000

    again = reproduce(cfg, tmp_path, platform_factory=FakePlatform)
    assert again.trained == [] and again.tested == []
    assert (
        again.skipped_training
        == again.skipped_testing
        == [
            ("LSA", "baseline", 0),
            ("LSA", "kvd", 0),
        ]
    )
    # A different config in the same folder is refused, not silently overwritten.
    other = ReproduceConfig(
        targets=("LSA",), variants=("kvd",), steps=300, train_overrides=TINY, progress=False
    )
    with pytest.raises(ValueError, match="another config"):
        training_state(tmp_path / "LSA" / "kvd" / "seed_0", other.train_config("LSA", "kvd"))

    # The table and the figures are remade from the saved files alone.
    (tmp_path / "table.md").unlink()
    (tmp_path / "LSA_trajectories.png").unlink()
    assert main(["table", str(tmp_path)]) == 0
    assert main(["plot-trajectories", str(tmp_path), "--no-curves"]) == 0
    assert (tmp_path / "table.md").read_text() == table
    assert (tmp_path / "LSA_trajectories.png").is_file()
    assert main(["table", str(tmp_path / "missing")]) == 2


def test_reproduce_with_two_jobs_runs_both_variants_in_parallel(tmp_path, capsys):
    from kvd.evaluation.reproduce import makespan

    assert makespan([3.0, 2.0, 2.0, 1.0], 2) == 4.0 and makespan([3.0, 2.0], 1) == 5.0
    cfg = ReproduceConfig(
        targets=("LSA",),
        variants=("pc", "kvd"),
        steps=120,
        episodes=1,
        train_overrides=TINY,
        probe_steps=0,
        progress=False,
        jobs=2,
        poll_s=0.5,
    )
    res = reproduce(cfg, tmp_path, platform_factory=FakePlatform)
    printed = capsys.readouterr().out
    assert sorted(res.trained) == sorted(res.tested) == [("LSA", "kvd", 0), ("LSA", "pc", 0)]
    lines = printed.splitlines()
    for v in ("pc", "kvd"):
        assert (tmp_path / "LSA" / v / "seed_0" / "test" / "metrics.json").is_file()
        assert any(f"LSA {v} seed 0: done: trained in" in line for line in lines)
    # One line per finished run with the live counts; the remaining time of the run still
    # going comes from the speed it measures itself (no probe here).
    done = [line for line in lines if ": done: " in line]
    assert len(done) == 2 and "done 1, failed 0" in done[0] and "done 2, failed 0" in done[1]
    assert "running 0, done 2, failed 0, waiting 0; remaining 0m00s" in done[1]
    status = [line for line in lines if line.startswith("[") and "running " in line]
    assert status and any("/120" in line for line in status)
    assert "| LSA | kvd (n=1) |" in (tmp_path / "table.md").read_text()
    with pytest.raises(ValueError, match="jobs"):
        ReproduceConfig(jobs=0)


def test_speed_probe_estimate_and_config_validation():
    p = SpeedProbe(env_step_s=0.1, train_step_s=0.5)
    assert p.estimate_s(0, 1000, 100) == pytest.approx(100 * 0.1 + 900 * 0.5)
    assert p.estimate_s(400, 1000, 100) == pytest.approx(600 * 0.5)
    assert ReproduceConfig(steps_scale=0.1).total_steps("LCA") == 30_000
    assert ReproduceConfig(steps=500).total_steps("LSA") == 500
    with pytest.raises(ValueError, match="ReproduceConfig.variants"):
        ReproduceConfig(variants=("pc+xx",))
    with pytest.raises(ValueError, match="ReproduceConfig.steps_scale"):
        ReproduceConfig(steps_scale=0.0)
    for plan_sets in ({"seed": 1}, {"run.steps": 10}, {"env": {"target": "BCA"}}):
        with pytest.raises(ValueError, match="must not set"):
            ReproduceConfig(train_overrides=plan_sets)
    with pytest.raises(ValueError, match="unknown setting 'bogus'"):
        ReproduceConfig(baseline_overrides={"bogus": 1})
    with pytest.raises(ValueError, match="`sac`: The fields `bogus` are not valid"):
        ReproduceConfig(train_overrides={"sac.bogus": 1})


def test_overrides_by_flat_name_and_by_dotted_path_give_the_same_runs():
    flat = ReproduceConfig(
        train_overrides={**TINY, "gamma": 0.9}, baseline_overrides={"obs_size_px": 64}
    )
    dotted = ReproduceConfig(
        train_overrides={
            **{k: v for k, v in TINY.items() if k not in ("obs_size_px", "env")},
            "env.observation.width_px": 40,
            "env.observation.height_px": 40,
            "env": {"task": {"max_episode_steps": 20}},
            "sac": {"gamma": 0.9},
        },
        baseline_overrides={"env.observation.width_px": 64, "env.observation.height_px": 64},
    )
    for variant in ("baseline", "kvd"):
        a, b = flat.train_config("BCA", variant, 3), dotted.train_config("BCA", variant, 3)
        assert a == b
        assert (a.target, a.variant.name, a.run.seed, a.run.steps) == ("BCA", variant, 3, 300_000)
        assert a.sac.gamma == 0.9 and a.env.task.max_episode_steps == 20
        assert a.env.observation.size_px == ((64, 64) if variant == "baseline" else (40, 40))


def test_training_state_done_resume_fresh(tmp_path, capsys):
    from kvd.agents.train import train

    cfg = ReproduceConfig(
        targets=("LSA",),
        variants=("kvd",),
        steps=200,
        episodes=1,
        train_overrides={**TINY, "checkpoint_every": 100},
        probe_steps=0,
        progress=False,
    )
    run = tmp_path / "LSA" / "kvd" / "seed_0"
    assert training_state(run, cfg.train_config("LSA", "kvd")) == "fresh"
    train(cfg.train_config("LSA", "kvd"), run, platform_factory=FakePlatform)
    assert training_state(run, cfg.train_config("LSA", "kvd")) == "done"
    longer = ReproduceConfig(**{**cfg.__dict__, "steps": 300})
    assert training_state(run, longer.train_config("LSA", "kvd")) == "resume"
    res = reproduce(longer, tmp_path, platform_factory=FakePlatform)
    assert res.trained == [("LSA", "kvd", 0)] and res.tested == [("LSA", "kvd", 0)]
    assert "resuming from 200" in capsys.readouterr().out
    assert (run / "checkpoints" / "sac_300_steps.zip").is_file()
    assert RunFolder(run).read_config().run.steps == 300


def test_two_seeds_one_folder_each_and_a_table_over_seeds(two_seed_local):
    out, res = two_seed_local
    assert res.trained == [("LSA", "kvd", 0), ("LSA", "kvd", 1)] and not res.failed
    for seed in (0, 1):
        run = out / "LSA" / "kvd" / f"seed_{seed}"
        assert RunFolder(run).read_config().run.seed == seed
        assert (run / "test" / "metrics.json").is_file()
        assert (run / "checkpoints" / "sac_240_steps.zip").is_file()
        starts = [json.loads(line) for line in (run / "attempts.jsonl").read_text().splitlines()]
        assert len(starts) == 1 and starts[0]["state"] == "fresh" and starts[0]["device"] == "cpu"
        assert json.loads((run / "progress.json").read_text())["phase"] == "done"
    table = (out / "table.md").read_text()
    assert "Over training seeds 0, 1" in table and "| LSA | kvd (2 seeds) |" in table
    assert "### Seed 0" in table and "### Seed 1" in table
    assert "- LSA kvd seed 1: " in table and ", cpu, 1 start" in table
    for name in ("LSA_trajectories_seed0.png", "LSA_training_curves_seed1.png"):
        assert (out / name).is_file()


def test_legacy_run_folder_is_kept_for_its_seed(tmp_path):
    from kvd.evaluation.reproduce import run_folder

    cell = tmp_path / "LSA" / "kvd"
    assert run_folder(tmp_path, "LSA", "kvd", 0) == cell / "seed_0"
    cell.mkdir(parents=True)
    (cell / "config.json").write_text(json.dumps({"seed": 0}))  # the schema-1 layout
    assert run_folder(tmp_path, "LSA", "kvd", 0) == cell  # a run from before seeds
    assert run_folder(tmp_path, "LSA", "kvd", 1) == cell / "seed_1"


def test_out_that_cannot_be_written_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = main(["reproduce", "--out", str(blocker / "out"), "--steps", "10", "--estimate-only"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("kvd reproduce: cannot write to --out") and "\n" not in err


def test_config_errors_name_the_command_line_options(tmp_path, capsys):
    for argv, want in (
        (["--backend", "ray", "--jobs", "2"], "--jobs is for --backend 'local'"),
        (["--address", "auto"], "--address needs --backend 'ray'"),
        (["--seeds", "1", "1"], "--seeds must be distinct ints >= 0"),
        (["--status-every", "0"], "--status-every must be > 0"),
    ):
        assert main(["reproduce", *argv, "--out", str(tmp_path / "o"), "--estimate-only"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"kvd reproduce: {want}") and "\n" not in err, err
    assert not (tmp_path / "o").exists()


def test_progress_speed_waits_for_enough_timed_learning_steps(tmp_path, monkeypatch):
    """A speed from the first few updates (one-off costs, a stalled first step) is not reported:
    it made the remaining estimate jump to hours; once enough steps are timed it is."""
    from kvd.evaluation.reproduce import task

    clock = {"t": 0.0}
    monkeypatch.setattr(task.time, "perf_counter", lambda: clock["t"])
    path = tmp_path / "progress.json"
    cb = task.ProgressFileCallback(path, {"attempt": 1}, learning_starts=100, every_s=0.0)

    def at(steps: int, t: float) -> dict:
        cb.num_timesteps, clock["t"] = steps, t
        cb._on_step()
        return json.loads(path.read_text())

    assert at(50, 1.0)["learn_steps_per_s"] is None  # collecting
    at(100, 2.0)
    # the first update stalls (30 s): inside the warm-up, so it is not timed
    assert at(101, 32.0)["learn_steps_per_s"] is None
    at(100 + task.RATE_WARMUP_STEPS, 33.0)
    assert at(100 + task.RATE_WARMUP_STEPS + 10, 34.0)["learn_steps_per_s"] is None
    n0 = 100 + task.RATE_WARMUP_STEPS
    got = at(n0 + task.RATE_MIN_STEPS, 33.0 + task.RATE_MIN_STEPS / 20.0)
    assert got["learn_steps_per_s"] == pytest.approx(20.0)
    assert got["steps"] == n0 + task.RATE_MIN_STEPS
