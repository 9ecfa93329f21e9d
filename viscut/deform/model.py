"""The mass-spring model of eq. (1): immutable topology and parameters, separate state.

Like MuJoCo's mjModel/mjData: :class:`SpringModel` holds what does not change between cuts
(springs, rest lengths, per-spring stiffness, masses, fixed set, gravity); the state is just
the node positions, an ``(n, 3)`` array in the object frame F_o. A cut returns a new model
(``version`` + 1) and the positions carry over explicitly, so no cached factorisation can go
stale unnoticed: solvers key their caches on ``(id(model), model.version)``.

Eq. (1) of the paper, with the units made consistent::

    N_i(t) = N_i(t-1) - alpha * sum_j k_ij Delta_ij(t) + alpha * m_i * g_vec

where ``Delta_ij`` is the vector (|x_i - x_j| - L_ij) (x_i - x_j)/|x_i - x_j| and ``g_vec``
points down (the paper's "- m g" assumes g points up). With a homogeneous stiffness k and
mass m this is ``theta = [alpha k, alpha m]`` of eq. (8): theta1 is dimensionless, theta2 is
in s^2. Eq. (1) is one gradient-descent step of step size alpha on the potential energy;
it is stable for ``theta1 * lambda_max(unit stiffness Laplacian) < 2`` and safely so for
``theta1 * max_degree < 1``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.mesh import TetMesh
from viscut.deform import _kernels

Array = NDArray[np.float64]

__all__ = [
    "SpringModel",
    "from_mesh",
    "delta_sum",
    "delta_sum_ref",
    "explicit_step",
    "explicit_step_ref",
    "energy_grad",
    "energy_grad_ref",
    "GRAVITY",
    "graph_components",
]

GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True, eq=False)
class SpringModel:
    """Topology and parameters of the mass-spring model (immutable between cuts).

    Attributes (n nodes, s springs):
        node_rest: (n, 3) rest positions in F_o (m), also the material coordinates.
        spring_nodes: (s, 2) node indices.
        spring_rest_len: (s,) rest lengths (m).
        spring_stiffness: (s,) stiffness k_ij (N/m).
        spring_id: (s,) index of each spring in the uncut model (survives cuts).
        node_mass: (n,) masses (kg).
        node_fixed: (n,) bool.
        gravity: (3,) gravity in F_o (m/s^2), pointing down.
        k_nominal: the homogeneous stiffness the paper's theta refers to (N/m).
        version: number of cut operations applied.
    """

    node_rest: Array
    spring_nodes: NDArray[np.int64]
    spring_rest_len: Array
    spring_stiffness: Array
    spring_id: NDArray[np.int64]
    node_mass: Array
    node_fixed: NDArray[np.bool_]
    gravity: Array = field(default_factory=lambda: GRAVITY.copy())
    k_nominal: float = 1.0
    version: int = 0

    def __post_init__(self) -> None:
        for name in (
            "node_rest",
            "spring_nodes",
            "spring_rest_len",
            "spring_stiffness",
            "spring_id",
            "node_mass",
            "node_fixed",
            "gravity",
        ):
            getattr(self, name).setflags(write=False)

    @property
    def n_nodes(self) -> int:
        return int(self.node_rest.shape[0])

    @property
    def n_springs(self) -> int:
        return int(self.spring_nodes.shape[0])

    @property
    def node_free(self) -> NDArray[np.bool_]:
        return ~self.node_fixed

    def degree(self) -> NDArray[np.int64]:
        """Number of springs at each node."""
        return np.bincount(self.spring_nodes.ravel(), minlength=self.n_nodes)

    def energy_and_grad(self, pos: Array, blade: Array | None, grad: Array, wrapped: NDArray[np.int8]) -> float:
        """Potential energy (J) and its gradient into ``grad`` (n, 3), knife included (the
        interface the equilibrium solver calls; see :func:`energy_grad`)."""
        return energy_grad(self, pos, blade, grad, wrapped)[0]

    def force_scale(self, pos: Array, free_idx: NDArray[np.int64], buf: Array) -> float:
        """The residual's force scale: the norm over free nodes of sum_s k_s |l_s - L_s|."""
        return float(
            _kernels.force_magnitude_norm(
                pos, self.spring_nodes, self.spring_rest_len, self.spring_stiffness, free_idx, buf
            )
        )

    def without_springs(self, remove: ArrayLike) -> "SpringModel":
        """A new model (version + 1) with the springs at positions ``remove`` severed."""
        keep = np.ones(self.n_springs, dtype=bool)
        keep[np.asarray(remove, dtype=np.int64)] = False
        return replace(
            self,
            spring_nodes=self.spring_nodes[keep].copy(),
            spring_rest_len=self.spring_rest_len[keep].copy(),
            spring_stiffness=self.spring_stiffness[keep].copy(),
            spring_id=self.spring_id[keep].copy(),
            node_rest=self.node_rest.copy(),
            node_mass=self.node_mass.copy(),
            node_fixed=self.node_fixed.copy(),
            gravity=self.gravity.copy(),
            version=self.version + 1,
        )

    def components(self) -> tuple[int, NDArray[np.int32]]:
        """Connected components of the spring graph: (count, label per node)."""
        return graph_components(self.n_nodes, self.spring_nodes)


def graph_components(n: int, pairs: NDArray[np.int64]) -> tuple[int, NDArray[np.int32]]:
    """Connected components of the graph on ``n`` vertices with edges ``pairs`` (m, 2):
    (count, label per vertex), numbered in the order of each component's smallest vertex (the
    numba union-find ``_kernels.graph_labels``; :func:`_graph_components_ref` is scipy's)."""
    label = np.empty(n, np.int32)
    p = np.ascontiguousarray(pairs, dtype=np.int64).reshape(-1, 2)
    return int(_kernels.graph_labels(n, p, label)), label


