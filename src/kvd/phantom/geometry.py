"""Parametric aortic-arch geometry: generating parameters, centerline tree, radii, validation."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial import cKDTree

ARCH_TYPES: tuple[str, ...] = ("I", "II", "III", "bovine")
TARGETS: tuple[str, ...] = ("LSA", "LCA", "BCA")
BRANCHES: tuple[str, ...] = ("BCA", "LCA", "LSA")

#: Edge-to-edge ostium gaps along the outer aortic wall (mm), adult anatomy.
GAP_BCA_LCA_RANGE_MM = (5.0, 12.0)
GAP_LCA_LSA_RANGE_MM = (6.0, 19.0)
#: Bovine (common origin): edge-to-edge gap between the BCA and LCA ostia; <= 0 is one
#: shared ostium (the two ostia overlap on the aortic wall).
GAP_BCA_LCA_BOVINE_RANGE_MM = (-6.0, 0.5)
#: Bovine: the carina between BCA and LCA lies at most this far past the aortic wall (the LCA
#: shares the BCA's ostium or leaves the first centimetre of the common trunk).
BOVINE_FORK_MAX_MM = 10.0
#: BCA origin below the arch apex, in LCA diameters, per arch type: [lo, hi).
ARCH_TYPE_BCA_HEIGHT = {"I": (0.0, 1.0), "II": (1.0, 2.0), "III": (2.0, math.inf)}

_SAMPLE_MM = 0.5  # centerline sampling of the stored vessels
_FINE_MM = 0.05  # integration step before resampling


@dataclass
class Vessel:
    """One vessel of the tree: a sampled centerline with a radius profile.

    Attributes:
        name: 'aorta', 'BCA', 'LCA' or 'LSA'.
        centerline_mm: (N, 3) points every <= 0.5 mm. The aorta runs from the access end of
            the descending aorta (index 0) over the arch to the aortic root; a branch starts
            on its parent's centerline and ends at its distal (closed) end.
        radius_mm: (N,) lumen radius at each centerline point.
        parent: Name of the parent vessel, None for the aorta.
        ostium_index: Index on the parent's centerline where this vessel leaves it.
        wall_index: Index on this vessel's centerline where it crosses the parent's wall
            (the ostium proper); depths into a branch are measured from here.
    """

    name: str
    centerline_mm: np.ndarray
    radius_mm: np.ndarray
    parent: str | None = None
    ostium_index: int | None = None
    wall_index: int | None = None

    def __post_init__(self) -> None:
        self.centerline_mm = np.ascontiguousarray(self.centerline_mm, dtype=np.float64)
        self.radius_mm = np.ascontiguousarray(self.radius_mm, dtype=np.float64)
        if self.centerline_mm.ndim != 2 or self.centerline_mm.shape[1] != 3:
            raise ValueError(f"Vessel.centerline_mm must be (N, 3), got {self.centerline_mm.shape}")
        if self.radius_mm.shape != (len(self.centerline_mm),):
            raise ValueError(
                f"Vessel.radius_mm must be ({len(self.centerline_mm)},), got {self.radius_mm.shape}"
            )
        if (self.parent is None) != (self.ostium_index is None):
            raise ValueError("Vessel.parent and Vessel.ostium_index must be both set or both None")

    @property
    def arclength_mm(self) -> np.ndarray:
        """(N,) cumulative arc length along the centerline."""
        seg = np.linalg.norm(np.diff(self.centerline_mm, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    def point_at(self, s_mm: float) -> np.ndarray:
        """Centerline point at arc length ``s_mm`` (linear interpolation, clamped)."""
        s = self.arclength_mm
        return np.array([np.interp(s_mm, s, self.centerline_mm[:, d]) for d in range(3)])

    def equals(self, other: Vessel) -> bool:
        """Exact equality of all fields (arrays compared element-wise)."""
        return (
            self.name == other.name
            and self.parent == other.parent
            and self.ostium_index == other.ostium_index
            and self.wall_index == other.wall_index
            and np.array_equal(self.centerline_mm, other.centerline_mm)
            and np.array_equal(self.radius_mm, other.radius_mm)
        )


@dataclass(frozen=True)
class ArchParams:
    """Generating parameters of one aortic-arch phantom (all lengths in mm, angles in deg).

    The arch is a half ellipse (``arch_width_mm`` between the ascending and descending
    centerlines, ``arch_height_mm`` from its ends to its apex) between two straight
    segments; it runs from anterior (+z, ascending) to posterior (-z, descending) by
    ``arch_depth_mm``. The BCA ostium sits ``bca_height_mm`` below the apex of the outer
    curvature (which sets the arch type); LCA and LSA follow toward the descending side
    at the given edge-to-edge gaps along the outer wall. Branch tilts are from +y in the
    image plane (positive toward the image left, -x), elevations toward the camera (+z).

    Attributes (the less obvious ones):
        arch_type: 'I', 'II' or 'III'; must match ``bca_height_mm / lca_diameter_mm``
            (<1, 1-2, >2), which :func:`kvd.phantom.phantom.validate_tree` checks.
        bovine: The common-origin ("bovine") arch: the LCA leaves the aorta right beside the
            BCA, its ostium ``bovine_ostium_gap_mm`` from the BCA's (edge to edge; <= 0: one
            shared ostium), and the two diverge in a V, so the carina between them lies
            within the first centimetre past the aortic wall (``anatomy["bovine_fork_mm"]``,
            checked by :func:`kvd.phantom.phantom.validate_tree`). The LSA follows at
            ``gap_lca_lsa_mm`` from the LCA. ``gap_bca_lca_mm`` is not used.
        bovine_ostium_gap_mm: Edge-to-edge gap between the BCA and LCA ostia along the outer
            aortic wall (bovine only; negative: the ostia overlap into one).
        bovine_lca_angle_deg: Angle by which the LCA's first direction leans from the local
            outward normal of the aorta toward the descending side (bovine only; the
            opening of the V between BCA and LCA).
        bca_length_mm, lca_length_mm, lsa_length_mm: From the ostium (parent wall) to the
            closed distal end.
        bend_length_mm: Arc length over which a branch turns from leaving the parent
            perpendicularly to its final direction.
        ostium_flare: Branch radius at the ostium over its nominal radius (a funnel that
            falls off smoothly over ``flare_length_mm``).
        distal_taper: Fractional radius loss from the ostium to the distal end.
        target_depth_mm: Depth of each target past its ostium along the branch centerline.
        start_depth_mm: Sheath tip distance from the access end of the descending aorta.
        spacing_mm, margin_mm, band_mm, smooth_k_mm: SDF voxel size, free space around the
            vessels, positive clamp value, and width of the smooth minimum at the ostia.
        seed: The seed of a random phantom (None for named ones); informational.
    """

    name: str = "arch-I"
    arch_type: str = "I"
    bovine: bool = False
    descending_length_mm: float = 100.0
    ascending_length_mm: float = 50.0
    arch_width_mm: float = 64.0
    arch_height_mm: float = 36.0
    arch_depth_mm: float = 20.0
    ascending_diameter_mm: float = 32.0
    arch_diameter_mm: float = 27.5
    descending_diameter_mm: float = 24.0
    bca_diameter_mm: float = 12.0
    lca_diameter_mm: float = 8.0
    lsa_diameter_mm: float = 10.0
    bca_height_mm: float = 4.0
    gap_bca_lca_mm: float = 8.0
    gap_lca_lsa_mm: float = 10.0
    bovine_ostium_gap_mm: float = -2.0
    bovine_lca_angle_deg: float = 30.0
    bca_length_mm: float = 50.0
    lca_length_mm: float = 50.0
    lsa_length_mm: float = 50.0
    bca_tilt_deg: float = 25.0
    lca_tilt_deg: float = 5.0
    lsa_tilt_deg: float = -20.0
    bca_elevation_deg: float = 10.0
    lca_elevation_deg: float = 0.0
    lsa_elevation_deg: float = -10.0
    bend_length_mm: float = 15.0
    ostium_flare: float = 1.25
    flare_length_mm: float = 6.0
    distal_taper: float = 0.1
    target_depth_mm: float = 30.0
    start_depth_mm: float = 5.0
    spacing_mm: float = 0.5
    margin_mm: float = 3.0
    band_mm: float = 3.0
    smooth_k_mm: float = 1.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.arch_type not in ("I", "II", "III"):
            raise ValueError(
                f"ArchParams.arch_type must be 'I', 'II' or 'III', got {self.arch_type!r}"
            )
        ranges: dict[str, tuple[float, float]] = {
            "descending_length_mm": (60.0, 160.0),
            "ascending_length_mm": (20.0, 90.0),
            "arch_width_mm": (35.0, 110.0),
            "arch_height_mm": (20.0, 80.0),
            "arch_depth_mm": (0.0, 50.0),
            "ascending_diameter_mm": (18.0, 45.0),
            "arch_diameter_mm": (16.0, 40.0),
            "descending_diameter_mm": (14.0, 36.0),
            "bca_diameter_mm": (6.0, 18.0),
            "lca_diameter_mm": (4.0, 13.0),
            "lsa_diameter_mm": (5.0, 15.0),
            "bca_height_mm": (0.0, 40.0),
            "gap_bca_lca_mm": (1.0, 30.0),
            "gap_lca_lsa_mm": (1.0, 40.0),
            "bovine_ostium_gap_mm": (-10.0, 10.0),
            "bovine_lca_angle_deg": (0.0, 70.0),
            "bca_length_mm": (20.0, 90.0),
            "lca_length_mm": (20.0, 90.0),
            "lsa_length_mm": (20.0, 90.0),
            "bca_tilt_deg": (-60.0, 80.0),
            "lca_tilt_deg": (-60.0, 60.0),
            "lsa_tilt_deg": (-80.0, 60.0),
            "bca_elevation_deg": (-45.0, 45.0),
            "lca_elevation_deg": (-45.0, 45.0),
            "lsa_elevation_deg": (-45.0, 45.0),
            "bend_length_mm": (3.0, 40.0),
            "ostium_flare": (1.0, 2.0),
            "flare_length_mm": (0.5, 20.0),
            "distal_taper": (0.0, 0.5),
            "target_depth_mm": (2.0, 85.0),
            "start_depth_mm": (0.0, 30.0),
            "spacing_mm": (0.05, 0.5),
            "margin_mm": (1.0, 20.0),
            "band_mm": (1.0, 20.0),
            "smooth_k_mm": (0.0, 5.0),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"ArchParams.{name} must be in [{lo}, {hi}], got {value!r}")
        for branch in BRANCHES:
            if self.target_depth_mm > getattr(self, f"{branch.lower()}_length_mm") - 3.0:
                raise ValueError(
                    f"ArchParams.target_depth_mm must be <= {branch.lower()}_length_mm - 3 mm, "
                    f"got {self.target_depth_mm} vs {getattr(self, f'{branch.lower()}_length_mm')}"
                )
        if self.smooth_k_mm >= self.band_mm:
            raise ValueError(
                f"ArchParams.smooth_k_mm must be < band_mm ({self.band_mm}), got {self.smooth_k_mm}"
            )

    def to_dict(self) -> dict:
        """JSON-able dict of all fields."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ArchParams:
        """Inverse of :meth:`to_dict`; unknown keys are rejected."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"ArchParams: unknown keys {sorted(unknown)}")
        return cls(**data)


NAMED_PARAMS: dict[str, ArchParams] = {
    "arch-I": ArchParams(),
    "arch-II": ArchParams(name="arch-II", arch_type="II", arch_height_mm=42.0, bca_height_mm=12.0),
    "arch-III": ArchParams(
        name="arch-III",
        arch_type="III",
        arch_height_mm=50.0,
        bca_height_mm=20.0,
        bca_tilt_deg=20.0,
        gap_lca_lsa_mm=12.0,
    ),
    "bovine": ArchParams(
        name="bovine",
        bovine=True,
        bca_height_mm=6.0,
        lca_tilt_deg=-12.0,
        gap_lca_lsa_mm=12.0,
        bovine_ostium_gap_mm=-2.0,
        bovine_lca_angle_deg=30.0,
    ),
}


def random_params(
    rng: np.random.Generator, arch_type: str | None = None, **overrides
) -> ArchParams:
    """Draw anatomically plausible parameters (not yet validated against the built tree).

    Args:
        rng: Source of randomness.
        arch_type: One of :data:`ARCH_TYPES`, or None to draw one (I 35%, II 30%, III 20%,
            bovine 15%).
        overrides: Fields of :class:`ArchParams` to set after drawing.
    """
    if arch_type is None:
        arch_type = str(rng.choice(ARCH_TYPES, p=[0.35, 0.3, 0.2, 0.15]))
    if arch_type not in ARCH_TYPES:
        raise ValueError(f"arch_type must be one of {ARCH_TYPES} or None, got {arch_type!r}")
    bovine = arch_type == "bovine"
    height_type = str(rng.choice(["I", "II"])) if bovine else arch_type

    def u(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    size = u(0.9, 1.1)  # overall body size, shared by all diameters
    lca_d = 8.0 * size * u(0.9, 1.1)
    # Taller arches go with lower BCA origins (type III is the elongated arch).
    height_scale = {"I": u(0.8, 1.1), "II": u(0.95, 1.2), "III": u(1.1, 1.35)}[height_type]
    factor = {"I": u(0.15, 0.85), "II": u(1.15, 1.85), "III": u(2.15, 2.8)}[height_type]
    p = ArchParams(
        name=f"random-{arch_type}",
        arch_type=height_type,
        bovine=bovine,
        descending_length_mm=u(85.0, 115.0),
        ascending_length_mm=u(40.0, 60.0),
        arch_width_mm=64.0 * u(0.85, 1.2),
        arch_height_mm=36.0 * height_scale,
        arch_depth_mm=u(10.0, 30.0),
        ascending_diameter_mm=32.0 * size * u(0.95, 1.05),
        arch_diameter_mm=27.5 * size * u(0.95, 1.05),
        descending_diameter_mm=24.0 * size * u(0.95, 1.05),
        bca_diameter_mm=12.0 * size * u(0.9, 1.1),
        lca_diameter_mm=lca_d,
        lsa_diameter_mm=10.0 * size * u(0.9, 1.1),
        bca_height_mm=factor * lca_d,
        gap_bca_lca_mm=u(5.5, 11.5),
        gap_lca_lsa_mm=u(6.5, 18.0),
        # Bovine (common origin): the LCA shares the BCA's ostium (overlapping ostia, the
        # commonest form) or leaves right beside it. One draw each, as before the bovine
        # geometry changed, so the other arch types keep their seeds' phantoms.
        bovine_ostium_gap_mm=u(-4.0, 0.0),
        bovine_lca_angle_deg=u(20.0, 40.0),
        bca_length_mm=u(45.0, 60.0),
        lca_length_mm=u(45.0, 60.0),
        lsa_length_mm=u(45.0, 60.0),
        bca_tilt_deg=u(15.0, 35.0),
        lca_tilt_deg=u(-15.0, -5.0) if bovine else u(-5.0, 12.0),
        lsa_tilt_deg=u(-30.0, -10.0),
        bca_elevation_deg=u(0.0, 20.0),
        lca_elevation_deg=u(-10.0, 10.0),
        lsa_elevation_deg=u(-20.0, 0.0),
        bend_length_mm=u(12.0, 20.0),
    )
    return replace(p, **overrides) if overrides else p


def _resample(points: np.ndarray, step_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample a dense polyline at uniform arc length; returns (points, s_new, s_old)."""
    s_old = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = max(2, int(math.ceil(s_old[-1] / step_mm)) + 1)
    s_new = np.linspace(0.0, s_old[-1], n)
    out = np.stack([np.interp(s_new, s_old, points[:, d]) for d in range(3)], axis=1)
    return out, s_new, s_old


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _aorta(p: ArchParams) -> tuple[Vessel, np.ndarray, tuple[float, float]]:
    """Aorta centerline and radius, plus the outward (outer-curvature) unit normal per sample."""
    a = 0.5 * p.arch_width_mm
    b = p.arch_height_mm
    half_depth = 0.5 * p.arch_depth_mm
    y0 = p.descending_length_mm
    n_line = int(round(p.descending_length_mm / _FINE_MM)) + 1
    desc = np.stack(
        [np.full(n_line, a), np.linspace(0.0, y0, n_line), np.full(n_line, -half_depth)], axis=1
    )
    theta = np.linspace(0.0, math.pi, 20001)
    arch = np.stack(
        [a * np.cos(theta), y0 + b * np.sin(theta), -half_depth * np.cos(theta)], axis=1
    )
    n_asc = int(round(p.ascending_length_mm / _FINE_MM)) + 1
    asc = np.stack(
        [
            np.full(n_asc, -a),
            np.linspace(y0, y0 - p.ascending_length_mm, n_asc),
            np.full(n_asc, half_depth),
        ],
        axis=1,
    )
    dense = np.concatenate([desc, arch[1:], asc[1:]])
    dense_theta = np.concatenate([np.zeros(n_line), theta[1:], np.full(n_asc - 1, math.pi)])
    pts, s_new, s_old = _resample(dense, _SAMPLE_MM)
    th = np.interp(s_new, s_old, dense_theta)
    s_arch0 = s_old[n_line - 1]
    s_arch1 = s_old[n_line - 1 + len(theta) - 1]
    l_arch = s_arch1 - s_arch0
    r_d, r_a, r_asc = (
        0.5 * p.descending_diameter_mm,
        0.5 * p.arch_diameter_mm,
        0.5 * p.ascending_diameter_mm,
    )
    # PCHIP: monotone between knots, so the radius never overshoots the anatomical values.
    knots_s = [0.0, s_arch0 - 10.0, s_arch0 + 0.3 * l_arch, s_arch0 + 0.7 * l_arch]
    knots_r = [r_d, r_d, r_a, r_a]
    knots_s += [s_arch1 + 0.3 * p.ascending_length_mm, s_new[-1]]
    knots_r += [r_asc, r_asc]
    radius = PchipInterpolator(knots_s, knots_r)(s_new)
    # Outer-curvature normal: the in-plane ellipse normal made perpendicular to the tangent.
    m = np.stack([np.cos(th) / a, np.sin(th) / b, np.zeros_like(th)], axis=1)
    tangent = _unit(np.gradient(pts, axis=0))
    m -= np.sum(m * tangent, axis=1, keepdims=True) * tangent
    outward = _unit(m)
    vessel = Vessel("aorta", pts, radius)
    return vessel, outward, (s_arch0, s_arch1)


