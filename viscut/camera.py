"""Pinhole camera: intrinsics Omega, projection matrices, and the depth-independent
interaction matrix of the paper (eq. 2, 6-7, 14-16, 20-21).

Image coordinates are pixels with u to the right and v down, origin at the centre of the
top-left pixel (OpenCV's convention). Camera axes follow OpenCV: x right, y down, z forward.
A lens bends the pinhole's rays: :class:`Camera` carries OpenCV's distortion model
``(k1, k2, p1, p2, k3)`` (radial and tangential), which maps a pinhole ("ideal") image point
to where the lens puts it ("raw"). Everything the paper's equations use is in ideal
coordinates: the projection, ``D`` of eq. (20), the controller's images. The plant's images
are raw (the renderer distorts), and the controller undistorts its detections with its belief
of the lens (:meth:`Camera.undistort`) before anything else sees them.

The paper writes the projection as ``M = Omega @ T_cam_frame`` with ``Omega = [K | 0]`` (3x4)
and splits ``M`` into its first two rows ``m12^T`` (2x4) and its last row ``m3^T`` (1x4).
A homogeneous point ``X`` in that frame has depth ``z = m3^T X`` (eq. 7, 15, 21) and image
point ``y = m12^T X / z`` (eq. 6, 14). Differentiating gives eq. (20)::

    y_dot = (1/z) (m12^T - y m3^T) X_dot = (1/z) D X_dot

where ``X_dot`` is the 3D velocity, so only the first three columns of ``m12^T`` and ``m3^T``
enter ``D`` (2x3). ``D`` does not depend on the depth, which is what makes the
controller of eq. (24-29) and the estimation error of eq. (10) depth-independent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.geometry import inv_T

Array = NDArray[np.float64]

__all__ = [
    "Camera",
    "PointsBehindCamera",
    "intrinsic_matrix",
    "omega",
    "projection_matrix",
    "split_projection",
    "project",
    "depth",
    "interaction_matrix",
    "image_velocity",
    "distort_normalized",
    "lens_folds",
    "lens_limit",
]


class PointsBehindCamera(ValueError):
    """Raised when points to be projected lie on or behind the camera plane (z <= z_min)."""

    def __init__(self, indices: NDArray[np.intp], depths: Array):
        self.indices = indices
        self.depths = depths
        shown = ", ".join(f"{i} (z={z:.4g} m)" for i, z in zip(indices[:5], depths[:5]))
        more = "" if len(indices) <= 5 else f" and {len(indices) - 5} more"
        super().__init__(f"{len(indices)} point(s) behind the camera: {shown}{more}")


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> Array:
    """The 3x3 intrinsic matrix K (pixels)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def omega(K: ArrayLike) -> Array:
    """The paper's homogeneous intrinsic matrix Omega = [K | 0] (3x4)."""
    out = np.zeros((3, 4))
    out[:, :3] = np.asarray(K, dtype=float)
    return out


def projection_matrix(K: ArrayLike, T_cam_frame: ArrayLike) -> Array:
    """Perspective-projection matrix ``M = Omega @ T_cam_frame`` (3x4), eq. (2) and (16).

    With ``T_cam_frame = T_cam_obj`` this is the paper's M_o (eq. 2); with
    ``T_cam_frame = T_cam_world`` (world = robot base) it is M (eq. 16).
    """
    return omega(K) @ np.asarray(T_cam_frame, dtype=float)


def split_projection(M: ArrayLike) -> tuple[Array, Array]:
    """Split M into ``m12^T`` (2x4) and ``m3^T`` (4,), eq. (2) and (16)."""
    M = np.asarray(M, dtype=float)
    return M[:2, :], M[2, :]


def depth(M: ArrayLike, X: ArrayLike) -> Array:
    """Depth ``z = m3^T X`` (m) of ``(N, 3)`` points in M's frame, eq. (7), (15), (21)."""
    M = np.asarray(M, dtype=float)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    return X @ M[2, :3] + M[2, 3]


