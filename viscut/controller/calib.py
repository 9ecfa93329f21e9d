"""Pose and camera estimators from image correspondences (docs/design.md).

The block that lets vision correct what calibration gets wrong. It takes correspondences
(3D points in some frame, their image points) and returns poses and cameras with their
uncertainty; it imports nothing from ``sim``. Frames and units as everywhere in viscut:
``T_a_b`` is the pose of b in a, metres, radians, pixels (OpenCV's convention). The pose
estimators take ideal (undistorted) image points; the camera calibration takes raw ones and
can estimate the lens's radial distortion with the rest.

* :func:`estimate_object_pose`: T_cam_obj from the feature markers, whose positions in F_o
  are known from the design plus the predictor's deformation (the paper's M_o of eq. 2, now
  measured instead of calibrated). OpenCV's SQPnP (Terzakis and Lourakis, ECCV 2020) for the
  global solution, ``solvePnPRefineLM`` to polish it.
* :func:`refine_pose_with_prior`: the same pose, fused with a prior on its place on the table
  (and, optionally, the amount of the model's sag and measured heights).
* the camera and knife mount from the knife markers over a motion:
  :func:`viscut.controller.camera_arm.calibrate_camera_arm`.

Covariances are the Gauss-Newton ones, ``s^2 (J^T J)^-1`` with ``s`` the residual's RMS (at
least ``noise_px``), in the parameters' own units (rotation vectors in rad, translations in m).
Degenerate inputs (too few points, points nearly collinear, a motion that does not constrain
the camera) raise :class:`CalibrationError` with the reason instead of returning a wrong pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from viscut.geometry import inv_T, make_T

Array = NDArray[np.float64]

__all__ = [
    "CalibrationError",
    "PoseEstimate",
    "estimate_object_pose",
    "pose_error",
    "rvec_T",
    "refine_pose_with_prior",
]


class CalibrationError(ValueError):
    """A pose or camera cannot be estimated from these correspondences; the message says why."""


def rvec_T(rvec: ArrayLike, tvec: ArrayLike) -> Array:
    """4x4 transform from an OpenCV rotation vector (rad) and translation (m)."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))
    return make_T(R, np.asarray(tvec, dtype=float).ravel())


def _T_rvec(T: Array) -> tuple[Array, Array]:
    r, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    return np.asarray(r, dtype=float).ravel(), T[:3, 3].copy()


