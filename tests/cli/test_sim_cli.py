"""``kvd sim demo`` writes its trajectory plot and its video."""

import cv2
import numpy as np

from kvd.cli.main import main


def test_sim_demo_writes_png_and_mp4(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["sim", "demo", "--out", str(out), "--width-px", "306", "--height-px", "256"])
    text = capsys.readouterr().out
    assert rc == 0, text
    for target in ("LSA", "LCA", "BCA"):
        assert f"{target}: reached" in text
    png, mp4 = out / "trajectories.png", out / "sim_demo.mp4"
    assert str(png) in text and str(mp4) in text
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 100 and img.std() > 5
    cap = cv2.VideoCapture(str(mp4))
    ok, frame = cap.read()
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert ok and frame.shape[1] == 306 and n > 20


def test_sim_demo_gif_on_a_random_phantom(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "demo"
    rc = main(
        ["sim", "demo", "--out", str(out), "--phantom", "random:3", "--gif"]
        + ["--width-px", "160", "--height-px", "128", "--max-steps", "60"]
    )
    assert rc in (0, 1)  # 1: a target was missed within 60 moves; the files are written anyway
    gif = Image.open(out / "sim_demo.gif")
    assert gif.n_frames > 10
    frames = [np.asarray(gif.convert("L"))]
    gif.seek(gif.n_frames - 1)
    frames.append(np.asarray(gif.convert("L")))
    assert not np.array_equal(*frames)  # the wire moved
    assert (out / "trajectories.png").stat().st_size > 1000
