"""Synthetic camera images of the scene: the plant's camera.

A painter's renderer on OpenCV drawing: every primitive (object surface triangles, marker
discs, blade patches, knife-marker silhouettes) is projected through the calibrated pinhole
model (eq. 2, 14-15) and filled far-to-near, so nearer surfaces hide farther ones. Back-facing
object triangles are culled. Polygons are drawn with 1/16 px vertex precision; markers and the
blade are anti-aliased (OpenCV) so their blob centroids are sub-pixel accurate; the object's
flat-shaded triangles are filled by a numba rasteriser (``viscut.plant._raster``), in runs
between the anti-aliased primitives of the drawing order.

Markers are drawn as what they physically are, not as their projected centres:

* feature markers: flat discs of radius r lying on the deformed surface (tangent plane at the
  marker, normal from the surrounding deformed top triangles), so they appear as perspective
  ellipses;
* knife markers: spheres of radius r, drawn as their exact silhouette (the circle on the
  sphere where the viewing rays are tangent: centre C (1 - r^2/|C|^2), radius
  r sqrt(1 - r^2/|C|^2), in the plane normal to C, camera frame).

The centroid of such a projected shape is not exactly the projection of the marker's centre:
for a disc or sphere of radius r at depth z the offset is of order f (r/z)^2 times the
tangent of the viewing angle, i.e. about 0.03 px for a 3 mm disc and 0.1 px for a 6 mm sphere
at 0.45 m with f = 600 px (measured by ``tests/test_vision.py``); detection does not correct
it, the bound is documented and tested.

A lens (``Camera.dist``) is rendered as a real one images: the scene is drawn through a
pinhole onto a canvas large enough to hold every ray the lens brings into the image, and the
canvas is resampled (``cv2.remap``, bilinear) at the ideal point of each raw pixel, so straight
lines bend and markers near the border shrink and shear as the lens makes them.

Pixel convention (as OpenCV): u to the right, v down, the origin at the top-left pixel's
centre. Images are BGR uint8.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.camera import Camera
from viscut.geometry import cross
from viscut.plant._raster import fill_triangles, surface_triangles

Array = NDArray[np.float64]

__all__ = [
    "SceneView",
    "Style",
    "render",
    "disc_outline",
    "disc_outlines",
    "sphere_outline",
    "sphere_outlines",
    "add_noise",
    "NoiseBank",
]

_SHIFT = 4
_SCALE = float(1 << _SHIFT)


@dataclass(frozen=True)
class Style:
    """Colours (BGR) and shading of the synthetic images."""

    background: tuple[int, int, int] = (70, 62, 58)
    sponge: tuple[int, int, int] = (70, 200, 225)
    blade: tuple[int, int, int] = (185, 185, 190)
    red: tuple[int, int, int] = (30, 20, 210)
    green: tuple[int, int, int] = (40, 190, 30)
    ambient: float = 0.45
    disc_segments: int = 32


@dataclass
class SceneView:
    """What the camera sees, all in the world frame (m).

    Attributes:
        surface_pts: (n, 3) object node positions.
        surface_tris: (f, 3) boundary triangles, counter-clockwise seen from outside.
        feature_centres, feature_normals: (p, 3) red marker discs (centre, outward normal).
        feature_radius: disc radius (m).
        blade_corners: (4, 3) blade quadrilateral, or None.
        knife_markers: (3, 3) green sphere centres, or None.
        knife_radius: sphere radius (m).
    """

    surface_pts: Array
    surface_tris: NDArray[np.int64]
    feature_centres: Array = field(default_factory=lambda: np.zeros((0, 3)))
    feature_normals: Array = field(default_factory=lambda: np.zeros((0, 3)))
    feature_radius: float = 0.003
    blade_corners: Array | None = None
    knife_markers: Array | None = None
    knife_radius: float = 0.006
    feature_jitter: Array | None = None  # (p, 2) px added to each red marker's image (sensor noise)
    knife_jitter: Array | None = None  # (3, 2) px added to each green marker's image


def _basis(n: Array) -> tuple[Array, Array]:
    """Two unit vectors (m, 3) completing the unit normals n (m, 3) to right-handed frames."""
    a = np.where((np.abs(n[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = cross(n, a)  # np.cross's products, without its per-call overhead
    e1 /= np.sqrt(np.sum(e1 * e1, axis=1))[:, None]
    return e1, cross(n, e1)


def disc_outlines(centres: ArrayLike, normals: ArrayLike, radius: float | ArrayLike, segments: int = 32) -> Array:
    """(m, segments, 3) points on the rims of m flat discs (centres, normals (m, 3))."""
    c = np.atleast_2d(np.asarray(centres, dtype=float))
    n = np.atleast_2d(np.asarray(normals, dtype=float))
    n = n / np.sqrt(np.sum(n * n, axis=1))[:, None]
    e1, e2 = _basis(n)
    cos_a, sin_a = _rim_angles(segments)
    r = np.broadcast_to(np.asarray(radius, dtype=float), (len(c),))[:, None, None]
    return c[:, None] + r * (cos_a * e1[:, None] + sin_a * e2[:, None])


@lru_cache(maxsize=8)
def _rim_angles(segments: int) -> tuple[Array, Array]:
    """cos and sin of ``segments`` angles around a rim, shaped (1, segments, 1) (read-only)."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    c, s = np.cos(a)[None, :, None], np.sin(a)[None, :, None]
    c.setflags(write=False)
    s.setflags(write=False)
    return c, s


