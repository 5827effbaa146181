"""YOLO tip datasets: frames with a known tip (sim or synthetic), crops as the detector sees them, labels."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from kvd.phantom import Phantom
from kvd.sim import AppearanceConfig, SimPlatform

CLASS_NAMES = ("tip",)


@dataclass(frozen=True)
class FrameSample:
    """One camera frame with its ground truth.

    Attributes:
        frame: uint8 (H, W) mono frame.
        tip_px: (2,) ground-truth tip, px (top-left pixel-corner origin).
        wire_px: (n, 2) wire polyline in px, sheath to tip (used to place negative crops).
        mm_per_px: Camera scale, to size the tip box in mm.
        source: Where the frame came from (e.g. ``"sim:seed=3"``), for the manifest.
        box_px: Side of the labelled tip box, px, when a person drew one (None: the
            ``CropConfig.box_mm`` square).
        sheath_px: (2,) where the wire leaves the sheath, px, when known; the evaluation then
            gives it to the detector (:meth:`kvd.perception.tip.TipDetector.set_sheath`).
    """

    frame: np.ndarray
    tip_px: np.ndarray
    wire_px: np.ndarray
    mm_per_px: float
    source: str = ""
    box_px: float | None = None
    sheath_px: np.ndarray | None = None


@dataclass(frozen=True)
class CropConfig:
    """How frames are cut into detector inputs (training crops mirror inference).

    Attributes:
        crop_px: Side of the square detector input, px.
        coarse_factor: Downscale of the coarse view (a ``crop_px * coarse_factor`` window, or the
            whole frame, shrunk this much), integer >= 1. The fine view is at full resolution.
        box_mm: Side of the square tip box, mm (fixed on the phantom, so fixed in px per camera).
        fine_per_frame: Fine (full-resolution) crops per frame, tip at a random place inside.
        coarse_per_frame: Coarse (downscaled) crops per frame.
        negative_fraction: Extra fine crops per frame without the tip, as a fraction of
            ``fine_per_frame`` (wire body cut by the crop border, so the model learns a cut
            end is not a tip); in [0, 2].
        max_offset_frac: Largest offset of the tip from the crop centre, as a fraction of the
            half-side, in [0, 1).
    """

    crop_px: int = 192
    coarse_factor: int = 4
    box_mm: float = 4.0
    fine_per_frame: int = 1
    coarse_per_frame: int = 1
    negative_fraction: float = 0.3
    max_offset_frac: float = 0.7

    def __post_init__(self) -> None:
        if self.crop_px < 32 or self.crop_px % 32:
            raise ValueError(
                f"CropConfig.crop_px must be a multiple of 32 >= 32, got {self.crop_px}"
            )
        if int(self.coarse_factor) != self.coarse_factor or self.coarse_factor < 1:
            raise ValueError(
                f"CropConfig.coarse_factor must be an integer >= 1, got {self.coarse_factor}"
            )
        if not self.box_mm > 0:
            raise ValueError(f"CropConfig.box_mm must be > 0, got {self.box_mm}")
        if self.fine_per_frame < 0 or self.coarse_per_frame < 0:
            raise ValueError("CropConfig.fine_per_frame and coarse_per_frame must be >= 0")
        if not 0.0 <= self.negative_fraction <= 2.0:
            raise ValueError(
                f"CropConfig.negative_fraction must be in [0, 2], got {self.negative_fraction}"
            )
        if not 0.0 <= self.max_offset_frac < 1.0:
            raise ValueError(
                f"CropConfig.max_offset_frac must be in [0, 1), got {self.max_offset_frac}"
            )


def crop_window(
    frame: np.ndarray, center_px: np.ndarray, out_px: int, factor: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Cut an ``out_px * factor`` square around ``center_px`` and shrink it to ``out_px``.

    The window origin is whole pixels and the shrink an integer block average, so a frame
    point ``p`` (px, corner origin) lands at exactly ``(p - origin) / factor`` in the crop.
    Outside the frame the border is replicated (a light background, not a dark edge that could
    look like wire).

    Returns:
        (crop uint8 (out_px, out_px), origin_px (2,) float: frame position of the crop's corner).
    """
    h, w = frame.shape[:2]
    win = out_px * factor
    c = np.asarray(center_px, dtype=np.float64)
    x0, y0 = int(np.floor(c[0] - win / 2 + 0.5)), int(np.floor(c[1] - win / 2 + 0.5))
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + win, w), min(y0 + win, h)
    patch: np.ndarray
    if sx1 <= sx0 or sy1 <= sy0:  # window entirely off the frame
        patch = np.full((win, win), int(np.median(frame)), np.uint8)
    else:
        patch = cv2.copyMakeBorder(
            np.ascontiguousarray(frame[sy0:sy1, sx0:sx1]),
            sy0 - y0,
            y0 + win - sy1,
            sx0 - x0,
            x0 + win - sx1,
            cv2.BORDER_REPLICATE,
        )
    if factor > 1:
        patch = cv2.resize(patch, (out_px, out_px), interpolation=cv2.INTER_AREA)
    return patch, np.array([x0, y0], dtype=np.float64)


