"""Energy, gradient and banded Newton system of the guidewire (numba; see ``kvd.sim.rod``).

Node arrays are indexed by *material* index from the distal tip: node ``k`` sits ``k * L`` mm
of wire behind the tip, so a node keeps its index (its rest curvature, its friction state)
while the wire is fed in or pulled back. Nodes ``0 .. nf-1`` are free (outside the sheath);
nodes ``nf, nf+1, ...`` lie on the sheath line and are fixed.

Everything here is hand-written numba because it runs millions of times inside RL rollouts and
the banded systems are tiny (bandwidth 8): calling LAPACK per increment from Python would cost
more in call overhead than the whole solve.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from kvd.phantom.sdf import sdf_lookup, sdf_lookup_smooth
from kvd.sim import _numba_cache

# Before any kernel here or in _rod_kernels is called: their caches inline code of other files.
_numba_cache.check()

# No 'nnan'/'ninf': the solver checks for non-finite steps and must keep those checks. No
# 'reassoc' either: vectorised reductions then depend on array alignment, and results differed
# between processes (a determinism bug seen in the tests).
_FM = {"nsz", "contract"}
_jit = numba.njit(cache=True, nogil=True, fastmath=_FM)

# Indices into the packed parameter vector (kept in sync with rod.py ``_pack_params``).
P_SEG = 0  # segment length L (mm)
P_RADIUS = 1  # wire radius (mm)
P_KS = 2  # axial stiffness (N/mm)
P_KC = 3  # contact stiffness: the augmented-Lagrangian penalty (N/mm)
P_MU = 4  # Coulomb friction coefficient
P_EPSV = 5  # friction smoothing length (mm)
P_OUTER = 6  # multiplier updates per increment at most
P_TRUST = 7  # trust region: largest node move per Newton step (mm)
P_TOL = 8  # convergence: largest node move of the last step (mm)
P_DAMP = 9  # smallest Levenberg-Marquardt damping (N/mm)
P_ITERS = 10  # Newton iterations per increment at most
P_TINC = 11  # translation increment (mm)
P_RINC = 12  # rotation increment (rad)
P_MININC = 13  # smallest translation increment tried before stalling (mm)
P_FPUSH = 14  # largest axial force at the sheath before the drive slips (N)
P_PENSTALL = 15  # penetration that counts as a jam (mm)
P_TOLF = 16  # convergence: largest residual force on a node (N)
P_PENTOL = 17  # convergence: largest wall penetration (mm)
P_MINLEN = 18  # minimum inserted length (mm)
P_MAXLEN = 19  # maximum inserted length (mm)
P_STRSTALL = 20  # segment strain that counts as a jam (fraction)
P_SELF = 21  # self-contact on (1) / off (0)
P_SELFSKIP = 22  # segments this close along the wire never self-collide
P_GEOC = 23  # compressive geometric stiffness of the axial springs on (1) / off (0)
P_LMTRIES = 24  # factorisations per Newton iteration at most (Levenberg-Marquardt retries)
P_KSELF = 25  # self-contact stiffness (N/mm)
P_TIPN = 26  # nodes of the rigidly predicted distal tip
P_CURVI = 27  # curvilinear (length-keeping) Newton update on (1) / off (0)
P_CURVIMIN = 28  # steps (mm) below which the plain update is used
P_TINCFREE = 29  # translation increment while the wire is clear of the wall (mm)
P_RINCFREE = 30  # rotation increment while the wire is clear of the wall (rad)
N_PARAMS = 31


class Lumen(NamedTuple):
    """The lumen SDF as the kernels read it (``kvd.phantom.sdf.SDFGrid``, negative inside)."""

    values: np.ndarray  # (nx, ny, nz) float32 distances (mm)
    origin: np.ndarray  # (3,) position of voxel (0, 0, 0) (mm)
    inv_spacing: float  # 1 / voxel size (1/mm)


class Wire(NamedTuple):
    """What the kernels read and never write: the wire, its loads, the sheath and the lumen."""

    prm: np.ndarray  # (N_PARAMS,) parameters, indexed by the P_* constants
    kbw: np.ndarray  # (cap,) bending weight EI / L per vertex (N mm)
    rest_kb: np.ndarray  # (cap,) rest curvature |kb| per vertex
    ext: np.ndarray  # (cap, 3) external force per node (N)
    p0: np.ndarray  # (3,) sheath point (mm)
    d0: np.ndarray  # (3,) unit insertion direction
    uref: np.ndarray  # (3,) unit director the tip bends toward at zero rotation
    lumen: Lumen


class State(NamedTuple):
    """What one action carries to the next (``Guidewire.state``), per node by material index."""

    pos: np.ndarray  # (cap, 3) node positions (mm)
    lam: np.ndarray  # (cap,) converged wall normal force of the last increment (N)
    mult: np.ndarray  # (cap,) contact multipliers (N)
    anchor: np.ndarray  # (cap, 3) friction stick points (mm)
    nlag: np.ndarray  # (cap, 3) wall normal at the stick point
    scal: np.ndarray  # (2,) inserted length (mm), base rotation (rad)


class Work(NamedTuple):
    """Scratch space of the kernels (what a call leaves in it is not part of the wire's state)."""

    hb: np.ndarray  # (3 cap, 9) Newton matrix, lower band; its Cholesky factor after a solve
    hb0: np.ndarray  # (3 cap, 9) copy of ``hb`` for damping retries
    grad: np.ndarray  # (3 cap,) gradient; the Newton step after a solve
    g0: np.ndarray  # (3 cap,) copy of ``grad``
    phi: np.ndarray  # (cap,) wall distance per node (mm)
    nrm: np.ndarray  # (cap, 3) unit wall normal per node
    act: np.ndarray  # (cap,) contact in the Newton model: 2 loaded, 1 activated, 0 free
    cvec: np.ndarray  # (cap, 3) rest curvature binormals
    mvec: np.ndarray  # (cap, 3) transported directors
    pairs: np.ndarray  # (max pairs, 2) int64 segment pairs tracked for self-contact
    trial: np.ndarray  # (cap, 3) trial positions of a Newton step (mm)
    saved: State  # the nodes' state before an increment, for an undo


#: Nodes whose trilinear wall distance is below this (mm, beyond the wire radius) are far from
#: the wall: cheap lookup, no contact. Covers a held contact force of up to kc * 0.25 mm.
_FAR_MARGIN_MM = 0.25
#: Width (N) over which the contact force max(0, t) is smoothed (C2) around t = 0.
_SMOOTH_N = 0.1
#: Distance (mm) before a node would take wall load within which, pushed toward the wall, it
#: is modelled in the Newton step as in contact (semi-smooth Newton on the contact condition).
_ACTIVATION_MM = 0.0
#: Broad phase of the self-contact: chunks of this many consecutive segments.
_CHUNK = 4


@_jit
def rotate_about(v, axis, angle):
    """Rodrigues rotation of ``v`` about the unit ``axis`` by ``angle`` (rad, right-handed)."""
    c = math.cos(angle)
    s = math.sin(angle)
    d = v[0] * axis[0] + v[1] * axis[1] + v[2] * axis[2]
    out = np.empty(3)
    out[0] = v[0] * c + (axis[1] * v[2] - axis[2] * v[1]) * s + axis[0] * d * (1.0 - c)
    out[1] = v[1] * c + (axis[2] * v[0] - axis[0] * v[2]) * s + axis[1] * d * (1.0 - c)
    out[2] = v[2] * c + (axis[0] * v[1] - axis[1] * v[0]) * s + axis[2] * d * (1.0 - c)
    return out


@_jit
def rest_curvature(pos, nf, u0, wire, work):
    """World-frame rest curvature binormals ``c_k`` from a parallel-transported director.

    The director starts as ``u0`` on the sheath edge (it carries the base rotation) and is
    transported edge by edge toward the tip (Bishop frame: zero twist, i.e. full torque
    transmission). The tip's rest shape turns toward the director, so ``c_k = |c| t_in x m1``.
    Writes ``work.cvec`` (c_k) and ``work.mvec`` (the director on edge k).
    """
    d0 = wire.d0
    rest_kb = wire.rest_kb
    out_c = work.cvec
    out_m = work.mvec
    tx, ty, tz = d0[0], d0[1], d0[2]
    mx, my, mz = u0[0], u0[1], u0[2]
    for k in range(nf, 0, -1):
        # Edge k runs from node k+1 to node k; vertex k joins edge k (in) and edge k-1 (out).
        ex = pos[k, 0] - pos[k + 1, 0]
        ey = pos[k, 1] - pos[k + 1, 1]
        ez = pos[k, 2] - pos[k + 1, 2]
        inv = 1.0 / math.sqrt(ex * ex + ey * ey + ez * ez)
        ex *= inv
        ey *= inv
        ez *= inv
        # Parallel transport m from the previous edge tangent t to e.
        cth = tx * ex + ty * ey + tz * ez
        wx = ty * ez - tz * ey
        wy = tz * ex - tx * ez
        wz = tx * ey - ty * ex
        wm = wx * mx + wy * my + wz * mz
        f = wm / (1.0 + cth) if cth > -0.999999 else 0.0
        nx = mx * cth + (wy * mz - wz * my) + wx * f
        ny = my * cth + (wz * mx - wx * mz) + wy * f
        nz = mz * cth + (wx * my - wy * mx) + wz * f
        # Re-orthonormalise against round-off drift.
        d = nx * ex + ny * ey + nz * ez
        nx -= d * ex
        ny -= d * ey
        nz -= d * ez
        inv = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz + 1e-300)
        mx, my, mz = nx * inv, ny * inv, nz * inv
        tx, ty, tz = ex, ey, ez
        out_m[k, 0] = mx
        out_m[k, 1] = my
        out_m[k, 2] = mz
        r = rest_kb[k]
        out_c[k, 0] = r * (ty * mz - tz * my)
        out_c[k, 1] = r * (tz * mx - tx * mz)
        out_c[k, 2] = r * (tx * my - ty * mx)


