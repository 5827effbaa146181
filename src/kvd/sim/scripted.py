"""A scripted (ground-truth) controller that steers the wire into a named branch.

It stands in for a human operator in tests and demos: it aims the curved tip at the next
point of the target's centerline path by rotating, advances, and retracts and retries when
the tip leaves the path (passed the ostium or entered the wrong vessel). It reads
``SimPlatform.ground_truth()``, so it is a simulator tool, not a policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kvd.platform import MotionReport

#: The paper's success threshold delta (px) on its full-resolution (2448 px wide) frame.
PAPER_DELTA_PX = 40.0
REFERENCE_WIDTH_PX = 2448
#: A tip counts as inside a branch this many centerline samples (~4 mm) past the parent's
#: wall; a tip only brushing an ostium's fillet often slips back out by itself.
WALL_MARGIN_SAMPLES = 8


@dataclass(frozen=True)
class ScriptedConfig:
    """Behaviour of the scripted controller.

    Attributes:
        rotate: Steer with rotations; ``False`` only pushes and pulls (the baseline that
            shows branch choice depends on the tip).
        advance_mm: Push per step while on the path.
        slow_advance_mm: Push per step near the ostium of the target (finer steering).
        retract_mm: Pull per step while recovering from a wrong turn.
        lookahead_mm: How far ahead along the path the aim point lies.
        approach_mm: Distance before an ostium from which the tip is turned into it (target)
            or away from it (other branches).
        retry_backoff_mm: Each further retry at the same ostium starts this much farther back.
        final_approach_mm: Inside the target branch and this close, swing the tip onto
            the target (rotation and feed chosen together).
        min_rotation_deg: Rotations smaller than this are skipped (saves motor time).
        through_ostium_mm: A branch on the path whose own next branch on the path leaves it
            within this distance of its ostium (the bovine LCA off the common trunk) is
            entered aiming straight into that next branch.
        max_slack_mm: Inserted wire beyond the tip's progress along the path that counts
            as a loop (the shaft buckling into the arch or ascending aorta while the tip
            is held); the controller then pulls until the slack is below ``slack_mm``.
        slack_mm: Slack left after unlooping.
        off_path_margin_mm: Clearance beyond the local lumen radius that counts as off path.
        max_steps: Give up after this many moves.
        delta_px: Success tolerance in px of the reference (full-resolution) frame.
        reference_width_px: Width of the frame ``delta_px`` refers to.
        in_plane: Measure the tip-to-target distance in the camera plane (x, y), as the
            paper does on the image; ``False`` measures it in 3D.
    """

    rotate: bool = True
    advance_mm: float = 8.0
    slow_advance_mm: float = 3.0
    retract_mm: float = 10.0
    lookahead_mm: float = 8.0
    approach_mm: float = 25.0
    retry_backoff_mm: float = 0.0
    final_approach_mm: float = 15.0
    min_rotation_deg: float = 8.0
    through_ostium_mm: float = 12.0
    max_slack_mm: float = 120.0
    slack_mm: float = 40.0
    off_path_margin_mm: float = 1.0
    max_steps: int = 400
    delta_px: float = PAPER_DELTA_PX
    in_plane: bool = True
    reference_width_px: int = REFERENCE_WIDTH_PX

    def __post_init__(self) -> None:
        for name in (
            "advance_mm",
            "slow_advance_mm",
            "retract_mm",
            "lookahead_mm",
            "approach_mm",
            "delta_px",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 100):
                raise ValueError(f"ScriptedConfig.{name} must be in (0, 100], got {value!r}")
        if not (0 <= self.retry_backoff_mm <= 50):
            raise ValueError(
                f"ScriptedConfig.retry_backoff_mm must be in [0, 50], got {self.retry_backoff_mm!r}"
            )
        if not (0 <= self.final_approach_mm <= 100):
            raise ValueError(
                f"ScriptedConfig.final_approach_mm must be in [0, 100], got {self.final_approach_mm!r}"
            )
        if not (0 <= self.through_ostium_mm <= 50):
            raise ValueError(
                "ScriptedConfig.through_ostium_mm must be in [0, 50], "
                f"got {self.through_ostium_mm!r}"
            )
        if not (0 < self.slack_mm < self.max_slack_mm <= 1000):
            raise ValueError(
                "ScriptedConfig.slack_mm and max_slack_mm must satisfy "
                f"0 < slack_mm < max_slack_mm <= 1000, got {self.slack_mm!r}, "
                f"{self.max_slack_mm!r}"
            )
        if not (0 <= self.min_rotation_deg <= 90):
            raise ValueError(
                f"ScriptedConfig.min_rotation_deg must be in [0, 90], got {self.min_rotation_deg!r}"
            )
        if not (0 <= self.off_path_margin_mm <= 20):
            raise ValueError(
                "ScriptedConfig.off_path_margin_mm must be in [0, 20], "
                f"got {self.off_path_margin_mm!r}"
            )
        if not (isinstance(self.max_steps, int) and 1 <= self.max_steps <= 100000):
            raise ValueError(
                f"ScriptedConfig.max_steps must be in [1, 100000], got {self.max_steps!r}"
            )
        if not (isinstance(self.reference_width_px, int) and self.reference_width_px >= 16):
            raise ValueError(
                f"ScriptedConfig.reference_width_px must be an int >= 16, got {self.reference_width_px!r}"
            )


@dataclass
class ScriptedResult:
    """What one scripted run did.

    Attributes:
        target: Branch name.
        success: Tip ended within ``tolerance_mm`` of the target (in the image plane unless
            ``ScriptedConfig.in_plane`` is False).
        tolerance_mm: delta converted to mm through the calibration.
        final_distance_mm: Tip-to-target distance at the end.
        tip_mm: (T+1, 3) tip positions, start included.
        tip_px: (T+1, 2) the same in pixels.
        reports: The T motion reports.
        retractions: Number of recoveries from a wrong turn.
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
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def steps(self) -> int:
        """Number of moves made."""
        return len(self.reports)


