"""The Phantom: a named aortic-arch vessel tree with its lumen SDF, targets and start pose."""

from __future__ import annotations

import copy
import json
import math
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from kvd.atomic import atomic_write
from kvd.phantom.geometry import (
    ARCH_TYPE_BCA_HEIGHT,
    ARCH_TYPES,
    BOVINE_FORK_MAX_MM,
    BRANCHES,
    GAP_BCA_LCA_BOVINE_RANGE_MM,
    GAP_BCA_LCA_RANGE_MM,
    GAP_LCA_LSA_RANGE_MM,
    NAMED_PARAMS,
    TARGETS,
    ArchParams,
    Vessel,
    build_vessels,
    measure,
    random_params,
)
from kvd.phantom.lumen import build_lumen_sdf, vessel_bounds
from kvd.phantom.sdf import SDFGrid

_FORMAT_VERSION = 1
#: Version of the phantom generator (tree geometry, validation, random draws, lumen SDF). Bump
#: it with any change to what ``Phantom.random(seed)`` builds: a phantom pool
#: (:mod:`kvd.phantom.pool`) records it, with a fingerprint of the generator's code, and
#: rebuilds what another version built. 2: the bovine LCA shares the BCA's ostium (it was a
#: branch ~15 mm up the BCA).
GENERATOR_VERSION = 2
_MAX_RANDOM_TRIES = 50
# Named phantoms are rebuilt often (every test, every env); keep a few built ones and hand
# out deep copies so a caller's edits never leak into another's phantom.
_NAMED_CACHE: OrderedDict[str, Phantom] = OrderedDict()
_NAMED_CACHE_SIZE = 3


