"""The FEM plant: linear tetrahedra with a stable Neo-Hookean energy, knife contact, cutting.

An object model independent of the controller's mass-spring model (eq. 1), so the method is
tested against a material its model does not describe. The controller never
sees it: ``object.model = "fem"`` changes the plant only.

Elasticity. Each tetrahedron t of the rest mesh has the deformation gradient
``F = Ds Dm^-1`` (Ds, Dm: edge matrices of the deformed and rest tetrahedron) and the stable
Neo-Hookean energy density of Smith, de Goes & Kim (ACM TOG 37(2), 2018), in the form without
the ``log(I_C + 1)`` term::

    Psi(F) = mu/2 (I_C - 3) + lam'/2 [(J - alpha)^2 - (1 - alpha)^2],
    lam' = lambda + mu,  alpha = 1 + mu / lam'

with the Lame parameters (lambda, mu) of ``youngs_modulus`` E and ``poisson_ratio`` nu. At
F = I it is at rest (P = 0); its small-strain limit is linear elasticity with (lambda, mu)
(the test compares the sag of a box with a linear-elastic solution assembled by scikit-fem on
the same mesh); it stays smooth under large compression and inversion (J <= 0), unlike the
classical ``log J`` Neo-Hookean. Node masses are the lumped ``density * V / 4``, which for
linear tetrahedra is exactly the consistent load of a uniform body force.

Equilibrium. The same machinery as the spring plant (``solve.EquilibriumSolver``: L-BFGS on
the potential energy, warm-started, with the proximal term for cut-free pieces); its initial
inverse Hessian is :class:`LinearElasticPreconditioner`, the sparse Cholesky factor of the
linear-elastic stiffness at rest of the live elements (refactored after a cut).

Knife contact. As the spring plant's, on the mesh edges: nodes within the blade's contact
radius are pushed out by its penalty, and every edge of a live element that crosses the blade
is routed over the blade's edges with a penalty ``k_e/2 (l_routed - l_straight)^2``,
``k_e = E L_e`` (``contact_scale`` times), so the blade presses on the material between nodes.

Cutting: element removal, as SOFA's carving (Courtecuisse et al., "Real-time simulation of
contact and cutting of heterogeneous soft-tissues", Medical Image Analysis 18(2), 2014) and the
element-deletion family of fracture models. A live tetrahedron that contains an edge the blade
routes and whose strain-energy density Psi exceeds ``fracture_energy`` (J/m^3, a critical
energy density) is removed: the blade has crushed the material in front of its edge past
what it withstands. Known limits: the material removed is a kerf about one element wide
(volume is lost), and the cut surface follows element faces. The cut is measured in material
coordinates through the live elements (``material_of``), as for the spring plant.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from viscut.mesh import TetMesh, pull_back
from viscut.plant import _fem
from viscut.deform.knife import Blade, Contact, CutEvent, blade_vector, blade_wrench
from viscut.deform.model import GRAVITY, graph_components
from viscut.deform.precond import sparse_cholesky
from viscut.deform.object import SettleReport, Settling, _no_contact
from viscut.deform.solve import EquilibriumSolver

Array = NDArray[np.float64]

__all__ = [
    "FemModel",
    "fem_from_mesh",
    "lame",
    "energy_grad_ref",
    "linear_stiffness",
    "LinearElasticPreconditioner",
    "FemObject",
    "fem_contact",
]


def lame(E: float, nu: float) -> tuple[float, float]:
    """Lame parameters (lambda, mu) of Young's modulus E (Pa) and Poisson's ratio nu."""
    if not E > 0:
        raise ValueError(f"youngs_modulus must be > 0, got {E}")
    if not -1.0 < nu < 0.5:
        raise ValueError(f"poisson_ratio must be in (-1, 0.5), got {nu}")
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def _edge_keys(tets: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """(t, 6) key ``i n + j`` (i < j) of each tetrahedron's six edges, ``n`` nodes."""
    a = tets[:, [0, 0, 0, 1, 1, 2]]
    b = tets[:, [1, 2, 3, 2, 3, 3]]
    return np.minimum(a, b) * n + np.maximum(a, b)


