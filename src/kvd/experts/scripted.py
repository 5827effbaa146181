"""A scripted (ground-truth) controller that steers the wire into a named branch.

It stands in for a skilled operator in tests and demos. It feeds the wire up the aorta, and at
every ostium on the way it sets the tip's rotation so the wire goes the right way: into the
branch of the path, past any other. Which rotation does that is decided by the wall contact,
not by free-space geometry (a wire pressed on the outer curvature of the arch drops into the
first ostium it meets unless the angled tip leads the shaft past it), so the controller
*rehearses*: it tries each candidate rotation and push on a copy of the bench
(``SimPlatform.state`` / ``set_state``) and takes the one that gets past the ostium the right
way in the fewest moves, as an operator who knows the wire would. Inside the target branch it
swings the tip onto the target. It pulls back and tries again when the tip goes wrong anyway
(a wrong branch, past the ostium, the shaft looping while the tip is held).

It reads ``SimPlatform.ground_truth()`` and the phantom's centerlines, so it is a simulator
tool, not a policy.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kvd.envs.task import SECTION_AXIS_BACK, TargetSection
from kvd.experts.steering import Steering, rotate, unit
from kvd.phantom.navigation import (
    WALL_MARGIN_SAMPLES,
    Locator,
    Ostium,
    Where,
    target_path_mm,
    vessel_at,
)
from kvd.platform import Calibration, MotionReport

__all__ = [
    "PAPER_DELTA_PX",
    "REFERENCE_WIDTH_PX",
    "WALL_MARGIN_SAMPLES",
    "ScriptedConfig",
    "clip_to_range",
    "RelayedWire",
    "ScriptedResult",
    "Send",
    "StopDriving",
    "TargetRegion",
    "drive_to_target",
    "target_path_mm",
    "tolerance_mm",
    "vessel_at",
]

#: The paper's success threshold delta (px) on its full-resolution (2448 px wide) frame.
PAPER_DELTA_PX = 40.0
REFERENCE_WIDTH_PX = 2448


@dataclass(frozen=True)
class ScriptedConfig:
    """Behaviour of the scripted controller.

    Attributes:
        rotate: Steer with rotations; ``False`` only pushes and pulls (the baseline that
            shows branch choice depends on the tip).
        rehearse: At each ostium and inside the target branch, try the candidate rotations
            and pushes on a copy of the bench and make the best; ``False`` aims the tip by a
            free-space model instead (into the path's branch, away from others) and relies
            on retrying.
        rehearsal_rotations_deg: Tip rotations (relative to the current one) rehearsed; one
            larger than R is turned over several moves.
        gate_advances_mm: Pushes per move rehearsed at an ostium.
        reach_advances_mm: Pushes (pulls if negative) per move rehearsed inside the target.
        rehearsal_moves: Moves one rehearsed try may take.
        advance_mm: Push per move while no ostium is near.
        slow_advance_mm: Push per move inside the target branch and, without rehearsal,
            near an ostium.
        retract_mm: Pull per move while recovering from a wrong turn.
        lookahead_mm: How far ahead along the path the aim point lies.
        approach_mm: Distance before an ostium from which the tip is set for it.
        commit_mm: Depth past a branch's mouth (~4 mm past the parent's wall) from which a tip
            has entered it; a shallower tip is only brushing the ostium on its way past.
        enter_mm: Depth past the mouth of the path's branch from which a rehearsal counts the
            tip as in (deeper than ``commit_mm``: the next push must not pop it out again).
        retry_backoff_mm: Each further retry at the same ostium starts this much farther back.
        max_retries: Give up after this many failed tries at one ostium (or at the target).
        final_approach_mm: Inside the target branch and this close, swing the tip onto
            the target (rotation and feed chosen together).
        min_rotation_deg: Rotations smaller than this are skipped (saves motor time).
        max_slack_mm: Inserted wire beyond the tip's progress along the path that counts
            as a loop (the shaft buckling into the arch or ascending aorta while the tip
            is held); the controller then pulls until the slack is below ``slack_mm``.
        slack_mm: Slack left after unlooping.
        max_steps: Give up after this many moves.
        delta_px: Success tolerance in px of the reference (full-resolution) frame.
        reference_width_px: Width of the frame ``delta_px`` refers to.
        in_plane: Measure the tip-to-target distance in the camera plane (x, y), as the
            paper does on the image; ``False`` measures it in 3D.
        success_region: ``'point'`` (the paper): the tip within delta of the target point;
            ``'section'``: within delta of the target's cross-section of the lumen, the tip in
            the target branch (``NavEnvConfig.success_region``, here from the ground truth:
            the chord's half-length is the branch's radius at the target, at most 1.5 delta,
            and "in the target branch" is the ground truth's, not a lumen geodesic). The
            rehearsals accept a try that reaches the section, so the moves differ too.
    """

    rotate: bool = True
    rehearse: bool = True
    rehearsal_rotations_deg: tuple[float, ...] = (
        0.0, 45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0,
    )  # fmt: skip
    gate_advances_mm: tuple[float, ...] = (4.0, 8.0)
    reach_advances_mm: tuple[float, ...] = (2.0, 4.0, 8.0, -2.0)
    rehearsal_moves: int = 12
    advance_mm: float = 15.0
    slow_advance_mm: float = 3.0
    retract_mm: float = 10.0
    lookahead_mm: float = 8.0
    approach_mm: float = 25.0
    commit_mm: float = 4.0
    enter_mm: float = 8.0
    retry_backoff_mm: float = 5.0
    max_retries: int = 4
    final_approach_mm: float = 15.0
    min_rotation_deg: float = 8.0
    max_slack_mm: float = 120.0
    slack_mm: float = 40.0
    max_steps: int = 400
    delta_px: float = PAPER_DELTA_PX
    in_plane: bool = True
    reference_width_px: int = REFERENCE_WIDTH_PX
    success_region: str = "point"

    def __post_init__(self) -> None:
        if self.success_region not in ("point", "section"):
            raise ValueError(
                "ScriptedConfig.success_region must be 'point' or 'section', "
                f"got {self.success_region!r}"
            )
        for name in (
            "advance_mm",
            "slow_advance_mm",
            "retract_mm",
            "lookahead_mm",
            "approach_mm",
            "delta_px",
        ):
            _check_range(self, name, 0.0, 100.0, low_open=True)
        for name, hi in (
            ("commit_mm", 30.0),
            ("enter_mm", 30.0),
            ("retry_backoff_mm", 50.0),
            ("final_approach_mm", 100.0),
            ("min_rotation_deg", 90.0),
        ):
            _check_range(self, name, 0.0, hi)
        if not self.rehearsal_rotations_deg or not all(
            math.isfinite(a) and abs(a) <= 360 for a in self.rehearsal_rotations_deg
        ):
            raise ValueError(
                "ScriptedConfig.rehearsal_rotations_deg must be a non-empty tuple of angles in "
                f"[-360, 360], got {self.rehearsal_rotations_deg!r}"
            )
        for name in ("gate_advances_mm", "reach_advances_mm"):
            value = getattr(self, name)
            if not value or not all(math.isfinite(t) and 0 < abs(t) <= 100 for t in value):
                raise ValueError(
                    f"ScriptedConfig.{name} must be a non-empty tuple of nonzero moves of at "
                    f"most 100 mm, got {value!r}"
                )
        if not (0 < self.slack_mm < self.max_slack_mm <= 1000):
            raise ValueError(
                "ScriptedConfig.slack_mm and max_slack_mm must satisfy "
                f"0 < slack_mm < max_slack_mm <= 1000, got {self.slack_mm!r}, "
                f"{self.max_slack_mm!r}"
            )
        for name, lo, hi in (
            ("max_steps", 1, 100000),
            ("rehearsal_moves", 1, 100),
            ("max_retries", 0, 1000),
        ):
            value = getattr(self, name)
            if not (isinstance(value, int) and lo <= value <= hi):
                raise ValueError(f"ScriptedConfig.{name} must be in [{lo}, {hi}], got {value!r}")
        if not (isinstance(self.reference_width_px, int) and self.reference_width_px >= 16):
            raise ValueError(
                f"ScriptedConfig.reference_width_px must be an int >= 16, got {self.reference_width_px!r}"
            )


def _check_range(
    cfg: ScriptedConfig, name: str, lo: float, hi: float, low_open: bool = False
) -> None:
    value = getattr(cfg, name)
    ok = math.isfinite(value) and (lo < value if low_open else lo <= value) and value <= hi
    if not ok:
        bracket = "(" if low_open else "["
        raise ValueError(
            f"ScriptedConfig.{name} must be in {bracket}{lo:g}, {hi:g}], got {value!r}"
        )


@dataclass
class ScriptedResult:
    """What one scripted run did.

    Attributes:
        target: Branch name.
        success: Tip ended within ``tolerance_mm`` of the target (in the image plane unless
            ``ScriptedConfig.in_plane`` is False), or of its cross-section with
            ``success_region='section'`` (then ``final_distance_mm`` may exceed the tolerance).
        tolerance_mm: delta converted to mm through the calibration.
        final_distance_mm: Tip-to-target distance at the end.
        tip_mm: (T+1, 3) tip positions, start included.
        tip_px: (T+1, 2) the same in pixels.
        reports: The T motion reports.
        retractions: Number of recoveries from a wrong turn.
        rehearsed_moves: Moves tried on a copy of the bench (not made; not in ``steps``).
        frames: Camera frames after each move, when requested.
    """

    target: str
    success: bool
    tolerance_mm: float
    final_distance_mm: float
    tip_mm: np.ndarray
    tip_px: np.ndarray
    reports: list[MotionReport] = field(default_factory=list)
    retractions: int = 0
    rehearsed_moves: int = 0
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def steps(self) -> int:
        """Number of moves made."""
        return len(self.reports)


def tolerance_mm(calibration: Any, config: ScriptedConfig) -> float:
    """delta (px of the reference frame) in mm, through the calibration of the current frame."""
    return (
        config.delta_px * calibration.mm_per_px * calibration.width_px / config.reference_width_px
    )


def drive_to_target(
    platform: Any,
    target: str,
    config: ScriptedConfig | None = None,
    *,
    record_frames: bool = False,
    on_step: Any = None,
) -> ScriptedResult:
    """Drive the wire from its current state toward ``target`` using ground truth.

    Args:
        platform: A ``SimPlatform`` (already reset).
        target: 'LSA', 'LCA' or 'BCA'.
        config: Controller behaviour.
        record_frames: Keep a camera frame after every move.
        on_step: Optional ``callable(step, report, distance_mm)`` (progress display).

    Returns:
        The trajectory and outcome.
    """
    cfg = config or ScriptedConfig()
    driver = _Driver(platform, target, cfg)
    tol = tolerance_mm(platform.calibration, cfg)
    gt = platform.ground_truth()
    tips_mm, tips_px = [gt.tip_mm], [gt.tip_px]
    reports: list[MotionReport] = []
    frames: list[np.ndarray] = []
    dist = driver.distance(gt.tip_mm)
    for step in range(cfg.max_steps):
        if driver.arrived(gt.tip_mm, dist):
            break
        move = driver.decide(gt, dist)
        if move is None:
            break
        t_mm, r_deg = move
        t_mm = clip_to_range(platform, t_mm)
        if abs(t_mm) < 1e-9 and r_deg == 0.0:
            break  # at the end of the movement range with nothing left to do
        report = platform.move(t_mm, r_deg)
        reports.append(report)
        new = platform.ground_truth()
        driver.observe(gt, new, t_mm, r_deg, report)
        gt = new
        dist = driver.distance(gt.tip_mm)
        tips_mm.append(gt.tip_mm)
        tips_px.append(gt.tip_px)
        if record_frames:
            frames.append(platform.capture())
        if on_step is not None:
            on_step(step, report, dist)
    return ScriptedResult(
        target=target,
        success=driver.arrived(gt.tip_mm, dist),
        tolerance_mm=tol,
        final_distance_mm=dist,
        tip_mm=np.array(tips_mm),
        tip_px=np.array(tips_px),
        reports=reports,
        retractions=driver.retractions,
        rehearsed_moves=driver.rehearsed_moves,
        frames=frames,
    )


#: ``send(translation_mm, rotation_deg) -> report``: a move made elsewhere (the console's
#: control link, a training env's ``step``) and its report, a dict with ``translation_mm``,
#: ``rotation_deg``, ``stalled``, ``refused``, ``motor_time_ms`` (missing keys read as 0/False).
Send = Callable[[float, float], dict[str, Any]]


class StopDriving(Exception):
    """Raised by ``send`` or ``on_step`` to end a drive early (the tip is in the branch, the
    episode the moves go to has ended)."""


class RelayedWire:
    """What :func:`drive_to_target` needs of a platform, with the moves made elsewhere.

    The controller reads the simulator (ground truth, phantom, limits) and rehearses on it;
    the moves it chooses go out through ``send``: the console's control link (an operator's
    path, for trials), or a training env's ``step`` (scripted demonstrations,
    :mod:`kvd.agents.demos`), where the reward and the observation of each move are taken.

    Args:
        sim: The :class:`kvd.sim.SimPlatform` the moves act on in the end.
        send: Makes one move and returns its report.
    """

    def __init__(self, sim: Any, send: Send) -> None:
        self.sim = sim
        self.send = send
        self.moves = 0

    @property
    def phantom(self) -> Any:
        return self.sim.phantom

    @property
    def rehearsal_platform(self) -> Any:
        """The sim itself: the scripted controller rehearses its moves there (and puts the
        sim back), then sends the chosen ones."""
        return self.sim

    @property
    def calibration(self) -> Calibration:
        return self.sim.calibration

    @property
    def limits(self) -> Any:
        return self.sim.limits

    @property
    def accumulated_translation_mm(self) -> float:
        return float(self.sim.accumulated_translation_mm)

    def ground_truth(self) -> Any:
        return self.sim.ground_truth()

    def capture(self) -> Any:
        return self.sim.capture()

    def move(self, translation_mm: float, rotation_deg: float) -> MotionReport:
        r = self.send(float(translation_mm), float(rotation_deg))
        self.moves += 1
        return MotionReport(
            commanded_translation_mm=float(translation_mm),
            commanded_rotation_deg=float(rotation_deg),
            translation_mm=float(r.get("translation_mm") or 0.0),
            rotation_deg=float(r.get("rotation_deg") or 0.0),
            push_time_ms=float(r.get("motor_time_ms") or 0.0),
            rotate_time_ms=0.0,
            stalled=bool(r.get("stalled")),
            refused=bool(r.get("refused")),
            message=str(r.get("message") or ""),
        )


@dataclass(frozen=True)
class _Goal:
    """What a rehearsal tries to reach.

    Attributes:
        judge: ``(where, distance_mm, tip_mm) -> True`` (reached), ``False`` (missed for good) or
            ``None`` (not yet).
        score: ``(tip_mm, distance_mm) -> float``, higher is better: ranks tries that do not
            reach the goal.
    """

    judge: Callable[[Where, float, np.ndarray], bool | None]
    score: Callable[[np.ndarray, float], float]


class TargetRegion:
    """Whether a tip is at the target, from the ground truth: the paper's point (the tip within
    delta of the target point) or the target's cross-section of the lumen inside the target
    branch (``ScriptedConfig.success_region``).

    Args:
        phantom: The phantom (its vessel tree and targets).
        target: The target branch.
        calibration: The camera's, for delta in mm (:func:`tolerance_mm`).
        config: delta, the reference width, ``in_plane`` and ``commit_mm`` are used.
        locator: The phantom's :class:`~kvd.phantom.navigation.Locator` for ``target``, when
            the caller has one (else one is built with ``config.commit_mm``).
    """

    def __init__(
        self,
        phantom: Any,
        target: str,
        calibration: Any,
        config: ScriptedConfig | None = None,
        locator: Locator | None = None,
    ) -> None:
        self.cfg = config or ScriptedConfig()
        self.locator = locator or Locator(phantom, target, self.cfg.commit_mm)
        if self.locator.target != target:
            raise ValueError(f"locator is for {self.locator.target!r}, not {target!r}")
        self.goal = np.asarray(phantom.targets_mm[target], dtype=np.float64)
        #: delta in mm.
        self.tol = tolerance_mm(calibration, self.cfg)

    def arrived(
        self,
        tip_mm: np.ndarray,
        region: str = "point",
        where: Where | None = None,
        dist: float | None = None,
    ) -> bool:
        """Whether the tip is at the target by ``region`` ('point' or 'section'); ``where`` and
        ``dist``: the tip's :class:`Where` and :meth:`distance`, when the caller has them."""
        if region not in ("point", "section"):
            raise ValueError(f"region must be 'point' or 'section', got {region!r}")
        tip = np.asarray(tip_mm, dtype=np.float64)
        if (self.distance(tip) if dist is None else dist) <= self.tol:
            return True
        if region != "section":
            return False
        if (where or self.locator.where(tip)).vessel != self.locator.target:
            return False
        return self.section_distance(tip) <= self.tol

    @functools.cached_property
    def section(self) -> TargetSection:
        """The target's cross-section of the lumen (:class:`kvd.envs.task.TargetSection`, mm):
        across the branch at the target, in the image plane unless ``in_plane`` is False."""
        target = self.locator.target
        v = self.locator.vessels[target]
        s = self.locator.arclength[target]
        i = int(np.argmin(np.abs(s - self.locator.target_s)))
        j = int(np.argmin(np.abs(s - (self.locator.target_s - SECTION_AXIS_BACK * self.tol))))
        axis = v.centerline_mm[i] - v.centerline_mm[min(j, i - 1) if i > 0 else 0]
        goal = self.goal
        if self.cfg.in_plane:
            axis, goal = axis[:2], goal[:2]
        return TargetSection.through(goal, axis, float(v.radius_mm[i]), self.tol)

    def section_distance(self, tip_mm: np.ndarray) -> float:
        """Tip to the target's cross-section of the lumen (a chord in the image plane, or a
        disc in 3D), mm."""
        return self.section.distance_mm(tip_mm)

    def distance(self, tip_mm: np.ndarray) -> float:
        """Tip-to-target distance: in the image plane (as the paper measures it) or in 3D."""
        d = np.asarray(tip_mm, dtype=np.float64) - self.goal
        return float(np.linalg.norm(d[:2] if self.cfg.in_plane else d))