def _branch_polyline(
    p0: np.ndarray,
    d0: np.ndarray,
    d1: np.ndarray,
    straight_mm: float,
    bend_mm: float,
    total_mm: float,
) -> np.ndarray:
    """Integrate a direction that turns smoothly (slerp, smoothstep) from d0 to d1."""
    s = np.arange(0.0, total_mm + _FINE_MM, _FINE_MM)
    w = _smoothstep((s - straight_mm) / bend_mm)[:, None]
    omega = math.acos(float(np.clip(d0 @ d1, -1.0, 1.0)))
    if omega < 1e-6:
        dirs = np.repeat(d0[None], len(s), axis=0)
    else:
        dirs = (np.sin((1.0 - w) * omega) * d0 + np.sin(w * omega) * d1) / math.sin(omega)
    steps = np.diff(s)[:, None] * 0.5 * (dirs[1:] + dirs[:-1])
    pts = p0 + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    return _resample(pts, _SAMPLE_MM)[0]


def _direction(tilt_deg: float, elevation_deg: float) -> np.ndarray:
    t, e = math.radians(tilt_deg), math.radians(elevation_deg)
    return np.array([-math.sin(t) * math.cos(e), math.cos(t) * math.cos(e), math.sin(e)])


def _tube_distance(points: np.ndarray, vessel: Vessel, tree: cKDTree) -> np.ndarray:
    """Approximate signed distance of points to a vessel's tube wall (nearest sample)."""
    dist, idx = tree.query(points)
    return dist - vessel.radius_mm[idx]


