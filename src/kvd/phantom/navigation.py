"""Where a point lies in a phantom's vessel tree: the vessel, how far along it, the ostia ahead.

Ground-truth geometry queries on a phantom's centerlines (the centerline path to a target,
which vessel the tip is in and how far along it, the ostia ahead of it), used by the
privileged controllers (:mod:`kvd.experts`), the physics reference cases and the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: A tip counts as inside a branch this many centerline samples (~4 mm) past the parent's
#: wall; a tip only brushing an ostium's fillet often slips back out by itself.
WALL_MARGIN_SAMPLES = 8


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


@dataclass(frozen=True)
class Ostium:
    """A branch's mouth on its parent.

    Attributes:
        parent: The vessel it leaves.
        s_mm: Arclength of its origin along the parent's centerline.
        branch: The branch.
        radius_mm: The branch's radius at its origin.
    """

    parent: str
    s_mm: float
    branch: str
    radius_mm: float


@dataclass(frozen=True)
class Where:
    """Where the tip is.

    Attributes:
        status: 'ok' (on the way to the target), 'wrong' (inside a branch off the path),
            'passed' (in a vessel of the path, beyond the ostium it should have taken) or
            'deep' (in the target branch, beyond the target).
        vessel: The vessel it is in.
        s_mm: Arclength along that vessel's centerline.
    """

    status: str
    vessel: str
    s_mm: float


def vessel_at(phantom: Any, point_mm: np.ndarray) -> str:
    """Name of the vessel a point lies in (smallest wall clearance; branches from ~4 mm
    past their parent's wall)."""
    return Locator(phantom, "LSA").locate(np.asarray(point_mm, dtype=np.float64))[0]


class Locator:
    """Which vessel the tip is in (smallest wall clearance), how far along, and what is ahead.

    Args:
        phantom: The phantom (its vessel tree and targets).
        target: The branch the controller drives to.
        commit_mm: A tip that far into a branch off the path, past where the branch counts,
            has entered it; less deep it is still taken for a tip in the parent (one brushing
            the ostium on its way past).
    """

    def __init__(self, phantom: Any, target: str, commit_mm: float = 0.0) -> None:
        from scipy.spatial import cKDTree

        self.vessels = phantom.vessels
        self.commit_mm = float(commit_mm)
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
        self.ostia = [
            Ostium(
                v.parent, float(self.arclength[v.parent][v.ostium_index]), n, float(v.radius_mm[0])
            )
            for n, v in self.vessels.items()
            if v.parent is not None
        ]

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

    def depth_mm(self, vessel: str, s_mm: float) -> float:
        """How far ``s_mm`` lies past where ``vessel`` starts to count (0 for the aorta)."""
        return s_mm - float(self.arclength[vessel][self.first[vessel]])

    def locate(self, tip_mm: np.ndarray, within: str | None = None) -> tuple[str, float]:
        """(vessel, arclength along it) of the vessel with the smallest wall clearance
        (among all, or ``within`` only)."""
        best, best_c, best_i = "aorta", math.inf, 0
        for n, tree in self.trees.items():
            if within is not None and n != within:
                continue
            d, i = tree.query(tip_mm)
            i = int(i) + self.first[n]
            c = d - float(self.vessels[n].radius_mm[i])
            if c < best_c:
                best, best_c, best_i = n, c, int(i)
        return best, float(self.arclength[best][best_i])

    def where(self, tip_mm: np.ndarray) -> Where:
        """The tip's :class:`Where`."""
        name, s = self.locate(tip_mm)
        while name not in self.chain and self.depth_mm(name, s) < self.commit_mm:
            # Only brushing the mouth of a branch off the path: still in the parent.
            name, s = self.locate(tip_mm, within=self.vessels[name].parent)
        if name not in self.chain:
            return Where("wrong", name, s)
        if name == self.target:
            return Where("deep" if s > self.target_s else "ok", name, s)
        s_ost, r_branch = self.ostium_s(name)
        if s > s_ost + r_branch + 3.0:
            return Where("passed", name, s)
        return Where("ok", name, s)

    def ostium_s(self, parent: str) -> tuple[float, float]:
        """(arclength of the next ostium of the path on ``parent``, radius of that branch)."""
        child = self.vessels[self.child[parent]]
        return float(self.arclength[parent][child.ostium_index]), float(child.radius_mm[0])

    def next_ostium(self, vessel: str, s_mm: float, ahead_mm: float) -> Ostium | None:
        """The nearest ostium on ``vessel`` the tip is approaching (origin at most
        ``ahead_mm`` ahead, or up to the branch's radius behind), or None."""
        best = None
        for o in self.ostia:
            gap = o.s_mm - s_mm
            if o.parent == vessel and -o.radius_mm <= gap <= ahead_mm:
                if best is None or o.s_mm < best.s_mm:
                    best = o
        return best

    def past(self, where: Where, ostium: Ostium) -> bool | None:
        """Whether the tip went the right way at ``ostium``: True once it is inside the branch
        (the path's branch) or beyond the mouth in the parent (any other branch), False when
        it went the wrong way, None while undecided."""
        if where.status in ("wrong", "passed"):
            return False
        if where.vessel == ostium.parent:
            if ostium.branch in self.chain:
                return None
            return True if where.s_mm > ostium.s_mm + ostium.radius_mm + 2.0 else None
        # Further along the path than the parent: in the branch, or past it into the next.
        further = self.chain.index(where.vessel) > self.chain.index(ostium.parent)
        if further and self.depth_mm(where.vessel, where.s_mm) >= self.commit_mm:
            return True
        return None

    def back_point(self, where: Where, extra_mm: float = 0.0) -> tuple[str, float]:
        """Where to pull the tip back to after it went wrong: before the ostium it missed."""
        if where.status == "wrong":
            v = self.vessels[where.vessel]
            while v.parent not in self.chain:
                v = self.vessels[v.parent]
            parent = v.parent
            s_ost = float(self.arclength[parent][v.ostium_index])
            return parent, s_ost - float(v.radius_mm[0]) - 5.0 - extra_mm
        s_ost, r_branch = self.ostium_s(where.vessel)
        return where.vessel, s_ost - r_branch - 5.0 - extra_mm

    def missed_branch(self, where: Where) -> str:
        """The branch a 'wrong' or 'passed' tip should have taken or kept out of."""
        if where.status == "wrong":
            v = self.vessels[where.vessel]
            while v.parent not in self.chain:
                v = self.vessels[v.parent]
            return v.name
        return self.child[where.vessel]

    # ------------------------------------------------------------------ tree distances
    def attachments(self, vessel: str, s_mm: float) -> list[tuple[str, float, float]]:
        """The point ``(vessel, s_mm)`` and where its way out meets each ancestor vessel:
        ``[(vessel, s_mm, 0), (parent, s of the ostium, s_mm), ...]``, each with the
        centreline length from the point to there (a branch's centreline starts on its
        parent's at ``ostium_index``)."""
        out = [(vessel, float(s_mm), 0.0)]
        cost, s, v = 0.0, float(s_mm), self.vessels[vessel]
        while v.parent is not None:
            cost += max(s, 0.0)
            s = float(self.arclength[v.parent][v.ostium_index])
            out.append((v.parent, s, cost))
            v = self.vessels[v.parent]
        return out

    def tree_distance_mm(self, a: tuple[str, float], b: tuple[str, float]) -> float:
        """Length of the way between two ``(vessel, arclength)`` points along the centreline
        tree: out of a side branch to its ostium, along the common vessel, and in again."""
        up_a = self.attachments(*a)
        up_b = {v: (s, cost) for v, s, cost in self.attachments(*b)}
        for v, s, cost in up_a:
            if v in up_b:
                s_b, cost_b = up_b[v]
                return cost + abs(s - s_b) + cost_b
        return math.inf  # not one tree

    def geodesic_mm(self, tip_mm: np.ndarray) -> float:
        """The tip's distance to the target along the centreline tree (mm): the way back out
        of a wrong branch counts, and so does the way back from beyond the target or past the
        path's ostium. The tip is placed by :meth:`locate` (its branch from where it counts)."""
        return self.tree_distance_mm(self.locate(tip_mm), (self.target, self.target_s))
