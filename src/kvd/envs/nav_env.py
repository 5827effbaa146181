"""The KVD guidewire-navigation gymnasium env (paper Algorithm 1) over any Platform."""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from kvd.envs.observations import (
    OBSERVATION_MODELS,
    ExplicitMarks,
    explicit_observation,
    resize_gray_to_rgb,
)
from kvd.envs.randomization import PerturbedTipDetector, RandomizationConfig
from kvd.envs.randomization import draw as draw_randomization
from kvd.envs.rewards import (
    continuous_reward,
    nearest_path_point,
    remaining_path_length,
    step_reward,
)
from kvd.knowledge import Knowledge
from kvd.perception.tip import SHEATH_RADIUS_MM, TrackerSmoothing
from kvd.planning import PlannerConfig, PlanningError
from kvd.platform import MotionReport, Platform
from kvd.robot import ActionLimits

TARGETS = ("LSA", "LCA", "BCA")
#: ``NavEnvConfig.target`` values that draw the target per episode ("random" is the old name).
ANY_TARGET = ("any", "random")
REWARD_MODELS = ("pnr", "euclidean")
REMAINING_MEASURES = ("path", "geodesic")
#: ``NavEnvConfig.success_region`` values.
SUCCESS_REGIONS = ("point", "section")
#: The cross-section of ``success_region='section'`` is at most this many delta wide on each
#: side of the target (a target whose projection overlaps another vessel's would otherwise
#: take that vessel's width).
SECTION_HALF_WIDTH_MAX = 1.5
TIP_SOURCES = ("oracle", "detector")
#: Entries of the knowledge state vector (``NavEnvConfig.knowledge_state``), each scaled to
#: roughly [-1, 1]: positions over the frame, displacements over S or 10 mm, ranges over
#: their bounds.
STATE_FEATURES = (
    "tip_x",  # tip position, frame width -> [-1, 1]
    "tip_y",
    "tip_dx",  # tip displacement of the last step, mm / S
    "tip_dy",
    "to_path_x",  # tip -> nearest path point, mm / 10 (clipped to +-3)
    "to_path_y",
    "path_dir_x",  # unit direction from the nearest path point to the look-ahead point
    "path_dir_y",
    "to_target_x",  # tip -> target, mm / 100
    "to_target_y",
    "path_remaining",  # remaining path length / path length
    "inserted",  # accumulated translation, [-d_b, d_f] -> [-1, 1]
    "last_translation",  # last action, [-1, 1]
    "last_rotation",
    "time",  # step / max_episode_steps
)
#: Entries appended to the state vector with ``NavEnvConfig.state_heading``: where the tip
#: points in the frame (:func:`kvd.perception.tip.heading.tip_heading`; unit direction times
#: the in-plane fraction).
STATE_HEADING_FEATURES = ("tip_heading_x", "tip_heading_y")
#: Entry appended (after the heading) with ``NavEnvConfig.state_slack``: the wire fed in that
#: did not bring the tip closer through the lumen (accumulated translation minus geodesic
#: progress since reset), mm / 100.
STATE_SLACK_FEATURES = ("slack",)
#: Entries appended (after the slack) with ``NavEnvConfig.state_near_target``: the tip ->
#: target offset at a finer scale than ``to_target``, mm / 10 clipped to +-2.
STATE_NEAR_FEATURES = ("near_target_x", "near_target_y")
#: How far past the path point nearest the tip ``NavEnvConfig.state_path_ahead`` looks (mm).
PATH_AHEAD_MM = (20.0, 40.0)
#: Entries appended (last) with ``NavEnvConfig.state_path_ahead``: the tip -> the BDA-star path
#: points :data:`PATH_AHEAD_MM` further along the path than the one nearest the tip, mm / 40
#: clipped to +-2 (the turn ahead: the explicit observation shows the whole path).
STATE_AHEAD_FEATURES = ("ahead_20_x", "ahead_20_y", "ahead_40_x", "ahead_40_y")
#: The ``NavEnvConfig`` flags that append entries to the state vector, in their order there.
STATE_OPTIONS = ("state_heading", "state_slack", "state_near_target", "state_path_ahead")


def state_feature_names(
    state_heading: bool = False,
    state_slack: bool = False,
    state_near_target: bool = False,
    state_path_ahead: bool = False,
) -> tuple[str, ...]:
    """Names of the knowledge state vector's entries with these options (in order)."""
    return (
        *STATE_FEATURES,
        *(STATE_HEADING_FEATURES if state_heading else ()),
        *(STATE_SLACK_FEATURES if state_slack else ()),
        *(STATE_NEAR_FEATURES if state_near_target else ()),
        *(STATE_AHEAD_FEATURES if state_path_ahead else ()),
    )


#: Every state entry is clipped to +-this (all stay well inside on the phantoms).
STATE_BOUND = 5.0


