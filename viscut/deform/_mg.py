"""numba kernels of the two-grid preconditioner (see ``precond.py``).

Private. Node-block (3x3) storage: a symmetric block is 6 floats ``xx, yy, zz, xy, xz, yz``.
The fine operator is never assembled as a sparse matrix: Gauss-Seidel sweeps and products
walk each node's incident springs (``adj_*``, a CSR of the spring graph) and rebuild the
off-diagonal blocks from a few numbers per spring, which keeps the working set in cache.

Fused multiply-adds (``fastmath={"contract"}``) are allowed in the cycle's kernels only
(``cycle_down``, ``cycle_up`` and the sweeps, restriction and prolongation they call, and
nothing else): numba applies a function's fast-math flags to the callees it compiles into it,
so a contracted caller of ``_kernels`` helpers would change those helpers' rounding for every
other caller too, depending on which compiled first (seen: the energy's gradient at an exact
rest state was 1e-16 instead of 0 after a contracted solve had compiled it). The cycle's
rounding only changes the preconditioner, never the equilibrium the solver converges to.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from viscut.deform._kernels import _blade_distance, _crosses_quad, _engagement, _to_local, _wrap_point


@njit(cache=True, nogil=True)
def hessian_parts(pos, springs, rest_len, stiff, blade, use_blade, node_extra, B, W, wslot):  # pragma: no cover
    """The (PSD-projected) Hessian of ``_kernels.energy_grad`` at ``pos``, in parts.

    Straight spring s: block ``B[s] = k ((1 - t) e e^T + t I)``, t = max(0, 1 - L/l); its
    node-pair coupling is -B. A spring routed over the blade (``wslot[s] = 1``) stores
    ``W[s] = [u_i (3), u_j (3), k, f/l_i, f/l_j]`` (u the unit vectors from the wrap point,
    f = max(0, k (l - L))): blocks ``H_ii = k u_i u_i^T + f/l_i (I - u_i u_i^T)``, the same
    for j, and ``H_ij = k u_i u_j^T``. ``node_extra`` (n, 6) gets the blade's node penalty
    ``k_c n n^T`` added (the caller initialises it, e.g. with the proximal term).
    """
    n = pos.shape[0]
    loc = np.empty((n if use_blade else 0, 3))
    if use_blade:
        r0 = blade[14]
        kc = blade[15]
        for i in range(n):
            a, b, c = _to_local(blade, pos[i, 0], pos[i, 1], pos[i, 2])
            loc[i, 0] = a
            loc[i, 1] = b
            loc[i, 2] = c
            if abs(b) >= r0:  # as _kernels.energy_grad: dist >= |b|
                continue
            dist, na, nb, nc = _blade_distance(blade, a, b, c)
            if dist < r0:
                v0 = blade[0] * na + blade[1] * nb + blade[2] * nc
                v1 = blade[3] * na + blade[4] * nb + blade[5] * nc
                v2 = blade[6] * na + blade[7] * nb + blade[8] * nc
                node_extra[i, 0] += kc * v0 * v0
                node_extra[i, 1] += kc * v1 * v1
                node_extra[i, 2] += kc * v2 * v2
                node_extra[i, 3] += kc * v0 * v1
                node_extra[i, 4] += kc * v0 * v2
                node_extra[i, 5] += kc * v1 * v2
    dphi = np.empty(6)
    for s in range(springs.shape[0]):
        i = springs[s, 0]
        j = springs[s, 1]
        wslot[s] = 0
        hit = False
        if (
            use_blade
            and (loc[i, 1] >= 0.0) != (loc[j, 1] >= 0.0)
            and _crosses_quad(  # as _kernels.energy_grad
                blade, loc[i, 0], loc[i, 1], loc[i, 2], loc[j, 0], loc[j, 1], loc[j, 2]
            )
        ):
            hit, ex, ez, edge = _wrap_point(blade, loc[i, 0], loc[i, 1], loc[i, 2], loc[j, 0], loc[j, 1], loc[j, 2])
            # a spring the blade engages less than halfway is linearised as straight
            if hit and _engagement(blade, loc[i, 0], loc[i, 1], loc[i, 2], loc[j, 0], loc[j, 1], loc[j, 2], dphi) < 0.5:
                hit = False
        k = stiff[s]
        if hit:
            e0 = blade[9] + blade[0] * ex + blade[2] * ez
            e1 = blade[10] + blade[3] * ex + blade[5] * ez
            e2 = blade[11] + blade[6] * ex + blade[8] * ez
            ui0 = pos[i, 0] - e0
            ui1 = pos[i, 1] - e1
            ui2 = pos[i, 2] - e2
            uj0 = pos[j, 0] - e0
            uj1 = pos[j, 1] - e1
            uj2 = pos[j, 2] - e2
            li = max(np.sqrt(ui0 * ui0 + ui1 * ui1 + ui2 * ui2), 1e-12)
            lj = max(np.sqrt(uj0 * uj0 + uj1 * uj1 + uj2 * uj2), 1e-12)
            f = max(0.0, k * (li + lj - rest_len[s]))
            wslot[s] = 1
            W[s, 0] = ui0 / li
            W[s, 1] = ui1 / li
            W[s, 2] = ui2 / li
            W[s, 3] = uj0 / lj
            W[s, 4] = uj1 / lj
            W[s, 5] = uj2 / lj
            W[s, 6] = k
            W[s, 7] = f / li
            W[s, 8] = f / lj
        else:
            dx = pos[i, 0] - pos[j, 0]
            dy = pos[i, 1] - pos[j, 1]
            dz = pos[i, 2] - pos[j, 2]
            l = np.sqrt(dx * dx + dy * dy + dz * dz)
            if l > 0.0:
                dx /= l
                dy /= l
                dz /= l
                t = max(0.0, 1.0 - rest_len[s] / l)
            else:
                t = 0.0
            a = k * (1.0 - t)
            B[s, 0] = a * dx * dx + k * t
            B[s, 1] = a * dy * dy + k * t
            B[s, 2] = a * dz * dz + k * t
            B[s, 3] = a * dx * dy
            B[s, 4] = a * dx * dz
            B[s, 5] = a * dy * dz


@njit(cache=True, nogil=True)
def linearise(
    pos,
    springs,
    rest_len,
    stiff,
    blade,
    use_blade,
    prox,
    free_nodes,
    adj_ptr,
    adj_spring,
    adj_first,
    B,
    W,
    wslot,
    node_extra,
    reg,
    D,
    Dinv,
    AB,
    AW,
):  # pragma: no cover
    """The smoother's operator at ``pos`` (``TwoGrid.update``, and the one-call solve's):
    ``node_extra`` set to the proximal term ``prox`` (n,), then :func:`hessian_parts` and
    :func:`diag_blocks`."""
    node_extra[:] = 0.0
    for i in range(node_extra.shape[0]):
        node_extra[i, 0] = prox[i]
        node_extra[i, 1] = prox[i]
        node_extra[i, 2] = prox[i]
    hessian_parts(pos, springs, rest_len, stiff, blade, use_blade, node_extra, B, W, wslot)
    diag_blocks(free_nodes, adj_ptr, adj_spring, adj_first, B, W, wslot, node_extra, reg, D, Dinv, AB, AW)


@njit(cache=True, inline="always")
def _wrap_diag(W, s, first):  # pragma: no cover
    """The diagonal block H_ii (first end) or H_jj of wrapped spring s, as 6 floats."""
    o = 0 if first else 3
    u0 = W[s, o]
    u1 = W[s, o + 1]
    u2 = W[s, o + 2]
    k = W[s, 6]
    c = W[s, 7] if first else W[s, 8]
    a = k - c
    return (a * u0 * u0 + c, a * u1 * u1 + c, a * u2 * u2 + c, a * u0 * u1, a * u0 * u2, a * u1 * u2)


@njit(cache=True, nogil=True)
def diag_blocks(
    free_nodes, adj_ptr, adj_spring, adj_first, B, W, wslot, node_extra, reg, D, Dinv, AB, AW
):  # pragma: no cover
    """Per free node: D_i = node_extra_i + its incident diagonal blocks (+ reg * trace/3 * I),
    Dinv_i = D_i^-1 (9 floats), and its adjacency entries' couplings in adjacency order:

    straight spring: ``AB[p] = B[s]`` (coupling -B z_j), ``AW[p] = 0``; spring routed over
    the blade: ``AB[p] = [k u_own (3), u_other (3)]`` (coupling k u_own (u_other . z_j)),
    ``AW[p] = 1``. Sweeps then stream through AB.
    """
    for ii in range(free_nodes.shape[0]):
        i = free_nodes[ii]
        d0 = node_extra[i, 0]
        d1 = node_extra[i, 1]
        d2 = node_extra[i, 2]
        d3 = node_extra[i, 3]
        d4 = node_extra[i, 4]
        d5 = node_extra[i, 5]
        for p in range(adj_ptr[i], adj_ptr[i + 1]):
            s = adj_spring[p]
            if wslot[s]:
                first = adj_first[p]
                h = _wrap_diag(W, s, first)
                d0 += h[0]
                d1 += h[1]
                d2 += h[2]
                d3 += h[3]
                d4 += h[4]
                d5 += h[5]
                AW[p] = 1
                o, q = (0, 3) if first else (3, 0)
                k = W[s, 6]
                for c in range(3):
                    AB[p, c] = k * W[s, o + c]
                    AB[p, 3 + c] = W[s, q + c]
            else:
                b0 = B[s, 0]
                b1 = B[s, 1]
                b2 = B[s, 2]
                b3 = B[s, 3]
                b4 = B[s, 4]
                b5 = B[s, 5]
                d0 += b0
                d1 += b1
                d2 += b2
                d3 += b3
                d4 += b4
                d5 += b5
                AW[p] = 0
                AB[p, 0] = b0
                AB[p, 1] = b1
                AB[p, 2] = b2
                AB[p, 3] = b3
                AB[p, 4] = b4
                AB[p, 5] = b5
        r = reg * (d0 + d1 + d2) / 3.0 + 1e-300
        a = d0 + r
        b = d1 + r
        c = d2 + r
        dd, e, f = d3, d4, d5
        D[i, 0] = a
        D[i, 1] = b
        D[i, 2] = c
        D[i, 3] = dd
        D[i, 4] = e
        D[i, 5] = f
        # inverse of the symmetric 3x3 [[a, dd, e], [dd, b, f], [e, f, c]]
        A00 = b * c - f * f
        A01 = e * f - dd * c
        A02 = dd * f - b * e
        A11 = a * c - e * e
        A12 = dd * e - a * f
        A22 = a * b - dd * dd
        inv = 1.0 / (a * A00 + dd * A01 + e * A02)
        Dinv[i, 0] = A00 * inv
        Dinv[i, 1] = A01 * inv
        Dinv[i, 2] = A02 * inv
        Dinv[i, 3] = A01 * inv
        Dinv[i, 4] = A11 * inv
        Dinv[i, 5] = A12 * inv
        Dinv[i, 6] = A02 * inv
        Dinv[i, 7] = A12 * inv
        Dinv[i, 8] = A22 * inv


@njit(cache=True, nogil=True, fastmath={"contract"})
def cycle_down(
    free_nodes, nu, q, z, zold, part, adj_ptr, adj_mid, adj_other, AB, AW, Dinv, cid, cw, rc
):  # pragma: no cover
    """The two-grid cycle's first half (``TwoGrid.apply``, and the one-call solve's): ``nu``
    symmetric-alternating block Gauss-Seidel sweeps on H z = q from z = 0 into z (forward,
    backward, forward, ...; :func:`gs_sweep_split`), then rc = P^T (q - H z)
    (:func:`residual_restrict`; rc of length 0: no coarse grid).

    Each sweep after a sweep in the other direction sums only half of every node's entries:
    the other half's sums, over neighbours the previous sweep had already updated, are the
    ones it left in ``part`` (the first sweep, from z = 0, needs none). So the ``nu`` sweeps
    cost ``(nu + 1) / 2`` full sweeps (and the residual half of one). ``zold`` and ``part``
    are (n, 3) scratch."""
    z[:] = 0.0
    part[:] = 0.0  # z = 0: the first sweep's "other half" sums are zero
    for k in range(nu):
        if k == nu - 1 and rc.shape[0]:
            zold[:] = z
        gs_sweep_split(free_nodes, k % 2 == 0, True, q, z, part, adj_ptr, adj_mid, adj_other, AB, AW, Dinv)
    if rc.shape[0]:
        for i in range(z.shape[0]):
            for d in range(3):
                zold[i, d] = z[i, d] - zold[i, d]
        # after a forward sweep the residual is -U dz (entries after adj_mid), after a
        # backward one -L dz (entries before it)
        residual_restrict(free_nodes, zold, (nu - 1) % 2 == 0, adj_mid, adj_ptr, adj_other, AB, AW, cid, cw, rc)


@njit(cache=True, nogil=True, fastmath={"contract"})
def cycle_up(free_nodes, nu, q, z, ec, part, adj_ptr, adj_mid, adj_other, AB, AW, Dinv, cid, cw):  # pragma: no cover
    """The cycle's second half: z += P ec (the coarse correction; ec of length 0: none), then
    ``nu`` sweeps, the adjoints of :func:`cycle_down`'s in reverse order (its sweep k's
    direction flipped, k = nu-1 ... 0), so that the cycle is a symmetric operator: for nu = 2,
    forward then backward on both sides. The first sums all of every node's entries (the
    correction changed z), the later ones half (``part``, as in :func:`cycle_down`)."""
    if ec.shape[0]:
        prolong_add(free_nodes, ec, cid, cw, z)
    for k in range(nu):
        forward = (nu - 1 - k) % 2 == 1  # flip of cycle_down's sweep nu-1-k (forward when even)
        gs_sweep_split(free_nodes, forward, k > 0, q, z, part, adj_ptr, adj_mid, adj_other, AB, AW, Dinv)


@njit(cache=True, nogil=True, fastmath={"contract"})
def prolong_add(free_nodes, ec, cid, cw, z):  # pragma: no cover
    """z += P ec."""
    for k in range(free_nodes.shape[0]):
        i = free_nodes[k]
        for a in range(cid.shape[1]):
            c = cid[i, a]
            if c >= 0:
                w = cw[i, a]
                z[i, 0] += w * ec[3 * c]
                z[i, 1] += w * ec[3 * c + 1]
                z[i, 2] += w * ec[3 * c + 2]


@njit(cache=True, nogil=True)
def coarse_add_springs(Ac, sel, springs, Bsel, cid, cw, sign):  # pragma: no cover
    """Ac += sign * sum_s (b_s b_s^T) (x) B_s for springs ``sel`` (Galerkin P^T H P).

    b_s = P^T (e_i - e_j): the coarse weights of node i minus those of node j (a fixed node
    has no coarse weights). ``Bsel[k]`` is the 6-float block of spring ``sel[k]``.
    """
    m = cid.shape[1]
    ids = np.empty(2 * m, np.int64)
    ws = np.empty(2 * m)
    for k in range(sel.shape[0]):
        s = sel[k]
        n_ = 0
        for end in range(2):
            node = springs[s, end]
            sg = 1.0 if end == 0 else -1.0
            for a in range(m):
                c = cid[node, a]
                if c >= 0:
                    ids[n_] = c
                    ws[n_] = sg * cw[node, a]
                    n_ += 1
        b = Bsel[k]
        for p in range(n_):
            cp = 3 * ids[p]
            for q in range(n_):
                cq = 3 * ids[q]
                f = sign * ws[p] * ws[q]
                Ac[cp, cq] += f * b[0]
                Ac[cp + 1, cq + 1] += f * b[1]
                Ac[cp + 2, cq + 2] += f * b[2]
                Ac[cp, cq + 1] += f * b[3]
                Ac[cp + 1, cq] += f * b[3]
                Ac[cp, cq + 2] += f * b[4]
                Ac[cp + 2, cq] += f * b[4]
                Ac[cp + 1, cq + 2] += f * b[5]
                Ac[cp + 2, cq + 1] += f * b[5]


@njit(cache=True, nogil=True)
def coarse_add_nodes(Ac, nodes, value, cid, cw, sign):  # pragma: no cover
    """Ac += sign * sum_i value_i (w_i w_i^T) (x) I for the ``nodes`` (e.g. a proximal term)."""
    m = cid.shape[1]
    for k in range(nodes.shape[0]):
        i = nodes[k]
        for p in range(m):
            cp = cid[i, p]
            if cp < 0:
                continue
            for q in range(m):
                cq = cid[i, q]
                if cq < 0:
                    continue
                f = sign * value[k] * cw[i, p] * cw[i, q]
                for d in range(3):
                    Ac[3 * cp + d, 3 * cq + d] += f


@njit(cache=True, inline="always", fastmath={"contract"})
def _offdiag_sum_adj(p0, p1, z, adj_other, AB, AW):  # pragma: no cover
    """sum_j H_ij z_j over the adjacency entries p0..p1-1 of one node (``z`` (n*3,) and ``AB``
    (e*6,) flat: constant strides, 8 % faster than 2D indexing with the row length a runtime
    value)."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for p in range(p0, p1):
        j = 3 * adj_other[p]
        z0 = z[j]
        z1 = z[j + 1]
        z2 = z[j + 2]
        q = 6 * p
        if AW[p]:
            c = AB[q + 3] * z0 + AB[q + 4] * z1 + AB[q + 5] * z2
            s0 += c * AB[q]
            s1 += c * AB[q + 1]
            s2 += c * AB[q + 2]
        else:
            s0 -= AB[q] * z0 + AB[q + 3] * z1 + AB[q + 4] * z2
            s1 -= AB[q + 3] * z0 + AB[q + 1] * z1 + AB[q + 5] * z2
            s2 -= AB[q + 4] * z0 + AB[q + 5] * z1 + AB[q + 2] * z2
    return s0, s1, s2