class Phantom:
    """An aortic-arch phantom in mm (x image right, y cranial, z toward the camera).

    Attributes:
        name: 'arch-I', 'arch-II', 'arch-III', 'bovine', or 'random-<type>-<seed>'.
        vessels: 'aorta', 'BCA', 'LCA', 'LSA' (see :class:`Vessel`).
        targets_mm: (3,) point per branch on its centerline, ``target_depth_mm`` past the ostium.
        start_position_mm: (3,) sheath tip in the descending aorta.
        start_direction: (3,) unit insertion direction (cranial, along the centerline).
        sdf: Lumen SDF, negative inside.
        params: JSON-able dict of the generating :class:`ArchParams`.
        anatomy: Measurements of the built tree (BCA height, ostium gaps, ...).
    """

    def __init__(
        self,
        name: str,
        vessels: dict[str, Vessel],
        sdf: SDFGrid,
        targets_mm: dict[str, np.ndarray],
        start_position_mm: np.ndarray,
        start_direction: np.ndarray,
        params: dict,
        anatomy: dict[str, float] | None = None,
    ) -> None:
        missing = {"aorta", *BRANCHES} - set(vessels)
        if missing:
            raise ValueError(f"Phantom.vessels is missing {sorted(missing)}")
        self.name = name
        self.vessels = vessels
        self.sdf = sdf
        self.targets_mm = {
            k: np.asarray(v, dtype=np.float64).reshape(3) for k, v in targets_mm.items()
        }
        self.start_position_mm = np.asarray(start_position_mm, dtype=np.float64).reshape(3)
        d = np.asarray(start_direction, dtype=np.float64).reshape(3)
        self.start_direction = d / np.linalg.norm(d)
        self.params = params
        self.anatomy = dict(anatomy or {})

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_params(cls, params: ArchParams, name: str | None = None) -> Phantom:
        """Build the tree, targets, start pose and SDF from parameters (no validation)."""
        vessels, anatomy = build_vessels(params)
        sdf = build_lumen_sdf(
            vessels, params.spacing_mm, params.margin_mm, params.band_mm, params.smooth_k_mm
        )
        targets = {t: _depth_point(vessels[t], params.target_depth_mm) for t in TARGETS}
        aorta = vessels["aorta"]
        start = aorta.point_at(params.start_depth_mm)
        ahead = aorta.point_at(params.start_depth_mm + 1.0)
        return cls(
            name or params.name,
            vessels,
            sdf,
            targets,
            start,
            ahead - start,
            params.to_dict(),
            anatomy,
        )

    @classmethod
    def named(cls, name: str, target_depth_mm: float | None = None) -> Phantom:
        """One of the fixed phantoms: 'arch-I' (the default), 'arch-II', 'arch-III', 'bovine'.

        Args:
            name: Phantom name.
            target_depth_mm: Depth of the targets past each ostium (default 30 mm).
        """
        if name not in NAMED_PARAMS:
            raise ValueError(f"unknown phantom {name!r}; choose one of {sorted(NAMED_PARAMS)}")
        params = NAMED_PARAMS[name]
        if target_depth_mm is not None:
            params = replace(params, target_depth_mm=float(target_depth_mm))
        key = json.dumps(params.to_dict(), sort_keys=True)
        if key not in _NAMED_CACHE:
            _NAMED_CACHE[key] = cls.from_params(params)
            while len(_NAMED_CACHE) > _NAMED_CACHE_SIZE:
                _NAMED_CACHE.popitem(last=False)
        _NAMED_CACHE.move_to_end(key)
        return copy.deepcopy(_NAMED_CACHE[key])

    @classmethod
    def default(cls, target_depth_mm: float | None = None) -> Phantom:
        """The fixed type-I arch 'arch-I'."""
        return cls.named("arch-I", target_depth_mm)

    @classmethod
    def random(
        cls, seed: int, arch_type: str | None = None, target_depth_mm: float | None = None
    ) -> Phantom:
        """A reproducible random, validated phantom.

        Args:
            seed: Seed of the draw; the same seed always gives the same phantom.
            arch_type: One of :data:`ARCH_TYPES` ('I', 'II', 'III', 'bovine') or None to draw.
            target_depth_mm: Depth of the targets past each ostium (default 30 mm).

        Raises:
            RuntimeError: if no valid tree was drawn in 50 tries (not seen in practice).
        """
        return cls.from_params(draw_params(seed, arch_type, target_depth_mm))

    # ----------------------------------------------------------------- queries
    @property
    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower (3,), upper (3,)) corners of the box holding all vessel tubes."""
        return vessel_bounds(self.vessels)

    @property
    def arch_type(self) -> str:
        """'I', 'II' or 'III' from the measured BCA height; 'bovine' for a common-origin arch
        (the LCA sharing the BCA's ostium; phantoms saved before the generator's version 2
        modelled it as a branch of the BCA)."""
        if self.params.get("bovine") or self.vessels["LCA"].parent == "BCA":
            return "bovine"
        return classify_arch(self.anatomy["bca_height_lca_diameters"])

    def centerline_path(self, target: str, step_mm: float = 1.0) -> np.ndarray:
        """Centerline route from the start position to a target, resampled every ``step_mm``.

        Runs up the aorta to the branch's ostium (through its parent when the branch leaves
        another branch) and along the branch to the target. Each turn from parent into branch is rounded by a
        quadratic Bezier inside the parent lumen (half the parent radius on each side).

        Returns:
            (M, 3) points; the first is the start position, the last the target.
        """
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        chain = [target]
        while self.vessels[chain[-1]].parent is not None:
            chain.append(self.vessels[chain[-1]].parent)  # type: ignore[arg-type]
        chain.reverse()  # aorta, ..., target
        s_begin = float(self.params.get("start_depth_mm", 0.0))
        pieces: list[np.ndarray] = []
        corners: list[float] = []
        for depth, name in enumerate(chain):
            v = self.vessels[name]
            s = v.arclength_mm
            if depth + 1 < len(chain):
                s_end = float(s[self.vessels[chain[depth + 1]].ostium_index or 0])
            else:
                s_end = float(s[v.wall_index or 0]) + float(self.params["target_depth_mm"])
            if depth > 0:
                parent = self.vessels[v.parent]  # type: ignore[index]
                corners.append(0.5 * float(parent.radius_mm[v.ostium_index]))
            pieces.append(_slice(v, s_begin, s_end))
            s_begin = 0.0
        path = pieces[0]
        for piece, cut in zip(pieces[1:], corners, strict=True):
            path = _join_rounded(path, piece, cut)
        path[-1] = self.targets_mm[target]
        return _resample_path(path, step_mm)

    def lumen_distance(self, points_mm: np.ndarray) -> np.ndarray:
        """Signed distance (N,) of points to the lumen wall (SDF lookup, negative inside)."""
        return self.sdf.query(points_mm)[0]

    # ----------------------------------------------------------------- persistence
    def save(self, path: str | Path, *, extra_meta: dict | None = None) -> Path:
        """Write one compressed .npz (arrays plus JSON metadata); returns the path written.

        Args:
            path: Output file (``.npz`` is appended when missing).
            extra_meta: JSON-able facts stored beside the phantom (e.g. the generator that
                built it); read back by :func:`read_meta`, ignored by :meth:`load`.
        """
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(".npz")
        meta = {
            "format_version": _FORMAT_VERSION,
            "name": self.name,
            "params": self.params,
            "anatomy": self.anatomy,
            "vessels": {
                k: {"parent": v.parent, "ostium_index": v.ostium_index, "wall_index": v.wall_index}
                for k, v in self.vessels.items()
            },
            "targets_mm": {k: v.tolist() for k, v in self.targets_mm.items()},
            "start_position_mm": self.start_position_mm.tolist(),
            "start_direction": self.start_direction.tolist(),
            "sdf_spacing_mm": self.sdf.spacing_mm,
            "extra": dict(extra_meta or {}),
        }
        arrays: dict[str, np.ndarray] = {
            "sdf_values": self.sdf.values,
            "sdf_origin_mm": self.sdf.origin_mm,
        }
        for k, v in self.vessels.items():
            arrays[f"{k}_centerline_mm"] = v.centerline_mm
            arrays[f"{k}_radius_mm"] = v.radius_mm
        arrays["meta"] = np.array(json.dumps(meta))
        with atomic_write(path) as handle:  # temp name + rename: never a truncated .npz
            _savez_fast(handle, arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Phantom:
        """Read a phantom written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format_version") != _FORMAT_VERSION:
                raise ValueError(f"{path}: unsupported phantom format {meta.get('format_version')}")
            vessels = {
                k: Vessel(
                    k,
                    data[f"{k}_centerline_mm"],
                    data[f"{k}_radius_mm"],
                    info["parent"],
                    info["ostium_index"],
                    info["wall_index"],
                )
                for k, info in meta["vessels"].items()
            }
            sdf = SDFGrid(data["sdf_values"], data["sdf_origin_mm"], float(meta["sdf_spacing_mm"]))
        return cls(
            meta["name"],
            vessels,
            sdf,
            {k: np.array(v) for k, v in meta["targets_mm"].items()},
            np.array(meta["start_position_mm"]),
            np.array(meta["start_direction"]),
            meta["params"],
            meta["anatomy"],
        )

    def equals(self, other: Phantom) -> bool:
        """Exact equality of everything a phantom holds."""
        return (
            self.name == other.name
            and self.params == other.params
            and self.vessels.keys() == other.vessels.keys()
            and all(self.vessels[k].equals(other.vessels[k]) for k in self.vessels)
            and self.targets_mm.keys() == other.targets_mm.keys()
            and all(
                np.array_equal(self.targets_mm[k], other.targets_mm[k]) for k in self.targets_mm
            )
            and np.array_equal(self.start_position_mm, other.start_position_mm)
            and np.array_equal(self.start_direction, other.start_direction)
            and np.array_equal(self.sdf.values, other.sdf.values)
            and np.array_equal(self.sdf.origin_mm, other.sdf.origin_mm)
            and self.sdf.spacing_mm == other.sdf.spacing_mm
        )

    def __repr__(self) -> str:
        shape = "x".join(str(n) for n in self.sdf.values.shape)
        return (
            f"Phantom({self.name!r}, type {self.arch_type}, sdf {shape} @ {self.sdf.spacing_mm} mm)"
        )


