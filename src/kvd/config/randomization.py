"""Domain randomization settings: what the env draws anew at every reset (all off by default).

The draws themselves are :mod:`kvd.envs.randomization`; ``docs/generalization.md`` gives the
ranges of :meth:`RandomizationConfig.standard`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from kvd.config.appearance import Appearance, AppearanceConfig
from kvd.validation import spec, validate

Range = tuple[float, float]

#: The fields of each randomization group (``--randomize GROUP``).
GROUPS: dict[str, tuple[str, ...]] = {
    "wire": (
        "tip_angle_deg",
        "tip_length_mm",
        "shaft_stiffness_scale",
        "tip_stiffness_scale",
        "friction_coefficient",
    ),
    "start": ("start_depth_mm", "start_tilt_deg", "start_insertion_mm"),
    "camera": ("appearance", "camera_shift_mm", "camera_scale"),
    "tip": ("tip_noise_px", "tip_dropout"),
}
# Fields that are off when None (the others are off at 0).
_RANGES = {*GROUPS["wire"], "appearance", "tip_noise_px"}


def _pair(lo: float, hi: float) -> Any:
    return spec(None, ge=lo, le=hi, length=2, ordered=True, optional=True)


@dataclass(frozen=True)
class RandomizationConfig:
    """What the env draws anew at every reset (all off by default).

    The wire values build a new ``kvd.sim.rod.Guidewire`` from the platform's ``RodConfig``
    (:meth:`kvd.sim.SimPlatform.set_wire`).

    Attributes:
        tip_angle_deg: (low, high) of ``RodConfig.tip_angle_deg``, uniform.
        tip_length_mm: (low, high) of ``RodConfig.tip_curve_length_mm``, uniform.
        shaft_stiffness_scale: (low, high) factor on the shaft EI, log-uniform.
        tip_stiffness_scale: (low, high) factor on the soft tip's EI, log-uniform.
        friction_coefficient: (low, high) of the wall friction mu, uniform.
        start_depth_mm: The sheath moves along the descending aorta by up to +-this.
        start_tilt_deg: The insertion direction tilts by up to this, about a random axis.
        start_insertion_mm: The initial inserted length changes by up to +-this.
        appearance: Look of the bench drawn per episode (brightness, contrast, sensor noise,
            blur, vignetting); its ``shift_mm`` and ``scale`` must be 0 and (1, 1): the camera
            pose jitter is the next two fields.
        camera_shift_mm: The phantom moves on the camera plane by up to +-this on each axis.
        camera_scale: The magnification changes by up to +-this fraction (camera height).
        tip_noise_px: (low, high) of the standard deviation of Gaussian noise added to every
            tip detection (full-resolution px; one value drawn per episode).
        tip_dropout: Probability that a detection after the first frame of an episode is
            missed (the tracker holds the last tip for up to two frames, then loses it).
    """

    tip_angle_deg: Range | None = _pair(1.0, 120.0)
    tip_length_mm: Range | None = _pair(1.0, 60.0)
    shaft_stiffness_scale: Range | None = _pair(0.01, 100.0)
    tip_stiffness_scale: Range | None = _pair(0.01, 100.0)
    friction_coefficient: Range | None = _pair(0.0, 1.0)
    start_depth_mm: float = spec(0.0, ge=0.0, le=30.0)
    start_tilt_deg: float = spec(0.0, ge=0.0, le=20.0)
    start_insertion_mm: float = spec(0.0, ge=0.0, le=15.0)
    appearance: AppearanceConfig | None = None
    camera_shift_mm: float = spec(0.0, ge=0.0, le=20.0)
    camera_scale: float = spec(0.0, ge=0.0, le=0.3)
    tip_noise_px: Range | None = _pair(0.0, 200.0)
    tip_dropout: float = spec(0.0, ge=0.0, le=0.9)

    def __post_init__(self) -> None:
        validate(self)
        a = self.appearance
        if isinstance(a, dict):  # from JSON
            fields: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in a.items()
            }
            if isinstance(fields.get("base"), dict):
                base = {
                    k: tuple(v) if isinstance(v, list) else v for k, v in fields["base"].items()
                }
                fields["base"] = Appearance(**base)
            a = AppearanceConfig(**fields)
            object.__setattr__(self, "appearance", a)
        if a is not None and not isinstance(a, AppearanceConfig):
            raise ValueError(
                f"RandomizationConfig.appearance must be None or an AppearanceConfig, got {a!r}"
            )
        if a is not None and (a.shift_mm != 0.0 or tuple(a.scale) != (1.0, 1.0)):
            raise ValueError(
                "RandomizationConfig.appearance: set its shift_mm = 0 and scale = (1, 1); "
                "the camera pose jitter is camera_shift_mm and camera_scale"
            )

    # ------------------------------------------------------------------ groups
    def _on(self, group: str) -> bool:
        return any(getattr(self, f) is not None and getattr(self, f) != 0.0 for f in GROUPS[group])

    def groups_on(self) -> tuple[str, ...]:
        """The groups with anything drawn (``wire``, ``start``, ``camera``, ``tip``)."""
        return tuple(g for g in GROUPS if self._on(g))

    @property
    def wire(self) -> bool:
        """Whether any wire property is drawn."""
        return self._on("wire")

    @property
    def start(self) -> bool:
        """Whether the start pose is drawn."""
        return self._on("start")

    @property
    def camera(self) -> bool:
        """Whether the camera's look or pose is drawn."""
        return self._on("camera")

    @property
    def tip(self) -> bool:
        """Whether tip detections are perturbed."""
        return self._on("tip")

    @property
    def enabled(self) -> bool:
        """Whether anything is randomized."""
        return self.wire or self.start or self.camera or self.tip

    # ------------------------------------------------------------------ (de)serialization
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_any(cls, value: Any) -> RandomizationConfig:
        """A config from a config, a dict (JSON) or None (off)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            known = {f.name for f in dataclasses.fields(cls)}
            unknown = set(value) - known
            if unknown:
                raise ValueError(f"RandomizationConfig: unknown fields {sorted(unknown)}")
            return cls(**value)
        raise ValueError(f"randomization must be a RandomizationConfig or a dict, got {value!r}")

    @classmethod
    def standard(cls) -> RandomizationConfig:
        """The set ``--randomize`` turns on.

        Wire: tip angle 30-60 deg over 14-26 mm (the rod default: 45 over 20), shaft and tip
        stiffness x0.5-2, friction 0.04-0.15. Start: sheath +-5 mm along the aorta, tilted up to
        3 deg, +-5 mm of initial insertion. Camera: the perception training's look without its
        pose part, +-2 mm of shift and +-2% of scale. Tip: noise of 0-3 full-res px (the YOLOv8
        detector's p95 error) and 2% dropped detections.
        """
        return cls(
            tip_angle_deg=(30.0, 60.0),
            tip_length_mm=(14.0, 26.0),
            shaft_stiffness_scale=(0.5, 2.0),
            tip_stiffness_scale=(0.5, 2.0),
            friction_coefficient=(0.04, 0.15),
            start_depth_mm=5.0,
            start_tilt_deg=3.0,
            start_insertion_mm=5.0,
            appearance=AppearanceConfig(shift_mm=0.0, scale=(1.0, 1.0)),
            camera_shift_mm=2.0,
            camera_scale=0.02,
            tip_noise_px=(0.0, 3.0),
            tip_dropout=0.02,
        )

    @classmethod
    def groups(cls, names: Any) -> RandomizationConfig:
        """:meth:`standard` with only the named groups on (``wire``, ``start``, ``camera``,
        ``tip``; ``all``: every one)."""
        names = set(names)
        unknown = names - {*GROUPS, "all"}
        if unknown:
            raise ValueError(
                f"randomization groups must be some of {(*GROUPS, 'all')}, got {sorted(unknown)}"
            )
        chosen = set(GROUPS) if "all" in names else names
        off: dict[str, Any] = {
            f: None if f in _RANGES else 0.0 for g in GROUPS if g not in chosen for f in GROUPS[g]
        }
        return dataclasses.replace(cls.standard(), **off)

    def describe(self) -> list[str]:
        """One line per randomized field (empty when nothing is): for run logs and model cards."""
        out = []
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None or v == 0.0:
                continue
            if f.name == "appearance":
                a = v
                v = (
                    f"brightness {a.brightness}, contrast {a.contrast}, noise sigma "
                    f"{a.noise_sigma}, blur {a.blur_sigma_mm} mm, vignetting {a.vignetting}"
                )
            elif isinstance(v, tuple):
                v = f"{v[0]:g}-{v[1]:g}"
            elif f.name == "start_tilt_deg":
                v = f"up to {v:g}"
            elif f.name in ("start_depth_mm", "start_insertion_mm", "camera_shift_mm"):
                v = f"+-{v:g}"
            elif f.name == "camera_scale":
                v = f"+-{100 * v:g}%"
            elif f.name == "tip_dropout":
                v = f"{100 * v:g}%"
            out.append(f"{f.name}: {v}")
        return out