@njit(cache=True, inline="always", fastmath={"contract"})
def _gs_node(i, p0, p1, r, z, adj_other, AB, AW, Dinv):  # pragma: no cover
    """z_i = D_i^-1 (r_i - sum_j H_ij z_j) over node i's adjacency entries p0..p1-1 (all
    arrays flat: r, z (n*3,), AB (e*6,), Dinv (n*9,))."""
    o0, o1, o2 = _offdiag_sum_adj(p0, p1, z, adj_other, AB, AW)
    ii = 3 * i
    x0 = r[ii] - o0
    x1 = r[ii + 1] - o1
    x2 = r[ii + 2] - o2
    d = 9 * i
    z[ii] = Dinv[d] * x0 + Dinv[d + 1] * x1 + Dinv[d + 2] * x2
    z[ii + 1] = Dinv[d + 3] * x0 + Dinv[d + 4] * x1 + Dinv[d + 5] * x2
    z[ii + 2] = Dinv[d + 6] * x0 + Dinv[d + 7] * x1 + Dinv[d + 8] * x2


@njit(cache=True, nogil=True, fastmath={"contract"})
def gs_sweeps(free_nodes, forward, sweeps, r, z, adj_ptr, adj_other, AB, AW, Dinv):  # pragma: no cover
    """``sweeps`` block Gauss-Seidel sweeps on H z = r, in place on z (fixed rows stay 0): the
    plain sweep, the reference :func:`gs_sweep_split` is tested against (the cycle uses that)."""
    nf = free_nodes.shape[0]
    rf, zf, ABf, Df = r.reshape(-1), z.reshape(-1), AB.reshape(-1), Dinv.reshape(-1)
    for _ in range(sweeps):
        for k in range(nf):
            i = free_nodes[k] if forward else free_nodes[nf - 1 - k]
            _gs_node(i, adj_ptr[i], adj_ptr[i + 1], rf, zf, adj_other, ABf, AW, Df)


