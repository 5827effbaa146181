"""Recording camera frames for labelling: lossless PNGs and a manifest (time, exposure, calibration).

The folder a recording writes is what the labelling and fine-tuning commands read:
``frame_000000.png ...``, ``manifest.jsonl`` (one line per frame, appended as it is written,
so an interrupted recording loses nothing) and ``manifest.json`` (the whole recording:
camera settings, calibration and the frame list; rewritten at the end, also on Ctrl-C).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kvd import atomic
from kvd.hardware.camera import FrameSource
from kvd.hardware.errors import EndOfReplayError, HardwareError
from kvd.platform import Calibration

MANIFEST_FORMAT = "kvd-recording"
MANIFEST_VERSION = 1


@dataclass(frozen=True)
class RecordConfig:
    """When to stop and how often to keep a frame.

    Attributes:
        frames: Stop after this many saved frames (None: no frame limit).
        duration_s: Stop after this long (None: no time limit). One of the two is needed.
        every_s: Keep at most one frame per this many seconds (0: every frame read).
    """

    frames: int | None = None
    duration_s: float | None = None
    every_s: float = 0.0

    def __post_init__(self) -> None:
        if self.frames is None and self.duration_s is None:
            raise ValueError("RecordConfig needs frames or duration_s (when to stop)")
        if self.frames is not None and not 1 <= self.frames <= 10_000_000:
            raise ValueError(f"RecordConfig.frames must be in [1, 1e7], got {self.frames}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise ValueError(f"RecordConfig.duration_s must be > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.every_s) and 0 <= self.every_s <= 3600):
            raise ValueError(f"RecordConfig.every_s must be in [0, 3600], got {self.every_s!r}")


@dataclass
class RecordingSummary:
    """What a recording wrote."""

    folder: Path
    frames: int
    seconds: float
    stopped: str
    files: list[str] = field(default_factory=list)


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def calibration_dict(calibration: Calibration | None) -> dict[str, Any] | None:
    """A calibration as JSON (None stays None)."""
    if calibration is None:
        return None
    return {
        "mm_per_px": float(calibration.mm_per_px),
        "origin_mm": [float(v) for v in calibration.origin_mm],
        "width_px": int(calibration.width_px),
        "height_px": int(calibration.height_px),
    }


class FrameRecording:
    """A recording folder being written; a context manager that finalizes the manifest.

    Numbering continues after frames already in the folder (a second session appends).

    Args:
        folder: Output folder (created).
        calibration: The camera calibration to store (mm per px, image frame).
        camera: Camera settings to store (kind, device, exposure, gain ...).
        note: Free text (e.g. the command line).
    """

    def __init__(
        self,
        folder: str | Path,
        calibration: Calibration | None = None,
        camera: dict[str, Any] | None = None,
        note: str = "",
    ) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.calibration = calibration
        self.camera = dict(camera or {})
        self.note = note
        self._lines = self.folder / "manifest.jsonl"
        self.entries: list[dict[str, Any]] = []
        if self._lines.exists():
            for line in self._lines.read_text(encoding="utf-8").splitlines():
                if line.strip():
                    self.entries.append(json.loads(line))
        existing = sorted(self.folder.glob("frame_*.png"))
        self.count = max(len(existing), len(self.entries))
        self.started = _utc_now()
        self._t0 = time.monotonic()

    def write(self, frame: np.ndarray, time_s: float | None = None, **extra: Any) -> dict[str, Any]:
        """Save one frame as PNG and append its manifest line; returns the line."""
        frame = np.asarray(frame)
        if frame.ndim != 2 or frame.dtype not in (np.uint8, np.uint16):
            raise ValueError(
                f"frame must be mono uint8/uint16 (H, W), got {frame.dtype} {frame.shape}"
            )
        name = f"frame_{self.count:06d}.png"
        ok, png = cv2.imencode(".png", frame)
        if not ok:
            raise HardwareError(f"cannot encode frame {self.folder / name} as PNG")
        atomic.write_bytes(self.folder / name, png.tobytes())  # never half a frame on disk
        entry = {
            "file": name,
            "index": self.count,
            "time_s": round(time.monotonic() - self._t0 if time_s is None else time_s, 4),
            "utc": _utc_now(),
            "width_px": int(frame.shape[1]),
            "height_px": int(frame.shape[0]),
            "mean_gray": round(float(frame.mean()), 2),
            **extra,
        }
        with self._lines.open("a", encoding="utf-8") as f:
            f.write(json.dumps(entry) + "\n")
        self.entries.append(entry)
        self.count += 1
        return entry

    def finalize(self) -> Path:
        """Write ``manifest.json`` (atomically) from everything recorded so far."""
        data = {
            "format": MANIFEST_FORMAT,
            "version": MANIFEST_VERSION,
            "updated": _utc_now(),
            "note": self.note,
            "camera": self.camera,
            "calibration": calibration_dict(self.calibration),
            "frames": self.entries,
        }
        return atomic.write_json(self.folder / "manifest.json", data, indent=1)

    def __enter__(self) -> FrameRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finalize()


def read_manifest(folder: str | Path) -> dict[str, Any] | None:
    """A recording's ``manifest.json`` (None when the folder has none)."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text(encoding="utf-8"))


