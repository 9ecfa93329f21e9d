"""Rigid transforms with the ``T_a_b`` convention of docs/design.md.

``T_a_b`` is the 4x4 homogeneous pose of frame *b* expressed in frame *a*, so that
``p_a = T_a_b @ p_b`` for homogeneous points, or ``p_a = transform_points(T_a_b, p_b)``
for ``(N, 3)`` arrays. Rotations are built with :mod:`scipy.spatial.transform`, which
already does this well; this module only fixes conventions and shapes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

__all__ = [
    "make_T",
    "inv_T",
    "compose",
    "transform_points",
    "transform_vectors",
    "rot_rpy",
    "rot_axis_angle",
    "look_at",
    "rpy_of",
    "is_rotation",
    "cross",
]

Array = NDArray[np.float64]


def make_T(R: ArrayLike | None = None, p: ArrayLike | None = None) -> Array:
    """Homogeneous transform from a 3x3 rotation ``R`` and a translation ``p`` (m)."""
    T = np.eye(4)
    if R is not None:
        R = np.asarray(R, dtype=float)
        if R.shape != (3, 3):
            raise ValueError(f"R must have shape (3, 3), got {R.shape}")
        T[:3, :3] = R
    if p is not None:
        p = np.asarray(p, dtype=float)
        if p.shape != (3,):
            raise ValueError(f"p must have shape (3,), got {p.shape}")
        T[:3, 3] = p
    return T


def inv_T(T_a_b: ArrayLike) -> Array:
    """Inverse of a rigid transform: returns ``T_b_a`` (uses R^T, not a general inverse)."""
    T_a_b = np.asarray(T_a_b, dtype=float)
    R = T_a_b[:3, :3]
    p = T_a_b[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ p
    return out


def compose(*Ts: ArrayLike) -> Array:
    """Chain transforms left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> Array:
    """Map ``(N, 3)`` points (or one ``(3,)`` point) from frame b to frame a."""
    T_a_b = np.asarray(T_a_b, dtype=float)
    p_b = np.asarray(p_b, dtype=float)
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def transform_vectors(T_a_b: ArrayLike, v_b: ArrayLike) -> Array:
    """Rotate ``(N, 3)`` free vectors (directions, velocities) from frame b to frame a."""
    T_a_b = np.asarray(T_a_b, dtype=float)
    return np.asarray(v_b, dtype=float) @ T_a_b[:3, :3].T


def rot_rpy(roll: float, pitch: float, yaw: float) -> Array:
    """Rotation from roll-pitch-yaw (rad), URDF convention: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()


def rpy_of(R: ArrayLike) -> Array:
    """Roll-pitch-yaw (rad) of a rotation matrix, inverse of :func:`rot_rpy`."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_euler("xyz")


def rot_axis_angle(axis: ArrayLike, angle: float) -> Array:
    """Rotation of ``angle`` rad about the (not necessarily unit) ``axis``."""
    axis = np.asarray(axis, dtype=float)
    n = np.linalg.norm(axis)
    if n == 0.0:
        raise ValueError("axis must be non-zero")
    return Rotation.from_rotvec(axis / n * angle).as_matrix()


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    """Pose ``T_world_cam`` of a camera at ``eye`` looking at ``target``.

    Camera axes follow OpenCV: x to the right of the image, y down, z along the optical
    axis (towards the scene). ``up`` is the world direction that should appear upwards in
    the image; it must not be parallel to the viewing direction.
    """
    eye = np.asarray(eye, dtype=float)
    target = np.asarray(target, dtype=float)
    up = np.asarray(up, dtype=float)
    m = float(np.max(np.abs(up))) if up.size else 0.0
    if m == 0.0 or not np.isfinite(m):
        raise ValueError("camera up vector must be a finite, nonzero direction")
    up = up / m  # a direction: its scale must not matter (1e300 overflowed the cross product's norm)
    z = target - eye
    nz = np.linalg.norm(z)
    if nz == 0.0:
        raise ValueError("camera position and look-at target coincide")
    z /= nz
    x = np.cross(z, up)
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("camera up vector is parallel to the viewing direction")
    x /= nx
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), eye)


def cross(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cross product of (..., 3) arrays; ~20x faster than ``np.cross`` for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def is_rotation(R: ArrayLike, tol: float = 1e-9) -> bool:
    """True if ``R`` is orthonormal and right-handed to ``tol``."""
    R = np.asarray(R, dtype=float)
    return bool(R.shape == (3, 3) and np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)