@njit(cache=True, inline="always", fastmath={"contract"})
def _split_node(i, own0, own1, oth0, oth1, reuse, r, z, part, adj_other, AB, AW, Dinv):  # pragma: no cover
    """One node's update of :func:`gs_sweep_split` (flat arrays as :func:`_gs_node`): its
    entries own0..own1-1 (the neighbours this sweep has updated) summed, and stored in
    ``part``; the others (oth0..oth1-1) summed too, or with ``reuse`` read from ``part``."""
    n0, n1, n2 = _offdiag_sum_adj(own0, own1, z, adj_other, AB, AW)
    ii = 3 * i
    if reuse:
        o0 = part[ii]
        o1 = part[ii + 1]
        o2 = part[ii + 2]
    else:
        o0, o1, o2 = _offdiag_sum_adj(oth0, oth1, z, adj_other, AB, AW)
    part[ii] = n0
    part[ii + 1] = n1
    part[ii + 2] = n2
    x0 = r[ii] - (n0 + o0)
    x1 = r[ii + 1] - (n1 + o1)
    x2 = r[ii + 2] - (n2 + o2)
    d = 9 * i
    z[ii] = Dinv[d] * x0 + Dinv[d + 1] * x1 + Dinv[d + 2] * x2
    z[ii + 1] = Dinv[d + 3] * x0 + Dinv[d + 4] * x1 + Dinv[d + 5] * x2
    z[ii + 2] = Dinv[d + 6] * x0 + Dinv[d + 7] * x1 + Dinv[d + 8] * x2


