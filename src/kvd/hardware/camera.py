"""Camera frame sources (OpenCV live capture, folder/video replay) and mm-per-px calibration helpers."""

from __future__ import annotations

import abc
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kvd import atomic
from kvd.hardware.base import logger
from kvd.hardware.errors import (
    EndOfReplayError,
    FrameTimeoutError,
    HardwareError,
    PortNotFoundError,
)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
CAMERA_KINDS = ("opencv", "replay", "none")


def to_mono8(frame: np.ndarray) -> np.ndarray:
    """Any OpenCV frame (BGR, BGRA, 16-bit mono, float) -> contiguous mono uint8 like the sim camera."""
    if frame.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        frame = frame[..., 0] if frame.shape[2] == 1 else cv2.cvtColor(frame, code)
    if frame.dtype == np.uint16:
        frame = (frame >> 8).astype(np.uint8)
    elif frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame)


@dataclass(frozen=True)
class BenchCameraConfig:
    """Which camera feeds the bench and how.

    Attributes:
        kind: ``"opencv"`` (live VideoCapture), ``"replay"`` (folder or video file) or ``"none"``.
        device: OpenCV device index or URL / GStreamer pipeline (kind ``opencv``).
        path: Folder of frames or a video file (kind ``replay``).
        loop: Replay: start again after the last frame instead of raising.
        width_px: Requested capture width (None: the driver's default).
        height_px: Requested capture height.
        exposure: Exposure value passed to ``CAP_PROP_EXPOSURE`` where the backend allows.
        gain: Gain passed to ``CAP_PROP_GAIN`` where the backend allows.
        frame_timeout_s: Longest wait for a new frame.
        record_dir: Save every captured frame here as PNG (replayable with kind ``replay``).
    """

    kind: str = "opencv"
    device: int | str = 0
    path: str | None = None
    loop: bool = False
    width_px: int | None = None
    height_px: int | None = None
    exposure: float | None = None
    gain: float | None = None
    frame_timeout_s: float = 1.0
    record_dir: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in CAMERA_KINDS:
            raise ValueError(
                f"BenchCameraConfig.kind must be one of {CAMERA_KINDS}, got {self.kind!r}"
            )
        if self.kind == "replay" and not self.path:
            raise ValueError("BenchCameraConfig.path is required when kind is 'replay'")
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if value is not None and not 1 <= value <= 100_000:
                raise ValueError(
                    f"BenchCameraConfig.{name} must be in [1, 100000] or null, got {value}"
                )
        if not (math.isfinite(self.frame_timeout_s) and 0 < self.frame_timeout_s <= 600):
            raise ValueError(
                f"BenchCameraConfig.frame_timeout_s must be in (0, 600], got {self.frame_timeout_s!r}"
            )


