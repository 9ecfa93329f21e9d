"""numba kernel of the detector's sub-pixel centroid (:func:`viscut.controller.vision.markers.detect`).

``coverage_centroid`` is the numba form of ``tests/_references._refine_ref`` (the
numpy reference, kept and tested against it): the pixel colours around a blob projected onto
the line from the local background colour (median over a ring outside the blob) to the marker
colour (mean over its eroded interior), clipped to [0, 1] and used as weights of the pixel
centres. In numpy the same is a dozen small array operations per blob, most of the
detector's time.
"""

from __future__ import annotations

import numpy as np
from numba import njit


#: angular sectors of the ring around a blob, each with its own background colour (a marker
#: on the edge between the object and the scene's background has two)
N_SECTORS = 8
#: a pixel whose colour lies farther than this fraction of the background-to-marker distance
#: from the line between them is given no weight
OFF_LINE = 0.3
#: a sector's background is used only if its colour is this far (grey levels) from the ring's
SECTOR_APART = 20.0


@njit(cache=True, nogil=True)
def _sector(x, y, cx, cy):  # pragma: no cover
    a = np.arctan2(y - cy, x - cx)  # (-pi, pi]
    k = int(np.floor((a + np.pi) * (N_SECTORS / (2.0 * np.pi))))
    return min(max(k, 0), N_SECTORS - 1)