def disc_outline(centre: ArrayLike, normal: ArrayLike, radius: float, segments: int = 32) -> Array:
    """(segments, 3) points on the rim of a flat disc."""
    return disc_outlines(np.asarray(centre, float)[None], np.asarray(normal, float)[None], radius, segments)[0]


def sphere_outline(centre_cam: ArrayLike, radius: float, segments: int = 32) -> Array:
    """(segments, 3) points of a sphere's silhouette circle seen from the camera origin
    (everything in the camera frame)."""
    return sphere_outlines(np.asarray(centre_cam, dtype=float)[None], radius, segments)[0]


def sphere_outlines(centres_cam: ArrayLike, radius: float, segments: int = 32) -> Array:
    """(m, segments, 3): the silhouette circles of m spheres of one radius (camera frame), the
    circles on the spheres where the viewing rays from the origin are tangent: centre
    C (1 - r^2/|C|^2), radius r sqrt(1 - r^2/|C|^2), in the plane normal to C. One
    :func:`disc_outlines` call for all (the renderer's three knife markers)."""
    C = np.atleast_2d(np.asarray(centres_cam, dtype=float))
    d2 = np.array([float(c @ c) for c in C])
    if np.any(d2 <= radius * radius):
        raise ValueError("camera is inside a marker sphere")
    k = 1.0 - radius * radius / d2
    return disc_outlines(C * k[:, None], C, radius * np.sqrt(k), segments)


@lru_cache(maxsize=8)
def _background(h: int, w: int, colour: tuple[int, int, int]) -> NDArray[np.uint8]:
    """A read-only image of the background colour (copying it is about 20x faster than
    filling a new image with a colour triple)."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = colour
    img.setflags(write=False)
    return img


def _to_px(uv: Array) -> NDArray[np.int32]:
    return np.round(uv * _SCALE).astype(np.int32)


def add_noise(
    img: NDArray[np.uint8], sigma: float, rng: np.random.Generator | None, blur: float = 0.0
) -> NDArray[np.uint8]:
    """Optional Gaussian blur (sigma in px), then additive Gaussian grey-level noise (seeded)."""
    out = img
    if blur > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur)
    if sigma > 0:
        if rng is None:
            raise ValueError("image noise needs a numpy.random.Generator")
        noise = rng.standard_normal(out.shape, dtype=np.float32)
        noise *= np.float32(sigma)
        noise += out
        np.rint(noise, out=noise)
        out = np.clip(noise, 0, 255).astype(np.uint8)
    return out


class NoiseBank:
    """Image noise without drawing a normal per pixel per frame.

    :func:`add_noise` draws 900k normals per 640x480 frame (about 15 ms, the largest part of
    rendering). The bank draws once, per run, a field of rounded noise ``rint(sigma z)`` twice
    the image's height and width (z standard normal, from the run's seeded generator); each
    frame adds the window at a random offset (two integers from the generator) with uint8
    saturation, which is exactly ``clip(img + rint(sigma z), 0, 255)`` as :func:`add_noise`
    computes it for integer images.

    Statistics: within a frame the noise is that of :func:`add_noise` (every pixel and
    channel an independent draw of the same distribution). Across frames the windows overlap,
    so two frames share noise values, but shifted by the offsets' difference (aligned only
    with probability 1 / (h w) per pair): no pixel sees correlated noise from frame to frame,
    which is what the detector's centroid statistics depend on.
    """

    def __init__(self, shape: tuple[int, int, int], sigma: float, rng: np.random.Generator):
        h, w, c = shape
        if sigma < 0:
            raise ValueError(f"noise sigma must be >= 0, got {sigma}")
        self.shape = (h, w, c)
        self.sigma = float(sigma)
        n = np.rint(rng.standard_normal((2 * h, 2 * w, c), dtype=np.float32) * np.float32(sigma))
        self._pos = np.clip(n, 0, 255).astype(np.uint8)
        self._neg = np.clip(-n, 0, 255).astype(np.uint8)

    def draw_offset(self, rng: np.random.Generator) -> tuple[int, int]:
        """The window of one frame's noise (row, column offsets into the bank)."""
        h, w, _ = self.shape
        oy, ox = (int(v) for v in rng.integers(0, (h, w)))
        return oy, ox

    def apply(
        self, img: NDArray[np.uint8], rng: np.random.Generator | None = None, offset: tuple[int, int] | None = None
    ) -> NDArray[np.uint8]:
        """``img`` plus the bank's noise at a random window (drawn from ``rng``, or the
        ``offset`` of :meth:`draw_offset`); a new array."""
        h, w, _ = self.shape
        if img.shape != self.shape:
            raise ValueError(f"image shape {img.shape} is not the bank's {self.shape}")
        if offset is None:
            if rng is None:
                raise ValueError("a noise bank needs a numpy.random.Generator (or an offset) for its window")
            offset = self.draw_offset(rng)
        oy, ox = offset
        if not (0 <= oy < h and 0 <= ox < w):
            raise ValueError(f"noise offset {offset} outside the bank's {h} x {w} windows")
        out = cv2.add(img, self._pos[oy : oy + h, ox : ox + w])
        return cv2.subtract(out, self._neg[oy : oy + h, ox : ox + w])


