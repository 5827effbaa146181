"""Orthographic top camera over a transparent silicone phantom: background, lumen mask, wire."""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from kvd.config.appearance import Appearance, AppearanceConfig
from kvd.platform import Calibration


class _VesselLike(Protocol):
    centerline_mm: np.ndarray
    radius_mm: np.ndarray


class PhantomLike(Protocol):
    """What the camera needs of a phantom: named vessels with centerlines and radii."""

    name: str
    vessels: dict[str, Any]


@dataclass(frozen=True)
class CameraConfig:
    """Sensor and lens of the top camera.

    Defaults follow the paper's 5 MP mono camera (Hikvision MV-CS050-10GM, 2448x2048).

    Attributes:
        width_px: Image width.
        height_px: Image height.
        mm_per_px: Pixel size on the phantom plane; ``None`` fits the vessels' bounding box
            plus ``margin_mm`` into the image.
        margin_mm: Free border around the vessels when fitting.
        wire_diameter_mm: Drawn wire width (0.035 inch guidewire: 0.89 mm).
        tip_length_mm: Distal length drawn darker (the radiopaque/hydrophilic tip).
        noise_bank_size: Number of pre-generated noisy backgrounds a frame is drawn from.
        seed: Seed of the noise bank and of ``render(rng=None)``.
        sensor_width_px: Width of the sensor the frame is read from. ``None``: the frame is
            the sensor, and ``Appearance.noise_sigma`` is per frame pixel. A larger value (at
            least ``width_px``) makes the frame a binned readout of that sensor: the noise
            sigma is per sensor pixel, and averaging b x b sensor pixels (b = sensor_width_px
            / width_px) divides it by b, so a 612 px frame of the 2448 px camera carries
            sigma / 4. This is what a smaller render of the real camera looks like; without
            it, a 612 px frame downsampled to the encoder's 128 px input carries 4x the noise
            of the 2448 px frame (``python -m benchmarks.encoder_probe``).
    """

    width_px: int = 2448
    height_px: int = 2048
    mm_per_px: float | None = None
    margin_mm: float = 8.0
    wire_diameter_mm: float = 0.89
    tip_length_mm: float = 6.0
    noise_bank_size: int = 4
    seed: int = 0
    sensor_width_px: int | None = None

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 16 <= value <= 16384):
                raise ValueError(
                    f"CameraConfig.{name} must be an int in [16, 16384], got {value!r}"
                )
        if self.mm_per_px is not None and not (
            math.isfinite(self.mm_per_px) and self.mm_per_px > 0
        ):
            raise ValueError(f"CameraConfig.mm_per_px must be None or > 0, got {self.mm_per_px!r}")
        if not (math.isfinite(self.margin_mm) and 0 <= self.margin_mm <= 200):
            raise ValueError(f"CameraConfig.margin_mm must be in [0, 200], got {self.margin_mm!r}")
        if not (0 < self.wire_diameter_mm <= 5):
            raise ValueError(
                f"CameraConfig.wire_diameter_mm must be in (0, 5], got {self.wire_diameter_mm!r}"
            )
        if not (0 <= self.tip_length_mm <= 100):
            raise ValueError(
                f"CameraConfig.tip_length_mm must be in [0, 100], got {self.tip_length_mm!r}"
            )
        if not (isinstance(self.noise_bank_size, int) and 1 <= self.noise_bank_size <= 64):
            raise ValueError(
                f"CameraConfig.noise_bank_size must be an int in [1, 64], got {self.noise_bank_size!r}"
            )
        if self.sensor_width_px is not None and not (
            isinstance(self.sensor_width_px, int) and self.width_px <= self.sensor_width_px <= 65536
        ):
            raise ValueError(
                "CameraConfig.sensor_width_px must be None or an int in [width_px, 65536] "
                f"(width_px = {self.width_px}), got {self.sensor_width_px!r}"
            )

    @property
    def binning(self) -> float:
        """Sensor pixels per frame pixel along a row (1.0 without ``sensor_width_px``)."""
        return 1.0 if self.sensor_width_px is None else self.sensor_width_px / self.width_px


