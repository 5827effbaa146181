"""Domain randomization of the navigation env: wire, start pose, camera, tip detection.

Each field of :class:`RandomizationConfig` perturbs one thing per episode, drawn from the
episode seed (``env.np_random``); all are off by default, so an env without randomization
draws exactly what it drew before the option existed. The values of one episode are a
:class:`Draw`, also put into the reset ``info`` (``info["randomization"]``).

Four independent streams (wire, start, camera, tip) come from one ``SeedSequence`` of the
episode, so turning one group on does not change what another draws.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kvd.perception.tip import TipDetection, TipDetector

Range = tuple[float, float]


def _range(value: Any, name: str, lo: float, hi: float) -> Range | None:
    """Validate an optional (low, high) pair inside [lo, hi]; lists (JSON) become tuples."""
    if value is None:
        return None
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(
            f"RandomizationConfig.{name} must be None or a (low, high) pair, got {value!r}"
        ) from None
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
        raise ValueError(
            f"RandomizationConfig.{name} must be a (low, high) pair with {lo} <= low <= high "
            f"<= {hi}, got {value!r}"
        )
    return (a, b)


#: The fields of each randomization group (``kvd train --randomize GROUP``).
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


@dataclass(frozen=True)
class RandomizationConfig:
    """What the env draws anew at every reset (all off by default).

    Wire (applied by building a new ``kvd.sim.rod.Guidewire`` from the platform's
    ``RodConfig`` with the drawn values, :meth:`kvd.sim.SimPlatform.set_wire`):

    Attributes:
        tip_angle_deg: (low, high) of ``RodConfig.tip_angle_deg``, uniform (e.g. (30, 60)).
        tip_length_mm: (low, high) of ``RodConfig.tip_curve_length_mm`` (the length of the
            angled tip), uniform.
        shaft_stiffness_scale: (low, high) factor on the shaft EI, log-uniform.
        tip_stiffness_scale: (low, high) factor on the soft tip's EI, log-uniform.
        friction_coefficient: (low, high) of the wall friction mu, uniform.
        start_depth_mm: The sheath moves along the descending aorta by up to +-this.
        start_tilt_deg: The insertion direction tilts by up to this, about a random axis.
        start_insertion_mm: The initial inserted length changes by up to +-this.
        appearance: Look of the bench drawn per episode (``kvd.sim.AppearanceConfig``:
            brightness, contrast, sensor noise, blur, vignetting); its ``shift_mm`` and
            ``scale`` must be 0 and (1, 1): the camera pose jitter is the next two fields.
        camera_shift_mm: The phantom moves on the camera plane by up to +-this on each axis.
        camera_scale: The magnification changes by up to +-this fraction (camera height).
        tip_noise_px: (low, high) of the standard deviation of Gaussian noise added to every
            tip detection (full-resolution px; one value drawn per episode). The shipped
            YOLOv8 detector's error on 2448x2048 sim frames: median 0.86 px, p95 3 px
            (``tip_yolov8n.md``).
        tip_dropout: Probability that a detection after the first frame of an episode is
            missed (the tracker holds the last tip for up to two frames, then loses it).

    Tests: ``tests/envs/test_randomization.py`` checks that each field changes what it says
    and that an episode seed gives the same draw.
    """

    tip_angle_deg: Range | None = None
    tip_length_mm: Range | None = None
    shaft_stiffness_scale: Range | None = None
    tip_stiffness_scale: Range | None = None
    friction_coefficient: Range | None = None
    start_depth_mm: float = 0.0
    start_tilt_deg: float = 0.0
    start_insertion_mm: float = 0.0
    appearance: Any = None  # kvd.sim.AppearanceConfig (a dict from JSON is converted)
    camera_shift_mm: float = 0.0
    camera_scale: float = 0.0
    tip_noise_px: Range | None = None
    tip_dropout: float = 0.0

    def __post_init__(self) -> None:
        ranges = {
            "tip_angle_deg": (1.0, 120.0),
            "tip_length_mm": (1.0, 60.0),
            "shaft_stiffness_scale": (0.01, 100.0),
            "tip_stiffness_scale": (0.01, 100.0),
            "friction_coefficient": (0.0, 1.0),
            "tip_noise_px": (0.0, 200.0),
        }
        for name, (lo, hi) in ranges.items():
            object.__setattr__(self, name, _range(getattr(self, name), name, lo, hi))
        scalars = {
            "start_depth_mm": (0.0, 30.0),
            "start_tilt_deg": (0.0, 20.0),
            "start_insertion_mm": (0.0, 15.0),
            "camera_shift_mm": (0.0, 20.0),
            "camera_scale": (0.0, 0.3),
            "tip_dropout": (0.0, 0.9),
        }
        for name, (lo, hi) in scalars.items():
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"RandomizationConfig.{name} must be in [{lo}, {hi}], got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.appearance is not None:
            from kvd.sim.camera import Appearance, AppearanceConfig

            a = self.appearance
            if isinstance(a, dict):
                fields: dict[str, Any] = {
                    k: tuple(v) if isinstance(v, list) else v for k, v in a.items()
                }
                if isinstance(fields.get("base"), dict):  # the look it draws around, from JSON
                    base: dict[str, Any] = {
                        k: tuple(v) if isinstance(v, list) else v for k, v in fields["base"].items()
                    }
                    fields["base"] = Appearance(**base)
                a = AppearanceConfig(**fields)
                object.__setattr__(self, "appearance", a)
            if not isinstance(a, AppearanceConfig):
                raise ValueError(
                    f"RandomizationConfig.appearance must be None or an AppearanceConfig, got {a!r}"
                )
            if a.shift_mm != 0.0 or tuple(a.scale) != (1.0, 1.0):
                raise ValueError(
                    "RandomizationConfig.appearance: set its shift_mm = 0 and scale = (1, 1); "
                    "the camera pose jitter is camera_shift_mm and camera_scale"
                )

    # ------------------------------------------------------------------ groups
    def _on(self, group: str) -> bool:
        return any(getattr(self, f) is not None and getattr(self, f) != 0.0 for f in GROUPS[group])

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
        """JSON-able dict (the form ``TrainConfig.env`` stores)."""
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
        """The set ``kvd train --randomize`` turns on (see ``docs/generalization.md``).

        Wire: tip angle 30-60 deg over 14-26 mm (the rod default: 45 over 20), shaft and
        tip stiffness x0.5-2, friction 0.04-0.15 (mu 0.08 in the middle). Start: sheath +-5 mm
        along the aorta, tilted up to 3 deg, +-5 mm of initial insertion. Camera: the
        perception training's look (``AppearanceConfig()`` without its pose part), +-2 mm
        of shift and +-2% of scale. Tip: noise of 0-3 full-res px (the YOLOv8 detector's p95
        error is 3 px) and 2% dropped detections.
        """
        from kvd.sim.camera import AppearanceConfig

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


@dataclass(frozen=True)
class Draw:
    """The randomized values of one episode (None: that group is off)."""

    rod: dict[str, float] | None = None
    start_position_mm: np.ndarray | None = None
    start_direction: np.ndarray | None = None
    appearance: Any = None
    tip_noise_px: float = 0.0
    tip_dropout: float = 0.0
    tip_seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def info(self) -> dict[str, Any]:
        """JSON-able summary for the reset ``info``."""
        out: dict[str, Any] = {}
        if self.rod is not None:
            out["rod"] = dict(self.rod)
        if self.start_position_mm is not None:
            out["start_position_mm"] = self.start_position_mm.tolist()
            out["start_direction"] = (
                None if self.start_direction is None else self.start_direction.tolist()
            )
        if self.appearance is not None:
            out["appearance"] = dataclasses.asdict(self.appearance)
        if self.tip_noise_px or self.tip_dropout:
            out["tip_noise_px"] = self.tip_noise_px
            out["tip_dropout"] = self.tip_dropout
        return out


def draw(
    config: RandomizationConfig,
    rng: np.random.Generator,
    *,
    base_rod: Any,
    phantom: Any,
) -> Draw:
    """The randomized values of one episode.

    Args:
        config: What to randomize.
        rng: The episode's generator (one integer is drawn from it).
        base_rod: The platform's own ``RodConfig`` the wire values replace.
        phantom: The episode's phantom (its aorta and start pose), or None.
    """
    wire_rng, start_rng, camera_rng, tip_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(int(rng.integers(2**63))).spawn(4)
    )
    c = config
    rod = None
    if c.wire or c.start_insertion_mm:
        rod = {}
        if c.tip_angle_deg is not None:
            rod["tip_angle_deg"] = float(wire_rng.uniform(*c.tip_angle_deg))
        if c.tip_length_mm is not None:
            rod["tip_curve_length_mm"] = float(wire_rng.uniform(*c.tip_length_mm))
        if c.shaft_stiffness_scale is not None:
            k = _log_uniform(wire_rng, c.shaft_stiffness_scale)
            rod["shaft_bending_stiffness_nmm2"] = base_rod.shaft_bending_stiffness_nmm2 * k
        if c.tip_stiffness_scale is not None:
            k = _log_uniform(wire_rng, c.tip_stiffness_scale)
            rod["tip_bending_stiffness_nmm2"] = base_rod.tip_bending_stiffness_nmm2 * k
        if c.friction_coefficient is not None:
            rod["friction_coefficient"] = float(wire_rng.uniform(*c.friction_coefficient))
        if c.start_insertion_mm:
            d = float(start_rng.uniform(-1.0, 1.0)) * c.start_insertion_mm
            lo = base_rod.min_inserted_mm + 1.0
            rod["initial_inserted_mm"] = max(base_rod.initial_inserted_mm + d, lo)
    position = direction = None
    if (c.start_depth_mm or c.start_tilt_deg) and phantom is not None:
        position, direction = _start_pose(phantom, c, start_rng)
    appearance = None
    if c.camera:
        from kvd.sim.camera import Appearance

        a = c.appearance.sample(camera_rng) if c.appearance is not None else Appearance()
        shift = camera_rng.uniform(-1.0, 1.0, size=2) * c.camera_shift_mm
        scale = 1.0 + float(camera_rng.uniform(-1.0, 1.0)) * c.camera_scale
        appearance = dataclasses.replace(
            a, shift_mm=(float(shift[0]), float(shift[1])), scale=scale
        )
    noise = float(tip_rng.uniform(*c.tip_noise_px)) if c.tip_noise_px is not None else 0.0
    return Draw(
        rod=rod,
        start_position_mm=position,
        start_direction=direction,
        appearance=appearance,
        tip_noise_px=noise,
        tip_dropout=c.tip_dropout,
        tip_seed=int(tip_rng.integers(2**63)),
    )


def _log_uniform(rng: np.random.Generator, pair: Range) -> float:
    return float(math.exp(rng.uniform(math.log(pair[0]), math.log(pair[1]))))


def _start_pose(
    phantom: Any, c: RandomizationConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The sheath moved along the aorta's centerline and its direction tilted."""
    aorta = phantom.vessels["aorta"]
    depth = float(phantom.params.get("start_depth_mm", 0.0))
    s = max(depth + float(rng.uniform(-1.0, 1.0)) * c.start_depth_mm, 0.0)
    position = aorta.point_at(s)
    direction = aorta.point_at(s + 1.0) - position
    direction /= np.linalg.norm(direction)
    tilt = math.radians(float(rng.uniform(0.0, c.start_tilt_deg)))
    azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
    if tilt > 0:
        # Two unit vectors normal to the direction; tilt toward their combination.
        helper = np.array([0.0, 0.0, 1.0]) if abs(direction[2]) < 0.9 else np.array([1.0, 0, 0])
        u = np.cross(direction, helper)
        u /= np.linalg.norm(u)
        v = np.cross(direction, u)
        normal = math.cos(azimuth) * u + math.sin(azimuth) * v
        direction = math.cos(tilt) * direction + math.sin(tilt) * normal
    return position, direction / np.linalg.norm(direction)


