"""Equilibrium (quasi-static) solve of the mass-spring model with knife contact.

The plant needs the object settled at each object update. We minimise the potential energy
(springs, gravity, the springs the blade pushes; see ``_kernels.energy_grad``) over the free
nodes by L-BFGS (Nocedal & Wright, alg. 7.4) with a preconditioner as its initial inverse
Hessian H0, warm-started from the last state:

* ``"twogrid"`` (default, ``precond.TwoGrid``): a two-grid cycle on the Hessian linearised at
  the warm start. It includes the knife's contact stiffness, which is what a constant
  matrix misses. It is re-linearised every ``REFRESH`` iterations and after any step the
  line search had to shorten (large motions, such as a sliver swinging free after a cut).
  Measured with ``viscut bench deform``: 6 / 8 iterations at 1.2k / 10k nodes after a small
  knife move.
* ``"factor"``: a sparse Cholesky factor of the projected Hessian with the knife, kept across
  solves (``precond.DirectFactor``); measured slower than the two-grid at 1.2k and 10k nodes.
* ``"pd"``: the constant "projective dynamics" matrix ``sum_s k_s (e_i - e_j)(e_i - e_j)^T``
  per coordinate (Liu, Bouaziz & Kavan, "Quasi-Newton methods for real-time simulation of
  hyperelastic materials", ACM TOG 36(3), 2017). It is refactored per model version.
  35 / 44 iterations on the same benchmark.

Both follow the topology (a cut): the PD matrix is refactored; the two-grid's coarse matrix is
updated by the cut springs' terms and refactored. The cache is keyed on the model's identity
and version, so a factorisation is never reused for another model.

A piece of the object with no fixed node (cut free) has no static equilibrium under gravity;
its nodes get a weak proximal term ``w/2 |x - x_start|^2`` (w = 1e-3 k_mean), so the solve
stays well posed and the piece stays where it was; the result reports how many such nodes.

The residual is the norm of the net force on the free nodes divided by
``max(|gravity load|, |internal force magnitudes|)`` (and at least 1e-9 of the springs' forces
at 100 % strain, so that an unloaded model at rest converges); success means it is below
``tol``.
A solve that hits ``max_iter`` returns ``converged = False`` with its residual: it is never
silently passed off as converged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from viscut.deform import _kernels, _lbfgs
from viscut.deform.model import SpringModel
from viscut.deform.precond import DirectFactor, ProjectiveDynamics, TwoGrid

Array = NDArray[np.float64]

__all__ = ["EquilibriumResult", "EquilibriumSolver", "ElasticModel", "Preconditioner"]


class ElasticModel(Protocol):
    """What the solver needs of a model: the mass-spring :class:`SpringModel` and the FEM
    plant's model both provide it (the springs are the FEM mesh's edges, for the contact)."""

    @property
    def version(self) -> int: ...

    @property
    def n_nodes(self) -> int: ...

    @property
    def n_springs(self) -> int: ...

    @property
    def node_free(self) -> NDArray[np.bool_]: ...

    @property
    def node_fixed(self) -> NDArray[np.bool_]: ...

    @property
    def node_mass(self) -> Array: ...

    @property
    def gravity(self) -> Array: ...

    @property
    def spring_nodes(self) -> NDArray[np.int64]: ...

    @property
    def spring_rest_len(self) -> Array: ...

    @property
    def spring_stiffness(self) -> Array: ...

    def components(self) -> tuple[int, NDArray[np.int32]]: ...

    def energy_and_grad(self, pos: Array, blade: Array | None, grad: Array, wrapped: NDArray[np.int8]) -> float: ...

    def force_scale(self, pos: Array, free_idx: NDArray[np.int64], buf: Array) -> float: ...


class Preconditioner(Protocol):
    """H0 of the L-BFGS solve: built per model version, updated at a state, applied to a
    gradient (:class:`~viscut.deform.precond.TwoGrid`, the FEM plant's linear-elastic one)."""

    name: str

    def build(self, model: Any, prox: Array, previous: Any = None) -> None: ...

    def update(self, model: Any, pos: Array, blade: Array | None, prox: Array) -> None: ...

    def apply(self, q: Array) -> Array: ...


# iterations after which the preconditioner is re-linearised at the current state (it is also
# re-linearised after any step the line search had to shorten)
REFRESH = 10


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
    """Warm-started L-BFGS equilibrium solver.

    Args:
        tol: relative force residual for success.
        max_iter: iteration cap (a solve that hits it reports ``converged = False``).
        history: L-BFGS memory.
        preconditioner: ``"twogrid"`` (default; see ``precond.TwoGrid``), ``"pd"`` (the
            constant projective-dynamics matrix), ``"factor"`` (a sparse Cholesky factor of the
            projected Hessian kept across solves, ``precond.DirectFactor``), or a
            preconditioner object with ``build``/``update``/``apply`` (and optionally
            ``begin_solve``, called as each solve starts).
        fused: solve a :class:`SpringModel` with the two-grid preconditioner in one numba
            call (``_lbfgs.solve_twogrid``) when its coarse matrix has an explicit
            inverse. False, or any other model or preconditioner: the Python loop of
            :meth:`solve`, which is the reference (the two agree to rounding, tested).
    """

    def __init__(
        self,
        tol: float = 1e-6,
        max_iter: int = 500,
        history: int = 8,
        preconditioner: str | Preconditioner = "twogrid",
        fused: bool = True,
    ):
        if tol <= 0 or max_iter < 1 or history < 1:
            raise ValueError("tol must be > 0, max_iter and history >= 1")
        if isinstance(preconditioner, str):
            if preconditioner not in ("twogrid", "pd", "factor"):
                raise ValueError(f"preconditioner must be 'twogrid', 'pd' or 'factor', got {preconditioner!r}")
            preconditioner = {"twogrid": TwoGrid, "pd": ProjectiveDynamics, "factor": DirectFactor}[preconditioner]()
        self.tol = tol
        self.max_iter = max_iter
        self.history = history
        self.precond: Preconditioner = preconditioner
        self.fused = bool(fused)
        self._key: tuple[int, int] | None = None
        self._model_ref: ElasticModel | None = None

    # -- per-model-version cache -------------------------------------------------------------
    def _prepare(self, model: ElasticModel) -> None:
        key = (id(model), model.version)
        if self._key == key and self._model_ref is model:
            return
        n = model.n_nodes
        free = model.node_free
        ncomp, label = model.components()
        supported = np.zeros(ncomp, dtype=bool)
        supported[np.unique(label[model.node_fixed])] = True
        floating = ~supported[label] & free
        k = model.spring_stiffness
        w_prox = 1e-3 * float(k.mean()) if len(k) else 1.0
        # isolated free nodes (all springs cut) also need the proximal term
        deg = np.bincount(model.spring_nodes.ravel(), minlength=n)
        floating |= (deg == 0) & free
        prox = np.where(floating, w_prox, 0.0)
        idx = np.flatnonzero(free)
        if len(idx):
            self.precond.build(model, prox, self._model_ref)
        self._free_idx = idx
        self._fixed_idx = np.flatnonzero(model.node_fixed)
        self._load = float(np.linalg.norm(model.node_mass[idx, None] * model.gravity[None, :]))
        # the residual's scale never falls below 1e-9 of the springs' forces at 100 % strain:
        # an unloaded model at rest (no gravity, no knife: a massless predictor model) has
        # forces and gradient of rounding size only, whose ratio is no measure of convergence
        # (found when that ratio was O(1) and a solve at the exact rest state ran to max_iter)
        kl = np.bincount(model.spring_nodes.ravel(), weights=np.repeat(k * model.spring_rest_len, 2), minlength=n)
        self._load = max(self._load, 1e-9 * float(np.linalg.norm(kl[idx])))
        self._prox = prox
        self._floating = int(floating.sum())
        self._key = key
        self._model_ref = model

    def reset(self) -> None:
        """Forget the per-model cache: the next solve prepares (and builds the preconditioner)
        again, even for the same model version."""
        self._key = None
        self._model_ref = None

    def factorisations(self) -> tuple[int, int] | None:
        """The (model id, version) the current factorisation belongs to."""
        return self._key

    # -- the solve ---------------------------------------------------------------------------
    def solve(
        self, model: ElasticModel, pos0: Array, blade: Array | None = None, guess: Array | None = None
    ) -> EquilibriumResult:
        """Settle ``model`` from the warm start ``pos0`` (n, 3) with the blade (or none) fixed.

        ``blade`` is the 16-vector of ``knife.blade_vector``. ``guess`` (n, 3): another
        starting point (e.g. extrapolated from the last two equilibria); the solve starts from
        whichever of the two has the lower energy (the proximal term of floating pieces stays
        anchored at ``pos0``). Returns an :class:`EquilibriumResult`; ``pos0`` is not modified.
        """
        if pos0.shape != (model.n_nodes, 3):
            raise ValueError(f"pos0 must have shape ({model.n_nodes}, 3), got {pos0.shape}")
        if not np.all(np.isfinite(pos0)):
            raise ValueError("pos0 contains NaN or inf")
        self._prepare(model)
        ob = _Objective(model, blade, pos0, self._fixed_idx, self._free_idx, self._prox, self._floating > 0, self._load)
        if len(self._free_idx) == 0:
            E, _ = ob.fg(pos0)
            return EquilibriumResult(pos0.copy(), True, 0, 0.0, E, ob.wrapped.astype(bool), 0)
        use_guess = guess is not None and guess.shape == pos0.shape and bool(np.all(np.isfinite(guess)))
        pre = self.precond
        arrays = pre.fused_arrays() if self.fused and type(pre) is TwoGrid and type(model) is SpringModel else None
        if arrays is not None:
            assert isinstance(model, SpringModel)
            return self._solve_fused(model, ob, pos0, guess if use_guess else None, blade, arrays)
        begin = getattr(pre, "begin_solve", None)
        if begin is not None:
            begin()
        pre.update(model, pos0, blade, self._prox)
        xf = pos0.copy()
        E, g = ob.fg(xf)
        if guess is not None and use_guess:
            xg = guess.copy()
            xg[ob.fixed_idx] = pos0[ob.fixed_idx]
            kept = (ob.wrapped.copy(), ob.physical)  # what fg leaves of the evaluation at pos0
            Eg, gg = ob.fg(xg)
            if Eg < E:
                xf, E, g = xg, Eg, gg
            else:
                ob.wrapped[:], ob.physical = kept
        return self._lbfgs(model, ob, xf, E, g, blade)

    def _solve_fused(
        self, model: SpringModel, ob: "_Objective", pos0: Array, guess: Array | None, blade: Array | None, arrays
    ) -> EquilibriumResult:
        """The whole solve in one compiled call (``_lbfgs.solve_twogrid``)."""
        use_blade = blade is not None
        xf, ok, it, res, E = _lbfgs.solve_twogrid(
            pos0,
            guess if guess is not None else pos0,
            guess is not None,
            _lbfgs.SpringArrays(
                model.spring_nodes, model.spring_rest_len, model.spring_stiffness, model.node_mass, model.gravity
            ),
            np.asarray(blade, dtype=float) if use_blade else np.zeros(16),
            use_blade,
            ob.fixed_idx,
            ob.idx,
            self._prox,
            ob.has_prox,
            arrays,
            float(self.tol),
            int(self.max_iter),
            int(self.history),
            float(ob.load),
            REFRESH,
            ob.wrapped,
            np.empty(model.n_nodes),
        )
        return EquilibriumResult(xf, bool(ok), int(it), float(res), float(E), ob.wrapped.astype(bool), self._floating)

    def _lbfgs(
        self, model: ElasticModel, ob: "_Objective", xf: Array, E: float, g: Array, blade: Array | None
    ) -> EquilibriumResult:
        """L-BFGS with H0 = the preconditioner and a backtracking line search, from ``xf``
        (energy ``E``, gradient ``g``); the linearisation renewed after a shortened step or
        ``REFRESH`` iterations."""
        pre = self.precond
        h = self.history
        S = np.empty((h,) + xf.shape)
        Y = np.empty((h,) + xf.shape)
        rho = np.zeros(h)
        alpha = np.zeros(h)
        q = np.empty_like(xf)
        count = head = 0
        it = since = 0
        # the scale is refreshed only when the residual test passes (it changes slowly)
        scale = ob.scale(xf)
        res = float(np.linalg.norm(g)) / scale
        while res > self.tol and it < self.max_iter:
            # L-BFGS two-loop recursion with H0 = the preconditioner
            _kernels.lbfgs_first_loop(g, S, Y, rho, count, head, alpha, q)
            r = pre.apply(q)
            _kernels.lbfgs_second_loop(r, S, Y, rho, count, head, alpha)
            d = -r
            gd = float(np.vdot(g, d))
            if gd >= 0:  # not a descent direction: restart from the preconditioned gradient
                count = 0
                d = -pre.apply(g)
                gd = float(np.vdot(g, d))
            step = 1.0
            for _ in range(40):
                xn = xf + step * d
                En, gn = ob.fg(xn)
                if En <= E + 1e-4 * step * gd or abs(En - E) <= 1e-14 * max(1.0, abs(E)):
                    break
                step *= 0.5
            since += 1
            if step < 1.0 or since >= REFRESH:
                # the linearisation is stale (large motion, e.g. a sliver swinging free)
                pre.update(model, xn, blade, self._prox)
                since = 0
            s_new = xn - xf
            y_new = gn - g
            sy = float(np.vdot(s_new, y_new))
            if sy > 1e-16 * np.sqrt(np.vdot(s_new, s_new) * np.vdot(y_new, y_new)):
                S[head] = s_new
                Y[head] = y_new
                rho[head] = 1.0 / sy
                head = (head + 1) % h
                count = min(count + 1, h)
            xf, E, g = xn, En, gn
            it += 1
            res = float(np.linalg.norm(g)) / scale
            if res <= self.tol:
                scale = ob.scale(xf)
                res = float(np.linalg.norm(g)) / scale
        # wrapped and physical are from the evaluation at xf (the last accepted point)
        return EquilibriumResult(
            xf, bool(res <= self.tol), it, res, ob.physical, ob.wrapped.astype(bool), self._floating
        )


class _Objective:
    """The solve's objective on full (n, 3) arrays whose fixed-node rows of the gradient are
    kept at zero: the model's energy with the blade, plus the proximal term that anchors
    floating pieces at ``pos0``; and the residual's scale."""

    def __init__(
        self,
        model: ElasticModel,
        blade: Array | None,
        pos0: Array,
        fixed_idx: NDArray[np.int64],
        idx: NDArray[np.int64],
        prox: Array,
        has_prox: bool,
        load: float,
    ):
        self.model, self.blade = model, blade
        self.fixed_idx, self.idx = fixed_idx, idx
        self.prox = prox[:, None]
        self.has_prox = has_prox
        self.anchor = pos0.copy() if has_prox else pos0
        self.load = load
        self.wrapped = np.empty(model.n_springs, dtype=np.int8)
        self.physical = 0.0  # the last evaluation's energy without the proximal term
        self._magbuf = np.empty(model.n_nodes)

    def fg(self, xf: Array) -> tuple[float, Array]:
        g = np.empty_like(xf)
        E = self.model.energy_and_grad(xf, self.blade, g, self.wrapped)
        self.physical = E
        g[self.fixed_idx] = 0.0
        if self.has_prox:
            d = xf - self.anchor
            E += 0.5 * float(np.sum(self.prox * d * d))
            g += self.prox * d
        return E, g

    def scale(self, xf: Array) -> float:
        return max(self.load, self.model.force_scale(xf, self.idx, self._magbuf), 1e-300)
