"""The look of the simulated bench: one concrete appearance, and the ranges it is drawn from.

Settings only (no rendering): the camera (:mod:`kvd.sim.camera`) draws frames with an
:class:`Appearance`; domain randomization and perception training draw one per episode or
frame from an :class:`AppearanceConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from kvd.validation import spec, validate


@dataclass(frozen=True)
class Appearance:
    """One concrete look of the bench (what ``AppearanceConfig.sample`` draws).

    Gray levels are fractions of full scale before the global brightness/contrast.

    Attributes:
        brightness: Added to every level (fraction of full scale).
        contrast: Levels are scaled about mid-gray by this factor.
        noise_sigma: Standard deviation of the sensor noise (gray levels of 255).
        blur_sigma_mm: Lens/focus blur (Gaussian sigma on the phantom plane).
        vignetting: Fractional darkening at the image corners from the ring light.
        shift_mm: Phantom offset (x, y) from the nominal pose on the plane.
        scale: Magnification relative to the nominal view (camera height jitter).
        background_level: Light table behind the phantom.
        silicone_level: The silicone block.
        lumen_level: Lumen (fluid-filled, slightly darker).
        wall_level: Bright rim of the vessel wall just outside the lumen.
        outline_level: Thin dark line at the lumen boundary.
        wire_level: Wire shaft.
        tip_level: Distal tip (darker than the shaft).
        light_gradient: Side light: relative brightness change across the image along
            ``light_angle_deg`` (0: the ring light alone; 0.4: one side 40% brighter than the
            other). Not randomized in training (see :func:`foreign_style`).
        light_angle_deg: Direction the side light comes from (0: from the right, 90: from
            the top), degrees.
    """

    brightness: float = spec(0.0, ge=-0.5, le=0.5)
    contrast: float = spec(1.0, ge=0.2, le=5.0)
    noise_sigma: float = spec(3.0, ge=0.0, le=40.0)
    blur_sigma_mm: float = spec(0.08, ge=0.0, le=2.0)
    vignetting: float = spec(0.25, ge=0.0, lt=1.0)
    shift_mm: tuple[float, float] = spec((0.0, 0.0), length=2)
    scale: float = spec(1.0, ge=0.5, le=2.0)
    background_level: float = spec(0.86, ge=0.0, le=1.0)
    silicone_level: float = spec(0.80, ge=0.0, le=1.0)
    lumen_level: float = spec(0.68, ge=0.0, le=1.0)
    wall_level: float = spec(0.93, ge=0.0, le=1.0)
    outline_level: float = spec(0.50, ge=0.0, le=1.0)
    wire_level: float = spec(0.16, ge=0.0, le=1.0)
    tip_level: float = spec(0.06, ge=0.0, le=1.0)
    light_gradient: float = spec(0.0, ge=0.0, le=1.5)
    light_angle_deg: float = spec(0.0)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class AppearanceConfig:
    """Ranges for appearance randomization (perception training); each is (low, high).

    Attributes:
        brightness: Range of ``Appearance.brightness``.
        contrast: Range of ``Appearance.contrast``.
        noise_sigma: Range of ``Appearance.noise_sigma``.
        blur_sigma_mm: Range of ``Appearance.blur_sigma_mm``.
        vignetting: Range of ``Appearance.vignetting``.
        shift_mm: Largest |offset| of the phantom on each plane axis.
        scale: Range of ``Appearance.scale``.
        base: The appearance the sampled fields are drawn into (gray levels, side light);
            the default is the nominal look, whose levels training never changes.
    """

    brightness: tuple[float, float] = spec((-0.08, 0.08), length=2, ordered=True)
    contrast: tuple[float, float] = spec((0.8, 1.2), length=2, ordered=True)
    noise_sigma: tuple[float, float] = spec((1.0, 7.0), length=2, ordered=True)
    blur_sigma_mm: tuple[float, float] = spec((0.0, 0.2), length=2, ordered=True)
    vignetting: tuple[float, float] = spec((0.1, 0.4), length=2, ordered=True)
    shift_mm: float = spec(3.0, ge=0.0, le=50.0)
    scale: tuple[float, float] = spec((0.97, 1.03), length=2, ordered=True)
    base: Appearance = field(default_factory=Appearance)

    def __post_init__(self) -> None:
        validate(self)
        if isinstance(self.base, dict):  # from a config file
            object.__setattr__(self, "base", Appearance(**self.base))

    def sample(self, rng: np.random.Generator) -> Appearance:
        """Draw one appearance; the same rng state gives the same appearance."""

        def u(pair: tuple[float, float]) -> float:
            return float(rng.uniform(pair[0], pair[1]))

        shift = rng.uniform(-self.shift_mm, self.shift_mm, size=2)
        return replace(
            self.base,
            brightness=u(self.brightness),
            contrast=u(self.contrast),
            noise_sigma=u(self.noise_sigma),
            blur_sigma_mm=u(self.blur_sigma_mm),
            vignetting=u(self.vignetting),
            shift_mm=(float(shift[0]), float(shift[1])),
            scale=u(self.scale),
        )