@_jit
def _add_block(hb, ka, kb, m, w):
    """Add ``w * m`` (3x3) to the Hessian block (ka, kb) in lower band storage."""
    for i in range(3):
        p = 3 * ka + i
        for j in range(3):
            q = 3 * kb + j
            if p >= q:
                hb[p, p - q] += w * m[i, j]


@_jit
def _kb_jacobian(e_in, e_out, jac, kb, gi, go, amat, bmat):
    """Discrete curvature binormal kb = 2 e_in x e_out / (|e_in||e_out| + e_in.e_out).

    Fills ``kb`` (3,) and ``jac`` (3, 3, 3) with d kb / d x for the nodes (k+1, k, k-1); the
    other arrays are scratch space (no allocation in the innermost loop).
    """
    li = math.sqrt(e_in[0] ** 2 + e_in[1] ** 2 + e_in[2] ** 2)
    lo = math.sqrt(e_out[0] ** 2 + e_out[1] ** 2 + e_out[2] ** 2)
    dot = e_in[0] * e_out[0] + e_in[1] * e_out[1] + e_in[2] * e_out[2]
    den = li * lo + dot
    if den < 1e-9 * li * lo:
        den = 1e-9 * li * lo  # fully folded back: keep finite, the trust region handles it
    inv = 1.0 / den
    kb[0] = 2.0 * (e_in[1] * e_out[2] - e_in[2] * e_out[1]) * inv
    kb[1] = 2.0 * (e_in[2] * e_out[0] - e_in[0] * e_out[2]) * inv
    kb[2] = 2.0 * (e_in[0] * e_out[1] - e_in[1] * e_out[0]) * inv
    for a in range(3):
        gi[a] = lo * e_in[a] / li + e_out[a]
        go[a] = li * e_out[a] / lo + e_in[a]
    # A = d kb / d e_in = (-2 [e_out]x - kb gi^T) / den ; B = d kb / d e_out = (2 [e_in]x - kb go^T) / den
    for i in range(3):
        for j in range(3):
            amat[i, j] = -kb[i] * gi[j]
            bmat[i, j] = -kb[i] * go[j]
    amat[0, 1] += 2.0 * e_out[2]
    amat[0, 2] -= 2.0 * e_out[1]
    amat[1, 0] -= 2.0 * e_out[2]
    amat[1, 2] += 2.0 * e_out[0]
    amat[2, 0] += 2.0 * e_out[1]
    amat[2, 1] -= 2.0 * e_out[0]
    bmat[0, 1] -= 2.0 * e_in[2]
    bmat[0, 2] += 2.0 * e_in[1]
    bmat[1, 0] += 2.0 * e_in[2]
    bmat[1, 2] -= 2.0 * e_in[0]
    bmat[2, 0] -= 2.0 * e_in[1]
    bmat[2, 1] += 2.0 * e_in[0]
    for i in range(3):
        for j in range(3):
            a = amat[i, j] * inv
            b = bmat[i, j] * inv
            jac[0, i, j] = -a  # node k+1: e_in = x_k - x_{k+1}
            jac[1, i, j] = a - b  # node k
            jac[2, i, j] = b  # node k-1: e_out = x_{k-1} - x_k