def shrink_frame(frame: np.ndarray, factor: int, multiple: int = 32) -> np.ndarray:
    """Whole frame shrunk by ``factor`` (block average), padded right/bottom to ``multiple``."""
    h, w = frame.shape[:2]
    hs, ws = h // factor, w // factor
    small = cv2.resize(frame[: hs * factor, : ws * factor], (ws, hs), interpolation=cv2.INTER_AREA)
    ph, pw = -hs % multiple, -ws % multiple
    return cv2.copyMakeBorder(small, 0, ph, 0, pw, cv2.BORDER_REPLICATE)


def yolo_label(tip_crop_px: np.ndarray, box_px: float, crop_px: int) -> str:
    """One YOLO label line (class cx cy w h, normalised) for a square box centred on the tip."""
    cx, cy = np.asarray(tip_crop_px, dtype=np.float64) / crop_px
    s = box_px / crop_px
    return f"0 {cx:.6f} {cy:.6f} {s:.6f} {s:.6f}"


def parse_yolo_label(line: str, crop_px: int) -> tuple[np.ndarray, float]:
    """Inverse of :func:`yolo_label`: (box centre px (2,), box side px)."""
    _, cx, cy, bw, _ = (float(t) for t in line.split())
    return np.array([cx, cy]) * crop_px, bw * crop_px


@dataclass(frozen=True)
class Crop:
    """One detector input cut from a frame.

    Attributes:
        image: uint8 (crop_px, crop_px).
        tip_px: Tip in crop px, or None for a negative (no tip in the crop).
        box_px: Side of the tip box in crop px.
        origin_px: Frame position of the crop's top-left corner (full-resolution px).
        factor: Downscale from the frame (frame px = crop px * factor + origin).
    """

    image: np.ndarray
    tip_px: np.ndarray | None
    box_px: float
    origin_px: np.ndarray
    factor: int


def make_crops(sample: FrameSample, config: CropConfig, rng: np.random.Generator) -> list[Crop]:
    """Detector-input crops of one frame: fine and coarse views with the tip, and negatives."""
    out: list[Crop] = []
    n = config.crop_px
    box_full_px = config.box_mm / sample.mm_per_px
    tip = np.asarray(sample.tip_px, dtype=np.float64)
    for factor, count in (
        (1, config.fine_per_frame),
        (config.coarse_factor, config.coarse_per_frame),
    ):
        box = box_full_px / factor
        # keep the whole box inside the crop so the label needs no clipping
        reach = max(0.0, min(config.max_offset_frac * n / 2, n / 2 - box / 2 - 2)) * factor
        for _ in range(count):
            crop, origin = crop_window(sample.frame, tip + rng.uniform(-reach, reach, 2), n, factor)
            out.append(Crop(crop, (tip - origin) / factor, box, origin, factor))
    n_neg = int(config.negative_fraction * config.fine_per_frame)
    n_neg += int(rng.random() < config.negative_fraction * config.fine_per_frame - n_neg)
    wire = np.asarray(sample.wire_px, dtype=np.float64).reshape(-1, 2)
    # a fine crop holds the tip's box if the tip is within half a side of its centre
    far = wire[np.max(np.abs(wire - tip), axis=1) > n / 2 + box_full_px]
    for _ in range(n_neg if len(far) else 0):
        crop, origin = crop_window(sample.frame, far[rng.integers(len(far))], n, 1)
        out.append(Crop(crop, None, box_full_px, origin, 1))
    return out