#: A bench look that appearance randomization never produces (``AppearanceConfig()`` keeps
#: the nominal gray levels and draws only brightness, contrast, noise <= 7, blur <= 0.2 mm,
#: vignetting 0.1-0.4): a dark cloth instead of the light table, a tinted silicone block,
#: dyed fluid in the lumen, a light-coated wire (lighter than the lumen, not darker), a side
#: light, a softer focus and a noisier sensor. The stand-in for "a real bench looks
#: different" in ``benchmarks.adaptation``.
FOREIGN_APPEARANCE = Appearance(
    noise_sigma=10.0,
    blur_sigma_mm=0.3,
    vignetting=0.05,
    background_level=0.22,
    silicone_level=0.55,
    lumen_level=0.40,
    wall_level=0.68,
    outline_level=0.28,
    wire_level=0.74,
    tip_level=0.90,
    light_gradient=0.45,
    light_angle_deg=30.0,
)


def foreign_style() -> AppearanceConfig:
    """Small per-frame variations around :data:`FOREIGN_APPEARANCE` (one bench, one style):
    brightness, contrast, noise, blur, vignetting, shift and scale jitter, all outside or at
    the edge of the training ranges where they overlap."""
    a = FOREIGN_APPEARANCE
    return AppearanceConfig(
        brightness=(-0.03, 0.03),
        contrast=(0.95, 1.05),
        noise_sigma=(a.noise_sigma - 1.0, a.noise_sigma + 1.0),
        blur_sigma_mm=(a.blur_sigma_mm - 0.03, a.blur_sigma_mm + 0.03),
        vignetting=(0.03, 0.07),
        shift_mm=3.0,
        scale=(0.97, 1.03),
        base=a,
    )


#: Named appearance styles: ``training`` is the randomization the shipped perception was
#: trained with, ``foreign`` the held-out style (:func:`foreign_style`).
APPEARANCE_STYLES = ("training", "foreign")


def appearance_style(name: str) -> AppearanceConfig:
    """The :class:`AppearanceConfig` of a named style (see :data:`APPEARANCE_STYLES`)."""
    if name == "training":
        return AppearanceConfig()
    if name == "foreign":
        return foreign_style()
    raise ValueError(f"appearance style must be one of {APPEARANCE_STYLES}, got {name!r}")


def fit_calibration(phantom: PhantomLike, config: CameraConfig) -> Calibration:
    """Nominal calibration: the vessels' (x, y) bounding box plus margin, centred in the image."""
    lo, hi = vessel_bounds_mm(phantom)
    lo = lo - config.margin_mm
    hi = hi + config.margin_mm
    if config.mm_per_px is None:
        mm_per_px = max((hi[0] - lo[0]) / config.width_px, (hi[1] - lo[1]) / config.height_px)
    else:
        mm_per_px = float(config.mm_per_px)
    centre = 0.5 * (lo + hi)
    origin = (
        float(centre[0] - 0.5 * config.width_px * mm_per_px),
        float(centre[1] + 0.5 * config.height_px * mm_per_px),
    )
    return Calibration(float(mm_per_px), origin, config.width_px, config.height_px)


