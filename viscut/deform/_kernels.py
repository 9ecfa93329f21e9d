"""numba kernels of the mass-spring model (eq. 1) and its knife contact.

Private: arrays in, results written to ``out``; the public API is in ``model.py`` and
``solve.py``. Every kernel has a plain numpy reference in ``model.py`` that tests compare
against. Serial loops: on this 2-core VM the serial kernel is steady and fast (a scatter-add
over springs does not parallelise without atomics).

Blade geometry is passed as ``blade = [R_obj_knife (9, row-major), p_obj_knife (3), length,
height, contact_radius, contact_stiffness]`` (16 floats): the blade is the quadrilateral
x in [-length, 0], y = 0, z in [0, height] of the knife frame; nodes closer to it than
``contact_radius`` are pushed out by a penalty of ``contact_stiffness`` (N/m).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --- eq. (1): sum over neighbours of k_ij * Delta_ij --------------------------------------


@njit(cache=True, inline="always")
def _scatter_pair(out, i, j, c, dx, dy, dz):  # pragma: no cover
    """out[i] += c d, out[j] -= c d: one spring's contribution to both of its nodes."""
    out[i, 0] += c * dx
    out[i, 1] += c * dy
    out[i, 2] += c * dz
    out[j, 0] -= c * dx
    out[j, 1] -= c * dy
    out[j, 2] -= c * dz


@njit(cache=True, nogil=True, fastmath=False)
def spring_delta_sum(pos, springs, rest_len, weight, out):  # pragma: no cover - jitted
    """out[i] = sum_j weight_ij * Delta_ij, Delta_ij = (|x_i - x_j| - L_ij) (x_i - x_j)/|x_i - x_j|.

    With ``weight = k_ij`` this is minus the spring force on each node; with
    ``weight = k_ij / k`` it is the neighbour sum of eq. (1) and (9).
    """
    out[:] = 0.0
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        dx = pos[i, 0] - pos[j, 0]
        dy = pos[i, 1] - pos[j, 1]
        dz = pos[i, 2] - pos[j, 2]
        l = np.sqrt(dx * dx + dy * dy + dz * dz)
        if l > 0.0:
            _scatter_pair(out, i, j, weight[s] * (l - rest_len[s]) / l, dx, dy, dz)


@njit(cache=True, nogil=True)
def explicit_step(pos, springs, rest_len, weight, theta1, grav_step, free, work, out):  # pragma: no cover
    """One step of eq. (1): out = pos - theta1 * sum_j w_ij Delta_ij + grav_step on free nodes.

    ``grav_step`` (3,) is theta2 * g_vec (m), with g_vec the gravity vector (pointing down).
    ``work`` (n, 3) is scratch. Fixed nodes are copied unchanged.
    """
    spring_delta_sum(pos, springs, rest_len, weight, work)
    for i in range(pos.shape[0]):
        if free[i]:
            for d in range(3):
                out[i, d] = pos[i, d] - theta1 * work[i, d] + grav_step[d]
        else:
            for d in range(3):
                out[i, d] = pos[i, d]


# --- knife contact: springs routed around the blade's edges -------------------------------


@njit(cache=True, nogil=True)
def _to_local(blade, x0, x1, x2):  # pragma: no cover
    # q = R^T (x - p)
    d0 = x0 - blade[9]
    d1 = x1 - blade[10]
    d2 = x2 - blade[11]
    return (
        blade[0] * d0 + blade[3] * d1 + blade[6] * d2,
        blade[1] * d0 + blade[4] * d1 + blade[7] * d2,
        blade[2] * d0 + blade[5] * d1 + blade[8] * d2,
    )