def _make_branch(
    name: str,
    parent: Vessel,
    parent_tree: cKDTree,
    ostium_index: int,
    d0: np.ndarray,
    p: ArchParams,
) -> Vessel:
    key = name.lower()
    r_b = 0.5 * getattr(p, f"{key}_diameter_mm")
    r_parent = float(parent.radius_mm[ostium_index])
    d1 = _direction(getattr(p, f"{key}_tilt_deg"), getattr(p, f"{key}_elevation_deg"))
    length = getattr(p, f"{key}_length_mm")
    p0 = parent.centerline_mm[ostium_index]
    t_parent = _unit(np.gradient(parent.centerline_mm, axis=0)[ostium_index])
    # Centre-to-wall distance along d0 (longer when the branch leaves at an acute angle).
    to_wall = r_parent / max(float(np.linalg.norm(np.cross(d0, t_parent))), 0.3)
    pts = _branch_polyline(p0, d0, d1, to_wall + 2.0, p.bend_length_mm, to_wall + length)
    outside = _tube_distance(pts, parent, parent_tree) >= 0.0
    wall_index = int(np.argmax(outside)) if outside.any() else len(pts) - 1
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s_wall = s[wall_index]
    # Funnel-shaped ostium (flare falls off smoothly), gentle distal taper.
    flare = 1.0 + (p.ostium_flare - 1.0) * (1.0 - _smoothstep((s - s_wall) / p.flare_length_mm))
    taper = 1.0 - p.distal_taper * np.clip((s - s_wall) / max(s[-1] - s_wall, 1e-9), 0.0, 1.0)
    return Vessel(name, pts, r_b * flare * taper, parent.name, ostium_index, wall_index)


