"""Settings of the navigation env, by concern: phantoms, task, observation, knowledge, camera.

:class:`EnvConfig` is what :class:`kvd.envs.GuidewireNavEnv` takes and what an experiment file's
``env:`` section holds. Every field keeps the paper's units and defaults (``kvd.constants``).
Pixel-valued fields marked "full-res px" are pixels of the full-resolution camera frame
(``camera.reference_width_px`` wide); the env converts them through the calibration of the frames
it gets, so physical tolerances do not change with the render size.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from kvd.config.randomization import RandomizationConfig
from kvd.config.variants import VARIANTS, Variant
from kvd.constants import (
    ANY_TARGET,
    DEFAULT_PHANTOM,
    PAPER_BOUNDARY_WEIGHT,
    PAPER_DELTA_PX,
    PAPER_MAX_EPISODE_STEPS,
    PAPER_MAX_ROTATION_DEG,
    PAPER_MAX_TRANSLATION_MM,
    PAPER_SUCCESS_REWARD,
    PAPER_W1,
    PAPER_W2,
    PHANTOM_NAMES,
    REFERENCE_WIDTH_PX,
    SUCCESS_REGIONS,
    TARGET_ALIASES,
    TARGETS,
)
from kvd.robot import ActionLimits
from kvd.seeds import check_training_seeds
from kvd.validation import spec, validate

#: What the path-navigation reward and the state count as the way left (see ``TaskConfig``).
REMAINING_MEASURES = ("path", "geodesic")
#: Where the tip comes from: the sim's ground truth, or YOLOv8 + tracker on the frames.
TIP_SOURCES = ("oracle", "detector")
#: NDT normalizations of BDA-star (``kvd.planning.ndt.normalized_distance_transform``).
NDT_METHODS = ("local", "paper")
#: The knowledge state vector's observables when nothing else is chosen, in their order
#: (``kvd.envs.observables`` defines each).
BASE_STATE_FEATURES: tuple[str, ...] = (
    "tip",
    "tip_delta",
    "to_path",
    "path_dir",
    "to_target",
    "path_remaining",
    "inserted",
    "last_action",
    "time",
)


@dataclass(frozen=True)
class PhantomsConfig:
    """Which anatomy an episode runs on.

    Attributes:
        name: A named phantom (``Phantom.named``) when ``seeds`` is None.
        seeds: ``(low, high)``: draw ``Phantom.random(seed)`` per episode, ``low <= seed < high``
            (reserved seeds are refused).
        pool: Folder of a phantom pool the drawn phantoms are loaded from (built there when
            missing); None builds them in memory.
        repeat: Episodes in a row on one drawn phantom (a reset with a seed always draws):
            bringing in a new phantom costs a vessel map and a camera background.
        cache_size: Drawn phantoms kept loaded (an LRU cache of platforms).
    """

    name: str = spec(DEFAULT_PHANTOM, choices=PHANTOM_NAMES)
    seeds: tuple[int, int] | None = spec(None, ge=0, integer=True, length=2, optional=True)
    pool: str | None = None
    repeat: int = spec(1, ge=1, le=1000, integer=True)
    cache_size: int = spec(4, ge=1, le=256, integer=True)

    def __post_init__(self) -> None:
        validate(self)
        if self.seeds is not None:
            lo, hi = self.seeds
            if not lo < hi:
                raise ValueError(
                    f"PhantomsConfig.seeds must be (low, high) with low < high, got {self.seeds!r}"
                )
            check_training_seeds(lo, hi, "training or tuning")
        if self.pool is not None:
            if not isinstance(self.pool, str) or not self.pool:
                raise ValueError(f"PhantomsConfig.pool must be a folder or None, got {self.pool!r}")
            if self.seeds is None:
                raise ValueError("PhantomsConfig.pool needs seeds (low, high)")


@dataclass(frozen=True)
class TaskConfig:
    """What an episode asks for, how it is scored and when it ends (paper Section III-C).

    Attributes:
        target: ``LSA``, ``LCA``, ``BCA``, or ``any``: drawn per episode (the explicit
            observation marks it and the state has the offset to it, so one policy serves all).
        target_weights: With ``target: any``, how often LSA, LCA and BCA are drawn (None:
            equally).
        target_px: The target pixel (x, y) of the frame (bench); None takes it from the phantom.
        success_region: What the tip must come within ``success_distance_px`` of: ``point``
            (the paper: the target point on the branch's centre line) or ``section`` (the
            target's cross-section of the lumen inside the branch: a wire riding the wall of a
            branch wider than delta still counts; ``kvd.envs.task``). Both are measured every
            step; this says which one ends the episode. None: ``section`` for ``target: any``
            or anatomies drawn per episode (a fifth of the BCAs are wider than delta), else
            ``point`` (the paper's, on its phantom).
        success_distance_px: delta, full-res px.
        success_reward: R_s.
        boundary_penalty: R_bp for leaving the movement range; None: the continuous reward of
            the current state times the steps left (a fixed value is gamed by retracting out).
        w1: Path-deviation weight per full-res px.
        w2: Remaining-path weight per full-res px.
        euclidean_weight: Baseline reward per full-res px of tip-target distance.
        remaining: The way left in the reward and the state: ``path`` (paper: along the path
            planned at reset, from its point nearest the tip) or ``geodesic`` (through the
            lumen, so a wrong branch costs the way back out).
        slack_margin_mm: With ``remaining: geodesic``, also count as way left the wire fed in
            that did not bring the tip closer, beyond this margin (None: off).
        max_episode_steps: T, the step limit.
        max_translation_mm: S, the largest push/pull of one step.
        max_rotation_deg: R, the largest rotation of one step.
        forward_range_mm: d_f of the movement range.
        backward_range_mm: d_b of the movement range.
        initial_rotation_deg: The wire's start rotation is drawn uniformly in +-this.
    """

    target: str = spec("LSA", choices=(*TARGETS, ANY_TARGET))
    target_weights: tuple[float, float, float] | None = spec(None, ge=0, length=3, optional=True)
    target_px: tuple[float, float] | None = spec(None, length=2, optional=True)
    success_region: str | None = spec(None, choices=SUCCESS_REGIONS, optional=True)
    success_distance_px: float = spec(PAPER_DELTA_PX, gt=0)
    success_reward: float = spec(PAPER_SUCCESS_REWARD)
    boundary_penalty: float | None = spec(None, optional=True)
    w1: float = spec(PAPER_W1, ge=0, le=1000)
    w2: float = spec(PAPER_W2, ge=0, le=1000)
    euclidean_weight: float = spec(0.01, ge=0, le=1000)
    remaining: str = spec("path", choices=REMAINING_MEASURES)
    slack_margin_mm: float | None = spec(None, ge=0, le=1e4, optional=True)
    max_episode_steps: int = spec(PAPER_MAX_EPISODE_STEPS, ge=1, le=100_000, integer=True)
    max_translation_mm: float = spec(PAPER_MAX_TRANSLATION_MM, gt=0)
    max_rotation_deg: float = spec(PAPER_MAX_ROTATION_DEG, gt=0)
    forward_range_mm: float = spec(400.0, gt=0)
    backward_range_mm: float = spec(20.0, gt=0)
    initial_rotation_deg: float = spec(180.0, ge=0, le=180)

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", TARGET_ALIASES.get(self.target, self.target))
        validate(self)
        if self.target_weights is not None and not sum(self.target_weights) > 0:
            raise ValueError(
                "TaskConfig.target_weights must be three weights >= 0 (LSA, LCA, BCA) with a "
                f"positive sum, got {self.target_weights!r}"
            )
        if self.target_weights is not None and self.target != ANY_TARGET:
            raise ValueError("TaskConfig.target_weights belongs to target: any")
        if self.slack_margin_mm is not None and self.remaining != "geodesic":
            raise ValueError(
                "TaskConfig.slack_margin_mm needs remaining: geodesic (the slack is measured "
                "against the tip's progress through the lumen)"
            )

    @property
    def limits(self) -> ActionLimits:
        """The per-step limits and movement range as the robot model's ``ActionLimits``."""
        return ActionLimits(
            max_translation_mm=self.max_translation_mm,
            max_rotation_deg=self.max_rotation_deg,
            forward_range_mm=self.forward_range_mm,
            backward_range_mm=self.backward_range_mm,
        )


@dataclass(frozen=True)
class ExplicitMarks:
    """Colours, radii and blending factors of the explicit observation (paper eq. for I').

    Radii are pixels of the observation image (the encoder's input), so the marks stay visible
    after the frame is shrunk.

    Attributes:
        tip_radius_px: R1 around the tip.
        target_radius_px: R2 around the target.
        path_radius_px: R3 around every path point.
        tip_rgb: C1.
        target_rgb: C2.
        path_rgb: C3.
        tip_alpha: alpha1.
        target_alpha: alpha2.
        path_alpha: alpha3.
    """

    tip_radius_px: float = spec(3.0, gt=0, le=64)
    target_radius_px: float = spec(3.0, gt=0, le=64)
    path_radius_px: float = spec(1.5, gt=0, le=64)
    tip_rgb: tuple[int, int, int] = spec((255, 0, 0), length=3, integer=True, ge=0, le=255)
    target_rgb: tuple[int, int, int] = spec((0, 255, 0), length=3, integer=True, ge=0, le=255)
    path_rgb: tuple[int, int, int] = spec((0, 96, 255), length=3, integer=True, ge=0, le=255)
    tip_alpha: float = spec(0.8, ge=0, le=1)
    target_alpha: float = spec(0.8, ge=0, le=1)
    path_alpha: float = spec(0.6, ge=0, le=1)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class ObservationConfig:
    """What the policy observes.

    Attributes:
        variant: The ablation variant (``kvd.config.VARIANTS``): raw or explicit observation,
            pre-trained CNN or not, knowledge state or not, and the reward it trains on.
        width_px: Observation image width; None: the variant's side.
        height_px: Observation image height; None: the variant's side.
        encoder: Frozen encoder of the pre-trained-CNN variants (``kvd.agents.encoders``).
        encoder_weights: Its weights file; None looks it up (nothing is downloaded).
        state_features: The knowledge state vector's observables by name, in order
            (``kvd.envs.observables``), for the variants that observe it.
        state_history: The state vector of this many steps, the current one first, then the
            one before, and so on (a reset repeats its first); 1: the current step's alone.
        lookahead_mm: How far along the path the state's ``path_dir`` looks.
        mark_tip: ``current`` marks the tracked tip in the explicit observation; ``initial``
            the path start (the paper's P_g, "the initial guidewire tip position").
        marks: Colours, radii and blending of the explicit observation.
    """

    variant: str = spec("kvd", choices=tuple(VARIANTS))
    width_px: int | None = spec(None, ge=16, le=1024, integer=True, optional=True)
    height_px: int | None = spec(None, ge=16, le=1024, integer=True, optional=True)
    encoder: str = "efficientnet-lite0"
    encoder_weights: str | None = None
    state_features: tuple[str, ...] = BASE_STATE_FEATURES
    state_history: int = spec(1, ge=1, le=16, integer=True)
    lookahead_mm: float = spec(10.0, gt=0)
    mark_tip: str = spec("current", choices=("current", "initial"))
    marks: ExplicitMarks = field(default_factory=ExplicitMarks)

    def __post_init__(self) -> None:
        validate(self)
        names = tuple(self.state_features)
        if not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
            raise ValueError(
                f"ObservationConfig.state_features must be distinct names, got {names!r}"
            )
        object.__setattr__(self, "state_features", names)
        if names != BASE_STATE_FEATURES and not VARIANTS[self.variant].knowledge_state:
            raise ValueError(
                f"ObservationConfig.state_features: the {self.variant!r} variant does not observe "
                "the knowledge state vector (use state or kvd+state)"
            )
        if self.state_history > 1 and not VARIANTS[self.variant].knowledge_state:
            raise ValueError(
                f"ObservationConfig.state_history: the {self.variant!r} variant does not observe "
                "the knowledge state vector (use state or kvd+state)"
            )
        if isinstance(self.marks, dict):
            object.__setattr__(self, "marks", ExplicitMarks(**self.marks))

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height) of the observation image."""
        side = VARIANTS[self.variant].obs_size_px
        return (self.width_px or side, self.height_px or side)


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of the BDA-star planner.

    Attributes:
        boundary_weight: ``w`` of paper eq. 2; 0 gives plain A*.
        snap_tolerance_px: A start/goal outside the vessel moves to the nearest vessel pixel if
            that is at most this far, else planning fails.
        resample_spacing_px: Spacing of ``PlannedPath.resampled_px``.
        ndt_method: NDT normalization, ``local`` or ``paper``
            (:func:`kvd.planning.ndt.normalized_distance_transform`).
    """

    boundary_weight: float = spec(PAPER_BOUNDARY_WEIGHT, ge=0, le=1000)
    snap_tolerance_px: float = spec(20.0, ge=0)
    resample_spacing_px: float = spec(10.0, gt=0)
    ndt_method: str = spec("local", choices=NDT_METHODS)

    def __post_init__(self) -> None:
        validate(self)


