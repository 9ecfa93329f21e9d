"""The calibration motion: a short excitation of the knife before the approach.

Self-calibration of the camera against the arm needs the knife markers seen in many distinct
poses spread over centimetres and tens of degrees (30 poses over +-5 cm and
+-20 deg pin the camera to about a millimetre; the approach alone, +-1 cm and +-3 deg, does
not). The motion is planned from the encoders and the arm model only, never from the
camera's images, so a rough calibration cannot make it go astray: knife poses offset from the initial one (translations
up, sideways and towards the camera, rotations about the markers' centroid, so the blade's
tip rises and its heel dips 5 mm at most on the default rig), solved by inverse kinematics
and joined in joint space by minimum-jerk segments that start and stop at rest. It ends back
at the initial configuration and holds there.
"""

from __future__ import annotations

import copy
from typing import Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import lsq_linear
from scipy.spatial.transform import Rotation

from viscut.camera import Camera, distort_normalized, project
from viscut.geometry import make_T, rot_rpy
from viscut.robot import Arm, IKError

Array = NDArray[np.float64]

__all__ = [
    "ExcitationPlan",
    "JointPath",
    "EXCITATION_OFFSETS",
    "calibration_information",
    "calibration_prior",
    "predicted_sd",
    "predicted_table_sd",
    "table_sensitivity",
]

#: The knife poses visited, relative to the initial one: (a, b, c) m along the image's
#: horizontal towards the image centre, horizontally towards the camera, and up; then
#: (rx, ry, rz) rad about the world axes through the markers' centroid. Moving towards the
#: camera spreads the markers in depth, which is what separates the focal length from the
#: camera's distance (with 0.5 px marker noise, 6 seeds, default rig: camera 0.5 mm / 0.13 deg
#: and focal 0.07 % against 2-2.8 mm / 0.3 deg and 0.3-0.5 % for moves in a horizontal plane).
EXCITATION_OFFSETS = np.array(
    [
        [0.07, 0.12, 0.00, 0.00, 0.00, 0.42],
        [-0.02, 0.03, 0.03, 0.36, 0.00, 0.00],
        [0.10, 0.07, 0.01, 0.00, 0.36, -0.30],
        [0.02, 0.14, 0.04, -0.30, -0.30, 0.00],
        [0.10, -0.02, 0.00, 0.00, 0.36, 0.36],
        [0.05, 0.09, 0.02, 0.30, -0.24, -0.36],
    ]
)


#: px: the marker noise the planner assumes when it predicts a motion's covariance: the
#: calibration's own floor (``calibrate_camera_arm``'s ``noise_px``); noisier markers show in
#: the first estimate, and the controller then plans more (``ControllerSide``)
PLAN_PIXEL_SIGMA = 0.3
#: the calibration's parameters, in the order of :func:`calibration_information`
N_CALIB = 17


#: the camera's parameters in the order of :func:`calibration_information` (intrinsics,
#: pose, lens) that move a point measured on the table; the mount does not
_CAMERA_PARAMS = np.r_[0:9, 15:17]


def _steps(K: Array) -> Array:
    """(17,) the central-difference steps of the calibration's parameters, in the order of
    :func:`calibration_information`."""
    return np.array([1e-3 * K[0, 0], 1e-2, 1e-2] + [1e-6] * 12 + [1e-5] * 2)


def _project_changed(K: Array, T_cw: Array, dist0: Array, d: Array, Xw: Array) -> Array:
    """(k, 2) the images of the world points ``Xw`` (k, 3) through the camera (``K``,
    ``T_cw``, lens ``dist0``) changed by ``d`` (11,: the focal length and principal point in
    px, a rotation vector and a translation of the camera frame, k1 and k2; the order of
    ``_CAMERA_PARAMS``)."""
    f, cx, cy = K[0, 0] + d[0], K[0, 2] + d[1], K[1, 2] + d[2]
    R_c = Rotation.from_rotvec(d[3:6]).as_matrix() @ T_cw[:3, :3]
    Xc = Xw @ R_c.T + (T_cw[:3, 3] + d[6:9])
    xn = distort_normalized(Xc[:, :2] / Xc[:, 2:3], dist0 + np.array([d[9], d[10], 0.0, 0.0, 0.0]))
    return np.column_stack([f * xn[:, 0] + cx, K[1, 1] / K[0, 0] * f * xn[:, 1] + cy])


