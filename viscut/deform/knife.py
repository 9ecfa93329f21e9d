"""Knife contact and cutting (topology change) on the mass-spring model.

The knife is a thin planar blade: in the knife frame F_k it is the quadrilateral
x in [-length, 0], y = 0, z in [0, height]; its bottom edge (z = 0) is the cutting edge and
its front edge (x = 0) meets it at the cutting point X_R = the origin of F_k (the paper's
"most front part of the knife", section 3.2.1).

Contact is modelled at the springs: a spring whose straight segment would pass through the
blade is routed over the blade edge that gives the shortest path (a string over a
pulley), so the blade pushes on the material it has not yet cut: the top surface sinks in
front of the edge during the plunge and is dragged along by the front edge while cutting.
The sum of those spring tensions is the object's reaction on the knife. A routed spring
whose strain ``l/L - 1`` exceeds the fracture strain is severed; every cut is recorded with
its time and the crossing point in material coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.deform import _kernels
from viscut.deform.model import SpringModel

Array = NDArray[np.float64]

__all__ = [
    "Blade",
    "blade_clear_of",
    "blade_vector",
    "blade_wrench",
    "Contact",
    "contact",
    "CutEvent",
    "sever",
    "segment_crosses_blade",
]


@dataclass(frozen=True)
class Blade:
    """Blade geometry in the knife frame (m): edge ``length`` back from X_R, ``height`` up.

    ``contact_radius`` (m) is the blade's half-thickness for node contact: nodes nearer the
    blade than that are pushed out by a penalty of stiffness ``contact_stiffness`` (N/m).
    """

    length: float
    height: float
    contact_radius: float = 0.001
    contact_stiffness: float = 400.0

    def __post_init__(self) -> None:
        if min(self.length, self.height, self.contact_radius, self.contact_stiffness) <= 0:
            raise ValueError("blade length, height, contact radius and stiffness must be > 0")

    def corners(self) -> Array:
        """(4, 3) corners in F_k: X_R, heel, top back, top front."""
        L, H = self.length, self.height
        return np.array([[0.0, 0.0, 0.0], [-L, 0.0, 0.0], [-L, 0.0, H], [0.0, 0.0, H]])


def blade_clear_of(node_pos: Array, T_obj_knife: ArrayLike, blade: Blade, margin: float = 0.0) -> bool:
    """Whether the blade (its quadrilateral grown by the contact radius and ``margin``) lies
    entirely outside the nodes' bounding box, so that it can touch no node and cross no
    spring or edge (a conservative test: False does not mean contact)."""
    T = np.asarray(T_obj_knife, dtype=float)
    c = blade.corners() @ T[:3, :3].T + T[:3, 3]
    pad = blade.contact_radius + margin
    lo, hi = node_pos.min(axis=0), node_pos.max(axis=0)
    return bool(np.any(c.min(axis=0) - pad > hi) or np.any(c.max(axis=0) + pad < lo))


def blade_vector(T_obj_knife: ArrayLike, blade: Blade) -> Array:
    """Pack the blade pose (F_k in F_o), size and contact into the 16-vector the kernels take."""
    T = np.asarray(T_obj_knife, dtype=float)
    return np.concatenate(
        [T[:3, :3].ravel(), T[:3, 3], [blade.length, blade.height, blade.contact_radius, blade.contact_stiffness]]
    )


@dataclass(frozen=True)
class Contact:
    """Blade contact at a configuration.

    Attributes:
        springs: (c,) indices (into the model's current springs) routed over the blade.
        strain: (c,) their strain l/L - 1.
        points: (c, 3) where each bears on the blade (F_o, m).
        force: (3,) total force of the object on the blade (F_o, N).
        torque: (3,) total torque about X_R (F_o, N m).
    """

    springs: NDArray[np.int64]
    strain: Array
    points: Array
    force: Array
    torque: Array


def contact(model: SpringModel, pos: Array, blade_vec: Array) -> Contact:
    """The springs the blade bears on, their strain, and the wrench on the blade."""
    s = model.n_springs
    strain = np.empty(s)
    pts = np.empty((s, 3))  # the kernel writes only the engaged springs' rows
    frc = np.empty((s, 3))
    _kernels.blade_contact(
        pos, model.spring_nodes, model.spring_rest_len, model.spring_stiffness, blade_vec, strain, pts, frc
    )
    hit = np.flatnonzero(~np.isnan(strain))
    f, tq = blade_wrench(pos, blade_vec, pts[hit], frc[hit])
    return Contact(hit, strain[hit], pts[hit], f, tq)


def blade_wrench(pos: Array, blade_vec: Array, points: Array, forces: Array) -> tuple[Array, Array]:
    """Total force (3,) and torque about X_R (3,) on the blade (F_o) from the routed springs
    or edges (``points``, ``forces``: (c, 3)) and the nodes pressed against its faces (the
    kernels' penalty). Numba kernels (``_kernels.node_contact``, ``_kernels.wrench_sum``;
    this runs after every equilibrium solve of the plant and of the predictor);
    :func:`_blade_wrench_ref` is the numpy reference."""
    n = len(pos)
    npts = np.empty((n, 3))
    nfrc = np.empty((n, 3))
    m = _kernels.node_contact(pos, blade_vec, npts, nfrc)
    out = np.empty(6)
    _kernels.wrench_sum(
        np.ascontiguousarray(points, dtype=float),
        np.ascontiguousarray(forces, dtype=float),
        npts,
        nfrc,
        m,
        blade_vec[9:12],
        out,
    )
    return out[:3], out[3:]


def _blade_wrench_ref(pos: Array, blade_vec: Array, points: Array, forces: Array) -> tuple[Array, Array]:
    """Numpy reference of :func:`blade_wrench`."""
    npts, nfrc = _node_contact_ref(pos, blade_vec)
    pts_all = np.concatenate([points, npts])
    frc_all = np.concatenate([forces, nfrc])
    return frc_all.sum(axis=0), np.cross(pts_all - blade_vec[9:12], frc_all).sum(axis=0)


def _node_contact_ref(pos: Array, blade_vec: Array) -> tuple[Array, Array]:
    """Contact points on the blade (F_o) and forces on it from nodes within the radius
    (numpy reference of ``_kernels.node_contact``)."""
    R = blade_vec[:9].reshape(3, 3)
    p = blade_vec[9:12]
    L, H, r0, kc = blade_vec[12:16]
    q = (pos - p) @ R
    cq = np.column_stack([np.clip(q[:, 0], -L, 0.0), np.zeros(len(q)), np.clip(q[:, 2], 0.0, H)])
    d = q - cq
    dist = np.linalg.norm(d, axis=1)
    near = dist < r0
    if not np.any(near):
        return np.zeros((0, 3)), np.zeros((0, 3))
    dn = dist[near]
    nrm = np.where(dn[:, None] > 1e-12 * r0, d[near] / np.maximum(dn, 1e-300)[:, None], [0.0, 1.0, 0.0])
    # the penalty pushes the node along +n; the node pushes the blade along -n
    f_local = -(kc * (r0 - dn))[:, None] * nrm
    return cq[near] @ R.T + p, f_local @ R.T


@dataclass(frozen=True)
class CutEvent:
    """One severed spring: its id in the uncut model, when, and where (material coords, m)."""

    spring_id: int
    time: float
    point_material: Array = field(repr=False)


def sever(
    model: SpringModel,
    pos: Array,
    blade_vec: Array,
    fracture_strain: float | ArrayLike,
    time: float = 0.0,
    at: Contact | None = None,
) -> tuple[SpringModel, list[CutEvent]]:
    """Sever every spring routed over the blade whose strain exceeds ``fracture_strain``: one
    value, or one per spring of the uncut model (indexed by ``spring_id``, so it survives cuts).

    Returns the new model (the same object if nothing broke) and the cut events. The crossing
    point of a severed spring is where its deformed segment meets the blade plane, mapped to
    material coordinates along the rest segment. ``at`` is the contact already computed for
    this model and ``pos`` (it is computed here when not given).
    """
    c = contact(model, pos, blade_vec) if at is None else at
    thr = (
        float(np.asarray(fracture_strain))
        if np.ndim(fracture_strain) == 0
        else np.asarray(fracture_strain, dtype=float)[model.spring_id[c.springs]]
    )
    brk = c.springs[c.strain > thr]
    if len(brk) == 0:
        return model, []
    R = blade_vec[:9].reshape(3, 3)
    p = blade_vec[9:12]
    i, j = model.spring_nodes[brk].T
    yi = (pos[i] - p) @ R[:, 1]
    yj = (pos[j] - p) @ R[:, 1]
    s = yi / (yi - yj)
    X = model.node_rest[i] + s[:, None] * (model.node_rest[j] - model.node_rest[i])
    events = [CutEvent(int(model.spring_id[b]), float(time), X[k]) for k, b in enumerate(brk)]
    return model.without_springs(brk), events


def segment_crosses_blade(a: ArrayLike, b: ArrayLike, T_obj_knife: ArrayLike, blade: Blade) -> bool:
    """Brute-force test (for checks): does segment a-b (F_o) cross the blade quadrilateral?

    Same convention as the kernels: end points with knife-frame y >= 0 are on the + side.
    """
    T = np.asarray(T_obj_knife, dtype=float)
    R, p = T[:3, :3], T[:3, 3]
    qa = R.T @ (np.asarray(a, float) - p)
    qb = R.T @ (np.asarray(b, float) - p)
    if (qa[1] >= 0) == (qb[1] >= 0):
        return False
    s = qa[1] / (qa[1] - qb[1])
    c = qa + s * (qb - qa)
    return bool(-blade.length <= c[0] <= 0.0 and 0.0 <= c[2] <= blade.height)
