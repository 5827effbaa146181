"""`kvd knowledge` on a simulated frame with the oracle segmenter and tip."""

from __future__ import annotations

import cv2

from kvd.cli.main import main


def test_knowledge_writes_picture_and_bda_beats_astar(tmp_path, capsys):
    rc = main(
        [
            "knowledge", "arch-I", "--target", "LCA", "--segmenter", "oracle",
            "--tip", "oracle", "--insert-mm", "20", "--out", str(tmp_path),
        ]
    )  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    picture = tmp_path / "knowledge_arch-I_LCA.png"
    assert picture.exists() and cv2.imread(str(picture)) is not None
    means = {}
    for line in out.splitlines():
        if line.startswith(("bda-star:", "a-star:")):
            label = line.split(":")[0]
            means[label] = float(line.split("boundary distance mean ")[1].split(" px")[0])
    assert means["bda-star"] > means["a-star"]


def test_knowledge_image_needs_target(tmp_path, capsys):
    import numpy as np
    import pytest

    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.full((64, 64), 200, np.uint8))
    with pytest.raises(SystemExit, match="target-px"):
        main(["knowledge", str(image), "--out", str(tmp_path)])