@dataclass(frozen=True)
class NavEnvConfig:
    """Configuration of :class:`GuidewireNavEnv`, with the paper's defaults.

    Pixel-valued parameters marked "full-res px" are pixels of the full-resolution camera
    (``reference_width_px`` wide, the paper's 2448x2048); the env converts them through the
    calibration of the frames it actually gets, so physical tolerances do not change with
    ``render_width_px``.

    Attributes:
        target: ``"LSA"``, ``"LCA"``, ``"BCA"``, or ``"any"``: drawn per episode (uniformly;
            ``"random"`` is an alias, stored as ``"any"``). The explicit observation marks the
            drawn target and the state vector has the offset to it, so one policy can serve
            all three.
        target_px: Explicit target (x, y) in frame px (bench); None takes it from the phantom.
        observation: ``"explicit"`` (paper EO) or ``"raw"`` (the frame).
        reward: ``"pnr"`` (paper path navigation reward) or ``"euclidean"`` (CathSim-style).
        tip_source: ``"oracle"`` (sim ground truth) or ``"detector"`` (YOLOv8 + tracker).
        tip_noise_px: Oracle tip noise, standard deviation in full-res px.
        detector_weights: YOLOv8 tip weights file (tip_source ``"detector"``); None: default.
        segmenter_weights: FR-UNet weights file; None uses the oracle lumen mask (sim only).
        phantom: Named phantom of the sim platform (``Phantom.named``).
        phantom_seeds: ``(low, high)``: draw ``Phantom.random(seed)`` per episode with seed
            in ``[low, high)``; None keeps ``phantom``.
        phantom_pool: Folder of a phantom pool (:mod:`kvd.phantom.pool`) the drawn phantoms
            are loaded from (~0.2 s; built and saved there when missing); None builds them in
            memory (~0.3 s each). Either way the last ``platform_cache_size`` stay loaded.
        phantom_repeat: Episodes in a row on one drawn phantom (``phantom_seeds``; a reset
            with a seed always draws). Bringing in a new phantom costs ~0.3-0.5 s at reset
            here (load, camera background, vessel map), a loaded one ~0.02-0.05 s: with 1000
            phantoms nearly every draw is new, so 4 cuts that cost fourfold.
        render_width_px: Sim camera width (same field of view as the 5 MP camera).
        render_height_px: Sim camera height.
        reference_width_px: Width of the full-resolution camera the pixel parameters refer to.
        binned_noise: Sim camera noise per pixel of the ``reference_width_px`` sensor, so a
            ``render_width_px`` frame is a binned readout of it and carries the noise divided
            by the binning (``CameraConfig.sensor_width_px``). Not in the paper. Without it a
            612 px frame, downsampled to the encoder's 128 px, carries 4x the noise of the
            2448 px frame the detector sees, and the frozen features follow that noise
            (``python -m benchmarks.encoder_probe``). Off by default: runs trained before the
            option saw the unbinned noise.
        obs_width_px: Observation image width (the encoder input).
        obs_height_px: Observation image height.
        max_translation_mm: S (paper: 20 mm).
        max_rotation_deg: R (paper: 90 deg).
        forward_range_mm: d_f of the movement range.
        backward_range_mm: d_b of the movement range.
        success_distance_px: delta, full-res px (paper: 40).
        success_region: What the tip must come within delta of. ``'point'`` (the paper,
            default): the target point, on the branch's centre line, in the image.
            ``'section'`` (not in the paper): the target's cross-section of the lumen, the chord
            through the target point across the branch (its direction from the BDA-star path's
            last 2 delta, its half-length the lumen's projected radius there from the vessel
            map's distance transform, at most ``SECTION_HALF_WIDTH_MAX`` delta), with the tip no
            farther from the target through the lumen than delta plus that half-length (so a
            vessel that only lies beside the target in the projection does not count). Why:
            the BCA's lumen radius at the target (median 5.7 mm, 4.7-6.7 mm over 100
            ``Phantom.random`` arches) is larger than delta (~4.5 mm), and a wire riding its wall passes the target depth more than delta from
            the centre line. Both are measured every step (``info['success_point']``,
            ``info['success_section']``); this field says which one ends the episode.
        success_reward: R_s (paper: 50).
        boundary_penalty: R_bp (value not given in the paper). ``None`` (default): the
            continuous reward of the current state times the steps left in the episode, i.e.
            leaving the movement range earns what standing still until truncation would. A
            fixed value is easily gamed: with the paper's weights one step costs ~10-20, so a
            fixed R_bp = -50 made SAC retract out of range within ~4 steps (measured).
        w1: Path-deviation weight (paper: 0.005 per full-res px).
        w2: Remaining-path weight (paper: 0.01 per full-res px).
        euclidean_weight: Baseline reward per full-res px of tip-target distance.
        remaining: What "remaining" means in the path-navigation reward and the state's
            ``path_remaining``. ``"path"`` (paper): the length of the BDA-star path (planned
            once, at reset) from the path point nearest the tip. ``"geodesic"`` (not in the
            paper): the tip's distance to the target through the lumen of the vessel map
            (:meth:`kvd.knowledge.VesselMap.geodesic_field`). In a wrong branch the nearest
            path point can lie far along the path (a branch running beside the right one in
            the projection), so with ``"path"`` a tip pushed into it loses little reward and
            retracting out earns little; the geodesic distance counts the way back out plus
            the way on, so backing out of a wrong branch is paid for. Both are full-res px.
        slack_margin_mm: With ``remaining="geodesic"``: also count as way left the wire fed in
            that did not bring the tip closer (the slack: accumulated translation minus the
            tip's geodesic progress since reset), beyond this margin. ``None`` (default, and
            the paper): off. Not in the paper. A tip stuck in a wrong branch or against a
            wall does not move when pushed: the fed wire buckles in the aorta, and without
            the term feeding it costs what standing still costs, so a policy learns nothing
            against it and pushes until it leaves the movement range (measured: every LCA
            miss of the first geodesic generalist on its validation arches). With it, each
            millimetre pushed into a stall costs like a millimetre away from the target and
            each millimetre pulled back out of it is paid. The slack of reached episodes
            ends within -7..+4 mm (10-90%) and peaks at a median 18 mm on the way; a margin
            of about 20 mm leaves those alone.
        max_episode_steps: Truncation (paper: 50).
        initial_rotation_deg: Initial wire rotation drawn uniformly in +-this per episode.
        mark_tip: ``"current"`` marks the tracked tip in EO; ``"initial"`` the path start
            (the paper's P_g, "the initial guidewire tip position").
        marks: Colours, radii (obs px) and blending factors of the explicit observation.
        planner: BDA-star settings (paper: w = 2).
        knowledge_state: Also observe the knowledge state vector (:data:`STATE_FEATURES`):
            the numbers the explicit observation draws (tip, path, target) plus the robot's
            own state (accumulated translation, last action) and the tip's last displacement.
            The observation becomes ``Dict(image=..., state=...)``. Not in the paper: the
            frozen CNN's pooled features of a 128 px image predict the tip and target
            offsets well but the offset to the path only partly (linear-probe R^2 0.97 and
            0.75, ``python -m benchmarks.encoder_probe``), and they move more with sensor
            noise than with one step of the wire; the state gives these numbers exactly.
        state_lookahead_mm: How far along the path the state's path direction looks.
        state_heading: Append :data:`STATE_HEADING_FEATURES` to the state vector: the
            direction the tip points in, measured on the frame from the wire behind the
            detected tip (the same code on the sim and on a bench). Which branch a push enters
            depends on it, and without it a policy trained on many anatomies cannot tell
            which way its tip faces (the start rotation is drawn per episode). Off by default:
            runs trained before the option have the shorter vector.
        state_slack: With ``remaining="geodesic"``: append :data:`STATE_SLACK_FEATURES`, the
            slack of ``slack_margin_mm`` (fed wire that did not bring the tip closer), to the
            state vector. Not in the paper. Without it the state cannot tell a wire fed into
            a stall from one on its way: the accumulated translation says how much was fed,
            not how much an anatomy needs. A bench has both numbers (the robot's encoder and
            the tip on the vessel map). Off by default.
        state_near_target: Append :data:`STATE_NEAR_FEATURES`, the tip -> target offset in
            mm / 10 (clipped to +-2), to the state vector. Not in the paper. ``to_target`` is
            scaled for the whole arch (mm / 100), so the last few millimetres, where an
            episode is won (within ``success_distance_px``, ~4.5 mm) or lost, move it by
            hundredths. Off by default.
        state_path_ahead: Append :data:`STATE_AHEAD_FEATURES`, the offsets from the tip to
            the BDA-star path 20 and 40 mm past its point nearest the tip (mm / 40, clipped to
            +-2), to the state vector. Not in the paper, whose explicit observation draws the
            whole path: ``path_dir`` looks 10 mm ahead, so the turn into a branch's ostium
            shows in the state only once the tip is at it. Off by default.
        target_weights: With ``target="any"``, the probabilities of drawing LSA, LCA and BCA
            (normalized; ``None``: equal). The harder branches can be drawn more often.
        platform_cache_size: Sim platforms kept when phantoms are drawn per episode (an LRU
            cache; each holds its phantom's lumen SDF, ~35-45 MiB, and its vessel map).
        randomization: Domain randomization drawn per episode (wire, start pose, camera,
            tip detection; :class:`kvd.envs.randomization.RandomizationConfig`, a dict is
            converted). Off by default: an env without it draws what it drew before.
    """

    target: str = "LSA"
    target_px: tuple[float, float] | None = None
    observation: str = "explicit"
    reward: str = "pnr"
    tip_source: str = "oracle"
    tip_noise_px: float = 0.0
    detector_weights: str | None = None
    segmenter_weights: str | None = None
    phantom: str = "arch-I"
    phantom_seeds: tuple[int, int] | None = None
    render_width_px: int = 612
    render_height_px: int = 512
    reference_width_px: int = 2448
    binned_noise: bool = False
    obs_width_px: int = 128
    obs_height_px: int = 128
    max_translation_mm: float = 20.0
    max_rotation_deg: float = 90.0
    forward_range_mm: float = 400.0
    backward_range_mm: float = 20.0
    success_distance_px: float = 40.0
    success_region: str = "point"
    success_reward: float = 50.0
    boundary_penalty: float | None = None
    w1: float = 0.005
    w2: float = 0.01
    euclidean_weight: float = 0.01
    remaining: str = "path"
    slack_margin_mm: float | None = None
    max_episode_steps: int = 50
    initial_rotation_deg: float = 180.0
    mark_tip: str = "current"
    marks: ExplicitMarks = field(default_factory=ExplicitMarks)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    knowledge_state: bool = False
    state_lookahead_mm: float = 10.0
    state_heading: bool = False
    state_slack: bool = False
    state_near_target: bool = False
    state_path_ahead: bool = False
    target_weights: tuple[float, float, float] | None = None
    platform_cache_size: int = 4
    phantom_pool: str | None = None
    phantom_repeat: int = 1
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)

    def __post_init__(self) -> None:
        if self.target == "random":
            object.__setattr__(self, "target", "any")
        object.__setattr__(self, "randomization", RandomizationConfig.from_any(self.randomization))
        if self.phantom_pool is not None:
            if not isinstance(self.phantom_pool, str) or not self.phantom_pool:
                raise ValueError(
                    f"NavEnvConfig.phantom_pool must be a folder name or None, got {self.phantom_pool!r}"
                )
            if self.phantom_seeds is None:
                raise ValueError("NavEnvConfig.phantom_pool needs phantom_seeds (low, high)")
        choices = {
            "target": (*TARGETS, *ANY_TARGET),
            "observation": OBSERVATION_MODELS,
            "reward": REWARD_MODELS,
            "remaining": REMAINING_MEASURES,
            "success_region": SUCCESS_REGIONS,
            "tip_source": TIP_SOURCES,
            "mark_tip": ("current", "initial"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"NavEnvConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}"
                )
        ints = {
            "render_width_px": (16, 16384),
            "render_height_px": (16, 16384),
            "reference_width_px": (16, 65536),
            "obs_width_px": (16, 1024),
            "obs_height_px": (16, 1024),
            "max_episode_steps": (1, 100000),
            "platform_cache_size": (1, 256),
            "phantom_repeat": (1, 1000),
        }
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if not (isinstance(v, int) and lo <= v <= hi):
                raise ValueError(f"NavEnvConfig.{name} must be an int in [{lo}, {hi}], got {v!r}")
        positive = (
            "state_lookahead_mm",
            "max_translation_mm",
            "max_rotation_deg",
            "forward_range_mm",
            "backward_range_mm",
            "success_distance_px",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"NavEnvConfig.{name} must be a finite number > 0, got {v!r}")
        for name in ("tip_noise_px", "w1", "w2", "euclidean_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1e3):
                raise ValueError(f"NavEnvConfig.{name} must be in [0, 1000], got {v!r}")
        if self.slack_margin_mm is not None:
            v = self.slack_margin_mm
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= 1e4):
                raise ValueError(
                    f"NavEnvConfig.slack_margin_mm must be None or a number >= 0, got {v!r}"
                )
            if self.remaining != "geodesic":
                raise ValueError(
                    "NavEnvConfig.slack_margin_mm needs remaining='geodesic' (the slack is measured "
                    "against the tip's progress through the lumen)"
                )
        if self.state_slack and self.remaining != "geodesic":
            raise ValueError(
                "NavEnvConfig.state_slack needs remaining='geodesic' (the slack is measured "
                "against the tip's progress through the lumen)"
            )
        if self.target_weights is not None:
            w = tuple(float(x) for x in self.target_weights)
            if (
                len(w) != len(TARGETS)
                or not all(math.isfinite(x) and x >= 0 for x in w)
                or not sum(w) > 0
            ):
                raise ValueError(
                    "NavEnvConfig.target_weights must be three weights >= 0 (LSA, LCA, BCA) with "
                    f"a positive sum, got {self.target_weights!r}"
                )
            object.__setattr__(self, "target_weights", w)
        if not math.isfinite(self.success_reward):
            raise ValueError(
                f"NavEnvConfig.success_reward must be finite, got {self.success_reward!r}"
            )
        if self.boundary_penalty is not None and not math.isfinite(self.boundary_penalty):
            raise ValueError(
                f"NavEnvConfig.boundary_penalty must be finite or None, got {self.boundary_penalty!r}"
            )
        if not (math.isfinite(self.initial_rotation_deg) and 0 <= self.initial_rotation_deg <= 180):
            raise ValueError(
                f"NavEnvConfig.initial_rotation_deg must be in [0, 180], "
                f"got {self.initial_rotation_deg!r}"
            )
        if not isinstance(self.binned_noise, bool):
            raise ValueError(f"NavEnvConfig.binned_noise must be a bool, got {self.binned_noise!r}")
        if self.phantom_seeds is not None:
            lo, hi = self.phantom_seeds
            if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo < hi):
                raise ValueError(
                    f"NavEnvConfig.phantom_seeds must be (low, high) ints with 0 <= low < high, "
                    f"got {self.phantom_seeds!r}"
                )

    def camera(self, width_px: int | None = None, height_px: int | None = None) -> Any:
        """The sim camera of this env: ``render_width_px`` x ``render_height_px`` unless given,
        with the sensor noise binned from ``reference_width_px`` when ``binned_noise``."""
        from kvd.sim import CameraConfig

        w = self.render_width_px if width_px is None else width_px
        h = self.render_height_px if height_px is None else height_px
        sensor = max(w, self.reference_width_px) if self.binned_noise else None
        return CameraConfig(width_px=w, height_px=h, sensor_width_px=sensor)

    @property
    def limits(self) -> ActionLimits:
        """The per-step limits and movement range as the robot model's ``ActionLimits``."""
        return ActionLimits(
            max_translation_mm=self.max_translation_mm,
            max_rotation_deg=self.max_rotation_deg,
            forward_range_mm=self.forward_range_mm,
            backward_range_mm=self.backward_range_mm,
        )


