"""Pinhole camera: intrinsics Omega, projection matrices, and the depth-independent
interaction matrix of the paper (eq. 2, 6-7, 14-16, 20-21).

Image coordinates are pixels with u to the right and v down, origin at the centre of the
top-left pixel (OpenCV's convention). Camera axes follow OpenCV: x right, y down, z forward.
No lens distortion is modelled; a real camera's images should be undistorted first
(``cv2.undistortPoints``) before their points are handed to viscut.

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

from dataclasses import dataclass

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


@dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera fixed in the world.

    Attributes:
        K: 3x3 intrinsic matrix (px).
        T_world_cam: 4x4 pose of the camera frame in the world (robot base) frame.
        width, height: image size (px).
    """

    K: Array
    T_world_cam: Array
    width: int
    height: int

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
        """Which ``(N, 2)`` image points fall inside the image, ``margin`` px from the border."""
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        return (
            (uv[:, 0] >= -0.5 + margin)
            & (uv[:, 0] <= self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin)
            & (uv[:, 1] <= self.height - 0.5 - margin)
        )