def calibration_information(
    arm: Arm, camera: Camera, qs: ArrayLike, sigma_px: float = PLAN_PIXEL_SIGMA, margin_px: float = 0.0
) -> tuple[Array, int]:
    """The Fisher information (17, 17) that knife-marker images at the joint configurations
    ``qs`` (k, nq) carry about the calibration ``viscut calibrate`` and the online mode estimate
    (focal length, principal point; the camera's pose as a rotation vector and translation;
    the knife mount likewise; the lens's k1 and k2), at the believed ``camera`` and mount in
    ``arm``: the sum of
    J^T J / sigma^2 over the markers each configuration shows ``margin_px`` inside the image,
    with J the reprojection's Jacobian (central differences). Also returns how many marker
    observations that is."""
    K = camera.K
    T_cw = camera.T_cam_world
    Tfk = arm.T_flange_knife
    Xk = arm.markers_knife
    info = np.zeros((N_CALIB, N_CALIB))
    qs = np.atleast_2d(np.asarray(qs, dtype=float))
    if len(qs) == 0:
        return info, 0
    eps = _steps(K)
    dist0 = np.asarray(camera.dist, dtype=float)
    Twf = np.stack([arm.flange_pose(q) for q in qs])  # (k, 4, 4)
    nm = len(Xk)

    def proj(d: Array) -> Array:
        """(k, nm, 2) every configuration's marker images with the calibration changed by d."""
        R_m = Tfk[:3, :3] @ Rotation.from_rotvec(d[9:12]).as_matrix()
        Xf = Xk @ R_m.T + (Tfk[:3, 3] + d[12:15])  # the markers in the flange frame
        Xw = np.einsum("kij,mj->kmi", Twf[:, :3, :3], Xf) + Twf[:, None, :3, 3]
        return _project_changed(K, T_cw, dist0, d[_CAMERA_PARAMS], Xw.reshape(-1, 3)).reshape(len(qs), nm, 2)

    y0 = proj(np.zeros(N_CALIB))
    Xc0 = np.stack([arm.markers(q) for q in qs]) @ T_cw[:3, :3].T + T_cw[:3, 3]
    vis = (Xc0[..., 2] > 1e-3) & camera.in_image(y0.reshape(-1, 2), margin_px).reshape(len(qs), nm)
    J = np.empty((len(qs), nm, 2, N_CALIB))
    for j in range(N_CALIB):
        d = np.zeros(N_CALIB)
        d[j] = eps[j]
        J[..., j] = (proj(d) - proj(-d)) / (2 * eps[j])
    Jv = J[vis].reshape(-1, N_CALIB)
    info = Jv.T @ Jv / sigma_px**2
    n_obs = int(vis.sum())
    return info, n_obs


def calibration_prior(
    mount_prior: tuple[float, float] = (0.005, 0.05), f: float = 600.0, lens_sd: tuple[float, float] = (0.0, 0.0)
) -> Array:
    """(17, 17) the prior information of the calibration: the mount's and the lens's Gaussian
    priors (as the calibration's own; a lens coefficient with sd 0 is not estimated, and gets
    an information that pins it), and weak priors on the rest that only keep the sum
    invertible."""
    lens = [v if v > 0 else 1e-6 for v in lens_sd]
    sd = np.array([0.2 * f, 100.0, 100.0] + [1.0] * 3 + [1.0] * 3 + [mount_prior[1]] * 3 + [mount_prior[0]] * 3 + lens)
    return np.diag(1.0 / sd**2)


