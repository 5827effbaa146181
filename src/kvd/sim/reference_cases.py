"""Analytic and classic reference cases for the guidewire model (``kvd.sim.rod``).

Each function builds a small world (an analytic lumen SDF), runs the rod through one case and
returns what was measured beside the reference value, so ``benchmarks.physics_reference`` can
print them and the tests can assert on them:

* :func:`cantilever` - a clamped straight wire under a small transverse tip load against
  Euler-Bernoulli, ``d = P L^3 / (3 EI)``;
* :func:`coulomb_incline` - a wire lying on a flat wall under a load tilted from the wall's
  normal by ``tilt``: it holds while ``tan(tilt) < mu`` and slides beyond;
* :func:`capstan` - a wire pulled back around a bend of wrap angle ``theta`` against a load at
  its tip: the pull needed is ``exp(mu theta)`` times the load (Euler-Eytelwein);
* :func:`resting_contact_force` - the normal force of a wire at rest in a bent tube, for the
  independence of the contact force from the penalty stiffness;
* :func:`roof_push` - straight pushes from the start of a phantom (the arch roof beside the
  LSA ostium on ``arch-I``): tip path, largest distal normal force and the branch reached;
* :func:`prolapse` - a head-on push into a blind end until the soft tip folds back onto the
  shaft: the largest overlap of two wire segments.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from kvd.phantom.navigation import vessel_at
from kvd.phantom.sdf import SDFGrid
from kvd.sim.rod import Guidewire, RodConfig

UP = np.array([0.0, 1.0, 0.0])


def straight_tube(radius_mm: float, length_mm: float, spacing_mm: float = 0.5) -> SDFGrid:
    """A tube of ``radius_mm`` along +y from y = -10 to ``length_mm``."""
    r = radius_mm + 2.0
    return SDFGrid.from_function(
        lambda p: np.hypot(p[:, 0], p[:, 2]) - radius_mm,
        [-r, -10.0, -r],
        [r, length_mm, r],
        spacing_mm,
    )


def uniform_wire(ei_nmm2: float, **overrides: object) -> RodConfig:
    """A wire of one bending stiffness and no pre-curved tip (for the beam cases)."""
    return RodConfig(
        shaft_bending_stiffness_nmm2=ei_nmm2,
        tip_bending_stiffness_nmm2=ei_nmm2,
        tip_angle_deg=0.0,
        **overrides,  # type: ignore[arg-type]
    )


# ---------------------------------------------------------------------------------- cantilever
@dataclass(frozen=True)
class CantileverResult:
    """Tip deflection of a clamped wire under a transverse tip load."""

    deflection_mm: float
    analytic_mm: float
    converged: bool

    @property
    def rel_err(self) -> float:
        return abs(self.deflection_mm - self.analytic_mm) / self.analytic_mm


def cantilever(
    length_mm: float = 100.0, ei_nmm2: float = 100.0, deflection_ratio: float = 0.01
) -> CantileverResult:
    """Clamp a straight wire at the sheath, load its tip sideways, compare with PL^3 / 3EI.

    The load is chosen for a deflection of ``deflection_ratio`` times the length (small, so
    the linear theory holds); the lumen is wide enough that the wall is never touched.
    """
    load_n = 3.0 * ei_nmm2 * (deflection_ratio * length_mm) / length_mm**3
    sdf = straight_tube(60.0, length_mm + 20.0, spacing_mm=2.0)
    rod = Guidewire(sdf, np.zeros(3), UP, uniform_wire(ei_nmm2, friction_coefficient=0.0))
    rod.reset(inserted_mm=length_mm)
    before = rod.tip_mm
    rod.set_external_forces(np.array([[load_n, 0.0, 0.0]]))
    res = rod.settle(max_iterations=200)
    return CantileverResult(
        deflection_mm=float(rod.tip_mm[0] - before[0]),
        analytic_mm=load_n * length_mm**3 / (3.0 * ei_nmm2),
        converged=res.converged,
    )


# ----------------------------------------------------------------------------- Coulomb incline
@dataclass(frozen=True)
class InclineResult:
    """Sideways slip of a wire on a flat wall as its load is tilted to ``tilt_deg``."""

    tilt_deg: float
    threshold_deg: float
    slip_mm: float
    converged: bool


def flat_wall(length_mm: float, wall_z_mm: float = -0.445) -> SDFGrid:
    """A lumen above the plane ``z = wall_z_mm`` (a flat wall under the wire)."""
    return SDFGrid.from_function(
        lambda p: wall_z_mm - p[:, 2],
        [-40.0, -10.0, wall_z_mm - 2.0],
        [40.0, length_mm + 10.0, wall_z_mm + 6.0],
        0.5,
    )


def coulomb_incline(
    tilt_deg: float,
    mu: float = 0.2,
    length_mm: float = 100.0,
    ei_nmm2: float = 250.0,
    load_per_node_n: float = 0.01,
    steps: int = 20,
    hold_steps: int = 10,
) -> InclineResult:
    """Press a wire onto a flat wall with a uniform load, then tilt the load sideways.

    The load first acts along the wall's normal; then its direction turns in ``steps``
    increments to ``tilt_deg`` from the normal (like tilting the wall under gravity) and is
    held for ``hold_steps`` more solves. A node sticks while its tangential load stays below
    ``mu`` times its normal load, so beyond the wire's clamped base the whole wire slides
    sideways when ``tan(tilt) > mu`` (the slip is then set by the wire's bending) and holds
    when below (its slip stays within the friction smoothing length).
    """
    cfg = uniform_wire(ei_nmm2, friction_coefficient=mu)
    rod = Guidewire(flat_wall(length_mm), np.zeros(3), UP, cfg)
    rod.reset(inserted_mm=length_mm)
    n = rod.n_free
    start = rod.nodes_mm[-1].copy()
    converged = True
    for i in range(steps + hold_steps + 1):
        angle = math.radians(tilt_deg) * min(i, steps) / steps
        f = load_per_node_n * np.array([math.sin(angle), 0.0, -math.cos(angle)])
        rod.set_external_forces(np.tile(f, (n, 1)))
        converged &= rod.settle(max_iterations=200).converged
        if i == 0:
            start = rod.tip_mm
    return InclineResult(
        tilt_deg=tilt_deg,
        threshold_deg=math.degrees(math.atan(mu)),
        slip_mm=float(rod.tip_mm[0] - start[0]),
        converged=converged,
    )


# ----------------------------------------------------------------------------------- capstan
@dataclass(frozen=True)
class CapstanResult:
    """Pull at the sheath against a load at the tip, around a bend of ``wrap_deg``."""

    wrap_deg: float
    pull_n: float
    load_n: float
    converged: bool

    @property
    def ratio(self) -> float:
        return self.pull_n / self.load_n


def bend_tube(
    wrap_deg: float,
    bend_radius_mm: float = 15.0,
    tube_radius_mm: float = 2.0,
    lead_mm: float = 20.0,
) -> tuple[SDFGrid, np.ndarray]:
    """A tube along +y for ``lead_mm``, a circular bend of ``wrap_deg`` toward +x in the x-y
    plane, then a straight exit 60 mm long. Returns the SDF and the unit exit direction."""
    theta = math.radians(wrap_deg)
    big_r = bend_radius_mm
    center = np.array([big_r, lead_mm])
    exit_dir = np.array([math.sin(theta), math.cos(theta)])
    exit_start = center + big_r * np.array([-math.cos(theta), math.sin(theta)])

    def fn(p: np.ndarray) -> np.ndarray:
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        d_lead = np.where(y <= lead_mm, np.hypot(x, z), np.inf)
        rel_x, rel_y = x - center[0], y - center[1]
        ang = np.arctan2(rel_y, -rel_x)  # turning angle along the bend, 0 at its start
        rho = np.hypot(rel_x, rel_y)
        d_bend = np.where((ang >= 0.0) & (ang <= theta), np.hypot(rho - big_r, z), np.inf)
        qx, qy = x - exit_start[0], y - exit_start[1]
        along = qx * exit_dir[0] + qy * exit_dir[1]
        px, py = qx - along * exit_dir[0], qy - along * exit_dir[1]
        d_exit = np.where(along >= 0.0, np.sqrt(px * px + py * py + z * z), np.inf)
        return np.minimum(np.minimum(d_lead, d_bend), d_exit) - tube_radius_mm

    phis = np.linspace(0.0, theta, 50)
    pts = np.vstack(
        [
            [[0.0, -10.0], [0.0, lead_mm]],
            center + big_r * np.stack([-np.cos(phis), np.sin(phis)], axis=1),
            [exit_start + 60.0 * exit_dir],
        ]
    )
    pad = tube_radius_mm + 2.0
    lo = [pts[:, 0].min() - pad, pts[:, 1].min(), -pad]
    hi = [pts[:, 0].max() + pad, pts[:, 1].max() + pad, pad]
    return SDFGrid.from_function(fn, lo, hi, 0.5), np.array([exit_dir[0], exit_dir[1], 0.0])


def capstan(
    wrap_deg: float,
    mu: float = 0.2,
    load_n: float = 0.2,
    ei_nmm2: float = 0.5,
    bend_radius_mm: float = 15.0,
    pull_mm: float = 8.0,
) -> CapstanResult:
    """Pull a soft wire back around a bend against a constant load on its tip.

    The tip sits 30 mm into the exit; after the load is applied and the wire settles, it is
    pulled back ``pull_mm`` at the sheath and the axial force there is averaged over the
    second half of the pull (steady sliding).
    """
    sdf, exit_dir = bend_tube(wrap_deg, bend_radius_mm)
    lead_mm = 20.0
    path_mm = lead_mm + bend_radius_mm * math.radians(wrap_deg) + 30.0
    cfg = uniform_wire(ei_nmm2, friction_coefficient=mu, translation_increment_mm=0.5)
    rod = Guidewire(sdf, np.zeros(3), UP, cfg)
    rod.reset(inserted_mm=path_mm)
    rod.set_external_forces((load_n * exit_dir)[None, :])
    converged = rod.settle(max_iterations=300).converged
    pulls = []
    steps = int(round(pull_mm / 0.5))
    for i in range(steps):
        res = rod.step(-0.5, 0.0)
        converged &= res.converged
        if i >= steps // 2:
            pulls.append(rod.axial_force_n)
    return CapstanResult(
        wrap_deg=wrap_deg, pull_n=float(np.mean(pulls)), load_n=load_n, converged=converged
    )


# ------------------------------------------------------------------- resting contact, penalty
def resting_contact_force(contact_stiffness_n_per_mm: float, wrap_deg: float = 90.0) -> float:
    """Total wall normal force (N) of a wire at rest in a bent tube.

    The default wire is fed 70 mm into :func:`bend_tube` (a 90-degree bend of 15 mm radius)
    and settled: its stiff shaft presses on the walls by its own elasticity. The force must
    not depend on the penalty stiffness.
    """
    sdf, _ = bend_tube(wrap_deg)
    rod = Guidewire(
        sdf, np.zeros(3), UP, RodConfig(contact_stiffness_n_per_mm=contact_stiffness_n_per_mm)
    )
    rod.reset(inserted_mm=70.0)
    rod.settle(max_iterations=200)
    return float(rod.contact_forces_n.sum())


@dataclass(frozen=True)
class RoofPushResult:
    """Straight pushes from the start of a phantom."""

    tip_path_mm: np.ndarray  # (pushes + 1, 3)
    distal_normal_force_n: float  # largest normal force on the distal 20 mm during the pushes
    vessel: str  # where the tip ended


def roof_push(
    phantom: object,
    contact_stiffness_n_per_mm: float = 100.0,
    pushes: int = 12,
    push_mm: float = 10.0,
    rotation_deg: float = 0.0,
) -> RoofPushResult:
    """Push the wire straight in from the phantom's start (no rotation) and record the tip.

    On ``arch-I`` the first hard contact is the arch roof beside the LSA ostium, where the
    unconverged solver of kvd 0.1 held the tip with a spurious normal force.
    """
    cfg = RodConfig(contact_stiffness_n_per_mm=contact_stiffness_n_per_mm)
    rod = Guidewire(
        phantom.sdf,  # type: ignore[attr-defined]
        phantom.start_position_mm,  # type: ignore[attr-defined]
        phantom.start_direction,  # type: ignore[attr-defined]
        cfg,
    )
    rod.reset(rotation_deg=rotation_deg)
    path = [rod.tip_mm]
    distal = max(1, int(round(20.0 / cfg.segment_length_mm)))
    worst = 0.0
    for _ in range(pushes):
        rod.step(push_mm, 0.0)
        path.append(rod.tip_mm)
        worst = max(worst, float(rod.contact_forces_n[-distal:].max(initial=0.0)))
    return RoofPushResult(
        tip_path_mm=np.array(path),
        distal_normal_force_n=worst,
        vessel=vessel_at(phantom, rod.tip_mm),
    )


# ----------------------------------------------------------------------------------- prolapse
def blind_tube(radius_mm: float = 3.0, end_mm: float = 40.0) -> SDFGrid:
    """A tube along +y closed by a hemispherical cap at ``end_mm + radius_mm``."""

    def fn(p: np.ndarray) -> np.ndarray:
        side = np.hypot(p[:, 0], p[:, 2]) - radius_mm
        cap = np.linalg.norm(p - np.array([0.0, end_mm, 0.0]), axis=1) - radius_mm
        return np.where(p[:, 1] < end_mm, side, cap)

    r = radius_mm + 2.0
    return SDFGrid.from_function(fn, [-r, -10, -r], [r, end_mm + r, r], 0.5)


def prolapse(self_contact: bool = True, pushes: int = 8, push_mm: float = 5.0) -> float:
    """Push a wire with a soft tip head-on into a blind end; return the largest overlap (mm)
    of two wire segments that may not touch (beyond the self-contact skip distance)."""
    cfg = dataclasses.replace(
        RodConfig(), self_contact=self_contact, tip_angle_deg=45.0, max_push_force_n=5.0
    )
    rod = Guidewire(blind_tube(radius_mm=4.0), np.zeros(3), UP, cfg)
    rod.reset(inserted_mm=30.0)
    worst = 0.0
    for _ in range(pushes):
        rod.step(push_mm, 0.0)
        worst = max(worst, wire_overlap_mm(rod))
    return worst


def wire_overlap_mm(rod: Guidewire) -> float:
    """Largest overlap (mm) of two segments of ``rod`` more than the skip distance apart."""
    nodes = rod.nodes_mm
    a = rod.config.wire_radius_mm
    skip = rod.config.self_contact_skip_segments
    n = len(nodes) - 1
    worst = 0.0
    for i in range(n):
        for j in range(i + skip + 1, n):
            worst = max(worst, 2.0 * a - _seg_dist(nodes[i], nodes[i + 1], nodes[j], nodes[j + 1]))
    return max(worst, 0.0)


def _seg_dist(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Distance of two segments by dense sampling (an independent check of the numba kernel)."""
    s = np.linspace(0.0, 1.0, 21)
    a = p0 + s[:, None] * (p1 - p0)
    b = q0 + s[:, None] * (q1 - q0)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)))
