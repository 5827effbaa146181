"""Increment loop of the quasi-static guidewire solver: predictor, solve, stalls, clean-up.

Numba kernels (see ``kvd.sim.rod`` for the method). Node arrays are indexed by *material* index
from the distal tip: node ``k`` sits ``k * L`` mm of wire behind the tip, so a node keeps its
index (its rest curvature, its friction state) while the wire is fed in or pulled back. Nodes
``0 .. nf-1`` are free (outside the sheath); nodes ``nf, nf+1, ...`` lie on the sheath line and
are fixed.
"""

from __future__ import annotations

import math

import numpy as np

from kvd.phantom.sdf import sdf_lookup
from kvd.sim._rod_energy import (
    P_CLEAN,
    P_DAMP,
    P_EXTRA,
    P_FPUSH,
    P_ITERS,
    P_KC,
    P_KS,
    P_LSEARCH,
    P_MAXLEN,
    P_MININC,
    P_MINLEN,
    P_PENEXTRA,
    P_PENSTALL,
    P_PENTOL,
    P_RADIUS,
    P_RINC,
    P_SEG,
    P_STRSTALL,
    P_TINC,
    P_TOL,
    P_TRUST,
    _jit,
    assemble,
    band_solve,
    energy,
    rest_curvature,
    rotate_about,
)

# Indices into the per-step output vector.
O_TRANS = 0
O_ROT = 1
O_STALL = 2
O_PEN = 3
O_STRETCH = 4
O_NINC = 5
O_CLAMP = 6
O_NONFINITE = 7
O_ITERS = 8
N_OUT = 9


@_jit
def n_free(inserted: float, seg: float) -> int:
    """Number of free nodes: material indices ``k`` with ``k * seg < inserted``."""
    return max(1, int(math.ceil(inserted / seg - 1e-9)))


@_jit
def place_sheath_nodes(pos, inserted, seg, p0, d0, first):
    """Put nodes ``first ..`` on the sheath line behind the access point (fixed nodes)."""
    for k in range(first, pos.shape[0]):
        back = k * seg - inserted
        for a in range(3):
            pos[k, a] = p0[a] - back * d0[a]


@_jit
def _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm):
    """Refresh node SDF values/normals; return (max penetration (mm), max |strain|)."""
    rad = prm[P_RADIUS]
    seg = prm[P_SEG]
    pen = 0.0
    strain = 0.0
    for k in range(nf):
        ph, gx, gy, gz = sdf_lookup(sdf_v, sdf_o, sdf_inv, pos[k, 0], pos[k, 1], pos[k, 2])
        gn = math.sqrt(gx * gx + gy * gy + gz * gz) + 1e-12
        phi[k] = ph
        nrm[k, 0] = gx / gn
        nrm[k, 1] = gy / gn
        nrm[k, 2] = gz / gn
        pen = max(pen, ph + rad)
        d0 = pos[k, 0] - pos[k + 1, 0]
        d1 = pos[k, 1] - pos[k + 1, 1]
        d2 = pos[k, 2] - pos[k + 1, 2]
        strain = max(strain, abs(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / seg - 1.0))
    return pen, strain