def write_yolo_dataset(
    out_dir: str | Path,
    samples: Iterable[FrameSample],
    config: CropConfig = CropConfig(),
    val_fraction: float = 0.15,
    seed: int = 0,
    total: int | None = None,
) -> Path:
    """Write an ultralytics detection dataset (images/, labels/, data.yaml) from frames.

    Whole frames go to train or val (crops of one frame never straddle the split).

    Returns:
        Path of ``data.yaml``.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    out = Path(out_dir)
    for split in ("train", "val"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    counts = {"train": 0, "val": 0}
    sources: list[str] = []
    for i, sample in enumerate(tqdm(samples, total=total, desc="tip dataset", unit="frame")):
        split = "val" if rng.random() < val_fraction else "train"
        sources.append(sample.source)
        for j, c in enumerate(make_crops(sample, config, rng)):
            stem = f"f{i:05d}_{j}"
            cv2.imwrite(str(out / "images" / split / f"{stem}.png"), c.image)
            text = "" if c.tip_px is None else yolo_label(c.tip_px, c.box_px, config.crop_px) + "\n"
            (out / "labels" / split / f"{stem}.txt").write_text(text)
            counts[split] += 1
    if counts["val"] == 0:  # ultralytics needs a val set: reuse train for tiny sets
        val_dir = "images/train"
    else:
        val_dir = "images/val"
    yaml_path = out / "data.yaml"
    yaml_path.write_text(
        f"path: {out.resolve()}\ntrain: images/train\nval: {val_dir}\n"
        "names:\n" + "".join(f"  {k}: {v}\n" for k, v in enumerate(CLASS_NAMES))
    )
    manifest = {
        "crops": counts,
        "frames": len(sources),
        "crop": config.__dict__,
        "sources": sources,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return yaml_path


@dataclass(frozen=True)
class SyntheticConfig:
    """Synthetic frames for tests and offline set-up: a light background and a dark curve
    with a bent end (a stand-in for the sim camera).

    Attributes:
        width_px: Frame width.
        height_px: Frame height.
        wire_width_px: (min, max) drawn wire width, px.
        mm_per_px: Nominal scale reported with each frame.
    """

    width_px: int = 512
    height_px: int = 512
    wire_width_px: tuple[float, float] = (10.0, 14.0)
    mm_per_px: float = 0.08

    def __post_init__(self) -> None:
        if self.width_px < 64 or self.height_px < 64:
            raise ValueError("SyntheticConfig.width_px and height_px must be >= 64")
        lo, hi = self.wire_width_px
        if not 1.0 <= lo <= hi:
            raise ValueError(f"SyntheticConfig.wire_width_px must be 1 <= min <= max, got {lo, hi}")


def synthetic_frame(
    rng: np.random.Generator, config: SyntheticConfig = SyntheticConfig()
) -> FrameSample:
    """Draw one synthetic frame: a wire entering from the bottom edge, ending in a bent tip."""
    w, h = config.width_px, config.height_px
    yy, xx = np.mgrid[0:h, 0:w]
    gx, gy = rng.uniform(-40, 40, 2)
    bg = rng.uniform(170, 220) + gx * xx / w + gy * yy / h
    img = np.clip(bg + rng.normal(0, rng.uniform(1, 5), (h, w)), 0, 255).astype(np.uint8)
    # a random walk with slowly turning heading, then a sharper bend for the last few mm
    width = rng.uniform(*config.wire_width_px)
    p = np.array([rng.uniform(0.2, 0.8) * w, h + 5.0])
    heading = -np.pi / 2 + rng.uniform(-0.4, 0.4)
    length = rng.uniform(0.3, 0.9) * h
    step = 4.0
    bend_len = rng.uniform(3 * width, 6 * width)
    bend = rng.choice([-1, 1]) * np.deg2rad(rng.uniform(30, 60)) / (bend_len / step)
    pts = [p.copy()]
    s = 0.0
    while s < length:
        heading += bend if s > length - bend_len else rng.normal(0, 0.03)
        p = p + step * np.array([np.cos(heading), np.sin(heading)])
        p = np.clip(p, [width, width], [w - width, h + 5.0])
        pts.append(p.copy())
        s += step
    wire = np.array(pts)
    shade = int(rng.uniform(30, 90))
    # cv2 draws in pixel-centre coordinates: corner-origin px minus 0.5; shift=4 for 1/16 px
    poly = np.round((wire - 0.5) * 16).astype(np.int32)
    cv2.polylines(img, [poly], False, shade, int(round(width)), cv2.LINE_AA, shift=4)
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.5))
    return FrameSample(img, wire[-1].copy(), wire, config.mm_per_px, source="synthetic")


def synthetic_frames(
    n: int, seed: int = 0, config: SyntheticConfig = SyntheticConfig()
) -> Iterator[FrameSample]:
    """``n`` synthetic frames from one seed."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield synthetic_frame(rng, config)


