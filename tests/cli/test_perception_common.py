"""The pieces ``kvd perception`` train-seg / eval-seg / train-tip / eval-tip share
(``kvd.cli.perception_common``), and the labelled fine-tuning flow through them."""

from __future__ import annotations

import argparse
import json

import pytest

from kvd.cli import perception_common as shared
from kvd.cli.main import build_parser, main
from tests.cli.test_perception_cli import labelled  # noqa: F401  (the labelled-folder fixture)


def _sub(argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def test_with_device_passes_the_resolved_device_or_exits_2_in_one_line(capsys):
    seen = []

    @shared.with_device("train-x")
    def command(args, device):
        seen.append(device)
        return 0

    assert command(argparse.Namespace(device="cpu")) == 0 and seen == ["cpu"]
    assert command(argparse.Namespace(device="tpu")) == 2 and seen == ["cpu"]
    err = capsys.readouterr().err.strip()
    assert err.startswith("kvd perception train-x: --device") and "\n" not in err


def test_both_training_commands_share_the_labelled_options():
    for cmd in ("train-seg", "train-tip"):
        args = _sub(["perception", cmd])
        assert (args.init, args.val_fraction, args.mix_sim, args.skip_invalid) == (
            "shipped",
            0.2,
            0.0,
            False,
        )
        assert str(args.out) == f"runs/{cmd.split('-')[1]}"
        args = _sub(["perception", cmd, "--from", "scratch", "--epochs", "3", "--seed", "2"])
        assert shared.labelled_fields(args, epochs=99) == {
            "init": "scratch",
            "epochs": 3,
            "val_fraction": 0.2,
            "mix_sim": 0.0,
            "seed": 2,
        }
        assert shared.labelled_fields(_sub(["perception", cmd]), epochs=7)["epochs"] == 7
    for cmd in ("eval-seg", "eval-tip"):
        assert _sub(["perception", cmd, "--skip-invalid"]).skip_invalid is True


def test_load_labels_names_the_missing_option(tmp_path):
    for cmd, kind, option in (("train-seg", "mask", "--masks"), ("train-tip", "tip", "--labels")):
        args = _sub(["perception", cmd, "--images", str(tmp_path)])
        with pytest.raises(SystemExit, match=f"needs {option} "):
            shared.load_labels(kind, args, tmp_path)


def test_or_exit_and_run_labelled_turn_errors_into_one_line_and_split_the_frames(capsys):
    def bad():
        raise ValueError("epochs must be >= 1")

    with pytest.raises(SystemExit, match="^kvd perception train-x: epochs must be >= 1$"):
        shared.or_exit("train-x", bad)
    with pytest.raises(FileNotFoundError):  # not in the errors given: not swallowed
        shared.or_exit("train-x", lambda: open("/no/such/file"))

    config = argparse.Namespace(val_fraction=0.25, seed=0)
    got = {}

    def finetune(train, val):
        got.update(train=train, val=val)
        return {"weights": "w.pt"}

    items = list(range(8))
    assert shared.run_labelled("train-x", config, items, finetune) == {"weights": "w.pt"}
    assert "6 frames for training, 2 held out" in capsys.readouterr().out
    assert sorted(got["train"] + got["val"]) == items and not set(got["train"]) & set(got["val"])

    def refused(train, val):
        raise FileNotFoundError("no such weights")

    with pytest.raises(SystemExit, match="train-x: no such weights"):
        shared.run_labelled("train-x", config, items, refused, (FileNotFoundError,))


def test_figures_are_printed_and_written_as_json(tmp_path, capsys):
    figures = {"a": 1.23456, "b": 2.0, "n": 3.0}
    shared.print_figures(figures, ("b", "missing", "a"), ".3g")
    assert capsys.readouterr().out.splitlines() == ["b: 2", "a: 1.23"]
    shared.print_figures(figures)
    assert capsys.readouterr().out.splitlines() == ["a: 1.2346", "b: 2.0000", "n: 3.0000"]
    path = tmp_path / "sub" / "eval.json"
    shared.write_figures(path, figures)
    assert json.loads(path.read_text()) == figures and capsys.readouterr().out == f"wrote {path}\n"
    shared.write_figures(None, figures)
    assert capsys.readouterr().out == ""


def test_train_seg_then_eval_seg_on_a_labelled_folder(labelled, tmp_path, capsys):  # noqa: F811
    pytest.importorskip("torch")
    images = labelled / "images"
    out = tmp_path / "seg"
    labelled = ["--images", str(images), "--masks", str(labelled / "masks")]
    tiny = ["--from", "scratch", "--epochs", "1", "--iterations", "2", "--patch", "32"]
    tiny += ["--base-channels", "4", "--working-width", "64", "--val-fraction", "0.34"]
    assert main(["perception", "train-seg", *labelled, *tiny, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 frames for training, 1 held out" in printed
    assert "train_loss_before:" in printed and "seg_dice:" in printed
    assert f"wrote {out / 'frunet.pt'}, {out / 'frunet.md'} and {out / 'eval.json'}" in printed
    assert json.loads((out / "eval.json").read_text())["n_val"] == 1

    report = tmp_path / "figures.json"
    rc = main(
        ["perception", "eval-seg", *labelled, "--weights", str(out / "frunet.pt")]
        + [
            "--json",
            str(report),
        ]
    )
    printed = capsys.readouterr().out
    assert rc == 0 and f"weights: {out / 'frunet.pt'}" in printed and "n_frames: 3.0000" in printed
    assert json.loads(report.read_text())["n_frames"] == 3.0

    with pytest.raises(SystemExit, match="train-seg: --from nope.pt: no such weights file"):
        main(["perception", "train-seg", *labelled, "--from", "nope.pt", "--out", str(out)])