class ActionError(ValueError):
    """An action outside the env's action space (not 2 finite numbers in [-1, 1]); the env
    refused it before anything moved."""


# Float round-off of a policy's tanh-squashed output must not count as out of range.
_ACTION_TOLERANCE = 1e-6


def checked_action(action: Any) -> np.ndarray:
    """The action as 2 float64 numbers in [-1, 1] (round-off beyond the bounds clipped).

    Raises:
        ActionError: Not 2 numbers, not finite, or outside [-1, 1] by more than round-off.
            A NaN or an out-of-range action is a policy or scaling bug: clipping it silently
            would still move the wire, so it is refused and nothing is sent to the platform.
    """
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionError(f"action must be 2 numbers in [-1, 1], got {action!r}") from exc
    if a.size != 2:
        raise ActionError(
            f"action must be 2 numbers (translation, rotation) in [-1, 1], got shape {a.shape}"
        )
    a = a.reshape(2)
    if not np.isfinite(a).all():
        raise ActionError(f"action must be finite, got {a.tolist()}: nothing was moved")
    if np.abs(a).max() > 1.0 + _ACTION_TOLERANCE:
        raise ActionError(
            f"action {a.tolist()} is outside the action space [-1, 1]^2 (it is scaled to S and "
            "R inside the env): nothing was moved"
        )
    return np.clip(a, -1.0, 1.0)


