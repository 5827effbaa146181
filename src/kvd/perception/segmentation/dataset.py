"""Training data for vessel segmentation: sim frames, synthetic drawings, patch sampling."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kvd.atomic import atomic_write
from kvd.phantom import Phantom
from kvd.seeds import SEGMENTATION_EVAL_PHANTOM_SEED
from kvd.sim.camera import AppearanceConfig, CameraConfig, SimCamera, clear_cache

# Held-out phantoms: fixed seeds, so every model is scored on the same 20 frames, and far
# from any training seed (training uses seed * 1000 + i, see `training_seeds`).
EVAL_SEED_BASE = SEGMENTATION_EVAL_PHANTOM_SEED
REFERENCE_WIDTH_PX = 2448  # the paper's 5 MP camera; working sizes are fractions of it


def training_seeds(seed: int, n_images: int) -> list[int]:
    """Phantom seeds of the training frames for run seed ``seed`` (disjoint from eval seeds)."""
    if not 0 <= seed < EVAL_SEED_BASE // 1000 - 1:
        raise ValueError(f"seed must be in [0, {EVAL_SEED_BASE // 1000 - 1}), got {seed}")
    if not 1 <= n_images <= 1000:
        raise ValueError(f"n_images must be in [1, 1000], got {n_images}")
    return [seed * 1000 + i for i in range(n_images)]


def eval_seeds(n_frames: int = 20) -> list[int]:
    """Phantom seeds of the held-out evaluation frames."""
    return [EVAL_SEED_BASE + i for i in range(n_frames)]


# ---------------------------------------------------------------------------- sim frames


def _polyline_length(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def random_wire_mm(phantom: object, rng: np.random.Generator) -> np.ndarray | None:
    """A plausible wire polyline (n, 3) mm: from the sheath toward a random target.

    The wire follows the phantom's centerline route (``Phantom.centerline_path``) to a
    random depth, with a smooth lateral offset of up to ~half the lumen radius (a real wire
    rides off-centre). It only needs to look like a wire for the segmenter, so this skips
    the rod physics (fast, no numba compile).
    """
    targets = sorted(getattr(phantom, "targets_mm", {}))
    if not targets or not hasattr(phantom, "centerline_path"):
        return None
    path = np.asarray(phantom.centerline_path(targets[int(rng.integers(len(targets)))], 1.0))
    end = int(rng.integers(min(5, len(path)), len(path) + 1))
    path = path[:end]
    if len(path) < 2:
        return None
    s = _polyline_length(path)
    tangent = np.gradient(path[:, :2], axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    # Smooth random offset: a few low-frequency sines along the arc length, at most 3 mm
    # (branch radii are ~4 mm and up).
    offset = np.zeros(len(path))
    for _ in range(3):
        wavelength = rng.uniform(20.0, 80.0)
        offset += rng.uniform(-1, 1) * np.sin(
            2 * np.pi * s / wavelength + rng.uniform(0, 2 * np.pi)
        )
    offset = np.clip(offset / 3.0, -1.0, 1.0) * 3.0 * np.clip(s / 20.0, 0.0, 1.0)
    wire = path.copy()
    wire[:, :2] += normal * offset[:, None]
    return wire


def sim_frame(seed: int, frame_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One simulated camera frame and its lumen mask, from a random phantom and appearance.

    Args:
        seed: Seeds the phantom (``Phantom.random(seed)``), the appearance, the wire and
            the camera noise.
        frame_scale: Fraction of the 2448x2048 camera resolution to render at (tests use a
            smaller frame; the working resolution is a fixed fraction of the frame width).

    Returns:
        ``(frame uint8 (H, W), lumen mask bool (H, W))``.
    """
    rng = np.random.default_rng([seed, 17])
    phantom = Phantom.random(seed)
    appearance = AppearanceConfig().sample(rng)
    width, height = round(2448 * frame_scale), round(2048 * frame_scale)
    camera = SimCamera(
        phantom,
        CameraConfig(width_px=width, height_px=height, seed=seed % (2**31)),
        appearance,
    )
    frame = camera.render(random_wire_mm(phantom, rng), rng=rng)
    return frame, np.array(camera.lumen_mask(), dtype=bool)


