"""Frame sources (OpenCV on a video file, folder/video replay) and the mm-per-px helpers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from kvd.hardware.camera import (
    BenchCameraConfig,
    FrameRecorder,
    OpenCVFrameSource,
    ReplayFrameSource,
    mm_per_px_from_checkerboard,
    mm_per_px_from_circle,
    mm_per_px_from_points,
    to_mono8,
)
from kvd.hardware.errors import EndOfReplayError, FrameTimeoutError, PortNotFoundError


def _frames(n=4, h=48, w=64):
    return [np.full((h, w), 30 * (i + 1), np.uint8) for i in range(n)]


def _write_video(path, frames):
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, frames[0].shape[::-1]
    )
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()


def test_folder_replay_returns_recorded_frames_in_order(tmp_path):
    recorder = FrameRecorder(tmp_path / "session")
    frames = _frames()
    for f in frames:
        recorder.write(f)
    with ReplayFrameSource(tmp_path / "session") as source:
        assert len(source) == 4
        got = [source.read() for _ in range(4)]
        with pytest.raises(EndOfReplayError):
            source.read()
    for a, b in zip(got, frames, strict=True):
        assert a.dtype == np.uint8 and a.shape == b.shape and np.array_equal(a, b)


def test_looping_replay_starts_over(tmp_path):
    recorder = FrameRecorder(tmp_path)
    for f in _frames(2):
        recorder.write(f)
    with ReplayFrameSource(tmp_path, loop=True) as source:
        values = [int(source.read()[0, 0]) for _ in range(5)]
    assert values == [30, 60, 30, 60, 30]


def test_video_replay_is_mono8(tmp_path):
    _write_video(tmp_path / "s.avi", _frames())
    with ReplayFrameSource(tmp_path / "s.avi") as source:
        first = source.read()
        assert first.ndim == 2 and first.dtype == np.uint8
        assert abs(int(first.mean()) - 30) < 6  # MJPG is lossy
        for _ in range(3):
            source.read()
        with pytest.raises(EndOfReplayError):
            source.read()


def test_missing_replay_source_is_typed(tmp_path):
    with pytest.raises(PortNotFoundError):
        ReplayFrameSource(tmp_path / "nothing").connect()


def test_opencv_source_reads_then_times_out(tmp_path):
    _write_video(tmp_path / "live.avi", _frames(3))
    config = BenchCameraConfig(
        kind="opencv", device=str(tmp_path / "live.avi"), frame_timeout_s=0.3
    )
    with OpenCVFrameSource(config) as camera:
        frame = camera.read()
        assert frame.ndim == 2 and frame.dtype == np.uint8 and frame.shape == (48, 64)
        with pytest.raises(FrameTimeoutError):  # the file ends; no new frame ever comes
            for _ in range(5):
                camera.read()


def test_opencv_source_unknown_device_is_typed(tmp_path):
    config = BenchCameraConfig(kind="opencv", device=str(tmp_path / "no.avi"))
    with pytest.raises(PortNotFoundError):
        OpenCVFrameSource(config).connect()


def test_to_mono8_converts_colour_and_16_bit():
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 1] = 200
    assert to_mono8(bgr).shape == (4, 5) and to_mono8(bgr).max() > 100
    assert to_mono8(np.full((2, 2), 65535, np.uint16)).max() == 255


def test_scale_from_points():
    assert mm_per_px_from_points((10, 10), (110, 10), 50.0) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="distance_mm"):
        mm_per_px_from_points((0, 0), (1, 1), -1.0)


def test_scale_from_checkerboard():
    square_px, cols, rows = 20, 8, 6  # squares; inner corners 7 x 5
    board = np.full(((rows + 2) * square_px, (cols + 2) * square_px), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                y, x = (r + 1) * square_px, (c + 1) * square_px
                board[y : y + square_px, x : x + square_px] = 0
    mm_per_px, spread = mm_per_px_from_checkerboard(board, (cols - 1, rows - 1), square_mm=5.0)
    assert mm_per_px == pytest.approx(5.0 / square_px, rel=0.01)
    assert spread < 0.02


def test_scale_from_circle():
    image = np.full((200, 200), 230, np.uint8)
    cv2.circle(image, (100, 90), 40, 20, -1)
    assert mm_per_px_from_circle(image, diameter_mm=20.0) == pytest.approx(20.0 / 80.0, rel=0.03)


def test_camera_config_validation():
    with pytest.raises(ValueError, match="kind"):
        BenchCameraConfig(kind="gige")
    with pytest.raises(ValueError, match="path"):
        BenchCameraConfig(kind="replay")