def target_path_mm(phantom: Any, target: str) -> tuple[np.ndarray, np.ndarray]:
    """Centerline path from the access end of the aorta to the target, with its radii.

    Uses ``phantom.centerline_path(target)`` when the phantom provides it (radii then come
    from the nearest vessel samples); otherwise walks up the vessel tree from the target.

    Returns:
        (points (N, 3), radius_mm (N,)).
    """
    if hasattr(phantom, "centerline_path"):
        pts = np.asarray(phantom.centerline_path(target), dtype=np.float64)
        # The lumen SDF at the centerline is minus the local radius, also through the ostia.
        rad = np.maximum(-phantom.sdf.query(pts)[0].astype(np.float64), 0.5)
        return pts, rad
    vessels = phantom.vessels
    goal = np.asarray(phantom.targets_mm[target], dtype=np.float64)
    chain = []
    name: str | None = target
    while name is not None:
        chain.append(vessels[name])
        name = vessels[name].parent
    chain.reverse()  # aorta first
    pieces: list[np.ndarray] = []
    radii: list[np.ndarray] = []
    for i, v in enumerate(chain):
        c = np.asarray(v.centerline_mm, dtype=np.float64)
        r = np.asarray(v.radius_mm, dtype=np.float64)
        if i + 1 < len(chain):
            end = int(chain[i + 1].ostium_index) + 1
        else:
            end = int(np.argmin(np.linalg.norm(c - goal, axis=1))) + 1
        pieces.append(c[:end])
        radii.append(r[:end])
    return np.concatenate(pieces), np.concatenate(radii)


def tolerance_mm(calibration: Any, config: ScriptedConfig) -> float:
    """delta (px of the reference frame) in mm, through the calibration of the current frame."""
    return (
        config.delta_px * calibration.mm_per_px * calibration.width_px / config.reference_width_px
    )


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


