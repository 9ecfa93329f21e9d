"""numba kernel of the detector's sub-pixel centroid (:func:`viscut.vision.markers.detect`).

``coverage_centroid`` is the numba form of :func:`viscut.vision.markers._refine_ref` (the
numpy reference, kept and tested against it): the pixel colours around a blob projected onto
the line from the local background colour (median over a ring outside the blob) to the marker
colour (mean over its eroded interior), clipped to [0, 1] and used as weights of the pixel
centres. Issue #14: the numpy form spent most of the detector's time in a dozen small array
operations per blob.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def coverage_centroid(roi, grown, ring, inner):  # pragma: no cover
    """roi (h, w, 3) uint8; grown, ring, inner (h, w) uint8 masks. Returns (ok, u, v) in roi
    pixel coordinates; ok is False when the ring is empty, the colours are too close (squared
    distance < 100) or the weights vanish."""
    h, w = grown.shape
    nr = 0
    ni = 0
    for y in range(h):
        for x in range(w):
            if ring[y, x]:
                nr += 1
            if inner[y, x]:
                ni += 1
    if nr == 0 or ni == 0:
        return False, 0.0, 0.0
    fg = np.zeros(3)
    vals = np.empty((3, nr))
    k = 0
    for y in range(h):
        for x in range(w):
            if inner[y, x]:
                for c in range(3):
                    fg[c] += roi[y, x, c]
            if ring[y, x]:
                for c in range(3):
                    vals[c, k] = roi[y, x, c]
                k += 1
    bg = np.empty(3)
    for c in range(3):
        fg[c] /= ni
        bg[c] = np.median(vals[c])
    d0, d1, d2 = fg[0] - bg[0], fg[1] - bg[1], fg[2] - bg[2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    if dd < 100.0:
        return False, 0.0, 0.0
    s = 0.0
    su = 0.0
    sv = 0.0
    for y in range(h):
        for x in range(w):
            if grown[y, x]:
                p = ((roi[y, x, 0] - bg[0]) * d0 + (roi[y, x, 1] - bg[1]) * d1 + (roi[y, x, 2] - bg[2]) * d2) / dd
                if p > 0.0:
                    if p > 1.0:
                        p = 1.0
                    s += p
                    su += p * x
                    sv += p * y
    if s <= 0.0:
        return False, 0.0, 0.0
    return True, su / s, sv / s
