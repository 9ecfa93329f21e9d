"""Reference implementations that only the tests use: numpy and OpenCV forms of the package's
compiled or closed-form code, to test it against."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from viscut.controller.vision.markers import _refine_masks

Array = NDArray[np.float64]


def _refine_ref(img: NDArray[np.uint8], blob: NDArray[np.uint8], x0: int, y0: int) -> tuple[float, float] | None:
    """Coverage-weighted centroid of a blob (mask ``blob`` of the ROI at x0, y0; see
    :mod:`viscut.controller.vision.markers`) in numpy: the reference of the centroid that
    ``viscut.controller.vision._kernels.blob_features`` computes with ``coverage_centroid``."""
    from viscut.controller.vision._kernels import N_SECTORS, OFF_LINE, SECTOR_APART

    roi = img[y0 : y0 + blob.shape[0], x0 : x0 + blob.shape[1]].astype(np.float64)
    grown, ring, inner = _refine_masks(blob)
    rb = ring.astype(bool)
    ib = inner.astype(bool)
    if not rb.any() or not ib.any():
        return None
    fg = roi[ib].mean(axis=0)
    bg = np.median(roi[rb], axis=0)
    d = fg - bg
    dd = float(d @ d)
    if dd < 100.0:  # marker colour too close to its surroundings to weigh coverage
        return None
    # the background per angular sector of the ring about the interior's centroid (a marker
    # on the object's edge has two)
    yy, xx = np.mgrid[0 : blob.shape[0], 0 : blob.shape[1]]
    cy, cx = float(yy[ib].mean()), float(xx[ib].mean())
    sector = np.clip(
        np.floor((np.arctan2(yy - cy, xx - cx) + np.pi) * (N_SECTORS / (2 * np.pi))).astype(int), 0, N_SECTORS - 1
    )
    sb = np.tile(bg, (N_SECTORS, 1))
    for j in range(N_SECTORS):
        px = roi[rb & (sector == j)]
        if len(px) >= 3:
            b = np.median(px, axis=0)
            if float((fg - b) @ (fg - b)) >= 100.0 and float((b - bg) @ (b - bg)) >= SECTOR_APART**2:
                sb[j] = b
    B = sb[sector]  # (h, w, 3)
    D = fg - B
    DD = np.sum(D * D, axis=2)
    t = np.sum((roi - B) * D, axis=2) / DD
    off = np.sum((roi - B - t[..., None] * D) ** 2, axis=2) > OFF_LINE**2 * DD  # a third colour
    wgt = np.where(off, 0.0, np.clip(t, 0.0, 1.0)) * grown
    s = float(wgt.sum())
    if s <= 0:
        return None
    return (
        x0 + float(wgt.sum(axis=0) @ np.arange(wgt.shape[1])) / s,
        y0 + float(wgt.sum(axis=1) @ np.arange(wgt.shape[0])) / s,
    )


def _blob_features_ref(
    img: NDArray[np.uint8],
    cls: NDArray[np.uint8],
    lab_c: NDArray[np.int32],
    stats: NDArray[np.int32],
    ox: int,
    oy: int,
    region: tuple[int, int, int, int],
    ncol: int,
    pad: int = 3,
    refine: bool = True,
) -> Array:
    """OpenCV/numpy reference of ``_kernels.blob_features`` (the same features computed per
    blob with OpenCV and numpy calls): (n - 1, 6) rows [colour, elongation, fill, refined, u, v]."""
    rx0, ry0, rx1, ry1 = region
    out = np.empty((len(stats) - 1, 6))
    for lab in range(1, len(stats)):
        x, y, w, h, area = (int(v) for v in stats[lab])
        x0, y0 = max(x + ox - pad, rx0), max(y + oy - pad, ry0)
        x1, y1 = min(x + ox + w + pad, rx1), min(y + oy + h + pad, ry1)
        sub = np.zeros((y1 - y0, x1 - x0), np.uint8)
        sub[y + oy - y0 : y + oy - y0 + h, x + ox - x0 : x + ox - x0 + w] = lab_c[y : y + h, x : x + w] == lab
        k = int(
            np.bincount(cls[y0 - ry0 : y1 - ry0, x0 - rx0 : x1 - rx0][sub.astype(bool)], minlength=ncol + 1)[
                1:
            ].argmax()
        )
        mo = cv2.moments(sub, binaryImage=True)
        mu20, mu02, mu11 = mo["mu20"] / area, mo["mu02"] / area, mo["mu11"] / area
        tr, det = mu20 + mu02, mu20 * mu02 - mu11**2
        disc = np.sqrt(max(tr * tr / 4 - det, 0.0))
        l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 1e-12)
        r = _refine_ref(img, sub, x0, y0) if refine else None
        out[lab - 1] = (
            k,
            np.sqrt(l1 / l2),
            area / (4 * np.pi * np.sqrt(l1 * l2) + 1e-12),
            r is not None,
            *(r if r is not None else (np.nan, np.nan)),
        )
    return out


def _similarity_svd(src: Array, dst: Array) -> tuple[Array, float]:
    """Reference of ``viscut.controller.vision.markers._similarity``: Umeyama's SVD form."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    S, D = src - mu_s, dst - mu_d
    U, sv, Vt = np.linalg.svd(D.T @ S)
    d = np.sign(np.linalg.det(U @ Vt))
    R = U @ np.diag([1.0, d]) @ Vt
    var = float((S * S).sum())
    s = float(sv[0] + d * sv[1]) / var if var > 0 else 1.0
    A = np.hstack([s * R, (mu_d - s * R @ mu_s)[:, None]])
    res = src @ A[:, :2].T + A[:, 2] - dst
    return A, float(np.sqrt(np.mean(np.sum(res * res, axis=1))))