def predicted_sd(info: Array, camera: Camera) -> tuple[float, float]:
    """The camera's position sd (m, its centre, weakest direction) and rotation sd (rad) that
    the information ``info`` (prior included) gives, as the calibration reports them."""
    try:
        C = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.inf, np.inf
    # the centre c = -R^T t; with R -> Rod(dr) R and t -> t + dt it moves by
    # dc = -R^T [t]x dr - R^T dt
    R = camera.T_cam_world[:3, :3]
    t = camera.T_cam_world[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    Jc = np.hstack([-R.T @ tx, -R.T])
    Cp = C[3:9, 3:9]
    pos = Jc @ Cp @ Jc.T
    rot = Cp[:3, :3]
    return (
        float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (pos + pos.T)).max(), 0.0))),
        float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (rot + rot.T)).max(), 0.0))),
    )


def table_sensitivity(camera: Camera, points: ArrayLike) -> Array:
    """(k, 2, 11) how a camera error moves ``points`` (k, 3; world) measured through it
    along the horizontal plane through each: a point's image stays where it is measured and
    its height is known (the table, the touches), so a change dp of the camera's intrinsics,
    pose and lens (the order of :func:`calibration_information`, the mount left out) moves
    it by -(du/dX_xy)^-1 du/dp dp. Central differences at the believed ``camera``."""
    K = camera.K
    T_cw = camera.T_cam_world
    dist0 = np.asarray(camera.dist, dtype=float)
    n = len(_CAMERA_PARAMS)
    eps = _steps(K)[_CAMERA_PARAMS]

    def proj(d: Array, X: Array) -> Array:
        return _project_changed(K, T_cw, dist0, d, X)

    X = np.atleast_2d(np.asarray(points, dtype=float))
    Jp = np.empty((len(X), 2, n))
    for j in range(n):
        d = np.zeros(n)
        d[j] = eps[j]
        Jp[:, :, j] = (proj(d, X) - proj(-d, X)) / (2 * eps[j])
    Jx = np.empty((len(X), 2, 2))
    for j in range(2):
        dX = np.zeros(3)
        dX[j] = 1e-6
        Jx[:, :, j] = (proj(np.zeros(n), X + dX) - proj(np.zeros(n), X - dX)) / 2e-6
    return np.asarray(-np.linalg.solve(Jx, Jp), dtype=float)


def predicted_table_sd(info: Array, sensitivity: Array) -> float:
    """The sd (m; the worst point, its weakest horizontal direction) of where the calibrated
    camera puts the points of ``sensitivity`` (:func:`table_sensitivity`) that the information
    ``info`` (prior included) gives. It is the error a knife placed through the calibration
    (by the encoders) makes against an object whose pose is measured through the same camera:
    for a low camera, a small error of the camera's rotation slides the object far along the
    table, where the knife markers, centimetres above it, do not see it."""
    try:
        C = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return np.inf
    Cs = C[np.ix_(_CAMERA_PARAMS, _CAMERA_PARAMS)]
    S = np.einsum("kij,jl,kml->kim", sensitivity, Cs, sensitivity)
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (S + S.transpose(0, 2, 1))).max(), 0.0)))