def _surface_ref(
    camera: Camera, P: Array, tri: NDArray[np.int64], style: Style = Style(), near: float = 1e-3
) -> tuple[NDArray[np.int32], NDArray[np.uint8], Array, float]:
    """Numpy reference of the renderer's object-surface pass (``_raster.surface_triangles``):
    the front triangles' pixel vertices, colours and depths, and the discs' depth lift, for
    camera-frame points ``P``."""
    K = camera.K
    a, b, c = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
    n = np.cross(b - a, c - a)
    centre = (a + b + c) / 3.0
    front = np.einsum("ij,ij->i", n, centre) < 0
    front &= np.all(P[tri, 2] > near, axis=1)
    nf, cf = n[front], centre[front]
    shade = np.abs(np.einsum("ij,ij->i", nf, cf)) / (np.linalg.norm(nf, axis=1) * np.linalg.norm(cf, axis=1) + 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):  # points behind the camera: never drawn
        uv = (P[:, :2] / P[:, 2:3]) * K[[0, 1], [0, 1]] + K[:2, 2]
        px = _to_px(uv)
    tri_px = np.ascontiguousarray(px[tri[front]])
    base = np.asarray(style.sponge, float)
    tri_col = (base[None, :] * (style.ambient + (1 - style.ambient) * shade[:, None])).astype(np.uint8)
    return tri_px, tri_col, cf[:, 2], float(np.median(np.linalg.norm(a - b, axis=1)))


@lru_cache(maxsize=8)
def _lens_maps(
    K_bytes: bytes, dist_bytes: bytes, width: int, height: int
) -> tuple[Array, NDArray[np.float32], NDArray[np.float32], int, int]:
    """For a lens: the canvas's principal point shift, the remap tables (raw pixel -> canvas
    pixel) and the canvas size."""
    K = np.frombuffer(K_bytes).reshape(3, 3)
    dist = np.frombuffer(dist_bytes)
    cam = Camera(K, np.eye(4), width, height, dist)
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    ideal = cam.undistort(np.column_stack([u.ravel(), v.ravel()]))
    lo = np.floor(np.nanmin(ideal, axis=0)) - 2.0
    hi = np.ceil(np.nanmax(ideal, axis=0)) + 2.0
    # a lens that spreads the border rays very far (a fisheye) would need a huge canvas: the
    # canvas is capped at 3x the image each way, and pixels beyond it show the background
    lo = np.maximum(lo, [-width, -height])
    hi = np.minimum(hi, [2 * width, 2 * height])
    shift = -lo
    size = (hi - lo + 1).astype(int)
    mx = (ideal[:, 0] + shift[0]).reshape(height, width).astype(np.float32)
    my = (ideal[:, 1] + shift[1]).reshape(height, width).astype(np.float32)
    return shift, np.nan_to_num(mx, nan=-1.0), np.nan_to_num(my, nan=-1.0), int(size[0]), int(size[1])