@dataclass
class _World:
    """One platform with the knowledge stage bound to it (one per phantom)."""

    platform: Platform
    knowledge: Knowledge
    oracle: Any  # the OracleTipDetector whose rng is reseeded per episode, or None
    segmenter: str  # what makes the vessel map: part of its cache key
    perturb: PerturbedTipDetector | None = None  # tip noise / dropout (randomization)
    base_rod: Any = None  # the platform's own RodConfig (the wire randomization's base)


class GuidewireNavEnv(gym.Env):
    """Navigate the guidewire tip to a branch target from camera frames (paper Algorithm 1).

    Reset retracts the wire to the start with a drawn initial rotation, segments the vessels
    (cached per phantom), locates the tip and plans the BDA-star path to the target. Each step
    scales the action from [-1, 1]^2 to (translation mm, rotation deg), executes it, locates
    the new tip, and scores it. The episode ends on success (tip within delta of the target),
    when a move would leave the movement range (R_bp; nothing moves), or at the step limit.

    Units in ``info``: ``tip_px``, ``target_px`` and ``tip_fullres_px`` differ on purpose.
    ``tip_px`` and ``target_px`` are pixels of the frame the platform renders (e.g. 612x512);
    every distance (``distance_to_target_px``, ``distance_to_path_px``,
    ``path_remaining_px``, ``tip_boundary_px``) and ``tip_fullres_px`` are in pixels of the
    full-resolution camera (``reference_width_px``, 2448 by default), the paper's units, so
    delta = 40 px and the reward weights mean what they mean in the paper.
    ``frame_to_fullres`` is the factor between the two.

    Args:
        config: Env configuration; None is ``NavEnvConfig()``.
        platform: Platform to drive; None builds a :class:`kvd.sim.SimPlatform` from config.
        knowledge: Knowledge stage for ``platform``; None builds one from config.
        render_mode: None or ``"rgb_array"`` (the current observation image).
        device: Torch device of the FR-UNet segmenter and the YOLOv8 tip detector.
        **overrides: Replace fields of ``config`` (e.g. ``target="BCA"``), for ``gym.make``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        config: NavEnvConfig | None = None,
        *,
        platform: Platform | None = None,
        knowledge: Knowledge | None = None,
        render_mode: str | None = None,
        device: str = "cpu",
        **overrides: Any,
    ) -> None:
        config = config or NavEnvConfig()
        self._device = device
        if overrides:
            config = dataclasses.replace(config, **overrides)
        self.config = config
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if platform is not None and config.phantom_seeds is not None:
            raise ValueError("phantom_seeds draws sim platforms; do not pass a platform as well")
        self._worlds: OrderedDict[Any, _World] = OrderedDict()
        self._detector: Any = None
        self._pool: Any = None
        self.phantom_seed: int | None = None
        self._phantom_uses = 0  # episodes on the current drawn phantom
        if platform is not None:
            self._world = self._make_world(platform, knowledge)
        else:
            seeds = config.phantom_seeds
            self._world = self._sim_world(None if seeds is None else seeds[0])
        image_space = gym.spaces.Box(
            0, 255, (config.obs_height_px, config.obs_width_px, 3), dtype=np.uint8
        )
        self.observation_space: gym.spaces.Space = image_space
        if config.knowledge_state:
            n = len(self.state_features)
            self.observation_space = gym.spaces.Dict(
                {
                    "image": image_space,
                    "state": gym.spaces.Box(-STATE_BOUND, STATE_BOUND, (n,), dtype=np.float32),
                }
            )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._obs: np.ndarray | None = None
        self._steps = 0
        self._last_action = np.zeros(2)
        self._tip_delta_px = np.zeros(2)
        self._heading = np.zeros(2)

    # ------------------------------------------------------------------ building
    @property
    def platform(self) -> Platform:
        """The platform of the current episode."""
        return self._world.platform

    @property
    def knowledge(self) -> Knowledge:
        """The knowledge stage of the current episode."""
        return self._world.knowledge

    def _tip_detector(self, platform: Platform) -> tuple[Any, Any]:
        cfg = self.config
        if cfg.tip_source == "oracle":
            from kvd.perception.tip import OracleTipDetector

            noise = cfg.tip_noise_px * platform.calibration.width_px / cfg.reference_width_px
            oracle = OracleTipDetector(platform, noise_px=noise, rng=np.random.default_rng(0))
            return oracle, oracle
        if self._detector is None:
            from kvd.perception.tip import YoloTipDetector
            from kvd.perception.tip.yolo import YoloTipConfig

            self._detector = YoloTipDetector(
                cfg.detector_weights, YoloTipConfig(device=self._device)
            )
        return self._detector, None

    def _make_world(self, platform: Platform, knowledge: Knowledge | None) -> _World:
        cfg = self.config
        detector, oracle = self._tip_detector(platform)
        perturb = PerturbedTipDetector(detector) if cfg.randomization.tip else None
        if perturb is not None:
            detector = perturb
        if knowledge is None:
            if cfg.segmenter_weights is None:
                segmenter: Any = "oracle"
            else:
                from kvd.perception.segmentation import VesselSegmenter

                segmenter = VesselSegmenter(cfg.segmenter_weights, device=self._device)
            # The oracle is exact: smoothing would only make the tip lag behind small moves.
            smoothing = 1.0 if oracle is not None else TrackerSmoothing()
            knowledge = Knowledge(
                segmenter, detector, cfg.planner, platform=platform, smoothing=smoothing
            )
        elif perturb is not None:
            raise ValueError(
                "NavEnvConfig.randomization: tip noise and dropout need the env to build the "
                "knowledge stage (do not pass knowledge= as well)"
            )
        segmenter = "oracle" if cfg.segmenter_weights is None else str(cfg.segmenter_weights)
        rod = getattr(platform, "rod", None)
        return _World(platform, knowledge, oracle, segmenter, perturb, getattr(rod, "config", None))

    def _map_key(self) -> tuple:
        """Vessel-map cache key of the current view: phantom, segmenter, calibration, look."""
        platform = self.platform
        cal = platform.calibration
        name = getattr(getattr(platform, "phantom", None), "name", type(platform).__name__)
        look = getattr(getattr(platform, "camera", None), "appearance", None)
        key = (name, cal.mm_per_px, cal.origin_mm, cal.width_px, cal.height_px)
        return (*key, self._world.segmenter, look)

    def _load_phantom(self, seed: int) -> Any:
        from kvd.phantom import Phantom

        if self.config.phantom_pool is None:
            return Phantom.random(seed)
        if self._pool is None:
            from kvd.phantom.pool import PhantomPool

            self._pool = PhantomPool(self.config.phantom_pool)
        return self._pool.load(seed)

    def _sim_world(self, seed: int | None) -> _World:
        if seed in self._worlds:
            self._worlds.move_to_end(seed)
            return self._worlds[seed]
        from kvd.phantom import Phantom
        from kvd.sim import SimPlatform

        cfg = self.config
        phantom = Phantom.named(cfg.phantom) if seed is None else self._load_phantom(seed)
        platform = SimPlatform(phantom, camera=cfg.camera(), limits=cfg.limits)
        world = self._make_world(platform, None)
        self._worlds[seed] = world
        while len(self._worlds) > cfg.platform_cache_size:
            self._worlds.popitem(last=False)
        return world

    def _target_px(self, name: str) -> np.ndarray:
        if self.config.target_px is not None:
            return np.asarray(self.config.target_px, dtype=np.float64)
        phantom = getattr(self.platform, "phantom", None)
        if phantom is None:
            raise ValueError("this platform has no phantom: set NavEnvConfig.target_px")
        return self.platform.calibration.mm_to_px(np.asarray(phantom.targets_mm[name])[:2])

    # ------------------------------------------------------------------ episode
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        cfg = self.config
        rng = self.np_random
        if cfg.phantom_seeds is not None:
            if seed is not None or self._phantom_uses >= cfg.phantom_repeat:
                self._phantom_uses = 0
            if self._phantom_uses == 0:
                self.phantom_seed = int(rng.integers(*cfg.phantom_seeds))
                self._world = self._sim_world(self.phantom_seed)
            self._phantom_uses += 1
        if cfg.target in TARGETS:
            self.target_name = cfg.target
        elif cfg.target_weights is None:
            self.target_name = str(rng.choice(TARGETS))
        else:
            p = np.asarray(cfg.target_weights) / sum(cfg.target_weights)
            self.target_name = str(rng.choice(TARGETS, p=p))
        if options and options.get("target") is not None:
            # The episode's target chosen by the caller (e.g. one any-target policy tested on
            # each branch); the draw above still happens, so the rest of the episode is the
            # same as with the drawn target.
            if options["target"] not in TARGETS:
                raise ValueError(
                    f"reset option target must be one of {TARGETS}, got {options['target']!r}"
                )
            self.target_name = str(options["target"])
        rotation = float(rng.uniform(-cfg.initial_rotation_deg, cfg.initial_rotation_deg))
        platform_seed = int(rng.integers(2**31 - 1))
        if self._world.oracle is not None:
            self._world.oracle.rng = np.random.default_rng(int(rng.integers(2**31 - 1)))
        drawn = self._randomize(rng) if cfg.randomization.enabled else None
        self.platform.reset(seed=platform_seed, rotation_deg=rotation)
        cal = self.platform.calibration
        self._to_full = cfg.reference_width_px / cal.width_px  # frame px -> full-res px
        frame = self.platform.capture()
        self._target = self._target_px(self.target_name)
        sheath = self.platform.sheath_px
        result = self.knowledge.reset(
            frame,
            self._target,
            key=self._map_key(),
            sheath_px=sheath,
            sheath_radius_px=None if sheath is None else SHEATH_RADIUS_MM / cal.mm_per_px,
        )
        assert result.tip is not None and result.path is not None
        self._path = result.path
        self._path_px = result.path.points_px.astype(np.float64)
        self._path_full = self._path_px * self._to_full
        self._tip = result.tip.tip_px
        self._section = self._target_section(result.vessels)
        self._remaining_total = max(float(result.path.length_px) * self._to_full, 1e-9)
        if cfg.remaining == "geodesic":
            geodesic = result.vessels.geodesic_at(self._tip, self._target) * self._to_full
            if not math.isfinite(geodesic):
                raise PlanningError("the tip is not connected to the target through the vessels")
            self._remaining_total = max(geodesic, 1e-9)
        self._tip_detected = True
        self._heading = self._tip_heading(frame)
        self._accumulated_mm = 0.0
        self._steps = 0
        self._last_action = np.zeros(2)
        self._tip_delta_px = np.zeros(2)
        self._obs = self._observe(frame)
        info = self._measure()
        info.update(initial_rotation_deg=rotation, platform_seed=platform_seed)
        info.update(target=self.target_name, path_length_px=self._path.length_px * self._to_full)
        info.update(path_length_mm=self._path.length_px * cal.mm_per_px)
        phantom = getattr(self.platform, "phantom", None)
        info.update(phantom=getattr(phantom, "name", None), phantom_seed=self.phantom_seed)
        if drawn is not None:
            info["randomization"] = drawn
        return self._observation(info), info

    def _randomize(self, rng: np.random.Generator) -> dict[str, Any]:
        """Draw this episode's randomization and apply it to the platform and the detector."""
        cfg = self.config.randomization
        world = self._world
        platform = self.platform
        phantom = getattr(platform, "phantom", None)
        needs_sim = cfg.wire or cfg.start or cfg.camera
        if needs_sim and not (hasattr(platform, "set_wire") and world.base_rod is not None):
            raise ValueError(
                "NavEnvConfig.randomization of the wire, start or camera needs the sim platform "
                f"(SimPlatform), not {type(platform).__name__}"
            )
        d = draw_randomization(cfg, rng, base_rod=world.base_rod, phantom=phantom)
        if d.rod is not None or d.start_position_mm is not None:
            rod = dataclasses.replace(world.base_rod, **(d.rod or {}))
            platform.set_wire(rod, d.start_position_mm, d.start_direction)  # type: ignore[attr-defined]
        if d.appearance is not None:
            platform.set_appearance(d.appearance)  # type: ignore[attr-defined]
        if world.perturb is not None:
            to_frame = platform.calibration.width_px / self.config.reference_width_px
            world.perturb.begin(d.tip_noise_px * to_frame, d.tip_dropout, d.tip_seed)
        return d.info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        cfg = self.config
        a = checked_action(action)
        t_mm, r_deg = float(a[0] * cfg.max_translation_mm), float(a[1] * cfg.max_rotation_deg)
        # Algorithm 1: a move that would leave [-d_b, d_f] ends the episode with R_bp; it is
        # not executed. The range is the env's (config); a platform refusal also ends it.
        out_of_range = not cfg.limits.in_range(self.platform.accumulated_translation_mm + t_mm)
        if out_of_range:
            report = MotionReport(t_mm, r_deg, 0.0, 0.0, 0.0, 0.0, refused=True)
        else:
            report = self.platform.move(t_mm, r_deg)
            out_of_range = report.refused
        self._accumulated_mm += report.translation_mm
        self._steps += 1
        frame = self.platform.capture()
        det = self.knowledge.update(frame)
        self._tip_detected = det is not None
        previous_tip = self._tip
        if det is not None:
            self._tip = det.tip_px
            self._heading = self._tip_heading(frame)
        self._tip_delta_px = np.asarray(self._tip - previous_tip, dtype=np.float64)
        self._last_action = a
        self._obs = self._observe(frame)
        info = self._measure()
        success = bool(info[f"success_{cfg.success_region}"])
        shaping = dict(
            distance_to_path_px=info["distance_to_path_px"],
            remaining_px=info["remaining_px"],
            distance_to_target_px=info["distance_to_target_px"],
            w1=cfg.w1,
            w2=cfg.w2,
            euclidean_weight=cfg.euclidean_weight,
        )
        boundary_penalty = cfg.boundary_penalty
        if boundary_penalty is None:
            steps_left = cfg.max_episode_steps - self._steps + 1
            boundary_penalty = steps_left * sum(continuous_reward(cfg.reward, **shaping).values())
        reward, terms = step_reward(
            cfg.reward,
            success=success,
            out_of_range=out_of_range,
            success_reward=cfg.success_reward,
            boundary_penalty=boundary_penalty,
            **shaping,
        )
        terminated = bool(success or out_of_range)
        truncated = bool(not terminated and self._steps >= cfg.max_episode_steps)
        info.update(terms)
        info.update(
            commanded_translation_mm=t_mm,
            commanded_rotation_deg=r_deg,
            translation_mm=report.translation_mm,
            rotation_deg=report.rotation_deg,
            push_time_ms=report.push_time_ms,
            rotate_time_ms=report.rotate_time_ms,
            motor_time_ms=report.motor_time_ms,
            stalled=bool(report.stalled),
            out_of_range=bool(out_of_range),
            accumulated_translation_mm=self._accumulated_mm,
            step=self._steps,
            is_success=bool(success),
        )
        return self._observation(info), reward, terminated, truncated, info

    def _observation(self, info: dict[str, Any]) -> Any:
        assert self._obs is not None
        if not self.config.knowledge_state:
            return self._obs
        return {"image": self._obs, "state": self.knowledge_state(info)}

    @property
    def state_features(self) -> tuple[str, ...]:
        """Names of the state vector's entries under this config."""
        cfg = self.config
        return state_feature_names(**{name: getattr(cfg, name) for name in STATE_OPTIONS})

    def _tip_heading(self, frame: np.ndarray) -> np.ndarray:
        """Where the tip points (:data:`STATE_HEADING_FEATURES`), zeros when not observed."""
        if not (self.config.knowledge_state and self.config.state_heading):
            return np.zeros(2)
        from kvd.perception.tip.heading import HEADING_RADIUS_MM, tip_heading

        vessels = self.knowledge.vessels
        radius = HEADING_RADIUS_MM / self.platform.calibration.mm_per_px
        return tip_heading(frame, self._tip, radius, None if vessels is None else vessels.mask)

    def knowledge_state(self, info: dict[str, Any]) -> np.ndarray:
        """The knowledge state vector (:data:`STATE_FEATURES`) of the current step.

        Args:
            info: This step's ``info`` (uses ``path_index``).
        """
        cfg = self.config
        cal = self.platform.calibration
        size = np.array([cal.width_px, cal.height_px], dtype=np.float64)
        mm = cal.mm_per_px
        path = self._path_px
        j = int(info["path_index"])

        def ahead(distance_mm: float) -> np.ndarray:
            # points_px are 8-connected pixel steps: index distance ~ px distance along the path.
            return path[min(j + max(int(round(distance_mm / mm)), 1), len(path) - 1)]

        direction = ahead(cfg.state_lookahead_mm) - path[j]
        norm = float(np.hypot(*direction))
        direction = direction / norm if norm > 0 else np.zeros(2)
        ahead_mm = [
            np.clip((ahead(far) - self._tip) * mm / 40.0, -2.0, 2.0)
            for far in (PATH_AHEAD_MM if cfg.state_path_ahead else ())
        ]
        total = self._remaining_total
        limits = cfg.limits
        span = limits.forward_range_mm + limits.backward_range_mm
        inserted = 2.0 * (self._accumulated_mm + limits.backward_range_mm) / span - 1.0
        state = np.concatenate(
            [
                2.0 * self._tip / size - 1.0,
                self._tip_delta_px * mm / cfg.max_translation_mm,
                np.clip((path[j] - self._tip) * mm / 10.0, -3.0, 3.0),
                direction,
                (self._target - self._tip) * mm / 100.0,
                [info["remaining_px"] / total, inserted],
                self._last_action,
                [self._steps / cfg.max_episode_steps],
                self._heading if cfg.state_heading else [],
                [info["slack_mm"] / 100.0] if cfg.state_slack else [],
                np.clip((self._target - self._tip) * mm / 10.0, -2.0, 2.0)
                if cfg.state_near_target
                else [],
                *ahead_mm,
            ]
        )
        return np.clip(state, -STATE_BOUND, STATE_BOUND).astype(np.float32)

    def _observe(self, frame: np.ndarray) -> np.ndarray:
        cfg = self.config
        img = resize_gray_to_rgb(frame, cfg.obs_width_px, cfg.obs_height_px)
        if cfg.observation == "raw":
            return img
        h, w = np.shape(frame)[:2]
        scale = np.array([cfg.obs_width_px / w, cfg.obs_height_px / h])
        tip = self._tip if cfg.mark_tip == "current" else self._path.resampled_px[0]
        return explicit_observation(
            img, tip * scale, self._target * scale, self._path.resampled_px * scale, cfg.marks
        )

    def _target_section(self, vessels: Any) -> tuple[np.ndarray, float]:
        """The target's cross-section (``success_region='section'``): the unit vector along
        the branch at the target and the chord's half-length (full-res px)."""
        delta = self.config.success_distance_px
        path = self._path_full
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        back = np.concatenate([np.cumsum(steps[::-1])[::-1], [0.0]])  # arclength to the end
        j = int(np.flatnonzero(back >= 2.0 * delta)[-1]) if (back >= 2.0 * delta).any() else 0
        axis = self._target * self._to_full - path[j]
        norm = float(np.hypot(*axis))
        axis = axis / norm if norm > 0 else np.array([1.0, 0.0])
        _, radius = vessels.boundary_at(self._target)
        half = min(float(radius) * self._to_full, SECTION_HALF_WIDTH_MAX * delta)
        return axis, half

    def _section_distance(self, tip_full: np.ndarray) -> float:
        """Full-res px from the tip to the target's cross-section chord."""
        axis, half = self._section
        d = np.asarray(tip_full, dtype=np.float64) - self._target * self._to_full
        along = float(d @ axis)
        across = abs(float(d[0] * axis[1] - d[1] * axis[0]))
        return float(np.hypot(along, max(0.0, across - half)))

    def _measure(self) -> dict[str, Any]:
        """Everything the metrics need about the current tip (distances in full-res px)."""
        cal = self.platform.calibration
        tip_full = self._tip * self._to_full
        j, d_path = nearest_path_point(tip_full, self._path_full)
        ndt, boundary = self._world.knowledge.vessels.boundary_at(self._tip)  # type: ignore[union-attr]
        d_target = float(np.hypot(*(self._tip - self._target))) * self._to_full
        path_remaining = remaining_path_length(self._path_full, j)
        extra: dict[str, float] = {}
        if self.config.remaining == "geodesic":
            vessels = self._world.knowledge.vessels
            geodesic = vessels.geodesic_at(self._tip, self._target) * self._to_full  # type: ignore[union-attr]
            # a tip tracked onto a piece of vessel cut off from the target: as far as the start
            extra["geodesic_remaining_px"] = (
                geodesic if math.isfinite(geodesic) else self._remaining_total
            )
        remaining = extra.get("geodesic_remaining_px", path_remaining)
        delta = self.config.success_distance_px
        d_section = self._section_distance(tip_full)
        success_section = False
        if d_section <= delta:
            # Through the lumen too: a vessel beside the target in the projection is not it.
            through = extra.get("geodesic_remaining_px")
            if through is None:
                vessels = self._world.knowledge.vessels
                through = vessels.geodesic_at(self._tip, self._target) * self._to_full  # type: ignore[union-attr]
            success_section = bool(through <= delta + self._section[1])
        success_point = bool(d_target <= delta)
        extra["distance_to_section_px"] = d_section
        extra["success_point"] = success_point
        # The region contains the point's disc by construction (the lumen guard's 8-connected
        # geodesic may read a few px over the straight line, or inf on a map cut in pieces).
        extra["success_section"] = success_point or success_section
        if self.config.slack_margin_mm is not None or self.config.state_slack:
            full_px_per_mm = self._to_full / cal.mm_per_px
            progress_px = self._remaining_total - remaining
            slack_mm = self._accumulated_mm - progress_px / full_px_per_mm
            extra["slack_mm"] = slack_mm
            if self.config.slack_margin_mm is not None:
                remaining += max(0.0, slack_mm - self.config.slack_margin_mm) * full_px_per_mm
        return {
            "tip_px": self._tip.copy(),
            "tip_fullres_px": tip_full,
            "frame_to_fullres": self._to_full,
            "tip_mm": cal.px_to_mm(self._tip),
            "tip_detected": self._tip_detected,
            "target_px": self._target.copy(),
            "distance_to_target_px": d_target,
            "distance_to_target_mm": d_target / self._to_full * cal.mm_per_px,
            "distance_to_path_px": d_path,
            "path_index": j,
            "path_remaining_px": path_remaining,
            **extra,
            "remaining_px": remaining,
            "tip_ndt": ndt,
            "tip_boundary_px": boundary * self._to_full,
            "tip_boundary_mm": boundary * cal.mm_per_px,
            "is_success": False,
        }

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """The current observation image (``rgb_array``), or None without a render mode."""
        if self.render_mode != "rgb_array":
            return None
        return None if self._obs is None else self._obs.copy()

    @property
    def path(self) -> Any:
        """The BDA-star path of the current episode (frame px)."""
        return self._path
