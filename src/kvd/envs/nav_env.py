"""The KVD guidewire-navigation gymnasium env (paper Algorithm 1): the episode loop over any Platform.

What an episode asks for and how it is scored is :mod:`kvd.envs.task`; the state vector's entries
are the observables of :mod:`kvd.envs.observables`; drawing the anatomy per episode, the frozen
encoder and the state-only view are wrappers (:mod:`kvd.envs.wrappers`), composed by
:func:`kvd.envs.make`. The settings are :class:`kvd.config.EnvConfig`.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from kvd.config.env import EnvConfig
from kvd.constants import TARGETS
from kvd.envs.observables import STATE_BOUND, StateView, entry_names, select, state_vector
from kvd.envs.observations import explicit_observation, resize_gray_to_rgb
from kvd.envs.randomization import PerturbedTipDetector
from kvd.envs.randomization import draw as draw_randomization
from kvd.envs.task import (
    TargetSection,
    axis_start_index,
    continuous_reward,
    episode_end,
    nearest_path_point,
    remaining_path_length,
    step_reward,
)
from kvd.knowledge import Knowledge
from kvd.perception.tip import SHEATH_RADIUS_MM, OracleTipDetector, TrackerSmoothing
from kvd.perception.tip.heading import HEADING_RADIUS_MM, tip_heading
from kvd.phantom import Phantom
from kvd.planning import PlanningError
from kvd.platform import MotionReport, Platform
from kvd.sim import CameraConfig, SimPlatform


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
class World:
    """One platform with the knowledge stage bound to it (one per phantom)."""

    platform: Platform
    knowledge: Knowledge
    oracle: Any  # the OracleTipDetector whose rng is reseeded per episode, or None
    segmenter: str  # what makes the vessel map: part of its cache key
    perturb: PerturbedTipDetector | None = None  # tip noise / dropout (randomization)
    base_rod: Any = None  # the platform's own RodConfig (the wire randomization's base)


def sim_camera(config: EnvConfig, width_px: int | None = None, height_px: int | None = None) -> Any:
    """The sim camera of ``config.camera`` (render size unless given), its sensor noise binned
    from ``reference_width_px`` when ``binned_noise``."""
    cam = config.camera
    w = cam.render_width_px if width_px is None else width_px
    h = cam.render_height_px if height_px is None else height_px
    sensor = max(w, cam.reference_width_px) if cam.binned_noise else None
    return CameraConfig(width_px=w, height_px=h, sensor_width_px=sensor)


class GuidewireNavEnv(gym.Env):
    """Navigate the guidewire tip to a branch target from camera frames (paper Algorithm 1).

    Reset retracts the wire to the start with a drawn initial rotation, segments the vessels
    (cached per phantom), locates the tip and plans the BDA-star path to the target. Each step
    scales the action from [-1, 1]^2 to (translation mm, rotation deg), executes it, locates
    the new tip, and scores it (:mod:`kvd.envs.task`). The episode ends on success, when a move
    would leave the movement range (R_bp; nothing moves), or at the step limit.

    The observation is the image of the variant (``EnvConfig.observation.variant``: raw frame
    or explicit observation), or ``Dict(image=..., state=...)`` for the variants that observe
    the knowledge state vector.

    Units in ``info``: ``tip_px`` and ``target_px`` are pixels of the frame the platform
    renders (e.g. 612x512); every distance (``distance_to_target_px``, ``distance_to_path_px``,
    ``path_remaining_px``, ``tip_boundary_px``) and ``tip_fullres_px`` are pixels of the
    full-resolution camera (``camera.reference_width_px``), the paper's units, so delta = 40 px
    and the reward weights mean what they mean in the paper. ``frame_to_fullres`` is the factor.

    Args:
        config: Env configuration; None is ``EnvConfig()``.
        platform: Platform to drive; None builds a :class:`kvd.sim.SimPlatform`.
        knowledge: Knowledge stage for ``platform``; None builds one from the config.
        phantom: The sim's phantom when no platform is given; None: ``phantoms.name``. With
            ``phantoms.seeds`` the env waits for :class:`kvd.envs.wrappers.PhantomSampling`
            to give it one (:func:`kvd.envs.make` composes them).
        render_mode: None or ``"rgb_array"`` (the current observation image).
        device: Torch device of the FR-UNet segmenter and the YOLOv8 tip detector.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        config: EnvConfig | None = None,
        *,
        platform: Platform | None = None,
        knowledge: Knowledge | None = None,
        phantom: Any = None,
        render_mode: str | None = None,
        device: str = "cpu",
    ) -> None:
        config = EnvConfig() if config is None else config
        if not isinstance(config, EnvConfig):
            raise TypeError(
                f"GuidewireNavEnv takes a kvd.config.EnvConfig, got {type(config).__name__} "
                "(a flat dict of the old NavEnvConfig: kvd.config.migrate.legacy_env)"
            )
        self._device = device
        self.config = config
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if platform is not None and config.phantoms.seeds is not None:
            raise ValueError("phantoms.seeds draws sim platforms; do not pass a platform as well")
        self._observables = select(config.observation.state_features)
        self._needs = frozenset().union(*(o.needs for o in self._observables))
        self._detector: Any = None
        self.phantom_seed: int | None = None
        self._world: World | None = None
        if platform is not None:
            self._world = self._make_world(platform, knowledge)
        elif phantom is not None or config.phantoms.seeds is None:
            if phantom is None:
                phantom = Phantom.named(config.phantoms.name)
            self._world = self.sim_world(phantom)
        w, h = config.observation.size_px
        image_space = gym.spaces.Box(0, 255, (h, w, 3), dtype=np.uint8)
        self.observation_space: gym.spaces.Space = image_space
        if self.variant.knowledge_state:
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
        self._history: collections.deque[np.ndarray] = collections.deque()

    # ------------------------------------------------------------------ building
    @property
    def variant(self) -> Any:
        """The observation variant (:class:`kvd.config.Variant`)."""
        return self.config.variant

    @property
    def world(self) -> World:
        """The platform and knowledge stage of the current episode."""
        if self._world is None:
            raise RuntimeError(
                "this env draws its phantom per episode (phantoms.seeds) and has none yet: make "
                "it with kvd.envs.make, which adds the PhantomSampling wrapper"
            )
        return self._world

    @property
    def platform(self) -> Platform:
        """The platform of the current episode."""
        return self.world.platform

    @property
    def knowledge(self) -> Knowledge:
        """The knowledge stage of the current episode."""
        return self.world.knowledge

    def _tip_detector(self, platform: Platform) -> tuple[Any, Any]:
        cfg = self.config.knowledge
        if cfg.tip_source == "oracle":
            ref = self.config.camera.reference_width_px
            noise = cfg.tip_noise_px * platform.calibration.width_px / ref
            oracle = OracleTipDetector(platform, noise_px=noise, rng=np.random.default_rng(0))
            return oracle, oracle
        if self._detector is None:
            from kvd.perception.tip import YoloTipDetector
            from kvd.perception.tip.yolo import YoloTipConfig

            self._detector = YoloTipDetector(
                cfg.detector_weights, YoloTipConfig(device=self._device)
            )
        return self._detector, None

    def _make_world(self, platform: Platform, knowledge: Knowledge | None) -> World:
        cfg = self.config.knowledge
        detector, oracle = self._tip_detector(platform)
        perturb = PerturbedTipDetector(detector) if self.config.randomization.tip else None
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
                "EnvConfig.randomization: tip noise and dropout need the env to build the "
                "knowledge stage (do not pass knowledge= as well)"
            )
        segmenter = "oracle" if cfg.segmenter_weights is None else str(cfg.segmenter_weights)
        rod = getattr(platform, "rod", None)
        return World(platform, knowledge, oracle, segmenter, perturb, getattr(rod, "config", None))

    def sim_world(self, phantom: Any) -> World:
        """A sim platform on ``phantom`` with its knowledge stage (not yet in use)."""
        platform = SimPlatform(
            phantom, camera=sim_camera(self.config), limits=self.config.task.limits
        )
        return self._make_world(platform, None)

    def use_world(self, world: World, phantom_seed: int | None = None) -> None:
        """Run the next episodes on ``world`` (from :meth:`sim_world`)."""
        self._world = world
        self.phantom_seed = phantom_seed

    def _map_key(self) -> tuple:
        """Vessel-map cache key of the current view: phantom, segmenter, calibration, look."""
        platform = self.platform
        cal = platform.calibration
        name = getattr(getattr(platform, "phantom", None), "name", type(platform).__name__)
        look = getattr(getattr(platform, "camera", None), "appearance", None)
        key = (name, cal.mm_per_px, cal.origin_mm, cal.width_px, cal.height_px)
        return (*key, self.world.segmenter, look)

    def _target_px(self, name: str) -> np.ndarray:
        if self.config.task.target_px is not None:
            return np.asarray(self.config.task.target_px, dtype=np.float64)
        phantom = getattr(self.platform, "phantom", None)
        if phantom is None:
            raise ValueError("this platform has no phantom: set task.target_px")
        return self.platform.calibration.mm_to_px(np.asarray(phantom.targets_mm[name])[:2])

    # ------------------------------------------------------------------ episode
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        task = self.config.task
        rng = self.np_random
        world = self.world
        if task.target in TARGETS:
            self.target_name = task.target
        elif task.target_weights is None:
            self.target_name = str(rng.choice(TARGETS))
        else:
            p = np.asarray(task.target_weights) / sum(task.target_weights)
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
        rotation = float(rng.uniform(-task.initial_rotation_deg, task.initial_rotation_deg))
        platform_seed = int(rng.integers(2**31 - 1))
        if world.oracle is not None:
            world.oracle.rng = np.random.default_rng(int(rng.integers(2**31 - 1)))
        drawn = self._randomize(rng) if self.config.randomization.enabled else None
        self.platform.reset(seed=platform_seed, rotation_deg=rotation)
        cal = self.platform.calibration
        self._to_full = self.config.camera.reference_width_px / cal.width_px  # frame -> full-res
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
        self.section = self._target_section(result.vessels)
        self._remaining_total = max(float(result.path.length_px) * self._to_full, 1e-9)
        if task.remaining == "geodesic":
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
        return self._observation(info, reset=True), info

    def _randomize(self, rng: np.random.Generator) -> dict[str, Any]:
        """Draw this episode's randomization and apply it to the platform and the detector."""
        cfg = self.config.randomization
        world = self.world
        platform = self.platform
        phantom = getattr(platform, "phantom", None)
        needs_sim = cfg.wire or cfg.start or cfg.camera
        if needs_sim and not (hasattr(platform, "set_wire") and world.base_rod is not None):
            raise ValueError(
                "EnvConfig.randomization of the wire, start or camera needs the sim platform "
                f"(SimPlatform), not {type(platform).__name__}"
            )
        d = draw_randomization(cfg, rng, base_rod=world.base_rod, phantom=phantom)
        if d.rod is not None or d.start_position_mm is not None:
            rod = dataclasses.replace(world.base_rod, **(d.rod or {}))
            platform.set_wire(rod, d.start_position_mm, d.start_direction)  # type: ignore[attr-defined]
        if d.appearance is not None:
            platform.set_appearance(d.appearance)  # type: ignore[attr-defined]
        if world.perturb is not None:
            to_frame = platform.calibration.width_px / self.config.camera.reference_width_px
            world.perturb.begin(d.tip_noise_px * to_frame, d.tip_dropout, d.tip_seed)
        return d.info()

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        task = self.config.task
        a = checked_action(action)
        t_mm, r_deg = float(a[0] * task.max_translation_mm), float(a[1] * task.max_rotation_deg)
        # Algorithm 1: a move that would leave [-d_b, d_f] ends the episode with R_bp; it is
        # not executed. The range is the env's (config); a platform refusal also ends it.
        out_of_range = not task.limits.in_range(self.platform.accumulated_translation_mm + t_mm)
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
        success = bool(info[f"success_{task.success_region}"])
        shaping = dict(
            distance_to_path_px=info["distance_to_path_px"],
            remaining_px=info["remaining_px"],
            distance_to_target_px=info["distance_to_target_px"],
            w1=task.w1,
            w2=task.w2,
            euclidean_weight=task.euclidean_weight,
        )
        boundary_penalty = task.boundary_penalty
        if boundary_penalty is None:
            steps_left = task.max_episode_steps - self._steps + 1
            boundary_penalty = steps_left * sum(
                continuous_reward(self.variant.reward, **shaping).values()
            )
        reward, terms = step_reward(
            self.variant.reward,
            success=success,
            out_of_range=out_of_range,
            success_reward=task.success_reward,
            boundary_penalty=boundary_penalty,
            **shaping,
        )
        terminated, truncated = episode_end(
            success, out_of_range, self._steps, task.max_episode_steps
        )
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

    def _observation(self, info: dict[str, Any], *, reset: bool = False) -> Any:
        assert self._obs is not None
        if not self.variant.knowledge_state:
            return self._obs
        state = self.knowledge_state(info)
        n = self.config.observation.state_history
        if n > 1:  # the last n state vectors, newest first; a reset repeats its first
            if reset:
                self._history = collections.deque([state] * n, maxlen=n)
            else:
                self._history.appendleft(state)
            state = np.concatenate(list(self._history))
        return {"image": self._obs, "state": state}

    @property
    def state_features(self) -> tuple[str, ...]:
        """Names of the state vector's entries under this config (with ``state_history`` N > 1,
        the entries of k steps before are suffixed ``@-k``)."""
        names = entry_names(self.config.observation.state_features)
        past = range(1, self.config.observation.state_history)
        return names + tuple(f"{name}@-{k}" for k in past for name in names)

    def _tip_heading(self, frame: np.ndarray) -> np.ndarray:
        """Where the tip points (the ``tip_heading`` observable), zeros when not observed."""
        if not (self.variant.knowledge_state and "heading" in self._needs):
            return np.zeros(2)
        vessels = self.knowledge.vessels
        radius = HEADING_RADIUS_MM / self.platform.calibration.mm_per_px
        return tip_heading(frame, self._tip, radius, None if vessels is None else vessels.mask)

    def knowledge_state(self, info: dict[str, Any]) -> np.ndarray:
        """The knowledge state vector of the current step (the configured observables).

        Args:
            info: This step's ``info`` (uses ``path_index``, ``remaining_px``, ``slack_mm``).
        """
        cal = self.platform.calibration
        task = self.config.task
        view = StateView(
            tip_px=np.asarray(self._tip, dtype=np.float64),
            tip_delta_px=self._tip_delta_px,
            target_px=self._target,
            path_px=self._path_px,
            path_index=int(info["path_index"]),
            frame_size_px=np.array([cal.width_px, cal.height_px], dtype=np.float64),
            mm_per_px=cal.mm_per_px,
            remaining_px=float(info["remaining_px"]),
            remaining_total_px=self._remaining_total,
            accumulated_mm=self._accumulated_mm,
            forward_range_mm=task.forward_range_mm,
            backward_range_mm=task.backward_range_mm,
            max_translation_mm=task.max_translation_mm,
            last_action=np.asarray(self._last_action, dtype=np.float64),
            steps=self._steps,
            max_episode_steps=task.max_episode_steps,
            lookahead_mm=self.config.observation.lookahead_mm,
            heading=self._heading,
            slack_mm=float(info.get("slack_mm", 0.0)),
        )
        return state_vector(self._observables, view)

    def _observe(self, frame: np.ndarray) -> np.ndarray:
        obs = self.config.observation
        w, h = obs.size_px
        img = resize_gray_to_rgb(frame, w, h)
        if self.variant.observation == "raw":
            return img
        fh, fw = np.shape(frame)[:2]
        scale = np.array([w / fw, h / fh])
        tip = self._tip if obs.mark_tip == "current" else self._path.resampled_px[0]
        return explicit_observation(
            img, tip * scale, self._target * scale, self._path.resampled_px * scale, obs.marks
        )

    def _target_section(self, vessels: Any) -> TargetSection:
        """The target's cross-section of the lumen on the camera plane (mm, relative to the
        frame's pixel origin): the chord across the branch through the target."""
        mm = self.platform.calibration.mm_per_px
        delta_mm = self.config.task.success_distance_px / self._to_full * mm
        j = axis_start_index(self._path_px * mm, delta_mm)
        _, radius_px = vessels.boundary_at(self._target)
        target_mm = self._target * mm
        return TargetSection.through(
            target_mm, target_mm - self._path_px[j] * mm, float(radius_px) * mm, delta_mm
        )

    def _measure(self) -> dict[str, Any]:
        """Everything the metrics need about the current tip (distances in full-res px)."""
        cal = self.platform.calibration
        task = self.config.task
        vessels = self.knowledge.vessels
        assert vessels is not None
        full_per_mm = self._to_full / cal.mm_per_px
        tip_full = self._tip * self._to_full
        j, d_path = nearest_path_point(tip_full, self._path_full)
        ndt, boundary = vessels.boundary_at(self._tip)
        d_target = float(np.hypot(*(self._tip - self._target))) * self._to_full
        path_remaining = remaining_path_length(self._path_full, j)
        extra: dict[str, float] = {}
        if task.remaining == "geodesic":
            geodesic = vessels.geodesic_at(self._tip, self._target) * self._to_full
            # a tip tracked onto a piece of vessel cut off from the target: as far as the start
            extra["geodesic_remaining_px"] = (
                geodesic if math.isfinite(geodesic) else self._remaining_total
            )
        remaining = extra.get("geodesic_remaining_px", path_remaining)
        delta = task.success_distance_px
        d_section = self.section.distance_mm(self._tip * cal.mm_per_px) * full_per_mm
        success_section = False
        if d_section <= delta:
            # Through the lumen too: a vessel beside the target in the projection is not it.
            through = extra.get("geodesic_remaining_px")
            if through is None:
                through = vessels.geodesic_at(self._tip, self._target) * self._to_full
            success_section = bool(through <= delta + self.section.half_width_mm * full_per_mm)
        success_point = bool(d_target <= delta)
        extra["distance_to_section_px"] = d_section
        extra["success_point"] = success_point
        # The region contains the point's disc by construction (the lumen guard's 8-connected
        # geodesic may read a few px over the straight line, or inf on a map cut in pieces).
        extra["success_section"] = success_point or success_section
        if task.slack_margin_mm is not None or "slack" in self._needs:
            progress_px = self._remaining_total - remaining
            slack_mm = self._accumulated_mm - progress_px / full_per_mm
            extra["slack_mm"] = slack_mm
            if task.slack_margin_mm is not None:
                remaining += max(0.0, slack_mm - task.slack_margin_mm) * full_per_mm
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
