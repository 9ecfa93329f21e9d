"""numba kernels of the FEM plant (linear tetrahedra, stable Neo-Hookean) and its knife contact.

Private: arrays in, results written to outputs; the public API and the numpy references the
tests compare against are in ``fem.py``. The knife geometry is the 16-vector of
``knife.blade_vector``; the contact re-uses the routed-path kernels of ``_kernels``.

Energy density (Smith, de Goes & Kim, "Stable Neo-Hookean flesh simulation", ACM TOG 37(2),
2018, the form without the log(I_C + 1) term)::

    Psi(F) = mu/2 (I_C - 3) + lam/2 [(J - alpha)^2 - (1 - alpha)^2],    alpha = 1 + mu / lam

with I_C = |F|_F^2, J = det F, and ``lam`` = Lame lambda + mu so that the small-strain limit is
linear elasticity with the Lame parameters (lambda, mu). Psi is defined and smooth for every F,
including inverted elements (J <= 0); the first Piola-Kirchhoff stress is
``P = mu F + lam (J - alpha) cof F``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from viscut.deform._kernels import _crosses_quad, _routed_spring, _to_local, blade_penalty, gravity_energy


@njit(cache=True, inline="always")
def _deformation(pos, tets, Dm_inv, t, F):  # pragma: no cover - jitted
    """F = Ds Dm^-1 of tet t into F (3, 3); Ds columns x_a - x_0 (a = 1, 2, 3)."""
    a0 = tets[t, 0]
    for r in range(3):
        d1 = pos[tets[t, 1], r] - pos[a0, r]
        d2 = pos[tets[t, 2], r] - pos[a0, r]
        d3 = pos[tets[t, 3], r] - pos[a0, r]
        for c in range(3):
            F[r, c] = d1 * Dm_inv[t, 0, c] + d2 * Dm_inv[t, 1, c] + d3 * Dm_inv[t, 2, c]


@njit(cache=True, inline="always")
def _snh(F, mu, lam, alpha, P):  # pragma: no cover - jitted
    """Psi(F) and P(F) (into P) of the stable Neo-Hookean energy (Psi(I) = 0)."""
    # cofactor columns: f1 x f2, f2 x f0, f0 x f1
    c00 = F[1, 1] * F[2, 2] - F[2, 1] * F[1, 2]
    c10 = F[2, 1] * F[0, 2] - F[0, 1] * F[2, 2]
    c20 = F[0, 1] * F[1, 2] - F[1, 1] * F[0, 2]
    c01 = F[1, 2] * F[2, 0] - F[2, 2] * F[1, 0]
    c11 = F[2, 2] * F[0, 0] - F[0, 2] * F[2, 0]
    c21 = F[0, 2] * F[1, 0] - F[1, 2] * F[0, 0]
    c02 = F[1, 0] * F[2, 1] - F[2, 0] * F[1, 1]
    c12 = F[2, 0] * F[0, 1] - F[0, 0] * F[2, 1]
    c22 = F[0, 0] * F[1, 1] - F[1, 0] * F[0, 1]
    J = F[0, 0] * c00 + F[1, 0] * c10 + F[2, 0] * c20
    Ic = 0.0
    for r in range(3):
        for c in range(3):
            Ic += F[r, c] * F[r, c]
    s = lam * (J - alpha)
    P[0, 0] = mu * F[0, 0] + s * c00
    P[1, 0] = mu * F[1, 0] + s * c10
    P[2, 0] = mu * F[2, 0] + s * c20
    P[0, 1] = mu * F[0, 1] + s * c01
    P[1, 1] = mu * F[1, 1] + s * c11
    P[2, 1] = mu * F[2, 1] + s * c21
    P[0, 2] = mu * F[0, 2] + s * c02
    P[1, 2] = mu * F[1, 2] + s * c12
    P[2, 2] = mu * F[2, 2] + s * c22
    return 0.5 * mu * (Ic - 3.0) + 0.5 * lam * ((J - alpha) ** 2 - (1.0 - alpha) ** 2)


@njit(cache=True, inline="always")
def _scatter_tet(grad, tets, Dm_inv, t, V, P):  # pragma: no cover - jitted
    """grad += dE/dx of one tet: G = V P Dm^-T, columns to nodes 1..3, minus their sum to 0."""
    for r in range(3):
        s = 0.0
        for a in range(3):
            g = V * (P[r, 0] * Dm_inv[t, a, 0] + P[r, 1] * Dm_inv[t, a, 1] + P[r, 2] * Dm_inv[t, a, 2])
            grad[tets[t, a + 1], r] += g
            s += g
        grad[tets[t, 0], r] -= s


@njit(cache=True, nogil=True)
def elastic_energy_grad(pos, tets, Dm_inv, vol, mu, lam, alpha, grad):  # pragma: no cover - jitted
    """Elastic energy sum_t V_t Psi(F_t) (J); adds its gradient to ``grad`` (n, 3)."""
    F = np.empty((3, 3))
    P = np.empty((3, 3))
    E = 0.0
    for t in range(tets.shape[0]):
        _deformation(pos, tets, Dm_inv, t, F)
        E += vol[t] * _snh(F, mu[t], lam[t], alpha[t], P)
        _scatter_tet(grad, tets, Dm_inv, t, vol[t], P)
    return E


@njit(cache=True, nogil=True)
def energy_density(pos, tets, Dm_inv, mu, lam, alpha, which, out):  # pragma: no cover - jitted
    """Psi(F) (J/m^3) of the tets ``which`` into ``out``."""
    F = np.empty((3, 3))
    P = np.empty((3, 3))
    for k in range(which.shape[0]):
        t = which[k]
        _deformation(pos, tets, Dm_inv, t, F)
        out[k] = _snh(F, mu[t], lam[t], alpha[t], P)


@njit(cache=True, nogil=True)
def energy_grad(
    pos, tets, Dm_inv, vol, mu, lam, alpha, node_mass, grav, edges, edge_k, blade, use_blade, grad, wrapped
):  # pragma: no cover - jitted
    """Potential energy (J) and gradient (n, 3) of the FEM plant with the knife.

    E = sum_t V_t Psi(F_t) - sum_i m_i g.x_i + knife terms. The knife (as in the spring plant's
    ``_kernels.energy_grad``): nodes nearer the blade than the contact radius are pushed out by
    the penalty, and every mesh edge whose straight segment crosses the blade is routed over the
    blade's edges (``_routed_spring``) with a penalty k_e/2 (l_routed - l_straight)^2 on the
    detour: the blade bears on the material between nodes that it has not cut. ``wrapped[e]``
    is 1 for such edges.
    """
    E = gravity_energy(pos, node_mass, grav, grad)
    E += elastic_energy_grad(pos, tets, Dm_inv, vol, mu, lam, alpha, grad)
    for s in range(edges.shape[0]):
        wrapped[s] = 0
    if not use_blade:
        return E
    loc = np.empty((pos.shape[0], 3))
    E = blade_penalty(pos, blade, loc, grad, E)
    gi = np.empty(3)
    gj = np.empty(3)
    e = np.empty(3)
    for s in range(edges.shape[0]):
        i = edges[s, 0]
        j = edges[s, 1]
        if (loc[i, 1] >= 0.0) == (loc[j, 1] >= 0.0) or not _crosses_quad(  # as _kernels.energy_grad
            blade, loc[i, 0], loc[i, 1], loc[i, 2], loc[j, 0], loc[j, 1], loc[j, 2]
        ):
            continue
        hit, phi, l, f = _routed_spring(blade, pos, i, j, loc[i], loc[j], 1.0, 0.0, gi, gj, e)
        if not hit:
            continue
        wrapped[s] = 1
        dx = pos[i, 0] - pos[j, 0]
        dy = pos[i, 1] - pos[j, 1]
        dz = pos[i, 2] - pos[j, 2]
        ls = np.sqrt(dx * dx + dy * dy + dz * dz)
        det = l - ls
        E += 0.5 * edge_k[s] * det * det
        c = edge_k[s] * det
        inv = 1.0 / ls if ls > 0.0 else 0.0
        grad[i, 0] += c * (gi[0] - dx * inv)
        grad[i, 1] += c * (gi[1] - dy * inv)
        grad[i, 2] += c * (gi[2] - dz * inv)
        grad[j, 0] += c * (gj[0] + dx * inv)
        grad[j, 1] += c * (gj[1] + dy * inv)
        grad[j, 2] += c * (gj[2] + dz * inv)
    return E


@njit(cache=True, nogil=True)
def edge_contact(pos, edges, edge_k, blade, out_detour, out_point, out_force):  # pragma: no cover - jitted
    """Per edge: the blade's detour l_routed - l_straight (NaN where the blade does not route
    it), the wrap point (F_o) and the force it puts on the blade (F_o, N): minus the penalty's
    forces on its two nodes, k_e det (dl/dx_i + dl/dx_j)."""
    gi = np.empty(3)
    gj = np.empty(3)
    e = np.empty(3)
    li = np.empty(3)
    lj = np.empty(3)
    for s in range(edges.shape[0]):
        i = edges[s, 0]
        j = edges[s, 1]
        li[0], li[1], li[2] = _to_local(blade, pos[i, 0], pos[i, 1], pos[i, 2])
        lj[0], lj[1], lj[2] = _to_local(blade, pos[j, 0], pos[j, 1], pos[j, 2])
        hit = False
        if (li[1] >= 0.0) != (lj[1] >= 0.0):
            hit, phi, l, f = _routed_spring(blade, pos, i, j, li, lj, 1.0, 0.0, gi, gj, e)
        if not hit:
            out_detour[s] = np.nan
            continue
        ls = 0.0
        for d in range(3):
            ls += (pos[i, d] - pos[j, d]) ** 2
        det = l - np.sqrt(ls)
        out_detour[s] = det
        for d in range(3):
            out_point[s, d] = e[d]
            out_force[s, d] = edge_k[s] * det * (gi[d] + gj[d])


@njit(cache=True, nogil=True)
def force_magnitude_norm(pos, tets, Dm_inv, vol, mu, lam, alpha, free_idx, mag):  # pragma: no cover
    """|(per free node, sum over its tets of |that tet's elastic force on it|)|_2: the
    residual's force scale (as ``_kernels.force_magnitude_norm`` for springs)."""
    F = np.empty((3, 3))
    P = np.empty((3, 3))
    mag[:] = 0.0
    for t in range(tets.shape[0]):
        _deformation(pos, tets, Dm_inv, t, F)
        _snh(F, mu[t], lam[t], alpha[t], P)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for a in range(3):
            g0 = vol[t] * (P[0, 0] * Dm_inv[t, a, 0] + P[0, 1] * Dm_inv[t, a, 1] + P[0, 2] * Dm_inv[t, a, 2])
            g1 = vol[t] * (P[1, 0] * Dm_inv[t, a, 0] + P[1, 1] * Dm_inv[t, a, 1] + P[1, 2] * Dm_inv[t, a, 2])
            g2 = vol[t] * (P[2, 0] * Dm_inv[t, a, 0] + P[2, 1] * Dm_inv[t, a, 1] + P[2, 2] * Dm_inv[t, a, 2])
            mag[tets[t, a + 1]] += np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
            s0 += g0
            s1 += g1
            s2 += g2
        mag[tets[t, 0]] += np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    tot = 0.0
    for k in range(free_idx.shape[0]):
        v = mag[free_idx[k]]
        tot += v * v
    return np.sqrt(tot)