@_jit
def wall(pos, k, rad, lumen, out):
    """Wall distance of node ``k``: ``out`` = (phi, gradient (3), Hessian xx yy zz xy xz yz).

    Nodes clearly away from the wall (more than ``_FAR_MARGIN_MM`` beyond the wire radius
    ``rad`` off it) get the cheap trilinear value and a zero Hessian; the others the C1
    B-spline lookup, which the Newton solve needs (continuous normal, wall curvature).
    Returns True for a near-wall node.
    """
    x, y, z = pos[k, 0], pos[k, 1], pos[k, 2]
    sdf_v, sdf_o, sdf_inv = lumen
    ph, gx, gy, gz = sdf_lookup(sdf_v, sdf_o, sdf_inv, x, y, z)
    if ph + rad < -_FAR_MARGIN_MM:
        out[0] = ph
        out[1] = gx
        out[2] = gy
        out[3] = gz
        for i in range(4, 10):
            out[i] = 0.0
        return False
    r = sdf_lookup_smooth(sdf_v, sdf_o, sdf_inv, x, y, z)
    for i in range(10):
        out[i] = r[i]
    return True


@_jit
def contact_law(gap, mult, kc):
    """Augmented-Lagrangian wall contact of one node: (energy, normal force, stiffness).

    ``gap`` is the wall penetration beyond the wire radius (mm, > 0 in the wall) and ``mult``
    the multiplier estimate (N), the node's contact force at the end of the previous
    increment. The force is ``max(0, mult + kc * gap)``: a node that keeps its load stays on
    the wall with no penetration, so the force does not depend on ``kc``, and ``kc`` only sets
    how fast a change of load is absorbed (Bertsekas, "Constrained optimization and Lagrange
    multiplier methods", 1982, ch. 3; the multiplier is updated within the increment while
    the penetration exceeds its tolerance).
    """
    t = mult + kc * gap
    w = _SMOOTH_N
    if t <= -w:
        return 0.0, 0.0, 0.0
    if t < w:
        q = t + w
        return q * q * q / (12.0 * w * kc), q * q / (4.0 * w), kc * q / (2.0 * w)
    return (2.0 * w * w / 3.0 + 0.5 * (t * t - w * w)) / kc, t, kc