@dataclass(frozen=True)
class SimDriveConfig:
    """How the wire is driven around random phantoms to record frames.

    Attributes:
        phantom_seeds: Seeds of ``Phantom.random``; keep training and evaluation disjoint.
        episodes_per_phantom: Resets per phantom (each draws a new appearance and start).
        moves_per_episode: Moves per episode; a frame is recorded at the start and after each.
        push_fraction: Share of scripted forward pushes (the rest are random actions), [0, 1].
        seed: Seed of the actions and resets.
    """

    phantom_seeds: tuple[int, ...] = tuple(range(1000, 1020))
    episodes_per_phantom: int = 2
    moves_per_episode: int = 10
    push_fraction: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if len(self.phantom_seeds) < 1:
            raise ValueError("SimDriveConfig.phantom_seeds must hold at least one seed")
        if self.episodes_per_phantom < 1 or self.moves_per_episode < 0:
            raise ValueError(
                "SimDriveConfig.episodes_per_phantom must be >= 1 and moves_per_episode >= 0"
            )
        if not 0.0 <= self.push_fraction <= 1.0:
            raise ValueError(
                f"SimDriveConfig.push_fraction must be in [0, 1], got {self.push_fraction}"
            )

    @property
    def n_episodes(self) -> int:
        """Episodes this config records."""
        return len(self.phantom_seeds) * self.episodes_per_phantom


def sim_episodes(config: SimDriveConfig, camera: Any = None) -> Iterator[list[FrameSample]]:
    """Record episodes on random phantoms through :class:`kvd.sim.SimPlatform`.

    Each episode starts at a random rotation and applies scripted pushes (forward 5-20 mm,
    small rotation) and random actions (within the platform's step limits); moves the
    platform refuses are skipped, frames whose tip is outside the image are dropped.
    Appearance is randomized per reset (``AppearanceConfig()``).

    Args:
        config: What to record.
        camera: ``kvd.sim.CameraConfig``; None is the default 2448x2048 camera.

    Yields:
        One list of :class:`FrameSample` per episode.
    """
    rng = np.random.default_rng(config.seed)
    for pseed in config.phantom_seeds:
        plat = SimPlatform(
            phantom=Phantom.random(int(pseed)), camera=camera, appearance=AppearanceConfig()
        )
        s_max, r_max = plat.limits.max_translation_mm, plat.limits.max_rotation_deg
        for _ in range(config.episodes_per_phantom):
            plat.reset(seed=int(rng.integers(2**31)), rotation_deg=float(rng.uniform(-180, 180)))
            frames: list[FrameSample] = []
            for m in range(config.moves_per_episode + 1):
                if m > 0:
                    if rng.random() < config.push_fraction:
                        t = rng.uniform(0.25, 1.0) * s_max
                        r = rng.uniform(-1.0, 1.0) * min(30.0, r_max)
                    else:
                        t = rng.uniform(-0.5, 1.0) * s_max  # forward-biased, as a navigator is
                        r = rng.uniform(-1.0, 1.0) * r_max
                    if plat.move(float(t), float(r)).refused:
                        continue
                gt = plat.ground_truth()
                cal = plat.calibration
                tip = np.asarray(gt.tip_px, dtype=np.float64)
                if not (0 <= tip[0] < cal.width_px and 0 <= tip[1] < cal.height_px):
                    continue
                frames.append(
                    FrameSample(
                        plat.capture(),
                        tip,
                        np.asarray(gt.wire_px, dtype=np.float64),
                        cal.mm_per_px,
                        source=f"sim:phantom={pseed}",
                    )
                )
            yield frames


def flatten(episodes: Iterable[list[FrameSample]]) -> Iterator[FrameSample]:
    """The frames of a sequence of episodes, in order."""
    for ep in episodes:
        yield from ep
