"""numba kernel for :func:`viscut.mesh.pull_back` (the cut measurement at 100 Hz).

``locate`` tests every usable tetrahedron for each point by its barycentric coordinates
(ratios of signed volumes, Cramer's rule) and keeps the one the point is least outside of:
the largest smallest weight. This is exact and needs no spatial search structure; at the
default mesh's 6000 tetrahedra it takes about 0.1 ms per point.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _vol6(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz):  # pragma: no cover
    ux, uy, uz = bx - ax, by - ay, bz - az
    vx, vy, vz = cx - ax, cy - ay, cz - az
    wx, wy, wz = dx - ax, dy - ay, dz - az
    return (uy * vz - uz * vy) * wx + (uz * vx - ux * vz) * wy + (ux * vy - uy * vx) * wz


@njit(cache=True, nogil=True)
def tet_volumes6(pos, tets, out):  # pragma: no cover
    """Six times the signed volume of each tetrahedron at ``pos``."""
    for e in range(tets.shape[0]):
        a, b, c, d = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
        out[e] = _vol6(
            pos[a, 0],
            pos[a, 1],
            pos[a, 2],
            pos[b, 0],
            pos[b, 1],
            pos[b, 2],
            pos[c, 0],
            pos[c, 1],
            pos[c, 2],
            pos[d, 0],
            pos[d, 1],
            pos[d, 2],
        )


@njit(cache=True, nogil=True)
def locate(pos, rest, tets, vol6, ok, pts, out, inside):  # pragma: no cover
    """For each point: the usable tetrahedron (``ok``) with the largest smallest barycentric
    weight; ``out`` its rest-configuration image, ``inside`` that weight. Returns the index
    of the first point with no usable tetrahedron, or -1."""
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        best = -1
        best_w = -np.inf
        bw0 = bw1 = bw2 = bw3 = 0.0
        for e in range(tets.shape[0]):
            if not ok[e]:
                continue
            a, b, c, d = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
            inv = 1.0 / vol6[e]
            ax, ay, az = pos[a, 0], pos[a, 1], pos[a, 2]
            bx, by, bz = pos[b, 0], pos[b, 1], pos[b, 2]
            cx, cy, cz = pos[c, 0], pos[c, 1], pos[c, 2]
            dx, dy, dz = pos[d, 0], pos[d, 1], pos[d, 2]
            w1 = _vol6(ax, ay, az, x, y, z, cx, cy, cz, dx, dy, dz) * inv
            if w1 <= best_w:
                continue
            w2 = _vol6(ax, ay, az, bx, by, bz, x, y, z, dx, dy, dz) * inv
            if w2 <= best_w:
                continue
            w3 = _vol6(ax, ay, az, bx, by, bz, cx, cy, cz, x, y, z) * inv
            if w3 <= best_w:
                continue
            w0 = 1.0 - w1 - w2 - w3
            m = min(min(w0, w1), min(w2, w3))
            if m > best_w:
                best_w, best = m, e
                bw0, bw1, bw2, bw3 = w0, w1, w2, w3
        if best < 0:
            return i
        a, b, c, d = tets[best, 0], tets[best, 1], tets[best, 2], tets[best, 3]
        for k in range(3):
            out[i, k] = bw0 * rest[a, k] + bw1 * rest[b, k] + bw2 * rest[c, k] + bw3 * rest[d, k]
        inside[i] = best_w
    return -1
