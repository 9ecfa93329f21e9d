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

from viscut.camera import project

Array = NDArray[np.float64]

__all__ = ["plan_pose"]


def _rotvec(w: Array) -> Array:
    """Rodrigues: the rotation matrix of the rotation vector w (3,)."""
    a = float(np.sqrt(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if a < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(a) / a) * K + ((1.0 - np.cos(a)) / (a * a)) * (K @ K)


def _markers_image(M: Array, markers_knife: Array, T: Array) -> Array:
    return project(M, markers_knife @ T[:3, :3].T + T[:3, 3])[0].ravel()


def plan_pose(
    M: ArrayLike, markers_knife: ArrayLike, y_d: ArrayLike, T_guess: ArrayLike, tol: float = 1e-10, iters: int = 20
) -> Array | None:
    """The knife pose (4x4, the frame of ``M``'s world) whose three markers ``markers_knife``
    (3, 3, knife frame) project through the 3x4 camera matrix ``M`` to ``y_d`` (6,).

    Gauss-Newton on the pose (translation, and a rotation vector applied on the left) from
    ``T_guess`` (the knife's actual pose: the plan is near it while the knife tracks it),
    with a central-difference Jacobian. Six image coordinates fix the six pose parameters.
    Returns None when ``y_d`` is not finite or the iteration does not converge to ``tol``
    (m, rad) in ``iters`` steps.
    """
    M = np.asarray(M, dtype=float)
    X = np.asarray(markers_knife, dtype=float)
    y = np.asarray(y_d, dtype=float).ravel()
    if y.shape != (6,) or not np.all(np.isfinite(y)):
        return None
    T = np.array(T_guess, dtype=float)
    h = 1e-7

    def moved(T0: Array, d: Array) -> Array:
        T1 = T0.copy()
        T1[:3, :3] = _rotvec(d[3:]) @ T0[:3, :3]
        T1[:3, 3] = T0[:3, 3] + d[:3]
        return T1

    for _ in range(iters):
        r = _markers_image(M, X, T) - y
        J = np.empty((6, 6))
        for c in range(6):
            e = np.zeros(6)
            e[c] = h
            J[:, c] = (_markers_image(M, X, moved(T, e)) - _markers_image(M, X, moved(T, -e))) / (2 * h)
        try:
            d = -np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(d)):
            return None
        T = moved(T, d)
        if np.abs(d).max() <= tol:
            return T
    return None
