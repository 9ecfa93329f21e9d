"""Colour-marker detection and tracking.

Detection (:func:`detect`): HSV thresholding (ranges configurable; the defaults find saturated
red and green), a morphological opening, connected components, rejection of blobs by area and
shape (fill ratio of the bounding ellipse and elongation from the second moments), and a
sub-pixel centroid. The centroid is coverage-weighted: around each accepted blob the pixel
colours are projected onto the line from the local background colour (median of a ring
outside the blob, per angular sector: a marker on the object's edge has two backgrounds) to
the marker colour (mean of the blob's eroded interior), which for an
anti-aliased or blurred edge is the fraction of the pixel the marker covers; the weighted mean
of pixel centres is then the area centroid of the projected marker, not the centroid of a
thresholded pixel set. The projected centroid of a disc or sphere is not exactly the
projection of its centre (see :mod:`viscut.plant.render` for the bound, ~0.03-0.1 px here);
no correction is applied.

Tracking (:class:`Tracker`): each marker identity keeps its last positions; a prediction for
the new frame (constant velocity from the last two frames, or positions supplied by the
caller, e.g. from forward kinematics) is matched to the detections by an optimal assignment
(:func:`scipy.optimize.linear_sum_assignment`) with a gate: a detection farther than the gate
from a prediction is never assigned to it. The gate is capped at 0.45 times the smallest
distance between two predictions, so a good prediction can never swap two identities. A
marker without an assigned detection is reported missing (``visible = False``, NaN position),
never a stale or made-up position.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from viscut.controller.vision._kernels import blob_features

Array = NDArray[np.float64]

__all__ = [
    "ColourRange",
    "DetectorConfig",
    "detector_for",
    "MIN_BLOB_AREA",
    "Blob",
    "Detections",
    "detect",
    "Tracker",
    "RED",
    "GREEN",
    "overlapping",
]


@dataclass(frozen=True)
class ColourRange:
    """A marker colour in OpenCV HSV (H in 0-179, S and V in 0-255): one or more hue
    intervals (inclusive; use two to wrap around red) and saturation and value ranges."""

    name: str
    hues: tuple[tuple[int, int], ...]
    sat: tuple[int, int] = (120, 255)
    val: tuple[int, int] = (60, 255)

    def __post_init__(self) -> None:
        for lo, hi in self.hues:
            if not (0 <= lo <= hi <= 179):
                raise ValueError(f"colour {self.name!r}: hue interval ({lo}, {hi}) not within 0..179")
        for nm, (lo, hi) in (("sat", self.sat), ("val", self.val)):
            if not (0 <= lo <= hi <= 255):
                raise ValueError(f"colour {self.name!r}: {nm} range ({lo}, {hi}) not within 0..255")


#: Saturated red: hue wraps around 0.
RED = ColourRange("red", ((0, 10), (168, 179)), (120, 255), (35, 255))
#: Saturated green.
GREEN = ColourRange("green", ((40, 88),), (120, 255), (35, 255))


#: px: the smallest blob a detector for small markers accepts (a marker under two pixels
#: across); below it, a blob's centroid is mostly the pixel grid's
MIN_BLOB_AREA = 2.0


@dataclass(frozen=True)
class DetectorConfig:
    """Blob acceptance: area (px) range, minimum fill of the moment ellipse, maximum
    elongation (ratio of the ellipse axes), size consistency within a colour.

    A minimum area above 4 px comes with a 3x3 opening of the colour mask, which removes
    single stray pixels and thin slivers (the part of a marker the blade leaves) but also
    every marker image under about 2 px across. The colours named in ``small_colours`` are
    kept out of the opening and accepted down to ``small_min_area`` px
    (:func:`detector_for`)."""

    colours: tuple[ColourRange, ...] = (RED, GREEN)
    min_area: float = 6.0
    max_area_fraction: float = 0.02  # of the image's pixels: 6144 px at 640x480
    min_fill: float = 0.6
    max_elongation: float = 6.0
    refine: bool = True
    #: with 3 or more blobs of a colour, blobs whose area is more than this factor above or
    #: below the colour's median area are not markers (a red object in view, a merged blob)
    size_ratio: float = 4.0
    #: colours detected without the opening, with blobs down to ``small_min_area`` px
    small_colours: tuple[str, ...] = ()
    small_min_area: float = MIN_BLOB_AREA


def detector_for(
    minor_px: float, area_px: float, colour: str = "red", base: DetectorConfig = DetectorConfig()
) -> DetectorConfig:
    """The detector for markers of ``colour`` whose smallest expected image has semi-minor
    axis ``minor_px`` and area ``area_px`` (px; a disc seen obliquely from far away).

    ``base`` when its 3x3 opening keeps such a marker (a semi-minor axis of 1 px or more:
    the opening erases an ellipse under about 2 px across) and its minimum area is under the
    marker's. Otherwise ``colour`` is detected without the opening, down to half the
    expected area (at least :data:`MIN_BLOB_AREA`, at most 4 px): the colour test alone then
    separates the markers from the scene, which holds for saturated markers under a few grey
    levels of noise, and the trackers' gates keep a stray pixel from being taken for one. The
    other colours keep ``base``'s opening."""
    if not (np.isfinite(minor_px) and np.isfinite(area_px)):
        return base
    if minor_px >= 1.0 and area_px >= base.min_area:
        return base
    small = float(np.clip(0.5 * area_px, MIN_BLOB_AREA, min(4.0, base.min_area)))
    return replace(base, small_colours=tuple(sorted({*base.small_colours, colour})), small_min_area=small)