def _rotate(v: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


class _Steering:
    """Predicts the tip direction after a base rotation and learns the rotation's sign.

    Free-space model: a base rotation turns the curved tip about the shaft axis just
    proximal to the bend. The sign convention is learned from the first rotations instead of
    being hard-coded, so the controller works with either handedness of the rod.
    """

    def __init__(self) -> None:
        self.sign = -1.0  # first guess; corrected by the first observed rotations
        self._votes = 0.0

    @staticmethod
    def shaft_axis(wire_mm: np.ndarray, back_mm: float = 12.0) -> np.ndarray:
        """Unit direction of the shaft just proximal to the bent tip."""
        return _Steering.shaft(wire_mm, back_mm)[1]

    @staticmethod
    def shaft(wire_mm: np.ndarray, back_mm: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
        """(point where the bent tip starts, shaft direction there)."""
        seg = np.linalg.norm(np.diff(wire_mm, axis=0), axis=1)
        from_tip = np.concatenate([[0.0], np.cumsum(seg[::-1])])[::-1]
        i = int(np.searchsorted(-from_tip, -back_mm))  # first node within back_mm of the tip
        i = min(max(i, 1), len(wire_mm) - 1)
        j = max(0, i - 4)
        return wire_mm[i], _unit(wire_mm[i] - wire_mm[j])

    def final_approach(
        self,
        tip_mm: np.ndarray,
        wire_mm: np.ndarray,
        goal: np.ndarray,
        max_deg: float,
        max_mm: float,
    ) -> tuple[float, float, float]:
        """(rotation_deg, translation_mm, predicted miss) that bring the tip nearest the goal.

        The bent tip swings about the shaft axis when the base turns, and moves along the
        axis when the wire is fed.
        """
        base, axis = self.shaft(wire_mm)
        best = (0.0, 0.0, math.inf)
        for a in np.linspace(-max_deg, max_deg, 37):
            p = base + _rotate(tip_mm - base, axis, math.radians(self.sign * a))
            t = float(np.clip((goal - p) @ axis, -max_mm, max_mm))
            miss = float(np.linalg.norm(p + t * axis - goal)) + 1e-3 * abs(a) / max_deg
            if miss < best[2]:
                best = (float(a), t, miss)
        return best

    def best_rotation(
        self, tip_dir: np.ndarray, axis: np.ndarray, goal_dir: np.ndarray, max_deg: float
    ) -> tuple[float, float, float]:
        """(rotation_deg, predicted alignment, current alignment) for the best angle."""
        angles = np.linspace(-max_deg, max_deg, 37)
        best, best_cos = 0.0, float(tip_dir @ goal_dir)
        for a in angles:
            d = _rotate(tip_dir, axis, math.radians(self.sign * a))
            cos = float(d @ goal_dir)
            if cos > best_cos + 1e-9:
                best, best_cos = float(a), cos
        return best, best_cos, float(tip_dir @ goal_dir)

    def observe(
        self, before: np.ndarray, after: np.ndarray, axis: np.ndarray, rotation_deg: float
    ) -> None:
        if abs(rotation_deg) < 5:
            return
        plus = _rotate(before, axis, math.radians(rotation_deg))
        minus = _rotate(before, axis, math.radians(-rotation_deg))
        vote = float(after @ plus) - float(after @ minus)
        self._votes = 0.7 * self._votes + vote
        self.sign = 1.0 if self._votes >= 0 else -1.0


def vessel_at(phantom: Any, point_mm: np.ndarray) -> str:
    """Name of the vessel a point lies in (smallest wall clearance; branches from ~4 mm
    past their parent's wall)."""
    return _Locator(phantom, "LSA").locate(np.asarray(point_mm, dtype=np.float64))[0]


class _Locator:
    """Which vessel the tip is in (smallest wall clearance) and how far along it."""

    def __init__(self, phantom: Any, target: str) -> None:
        from scipy.spatial import cKDTree

        self.vessels = phantom.vessels
        # A branch counts from where it leaves its parent's lumen (plus a little), so a tip
        # in the parent next to an ostium is not taken for a tip in the branch.
        self.first = {n: self._first_index(n) for n in self.vessels}
        self.trees = {n: cKDTree(v.centerline_mm[self.first[n] :]) for n, v in self.vessels.items()}
        self.arclength = {
            n: np.concatenate(
                [[0.0], np.cumsum(np.linalg.norm(np.diff(v.centerline_mm, axis=0), axis=1))]
            )
            for n, v in self.vessels.items()
        }
        chain = [target]
        while self.vessels[chain[-1]].parent is not None:
            chain.append(self.vessels[chain[-1]].parent)
        self.chain = chain[::-1]  # aorta, ..., target
        self.child = dict(zip(self.chain[:-1], self.chain[1:], strict=True))
        goal = np.asarray(phantom.targets_mm[target], dtype=np.float64)
        self.target = target
        self.target_s = self.arclength[target][
            int(self.trees[target].query(goal)[1]) + self.first[target]
        ]
        # Every ostium: (parent, arclength on the parent, branch, unit direction into it).
        self.ostia: list[tuple[str, float, str, np.ndarray, float]] = []
        for n, v in self.vessels.items():
            if v.parent is None:
                continue
            c = v.centerline_mm
            origin = self.vessels[v.parent].centerline_mm[v.ostium_index]
            k = min(len(c) - 1, int(getattr(v, "wall_index", None) or 0) + 12)
            into = _unit(c[k] - origin)
            s_parent = float(self.arclength[v.parent][v.ostium_index])
            self.ostia.append((v.parent, s_parent, n, into, float(v.radius_mm[0])))

    def next_ostium(
        self, vessel: str, s: float, ahead_mm: float
    ) -> tuple[str, np.ndarray, float] | None:
        """The nearest ostium on ``vessel`` the tip is approaching: (branch, direction, gap)."""
        best = None
        for parent, s_ost, branch, into, r in self.ostia:
            gap = s_ost - s
            if parent == vessel and -r - 2.0 <= gap <= ahead_mm:
                if best is None or gap < best[2]:
                    best = (branch, into, gap)
        return best

    def through(self, branch: str, within_mm: float) -> np.ndarray | None:
        """Direction into the next path branch when it leaves ``branch`` right at its ostium.

        The bovine LCA leaves the common trunk within a few mm of the aortic wall: the tip
        must face the LCA already when it passes the shared ostium, not the trunk.
        """
        child = self.child.get(branch)
        if child is None:
            return None
        v, c = self.vessels[branch], self.vessels[child]
        s = self.arclength[branch]
        if s[c.ostium_index] - s[v.wall_index or 0] > within_mm:
            return None
        for _, _, name, into, _ in self.ostia:
            if name == child:
                return into
        return None

    def _first_index(self, name: str) -> int:
        v = self.vessels[name]
        if v.parent is None:
            return 0
        wall = getattr(v, "wall_index", None)
        if wall is None:
            # Without a stored wall crossing: the first sample outside the parent's radius.
            parent = self.vessels[v.parent]
            r_parent = float(parent.radius_mm[v.ostium_index])
            origin = parent.centerline_mm[v.ostium_index]
            out = np.linalg.norm(v.centerline_mm - origin, axis=1) > r_parent
            wall = int(np.argmax(out)) if out.any() else 0
        return min(len(v.centerline_mm) - 1, int(wall) + WALL_MARGIN_SAMPLES)

    def locate(self, tip_mm: np.ndarray) -> tuple[str, float]:
        best, best_c, best_i = "aorta", math.inf, 0
        for n, tree in self.trees.items():
            d, i = tree.query(tip_mm)
            i = int(i) + self.first[n]
            c = d - float(self.vessels[n].radius_mm[i])
            if c < best_c:
                best, best_c, best_i = n, c, int(i)
        return best, float(self.arclength[best][best_i])

    def ostium_s(self, parent: str) -> tuple[float, float]:
        """(arclength of the next ostium on ``parent``, radius of that branch there)."""
        child = self.vessels[self.child[parent]]
        return float(self.arclength[parent][child.ostium_index]), float(child.radius_mm[0])

    def back_point(
        self, vessel: str, s: float, status: str, extra_mm: float = 0.0
    ) -> tuple[str, float]:
        """Where to pull the tip back to after it went wrong: before the ostium it missed."""
        if status == "wrong":
            v = self.vessels[vessel]
            while v.parent not in self.chain:
                v = self.vessels[v.parent]
            parent = v.parent
            s_ost = float(self.arclength[parent][v.ostium_index])
            return parent, s_ost - float(v.radius_mm[0]) - 5.0 - extra_mm
        s_ost, r_branch = self.ostium_s(vessel)
        return vessel, s_ost - r_branch - 5.0 - extra_mm

    def status(self, tip_mm: np.ndarray) -> tuple[str, str, float]:
        """('ok' | 'wrong' | 'passed' | 'deep', vessel, arclength along it)."""
        name, s = self.locate(tip_mm)
        if name not in self.chain:
            return "wrong", name, s
        if name == self.target:
            return ("deep" if s > self.target_s else "ok"), name, s
        s_ost, r_branch = self.ostium_s(name)
        if s > s_ost + r_branch + 3.0:
            return "passed", name, s
        return "ok", name, s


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
    phantom = platform.phantom
    goal = np.asarray(phantom.targets_mm[target], dtype=np.float64)
    path, _ = target_path_mm(phantom, target)
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    locator = _Locator(phantom, target)
    tol = tolerance_mm(platform.calibration, cfg)
    steering = _Steering()

    gt = platform.ground_truth()
    tips_mm, tips_px = [gt.tip_mm], [gt.tip_px]
    reports: list[MotionReport] = []
    frames: list[np.ndarray] = []
    retractions = 0
    recovering: tuple[str, float] | None = None
    retries: dict[str, int] = {}
    # Consecutive rotate-only moves, pulls left to unfold a loop, stuck pulls in a row,
    # unlooping (1 while pulling slack out).
    spins = [0, 0, 0, 0]
    dist = _distance(gt.tip_mm, goal, cfg)
    for step in range(cfg.max_steps):
        if dist <= tol:
            break
        t_mm, r_deg, recovering, new_retraction = _decide(
            cfg,
            gt,
            goal,
            dist,
            _slack_mm(gt, path, s_path),
            path,
            s_path,
            locator,
            steering,
            platform.limits,
            recovering,
            retries,
            spins,
        )
        retractions += int(new_retraction)
        t_mm = _clip_to_range(platform, t_mm)
        if abs(t_mm) < 1e-9 and r_deg == 0.0:
            break  # at the end of the movement range with nothing left to do
        before = locator.locate(gt.tip_mm)
        report = platform.move(t_mm, r_deg)
        reports.append(report)
        new = platform.ground_truth()
        after = locator.locate(new.tip_mm)
        if t_mm >= 2.0 and after[0] == before[0] and after[1] < before[1] - 2.0:
            spins[1] = 2
        stuck_pull = report.stalled and t_mm < 0 and abs(report.translation_mm) < 0.5
        spins[2] = spins[2] + 1 if stuck_pull else 0
        if r_deg != 0.0:
            axis = steering.shaft_axis(gt.wire_mm)
            steering.observe(_unit(gt.tip_direction), _unit(new.tip_direction), axis, r_deg)
        gt = new
        dist = _distance(gt.tip_mm, goal, cfg)
        tips_mm.append(gt.tip_mm)
        tips_px.append(gt.tip_px)
        if record_frames:
            frames.append(platform.capture())
        if on_step is not None:
            on_step(step, report, dist)
    return ScriptedResult(
        target=target,
        success=dist <= tol,
        tolerance_mm=tol,
        final_distance_mm=dist,
        tip_mm=np.array(tips_mm),
        tip_px=np.array(tips_px),
        reports=reports,
        retractions=retractions,
        frames=frames,
    )


def _decide(
    cfg: ScriptedConfig,
    gt: Any,
    goal: np.ndarray,
    dist: float,
    slack_mm: float,
    path: np.ndarray,
    s_path: np.ndarray,
    locator: _Locator,
    steering: _Steering,
    limits: Any,
    recovering: tuple[str, float] | None,
    retries: dict[str, int],
    spins: list[int],
) -> tuple[float, float, tuple[str, float] | None, bool]:
    """One control decision: (translation_mm, rotation_deg, recovery goal, new retraction).

    The recovery goal is (vessel, arclength) the tip must be pulled back to, or None.
    """
    tip = gt.tip_mm
    status, vessel, s_vessel = locator.status(tip)
    new_retraction = False
    if status in ("wrong", "passed"):
        new_retraction = recovering is None
        if new_retraction:
            missed = vessel if status == "wrong" else locator.child[vessel]
            retries[missed] = retries.get(missed, 0) + 1
        tries = retries.get(vessel if status == "wrong" else locator.child[vessel], 1)
        # Each retry starts farther back, so the tip has room to settle its new orientation.
        extra = cfg.retry_backoff_mm * min(tries - 1, 4)
        recovering = locator.back_point(vessel, s_vessel, status, extra)
    elif recovering is not None:
        # Keep pulling until the tip is back a little before the ostium it missed.
        back_vessel, back_s = recovering
        chain = locator.chain
        if vessel in chain and (
            chain.index(vessel) < chain.index(back_vessel)
            or (vessel == back_vessel and s_vessel <= back_s)
            or vessel == locator.target
        ):
            recovering = None
    if spins[2] > 0:
        # A pull that did not move at all: the wire is wedged. Loosen it with a short push and
        # a turn (alternating sides) before pulling again, as one would by hand.
        turn = limits.max_rotation_deg * (0.5 if spins[2] % 2 else -0.5) if cfg.rotate else 0.0
        return 2.0, turn, recovering, new_retraction
    if recovering is not None:
        return -cfg.retract_mm, 0.0, recovering, new_retraction
    if slack_mm > cfg.max_slack_mm and not spins[3]:
        # Far more wire in than the tip has advanced: the shaft is looping while the tip is
        # held. Pull the loop out and count it as a failed try at the ostium ahead, so the
        # next approach uses another tip orientation.
        spins[3] = 1
        ahead = locator.next_ostium(vessel, s_vessel, cfg.approach_mm)
        if ahead is not None:
            retries[ahead[0]] = retries.get(ahead[0], 0) + 1
        new_retraction = True
    if spins[3]:
        if slack_mm > cfg.slack_mm:
            return -cfg.retract_mm, 0.0, None, new_retraction
        spins[3] = 0
    if spins[1] > 0:
        # The tip went backward while pushing: the wire is folding into a loop, which more
        # pushing only makes worse. Pull it straight first.
        spins[1] -= 1
        return -cfg.retract_mm, 0.0, None, False
    if vessel == locator.target and dist < cfg.final_approach_mm and cfg.rotate:
        r_deg, t_mm, _ = steering.final_approach(
            gt.tip_mm, gt.wire_mm, goal, limits.max_rotation_deg, cfg.slow_advance_mm
        )
        if abs(r_deg) < cfg.min_rotation_deg:
            r_deg = 0.0
        if abs(t_mm) < 0.5 and r_deg == 0.0:
            t_mm = float(np.sign(t_mm) or 1.0) * 0.5
        return t_mm, r_deg, None, False
    if status == "deep":
        return -max(1.0, 0.7 * dist), 0.0, None, False
    axis = steering.shaft_axis(gt.wire_mm)
    tip_dir = _unit(gt.tip_direction)
    t_mm = cfg.advance_mm
    # What the tip should face: into the target's ostium, away from any other ostium ahead,
    # otherwise along the path (aimed from the shaft, not the tip: the bent tip sits off the
    # shaft axis, and aiming from it makes the controller chase its own offset).
    ahead = (
        locator.next_ostium(vessel, s_vessel, cfg.approach_mm) if vessel != locator.target else None
    )
    if ahead is not None:
        branch, into, gap = ahead
        enter = branch in locator.chain
        tries = retries.get(branch, 0)
        want = into if enter else -into
        if enter and branch != locator.target:
            deeper = locator.through(branch, cfg.through_ostium_mm)
            if deeper is not None:
                want = deeper
        if tries:
            # A retry after a wrong turn: try another tip orientation around the shaft.
            want = _rotate(want, axis, math.radians(90.0 * ((tries + 1) // 2) * (-1) ** tries))
        t_mm = cfg.slow_advance_mm
    else:
        shaft = gt.wire_mm[max(0, len(gt.wire_mm) - 1 - int(cfg.lookahead_mm // 2))]
        i = int(np.argmin(np.linalg.norm(path - shaft, axis=1)))
        s_aim = min(s_path[-1], s_path[i] + 2.0 * cfg.lookahead_mm)
        j = min(len(path) - 1, int(np.searchsorted(s_path, s_aim)))
        want = _unit(path[j] - shaft)
        if vessel == locator.target:
            t_mm = cfg.slow_advance_mm
    t_mm = min(t_mm, max(1.0, 0.7 * dist))
    r_deg = 0.0
    if cfg.rotate:
        r_best, cos_best, cos_now = steering.best_rotation(
            tip_dir, axis, want, limits.max_rotation_deg
        )
        if abs(r_best) >= cfg.min_rotation_deg and cos_best > cos_now + 0.05:
            r_deg = r_best
            if ahead is not None and ahead[2] < 8.0 and cos_now < 0.3 and spins[0] < 2:
                # Turn on the spot right before an ostium, but not forever: a tip held by
                # the wall does not follow the base rotation until the wire moves.
                t_mm = 0.0
    spins[0] = spins[0] + 1 if t_mm == 0.0 else 0
    return t_mm, r_deg, None, new_retraction


def _slack_mm(gt: Any, path: np.ndarray, s_path: np.ndarray) -> float:
    """Inserted wire length minus the tip's progress along the path (loops show here)."""
    wire = np.asarray(gt.wire_mm, dtype=np.float64)
    length = float(np.linalg.norm(np.diff(wire, axis=0), axis=1).sum())
    i = int(np.argmin(np.linalg.norm(path - np.asarray(gt.tip_mm), axis=1)))
    return length - float(s_path[i])


def _distance(tip_mm: np.ndarray, goal_mm: np.ndarray, cfg: ScriptedConfig) -> float:
    """Tip-to-target distance: in the image plane (as the paper measures it) or in 3D."""
    d = np.asarray(tip_mm, dtype=np.float64) - goal_mm
    return float(np.linalg.norm(d[:2] if cfg.in_plane else d))


def _clip_to_range(platform: Any, t_mm: float) -> float:
    """Shorten a push/pull so the accumulated translation stays inside [-d_b, d_f]."""
    lim = platform.limits
    acc = platform.accumulated_translation_mm
    t = float(np.clip(t_mm, -lim.max_translation_mm, lim.max_translation_mm))
    return float(np.clip(acc + t, -lim.backward_range_mm, lim.forward_range_mm) - acc)