class JointPath:
    """Joint trajectory q_d(t), qd_d(t), qdd_d(t) through joint waypoints ``qs`` (k, nq) by
    minimum-jerk segments starting at ``t0`` and lasting ``t_motion`` in all, then holding the
    last waypoint. Segment durations are proportional to the largest joint-velocity ratio
    (against ``qd_limit``) each needs."""

    def __init__(self, qs: ArrayLike, t0: float, t_motion: float, qd_limit: ArrayLike):
        self.q = np.asarray(qs, dtype=float)
        self.t0 = float(t0)
        self.t_motion = max(float(t_motion), 1e-3)
        lim = np.asarray(qd_limit, dtype=float)
        need = np.array([np.max(np.abs(b - a) / lim) for a, b in zip(self.q[:-1], self.q[1:])])
        need = np.maximum(need, 1e-9)
        self.seg = self.t_motion * need / need.sum() if len(need) else need
        self.knots = self.t0 + np.concatenate([[0.0], np.cumsum(self.seg)])
        #: peak joint speed as a fraction of the limits (min-jerk: 1.875 x the mean)
        self.peak_velocity_ratio = float(1.875 * need.sum() / self.t_motion) if len(need) else 0.0

    @classmethod
    def timed(cls, qs: ArrayLike, t0: float, durations: ArrayLike, qd_limit: ArrayLike) -> "JointPath":
        """The same trajectory with the segment durations (s) given instead of derived from
        the joint speeds (a slow segment where the motion is a measurement)."""
        d = np.maximum(np.asarray(durations, dtype=float), 1e-3)
        p = cls(qs, t0, float(d.sum()), qd_limit)
        if len(d) != len(p.seg):
            raise ValueError(f"JointPath.timed: {len(p.seg)} segments, {len(d)} durations")
        p.seg = d
        p.knots = p.t0 + np.concatenate([[0.0], np.cumsum(d)])
        lim = np.asarray(qd_limit, dtype=float)
        p.peak_velocity_ratio = float(
            max(1.875 * np.max(np.abs(b - a) / lim) / T for a, b, T in zip(p.q[:-1], p.q[1:], d))
        )
        return p

    def shifted(self, dt: float) -> Self:
        """The same path ``dt`` s later (a copy)."""
        p = copy.copy(self)
        p.t0 = self.t0 + float(dt)
        p.knots = self.knots + float(dt)
        return p

    @property
    def motion_end(self) -> float:
        """Time at which the motion is over (the last waypoint is held from then on)."""
        return self.t0 + self.t_motion

    def __call__(self, t: float) -> tuple[Array, Array, Array]:
        """(q_d, qd_d, qdd_d) at time t."""
        z = np.zeros_like(self.q[0])
        if t <= self.t0 or len(self.seg) == 0:
            return self.q[0].copy(), z, z.copy()
        if t >= self.knots[-1]:
            return self.q[-1].copy(), z, z.copy()
        i = min(int(np.searchsorted(self.knots, t, side="right")) - 1, len(self.seg) - 1)
        T = self.seg[i]
        s = (t - self.knots[i]) / T
        dq = self.q[i + 1] - self.q[i]
        b = s**3 * (10 - 15 * s + 6 * s * s)
        bd = 30 * s**2 * (1 - s) ** 2 / T
        bdd = (60 * s - 180 * s**2 + 120 * s**3) / T**2
        return self.q[i] + b * dq, bd * dq, bdd * dq


