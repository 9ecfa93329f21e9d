"""numba rasteriser for the renderer's object-surface triangles.

``fill_triangles`` fills flat-coloured triangles with 1/16 px vertex precision, in the order
given (later ones over earlier ones, as the painter's algorithm draws them). A pixel is
filled when its centre lies inside the triangle, edges included: the pixel centres are the
integer coordinates, as in OpenCV. ``cv2.fillConvexPoly`` (which drew them before, one Python
call per triangle) also fills some pixels whose centres lie just outside an edge, so the two
differ by at most a pixel along a triangle's edges (tested); inside the object's surface
neighbouring triangles tile the image either way.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def fill_triangles(img, tri, colours, order, shift):  # pragma: no cover
    """img (h, w, 3) uint8; tri (n, 3, 2) int32 vertex coordinates in units of 2^-shift px;
    colours (n, 3) uint8; order (m,) the triangles to fill, in drawing order."""
    h, w = img.shape[0], img.shape[1]
    scale = 1.0 / (1 << shift)
    for q in range(order.shape[0]):
        t = order[q]
        x0, y0 = tri[t, 0, 0] * scale, tri[t, 0, 1] * scale
        x1, y1 = tri[t, 1, 0] * scale, tri[t, 1, 1] * scale
        x2, y2 = tri[t, 2, 0] * scale, tri[t, 2, 1] * scale
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        ymin = max(int(np.ceil(min(y0, min(y1, y2)))), 0)
        ymax = min(int(np.floor(max(y0, max(y1, y2)))), h - 1)
        c0, c1, c2 = colours[t, 0], colours[t, 1], colours[t, 2]
        for y in range(ymin, ymax + 1):
            # the span of the scanline inside the triangle: intersect with its three edges
            lo = -1e30
            hi = 1e30
            empty = False
            for e in range(3):
                if e == 0:
                    ax, ay, bx, by = x0, y0, x1, y1
                elif e == 1:
                    ax, ay, bx, by = x1, y1, x2, y2
                else:
                    ax, ay, bx, by = x2, y2, x0, y0
                # inside: sign(area) * cross(b - a, p - a) >= 0, linear in x along the scanline
                k = -(by - ay)  # d/dx of cross
                c = (bx - ax) * (y - ay) - (by - ay) * (0.0 - ax)
                if area < 0:
                    k, c = -k, -c
                if k == 0.0:
                    if c < 0.0:
                        empty = True
                        break
                elif k > 0.0:
                    lo = max(lo, -c / k)
                else:
                    hi = min(hi, -c / k)
            if empty or lo > hi:
                continue
            xa = max(int(np.ceil(lo - 1e-9)), 0)
            xb = min(int(np.floor(hi + 1e-9)), w - 1)
            for x in range(xa, xb + 1):
                img[y, x, 0] = c0
                img[y, x, 1] = c1
                img[y, x, 2] = c2


@njit(cache=True, nogil=True)
def surface_triangles(
    P, tris, fx, fy, cx, cy, near, scale, base, ambient, tri_px, tri_col, depth, edge
):  # pragma: no cover
    """The object surface's part of :func:`~viscut.plant.render.render` in one pass (its numpy
    form, :func:`~viscut.plant.render._surface_ref`, is the reference): for the triangles
    ``tris`` (f, 3) of the camera-frame points ``P`` (n, 3), those facing the camera with all
    vertices beyond ``near``, in order, get their pixel vertices (``tri_px`` (f, 3, 2) int32,
    units of 1/``scale`` px, rounded half to even as ``np.round``), flat shade ``base *
    (ambient + (1 - ambient) |n . c| / (|n| |c|))`` truncated to uint8 (``tri_col``) and centre
    depth (``depth``). ``edge`` (f,) gets every triangle's first edge length (the discs' depth
    lift is their median). Returns the number of front triangles (the first rows of the
    outputs). The arithmetic is numpy's, operation for operation (no fused multiply-adds), so
    the images are the same to the bit (tested)."""
    n = 0
    for f in range(tris.shape[0]):
        ia, ib, ic = tris[f, 0], tris[f, 1], tris[f, 2]
        ax, ay, az = P[ia, 0], P[ia, 1], P[ia, 2]
        bx, by, bz = P[ib, 0], P[ib, 1], P[ib, 2]
        qx, qy, qz = P[ic, 0], P[ic, 1], P[ic, 2]
        ex, ey, ez = ax - bx, ay - by, az - bz
        edge[f] = np.sqrt(ex * ex + ey * ey + ez * ez)
        ux, uy, uz = bx - ax, by - ay, bz - az
        vx, vy, vz = qx - ax, qy - ay, qz - az
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        mx = (ax + bx + qx) / 3.0
        my = (ay + by + qy) / 3.0
        mz = (az + bz + qz) / 3.0
        dot = nx * mx + ny * my + nz * mz
        if not (dot < 0 and az > near and bz > near and qz > near):
            continue
        nn = np.sqrt(nx * nx + ny * ny + nz * nz)
        nm = np.sqrt(mx * mx + my * my + mz * mz)
        shade = abs(dot) / (nn * nm + 1e-300)
        for v in range(3):
            iv = tris[f, v]
            X, Y, Z = P[iv, 0], P[iv, 1], P[iv, 2]
            tri_px[n, v, 0] = np.int32(np.rint(((X / Z) * fx + cx) * scale))
            tri_px[n, v, 1] = np.int32(np.rint(((Y / Z) * fy + cy) * scale))
        g = ambient + (1 - ambient) * shade
        for ch in range(3):
            tri_col[n, ch] = np.uint8(base[ch] * g)
        depth[n] = mz
        n += 1
    return n