def vessel_bounds_mm(phantom: PhantomLike) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) plane corners (x, y) of the union of the vessel tubes."""
    lows, highs = [], []
    for v in phantom.vessels.values():
        c = np.asarray(v.centerline_mm)[:, :2]
        r = np.asarray(v.radius_mm)[:, None]
        lows.append((c - r).min(axis=0))
        highs.append((c + r).max(axis=0))
    return np.min(lows, axis=0), np.max(highs, axis=0)


def _jittered(cal: Calibration, appearance: Appearance) -> Calibration:
    """The calibration seen when the phantom sits shifted/magnified by ``appearance``.

    Shift and magnification keep the view an axis-aligned orthographic map, so the
    calibration stays exact (a rotation jitter could not be expressed by ``Calibration``).
    """
    mm_per_px = cal.mm_per_px / appearance.scale
    cx = cal.origin_mm[0] + 0.5 * cal.width_px * cal.mm_per_px
    cy = cal.origin_mm[1] - 0.5 * cal.height_px * cal.mm_per_px
    # Moving the phantom by +shift is the same as moving the view by -shift.
    cx -= appearance.shift_mm[0]
    cy -= appearance.shift_mm[1]
    origin = (cx - 0.5 * cal.width_px * mm_per_px, cy + 0.5 * cal.height_px * mm_per_px)
    return Calibration(mm_per_px, origin, cal.width_px, cal.height_px)


def _phantom_key(phantom: PhantomLike) -> str:
    h = hashlib.sha1(str(getattr(phantom, "name", "")).encode())
    for name in sorted(phantom.vessels):
        v = phantom.vessels[name]
        h.update(name.encode())
        h.update(np.ascontiguousarray(v.centerline_mm, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(v.radius_mm, dtype=np.float64).tobytes())
    return h.hexdigest()


_SHIFT = 4  # sub-pixel bits for OpenCV drawing
_CACHE_SIZE = 2
# (phantom key, config, appearance) -> (lumen mask, clean background, noisy bank, wire noise). Background
# rendering costs ~0.3 s at 5 MP; episodes on the same phantom reuse it.
_CACHE: OrderedDict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()


def clear_cache() -> None:
    """Drop the cached backgrounds and lumen masks."""
    _CACHE.clear()


# Unit Gaussian noise images of the bank, by (shape, bank size, seed): drawing them costs
# ~60-90 ms per 612x512 bank here, and every new phantom or look needs a bank (the sigma
# scales them). Frames above ~1.5 MP are not kept (160 MB at 5 MP).
_UNIT_NOISE: OrderedDict[tuple, np.ndarray] = OrderedDict()
_UNIT_NOISE_MAX_PX = 1_500_000


def _unit_noise(shape: tuple[int, ...], n: int, seed: int) -> np.ndarray:
    """(2 n, H, W) float32 standard normals, in the order the bank draws them (background k,
    then wire k), from ``seed + 7919``."""
    key = (tuple(shape), int(n), int(seed))
    if key in _UNIT_NOISE:
        _UNIT_NOISE.move_to_end(key)
        return _UNIT_NOISE[key]
    rng = np.random.default_rng(seed + 7919)
    out = np.empty((2 * n, *shape), np.float32)
    for i in range(2 * n):
        out[i] = rng.standard_normal(shape, dtype=np.float32)
    if shape[0] * shape[1] <= _UNIT_NOISE_MAX_PX:
        _UNIT_NOISE[key] = out
        while len(_UNIT_NOISE) > 2:
            _UNIT_NOISE.popitem(last=False)
    return out


class SimCamera:
    """Renders the bench image of a phantom with a wire in it (orthographic, looking down -z).

    The background (light table, silicone block, lumen, walls, outlines, vignetting, blur)
    and a bank of noisy copies are rendered once per phantom/appearance and cached; a frame
    is a copy of one bank image with the wire drawn over it.

    Args:
        phantom: Anything with ``name`` and ``vessels`` (each ``centerline_mm``, ``radius_mm``).
        config: Sensor config.
        appearance: The look; ``None`` is the nominal ``Appearance()``.
    """

    def __init__(
        self,
        phantom: PhantomLike,
        config: CameraConfig | None = None,
        appearance: Appearance | None = None,
    ) -> None:
        self.phantom = phantom
        self.config = config or CameraConfig()
        self._nominal = fit_calibration(phantom, self.config)
        self._key = _phantom_key(phantom)
        self._rng = np.random.default_rng(self.config.seed)
        self._scratch = np.empty((self.config.height_px, self.config.width_px), np.uint8)
        self.set_appearance(appearance or Appearance())

    # ------------------------------------------------------------------ set-up
    def set_appearance(self, appearance: Appearance) -> None:
        """Switch to another look (re-renders the background unless cached)."""
        self.appearance = appearance
        self._cal = _jittered(self._nominal, appearance)
        key = (self._key, self.config, appearance)
        if key in _CACHE:
            _CACHE.move_to_end(key)
        else:
            mask = self._render_lumen_mask()
            clean = self._render_background(mask)
            _CACHE[key] = (mask, clean, *self._noise_banks(clean))
            while len(_CACHE) > _CACHE_SIZE:
                _CACHE.popitem(last=False)
        self._mask, self._clean, self._bank, self._wire_noise = _CACHE[key]
        a = appearance
        lumen = self._gray(a.lumen_level)
        self._wire_gray = self._gray(a.wire_level)
        self._tip_gray = self._gray(a.tip_level)
        self._halo_gray = int(round(0.5 * (self._wire_gray + lumen)))
        # The wire noise is stored offset by +3 sigma; draw the stroke that much darker.
        self._noise_offset = int(min(80, round(3 * self.noise_sigma)))
        # A wire lighter than the lumen (a light-coated wire) cannot be drawn by taking the
        # darker of frame and stroke: it is blended over the frame by its coverage instead.
        self._light_wire = a.wire_level > a.lumen_level or a.tip_level > a.lumen_level
        if not self._light_wire:
            self._wire_gray = max(0, self._wire_gray - self._noise_offset)
            self._tip_gray = max(0, self._tip_gray - self._noise_offset)
            self._halo_gray = max(0, self._halo_gray - self._noise_offset)
        self._wire_px = max(1, int(round(self.config.wire_diameter_mm / self._cal.mm_per_px)))
        self._blur_px = a.blur_sigma_mm / self._cal.mm_per_px

    @property
    def noise_sigma(self) -> float:
        """Sensor noise of a frame pixel: ``Appearance.noise_sigma`` / ``CameraConfig.binning``."""
        return self.appearance.noise_sigma / self.config.binning

    def _gray(self, level: float) -> int:
        a = self.appearance
        value = (level - 0.5) * a.contrast + 0.5 + a.brightness
        return int(np.clip(round(255 * value), 0, 255))

    @property
    def calibration(self) -> Calibration:
        """Calibration of the current view (includes the appearance's shift and scale)."""
        return self._cal

    def lumen_mask(self) -> np.ndarray:
        """Projection of the 3D lumen into the image: bool (H, W), a read-only view."""
        view = self._mask.view()
        view.flags.writeable = False
        return view

    def background(self) -> np.ndarray:
        """The noise-free background (no wire), uint8 (H, W), read-only."""
        view = self._clean.view()
        view.flags.writeable = False
        return view

    def project_px(self, points_mm: np.ndarray) -> np.ndarray:
        """Phantom points (..., 3 or 2) in mm -> pixel coordinates (..., 2)."""
        return self._cal.mm_to_px(points_mm)

    def _render_lumen_mask(self) -> np.ndarray:
        # The orthographic projection of a sphere-swept tube is the union of the discs of
        # its centerline samples (samples are <= 0.5 mm apart, far below the radius).
        cal = self._cal
        mask = np.zeros((cal.height_px, cal.width_px), np.uint8)
        scale = 1 << _SHIFT
        for v in self.phantom.vessels.values():
            # OpenCV puts integer coordinates at pixel centres; the calibration at corners.
            uv = cal.mm_to_px(np.asarray(v.centerline_mm)[:, :2]) - 0.5
            r_px = np.asarray(v.radius_mm) / cal.mm_per_px
            # Fill the gaps between samples too, so a coarse centerline still gives a tube.
            for i in range(len(uv)):
                centre = (int(round(uv[i, 0] * scale)), int(round(uv[i, 1] * scale)))
                cv2.circle(mask, centre, int(round(r_px[i] * scale)), 1, -1, cv2.LINE_8, _SHIFT)
            for i in range(len(uv) - 1):
                thick = int(round(2 * min(r_px[i], r_px[i + 1])))
                if thick >= 2:
                    p = np.round(uv[i : i + 2] * scale).astype(np.int32).reshape(-1, 1, 2)
                    cv2.polylines(mask, [p], False, 1, thick, cv2.LINE_8, _SHIFT)
        return mask.astype(bool)

    def _render_background(self, mask: np.ndarray) -> np.ndarray:
        a = self.appearance
        cal = self._cal
        mm = cal.mm_per_px
        h, w = mask.shape
        m8 = mask.astype(np.uint8)
        # Distances in mm to the lumen boundary, outside and inside (OpenCV's EDT is fast).
        d_out = np.minimum(
            cv2.distanceTransform(1 - m8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * mm, 50
        )
        d_in = np.minimum(cv2.distanceTransform(m8, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * mm, 50)
        img = np.full((h, w), a.background_level, np.float32)
        # Silicone block: the vessels' box with a rim, like a cast phantom.
        lo, hi = vessel_bounds_mm(self.phantom)
        block = cal.mm_to_px(np.array([[lo[0] - 5.0, hi[1] + 5.0], [hi[0] + 5.0, lo[1] - 5.0]]))
        (u0, v0), (u1, v1) = np.clip(np.round(block), 0, [w - 1, h - 1]).astype(int)
        img[v0 : v1 + 1, u0 : u1 + 1] = a.silicone_level
        # Bright wall band just outside the lumen, fading out over ~1.5 mm.
        wall = np.clip(1.0 - d_out / 1.5, 0.0, 1.0)
        img += (a.wall_level - img) * wall * (~mask)
        # Lumen: darker with depth (thicker fluid column toward the centreline).
        depth = np.clip(d_in / 4.0, 0.0, 1.0)
        lumen = a.lumen_level - 0.06 * depth
        img = np.where(mask, lumen, img)
        # Thin dark outline where the wall meets the lumen (refraction at the silicone).
        edge = np.exp(-0.5 * (np.where(mask, d_in, d_out) / 0.15) ** 2)
        img += (a.outline_level - img) * edge * 0.8
        # Ring light: radial fall-off from the image centre.
        yy = (np.arange(h, dtype=np.float32)[:, None] - 0.5 * h) ** 2
        xx = (np.arange(w, dtype=np.float32)[None, :] - 0.5 * w) ** 2
        r2 = (xx + yy) / (0.25 * (w * w + h * h))
        img *= 1.0 - a.vignetting * r2
        if a.light_gradient > 0:  # side light: a linear ramp along its direction
            ca, sa = (
                math.cos(math.radians(a.light_angle_deg)),
                math.sin(math.radians(a.light_angle_deg)),
            )
            # t in [-0.5, 0.5] across the image; y is down, so +90 deg (from the top) is -v.
            t = ca * (np.arange(w, dtype=np.float32)[None, :] / w - 0.5) - sa * (
                np.arange(h, dtype=np.float32)[:, None] / h - 0.5
            )
            img *= 1.0 + a.light_gradient * t / max(abs(ca) + abs(sa), 1e-6)
        out = ((img - 0.5) * a.contrast + 0.5 + a.brightness).astype(np.float32)
        blur_px = a.blur_sigma_mm / mm
        if blur_px > 0.2:
            out = np.asarray(cv2.GaussianBlur(out, (0, 0), blur_px), dtype=np.float32)
        return np.clip(np.round(out * 255.0), 0, 255).astype(np.uint8)

    def _noise_banks(self, clean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noisy copies of the background and offset noise images for the wire stroke.

        Per-frame noise comes from this bank instead of a fresh 5 MP randn (~60 ms) per frame.
        """
        sigma = self.noise_sigma
        offset = int(min(80, round(3 * sigma)))
        shape = (self.config.noise_bank_size, *clean.shape)
        bank = np.empty(shape, np.uint8)
        wire = np.zeros(shape, np.uint8)
        unit = (
            _unit_noise(clean.shape, self.config.noise_bank_size, self.config.seed)
            if sigma > 0
            else None
        )
        for k in range(len(bank)):
            if unit is not None:
                noise = unit[2 * k] * np.float32(sigma)
                bank[k] = np.clip(clean + noise, 0, 255).astype(np.uint8)
                wire_noise = unit[2 * k + 1] * np.float32(sigma) + offset
                wire[k] = np.clip(wire_noise, 0, 2 * offset).astype(np.uint8)
            else:
                bank[k] = clean
        return bank, wire

    # ------------------------------------------------------------------ frames
    def render(
        self, wire_nodes_mm: np.ndarray | None, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """One camera frame with the wire drawn as a dark anti-aliased curve.

        Args:
            wire_nodes_mm: (n, 3) wire polyline from the sheath to the tip, or ``None``.
            rng: Picks the noise; ``None`` uses the camera's own generator.

        Returns:
            uint8 (H, W) frame (a new array).
        """
        rng = self._rng if rng is None else rng
        k = int(rng.integers(len(self._bank)))
        out = self._bank[k].copy()
        if wire_nodes_mm is None or len(wire_nodes_mm) < 2:
            return out
        nodes = np.asarray(wire_nodes_mm, dtype=np.float64)
        uv = self._cal.mm_to_px(nodes[:, :2]) - 0.5  # OpenCV: integers at pixel centres
        n_tip = self._tip_node_count(nodes)
        # One box for the whole wire: drawing in short pieces with their own boxes touches
        # fewer pixels but measured 3x slower here (per-call overhead dominates).
        self._draw_piece(out, k, uv, self._wire_gray)
        if n_tip >= 2:
            self._draw_piece(out, k, uv[len(uv) - n_tip :], self._tip_gray)
        return out

    def _draw_piece(self, out: np.ndarray, k: int, uv: np.ndarray, gray: int) -> None:
        pad = self._wire_px + int(2 * self._blur_px) + 4
        h, w = out.shape
        u0 = max(0, int(np.floor(uv[:, 0].min())) - pad)
        v0 = max(0, int(np.floor(uv[:, 1].min())) - pad)
        u1 = min(w, int(np.ceil(uv[:, 0].max())) + pad + 1)
        v1 = min(h, int(np.ceil(uv[:, 1].max())) + pad + 1)
        if u1 <= u0 or v1 <= v0:
            return  # out of view
        # The opaque wire replaces what is behind it: draw it on a white layer, add sensor
        # noise there (white saturates, so only wire pixels get noisy), take the minimum.
        # The darker tip piece drawn over it agrees on the noise (same image).
        pts = np.round((uv - [u0, v0]) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        if self._light_wire:
            self._blend_piece(out, k, pts, gray, (u0, v0, u1, v1))
            return
        layer = self._scratch[v0:v1, u0:u1]
        layer.fill(255)
        if self._blur_px >= 1.0:
            # A lighter, wider stroke stands in for the blur of the wire's edges.
            thick = self._wire_px + int(round(2 * self._blur_px))
            cv2.polylines(layer, [pts], False, self._halo_gray, thick, cv2.LINE_AA, _SHIFT)
        cv2.polylines(layer, [pts], False, gray, self._wire_px, cv2.LINE_AA, _SHIFT)
        if self._noise_offset > 0:
            cv2.add(layer, self._wire_noise[k][v0:v1, u0:u1], dst=layer)
        cv2.min(out[v0:v1, u0:u1], layer, dst=out[v0:v1, u0:u1])

    def _blend_piece(
        self, out: np.ndarray, k: int, pts: np.ndarray, gray: int, box: tuple[int, int, int, int]
    ) -> None:
        # Coverage of the anti-aliased stroke (the blur halo at half coverage), then
        # out = (1 - a) out + a (gray + sensor noise).
        u0, v0, u1, v1 = box
        cover = self._scratch[v0:v1, u0:u1]
        cover.fill(0)
        if self._blur_px >= 1.0:
            thick = self._wire_px + int(round(2 * self._blur_px))
            cv2.polylines(cover, [pts], False, 128, thick, cv2.LINE_AA, _SHIFT)
        cv2.polylines(cover, [pts], False, 255, self._wire_px, cv2.LINE_AA, _SHIFT)
        alpha = cover.astype(np.float32) * (1.0 / 255.0)
        value = np.float32(gray)
        if self._noise_offset > 0:
            noise = self._wire_noise[k][v0:v1, u0:u1].astype(np.float32) - self._noise_offset
            value = value + noise
        region = out[v0:v1, u0:u1]
        blended = region.astype(np.float32) * (1.0 - alpha) + value * alpha
        region[...] = np.clip(np.round(blended), 0, 255).astype(np.uint8)

    def _tip_node_count(self, nodes: np.ndarray) -> int:
        if self.config.tip_length_mm <= 0:
            return 0
        seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
        from_tip = np.concatenate([[0.0], np.cumsum(seg[::-1])])
        return int(np.searchsorted(from_tip, self.config.tip_length_mm, side="right")) + 1
