"""Increment loop of the quasi-static guidewire solver: predictors, Newton solve, stalls, friction.

Numba kernels (see ``kvd.sim.rod`` for the method). Node arrays are indexed by *material* index
from the distal tip: node ``k`` sits ``k * L`` mm of wire behind the tip, so a node keeps its
index (its rest curvature, its friction state) while the wire is fed in or pulled back. Nodes
``0 .. nf-1`` are free (outside the sheath); nodes ``nf, nf+1, ...`` lie on the sheath line and
are fixed.

The per-node state carried from one increment to the next is the converged wall normal force
``lam`` (it weights the friction of the next increment and starts its contact multipliers),
the friction stick point ``anchor`` and the wall normal ``nlag`` at that point.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from kvd.sim._rod_energy import (
    _FAR_MARGIN_MM,
    P_CURVI,
    P_CURVIMIN,
    P_DAMP,
    P_EPSV,
    P_FPUSH,
    P_ITERS,
    P_KC,
    P_KS,
    P_LMTRIES,
    P_MAXLEN,
    P_MININC,
    P_MINLEN,
    P_OUTER,
    P_PENSTALL,
    P_PENTOL,
    P_RADIUS,
    P_RINC,
    P_RINCFREE,
    P_SEG,
    P_SELF,
    P_STRSTALL,
    P_TINC,
    P_TINCFREE,
    P_TIPN,
    P_TOL,
    P_TOLF,
    P_TRUST,
    _jit,
    assemble,
    band_solve,
    contact_law,
    energy,
    rest_curvature,
    rotate_about,
    segment_distance,
    self_pairs,
    slip,
    wall,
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
O_NONCONV = 9  # increments that ended before the tolerances were met
O_RESID = 10  # largest residual force left at the end of an increment (N)
O_SELFPEN = 11  # largest self-penetration of the wire (mm)
N_OUT = 12


class Tally(NamedTuple):
    """What a kernel call reports: the per-call figures and the iterations of each increment."""

    out: np.ndarray  # (N_OUT,) figures at the O_* indices
    inc_its: np.ndarray  # (max recorded,) int64 Newton iterations of each increment, in order


#: Smallest Levenberg-Marquardt damping (N/mm) after a failed factorisation or step.
_MU_MIN = 1e-4
#: How far past the wall a node arriving from outside may land in one Newton step (mm): on it;
#: the contact stiffness of ``contact_law`` near the wall then lets the next step see it.
_LAND_MM = 0.0
#: Smallest distance (mm) of every node to the wall, before and after a prediction, for the
#: larger free-space increments.
_FREE_CLEARANCE_MM = 1.0
#: Extra distance (mm) within which segment pairs are tracked for self-contact.
_SELF_MARGIN_MM = 1.0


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
def node_stats(pos, nf, wire, work):
    """Refresh node SDF values/normals (``work.phi`` / ``work.nrm``); return (max penetration
    (mm), max |strain|, smallest distance of a node to the wall (mm))."""
    rad = wire.prm[P_RADIUS]
    seg = wire.prm[P_SEG]
    phi, nrm = work.phi, work.nrm
    pen = -1e30
    strain = 0.0
    w10 = np.empty(10)
    for k in range(nf):
        wall(pos, k, rad, wire.lumen, w10)
        gn = math.sqrt(w10[1] ** 2 + w10[2] ** 2 + w10[3] ** 2) + 1e-12
        phi[k] = w10[0]
        nrm[k, 0] = w10[1] / gn
        nrm[k, 1] = w10[2] / gn
        nrm[k, 2] = w10[3] / gn
        pen = max(pen, w10[0] + rad)
        d0 = pos[k, 0] - pos[k + 1, 0]
        d1 = pos[k, 1] - pos[k + 1, 1]
        d2 = pos[k, 2] - pos[k + 1, 2]
        strain = max(strain, abs(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / seg - 1.0))
    return max(pen, 0.0), strain, -pen


@_jit
def _self_penetration(pos, nf, prm, pairs):
    """Largest overlap (mm) of two wire segments that may not touch (0 when self-contact is off)."""
    if prm[P_SELF] < 0.5:
        return 0.0
    count = self_pairs(pos, nf, prm, 0.0, pairs)
    worst = 0.0
    reach = 2.0 * prm[P_RADIUS]
    for p in range(count):
        d, _s, _t = segment_distance(pos, pairs[p, 0], pairs[p, 1])
        worst = max(worst, reach - d)
    return worst


@_jit
def take_step(pos, out, step, scale, nf, curvi, wire, work):
    """``out`` = ``pos`` moved by ``-scale * step``; with ``curvi``, along the wire's manifold
    (reading the wall at ``pos`` and the contact flags from ``work``).

    A plain step moves each node by its Newton update. Two second-order effects that the
    Newton model cannot see make plain steps of more than a few micrometres fail:

    * The segments are nearly inextensible (ks ~ 1e4 N/mm): a sideways move of one end by
      ``d`` stretches a segment by ``d^2 / 2L``, a spurious force of several N for ``d`` =
      0.05 mm, which the next iteration mostly undoes. The curvilinear update keeps the step's
      change of each segment's direction and its linearised change of length, and rebuilds
      the nodes from the sheath.
    * A node sliding on a curved wall leaves it at second order (a tube's wall by
      ``s^2 / 2R``), so at the wall stiffness the step is rejected and sliding takes many
      iterations. Each node in contact is turned about its proximal neighbour back to the wall
      distance the step predicted for it, keeping the segment's length: the second-order
      correction of SQP methods (Nocedal and Wright, "Numerical Optimization", 18.3).
    """
    if not curvi:
        for k in range(nf):
            for a in range(3):
                out[k, a] = pos[k, a] - scale * step[3 * k + a]
    else:
        rad = wire.prm[P_RADIUS]
        phi, nrm, act = work.phi, work.nrm, work.act
        w10 = np.empty(10)
        for a in range(3):
            out[nf, a] = pos[nf, a]
        for k in range(nf - 1, -1, -1):
            e0 = pos[k, 0] - pos[k + 1, 0]
            e1 = pos[k, 1] - pos[k + 1, 1]
            e2 = pos[k, 2] - pos[k + 1, 2]
            ln = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            nx0 = step[3 * (k + 1)] if k + 1 < nf else 0.0
            nx1 = step[3 * (k + 1) + 1] if k + 1 < nf else 0.0
            nx2 = step[3 * (k + 1) + 2] if k + 1 < nf else 0.0
            d0 = -scale * (step[3 * k] - nx0)
            d1 = -scale * (step[3 * k + 1] - nx1)
            d2 = -scale * (step[3 * k + 2] - nx2)
            f0 = e0 + d0
            f1 = e1 + d1
            f2 = e2 + d2
            lnew = ln + (e0 * d0 + e1 * d1 + e2 * d2) / ln
            c = lnew / math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            out[k, 0] = out[k + 1, 0] + c * f0
            out[k, 1] = out[k + 1, 1] + c * f1
            out[k, 2] = out[k + 1, 2] + c * f2
            if act[k] > 0.0:
                # Predicted wall distance (first order in the node's plain step).
                pred = phi[k] + rad
                for a in range(3):
                    pred -= scale * nrm[k, a] * step[3 * k + a]
                wall(out, k, rad, wire.lumen, w10)
                miss = w10[0] + rad - pred
                # Move along the wall normal's part across the segment, then restore the length.
                t0 = (out[k, 0] - out[k + 1, 0]) / lnew
                t1 = (out[k, 1] - out[k + 1, 1]) / lnew
                t2 = (out[k, 2] - out[k + 1, 2]) / lnew
                gt = w10[1] * t0 + w10[2] * t1 + w10[3] * t2
                v0 = w10[1] - gt * t0
                v1 = w10[2] - gt * t1
                v2 = w10[3] - gt * t2
                vv = v0 * v0 + v1 * v1 + v2 * v2
                if vv > 0.25:  # not meeting the wall head-on
                    g0 = out[k, 0] - miss * v0 / vv - out[k + 1, 0]
                    g1 = out[k, 1] - miss * v1 / vv - out[k + 1, 1]
                    g2 = out[k, 2] - miss * v2 / vv - out[k + 1, 2]
                    c = lnew / math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
                    out[k, 0] = out[k + 1, 0] + c * g0
                    out[k, 1] = out[k + 1, 1] + c * g1
                    out[k, 2] = out[k + 1, 2] + c * g2
    for k in range(nf, nf + 2):
        for a in range(3):
            out[k, a] = pos[k, a]


@_jit
def _wall_filter(nf, step, scale, prm, work):
    """Largest fraction of the step after which no node has gone into the wall further than
    ``_LAND_MM`` (from outside) or ``P_PENTOL`` deeper (from inside), to first order.

    A node off the wall has no contact stiffness, so the Newton model of a soft part (the
    distal tip swinging) can drive it far into the wall; from there the next step overshoots
    back out, and the two cycle. Stopping such a node just inside the wall lets the next step
    see its contact (the filter of continuous collision detection in IPC, Li et al. 2020).
    """
    rad = prm[P_RADIUS]
    allow = prm[P_PENTOL]
    phi, nrm, act = work.phi, work.nrm, work.act
    frac = 1.0
    for k in range(nf):
        if act[k] > 0.0:
            continue  # the Newton model already holds this node's contact
        dg = -scale * (
            nrm[k, 0] * step[3 * k] + nrm[k, 1] * step[3 * k + 1] + nrm[k, 2] * step[3 * k + 2]
        )
        if dg <= 0.0:
            continue
        g0 = phi[k] + rad
        # A node arriving from outside stops on the wall (its contact is then in the next
        # model); one already in it may go at most the tolerance deeper.
        limit = _LAND_MM if g0 < 0.0 else g0 + allow
        if g0 + dg > limit:
            frac = min(frac, max((limit - g0) / dg, 0.0))
    return frac


@_jit
def _self_filter(pos, nf, step, scale, prm, pairs, npairs):
    """Largest fraction of the step after which no two tracked wire segments have passed into
    each other (to first order, from their closest points): the self-contact counterpart of
    :func:`_wall_filter`, so a fast-moving loop lands on the shaft instead of through it."""
    reach = 2.0 * prm[P_RADIUS]
    allow = prm[P_PENTOL]
    frac = 1.0
    for p in range(npairs):
        i = pairs[p, 0]
        j = pairs[p, 1]
        d, s, t = segment_distance(pos, i, j)
        if d < 1e-9:
            continue
        dd = 0.0  # first-order change of the distance along the step
        for a in range(3):
            n_a = (
                pos[i, a]
                + s * (pos[i + 1, a] - pos[i, a])
                - pos[j, a]
                - t * (pos[j + 1, a] - pos[j, a])
            ) / d
            si1 = step[3 * (i + 1) + a] if i + 1 < nf else 0.0
            sj1 = step[3 * (j + 1) + a] if j + 1 < nf else 0.0
            mi = (1.0 - s) * step[3 * i + a] + s * si1
            mj = (1.0 - t) * step[3 * j + a] + t * sj1
            dd -= scale * n_a * (mi - mj)
        if dd >= 0.0:
            continue
        limit = reach if d > reach else d - allow
        if d + dd < limit:
            frac = min(frac, max((d - limit) / -dd, 0.0))
    return frac


@_jit
def update_multipliers(st, nf, wire):
    """Augmented-Lagrangian update ``mult <- max(0, mult + kc * gap)`` at the state's
    positions; returns the largest penetration (mm) it absorbed."""
    pos, mult = st.pos, st.mult
    kc = wire.prm[P_KC]
    rad = wire.prm[P_RADIUS]
    w10 = np.empty(10)
    worst = 0.0
    for k in range(nf):
        if wall(pos, k, rad, wire.lumen, w10):
            gap = w10[0] + rad
            mult[k] = contact_law(gap, mult[k], kc)[1]
            if mult[k] > 0.0:
                worst = max(worst, gap)
        else:
            mult[k] = 0.0
    return worst


@_jit
def solve_increment(st, nf, u0, max_iter, wire, work):
    """Newton with Levenberg-Marquardt damping, a trust region and a wall filter.

    Each iteration factorises the Newton matrix plus a damping ``mu``; a matrix that is not
    positive definite (a compressed shaft past its buckling load) or a step that raises the
    increment's energy raises ``mu`` tenfold and tries again, a good step lowers it
    tenfold (Nocedal and Wright, "Numerical Optimization", 10.3). Converged when the
    residual force on every free node is below ``P_TOLF``, the last step moved no node more
    than ``P_TOL`` and no node is in the wall deeper than ``P_PENTOL``; a converged state that
    is still too deep updates the contact multipliers and goes on (at most ``max_iter``
    iterations, from ``st.pos``, the base director ``u0``). Returns (iterations, converged,
    non-finite, final residual (N), segment pairs tracked for self-contact).
    """
    pos, prm = st.pos, wire.prm
    hb, grad, pairs, trial = work.hb, work.grad, work.pairs, work.trial
    n = 3 * nf
    trust = prm[P_TRUST]
    tol = prm[P_TOL]
    tolf = prm[P_TOLF]
    pentol = prm[P_PENTOL]
    damp = prm[P_DAMP]
    rad = prm[P_RADIUS]
    tries = int(prm[P_LMTRIES])
    outer_left = int(prm[P_OUTER])
    self_on = prm[P_SELF] > 0.5
    npairs = 0
    mu = damp
    its = 0
    resid = 0.0
    while its < max_iter:
        its += 1
        if self_on:
            # Segment pairs that could meet within this step (nodes move at most the trust
            # region each).
            npairs = self_pairs(pos, nf, prm, _SELF_MARGIN_MM + 2.0 * trust, pairs)
        rest_curvature(pos, nf, u0, wire, work)
        resid, e0 = assemble(st, nf, wire, work, npairs)
        if not resid < 1e30:
            return its, False, True, resid, npairs
        pen = 0.0
        for k in range(nf):
            pen = max(pen, work.phi[k] + rad)
        work.hb0[:n] = hb[:n]
        work.g0[:n] = grad[:n]
        step = 0.0
        accepted = False
        for attempt in range(tries):
            if attempt > 0:
                hb[:n] = work.hb0[:n]
                grad[:n] = work.g0[:n]
            if not band_solve(hb, grad, n, mu, False):
                mu = max(10.0 * mu, _MU_MIN)
                continue
            big = 0.0
            for k in range(nf):
                big = max(big, grad[3 * k] ** 2 + grad[3 * k + 1] ** 2 + grad[3 * k + 2] ** 2)
            big = math.sqrt(big)
            if not big < 1e30:
                mu = max(10.0 * mu, _MU_MIN)
                continue
            scale = 1.0 if big <= trust else trust / big
            scale *= _wall_filter(nf, grad, scale, prm, work)
            if npairs > 0:
                scale *= _self_filter(pos, nf, grad, scale, prm, pairs, npairs)
            step = big * scale
            curvi = prm[P_CURVI] > 0.5 and step > prm[P_CURVIMIN]
            take_step(pos, trial, grad, scale, nf, curvi, wire, work)
            if step < tol:
                accepted = True  # a converged iterate: nothing to check
                break
            # The energy holds the rest curvatures fixed, so it differs slightly from the
            # lagged-frame model near convergence: a relative slack of 1e-10 keeps that from
            # rejecting good steps.
            e1 = energy(trial, nf, st, wire, work, npairs)
            if not e1 <= e0 + 1e-10 * abs(e0) + 1e-15:
                mu = max(10.0 * mu, _MU_MIN)
                continue
            accepted = True
            break
        if not accepted:
            return its, False, False, resid, npairs
        pos[:nf] = trial[:nf]
        mu = max(mu / 10.0, damp)
        if resid < tolf and step < tol:
            if pen <= pentol:
                return its, True, False, resid, npairs
            if outer_left > 0:
                outer_left -= 1
                update_multipliers(st, nf, wire)
    return its, False, False, resid, npairs


@_jit
def finish_increment(st, nf, prm, work):
    """After an increment: the converged normal forces, then stick or slide of the friction
    anchors (``work.phi`` / ``work.nrm`` must hold the wall at the final positions:
    ``node_stats``).

    A node in contact keeps its stick point while its tangential offset stays within the
    smoothing length (static friction); beyond it the stick point is dragged along at that
    distance (sliding). A node off the wall forgets it.
    """
    pos, lam, mult, anchor, nlag, _scal = st
    phi, nrm = work.phi, work.nrm
    kc = prm[P_KC]
    rad = prm[P_RADIUS]
    epsv = prm[P_EPSV]
    for k in range(nf):
        gap = phi[k] + rad
        f = contact_law(gap, mult[k], kc)[1] if gap > -_FAR_MARGIN_MM else 0.0
        if f > 0.0 and lam[k] > 0.0:
            u0, u1, u2, ul = slip(pos, k, anchor, nlag)
            c = epsv / ul if ul > epsv else 1.0
            anchor[k, 0] = pos[k, 0] - c * u0
            anchor[k, 1] = pos[k, 1] - c * u1
            anchor[k, 2] = pos[k, 2] - c * u2
        else:
            anchor[k, 0] = pos[k, 0]
            anchor[k, 1] = pos[k, 1]
            anchor[k, 2] = pos[k, 2]
        if f > 0.0:
            nlag[k, 0] = nrm[k, 0]
            nlag[k, 1] = nrm[k, 1]
            nlag[k, 2] = nrm[k, 2]
        lam[k] = f
        mult[k] = f
    lam[nf:] = 0.0
    mult[nf:] = 0.0


@_jit
def restore_lengths(pos, nf, seg):
    """Give every free segment its rest length, keeping its direction (from the sheath out)."""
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


@_jit
def project_out(pos, nf, wire):
    """Move nodes that are in the wall back to its surface (two projections along the normal)."""
    rad = wire.prm[P_RADIUS]
    w10 = np.empty(10)
    for k in range(nf):
        for _r in range(2):
            wall(pos, k, rad, wire.lumen, w10)
            gap = w10[0] + rad
            if gap <= 0.0:
                break
            g2 = w10[1] ** 2 + w10[2] ** 2 + w10[3] ** 2 + 1e-12
            pos[k, 0] -= gap * w10[1] / g2
            pos[k, 1] -= gap * w10[2] / g2
            pos[k, 2] -= gap * w10[3] / g2


@_jit
def cleanup(pos, nf, wire):
    """Safety net after an unconverged increment: restore segment lengths and push penetrating
    nodes back inside (a converged increment is left as it is: it is in equilibrium)."""
    for _ in range(2):
        restore_lengths(pos, nf, wire.prm[P_SEG])
        project_out(pos, nf, wire)


@_jit
def _rotation_matrix(a, b, out):
    """Rotation taking unit ``a`` to unit ``b`` (the shortest one)."""
    v0 = a[1] * b[2] - a[2] * b[1]
    v1 = a[2] * b[0] - a[0] * b[2]
    v2 = a[0] * b[1] - a[1] * b[0]
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    f = 1.0 / (1.0 + c) if c > -0.999999 else 0.0
    vx = ((0.0, -v2, v1), (v2, 0.0, -v0), (-v1, v0, 0.0))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for q in range(3):
                s += vx[i][q] * vx[q][j]
            out[i, j] = (1.0 if i == j else 0.0) + vx[i][j] + f * s


@_jit
def predict(pos, old, nf_new, du, inserted_new, careful, wire):
    """Follow-the-leader predictor for a feed of ``du``: every node slides along the previous
    wire shape, except the curved distal tip, which is carried rigidly by its first shaft node
    (so its shape is kept, which is exact in free space). ``careful``: every node slides along
    the old shape and the tip is not pushed out beyond its old end (used where the full
    predictor would pass the wire through itself)."""
    seg = wire.prm[P_SEG]
    ntip = int(wire.prm[P_TIPN])
    tx = old[0, 0] - old[1, 0]
    ty = old[0, 1] - old[1, 1]
    tz = old[0, 2] - old[1, 2]
    inv = 1.0 / math.sqrt(tx * tx + ty * ty + tz * tz)
    if careful:
        inv = 0.0
        ntip = 0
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
    nt = ntip
    if 0 < nt < nf_new:
        s = nt * seg - du
        j = max(int(s / seg), 0)
        t_new = old[j] - old[j + 1]
        t_new /= math.sqrt(t_new @ t_new)
        t_old = old[nt] - old[nt + 1]
        t_old /= math.sqrt(t_old @ t_old)
        rot = np.empty((3, 3))
        _rotation_matrix(t_old, t_new, rot)
        for k in range(nt):
            for a in range(3):
                v = 0.0
                for b in range(3):
                    v += rot[a, b] * (old[k, b] - old[nt, b])
                pos[k, a] = pos[nt, a] + v
    place_sheath_nodes(pos, inserted_new, seg, wire.p0, wire.d0, nf_new)


@_jit
def predict_rotation(pos, nf, angle, wire):
    """Turn the curved tip about the shaft tangent behind it by the base rotation ``angle``
    (full torque transmission; the whole free wire about the sheath axis when it is all tip)."""
    ntip = int(wire.prm[P_TIPN])
    p0, d0 = wire.p0, wire.d0
    if ntip < nf:
        c = pos[ntip].copy()
        t = pos[ntip] - pos[ntip + 1]
        t /= math.sqrt(t @ t)
        nt = ntip
    else:
        c = p0.copy()
        t = d0.copy()
        nt = nf
    axis = -t  # + rotation = counter-clockwise seen from the proximal end
    for k in range(nt):
        v = rotate_about(pos[k] - c, axis, angle)
        for a in range(3):
            pos[k, a] = c[a] + v[a]


@_jit
def copy_nodes(src, dst, ncopy):
    """Copy what an increment changes of nodes ``0 .. ncopy-1`` (positions, normal forces,
    stick points and their normals) from the state ``src`` to ``dst``: before an increment
    into ``work.saved``, and back to undo it."""
    for k in range(ncopy):
        for a in range(3):
            dst.pos[k, a] = src.pos[k, a]
            dst.anchor[k, a] = src.anchor[k, a]
            dst.nlag[k, a] = src.nlag[k, a]
        dst.lam[k] = src.lam[k]


@_jit
def _record(tally, its, conv, resid):
    out, inc_its = tally
    i = int(out[O_NINC])
    if i < inc_its.shape[0]:
        inc_its[i] = its
    out[O_NINC] += 1.0
    out[O_ITERS] += its
    if not conv:
        out[O_NONCONV] += 1.0
    out[O_RESID] = max(out[O_RESID], resid)


@_jit
def _increment(st, nf, u0, max_iter, wire, work, tally):
    """Solve one increment from the predicted ``st.pos``; returns (converged, non-finite,
    number of segment pairs tracked for self-contact at the end)."""
    st.mult[:nf] = st.lam[:nf]
    its, conv, bad, resid, npairs = solve_increment(st, nf, u0, max_iter, wire, work)
    _record(tally, its, conv, resid)
    return conv, bad, npairs


@_jit
def _accept(st, nf, wire, work, tally, conv, npairs, stats):
    """Keep a solved increment: clean-up if unconverged, contact/friction state, statistics.

    ``stats`` holds (penetration, strain, clearance) of ``node_stats`` at the solved positions,
    refreshed here when the clean-up moves nodes. Returns the clearance (mm).
    """
    pos, prm, out = st.pos, wire.prm, tally.out
    pen, strain, clear = stats
    if not conv:
        cleanup(pos, nf, wire)
        pen, strain, clear = node_stats(pos, nf, wire, work)
    finish_increment(st, nf, prm, work)
    out[O_PEN] = max(out[O_PEN], pen)
    out[O_STRETCH] = max(out[O_STRETCH], strain)
    if npairs > 0:  # no segment pair within the self-contact margin: no overlap to measure
        out[O_SELFPEN] = max(out[O_SELFPEN], _self_penetration(pos, nf, prm, work.pairs))
    return clear


@_jit
def step_kernel(st, wire, work, tally, translation, rotation):
    """One action: rotation increments first, then translation increments with stall handling.

    ``st.scal`` holds (inserted length (mm), base rotation (rad)) and is updated in place;
    ``tally.out`` receives the figures listed by the ``O_*`` indices and ``tally.inc_its`` the
    iterations of each increment (as many as fit). While every node is clear of the wall
    before and after the prediction, increments of up to ``P_TINCFREE`` / ``P_RINCFREE`` are
    taken: there the predictors are exact and one Newton iteration confirms them.
    """
    pos, lam, _mult, anchor, _nlag, scal = st
    prm, saved, trial, out = wire.prm, work.saved, work.trial, tally.out
    seg = prm[P_SEG]
    iters = int(prm[P_ITERS])
    out[:] = 0.0
    axis = -wire.d0  # + rotation = counter-clockwise seen from the proximal end
    nf = n_free(scal[0], seg)
    clear = node_stats(pos, nf, wire, work)[2]
    # Whether two wire segments were within the self-contact margin at the last solve (unknown
    # at the start: check); when not, a prediction cannot make them cross.
    near_self = True
    # Rotation.
    left = rotation
    while abs(left) > 1e-12:
        nf = n_free(scal[0], seg)
        copy_nodes(st, saved, nf + 2)
        big = clear > _FREE_CLEARANCE_MM and prm[P_RINCFREE] > prm[P_RINC]
        while True:
            inc = prm[P_RINCFREE] if big else prm[P_RINC]
            dr = math.copysign(min(abs(left), inc), left)
            predict_rotation(pos, nf, dr, wire)
            if not big:
                break
            if node_stats(pos, nf, wire, work)[2] > _FREE_CLEARANCE_MM:
                break
            copy_nodes(saved, st, nf + 2)
            big = False
        project_out(pos, nf, wire)
        restore_lengths(pos, nf, seg)
        if near_self and _self_penetration(pos, nf, prm, work.pairs) > prm[P_PENTOL]:
            copy_nodes(saved, st, nf + 2)  # a folded tip swung through
        scal[1] += dr
        left -= dr
        u0 = rotate_about(wire.uref, axis, scal[1])
        conv, bad, npairs = _increment(st, nf, u0, iters, wire, work, tally)
        near_self = npairs > 0 or prm[P_SELF] < 0.5
        if bad:
            copy_nodes(saved, st, nf + 2)
            out[O_NONFINITE] += 1.0
            continue
        stats = node_stats(pos, nf, wire, work)
        clear = _accept(st, nf, wire, work, tally, conv, npairs, stats)
    out[O_ROT] = rotation
    # Translation.
    u0 = rotate_about(wire.uref, axis, scal[1])
    target = min(max(scal[0] + translation, prm[P_MINLEN]), prm[P_MAXLEN])
    if abs(target - (scal[0] + translation)) > 1e-9:
        out[O_CLAMP] = 1.0
    remaining = target - scal[0]
    inc = prm[P_TINC]
    executed = 0.0
    while abs(remaining) > 1e-9:
        nf_old = n_free(scal[0], seg)
        big = clear > _FREE_CLEARANCE_MM and prm[P_TINCFREE] > inc
        while True:
            du = math.copysign(min(abs(remaining), prm[P_TINCFREE] if big else inc), remaining)
            new_len = scal[0] + du
            nf = n_free(new_len, seg)
            ncopy = max(nf, nf_old) + 3
            copy_nodes(st, saved, ncopy)
            trial[:ncopy] = pos[:ncopy]
            for careful in (False, True):
                predict(pos, trial, nf, du, new_len, careful, wire)
                # Interpolated chords of a curved shape are a little short (at ks ~ 1e4 N/mm
                # that would start the solve with tens of N of spurious compression), and the
                # extrapolated tip may be in the wall: restore lengths and push nodes out.
                cleanup(pos, nf, wire)
                restore_lengths(pos, nf, seg)
                if not near_self or _self_penetration(pos, nf, prm, work.pairs) <= prm[P_PENTOL]:
                    break  # (a folded tip carried rigidly may cross the shaft: then careful)
            if not big:
                break
            if node_stats(pos, nf, wire, work)[2] > _FREE_CLEARANCE_MM:
                break
            copy_nodes(saved, st, ncopy)
            big = False
        # Friction state follows the material points; nodes fresh from the sheath have none.
        for k in range(nf_old, nf):
            lam[k] = 0.0
            for a in range(3):
                anchor[k, a] = pos[k, a]
        conv, bad, npairs = _increment(st, nf, u0, iters, wire, work, tally)
        near_self = npairs > 0 or prm[P_SELF] < 0.5
        jam = bad
        stats = (0.0, 0.0, 0.0)
        if not bad:
            stats = node_stats(pos, nf, wire, work)
            # Axial force the drive has to deliver at the sheath (compression when pushing).
            dx = pos[nf - 1, 0] - pos[nf, 0]
            dy = pos[nf - 1, 1] - pos[nf, 1]
            dz = pos[nf - 1, 2] - pos[nf, 2]
            force = prm[P_KS] * (math.sqrt(dx * dx + dy * dy + dz * dz) - seg)
            if du > 0.0:
                force = -force
            jam = force > prm[P_FPUSH] or stats[0] > prm[P_PENSTALL] or stats[1] > prm[P_STRSTALL]
        else:
            out[O_NONFINITE] += 1.0
        if jam:
            copy_nodes(saved, st, ncopy)
            clear = 0.0  # (the restored state is not clear: it jammed from there)
            inc *= 0.5
            if inc < prm[P_MININC]:
                out[O_STALL] = 1.0
                break
            continue
        scal[0] = new_len
        remaining -= du
        executed += du
        clear = _accept(st, nf, wire, work, tally, conv, npairs, stats)
    out[O_TRANS] = executed


@_jit
def settle_kernel(st, max_iter, wire, work, tally):
    """Solve one increment with the base held still (a freshly laid-out wire, or new loads),
    at most ``max_iter`` Newton iterations; ``tally`` as for :func:`step_kernel`."""
    tally.out[:] = 0.0
    nf = n_free(st.scal[0], wire.prm[P_SEG])
    u0 = rotate_about(wire.uref, -wire.d0, st.scal[1])
    conv, bad, npairs = _increment(st, nf, u0, max_iter, wire, work, tally)
    if bad:
        tally.out[O_NONFINITE] = 1.0
        return
    _accept(st, nf, wire, work, tally, conv, npairs, node_stats(st.pos, nf, wire, work))
