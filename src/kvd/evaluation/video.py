"""Viewing frames of a run: the explicit observation with the tip trail; PNGs, MP4/GIF, live view."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from kvd.config import ExplicitMarks
from kvd.envs.observations import explicit_observation, resize_gray_to_rgb

# Mark radii (px of the viewing frames, ~612 px wide): the encoder's 3 px are too small to see.
TIP_RADIUS_PX, TARGET_RADIUS_PX, PATH_RADIUS_PX = 6.0, 8.0, 2.0
FPS = 2.0


def gui_available(window: str = "kvd") -> bool:
    """Whether a live OpenCV window can open here (a display and a GUI build of OpenCV)."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    import cv2

    try:  # the headless OpenCV build raises here
        cv2.namedWindow(window)
        return True
    except cv2.error:
        return False


def write_video(frames_bgr: list[np.ndarray], path: str | Path, fps: float = FPS) -> Path | None:
    """Write BGR frames as an MP4 (OpenCV ``mp4v``) or, for a ``.gif`` path, a looping GIF.

    Returns:
        The path, or None when no frames were given or no writer could open (warned).
    """
    out = Path(path)
    if not frames_bgr:
        return None
    if out.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.ascontiguousarray(f[:, :, ::-1])) for f in frames_bgr]
        images[0].save(
            out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
        )
        return out
    import cv2

    h, w = frames_bgr[0].shape[:2]
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter.fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        print(f"warning: OpenCV could not open a video writer for {out}", file=sys.stderr)
        return None
    try:
        for f in frames_bgr:
            if f.shape[:2] != (h, w):
                f = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA)
            writer.write(f)
    finally:
        writer.release()
    return out


class FrameRecorder:
    """Draws the explicit observation with the tip trail at viewing size, for a run.

    Args:
        out: Folder for ``frames/step_NNN.png`` and the video; None keeps frames in memory
            only (still drawn when ``keep`` or ``show``).
        width_px: Width of the viewing frames.
        show: Open a live window (if a display and GUI OpenCV are there).
        keep: Keep the frames in memory even without ``out`` (for a combined video).
        frame_prefix: File name prefix of the PNGs.
    """

    def __init__(
        self,
        out: Path | None,
        width_px: int,
        show: bool = False,
        *,
        keep: bool = False,
        frame_prefix: str = "step_",
    ) -> None:
        self.out = out
        self.width_px = width_px
        self.keep = keep
        self.frame_prefix = frame_prefix
        self.marks = ExplicitMarks(
            tip_radius_px=TIP_RADIUS_PX,
            target_radius_px=TARGET_RADIUS_PX,
            path_radius_px=PATH_RADIUS_PX,
        )
        self.frames: list[np.ndarray] = []
        self.trail: list[np.ndarray] = []
        self.show = show and gui_available("kvd run")
        if show and not self.show:
            print("--show: no display or no GUI OpenCV here; writing frames only")
        if out is not None:
            (out / "frames").mkdir(parents=True, exist_ok=True)

    def add(self, frame: np.ndarray | None, info: dict, path_px: np.ndarray, label: str) -> None:
        """Draw one frame (tip, target, path, trail, label) and store / show it."""
        if frame is None or (self.out is None and not self.show and not self.keep):
            return
        import cv2

        h, w = frame.shape[:2]
        s = min(1.0, self.width_px / w)
        vw, vh = max(16, round(w * s)), max(16, round(h * s))
        scale = np.array([vw / w, vh / h])
        tip = np.asarray(info["tip_px"], dtype=np.float64)
        self.trail.append(tip)
        img = explicit_observation(
            resize_gray_to_rgb(frame, vw, vh),
            tip * scale,
            np.asarray(info["target_px"], dtype=np.float64) * scale,
            np.asarray(path_px, dtype=np.float64) * scale,
            self.marks,
        )
        trail = np.round(np.array(self.trail) * scale).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [trail], False, (255, 220, 0), 1, cv2.LINE_AA)
        cv2.putText(img, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        if self.out is not None:
            name = f"{self.frame_prefix}{len(self.frames):03d}.png"
            cv2.imwrite(str(self.out / "frames" / name), bgr)
        if self.out is not None or self.keep:
            self.frames.append(bgr)
        if self.show:
            cv2.imshow("kvd run", bgr)
            cv2.waitKey(1)

    def finish(self, video_name: str | None = "run.mp4") -> Path | None:
        """Close the live window and write the video (None: no video)."""
        if self.show:
            import cv2

            cv2.destroyAllWindows()
        if self.out is None or not self.frames or video_name is None:
            return None
        return write_video(self.frames, self.out / video_name)

    def last_frame(self) -> Any:
        """The last drawn frame (BGR) or None."""
        return self.frames[-1] if self.frames else None
