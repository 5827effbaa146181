"""Vessel segmentation: FR-UNet, dual-threshold iteration, sim training data, inference.

Import-light: torch loads only when a torch-backed name (``FRUNet``, ``VesselSegmenter``,
``train_segmenter``, ...) is first used.
"""

from __future__ import annotations

import importlib
from typing import Any

from kvd.perception.segmentation.postprocess import (
    cl_dice,
    dice,
    dual_threshold_iteration,
    largest_component,
)

_LAZY = {
    "FRUNet": "frunet",
    "FRUNetConfig": "frunet",
    "pad_to_multiple": "frunet",
    "SegTrainConfig": "train",
    "train_segmenter": "train",
    "bce_dice_loss": "loop",
    "save_weights": "weights",
    "VesselSegmenter": "infer",
    "evaluate_segmentation": "infer",
    "load_weights": "weights",
    "DEFAULT_WEIGHTS": "weights",
    "PatchConfig": "dataset",
    "PatchSampler": "dataset",
    "sim_frame": "dataset",
    "synthetic_frame": "dataset",
    "to_working": "dataset",
}

__all__ = ["cl_dice", "dice", "dual_threshold_iteration", "largest_component", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module = importlib.import_module(f"kvd.perception.segmentation.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
