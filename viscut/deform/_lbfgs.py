"""The whole equilibrium solve of a spring model with the two-grid preconditioner, in one
numba call.

Private. ``solve.EquilibriumSolver.solve`` calls :func:`solve_twogrid` for a
:class:`~viscut.deform.model.SpringModel` with the :class:`~viscut.deform.precond.TwoGrid`
preconditioner whose coarse matrix has an explicit inverse (up to 900 coarse unknowns; the
default plant and the controller's predictor). It is the same algorithm, step for step, as
the Python loop of ``EquilibriumSolver.solve`` (which stays the reference, ``fused=False``,
and the path of every other model and preconditioner): the energy and gradient of
``_kernels.energy_grad`` with the proximal term of floating pieces, the L-BFGS two-loop
recursion with H0 = the two-grid cycle of ``TwoGrid.apply``, the backtracking line search,
and the re-linearisation after a shortened step or ``refresh`` iterations. Its dot products
and the coarse matrix-vector product are BLAS's. The Python loop's are numpy's (BLAS) too,
except in the two-loop recursion, which sums by a plain loop there: the FEM plant's solves of
a badly conditioned cut (``test_fem``) converge or stall depending on those sums' rounding,
so that path keeps them. On a default run's 1351 object updates the two gave the same
iterations and equilibria within 4e-16 m (the test through a cut asks for 1e-11 m).

Plain loops for the dot products and the coarse product were slower than BLAS by 2 us per dot
product (the sum waits on each addition) and by about 100 us per solve in the coarse
product.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from collections import namedtuple

from viscut.deform._kernels import energy_grad, force_magnitude_norm, lbfgs_first_loop, lbfgs_second_loop, vdot
from viscut.deform._mg import cycle_down, cycle_up, linearise

#: the spring model's arrays, as the kernels take them: spring node pairs (s, 2), rest lengths
#: and stiffnesses (s,), node masses (n,) and gravity (3,)
SpringArrays = namedtuple("SpringArrays", "springs rest_len stiff node_mass grav")

#: the two-grid preconditioner's arrays (:meth:`~viscut.deform.precond.TwoGrid.fused_arrays`):
#: the free nodes and their count, the node-spring adjacency, the smoother's operator blocks,
#: the linearisation's workspaces, the regularisation, the coarse map and its inverse matrix
TwoGridArrays = namedtuple(
    "TwoGridArrays",
    "free_nodes nu adj_ptr adj_mid adj_other adj_spring adj_first AB AW D Dinv B W wslot extra reg cid cw Ainv",
)


@njit(cache=True, nogil=True)
def _fg(x, model, blade, use_blade, g, wrapped, fixed_idx, prox, anchor, has_prox):  # pragma: no cover
    """(E with the proximal term, E without it) at x; the gradient into g (zero at fixed nodes)."""
    m = model
    E = energy_grad(x, m.springs, m.rest_len, m.stiff, m.node_mass, m.grav, blade, use_blade, g, wrapped)
    phys = E
    for k in range(fixed_idx.shape[0]):
        for d in range(3):
            g[fixed_idx[k], d] = 0.0
    if has_prox:
        acc = 0.0
        for i in range(x.shape[0]):
            w = prox[i]
            for d in range(3):
                dd = x[i, d] - anchor[i, d]
                acc += w * dd * dd
                g[i, d] += w * dd
        E += 0.5 * acc
    return E, phys


@njit(cache=True, nogil=True)
def _linearise(x, model, blade, use_blade, prox, pre):  # pragma: no cover
    """``TwoGrid.update`` (``_mg.linearise``) on the TwoGrid's arrays ``pre``
    (:class:`TwoGridArrays`)."""
    linearise(
        x,
        model.springs,
        model.rest_len,
        model.stiff,
        blade,
        use_blade,
        prox,
        pre.free_nodes,
        pre.adj_ptr,
        pre.adj_spring,
        pre.adj_first,
        pre.B,
        pre.W,
        pre.wslot,
        pre.extra,
        pre.reg,
        pre.D,
        pre.Dinv,
        pre.AB,
        pre.AW,
    )


@njit(cache=True, nogil=True, fastmath={"contract"})
def _cycle(q, z, zold, part, rc, pre):  # pragma: no cover
    """``TwoGrid.apply``: z = M^-1 q (the coarse solve is Ainv rc, by BLAS as there)."""
    p = pre
    fn, nu = p.free_nodes, p.nu
    cycle_down(fn, nu, q, z, zold, part, p.adj_ptr, p.adj_mid, p.adj_other, p.AB, p.AW, p.Dinv, p.cid, p.cw, rc)
    zc = np.dot(p.Ainv, rc) if rc.shape[0] else rc
    cycle_up(fn, nu, q, z, zc, part, p.adj_ptr, p.adj_mid, p.adj_other, p.AB, p.AW, p.Dinv, p.cid, p.cw)


@njit(cache=True, nogil=True)
def solve_twogrid(
    pos0,
    guess,
    use_guess,
    model,
    blade,
    use_blade,
    fixed_idx,
    free_idx,
    prox,
    has_prox,
    pre,
    tol,
    max_iter,
    history,
    load,
    refresh,
    wrapped,
    magbuf,
):  # pragma: no cover
    """The L-BFGS solve of ``EquilibriumSolver.solve`` (see there) from ``pos0``, or from
    ``guess`` if its energy is lower. ``model``: the :data:`SpringArrays`; ``pre`` the
    TwoGrid's :data:`TwoGridArrays` (``TwoGrid.fused_arrays``). ``wrapped`` gets the
    springs routed over the blade at the result. Returns (pos, converged, iterations,
    residual, energy without the proximal term)."""
    n = pos0.shape[0]
    anchor = pos0
    xf = pos0.copy()
    g = np.empty((n, 3))
    _linearise(xf, model, blade, use_blade, prox, pre)
    E, phys = _fg(xf, model, blade, use_blade, g, wrapped, fixed_idx, prox, anchor, has_prox)
    if use_guess:
        xg = guess.copy()
        for k in range(fixed_idx.shape[0]):
            for d in range(3):
                xg[fixed_idx[k], d] = pos0[fixed_idx[k], d]
        kept = wrapped.copy()
        gg = np.empty((n, 3))
        Eg, physg = _fg(xg, model, blade, use_blade, gg, wrapped, fixed_idx, prox, anchor, has_prox)
        if Eg < E:
            xf, E, g, phys = xg, Eg, gg, physg
        else:
            wrapped[:] = kept
    springs, rest_len, stiff = model.springs, model.rest_len, model.stiff
    h = history
    S = np.empty((h, n, 3))
    Y = np.empty((h, n, 3))
    rho = np.zeros(h)
    alpha = np.zeros(h)
    q = np.empty((n, 3))
    r = np.empty((n, 3))
    d = np.empty((n, 3))
    zold = np.empty((n, 3))
    part = np.empty((n, 3))
    m = pre.Ainv.shape[0]  # the coarse unknowns
    rc = np.empty(m)
    xn = np.empty((n, 3))
    gn = np.empty((n, 3))
    s_new = np.empty((n, 3))
    y_new = np.empty((n, 3))
    count = 0
    head = 0
    it = 0
    since = 0
    scale = max(load, force_magnitude_norm(xf, springs, rest_len, stiff, free_idx, magbuf), 1e-300)
    res = np.sqrt(vdot(g, g)) / scale
    while res > tol and it < max_iter:
        lbfgs_first_loop(g, S, Y, rho, count, head, alpha, q, True)
        _cycle(q, r, zold, part, rc, pre)
        lbfgs_second_loop(r, S, Y, rho, count, head, alpha, True)
        for i in range(n):
            for k in range(3):
                d[i, k] = -r[i, k]
        gd = vdot(g, d)
        if gd >= 0:  # not a descent direction: restart from the preconditioned gradient
            count = 0
            _cycle(g, r, zold, part, rc, pre)
            for i in range(n):
                for k in range(3):
                    d[i, k] = -r[i, k]
            gd = vdot(g, d)
        step = 1.0
        En = 0.0
        physn = 0.0
        for _ in range(40):
            for i in range(n):
                for k in range(3):
                    xn[i, k] = xf[i, k] + step * d[i, k]
            En, physn = _fg(xn, model, blade, use_blade, gn, wrapped, fixed_idx, prox, anchor, has_prox)
            if En <= E + 1e-4 * step * gd or abs(En - E) <= 1e-14 * max(1.0, abs(E)):
                break
            step *= 0.5
        since += 1
        if step < 1.0 or since >= refresh:
            _linearise(xn, model, blade, use_blade, prox, pre)
            since = 0
        for i in range(n):
            for k in range(3):
                s_new[i, k] = xn[i, k] - xf[i, k]
                y_new[i, k] = gn[i, k] - g[i, k]
        sy = vdot(s_new, y_new)
        if sy > 1e-16 * np.sqrt(vdot(s_new, s_new) * vdot(y_new, y_new)):
            S[head] = s_new
            Y[head] = y_new
            rho[head] = 1.0 / sy
            head = (head + 1) % h
            count = min(count + 1, h)
        # accept: swap the buffers
        xf, xn = xn, xf
        g, gn = gn, g
        E = En
        phys = physn
        it += 1
        res = np.sqrt(vdot(g, g)) / scale
        if res <= tol:
            scale = max(load, force_magnitude_norm(xf, springs, rest_len, stiff, free_idx, magbuf), 1e-300)
            res = np.sqrt(vdot(g, g)) / scale
    return xf, res <= tol, it, res, phys
