"""Volume mesh of the object: tetrahedra, springs, masses, surface, embedded points.

The default object is a box split into cubes of side ``spacing``, each cube cut into six
tetrahedra along its main diagonal (Kuhn/Freudenthal subdivision, conforming across cubes).
The springs of the mass-spring model (eq. 1) are the tetrahedra's edges: every tetrahedron is
then a rigid framework of 6 springs on 4 nodes, so no shear or bending links are needed for
the lattice to resist shear (a plain cubic lattice of axis springs would not).

Files: tetrahedral meshes in any format meshio reads (``.msh``, ``.vtu``, ...), in metres,
in the object frame (origin at the centre of the bottom face, z up, by convention).

Embedded points (markers, trajectory points) are stored as the containing rest tetrahedron
and barycentric weights, so they move with the mesh: ``x = sum_k w_k node_pos[tet_k]``.
Pull-back maps a point of the deformed configuration to material (rest) coordinates through
the deformed tetrahedron that contains it.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from viscut._mesh_kernels import locate, tet_volumes6

Array = NDArray[np.float64]
IArray = NDArray[np.int64]

__all__ = [
    "TetMesh",
    "Embedding",
    "box_mesh",
    "load_mesh",
    "barycentric",
    "embed_points",
    "pull_back",
    "tet_edge_ids",
    "SurfaceEmbedding",
    "embed_top",
    "top_vertex_normals",
    "SurfacePatches",
]


@dataclass(frozen=True)
class TetMesh:
    """A tetrahedral volume mesh in its rest (material) configuration.

    Attributes:
        node_rest: (n, 3) rest positions, object frame (m).
        tets: (t, 4) node indices, positively oriented.
        edges: (s, 2) unique tet edges, i < j (the springs).
        node_mass: (n,) lumped masses (kg): density * volume / 4 per tet.
        node_fixed: (n,) bool, nodes held at their rest positions.
        surf_tris: (f, 3) boundary triangles, counter-clockwise seen from outside.
        top_tris: (g, 3) the subset of surf_tris on the top face (z = top_z at rest).
        top_z: height of the top face (m).
    """

    node_rest: Array
    tets: IArray
    edges: IArray
    node_mass: Array
    node_fixed: NDArray[np.bool_]
    surf_tris: IArray
    top_tris: IArray
    top_z: float

    @property
    def n_nodes(self) -> int:
        return int(self.node_rest.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])


def _tet_volumes(pos: Array, tets: IArray) -> Array:
    a, b, c, d = (pos[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def _finish(node_rest: Array, tets: IArray, density: float, fixed: str) -> TetMesh:
    if not np.all(np.isfinite(node_rest)):
        raise ValueError(
            f"mesh has {int(np.sum(~np.all(np.isfinite(node_rest), axis=1)))} nodes with non-finite coordinates"
        )
    vol = _tet_volumes(node_rest, tets)
    neg = vol < 0
    tets = tets.copy()
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    vol = np.abs(vol)
    if np.any(vol <= 1e-18):
        raise ValueError(f"mesh has {int(np.sum(vol <= 1e-18))} degenerate tetrahedra")
    pairs = np.column_stack([tets[:, [0, 0, 0, 1, 1, 2]].ravel(), tets[:, [1, 2, 3, 2, 3, 3]].ravel()])
    pairs.sort(axis=1)
    edges = np.unique(pairs, axis=0)
    mass = np.zeros(len(node_rest))
    np.add.at(mass, tets.ravel(), np.repeat(density * vol / 4.0, 4))
    # boundary faces: appear in exactly one tet; orient away from the opposite vertex
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    surf = faces[cnt[inv.ravel()] == 1]
    z = node_rest[:, 2]
    top_z = float(z.max())
    tol = 1e-9 * max(1.0, float(np.ptp(node_rest)))
    top = np.all(np.abs(z[surf] - top_z) < tol, axis=1)
    if not top.any():  # the path and the markers lie on it (e.g. a lone tetrahedron has none)
        raise ValueError("mesh has no flat top face (no boundary triangle at its highest z)")
    if fixed == "bottom":
        node_fixed = np.abs(z - z.min()) < tol
    elif fixed == "none":
        node_fixed = np.zeros(len(z), dtype=bool)
    else:
        raise ValueError(f"fixed must be 'bottom' or 'none', got {fixed!r}")
    return TetMesh(
        node_rest,
        tets.astype(np.int64),
        edges.astype(np.int64),
        mass,
        node_fixed,
        surf.astype(np.int64),
        surf[top].astype(np.int64),
        top_z,
    )


def box_mesh(
    size: ArrayLike, spacing: float, density: float = 30.0, fixed: str = "bottom", mirrored: bool = False
) -> TetMesh:
    """Tetrahedral mesh of a box of ``size`` (m) centred on the bottom face's centre.

    The number of cells along each axis is ``round(size / spacing)`` (at least 1), so the
    actual spacing may differ slightly per axis. Six Kuhn tetrahedra per cube, all split along
    the same main diagonal; with ``mirrored`` every cell is the reflection of its neighbours
    across their shared face (cell (i, j, k) reflected in each axis whose index is odd), so
    the diagonals alternate and the lattice has the box's reflection symmetries. Both tilings
    are conforming: a shared face is split by the same diagonal from either side.
    """
    size = np.asarray(size, dtype=float)
    if size.shape != (3,) or np.any(size <= 0):
        raise ValueError(f"size must be 3 positive lengths, got {size}")
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    nc = np.maximum(1, np.round(size / spacing).astype(int))
    axes = [
        np.linspace(-size[0] / 2, size[0] / 2, nc[0] + 1),
        np.linspace(-size[1] / 2, size[1] / 2, nc[1] + 1),
        np.linspace(0.0, size[2], nc[2] + 1),
    ]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    node_rest = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    ny, nz = nc[1] + 1, nc[2] + 1

    def vid(i, j, k):
        return (i * ny + j) * nz + k

    I, J, K = (g.ravel() for g in np.meshgrid(np.arange(nc[0]), np.arange(nc[1]), np.arange(nc[2]), indexing="ij"))
    e = np.eye(3, dtype=int)
    tets = []
    # reflection of the unit cell's local corner offsets: 0 <-> 1 along each mirrored axis
    mi, mj, mk = (I % 2, J % 2, K % 2) if mirrored else (0 * I, 0 * J, 0 * K)

    def corner(off):
        return vid(I + (off[0] ^ mi), J + (off[1] ^ mj), K + (off[2] ^ mk))

    for perm in ([0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]):
        a = e[perm[0]]
        b = a + e[perm[1]]
        tets.append(np.column_stack([corner((0, 0, 0)), corner(a), corner(b), corner((1, 1, 1))]))
    return _finish(node_rest, np.concatenate(tets), density, fixed)


def load_mesh(path: str | Path, density: float = 30.0, fixed: str = "bottom") -> TetMesh:
    """Load a tetrahedral mesh with meshio (``.msh``, ``.vtu``, ...); coordinates in metres."""
    import meshio

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"mesh file not found: {p}")
    # meshio prints its own warnings on stderr ("Appending zeros to replace the missing
    # physical tag data" for a Gmsh file without tags); the mesh's problems are ours to report
    with contextlib.redirect_stderr(io.StringIO()):
        m = meshio.read(p)
    blocks = [c.data for c in m.cells if c.type == "tetra"]
    if not blocks:
        raise ValueError(f"{p}: no tetrahedra (cell types: {sorted({c.type for c in m.cells})})")
    tets = np.concatenate(blocks).astype(np.int64)
    used = np.unique(tets)
    remap = -np.ones(len(m.points), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return _finish(np.asarray(m.points, dtype=float)[used, :3], remap[tets], density, fixed)


def barycentric(pos: Array, tets: IArray, x: Array) -> Array:
    """Barycentric coordinates (t, 4) of one point ``x`` (3,) in each tetrahedron."""
    a = pos[tets[:, 0]]
    T = np.stack([pos[tets[:, 1]] - a, pos[tets[:, 2]] - a, pos[tets[:, 3]] - a], axis=2)
    lam = np.linalg.solve(T, (x - a)[:, :, None])[:, :, 0]
    return np.column_stack([1.0 - lam.sum(axis=1), lam])


@dataclass(frozen=True)
class Embedding:
    """Points embedded in a mesh: containing tet (m,) and barycentric weights (m, 4)."""

    tet: IArray
    weights: Array

    def positions(self, mesh: TetMesh, node_pos: Array) -> Array:
        """Current positions (m, 3) of the embedded points for nodal positions ``node_pos``."""
        idx = mesh.tets[self.tet]
        return np.einsum("mk,mkd->md", self.weights, node_pos[idx])


def _locate(mesh: TetMesh, pos: Array, x: Array, k: int = 24) -> tuple[int, Array]:
    cent = pos[mesh.tets].mean(axis=1)
    tree = cKDTree(cent)
    _, cand = tree.query(x, k=min(k, mesh.n_tets))
    cand = np.atleast_1d(cand)
    cand = cand[cand < mesh.n_tets]  # the tree marks neighbours it cannot rank (x at 1e300) with n
    if len(cand) == 0:
        return 0, np.full(4, -np.inf)
    w = barycentric(pos, mesh.tets[cand], x)
    best = int(np.argmax(w.min(axis=1)))
    return int(cand[best]), w[best]


def embed_points(mesh: TetMesh, points: ArrayLike, tol: float = 1e-9) -> Embedding:
    """Embed ``(m, 3)`` rest-configuration points in the mesh.

    Raises ValueError naming the first point that lies outside the mesh by more than ``tol``
    (in barycentric units).
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    tets = np.empty(len(pts), dtype=np.int64)
    ws = np.empty((len(pts), 4))
    for i, x in enumerate(pts):
        t, w = _locate(mesh, mesh.node_rest, x)
        if w.min() < -tol:
            raise ValueError(f"point {i} at {x} lies outside the mesh")
        tets[i], ws[i] = t, w
    return Embedding(tets, ws)


