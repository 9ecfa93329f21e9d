"""The cut's error budget: how much of the cut's error the plan made and how much the knife's
tracking of it added (records only; the controller never sees any of it).

The controller plans in the image: y_d (6,), the knife markers' desired image positions. The
plan's meaning in 3D is the knife pose whose markers the true camera would show at y_d
(:func:`plan_pose`): had the knife been there, the cut would be where that pose's cutting
point X_R* falls in the material. So at each cut measurement, in material coordinates:

* **plan error**: X_R* pulled back through the plant's deformed mesh, its depth below the
  rest top minus the desired depth, and its signed distance from the path. It holds what the
  prediction (the model's deformed path), the calibration (the plan's projection through the
  believed camera, the object's believed place) and the planner's own lag put into the plan.
* **tracking error**: the cut's measured error minus the plan's: what the knife added by not
  being at its plan (image tracking, the arm's dynamics, the object's push on the blade),
  with ``|X_R - X_R*|`` in 3D beside it.
* **blade offset** (:func:`viscut.plant.measure.kerf_offset`): the depth at which the
  material parts, from the severed springs' (or removed elements') crossing points near the
  knife, minus X_R's own depth. The measured cut
  follows X_R; the material may part above or below it (the blade's contact radius, the
  mesh's spacing).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


Array = NDArray[np.float64]

__all__ = ["plan_pose"]


def _rotvec(w: Array) -> Array:
    """Rodrigues: the rotation matrix of the rotation vector w (3,)."""
    a = float(np.sqrt(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if a < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(a) / a) * K + ((1.0 - np.cos(a)) / (a * a)) * (K @ K)


def _image_and_jacobian(M: Array, markers_knife: Array, T: Array) -> tuple[Array, Array]:
    """The markers' image (6,) at the knife pose ``T`` and its Jacobian (6, 6) in the pose's
    increment ``(dt, dw)``: translation ``dt`` and a rotation vector ``dw`` applied on the
    left (``R <- exp(dw) R``, ``t <- t + dt``), so that ``dp/dt = I`` and ``dp/dw = -[R X]_x``
    for each marker ``p = R X + t``; through eq. (6)-(7), ``dy/dp = (m12 - y m3) / z``."""
    RX = markers_knife @ T[:3, :3].T
    p = RX + T[:3, 3]
    z = p @ M[2, :3] + M[2, 3]
    y = (p @ M[:2, :3].T + M[:2, 3]) / z[:, None]
    J = np.empty((6, 6))
    if np.any(z <= 1e-6):  # a marker on or behind the camera's plane: no pose to plan
        J.fill(np.nan)
        return y.ravel(), J
    for i in range(3):
        D = (M[:2, :3] - np.outer(y[i], M[2, :3])) / z[i]  # dy_i/dp_i (2, 3), eq. (20) over z
        a = RX[i]
        skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        J[2 * i : 2 * i + 2, :3] = D
        J[2 * i : 2 * i + 2, 3:] = -D @ skew
    return y.ravel(), J


def plan_pose(
    M: ArrayLike, markers_knife: ArrayLike, y_d: ArrayLike, T_guess: ArrayLike, tol: float = 1e-10, iters: int = 20
) -> Array | None:
    """The knife pose (4x4, the frame of ``M``'s world) whose three markers ``markers_knife``
    (3, 3, knife frame) project through the 3x4 camera matrix ``M`` to ``y_d`` (6,).

    Gauss-Newton on the pose (translation, and a rotation vector applied on the left) from
    ``T_guess`` (the knife's actual pose: the plan is near it while the knife tracks it),
    with the analytic Jacobian of eq. (6)-(7). Six image coordinates fix the six pose
    parameters. Returns None when ``y_d`` is not finite, a marker is not in front of the
    camera, or the iteration does not converge to ``tol`` (m, rad) in ``iters`` steps.
    """
    M = np.asarray(M, dtype=float)
    X = np.asarray(markers_knife, dtype=float)
    y = np.asarray(y_d, dtype=float).ravel()
    if y.shape != (6,) or not np.all(np.isfinite(y)):
        return None
    T = np.array(T_guess, dtype=float)
    for _ in range(iters):
        y_T, J = _image_and_jacobian(M, X, T)
        if not np.all(np.isfinite(J)):
            return None
        try:
            d = -np.linalg.solve(J, y_T - y)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(d)):
            return None
        T[:3, :3] = _rotvec(d[3:]) @ T[:3, :3]
        T[:3, 3] += d[:3]
        if np.abs(d).max() <= tol:
            return T
    return None