@dataclass(frozen=True)
class KnowledgeConfig:
    """How the knowledge stage gets the vessels, the tip and the path.

    Attributes:
        tip_source: ``oracle`` (the sim's ground truth) or ``detector`` (YOLOv8 + tracker).
        tip_noise_px: Oracle tip noise, standard deviation in full-res px.
        detector_weights: YOLOv8 tip weights file; None: the shipped one.
        segmenter_weights: FR-UNet weights file; None: the sim's lumen mask (sim only).
        planner: BDA-star settings.
    """

    tip_source: str = spec("oracle", choices=TIP_SOURCES)
    tip_noise_px: float = spec(0.0, ge=0, le=1000)
    detector_weights: str | None = None
    segmenter_weights: str | None = None
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    def __post_init__(self) -> None:
        validate(self)
        if isinstance(self.planner, dict):
            object.__setattr__(self, "planner", PlannerConfig(**self.planner))


@dataclass(frozen=True)
class CameraSettings:
    """The sim camera of the env.

    Attributes:
        render_width_px: Rendered frame width (the 5 MP camera's field of view).
        render_height_px: Rendered frame height.
        reference_width_px: Width of the full-resolution camera the pixel parameters refer to.
        binned_noise: Sensor noise per pixel of the ``reference_width_px`` sensor, so a smaller
            frame is a binned readout of it (what the image variants see on full-resolution
            frames); off keeps the frames of runs trained before the option.
    """

    render_width_px: int = spec(612, ge=16, le=16384, integer=True)
    render_height_px: int = spec(512, ge=16, le=16384, integer=True)
    reference_width_px: int = spec(REFERENCE_WIDTH_PX, ge=16, le=65536, integer=True)
    binned_noise: bool = spec(False, choices=(False, True))

    def __post_init__(self) -> None:
        validate(self)