@njit(cache=True, nogil=True)
def _edge_path(L, H, edge, ai, bi, ci, aj, bj, cj):  # pragma: no cover
    """Shortest path from a to b (local coords) over one blade edge: (length, ex, ez).

    Edges: 0 bottom (z = 0, the cutting edge), 1 front (x = 0), 2 back (x = -L), 3 top (z = H).
    Along a line the path length is convex in the crossing coordinate t, minimal at
    t = ta + (tb - ta) ra / (ra + rb) (r: distances of the end points to the line); clamping
    to the edge's extent gives the minimum over the segment.
    """
    if edge == 0 or edge == 3:
        zl = 0.0 if edge == 0 else H
        ra = np.sqrt(bi * bi + (ci - zl) ** 2)
        rb = np.sqrt(bj * bj + (cj - zl) ** 2)
        t = ai if ra + rb == 0.0 else ai + (aj - ai) * ra / (ra + rb)
        t = min(0.0, max(-L, t))
        ex, ez = t, zl
    else:
        xl = 0.0 if edge == 1 else -L
        ra = np.sqrt(bi * bi + (ai - xl) ** 2)
        rb = np.sqrt(bj * bj + (aj - xl) ** 2)
        t = ci if ra + rb == 0.0 else ci + (cj - ci) * ra / (ra + rb)
        t = min(H, max(0.0, t))
        ex, ez = xl, t
    la = np.sqrt((ai - ex) ** 2 + bi * bi + (ci - ez) ** 2)
    lb = np.sqrt((aj - ex) ** 2 + bj * bj + (cj - ez) ** 2)
    return la + lb, ex, ez


@njit(cache=True, nogil=True)
def _crosses_quad(blade, ai, bi, ci, aj, bj, cj):  # pragma: no cover
    """Does the segment (local coords a, b) cross the blade quad? End points with y >= 0 are
    on the + side (as ``knife.segment_crosses_blade``)."""
    if (bi >= 0.0) == (bj >= 0.0):
        return False
    s = bi / (bi - bj)
    cx = ai + s * (aj - ai)
    cz = ci + s * (cj - ci)
    return not (cx < -blade[12] or cx > 0.0 or cz < 0.0 or cz > blade[13])


@njit(cache=True, nogil=True)
def _blade_distance(blade, a, b, c):  # pragma: no cover
    """Distance of a node (local coords) from the blade quad and the unit normal pointing
    from the quad to it (local coords): (dist, na, nb, nc). On the blade itself: + side."""
    da = a - min(0.0, max(-blade[12], a))
    dc = c - min(blade[13], max(0.0, c))
    dist = np.sqrt(da * da + b * b + dc * dc)
    if dist > 1e-12 * blade[14]:
        return dist, da / dist, b / dist, dc / dist
    return dist, 0.0, 1.0, 0.0


@njit(cache=True, nogil=True)
def _wrap_point(blade, ai, bi, ci, aj, bj, cj):  # pragma: no cover
    """If the segment (local coords a, b) crosses the blade, the wrap point e (local) on the
    blade's edge over which the path a -> e -> b is shortest; returns (hit, ex, ez, edge_id).

    Taking the shortest of the four edge paths (not the edge nearest the crossing point)
    keeps the contact energy continuous when a spring's route switches edges.
    """
    L = blade[12]
    H = blade[13]
    if not _crosses_quad(blade, ai, bi, ci, aj, bj, cj):
        return False, 0.0, 0.0, -1
    best, bx, bz = _edge_path(L, H, 0, ai, bi, ci, aj, bj, cj)
    edge = 0
    for k in range(1, 4):
        l, ex, ez = _edge_path(L, H, k, ai, bi, ci, aj, bj, cj)
        if l < best:
            best, bx, bz, edge = l, ex, ez, k
    return True, bx, bz, edge


# rounding of the blade's edges and corners for springs routed over it, relative to the
# contact radius: the soft minimum's length scale and the engagement width
# (``_routed_spring``, ``_engagement``)
SOFTMIN_SCALE = 0.1


@njit(cache=True, inline="always")
def _smoothstep(u):  # pragma: no cover
    """S(u) = 3u^2 - 2u^3 on [0, 1] (0 below, 1 above) and dS/du."""
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    return u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u)


