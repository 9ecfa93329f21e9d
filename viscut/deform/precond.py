"""Preconditioners (initial inverse Hessians) for the L-BFGS equilibrium solve.

``TwoGrid`` (the default) is a symmetric two-grid cycle on the current Hessian:

* Fine level: block (3x3 per node) Gauss-Seidel sweeps on the PSD-projected Hessian at the
  solve's warm start, *including the knife*: the blade's node penalty and the springs routed
  over its edges. That local stiffness is what a constant preconditioner gets wrong near
  the blade. The operator is never assembled: sweeps walk each node's springs
  (``_mg.py``), so one sweep costs about one gradient evaluation.
* Coarse level: a regular grid over the rest (material) bounding box, trilinear
  interpolation P, and the Galerkin operator ``P^T H_rest P``. H_rest is the springs' rest
  Hessian ``k (e e^T + eps I)`` plus the proximal term of floating pieces. It depends only on
  the topology, so after a cut it is updated by subtracting the cut springs' terms instead
  of being rebuilt (the update is exact; the tests compare it with a rebuild), then
  refactored. The coarse correction carries the long-range elastic response that a local
  smoother cannot.

Cycle: ``nu`` pre-smoothing sweeps in alternating directions (forward, backward, ...), the
coarse correction, then the adjoint sweeps in reverse order (for the default nu = 2: forward,
backward on both sides). The post-smoother being the pre-smoother's adjoint (a backward sweep
is a forward one transposed) and the coarse matrix SPD, ``M^-1 = S + (I - S^T H) P Ac^-1 P^T
(I - H S)`` with S the symmetrised smoother, which is SPD. That is what L-BFGS needs of H0
(tested). A sweep after one in the other direction sums only half of each node's springs
(``_mg.gs_sweep_split``): the other half's sums are the previous sweep's. So the cycle costs
three sweeps' work and the residual's half (the previous cycle, forward-forward and
backward-backward, cost four: 236 -> 165 us per cycle on the default plant, with 2.6 % more
iterations).

``DirectFactor`` is L-BFGS with an exact sparse Cholesky factor of the projected Hessian
(:func:`hessian_matrix`) as H0, kept across solves and refactored when a solve needs more
than ``refactor_iterations`` iterations or the topology changes (the factor reuse of
real-time cutting simulators). It is kept for comparison
(``EquilibriumSolver(preconditioner="factor")``): on the spring lattice a factor fills in
heavily (about 10 M entries at 10k nodes), so one back-solve costs more than a two-grid
cycle, and the knife's contact, which changes its active set at every step, still takes 4-6
iterations with a factor one step old. ``viscut bench deform`` measures the three.

``ProjectiveDynamics`` is the constant isotropic matrix ``sum_s k_s (e_i - e_j)(e_i - e_j)^T``
per coordinate (Liu, Bouaziz & Kavan, ACM TOG 2017), kept for comparison
(``EquilibriumSolver(preconditioner="pd")``). It ignores the springs' directions and the
knife. At 10k nodes it needs about 5x more iterations (43 against 8) at about the same cost
per iteration (about 5.5 ms; see ``viscut bench deform``).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import splu

from viscut.deform import _mg
from viscut.deform._lbfgs import TwoGridArrays
from viscut.deform.model import SpringModel

Array = NDArray[np.float64]

__all__ = ["TwoGrid", "ProjectiveDynamics", "DirectFactor", "hessian_matrix", "sparse_cholesky"]


def sparse_cholesky(P: sp.spmatrix) -> Callable[[Array], Array]:
    """Sparse Cholesky of the SPD matrix P; returns a solve(B) for (n, k) right-hand sides.

    CHOLMOD through ``cholespy`` when installed (measured 2.5x faster solves than SuperLU
    at 1.4k and 9.5k nodes), else SuperLU in symmetric mode.
    """
    P = sp.csc_matrix(P)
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


def _rest_blocks(model: SpringModel, springs: NDArray[np.int64], eps: float) -> Array:
    """k (e e^T + eps I) at rest for the given springs, as (m, 6) blocks."""
    i, j = model.spring_nodes[springs].T
    d = model.node_rest[i] - model.node_rest[j]
    e = d / np.linalg.norm(d, axis=1)[:, None]
    k = model.spring_stiffness[springs][:, None]
    B = np.empty((len(springs), 6))
    B[:, :3] = k * (e * e + eps)
    B[:, 3:] = k * e[:, [0, 0, 1]] * e[:, [1, 2, 2]]
    return B


def _identity(b: Array) -> Array:
    return b


def _sym33(b6: Array) -> Array:
    """(m, 6) symmetric blocks ``xx, yy, zz, xy, xz, yz`` as (m, 3, 3)."""
    M = np.empty((len(b6), 3, 3))
    M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = b6[:, 0], b6[:, 1], b6[:, 2]
    M[:, 0, 1] = M[:, 1, 0] = b6[:, 3]
    M[:, 0, 2] = M[:, 2, 0] = b6[:, 4]
    M[:, 1, 2] = M[:, 2, 1] = b6[:, 5]
    return M


def hessian_matrix(model: SpringModel, pos: Array, blade: Array | None, prox: Array | None = None) -> sp.csr_matrix:
    """The PSD-projected Hessian of the spring energy with the knife at ``pos``, assembled as
    a sparse (3n, 3n) matrix (node-major: rows 3i..3i+2 are node i's x, y, z).

    The blocks are those of ``_mg.hessian_parts``, which the two-grid smoother applies without
    assembling: a straight spring's ``k ((1 - t) e e^T + t I)`` with t = max(0, 1 - L/l) (the
    exact Hessian of ``k/2 (l - L)^2`` when the spring is stretched, its compressive part
    dropped otherwise), a spring routed over the blade's edge as two segments, the blade's
    node penalty ``k_c n n^T``, and ``prox`` (n,) on the diagonal.
    """
    n, s = model.n_nodes, model.n_springs
    B = np.zeros((s, 6))
    W = np.zeros((s, 9))
    wslot = np.zeros(s, np.int8)
    extra = np.zeros((n, 6))
    if prox is not None:
        extra[:, :3] = np.asarray(prox, dtype=float)[:, None]
    use = blade is not None
    _mg.hessian_parts(
        pos,
        model.spring_nodes,
        model.spring_rest_len,
        model.spring_stiffness,
        np.asarray(blade, dtype=float) if use else np.zeros(16),
        use,
        extra,
        B,
        W,
        wslot,
    )
    i, j = model.spring_nodes.T
    Bf = _sym33(B)
    Hii, Hjj, Hij = Bf.copy(), Bf.copy(), -Bf
    w = wslot == 1
    if w.any():
        ui, uj, k, fi, fj = W[w, :3], W[w, 3:6], W[w, 6], W[w, 7], W[w, 8]
        uu_i = ui[:, :, None] * ui[:, None, :]
        uu_j = uj[:, :, None] * uj[:, None, :]
        eye = np.eye(3)
        Hii[w] = k[:, None, None] * uu_i + fi[:, None, None] * (eye - uu_i)
        Hjj[w] = k[:, None, None] * uu_j + fj[:, None, None] * (eye - uu_j)
        Hij[w] = k[:, None, None] * ui[:, :, None] * uj[:, None, :]
    blocks = np.concatenate([Hii, Hjj, Hij, Hij.transpose(0, 2, 1), _sym33(extra)])
    bi = np.concatenate([i, j, i, j, np.arange(n)])
    bj = np.concatenate([i, j, j, i, np.arange(n)])
    r = np.broadcast_to((3 * bi)[:, None, None] + np.arange(3)[None, :, None], blocks.shape).ravel()
    c = np.broadcast_to((3 * bj)[:, None, None] + np.arange(3)[None, None, :], blocks.shape).ravel()
    return sp.csr_matrix((blocks.ravel(), (r, c)), shape=(3 * n, 3 * n))


class ProjectiveDynamics:
    """Constant isotropic preconditioner (per coordinate), refactored per model version."""

    name = "pd"

    def build(self, model: SpringModel, prox: Array, previous: SpringModel | None = None) -> None:
        n = model.n_nodes
        i, j = model.spring_nodes.T
        k = model.spring_stiffness
        L = sp.coo_matrix(
            (np.concatenate([k, k, -k, -k]), (np.concatenate([i, j, i, j]), np.concatenate([i, j, j, i]))), shape=(n, n)
        ).tocsr()
        idx = np.flatnonzero(model.node_free)
        self._idx = idx
        self._solve = sparse_cholesky((L + sp.diags(prox))[idx][:, idx]) if len(idx) else None

    def update(self, model: SpringModel, pos: Array, blade: Array | None, prox: Array) -> None:
        """Nothing to do: the matrix does not depend on the state."""

    def apply(self, q: Array) -> Array:
        """z = P^-1 q for q (n, 3) with zero rows at fixed nodes (z is zero there too)."""
        z = np.zeros_like(q)
        if self._solve is not None:
            z[self._idx] = self._solve(q[self._idx])
        return z


class DirectFactor:
    """A sparse Cholesky factor of the projected Hessian (:func:`hessian_matrix`), kept
    across solves.

    It is made at the first solve of a model version, and made again at the start of the
    solve after one that needed more than ``refactor_iterations`` iterations with it (the
    state has moved far from the factor's), or within a solve that has needed as many.
    Between refactors it is one solve old or older, which only changes the convergence rate,
    never the equilibrium.

    Attributes:
        factorisations: how many factors were made.
        factor_s: wall time of the last factorisation (s).
    """

    name = "factor"

    def __init__(self, refactor_iterations: int = 8):
        if refactor_iterations < 1:
            raise ValueError(f"refactor_iterations must be >= 1, got {refactor_iterations}")
        self.refactor_iterations = refactor_iterations
        self.factorisations = 0
        self.factor_s = 0.0
        self._solve: Callable[[Array], Array] | None = None
        self._applies = 0

    def build(self, model: SpringModel, prox: Array, previous: SpringModel | None = None) -> None:
        """A new model version: the factor is made again at the next :meth:`update`."""
        self._dof = np.flatnonzero(np.repeat(model.node_free, 3))
        self._solve = None

    def begin_solve(self) -> None:
        """A solve starts: the factor is made again if the last solve needed more than
        ``refactor_iterations`` iterations with it."""
        if self._applies > self.refactor_iterations:
            self._solve = None
        self._applies = 0

    def update(self, model: SpringModel, pos: Array, blade: Array | None, prox: Array) -> None:
        """Factor at ``pos`` with the knife at ``blade`` if there is no factor, or if this
        solve has already taken more than ``refactor_iterations`` iterations with it (the
        solver asks after a shortened step: a large motion, such as a sliver swinging free).
        Otherwise the factor is kept."""
        if self._solve is not None and self._applies <= self.refactor_iterations:
            return
        self._applies = 0
        d = self._dof
        Hf = hessian_matrix(model, pos, blade, prox)[d][:, d]
        # a cut can leave a mechanism the proximal term does not hold (a node on a hinge)
        Hf = Hf + sp.diags(np.full(len(d), 1e-12 * float(Hf.diagonal().max(initial=1.0))))
        t0 = time.perf_counter()
        self._solve = sparse_cholesky(Hf)
        self.factor_s = time.perf_counter() - t0
        self.factorisations += 1

    def apply(self, q: Array) -> Array:
        """z = H_factor^-1 q for q (n, 3) with zero rows at fixed nodes (z is zero there too)."""
        if self._solve is None:
            raise RuntimeError("DirectFactor.apply before update")
        self._applies += 1
        z = np.zeros_like(q)
        zf = z.reshape(-1)
        zf[self._dof] = self._solve(np.ascontiguousarray(q.reshape(-1)[self._dof])[:, None])[:, 0]
        return z


class TwoGrid:
    """Two-grid cycle on the current Hessian (see the module docstring).

    Args:
        nu: Gauss-Seidel sweeps before and after the coarse correction.
        coarse_ratio: coarse spacing over the fine spacing (10th percentile of rest lengths).
        max_coarse_nodes: the coarse grid is made coarser if it would have more nodes.
        eps: isotropic part of the coarse rest Hessian, relative to k (keeps it SPD when cuts
            leave mechanisms).
        reg: relative regularisation of the node blocks (keeps them invertible).
        refactor_fraction: a cut updates the coarse matrix at once, but its factorisation is
            kept until the springs removed since it was made exceed this fraction of the
            springs (or a piece comes loose). A coarse operator a few springs too stiff is
            still a good preconditioner: only the convergence rate depends on it, not the
            equilibrium the solver converges to (0 refactors at every cut).
    """

    name = "twogrid"

    def __init__(
        self,
        nu: int = 2,
        coarse_ratio: float = 3.0,
        max_coarse_nodes: int = 600,
        eps: float = 0.02,
        reg: float = 1e-2,
        refactor_fraction: float = 0.01,
    ):
        if nu < 1 or coarse_ratio <= 0 or max_coarse_nodes < 8 or eps < 0 or reg < 0 or refactor_fraction < 0:
            raise ValueError(
                "nu >= 1, coarse_ratio > 0, max_coarse_nodes >= 8, eps >= 0, reg >= 0, refactor_fraction >= 0 required"
            )
        self.nu = nu
        self.coarse_ratio = coarse_ratio
        self.max_coarse_nodes = max_coarse_nodes
        self.eps = eps
        self.reg = reg
        self.refactor_fraction = refactor_fraction
        self.coarse_rebuilds = 0
        self.coarse_updates = 0
        self.coarse_factorisations = 0
        self._stale = 0  # springs removed since the coarse factorisation
        self._rest_key: tuple[int, int] | None = None
        self._Bbuf: Array = np.empty((0, 6))
        self._Ac: Array = np.zeros((0, 0))  # the coarse matrix
        self._prox: Array = np.zeros(0)
        self._Ainv: Array | None = None
        self._csolve: Callable[[Array], Array] = _identity

    # -- per model version ------------------------------------------------------------------
    def _grid(self, model: SpringModel) -> None:
        """Coarse grid and trilinear weights from the rest positions (per node set)."""
        X = model.node_rest
        lo, hi = X.min(axis=0), X.max(axis=0)
        ext = np.maximum(hi - lo, 1e-12)
        h_fine = float(np.percentile(model.spring_rest_len, 10)) if model.n_springs else float(ext.max())
        h = max(self.coarse_ratio * h_fine, 1e-12)
        while True:
            nc = np.maximum(np.ceil(ext / h - 1e-9).astype(int), 1) + 1
            if np.prod(nc) <= self.max_coarse_nodes:
                break
            h *= 1.1
        hv = ext / (nc - 1)
        f = (X - lo) / hv
        i0 = np.clip(np.floor(f).astype(np.int64), 0, nc - 2)
        t = np.clip(f - i0, 0.0, 1.0)
        cid = np.empty((len(X), 8), np.int64)
        cw = np.empty((len(X), 8))
        a = 0
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    cw[:, a] = (
                        (t[:, 0] if dx else 1 - t[:, 0])
                        * (t[:, 1] if dy else 1 - t[:, 1])
                        * (t[:, 2] if dz else 1 - t[:, 2])
                    )
                    cid[:, a] = ((i0[:, 0] + dx) * nc[1] + (i0[:, 1] + dy)) * nc[2] + (i0[:, 2] + dz)
                    a += 1
        cid[model.node_fixed] = -1
        cid[cw < 1e-12] = -1
        used = np.unique(cid[cid >= 0])
        remap = -np.ones(int(np.prod(nc)), np.int64)
        remap[used] = np.arange(len(used))
        self._cid = np.where(cid >= 0, remap[np.maximum(cid, 0)], -1)
        self._cw = cw
        self._nc = len(used)
        self.coarse_shape = tuple(int(v) for v in nc)
        self.coarse_spacing = hv

    def build(self, model: SpringModel, prox: Array, previous: SpringModel | None = None) -> None:
        """Prepare for ``model``; update the coarse matrix incrementally if ``previous`` is the
        same model with springs removed (a cut), else rebuild it."""
        n = model.n_nodes
        free = model.node_free
        self._free_nodes = np.flatnonzero(free).astype(np.int64)
        s = model.n_springs
        incremental = (
            previous is not None
            and self._rest_key == (id(previous), previous.version)
            and previous.n_nodes == n
            and np.array_equal(previous.node_fixed, model.node_fixed)
            and previous.node_rest is not None
            and np.array_equal(previous.node_rest, model.node_rest)
        )
        if incremental:
            assert previous is not None
            keep = np.isin(previous.spring_id, model.spring_id, assume_unique=True)
            gone = np.flatnonzero(~keep)
            # springs removed, the others in their order (``SpringModel.without_springs``)
            incremental = len(previous.spring_id) - len(gone) == s and np.array_equal(
                previous.spring_id[keep], model.spring_id
            )
        if incremental:
            self._drop_adjacency(keep)
        else:
            self._build_adjacency(model)
        # per-spring and per-entry buffers: kept over a cut (it only removes springs); the
        # kernels read the first s (springs) / 2 s (entries) rows
        if not incremental or len(self._Bbuf) < s:
            self._Bbuf = np.empty((s, 6))
            self._Wbuf = np.empty((s, 9))
            self._wslotbuf = np.empty(s, np.int8)
            self._ABbuf = np.empty((2 * s, 6))
            self._AWbuf = np.empty(2 * s, np.int8)
            self._D = np.zeros((n, 6))
            self._Dinv = np.zeros((n, 9))
            self._extra = np.zeros((n, 6))
        self._B = self._Bbuf[:s]
        self._W = self._Wbuf[:s]
        self._wslot = self._wslotbuf[:s]
        self._AB = self._ABbuf[: 2 * s]
        self._AW = self._AWbuf[: 2 * s]

        if incremental:
            assert previous is not None
            _mg.coarse_add_springs(
                self._Ac, gone, previous.spring_nodes, _rest_blocks(previous, gone, self.eps), self._cid, self._cw, -1.0
            )
            dp = prox - self._prox
            ch = np.flatnonzero(dp)
            if len(ch):
                _mg.coarse_add_nodes(self._Ac, ch, dp[ch], self._cid, self._cw, 1.0)
            self.coarse_updates += 1
            self._stale += len(gone)
            refactor = len(ch) > 0 or self._stale > self.refactor_fraction * s
        else:
            self._grid(model)
            self._Ac = np.zeros((3 * self._nc, 3 * self._nc))
            allsp = np.arange(s, dtype=np.int64)
            _mg.coarse_add_springs(
                self._Ac, allsp, model.spring_nodes, _rest_blocks(model, allsp, self.eps), self._cid, self._cw, 1.0
            )
            nz = np.flatnonzero(prox)
            _mg.coarse_add_nodes(self._Ac, nz, prox[nz], self._cid, self._cw, 1.0)
            self.coarse_rebuilds += 1
            refactor = True
        self._prox = prox.copy()
        self._rest_key = (id(model), model.version)
        if refactor:
            self._factor_coarse()

    def _build_adjacency(self, model: SpringModel) -> None:
        """Adjacency of the spring graph, each node's entries sorted by neighbour; adj_mid[i]
        is the first entry with a neighbour after i (the "upper" part of a sweep)."""
        n = model.n_nodes
        ends = model.spring_nodes
        s = model.n_springs
        node = np.concatenate([ends[:, 0], ends[:, 1]])
        other = np.concatenate([ends[:, 1], ends[:, 0]])
        order = np.lexsort((other, node))
        self._adj_spring = np.concatenate([np.arange(s), np.arange(s)])[order].astype(np.int64)
        self._adj_other = other[order].astype(np.int64)
        self._adj_first = np.concatenate([np.ones(s, np.bool_), np.zeros(s, np.bool_)])[order]
        self._adj_ptr = np.searchsorted(node[order], np.arange(n + 1)).astype(np.int64)
        key = node[order] * (n + 1) + self._adj_other
        self._adj_mid = np.searchsorted(key, np.arange(n) * (n + 1) + np.arange(n) + 0.5).astype(np.int64)

    def _drop_adjacency(self, keep: NDArray[np.bool_]) -> None:
        """The adjacency after a cut, from the previous one (the lexsort of a
        rebuild took about 1 ms per cut): the entries of the springs kept (``keep``, per
        spring of the previous model), springs renumbered, pointers moved back by the entries
        dropped before them. The same arrays as a rebuild (tested)."""
        entry = keep[self._adj_spring]
        new_id = np.cumsum(keep) - 1
        kept_before = np.concatenate([[0], np.cumsum(entry)])
        self._adj_spring = new_id[self._adj_spring[entry]]
        self._adj_other = self._adj_other[entry]
        self._adj_first = self._adj_first[entry]
        self._adj_ptr = kept_before[self._adj_ptr]
        self._adj_mid = kept_before[self._adj_mid]

    def _factor_coarse(self) -> None:
        self._stale = 0
        self.coarse_factorisations += 1
        A = self._Ac
        m = A.shape[0]
        self._Ainv = np.zeros((0, 0))  # the explicit coarse inverse (None: a sparse factor)
        if m == 0:
            self._csolve = _identity
            return
        d = np.diag(A)
        A = A + np.diag(np.full(m, 1e-10 * float(d.max())))
        if m <= 900:
            # small: the explicit inverse from the Cholesky factor (one matrix-vector product
            # per cycle is several times faster than two triangular solves through LAPACK)
            cf = sla.cho_factor(A, lower=True, check_finite=False)
            Ainv = sla.cho_solve(cf, np.eye(m), check_finite=False)
            self._csolve = Ainv.__matmul__
            self._Ainv = Ainv
        else:
            f = sparse_cholesky(sp.csc_matrix(A))
            self._csolve = lambda b: f(b[:, None])[:, 0]
            self._Ainv = None

    def fused_arrays(self) -> TwoGridArrays | None:
        """The arrays of :meth:`update` and :meth:`apply` for the one-call solve
        (``_lbfgs.solve_twogrid``), or None when the coarse solve is a sparse factorisation
        (more than 900 coarse unknowns), which that solve cannot call."""
        if self._Ainv is None:
            return None
        return TwoGridArrays(
            free_nodes=self._free_nodes,
            nu=self.nu,
            adj_ptr=self._adj_ptr,
            adj_mid=self._adj_mid,
            adj_other=self._adj_other,
            adj_spring=self._adj_spring,
            adj_first=self._adj_first,
            AB=self._AB,
            AW=self._AW,
            D=self._D,
            Dinv=self._Dinv,
            B=self._B,
            W=self._W,
            wslot=self._wslot,
            extra=self._extra,
            reg=float(self.reg),
            cid=self._cid,
            cw=self._cw,
            Ainv=self._Ainv,
        )

    # -- per solve ----------------------------------------------------------------------------
    def update(self, model: SpringModel, pos: Array, blade: Array | None, prox: Array) -> None:
        """Linearise at ``pos`` with the knife at ``blade`` (the smoother's operator)."""
        use = blade is not None
        _mg.linearise(
            pos,
            model.spring_nodes,
            model.spring_rest_len,
            model.spring_stiffness,
            blade if use else np.zeros(16),
            use,
            prox,
            self._free_nodes,
            self._adj_ptr,
            self._adj_spring,
            self._adj_first,
            self._B,
            self._W,
            self._wslot,
            self._extra,
            self.reg,
            self._D,
            self._Dinv,
            self._AB,
            self._AW,
        )

    def apply(self, q: Array) -> Array:
        """z = M^-1 q for q (n, 3) with zero rows at fixed nodes (z is zero there too)."""
        fn = self._free_nodes
        r = np.ascontiguousarray(q)
        z = np.empty_like(r)
        rc = np.empty(3 * self._nc)
        part = np.empty_like(r)
        _mg.cycle_down(
            fn,
            self.nu,
            r,
            z,
            np.empty_like(r),
            part,
            self._adj_ptr,
            self._adj_mid,
            self._adj_other,
            self._AB,
            self._AW,
            self._Dinv,
            self._cid,
            self._cw,
            rc,
        )
        _mg.cycle_up(
            fn,
            self.nu,
            r,
            z,
            self._csolve(rc) if self._nc else rc,
            part,
            self._adj_ptr,
            self._adj_mid,
            self._adj_other,
            self._AB,
            self._AW,
            self._Dinv,
            self._cid,
            self._cw,
        )
        return z
