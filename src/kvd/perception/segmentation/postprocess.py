"""Dual-threshold iteration (hysteresis) and the Dice / clDice metrics, on NumPy arrays."""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage
from skimage.morphology import skeletonize


def dual_threshold_iteration(
    probabilities: np.ndarray, high: float = 0.5, low: float = 0.3, connectivity: int = 2
) -> np.ndarray:
    """FR-UNet's dual-threshold iteration: keep weak pixels 8-connected to a strong one.

    Seeds are the pixels with ``p >= high``; the mask grows from them into 8-connected pixels
    with ``p >= low``. (The public FR-UNet code's fast variant seeds from the low mask, which
    makes the high threshold a no-op; this does not.) With ``connectivity=1`` this is
    ``skimage.filters.apply_hysteresis_threshold(p, low, high)`` (which labels 4-connected
    and compares with strict ``>``); labelling the weak mask once is the fast way to iterate
    the growth to convergence.

    Args:
        probabilities: Vessel probability map (H, W) in [0, 1].
        high: Seed threshold.
        low: Growth threshold, ``low <= high``.
        connectivity: 2 for 8-connected growth (FR-UNet), 1 for 4-connected.

    Returns:
        Boolean mask (H, W).
    """
    if not 0.0 <= low <= high <= 1.0:
        raise ValueError(f"need 0 <= low <= high <= 1, got low={low}, high={high}")
    p = np.asarray(probabilities)
    if p.ndim != 2:
        raise ValueError(f"probabilities must be 2-D (H, W), got shape {p.shape}")
    if connectivity not in (1, 2):
        raise ValueError(f"connectivity must be 1 or 2, got {connectivity}")
    weak = p >= low
    labels, n = ndimage.label(weak, structure=ndimage.generate_binary_structure(2, connectivity))
    if n == 0:
        return weak
    keep = np.zeros(n + 1, dtype=bool)
    keep[np.unique(labels[p >= high])] = True
    keep[0] = False
    return keep[labels]


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of a boolean mask (all False when it is empty).

    The phantom's lumen is one connected tree, so anything apart from the largest blob is a
    false positive (e.g. image corners darkened by the ring light's vignetting).
    """
    m = np.asarray(mask, dtype=bool)
    # OpenCV's labelling is ~10x faster than scipy.ndimage.label on 5 MP frames.
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m.view(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(m)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest


def dice(pred: np.ndarray, target: np.ndarray) -> float:
    """Dice coefficient 2|A n B| / (|A| + |B|) of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(pred, dtype=bool), np.asarray(target, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    total = int(a.sum()) + int(b.sum())
    if total == 0:
        return 1.0
    return 2.0 * int(np.logical_and(a, b).sum()) / total


def cl_dice(pred: np.ndarray, target: np.ndarray) -> float:
    """Centerline Dice (Shit et al. 2021): harmonic mean of topology precision and sensitivity.

    Tprec = |S(P) n T| / |S(P)|, Tsens = |S(T) n P| / |S(T)| with S the skeleton
    (``skimage.morphology.skeletonize``). 1.0 when both masks are empty, 0.0 when one is.
    """
    p, t = np.asarray(pred, dtype=bool), np.asarray(target, dtype=bool)
    if p.shape != t.shape:
        raise ValueError(f"mask shapes differ: {p.shape} vs {t.shape}")
    if not p.any() and not t.any():
        return 1.0
    if not p.any() or not t.any():
        return 0.0
    sp, st = skeletonize(p), skeletonize(t)
    tprec = np.logical_and(sp, t).sum() / max(int(sp.sum()), 1)
    tsens = np.logical_and(st, p).sum() / max(int(st.sum()), 1)
    if tprec + tsens == 0:
        return 0.0
    return float(2.0 * tprec * tsens / (tprec + tsens))