def pose_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """(position error m, rotation error rad) between two 4x4 poses of the same frame."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    dR = T_est[:3, :3].T @ T_true[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), ang


def _check_spread(pts: Array, what: str, min_ratio: float = 0.05) -> Array:
    """Refuse nearly collinear points; returns the singular values of the centred cloud."""
    c = pts - pts.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    if s[0] <= 1e-9 or s[1] < min_ratio * s[0]:
        raise CalibrationError(
            f"{what}: the points are nearly collinear (spread ratio {s[1] / max(s[0], 1e-300):.3f} "
            f"< {min_ratio}); their pose is not determined"
        )
    return s


def _cov(J: Array, r: Array, n_params: int, noise_px: float) -> Array:
    dof = max(len(r) - n_params, 1)
    s2 = max(float(r @ r) / dof, noise_px**2)
    JTJ = J.T @ J
    try:
        return s2 * np.linalg.inv(JTJ)
    except np.linalg.LinAlgError:
        return np.full((n_params, n_params), np.inf)


@dataclass(frozen=True)
class PoseEstimate:
    """T_cam_obj with its residual and covariance (6x6 over rotation vector rad, translation m)."""

    T_cam_obj: Array
    rms_px: float
    n_points: int
    cov: Array
    #: :func:`refine_pose_with_prior` with a ``shape`` displacement: its estimated amount
    #: (0 when not estimated), the posterior standard deviation, and the standard deviation
    #: the image alone gives it with the object's height known (whether the image resolves it)
    shape: float = 0.0
    shape_sd: float = float("inf")
    shape_sd_image: float = float("inf")

    @property
    def sd_position(self) -> float:
        """Largest standard deviation of the position (m), along its weakest direction."""
        return float(np.sqrt(max(np.linalg.eigvalsh(self.cov[3:, 3:]).max(), 0.0)))

    @property
    def sd_rotation(self) -> float:
        """Largest standard deviation of the rotation (rad)."""
        return float(np.sqrt(max(np.linalg.eigvalsh(self.cov[:3, :3]).max(), 0.0)))


def estimate_object_pose(
    K: ArrayLike,
    pts_obj: ArrayLike,
    uv: ArrayLike,
    T_guess: ArrayLike | None = None,
    min_points: int = 4,
    noise_px: float = 0.3,
) -> PoseEstimate:
    """Pose of a frame in the camera, T_cam_obj, from (n, 3) points in that frame and their (n, 2)
    image points (rows with a NaN are ignored). Eq. (2): ``uv ~ K [R t] X``.

    Several frames of a static object may be stacked (the same points repeated). Without
    ``T_guess`` the global SQPnP solution is taken; with it, the iterative solver starts there.
    Raises :class:`CalibrationError` with fewer than ``min_points`` distinct points or nearly
    collinear ones.
    """
    K = np.asarray(K, dtype=float)
    X = np.asarray(pts_obj, dtype=float).reshape(-1, 3)
    y = np.asarray(uv, dtype=float).reshape(-1, 2)
    if len(X) != len(y):
        raise ValueError(f"pts_obj and uv must have the same length, got {len(X)} and {len(y)}")
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(y), axis=1)
    X, y = X[ok], y[ok]
    distinct = np.unique(np.round(X, 5), axis=0) if len(X) else X
    if len(distinct) < min_points:
        raise CalibrationError(f"object pose: {len(distinct)} visible marker(s), need at least {min_points}")
    _check_spread(distinct, "object pose")
    Xc, yc = np.ascontiguousarray(X), np.ascontiguousarray(y)
    cands = []
    ok_, r, t = cv2.solvePnP(Xc, yc, K, None, flags=cv2.SOLVEPNP_SQPNP)
    if ok_:
        cands.append((r, t))
    if T_guess is not None:
        r0, t0 = _T_rvec(np.asarray(T_guess, dtype=float))
        ok_, r, t = cv2.solvePnP(
            Xc,
            yc,
            K,
            None,
            r0.reshape(3, 1).copy(),
            t0.reshape(3, 1).copy(),
            useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        if ok_:
            cands.append((r, t))
    sols = []
    for r, t in cands:
        r, t = cv2.solvePnPRefineLM(Xc, yc, K, None, r, t)
        T = rvec_T(r, t)
        if np.any((Xc @ T[:3, :3].T + T[:3, 3])[:, 2] <= 0):
            continue
        proj, jac = cv2.projectPoints(Xc, r, t, K, None)
        res = (proj.reshape(-1, 2) - yc).ravel()
        sols.append((float(np.sqrt(np.mean(res**2))), T, res, jac))
    if not sols:
        raise CalibrationError("object pose: PnP found no solution in front of the camera")
    sols.sort(key=lambda x: x[0])
    if T_guess is not None and len(sols) > 1 and sols[1][0] < 2.0 * sols[0][0] + noise_px:
        # nearly planar markers have two poses that fit about as well (a flip): the guess decides
        sols.sort(key=lambda x: pose_error(x[1], T_guess)[1])
    _, T, res, jac = sols[0]
    cov = _cov(jac[:, :6], res, 6, noise_px)
    return PoseEstimate(T, float(np.sqrt(np.mean(res**2))), int(len(distinct)), cov)


#: px: the marker detector's centroid error on a plain background (``viscut bench vision``:
#: about 0.08 px RMS at image noise sigma 5), the least image noise :func:`refine_pose_with_prior`
#: assumes when it says how well the image resolves a shape
SHAPE_NOISE_FLOOR_PX = 0.08


def refine_pose_with_prior(
    K: ArrayLike,
    T_cam_world: ArrayLike,
    pts_obj: ArrayLike,
    uv: ArrayLike,
    T_world_prior: ArrayLike,
    sd: ArrayLike,
    T_cam_start: ArrayLike | None = None,
    noise_px: float = 0.3,
    shape: ArrayLike | None = None,
    shape_sd: float = 10.0,
    touch: Sequence[tuple] | None = None,
) -> PoseEstimate:
    """Maximum a posteriori pose of an object from its image points and a prior on its pose in
    the world (robot base) frame.

    The pose is ``T_world_obj = [exp([w]x) R_p, p_p + d]`` about the prior (R_p, p_p), with
    ``delta = (d, w)`` (world axes: m, rad) ~ N(0, diag(sd^2)); ``sd`` (6,) holds the
    standard deviations of x, y, z, roll, pitch, yaw, ``inf`` for a direction the prior
    says nothing about. The cost is ``|reprojection / noise_px|^2 + |delta / sd|^2``
    (Gauss-Newton, scipy's least_squares), started from ``T_cam_start`` (e.g. a PnP solution).

    Why: the feature markers of a sponge are nearly coplanar and seen obliquely, so moving
    them along the surface normal looks almost like sliding them sideways. A marker model that
    is slightly wrong (a real material is never exactly the controller's model) then moves the
    PnP pose sideways by millimetres (measured on the FEM plant: 1.0 mm sideways and 1.3 mm up
    for marker positions 0.1-0.4 mm off). An object lying on the robot's table has a height
    and tilt known far better than that; the prior says so and the image fixes the rest.
    Returns a :class:`PoseEstimate` (T_cam_obj; covariance over the camera-frame rotation
    vector and translation, from the posterior).

    ``shape`` (n, 3), optional: a displacement of the points (object frame) whose amount
    ``a`` is estimated with the pose, the points being ``pts_obj + a * shape``, with a
    prior ``a ~ N(0, shape_sd^2)``. With the model's sag under gravity as ``shape``, ``1 + a``
    scales the sag ratio m/k (eq. 8 at equilibrium: the sag is proportional to it): a
    uniform sag and a lower object look alike to one camera, and the prior on the object's
    height is what tells them apart. ``shape_sd_image`` is the amount's standard deviation
    with the height held at the prior's (the image's own resolution of the shape).

    ``touch``, optional: a list of ``(p, d, z, sd)``, each a point of the object (``p`` (3,),
    object frame, moving by ``d`` (3,) per unit of the shape's amount) whose height in the
    world was measured as ``z`` (m) with standard deviation ``sd`` (a probing touch,
    :mod:`viscut.controller.probe`). It pins the top's height, which the image alone confuses with a
    slide along the line of sight.
    """
    T_cw = np.asarray(T_cam_world, dtype=float)
    X = np.asarray(pts_obj, dtype=float).reshape(-1, 3)
    y = np.asarray(uv, dtype=float).reshape(-1, 2)
    ok = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(y), axis=1)
    D = None if shape is None else np.asarray(shape, dtype=float).reshape(-1, 3)[ok]
    X, y = np.ascontiguousarray(X[ok]), y[ok]
    if len(X) < 3:
        raise CalibrationError(f"object pose: {len(X)} visible marker point(s), need at least 3")
    if D is not None and not shape_sd > 0:
        raise ValueError(f"shape_sd must be > 0, got {shape_sd}")
    pb = _PosePrior(np.asarray(K, dtype=float), T_cw, X, y, D, np.asarray(T_world_prior, dtype=float), sd, shape_sd)
    pb.add_touches(touch or [])
    d0 = pb.start(T_cam_start)
    sol = least_squares(pb.residual, d0, method="lm", x_scale=pb.scale, args=(noise_px,))
    return pb.estimate(sol, noise_px)


class _PosePrior:
    """The MAP least squares of :func:`refine_pose_with_prior`: the pose as ``delta`` about the
    prior (and the shape's amount), its residual, start and posterior."""

    def __init__(self, K: Array, T_cw: Array, X: Array, y: Array, D: Array | None, Tp: Array, sd, shape_sd: float):
        self.K, self.T_cw, self.X, self.y, self.D, self.Tp = K, T_cw, X, y, D, Tp
        sd = np.asarray(sd, dtype=float)
        w_prior = np.where(np.isfinite(sd) & (sd > 0), 1.0 / np.where(sd > 0, sd, 1.0), 0.0)
        w_prior = np.where(sd == 0, 1e9, w_prior)
        self.n_par = 6
        if D is not None:
            w_prior = np.append(w_prior, 1.0 / shape_sd)
            self.n_par = 7
        self.w_prior = w_prior
        self.scale = np.array([1e-3] * 3 + [1e-2] * 3 + [0.1] * (self.n_par - 6))
        self.touches: list[tuple[Array, Array, float, float]] = []

    def add_touches(self, touch: Sequence[tuple]) -> None:
        for p_, d_, z_, s_ in touch:
            self.touches.append((np.asarray(p_, dtype=float), np.asarray(d_, dtype=float), float(z_), float(s_)))
        for _, _, _, s_ in self.touches:
            if not s_ > 0:
                raise ValueError(f"touch: its standard deviation must be > 0, got {s_}")

    def T_of(self, delta: Array) -> Array:
        Tp = self.Tp
        R = cv2.Rodrigues(delta[3:6].reshape(3, 1))[0] @ Tp[:3, :3]
        return make_T(R, Tp[:3, 3] + delta[:3])

    def residual(self, delta: Array, noise_px: float) -> Array:
        """Reprojection errors over ``noise_px``, the prior's rows, the touches' heights."""
        D = self.D
        Two = self.T_of(delta)
        T = self.T_cw @ Two
        r, t = _T_rvec(T)
        P = self.X if D is None else np.ascontiguousarray(self.X + delta[6] * D)
        proj = cv2.projectPoints(P, r, t, self.K, None)[0].reshape(-1, 2)
        out = [((proj - self.y) / noise_px).ravel(), self.w_prior * delta]
        for tp, td, tz, tsd in self.touches:
            pt = tp + (delta[6] * td if D is not None else 0.0)
            out.append([(float(Two[2, :3] @ pt + Two[2, 3]) - tz) / tsd])
        return np.concatenate(out)

    def start(self, T_cam_start: ArrayLike | None) -> Array:
        d0 = np.zeros(self.n_par)
        Tp = self.Tp
        if T_cam_start is not None:
            Ts = inv_T(self.T_cw) @ np.asarray(T_cam_start, dtype=float)
            d0[:3] = Ts[:3, 3] - Tp[:3, 3]
            d0[3:6] = cv2.Rodrigues(Ts[:3, :3] @ Tp[:3, :3].T)[0].ravel()
        # a start at the prior up to round-off (1e-17) would make MINPACK's first trust region
        # that small (it is proportional to |x / scale|), and the fit would end where it began
        d0[np.abs(d0) < 1e-9 * self.scale] = 0.0
        return d0

    def estimate(self, sol, noise_px: float) -> PoseEstimate:
        """The pose and its posterior covariance, mapped to the camera frame's (rotation
        vector, translation); with a shape, its amount, sd, and the image's own resolution of
        it."""
        T_cw, X, n_par = self.T_cw, self.X, self.n_par
        T_cam = T_cw @ self.T_of(sol.x)
        res_px = sol.fun[: 2 * len(X)] * noise_px
        info = sol.jac.T @ sol.jac
        try:
            C = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            C = np.full((n_par, n_par), np.inf)
        R_cw = T_cw[:3, :3]
        A = np.zeros((6, 6))
        A[:3, 3:] = R_cw  # rotation: world rotation vector -> camera frame
        A[3:, :3] = R_cw  # translation (approximately; rotation about the prior's origin neglected)
        cov = A @ C[:6, :6] @ A.T
        distinct = np.unique(np.round(X, 5), axis=0)
        rms = float(np.sqrt(np.mean(res_px**2)))
        if self.D is None:
            return PoseEstimate(T_cam, rms, int(len(distinct)), cov)
        # the image's own resolution of the shape: its information with the height held (the
        # height's row and column out) and without the shape's own prior, for image points as
        # noisy as the residual says (at least ``SHAPE_NOISE_FLOOR_PX``) rather than the
        # cost's nominal ``noise_px``
        keep = [0, 1, 3, 4, 5, 6]
        I_img = info[np.ix_(keep, keep)].copy()
        I_img[-1, -1] -= self.w_prior[6] ** 2
        try:
            s_img = max(rms, SHAPE_NOISE_FLOOR_PX) / noise_px
            # the prior rows of x, y, yaw are zero; roll and pitch keep theirs (the table's tilt)
            sd_img = float(np.sqrt(max(np.linalg.inv(I_img)[-1, -1], 0.0))) * s_img
        except np.linalg.LinAlgError:
            sd_img = float("inf")
        shape_sd = float(np.sqrt(max(C[6, 6], 0.0)))
        return PoseEstimate(T_cam, rms, int(len(distinct)), cov, float(sol.x[6]), shape_sd, sd_img)