def project(M: ArrayLike, X: ArrayLike, *, z_min: float = 1e-6, on_behind: str = "raise") -> tuple[Array, Array]:
    """Project ``(N, 3)`` points with M: returns image points ``(N, 2)`` px and depths ``(N,)`` m.

    Eq. (6)-(7) / (14)-(15): ``y = m12^T X / (m3^T X)``. Points with depth ``<= z_min`` are
    not silently projected: with ``on_behind="raise"`` (default) :class:`PointsBehindCamera`
    names them; with ``on_behind="nan"`` their image points are NaN (their depth is still
    returned so the caller can tell why).
    """
    M = np.asarray(M, dtype=float)
    X = np.atleast_2d(np.asarray(X, dtype=float))
    if X.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {X.shape}")
    z = X @ M[2, :3] + M[2, 3]
    uv_h = X @ M[:2, :3].T + M[:2, 3]
    behind = z <= z_min
    if np.any(behind):
        if on_behind == "raise":
            idx = np.flatnonzero(behind)
            raise PointsBehindCamera(idx, z[idx])
        if on_behind != "nan":
            raise ValueError(f"on_behind must be 'raise' or 'nan', got {on_behind!r}")
        z_safe = np.where(behind, 1.0, z)
        uv = uv_h / z_safe[:, None]
        uv[behind] = np.nan
        return uv, z
    return uv_h / z[:, None], z


def interaction_matrix(M: ArrayLike, y: ArrayLike) -> Array:
    """Depth-independent matrices ``D_i = m12^T - y_i m3^T`` (first three columns), eq. (20).

    ``y`` is ``(N, 2)`` image points (px); returns ``(N, 2, 3)`` in px per (m of the frame of M).
    """
    M = np.asarray(M, dtype=float)
    y = np.atleast_2d(np.asarray(y, dtype=float))
    return M[None, :2, :3] - y[:, :, None] * M[None, 2:3, :3]


def image_velocity(M: ArrayLike, X: ArrayLike, X_dot: ArrayLike) -> Array:
    """Image velocities ``(N, 2)`` px/s of points ``X`` moving with ``X_dot`` (m/s), eq. (20)."""
    y, z = project(M, X)
    D = interaction_matrix(M, y)
    return np.einsum("nij,nj->ni", D, np.atleast_2d(X_dot)) / z[:, None]


def distort_normalized(xy: ArrayLike, dist: ArrayLike) -> Array:
    """OpenCV's lens model on normalized image points ``(N, 2)`` (x/z, y/z): with
    ``r^2 = x^2 + y^2`` and ``dist = (k1, k2, p1, p2, k3)``::

        x' = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
        y' = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    """
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    k1, k2, p1, p2, k3 = (float(v) for v in np.asarray(dist, dtype=float).ravel()[:5])
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return np.column_stack(
        [x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y]
    )


def lens_limit(dist: ArrayLike) -> float:
    """The normalized radius at which the radial model stops growing (inf if it grows to
    r = 10): beyond it, ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` would fold the scene back onto
    itself, and no real lens images such rays (they are outside its field of view)."""
    k1, k2, _, _, k3 = (float(v) for v in np.asarray(dist, dtype=float).ravel()[:5])
    return _lens_limit(k1, k2, k3)


@lru_cache(maxsize=64)
def _lens_limit(k1: float, k2: float, k3: float) -> float:
    r2 = np.linspace(0.0, 10.0, 20001) ** 2
    slope = 1.0 + r2 * (3 * k1 + r2 * (5 * k2 + r2 * 7 * k3))
    bad = np.flatnonzero(slope <= 0.0)
    return float(np.sqrt(r2[bad[0]])) if len(bad) else float("inf")


def lens_folds(dist: ArrayLike, r: ArrayLike) -> NDArray[np.bool_]:
    """Whether normalized radii ``r`` lie at or beyond :func:`lens_limit`."""
    return np.asarray(r, dtype=float) >= lens_limit(dist)