@dataclass(frozen=True)
class Blob:
    """One accepted blob: centroid (u, v) px, area (px), elongation."""

    u: float
    v: float
    area: float
    elongation: float


@dataclass
class Detections:
    """Accepted blobs per colour, and the number rejected per colour with the reasons."""

    blobs: dict[str, list[Blob]]
    rejected: dict[str, dict[str, int]]
    #: with ``windows``: a candidate blob reached a window's edge inside the image (it may be
    #: cut off, so the caller should detect on the whole frame instead)
    clipped: bool = False

    def points(self, colour: str) -> Array:
        b = self.blobs.get(colour, [])
        return np.array([[x.u, x.v] for x in b], dtype=float).reshape(-1, 2)

    def as_dict(self) -> dict[str, list[list[float]]]:
        return {c: [[x.u, x.v] for x in b] for c, b in self.blobs.items()}


_K3 = np.ones((3, 3), np.uint8)
_K5 = np.ones((5, 5), np.uint8)
_K7 = np.ones((7, 7), np.uint8)


def _refine_masks(blob: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    """The grown blob (5x5 dilation), the ring around it (7x7 dilation minus the grown blob)
    and the eroded interior (3x3; the blob itself when that is empty)."""
    grown = cv2.dilate(blob, _K5)
    ring = cv2.dilate(blob, _K7) - grown
    inner = cv2.erode(blob, _K3)
    if not inner.any():
        inner = blob
    return grown, ring, inner


def _class_image(hsv: NDArray[np.uint8], colours: tuple[ColourRange, ...]) -> NDArray[np.uint8]:
    """uint8 image: 1 + index of the colour each pixel belongs to, 0 for none."""
    H, S, V = cv2.split(hsv)
    out = np.zeros(hsv.shape[:2], np.uint8)
    for k, col in enumerate(colours):
        lut = np.zeros(256, np.uint8)
        for lo, hi in col.hues:
            lut[lo : hi + 1] = k + 1
        sl = np.zeros(256, np.uint8)
        sl[col.sat[0] : col.sat[1] + 1] = 255
        vl = np.zeros(256, np.uint8)
        vl[col.val[0] : col.val[1] + 1] = 255
        m = cv2.bitwise_and(cv2.LUT(H, lut), cv2.bitwise_and(cv2.LUT(S, sl), cv2.LUT(V, vl)))
        out = cv2.max(out, m)  # hue intervals of different colours are disjoint
    return out


def _windows(windows: ArrayLike, shape: tuple[int, int]) -> NDArray[np.int64]:
    """(k, 4) integer windows [x0, y0, x1, y1) clipped to an image of ``shape`` (h, w), those
    that overlap merged into their bounding rectangle (so the windows are disjoint and each
    blob lies in at most one)."""
    w = np.asarray(windows, dtype=float).reshape(-1, 4)
    w = w[np.all(np.isfinite(w), axis=1)]
    H, W = shape
    x0 = np.clip(np.floor(w[:, 0]), 0, W).astype(np.int64)
    y0 = np.clip(np.floor(w[:, 1]), 0, H).astype(np.int64)
    x1 = np.clip(np.ceil(w[:, 2]), 0, W).astype(np.int64)
    y1 = np.clip(np.ceil(w[:, 3]), 0, H).astype(np.int64)
    keep = (x1 > x0) & (y1 > y0)
    boxes = np.column_stack([x0, y0, x1, y1])[keep].tolist()
    merged = True
    while merged:
        merged = False
        out: list[list[int]] = []
        for b in boxes:
            for o in out:
                if b[0] < o[2] and o[0] < b[2] and b[1] < o[3] and o[1] < b[3]:
                    o[0], o[1], o[2], o[3] = min(o[0], b[0]), min(o[1], b[1]), max(o[2], b[2]), max(o[3], b[3])
                    merged = True
                    break
            else:
                out.append(list(b))
        boxes = out
    return np.array(boxes, dtype=np.int64).reshape(-1, 4)


def detect(
    img: NDArray[np.uint8], config: DetectorConfig = DetectorConfig(), windows: ArrayLike | None = None
) -> Detections:
    """Find the coloured markers in a BGR uint8 image.

    ``windows`` (k, 4) px, [x0, y0, x1, y1): look only inside these rectangles (a
    tracker that knows where its markers will be need not classify the whole frame). A blob
    that lies inside a window with a few pixels to spare is found exactly as on the whole
    frame (every step is local; the opening and the sub-pixel refinement reach 3 px beyond
    the blob); one that reaches a window's edge sets :attr:`Detections.clipped`, and the
    caller should then detect on the whole frame."""
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError("image must be a BGR uint8 array of shape (height, width, 3)")
    blobs: dict[str, list[Blob]] = {c.name: [] for c in config.colours}
    rejected: dict[str, dict[str, int]] = {
        c.name: {"area": 0, "shape": 0, "size": 0, "border": 0} for c in config.colours
    }
    Himg, Wimg = img.shape[:2]
    win = None if windows is None else _windows(windows, (Himg, Wimg))
    regions = [(0, 0, Wimg, Himg)] if win is None else win.tolist()
    max_area = config.max_area_fraction * Himg * Wimg
    pad = 3
    clipped = False
    small_k = [k + 1 for k, c in enumerate(config.colours) if c.name in config.small_colours]
    min_areas = [config.small_min_area if c.name in config.small_colours else config.min_area for c in config.colours]
    for rx0, ry0, rx1, ry1 in regions:
        crop = img[ry0:ry1, rx0:rx1]
        cls = _class_image(cv2.cvtColor(crop, cv2.COLOR_BGR2HSV), config.colours)
        mask = cv2.threshold(cls, 0, 255, cv2.THRESH_BINARY)[1]
        if config.min_area > 4:
            opened = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _K3)
            if small_k:  # the small markers' pixels as they are
                mask = np.where(np.isin(cls, small_k), mask, opened)
            else:
                mask = opened
        # label only the bounding box of the candidate pixels (markers cover a small part of a frame)
        bx, by, bw, bh = cv2.boundingRect(mask)
        if bw == 0 or bh == 0:
            continue
        n, lab_c, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
            mask[by : by + bh, bx : bx + bw], 8, cv2.CV_32S, cv2.CCL_SPAGHETTI
        )
        ox, oy = bx + rx0, by + ry0  # the labelled box in the image
        cents = cents + (ox, oy)
        # colour, shape and refined centroid of every blob of the region in one kernel call
        # (per blob, a dozen small OpenCV and numpy calls were half the detector)
        feat = np.empty((n - 1, 6))
        blob_features(
            img, cls, lab_c, stats, ox, oy, rx0, ry0, rx1, ry1, len(config.colours), pad, bool(config.refine), feat
        )
        for lab in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[lab])  # in the labelled box
            if win is not None and not clipped:
                clipped = _reaches_edge(
                    x + ox, y + oy, x + ox + w, y + oy + h, (rx0, ry0, rx1, ry1), Wimg, Himg, pad + 1
                )
            k, elong, fill, refined, ur, vr = feat[lab - 1]
            name = config.colours[int(k)].name
            if not (min_areas[int(k)] <= area <= max_area):
                rejected[name]["area"] += 1
                continue
            if elong > config.max_elongation or fill < config.min_fill:
                rejected[name]["shape"] += 1
                continue
            if x + ox == 0 or y + oy == 0 or x + ox + w == Wimg or y + oy + h == Himg:
                # cut by the image's border: the centroid of what is left is not the marker's
                rejected[name]["border"] += 1
                continue
            u, v = (float(ur), float(vr)) if refined else (float(cents[lab][0]), float(cents[lab][1]))
            blobs[name].append(Blob(u, v, float(area), float(elong)))
    for name, bl in blobs.items():  # size consistency: markers of one colour have similar areas
        if len(bl) >= 3:
            med = float(np.median([b.area for b in bl]))
            keep = [b for b in bl if med / config.size_ratio <= b.area <= med * config.size_ratio]
            rejected[name]["size"] += len(bl) - len(keep)
            blobs[name] = keep
    return Detections(blobs, rejected, clipped)