class FrameSource(abc.ABC):
    """A camera: connect, read mono uint8 frames, disconnect; also a context manager."""

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the device or file."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Release the device or file."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether :meth:`read` may be called."""

    @abc.abstractmethod
    def read(self) -> np.ndarray:
        """The next mono uint8 frame (H, W).

        Raises:
            FrameTimeoutError: No frame in time (live sources).
            EndOfReplayError: A non-looping replay has no more frames.
        """

    def __enter__(self) -> FrameSource:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()


class OpenCVFrameSource(FrameSource):
    """Live frames from ``cv2.VideoCapture`` (USB, or GigE through a driver OpenCV can open).

    A background thread grabs continuously and keeps the latest frame, so :meth:`read` returns
    a fresh frame (not one stale in the driver's queue) and can time out instead of blocking.

    Args:
        config: Device, resolution, exposure, gain and frame timeout.
    """

    def __init__(self, config: BenchCameraConfig) -> None:
        self.config = config
        self.applied: dict[str, bool] = {}
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._frame: np.ndarray | None = None
        self._frame_id = 0
        self._read_id = 0

    def connect(self) -> None:
        """Open the device, apply the settings the backend accepts, start grabbing.

        Raises:
            PortNotFoundError: OpenCV cannot open the device.
        """
        cfg = self.config
        cap = cv2.VideoCapture(cfg.device)
        if not cap.isOpened():
            raise PortNotFoundError(f"OpenCV cannot open camera {cfg.device!r}")
        for name, prop, value in (
            ("width_px", cv2.CAP_PROP_FRAME_WIDTH, cfg.width_px),
            ("height_px", cv2.CAP_PROP_FRAME_HEIGHT, cfg.height_px),
            ("exposure", cv2.CAP_PROP_EXPOSURE, cfg.exposure),
            ("gain", cv2.CAP_PROP_GAIN, cfg.gain),
        ):
            if value is None:
                continue
            ok = bool(cap.set(prop, float(value)))
            self.applied[name] = ok
            if not ok:
                logger.warning("camera backend ignored %s = %s", name, value)
        self._cap = cap
        self._stop.clear()
        self._thread = threading.Thread(target=self._grab_loop, name="kvd-camera", daemon=True)
        self._thread.start()

    def _grab_loop(self) -> None:
        assert self._cap is not None
        while not self._stop.is_set():
            ok, frame = self._cap.read()
            if not ok or frame is None:
                time.sleep(0.005)  # device hiccup or end of a file: keep waiting, read() times out
                continue
            mono = to_mono8(frame)
            with self._cond:
                self._frame = mono
                self._frame_id += 1
                self._cond.notify_all()

    def disconnect(self) -> None:
        """Stop grabbing and release the device."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def is_connected(self) -> bool:
        return self._cap is not None

    def settings(self) -> dict[str, float | bool]:
        """What the backend reports now (exposure, gain, frame size) and which of the
        configured settings it accepted; stored in recording manifests."""
        if self._cap is None:
            return {}
        out: dict[str, float | bool] = {
            name: float(self._cap.get(prop))
            for name, prop in (
                ("exposure", cv2.CAP_PROP_EXPOSURE),
                ("gain", cv2.CAP_PROP_GAIN),
                ("width_px", cv2.CAP_PROP_FRAME_WIDTH),
                ("height_px", cv2.CAP_PROP_FRAME_HEIGHT),
            )
        }
        out.update({f"{k}_applied": v for k, v in self.applied.items()})
        return out

    def read(self) -> np.ndarray:
        """A frame newer than the last one returned, within ``frame_timeout_s``."""
        if self._cap is None:
            raise HardwareError("camera is not connected: call connect() first")
        with self._cond:
            got = self._cond.wait_for(
                lambda: self._frame_id > self._read_id, timeout=self.config.frame_timeout_s
            )
            if not got or self._frame is None:
                raise FrameTimeoutError(
                    f"no frame from camera {self.config.device!r} within {self.config.frame_timeout_s} s"
                )
            self._read_id = self._frame_id
            return self._frame.copy()


class ReplayFrameSource(FrameSource):
    """Frames of a recorded session, in order: a folder of images (sorted by name) or a video file.

    Args:
        path: Folder or video file.
        loop: Start again after the last frame instead of raising :class:`EndOfReplayError`.
    """

    def __init__(self, path: str | Path, loop: bool = False) -> None:
        self.path = Path(path)
        self.loop = loop
        self._files: list[Path] = []
        self._video: cv2.VideoCapture | None = None
        self._index = 0
        self._connected = False

    def connect(self) -> None:
        """Index the folder or open the video.

        Raises:
            PortNotFoundError: The path does not exist, holds no frames, or cannot be decoded.
        """
        if self.path.is_dir():
            self._files = sorted(
                p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
            )
            if not self._files:
                raise PortNotFoundError(
                    f"replay folder {self.path} holds no {IMAGE_SUFFIXES} frames"
                )
        elif self.path.is_file():
            self._video = cv2.VideoCapture(str(self.path))
            if not self._video.isOpened():
                raise PortNotFoundError(f"OpenCV cannot decode video {self.path}")
        else:
            raise PortNotFoundError(f"replay source {self.path} does not exist")
        self._index = 0
        self._connected = True

    def disconnect(self) -> None:
        """Release the video (a folder needs nothing)."""
        if self._video is not None:
            self._video.release()
            self._video = None
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def __len__(self) -> int:
        """Number of frames of a folder replay (videos: the container's frame count)."""
        if self._video is not None:
            return int(self._video.get(cv2.CAP_PROP_FRAME_COUNT))
        return len(self._files)

    def read(self) -> np.ndarray:
        """The next frame of the recording."""
        if not self._connected:
            raise HardwareError("replay source is not connected: call connect() first")
        if self._video is not None:
            ok, frame = self._video.read()
            if not ok and self.loop and self._index > 0:
                self._video.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, frame = self._video.read()
            if not ok:
                raise EndOfReplayError(f"replay {self.path} ended after {self._index} frames")
            self._index += 1
            return to_mono8(frame)
        if self._index >= len(self._files):
            if not self.loop:
                raise EndOfReplayError(f"replay {self.path} ended after {self._index} frames")
            self._index = 0
        file = self._files[self._index]
        self._index += 1
        image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise HardwareError(f"cannot decode replay frame {file}")
        return to_mono8(image)


class FrameRecorder:
    """Writes frames as ``frame_000000.png`` ... so a session can be replayed by :class:`ReplayFrameSource`."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.count = len(list(self.folder.glob("frame_*.png")))

    def write(self, frame: np.ndarray) -> Path:
        """Save one frame; returns its path."""
        path = self.folder / f"frame_{self.count:06d}.png"
        ok, png = cv2.imencode(".png", frame)
        if not ok:
            raise HardwareError(f"cannot encode frame {path}")
        # A replay source reads the frames back: never a half-written one under its name.
        atomic.write_bytes(path, png.tobytes(), fsync=False)
        self.count += 1
        return path


def open_frame_source(config: BenchCameraConfig) -> FrameSource | None:
    """The frame source a config describes (None for kind ``none``), not yet connected."""
    if config.kind == "opencv":
        return OpenCVFrameSource(config)
    if config.kind == "replay":
        assert config.path is not None
        return ReplayFrameSource(config.path, loop=config.loop)
    return None


# -- mm per px --------------------------------------------------------------------------------
def mm_per_px_from_points(
    p0_px: tuple[float, float], p1_px: tuple[float, float], distance_mm: float
) -> float:
    """Scale from two image points a known distance apart (e.g. two ruler marks).

    Args:
        p0_px: First point (u, v).
        p1_px: Second point (u, v).
        distance_mm: Their distance on the phantom plane, > 0.
    """
    if not (math.isfinite(distance_mm) and distance_mm > 0):
        raise ValueError(f"distance_mm must be > 0, got {distance_mm!r}")
    d_px = math.dist(p0_px, p1_px)
    if d_px < 1.0:
        raise ValueError(f"the two points are {d_px:.2f} px apart; pick points at least 1 px apart")
    return distance_mm / d_px


def mm_per_px_from_checkerboard(
    image: np.ndarray, inner_corners: tuple[int, int], square_mm: float
) -> tuple[float, float]:
    """Scale from a checkerboard of known square size lying on the phantom plane.

    Uses OpenCV's corner detector with sub-pixel refinement and the mean spacing of adjacent
    corners along rows and columns.

    Args:
        image: Mono uint8 frame showing the whole board.
        inner_corners: Inner corners per row and per column, e.g. (9, 6).
        square_mm: Side of one square, > 0.

    Returns:
        (mm_per_px, relative spread of the corner spacings) - a spread above a few percent means
        the board is tilted or the lens distorts.

    Raises:
        HardwareError: The board was not found.
    """
    if not (math.isfinite(square_mm) and square_mm > 0):
        raise ValueError(f"square_mm must be > 0, got {square_mm!r}")
    gray = to_mono8(image)
    found, corners = cv2.findChessboardCorners(gray, inner_corners)
    if not found:
        raise HardwareError(
            f"no {inner_corners[0]}x{inner_corners[1]} checkerboard found in the image"
        )
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    refined = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)
    grid = np.asarray(refined).reshape(inner_corners[1], inner_corners[0], 2)
    spacings = np.concatenate(
        [
            np.linalg.norm(np.diff(grid, axis=1), axis=-1).ravel(),
            np.linalg.norm(np.diff(grid, axis=0), axis=-1).ravel(),
        ]
    )
    mean_px = float(spacings.mean())
    return square_mm / mean_px, float(spacings.std() / mean_px)


def mm_per_px_from_circle(image: np.ndarray, diameter_mm: float) -> float:
    """Scale from the largest dark-on-light or light-on-dark disc marker of known diameter.

    Otsu threshold, largest contour, equivalent diameter from its area (robust to a ragged
    outline).
    """
    if not (math.isfinite(diameter_mm) and diameter_mm > 0):
        raise ValueError(f"diameter_mm must be > 0, got {diameter_mm!r}")
    gray = to_mono8(image)
    _, binary = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # The marker is the minority class; flip so it is white.
    if np.count_nonzero(binary) > binary.size / 2:
        binary = 255 - binary
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise HardwareError("no circular marker found in the image")
    area = max(cv2.contourArea(c) for c in contours)
    if area < 10:
        raise HardwareError(f"largest marker is only {area:.0f} px^2; too small to calibrate")
    return diameter_mm / (2.0 * math.sqrt(area / math.pi))