@_jit
def _psd_curvature(w, m, force):
    """``m`` = ``force`` times the PSD part of the SDF Hessian ``w[4:10]`` in the wall's
    tangent plane (3x3).

    Concave walls (inside a tube) curve toward the node and stiffen its sliding; convex lips
    would make the block indefinite, so negative curvatures are dropped (projected Newton).
    The Hessian of a distance field has the normal as a null direction, so only its
    tangential 2x2 part is kept, whose eigen-decomposition has a closed form.
    """
    gx, gy, gz = w[1], w[2], w[3]
    gn = math.sqrt(gx * gx + gy * gy + gz * gz) + 1e-12
    nx, ny, nz = gx / gn, gy / gn, gz / gn
    # Tangent basis (a, b) of the plane normal to n.
    if abs(nx) < 0.9:
        ax, ay, az = 0.0, -nz, ny  # (1, 0, 0) x n
    else:
        ax, ay, az = nz, 0.0, -nx  # (0, 1, 0) x n
    an = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / an, ay / an, az / an
    bx = ny * az - nz * ay
    by = nz * ax - nx * az
    bz = nx * ay - ny * ax
    hxx, hyy, hzz, hxy, hxz, hyz = w[4], w[5], w[6], w[7], w[8], w[9]
    hax = hxx * ax + hxy * ay + hxz * az
    hay = hxy * ax + hyy * ay + hyz * az
    haz = hxz * ax + hyz * ay + hzz * az
    hbx = hxx * bx + hxy * by + hxz * bz
    hby = hxy * bx + hyy * by + hyz * bz
    hbz = hxz * bx + hyz * by + hzz * bz
    p = ax * hax + ay * hay + az * haz
    q = ax * hbx + ay * hby + az * hbz
    r = bx * hbx + by * hby + bz * hbz
    # Eigenvalues of [[p, q], [q, r]] and the unit eigenvector (c, s) of the first.
    mean = 0.5 * (p + r)
    rad = math.sqrt(0.25 * (p - r) ** 2 + q * q)
    l1 = max(mean + rad, 0.0)
    l2 = max(mean - rad, 0.0)
    ang = 0.5 * math.atan2(2.0 * q, p - r)
    c = math.cos(ang)
    s = math.sin(ang)
    v1 = (c * ax + s * bx, c * ay + s * by, c * az + s * bz)
    v2 = (-s * ax + c * bx, -s * ay + c * by, -s * az + c * bz)
    for i in range(3):
        for j in range(3):
            m[i, j] = force * (l1 * v1[i] * v1[j] + l2 * v2[i] * v2[j])


@_jit
def segment_distance(pos, i, j):
    """Closest points of wire segments ``i`` (nodes i, i+1) and ``j``: (distance, s, t), with
    s and t running from 0 to 1 along each (after Ericson, "Real-Time Collision Detection",
    2005, 5.1.9; scalar code: it runs inside the Newton loop)."""
    d10 = pos[i + 1, 0] - pos[i, 0]
    d11 = pos[i + 1, 1] - pos[i, 1]
    d12 = pos[i + 1, 2] - pos[i, 2]
    d20 = pos[j + 1, 0] - pos[j, 0]
    d21 = pos[j + 1, 1] - pos[j, 1]
    d22 = pos[j + 1, 2] - pos[j, 2]
    r0 = pos[i, 0] - pos[j, 0]
    r1 = pos[i, 1] - pos[j, 1]
    r2 = pos[i, 2] - pos[j, 2]
    a = d10 * d10 + d11 * d11 + d12 * d12
    e = d20 * d20 + d21 * d21 + d22 * d22
    f = d20 * r0 + d21 * r1 + d22 * r2
    c = d10 * r0 + d11 * r1 + d12 * r2
    b = d10 * d20 + d11 * d21 + d12 * d22
    den = a * e - b * b
    s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-12 else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t = 0.0
        s = min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t = 1.0
        s = min(max((b - c) / a, 0.0), 1.0)
    x0 = r0 + s * d10 - t * d20
    x1 = r1 + s * d11 - t * d21
    x2 = r2 + s * d12 - t * d22
    return math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), s, t