def _reaches_edge(
    x0: int, y0: int, x1: int, y1: int, region: tuple[int, int, int, int], W: int, H: int, margin: int
) -> bool:
    """Whether the box [x0, x1) x [y0, y1), labelled inside ``region`` (one of the disjoint
    merged windows), comes within ``margin`` px of the region's edge (an image border is not
    an edge: nothing lies beyond it)."""
    wx0, wy0, wx1, wy1 = region
    return not (
        (wx0 == 0 or x0 - wx0 >= margin)
        and (wy0 == 0 or y0 - wy0 >= margin)
        and (wx1 == W or wx1 - x1 >= margin)
        and (wy1 == H or wy1 - y1 >= margin)
    )


@dataclass
class Tracker:
    """Identity tracking for ``n`` markers of one colour (see module docstring).

    ``gate`` (px) is the largest distance between a prediction and the detection assigned to
    it. Initialise with known positions (``init``), or let the first frame with exactly ``n``
    detections define the identities in order of increasing u (then v).
    """

    n: int
    gate: float = 15.0
    visible: NDArray[np.bool_] | None = None
    _last: Array | None = None
    _prev: Array | None = None
    _last_t: float | None = None
    _prev_t: float | None = None

    def init(self, positions: ArrayLike, t: float = 0.0) -> None:
        p = np.asarray(positions, dtype=float).reshape(self.n, 2)
        self._last, self._prev = p.copy(), None
        self._last_t, self._prev_t = t, None

    @property
    def initialised(self) -> bool:
        return self._last is not None

    def predict(self, t: float) -> Array:
        """Constant-velocity prediction for time t from the last two positions of each marker."""
        if self._last is None:
            raise RuntimeError("tracker not initialised")
        p = self._last.copy()
        if (
            self._prev is not None
            and self._last_t is not None
            and self._prev_t is not None
            and self._last_t > self._prev_t
        ):
            v = (self._last - self._prev) / (self._last_t - self._prev_t)
            ok = np.all(np.isfinite(v), axis=1)
            p[ok] += v[ok] * (t - self._last_t)
        return p

    def update(
        self, t: float, detections: ArrayLike, predicted: ArrayLike | None = None
    ) -> tuple[Array, NDArray[np.bool_]]:
        """Assign this frame's detections (k, 2) to identities. Returns (n, 2) positions (NaN
        where missing) and the (n,) visibility mask."""
        det = np.asarray(detections, dtype=float).reshape(-1, 2)
        if self._last is None and predicted is None:
            if len(det) != self.n:
                return np.full((self.n, 2), np.nan), np.zeros(self.n, bool)
            order = np.lexsort((det[:, 1], det[:, 0]))
            self.init(det[order], t)
            return det[order].copy(), np.ones(self.n, bool)
        pred = np.asarray(predicted, dtype=float).reshape(self.n, 2) if predicted is not None else self.predict(t)
        out = np.full((self.n, 2), np.nan)
        vis = np.zeros(self.n, bool)
        ok = np.all(np.isfinite(pred), axis=1)
        if len(det) and ok.any():
            pp = pred[ok]
            gate = self.gate
            if len(pp) > 1:
                dm = np.linalg.norm(pp[:, None] - pp[None], axis=2)
                dm[np.diag_indices_from(dm)] = np.inf
                gate = min(gate, 0.45 * float(dm.min()))
            cost = np.linalg.norm(pp[:, None] - det[None], axis=2)
            big = 1e6
            c = np.where(cost <= gate, cost, big)
            rows, cols = linear_sum_assignment(c)
            idx = np.flatnonzero(ok)
            for r, cidx in zip(rows, cols):
                if c[r, cidx] < big:
                    out[idx[r]] = det[cidx]
                    vis[idx[r]] = True
        # history for constant-velocity prediction (only visible markers move on)
        if self._last is None:
            self._last = np.where(vis[:, None], out, pred)
            self._last_t = t
        else:
            prev = self._last.copy()
            self._last = np.where(vis[:, None], out, self._last)
            self._prev = np.where(vis[:, None], prev, np.nan)
            self._prev_t, self._last_t = self._last_t, t
        self.visible = vis
        return out, vis


