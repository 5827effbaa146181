"""Vessel segmentation of camera frames with trained FR-UNet weights, and its evaluation."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from kvd.perception.segmentation.dataset import eval_seeds, sim_frame, to_working
from kvd.perception.segmentation.frunet import pad_to_multiple
from kvd.perception.segmentation.postprocess import (
    cl_dice,
    dice,
    dual_threshold_iteration,
    largest_component,
)
from kvd.perception.segmentation.weights import DEFAULT_WEIGHTS, load_weights

# Re-exported: their home is ``weights`` (the weights file, which training writes).
__all__ = ["DEFAULT_WEIGHTS", "VesselSegmenter", "evaluate_segmentation", "load_weights"]


class VesselSegmenter:
    """FR-UNet vessel segmentation of mono camera frames.

    A frame is resized (area averaging) to the working width the weights were trained at,
    segmented, and the probability map is upsampled bilinearly to the frame size, where the
    dual-threshold iteration makes the mask; by default only its largest connected component
    is kept (the lumen is one tree; the ring light darkens the image corners to lumen gray,
    which the network alone mislabels, see the model card).

    Args:
        weights: Weights file; ``None`` loads the shipped ``kvd/assets/models/frunet.pt``.
        device: Torch device string.
        high: DTI seed threshold.
        low: DTI growth threshold.
        keep_largest_component: Keep only the largest 8-connected component of the mask.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str = "cpu",
        high: float = 0.5,
        low: float = 0.3,
        keep_largest_component: bool = True,
    ) -> None:
        if not 0.0 <= low <= high <= 1.0:
            raise ValueError(f"need 0 <= low <= high <= 1, got low={low}, high={high}")
        self.weights_path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        self.device = torch.device(device)
        self.model, self.info = load_weights(self.weights_path, device)
        self.working_width_px = int(self.info["working_width_px"])
        self.high, self.low = high, low
        self.keep_largest_component = keep_largest_component

    def probabilities(self, frame: np.ndarray) -> np.ndarray:
        """Vessel probability per frame pixel: float32 (H, W) in [0, 1]."""
        frame = np.asarray(frame)
        if frame.ndim == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if frame.ndim != 2:
            raise ValueError(f"frame must be (H, W) or (H, W, 3), got shape {frame.shape}")
        image, _ = to_working(frame, None, self.working_width_px)
        x = torch.from_numpy(image)[None, None].to(self.device)
        x, (h, w) = pad_to_multiple(x)
        x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            logits = self.model(x)[0, 0, :h, :w]
            p = torch.sigmoid(logits).cpu().numpy().astype(np.float32)
        H, W = frame.shape
        return cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR)

    def segment(self, frame: np.ndarray) -> np.ndarray:
        """Boolean vessel mask (H, W) of a frame (probabilities + dual-threshold iteration)."""
        mask = dual_threshold_iteration(self.probabilities(frame), self.high, self.low)
        return largest_component(mask) if self.keep_largest_component else mask


def evaluate_segmentation(
    segmenter: VesselSegmenter | None = None,
    weights: str | Path | None = None,
    seeds: Sequence[int] | None = None,
    frames: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    frame_scale: float = 1.0,
    progress: bool = False,
) -> dict[str, float]:
    """Dice, clDice and CPU time of a segmenter on held-out frames, at frame resolution.

    Args:
        segmenter: The segmenter; ``None`` builds one from ``weights`` (``None``: shipped).
        weights: Weights file used when ``segmenter`` is None.
        seeds: Phantom seeds of sim frames (default: the 20 fixed held-out seeds).
        frames: ``(frame, lumen mask)`` pairs to use instead of rendering ``seeds``.
        frame_scale: Render sim frames at this fraction of 2448x2048.
        progress: Show a tqdm bar.

    Returns:
        ``seg_dice`` and ``seg_cldice`` (means over frames), ``seg_dice_min``,
        ``seg_ms`` (median ms per frame, segment() end to end), ``n_frames``.
    """
    seg = segmenter or VesselSegmenter(weights)
    items: Sequence = frames if frames is not None else list(seeds or eval_seeds(20))
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="evaluate FR-UNet", unit="frame")
    dices, cldices, times_ms = [], [], []
    for item in items:
        frame, mask = item if frames is not None else sim_frame(int(item), frame_scale)
        t0 = time.perf_counter()
        pred = seg.segment(frame)
        times_ms.append(1000.0 * (time.perf_counter() - t0))
        dices.append(dice(pred, mask))
        cldices.append(cl_dice(pred, mask))
    return {
        "seg_dice": float(np.mean(dices)),
        "seg_cldice": float(np.mean(cldices)),
        "seg_dice_min": float(np.min(dices)),
        "seg_ms": float(np.median(times_ms)),
        "n_frames": float(len(dices)),
    }