def _bovine_lca(
    aorta: Vessel,
    tree: cKDTree,
    outward: np.ndarray,
    i_bca: int,
    r_ost: dict[str, float],
    p: ArchParams,
) -> Vessel:
    """The LCA of a common-origin arch: it leaves the aorta beside the BCA, leaning
    ``bovine_lca_angle_deg`` toward the descending side, from the origin whose wall crossing
    lies ``bovine_ostium_gap_mm`` (edge to edge) from the BCA's."""
    centre = aorta.centerline_mm
    tangent = _unit(np.gradient(centre, axis=0))  # toward the aortic root
    angle = math.radians(p.bovine_lca_angle_deg)
    r_a = aorta.radius_mm
    bca_wall = centre[i_bca] + r_a[i_bca] * outward[i_bca]
    want = r_ost["BCA"] + p.bovine_ostium_gap_mm + r_ost["LCA"]
    # Walk the origin from the BCA's toward the descending side until the straight ray
    # along d0 crosses the wall at the wanted spacing from the BCA's crossing (the spacing
    # grows monotonically as the origin moves away).
    i, d0 = i_bca, outward[i_bca]
    for i in range(i_bca, 0, -1):
        d0 = _unit(math.cos(angle) * outward[i] - math.sin(angle) * tangent[i])
        to_wall = r_a[i] / max(float(np.linalg.norm(np.cross(d0, tangent[i]))), 0.3)
        if float(np.linalg.norm(centre[i] + to_wall * d0 - bca_wall)) >= want:
            break
    return _make_branch("LCA", aorta, tree, i, d0, p)