@njit(cache=True, nogil=True, fastmath={"contract"})
def gs_sweep_split(
    free_nodes, forward, reuse, r, z, part, adj_ptr, adj_mid, adj_other, AB, AW, Dinv
):  # pragma: no cover
    """One block Gauss-Seidel sweep on H z = r, in place on z: ``gs_sweeps(..., forward, 1,
    ...)`` up to the order of the sums (tested).

    A node's entries are split at ``adj_mid``: its earlier neighbours (L) and its later ones
    (U). A forward sweep updates node i from the current L z (its earlier neighbours are new)
    and U z (still the previous values). If the previous sweep went the other way and z has
    not changed since, that U z is the sum the backward sweep computed at node i, over the same
    final values: with ``reuse`` it is read from ``part`` instead of summed again (half a
    sweep's work). Either way the sweep leaves its own sums in ``part`` (forward: L z;
    backward: U z) for a next sweep in the other direction. ``reuse`` with ``part`` = 0 on
    z = 0 is a first sweep from zero. The four loops are written out so that each is compiled
    without the branches (one generic loop was 2.5x slower).
    """
    nf = free_nodes.shape[0]
    rf, zf, ABf, Df, pf = r.reshape(-1), z.reshape(-1), AB.reshape(-1), Dinv.reshape(-1), part.reshape(-1)
    if forward and reuse:
        for k in range(nf):
            i = free_nodes[k]
            _split_node(i, adj_ptr[i], adj_mid[i], 0, 0, True, rf, zf, pf, adj_other, ABf, AW, Df)
    elif forward:
        for k in range(nf):
            i = free_nodes[k]
            _split_node(
                i, adj_ptr[i], adj_mid[i], adj_mid[i], adj_ptr[i + 1], False, rf, zf, pf, adj_other, ABf, AW, Df
            )
    elif reuse:
        for k in range(nf - 1, -1, -1):
            i = free_nodes[k]
            _split_node(i, adj_mid[i], adj_ptr[i + 1], 0, 0, True, rf, zf, pf, adj_other, ABf, AW, Df)
    else:
        for k in range(nf - 1, -1, -1):
            i = free_nodes[k]
            _split_node(
                i, adj_mid[i], adj_ptr[i + 1], adj_ptr[i], adj_mid[i], False, rf, zf, pf, adj_other, ABf, AW, Df
            )