_SECTIONS = {
    "phantoms": PhantomsConfig,
    "task": TaskConfig,
    "observation": ObservationConfig,
    "knowledge": KnowledgeConfig,
    "camera": CameraSettings,
    "randomization": RandomizationConfig,
}


@dataclass(frozen=True)
class EnvConfig:
    """Configuration of :class:`kvd.envs.GuidewireNavEnv`, with the paper's defaults.

    Attributes:
        phantoms: Which anatomy an episode runs on.
        task: Target, success, reward, step limit, action limits and movement range.
        observation: Variant, image size, encoder and state features.
        knowledge: Tip source, segmenter and BDA-star settings.
        camera: Render size and sensor noise of the sim camera.
        randomization: Domain randomization drawn per episode (off by default).
    """

    phantoms: PhantomsConfig = field(default_factory=PhantomsConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    knowledge: KnowledgeConfig = field(default_factory=KnowledgeConfig)
    camera: CameraSettings = field(default_factory=CameraSettings)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, cls(**value))
            elif value is None and name == "randomization":
                object.__setattr__(self, name, cls())
            elif not isinstance(value, cls):
                raise ValueError(f"EnvConfig.{name} must be a {cls.__name__}, got {value!r}")
        if self.task.success_region is None:
            generalist = self.task.target == ANY_TARGET or self.phantoms.seeds is not None
            region = "section" if generalist else "point"
            object.__setattr__(self, "task", dataclasses.replace(self.task, success_region=region))
        if self.task.remaining != "geodesic" and "slack" in self.observation.state_features:
            raise ValueError(
                "observation.state_features 'slack' needs task.remaining: geodesic (the slack is "
                "measured against the tip's progress through the lumen)"
            )

    @property
    def variant(self) -> Variant:
        """The observation variant's definition."""
        return VARIANTS[self.observation.variant]

    def replace(self, **sections: Any) -> EnvConfig:
        """A copy with some sections changed: ``cfg.replace(task={"target": "BCA"})`` merges
        the given fields into that section (a section object replaces it whole)."""
        out: dict[str, Any] = {}
        for name, value in sections.items():
            if name not in _SECTIONS:
                raise ValueError(f"EnvConfig has no section {name!r}; sections: {tuple(_SECTIONS)}")
            if isinstance(value, dict):
                value = dataclasses.replace(getattr(self, name), **value)
            out[name] = value
        return dataclasses.replace(self, **out)