def _savez_fast(file: Any, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` at deflate level 1 instead of NumPy's 6: ~40% less time to
    write a phantom (most of a pool build), files ~3% larger, read the same by ``np.load``.
    ``file`` is a path or an open binary file."""
    import zipfile

    with zipfile.ZipFile(file, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def read_meta(path: str | Path) -> dict:
    """The JSON metadata of a phantom file written by :meth:`Phantom.save`, without reading its
    arrays (name, params, anatomy, and ``extra``)."""
    with np.load(Path(path), allow_pickle=False) as data:
        return json.loads(str(data["meta"]))


def draw_params(
    seed: int, arch_type: str | None = None, target_depth_mm: float | None = None
) -> ArchParams:
    """Validated random parameters for :meth:`Phantom.random` (the tree is built and checked).

    Draws are repeated from the same generator until :func:`validate_tree` passes, so a seed
    always maps to the same parameters.

    Raises:
        RuntimeError: if no valid tree was drawn in 50 tries (not seen in practice).
    """
    if arch_type is not None and arch_type not in ARCH_TYPES:
        raise ValueError(f"arch_type must be one of {ARCH_TYPES} or None, got {arch_type!r}")
    rng = np.random.default_rng(seed)
    overrides: dict = {"seed": int(seed)}
    if target_depth_mm is not None:
        overrides["target_depth_mm"] = float(target_depth_mm)
    problems: list[str] = []
    for _ in range(_MAX_RANDOM_TRIES):
        params = random_params(rng, arch_type, **overrides)
        params = replace(params, name=f"{params.name}-{seed}")
        try:
            vessels, anatomy = build_vessels(params)
        except ValueError as exc:
            problems = [str(exc)]
            continue
        problems = validate_tree(vessels, params, anatomy)
        if not problems:
            return params
    raise RuntimeError(f"no valid phantom for seed {seed} in {_MAX_RANDOM_TRIES} tries: {problems}")


def classify_arch(bca_height_lca_diameters: float) -> str:
    """Arch type from the BCA origin height below the apex, in LCA diameters."""
    for name, (lo, hi) in ARCH_TYPE_BCA_HEIGHT.items():
        if lo <= bca_height_lca_diameters < hi:
            return name
    return "I"  # a BCA above the apex (negative height) is the flattest arch


def validate_tree(
    vessels: dict[str, Vessel], p: ArchParams, anatomy: dict | None = None
) -> list[str]:
    """Anatomical and geometric checks of a built tree; returns the problems (empty if valid).

    Checks: arch type matches the BCA height, ostium gaps in the adult ranges, branches do
    not intersect each other or re-enter the aorta, no vessel bends tighter than its radius
    allows (inner wall folding), targets fit inside their branches.
    """
    info = anatomy if anatomy is not None else measure(vessels, p)
    problems = []
    if classify_arch(info["bca_height_lca_diameters"]) != p.arch_type:
        problems.append(
            f"BCA height {info['bca_height_lca_diameters']:.2f} LCA diameters is not type {p.arch_type}"
        )
    checks = [
        ("gap_bca_lca_mm", GAP_BCA_LCA_BOVINE_RANGE_MM if p.bovine else GAP_BCA_LCA_RANGE_MM),
        ("gap_lca_lsa_mm", GAP_LCA_LSA_RANGE_MM),
    ]
    if p.bovine:
        checks.append(("bovine_fork_mm", (0.0, BOVINE_FORK_MAX_MM)))
    for key, (lo, hi) in checks:
        if not lo <= info[key] <= hi:
            problems.append(f"{key} {info[key]:.1f} outside [{lo}, {hi}]")
    # Branch clearance: distal parts of different branches keep >= 1 mm of wall between them.
    distal = {}
    for name in BRANCHES:
        v = vessels[name]
        start = (v.wall_index or 0) + int(15.0 / 0.5)
        distal[name] = (v.centerline_mm[start:], v.radius_mm[start:])
    trees = {k: cKDTree(v.centerline_mm) for k, v in vessels.items()}
    for i, a in enumerate(BRANCHES):
        for b in BRANCHES[i + 1 :]:
            if vessels[a].parent == b or vessels[b].parent == a:
                continue
            pa, ra = distal[a]
            dist, idx = trees[b].query(pa)
            clearance = dist - ra - vessels[b].radius_mm[idx]
            if len(clearance) and clearance.min() < 1.0:
                problems.append(f"{a} and {b} come within {clearance.min():.1f} mm")
    for name in BRANCHES:
        pts, rad = distal[name]
        for other in dict.fromkeys(("aorta", vessels[name].parent or "aorta")):
            dist, idx = trees[other].query(pts)
            clearance = dist - rad - vessels[other].radius_mm[idx]
            if len(clearance) and clearance.min() < 0.5:
                problems.append(f"{name} runs back into {other} ({clearance.min():.1f} mm)")
    for name, v in vessels.items():
        s = v.arclength_mm
        t = np.gradient(v.centerline_mm, s, axis=0)
        kappa = np.linalg.norm(np.gradient(t, s, axis=0), axis=1)
        worst = float(np.max(kappa * v.radius_mm))
        if worst > 1.0 / 1.2:
            problems.append(f"{name} bends to {1 / max(worst, 1e-9):.2f} radii (fold risk)")
    for name in BRANCHES:
        v = vessels[name]
        left = v.arclength_mm[-1] - v.arclength_mm[v.wall_index or 0]
        if left < p.target_depth_mm + 3.0:
            problems.append(f"{name} too short ({left:.1f} mm) for its target")
    if not math.isfinite(info["bca_height_mm"]):
        problems.append("BCA height not finite")
    return problems


def _depth_point(v: Vessel, depth_mm: float) -> np.ndarray:
    s = v.arclength_mm
    return v.point_at(float(s[v.wall_index or 0]) + depth_mm)


def _slice(v: Vessel, s0: float, s1: float) -> np.ndarray:
    s = v.arclength_mm
    inner = (s > s0) & (s < s1)
    return np.concatenate([v.point_at(s0)[None], v.centerline_mm[inner], v.point_at(s1)[None]])


def _arclength(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _join_rounded(first: np.ndarray, second: np.ndarray, cut_mm: float) -> np.ndarray:
    """Join two polylines meeting at a corner; replace +-cut_mm around it by a Bezier arc."""
    s1 = _arclength(first)
    s2 = _arclength(second)
    cut = min(cut_mm, 0.45 * s1[-1], 0.45 * s2[-1])
    a = np.array([np.interp(s1[-1] - cut, s1, first[:, d]) for d in range(3)])
    b = np.array([np.interp(cut, s2, second[:, d]) for d in range(3)])
    corner = second[0]
    t = np.linspace(0.0, 1.0, max(3, int(math.ceil(2 * cut / 0.25))))[:, None]
    arc = (1 - t) ** 2 * a + 2 * (1 - t) * t * corner + t**2 * b
    return np.concatenate([first[s1 < s1[-1] - cut], arc, second[s2 > cut]])


def _resample_path(points: np.ndarray, step_mm: float) -> np.ndarray:
    s = _arclength(points)
    n = max(2, int(math.ceil(s[-1] / step_mm)) + 1)
    s_new = np.minimum(np.arange(n) * step_mm, s[-1])
    s_new[-1] = s[-1]
    return np.stack([np.interp(s_new, s, points[:, d]) for d in range(3)], axis=1)
