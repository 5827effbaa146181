"""Synthetic vessel masks (tubes, an arch with branches) for planner tests and benchmarks."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True, eq=False)
class SyntheticVessels:
    """A drawn vessel mask with named points on its centrelines.

    Attributes:
        mask: ``(H, W)`` bool, True inside the vessels.
        start_px: ``(x, y)`` px on the access-end centreline (bottom of the descending aorta).
        targets_px: Named ``(x, y)`` px points on branch centrelines, e.g. ``"LSA"``.
        widths_px: Drawn width of each vessel.
    """

    mask: np.ndarray
    start_px: tuple[float, float]
    targets_px: dict[str, tuple[float, float]] = field(default_factory=dict)
    widths_px: dict[str, float] = field(default_factory=dict)


def _draw(mask: np.ndarray, points_xy: np.ndarray, width_px: float) -> None:
    # Thick cv2 polylines leave one-pixel burrs at the joints; thresholding the distance to a
    # thin centreline gives a clean tube of the exact width instead.
    shift = 4
    pts = np.round(np.asarray(points_xy) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    line = np.full(mask.shape, 255, dtype=np.uint8)
    cv2.polylines(line, [pts], False, 0, thickness=1, lineType=cv2.LINE_8, shift=shift)
    dist = cv2.distanceTransform(line, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    mask[dist <= 0.5 * width_px] = 1


def tube_mask(
    width_px: int, shape: tuple[int, int] = (256, 384), margin_px: int = 16
) -> np.ndarray:
    """A straight horizontal tube of exactly ``width_px`` rows across the middle of the image.

    Args:
        width_px: Tube width in px (>= 1).
        shape: ``(H, W)`` of the image; ``H`` must exceed the width plus two margins.
        margin_px: Gap left and right of the tube ends.

    Returns:
        ``(H, W)`` bool mask.
    """
    h, w = shape
    if width_px < 1 or width_px + 2 > h:
        raise ValueError(f"width_px must be in [1, {h - 2}] for shape {shape}, got {width_px}")
    if not 0 <= margin_px < w // 2:
        raise ValueError(f"margin_px must be in [0, {w // 2 - 1}], got {margin_px}")
    mask = np.zeros(shape, dtype=bool)
    y0 = (h - width_px) // 2
    mask[y0 : y0 + width_px, margin_px : w - margin_px] = True
    return mask


def arch_mask(
    shape: tuple[int, int] = (512, 512),
    *,
    aorta_width: float = 0.11,
    branch_widths: tuple[float, float, float] = (0.03, 0.04, 0.055),
) -> SyntheticVessels:
    """An aortic-arch-like tube with three upward branches of different widths.

    Seen as the top camera sees the phantom: the descending aorta on the right from the
    bottom edge up, over the arch to the ascending aorta on the left; branches LSA, LCA,
    BCA leave the top of the arch from right to left. Widths are fractions of ``min(H, W)``.

    Args:
        shape: ``(H, W)`` of the image.
        aorta_width: Aorta width as a fraction of ``min(H, W)``.
        branch_widths: LSA, LCA, BCA widths as fractions of ``min(H, W)``.

    Returns:
        The mask with the start point and one target near the end of each branch.
    """
    h, w = shape
    s = float(min(h, w))
    mask = np.zeros(shape, dtype=np.uint8)
    cx, cy, rx, ry = 0.5 * w, 0.48 * h, 0.21 * w, 0.24 * h
    t = np.linspace(0.0, np.pi, 200)
    arch = np.stack([cx + rx * np.cos(t), cy - ry * np.sin(t)], axis=1)
    descending = np.array([[cx + rx, h + 0.05 * s], [cx + rx, cy]])
    ascending = np.array([[cx - rx, cy], [cx - rx + 0.03 * w, 0.78 * h]])
    aorta = np.concatenate([descending, arch, ascending])
    widths = {"aorta": aorta_width * s}
    _draw(mask, aorta, widths["aorta"])
    targets: dict[str, tuple[float, float]] = {}
    for name, angle_deg, bw, lean in zip(
        ("LSA", "LCA", "BCA"), (55.0, 88.0, 122.0), branch_widths, (0.06, 0.0, -0.07), strict=True
    ):
        a = np.deg2rad(angle_deg)
        x0, y0 = cx + rx * np.cos(a), cy - ry * np.sin(a)
        # A gently bent branch from the arch up to 6% below the top edge.
        u = np.linspace(0.0, 1.0, 30)[:, None]
        p0, p2 = np.array([x0, y0]), np.array([x0 + lean * w, 0.06 * h])
        p1 = np.array([x0 + 0.3 * lean * w, 0.5 * (y0 + 0.06 * h)])
        curve = (1 - u) ** 2 * p0 + 2 * (1 - u) * u * p1 + u**2 * p2
        widths[name] = bw * s
        _draw(mask, curve, widths[name])
        tx, ty = curve[-4]
        targets[name] = (float(tx), float(ty))
    start = (float(cx + rx), float(h - 0.04 * s))
    return SyntheticVessels(mask.astype(bool), start, targets, widths)


def disconnected_mask(shape: tuple[int, int] = (128, 192), width_px: int = 12) -> np.ndarray:
    """Two parallel horizontal tubes that do not touch (for the no-connection error)."""
    h, w = shape
    mask = np.zeros(shape, dtype=bool)
    mask[h // 4 - width_px // 2 : h // 4 + width_px - width_px // 2, 8 : w - 8] = True
    mask[3 * h // 4 - width_px // 2 : 3 * h // 4 + width_px - width_px // 2, 8 : w - 8] = True
    return mask