@njit(cache=True, nogil=True)
def _engagement(blade, ai, bi, ci, aj, bj, cj, dphi):  # pragma: no cover
    """How far a crossing spring is engaged by the blade, phi in [0, 1], and d phi / d(local
    coordinates of its two ends) into ``dphi`` (6,): [a_i, b_i, c_i, a_j, b_j, c_j].

    The crossing point (cx, cz) of the segment with the blade plane has distances
    d = (cz, -cx, cx + L, H - cz) inside the quad's four edges; phi = prod_k S(d_k / w) with
    w = SOFTMIN_SCALE * contact radius (0.1 mm by default: the edges stay sharp on the scale
    of the mesh). Inside the quad phi = 1 (the spring is routed over the blade); it goes
    smoothly to 0 as the crossing point leaves over an edge. With the soft-minimum route of
    ``_routed_spring`` this keeps the length continuous there (the soft minimum is slightly
    below the straight length where the crossing point leaves the quad).
    """
    L = blade[12]
    H = blade[13]
    w = SOFTMIN_SCALE * blade[14]
    den = bi - bj
    s = bi / den
    ds_bi = -bj / (den * den)
    ds_bj = bi / (den * den)
    cx = ai + s * (aj - ai)
    cz = ci + s * (cj - ci)
    # d(cx), d(cz) with respect to [ai, bi, ci, aj, bj, cj]
    dcx = (1.0 - s, (aj - ai) * ds_bi, 0.0, s, (aj - ai) * ds_bj, 0.0)
    dcz = (0.0, (cj - ci) * ds_bi, 1.0 - s, 0.0, (cj - ci) * ds_bj, s)
    S0, D0 = _smoothstep(cz / w)
    S1, D1 = _smoothstep(-cx / w)
    S2, D2 = _smoothstep((cx + L) / w)
    S3, D3 = _smoothstep((H - cz) / w)
    phi = S0 * S1 * S2 * S3
    for k in range(6):
        dphi[k] = 0.0
    if phi == 0.0:
        return 0.0
    c0 = D0 / w * S1 * S2 * S3  # d phi / d cz through d0 = cz
    c1 = S0 * D1 / w * S2 * S3  # d phi / d(-cx)
    c2 = S0 * S1 * D2 / w * S3  # d phi / d(cx + L)
    c3 = S0 * S1 * S2 * D3 / w  # d phi / d(H - cz)
    for k in range(6):
        dphi[k] = (c2 - c1) * dcx[k] + (c0 - c3) * dcz[k]
    return phi