def tet_edge_ids(mesh: TetMesh) -> IArray:
    """(t, 6) index into ``mesh.edges`` of each tetrahedron's six edges."""
    n = mesh.n_nodes
    key = mesh.edges[:, 0].astype(np.int64) * n + mesh.edges[:, 1]
    order = np.argsort(key)
    pairs = mesh.tets[:, [0, 0, 0, 1, 1, 2]], mesh.tets[:, [1, 2, 3, 2, 3, 3]]
    lo, hi = np.minimum(*pairs).astype(np.int64), np.maximum(*pairs).astype(np.int64)
    pos = np.searchsorted(key[order], lo * n + hi)
    return order[pos]


def pull_back(
    mesh: TetMesh, node_pos: Array, points: ArrayLike, usable: NDArray[np.bool_] | None = None
) -> tuple[Array, Array]:
    """Map ``(m, 3)`` deformed-configuration points to material (rest) coordinates.

    Each point is located in the deformed tetrahedron that contains it (or, outside the mesh
    or in a gap opened by a cut, the one it is least outside of: the largest smallest
    barycentric weight over all usable tetrahedra), and its barycentric weights there are
    applied to the rest positions (numba kernel ``viscut._mesh_kernels.locate``). ``usable``
    (t,) restricts the search to some tetrahedra; inverted ones (negative deformed volume) are
    never used. Pass the intact
    tetrahedra after cuts (see ``DeformableObject.intact_tets``): a tetrahedron whose springs
    were severed is stretched across the gap, and mapping through it can move the point
    a whole tetrahedron in the material. Returns the material points ``(m, 3)`` and, per
    point, the most negative barycentric weight (>= 0 inside the mesh; < 0 says by how much
    the point lies outside, so callers can tell an extrapolation).
    """
    pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points, dtype=float)))
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (m, 3), got {pts.shape}")
    pos = np.ascontiguousarray(node_pos, dtype=float)
    vol = np.empty(mesh.n_tets)
    tet_volumes6(pos, mesh.tets, vol)  # TetMesh's tets are positively oriented at rest (``_finish``)
    ok = vol > 1e-12 * np.abs(vol).max()  # not inverted (orientation as at rest)
    if usable is not None:
        if usable.shape != (mesh.n_tets,):
            raise ValueError(f"usable must have shape ({mesh.n_tets},), got {usable.shape}")
        ok &= usable
    if not ok.any():
        raise ValueError("no usable tetrahedron to pull points back through")
    out = np.empty_like(pts)
    inside = np.empty(len(pts))
    locate(pos, np.ascontiguousarray(mesh.node_rest, dtype=float), mesh.tets, vol, ok, pts, out, inside)
    return out, inside