class PerturbedTipDetector(TipDetector):
    """Adds Gaussian noise to another detector's tips and drops some detections.

    The first detection after :meth:`begin` is never dropped (an episode needs a start tip).

    Args:
        inner: The detector (oracle or YOLOv8).
    """

    def __init__(self, inner: TipDetector) -> None:
        self.inner = inner
        self.noise_px = 0.0
        self.dropout = 0.0
        self._rng = np.random.default_rng(0)
        self._first = True

    def begin(self, noise_px: float, dropout: float, seed: int) -> None:
        """Start an episode: noise sigma (frame px), drop probability, seed."""
        self.noise_px = float(noise_px)
        self.dropout = float(dropout)
        self._rng = np.random.default_rng(seed)
        self._first = True

    def set_sheath(self, sheath_px: np.ndarray | None, radius_px: float) -> None:
        super().set_sheath(sheath_px, radius_px)
        self.inner.set_sheath(sheath_px, radius_px)

    def detect(self, frame: np.ndarray, hint_px: np.ndarray | None = None) -> TipDetection | None:
        det = self.inner.detect(frame, hint_px)
        # Draw both numbers every frame, so the noise sequence does not depend on the drops.
        u = float(self._rng.uniform())
        noise = self._rng.normal(0.0, 1.0, size=2) * self.noise_px
        first, self._first = self._first, False
        if det is None or (not first and u < self.dropout):
            return None
        if self.noise_px > 0:
            h, w = np.shape(frame)[:2]
            tip = np.clip(det.tip_px + noise, 0.0, [w - 1e-6, h - 1e-6])
            det = TipDetection(tip, det.confidence, det.box_px)
        return det