@njit(cache=True, nogil=True)
def _routed_spring(blade, pos, i, j, li_loc, lj_loc, k, rest, gi, gj, e):  # pragma: no cover
    """A spring whose segment crosses the blade plane: (hit, phi, l, f).

    Routed length: the shortest path over each of the blade's four edges, l_k with point e_k
    (``_edge_path``), combined by a soft minimum
    ``l_w = -tau log sum_k exp(-l_k / tau)`` (tau = SOFTMIN_SCALE * contact radius, within
    tau log 4 of the true minimum). A hard minimum has a kink where two routes tie. A
    compressed spring (l < L) wants its route *longer*, so it comes to rest on that kink
    with a nonzero gradient (the knife's heel produced such states). The soft minimum is a
    blade with corners rounded over tau.

    Length used: l = l_s + phi (l_w - l_s), the straight length blended into the routed one
    by the engagement phi (``_engagement``, over the same width tau). This keeps l continuous
    where the crossing point leaves the quad.

    ``gi``, ``gj`` get dl/dx_i, dl/dx_j (object frame):
    (1 - phi) e_s + phi sum_k w_k u_k + (l_w - l_s) grad phi, with u_k the unit vectors from
    e_k and w_k the soft-min weights (by the envelope theorem the e_k's own motion does not
    enter). ``e`` gets sum_k w_k e_k (object frame). f = k (l - rest). ``hit`` is geometric:
    the segment crosses the quad. Not hit: the caller treats the spring as straight.
    """
    ai, bi, ci = li_loc[0], li_loc[1], li_loc[2]
    aj, bj, cj = lj_loc[0], lj_loc[1], lj_loc[2]
    if not _crosses_quad(blade, ai, bi, ci, aj, bj, cj):
        return False, 0.0, 0.0, 0.0
    L = blade[12]
    H = blade[13]
    tau = SOFTMIN_SCALE * blade[14]
    dphi = np.empty(6)
    phi = _engagement(blade, ai, bi, ci, aj, bj, cj, dphi)
    lk = np.empty(4)
    xk = np.empty(4)
    zk = np.empty(4)
    for q in range(4):
        lk[q], xk[q], zk[q] = _edge_path(L, H, q, ai, bi, ci, aj, bj, cj)
    lmin = lk.min()
    wsum = 0.0
    wk = np.empty(4)
    for q in range(4):
        wk[q] = np.exp(-(lk[q] - lmin) / tau)
        wsum += wk[q]
    lw = lmin - tau * np.log(wsum)
    ls = 0.0
    for d in range(3):
        ls += (pos[i, d] - pos[j, d]) ** 2
        e[d] = 0.0
        gi[d] = 0.0
        gj[d] = 0.0
    ls = np.sqrt(ls)
    for q in range(4):
        w = wk[q] / wsum
        if w < 1e-300:
            continue
        eq0 = blade[9] + blade[0] * xk[q] + blade[2] * zk[q]
        eq1 = blade[10] + blade[3] * xk[q] + blade[5] * zk[q]
        eq2 = blade[11] + blade[6] * xk[q] + blade[8] * zk[q]
        di0, di1, di2 = pos[i, 0] - eq0, pos[i, 1] - eq1, pos[i, 2] - eq2
        dj0, dj1, dj2 = pos[j, 0] - eq0, pos[j, 1] - eq1, pos[j, 2] - eq2
        ni = np.sqrt(di0 * di0 + di1 * di1 + di2 * di2)
        nj = np.sqrt(dj0 * dj0 + dj1 * dj1 + dj2 * dj2)
        ci_ = w * phi / ni if ni > 0.0 else 0.0
        cj_ = w * phi / nj if nj > 0.0 else 0.0
        gi[0] += ci_ * di0
        gi[1] += ci_ * di1
        gi[2] += ci_ * di2
        gj[0] += cj_ * dj0
        gj[1] += cj_ * dj1
        gj[2] += cj_ * dj2
        e[0] += w * eq0
        e[1] += w * eq1
        e[2] += w * eq2
    dl = lw - ls
    l = ls + phi * dl
    for d in range(3):
        es = (pos[i, d] - pos[j, d]) / ls if ls > 0.0 else 0.0
        # grad phi in the object frame: R (d phi / d local)
        gpi = blade[3 * d] * dphi[0] + blade[3 * d + 1] * dphi[1] + blade[3 * d + 2] * dphi[2]
        gpj = blade[3 * d] * dphi[3] + blade[3 * d + 1] * dphi[4] + blade[3 * d + 2] * dphi[5]
        gi[d] += (1.0 - phi) * es + dl * gpi
        gj[d] += -(1.0 - phi) * es + dl * gpj
    return True, phi, l, k * (l - rest)


@njit(cache=True, nogil=True)
def gravity_energy(pos, node_mass, grav, grad):  # pragma: no cover
    """-sum_i m_i g.x_i, shared by the spring model and the FEM plant; sets ``grad`` to its
    gradient (the other terms add theirs)."""
    E = 0.0
    for i in range(pos.shape[0]):
        m = node_mass[i]
        for d in range(3):
            grad[i, d] = -m * grav[d]
            E -= m * grav[d] * pos[i, d]
    return E


