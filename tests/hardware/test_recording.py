"""`kvd bench record`: frames and manifest from the replay camera source (and the emulated bench)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from kvd.cli.main import main
from kvd.hardware.camera import BenchCameraConfig, ReplayFrameSource
from kvd.hardware.config import BenchConfig, CalibrationConfig, save_bench_config
from kvd.hardware.recording import FrameRecording, RecordConfig, read_manifest, record
from kvd.platform import Calibration


@pytest.fixture
def session(tmp_path):
    """A recorded session of 5 distinct frames (what a replay camera plays)."""
    folder = tmp_path / "session"
    folder.mkdir()
    frames = []
    for i in range(5):
        f = np.full((48, 64), 40 * i, np.uint8)
        f[i, i] = 255
        cv2.imwrite(str(folder / f"img_{i:02d}.png"), f)
        frames.append(f)
    return folder, frames


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += dt


def test_record_from_replay_writes_lossless_frames_and_a_manifest(session, tmp_path):
    folder, frames = session
    cal = Calibration(0.1, (1.0, 2.0), 64, 48)
    s = record(
        ReplayFrameSource(folder),
        tmp_path / "rec",
        RecordConfig(frames=3),
        calibration=cal,
        camera={"kind": "replay", "exposure": 5000.0},
        progress=False,
    )
    assert s.frames == 3 and s.stopped == "frames"
    pngs = sorted((tmp_path / "rec").glob("frame_*.png"))
    assert [p.name for p in pngs] == ["frame_000000.png", "frame_000001.png", "frame_000002.png"]
    for p, f in zip(pngs, frames, strict=False):
        assert np.array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), f)  # lossless
    m = read_manifest(tmp_path / "rec")
    assert m["format"] == "kvd-recording" and m["calibration"]["mm_per_px"] == 0.1
    assert m["calibration"]["origin_mm"] == [1.0, 2.0] and m["camera"]["exposure"] == 5000.0
    assert [e["file"] for e in m["frames"]] == [p.name for p in pngs]
    times = [e["time_s"] for e in m["frames"]]
    assert times == sorted(times) and all("utc" in e for e in m["frames"])
    lines = (tmp_path / "rec" / "manifest.jsonl").read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[0])["width_px"] == 64


def test_record_stops_at_the_end_of_a_replay_and_appends(session, tmp_path):
    folder, _ = session
    out = tmp_path / "rec"
    s = record(ReplayFrameSource(folder), out, RecordConfig(frames=10), progress=False)
    assert s.frames == 5 and s.stopped == "end of replay"
    s = record(ReplayFrameSource(folder), out, RecordConfig(frames=2), progress=False)
    assert s.files == ["frame_000005.png", "frame_000006.png"]  # a second session appends
    assert len(read_manifest(out)["frames"]) == 7


def test_every_s_and_duration_s_pace_the_recording(session, tmp_path):
    folder, _ = session
    clock = FakeClock()
    src = ReplayFrameSource(folder, loop=True)
    s = record(
        src,
        tmp_path / "rec",
        RecordConfig(duration_s=10.0, every_s=3.0),
        progress=False,
        clock=clock,
        sleep=clock.sleep,
    )
    assert s.stopped == "duration" and s.frames == 4  # t = 0, 3, 6, 9
    times = [e["time_s"] for e in read_manifest(tmp_path / "rec")["frames"]]
    np.testing.assert_allclose(times, [0.0, 3.0, 6.0, 9.0])
    with pytest.raises(ValueError, match="frames or duration_s"):
        RecordConfig()


def test_an_interrupted_recording_keeps_its_manifest(session, tmp_path):
    folder, _ = session

    def interrupt(n):
        if n == 2:
            raise KeyboardInterrupt

    s = record(
        ReplayFrameSource(folder),
        tmp_path / "rec",
        RecordConfig(frames=5),
        between=interrupt,
        progress=False,
    )
    assert s.stopped == "interrupted" and s.frames == 2
    assert len(read_manifest(tmp_path / "rec")["frames"]) == 2


def test_bench_record_command_against_the_replay_camera(session, tmp_path, capsys):
    folder, _ = session
    cfg = BenchConfig(
        camera=BenchCameraConfig(kind="replay", path=str(folder)),
        calibration=CalibrationConfig(mm_per_px=0.2, width_px=64, height_px=48),
    )
    yaml = save_bench_config(cfg, tmp_path / "bench.yaml")
    out = tmp_path / "rec"
    assert main(["bench", "record", "--config", str(yaml), "--out", str(out), "--frames", "4"]) == 0
    assert "recorded 4 frames" in capsys.readouterr().out
    m = read_manifest(out)
    assert len(m["frames"]) == 4 and m["calibration"]["mm_per_px"] == 0.2
    assert m["camera"]["kind"] == "replay" and m["camera"]["path"] == str(folder)
    # the folder is what the labelling commands read: its scale comes from the manifest
    from kvd.perception.labels import folder_mm_per_px

    assert folder_mm_per_px(out) == 0.2
    assert main(["bench", "record", "--out", str(out), "--frames", "1"]) == 2  # no config


def test_bench_record_on_the_emulated_bench_moves_the_wire(tmp_path):
    out = tmp_path / "emu"
    rc = main(
        [
            "bench",
            "record",
            "--emulate",
            "--appearance",
            "foreign",
            "--out",
            str(out),
            "--frames",
            "2",
        ]
    )
    assert rc == 0
    a, b = (cv2.imread(str(out / f"frame_00000{i}.png"), 0) for i in range(2))
    assert a.shape == (2048, 2448) and not np.array_equal(a, b)
    assert read_manifest(out)["camera"]["appearance"] == "foreign"


def test_frame_recording_refuses_colour_frames(tmp_path):
    with FrameRecording(tmp_path) as rec, pytest.raises(ValueError, match="mono"):
        rec.write(np.zeros((4, 4, 3), np.uint8))