class _Driver:
    """The decisions of one scripted run and the state they carry from move to move."""

    def __init__(self, platform: Any, target: str, cfg: ScriptedConfig) -> None:
        phantom = platform.phantom
        self.platform = platform
        # Where moves are rehearsed: the platform itself, or the simulator behind it when the
        # real moves go elsewhere (``rehearsal_platform``: the console sends them through the
        # page). Without ``state`` / ``set_state`` there is nothing to rehearse on.
        self.bench = getattr(platform, "rehearsal_platform", platform)
        if cfg.rehearse and not (hasattr(self.bench, "state") and hasattr(self.bench, "set_state")):
            cfg = dataclasses.replace(cfg, rehearse=False)
        self.cfg = cfg
        self.limits = platform.limits
        self.goal = np.asarray(phantom.targets_mm[target], dtype=np.float64)
        self.path, _ = target_path_mm(phantom, target)
        self.s_path = np.concatenate(
            [[0.0], np.cumsum(np.linalg.norm(np.diff(self.path, axis=0), axis=1))]
        )
        self.locator = Locator(phantom, target, cfg.commit_mm)
        self.region = TargetRegion(phantom, target, platform.calibration, cfg, self.locator)
        self.tol = self.region.tol
        self.steering = Steering()
        self.plan: list[tuple[float, float]] = []  # rehearsed moves still to make
        self.recovering: tuple[str, float] | None = None  # (vessel, arclength) to pull back to
        self.retries: dict[str, int] = {}  # wrong turns per branch
        self.retractions = 0
        self.rehearsed_moves = 0
        self.unfold_pulls = 0  # pulls left to straighten a wire that folds while pushed
        self.stuck_pulls = 0  # pulls in a row that did not move the wire
        self.unlooping = False  # pulling slack out of a loop
        self.spins = 0  # rotate-only moves in a row

    # ------------------------------------------------------------------ measures
    def arrived(self, tip_mm: np.ndarray, dist: float, where: Where | None = None) -> bool:
        """Whether the tip is at the target by ``ScriptedConfig.success_region`` (``where``:
        the tip's, when the caller has it)."""
        return self.region.arrived(tip_mm, self.cfg.success_region, where, dist)

    def section_distance(self, tip_mm: np.ndarray) -> float:
        """Tip to the target's cross-section of the lumen, mm (:class:`TargetRegion`)."""
        return self.region.section_distance(tip_mm)

    def distance(self, tip_mm: np.ndarray) -> float:
        """Tip-to-target distance: in the image plane (as the paper measures it) or in 3D."""
        return self.region.distance(tip_mm)

    def slack_mm(self, gt: Any) -> float:
        """Inserted wire length minus the tip's progress along the path (loops show here)."""
        wire = np.asarray(gt.wire_mm, dtype=np.float64)
        length = float(np.linalg.norm(np.diff(wire, axis=0), axis=1).sum())
        return length - self.progress_mm(gt.tip_mm)

    def progress_mm(self, tip_mm: np.ndarray) -> float:
        """Arclength along the target path of the path point nearest the tip."""
        i = int(np.argmin(np.linalg.norm(self.path - np.asarray(tip_mm), axis=1)))
        return float(self.s_path[i])

    # ------------------------------------------------------------------ decisions
    def decide(self, gt: Any, dist: float) -> tuple[float, float] | None:
        """The next move: (translation_mm, rotation_deg), or None to give up."""
        where = self.locator.where(gt.tip_mm)
        if max(self.retries.values(), default=0) > self.cfg.max_retries:
            return None  # tried enough: give up, as an operator would
        if self.plan and where.status not in ("wrong", "passed"):
            return self.plan.pop(0)
        self.plan = []
        move = self._recover(where, gt)
        if move is not None:
            return move
        cfg = self.cfg
        ostium = None
        if where.vessel != self.locator.target:
            ostium = self.locator.next_ostium(where.vessel, where.s_mm, cfg.approach_mm)
        if cfg.rehearse and (ostium is not None or where.vessel == self.locator.target):
            if ostium is not None:
                self.plan, _ = self._rehearse(self._gate(ostium), cfg.gate_advances_mm)
            else:
                self.plan, _ = self._rehearse(self._reach(), cfg.reach_advances_mm)
            if self.plan:
                return self.plan.pop(0)
            # No try gets any farther from here: back off (farther each time) and come again.
            key = self.locator.target if ostium is None else ostium.branch
            tries = self.retries[key] = self.retries.get(key, 0) + 1
            self.retractions += 1
            return -(cfg.retract_mm + cfg.retry_backoff_mm * (tries - 1)), 0.0
        if where.vessel == self.locator.target and dist < cfg.final_approach_mm and cfg.rotate:
            return self._final_approach(gt)
        if where.status == "deep":
            return -max(1.0, 0.7 * dist), 0.0
        return self._advance(gt, where, ostium, dist)

    def _recover(self, where: Where, gt: Any) -> tuple[float, float] | None:
        """Pulls and wiggles that undo a wrong turn, a wedge, a loop or a fold (else None)."""
        cfg = self.cfg
        if where.status in ("wrong", "passed"):
            missed = self.locator.missed_branch(where)
            if self.recovering is None:
                self.retries[missed] = self.retries.get(missed, 0) + 1
                self.retractions += 1
            # Each retry starts farther back, so the tip has room to settle its new orientation.
            extra = cfg.retry_backoff_mm * min(self.retries.get(missed, 1) - 1, 4)
            self.recovering = self.locator.back_point(where, extra)
        elif self.recovering is not None:
            # Keep pulling until the tip is back a little before the ostium it missed.
            back_vessel, back_s = self.recovering
            chain = self.locator.chain
            if where.vessel in chain and (
                chain.index(where.vessel) < chain.index(back_vessel)
                or (where.vessel == back_vessel and where.s_mm <= back_s)
                or where.vessel == self.locator.target
            ):
                self.recovering = None
        if self.stuck_pulls > 0:
            # A pull that did not move at all: the wire is wedged. Loosen it with a short push
            # and a turn (alternating sides) before pulling again, as one would by hand.
            side = 0.5 if self.stuck_pulls % 2 else -0.5
            return 2.0, (self.limits.max_rotation_deg * side if cfg.rotate else 0.0)
        if self.recovering is not None:
            return -cfg.retract_mm, 0.0
        return self._unloop(where, gt)

    def _unloop(self, where: Where, gt: Any) -> tuple[float, float] | None:
        cfg = self.cfg
        if not self.unlooping and self.slack_mm(gt) > cfg.max_slack_mm:
            # Far more wire in than the tip has advanced: the shaft is looping while the tip is
            # held. Pull the loop out and count it as a failed try at the ostium ahead.
            self.unlooping = True
            self.retractions += 1
            ahead = self.locator.next_ostium(where.vessel, where.s_mm, cfg.approach_mm)
            if ahead is not None:
                self.retries[ahead.branch] = self.retries.get(ahead.branch, 0) + 1
        if self.unlooping:
            if self.slack_mm(gt) > cfg.slack_mm:
                return -cfg.retract_mm, 0.0
            self.unlooping = False
        if self.unfold_pulls > 0:
            # The tip went backward while pushing: the wire is folding into a loop, which more
            # pushing only makes worse. Pull it straight first.
            self.unfold_pulls -= 1
            return -cfg.retract_mm, 0.0
        return None

    def _final_approach(self, gt: Any) -> tuple[float, float]:
        """Swing the bent tip onto the target and feed to it."""
        cfg = self.cfg
        r_deg, t_mm = self.steering.final_approach(
            gt.tip_mm, gt.wire_mm, self.goal, self.limits.max_rotation_deg, cfg.slow_advance_mm
        )
        if abs(r_deg) < cfg.min_rotation_deg:
            r_deg = 0.0
        if abs(t_mm) < 0.5 and r_deg == 0.0:
            t_mm = float(np.sign(t_mm) or 1.0) * 0.5
        return t_mm, r_deg

    def _advance(
        self, gt: Any, where: Where, ostium: Ostium | None, dist: float
    ) -> tuple[float, float]:
        """A push along the path, the tip aimed by the free-space model."""
        cfg = self.cfg
        axis = Steering.shaft(gt.wire_mm)[1]
        t_mm = cfg.advance_mm
        if ostium is not None:
            # Without rehearsal: face into the path's branch, away from any other.
            into = self._into(ostium)
            enter = ostium.branch in self.locator.chain
            want = into if enter else -into
            tries = self.retries.get(ostium.branch, 0)
            if tries:
                # A retry after a wrong turn: try another tip orientation around the shaft.
                want = rotate(want, axis, math.radians(90.0 * ((tries + 1) // 2) * (-1) ** tries))
            t_mm = cfg.slow_advance_mm
        else:
            # Aimed from the shaft, not the tip: the bent tip sits off the shaft axis, and
            # aiming from it makes the controller chase its own offset.
            shaft = gt.wire_mm[max(0, len(gt.wire_mm) - 1 - int(cfg.lookahead_mm // 2))]
            i = int(np.argmin(np.linalg.norm(self.path - shaft, axis=1)))
            s_aim = min(self.s_path[-1], self.s_path[i] + 2.0 * cfg.lookahead_mm)
            j = min(len(self.path) - 1, int(np.searchsorted(self.s_path, s_aim)))
            want = unit(self.path[j] - shaft)
            if where.vessel == self.locator.target:
                t_mm = cfg.slow_advance_mm
            else:
                t_mm = min(t_mm, max(cfg.slow_advance_mm, self._to_next_ostium(where)))
        t_mm = min(t_mm, max(1.0, 0.7 * dist))
        r_deg = 0.0
        # With rehearsal the ostia set the tip's rotation; on the way to them it only matters
        # inside the target branch.
        aim = ostium is not None or where.vessel == self.locator.target or not cfg.rehearse
        if cfg.rotate and aim:
            r_best, cos_best, cos_now = self.steering.best_rotation(
                unit(gt.tip_direction), axis, want, self.limits.max_rotation_deg
            )
            if abs(r_best) >= cfg.min_rotation_deg and cos_best > cos_now + 0.05:
                r_deg = r_best
                if ostium is not None and cos_now < 0.3 and self.spins < 2:
                    # Turn on the spot before an ostium, but not forever: a tip held by
                    # the wall does not follow the base rotation until the wire moves.
                    t_mm = 0.0
        self.spins = self.spins + 1 if t_mm == 0.0 else 0
        return t_mm, r_deg

    def _to_next_ostium(self, where: Where) -> float:
        """Feed that brings the tip a little into the approach zone of the next ostium."""
        s_next = min(
            (
                o.s_mm
                for o in self.locator.ostia
                if o.parent == where.vessel and o.s_mm > where.s_mm
            ),
            default=math.inf,
        )
        return s_next - where.s_mm - self.cfg.approach_mm + self.cfg.slow_advance_mm

    def _into(self, ostium: Ostium) -> np.ndarray:
        """Unit direction from a branch's origin into it (through the mouth)."""
        v = self.locator.vessels[ostium.branch]
        origin = self.locator.vessels[v.parent].centerline_mm[v.ostium_index]
        k = min(len(v.centerline_mm) - 1, int(v.wall_index or 0) + 12)
        return unit(v.centerline_mm[k] - origin)

    # ------------------------------------------------------------------ rehearsal
    def _gate(self, ostium: Ostium) -> _Goal:
        """Getting the right way past ``ostium``; progress along the path scores a try that
        does not get there."""

        def judge(where: Where, dist: float, tip_mm: np.ndarray) -> bool | None:
            past = self.locator.past(where, ostium)
            if past and where.vessel == ostium.branch:
                # Into the path's branch: deep enough that the next push does not pop it out.
                depth = self.locator.depth_mm(where.vessel, where.s_mm)
                return True if depth >= self.cfg.enter_mm else None
            return past

        return _Goal(judge, lambda tip, dist: self.progress_mm(tip))

    def _reach(self) -> _Goal:
        """The tip within the tolerance of the target; nearness scores a try that misses."""
        target = self.locator.target

        def judge(where: Where, dist: float, tip_mm: np.ndarray) -> bool | None:
            if self.arrived(tip_mm, dist, where):
                return True
            if where.vessel != target or where.status in ("wrong", "passed"):
                return False
            # Well past the target: more pushing only gets there by folding the wire against
            # the branch's closed end, which no operator would do.
            overshoot = where.s_mm - self.locator.target_s
            return False if overshoot > self.tol else None

        return _Goal(judge, lambda tip, dist: -dist)

    def _rehearse(
        self, goal: _Goal, advances_mm: tuple[float, ...]
    ) -> tuple[list[tuple[float, float]], bool]:
        """The moves toward ``goal``, found by trying each candidate rotation and push on a
        copy of the bench (``SimPlatform.state`` / ``set_state``).

        Returns:
            (moves, whether they reach the goal). The best try reaches it in the fewest moves
            (then with the smallest rotation); when none does, the best is the try whose
            score peaked highest, cut at that peak (empty when no try improves on now).
        """
        cfg = self.cfg
        rotations = cfg.rehearsal_rotations_deg if cfg.rotate else (0.0,)
        saved = self.bench.state()
        gt = self.bench.ground_truth()
        now = goal.score(gt.tip_mm, self.distance(gt.tip_mm))
        best_key: tuple[float, float, float] = (2.0, 0.0, 0.0)
        best: list[tuple[float, float]] = []
        try:
            for rot in sorted(rotations, key=abs):
                for adv in advances_mm:
                    # Once a try gets there, a later one (no smaller rotation) must be shorter.
                    cap = cfg.rehearsal_moves if best_key[0] else int(best_key[1]) - 1
                    if cap < 1:
                        continue
                    moves, ok, peak, n_peak = self._try(goal, rot, adv, cap)
                    self.bench.set_state(saved)
                    if ok:
                        key = (0.0, float(len(moves)), abs(rot))
                    elif peak > now + 1e-6:
                        key, moves = (1.0, -peak, abs(rot)), moves[:n_peak]
                    else:
                        continue
                    if key < best_key:
                        best_key, best = key, moves
        finally:
            self.bench.set_state(saved)
        return best, best_key[0] == 0.0

    def _try(
        self, goal: _Goal, rotation_deg: float, advance_mm: float, max_moves: int
    ) -> tuple[list[tuple[float, float]], bool, float, int]:
        """Turn the tip by ``rotation_deg`` (over as many moves as R needs) while feeding
        ``advance_mm`` per move until ``goal`` is reached or missed (``max_moves`` at most).

        Returns:
            (the moves, whether the goal was reached, the best score on the way while not
            missed, the number of moves to that best).
        """
        r_max = self.limits.max_rotation_deg
        n_turn = math.ceil(abs(rotation_deg) / r_max - 1e-9)
        moves: list[tuple[float, float]] = []
        peak, n_peak = -math.inf, 0
        for k in range(max_moves):
            r_deg = rotation_deg / n_turn if k < n_turn else 0.0
            t_mm = clip_to_range(self.bench, advance_mm)
            self.bench.move(t_mm, r_deg)
            self.rehearsed_moves += 1
            moves.append((t_mm, r_deg))
            tip = self.bench.ground_truth().tip_mm
            where, dist = self.locator.where(tip), self.distance(tip)
            outcome = goal.judge(where, dist, tip)
            if outcome is False:
                break
            score = goal.score(tip, dist)
            if score > peak:
                peak, n_peak = score, len(moves)
            if outcome:
                return moves, True, peak, n_peak
        return moves, False, peak, n_peak

    # ------------------------------------------------------------------ feedback
    def observe(self, before: Any, after: Any, t_mm: float, r_deg: float, report: Any) -> None:
        """Learn from a move made: folds, wedges and the rotation's sign."""
        a = self.locator.locate(before.tip_mm)
        b = self.locator.locate(after.tip_mm)
        if t_mm >= 2.0 and a[0] == b[0] and b[1] < a[1] - 2.0:
            self.unfold_pulls = 2
        stuck = report.stalled and t_mm < 0 and abs(report.translation_mm) < 0.5
        self.stuck_pulls = self.stuck_pulls + 1 if stuck else 0
        if r_deg != 0.0:
            axis = Steering.shaft(before.wire_mm)[1]
            self.steering.observe(
                unit(before.tip_direction), unit(after.tip_direction), axis, r_deg
            )


def clip_to_range(platform: Any, t_mm: float) -> float:
    """Shorten a push/pull so the accumulated translation stays inside [-d_b, d_f]."""
    lim = platform.limits
    acc = platform.accumulated_translation_mm
    t = float(np.clip(t_mm, -lim.max_translation_mm, lim.max_translation_mm))
    return float(np.clip(acc + t, -lim.backward_range_mm, lim.forward_range_mm) - acc)