def _render_lens(camera: Camera, scene: "SceneView", style: Style) -> NDArray[np.uint8]:
    """The raw image through ``camera``'s lens: a pinhole canvas, resampled."""
    K = np.ascontiguousarray(camera.K, dtype=float)
    shift, mx, my, cw, ch = _lens_maps(
        K.tobytes(), np.ascontiguousarray(camera.dist, dtype=float).tobytes(), camera.width, camera.height
    )
    Kc = K.copy()
    Kc[0, 2] += shift[0]
    Kc[1, 2] += shift[1]
    canvas = render(Camera(Kc, camera.T_world_cam, cw, ch), scene, style)
    return cv2.remap(
        canvas,
        mx,
        my,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=tuple(int(c) for c in style.background),
    )


@dataclass
class _Layers:
    """Every primitive of a frame with a depth for the sort, drawn far to near: the object's
    triangles first in ``depths`` (indices 0..ntri-1, drawn by the numba rasteriser in runs),
    the anti-aliased primitives after them (``polys``: (int32 polygon, colour), drawn by
    OpenCV)."""

    R: Array
    t: Array
    K: Array
    near: float = 1e-3
    depths: list = field(default_factory=list)
    polys: list = field(default_factory=list)
    ntri: int = 0
    tri_px: NDArray[np.int32] = field(default_factory=lambda: np.empty((0, 3, 2), np.int32))
    tri_col: NDArray[np.uint8] = field(default_factory=lambda: np.empty((0, 3), np.uint8))
    #: red discs are sorted as if nearer by the surface's edge length, so the triangles they
    #: lie on (whose centres may be nearer) never cover them
    lift: float = 1e-4

    def proj(self, Xc: Array) -> Array:
        K = self.K
        return (Xc[:, :2] / Xc[:, 2:3]) * K[[0, 1], [0, 1]] + K[:2, 2]


def _surface(L: _Layers, scene: SceneView, style: Style) -> None:
    """The object's surface: back faces culled, shaded by |n . view| (one numba pass, as
    ``_surface_ref``)."""
    tri = scene.surface_tris
    if not len(tri):
        return
    P = scene.surface_pts @ L.R.T + L.t
    K = L.K
    nt = len(tri)
    tri_px = np.empty((nt, 3, 2), np.int32)
    tri_col = np.empty((nt, 3), np.uint8)
    tri_depth = np.empty(nt)
    edge = np.empty(nt)
    L.ntri = surface_triangles(
        np.ascontiguousarray(P),
        np.ascontiguousarray(tri, dtype=np.int64),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        L.near,
        _SCALE,
        np.asarray(style.sponge, float),
        float(style.ambient),
        tri_px,
        tri_col,
        tri_depth,
        edge,
    )
    L.tri_px, L.tri_col = tri_px[: L.ntri], tri_col[: L.ntri]
    L.depths.append(tri_depth[: L.ntri])
    L.lift = float(np.median(edge))


def _discs(L: _Layers, scene: SceneView, style: Style) -> None:
    """The red feature discs facing the camera, in front of it."""
    nfeat = len(scene.feature_centres)
    if not nfeat:
        return
    R, t = L.R, L.t
    fj = scene.feature_jitter if scene.feature_jitter is not None else np.zeros((nfeat, 2))
    cen = np.asarray(scene.feature_centres, float)
    rims = disc_outlines(cen, scene.feature_normals, scene.feature_radius, style.disc_segments) @ R.T + t
    cc = cen @ R.T + t
    facing = np.einsum("ij,ij->i", np.asarray(scene.feature_normals, float) @ R.T, cc) < 0
    show = facing & np.all(rims[:, :, 2] > L.near, axis=1)  # not behind the camera / seen from behind
    if show.any():
        seg = style.disc_segments
        px = _to_px(L.proj(rims[show].reshape(-1, 3)).reshape(-1, seg, 2) + fj[show][:, None])
        L.depths.append(cc[show, 2] - L.lift)
        L.polys.extend((p, style.red) for p in px)