@njit(cache=True, nogil=True)
def blade_penalty(pos, blade, loc, grad, E):  # pragma: no cover
    """The blade's contact penalty, shared by the spring model and the FEM plant: nodes are
    kept out of the blade (a slab of half-thickness r0 = ``blade[14]`` around the quad) by
    kc/2 (r0 - dist)^2, kc = ``blade[15]``. Writes every node's blade-local coordinates into
    ``loc`` (n, 3) (the routed springs reuse them), adds the penalty's gradient to ``grad`` and
    returns ``E`` plus its energy (added node by node, so that the sum is the same whichever
    model calls it)."""
    r0 = blade[14]
    kc = blade[15]
    for i in range(pos.shape[0]):
        a, b, c = _to_local(blade, pos[i, 0], pos[i, 1], pos[i, 2])
        loc[i, 0] = a
        loc[i, 1] = b
        loc[i, 2] = c
        if abs(b) >= r0:  # dist >= |b|: no penalty (skips the distance's root and divisions)
            continue
        dist, na, nb, nc = _blade_distance(blade, a, b, c)
        if dist < r0:
            pen = r0 - dist
            E += 0.5 * kc * pen * pen
            # dE/dx = -kc pen n (n in local coords, rotated back: R n)
            for d in range(3):
                grad[i, d] -= kc * pen * (blade[3 * d] * na + blade[3 * d + 1] * nb + blade[3 * d + 2] * nc)
    return E


@njit(cache=True, nogil=True)
def energy_grad(pos, springs, rest_len, stiff, node_mass, grav, blade, use_blade, grad, wrapped):  # pragma: no cover
    """Potential energy (J) and its gradient (n, 3) of the springs, gravity and the knife.

    E = sum_s k_s/2 (l_s - L_s)^2 - sum_i m_i g.x_i. A spring whose straight segment crosses
    the blade is routed over its edges, with the length and gradient of ``_routed_spring``
    (the blade pushes it); ``wrapped[s]`` is set to 1 for such springs. Nodes nearer the
    blade than the contact radius are pushed out by the penalty.
    """
    # blade-local coordinates of every node, computed once (each spring reuses two)
    loc = np.empty((pos.shape[0] if use_blade else 0, 3))
    E = gravity_energy(pos, node_mass, grav, grad)  # sets every row of grad
    if use_blade:
        E = blade_penalty(pos, blade, loc, grad, E)
    gi = np.empty(3)
    gj = np.empty(3)
    e = np.empty(3)
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        hit = False
        wrapped[s] = 0
        # the sign test first, then the quad on scalars: passing rows of ``loc`` (views) to
        # ``_routed_spring`` for every spring across the blade's plane (hundreds, most outside
        # the quad) would cost a large share of this kernel for the same result
        if (
            use_blade
            and (loc[i, 1] >= 0.0) != (loc[j, 1] >= 0.0)
            and _crosses_quad(blade, loc[i, 0], loc[i, 1], loc[i, 2], loc[j, 0], loc[j, 1], loc[j, 2])
        ):
            hit, phi, l, f = _routed_spring(blade, pos, i, j, loc[i], loc[j], stiff[s], rest_len[s], gi, gj, e)
        if hit:
            wrapped[s] = 1
            E += 0.5 * f * (l - rest_len[s])
            for d in range(3):
                grad[i, d] += f * gi[d]
                grad[j, d] += f * gj[d]
        else:
            dx = pos[i, 0] - pos[j, 0]
            dy = pos[i, 1] - pos[j, 1]
            dz = pos[i, 2] - pos[j, 2]
            l = np.sqrt(dx * dx + dy * dy + dz * dz)
            dl = l - rest_len[s]
            E += 0.5 * stiff[s] * dl * dl
            if l > 0.0:
                _scatter_pair(grad, i, j, stiff[s] * dl / l, dx, dy, dz)
    return E


