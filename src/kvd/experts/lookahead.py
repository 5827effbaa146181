"""A privileged lookahead planner: the next action toward a target, found by rehearsing candidates.

For the current state of a simulated bench (:class:`kvd.sim.SimPlatform`) it tries candidate
actions on the bench itself (``state`` / ``set_state``, put back afterwards), each followed by a
short rollout of a default continuation, scores where they leave the tip by its distance to
the target along the vessel tree (the way back out of a wrong branch counted) plus the steps
they took, and returns the first action of the best, in a nav env's action space: ``[-1, 1]^2``
scaled by the per-step limits S and R, inside the movement range, within the steps left. When
no candidate gets on (a tip jammed at a branch opening, or in a wrong branch), it tries longer
manoeuvres: a pull-back over several steps with a turn, then small pushes. A try that throws
the tip back out of the target branch counts as a wrong turn: a wedged tip that a long push
flips out is fed on in short pushes instead.

It reads the simulator's ground truth, so it is a teacher and a ceiling for policies, not a
policy for a bench. A decision depends on the bench and the arguments only, never on earlier
calls: it can label any state a student reaches.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kvd.experts.scripted import ScriptedConfig, TargetRegion
from kvd.phantom.navigation import Locator, Ostium, Where
from kvd.robot import ActionLimits

__all__ = [
    "REGIONS",
    "EpisodeResult",
    "LookaheadConfig",
    "LookaheadPlanner",
    "action_to_move",
    "run_episode",
]

#: What counts as arrived: the paper's target point, or the target's cross-section of the
#: lumen inside the target branch (:class:`kvd.experts.scripted.TargetRegion`).
REGIONS = ("point", "section")

Move = tuple[float, float]


@dataclass(frozen=True)
class LookaheadConfig:
    """How the planner searches (mm, deg; every move is clipped to the limits it is given).

    Attributes:
        pushes_mm: Pushes tried as the next action, each with every rotation of
            ``rotations_deg`` (inside the target branch none longer than the way left).
        rotations_deg: Rotations tried with each push; one larger than R is made over as many
            steps as R needs, each with a push (the pushes but the longest).
        pulls_mm: Pulls tried as the next action (with each rotation) when no push is good.
        rollout_moves: Moves of the default continuation after a candidate (the horizon
            beyond its first moves): pushes toward the target, or pulls out of a wrong
            branch. Without it a rotation that sets the tip for an ostium 20-40 mm ahead
            scores like no rotation.
        rollout_push_mm: Largest push of the continuation.
        lookahead_mm: An ostium this far ahead of the tip along its vessel is the gate a
            rehearsal runs to (it ends once the tip is past it, the right way or not); with
            no gate a rehearsal ends after this much progress.
        enter_mm: Depth into the path's branch from which a rehearsal counts the gate passed.
        accept_steps: A candidate whose value (steps taken + steps its end is from the target
            at S a step) is within this of the ideal (the start's steps from the target) is
            taken without trying the rest.
        accept_gate_steps: The same for a candidate that gets the right way past the gate
            (the ostium ahead): the likeliest candidates come first, the smallest turn first.
        stuck_steps: When the best candidate's value is this much worse than the ideal, or it
            went wrong or stalled, the stuck manoeuvres are tried too.
        wrong_steps: Extra cost (steps) of a rehearsal that ends in a wrong branch.
        stall_steps: Extra cost (steps) of a rehearsal whose continuation stops getting on.
        stall_mm: A continuation push that gets the tip less than this closer has stalled.
        slack_margin_mm: Inserted wire beyond the tip's distance from the sheath along the tree
            that is free; beyond it each mm costs ``slack_weight`` mm (a buckled shaft stores
            the push instead of moving the tip).
        slack_weight: See ``slack_margin_mm``.
        stuck_pulls_mm: Pull-backs of the stuck manoeuvres (over as many steps as S needs).
        stuck_rotations_deg: Turns of the stuck manoeuvres, spread over their pull steps.
        stuck_pushes_mm: Continuation pushes after a stuck manoeuvre's pull and turn.
        max_rehearsed: Moves one decision may rehearse at most (its time is about this many
            simulator moves); the best try so far is taken when they are spent.
        commit_mm: Depth past where a side branch counts from which a tip is in it
            (:class:`kvd.phantom.navigation.Locator`).
    """

    pushes_mm: tuple[float, ...] = (20.0, 10.0, 4.0)
    rotations_deg: tuple[float, ...] = (0.0, 45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0)
    pulls_mm: tuple[float, ...] = (10.0, 20.0)
    rollout_moves: int = 4
    rollout_push_mm: float = 20.0
    lookahead_mm: float = 40.0
    enter_mm: float = 8.0
    accept_steps: float = 0.5
    accept_gate_steps: float = 2.0
    stuck_steps: float = 3.0
    wrong_steps: float = 2.0
    stall_steps: float = 1.0
    stall_mm: float = 1.0
    slack_margin_mm: float = 30.0
    slack_weight: float = 0.5
    stuck_pulls_mm: tuple[float, ...] = (20.0, 40.0)
    stuck_rotations_deg: tuple[float, ...] = (90.0, -90.0, 180.0, 0.0)
    stuck_pushes_mm: tuple[float, ...] = (10.0, 4.0)
    max_rehearsed: int = 100
    commit_mm: float = 4.0

    def __post_init__(self) -> None:
        for name in ("pushes_mm", "stuck_pushes_mm"):
            _check_moves(self, name)
        for name in ("pulls_mm", "stuck_pulls_mm"):
            _check_moves(self, name, allow_empty=True)
        for name in ("rotations_deg", "stuck_rotations_deg"):
            value = getattr(self, name)
            if not value or not all(math.isfinite(a) and abs(a) <= 360 for a in value):
                raise ValueError(
                    f"LookaheadConfig.{name} must be a non-empty tuple of angles in [-360, 360], "
                    f"got {value!r}"
                )
        ints: tuple[tuple[str, int, int], ...] = (
            ("rollout_moves", 0, 50),
            ("max_rehearsed", 1, 10000),
        )
        for name, ilo, ihi in ints:
            value = getattr(self, name)
            if not (isinstance(value, int) and ilo <= value <= ihi):
                raise ValueError(
                    f"LookaheadConfig.{name} must be an int in [{ilo}, {ihi}], got {value!r}"
                )
        for name, lo, hi in (
            ("rollout_push_mm", 0.5, 100.0),
            ("lookahead_mm", 0.0, 500.0),
            ("enter_mm", 0.0, 50.0),
            ("accept_steps", 0.0, 50.0),
            ("accept_gate_steps", 0.0, 50.0),
            ("stuck_steps", 0.0, 50.0),
            ("wrong_steps", 0.0, 50.0),
            ("stall_steps", 0.0, 50.0),
            ("stall_mm", 0.0, 20.0),
            ("slack_margin_mm", 0.0, 1000.0),
            ("slack_weight", 0.0, 10.0),
            ("commit_mm", 0.0, 30.0),
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(
                    f"LookaheadConfig.{name} must be in [{lo:g}, {hi:g}], got {value!r}"
                )


def _check_moves(cfg: LookaheadConfig, name: str, allow_empty: bool = False) -> None:
    value = getattr(cfg, name)
    ok = (allow_empty or bool(value)) and all(math.isfinite(t) and 0 < t <= 100 for t in value)
    if not ok:
        raise ValueError(
            f"LookaheadConfig.{name} must be a tuple of moves in (0, 100] mm, got {value!r}"
        )


def action_to_move(action: np.ndarray, limits: ActionLimits) -> Move:
    """The move (translation mm, rotation deg) a nav env makes of an action in ``[-1, 1]^2``
    (float32, scaled by S and R, as ``GuidewireNavEnv.step`` does)."""
    a = np.asarray(action, dtype=np.float32)
    if a.shape != (2,) or not np.isfinite(a).all() or np.abs(a).max() > 1.0:
        raise ValueError(f"an action is 2 finite numbers in [-1, 1], got {action!r}")
    return float(a[0] * limits.max_translation_mm), float(a[1] * limits.max_rotation_deg)


def _bench(platform: Any) -> Any:
    p = getattr(platform, "rehearsal_platform", platform)
    for name in ("state", "set_state", "ground_truth", "move", "phantom", "calibration"):
        if not hasattr(p, name):
            raise TypeError(
                f"the lookahead planner rehearses on the simulator (kvd.sim.SimPlatform), and "
                f"{type(p).__name__} has no {name}"
            )
    return p


def _one_step(rotations: list[float], limits: ActionLimits) -> list[float]:
    """The rotations one step can make (at most R)."""
    return [r for r in rotations if abs(r) <= limits.max_rotation_deg + 1e-9]


@dataclass
class _Try:
    """A rehearsed try: its value (steps it took plus the steps its end state is from the
    target at S a step, plus penalties; lower is better), its first move, its moves and what
    ended it ('success', 'gate': the right way past the ostium ahead, 'wrong', 'deep', 'stall',
    'view': an ostium came into view, 'open': the horizon)."""

    value: float
    first: Move
    moves: int
    event: str


class _Geometry:
    """What the planner derives from a phantom, a target and a calibration once."""

    def __init__(self, sim: Any, target: str, commit_mm: float) -> None:
        self.locator = Locator(sim.phantom, target, commit_mm)
        self.region = TargetRegion(
            sim.phantom, target, sim.calibration, ScriptedConfig(commit_mm=commit_mm), self.locator
        )
        self.sheath = self.locator.locate(np.asarray(sim.rod.sheath_position_mm, dtype=np.float64))


class _Decision:
    """One decision's view: the bench, the limits, the steps left, the scores."""

    def __init__(
        self,
        sim: Any,
        cfg: LookaheadConfig,
        geo: _Geometry,
        limits: ActionLimits,
        steps_left: int,
        region: str,
    ) -> None:
        self.sim = sim
        self.cfg = cfg
        self.geo = geo
        self.limits = limits
        self.steps_left = steps_left
        self.region = region
        self.rehearsed = 0

    # ------------------------------------------------------------------ moves
    def action(self, t_mm: float, r_deg: float) -> np.ndarray:
        """The action in ``[-1, 1]^2`` for a move: within S / R, and, after the env's float32
        scaling, inside the movement range (from the bench's accumulated translation)."""
        lim = self.limits
        acc = float(self.sim.accumulated_translation_mm)
        t = float(np.clip(t_mm, -lim.max_translation_mm, lim.max_translation_mm))
        t = float(np.clip(acc + t, -lim.backward_range_mm, lim.forward_range_mm) - acc)
        r = float(np.clip(r_deg, -lim.max_rotation_deg, lim.max_rotation_deg))
        a = np.clip(
            np.array([t / lim.max_translation_mm, r / lim.max_rotation_deg], dtype=np.float32),
            -1.0,
            1.0,
        )
        # float32 rounding must not carry the move out of the range (the env would end there)
        while a[0] != 0 and not lim.in_range(acc + action_to_move(a, lim)[0]):
            a[0] = np.nextafter(a[0], np.float32(0.0))
        return a

    def quantize(self, t_mm: float, r_deg: float) -> Move:
        """The move the env makes of :meth:`action` of this one."""
        return action_to_move(self.action(t_mm, r_deg), self.limits)

    # ------------------------------------------------------------------ measures
    def tip(self) -> tuple[np.ndarray, np.ndarray]:
        rod = self.sim.rod
        return np.asarray(rod.tip_mm, dtype=np.float64), np.asarray(rod.nodes_mm, dtype=np.float64)

    def success(self, tip_mm: np.ndarray, where: Where) -> bool:
        return self.geo.region.arrived(tip_mm, self.region, where)

    def geodesic(self, tip_mm: np.ndarray) -> tuple[tuple[str, float], float]:
        loc = self.geo.locator
        here = loc.locate(tip_mm)
        return here, loc.tree_distance_mm(here, (loc.target, loc.target_s))

    def score(self, tip_mm: np.ndarray, wire_mm: np.ndarray) -> float:
        """Distance to the target along the tree plus the slack's cost (mm)."""
        loc = self.geo.locator
        here, g = self.geodesic(tip_mm)
        inserted = float(np.linalg.norm(np.diff(wire_mm, axis=0), axis=1).sum())
        slack = inserted - loc.tree_distance_mm(self.geo.sheath, here)
        return g + self.cfg.slack_weight * max(0.0, slack - self.cfg.slack_margin_mm)

    def default_move(self, tip_mm: np.ndarray, where: Where) -> Move:
        """The continuation: out of a wrong branch, back from beyond the target, or on toward
        it (no longer than the way left inside the target branch)."""
        loc = self.geo.locator
        s_max = self.cfg.rollout_push_mm
        if where.status in ("wrong", "passed"):
            vessel, s = loc.back_point(where)
            back = loc.tree_distance_mm((where.vessel, where.s_mm), (vessel, s))
            return -min(s_max, max(2.0, back)), 0.0
        if where.status == "deep":
            return -min(s_max, max(1.0, where.s_mm - loc.target_s)), 0.0
        _, g = self.geodesic(tip_mm)
        return min(s_max, max(1.0, g)), 0.0


class LookaheadPlanner:
    """The privileged planner: :meth:`act` gives the action for the bench's current state.

    The decision depends on the bench's state and the arguments only (never on earlier calls),
    and the bench is put back exactly as it was, so the planner can label any state a policy
    reaches (DAgger) and ``act`` may be called any number of times between moves.

    Args:
        config: Search settings; None is ``LookaheadConfig()``.
    """

    def __init__(self, config: LookaheadConfig | None = None) -> None:
        self.config = config or LookaheadConfig()
        self._geometry: dict[tuple[int, str, tuple[float, ...]], _Geometry] = {}
        #: Moves rehearsed by the last :meth:`act`, and by all.
        self.last_rehearsed = 0
        self.rehearsed = 0
        #: The tries of the last :meth:`act` (for inspection).
        self.last_tries: list[_Try] = []

    def _geo(self, sim: Any, target: str) -> _Geometry:
        cal = sim.calibration
        key = (id(sim.phantom), target, (float(cal.mm_per_px), float(cal.width_px)))
        geo = self._geometry.get(key)
        if geo is None:
            if len(self._geometry) > 16:
                self._geometry.clear()
            geo = self._geometry[key] = _Geometry(sim, target, self.config.commit_mm)
        return geo

    def act(
        self,
        platform: Any,
        target: str,
        *,
        limits: ActionLimits,
        steps_left: int,
        region: str = "section",
    ) -> np.ndarray:
        """The action for the bench's current state.

        Args:
            platform: The :class:`kvd.sim.SimPlatform` (or a wrapper with a
                ``rehearsal_platform``); its state is left exactly as it was.
            target: The target branch ('LSA', 'LCA', 'BCA').
            limits: S, R and the movement range of the env (the action's scaling).
            steps_left: Moves the episode has left (>= 1): no rehearsal runs longer.
            region: What counts as arrived: 'section' or 'point' (:data:`REGIONS`).

        Returns:
            float32 (2,) in [-1, 1]^2: translation / S and rotation / R.
        """
        if region not in REGIONS:
            raise ValueError(f"region must be one of {REGIONS}, got {region!r}")
        if not (isinstance(steps_left, int | np.integer) and steps_left >= 1):
            raise ValueError(f"steps_left must be an int >= 1, got {steps_left!r}")
        if not isinstance(limits, ActionLimits):
            raise TypeError(f"limits must be a kvd.robot.ActionLimits, got {type(limits).__name__}")
        sim = _bench(platform)
        plat_lim = sim.limits
        if (
            limits.max_translation_mm > plat_lim.max_translation_mm + 1e-9
            or limits.max_rotation_deg > plat_lim.max_rotation_deg + 1e-9
        ):
            raise ValueError(f"limits {limits} exceed the platform's per-step limits {plat_lim}")
        if target not in sim.phantom.targets_mm:
            raise ValueError(
                f"unknown target {target!r}; the phantom has {sorted(sim.phantom.targets_mm)}"
            )
        dec = _Decision(sim, self.config, self._geo(sim, target), limits, int(steps_left), region)
        saved = sim.state()
        self.last_tries = []
        try:
            move = self._decide(dec, saved)
        finally:
            sim.set_state(saved)
        self.last_rehearsed = dec.rehearsed
        self.rehearsed += dec.rehearsed
        return dec.action(*move)

    # ------------------------------------------------------------------ search
    def _candidates(
        self, dec: _Decision, tip: np.ndarray, where: Where
    ) -> list[tuple[list[Move], float]]:
        """``(first moves, push of the continuation)`` to try, the likeliest first."""
        cfg = self.config
        loc = dec.geo.locator
        rotations = sorted(cfg.rotations_deg, key=lambda a: (abs(a), -a))
        out: list[tuple[list[Move], float]] = []
        if where.status in ("wrong", "passed", "deep"):
            back = -dec.default_move(tip, where)[0]
            for p in sorted({round(back, 3), *cfg.pulls_mm}):
                for r in _one_step(rotations, dec.limits):
                    out.append(([(-p, r)], cfg.rollout_push_mm / 2))
            return out
        pushes = sorted(set(cfg.pushes_mm), reverse=True)
        if where.vessel == loc.target:
            _, g = dec.geodesic(tip)
            pushes = sorted({min(p, max(1.0, g)) for p in pushes}, reverse=True)
        r_max = dec.limits.max_rotation_deg
        for r in rotations:
            n = max(1, math.ceil(abs(r) / r_max - 1e-9))
            # a turn larger than R is made over n steps, feeding a little each (the tip turns
            # with the base only while the wire moves)
            for p in pushes if n == 1 else pushes[1:] or pushes:
                out.append(([(p, r / n)] * n, min(p * 2, cfg.rollout_push_mm)))
        return out

    def _stuck(self, dec: _Decision) -> list[tuple[list[Move], float]]:
        """Pull-backs over several steps with a turn, then small pushes, and short pulls with
        each rotation: the shortest pull-backs and the longer pushes after them first."""
        cfg = self.config
        s_max = dec.limits.max_translation_mm
        r_max = dec.limits.max_rotation_deg
        rotations = _one_step(sorted(cfg.rotations_deg, key=lambda a: (abs(a), -a)), dec.limits)
        tries: list[tuple[tuple[float, int], list[Move], float]] = []
        for i, push in enumerate(sorted(cfg.stuck_pushes_mm, reverse=True)):
            for pull in cfg.stuck_pulls_mm:
                for rot in cfg.stuck_rotations_deg:
                    n = max(math.ceil(pull / s_max - 1e-9), math.ceil(abs(rot) / r_max - 1e-9), 1)
                    tries.append(((pull, i), [(-pull / n, rot / n)] * n, push))
        for pull in cfg.pulls_mm:
            for rot in rotations:
                tries.append(((pull, 0), [(-pull, rot)], cfg.rollout_push_mm / 2))
        # stable: within one (pull, push) the listed order stays
        tries.sort(key=lambda t: t[0])
        return [(first, push) for _, first, push in tries]

    def _decide(self, dec: _Decision, saved: Any) -> Move:
        cfg = self.config
        tip, _ = dec.tip()
        where = dec.geo.locator.where(tip)
        _, g0 = dec.geodesic(tip)
        ideal = g0 / dec.limits.max_translation_mm
        best: _Try | None = None
        for first, push in self._candidates(dec, tip, where):
            if dec.rehearsed >= cfg.max_rehearsed:
                break
            out = self._rehearse(dec, saved, first, push)
            if out is None:
                continue
            if best is None or out.value < best.value:
                best = out
            if out.event == "success" or out.value <= ideal + cfg.accept_steps:
                return out.first
            if out.event == "gate" and out.value <= ideal + cfg.accept_gate_steps:
                return out.first
        if best is None or best.event in ("wrong", "stall") or best.value > ideal + cfg.stuck_steps:
            for first, push in self._stuck(dec):
                if dec.rehearsed >= cfg.max_rehearsed:
                    break
                out = self._rehearse(dec, saved, first, push)
                if out is not None and (best is None or out.value < best.value):
                    best = out
        return (0.0, 0.0) if best is None else best.first

    def _rehearse(
        self, dec: _Decision, saved: Any, first: list[Move], push_mm: float
    ) -> _Try | None:
        """Make ``first`` and the continuation after it on the bench (then put it back), until
        an event decides the try; None when its first move is no move at all."""
        cfg = self.config
        sim = dec.sim
        loc = dec.geo.locator
        sim.set_state(saved)
        move0 = dec.quantize(*first[0])
        if abs(move0[0]) < 1e-6 and abs(move0[1]) < 1e-6:
            return None
        tip, wire = dec.tip()
        where = loc.where(tip)
        _, g = dec.geodesic(tip)
        g_start = g
        was_wrong = where.status in ("wrong", "passed")
        in_target = started_in_target = where.vessel == loc.target
        gate = self._gate(loc, where)
        event = "open"
        n_max = min(dec.steps_left, len(first) + cfg.rollout_moves)
        steps = 0
        for k in range(n_max):
            if k == 0:
                t, r = move0
            elif k < len(first):
                t, r = dec.quantize(*first[k])
            else:
                if where.status in ("wrong", "passed", "deep"):
                    t, r = dec.quantize(*dec.default_move(tip, where))
                else:
                    push = push_mm if where.vessel != loc.target else min(push_mm, max(1.0, g))
                    t, r = dec.quantize(push, 0.0)
                if abs(t) < 1e-6 and abs(r) < 1e-6:
                    break
            sim.move(t, r)
            dec.rehearsed += 1
            steps = k + 1
            tip, wire = dec.tip()
            where = loc.where(tip)
            if dec.success(tip, where):
                out = _Try(float(steps), move0, steps, "success")
                self.last_tries.append(out)
                return out
            g_prev = g
            _, g = dec.geodesic(tip)
            wrong = where.status in ("wrong", "passed")
            # A push that throws the tip back out of the target branch (the shaft buckles and
            # the tip flips out) is a wrong turn too: scored at the parent vessel it would
            # look closer than the wedge it left.
            popped = in_target and t > 0 and where.vessel != loc.target
            if (wrong and not was_wrong) or popped:
                event = "wrong"
                break
            in_target = where.vessel == loc.target
            if not wrong and was_wrong:
                was_wrong = False
                gate = self._gate(loc, where)
            if k >= len(first) - 1:
                if where.status == "deep":
                    event = "deep"
                    break
                if gate is not None and self._past(loc, where, gate):
                    event = "gate"
                    break
                if gate is None and g_start - g >= cfg.lookahead_mm:
                    break
                if gate is None and self._gate(loc, where) is not None:
                    # An ostium has come into view: how to pass it is the next decision's
                    # (a blind push at it says nothing of this move).
                    event = "view"
                    break
            if k >= len(first) and t > 0 and g > g_prev - cfg.stall_mm:
                event = "stall"
                break
        value = steps + dec.score(tip, wire) / dec.limits.max_translation_mm
        value += {"wrong": cfg.wrong_steps, "stall": cfg.stall_steps}.get(event, 0.0)
        if started_in_target and where.vessel != loc.target and event != "wrong":
            # Out of the target branch again: its way back in is not free (the wedge that made
            # it leave may be where the tip ends up again), so it is not valued as open road.
            value += cfg.wrong_steps
        out = _Try(value, move0, steps, event)
        self.last_tries.append(out)
        return out

    def _gate(self, loc: Locator, where: Where) -> Ostium | None:
        """The ostium ahead on the tip's vessel: at most ``lookahead_mm`` ahead, or behind the
        tip but not yet past (:meth:`Locator.past`; the path's branch until the tip is in it,
        before ``Locator.where`` calls the tip 'passed')."""
        if where.status != "ok" or where.vessel == loc.target:
            return None
        ahead = [
            o
            for o in loc.ostia
            if o.parent == where.vessel
            and -o.radius_mm - 3.0 <= o.s_mm - where.s_mm <= self.config.lookahead_mm
            and not loc.past(where, o)
        ]
        return min(ahead, key=lambda o: o.s_mm, default=None)

    def _past(self, loc: Locator, where: Where, gate: Ostium) -> bool:
        past = loc.past(where, gate)
        if past and where.vessel == gate.branch:
            return loc.depth_mm(where.vessel, where.s_mm) >= self.config.enter_mm
        return bool(past)


# ---------------------------------------------------------------------------- episodes


@dataclass
class EpisodeResult:
    """One planner episode on a bench.

    Attributes:
        target: The target branch.
        steps_section: Moves until the tip first reached the target's cross-section (None:
            never within the budget).
        steps_point: The same for the paper's target point.
        translations_mm: The executed translation of each move (pulls negative).
        rotations_deg: The executed rotation of each move.
        tip_mm: (T+1, 3) tip positions, start included.
        tip_px: (T+1, 2) the same in image px.
        closest_section_mm: Nearest approach to the cross-section (0 once reached; inf
            while the tip never was in the target branch).
        closest_point_mm: Nearest in-plane approach to the target point.
        closest_step: The move after which the tip was nearest the point.
        path_mm: The tip's start distance to the target along the centreline tree.
        tolerance_mm: delta in mm.
        decision_s: Wall time of each decision.
        decision_cpu_s: CPU time of this process in each decision (one core).
        aims: The region each decision aimed at.
        rehearsed: Moves rehearsed by each decision.
        out_of_range: The episode ended on a move out of the movement range.
        wire_closest_mm: The wire's nodes at the closest approach.
    """

    target: str
    steps_section: int | None
    steps_point: int | None
    translations_mm: list[float] = field(default_factory=list)
    rotations_deg: list[float] = field(default_factory=list)
    tip_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tip_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    closest_section_mm: float = math.inf
    closest_point_mm: float = math.inf
    closest_step: int = 0
    path_mm: float = math.nan
    tolerance_mm: float = math.nan
    decision_s: list[float] = field(default_factory=list)
    decision_cpu_s: list[float] = field(default_factory=list)
    aims: list[str] = field(default_factory=list)
    rehearsed: list[int] = field(default_factory=list)
    out_of_range: bool = False
    wire_closest_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def moved_mm(self) -> float:
        """Wire moved at the robot, pushes and pulls (mm)."""
        return float(np.abs(self.translations_mm).sum())

    @property
    def retraction_mm(self) -> float:
        """Wire pulled back (mm)."""
        return float(-np.minimum(self.translations_mm, 0.0).sum())


def run_episode(
    platform: Any,
    target: str,
    planner: LookaheadPlanner,
    *,
    limits: ActionLimits,
    max_steps: int,
    regions: tuple[str, ...] = ("section", "point"),
) -> EpisodeResult:
    """Drive the bench from its current state with the planner, as a nav env would step it.

    The planner aims at ``regions[0]`` until the tip has reached it, then at the next (the
    section first: it lies on the way to the point); the episode ends when the tip has
    reached all of them, after ``max_steps`` moves, or on a move out of the movement range
    (not made, as the env ends there). Steps to each region are counted separately.

    Args:
        platform: A reset :class:`kvd.sim.SimPlatform`.
        target: The target branch.
        planner: The planner.
        limits: The env's S, R and movement range.
        max_steps: The episode's step budget.
        regions: What to reach, in order (some of :data:`REGIONS`).
    """
    if not regions or any(r not in REGIONS for r in regions):
        raise ValueError(f"regions must be some of {REGIONS}, got {regions!r}")
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    geo = planner._geo(_bench(platform), target)
    region = geo.region
    loc = geo.locator
    gt = platform.ground_truth()
    tips, tips_px = [gt.tip_mm], [gt.tip_px]
    reached: dict[str, int | None] = {r: None for r in REGIONS}
    res = EpisodeResult(target, None, None, tolerance_mm=region.tol)
    res.path_mm = float(loc.geodesic_mm(gt.tip_mm))

    def measure(step: int, tip: np.ndarray, wire: np.ndarray) -> None:
        where = loc.where(tip)
        for r in REGIONS:
            if reached[r] is None and region.arrived(tip, r, where):
                reached[r] = step
        d_point = region.distance(tip)
        if d_point < res.closest_point_mm:
            res.closest_point_mm, res.closest_step = d_point, step
            res.wire_closest_mm = np.asarray(wire, dtype=np.float64).copy()
        if where.vessel == loc.target:
            d_sec = 0.0 if reached["section"] is not None else region.section_distance(tip)
            res.closest_section_mm = min(res.closest_section_mm, d_sec)

    measure(0, gt.tip_mm, gt.wire_mm)
    for step in range(1, max_steps + 1):
        aim = next((r for r in regions if reached[r] is None), None)
        if aim is None:
            break
        t0, c0 = time.perf_counter(), time.process_time()
        a = planner.act(
            platform, target, limits=limits, steps_left=max_steps - step + 1, region=aim
        )
        res.decision_cpu_s.append(time.process_time() - c0)
        res.decision_s.append(time.perf_counter() - t0)
        res.aims.append(aim)
        res.rehearsed.append(planner.last_rehearsed)
        t_mm, r_deg = action_to_move(a, limits)
        if not limits.in_range(platform.accumulated_translation_mm + t_mm):
            res.out_of_range = True
            break
        report = platform.move(t_mm, r_deg)
        if report.refused:
            res.out_of_range = True
            break
        res.translations_mm.append(float(report.translation_mm))
        res.rotations_deg.append(float(report.rotation_deg))
        gt = platform.ground_truth()
        tips.append(gt.tip_mm)
        tips_px.append(gt.tip_px)
        measure(step, gt.tip_mm, gt.wire_mm)
    res.steps_section = reached["section"]
    res.steps_point = reached["point"]
    res.tip_mm = np.asarray(tips)
    res.tip_px = np.asarray(tips_px)
    return res


def replace(config: LookaheadConfig, **changes: Any) -> LookaheadConfig:
    """``dataclasses.replace`` for a config (validated again)."""
    return dataclasses.replace(config, **changes)