@dataclass(frozen=True)
class SurfaceEmbedding:
    """Points on the top surface: containing top triangle (m,) and barycentric weights (m, 3)."""

    tri: IArray
    weights: Array

    def positions(self, mesh: TetMesh, node_pos: Array) -> Array:
        """(m, 3) current positions of the embedded surface points."""
        return np.einsum("mk,mkd->md", self.weights, node_pos[mesh.top_tris[self.tri]])

    def normals(self, mesh: TetMesh, node_pos: Array) -> Array:
        """(m, 3) unit normals of the deformed top surface at the points: area-weighted vertex
        normals interpolated with the barycentric weights (continuous across triangles)."""
        vn = top_vertex_normals(mesh, node_pos)
        n = np.einsum("mk,mkd->md", self.weights, vn[mesh.top_tris[self.tri]])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def top_vertex_normals(mesh: TetMesh, node_pos: Array) -> Array:
    """(n, 3) area-weighted outward normals of the deformed top surface at its nodes (zero
    elsewhere)."""
    t = mesh.top_tris
    a, b, c = node_pos[t[:, 0]], node_pos[t[:, 1]], node_pos[t[:, 2]]
    fn = np.cross(b - a, c - a)  # outward (counter-clockwise from outside), |fn| = 2 area
    vn = np.zeros_like(node_pos)
    for k in range(3):
        np.add.at(vn, t[:, k], fn)
    return vn