class ExcitationPlan(JointPath):
    """Joint trajectory q_d(t), qd_d(t), qdd_d(t) through the excitation poses over
    [t0, t0 + duration - hold], then holding q0 until t0 + duration.

    ``camera`` (the believed one) orients the offsets (towards the image centre and the camera)
    and rejects poses whose markers it would not see ``margin_px`` inside the image; if that
    costs full-size poses, the knife is first moved to bring the markers halfway to the image
    centre (:meth:`_recentre`) and the poses are taken around there, if more fit. Poses that
    inverse kinematics cannot reach within the joint limits, or that would leave the view, are
    visited at half, then a quarter of their offset, or dropped. Segment durations are
    proportional to the largest joint-velocity ratio each needs, so no segment is faster than
    the others require.
    """

    def __init__(
        self,
        arm: Arm,
        q0: ArrayLike,
        t0: float,
        duration: float,
        hold: float = 0.3,
        offsets: ArrayLike = EXCITATION_OFFSETS,
        camera: Camera | None = None,
        margin_px: float = 40.0,
        *,
        sd_limit: tuple[float, float] | None = None,
        floor_z: float | None = None,
        max_duration: float = 8.0,
        vision_hz: float = 30.0,
        sigma_px: float = PLAN_PIXEL_SIGMA,
        lens_sd: tuple[float, float] = (0.0, 0.0),
        table_points: ArrayLike | None = None,
    ):
        q0 = np.asarray(q0, dtype=float)
        qs, full = self._designed(arm, q0, np.asarray(offsets, dtype=float), camera, margin_px)
        self.full_offsets = full
        self.added_poses = 0
        self.predicted_sd: tuple[float, float] | None = None
        if camera is not None and sd_limit is not None:
            qs, duration = self._augment(
                arm,
                camera,
                qs,
                q0,
                float(duration),
                hold,
                sd_limit,
                floor_z,
                max_duration,
                vision_hz,
                sigma_px,
                lens_sd,
                None if table_points is None else table_sensitivity(camera, table_points),
            )
        qs.append(q0)
        super().__init__(qs, t0, float(duration) - hold, arm.qd_limit)
        self.t_end = self.t0 + float(duration)

    def shifted(self, dt: float) -> Self:
        """The same motion ``dt`` s later (a copy)."""
        p = super().shifted(dt)
        p.t_end = self.t_end + float(dt)
        return p

    @staticmethod
    def _sees(arm: Arm, camera: Camera | None, q: Array, margin_px: float) -> bool:
        """Whether the camera sees every knife marker ``margin_px`` inside its image at ``q``."""
        if camera is None:
            return True
        uv, _ = project(camera.M(), arm.markers(q), on_behind="nan")
        return bool(np.all(np.isfinite(uv)) and np.all(camera.in_image(uv, margin_px)))

    @staticmethod
    def _axes(camera: Camera | None, X0: Array) -> tuple[Array, Array]:
        """The offsets' horizontal axes: the camera's image right (towards the image centre
        from where the knife starts) and towards the camera; the world's x and -y without one."""
        right, toward = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
        if camera is None:
            return right, toward
        Rwc = camera.T_world_cam[:3, :3]
        h = np.array([Rwc[0, 0], Rwc[1, 0], 0.0])
        if np.linalg.norm(h) > 1e-6:
            right = h / np.linalg.norm(h)
        tw = -np.array([Rwc[0, 2], Rwc[1, 2], 0.0])
        if np.linalg.norm(tw) > 1e-6:
            toward = tw / np.linalg.norm(tw)
        uv, _ = project(camera.M(), X0, on_behind="nan")
        if np.all(np.isfinite(uv)) and uv[:, 0].mean() > camera.K[0, 2]:
            right = -right  # the knife is right of the centre: move it left
        return right, toward

    def _visit(
        self,
        arm: Arm,
        camera: Camera | None,
        q0: Array,
        base: Array,
        q_start: Array,
        offsets: Array,
        margin_px: float,
    ) -> tuple[list[Array], int]:
        """Waypoints around the knife's start pose moved by ``base``, each offset tried at full,
        half and a quarter of its size where the full one is out of reach or view; how many at
        full offset."""
        T0 = arm.knife_pose(q0)
        X0 = arm.markers(q0)
        c = X0.mean(axis=0)
        right, toward = self._axes(camera, X0)
        up = np.array([0.0, 0.0, 1.0])
        qs, full = [q_start], 0
        for off in offsets:
            for scale in (1.0, 0.5, 0.25):
                o = scale * off
                R = rot_rpy(*o[3:])
                d = base + o[0] * right + o[1] * toward + o[2] * up
                T = make_T(R, R @ (T0[:3, 3] - c) + c + d)
                T[:3, :3] = R @ T0[:3, :3]
                try:
                    q = arm.ik(T, qs[-1], tol=1e-7)
                except IKError:
                    continue
                if self._sees(arm, camera, q, margin_px):
                    qs.append(q)
                    full += int(scale == 1.0)
                    break
        return qs, full

    def _designed(
        self, arm: Arm, q0: Array, offsets: Array, camera: Camera | None, margin_px: float
    ) -> tuple[list[Array], int]:
        """The designed poses around the start; where the markers start near the image's border
        (a camera on the other side, a high knife), around a start moved so that they come
        towards the image centre, if that keeps more of the offsets at full size."""
        qs, full = self._visit(arm, camera, q0, np.zeros(3), q0, offsets, margin_px)
        if camera is None or full >= len(offsets):
            return qs, full
        X0 = arm.markers(q0)
        right, toward = self._axes(camera, X0)
        base = self._recentre(arm, camera, X0, right, toward, np.array([0.0, 0.0, 1.0]))
        if base is None:
            return qs, full
        T = arm.knife_pose(q0).copy()
        T[:3, 3] += base
        try:
            q_base = arm.ik(T, q0, tol=1e-7)
        except IKError:
            return qs, full
        if self._sees(arm, camera, q_base, margin_px):
            qs2, full2 = self._visit(arm, camera, q0, base, q_base, offsets, margin_px)
            if full2 > full:
                return [q0] + qs2, full2
        return qs, full

    #: the predicted sd may use this fraction of the limits before poses are added
    TARGET = 0.5
    #: m: the predicted sd of the object's place on the table (:func:`predicted_table_sd`)
    #: poses are added for: the calibration's share of the cut's error, a fraction of the
    #: 0.3-0.5 mm the cut takes from the object's deformation model
    TABLE_SD = 2e-4
    #: random candidate poses drawn around the start for the added part of the motion
    CANDIDATES = 120
    #: s: the longest segment an added pose takes
    SEGMENT = 0.6

    def _augment(
        self,
        arm: Arm,
        camera: Camera,
        qs: list[Array],
        q0: Array,
        duration: float,
        hold: float,
        sd_limit: tuple[float, float],
        floor_z: float | None,
        max_duration: float,
        vision_hz: float,
        sigma_px: float,
        lens_sd: tuple[float, float] = (0.0, 0.0),
        table: Array | None = None,
    ) -> tuple[list[Array], float]:
        """Add poses chosen by the information they carry about the camera and mount until the
        motion's predicted covariance (at the believed calibration, :func:`predicted_sd`) is
        within ``TARGET`` of ``sd_limit`` (position m, rotation rad) and, with ``table`` (the
        object's feature markers' :func:`table_sensitivity`), the sd of the object's place on
        the table within ``TABLE_SD``, or the motion reaches ``max_duration``
        (:meth:`_candidates`, :meth:`_segment_ok`: what a pose and its segment must keep)."""
        prior = calibration_prior(f=float(camera.K[0, 0]), lens_sd=lens_sd)
        n_seg = max(len(qs), 1)  # the segments of the motion as planned, back to q0 included

        def path_info(qs_: list[Array], dur: float) -> Array:
            p = JointPath(qs_ + [q0], 0.0, dur - hold, arm.qd_limit)
            ts = np.arange(0.0, dur - hold, 1.0 / vision_hz)
            return calibration_information(arm, camera, [p(t)[0] for t in ts], sigma_px, margin_px=5.0)[0]

        def score(info: Array) -> float:
            pos, rot = predicted_sd(prior + info, camera)
            s = max(pos / sd_limit[0], rot / sd_limit[1])
            if table is not None:
                s = max(s, self.TARGET * predicted_table_sd(prior + info, table) / self.TABLE_SD)
            return s

        info = path_info(qs, duration)
        s0 = score(info)
        self.predicted_sd = predicted_sd(prior + info, camera)
        if s0 <= self.TARGET:
            return qs, duration
        # an added pose takes a segment as long as the designed ones (0.6 s of the default's 4.5)
        seg_t = min((duration - hold) / n_seg, self.SEGMENT)
        frames = max(seg_t * vision_hz, 1.0)
        margin = 20.0
        cands = self._candidates(arm, camera, q0, sigma_px, margin, floor_z)
        why = self.rejected

        def segment_ok(qa: Array, qb: Array) -> bool:
            return self._segment_ok(arm, camera, qa, qb, margin, floor_z)

        added: list[Array] = []
        best = s0
        max_added = int(np.floor((max_duration - duration) / seg_t))
        while cands and len(added) < max_added and best > self.TARGET:
            scores = [score(info + frames * I_q) for _, I_q in cands]
            order = np.argsort(scores)
            last = qs[-1] if not added else added[-1]
            picked = None
            for j in order[:10]:
                if scores[j] >= best:
                    break
                if segment_ok(last, cands[j][0]) and segment_ok(cands[j][0], q0):
                    picked = int(j)
                    break
                why["segment"] += 1
            if picked is None:
                break
            q, I_q = cands.pop(picked)
            added.append(q)
            info = info + frames * I_q
            best = score(info)
        if not added:
            return qs, duration
        self.added_poses = len(added)
        new_duration = min(duration + seg_t * len(added), max_duration)
        qs = qs + added
        self.predicted_sd = predicted_sd(prior + path_info(qs, new_duration), camera)
        return qs, new_duration

    @staticmethod
    def _blade_clear(arm: Arm, q: Array, floor_z: float | None) -> bool:
        return floor_z is None or bool(arm.knife_pose(q)[2, 3] > floor_z)

    def _candidates(
        self, arm: Arm, camera: Camera, q0: Array, sigma_px: float, margin: float, floor_z: float | None
    ) -> list[tuple[Array, Array]]:
        """``CANDIDATES`` poses drawn (seeded) around the start within 10 cm and 0.45 rad, kept
        where reachable, the blade above ``floor_z`` and two markers in view, each with the
        information it carries about the calibration; what was refused is counted in
        ``rejected``."""
        T0 = arm.knife_pose(q0)
        c = arm.markers(q0).mean(axis=0)
        rng = np.random.default_rng(0)
        lo = np.array([-0.10, -0.10, 0.0, -0.45, -0.45, -0.45])
        hi = np.array([0.10, 0.10, 0.06, 0.45, 0.45, 0.45])
        cands: list[tuple[Array, Array]] = []
        why = self.rejected = {"unreachable": 0, "blade low": 0, "out of view": 0, "segment": 0}
        for off in rng.uniform(lo, hi, (self.CANDIDATES, 6)):
            R = rot_rpy(*off[3:])
            T = make_T(R @ T0[:3, :3], R @ (T0[:3, 3] - c) + c + off[:3])
            try:
                q = arm.ik(T, q0, tol=1e-6, max_iter=200)
            except IKError:
                why["unreachable"] += 1
                continue
            if not self._blade_clear(arm, q, floor_z):
                why["blade low"] += 1
                continue
            I_q, n = calibration_information(arm, camera, [q], sigma_px, margin_px=margin)
            if n >= 2:
                cands.append((q, I_q))
            else:
                why["out of view"] += 1
        return cands

    @classmethod
    def _segment_ok(cls, arm: Arm, camera: Camera, qa: Array, qb: Array, margin: float, floor_z: float | None) -> bool:
        """Whether the straight joint segment from ``qa`` to ``qb`` keeps the markers both ends
        show in the image (by half the margin) and the blade above the floor all along."""
        M = camera.M()
        va = camera.in_image(project(M, arm.markers(qa), on_behind="nan")[0], margin)
        vb = camera.in_image(project(M, arm.markers(qb), on_behind="nan")[0], margin)
        both = va & vb
        for s in np.linspace(0.0, 1.0, 9)[1:-1]:
            q = qa + s * (qb - qa)
            uv, _ = project(M, arm.markers(q), on_behind="nan")
            if not np.all(camera.in_image(uv, 0.5 * margin)[both]) or not cls._blade_clear(arm, q, floor_z):
                return False
        return True

    @staticmethod
    def _recentre(
        arm: Arm,
        camera: Camera,
        X0: Array,
        right: Array,
        toward: Array,
        up: Array,
        bounds: tuple[float, float, float, float] = (0.08, 0.10, -0.005, 0.04),
    ) -> Array | None:
        """A translation (world, m) that brings the markers' image centroid halfway to the image
        centre: bounded least squares on the believed camera's image Jacobian of the centroid
        along (right, toward, up), within +-bounds[0], +-bounds[1] and [bounds[2], bounds[3]]."""
        M = camera.M()
        uv0, _ = project(M, X0, on_behind="nan")
        if not np.all(np.isfinite(uv0)):
            return None
        m0 = uv0.mean(axis=0)
        target = 0.5 * (m0 + camera.K[:2, 2])
        J = np.empty((2, 3))
        for j, e in enumerate((right, toward, up)):
            uv, _ = project(M, X0 + 0.01 * e, on_behind="nan")
            J[:, j] = (uv.mean(axis=0) - m0) / 0.01
        sol = lsq_linear(
            J, target - m0, bounds=([-bounds[0], -bounds[1], bounds[2]], [bounds[0], bounds[1], bounds[3]])
        )
        a = sol.x
        return a[0] * right + a[1] * toward + a[2] * up
