"""Fast quasi-static guidewire: a discrete elastic rod in a lumen SDF, with Coulomb friction.

Model
-----
Guidewire motion on the bench is slow, so inertia is dropped and every small increment of the
base motion is solved for static equilibrium. The wire is a polyline of nodes ``L`` mm apart
(default 2 mm), indexed from the distal tip so a node is a material point. Its energy is

* bending, the discrete elastic rod of Bergou et al. 2008 ("Discrete elastic rods", SIGGRAPH):
  ``sum_k EI_k / (2 l_k) |kb_k - c_k|^2`` with the curvature binormal
  ``kb_k = 2 e_in x e_out / (|e_in||e_out| + e_in . e_out)`` and the Voronoi length ``l_k`` (``L``,
  and ``L / 2`` at the sheath exit, whose inner edge is held rigid); a stiff shaft and a ~100x
  softer distal segment (40 mm) whose rest curvature ``c_k`` makes the angled tip (45 deg over
  its last 20 mm);
* axial stretch, a stiff penalty ``ks / 2 (|e| - L)^2`` (near-inextensible segments);
* wall contact through the lumen SDF (negative inside) on the gap ``g = phi + a`` for the wire
  radius ``a``, as an augmented Lagrangian (Bertsekas 1982): the normal force is
  ``max(0, lambda + kc g)`` (smoothed over 0.1 N, C2) with the multiplier ``lambda`` started at
  the node's converged force of the previous increment and updated within the increment while
  a node is deeper than ``penetration_tolerance_mm``, so the converged force does not depend on
  the penalty ``kc`` (checked for kc = 20..1000: ``kvd.sim.reference_cases``);
* self-contact of the wire, a penalty on the overlap of segment pairs more than
  ``self_contact_skip_segments`` apart (closest points of segment pairs, bounding spheres of
  chunks of segments as broad phase), so a prolapsed tip loop lands on the shaft;
* Coulomb friction as an implicit, lagged tangential spring (the lagged friction of IPC,
  Li et al. 2020): each node in contact keeps a stick point and the wall normal there; the
  force on the tangential offset ``u`` from it is ``mu N f'(|u|)`` with a C2 ramp ``f`` over
  ``friction_smoothing_mm`` and ``mu N`` beyond (so it never exceeds ``mu N``), where ``N`` is the
  node's *converged* normal force of the previous increment. The stick point stays while the
  offset is within the smoothing length (static friction, no creep under a held load) and is
  dragged along at that distance when the node slides.

Torsion: full torque transmission is assumed (a torsionally rigid wire without torsional wall
friction). The material frame is then the twist-free (Bishop) frame parallel-transported from
the sheath, turned by the base rotation; the rest curvature of the tip lies in the plane of
that transported director, so turning the base turns the plane of the tip curve. At zero
rotation the tip bends toward ``RodConfig.reference_axis`` (projected normal to the insertion
direction); a positive rotation is counter-clockwise seen from the proximal end.

Insertion: the sheath is a fixed access point and direction. Pushing feeds wire in and
pulling withdraws it; the inserted length is tracked and clamped to
``[min_inserted_mm, max_inserted_mm]``. Nodes inside the sheath lie on the sheath line and are
fixed (a clamped base).

Solver
------
Per increment of at most 1.5 mm / 15 deg, warm-started by a predictor (follow-the-leader along
the previous shape with the curved tip carried rigidly for a feed, the tip turned about the
shaft for a rotation; lengths restored and nodes pushed out of the wall), the equilibrium is
solved by Newton's method on the banded (block bandwidth 2, O(N) Cholesky) system, globalised
by Levenberg-Marquardt damping on the increment's energy and a trust region, to stated
tolerances: every node's residual force below ``force_tolerance_n``, the last step below
``tolerance_mm`` and no node deeper in the wall than ``penetration_tolerance_mm``. What makes
Newton converge here (each measured to be needed, see ``_rod_kernels``):

* the wall is read from a C1 quadratic B-spline of the SDF (``kvd.phantom.sdf``), whose
  Hessian gives the contact the wall's curvature; with the trilinear SDF the normal jumps
  between voxels and the iterates of a node pressed on a curved wall cycle;
* the geometric stiffness of the axial springs in compression is kept (what lets a pushed
  shaft buckle), with damping added while the matrix is indefinite;
* steps are applied along the wire (each segment keeps its length to first order) and nodes in
  contact are returned to the wall distance the step predicted (a second-order correction),
  since a plain step stretches the stiff segments and cuts into curved walls at second order;
* a node arriving at the wall from outside stops on it (a continuous-collision filter), and
  two wire segments may not pass into each other within one step.

The rest curvatures follow the current iterate (lagged frame), with their derivative with
respect to their own edge in the Jacobian. An increment that reaches ``max_iterations`` is kept
after a clean-up (lengths restored, nodes pushed out of the wall) and counted in
``RodStepResult.nonconverged_increments``.

Stalls: when an increment would need more axial force at the sheath than the drive can give
(``max_push_force_n``; a friction drive slips), or would jam (penetration or segment strain
past the stall limits), it is undone and retried at half size down to ``min_increment_mm``;
then the rest of the translation is dropped and ``RodStepResult.stalled`` is set.

Limitations: no torsional compliance or whip; friction lags one increment for a newly touching
node and acts on the wall only (not between wire segments); the self-contact Hessian keeps
only the blocks the band solver can hold, so a pressed loop converges more slowly.

Everything runs in numba kernels (``kvd.sim._rod_energy``, ``kvd.sim._rod_kernels``;
``cache=True``, ``nogil=True``). No random numbers are used, so the same configuration and
actions give identical results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kvd.phantom.sdf import SDFGrid
from kvd.sim import _rod_energy as _e
from kvd.sim import _rod_kernels as _k


@dataclass(frozen=True)
class RodConfig:
    """Guidewire and solver parameters (mm, N, deg).

    Attributes:
        segment_length_mm: Node spacing L.
        wire_radius_mm: Wire radius (0.035 inch wire: 0.445 mm).
        shaft_bending_stiffness_nmm2: Shaft EI (100 N mm^2 = 1e-4 N m^2).
        tip_bending_stiffness_nmm2: Distal tip EI (about 100x softer than the shaft).
        soft_tip_length_mm: Length of the soft distal section (40 mm; with 20 mm the converged
            wall contact drops a pushed wire into the first ostium on the outer curve, the
            LSA, whatever the rotation, because the short soft tip cannot lead the stiff shaft
            past it; typical hydrophilic angled wires have 30-80 mm of soft distal section).
        stiffness_transition_mm: Length over which EI grows (geometrically) to the shaft's.
        tip_angle_deg: Rest angle of the angled tip.
        tip_curve_length_mm: Distal length over which the tip angle is spread evenly.
        axial_stiffness_n_per_mm: Segment stretch penalty ks.
        contact_stiffness_n_per_mm: Wall penalty kc.
        friction_coefficient: Coulomb mu (wire on silicone: 0.05-0.1).
        friction_smoothing_mm: Slip below which friction ramps up (static-friction stand-in).
        trust_region_mm: Largest node move of one Newton step.
        tolerance_mm: Convergence: the last Newton step moved no node more than this.
        force_tolerance_n: Convergence: the residual force on every node is below this.
        penetration_tolerance_mm: Convergence: no node is deeper in the wall than this.
        damping_n_per_mm: Smallest Levenberg-Marquardt damping added to the diagonal.
        max_iterations: Newton iterations per increment at most; an increment that reaches it
            unconverged is counted in ``RodStepResult.nonconverged_increments``.
        damping_retries: Levenberg-Marquardt retries of a Newton iteration (tenfold damping
            each) when the matrix is indefinite or the step raises the energy.
        multiplier_updates: Contact multiplier updates per increment at most (each when the
            solve has converged with a node still deeper in the wall than
            ``penetration_tolerance_mm``).
        compressive_geometric_stiffness: Keep the geometric stiffness of compressed segments
            in the Newton matrix (what lets a pushed shaft buckle; a shift is added when the
            matrix is then indefinite).
        curvilinear_update: Apply Newton steps along the wire (keeping each segment's length
            to first order) instead of node by node; see ``_rod_kernels.take_step``.
        curvilinear_min_step_mm: Steps shorter than this use the plain node update (the
            quadratic convergence of the last iterations).
        self_contact: Keep wire segments from passing through each other.
        self_contact_skip_segments: Segments this close along the wire are never tested.
        self_contact_stiffness_n_per_mm: Penalty stiffness of the self-contact.
        translation_increment_mm: Largest translation increment.
        rotation_increment_deg: Largest rotation increment.
        free_translation_increment_mm: Largest translation increment while every node is at
            least 1 mm from the wall before and after it (the predictor is exact there).
        free_rotation_increment_deg: The same for rotation.
        min_increment_mm: Smallest translation increment tried before a stall is declared.
        max_push_force_n: Largest axial force the drive transmits before it slips.
        stall_penetration_mm: Wall penetration (beyond the wire radius) that counts as a jam.
        stall_strain: Segment strain (fraction) that counts as a jam.
        min_inserted_mm: Shortest inserted length (pulling further is clamped).
        max_inserted_mm: Longest inserted length (the wire's usable length).
        initial_inserted_mm: Inserted length after ``reset`` when none is given.
        reference_axis: World direction the tip bends toward at zero rotation (projected
            normal to the insertion direction; +x is image right).
    """

    segment_length_mm: float = 2.0
    wire_radius_mm: float = 0.445
    shaft_bending_stiffness_nmm2: float = 100.0
    tip_bending_stiffness_nmm2: float = 1.0
    soft_tip_length_mm: float = 40.0
    stiffness_transition_mm: float = 10.0
    tip_angle_deg: float = 45.0
    tip_curve_length_mm: float = 20.0
    axial_stiffness_n_per_mm: float = 1.0e4
    contact_stiffness_n_per_mm: float = 100.0
    friction_coefficient: float = 0.08
    friction_smoothing_mm: float = 0.02
    trust_region_mm: float = 1.0
    tolerance_mm: float = 1.0e-3
    force_tolerance_n: float = 1.0e-4
    penetration_tolerance_mm: float = 0.02
    damping_n_per_mm: float = 1.0e-7
    max_iterations: int = 30
    damping_retries: int = 6
    multiplier_updates: int = 4
    compressive_geometric_stiffness: bool = True
    curvilinear_update: bool = True
    curvilinear_min_step_mm: float = 0.005
    self_contact: bool = True
    self_contact_skip_segments: int = 2
    self_contact_stiffness_n_per_mm: float = 100.0
    translation_increment_mm: float = 1.5
    rotation_increment_deg: float = 15.0
    free_translation_increment_mm: float = 6.0
    free_rotation_increment_deg: float = 45.0
    min_increment_mm: float = 0.125
    max_push_force_n: float = 2.0
    stall_penetration_mm: float = 0.25
    stall_strain: float = 0.03
    min_inserted_mm: float = 5.0
    max_inserted_mm: float = 600.0
    initial_inserted_mm: float = 20.0
    reference_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        ranges: dict[str, tuple[float, float]] = {
            "segment_length_mm": (0.25, 10.0),
            "wire_radius_mm": (0.05, 2.0),
            "shaft_bending_stiffness_nmm2": (1e-3, 1e5),
            "tip_bending_stiffness_nmm2": (1e-4, 1e5),
            "soft_tip_length_mm": (0.0, 200.0),
            "stiffness_transition_mm": (0.0, 200.0),
            "tip_angle_deg": (0.0, 180.0),
            "tip_curve_length_mm": (1e-3, 100.0),
            "axial_stiffness_n_per_mm": (1.0, 1e7),
            "contact_stiffness_n_per_mm": (1.0, 1e6),
            "friction_coefficient": (0.0, 1.0),
            "friction_smoothing_mm": (1e-4, 1.0),
            "trust_region_mm": (0.01, 10.0),
            "tolerance_mm": (1e-8, 1.0),
            "force_tolerance_n": (1e-9, 1.0),
            "penetration_tolerance_mm": (1e-5, 1.0),
            "damping_n_per_mm": (0.0, 1e3),
            "max_iterations": (1, 1000),
            "damping_retries": (0, 20),
            "multiplier_updates": (0, 50),
            "self_contact_skip_segments": (1, 20),
            "curvilinear_min_step_mm": (0.0, 10.0),
            "self_contact_stiffness_n_per_mm": (1.0, 1e6),
            "translation_increment_mm": (0.01, 10.0),
            "rotation_increment_deg": (0.1, 90.0),
            "free_translation_increment_mm": (0.01, 20.0),
            "free_rotation_increment_deg": (0.1, 90.0),
            "min_increment_mm": (1e-4, 10.0),
            "max_push_force_n": (1e-3, 1e4),
            "stall_penetration_mm": (1e-3, 10.0),
            "stall_strain": (1e-4, 1.0),
            "min_inserted_mm": (0.1, 1e4),
            "max_inserted_mm": (1.0, 1e4),
            "initial_inserted_mm": (0.1, 1e4),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"RodConfig.{name} must be in [{lo}, {hi}], got {value!r}")
        for name in (
            "max_iterations",
            "damping_retries",
            "multiplier_updates",
            "self_contact_skip_segments",
        ):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(
                    f"RodConfig.{name} must be an integer, got {getattr(self, name)!r}"
                )
        for name in ("compressive_geometric_stiffness", "self_contact", "curvilinear_update"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"RodConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if self.min_increment_mm > self.translation_increment_mm:
            raise ValueError(
                "RodConfig.min_increment_mm must be <= translation_increment_mm, got "
                f"{self.min_increment_mm!r} > {self.translation_increment_mm!r}"
            )
        if not self.min_inserted_mm < self.max_inserted_mm:
            raise ValueError(
                "RodConfig.min_inserted_mm must be < max_inserted_mm, got "
                f"{self.min_inserted_mm!r} >= {self.max_inserted_mm!r}"
            )
        axis = np.asarray(self.reference_axis, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
            raise ValueError(
                f"RodConfig.reference_axis must be a finite nonzero 3-vector, got {self.reference_axis!r}"
            )


@dataclass(frozen=True)
class RodStepResult:
    """What one ``Guidewire.step`` (or ``settle``) did.

    Attributes:
        translation_mm: Translation executed at the base (less than asked when stalled/clamped).
        rotation_deg: Rotation executed at the base (always all of it: full torque transmission).
        tip_advance_mm: Tip displacement projected on the tip direction before the step.
        stalled: The wire jammed (drive slip, blocked tip) and part of the push/pull was dropped.
        max_penetration_mm: Largest wall penetration beyond the wire radius after any increment.
        max_stretch: Largest segment strain |l / L - 1| after any increment (fraction).
        n_increments: Increments solved (including retried ones).
        clamped: The inserted length hit ``min_inserted_mm`` or ``max_inserted_mm``.
        iterations: Newton iterations over all increments.
        nonfinite: Increments whose solve gave non-finite values (undone); should be 0.
        nonconverged_increments: Increments that reached ``max_iterations`` before the
            tolerances (their end state was cleaned up and kept).
        increment_iterations: Newton iterations of each increment, in order.
        max_residual_n: Largest residual node force left at the end of an increment (N).
        self_penetration_mm: Largest overlap of two wire segments after any increment.
    """

    translation_mm: float
    rotation_deg: float
    tip_advance_mm: float
    stalled: bool
    max_penetration_mm: float
    max_stretch: float
    n_increments: int
    clamped: bool = False
    iterations: int = 0
    nonfinite: int = 0
    nonconverged_increments: int = 0
    increment_iterations: tuple[int, ...] = ()
    max_residual_n: float = 0.0
    self_penetration_mm: float = 0.0

    @property
    def converged(self) -> bool:
        """Every increment met the tolerances."""
        return self.nonconverged_increments == 0 and self.nonfinite == 0


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not (math.isfinite(n) and n > 1e-12):
        raise ValueError(f"{name} must be a finite nonzero 3-vector, got {v!r}")
    return v / n


#: Increments whose iteration counts a step result reports at most.
_MAX_RECORDED_INCREMENTS = 1024
#: Segment pairs the self-contact tracks at most.
_MAX_SELF_PAIRS = 4096
#: The names of the arrays a step carries to the next one in a ``Guidewire.state()``.
_STATE_ARRAYS = tuple("_" + name for name in _e.State._fields)


class Guidewire:
    """A guidewire fed through a fixed sheath into a lumen given by its SDF.

    Args:
        sdf: Lumen signed-distance field (negative inside).
        start_position_mm: (3,) access point (sheath tip) in the phantom frame.
        start_direction: (3,) insertion direction (normalised here).
        config: Rod parameters; defaults if None.
    """

    def __init__(
        self,
        sdf: SDFGrid,
        start_position_mm: np.ndarray,
        start_direction: np.ndarray,
        config: RodConfig | None = None,
    ) -> None:
        self.config = config if config is not None else RodConfig()
        cfg = self.config
        p0 = np.asarray(start_position_mm, dtype=np.float64).reshape(3).copy()
        if not np.all(np.isfinite(p0)):
            raise ValueError(f"start_position_mm must be finite, got {p0!r}")
        d0 = _unit(start_direction, "start_direction")
        ref = np.asarray(cfg.reference_axis, dtype=np.float64)
        ref = ref - ref.dot(d0) * d0
        if np.linalg.norm(ref) < 1e-6:  # reference along the insertion axis: fall back to z
            ref = np.array([0.0, 0.0, 1.0]) - d0[2] * d0
        seg = cfg.segment_length_mm
        cap = int(math.ceil(cfg.max_inserted_mm / seg)) + 6
        self._cap = cap
        kbw, rest_kb, self._rest_turn = self._material_profile(cap)
        lumen = _e.Lumen(
            sdf.values,
            np.ascontiguousarray(sdf.origin_mm, dtype=np.float64),
            float(sdf.inv_spacing),
        )
        self._wire = _e.Wire(
            prm=self._pack_params(),
            kbw=kbw,
            rest_kb=rest_kb,
            ext=np.zeros((cap, 3)),
            p0=p0,
            d0=d0,
            uref=ref / np.linalg.norm(ref),
            lumen=lumen,
        )
        self._st = _e.State(
            pos=np.zeros((cap, 3)),
            lam=np.zeros(cap),
            mult=np.zeros(cap),
            anchor=np.zeros((cap, 3)),
            nlag=np.zeros((cap, 3)),
            scal=np.zeros(2),  # inserted length (mm), base rotation (rad)
        )
        self._work = _e.Work(
            hb=np.zeros((3 * cap, 9)),
            hb0=np.zeros((3 * cap, 9)),
            grad=np.zeros(3 * cap),
            g0=np.zeros(3 * cap),
            phi=np.zeros(cap),
            nrm=np.zeros((cap, 3)),
            act=np.zeros(cap),
            cvec=np.zeros((cap, 3)),
            mvec=np.zeros((cap, 3)),
            pairs=np.zeros((_MAX_SELF_PAIRS, 2), dtype=np.int64),
            trial=np.zeros((cap, 3)),
            saved=_e.State(*(np.zeros_like(a) for a in self._st)),
        )
        self._tally = _k.Tally(
            np.zeros(_k.N_OUT), np.zeros(_MAX_RECORDED_INCREMENTS, dtype=np.int64)
        )
        self.reset()

    # ------------------------------------------------------------------ set-up
    def _material_profile(self, cap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bending weight EI/L, rest |kb| and rest turning angle (rad) per vertex."""
        cfg = self.config
        seg = cfg.segment_length_mm
        s = np.arange(cap) * seg
        lo_ei = math.log(cfg.tip_bending_stiffness_nmm2)
        hi_ei = math.log(cfg.shaft_bending_stiffness_nmm2)
        ramp = np.clip(
            (s - cfg.soft_tip_length_mm) / max(cfg.stiffness_transition_mm, 1e-9), 0.0, 1.0
        )
        ei = np.exp(lo_ei + (hi_ei - lo_ei) * ramp)
        kbw = ei / seg
        kbw[0] = 0.0  # the tip node has no vertex
        # Spread the tip angle evenly over [0, tip_curve_length]; vertex k covers
        # [s_k - L/2, s_k + L/2] (vertex 1 also takes the half cell at the very tip).
        lo = np.where(np.arange(cap) == 1, 0.0, s - 0.5 * seg)
        hi = s + 0.5 * seg
        overlap = np.clip(np.minimum(hi, cfg.tip_curve_length_mm) - np.maximum(lo, 0.0), 0.0, None)
        turn = math.radians(cfg.tip_angle_deg) * overlap / cfg.tip_curve_length_mm
        turn[0] = 0.0
        return kbw, 2.0 * np.tan(0.5 * turn), turn

    def _pack_params(self) -> np.ndarray:
        cfg = self.config
        prm = np.zeros(_e.N_PARAMS)
        prm[_e.P_SEG] = cfg.segment_length_mm
        prm[_e.P_RADIUS] = cfg.wire_radius_mm
        prm[_e.P_KS] = cfg.axial_stiffness_n_per_mm
        prm[_e.P_KC] = cfg.contact_stiffness_n_per_mm
        prm[_e.P_MU] = cfg.friction_coefficient
        prm[_e.P_EPSV] = cfg.friction_smoothing_mm
        prm[_e.P_OUTER] = cfg.multiplier_updates
        prm[_e.P_TRUST] = cfg.trust_region_mm
        prm[_e.P_TOL] = cfg.tolerance_mm
        prm[_e.P_TOLF] = cfg.force_tolerance_n
        prm[_e.P_PENTOL] = cfg.penetration_tolerance_mm
        prm[_e.P_DAMP] = cfg.damping_n_per_mm
        prm[_e.P_ITERS] = cfg.max_iterations
        prm[_e.P_TINC] = cfg.translation_increment_mm
        prm[_e.P_RINC] = math.radians(cfg.rotation_increment_deg)
        prm[_e.P_TINCFREE] = cfg.free_translation_increment_mm
        prm[_e.P_RINCFREE] = math.radians(cfg.free_rotation_increment_deg)
        prm[_e.P_MININC] = cfg.min_increment_mm
        prm[_e.P_FPUSH] = cfg.max_push_force_n
        prm[_e.P_PENSTALL] = cfg.stall_penetration_mm
        prm[_e.P_MINLEN] = cfg.min_inserted_mm
        prm[_e.P_MAXLEN] = cfg.max_inserted_mm
        prm[_e.P_STRSTALL] = cfg.stall_strain
        prm[_e.P_SELF] = 1.0 if cfg.self_contact else 0.0
        prm[_e.P_SELFSKIP] = cfg.self_contact_skip_segments
        prm[_e.P_KSELF] = cfg.self_contact_stiffness_n_per_mm
        prm[_e.P_GEOC] = 1.0 if cfg.compressive_geometric_stiffness else 0.0
        prm[_e.P_LMTRIES] = cfg.damping_retries + 1
        prm[_e.P_CURVI] = 1.0 if cfg.curvilinear_update else 0.0
        prm[_e.P_CURVIMIN] = cfg.curvilinear_min_step_mm
        # The curved tip is carried rigidly by the predictors: nodes up to the first one
        # behind the curve.
        prm[_e.P_TIPN] = int(math.ceil(cfg.tip_curve_length_mm / cfg.segment_length_mm)) + 1
        return prm

    def _result(
        self, tip0: np.ndarray, dir0: np.ndarray, translation_mm: float, rotation_deg: float
    ) -> RodStepResult:
        out, inc_its = self._tally
        n_inc = int(out[_k.O_NINC])
        return RodStepResult(
            translation_mm=translation_mm,
            rotation_deg=rotation_deg,
            tip_advance_mm=float(np.dot(self.tip_mm - tip0, dir0)),
            stalled=bool(out[_k.O_STALL]),
            max_penetration_mm=max(0.0, float(out[_k.O_PEN])),
            max_stretch=float(out[_k.O_STRETCH]),
            n_increments=n_inc,
            clamped=bool(out[_k.O_CLAMP]),
            iterations=int(out[_k.O_ITERS]),
            nonfinite=int(out[_k.O_NONFINITE]),
            nonconverged_increments=int(out[_k.O_NONCONV]),
            increment_iterations=tuple(
                int(i) for i in inc_its[: min(n_inc, _MAX_RECORDED_INCREMENTS)]
            ),
            max_residual_n=float(out[_k.O_RESID]),
            self_penetration_mm=max(0.0, float(out[_k.O_SELFPEN])),
        )

    def _settle(self, max_iterations: int) -> None:
        _k.settle_kernel(self._st, max_iterations, self._wire, self._work, self._tally)

    def reset(self, rotation_deg: float = 0.0, inserted_mm: float | None = None) -> None:
        """Straight shaft out of the sheath with the tip curved in the plane set by the rotation.

        The wire is laid out at ``min(inserted_mm, initial_inserted_mm)`` and settled against the
        wall; any further length is then fed in through the solver (so it follows the lumen).
        If that push stalls, ``inserted_mm`` ends shorter than asked. External forces are kept.
        """
        cfg = self.config
        want = cfg.initial_inserted_mm if inserted_mm is None else float(inserted_mm)
        if not math.isfinite(want):
            raise ValueError(f"inserted_mm must be finite, got {inserted_mm!r}")
        want = min(max(want, cfg.min_inserted_mm), cfg.max_inserted_mm)
        first = min(want, cfg.initial_inserted_mm)
        seg = cfg.segment_length_mm
        st, wire = self._st, self._wire
        st.scal[0] = first
        st.scal[1] = math.radians(float(rotation_deg))
        st.lam[:] = 0.0
        st.nlag[:] = 0.0
        nf = _k.n_free(first, seg)
        _k.place_sheath_nodes(st.pos, first, seg, wire.p0, wire.d0, nf)
        u0 = _e.rotate_about(wire.uref, -wire.d0, st.scal[1])
        t = wire.d0.copy()
        m = u0.copy()
        for k in range(nf - 1, -1, -1):
            phi = self._rest_turn[k + 1]
            t, m = math.cos(phi) * t + math.sin(phi) * m, -math.sin(phi) * t + math.cos(phi) * m
            st.pos[k] = st.pos[k + 1] + seg * t
        st.anchor[:] = st.pos
        self._settle(max(100, cfg.max_iterations))
        if want > first + 1e-9:
            self.step(want - first, 0.0)

    # ------------------------------------------------------------------ motion
    def step(self, translation_mm: float, rotation_deg: float) -> RodStepResult:
        """Rotate the base by ``rotation_deg``, then push (+) or pull (-) ``translation_mm``."""
        t = float(translation_mm)
        r = float(rotation_deg)
        if not (math.isfinite(t) and math.isfinite(r)):
            raise ValueError(
                f"step needs finite actions, got ({translation_mm!r}, {rotation_deg!r})"
            )
        tip0 = self.tip_mm
        dir0 = self.tip_direction
        _k.step_kernel(self._st, self._wire, self._work, self._tally, t, math.radians(r))
        out = self._tally.out
        return self._result(tip0, dir0, float(out[_k.O_TRANS]), math.degrees(float(out[_k.O_ROT])))

    def settle(self, max_iterations: int | None = None) -> RodStepResult:
        """Re-solve the equilibrium with the base held still (e.g. after new external forces).

        Friction acts as in a step: a node in contact sticks until its load exceeds
        ``mu`` times its normal force.
        """
        cap = self.config.max_iterations if max_iterations is None else int(max_iterations)
        if cap < 1:
            raise ValueError(f"max_iterations must be >= 1, got {max_iterations!r}")
        tip0 = self.tip_mm
        dir0 = self.tip_direction
        self._settle(cap)
        return self._result(tip0, dir0, 0.0, 0.0)

    def set_external_forces(self, forces_n: np.ndarray | None) -> None:
        """Constant forces (N) on the wire nodes, for reference cases and loads (None clears).

        Args:
            forces_n: (k, 3) forces on the material nodes ``0 .. k-1`` counted from the tip
                (node ``i`` is ``i * segment_length_mm`` of wire behind the tip); a force
                follows its material node as the wire is fed or pulled, and acts only while
                that node is outside the sheath.
        """
        self._wire.ext[:] = 0.0
        if forces_n is None:
            return
        f = np.asarray(forces_n, dtype=np.float64)
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] > self._cap:
            raise ValueError(
                f"forces_n must have shape (k, 3) with k <= {self._cap}, got {f.shape}"
            )
        if not np.all(np.isfinite(f)):
            raise ValueError("forces_n must be finite")
        self._wire.ext[: f.shape[0]] = f

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, np.ndarray]:
        """A copy of everything a step carries from one action to the next (node positions,
        contact forces and multipliers, friction stick points and normals, inserted length and
        base rotation), for :meth:`set_state`."""
        return {name: arr.copy() for name, arr in zip(_STATE_ARRAYS, self._st, strict=True)}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore a :meth:`state` of this wire: the same actions then give the same results.

        Raises:
            ValueError: ``state`` is not a snapshot of a wire of this length.
        """
        pairs = list(zip(_STATE_ARRAYS, self._st, strict=True))
        for name, arr in pairs:
            value = state.get(name) if isinstance(state, dict) else None
            if not isinstance(value, np.ndarray) or value.shape != arr.shape:
                raise ValueError(f"state is not a Guidewire.state() of this wire ({name!r})")
        for name, arr in pairs:
            arr[...] = state[name]

    @property
    def n_free(self) -> int:
        """Number of free (inserted) nodes."""
        return _k.n_free(self._st.scal[0], self.config.segment_length_mm)

    @property
    def sheath_position_mm(self) -> np.ndarray:
        """(3,) the sheath point the wire is fed from (a copy)."""
        return self._wire.p0.copy()

    @property
    def nodes_mm(self) -> np.ndarray:
        """(n, 3) wire polyline from the sheath point to the tip (a copy)."""
        nf = self.n_free
        return np.vstack([self._wire.p0[None, :], self._st.pos[nf - 1 :: -1]])

    @property
    def tip_mm(self) -> np.ndarray:
        """(3,) tip position."""
        return self._st.pos[0].copy()

    @property
    def tip_direction(self) -> np.ndarray:
        """(3,) unit direction of the distal segment."""
        d = self._st.pos[0] - self._st.pos[1]
        return d / np.linalg.norm(d)

    @property
    def inserted_mm(self) -> float:
        """Inserted wire length (mm)."""
        return float(self._st.scal[0])

    @property
    def rotation_deg(self) -> float:
        """Accumulated base rotation (deg)."""
        return math.degrees(float(self._st.scal[1]))

    @property
    def contact_forces_n(self) -> np.ndarray:
        """(n,) converged wall normal force per free node (N), sheath to tip, as held for
        the friction of the next increment."""
        nf = self.n_free
        return self._st.lam[nf - 1 :: -1].copy()

    @property
    def axial_force_n(self) -> float:
        """Axial force in the wire at the sheath (N): positive in tension (pulling), negative
        in compression (pushing)."""
        nf = self.n_free
        e = self._st.pos[nf - 1] - self._st.pos[nf]
        return float(
            self.config.axial_stiffness_n_per_mm
            * (np.linalg.norm(e) - self.config.segment_length_mm)
        )

    @property
    def base_direction(self) -> np.ndarray:
        """(3,) insertion direction at the sheath."""
        return self._wire.d0.copy()

    @property
    def tip_bend_direction(self) -> np.ndarray:
        """(3,) unit director the tip bends toward at the sheath (carries the base rotation)."""
        return _e.rotate_about(self._wire.uref, -self._wire.d0, self._st.scal[1])