def _wall_arclength(aorta: Vessel, outward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outer-wall curve (points) and its cumulative arc length."""
    wall = aorta.centerline_mm + aorta.radius_mm[:, None] * outward
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(wall, axis=0), axis=1))])
    return wall, s


def build_vessels(p: ArchParams) -> tuple[dict[str, Vessel], dict[str, float]]:
    """Build the vessel tree from parameters.

    Returns:
        The vessels by name and a dict of measured anatomy (``bca_height_mm``, gaps, ...),
        as measured on the built geometry (see :func:`measure`).

    Raises:
        ValueError: when the parameters cannot place the branches on the arch.
    """
    aorta, outward, (s_arch0, s_arch1) = _aorta(p)
    tree = cKDTree(aorta.centerline_mm)
    s_c = aorta.arclength_mm
    wall, s_w = _wall_arclength(aorta, outward)
    in_arch = (s_c > s_arch0) & (s_c < s_arch1)
    apex = int(np.argmax(np.where(in_arch, wall[:, 1], -np.inf)))
    y_apex = wall[apex, 1]
    # BCA: first outer-wall point past the apex (toward the root) at the set height below it.
    below = np.nonzero((np.arange(len(wall)) > apex) & (wall[:, 1] <= y_apex - p.bca_height_mm))[0]
    if len(below) == 0:
        raise ValueError("ArchParams.bca_height_mm puts the BCA below the aortic root")
    i_bca = int(below[0])
    flare = p.ostium_flare
    r_ost = {k: 0.5 * flare * getattr(p, f"{k.lower()}_diameter_mm") for k in BRANCHES}

    def back_along_wall(i_from: int, distance_mm: float) -> int:
        j = int(np.argmin(np.abs(s_w - (s_w[i_from] - distance_mm))))
        if j <= 0:
            raise ValueError("ArchParams gaps do not fit on the arch")
        return j

    vessels = {"aorta": aorta}
    vessels["BCA"] = _make_branch("BCA", aorta, tree, i_bca, outward[i_bca], p)
    if p.bovine:
        vessels["LCA"] = _bovine_lca(aorta, tree, outward, i_bca, r_ost, p)
        # The leaning LCA crosses the wall toward the descending side of its origin: the
        # LSA keeps its gap from that crossing.
        lca = vessels["LCA"]
        i_lca_wall = int(tree.query(lca.centerline_mm[lca.wall_index or 0])[1])
        i_lsa = back_along_wall(i_lca_wall, r_ost["LCA"] + p.gap_lca_lsa_mm + r_ost["LSA"])
    else:
        i_lca = back_along_wall(i_bca, r_ost["BCA"] + p.gap_bca_lca_mm + r_ost["LCA"])
        vessels["LCA"] = _make_branch("LCA", aorta, tree, i_lca, outward[i_lca], p)
        i_lsa = back_along_wall(i_lca, r_ost["LCA"] + p.gap_lca_lsa_mm + r_ost["LSA"])
    vessels["LSA"] = _make_branch("LSA", aorta, tree, i_lsa, outward[i_lsa], p)
    vessels = {k: vessels[k] for k in ("aorta", "BCA", "LCA", "LSA")}
    info = measure(vessels, p, outward)
    info["arch_start_mm"] = float(s_arch0)
    info["arch_end_mm"] = float(s_arch1)
    return vessels, info


def measure(
    vessels: dict[str, Vessel], p: ArchParams, outward: np.ndarray | None = None
) -> dict[str, float]:
    """Anatomical measurements of a built tree.

    ``bca_height_mm`` is the height of the top of the aortic tube (the apex of the outer
    curvature) above the BCA ostium centre on the outer wall. Gaps are edge-to-edge: the
    arc length of the outer-wall curve (centerline + radius x outer normal) between two
    ostium centres, minus the two ostium radii (``ostium_flare`` x branch radius).

    Args:
        vessels: The tree.
        p: Its parameters.
        outward: (N,) outer-curvature normals of the aorta; recomputed from ``p`` if None.
    """
    aorta = vessels["aorta"]
    if outward is None:
        outward = _aorta(p)[1]
    wall, s_w = _wall_arclength(aorta, outward)
    info: dict[str, float] = {}
    # The highest point of a swept-sphere tube is the highest centre plus its radius.
    info["apex_y_mm"] = float(np.max(aorta.centerline_mm[:, 1] + aorta.radius_mm))
    info["bca_height_mm"] = info["apex_y_mm"] - float(wall[vessels["BCA"].ostium_index, 1])
    info["bca_height_lca_diameters"] = info["bca_height_mm"] / p.lca_diameter_mm
    r_ost = {k: 0.5 * p.ostium_flare * getattr(p, f"{k.lower()}_diameter_mm") for k in BRANCHES}

    def wall_gap(a: str, b: str) -> float:
        i, j = vessels[a].ostium_index, vessels[b].ostium_index
        return float(abs(s_w[i] - s_w[j])) - r_ost[a] - r_ost[b]

    def crossing_gap(a: str, b: str) -> float:
        # Edge to edge between the points where the two branches cross the aortic wall.
        pa = vessels[a].centerline_mm[vessels[a].wall_index or 0]
        pb = vessels[b].centerline_mm[vessels[b].wall_index or 0]
        return float(np.linalg.norm(pa - pb)) - r_ost[a] - r_ost[b]

    if p.bovine:
        # The leaning LCA crosses the wall away from its origin's outer-wall point.
        info["gap_bca_lca_mm"] = crossing_gap("BCA", "LCA")
        info["gap_lca_lsa_mm"] = crossing_gap("LCA", "LSA")
        info["gap_bca_lsa_mm"] = wall_gap("BCA", "LSA")
        info["bovine_fork_mm"] = fork_height_mm(vessels["LCA"], vessels["BCA"])
    else:
        info["gap_bca_lca_mm"] = wall_gap("BCA", "LCA")
        info["gap_lca_lsa_mm"] = wall_gap("LCA", "LSA")
    return info


def fork_height_mm(branch: Vessel, other: Vessel) -> float:
    """How far past its ostium (the parent wall) ``branch``'s tube separates from ``other``'s.

    The carina of two branches that share an ostium: the arc length along ``branch`` from its
    ``wall_index`` to its first sample whose tube no longer overlaps ``other``'s tube (0 when
    they are apart already at the wall, inf when they never separate).
    """
    tree = cKDTree(other.centerline_mm)
    dist, idx = tree.query(branch.centerline_mm)
    apart = dist > branch.radius_mm + other.radius_mm[idx]
    wall = branch.wall_index or 0
    later = np.nonzero(apart[wall:])[0]
    if len(later) == 0:
        return math.inf
    s = branch.arclength_mm
    return float(s[wall + later[0]] - s[wall])