@_jit
def self_pairs(pos, nf, prm, margin, pairs):
    """Broad phase of the self-contact: segment pairs that may touch within ``margin`` (mm).

    Bounding spheres of chunks of consecutive segments, then the exact segment distance. Writes
    ``(i, j)`` rows into ``pairs`` and returns their number (segments ``i`` = nodes i..i+1).
    """
    skip = int(prm[P_SELFSKIP])
    reach = 2.0 * prm[P_RADIUS] + margin
    nseg = nf  # free segments 0 .. nf-1 (segment nf-1 ends on the sheath)
    nch = (nseg + _CHUNK - 1) // _CHUNK
    cen = np.zeros((nch, 3))
    rad = np.zeros(nch)
    for c in range(nch):
        lo = c * _CHUNK
        hi = min(lo + _CHUNK, nseg)  # nodes lo .. hi
        for a in range(3):
            s = 0.0
            for k in range(lo, hi + 1):
                s += pos[k, a]
            cen[c, a] = s / (hi + 1 - lo)
        r = 0.0
        for k in range(lo, hi + 1):
            dx = pos[k, 0] - cen[c, 0]
            dy = pos[k, 1] - cen[c, 1]
            dz = pos[k, 2] - cen[c, 2]
            r = max(r, math.sqrt(dx * dx + dy * dy + dz * dz))
        rad[c] = r
    count = 0
    for ca in range(nch):
        for cb in range(ca, nch):
            if (cb - ca) * _CHUNK + _CHUNK - 1 <= skip:
                continue  # every segment pair of these chunks is within the skip distance
            dx = cen[ca, 0] - cen[cb, 0]
            dy = cen[ca, 1] - cen[cb, 1]
            dz = cen[ca, 2] - cen[cb, 2]
            if math.sqrt(dx * dx + dy * dy + dz * dz) > rad[ca] + rad[cb] + reach:
                continue
            for i in range(ca * _CHUNK, min(ca * _CHUNK + _CHUNK, nseg)):
                j0 = max(cb * _CHUNK, i + skip + 1)
                for j in range(j0, min(cb * _CHUNK + _CHUNK, nseg)):
                    d, _s, _t = segment_distance(pos, i, j)
                    if d < reach and count < pairs.shape[0]:
                        pairs[count, 0] = i
                        pairs[count, 1] = j
                        count += 1
    return count


@_jit
def slip(pos, k, anchor, nlag):
    """Offset of node ``k`` from its friction stick point in the tangent plane of the lagged
    wall normal: (u0, u1, u2, |u|) (mm)."""
    nx, ny, nz = nlag[k, 0], nlag[k, 1], nlag[k, 2]
    u0 = pos[k, 0] - anchor[k, 0]
    u1 = pos[k, 1] - anchor[k, 1]
    u2 = pos[k, 2] - anchor[k, 2]
    un = u0 * nx + u1 * ny + u2 * nz
    u0 -= un * nx
    u1 -= un * ny
    u2 -= un * nz
    return u0, u1, u2, math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)


@_jit
def friction_ramp(ul, epsv):
    """The friction potential per unit ``mu N`` at a slip of ``ul`` (mm): (f0, f0' / ul,
    f0''), a C2 cubic ramp over the smoothing length ``epsv`` and ``ul`` beyond it."""
    if ul < epsv:
        f0 = -ul * ul * ul / (3.0 * epsv * epsv) + ul * ul / epsv + epsv / 3.0
        f1 = 2.0 / epsv - ul / (epsv * epsv)
        f2 = 2.0 / epsv - 2.0 * ul / (epsv * epsv)
        return f0, f1, f2
    return ul, 1.0 / ul, 0.0