def sim_frames(
    seeds: Sequence[int], frame_scale: float = 1.0, progress: bool = False, desc: str = "frames"
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`sim_frame` for each seed, with an optional tqdm bar."""
    seq: Sequence[int] = seeds
    if progress:
        from tqdm import tqdm

        seq = tqdm(seeds, desc=desc, unit="frame")
    out = []
    for s in seq:
        out.append(sim_frame(int(s), frame_scale))
        clear_cache()  # each phantom is seen once: do not keep 5 MP backgrounds around
    return out


def cached_working_frames(
    cache: str | Path,
    seeds: Sequence[int],
    working_width_px: int,
    frame_scale: float = 1.0,
    progress: bool = False,
    desc: str = "frames",
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Working-resolution images and soft targets of the sim frames of ``seeds`` (see
    :func:`to_working`), rendered once and then read from the ``.npz`` file ``cache``.

    The cache is written atomically (:mod:`kvd.atomic`): it is trusted on the next start, so a
    run killed while writing it must not leave a truncated file under its name.
    """
    cache = Path(cache)
    if cache.exists():
        data = np.load(cache)
        return list(data["images"]), list(data["targets"])
    frames = sim_frames(seeds, frame_scale, progress=progress, desc=desc)
    pairs = [to_working(f, m, working_width_px) for f, m in frames]
    images = np.stack([img for img, _ in pairs]).astype(np.float32)
    targets = np.stack([tgt for _, tgt in pairs if tgt is not None]).astype(np.float32)
    with atomic_write(cache) as handle:
        np.savez_compressed(handle, images=images, targets=targets, seeds=np.array(seeds))
    return list(images), list(targets)


# ---------------------------------------------------------------------------- synthetic


def synthetic_frame(
    rng: np.random.Generator, height_px: int = 128, width_px: int = 128
) -> tuple[np.ndarray, np.ndarray]:
    """A small drawn stand-in for a bench frame: bright background, darker tubes with bright
    rims and a dark outline, a thin dark wire in one tube, sensor noise.

    Used by the tests and for smoke runs without the simulator.

    Returns:
        ``(frame uint8 (H, W), mask bool (H, W))``.
    """
    h, w = height_px, width_px
    mask = np.zeros((h, w), np.uint8)
    tubes = []
    for _ in range(int(rng.integers(2, 4))):
        # A quadratic Bezier tube across the image.
        p = rng.uniform([0, 0], [w, h], size=(3, 2))
        t = np.linspace(0, 1, 40)[:, None]
        curve = (1 - t) ** 2 * p[0] + 2 * (1 - t) * t * p[1] + t**2 * p[2]
        thick = int(rng.integers(max(3, min(h, w) // 14), max(4, min(h, w) // 5)))
        cv2.polylines(mask, [np.round(curve).astype(np.int32)], False, 1, thick, cv2.LINE_8)
        tubes.append(curve)
    m = mask.astype(bool)
    d_out = cv2.distanceTransform((1 - mask).astype(np.uint8), cv2.DIST_L2, 3)
    img = np.full((h, w), rng.uniform(0.8, 0.9), np.float32)
    img = np.where((d_out > 0) & (d_out < 3), rng.uniform(0.92, 0.98), img)
    img = np.where(m, rng.uniform(0.55, 0.72), img)
    edge = m & (cv2.distanceTransform(mask, cv2.DIST_L2, 3) < 1.5)
    img = np.where(edge, 0.5, img).astype(np.float32)
    wire = tubes[0] + rng.uniform(-1.5, 1.5, size=(1, 2))
    cv2.polylines(img, [np.round(wire).astype(np.int32)], False, 0.15, 1, cv2.LINE_AA)
    img += rng.normal(0.0, rng.uniform(0.005, 0.03), size=img.shape).astype(np.float32)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8), m


# ---------------------------------------------------------------------------- preparation


def normalize(image: np.ndarray) -> np.ndarray:
    """Per-frame z-score of a working-resolution image (robust to brightness and contrast)."""
    x = image.astype(np.float32)
    return (x - float(x.mean())) / max(float(x.std()), 1.0)


def working_size(frame_shape: tuple[int, int], working_width_px: int) -> tuple[int, int]:
    """(width, height) of the working image: width ``working_width_px``, aspect kept."""
    h, w = frame_shape
    return working_width_px, max(1, round(h * working_width_px / w))


def to_working(
    frame: np.ndarray, mask: np.ndarray | None, working_width_px: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """Resize a frame (area averaging) and its mask to the working resolution.

    The mask becomes the lumen *fraction* of each working pixel (soft target), which lets
    the network place the boundary to sub-pixel precision for the upsampled full-size mask.

    Returns:
        ``(normalized image float32, soft target float32 in [0, 1] or None)``.
    """
    size = working_size(frame.shape[:2], working_width_px)
    small = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    target = None
    if mask is not None:
        target = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    return normalize(small), target


@dataclass(frozen=True)
class PatchConfig:
    """Patch sampling for training.

    Attributes:
        patch_px: Side of the square patches.
        boundary_fraction: Fraction of patches centred on a vessel-boundary pixel (the
            rest are uniform); boundaries are where the errors are.
        intensity_jitter: Largest random change of patch gain and offset (z-score units).
    """

    patch_px: int = 96
    boundary_fraction: float = 0.6
    intensity_jitter: float = 0.15

    def __post_init__(self) -> None:
        if not 16 <= self.patch_px <= 1024 or self.patch_px % 8:
            raise ValueError(
                f"PatchConfig.patch_px must be a multiple of 8 in [16, 1024], got {self.patch_px}"
            )
        if not 0.0 <= self.boundary_fraction <= 1.0:
            raise ValueError(
                f"PatchConfig.boundary_fraction must be in [0, 1], got {self.boundary_fraction}"
            )
        if not 0.0 <= self.intensity_jitter <= 1.0:
            raise ValueError(
                f"PatchConfig.intensity_jitter must be in [0, 1], got {self.intensity_jitter}"
            )


class PatchSampler:
    """Random square patches with flips and 90-degree rotations from working images.

    Args:
        images: Normalized working images (H, W) float32.
        targets: Matching soft targets (H, W) float32 in [0, 1].
        config: Patch settings.
    """

    def __init__(
        self,
        images: Sequence[np.ndarray],
        targets: Sequence[np.ndarray],
        config: PatchConfig | None = None,
    ) -> None:
        if len(images) != len(targets) or not images:
            raise ValueError("need the same, non-zero number of images and targets")
        self.config = cfg = config or PatchConfig()
        p = cfg.patch_px
        self.images, self.targets, self.boundaries = [], [], []
        for img, tgt in zip(images, targets, strict=True):
            if img.shape != tgt.shape:
                raise ValueError(f"image {img.shape} and target {tgt.shape} shapes differ")
            # Reflect-pad small images so every patch fits.
            ph, pw = max(0, p - img.shape[0]), max(0, p - img.shape[1])
            if ph or pw:
                img = np.pad(img, ((0, ph), (0, pw)), mode="reflect")
                tgt = np.pad(tgt, ((0, ph), (0, pw)), mode="reflect")
            self.images.append(img.astype(np.float32))
            self.targets.append(tgt.astype(np.float32))
            hard = (tgt >= 0.5).astype(np.uint8)
            edge = cv2.morphologyEx(hard, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
            self.boundaries.append(np.argwhere(edge > 0))

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """A batch ``(images (B, 1, P, P), targets (B, 1, P, P))`` of float32 patches."""
        cfg = self.config
        p = cfg.patch_px
        xs = np.empty((batch_size, 1, p, p), np.float32)
        ys = np.empty((batch_size, 1, p, p), np.float32)
        for b in range(batch_size):
            k = int(rng.integers(len(self.images)))
            img, tgt, edge = self.images[k], self.targets[k], self.boundaries[k]
            h, w = img.shape
            if len(edge) and rng.random() < cfg.boundary_fraction:
                cy, cx = edge[int(rng.integers(len(edge)))]
                y0 = int(np.clip(cy - p // 2 + rng.integers(-p // 4, p // 4 + 1), 0, h - p))
                x0 = int(np.clip(cx - p // 2 + rng.integers(-p // 4, p // 4 + 1), 0, w - p))
            else:
                y0, x0 = int(rng.integers(h - p + 1)), int(rng.integers(w - p + 1))
            xi, yi = img[y0 : y0 + p, x0 : x0 + p], tgt[y0 : y0 + p, x0 : x0 + p]
            turns = int(rng.integers(4))
            xi, yi = np.rot90(xi, turns), np.rot90(yi, turns)
            if rng.random() < 0.5:
                xi, yi = xi[:, ::-1], yi[:, ::-1]
            j = cfg.intensity_jitter
            gain, shift = 1.0 + rng.uniform(-j, j), rng.uniform(-j, j)
            xs[b, 0] = xi * gain + shift
            ys[b, 0] = yi
        return xs, ys