def record(
    source: FrameSource,
    out_dir: str | Path,
    config: RecordConfig,
    *,
    calibration: Calibration | None = None,
    camera: dict[str, Any] | None = None,
    note: str = "",
    between: Callable[[int], None] | None = None,
    progress: bool = True,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> RecordingSummary:
    """Read frames from ``source`` and save them until ``config`` says stop.

    Stops at ``config.frames`` saved frames, after ``config.duration_s``, at the end of a
    non-looping replay, or on Ctrl-C (the manifest is written in every case).

    Args:
        source: The camera (connected here if it is not).
        out_dir: Recording folder.
        config: When to stop, how often to keep a frame.
        calibration: Stored in the manifest.
        camera: Camera settings stored in the manifest (the source's own ``settings()``
            are added when it has them).
        note: Stored in the manifest.
        between: Called with the frame count after each saved frame (e.g. to move an
            emulated wire).
        progress: tqdm bar.
        clock: Monotonic seconds (tests pass a fake).
        sleep: Waits for ``every_s`` (tests pass a fake).
    """
    if not source.is_connected:
        source.connect()
    meta = dict(camera or {})
    settings = getattr(source, "settings", None)
    if callable(settings):
        meta["read_back"] = settings()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.frames, desc="record", unit="frame")
    t0 = clock()
    saved: list[str] = []
    stopped = "frames"
    with FrameRecording(out_dir, calibration, meta, note) as rec:
        next_due = t0
        try:
            while config.frames is None or len(saved) < config.frames:
                now = clock()
                if config.duration_s is not None and now - t0 >= config.duration_s:
                    stopped = "duration"
                    break
                if now < next_due:
                    sleep(min(next_due - now, 0.5))
                    continue
                try:
                    frame = source.read()
                except EndOfReplayError:
                    stopped = "end of replay"
                    break
                entry = rec.write(frame, time_s=clock() - t0)
                saved.append(entry["file"])
                next_due = max(next_due + config.every_s, clock()) if config.every_s else now
                if bar is not None:
                    bar.update(1)
                if between is not None:
                    between(len(saved))
        except KeyboardInterrupt:
            stopped = "interrupted"
        finally:
            if bar is not None:
                bar.close()
    return RecordingSummary(Path(out_dir), len(saved), clock() - t0, stopped, saved)


def camera_settings_dict(config: Any) -> dict[str, Any]:
    """The camera section of a bench config as JSON (exposure, gain, size, device or path)."""
    if hasattr(config, "__dataclass_fields__"):
        return {k: v for k, v in asdict(config).items() if k != "record_dir"}
    return dict(config)