def _no_distortion() -> Array:
    return np.zeros(5)


@dataclass(frozen=True)
class Camera:
    """A calibrated camera fixed in the world: a pinhole and, optionally, a lens.

    Attributes:
        K: 3x3 intrinsic matrix (px).
        T_world_cam: 4x4 pose of the camera frame in the world (robot base) frame.
        width, height: image size (px).
        dist: the lens's distortion ``(k1, k2, p1, p2, k3)`` (OpenCV's model,
            :func:`distort_normalized`); zeros: none.
    """

    K: Array
    T_world_cam: Array
    width: int
    height: int
    dist: Array = field(default_factory=_no_distortion)

    @property
    def has_distortion(self) -> bool:
        """Whether the lens bends the image at all."""
        return bool(np.any(np.asarray(self.dist, dtype=float) != 0.0))

    def normalized(self, uv: ArrayLike) -> Array:
        """Image points ``(N, 2)`` px in normalized coordinates (x/z, y/z) through K."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        K = self.K
        return np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])

    def distort(self, uv: ArrayLike) -> Array:
        """Ideal (pinhole) image points ``(N, 2)`` px to where the lens puts them (raw px)."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        if not self.has_distortion:
            return uv.copy()
        K = self.K
        xd = distort_normalized(self.normalized(uv), self.dist)
        return np.column_stack([xd[:, 0] * K[0, 0] + K[0, 2], xd[:, 1] * K[1, 1] + K[1, 2]])

    def undistort(self, uv: ArrayLike) -> Array:
        """Raw image points ``(N, 2)`` px (as detected) to ideal pinhole points (px), by
        ``cv2.undistortPoints`` iterated to 1e-10 in normalized units; NaN rows stay NaN."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        if not self.has_distortion or len(uv) == 0:
            return uv.copy()
        out = np.full_like(uv, np.nan)
        ok = np.all(np.isfinite(uv), axis=1)
        if ok.any():
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
            src = np.ascontiguousarray(uv[ok].reshape(-1, 1, 2))
            dst = cv2.undistortPoints(src, self.K, np.asarray(self.dist, float), R=None, P=self.K, criteria=crit)
            out[ok] = np.asarray(dst, dtype=float).reshape(-1, 2)
        return out

    @property
    def T_cam_world(self) -> Array:
        """Pose of the world in the camera frame (extrinsics)."""
        return inv_T(self.T_world_cam)

    @property
    def Omega(self) -> Array:
        """The paper's 3x4 intrinsic matrix [K | 0]."""
        return omega(self.K)

    def M(self, T_world_frame: ArrayLike | None = None) -> Array:
        """Projection matrix for points in a frame posed at ``T_world_frame`` (eq. 2, 16).

        With no argument the frame is the world (robot base): the paper's M of eq. (16).
        """
        T = self.T_cam_world
        if T_world_frame is not None:
            T = T @ np.asarray(T_world_frame, dtype=float)
        return projection_matrix(self.K, T)

    def project(self, X_world: ArrayLike, **kw) -> tuple[Array, Array]:
        """Project world points: ``(N, 2)`` px and depths ``(N,)`` m. See :func:`project`."""
        return project(self.M(), X_world, **kw)

    def in_image(self, uv: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """Which ``(N, 2)`` ideal (pinhole) image points fall inside the image, ``margin`` px
        from the border, once the lens has moved them; rays beyond where the lens folds
        (:func:`lens_folds`) are outside."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        fold = np.zeros(len(uv), dtype=bool)
        if self.has_distortion:
            fold = lens_folds(self.dist, np.linalg.norm(self.normalized(uv), axis=1))
            uv = self.distort(uv)
        return (
            ~fold
            & (uv[:, 0] >= -0.5 + margin)
            & (uv[:, 0] <= self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin)
            & (uv[:, 1] <= self.height - 0.5 - margin)
        )
