"""The simulated bench: guidewire physics in a phantom, the feeding robot's rules, the top camera."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kvd.platform import Calibration, MotionReport, Platform
from kvd.robot import ActionLimits, MotorConfig, rotation_time_ms, translation_time_ms
from kvd.sim.camera import Appearance, AppearanceConfig, CameraConfig, SimCamera


@dataclass(frozen=True)
class StartJitterConfig:
    """Per-episode randomization of the start, drawn from the reset seed.

    Attributes:
        insertion_mm: Largest |change| of the initial inserted length (uniform).
        rotation_deg: Largest |extra| initial rotation (uniform).
    """

    insertion_mm: float = 2.0
    rotation_deg: float = 10.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.insertion_mm) and 0 <= self.insertion_mm <= 20):
            raise ValueError(
                f"StartJitterConfig.insertion_mm must be in [0, 20], got {self.insertion_mm!r}"
            )
        if not (math.isfinite(self.rotation_deg) and 0 <= self.rotation_deg <= 180):
            raise ValueError(
                f"StartJitterConfig.rotation_deg must be in [0, 180], got {self.rotation_deg!r}"
            )


@dataclass(frozen=True)
class GroundTruth:
    """Simulator state the camera image encodes (for tests, oracle tip detection, evaluation).

    Attributes:
        tip_mm: (3,) tip position in the phantom frame.
        tip_px: (2,) tip in image pixels (calibration of the current view).
        tip_direction: (3,) unit tangent at the tip, pointing distally.
        wire_mm: (n, 3) inserted wire nodes, sheath to tip.
        wire_px: (n, 2) the same in pixels.
        lumen_mask: bool (H, W) projection of the lumen into the image.
    """

    tip_mm: np.ndarray
    tip_px: np.ndarray
    tip_direction: np.ndarray
    wire_mm: np.ndarray
    wire_px: np.ndarray
    lumen_mask: np.ndarray


@dataclass(frozen=True)
class SimState:
    """What :meth:`SimPlatform.state` saves.

    Attributes:
        wire: ``Guidewire.state()`` of the platform's wire.
        accumulated_translation_mm: The robot's accumulated translation (movement range).
    """

    wire: dict[str, np.ndarray]
    accumulated_translation_mm: float


class SimPlatform(Platform):
    """A :class:`kvd.platform.Platform` backed by the rod simulator and the sim camera.

    Args:
        phantom: The phantom; ``None`` is ``Phantom.default()``.
        rod: Guidewire physics config (``kvd.sim.rod.RodConfig``); ``None`` is its default.
        camera: Camera config.
        motor: Motor/transmission parameters for the motor times.
        limits: Per-step limits S/R and the movement range [-d_b, d_f].
        appearance: ``None`` for the nominal look, an ``Appearance`` for a fixed look, or an
            ``AppearanceConfig`` to draw a new look from each reset's seed (perception data).
        jitter: Start randomization per reset; ``None`` is ``StartJitterConfig()``; use
            ``StartJitterConfig(0, 0)`` for identical starts.
    """

    def __init__(
        self,
        phantom: Any = None,
        rod: Any = None,
        camera: CameraConfig | None = None,
        motor: MotorConfig | None = None,
        limits: ActionLimits | None = None,
        appearance: Appearance | AppearanceConfig | None = None,
        jitter: StartJitterConfig | None = None,
    ) -> None:
        from kvd.sim.rod import Guidewire, RodConfig

        if phantom is None:
            from kvd.phantom import Phantom

            phantom = Phantom.default()
        self._phantom = phantom
        self.motor = motor or MotorConfig()
        self.limits = limits or ActionLimits()
        self.jitter = jitter or StartJitterConfig()
        self._appearance_config = appearance if isinstance(appearance, AppearanceConfig) else None
        fixed = appearance if isinstance(appearance, Appearance) else None
        self.camera = SimCamera(phantom, camera, fixed)
        self.rod = Guidewire(
            phantom.sdf, phantom.start_position_mm, phantom.start_direction, rod or RodConfig()
        )
        self.rod.reset(rotation_deg=0.0)
        self._start_inserted_mm = float(self.rod.inserted_mm)
        self._accumulated_mm = 0.0
        self._noise_rng = np.random.default_rng(0)
        self.reset(seed=0)

    @property
    def phantom(self) -> Any:
        """The phantom the wire is in."""
        return self._phantom

    @property
    def calibration(self) -> Calibration:
        return self.camera.calibration

    @property
    def accumulated_translation_mm(self) -> float:
        return self._accumulated_mm

    @property
    def start_inserted_mm(self) -> float:
        """Inserted length at the start (before this episode's jitter)."""
        return self._start_inserted_mm

    def set_wire(
        self,
        rod: Any = None,
        start_position_mm: np.ndarray | None = None,
        start_direction: np.ndarray | None = None,
    ) -> None:
        """Replace the guidewire: a new ``kvd.sim.rod.Guidewire`` with ``rod`` (a ``RodConfig``;
        None keeps the current one) fed from the given sheath pose (None: the phantom's).

        Domain randomization uses it to draw a wire per episode; call :meth:`reset` next.
        """
        from kvd.sim.rod import Guidewire

        phantom = self._phantom
        position = phantom.start_position_mm if start_position_mm is None else start_position_mm
        direction = phantom.start_direction if start_direction is None else start_direction
        self.rod = Guidewire(phantom.sdf, position, direction, rod or self.rod.config)
        self.rod.reset(rotation_deg=0.0)
        self._start_inserted_mm = float(self.rod.inserted_mm)
        self._accumulated_mm = 0.0

    @property
    def sheath_px(self) -> np.ndarray:
        """Where the wire leaves the sheath in the image, px (current view)."""
        return self.calibration.mm_to_px(self.rod.sheath_position_mm[:2])

    def set_appearance(self, appearance: Appearance) -> None:
        """Show the bench with another look and camera pose from now on (the calibration
        follows the appearance's shift and scale)."""
        self.camera.set_appearance(appearance)

    def reset(self, seed: int | None = None, *, rotation_deg: float = 0.0) -> None:
        """Re-initialise the wire at the start with ``rotation_deg`` (plus the seed's jitter).

        The seed also draws the sensor noise sequence and, with an ``AppearanceConfig``, the
        look of the bench, so each seed is a distinct, reproducible trial.
        """
        if not math.isfinite(rotation_deg):
            raise ValueError(f"rotation_deg must be finite, got {rotation_deg!r}")
        rng = np.random.default_rng(seed)
        d_ins = rng.uniform(-1.0, 1.0) * self.jitter.insertion_mm
        d_rot = rng.uniform(-1.0, 1.0) * self.jitter.rotation_deg
        if self._appearance_config is not None:
            self.camera.set_appearance(self._appearance_config.sample(rng))
        self._noise_rng = np.random.default_rng(rng.integers(2**63))
        inserted = self._start_inserted_mm + d_ins
        self.rod.reset(rotation_deg=rotation_deg + d_rot, inserted_mm=inserted)
        self._accumulated_mm = 0.0

    def capture(self) -> np.ndarray:
        """Render the current camera frame (uint8, H x W)."""
        return self.camera.render(self.rod.nodes_mm, rng=self._noise_rng)

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        """Rotate, then push/pull the wire at the robot; report what was executed.

        Raises:
            ValueError: A command is not finite or exceeds the per-step limits S or R.
        """
        t = float(translation_mm)
        r = float(rotation_deg)
        lim = self.limits
        if not (math.isfinite(t) and math.isfinite(r)):
            raise ValueError(
                f"move command must be finite, got ({translation_mm!r}, {rotation_deg!r})"
            )
        if abs(t) > lim.max_translation_mm + 1e-9:
            raise ValueError(
                f"translation_mm={t:g} exceeds the per-step limit S = "
                f"{lim.max_translation_mm:g} mm (ActionLimits.max_translation_mm)"
            )
        if abs(r) > lim.max_rotation_deg + 1e-9:
            raise ValueError(
                f"rotation_deg={r:g} exceeds the per-step limit R = "
                f"{lim.max_rotation_deg:g} deg (ActionLimits.max_rotation_deg)"
            )
        target = self._accumulated_mm + t
        if not lim.in_range(target):
            return MotionReport(
                commanded_translation_mm=t,
                commanded_rotation_deg=r,
                translation_mm=0.0,
                rotation_deg=0.0,
                push_time_ms=0.0,
                rotate_time_ms=0.0,
                tip_advance_mm=0.0,
                refused=True,
                message=(
                    f"refused: accumulated translation would be {target:.2f} mm, outside the "
                    f"movement range [-{lim.backward_range_mm:g}, {lim.forward_range_mm:g}] mm"
                ),
            )
        res = self.rod.step(t, r)
        self._accumulated_mm += float(res.translation_mm)
        message = ""
        if res.stalled:
            message = (
                f"stalled: tip advanced {res.tip_advance_mm:.2f} mm for "
                f"{res.translation_mm:.2f} mm fed"
            )
        elif abs(res.translation_mm - t) > 1e-6:
            message = f"wire clamped: fed {res.translation_mm:.2f} of {t:.2f} mm"
        return MotionReport(
            commanded_translation_mm=t,
            commanded_rotation_deg=r,
            translation_mm=float(res.translation_mm),
            rotation_deg=float(res.rotation_deg),
            push_time_ms=translation_time_ms(res.translation_mm, self.motor),
            rotate_time_ms=rotation_time_ms(res.rotation_deg, self.motor),
            stalled=bool(res.stalled),
            tip_advance_mm=float(res.tip_advance_mm),
            message=message,
            extra={
                "max_penetration_mm": float(res.max_penetration_mm),
                "max_stretch": float(res.max_stretch),
                "n_increments": float(res.n_increments),
            },
        )

    def state(self) -> SimState:
        """A snapshot of the bench (the wire and the robot's movement-range count), for
        :meth:`set_state`: a ground-truth controller can try a move and take it back."""
        return SimState(self.rod.state(), self._accumulated_mm)

    def set_state(self, state: SimState) -> None:
        """Put the bench back into a :meth:`state` of its current wire; the same moves then
        give the same reports (the camera's noise sequence is not rewound)."""
        self.rod.set_state(state.wire)
        self._accumulated_mm = float(state.accumulated_translation_mm)

    def ground_truth(self) -> GroundTruth:
        """The simulator's true state.

        Only tests, oracle tip detection and evaluation may call this; everything that
        stands in for the real system (env observations, knowledge) must use ``capture()``.
        """
        nodes = np.array(self.rod.nodes_mm, dtype=np.float64)
        cal = self.calibration
        return GroundTruth(
            tip_mm=np.array(self.rod.tip_mm, dtype=np.float64),
            tip_px=cal.mm_to_px(np.asarray(self.rod.tip_mm)[:2]),
            tip_direction=np.array(self.rod.tip_direction, dtype=np.float64),
            wire_mm=nodes,
            wire_px=cal.mm_to_px(nodes[:, :2]),
            lumen_mask=self.camera.lumen_mask(),
        )