@_jit
def solve_increment(
    pos,
    nf,
    x0,
    lam,
    cvec,
    mvec,
    kbw,
    rest_kb,
    d0,
    u0,
    prm,
    sdf_v,
    sdf_o,
    sdf_inv,
    hb,
    grad,
    phi,
    nrm,
    max_iter,
):
    """Damped Gauss-Newton with a trust region; returns (iterations, non-finite flag)."""
    n = 3 * nf
    trust = prm[P_TRUST]
    tol = prm[P_TOL]
    damp = prm[P_DAMP]
    its = 0
    trial = np.empty((nf + 2, 3))
    while True:
        its += 1
        rest_curvature(pos, nf, d0, u0, rest_kb, cvec, mvec)
        assemble(
            pos,
            nf,
            x0,
            lam,
            cvec,
            mvec,
            rest_kb,
            kbw,
            prm,
            sdf_v,
            sdf_o,
            sdf_inv,
            hb,
            grad,
            phi,
            nrm,
        )
        if not band_solve(hb, grad, n, damp):
            # Not positive definite through round-off: re-assemble with a larger shift.
            assemble(
                pos,
                nf,
                x0,
                lam,
                cvec,
                mvec,
                rest_kb,
                kbw,
                prm,
                sdf_v,
                sdf_o,
                sdf_inv,
                hb,
                grad,
                phi,
                nrm,
            )
            if not band_solve(hb, grad, n, 1e3 * damp + 1.0):
                return its, True
        big = 0.0
        for k in range(nf):
            mv = grad[3 * k] ** 2 + grad[3 * k + 1] ** 2 + grad[3 * k + 2] ** 2
            if not mv < 1e30:
                return its, True
            big = max(big, mv)
        big = math.sqrt(big)
        scale = 1.0 if big <= trust else trust / big
        n_ls = int(prm[P_LSEARCH])
        if n_ls > 0:
            # Optional backtracking on the increment's potential (off by default: on random
            # actions it gave the same cost and more stalls than the plain trust region).
            e0 = energy(pos, nf, x0, lam, cvec, kbw, prm, sdf_v, sdf_o, sdf_inv)
            trial[: nf + 2] = pos[: nf + 2]
            for _ls in range(n_ls + 1):
                for i in range(n):
                    trial[i // 3, i % 3] = pos[i // 3, i % 3] - scale * grad[i]
                if energy(trial, nf, x0, lam, cvec, kbw, prm, sdf_v, sdf_o, sdf_inv) <= e0:
                    break
                if _ls < n_ls:
                    scale *= 0.5
            for i in range(n):
                pos[i // 3, i % 3] = trial[i // 3, i % 3]
        else:
            for i in range(n):
                pos[i // 3, i % 3] -= scale * grad[i]
        if big * scale < tol:
            break
        if its >= max_iter:
            # Out of iterations: carry on (up to the extra budget) only while a node is deep in
            # the wall, since its penalty force would become next increment's friction load.
            if its >= max_iter + int(prm[P_EXTRA]):
                break
            pen, _st = _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm)
            if pen <= prm[P_PENEXTRA]:
                break
    return its, False


@_jit
def update_normal_force(nf, prm, phi, lam):
    """Normal contact force per node (N) from the converged iterate, held over the next increment."""
    kc = prm[P_KC]
    rad = prm[P_RADIUS]
    for k in range(nf):
        lam[k] = kc * max(0.0, phi[k] + rad)
    lam[nf:] = 0.0


@_jit
def cleanup(pos, nf, prm, sdf_v, sdf_o, sdf_inv):
    """Restore segment lengths (keeping edge directions) and push penetrating nodes back inside."""
    seg = prm[P_SEG]
    rad = prm[P_RADIUS]
    pentol = prm[P_PENTOL]
    for _ in range(int(prm[P_CLEAN])):
        # Lengths, from the sheath toward the tip: node k follows its proximal neighbour.
        ox, oy, oz = pos[nf, 0], pos[nf, 1], pos[nf, 2]
        for k in range(nf - 1, -1, -1):
            dx = pos[k, 0] - ox
            dy = pos[k, 1] - oy
            dz = pos[k, 2] - oz
            ln = math.sqrt(dx * dx + dy * dy + dz * dz)
            ox, oy, oz = pos[k, 0], pos[k, 1], pos[k, 2]
            f = seg / ln
            pos[k, 0] = pos[k + 1, 0] + dx * f
            pos[k, 1] = pos[k + 1, 1] + dy * f
            pos[k, 2] = pos[k + 1, 2] + dz * f
        # Wall: a projection step along the SDF gradient, twice for the trilinear error.
        for k in range(nf):
            for _r in range(2):
                ph, gx, gy, gz = sdf_lookup(sdf_v, sdf_o, sdf_inv, pos[k, 0], pos[k, 1], pos[k, 2])
                gap = ph + rad
                if gap <= pentol:
                    break
                g2 = gx * gx + gy * gy + gz * gz + 1e-12
                pos[k, 0] -= gap * gx / g2
                pos[k, 1] -= gap * gy / g2
                pos[k, 2] -= gap * gz / g2


@_jit
def predict(pos, old, nf_new, du, seg, inserted_new, p0, d0):
    """Follow-the-leader predictor: every node slides ``du`` along the previous wire shape."""
    tx = old[0, 0] - old[1, 0]
    ty = old[0, 1] - old[1, 1]
    tz = old[0, 2] - old[1, 2]
    inv = 1.0 / math.sqrt(tx * tx + ty * ty + tz * tz)
    for k in range(nf_new):
        s = k * seg - du  # material coordinate on the old shape, from the old tip
        if s < 0.0:
            pos[k, 0] = old[0, 0] - s * tx * inv
            pos[k, 1] = old[0, 1] - s * ty * inv
            pos[k, 2] = old[0, 2] - s * tz * inv
        else:
            j = int(s / seg)
            f = s / seg - j
            for a in range(3):
                pos[k, a] = (1.0 - f) * old[j, a] + f * old[j + 1, a]
    place_sheath_nodes(pos, inserted_new, seg, p0, d0, nf_new)


@_jit
def step_kernel(
    pos,
    lam,
    x0,
    bk_lam,
    cvec,
    mvec,
    kbw,
    rest_kb,
    scal,
    p0,
    d0,
    uref,
    prm,
    sdf_v,
    sdf_o,
    sdf_inv,
    hb,
    grad,
    phi,
    nrm,
    translation,
    rotation,
    out,
):
    """One action: rotation increments first, then translation increments with stall handling.

    ``scal`` holds (inserted length (mm), base rotation (rad)) and is updated in place; ``out``
    receives the figures listed by the ``O_*`` indices.
    """
    seg = prm[P_SEG]
    iters = int(prm[P_ITERS])
    out[:] = 0.0
    axis = -d0  # + rotation = counter-clockwise seen from the proximal end
    pen_max = 0.0
    str_max = 0.0
    n_inc = 0
    total_its = 0
    # Rotation.
    n_rot = int(math.ceil(abs(rotation) / prm[P_RINC] - 1e-9))
    for _ in range(n_rot):
        scal[1] += rotation / n_rot
        u0 = rotate_about(uref, axis, scal[1])
        nf = n_free(scal[0], seg)
        x0[: nf + 2] = pos[: nf + 2]
        its, bad = solve_increment(
            pos,
            nf,
            x0,
            lam,
            cvec,
            mvec,
            kbw,
            rest_kb,
            d0,
            u0,
            prm,
            sdf_v,
            sdf_o,
            sdf_inv,
            hb,
            grad,
            phi,
            nrm,
            iters,
        )
        total_its += its
        n_inc += 1
        if bad:
            pos[: nf + 2] = x0[: nf + 2]
            out[O_NONFINITE] += 1.0
            continue
        _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm)
        update_normal_force(nf, prm, phi, lam)
        cleanup(pos, nf, prm, sdf_v, sdf_o, sdf_inv)
        pen, st = _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm)
        pen_max = max(pen_max, pen)
        str_max = max(str_max, st)
    out[O_ROT] = rotation
    # Translation.
    u0 = rotate_about(uref, axis, scal[1])
    target = min(max(scal[0] + translation, prm[P_MINLEN]), prm[P_MAXLEN])
    if abs(target - (scal[0] + translation)) > 1e-9:
        out[O_CLAMP] = 1.0
    remaining = target - scal[0]
    inc = prm[P_TINC]
    executed = 0.0
    while abs(remaining) > 1e-9:
        du = math.copysign(min(abs(remaining), inc), remaining)
        nf_old = n_free(scal[0], seg)
        new_len = scal[0] + du
        nf = n_free(new_len, seg)
        ncopy = max(nf, nf_old) + 3
        x0[:ncopy] = pos[:ncopy]
        bk_lam[:ncopy] = lam[:ncopy]
        predict(pos, x0, nf, du, seg, new_len, p0, d0)
        # Friction state follows the material points; nodes fresh from the sheath have none.
        lam[nf_old:nf] = 0.0
        its, bad = solve_increment(
            pos,
            nf,
            x0,
            lam,
            cvec,
            mvec,
            kbw,
            rest_kb,
            d0,
            u0,
            prm,
            sdf_v,
            sdf_o,
            sdf_inv,
            hb,
            grad,
            phi,
            nrm,
            iters,
        )
        total_its += its
        n_inc += 1
        jam = bad
        if not bad:
            pen, st = _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm)
            # Axial force the drive has to deliver at the sheath (compression when pushing).
            dx = pos[nf - 1, 0] - pos[nf, 0]
            dy = pos[nf - 1, 1] - pos[nf, 1]
            dz = pos[nf - 1, 2] - pos[nf, 2]
            force = prm[P_KS] * (math.sqrt(dx * dx + dy * dy + dz * dz) - seg)
            if du > 0.0:
                force = -force
            jam = force > prm[P_FPUSH] or pen > prm[P_PENSTALL] or st > prm[P_STRSTALL]
        else:
            out[O_NONFINITE] += 1.0
        if jam:
            pos[:ncopy] = x0[:ncopy]
            lam[:ncopy] = bk_lam[:ncopy]
            inc *= 0.5
            if inc < prm[P_MININC]:
                out[O_STALL] = 1.0
                break
            continue
        scal[0] = new_len
        remaining -= du
        executed += du
        update_normal_force(nf, prm, phi, lam)
        cleanup(pos, nf, prm, sdf_v, sdf_o, sdf_inv)
        pen, st = _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm)
        pen_max = max(pen_max, pen)
        str_max = max(str_max, st)
    out[O_TRANS] = executed
    out[O_PEN] = pen_max
    out[O_STRETCH] = str_max
    out[O_NINC] = n_inc
    out[O_ITERS] = total_its


@_jit
def settle_kernel(
    pos,
    nf,
    x0,
    lam,
    cvec,
    mvec,
    kbw,
    rest_kb,
    d0,
    u0,
    prm,
    sdf_v,
    sdf_o,
    sdf_inv,
    hb,
    grad,
    phi,
    nrm,
    max_iter,
):
    """Relax a freshly laid-out wire (no friction history) and clean it up."""
    x0[: nf + 2] = pos[: nf + 2]
    lam[:] = 0.0
    its, bad = solve_increment(
        pos,
        nf,
        x0,
        lam,
        cvec,
        mvec,
        kbw,
        rest_kb,
        d0,
        u0,
        prm,
        sdf_v,
        sdf_o,
        sdf_inv,
        hb,
        grad,
        phi,
        nrm,
        max_iter,
    )
    if bad:
        pos[: nf + 2] = x0[: nf + 2]
    _node_stats(pos, nf, prm, sdf_v, sdf_o, sdf_inv, phi, nrm)
    update_normal_force(nf, prm, phi, lam)
    cleanup(pos, nf, prm, sdf_v, sdf_o, sdf_inv)
    return its
