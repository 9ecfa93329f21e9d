"""Equilibrium (quasi-static) solve of the mass-spring model with knife contact.

The plant needs the object settled at each object update. We minimise the potential energy
(springs, gravity, the springs the blade pushes; see ``_kernels.energy_grad``) over the free
nodes by L-BFGS whose initial inverse Hessian is the prefactored, constant "projective
dynamics" matrix ``P = sum_s k_s (e_i - e_j)(e_i - e_j)^T`` (restricted to the free nodes),
applied per coordinate. This is the quasi-Newton method of Liu, Bouaziz & Kavan, "Quasi-Newton
methods for real-time simulation of hyperelastic materials", ACM TOG 36(3), 2017: P is the
exact Hessian of the springs at rest length in the axial direction, so the iteration count
depends little on mesh size or stiffness, and P changes only when the topology changes
(a cut), when it is refactored (the cache is keyed on the model's identity and version).

A piece of the object with no fixed node (cut free) has no static equilibrium under gravity;
its nodes get a weak proximal term ``w/2 |x - x_start|^2`` (w = 1e-3 k_mean), so the solve
stays well posed and the piece stays where it was; the result reports how many such nodes.

The residual is the norm of the net force on the free nodes divided by
``max(|gravity load|, |internal force magnitudes|)``; success means it is below ``tol``.
A solve that hits ``max_iter`` returns ``converged = False`` with its residual: it is never
silently passed off as converged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import splu

from .model import SpringModel, energy_grad

Array = NDArray[np.float64]

__all__ = ["EquilibriumResult", "EquilibriumSolver"]


def _factor(P: sp.csc_matrix):
    """Sparse Cholesky of the SPD matrix P; returns a solve(B) for (n, k) right-hand sides.

    CHOLMOD through ``cholespy`` when installed (measured 2.5x faster solves than SuperLU
    at 1.4k and 9.5k nodes), else SuperLU in symmetric mode.
    """
    try:
        from cholespy import CholeskySolverD, MatrixType
    except ImportError:  # pragma: no cover - depends on the environment
        lu = splu(P, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        return lu.solve
    C = P.tocoo()
    ch = CholeskySolverD(P.shape[0], C.row.astype(np.int32), C.col.astype(np.int32), C.data, MatrixType.COO)

    def solve(B: Array) -> Array:
        B = np.ascontiguousarray(B)
        X = np.empty_like(B)
        ch.solve(B, X)
        return X

    return solve


@dataclass(frozen=True)
class EquilibriumResult:
    """Outcome of one equilibrium solve.

    Attributes:
        pos: (n, 3) node positions (m, F_o).
        converged: residual <= tol.
        iterations: L-BFGS iterations taken.
        residual: relative force residual at ``pos``.
        energy: potential energy (J).
        wrapped: (s,) bool, springs routed over the blade's edges at ``pos``.
        floating_nodes: nodes in pieces with no fixed node (held by the proximal term).
    """

    pos: Array
    converged: bool
    iterations: int
    residual: float
    energy: float
    wrapped: NDArray[np.bool_]
    floating_nodes: int


class EquilibriumSolver:
    """Warm-started L-BFGS equilibrium solver; keeps one factorisation per model version."""

    def __init__(self, tol: float = 1e-6, max_iter: int = 500, history: int = 8):
        if tol <= 0 or max_iter < 1 or history < 1:
            raise ValueError("tol must be > 0, max_iter and history >= 1")
        self.tol = tol
        self.max_iter = max_iter
        self.history = history
        self._key: tuple[int, int] | None = None
        self._model_ref: SpringModel | None = None

    # -- per-model-version cache -------------------------------------------------------------
    def _prepare(self, model: SpringModel) -> None:
        key = (id(model), model.version)
        if self._key == key and self._model_ref is model:
            return
        n = model.n_nodes
        free = model.node_free
        ncomp, label = model.components()
        supported = np.zeros(ncomp, dtype=bool)
        supported[np.unique(label[model.node_fixed])] = True
        floating = ~supported[label] & free
        i, j = model.spring_nodes.T
        k = model.spring_stiffness
        L = sp.coo_matrix(
            (np.concatenate([k, k, -k, -k]), (np.concatenate([i, j, i, j]), np.concatenate([i, j, j, i]))),
            shape=(n, n),
        ).tocsr()
        w_prox = 1e-3 * float(k.mean()) if len(k) else 1.0
        prox = np.where(floating, w_prox, 0.0)
        # isolated free nodes (all springs cut) also need the proximal term
        deg = np.bincount(model.spring_nodes.ravel(), minlength=n)
        isolated = (deg == 0) & free
        prox[isolated] = w_prox
        floating |= isolated
        idx = np.flatnonzero(free)
        P = (L + sp.diags(prox))[idx][:, idx].tocsc()
        self._lu = _factor(P) if len(idx) else None
        self._free_idx = idx
        self._prox = prox
        self._floating = int(floating.sum())
        self._key = key
        self._model_ref = model

    def factorisations(self) -> tuple[int, int] | None:
        """The (model id, version) the current factorisation belongs to."""
        return self._key

    # -- the solve ---------------------------------------------------------------------------
    def solve(self, model: SpringModel, pos0: Array, blade: Array | None = None) -> EquilibriumResult:
        """Settle ``model`` from the warm start ``pos0`` (n, 3) with the blade (or none) fixed.

        ``blade`` is the 16-vector of ``knife.blade_vector``. Returns an
        :class:`EquilibriumResult`; ``pos0`` is not modified.
        """
        if pos0.shape != (model.n_nodes, 3):
            raise ValueError(f"pos0 must have shape ({model.n_nodes}, 3), got {pos0.shape}")
        if not np.all(np.isfinite(pos0)):
            raise ValueError("pos0 contains NaN or inf")
        self._prepare(model)
        idx = self._free_idx
        x = pos0.copy()
        anchor = pos0[idx].copy()
        prox = self._prox[idx][:, None]
        has_prox = bool(np.any(prox))
        gbuf = np.empty_like(x)
        wrapped = np.empty(model.n_springs, dtype=np.int8)
        mg = model.node_mass[idx, None] * model.gravity[None, :]
        load = float(np.linalg.norm(mg))

        def fg(xf: Array) -> tuple[float, Array]:
            x[idx] = xf
            E, g = energy_grad(model, x, blade, gbuf, wrapped)
            if not has_prox:
                return E, g[idx]
            d = xf - anchor
            E += 0.5 * float(np.sum(prox * d * d))
            return E, g[idx] + prox * d

        def scale_of(xf: Array) -> float:
            x[idx] = xf
            i, j = model.spring_nodes.T
            f = model.spring_stiffness * np.abs(np.linalg.norm(x[i] - x[j], axis=1) - model.spring_rest_len)
            mag = np.bincount(i, f, model.n_nodes) + np.bincount(j, f, model.n_nodes)
            return max(load, float(np.linalg.norm(mag[idx])), 1e-300)

        xf = x[idx].copy()
        if len(idx) == 0:
            E, _ = fg(xf)
            return EquilibriumResult(x.copy(), True, 0, 0.0, E, wrapped.astype(bool), 0)
        E, g = fg(xf)
        S: list[Array] = []
        Y: list[Array] = []
        it = 0
        # the scale is refreshed only when the residual test passes (it changes slowly)
        scale = scale_of(xf)
        res = float(np.linalg.norm(g)) / scale
        while res > self.tol and it < self.max_iter:
            # L-BFGS two-loop recursion with H0 = P^-1
            q = g.copy()
            alphas = []
            for s_, y_ in zip(reversed(S), reversed(Y)):
                rho = 1.0 / np.vdot(y_, s_)
                a = rho * np.vdot(s_, q)
                alphas.append((a, rho))
                q -= a * y_
            r = self._lu(q)
            for (a, rho), s_, y_ in zip(reversed(alphas), S, Y):
                b = rho * np.vdot(y_, r)
                r += s_ * (a - b)
            d = -r
            gd = float(np.vdot(g, d))
            if gd >= 0:  # not a descent direction: restart from the preconditioned gradient
                S.clear()
                Y.clear()
                d = -self._lu(g)
                gd = float(np.vdot(g, d))
            step = 1.0
            for _ in range(40):
                xn = xf + step * d
                En, gn = fg(xn)
                if En <= E + 1e-4 * step * gd or abs(En - E) <= 1e-14 * max(1.0, abs(E)):
                    break
                step *= 0.5
            s_new = xn - xf
            y_new = gn - g
            if np.vdot(s_new, y_new) > 1e-16 * np.sqrt(np.vdot(s_new, s_new) * np.vdot(y_new, y_new)):
                S.append(s_new)
                Y.append(y_new)
                if len(S) > self.history:
                    S.pop(0)
                    Y.pop(0)
            xf, E, g = xn, En, gn
            it += 1
            res = float(np.linalg.norm(g)) / scale
            if res <= self.tol:
                scale = scale_of(xf)
                res = float(np.linalg.norm(g)) / scale
        x[idx] = xf
        E, _ = energy_grad(model, x, blade, gbuf, wrapped)
        return EquilibriumResult(x.copy(), bool(res <= self.tol), it, res, E, wrapped.astype(bool), self._floating)