@njit(cache=True, nogil=True)
def coverage_centroid(roi, grown, ring, inner):  # pragma: no cover
    """roi (h, w, 3) uint8; grown, ring, inner (h, w) uint8 masks. Returns (ok, u, v) in roi
    pixel coordinates; ok is False when the ring is empty, the colours are too close (squared
    distance < 100) or the weights vanish.

    The background colour is the median of the ring's pixels in each of ``N_SECTORS`` angular
    sectors about the interior's centroid where that differs from the whole ring's median by
    ``SECTOR_APART`` or more (the whole ring's median where a sector has fewer than 3 ring
    pixels, lies within colour distance 10 of the marker or is the same background): a single median
    weighed the background pixels of a two-coloured surround (the object's edge behind a
    marker) as partly marker, and moved the centroid by up to 1 px. A pixel whose colour lies
    off the line from its background to the marker colour by more than ``OFF_LINE`` of their
    distance gets no weight (a third colour: the object's edge within the grown ring)."""
    h, w = grown.shape
    nr = 0
    ni = 0
    cx = 0.0
    cy = 0.0
    for y in range(h):
        for x in range(w):
            if ring[y, x]:
                nr += 1
            if inner[y, x]:
                ni += 1
                cx += x
                cy += y
    if nr == 0 or ni == 0:
        return False, 0.0, 0.0
    cx /= ni
    cy /= ni
    fg = np.zeros(3)
    vals = np.empty((3, nr))
    sec = np.empty(nr, np.int64)
    k = 0
    for y in range(h):
        for x in range(w):
            if inner[y, x]:
                for c in range(3):
                    fg[c] += roi[y, x, c]
            if ring[y, x]:
                for c in range(3):
                    vals[c, k] = roi[y, x, c]
                sec[k] = _sector(x, y, cx, cy)
                k += 1
    bg = np.empty(3)
    for c in range(3):
        fg[c] /= ni
        bg[c] = np.median(vals[c])
    d0, d1, d2 = fg[0] - bg[0], fg[1] - bg[1], fg[2] - bg[2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    if dd < 100.0:
        return False, 0.0, 0.0
    # per sector: background, direction to the marker colour, its squared length
    sb = np.empty((N_SECTORS, 3))
    sd = np.empty((N_SECTORS, 3))
    sdd = np.empty(N_SECTORS)
    for j in range(N_SECTORS):
        m = 0
        for i in range(nr):
            if sec[i] == j:
                m += 1
        use_global = m < 3
        if not use_global:
            tmp = np.empty(m)
            for c in range(3):
                q = 0
                for i in range(nr):
                    if sec[i] == j:
                        tmp[q] = vals[c, i]
                        q += 1
                sb[j, c] = np.median(tmp)
            e0, e1, e2 = fg[0] - sb[j, 0], fg[1] - sb[j, 1], fg[2] - sb[j, 2]
            g0, g1, g2 = sb[j, 0] - bg[0], sb[j, 1] - bg[1], sb[j, 2] - bg[2]
            # the sector's own background only where it is another colour (a sector's median
            # of a few pixels is noisier than the whole ring's)
            use_global = (
                e0 * e0 + e1 * e1 + e2 * e2 < 100.0 or g0 * g0 + g1 * g1 + g2 * g2 < SECTOR_APART * SECTOR_APART
            )
        if use_global:
            for c in range(3):
                sb[j, c] = bg[c]
        for c in range(3):
            sd[j, c] = fg[c] - sb[j, c]
        sdd[j] = sd[j, 0] * sd[j, 0] + sd[j, 1] * sd[j, 1] + sd[j, 2] * sd[j, 2]
    s = 0.0
    su = 0.0
    sv = 0.0
    for y in range(h):
        for x in range(w):
            if grown[y, x]:
                j = _sector(x, y, cx, cy)
                r0 = roi[y, x, 0] - sb[j, 0]
                r1 = roi[y, x, 1] - sb[j, 1]
                r2 = roi[y, x, 2] - sb[j, 2]
                p = (r0 * sd[j, 0] + r1 * sd[j, 1] + r2 * sd[j, 2]) / sdd[j]
                # a colour off the background-marker line is neither, nor their mix (the
                # object's yellow beside a green marker on a dark background weighed ~1)
                e0 = r0 - p * sd[j, 0]
                e1 = r1 - p * sd[j, 1]
                e2 = r2 - p * sd[j, 2]
                if e0 * e0 + e1 * e1 + e2 * e2 > OFF_LINE * OFF_LINE * sdd[j]:
                    continue
                if p > 0.0:
                    if p > 1.0:
                        p = 1.0
                    s += p
                    su += p * x
                    sv += p * y
    if s <= 0.0:
        return False, 0.0, 0.0
    return True, su / s, sv / s


@njit(cache=True, nogil=True)
def _square_dilate(mask, r):  # pragma: no cover
    """Dilation of a 0/1 mask by a (2r+1) x (2r+1) square, pixels outside ignored (OpenCV's
    ``dilate`` with its default border), separably."""
    h, w = mask.shape
    tmp = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            for xx in range(max(x - r, 0), min(x + r + 1, w)):
                if mask[y, xx]:
                    tmp[y, x] = 1
                    break
    out = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            for yy in range(max(y - r, 0), min(y + r + 1, h)):
                if tmp[yy, x]:
                    out[y, x] = 1
                    break
    return out


@njit(cache=True, nogil=True)
def _erode3(mask):  # pragma: no cover
    """Erosion of a 0/1 mask by a 3x3 square, pixels outside ignored (OpenCV's ``erode``
    with its default border: the border never erodes)."""
    h, w = mask.shape
    out = np.zeros((h, w), np.uint8)
    for y in range(h):
        for x in range(w):
            if not mask[y, x]:
                continue
            keep = 1
            for yy in range(max(y - 1, 0), min(y + 2, h)):
                for xx in range(max(x - 1, 0), min(x + 2, w)):
                    if not mask[yy, xx]:
                        keep = 0
            out[y, x] = keep
    return out


@njit(cache=True, nogil=True)
def blob_features(img, cls, lab, stats, ox, oy, rx0, ry0, rx1, ry1, ncol, pad, refine, out):  # pragma: no cover
    """Per connected component l = 1..n-1 of ``lab`` (the labels of a box at ``ox, oy`` in
    the image, inside the region [rx0, rx1) x [ry0, ry1) whose class image is ``cls``), into
    ``out[l - 1]``: [colour index (the most frequent class of its pixels), elongation, fill
    ratio (from the second moments, as ``cv2.moments``), refined (1/0), u, v] with (u, v)
    the coverage-weighted centroid (:func:`coverage_centroid` on the blob's 5x5-grown mask,
    the ring of the 7x7 growth and its 3x3-eroded interior, or the blob itself when that is
    empty) in image pixels. The blob's mask spans its bounding box plus ``pad`` px, within
    the region. Reference: ``tests/_references._blob_features_ref``."""
    counts = np.zeros(ncol + 1, np.int64)
    for l in range(1, stats.shape[0]):
        x, y, w, h, area = stats[l, 0], stats[l, 1], stats[l, 2], stats[l, 3], stats[l, 4]
        x0 = max(x + ox - pad, rx0)
        y0 = max(y + oy - pad, ry0)
        x1 = min(x + ox + w + pad, rx1)
        y1 = min(y + oy + h + pad, ry1)
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        counts[:] = 0
        m00 = 0.0
        m10 = 0.0
        m01 = 0.0
        m20 = 0.0
        m11 = 0.0
        m02 = 0.0
        for yy in range(h):
            for xx in range(w):
                if lab[y + yy, x + xx] == l:
                    sy = y + oy - y0 + yy
                    sx = x + ox - x0 + xx
                    sub[sy, sx] = 1
                    counts[cls[y0 - ry0 + sy, x0 - rx0 + sx]] += 1
                    m00 += 1.0
                    m10 += sx
                    m01 += sy
                    m20 += sx * sx
                    m11 += sx * sy
                    m02 += sy * sy
        k = 0
        for c in range(1, ncol):
            if counts[c + 1] > counts[k + 1]:
                k = c
        inv = 1.0 / m00 if m00 > 2.220446049250313e-16 else 0.0
        cx = m10 * inv
        cy = m01 * inv
        mu20 = (m20 - m10 * cx) / area
        mu11 = (m11 - m10 * cy) / area
        mu02 = (m02 - m01 * cy) / area
        tr = mu20 + mu02
        det = mu20 * mu02 - mu11 * mu11
        disc = np.sqrt(max(tr * tr / 4 - det, 0.0))
        l1 = tr / 2 + disc
        l2 = max(tr / 2 - disc, 1e-12)
        out[l - 1, 0] = k
        out[l - 1, 1] = np.sqrt(l1 / l2)
        out[l - 1, 2] = area / (4 * np.pi * np.sqrt(l1 * l2) + 1e-12)
        out[l - 1, 3] = 0.0
        out[l - 1, 4] = np.nan
        out[l - 1, 5] = np.nan
        if refine:
            grown = _square_dilate(sub, 2)
            ring = _square_dilate(sub, 3) - grown
            inner = _erode3(sub)
            if not inner.any():
                inner = sub
            roi = np.ascontiguousarray(img[y0:y1, x0:x1])
            ok, u, v = coverage_centroid(roi, grown, ring, inner)
            if ok:
                out[l - 1, 3] = 1.0
                out[l - 1, 4] = x0 + u
                out[l - 1, 5] = y0 + v