def _edges_of(tets: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """(s, 2) the unique edges (i < j) of ``tets``, sorted."""
    key = np.unique(_edge_keys(tets, n))
    return np.column_stack([key // n, key % n]).astype(np.int64)


@dataclass(frozen=True, eq=False)
class FemModel:
    """Topology and parameters of the FEM plant (immutable between cuts; a cut returns a new
    model with ``version`` + 1, like :class:`~viscut.deform.model.SpringModel`).

    Attributes (n nodes, t live tetrahedra, s live edges):
        node_rest: (n, 3) rest positions (F_o, m), the material coordinates.
        tets: (t, 4) live tetrahedra (positively oriented at rest).
        tet_id: (t,) index of each in the uncut mesh.
        Dm_inv: (t, 3, 3) inverse rest edge matrices; vol: (t,) rest volumes (m^3).
        mu, lam, alpha: (t,) stable Neo-Hookean parameters (``lam`` = Lame lambda + mu).
        youngs: (t,) Young's modulus per element (Pa).
        node_mass: (n,) lumped masses (kg); node_fixed: (n,) bool (the support, and nodes a cut
            left in no element); gravity: (3,) in F_o.
        spring_nodes: (s, 2) the live edges (the knife's contact edges; also the graph the
            solver finds cut-free pieces on); spring_rest_len: (s,) their rest lengths;
            spring_stiffness: (s,) their contact penalty k_e (N/m).
        fracture_energy: (t,) critical energy density per element (J/m^3).
    """

    node_rest: Array
    tets: NDArray[np.int64]
    tet_id: NDArray[np.int64]
    Dm_inv: Array
    vol: Array
    mu: Array
    lam: Array
    alpha: Array
    youngs: Array
    node_mass: Array
    node_fixed: NDArray[np.bool_]
    spring_nodes: NDArray[np.int64]
    spring_rest_len: Array
    spring_stiffness: Array
    fracture_energy: Array
    gravity: Array = field(default_factory=lambda: GRAVITY.copy())
    contact_scale: float = 1.0
    version: int = 0

    @property
    def n_nodes(self) -> int:
        return int(self.node_rest.shape[0])

    @property
    def n_springs(self) -> int:
        return int(self.spring_nodes.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def node_free(self) -> NDArray[np.bool_]:
        return ~self.node_fixed

    def components(self) -> tuple[int, NDArray[np.int32]]:
        """Connected components of the live elements' edge graph: (count, label per node)."""
        return graph_components(self.n_nodes, self.spring_nodes)

    # -- what the equilibrium solver calls ------------------------------------------------
    def energy_and_grad(self, pos: Array, blade: Array | None, grad: Array, wrapped: NDArray[np.int8]) -> float:
        """Potential energy (J) and its gradient into ``grad`` (n, 3), knife included."""
        use = blade is not None
        return float(
            _fem.energy_grad(
                pos,
                self.tets,
                self.Dm_inv,
                self.vol,
                self.mu,
                self.lam,
                self.alpha,
                self.node_mass,
                self.gravity,
                self.spring_nodes,
                self.spring_stiffness,
                blade if use else np.zeros(16),
                use,
                grad,
                wrapped,
            )
        )

    def force_scale(self, pos: Array, free_idx: NDArray[np.int64], buf: Array) -> float:
        """The residual's force scale: the norm over free nodes of their elastic force magnitudes."""
        return float(
            _fem.force_magnitude_norm(
                pos, self.tets, self.Dm_inv, self.vol, self.mu, self.lam, self.alpha, free_idx, buf
            )
        )

    def energy_density(self, pos: Array, which: ArrayLike | None = None) -> Array:
        """Psi(F) (J/m^3) of the live tetrahedra ``which`` (positions into ``tets``; all)."""
        w = np.arange(self.n_tets) if which is None else np.asarray(which, dtype=np.int64)
        out = np.empty(len(w))
        _fem.energy_density(pos, self.tets, self.Dm_inv, self.mu, self.lam, self.alpha, w, out)
        return out

    def without_tets(self, remove: ArrayLike) -> "FemModel":
        """A new model (version + 1) with the live tetrahedra at positions ``remove`` deleted."""
        keep = np.ones(self.n_tets, dtype=bool)
        keep[np.asarray(remove, dtype=np.int64)] = False
        tets = self.tets[keep]
        edges = _edges_of(tets, self.n_nodes)
        L = np.linalg.norm(self.node_rest[edges[:, 0]] - self.node_rest[edges[:, 1]], axis=1)
        # contact penalty of an edge: the stiffest element it belongs to (E L_e)
        k = _edge_stiffness(edges, L, tets, self.youngs[keep], self.contact_scale, self.n_nodes)
        # a node left in no element is debris with no stiffness: it is held where it is
        # (under the solver's proximal term alone it would creep down at every solve)
        orphan = np.bincount(tets.ravel(), minlength=self.n_nodes) == 0
        return replace(
            self,
            tets=tets,
            node_fixed=self.node_fixed | orphan,
            tet_id=self.tet_id[keep],
            Dm_inv=self.Dm_inv[keep],
            vol=self.vol[keep],
            mu=self.mu[keep],
            lam=self.lam[keep],
            alpha=self.alpha[keep],
            youngs=self.youngs[keep],
            fracture_energy=self.fracture_energy[keep],
            spring_nodes=edges,
            spring_rest_len=L,
            spring_stiffness=k,
            version=self.version + 1,
        )


def _edge_stiffness(
    edges: NDArray[np.int64], L: Array, tets: NDArray[np.int64], youngs: Array, scale: float, n: int
) -> Array:
    """k_e = scale * max(E of the elements containing the edge) * L_e (N/m)."""
    if len(edges) == 0:
        return np.zeros(0)
    key = edges[:, 0] * n + edges[:, 1]
    pos = np.searchsorted(key, _edge_keys(tets, n).ravel())
    Emax = np.zeros(len(edges))
    np.maximum.at(Emax, pos, np.repeat(youngs, 6))
    return scale * Emax * L


def fem_from_mesh(
    mesh: TetMesh,
    youngs_modulus: float,
    poisson_ratio: float,
    fracture_energy: float | ArrayLike,
    variation: float = 0.0,
    rng: np.random.Generator | None = None,
    gravity: ArrayLike = GRAVITY,
    contact_scale: float = 1.0,
) -> FemModel:
    """FEM model on ``mesh`` (its masses are the density's lumped masses).

    Young's modulus per element is ``E (1 + U(-variation, variation))`` (``rng`` required when
    ``variation > 0``); ``fracture_energy`` is one value or one per element (J/m^3).
    """
    lam0, mu0 = lame(youngs_modulus, poisson_ratio)
    t = mesh.n_tets
    scale = np.ones(t)
    if variation > 0:
        if rng is None:
            raise ValueError("a numpy Generator is required for stiffness variation")
        scale = 1.0 + rng.uniform(-variation, variation, t)
    X = mesh.node_rest
    Dm = np.stack([X[mesh.tets[:, a]] - X[mesh.tets[:, 0]] for a in (1, 2, 3)], axis=2)  # columns
    vol = np.linalg.det(Dm) / 6.0
    if np.any(vol <= 0):
        raise ValueError("fem: the mesh has inverted or degenerate tetrahedra at rest")
    mu = mu0 * scale
    lam = (lam0 + mu0) * scale
    alpha = 1.0 + mu / lam
    Wc = np.broadcast_to(np.asarray(fracture_energy, dtype=float), (t,)).copy()
    if np.any(~(Wc > 0)):
        raise ValueError("fracture_energy must be > 0")
    edges = mesh.edges.astype(np.int64)
    L = np.linalg.norm(X[edges[:, 0]] - X[edges[:, 1]], axis=1)
    youngs = youngs_modulus * scale
    return FemModel(
        node_rest=X.copy(),
        tets=mesh.tets.astype(np.int64).copy(),
        tet_id=np.arange(t, dtype=np.int64),
        Dm_inv=np.ascontiguousarray(np.linalg.inv(Dm)),
        vol=vol,
        mu=mu,
        lam=lam,
        alpha=alpha,
        youngs=youngs,
        node_mass=mesh.node_mass.copy(),
        node_fixed=mesh.node_fixed.copy(),
        spring_nodes=edges,
        spring_rest_len=L,
        spring_stiffness=_edge_stiffness(edges, L, mesh.tets.astype(np.int64), youngs, contact_scale, mesh.n_nodes),
        fracture_energy=Wc,
        gravity=np.asarray(gravity, dtype=float).copy(),
        contact_scale=float(contact_scale),
    )


# --- numpy references -----------------------------------------------------------------------


def energy_grad_ref(model: FemModel, pos: Array) -> tuple[float, Array]:
    """Plain numpy reference of the FEM energy and gradient without the knife."""
    T = model.tets
    Ds = np.stack([pos[T[:, a]] - pos[T[:, 0]] for a in (1, 2, 3)], axis=2)
    F = Ds @ model.Dm_inv
    J = np.linalg.det(F)
    Ic = np.einsum("tij,tij->t", F, F)
    cof = J[:, None, None] * np.transpose(np.linalg.inv(F), (0, 2, 1))
    mu, lam, al = model.mu[:, None, None], model.lam[:, None, None], model.alpha
    Psi = 0.5 * model.mu * (Ic - 3.0) + 0.5 * model.lam * ((J - al) ** 2 - (1.0 - al) ** 2)
    P = mu * F + lam * (J - al)[:, None, None] * cof
    G = model.vol[:, None, None] * P @ np.transpose(model.Dm_inv, (0, 2, 1))  # (t, 3, 3) columns 1..3
    g = np.zeros_like(pos)
    for a in range(3):
        np.add.at(g, T[:, a + 1], G[:, :, a])
    np.add.at(g, T[:, 0], -G.sum(axis=2))
    E = float(np.sum(model.vol * Psi) - np.sum(model.node_mass * (pos @ model.gravity)))
    return E, g - model.node_mass[:, None] * model.gravity


def element_stiffness(model: FemModel) -> Array:
    """(t, 12, 12) linear-elastic stiffness at rest of each live element (dof 3 a + d)."""
    T = model.tets
    g = np.empty((model.n_tets, 4, 3))  # shape-function gradients
    g[:, 1:] = model.Dm_inv  # row a-1 of Dm^-1 is grad N_a
    g[:, 0] = -model.Dm_inv.sum(axis=1)
    lam = model.lam - model.mu  # Lame lambda
    mu = model.mu
    V = model.vol
    # K_ab[i, j] = V (lam g_a,i g_b,j + mu g_a,j g_b,i + mu delta_ij g_a . g_b)
    K = (
        lam[:, None, None, None, None] * np.einsum("tai,tbj->taibj", g, g)
        + mu[:, None, None, None, None] * np.einsum("taj,tbi->taibj", g, g)
        + mu[:, None, None, None, None] * np.einsum("tak,tbk,ij->taibj", g, g, np.eye(3))
    )
    K *= V[:, None, None, None, None]
    return K.reshape(len(T), 12, 12)


def linear_stiffness(model: FemModel, prox: Array | None = None, blocks: Array | None = None) -> sp.csr_matrix:
    """Linear-elastic stiffness at rest (3n x 3n, dof 3 i + d) of the live elements, plus a
    diagonal ``prox`` (n,) per node: the Hessian of the energy at F = I. ``blocks``: the
    live elements' :func:`element_stiffness`, if already known."""
    n = model.n_nodes
    T = model.tets
    K = element_stiffness(model) if blocks is None else blocks
    dof = (3 * T[:, :, None] + np.arange(3)).reshape(len(T), 12)
    rows = np.repeat(dof, 12, axis=1).ravel()
    cols = np.tile(dof, (1, 12)).ravel()
    A = sp.coo_matrix((K.ravel(), (rows, cols)), shape=(3 * n, 3 * n)).tocsr()
    if prox is not None:
        A = A + sp.diags(np.repeat(prox, 3))
    return A


class LinearElasticPreconditioner:
    """H0 of the L-BFGS solve for the FEM plant: the sparse Cholesky factor of the linear-elastic
    stiffness at rest of the live elements on the free nodes (plus the proximal term of
    cut-free pieces, and a small multiple of the diagonal so nodes left without elements keep
    it SPD), refactored per model version. Constant during a solve."""

    name = "linear-elastic"

    def __init__(self, refactor_fraction: float = 0.02):
        #: a cut that leaves at least 1 - this fraction of the elements of the last
        #: factorisation keeps it (``stale``): removing a few elements changes K by a low-rank
        #: term that L-BFGS's updates absorb, and the stiffer old matrix is still SPD. A piece
        #: left hanging on an edge is a mechanism the old matrix does not know of: the caller
        #: refactors (:meth:`invalidate`) when a solve with a stale factor does not converge.
        self.refactor_fraction = float(refactor_fraction)
        self.factorisations = 0
        self.stale = False
        self._lineage: tuple[int, int] | None = None
        self._blocks: Array | None = None  # element stiffness of the uncut mesh, by tet_id
        self._n_tets = 0
        self._prox_on = np.zeros(0, dtype=bool)

    def invalidate(self) -> None:
        """Refactor at the next :meth:`build`."""
        self._lineage = None

    def build(self, model: FemModel, prox: Array, previous: FemModel | None = None) -> None:
        lineage = (model.n_nodes, int(model.node_fixed.sum()))
        if (
            self._lineage == lineage
            and previous is not None
            and np.array_equal(prox > 0, self._prox_on)
            and model.n_tets >= (1.0 - self.refactor_fraction) * self._n_tets
        ):
            self.stale = model.n_tets != self._n_tets
            return
        self._lineage, self._n_tets, self._prox_on = lineage, model.n_tets, prox > 0
        self.stale = False
        self.factorisations += 1
        if model.version == 0:  # the uncut mesh's element stiffness, indexed by tet_id after cuts
            self._blocks = element_stiffness(model)
        blocks = (
            self._blocks[model.tet_id]
            if self._blocks is not None and len(self._blocks) > int(model.tet_id.max(initial=-1))
            else None
        )
        K = linear_stiffness(model, prox, blocks)
        idx = np.flatnonzero(model.node_free)
        dof = (3 * idx[:, None] + np.arange(3)).ravel()
        A = K[dof][:, dof].tocsc()
        d = A.diagonal()
        ref = float(d.max()) if len(d) else 1.0
        A = A + sp.diags(np.where(d > 1e-9 * ref, 1e-9 * ref, 1e-6 * ref))
        self._idx = idx
        self._solve = sparse_cholesky(A) if len(idx) else None

    def update(self, model: FemModel, pos: Array, blade: Array | None, prox: Array) -> None:
        """Nothing to do: the matrix does not depend on the state."""

    def apply(self, q: Array) -> Array:
        """z = K^-1 q for q (n, 3) with zero rows at fixed nodes (zero there too)."""
        z = np.zeros_like(q)
        if self._solve is None:
            return z
        z[self._idx] = self._solve(np.ascontiguousarray(q[self._idx]).reshape(-1, 1)).reshape(-1, 3)
        return z


def fem_contact(model: FemModel, pos: Array, blade_vec: Array) -> tuple[Contact, Array]:
    """The edges the blade routes (``Contact.springs``, ``strain`` = detour / rest length), the
    wrench on the blade, and the detours (m) of those edges."""
    s = model.n_springs
    det = np.empty(s)
    pts = np.zeros((s, 3))
    frc = np.zeros((s, 3))
    _fem.edge_contact(pos, model.spring_nodes, model.spring_stiffness, blade_vec, det, pts, frc)
    hit = np.flatnonzero(~np.isnan(det))
    f, tq = blade_wrench(pos, blade_vec, pts[hit], frc[hit])
    return Contact(hit, det[hit] / model.spring_rest_len[hit], pts[hit], f, tq), det[hit]


class FemObject(Settling):
    """The FEM plant's object, with the interface of :class:`~viscut.deform.object.DeformableObject`
    (``settle``, ``node_pos``, ``intact_tets``, ``material_of``, ``cuts``, ``mesh``)."""

    def __init__(
        self, mesh: TetMesh, model: FemModel, blade: Blade, solver: EquilibriumSolver | None = None, max_rounds: int = 8
    ):
        self.mesh = mesh
        self.model = model
        self.blade = blade
        self.solver = solver or EquilibriumSolver(preconditioner=LinearElasticPreconditioner())
        self.max_rounds = max_rounds
        self.node_pos = model.node_rest.copy()
        self.cuts: list[CutEvent] = []
        self.crumbs = 0  # elements removed because a cut left them hanging on a hinge
        self.crumb_fraction = 0.01  # largest hinged piece removed, as a fraction of the elements
        #: the blade's node penalty, at most 3x the median edge penalty E L_e: a blade far
        #: stiffer than a soft material leaves the solve ill-conditioned (measured: E = 2 kPa
        #: with the default 400 N/m stalled at a residual of 5e-6 after a few cuts)
        self.node_penalty = min(blade.contact_stiffness, 3.0 * float(np.median(model.spring_stiffness)))

    def _blade_vector(self, T_obj_knife: ArrayLike) -> Array:
        bv = blade_vector(T_obj_knife, self.blade)
        bv[15] = self.node_penalty
        return bv

    def _fracture(self, c: Contact, time: float) -> NDArray[np.int64]:
        """Positions (into ``model.tets``) of the live elements to remove, and their events."""
        m = self.model
        if len(c.springs) == 0:
            return np.zeros(0, np.int64)
        n = m.n_nodes
        key = np.sort(m.spring_nodes[c.springs], axis=1) @ np.array([n, 1])
        touched = np.flatnonzero(np.isin(_edge_keys(m.tets, n), key).any(axis=1))
        W = m.energy_density(self.node_pos, touched)
        gone = touched[W > m.fracture_energy[touched]]
        for t in gone:
            X = m.node_rest[m.tets[t]].mean(axis=0)
            self.cuts.append(CutEvent(int(m.tet_id[t]), float(time), X))
        return gone

    def _settle(self, T_obj_knife: ArrayLike | None, time: float) -> SettleReport:
        """Solve to equilibrium with the knife at ``T_obj_knife`` (None: no knife), remove the
        elements the blade has crushed past the fracture energy, re-solve until none is."""
        bv = None if T_obj_knife is None else self._blade_vector(T_obj_knife)
        cut = 0
        rounds = 0
        guess = self._extrapolated(T_obj_knife)  # a second warm start (``Settling``)
        while True:
            rounds += 1
            res = self._solve(bv, guess if rounds == 1 else None)
            self.node_pos = res.pos
            if bv is None:
                return SettleReport(res, 0, _no_contact(), rounds, False)
            c, _ = fem_contact(self.model, self.node_pos, bv)
            gone = self._fracture(c, time)
            if len(gone) == 0:
                return SettleReport(res, cut, c, rounds, False)
            self.model = self.model.without_tets(gone)
            cut += len(gone)
            hinged = self._hinged()
            if len(hinged):
                self.model = self.model.without_tets(hinged)
                self.crumbs += len(hinged)
            if rounds >= self.max_rounds:
                res = self._solve(bv)
                self.node_pos = res.pos
                return SettleReport(res, cut, fem_contact(self.model, self.node_pos, bv)[0], rounds, True)

    def _hinged(self) -> NDArray[np.int64]:
        """Live elements in face-connected pieces that have no face on the support but share a
        node or an edge with another piece or the support, and hold at most ``crumb_fraction``
        of the elements: crumbs the removal left hanging on a hinge (a mechanism with no
        static equilibrium near where it is, which only swings). They are removed too. Pieces
        cut entirely free stay (the solver's proximal term holds them)."""
        m = self.model
        T = m.tets
        t = len(T)
        if t == 0:
            return np.zeros(0, np.int64)
        faces = np.sort(np.concatenate([T[:, [1, 2, 3]], T[:, [0, 2, 3]], T[:, [0, 1, 3]], T[:, [0, 1, 2]]]), axis=1)
        owner = np.tile(np.arange(t), 4)
        _, inv, cnt = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        order = np.argsort(inv, kind="stable")
        shared = cnt[inv[order]] == 2
        a = owner[order][shared][0::2]
        b = owner[order][shared][1::2]
        ncomp, lab = graph_components(t, np.column_stack([a, b]))
        if ncomp == 1:
            return np.zeros(0, np.int64)
        # supported: an element with a face on the support (three fixed nodes); a piece that
        # touches the support at a vertex or along an edge only is a hinge too
        fixed_comp = np.zeros(ncomp, bool)
        fixed_comp[lab[m.node_fixed[T].sum(axis=1) >= 3]] = True
        touches = np.zeros(ncomp, bool)
        touches[lab[np.any(m.node_fixed[T], axis=1)]] = True
        # how many pieces each node belongs to
        node_comp = np.unique(np.column_stack([T.ravel(), np.repeat(lab, 4)]), axis=0)
        pieces_per_node = np.bincount(node_comp[:, 0], minlength=m.n_nodes)
        hinge_comp = np.zeros(ncomp, bool)
        hinge_comp[node_comp[pieces_per_node[node_comp[:, 0]] > 1, 1]] = True
        hinge_comp |= touches
        # only crumbs: a large piece hanging on a hinge stays (it swings; the solve copes)
        size = np.bincount(lab, minlength=ncomp)
        small = size <= max(8, int(self.crumb_fraction * len(self.mesh.tets)))
        return np.flatnonzero((hinge_comp & small & ~fixed_comp)[lab])

    def _solve(self, bv: Array | None, guess: Array | None = None):
        res = self.solver.solve(self.model, self.node_pos, bv, guess)
        pre = self.solver.precond
        if not res.converged and isinstance(pre, LinearElasticPreconditioner) and pre.stale:  # refactor, try again
            pre.invalidate()
            self.solver.reset()
            res = self.solver.solve(self.model, self.node_pos, bv)
        return res

    def intact_tets(self) -> NDArray[np.bool_]:
        """(t,) the mesh's tetrahedra that are still live."""
        ok = np.zeros(self.mesh.n_tets, dtype=bool)
        ok[self.model.tet_id] = True
        return ok

    def material_of(self, points_obj: ArrayLike) -> tuple[Array, Array]:
        """Pull deformed points (F_o) back to material coordinates through the live elements."""
        return pull_back(self.mesh, self.node_pos, points_obj, self.intact_tets())
