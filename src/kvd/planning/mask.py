"""Vessel-mask validation shared by the planning stages, and the planner's error type."""

from __future__ import annotations

import numpy as np


class PlanningError(ValueError):
    """A vessel mask or a start/goal point the planner cannot work with."""


def as_vessel_mask(mask: np.ndarray, *, name: str = "mask") -> np.ndarray:
    """Check a binary vessel mask and return it as a C-contiguous uint8 array of 0/1.

    Args:
        mask: 2-D array, ``bool`` or any integer dtype; non-zero pixels are vessel (so both
            0/1 and 0/255 masks work).
        name: Name used in error messages.

    Returns:
        ``(H, W)`` uint8 array with 1 inside the vessel and 0 elsewhere.

    Raises:
        PlanningError: Not a numpy array, not 2-D, a float/complex/object dtype (ambiguous:
            a probability map must be thresholded first), or no vessel pixel at all.
    """
    if not isinstance(mask, np.ndarray):
        raise PlanningError(f"{name} must be a numpy array, got {type(mask).__name__}")
    if mask.ndim != 2:
        raise PlanningError(f"{name} must be 2-D (H, W), got shape {mask.shape}")
    if mask.shape[0] < 1 or mask.shape[1] < 1:
        raise PlanningError(f"{name} must be at least 1x1 px, got shape {mask.shape}")
    if mask.dtype != np.bool_ and not np.issubdtype(mask.dtype, np.integer):
        raise PlanningError(
            f"{name} must have a bool or integer dtype (non-zero = vessel), got {mask.dtype}; "
            "threshold a probability map first"
        )
    out = np.ascontiguousarray(mask != 0, dtype=np.uint8)
    if not out.any():
        raise PlanningError(f"{name} is empty: no vessel pixel in a {mask.shape} mask")
    return out
