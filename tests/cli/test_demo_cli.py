"""`kvd demo`: the pipeline with a (tiny) exported policy writes its video, figure and table."""

import json

import pytest

from kvd.cli.main import main
from tests.helpers import train_tiny_policy


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    run = train_tiny_policy(tmp_path_factory.mktemp("run"), variant="kvd+state")
    out = tmp_path_factory.mktemp("policies")
    assert main(["export-policy", str(run), "--out", str(out / "nav_LCA.pt")]) == 0
    return out


def test_demo_writes_video_figure_and_table(policy_dir, tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(
        [
            "demo",
            "--target",
            "LCA",
            "--max-steps",
            "3",
            "--policy-dir",
            str(policy_dir),
            "--out",
            str(out),
            "--seed",
            "1",
        ]
    )
    assert rc in (0, 1)  # 1: the target was not reached (a 40-step policy, 3 steps)
    text = capsys.readouterr().out
    assert "LCA step 1/3" in text and "LCA step 3/3" in text  # a progress line per step
    for name in ("demo.mp4", "trajectories.png", "metrics.md", "metrics.json", "demo.png"):
        assert (out / name).stat().st_size > 0, name
        if name != "metrics.json":
            assert str(out / name) in text  # the end says where the files are
    traj = json.loads((out / "trajectories" / "LCA.json").read_text())
    assert len(traj["steps"]) == 3
    assert all(s["tip_detected"] for s in traj["steps"])  # the YOLO detector found the tip
    table = (out / "metrics.md").read_text()
    assert "| LCA | kvd+state | " in table and "Procedure time" in table
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["LCA"]["n_episodes"] == 1


def test_demo_names_the_missing_policy(tmp_path, capsys):
    rc = main(["demo", "--policy-dir", str(tmp_path), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "nav_LSA.pt" in capsys.readouterr().err
    both = ["demo", "--policies", "kvd", "--policy-dir", str(tmp_path)]
    assert main([*both, "--out", str(tmp_path / "o")]) == 2
    assert "not both" in capsys.readouterr().err


@pytest.mark.parametrize("policies", ["any", "state", "kvd"])
def test_shipped_models_reach_the_lsa(policies, tmp_path, capsys):
    # The shipped FR-UNet, YOLOv8 detector and LSA policy, as a new user runs them.
    out = tmp_path / "demo"
    rc = main(["demo", "--target", "LSA", "--policies", policies, "--out", str(out), "--quiet"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "reached 1/1 targets" in text
    variant = "state" if policies == "any" else policies  # the generalist is a state policy
    assert f"| LSA | {variant} | yes |" in (out / "metrics.md").read_text()
    traj = json.loads((out / "trajectories" / "LSA.json").read_text())
    assert traj["summary"]["success"] and traj["summary"]["final_distance_to_target_px"] <= 40


@pytest.mark.parametrize("target", ["LSA", "LCA", "BCA"])
def test_shipped_image_policies_are_the_papers_variant(target):
    from kvd.agents.loading import load_policy
    from kvd.cli.demo import shipped_policy_path

    policy = load_policy(shipped_policy_path(target, policies="kvd"))
    env = policy.config.env
    assert policy.config.variant.name == "kvd" and policy.config.target == target
    v = env.variant
    assert (v.observation, v.reward, env.camera.binned_noise) == ("explicit", "pnr", True)
    assert env.phantoms.seeds is None  # trained on the default phantom


def test_shipped_generalist_serves_every_target_and_was_trained_on_random_arches():
    from kvd.agents.loading import load_policy
    from kvd.cli.demo import shipped_policy_path
    from kvd.seeds import RESERVED_PHANTOM_SEEDS

    paths = {shipped_policy_path(t, policies="any") for t in ("LSA", "LCA", "BCA")}
    assert len(paths) == 1 and next(iter(paths)).name == "nav_any.pt"
    policy = load_policy(next(iter(paths)))
    env = policy.config.env
    assert policy.config.target == "any" and policy.config.variant.name == "state"
    low, high = env.phantoms.seeds
    assert high <= RESERVED_PHANTOM_SEEDS[0]  # the reserved seeds were not trained on
    assert env.randomization.wire and env.randomization.start and env.randomization.tip
    assert env.variant.knowledge_state  # it sees where its tip points:
    assert "tip_heading" in env.observation.state_features


def test_unknown_policy_set_is_refused():
    from kvd.cli.demo import shipped_policy_path

    with pytest.raises(ValueError, match="policies must be one of"):
        shipped_policy_path("LSA", policies="cnn")


def test_nav_any_serves_every_target_and_options_exclude_each_other(tmp_path, capsys):
    from kvd.cli.demo import shipped_policy_path

    (tmp_path / "nav_LSA.pt").write_bytes(b"")
    assert shipped_policy_path("LSA", tmp_path) == tmp_path / "nav_LSA.pt"
    (tmp_path / "nav_any.pt").write_bytes(b"")  # a generalist, trained with --target any
    assert {shipped_policy_path(t, tmp_path) for t in ("LSA", "LCA", "BCA")} == {
        tmp_path / "nav_any.pt"
    }
    argv = ["demo", "--policy", str(tmp_path / "nav_any.pt"), "--policy-dir", str(tmp_path)]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    assert "not both" in capsys.readouterr().err


def test_demo_refuses_a_single_target_policy_for_other_targets(policy_dir, tmp_path, capsys):
    argv = ["demo", "--policy", str(policy_dir / "nav_LCA.pt"), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "trained on LSA only" in capsys.readouterr().err


# --seg-weights / --tip-weights (issue 20): the files given are the ones the pipeline loads.
@pytest.fixture
def recorded_weights(monkeypatch):
    """The weight paths the pipeline's segmenter and detector are built from."""
    pytest.importorskip("ultralytics")
    import kvd.perception.segmentation as seg_pkg
    import kvd.perception.tip as tip_pkg

    seen: dict[str, list] = {"seg": [], "tip": []}
    real_seg, real_tip = seg_pkg.VesselSegmenter, tip_pkg.YoloTipDetector

    class Seg(real_seg):
        def __init__(self, weights=None, *a, **k):
            seen["seg"].append(weights)
            super().__init__(weights, *a, **k)

    class Tip(real_tip):
        def __init__(self, weights=None, *a, **k):
            seen["tip"].append(weights)
            super().__init__(weights, *a, **k)

    monkeypatch.setattr(seg_pkg, "VesselSegmenter", Seg, raising=False)
    monkeypatch.setattr(tip_pkg, "YoloTipDetector", Tip, raising=False)
    return seen


def test_seg_and_tip_weights_reach_the_pipeline(policy_dir, tmp_path, recorded_weights, capsys):
    import shutil

    from kvd.perception.weights import SHIPPED_SEG_WEIGHTS, SHIPPED_TIP_WEIGHTS

    seg, tip = tmp_path / "my_seg.pt", tmp_path / "my_tip.pt"
    shutil.copyfile(SHIPPED_SEG_WEIGHTS, seg)
    shutil.copyfile(SHIPPED_TIP_WEIGHTS, tip)
    small = ["--width-px", "1224", "--height-px", "1024", "--max-steps", "1"]
    rc = main(
        [
            "run",
            "--policy",
            str(policy_dir / "nav_LCA.pt"),
            "--target",
            "LCA",
            "--seg-weights",
            str(seg),
            "--tip-weights",
            str(tip),
            "--no-frames",
            "--out",
            str(tmp_path / "run"),
            *small,
        ]
    )
    assert rc in (0, 1), capsys.readouterr().out
    assert [str(p) for p in recorded_weights["seg"]] == [str(seg)]
    assert [str(p) for p in recorded_weights["tip"]] == [str(tip)]
    assert f"FR-UNet {seg} (option)" in capsys.readouterr().out
    recorded_weights["seg"].clear()
    recorded_weights["tip"].clear()
    rc = main(
        [
            "demo",
            "--policy-dir",
            str(policy_dir),
            "--target",
            "LCA",
            "--quiet",
            "--seg-weights",
            str(seg),
            "--tip-weights",
            str(tip),
            "--out",
            str(tmp_path / "demo"),
            *small,
        ]
    )
    assert rc in (0, 1)
    assert [str(p) for p in recorded_weights["seg"]] == [str(seg)]
    assert [str(p) for p in recorded_weights["tip"]] == [str(tip)]
    assert (
        main(
            [
                "demo",
                "--policy-dir",
                str(policy_dir),
                "--target",
                "LCA",
                "--tip-weights",
                str(tmp_path / "none.pt"),
                *small,
            ]
        )
        == 2
    )
