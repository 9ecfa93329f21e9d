"""The camera's intrinsics K and pose T_cam_world (eq. 16's M) and, optionally, the knife mount
T_flange_knife, from the knife markers seen in many frames with the arm's forward kinematics
giving their positions: a hand-eye problem with the markers as the target.

``cv2.calibrateCamera`` on the non-planar point cloud (one "view": every point is in the world
frame) gives the start; the joint refinement of camera and mount is a least-squares problem in
pixels (``scipy.optimize.least_squares``), with a weak prior on the mount at its believed value
so that it stays well posed when the motion rotates the knife little. The camera calibration
takes raw image points and can estimate the lens's radial distortion with the rest.
Covariances and degenerate inputs as in :mod:`viscut.controller.calib`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from viscut.camera import Camera, distort_normalized
from viscut.controller.calib import CalibrationError, _check_spread, _cov, _T_rvec, rvec_T
from viscut.geometry import inv_T

Array = NDArray[np.float64]

__all__ = ["CameraEstimate", "calibrate_camera_arm", "LENS_CHI2"]


@dataclass(frozen=True)
class CameraEstimate:
    """A camera calibrated against the arm.

    Attributes:
        K: 3x3 intrinsics (px).
        T_cam_world: 4x4 extrinsics (world = robot base).
        T_flange_knife: 4x4 knife mount, or None if it was not estimated.
        rms_px: reprojection RMS over all points (px).
        n_frames, n_points: data used: frames with at least one knife marker seen, and the
            marker observations in them.
        sd: standard deviations: ``position`` (m, camera centre, weakest direction),
            ``rotation`` (rad), ``focal`` (relative), ``principal`` (px), ``mount_position`` (m),
            ``mount_rotation`` (rad), ``k1`` and ``k2`` (1; 0 when not estimated).
        dist: the lens's distortion (k1, k2, p1, p2, k3): k1 and k2 estimated (when asked),
            the others as given.
        cov_pose: (6, 6) the covariance of ``T_cam_world``'s rotation vector and translation
            as fitted (the other parameters marginalised), for consistency checks (NEES).
    """

    K: Array
    T_cam_world: Array
    T_flange_knife: Array | None
    rms_px: float
    n_frames: int
    n_points: int
    sd: dict[str, float]
    dist: Array = field(default_factory=lambda: np.zeros(5))
    cov_pose: Array = field(default_factory=lambda: np.full((6, 6), np.inf))

    @property
    def T_world_cam(self) -> Array:
        return inv_T(self.T_cam_world)

    def camera(self, width: int, height: int) -> Camera:
        """The calibrated camera, lens included, for images of ``width`` x ``height`` px."""
        return Camera(self.K, self.T_world_cam, width, height, self.dist)


#: the likelihood-ratio statistic above which the data ask for the lens's coefficients (by
#: their count, 1 or 2): chi^2's 0.999 quantile
LENS_CHI2 = {1: 10.83, 2: 13.82}


def _max_sd(C: Array) -> float:
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (C + C.T)).max(), 0.0))) if np.all(np.isfinite(C)) else np.inf


def calibrate_camera_arm(
    T_world_flange: ArrayLike,
    markers_knife: ArrayLike,
    uv: ArrayLike,
    K0: ArrayLike,
    T_flange_knife0: ArrayLike,
    image_size: tuple[int, int],
    *,
    estimate_intrinsics: bool = True,
    estimate_mount: bool = True,
    mount_prior: tuple[float, float] = (0.005, 0.05),
    noise_px: float = 0.3,
    dist0: ArrayLike | None = None,
    lens_sd: tuple[float, float] = (0.0, 0.0),
) -> CameraEstimate:
    """Camera intrinsics and pose in the robot base (and the knife mount) from the knife markers.

    Args:
        T_world_flange: (F, 4, 4) flange poses from forward kinematics at each frame's capture.
        markers_knife: (m, 3) marker positions in the knife frame (design).
        uv: (F, m, 2) their detected (raw) image points (NaN where missing).
        K0: believed intrinsics (start; fx/fy ratio kept).
        T_flange_knife0: believed mount (start, and the centre of the prior).
        image_size: (width, height) px.
        estimate_intrinsics: also estimate f and the principal point (else K0 is kept).
        estimate_mount: jointly estimate the mount (hand-eye), with a Gaussian prior of
            ``mount_prior`` = (sd position m, sd rotation rad) around ``T_flange_knife0``.
        dist0: believed lens distortion (k1, k2, p1, p2, k3) (default none).
        lens_sd: prior standard deviations of k1 and k2 around ``dist0``'s; a positive one
            estimates that coefficient (observable where the markers spread over the image:
            the radial term grows with the square of the distance from the centre), 0 keeps it.
            The estimated lens is kept only if it fits the data significantly better than
            ``dist0`` (a likelihood-ratio test at :data:`LENS_CHI2`); ``sd["k1"]`` and
            ``sd["k2"]`` are 0 when it was not.

    The residual is the reprojection error in px, eq. (14)-(16). Every marker seen in every
    frame enters it with its own residual: a frame that shows two of the three markers still
    constrains the camera through the encoders. Whether the data are enough is the caller's
    test on the estimate's covariance (:attr:`CameraEstimate.sd`); this raises
    CalibrationError only for data that determine nothing: fewer observations than unknowns,
    or points spanning too little (nearly collinear, or nearly a plane).
    """
    Tf = np.asarray(T_world_flange, dtype=float)
    Xk = np.asarray(markers_knife, dtype=float)
    Y = np.asarray(uv, dtype=float)
    F, m = Y.shape[0], Y.shape[1]
    if Tf.shape != (F, 4, 4) or Xk.shape != (m, 3):
        raise ValueError(f"shapes: T_world_flange {Tf.shape}, markers_knife {Xk.shape}, uv {Y.shape}")
    d0 = np.zeros(5) if dist0 is None else np.asarray(dist0, dtype=float).ravel()[:5].copy()
    pb = _CameraArm(
        Tf, Xk, Y, np.asarray(K0, dtype=float), np.asarray(T_flange_knife0, dtype=float), d0, lens_sd,
        estimate_intrinsics, estimate_mount, mount_prior, noise_px,
    )  # fmt: skip
    pb.check_data()
    if d0.shape != (5,) or not np.all(np.isfinite(d0)):
        raise ValueError(f"dist0: five finite coefficients (k1, k2, p1, p2, k3), got {dist0!r}")
    lens = [i for i, sd_k in enumerate(lens_sd) if sd_k > 0]  # 0: k1, 1: k2
    pb.initial_camera(image_size)
    n_pix = 2 * pb.n_seen
    sol = pb.fit(lens)
    if lens:
        # the lens is estimated only where the data ask for it: a likelihood-ratio test of the
        # fit with the lens against the fit with the belief's, at LENS_CHI2 (chi^2 of the
        # coefficients' count, p = 0.001); a lens the motion hardly sees otherwise takes up
        # the markers' noise and weakens the camera's pose through their correlation
        plain = pb.fit([])
        dof = max(n_pix - len(sol.x), 1)
        s2 = max(float(np.sum(sol.fun[:n_pix] ** 2)) / dof, noise_px**2)
        if 2.0 * (plain.cost - sol.cost) / s2 < LENS_CHI2[len(lens)]:
            lens, sol = [], plain
    K, T_cw, Tfk = pb.unpack(sol.x)
    rms = float(np.sqrt(np.mean(sol.fun[:n_pix] ** 2)))
    sd, cov_pose = pb.sd(sol, K, lens)
    mount = Tfk if estimate_mount else None
    return CameraEstimate(K, T_cw, mount, rms, pb.n_frames, pb.n_seen, sd, pb.lens_of(sol.x, lens), cov_pose)


class _CameraArm:
    """The camera + hand-eye least squares of :func:`calibrate_camera_arm`: its data, the
    parameter vector's layout ([f, cx, cy], camera rvec, tvec, [mount rvec, tvec], [lens]),
    the residual (eq. 14-16, and the priors' rows) and the estimate's standard deviations."""

    def __init__(
        self,
        Tf: Array,
        Xk: Array,
        Y: Array,
        K0: Array,
        Tfk0: Array,
        d0: Array,
        lens_sd: tuple[float, float],
        estimate_intrinsics: bool,
        estimate_mount: bool,
        mount_prior: tuple[float, float],
        noise_px: float,
    ):
        self.Tf, self.Xk, self.Y, self.K0, self.Tfk0, self.d0 = Tf, Xk, Y, K0, Tfk0, d0
        self.lens_sd, self.noise_px = lens_sd, noise_px
        self.intrinsics, self.mount = estimate_intrinsics, estimate_mount
        self.mount_prior = mount_prior  # (sd position m, sd rotation rad)
        self.vis = np.all(np.isfinite(Y), axis=2)
        self.n_seen = int(np.count_nonzero(self.vis))
        self.n_frames = int(np.count_nonzero(self.vis.any(axis=1)))
        self.Yv = Y[self.vis]
        self.i_cam = 3 if estimate_intrinsics else 0
        self.i_mnt = self.i_cam + 6
        self.i_lens = self.i_mnt + (6 if estimate_mount else 0)
        self.r_fk0, self.t_fk0 = _T_rvec(Tfk0)

    def world_points(self, Tfk: Array) -> Array:
        Xf = self.Xk @ Tfk[:3, :3].T + Tfk[:3, 3]
        return np.einsum("fij,mj->fmi", self.Tf[:, :3, :3], Xf) + self.Tf[:, None, :3, 3]

    def check_data(self) -> None:
        """CalibrationError for data that determine nothing: fewer observations than
        unknowns, a marker seen alone, or points spanning too little."""
        vis, n_seen, n_frames = self.vis, self.n_seen, self.n_frames
        # each observation gives two residuals; the unknowns are the intrinsics, the camera's
        # pose and the mount and lens (whose prior rows are not data)
        need = (3 if self.intrinsics else 0) + 6 + (6 if self.mount else 0)
        if 2 * n_seen < need + 2 or n_frames < 3:
            raise CalibrationError(
                f"camera calibration: {n_seen} knife-marker observation(s) in {n_frames} frame(s), need at "
                f"least {(need + 3) // 2} in 3 frames"
            )
        seen_ever = vis.any(axis=0)
        if int(np.count_nonzero(seen_ever)) < 2:
            never = ", ".join(str(i) for i in np.flatnonzero(~seen_ever))
            raise CalibrationError(f"camera calibration: knife marker(s) {never} never seen; a pose needs two at least")
        self.Xw0 = self.world_points(self.Tfk0)
        seen_txt = ", ".join(str(i) for i in np.flatnonzero(seen_ever))
        what = f"camera calibration: knife marker(s) {seen_txt} seen in {n_frames} frame(s)"
        sv = _check_spread(self.Xw0[vis], what, 0.05)
        # the point cloud must not be nearly planar either: depth spread is what separates
        # focal length from distance
        if sv[2] < 0.02 * sv[0]:
            raise CalibrationError(
                f"camera calibration: the knife markers span nearly a plane (ratio "
                f"{sv[2] / sv[0]:.3f}); move the knife more (an excitation motion)"
            )

    def initial_camera(self, image_size: tuple[int, int]) -> None:
        """The start: OpenCV's calibration of the points through the believed mount (the lens
        held at the belief's)."""
        obj = np.ascontiguousarray(self.Xw0[self.vis], dtype=np.float32)
        img = np.ascontiguousarray(self.Y[self.vis], dtype=np.float32)
        flags = (
            cv2.CALIB_USE_INTRINSIC_GUESS
            | cv2.CALIB_FIX_ASPECT_RATIO
            | cv2.CALIB_FIX_TANGENT_DIST
            | cv2.CALIB_FIX_K1
            | cv2.CALIB_FIX_K2
            | cv2.CALIB_FIX_K3
        )
        if not self.intrinsics:
            flags |= cv2.CALIB_FIX_FOCAL_LENGTH | cv2.CALIB_FIX_PRINCIPAL_POINT
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
        size = tuple(int(v) for v in image_size)
        _, Kc, _, rv, tv = cv2.calibrateCamera(
            [obj], [img], size, self.K0.copy(), self.d0.copy(), flags=flags, criteria=crit
        )
        Kc = np.asarray(Kc, dtype=float)
        r_cw, t_cw = np.asarray(rv[0], float).ravel(), np.asarray(tv[0], float).ravel()
        #: the least squares' start: f, cx, cy and the camera's pose as OpenCV found them
        self.start = ([Kc[0, 0], Kc[0, 2], Kc[1, 2]], [*r_cw, *t_cw])

    def lens_of(self, p: Array, which: list[int]) -> Array:
        d = self.d0.copy()
        for j, i in enumerate(which):
            d[i] = p[self.i_lens + j]
        return d

    def unpack(self, p: Array) -> tuple[Array, Array, Array]:
        if self.intrinsics:
            f, cx, cy = p[:3]
            aspect = self.K0[1, 1] / self.K0[0, 0]
            K = np.array([[f, 0.0, cx], [0.0, f * aspect, cy], [0.0, 0.0, 1.0]])
        else:
            K = self.K0
        i_cam, i_mnt = self.i_cam, self.i_mnt
        T_cw = rvec_T(p[i_cam : i_cam + 3], p[i_cam + 3 : i_cam + 6])
        Tfk = rvec_T(p[i_mnt : i_mnt + 3], p[i_mnt + 3 : i_mnt + 6]) if self.mount else self.Tfk0
        return K, T_cw, Tfk

    @staticmethod
    def proj(K: Array, Xc: Array, d: Array) -> Array:
        xn = distort_normalized(Xc[:, :2] / Xc[:, 2:3], d) if np.any(d != 0.0) else Xc[:, :2] / Xc[:, 2:3]
        return xn * K[[0, 1], [0, 1]] + K[:2, 2]

    def residual(self, p: Array, which: list[int]) -> Array:
        """The reprojection errors (px) of every marker seen, then the mount's and the lens's
        prior rows (scaled to px by the noise)."""
        K, T_cw, Tfk = self.unpack(p)
        Xc = self.world_points(Tfk)[self.vis] @ T_cw[:3, :3].T + T_cw[:3, 3]
        r = [(self.proj(K, Xc, self.lens_of(p, which)) - self.Yv).ravel()]
        i_mnt = self.i_mnt
        if self.mount:
            sd_t, sd_r = self.mount_prior
            dr = (p[i_mnt : i_mnt + 3] - self.r_fk0) / sd_r
            dt = (p[i_mnt + 3 : i_mnt + 6] - self.t_fk0) / sd_t
            r.append(np.concatenate([dr, dt]) * self.noise_px)
        if which:
            d0, lens_sd = self.d0, self.lens_sd
            r.append(np.array([(p[self.i_lens + j] - d0[i]) / lens_sd[i] for j, i in enumerate(which)]) * self.noise_px)
        return np.concatenate(r)

    def fit(self, which: list[int]):
        """The least squares with the lens coefficients ``which`` (0: k1, 1: k2) free."""
        start: list[float] = []
        if self.intrinsics:
            start += self.start[0]
        start += self.start[1]
        if self.mount:
            start += [*self.r_fk0, *self.t_fk0]
        start += [float(self.d0[i]) for i in which]
        return least_squares(
            self.residual,
            np.asarray(start, dtype=float),
            method="lm",
            x_scale="jac",
            xtol=1e-12,
            ftol=1e-12,
            args=(which,),
        )

    def sd(self, sol, K: Array, lens: list[int]) -> tuple[dict[str, float], Array]:
        """The estimate's standard deviations from the fit's covariance (the camera centre's
        c = -R^T t by the chain rule, numerically, from the pose block), and the pose block
        itself (6, 6: the rotation vector and translation of ``T_cam_world``)."""
        cov = _cov(sol.jac, sol.fun, len(sol.x), self.noise_px)
        idx = np.arange(self.i_cam, self.i_cam + 6)

        def centre(q: Array) -> Array:
            T = rvec_T(q[:3], q[3:])
            return -T[:3, :3].T @ T[:3, 3]

        q0 = sol.x[idx]
        Jc = np.empty((3, 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = 1e-7
            Jc[:, j] = (centre(q0 + d) - centre(q0 - d)) / 2e-7
        C_pose = cov[np.ix_(idx, idx)]
        im = np.arange(self.i_mnt, self.i_mnt + 6)
        intr, mount = self.intrinsics, self.mount
        sd = {
            "position": _max_sd(Jc @ C_pose @ Jc.T),
            "rotation": _max_sd(C_pose[:3, :3]),
            "focal": float(np.sqrt(max(cov[0, 0], 0.0)) / K[0, 0]) if intr else 0.0,
            "principal": _max_sd(cov[1:3, 1:3]) if intr else 0.0,
            "mount_position": _max_sd(cov[np.ix_(im[3:], im[3:])]) if mount else 0.0,
            "mount_rotation": _max_sd(cov[np.ix_(im[:3], im[:3])]) if mount else 0.0,
            "k1": 0.0,
            "k2": 0.0,
        }
        for j, i in enumerate(lens):
            sd[f"k{i + 1}"] = float(np.sqrt(max(cov[self.i_lens + j, self.i_lens + j], 0.0)))
        return sd, C_pose