def embed_top(mesh: TetMesh, xy: ArrayLike) -> SurfaceEmbedding:
    """Embed points given by (x, y) on the rest top surface (m, 2). Raises ValueError naming
    the first point that is not on the top face."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    t = mesh.top_tris
    P = mesh.node_rest[:, :2]
    a, b, c = P[t[:, 0]], P[t[:, 1]], P[t[:, 2]]
    tris = np.empty(len(xy), dtype=np.int64)
    ws = np.empty((len(xy), 3))
    T = np.stack([b - a, c - a], axis=2)  # (g, 2, 2)
    Tinv = np.linalg.inv(T)
    for i, x in enumerate(xy):
        lam = np.einsum("gij,gj->gi", Tinv, x - a)
        w = np.column_stack([1 - lam.sum(axis=1), lam])
        best = int(np.argmax(w.min(axis=1)))
        if w[best].min() < -1e-9:
            raise ValueError(f"point {i} at {tuple(x)} is not on the top face")
        tris[i], ws[i] = best, w[best]
    return SurfaceEmbedding(tris, ws)


@dataclass(frozen=True)
class SurfacePatches:
    """For each of m points on the top surface, the k top-surface nodes nearest to it at rest
    (``nodes`` (m, k)). :meth:`normals` fits a plane to their deformed positions: a surface
    normal that is smooth over the patch and stays sane where a cut has opened the surface
    (the vertex normals of a cut slot's stretched triangles do not)."""

    nodes: IArray

    @staticmethod
    def build(mesh: TetMesh, xy: ArrayLike, radius: float) -> "SurfacePatches":
        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        top = np.unique(mesh.top_tris)
        tree = cKDTree(mesh.node_rest[top, :2])
        k = int(min(len(top), max(6, np.max([len(i) for i in tree.query_ball_point(xy, radius)]))))
        _, idx = tree.query(xy, k=k)
        return SurfacePatches(top[np.asarray(idx).reshape(len(xy), k)])

    @overload
    def frames(
        self, node_rest: Array, node_pos: Array, tangents_rest: ArrayLike, points_rest: None = None
    ) -> tuple[Array, Array]: ...

    @overload
    def frames(
        self, node_rest: Array, node_pos: Array, tangents_rest: ArrayLike, points_rest: ArrayLike
    ) -> tuple[Array, Array, Array]: ...

    def frames(
        self, node_rest: Array, node_pos: Array, tangents_rest: ArrayLike, points_rest: ArrayLike | None = None
    ) -> tuple[Array, Array] | tuple[Array, Array, Array]:
        """Deformed tangents and normals from a least-squares affine map of each patch.

        For each patch the map x = c + A (X, Y) from the nodes' rest (X, Y) on the top face to
        their deformed positions is fitted (A is 3x2, the surface's deformation gradient
        averaged over the patch). The deformed tangent is A t (t the rest tangent (m, 2) or
        (m, 3)), the normal A[:, 0] x A[:, 1]. Both unit length; the normal has z > 0 in the
        frame of ``node_pos``'s reference (outward for the top face). With ``points_rest``
        (m, 2 or 3) also returns the fitted positions c + A (X - X_mean) of those rest points:
        the patch-averaged deformation, without the local drag of a few nodes."""
        Xr0 = node_rest[self.nodes][:, :, :2]
        Xm = Xr0.mean(axis=1)
        Xr = Xr0 - Xm[:, None]
        P0 = node_pos[self.nodes]
        Pm = P0.mean(axis=1)
        P = P0 - Pm[:, None]
        G = np.einsum("mki,mkj->mij", Xr, Xr)  # (m, 2, 2)
        B = np.einsum("mki,mkd->mid", Xr, P)  # (m, 2, 3)
        At = np.linalg.solve(G, B)  # (m, 2, 3): A^T
        t = np.asarray(tangents_rest, dtype=float)[:, :2]
        tan = np.einsum("mi,mid->md", t, At)
        nrm = np.cross(At[:, 0], At[:, 1])
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        if points_rest is None:
            return tan, nrm
        d = np.asarray(points_rest, dtype=float)[:, :2] - Xm
        return tan, nrm, Pm + np.einsum("mi,mid->md", d, At)

    def normals(self, node_pos: Array) -> Array:
        """(m, 3) unit normals (z > 0) of the least-squares planes through the patches."""
        P = node_pos[self.nodes]
        P = P - P.mean(axis=1, keepdims=True)
        _, _, vt = np.linalg.svd(P, full_matrices=False)
        n = vt[:, -1, :]
        return n * np.where(n[:, 2:3] < 0, -1.0, 1.0)
