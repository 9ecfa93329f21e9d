"""The model corrected from what the camera sees during the cut: a Gaussian-process estimate
of the predictor's error field from the feature markers' image residuals.

The predictor (:mod:`viscut.controller.predict`) is a homogeneous spring model; the object is
not (its springs vary from node to node, its law is not the model's), so its deformed shape is
off the model's by a field that is smooth over the object and changes as the knife moves. The
feature markers sample that field: each frame, marker i seen at ``uv_i`` where the model
predicts ``f_i`` (F_o) gives the residual ``r_i = uv_i - y(f_i)`` (2,) px, which is, to first
order, ``G_i delta(x_i)`` with ``G_i = (m12 - y_i m3) / z_i`` (the depth-independent matrix of
eq. 20 over the depth) and ``delta(x_i)`` the error at the marker's material point ``x_i``.

The error field has a Gaussian-process prior, independent per axis, with the squared
exponential covariance ``sd^2 exp(-|x - x'|^2 / (2 length^2))`` over material (rest)
coordinates. Its posterior mean given one frame's residuals (noise ``sigma_px`` per image
coordinate) is, at any material points X,

    delta(X) = K(X, x) G^T (G K(x, x) G^T + sigma^2 I)^-1 r

which the plan adds to the predicted path across it (:meth:`FeatureCorrection.across_path`),
and the front end to the predicted features.
Where no marker constrains it (along the camera's line of sight, or far from every marker)
the mean goes to zero: the model's own prediction. Each frame's estimate is made from that
frame's residuals against the model alone, so the correction cannot drift on itself; it holds
its last value through a frame with fewer than ``MIN_SEEN`` markers seen.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["FeatureCorrection", "MIN_SEEN"]

#: the fewest markers seen in a frame for its residuals to update the correction
MIN_SEEN = 2
#: a marker's residual is used when its normalised innovation (chi-square, 2 dof) is at most
#: this: a false rejection rate of 0.3 % (3 sd)
GATE_CHI2 = 11.62


def _kernel(a: Array, b: Array, sd: float, length: float) -> Array:
    """(len(a), len(b)) the squared exponential covariance between material points."""
    d2 = np.sum((a[:, None, :] - b[None, :, :]) ** 2, axis=2)
    return sd * sd * np.exp(-0.5 * d2 / (length * length))


class FeatureCorrection:
    """The posterior mean of the model's error field (see the module docstring) at the feature
    markers' material points ``feat_rest`` (l, 3) and at the path's ``path_rest`` (k, 3), F_o,
    under a prior of ``sd`` (m) and correlation ``length`` (m)."""

    def __init__(self, feat_rest: ArrayLike, path_rest: ArrayLike, sd: float, length: float):
        if not sd > 0 or not length > 0:
            raise ValueError(f"the correction's sd and length must be > 0, got {sd}, {length}")
        self.sd, self.length = float(sd), float(length)
        xf = np.asarray(feat_rest, dtype=float)
        xp = np.asarray(path_rest, dtype=float)
        self._Kff = _kernel(xf, xf, self.sd, self.length)
        self._Kpf = _kernel(xp, xf, self.sd, self.length)
        self.at_features = np.zeros_like(xf)
        self.at_path = np.zeros_like(xp)
        #: the markers that made the last update, and its normalised innovation (chi-square
        #: with 2 per marker seen: how well the prior explains the residuals)
        self.seen = np.zeros(len(xf), bool)
        self.nis = float("nan")

    @classmethod
    def for_setup(cls, c) -> "FeatureCorrection | None":
        """The correction a controller setup ``c`` asks for (``planner.correction``), on its
        model's rest mesh; None for ``"none"``."""
        p = c.planner
        if p.correction != "features":
            return None
        rest = c.mesh.node_rest
        return cls(
            c.feat_embed.positions(c.mesh, rest),
            c.traj_embed.positions(c.mesh, rest),
            p.correction_sd,
            p.correction_length,
        )

    def across_path(self, normals: ArrayLike, tangents: ArrayLike) -> Array:
        """(k, 3) the correction at the path's points across the path only: its part along
        the cross product of the surface normals and the path tangents (k, 3). The depth stays the plan's
        own (:meth:`~viscut.controller.predict.DeformationPredictor.depth_scale`): one camera
        resolves least along its line of sight, which is mostly the depth here, and the
        plan's depth is what the cut is judged by."""
        a = np.cross(np.asarray(normals, dtype=float), np.asarray(tangents, dtype=float))
        a /= np.linalg.norm(a, axis=1, keepdims=True)  # across the path, in the surface
        return np.sum(self.at_path * a, axis=1, keepdims=True) * a

    def reset(self) -> None:
        """Back to the model's own prediction (a new anchoring of the predictor)."""
        self.at_features[:] = 0.0
        self.at_path[:] = 0.0
        self.seen[:] = False
        self.nis = float("nan")

    def update(self, M_o: ArrayLike, f_model: ArrayLike, uv: ArrayLike, vis: ArrayLike, sigma_px: float) -> bool:
        """One frame: the markers' model positions ``f_model`` (l, 3, F_o), their detections
        ``uv`` (l, 2) with visibility ``vis``, through the object frame's camera matrix ``M_o``
        (3, 4), with detection noise ``sigma_px``. Returns whether the correction changed."""
        M = np.asarray(M_o, dtype=float)
        f = np.asarray(f_model, dtype=float)
        uv = np.asarray(uv, dtype=float)
        z = f @ M[2, :3] + M[2, 3]
        ok = np.asarray(vis, bool) & np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(f), axis=1) & (z > 1e-6)
        idx = np.flatnonzero(ok)
        n = len(idx)
        if n < MIN_SEEN:
            return False
        y = (f[idx] @ M[:2, :3].T + M[:2, 3]) / z[idx, None]
        r2 = uv[idx] - y
        G2 = (M[None, :2, :3] - y[:, :, None] * M[None, 2, :3]) / z[idx, None, None]  # (n, 2, 3)
        # each marker's residual against its prior predictive covariance: a detection the
        # prior cannot explain (a centroid biased by the knife covering part of the disc) is
        # left out
        s2 = max(float(sigma_px), 1e-3) ** 2
        S_i = self.sd**2 * G2 @ G2.transpose(0, 2, 1) + s2 * np.eye(2)
        nis_i = np.einsum("ni,nij,nj->n", r2, np.linalg.inv(S_i), r2)
        keep = nis_i <= GATE_CHI2
        ok[idx[~keep]] = False
        idx, r2, G2 = idx[keep], r2[keep], G2[keep]
        n = len(idx)
        if n < MIN_SEEN:
            return False
        r = r2.ravel()
        G = np.zeros((2 * n, 3 * n))
        for j in range(n):
            G[2 * j : 2 * j + 2, 3 * j : 3 * j + 3] = G2[j]
        K = np.kron(self._Kff[np.ix_(idx, idx)], np.eye(3))
        S = G @ K @ G.T + s2 * np.eye(2 * n)
        try:
            alpha = np.linalg.solve(S, r)
        except np.linalg.LinAlgError:
            return False
        w = (G.T @ alpha).reshape(n, 3)  # K^-1-weighted error at the seen markers
        self.at_features = self._Kff[:, idx] @ w
        self.at_path = self._Kpf[:, idx] @ w
        self.seen = ok
        self.nis = float(r @ alpha)
        return True