@_jit
def assemble(st, nf, wire, work, npairs):
    """Newton normal equations (lower band) and gradient of the increment's energy.

    Energy: bending sum_k kbw_k / 2 |kb_k - c_k|^2 (Gauss-Newton Hessian), axial
    ks / 2 (|e| - L)^2 (with geometric stiffness), wall contact on ``phi + a`` (with
    the wall curvature; augmented-Lagrangian with the multipliers ``mult``, see
    :func:`contact_law`), Coulomb friction on the held normal force ``lam`` about the stick
    points ``anchor`` in the tangent plane of ``nlag`` (exact Hessian), self-contact between
    the segment pairs listed in ``pairs`` (in-band blocks of the Gauss-Newton Hessian) and
    the external node forces ``ext``, at the positions ``st.pos``, with the rest curvatures
    ``work.cvec`` / ``work.mvec`` of :func:`rest_curvature` and the first ``npairs`` rows of
    ``work.pairs``. Fills ``work.hb`` / ``work.grad``, stores node SDF values and unit
    normals in ``work.phi`` / ``work.nrm``, flags the nodes in contact in the Newton model
    in ``work.act`` and returns (the largest residual force on a free node (N), the energy as
    :func:`energy` gives it).
    """
    pos, lam, mult, anchor, nlag, _scal = st
    prm, kbw, rest_kb, ext = wire.prm, wire.kbw, wire.rest_kb, wire.ext
    hb, grad, cvec, mvec, pairs = work.hb, work.grad, work.cvec, work.mvec, work.pairs
    seg, rad, ks, kc = prm[P_SEG], prm[P_RADIUS], prm[P_KS], prm[P_KC]
    mu, epsv = prm[P_MU], prm[P_EPSV]
    geoc = prm[P_GEOC] > 0.5
    n = 3 * nf
    hb[:n, :] = 0.0
    grad[:n] = 0.0
    jac = np.empty((3, 3, 3))
    e_in = np.empty(3)
    e_out = np.empty(3)
    m = np.empty((3, 3))
    kb = np.empty(3)
    gi = np.empty(3)
    go = np.empty(3)
    amat = np.empty((3, 3))
    bmat = np.empty((3, 3))
    w10 = np.empty(10)
    en = 0.0
    # Bending: vertices 1 .. nf (vertex nf joins the sheath edge and the first free edge).
    for k in range(1, nf + 1):
        w = kbw[k]
        if w <= 0.0:
            continue
        if k == nf:
            # The vertex at the sheath exit: the edge behind it is held rigid in the sheath,
            # so only half a segment of wire bends there (Voronoi length L/2).
            w *= 2.0
        for a in range(3):
            e_in[a] = pos[k, a] - pos[k + 1, a]
            e_out[a] = pos[k - 1, a] - pos[k, a]
        _kb_jacobian(e_in, e_out, jac, kb, gi, go, amat, bmat)
        rk = rest_kb[k]
        if rk != 0.0:
            # c_k turns with its own edge (the director is transported, dm = -(m.dt) t), so
            # dc/de_in = -|c| / |e_in| ([m]x - (m x t) t^T); without it Newton reads a rigid
            # turn of the curved tip as bending and converges only linearly.
            li = math.sqrt(e_in[0] ** 2 + e_in[1] ** 2 + e_in[2] ** 2)
            t0, t1, t2 = e_in[0] / li, e_in[1] / li, e_in[2] / li
            m0, m1, m2 = mvec[k, 0], mvec[k, 1], mvec[k, 2]
            q0 = m1 * t2 - m2 * t1
            q1 = m2 * t0 - m0 * t2
            q2 = m0 * t1 - m1 * t0
            f = -rk / li
            m[0, 0] = -q0 * t0
            m[0, 1] = -m2 - q0 * t1
            m[0, 2] = m1 - q0 * t2
            m[1, 0] = m2 - q1 * t0
            m[1, 1] = -q1 * t1
            m[1, 2] = -m0 - q1 * t2
            m[2, 0] = -m1 - q2 * t0
            m[2, 1] = m0 - q2 * t1
            m[2, 2] = -q2 * t2
            for i in range(3):
                for j in range(3):
                    jac[0, i, j] += f * m[i, j]
                    jac[1, i, j] -= f * m[i, j]
        r0 = kb[0] - cvec[k, 0]
        r1 = kb[1] - cvec[k, 1]
        r2 = kb[2] - cvec[k, 2]
        en += 0.5 * w * (r0 * r0 + r1 * r1 + r2 * r2)
        for ia in range(3):
            na = k + 1 - ia
            if na >= nf:
                continue
            for j in range(3):
                grad[3 * na + j] += w * (
                    jac[ia, 0, j] * r0 + jac[ia, 1, j] * r1 + jac[ia, 2, j] * r2
                )
            for ib in range(3):
                nb = k + 1 - ib
                if nb >= nf or nb > na:
                    continue
                for i in range(3):
                    for j in range(3):
                        m[i, j] = (
                            jac[ia, 0, i] * jac[ib, 0, j]
                            + jac[ia, 1, i] * jac[ib, 1, j]
                            + jac[ia, 2, i] * jac[ib, 2, j]
                        )
                _add_block(hb, na, nb, m, w)
    # Axial springs: segment k joins nodes k and k+1.
    for k in range(nf):
        d0 = pos[k, 0] - pos[k + 1, 0]
        d1 = pos[k, 1] - pos[k + 1, 1]
        d2 = pos[k, 2] - pos[k + 1, 2]
        ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        t = (d0 / ln, d1 / ln, d2 / ln)
        r = ln - seg
        # Geometric stiffness: stabilising in tension; in compression it is what lets a pushed
        # shaft buckle (without it a blocked wire acts as a stiff column). It can make the
        # system indefinite; the solve then adds a shift.
        geo = ks * r / ln if (r > 0.0 or geoc) else 0.0
        for i in range(3):
            for j in range(3):
                m[i, j] = ks * t[i] * t[j] + geo * ((1.0 if i == j else 0.0) - t[i] * t[j])
        en += 0.5 * ks * r * r
        for j in range(3):
            grad[3 * k + j] += ks * r * t[j]
        _add_block(hb, k, k, m, 1.0)
        if k + 1 < nf:
            for j in range(3):
                grad[3 * (k + 1) + j] -= ks * r * t[j]
            _add_block(hb, k + 1, k + 1, m, 1.0)
            _add_block(hb, k + 1, k, m, -1.0)
    # Self-contact of the wire (segments i and j, nodes i, i+1 and j, j+1).
    if npairs > 0:
        kself = prm[P_KSELF]
        reach = 2.0 * rad
        for p in range(npairs):
            i = pairs[p, 0]
            j = pairs[p, 1]
            d, s, tt = segment_distance(pos, i, j)
            ov = reach - d
            if ov <= 0.0 or d < 1e-9:
                continue
            en += 0.5 * kself * ov * ov
            nd = np.empty(3)
            for c in range(3):
                nd[c] = (
                    pos[i, c]
                    + s * (pos[i + 1, c] - pos[i, c])
                    - pos[j, c]
                    - tt * (pos[j + 1, c] - pos[j, c])
                ) / d
            for i2 in range(3):
                for j2 in range(3):
                    m[i2, j2] = nd[i2] * nd[j2]
            nodes = (i, i + 1, j, j + 1)
            wts = (1.0 - s, s, -(1.0 - tt), -tt)
            for a in range(4):
                na = nodes[a]
                if na >= nf:
                    continue
                for c in range(3):
                    grad[3 * na + c] -= kself * ov * wts[a] * nd[c]
                for b in range(4):
                    nb = nodes[b]
                    # In-band blocks only (the two segments' own nodes): the band solver
                    # cannot hold the cross blocks, so the step is a little short there.
                    if nb >= nf or nb > na or (a < 2) != (b < 2):
                        continue
                    _add_block(hb, na, nb, m, kself * wts[a] * wts[b])
    big = 0.0
    # Wall contact, friction and external forces, node by node.
    for k in range(nf):
        near = wall(pos, k, rad, wire.lumen, w10)
        ph = w10[0]
        gx, gy, gz = w10[1], w10[2], w10[3]
        gn = math.sqrt(gx * gx + gy * gy + gz * gz) + 1e-12
        work.phi[k] = ph
        work.nrm[k, 0] = gx / gn
        work.nrm[k, 1] = gy / gn
        work.nrm[k, 2] = gz / gn
        gap = ph + rad
        lk = lam[k]
        if lk > 0.0 and mu > 0.0:
            u0, u1, u2, ul = slip(pos, k, anchor, nlag)
            f0, f1, f2 = friction_ramp(ul, epsv)
            wf = mu * lk
            en += wf * f0
            grad[3 * k + 0] += wf * f1 * u0
            grad[3 * k + 1] += wf * f1 * u1
            grad[3 * k + 2] += wf * f1 * u2
            nv = (nlag[k, 0], nlag[k, 1], nlag[k, 2])
            if ul > 1e-12:
                uh = (u0 / ul, u1 / ul, u2 / ul)
            else:
                uh = (0.0, 0.0, 0.0)
                f2 = f1
            for i in range(3):
                for j in range(3):
                    proj = (1.0 if i == j else 0.0) - nv[i] * nv[j]
                    m[i, j] = f1 * (proj - uh[i] * uh[j]) + f2 * uh[i] * uh[j]
            _add_block(hb, k, k, m, wf)
        for j in range(3):
            grad[3 * k + j] -= ext[k, j]
            en -= ext[k, j] * pos[k, j]
        # The wall last: grad now holds every other force on this node.
        ec, fc, kcon = contact_law(gap, mult[k], kc) if near else (0.0, 0.0, 0.0)
        en += ec
        g3 = (gx, gy, gz)
        fmodel = fc
        if near and kcon == 0.0 and _ACTIVATION_MM > 0.0:
            tc = mult[k] + kc * gap
            push = -(grad[3 * k] * gx + grad[3 * k + 1] * gy + grad[3 * k + 2] * gz)
            if tc > -kc * _ACTIVATION_MM and push > 0.0:
                # Pushed toward the wall and about to touch it: model the contact as already
                # taking load (a force tc <= 0 that the step brings to the load pushing it), so
                # the step lands the node on the wall with the right force in one go.
                fmodel = tc
                kcon = kc
        work.act[k] = 2.0 if fc > 0.0 else (1.0 if kcon > 0.0 else 0.0)
        if kcon > 0.0:
            for i in range(3):
                for j in range(3):
                    m[i, j] = g3[i] * g3[j]
            _add_block(hb, k, k, m, kcon)
            for j in range(3):
                grad[3 * k + j] += fmodel * g3[j]
            if fc > 0.0:
                _psd_curvature(w10, m, fc)
                _add_block(hb, k, k, m, 1.0)
        # Residual with the true contact force (the model force differs only before contact).
        r0 = grad[3 * k] - (fmodel - fc) * gx
        r1 = grad[3 * k + 1] - (fmodel - fc) * gy
        r2 = grad[3 * k + 2] - (fmodel - fc) * gz
        big = max(big, r0 * r0 + r1 * r1 + r2 * r2)
    return math.sqrt(big), en