@njit(cache=True, nogil=True)
def blade_contact(pos, springs, rest_len, stiff, blade, out_strain, out_point, out_force):  # pragma: no cover
    """For every spring: its routed strain (l/L - 1 with the engagement-blended length of
    ``_routed_spring``, or NaN if the blade does not engage it), the wrap point (object frame)
    and the force it puts on the blade (object frame, N): minus the spring's forces on its two
    nodes, f (dl/dx_i + dl/dx_j).

    Only the engaged springs' rows of ``out_point`` and ``out_force`` are written. The
    blade-local coordinates of every node are computed once, as in ``energy_grad``."""
    gi = np.empty(3)
    gj = np.empty(3)
    e = np.empty(3)
    loc = np.empty((pos.shape[0], 3))
    for i in range(pos.shape[0]):
        a, b, c = _to_local(blade, pos[i, 0], pos[i, 1], pos[i, 2])
        loc[i, 0] = a
        loc[i, 1] = b
        loc[i, 2] = c
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        hit = False
        if (loc[i, 1] >= 0.0) != (loc[j, 1] >= 0.0) and _crosses_quad(  # as in energy_grad
            blade, loc[i, 0], loc[i, 1], loc[i, 2], loc[j, 0], loc[j, 1], loc[j, 2]
        ):
            hit, phi, l, f = _routed_spring(blade, pos, i, j, loc[i], loc[j], stiff[s], rest_len[s], gi, gj, e)
        if not hit:
            out_strain[s] = np.nan
            continue
        out_strain[s] = l / rest_len[s] - 1.0
        for d in range(3):
            out_point[s, d] = e[d]
            out_force[s, d] = f * (gi[d] + gj[d])


@njit(cache=True, nogil=True)
def node_contact(pos, blade, out_point, out_force):  # pragma: no cover
    """The nodes nearer the blade quad than the contact radius (the penalty of
    ``energy_grad``): for each, the nearest point of the quad (object frame) and the force
    the node puts on the blade, -kc (r0 - dist) n (object frame, N), into the first rows of
    ``out_point``, ``out_force`` (n, 3). Returns how many. Reference:
    ``viscut.deform.knife._node_contact_ref``."""
    r0 = blade[14]
    kc = blade[15]
    m = 0
    for i in range(pos.shape[0]):
        a, b, c = _to_local(blade, pos[i, 0], pos[i, 1], pos[i, 2])
        dist, na, nb, nc = _blade_distance(blade, a, b, c)
        if not dist < r0:
            continue
        ca = min(0.0, max(-blade[12], a))
        cc = min(blade[13], max(0.0, c))
        fm = -kc * (r0 - dist)
        for d in range(3):
            # local -> object frame: x = R q + p, R row-major in blade[0:9]
            out_point[m, d] = blade[3 * d] * ca + blade[3 * d + 2] * cc + blade[9 + d]
            out_force[m, d] = fm * (blade[3 * d] * na + blade[3 * d + 1] * nb + blade[3 * d + 2] * nc)
        m += 1
    return m


@njit(cache=True, nogil=True)
def wrench_sum(points, forces, npts, nfrc, n_node, origin, out):  # pragma: no cover
    """out[:3] = total force, out[3:] = total torque about ``origin`` of every row of
    (points, forces) and the first ``n_node`` rows of (npts, nfrc)."""
    for d in range(6):
        out[d] = 0.0
    nr = points.shape[0]
    for k in range(nr + n_node):
        if k < nr:
            px, py, pz = points[k, 0] - origin[0], points[k, 1] - origin[1], points[k, 2] - origin[2]
            fx, fy, fz = forces[k, 0], forces[k, 1], forces[k, 2]
        else:
            s = k - nr
            px, py, pz = npts[s, 0] - origin[0], npts[s, 1] - origin[1], npts[s, 2] - origin[2]
            fx, fy, fz = nfrc[s, 0], nfrc[s, 1], nfrc[s, 2]
        out[0] += fx
        out[1] += fy
        out[2] += fz
        out[3] += py * fz - pz * fy
        out[4] += pz * fx - px * fz
        out[5] += px * fy - py * fx


# --- L-BFGS helpers (ring buffers of (history, m, 3) pairs) --------------------------------