def _blade(L: _Layers, scene: SceneView, style: Style) -> None:
    """The blade, split into patches so that the part inside the object is hidden by it."""
    if scene.blade_corners is None:
        return
    R, t = L.R, L.t
    c0, c1, c2, c3 = (R @ x + t for x in np.asarray(scene.blade_corners, float))
    nu = 8  # patches per side
    normal = cross(c1 - c0, c3 - c0)
    mid = (c0 + c2) * 0.5
    shade = abs(normal @ mid) / (np.linalg.norm(normal) * np.linalg.norm(mid) + 1e-300)
    col = tuple(int(x * (0.55 + 0.45 * shade)) for x in style.blade)
    g = np.linspace(0.0, 1.0, nu + 1)
    S, Rr = np.meshgrid(g, g, indexing="ij")
    grid = c0 + S[..., None] * (c1 - c0) + Rr[..., None] * (c3 - c0)  # (nu+1, nv+1, 3)
    quads = np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], axis=2).reshape(-1, 4, 3)
    ok = np.all(quads[:, :, 2] > L.near, axis=1)
    quads = quads[ok]
    if len(quads):
        qpix = _to_px(L.proj(quads.reshape(-1, 3))).reshape(-1, 4, 2)
        L.depths.append(quads[:, :, 2].mean(axis=1))
        L.polys.extend((q, col) for q in qpix)


def _spheres(L: _Layers, scene: SceneView, style: Style) -> None:
    """The green knife markers: their silhouettes (``sphere_outlines``, all at once)."""
    if scene.knife_markers is None:
        return
    R, t = L.R, L.t
    km = np.asarray(scene.knife_markers, float)
    kj = scene.knife_jitter if scene.knife_jitter is not None else np.zeros((len(km), 2))
    rk = scene.knife_radius
    Cs = [R @ x + t for x in km]
    shown = [i for i, C in enumerate(Cs) if C[2] > L.near + rk]
    if shown:
        C = np.array([Cs[i] for i in shown])
        seg = style.disc_segments
        rims = sphere_outlines(C, rk, seg)
        px = _to_px(L.proj(rims.reshape(-1, 3)).reshape(-1, seg, 2) + kj[shown][:, None])
        L.depths.append(C[:, 2] - rk)
        L.polys.extend((p, style.green) for p in px)


def _draw(img: NDArray[np.uint8], L: _Layers) -> None:
    """Every primitive far to near; runs of consecutive triangles in the drawing order go to
    the rasteriser at once."""
    if not L.depths:
        return
    order = np.argsort(-np.concatenate(L.depths), kind="stable")
    aa_at = np.flatnonzero(order >= L.ntri)
    start = 0
    for k in [int(i) for i in aa_at] + [len(order)]:
        if k > start:
            fill_triangles(img, L.tri_px, L.tri_col, order[start:k], _SHIFT)
        if k < len(order):
            poly, col = L.polys[int(order[k]) - L.ntri]
            cv2.fillPoly(img, [poly], col, cv2.LINE_AA, _SHIFT)
        start = k + 1


def render(
    camera: Camera,
    scene: SceneView,
    style: Style = Style(),
    noise_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
    blur: float = 0.0,
    noise: NoiseBank | None = None,
    noise_offset: tuple[int, int] | None = None,
) -> NDArray[np.uint8]:
    """Render one BGR image (height, width, 3) of ``scene`` through ``camera``.

    Noise: ``noise_sigma`` > 0 draws fresh per-pixel noise from ``rng`` (:func:`add_noise`);
    a :class:`NoiseBank` in ``noise`` (with ``rng`` for its offsets, or the frame's
    ``noise_offset`` drawn beforehand by :meth:`NoiseBank.draw_offset`) is the fast
    equivalent the closed loop uses. A camera with a lens gives its raw (distorted) image."""
    if camera.has_distortion:
        img = _render_lens(camera, scene, style)
    else:
        T = camera.T_cam_world
        img = _background(camera.height, camera.width, style.background).copy()
        L = _Layers(T[:3, :3], T[:3, 3], camera.K)
        for layer in (_surface, _discs, _blade, _spheres):
            layer(L, scene, style)
        _draw(img, L)
    if noise is not None:  # NoiseBank.apply refuses a missing generator and offset
        img = add_noise(img, 0.0, None, blur)
        return noise.apply(img, rng, noise_offset) if noise.sigma > 0 else img
    return add_noise(img, noise_sigma, rng, blur)