def _graph_components_ref(n: int, pairs: NDArray[np.int64]) -> tuple[int, NDArray[np.int32]]:
    """Reference of :func:`graph_components`: scipy's connected components."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(a, directed=False)


def from_mesh(
    mesh: TetMesh,
    stiffness: float,
    variation: float = 0.0,
    rng: np.random.Generator | None = None,
    gravity: ArrayLike = GRAVITY,
) -> SpringModel:
    """Spring model on the edges of ``mesh`` with stiffness ``k (1 + U(-variation, variation))``.

    ``rng`` is required when ``variation > 0`` (a seeded generator, for reproducibility).
    """
    s = len(mesh.edges)
    k = np.full(s, float(stiffness))
    if variation > 0:
        if rng is None:
            raise ValueError("a numpy Generator is required for stiffness variation")
        k *= 1.0 + rng.uniform(-variation, variation, s)
    rest = np.linalg.norm(mesh.node_rest[mesh.edges[:, 0]] - mesh.node_rest[mesh.edges[:, 1]], axis=1)
    return SpringModel(
        node_rest=mesh.node_rest.copy(),
        spring_nodes=mesh.edges.copy(),
        spring_rest_len=rest,
        spring_stiffness=k,
        spring_id=np.arange(s, dtype=np.int64),
        node_mass=mesh.node_mass.copy(),
        node_fixed=mesh.node_fixed.copy(),
        gravity=np.asarray(gravity, dtype=float).copy(),
        k_nominal=float(stiffness),
    )


# --- public wrappers and numpy references ----------------------------------------------------


def delta_sum(model: SpringModel, pos: Array, weight: Array | None = None, out: Array | None = None) -> Array:
    """sum_j w_ij Delta_ij for every node, (n, 3) (eq. 1, 9). Default weight k_ij / k_nominal."""
    if weight is None:
        weight = model.spring_stiffness / model.k_nominal
    if out is None:
        out = np.empty((model.n_nodes, 3))
    _kernels.spring_delta_sum(pos, model.spring_nodes, model.spring_rest_len, weight, out)
    return out


def delta_sum_ref(model: SpringModel, pos: Array, weight: Array | None = None) -> Array:
    """Plain numpy reference of :func:`delta_sum`."""
    if weight is None:
        weight = model.spring_stiffness / model.k_nominal
    i, j = model.spring_nodes.T
    d = pos[i] - pos[j]
    l = np.linalg.norm(d, axis=1)
    c = (weight * (l - model.spring_rest_len) / np.where(l > 0, l, 1.0))[:, None] * d
    out = np.zeros((model.n_nodes, 3))
    for k in range(3):
        out[:, k] = np.bincount(i, c[:, k], model.n_nodes) - np.bincount(j, c[:, k], model.n_nodes)
    return out


def explicit_step(
    model: SpringModel, pos: Array, theta: ArrayLike, out: Array | None = None, work: Array | None = None
) -> Array:
    """One iteration of eq. (1) with theta = [alpha k, alpha m] (eq. 8); returns new positions.

    Uses the relative per-spring stiffness k_ij / k_nominal, so with a homogeneous model it
    is exactly the paper's update. Fixed nodes do not move.
    """
    th1, th2 = (float(v) for v in np.asarray(theta, dtype=float)[:2])
    if out is None:
        out = np.empty_like(pos)
    if work is None:
        work = np.empty_like(pos)
    _kernels.explicit_step(
        pos,
        model.spring_nodes,
        model.spring_rest_len,
        model.spring_stiffness / model.k_nominal,
        th1,
        th2 * model.gravity,
        model.node_free,
        work,
        out,
    )
    return out


def explicit_step_ref(model: SpringModel, pos: Array, theta: ArrayLike) -> Array:
    """Plain numpy reference of :func:`explicit_step`."""
    th = np.asarray(theta, dtype=float)
    out = pos - th[0] * delta_sum_ref(model, pos) + th[1] * model.gravity
    out[model.node_fixed] = pos[model.node_fixed]
    return out


def energy_grad(
    model: SpringModel,
    pos: Array,
    blade: Array | None = None,
    grad: Array | None = None,
    wrapped: NDArray[np.int8] | None = None,
) -> tuple[float, Array]:
    """Potential energy (J) and gradient (n, 3) with optional knife contact (blade vector)."""
    if grad is None:
        grad = np.empty((model.n_nodes, 3))
    if wrapped is None:
        wrapped = np.empty(model.n_springs, dtype=np.int8)
    use = blade is not None
    b = blade if use else np.zeros(16)
    E = _kernels.energy_grad(
        pos,
        model.spring_nodes,
        model.spring_rest_len,
        model.spring_stiffness,
        model.node_mass,
        model.gravity,
        b,
        use,
        grad,
        wrapped,
    )
    return float(E), grad


def energy_grad_ref(model: SpringModel, pos: Array) -> tuple[float, Array]:
    """Numpy reference of :func:`energy_grad` without the knife."""
    i, j = model.spring_nodes.T
    l = np.linalg.norm(pos[i] - pos[j], axis=1)
    dl = l - model.spring_rest_len
    E = 0.5 * np.sum(model.spring_stiffness * dl**2) - np.sum(model.node_mass * (pos @ model.gravity))
    g = delta_sum_ref(model, pos, model.spring_stiffness) - model.node_mass[:, None] * model.gravity
    return float(E), g
