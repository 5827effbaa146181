"""Energy, gradient and banded Gauss-Newton system of the guidewire (numba; see ``kvd.sim.rod``).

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

import numba
import numpy as np

from kvd.phantom.sdf import sdf_lookup

# No 'nnan'/'ninf': the solver checks for non-finite steps and must keep those checks. No
# 'reassoc' either: vectorised reductions then depend on array alignment, and results differed
# between processes (a determinism bug seen in the tests).
_FM = {"nsz", "contract"}
_jit = numba.njit(cache=True, nogil=True, fastmath=_FM)

# Indices into the packed parameter vector (kept in sync with rod.py ``_pack_params``).
P_SEG = 0  # segment length L (mm)
P_RADIUS = 1  # wire radius (mm)
P_KS = 2  # axial stiffness (N/mm)
P_KC = 3  # contact stiffness (N/mm)
P_MU = 4  # Coulomb friction coefficient
P_EPSV = 5  # friction smoothing length (mm)
P_LOOK = 6  # contact look-ahead distance (mm)
P_TRUST = 7  # trust region: largest node move per Gauss-Newton step (mm)
P_TOL = 8  # convergence: largest node move (mm)
P_DAMP = 9  # Levenberg damping (N/mm)
P_ITERS = 10  # Gauss-Newton iterations per increment
P_TINC = 11  # translation increment (mm)
P_RINC = 12  # rotation increment (rad)
P_MININC = 13  # smallest translation increment tried before stalling (mm)
P_FPUSH = 14  # largest axial force at the sheath before the drive slips (N)
P_PENSTALL = 15  # penetration that counts as a jam (mm)
P_CLEAN = 16  # clean-up passes
P_PENTOL = 17  # penetration the clean-up leaves alone (mm)
P_MINLEN = 18  # minimum inserted length (mm)
P_MAXLEN = 19  # maximum inserted length (mm)
P_STRSTALL = 20  # segment strain that counts as a jam (fraction)
P_EXTRA = 21  # extra Gauss-Newton iterations allowed while a node is deep in the wall
P_PENEXTRA = 22  # penetration (mm) that asks for extra iterations
P_LSEARCH = 23  # line-search halvings per Gauss-Newton step
N_PARAMS = 24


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
def rest_curvature(pos, nf, d0, u0, rest_kb, out_c, out_m):
    """World-frame rest curvature binormals ``c_k`` from a parallel-transported director.

    The director starts as ``u0`` on the sheath edge (it carries the base rotation) and is
    transported edge by edge toward the tip (Bishop frame: zero twist, i.e. full torque
    transmission). The tip's rest shape turns toward the director, so ``c_k = |c| t_in x m1``.
    """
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
def assemble(
    pos, nf, x0, lam, cvec, mvec, rest_kb, kbw, prm, sdf_v, sdf_o, sdf_inv, hb, grad, phi, nrm
):
    """Gauss-Newton normal equations (lower band) and gradient of the increment's energy.

    Energy: bending sum_k kbw_k / 2 |kb_k - c_k|^2, axial ks / 2 (|e| - L)^2, contact
    kc / 2 max(0, phi + a)^2, lagged Coulomb friction (implicit tangent spring). Also stores the
    node SDF values and unit normals in ``phi`` / ``nrm``.
    """
    seg = prm[P_SEG]
    rad = prm[P_RADIUS]
    ks = prm[P_KS]
    kc = prm[P_KC]
    mu = prm[P_MU]
    epsv = prm[P_EPSV]
    look = prm[P_LOOK]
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
    # Bending: vertices 1 .. nf (vertex nf joins the sheath edge and the first free edge).
    for k in range(1, nf + 1):
        w = kbw[k]
        if w <= 0.0:
            continue
        for a in range(3):
            e_in[a] = pos[k, a] - pos[k + 1, a]
            e_out[a] = pos[k - 1, a] - pos[k, a]
        _kb_jacobian(e_in, e_out, jac, kb, gi, go, amat, bmat)
        rk = rest_kb[k]
        if rk != 0.0:
            # c_k turns with its own edge (the director is transported, dm = -(m.dt) t), so
            # dc/de_in = -|c| / |e_in| ([m]x - (m x t) t^T); without it Gauss-Newton reads a
            # rigid turn of the curved tip as bending and converges only linearly.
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
        # Geometric stiffness only in tension (it is indefinite in compression).
        geo = ks * r / ln if r > 0.0 else 0.0
        for i in range(3):
            for j in range(3):
                m[i, j] = ks * t[i] * t[j] + geo * ((1.0 if i == j else 0.0) - t[i] * t[j])
        for j in range(3):
            grad[3 * k + j] += ks * r * t[j]
        _add_block(hb, k, k, m, 1.0)
        if k + 1 < nf:
            for j in range(3):
                grad[3 * (k + 1) + j] -= ks * r * t[j]
            _add_block(hb, k + 1, k + 1, m, 1.0)
            _add_block(hb, k + 1, k, m, -1.0)
    # Contact and friction, node by node.
    for k in range(nf):
        ph, gx, gy, gz = sdf_lookup(sdf_v, sdf_o, sdf_inv, pos[k, 0], pos[k, 1], pos[k, 2])
        gn = math.sqrt(gx * gx + gy * gy + gz * gz) + 1e-12
        nv = (gx / gn, gy / gn, gz / gn)
        phi[k] = ph
        nrm[k, 0] = nv[0]
        nrm[k, 1] = nv[1]
        nrm[k, 2] = nv[2]
        gap = ph + rad
        if gap > -look:
            for i in range(3):
                for j in range(3):
                    m[i, j] = nv[i] * nv[j]
            _add_block(hb, k, k, m, kc)
            if gap > 0.0:
                for j in range(3):
                    grad[3 * k + j] += kc * gap * nv[j]
        lk = lam[k]
        if lk > 0.0 and mu > 0.0:
            u0 = pos[k, 0] - x0[k, 0]
            u1 = pos[k, 1] - x0[k, 1]
            u2 = pos[k, 2] - x0[k, 2]
            un = u0 * nv[0] + u1 * nv[1] + u2 * nv[2]
            u0 -= un * nv[0]
            u1 -= un * nv[1]
            u2 -= un * nv[2]
            ul = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            if ul < epsv:
                wf = mu * lk * (2.0 / epsv - ul / (epsv * epsv))
            else:
                wf = mu * lk / ul
            grad[3 * k + 0] += wf * u0
            grad[3 * k + 1] += wf * u1
            grad[3 * k + 2] += wf * u2
            for i in range(3):
                for j in range(3):
                    m[i, j] = (1.0 if i == j else 0.0) - nv[i] * nv[j]
            _add_block(hb, k, k, m, wf)


@_jit
def energy(pos, nf, x0, lam, cvec, kbw, prm, sdf_v, sdf_o, sdf_inv):
    """The increment's potential (N mm) with the rest curvatures ``cvec`` held fixed."""
    seg = prm[P_SEG]
    rad = prm[P_RADIUS]
    ks = prm[P_KS]
    kc = prm[P_KC]
    mu = prm[P_MU]
    epsv = prm[P_EPSV]
    e = 0.0
    for k in range(1, nf + 1):
        w = kbw[k]
        if w <= 0.0:
            continue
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
        ph, gx, gy, gz = sdf_lookup(sdf_v, sdf_o, sdf_inv, pos[k, 0], pos[k, 1], pos[k, 2])
        gap = ph + rad
        if gap > 0.0:
            e += 0.5 * kc * gap * gap
        lk = lam[k]
        if lk > 0.0 and mu > 0.0:
            gn = math.sqrt(gx * gx + gy * gy + gz * gz) + 1e-12
            nx, ny, nz = gx / gn, gy / gn, gz / gn
            u0 = pos[k, 0] - x0[k, 0]
            u1 = pos[k, 1] - x0[k, 1]
            u2 = pos[k, 2] - x0[k, 2]
            un = u0 * nx + u1 * ny + u2 * nz
            u0 -= un * nx
            u1 -= un * ny
            u2 -= un * nz
            ul = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            if ul < epsv:
                f0 = -ul * ul * ul / (3.0 * epsv * epsv) + ul * ul / epsv + epsv / 3.0
            else:
                f0 = ul
            e += mu * lk * f0
    return e


@_jit
def band_solve(hb, rhs, n, shift):
    """Solve ``(H + shift I) x = rhs`` in place with a banded Cholesky (lower bandwidth 8).

    Returns False when the matrix is not positive definite (the caller adds a shift).
    """
    bw = hb.shape[1] - 1
    for j in range(n):
        s = hb[j, 0] + shift
        for k in range(max(0, j - bw), j):
            v = hb[j, j - k]
            s -= v * v
        if not s > 0.0:
            return False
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
    return True
