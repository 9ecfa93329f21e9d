"""Cut-quality measurement from the plant, in material coordinates.

The knife's cutting point X_R (the front-most point of the blade, section 3.2.1) is pulled
back through the deformed mesh into material (rest) coordinates. From that, the cutting depth
below the rest top surface and the lateral deviation from the desired path are measured in
the material, so a cut that "followed" the path only because the object moved under the blade
is not counted as accurate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from viscut.mesh import TetMesh, pull_back

Array = NDArray[np.float64]

__all__ = ["CutSample", "measure_cut", "distance_to_polyline", "kerf_offset"]


@dataclass(frozen=True)
class CutSample:
    """One measurement: X_R in material coordinates (m), its depth below the rest top surface
    (m, positive into the material), its signed lateral deviation from the desired path (m,
    positive to the path's left), the arc length along the path (m), and ``inside`` (the most
    negative barycentric weight of the pull-back; < 0 means X_R is outside the material)."""

    material: Array
    depth: float
    deviation: float
    arclength: float
    inside: float


def distance_to_polyline(p: ArrayLike, poly: ArrayLike) -> tuple[float, float]:
    """Signed distance (left of the direction of travel > 0) and arc length of the nearest point
    of a 2D polyline ``poly`` (k, 2) to the point ``p`` (2,). A numba kernel (the
    numpy form, :func:`_distance_to_polyline_ref`, was a third of a cut measurement at 100 Hz)."""
    p = np.asarray(p, dtype=float)
    P = np.ascontiguousarray(poly, dtype=float)
    if p.shape != (2,) or P.ndim != 2 or P.shape[1] != 2 or len(P) < 2:
        raise ValueError(f"need a point (2,) and a polyline (k >= 2, 2), got {p.shape} and {P.shape}")
    d, s = _polyline_kernel(p[0], p[1], P)
    return float(d), float(s)


@njit(cache=True, nogil=True)
def _polyline_kernel(px, py, P):  # pragma: no cover
    """(signed distance, arc length) of :func:`distance_to_polyline` for the point (px, py)."""
    best = np.inf
    k = 0
    tk = 0.0
    for i in range(P.shape[0] - 1):
        ax, ay = P[i, 0], P[i, 1]
        abx, aby = P[i + 1, 0] - ax, P[i + 1, 1] - ay
        L2 = abx * abx + aby * aby
        t = min(max(((px - ax) * abx + (py - ay) * aby) / (L2 if L2 > 0 else 1.0), 0.0), 1.0)
        dx, dy = px - (ax + t * abx), py - (ay + t * aby)
        d = np.sqrt(dx * dx + dy * dy)
        if d < best:  # the first nearest, as argmin
            best, k, tk = d, i, t
    s = 0.0
    for i in range(k):
        abx, aby = P[i + 1, 0] - P[i, 0], P[i + 1, 1] - P[i, 1]
        s += np.sqrt(abx * abx + aby * aby)
    abx, aby = P[k + 1, 0] - P[k, 0], P[k + 1, 1] - P[k, 1]
    s += tk * np.sqrt(abx * abx + aby * aby)
    cross = abx * (py - P[k, 1]) - aby * (px - P[k, 0])
    if best > 0:
        return np.copysign(best, cross), s
    return 0.0, s


def _distance_to_polyline_ref(p: ArrayLike, poly: ArrayLike) -> tuple[float, float]:
    """Numpy reference of :func:`distance_to_polyline`."""
    p = np.asarray(p, dtype=float)
    P = np.asarray(poly, dtype=float)
    a, b = P[:-1], P[1:]
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    q = a + t[:, None] * ab
    d = np.linalg.norm(p - q, axis=1)
    k = int(np.argmin(d))
    cross = ab[k, 0] * (p[1] - a[k, 1]) - ab[k, 1] * (p[0] - a[k, 0])
    seg = np.sqrt(L2)
    s = float(seg[:k].sum() + t[k] * seg[k])
    return float(np.copysign(d[k], cross) if d[k] > 0 else 0.0), s


def measure_cut(
    mesh: TetMesh, node_pos: Array, x_r_obj: ArrayLike, path_xy: ArrayLike, usable: NDArray[np.bool_] | None = None
) -> CutSample:
    """Measure the cut at one instant: X_R (3,) in F_o of the deformed object, the desired path
    as a dense polyline (k, 2) on the rest top surface (material x, y). ``usable``: the
    tetrahedra to pull X_R back through (the intact ones, ``DeformableObject.intact_tets``)."""
    X, inside = pull_back(mesh, node_pos, np.atleast_2d(x_r_obj), usable)
    X = X[0]
    dev, s = distance_to_polyline(X[:2], path_xy)
    return CutSample(X, float(mesh.top_z - X[2]), dev, s, float(inside[0]))


def kerf_offset(cut_material: ArrayLike, cut_points: ArrayLike, top_z: float, radius: float) -> Array:
    """Per cut measurement (material X_R, (n, 3)), the depth at which the material parts
    near it minus X_R's own depth (m; positive: it parts below X_R): the deepest of the
    crossing points ``cut_points`` (m, 3) within ``radius`` of X_R in the top view, NaN
    where none is."""
    Xr = np.asarray(cut_material, dtype=float).reshape(-1, 3)
    P = np.asarray(cut_points, dtype=float).reshape(-1, 3)
    out = np.full(len(Xr), np.nan)
    if not len(P):
        return out
    for k, x in enumerate(Xr):
        near = np.sum((P[:, :2] - x[:2]) ** 2, axis=1) <= radius * radius
        if near.any():
            out[k] = (top_z - P[near, 2].min()) - (top_z - x[2])
    return out
