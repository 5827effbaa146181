"""``kvd console`` refuses bad options in one line, before anything starts."""

from __future__ import annotations

import pytest

from kvd.cli.main import main


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--emulate"], "--emulate belongs to --platform bench"),
        (["--platform", "bench", "--tip", "oracle"], "need the simulator"),
        (["--seed", "20000"], "--seed must be in [0, 10000)"),
        (["--policy", "no/such/policy.pt"], "no such file or folder"),
        (["--platform", "bench"], "needs --config"),
        (["--jog-mm", "0"], "jog_translation_mm"),
    ],
)
def test_bad_options_are_one_line_errors(argv, words, capsys, tmp_path):
    assert main(["console", "--out", str(tmp_path), "--port", "0", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("kvd console:") and words in err and "\n" not in err
