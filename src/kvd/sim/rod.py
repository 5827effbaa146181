"""Fast quasi-static guidewire: a discrete elastic rod in a lumen SDF, with Coulomb friction.

Model
-----
Guidewire motion on the bench is slow, so inertia is dropped and every small increment of the
base motion is solved for static equilibrium. The wire is a polyline of nodes ``L`` mm apart
(default 2 mm), indexed from the distal tip so a node is a material point. Its energy is

* bending, the discrete elastic rod of Bergou et al. 2008 ("Discrete elastic rods", SIGGRAPH):
  ``sum_k EI_k / (2 L) |kb_k - c_k|^2`` with the curvature binormal
  ``kb_k = 2 e_in x e_out / (|e_in||e_out| + e_in . e_out)``; a stiff shaft and a ~100x softer
  distal tip whose rest curvature ``c_k`` makes the angled tip (45 deg over 12 mm by default);
* axial stretch, a stiff penalty ``ks / 2 (|e| - L)^2`` (near-inextensible segments);
* wall contact through the lumen SDF (negative inside): ``kc / 2 max(0, phi + a)^2`` for the
  wire radius ``a``;
* Coulomb friction as an implicit, lagged tangential spring (the lagged friction of IPC,
  Li et al. 2020): the normal force of each node is taken from the end of the previous
  increment and held fixed; with the tangential slip ``u = (I - n n^T)(x - x0)`` since the
  increment began, the force is ``-w u`` with ``w = mu lambda / |u|`` beyond a smoothing
  length ``eps_v`` (so it never exceeds ``mu lambda``) and a C1 ramp below it.

Torsion: full torque transmission is assumed (a torsionally rigid wire without torsional wall
friction). The material frame is then the twist-free (Bishop) frame parallel-transported from
the sheath, turned by the base rotation; the rest curvature of the tip lies in the plane of
that transported director, so turning the base turns the plane of the tip curve. At zero
rotation the tip bends toward ``RodConfig.reference_axis`` (projected normal to the insertion
direction); a positive rotation is counter-clockwise seen from the proximal end.

Insertion: the sheath is a fixed access point and direction. Pushing feeds wire in and
pulling withdraws it; the inserted length is tracked and clamped to
``[min_inserted_mm, max_inserted_mm]``. Nodes inside the sheath lie on the sheath line and are
fixed (a clamped base). Before each translation increment a follow-the-leader predictor slides
every node along the current shape; the tip extrapolates along its direction.

Solver (per increment of at most 1.5 mm / 15 deg by default): damped Gauss-Newton with a
direct banded Cholesky solve (block bandwidth 2, O(N)), a trust region on the largest node
move and a few clean-up passes (restore segment lengths keeping edge directions, project
penetrating nodes back along the SDF gradient), in the spirit of the direct position-based
solver of Deul et al. 2018 ("Direct position-based solver for stiff rods", Computer Graphics
Forum). The contact Hessian ``kc n n^T`` is added for nodes within a look-ahead distance of the
wall (0.2 mm) even before they touch; without it the solve does not converge at the tip. The
rest curvatures are recomputed from the current iterate every iteration (lagged frame), and
their derivative with respect to their own edge (``c`` turns with the edge it sits on) is kept
in the Jacobian, so a rigid turn of the curved tip is not mistaken for bending.

Only a tiny Levenberg damping is used (1e-7 N/mm): the long shaft's softest bending modes
have stiffnesses of ~1e-3 N/mm, and a damping of 1e-4 N/mm made Gauss-Newton converge only
linearly even in free space. When a node still penetrates the wall by more than
``extra_iteration_penetration_mm`` after ``max_iterations``, up to ``extra_iterations`` more are
run, because its penalty force becomes the next increment's friction load.

Stalls: when an increment would need more axial force at the sheath than the drive can give
(``max_push_force_n``; a friction drive slips), or would jam (penetration or segment strain
past the stall limits), it is undone and retried at half size down to ``min_increment_mm``;
then the rest of the translation is dropped and ``RodStepResult.stalled`` is set.

Limitations: no self-contact (a prolapsed tip may pass through the shaft); no torsional
compliance or whip; friction lags one increment for a newly touching node; in contact the
default 3 iterations leave the solve unconverged by up to a few 0.1 mm on hard increments (the
clean-up then keeps penetration <= ``penetration_tolerance_mm``; segment strain stays < 0.1%
at p99, worst seen ~1% over random actions on 12 random phantoms).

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
        soft_tip_length_mm: Length of the soft distal section.
        stiffness_transition_mm: Length over which EI grows (geometrically) to the shaft's.
        tip_angle_deg: Rest angle of the angled tip.
        tip_curve_length_mm: Distal length over which the tip angle is spread evenly.
        axial_stiffness_n_per_mm: Segment stretch penalty ks.
        contact_stiffness_n_per_mm: Wall penalty kc.
        friction_coefficient: Coulomb mu (wire on silicone: 0.05-0.1).
        friction_smoothing_mm: Slip below which friction ramps up (static-friction stand-in).
        contact_lookahead_mm: Distance to the wall within which the contact Hessian is added.
        trust_region_mm: Largest node move of one Gauss-Newton step.
        tolerance_mm: Gauss-Newton stops when the largest node move falls below this.
        damping_n_per_mm: Levenberg damping added to the diagonal.
        max_iterations: Gauss-Newton iterations per increment.
        extra_iterations: Further iterations allowed while a node penetrates the wall by more
            than ``extra_iteration_penetration_mm`` (its penalty force would otherwise become
            a spurious friction load in the next increment).
        extra_iteration_penetration_mm: Penetration that asks for extra iterations.
        line_search_steps: Halvings of a Gauss-Newton step tried until the increment's
            potential decreases (0: always take the full step).
        translation_increment_mm: Largest translation increment.
        rotation_increment_deg: Largest rotation increment.
        min_increment_mm: Smallest translation increment tried before a stall is declared.
        max_push_force_n: Largest axial force the drive transmits before it slips.
        stall_penetration_mm: Wall penetration (beyond the wire radius) that counts as a jam.
        stall_strain: Segment strain (fraction) that counts as a jam.
        cleanup_passes: Length/wall clean-up passes after each increment.
        penetration_tolerance_mm: Penetration the clean-up leaves alone (keeps contact forces).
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
    soft_tip_length_mm: float = 20.0
    stiffness_transition_mm: float = 10.0
    tip_angle_deg: float = 45.0
    tip_curve_length_mm: float = 12.0
    axial_stiffness_n_per_mm: float = 1.0e4
    contact_stiffness_n_per_mm: float = 100.0
    friction_coefficient: float = 0.08
    friction_smoothing_mm: float = 0.02
    contact_lookahead_mm: float = 0.2
    trust_region_mm: float = 1.0
    tolerance_mm: float = 1.0e-3
    damping_n_per_mm: float = 1.0e-7
    max_iterations: int = 3
    extra_iterations: int = 6
    extra_iteration_penetration_mm: float = 0.03
    line_search_steps: int = 0
    translation_increment_mm: float = 1.5
    rotation_increment_deg: float = 15.0
    min_increment_mm: float = 0.125
    max_push_force_n: float = 2.0
    stall_penetration_mm: float = 0.25
    stall_strain: float = 0.03
    cleanup_passes: int = 3
    penetration_tolerance_mm: float = 0.02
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
            "contact_lookahead_mm": (0.0, 2.0),
            "trust_region_mm": (0.01, 10.0),
            "tolerance_mm": (1e-8, 1.0),
            "damping_n_per_mm": (0.0, 1e3),
            "max_iterations": (1, 100),
            "extra_iterations": (0, 100),
            "extra_iteration_penetration_mm": (0.0, 10.0),
            "line_search_steps": (0, 20),
            "translation_increment_mm": (0.01, 10.0),
            "rotation_increment_deg": (0.1, 90.0),
            "min_increment_mm": (1e-4, 10.0),
            "max_push_force_n": (1e-3, 1e4),
            "stall_penetration_mm": (1e-3, 10.0),
            "stall_strain": (1e-4, 1.0),
            "cleanup_passes": (0, 20),
            "penetration_tolerance_mm": (0.0, 1.0),
            "min_inserted_mm": (0.1, 1e4),
            "max_inserted_mm": (1.0, 1e4),
            "initial_inserted_mm": (0.1, 1e4),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"RodConfig.{name} must be in [{lo}, {hi}], got {value!r}")
        for name in ("max_iterations", "extra_iterations", "line_search_steps", "cleanup_passes"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(
                    f"RodConfig.{name} must be an integer, got {getattr(self, name)!r}"
                )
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
    """What one ``Guidewire.step`` did.

    Attributes:
        translation_mm: Translation executed at the base (less than asked when stalled/clamped).
        rotation_deg: Rotation executed at the base (always all of it: full torque transmission).
        tip_advance_mm: Tip displacement projected on the tip direction before the step.
        stalled: The wire jammed (drive slip, blocked tip) and part of the push/pull was dropped.
        max_penetration_mm: Largest wall penetration beyond the wire radius after any increment.
        max_stretch: Largest segment strain |l / L - 1| after any increment (fraction).
        n_increments: Increments solved (including retried ones).
        clamped: The inserted length hit ``min_inserted_mm`` or ``max_inserted_mm``.
        iterations: Gauss-Newton iterations over all increments.
        nonfinite: Increments whose solve gave non-finite values (undone); should be 0.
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


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not (math.isfinite(n) and n > 1e-12):
        raise ValueError(f"{name} must be a finite nonzero 3-vector, got {v!r}")
    return v / n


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
        self._sdf_v = sdf.values
        self._sdf_o = np.ascontiguousarray(sdf.origin_mm, dtype=np.float64)
        self._sdf_inv = float(sdf.inv_spacing)
        self._p0 = np.asarray(start_position_mm, dtype=np.float64).reshape(3).copy()
        if not np.all(np.isfinite(self._p0)):
            raise ValueError(f"start_position_mm must be finite, got {self._p0!r}")
        self._d0 = _unit(start_direction, "start_direction")
        ref = np.asarray(cfg.reference_axis, dtype=np.float64)
        ref = ref - ref.dot(self._d0) * self._d0
        if np.linalg.norm(ref) < 1e-6:  # reference along the insertion axis: fall back to z
            ref = np.array([0.0, 0.0, 1.0]) - self._d0[2] * self._d0
        self._uref = ref / np.linalg.norm(ref)
        seg = cfg.segment_length_mm
        cap = int(math.ceil(cfg.max_inserted_mm / seg)) + 6
        self._pos = np.zeros((cap, 3))
        self._lam = np.zeros(cap)
        self._x0 = np.zeros((cap, 3))
        self._bk_lam = np.zeros(cap)
        self._cvec = np.zeros((cap, 3))
        self._mvec = np.zeros((cap, 3))
        self._hb = np.zeros((3 * cap, 9))
        self._grad = np.zeros(3 * cap)
        self._phi = np.zeros(cap)
        self._nrm = np.zeros((cap, 3))
        self._scal = np.zeros(2)  # inserted length (mm), base rotation (rad)
        self._out = np.zeros(_k.N_OUT)
        self._kbw, self._rest_kb, self._rest_turn = self._material_profile(cap)
        self._prm = self._pack_params()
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
        prm[_e.P_LOOK] = cfg.contact_lookahead_mm
        prm[_e.P_TRUST] = cfg.trust_region_mm
        prm[_e.P_TOL] = cfg.tolerance_mm
        prm[_e.P_DAMP] = cfg.damping_n_per_mm
        prm[_e.P_ITERS] = cfg.max_iterations
        prm[_e.P_TINC] = cfg.translation_increment_mm
        prm[_e.P_RINC] = math.radians(cfg.rotation_increment_deg)
        prm[_e.P_MININC] = cfg.min_increment_mm
        prm[_e.P_FPUSH] = cfg.max_push_force_n
        prm[_e.P_PENSTALL] = cfg.stall_penetration_mm
        prm[_e.P_CLEAN] = cfg.cleanup_passes
        prm[_e.P_PENTOL] = cfg.penetration_tolerance_mm
        prm[_e.P_MINLEN] = cfg.min_inserted_mm
        prm[_e.P_MAXLEN] = cfg.max_inserted_mm
        prm[_e.P_STRSTALL] = cfg.stall_strain
        prm[_e.P_EXTRA] = cfg.extra_iterations
        prm[_e.P_PENEXTRA] = cfg.extra_iteration_penetration_mm
        prm[_e.P_LSEARCH] = cfg.line_search_steps
        return prm

    def reset(self, rotation_deg: float = 0.0, inserted_mm: float | None = None) -> None:
        """Straight shaft out of the sheath with the tip curved in the plane set by the rotation.

        The wire is laid out at ``min(inserted_mm, initial_inserted_mm)`` and settled against the
        wall; any further length is then fed in through the solver (so it follows the lumen).
        If that push stalls, ``inserted_mm`` ends shorter than asked.
        """
        cfg = self.config
        want = cfg.initial_inserted_mm if inserted_mm is None else float(inserted_mm)
        if not math.isfinite(want):
            raise ValueError(f"inserted_mm must be finite, got {inserted_mm!r}")
        want = min(max(want, cfg.min_inserted_mm), cfg.max_inserted_mm)
        first = min(want, cfg.initial_inserted_mm)
        seg = cfg.segment_length_mm
        self._scal[0] = first
        self._scal[1] = math.radians(float(rotation_deg))
        self._lam[:] = 0.0
        nf = _k.n_free(first, seg)
        _k.place_sheath_nodes(self._pos, first, seg, self._p0, self._d0, nf)
        u0 = _e.rotate_about(self._uref, -self._d0, self._scal[1])
        t = self._d0.copy()
        m = u0.copy()
        for k in range(nf - 1, -1, -1):
            phi = self._rest_turn[k + 1]
            t, m = math.cos(phi) * t + math.sin(phi) * m, -math.sin(phi) * t + math.cos(phi) * m
            self._pos[k] = self._pos[k + 1] + seg * t
        _k.settle_kernel(
            self._pos, nf, self._x0, self._lam, self._cvec, self._mvec, self._kbw, self._rest_kb, self._d0,
            u0, self._prm, self._sdf_v, self._sdf_o, self._sdf_inv, self._hb, self._grad,
            self._phi, self._nrm, 30,
        )  # fmt: skip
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
        out = self._out
        _k.step_kernel(
            self._pos, self._lam, self._x0, self._bk_lam, self._cvec, self._mvec, self._kbw, self._rest_kb,
            self._scal, self._p0, self._d0, self._uref, self._prm, self._sdf_v, self._sdf_o,
            self._sdf_inv, self._hb, self._grad, self._phi, self._nrm, t, math.radians(r), out,
        )  # fmt: skip
        return RodStepResult(
            translation_mm=float(out[_k.O_TRANS]),
            rotation_deg=math.degrees(float(out[_k.O_ROT])),
            tip_advance_mm=float(np.dot(self.tip_mm - tip0, dir0)),
            stalled=bool(out[_k.O_STALL]),
            max_penetration_mm=max(0.0, float(out[_k.O_PEN])),
            max_stretch=float(out[_k.O_STRETCH]),
            n_increments=int(out[_k.O_NINC]),
            clamped=bool(out[_k.O_CLAMP]),
            iterations=int(out[_k.O_ITERS]),
            nonfinite=int(out[_k.O_NONFINITE]),
        )

    # ------------------------------------------------------------------ state
    @property
    def n_free(self) -> int:
        """Number of free (inserted) nodes."""
        return _k.n_free(self._scal[0], self.config.segment_length_mm)

    @property
    def nodes_mm(self) -> np.ndarray:
        """(n, 3) wire polyline from the sheath point to the tip (a copy)."""
        nf = self.n_free
        return np.vstack([self._p0[None, :], self._pos[nf - 1 :: -1]])

    @property
    def tip_mm(self) -> np.ndarray:
        """(3,) tip position."""
        return self._pos[0].copy()

    @property
    def tip_direction(self) -> np.ndarray:
        """(3,) unit direction of the distal segment."""
        d = self._pos[0] - self._pos[1]
        return d / np.linalg.norm(d)

    @property
    def inserted_mm(self) -> float:
        """Inserted wire length (mm)."""
        return float(self._scal[0])

    @property
    def rotation_deg(self) -> float:
        """Accumulated base rotation (deg)."""
        return math.degrees(float(self._scal[1]))

    @property
    def contact_forces_n(self) -> np.ndarray:
        """(n,) wall normal force per node (N), sheath to tip, as held for friction."""
        nf = self.n_free
        return self._lam[nf - 1 :: -1].copy()

    @property
    def base_direction(self) -> np.ndarray:
        """(3,) insertion direction at the sheath."""
        return self._d0.copy()

    @property
    def tip_bend_direction(self) -> np.ndarray:
        """(3,) unit director the tip bends toward at the sheath (carries the base rotation)."""
        return _e.rotate_about(self._uref, -self._d0, self._scal[1])