@_jit
def energy(x, nf, st, wire, work, npairs):
    """The increment's potential (N mm) at the positions ``x`` (a trial of ``st.pos``) with the
    rest curvatures ``work.cvec`` held fixed and the first ``npairs`` rows of ``work.pairs``."""
    _pos, lam, mult, anchor, nlag, _scal = st
    pos, prm, ext, cvec, pairs = x, wire.prm, wire.ext, work.cvec, work.pairs
    seg, rad, ks, kc = prm[P_SEG], prm[P_RADIUS], prm[P_KS], prm[P_KC]
    mu, epsv = prm[P_MU], prm[P_EPSV]
    w10 = np.empty(10)
    e = 0.0
    for k in range(1, nf + 1):
        w = wire.kbw[k]
        if w <= 0.0:
            continue
        if k == nf:
            w *= 2.0  # the vertex at the sheath exit (see assemble)
        ax = pos[k, 0] - pos[k + 1, 0]
        ay = pos[k, 1] - pos[k + 1, 1]
        az = pos[k, 2] - pos[k + 1, 2]
        bx = pos[k - 1, 0] - pos[k, 0]
        by = pos[k - 1, 1] - pos[k, 1]
        bz = pos[k - 1, 2] - pos[k, 2]
        den = math.sqrt((ax * ax + ay * ay + az * az) * (bx * bx + by * by + bz * bz))
        den += ax * bx + ay * by + az * bz
        den = max(den, 1e-12)
        r0 = 2.0 * (ay * bz - az * by) / den - cvec[k, 0]
        r1 = 2.0 * (az * bx - ax * bz) / den - cvec[k, 1]
        r2 = 2.0 * (ax * by - ay * bx) / den - cvec[k, 2]
        e += 0.5 * w * (r0 * r0 + r1 * r1 + r2 * r2)
    for k in range(nf):
        dx = pos[k, 0] - pos[k + 1, 0]
        dy = pos[k, 1] - pos[k + 1, 1]
        dz = pos[k, 2] - pos[k + 1, 2]
        r = math.sqrt(dx * dx + dy * dy + dz * dz) - seg
        e += 0.5 * ks * r * r
        near = wall(pos, k, rad, wire.lumen, w10)
        gap = w10[0] + rad
        if near:
            e += contact_law(gap, mult[k], kc)[0]
        lk = lam[k]
        if lk > 0.0 and mu > 0.0:
            ul = slip(pos, k, anchor, nlag)[3]
            e += mu * lk * friction_ramp(ul, epsv)[0]
        e -= ext[k, 0] * pos[k, 0] + ext[k, 1] * pos[k, 1] + ext[k, 2] * pos[k, 2]
    if npairs > 0:
        kself = prm[P_KSELF]
        reach = 2.0 * rad
        for p in range(npairs):
            d, _s, _t = segment_distance(pos, pairs[p, 0], pairs[p, 1])
            if d < reach:
                e += 0.5 * kself * (reach - d) ** 2
    return e