@njit(cache=True, nogil=True)
def vdot(a, b):  # pragma: no cover
    """sum_ij a_ij b_ij of two C-contiguous arrays: BLAS's dot (as numpy's ``vdot``); a plain
    loop's sum is bound by the latency of its additions, BLAS's is not."""
    return np.dot(a.reshape(a.size), b.reshape(b.size))


@njit(cache=True, nogil=True)
def _dot(a, b, blas):  # pragma: no cover
    """sum_ij a_ij b_ij of two (n, 3) arrays: :func:`vdot`, or (``blas`` False) a plain loop."""
    if blas:
        return vdot(a, b)
    s = 0.0
    for i in range(a.shape[0]):
        for d in range(3):
            s += a[i, d] * b[i, d]
    return s


@njit(cache=True, nogil=True)
def lbfgs_first_loop(g, S, Y, rho, count, head, alpha, q, blas=False):  # pragma: no cover
    """q = g, then the first loop of the two-loop recursion (newest pair first). ``blas``:
    the dot products by BLAS (the one-call solve, ``_lbfgs``), else by a plain loop (the
    Python loop of ``EquilibriumSolver.solve``, whose FEM solves of a badly conditioned
    cut, ``test_fem``, converge or stall depending on these sums' rounding)."""
    h = S.shape[0]
    q[:] = g
    for k in range(count):
        p = (head - 1 - k) % h
        Sp = S[p]
        Yp = Y[p]
        a = _dot(Sp, q, blas) * rho[p]
        alpha[p] = a
        for i in range(q.shape[0]):
            for d in range(3):
                q[i, d] -= a * Yp[i, d]


@njit(cache=True, nogil=True)
def lbfgs_second_loop(r, S, Y, rho, count, head, alpha, blas=False):  # pragma: no cover
    """The second loop (oldest pair first), in place on r = H0 q (``blas``: as above)."""
    h = S.shape[0]
    for k in range(count - 1, -1, -1):
        p = (head - 1 - k) % h
        Sp = S[p]
        Yp = Y[p]
        c = alpha[p] - rho[p] * _dot(Yp, r, blas)
        for i in range(r.shape[0]):
            for d in range(3):
                r[i, d] += c * Sp[i, d]


@njit(cache=True, nogil=True)
def force_magnitude_norm(pos, springs, rest_len, stiff, free_idx, mag):  # pragma: no cover
    """|(sum over each free node's springs of k |l - L|)|_2: the residual's force scale."""
    mag[:] = 0.0
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        dx = pos[i, 0] - pos[j, 0]
        dy = pos[i, 1] - pos[j, 1]
        dz = pos[i, 2] - pos[j, 2]
        f = stiff[s] * abs(np.sqrt(dx * dx + dy * dy + dz * dz) - rest_len[s])
        mag[i] += f
        mag[j] += f
    t = 0.0
    for k in range(free_idx.shape[0]):
        v = mag[free_idx[k]]
        t += v * v
    return np.sqrt(t)


@njit(cache=True, nogil=True)
def graph_labels(n, pairs, label):  # pragma: no cover (numba)
    """Connected components of the graph on n vertices with edges ``pairs`` (m, 2) by union-find;
    ``label`` (n,) int32 numbers them in the order of their smallest vertex, as
    ``scipy.sparse.csgraph.connected_components`` does (the reference, tested). Returns the
    count. A cut's equilibrium solve prepares with it (scipy's call, with its sparse
    matrix, took about 0.65 ms per cut)."""
    parent = np.arange(n)
    for e in range(pairs.shape[0]):
        a = pairs[e, 0]
        b = pairs[e, 1]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            if a < b:
                parent[b] = a
            else:
                parent[a] = b
    count = 0
    for v in range(n):
        label[v] = -1
    for v in range(n):
        r = v
        while parent[r] != r:
            r = parent[r]
        if label[r] < 0:
            label[r] = count
            count += 1
        label[v] = label[r]
    return count