def disc_shapes(K: ArrayLike, X_cam: ArrayLike, normals_cam: ArrayLike, radius: float | ArrayLike) -> Array:
    """(n, 2, 2) px^2: the image ellipses of flat discs of ``radius`` (m) at camera-frame
    centres ``X_cam`` (n, 3) with unit normals ``normals_cam`` (n, 3), for :func:`overlapping`:
    S = r^2 J (I - n n^T) J^T with J the projection's Jacobian at the centre (the extent
    along an image direction u is sqrt(u^T S u))."""
    Kf = np.asarray(K, dtype=float)
    X = np.asarray(X_cam, dtype=float).reshape(-1, 3)
    N = np.asarray(normals_cam, dtype=float).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radius, dtype=float), (len(X),))
    z = X[:, 2]
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = Kf[0, 0] / z
    J[:, 1, 1] = Kf[1, 1] / z
    J[:, 0, 2] = -Kf[0, 0] * X[:, 0] / z**2
    J[:, 1, 2] = -Kf[1, 1] * X[:, 1] / z**2
    P = np.eye(3)[None] - N[:, :, None] * N[:, None, :]
    return (r**2)[:, None, None] * np.einsum("nak,nkl,nbl->nab", J, P, J)


def overlapping(
    centres: ArrayLike,
    radii: ArrayLike,
    margin: float = 1.2,
    pad_px: float = 1.0,
    depths: ArrayLike | None = None,
    colours: ArrayLike | None = None,
    shapes: ArrayLike | None = None,
) -> NDArray[np.bool_]:
    """Markers whose predicted image discs touch another marker's: (n,) bool.

    ``centres`` (n, 2) px and ``radii`` (n,) px are predictions (NaN centres are ignored).
    Two markers overlap when their centres are closer than ``margin (r_a + r_b) + pad_px``,
    with r the marker's extent towards the other. That is its radius, or with ``shapes``
    (n, 2, 2) (px^2; :func:`disc_shapes`: the image ellipse of a flat disc seen at an angle,
    NaN rows for round markers) sqrt(u^T S u) along the unit direction u between the two
    centres: discs on a surface seen at a grazing angle are thin ellipses, and side by side
    along their short axes they do not touch.
    Of two markers of one colour both are flagged: their blobs merge, so either centroid would
    be biased. Of two markers of different colours (``colours`` (n,), any labels) with
    predicted camera ``depths`` (n,) m, only the one behind is: it shows a crescent, while the
    one in front is whole and its colour keeps it apart (a green knife marker passing in front
    of red feature markers stayed measured; flagging it too had blinded the controller for
    seconds from some camera poses). Without depths and colours every overlap flags both.
    Measurements of flagged markers should be treated as missing (the caller falls back on
    its prediction).
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    r = np.asarray(radii, dtype=float).reshape(-1)
    if len(c) != len(r):
        raise ValueError(f"centres ({len(c)}) and radii ({len(r)}) must have the same length")
    diff = c[None] - c[:, None]  # (i, j): from i to j
    d = np.linalg.norm(diff, axis=2)
    ext = np.broadcast_to(r[:, None], d.shape).copy()  # ext[i, j]: marker i's extent towards j
    if shapes is not None:
        S = np.asarray(shapes, dtype=float).reshape(len(c), 2, 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = diff / d[:, :, None]
            e = np.sqrt(np.maximum(np.einsum("ija,iab,ijb->ij", u, S, u), 0.0))
        flat = np.isfinite(S).all(axis=(1, 2))
        ext = np.where(flat[:, None] & np.isfinite(e), e, ext)
    lim = margin * (ext + ext.T) + pad_px
    close = d < lim  # NaN compares False
    np.fill_diagonal(close, False)
    if depths is not None and colours is not None:
        z = np.asarray(depths, dtype=float).reshape(-1)
        g = np.asarray(colours).reshape(-1)
        if len(z) != len(c) or len(g) != len(c):
            raise ValueError(f"depths ({len(z)}) and colours ({len(g)}) must have one value per marker ({len(c)})")
        # a different colour in front of marker i does not hide marker j: keep (i, j) only if
        # i is not nearer than j
        in_front = (g[:, None] != g[None]) & (z[:, None] < z[None])
        close &= ~in_front
    return close.any(axis=1)


def _similarity(src: Array, dst: Array) -> tuple[Array, float]:
    """Least-squares 2D similarity dst ~ s R src + t (Umeyama 1991, a proper rotation);
    returns (2x3 matrix, RMS). See :func:`_similarities`."""
    A, rms = _similarities(src, dst[None])
    return A[0], float(rms[0])


def _similarities(src: Array, dsts: Array) -> tuple[Array, Array]:
    """:func:`_similarity` of ``src`` (k, 2) onto each of ``dsts`` (m, k, 2) at once:
    (m, 2, 3) matrices and (m,) RMS residuals.

    In 2D Umeyama's SVD has a closed form: with the centred points S, D, a = sum S.D and
    b = sum S x D, the rotation is atan2(b, a) and s = sqrt(a^2 + b^2) / sum |S|^2 (the SVD's
    sv1 + d sv2 is twice the norm of the covariance's rotation part). Fitting every
    assignment by an SVD costs 0.8 ms per frame while calibrating; this gives the same fits to
    rounding (tested against Umeyama's SVD form)."""
    mu_s = src.mean(axis=0)
    mu_d = dsts.mean(axis=1)  # (m, 2)
    S = src - mu_s
    D = dsts - mu_d[:, None]
    a = np.einsum("kj,mkj->m", S, D)
    b = D[:, :, 1] @ S[:, 0] - D[:, :, 0] @ S[:, 1]
    var = float((S * S).sum())
    h = np.hypot(a, b)
    pos = h > 0
    c = np.where(pos, a / np.where(pos, h, 1.0), 1.0)
    sn = np.where(pos, b / np.where(pos, h, 1.0), 0.0)
    sc = h / var if var > 0 else np.ones_like(h)
    A = np.empty((len(dsts), 2, 3))
    A[:, 0, 0] = A[:, 1, 1] = sc * c
    A[:, 1, 0] = sc * sn
    A[:, 0, 1] = -A[:, 1, 0]
    A[:, :, 2] = mu_d - np.einsum("mij,j->mi", A[:, :, :2], mu_s)
    res = np.einsum("mij,kj->mki", A[:, :, :2], src) + A[:, None, :, 2] - dsts
    return A, np.sqrt(np.mean(np.sum(res * res, axis=2), axis=1))


def _plausible(A: Array, max_turn: float = 0.35, scale: tuple[float, float] = (0.75, 1.33)) -> NDArray[np.bool_]:
    """Similarities (2, 3) or (m, 2, 3) a calibration error can cause: turned by less than
    ``max_turn`` rad, scaled within ``scale``. (A zigzag of markers also matches itself
    turned half round.)"""
    s = np.hypot(A[..., 0, 0], A[..., 1, 0])
    return (scale[0] <= s) & (s <= scale[1]) & (np.abs(np.arctan2(A[..., 1, 0], A[..., 0, 0])) <= max_turn)


def align_predictions(predicted: ArrayLike, detections: ArrayLike, iterations: int = 8) -> Array:
    """Predictions (n, 2) moved by the 2D similarity that best maps them onto the detections.

    For a first frame whose predictions come from a rough calibration (tens of pixels off, a
    few degrees turned): the error of a calibration is nearly a similarity of the image over a
    small marker set, so identities follow from the assignment after that similarity is
    removed. With at most 4 predictions every assignment of detections is tried (a scalene
    marker triangle has one good fit); with more, assignment and fit alternate from the
    centroid shift. Only similarities a calibration error can cause are considered (turned by
    less than 20 deg, scaled by less than a third). With fewer than 3 predictions or
    detections only a shift is fitted, over the best assignment (:func:`_best_shift`).
    """
    from itertools import combinations, permutations

    P = np.asarray(predicted, dtype=float).reshape(-1, 2)
    D = np.asarray(detections, dtype=float).reshape(-1, 2)
    ok = np.all(np.isfinite(P), axis=1)
    out = P.copy()
    if len(D) == 0 or ok.sum() == 0:
        return out
    Pv = P[ok]
    if len(D) < 3 or len(Pv) < 3:
        out[ok] = Pv + _best_shift(Pv, D)
        return out
    k = min(len(Pv), len(D))
    best = None
    if len(Pv) <= 4 and len(D) <= 6:
        cols = np.array(list(permutations(range(len(D)), k)), dtype=np.int64)
        for rows in combinations(range(len(Pv)), k):  # every assignment, all fitted at once
            As, rms = _similarities(Pv[list(rows)], D[cols])
            ok_ = _plausible(As)
            if ok_.any():  # the first of the smallest, as one fit after another kept it
                j = int(np.flatnonzero(ok_)[np.argmin(rms[ok_])])
                if best is None or rms[j] < best[1]:
                    best = (As[j], float(rms[j]))
    else:
        A = np.hstack([np.eye(2), (np.median(D, axis=0) - np.median(Pv, axis=0))[:, None]])
        for _ in range(iterations):
            Q = Pv @ A[:, :2].T + A[:, 2]
            r, c = linear_sum_assignment(np.linalg.norm(Q[:, None] - D[None], axis=2))
            A_new, _ = _similarity(Pv[r], D[c])
            if not _plausible(A_new) or np.allclose(A_new, A, atol=1e-6):
                break
            A = A_new
        best = (A, 0.0)
    if best is None:  # no plausible assignment: the centroid shift alone
        return out + (D.mean(axis=0) - Pv.mean(axis=0))
    A = best[0]
    out[ok] = Pv @ A[:, :2].T + A[:, 2]
    return out


def _best_shift(P: Array, D: Array) -> Array:
    """The image shift (2,) that best maps predictions ``P`` (n, 2) onto detections ``D``
    (k, 2), fewer than 3 of one or the other (no similarity to fit): over every assignment of
    min(n, k) pairs, the shift of least residual after it; with one pair, the nearest. (The
    shift of the centroids compared different point sets whenever a marker was missing: two of
    three knife markers seen put the aligned predictions 30 px off, and the tracker lost all
    three for seconds.) All assignments at once (64 markers against 2 detections are 8064)."""
    from itertools import permutations

    k = min(len(P), len(D))
    rows = np.array(list(permutations(range(len(P)), k)), dtype=np.int64).reshape(-1, k)
    cols = np.array(list(permutations(range(len(D)), k)), dtype=np.int64).reshape(-1, k)
    d = D[cols][None, :, :, :] - P[rows][:, None, :, :]  # (r, c, k, 2)
    t = d.mean(axis=2)  # the shift of each assignment
    # one pair: the smallest shift (the predictions are near, only the calibration's error
    # away); more: the shift that leaves the least residual
    cost = np.sum((d - t[:, :, None, :]) ** 2, axis=(2, 3)) if k > 1 else np.sum(t**2, axis=2)
    i, j = np.unravel_index(int(np.argmin(cost)), cost.shape)  # the first of the smallest
    return t[i, j]


def match_aligned(predicted: ArrayLike, detections: ArrayLike, gate: float, align: bool = True) -> Array:
    """Detections (k, 2) assigned to predictions (n, 2) after :func:`align_predictions`: (n, 2),
    NaN for a prediction with no detection within ``gate`` px of its aligned position (each
    detection used once, by ``linear_sum_assignment``). ``align = False`` matches against the
    predictions as they are (predictions already good to a fraction of the gate)."""
    P = np.asarray(predicted, dtype=float).reshape(-1, 2)
    D = np.asarray(detections, dtype=float).reshape(-1, 2)
    out = np.full(P.shape, np.nan)
    if len(D) == 0 or not np.all(np.isfinite(P)):
        return out
    a = align_predictions(P, D) if align else P
    d = np.linalg.norm(a[:, None] - D[None], axis=2)
    r, c = linear_sum_assignment(d)
    ok = d[r, c] < gate
    out[r[ok]] = D[c[ok]]
    return out