@_jit
def band_solve(hb, rhs, n, shift, modify):
    """Solve ``(H + shift I) x = rhs`` in place with a banded Cholesky (lower bandwidth 8).

    With ``modify``, a pivot that is not positive (an indefinite matrix: a compressed shaft past
    its buckling load) is replaced by its absolute value, so the step still goes downhill
    along the unstable direction (a modified Cholesky, after Gill and Murray); the line search
    and trust region bound it. Without it, returns False on such a pivot. Returns True when
    the factorisation went through unmodified.
    """
    bw = hb.shape[1] - 1
    clean = True
    for j in range(n):
        d0 = hb[j, 0] + shift
        s = d0
        for k in range(max(0, j - bw), j):
            v = hb[j, j - k]
            s -= v * v
        if not s > 1e-12 * abs(d0):
            if not modify or not (abs(s) < 1e300):
                return False
            clean = False
            s = max(abs(s), 1e-4 * abs(d0) + 1e-9)
        ljj = math.sqrt(s)
        hb[j, 0] = ljj
        inv = 1.0 / ljj
        for i in range(j + 1, min(n, j + bw + 1)):
            s = hb[i, i - j]
            for k in range(max(0, i - bw), j):
                s -= hb[i, i - k] * hb[j, j - k]
            hb[i, i - j] = s * inv
    for i in range(n):
        s = rhs[i]
        for k in range(max(0, i - bw), i):
            s -= hb[i, i - k] * rhs[k]
        rhs[i] = s / hb[i, 0]
    for i in range(n - 1, -1, -1):
        s = rhs[i]
        for k in range(i + 1, min(n, i + bw + 1)):
            s -= hb[k, k - i] * rhs[k]
        rhs[i] = s / hb[i, 0]
    return clean