@njit(cache=True, nogil=True, fastmath={"contract"})
def residual_restrict(
    free_nodes, dz, after_forward, adj_mid, adj_ptr, adj_other, AB, AW, cid, cw, rc
):  # pragma: no cover
    """rc = P^T (r - H z) right after a Gauss-Seidel sweep that changed z by ``dz``.

    A forward sweep solved (D + L) z_new = r - U z_old, so r - H z_new = -U dz: only each
    node's later neighbours (entries ``adj_mid[i]`` on, adjacency sorted by neighbour) are
    needed; after a backward sweep, -L dz (the entries before ``adj_mid[i]``).
    """
    rc[:] = 0.0
    dzf, ABf = dz.reshape(-1), AB.reshape(-1)
    for k in range(free_nodes.shape[0]):
        i = free_nodes[k]
        if after_forward:
            o0, o1, o2 = _offdiag_sum_adj(adj_mid[i], adj_ptr[i + 1], dzf, adj_other, ABf, AW)
        else:
            o0, o1, o2 = _offdiag_sum_adj(adj_ptr[i], adj_mid[i], dzf, adj_other, ABf, AW)
        for a in range(cid.shape[1]):
            c = cid[i, a]
            if c >= 0:
                w = cw[i, a]
                rc[3 * c] -= w * o0
                rc[3 * c + 1] -= w * o1
                rc[3 * c + 2] -= w * o2
