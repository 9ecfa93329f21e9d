"""The controller side of the loop (Fig. 2 of the paper): it gets camera images and encoder
readings, and its :class:`~viscut.sim.world.ControllerSetup` (the design and its *belief* of
the calibration), nothing else.

Per camera frame: marker detection and identity tracking (red feature markers predicted from
the deformation predictor, green knife markers from forward kinematics), the marker observer,
the deformation predictor driven by the knife pose from the encoders, the estimator (eq.
8-11), and online replanning (eq. 12-15). Per control period: the visual tracking controller
(eq. 24-29) on the observer's marker estimate and the current plan.

Once the markers are being tracked, detection looks only in windows around where they are
predicted (``_detect_near``): a window reaches the tracker's gate plus a marker's diameter
beyond the prediction, so it finds every blob the trackers could accept from the whole frame,
with the same centroid; the whole frame is searched at the first frame, before the object's
pose is known, and whenever a blob reaches a window's edge.

Calibration (``calibration_mode``):

* ``"given"``: the believed camera, object pose and knife mount are used as they are. The
  desired knife-marker images are the desired pose relative to the object projected through
  the believed M_o = Omega T_cam_world T_world_obj, so any calibration error moves the cut.
* ``"online"``: vision anchors the plan.

  1. At the first frame the knife markers are compared with their projection through the
     belief. If they miss by more than ``excite_above_px`` (RMS), the approach is put off by
     ``excitation`` seconds, and the arm runs the calibration motion
     (:class:`~viscut.controller.plan.excitation.ExcitationPlan`) in joint space (it needs no camera).
  2. The camera's intrinsics and pose in the robot base and the knife mount are estimated
     from the knife markers and forward kinematics over that motion
     (:func:`~viscut.controller.calib.calibrate_camera_arm`). A calibration that does not reproject within
     ``max_reprojection_px`` or whose standard deviations exceed ``max_position_sd`` /
     ``max_rotation_sd`` stops the run before the approach (``stopped: calibration did not
     converge ...``): no blind cut.
  3. While the knife is away, the object's pose in the camera T_cam_obj is estimated by PnP
     (:func:`~viscut.controller.calib.estimate_object_pose`) from the feature markers, all rest frames
     stacked, against the model's positions of the markers (rest shape plus the predictor's
     sag), then refined with the table prior (:func:`~viscut.controller.calib.refine_pose_with_prior`;
     later rest frames refine from the last refined pose: on the first 5, every 5th and the
     last before the approach). It is then held: the object is fixed on its support, and
     during the cut its markers move with a deformation the model predicts only
     approximately.
  4. M_o = K T_cam_obj: the desired knife-marker images (eq. 13-15) are computed through what
     the camera saw, so errors of the camera-to-base transform cancel to first order; the
     camera estimate enters only the Jacobians (eq. 20-22) and the prediction between frames.
  5. The touches (estimating ``estimator.mode``, after the calibration motion, within
     ``calibration.probe`` s before the approach): one camera cannot tell a uniform sag of the
     top from a lower object, nor either from the object sliding along the line of sight.
     The blade, held flat, is lowered slowly onto the top beyond each end of the path and a
     wrist force-torque sensor's readings give the height of the top node it met first
     (:mod:`viscut.controller.probe`, :meth:`_plan_probe`); the two heights join the table prior in the
     object's pose refinement. Frames during the touches are not rest frames.
  6. The sag: in an estimating mode the refinement also estimates how much of the model's
     vertical sag the object shows (:func:`~viscut.controller.calib.refine_pose_with_prior` with
     ``shape``); what the table leaves of the measured top is the sag, and the predictor's
     sag ratio m/k is scaled by it. The believed ratio is kept, with the reason in
     ``material_note``, when the sag is not resolved (a stiff object), when it would put the
     material more than ``MATERIAL_FACTOR`` from the belief (a table height or tilt that is
     off explains it better), without a table prior, or before the camera is calibrated.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.controller.calib import (
    CalibrationError,
    CameraEstimate,
    PoseEstimate,
    calibrate_camera_arm,
    estimate_object_pose,
    refine_pose_with_prior,
)
from viscut.camera import Camera, PointsBehindCamera, depth, project, projection_matrix
from viscut.deform import GRAVITY
from viscut.controller.control import (
    CommandHistory,
    ControllerGains,
    ControlOutput,
    JointTracker,
    JointVelocityTracker,
    MarkerObserver,
    VisualTrackingController,
    VisualVelocityController,
)
from viscut.controller.estimate import Estimator, EstimatorConfig, equilibrium_ratio, regressor
from viscut.geometry import inv_T, make_T
from viscut.controller.plan import PathPrediction, Planner
from viscut.controller.plan.excitation import ExcitationPlan, JointPath
from viscut.controller.probe import fit_touch
from viscut.controller.predict import DeformationPredictor
from viscut.robot import Arm
from viscut.controller.vision.markers import (
    Detections,
    DetectorConfig,
    Tracker,
    align_predictions,
    detect,
    detector_for,
    disc_shapes,
    match_aligned,
    overlapping,
)
from viscut.controller.setup import ControllerSetup

Array = NDArray[np.float64]

__all__ = ["ControllerSide", "FrameReport", "nominal_theta"]


def nominal_theta(c: ControllerSetup) -> Array:
    """theta = [alpha k, alpha m] (eq. 8) of the nominal material at the step size alpha that
    puts theta1 at half the stability bound (theta1 max_degree = 1/2)."""
    deg = int(np.bincount(c.mesh.edges.ravel()).max())
    th1 = 0.5 / deg
    ratio = float(c.mesh.node_mass.mean()) / c.stiffness
    return np.array([th1, th1 * ratio])


#: the sag measured with the touches and the object's pose (online mode) is used when it
#: exceeds this many standard deviations of what they resolve of it (the table's height held
#: as believed: its own sd is reported with the ratio); a sag at or below zero is refused
SAG_RESOLVED_SD = 1.0

#: the sag measured online is believed only if it puts the material within this factor of the
#: believed one (users misjudge a sponge's stiffness or density by a factor of about 2); beyond
#: it, a table height or tilt that is off explains the image better
MATERIAL_FACTOR = 3.0

#: the probing touch: the blade starts this far (m) above the believed surface and goes this
#: far below it (the believed surface may be off by the table's and the sag's errors); the
#: model's force is computed down to PROBE_MODEL_BELOW at PROBE_STEP
PROBE_ABOVE = 0.008
PROBE_BELOW = 0.004
PROBE_MODEL_BELOW = 0.009
PROBE_STEP = 2.5e-4
#: shares of the touch's time: to above the point, down (the measurement), up, back
PROBE_SHARES = (1.3, 2.0, 0.4, 1.3)
#: a touch is believed if the largest force read is this many times the sensor's noise and
#: the fit's sd is below PROBE_MAX_SD (m); its sd is taken as at least PROBE_SD_FLOOR (m)
PROBE_MIN_SNR = 5.0
PROBE_MAX_SD = 0.001
PROBE_SD_FLOOR = 1e-4
#: m: a believed material that sags less than this is too stiff for the sag to be measured:
#: no touch
PROBE_MIN_SAG = 1e-4
#: m: the touch's footprint stays this far inside the top face and from the markers' discs
PROBE_MARGIN = 0.003
#: s: without a calibration motion, the touches start this long after the first frame (the
#: object's pose from the rest frames first)
PROBE_REST = 0.5
#: s: the longest calibration motion planned for a camera that needs more than the designed poses
EXCITATION_MAX = 8.0
#: the touches' joint path may reach this fraction of the joints' speed limits
PROBE_MAX_SPEED = 0.8
#: m: the readings this far past the contact locate it (the face's first contact still local)
PROBE_COP_DEPTH = 0.0004

#: px: how far a rough calibration's aligned knife-marker prediction may lie from the
#: marker's track for windowed detection to stand for the whole frame
_ALIGN_SLACK_PX = 12.0
#: rest frames after which an object pose the default detector could not measure (none, or
#: above ``max_reprojection_px``) turns the run to the small-marker detector
SMALL_MARKER_FRAMES = 5


@dataclass
class FrameReport:
    """What the controller side made of one camera frame (for the records)."""

    feat_uv: Array  # (l, 2), NaN where missing
    feat_vis: NDArray[np.bool_]
    knife_uv: Array  # (3, 2)
    knife_vis: NDArray[np.bool_]
    feat_pred: Array  # (l, 3) predicted feature positions, F_o


class ControllerSide:
    """Everything the controller runs; see the module docstring."""

    def __init__(self, c: ControllerSetup, dt_control: float):
        self.c = c
        self.online = c.calibration_mode == "online"
        # the current calibration (belief, refined online)
        self.arm: Arm = c.arm
        self.camera: Camera = c.camera
        self.T_cam_obj = self.camera.T_cam_world @ c.T_world_obj
        self.camera_estimate: CameraEstimate | None = None
        self.object_estimate: PoseEstimate | None = None
        self._pose_camera: Camera | None = None  # the camera the last MAP object pose was made in
        self.calibration_reprojection_px = float("nan")  # knife markers through the belief, first frame
        self.stop_reason: str | None = None
        # safe stop: no knife marker seen for max_blind s in plunge or cut, or the
        # torques saturated for max_saturated s: withdraw along the blade's up direction, stop
        self.max_blind = float(c.controller.max_blind)
        self.max_saturated = float(c.controller.max_saturated)
        self._last_knife_seen: float | None = None
        self._t_first: float | None = None
        self.longest_blind = 0.0
        self._sat_since: float | None = None
        self.safe_stop: JointPath | None = None
        self._safe_reason = ""
        g = c.controller
        self.gains = ControllerGains(g.lambda_, g.kappa, g.k2, g.ki, damping=g.damping)
        self.ctl: VisualTrackingController | VisualVelocityController | None = None
        self.obs = MarkerObserver(self.arm, self.camera)
        self.joint = JointTracker(self.arm)
        # an arm that takes joint velocities: the velocity forms, closed on the configuration
        # predicted for when the command acts (the commands still in flight, ``hist``)
        self.velocity = c.command == "velocity"
        self.jvel = JointVelocityTracker(self.arm)
        self.hist = CommandHistory(self.arm.nv, c.actuation_latency if self.velocity else 0.0, dt_control)
        self.lead = self.hist.latency  # s: how far ahead the commands act
        self.excitation: ExcitationPlan | None = None
        self._excitations: tuple[ExcitationPlan, ...] = ()  # the calibration motions planned so far
        self._object_checked = False  # whether the object pose was checked at the approach
        self.r_knife = float(c.knife_marker_radius)
        self.r_feat = float(c.feat_radius)
        self.detector = DetectorConfig()
        #: whether the run detects with the detector made for small feature markers
        #: (:meth:`_small_detector`, taken by :meth:`_use_small_markers`)
        self.small_markers = False
        self.hidden_frames = 0
        nl = len(c.feat_rest)
        self.red = Tracker(nl)
        self.green = Tracker(3)
        self.theta_nominal = nominal_theta(c)
        e = c.estimator
        self.est = Estimator(
            EstimatorConfig(
                mode=e.mode,
                theta0=(float(e.theta0[0]), float(e.theta0[1])),
                scale=tuple(self.theta_nominal),
                gamma=e.gamma,
                gamma_paper=e.gamma_paper,
                B=e.B,
                forgetting=e.forgetting,
                max_degree=int(np.bincount(c.mesh.edges.ravel()).max()),
                theta_known=tuple(self.theta_nominal),
            )
        )
        self.ratio_nominal = float(self.theta_nominal[1] / self.theta_nominal[0])
        th0 = np.asarray(e.theta0, float)
        if e.mode == "known" or (self.online and e.mode != "none"):
            r0 = self.ratio_nominal
        else:
            r0 = float(th0[1] / th0[0]) if th0[0] > 0 else 0.0
        self.ratio = r0
        estimating = e.mode in ("rls", "gradient", "gradient_paper")
        self.estimate_ratio = estimating and not self.online
        # online: the sag ratio measured with the object's pose on the table (see the module
        # docstring); ``material_note`` says what became of it
        self.estimate_sag = estimating and self.online and r0 > 0 and c.planner.compensate_deformation
        self.material_note = (
            "believed material (estimator mode " + repr(e.mode) + ")"
            if not estimating
            else "believed material: no sag measured yet"
        )
        if estimating and self.online and not c.planner.compensate_deformation:
            self.material_note = "believed material: deformation compensation is off (the plan uses the rest shape)"
        if self.estimate_sag and c.table_sd is None:
            self.estimate_sag = False
            self.material_note = (
                "believed material: without the table prior the sag cannot be told apart from the object's height"
            )
        self.pred = DeformationPredictor(
            c.mesh,
            c.stiffness,
            c.blade,
            c.fracture_strain,
            c.feat_embed,
            c.traj_embed,
            ratio=r0,
            iterations=c.planner.predictor_iterations,
            gravity=c.gravity_obj,
            budget=c.planner.predictor_budget,
        )
        self._U = self.pred.unit_displacement(self.ratio_nominal) if self.estimate_ratio else None
        self._rest_uv: list[Array] = []
        self._rest_vis: list[NDArray[np.bool_]] = []
        self._calib_T: list[Array] = []  # flange poses (belief FK) during the calibration motion
        self._calib_uv: list[Array] = []
        self.ratio_sigma = np.inf
        # (l, 3) the feature markers at rest as the controller last anchored them (F_o): its
        # top surface, for the records
        self.feat_rest_believed = c.feat_rest.copy()
        # the probing touch (online, estimating): its joint path (the control path tracks it),
        # what the frame path records during its descent, and the fitted surface
        self.probe: JointPath | None = None
        self._probe_due = False  # a touch is scheduled and not yet planned or done
        self._probe_after = 0.0  # not planned before (s)
        self._probes: list[dict] = []  # the planned touches and their readings
        self._probed = False  # their fits are done
        self._touches: list[tuple] = []  # measured: (first node, its height (world, m), sd (m))
        self.touch_report: dict = {}
        self._sag_measured = False  # the ratio in use was measured (online)
        self.compensate = c.planner.compensate_deformation
        self.phases = c.phases
        self.planner: Planner | None = None
        self.dt = dt_control
        self.started = False
        self._hold_q: Array | None = None  # before the first frame's results arrive
        self._prev_feat: Array | None = None
        self._prev_nodes: Array | None = None
        rest = c.traj_embed.positions(c.mesh, c.mesh.node_rest)
        self._tan_rest = c.path(c.traj_sigma, 1)
        self._tan_rest /= np.linalg.norm(self._tan_rest, axis=1, keepdims=True)
        self._rest_pred = PathPrediction(c.traj_sigma, rest, np.tile([0.0, 0.0, 1.0], (len(rest), 1)), self._tan_rest)
        if self.online:
            self.pred.obj.settle(None)
        self._update_projections()
        self._load_control_kernels()

    def _load_control_kernels(self) -> None:
        """Run the visual control step's kernels once on throwaway objects, so that they are
        compiled or loaded from numba's cache now and not inside a control period. With the
        frames in a worker process the visual controller is built there, and the loop's
        process would otherwise load three kernels (``marker_kinematics``, ``observe``,
        ``vtc_core``) in its first visual control step, which takes 14-25 ms."""
        q = self.arm.neutral()
        qd = np.zeros(self.arm.nv)
        try:
            MarkerObserver(self.arm, self.camera).estimate(q, qd, self.arm.kinematics(q, qd))
            VisualTrackingController(self.arm, self.camera, self.gains, q)  # it takes one step itself
        except (PointsBehindCamera, FloatingPointError, np.linalg.LinAlgError):
            pass  # a warm-up only (markers behind the camera at this pose): the kernels ran

    # -- the current calibration -----------------------------------------------------------
    def _update_projections(self) -> None:
        self.M = self.camera.M()
        self.M_o = projection_matrix(self.camera.K, self.T_cam_obj)
        self.T_world_obj = self.camera.T_world_cam @ self.T_cam_obj
        self.T_obj_world = inv_T(self.T_world_obj)
        self.f_px = float(max(self.camera.K[0, 0], self.camera.K[1, 1]))
        if self.planner is not None:
            self.planner.M = self.M_o
        self.detector = self._small_detector() if self.small_markers else DetectorConfig()

    def _small_detector(self) -> DetectorConfig:
        """The detector for the smallest feature-marker image the believed geometry expects:
        the discs on the top seen at their angle
        (:func:`~viscut.controller.vision.markers.detector_for`); the default where its
        opening keeps them."""
        T_co = self.T_cam_obj
        f_cam = self.c.feat_rest @ T_co[:3, :3].T + T_co[:3, 3]
        if not np.all(f_cam[:, 2] > 1e-6):
            return DetectorConfig()
        S = disc_shapes(self.camera.K, f_cam, np.tile(T_co[:3, 2], (len(f_cam), 1)), self.r_feat)
        lam = np.linalg.eigvalsh(S)  # the squared semi-axes, ascending
        minor = np.sqrt(np.maximum(lam[:, 0], 0.0))
        area = np.pi * minor * np.sqrt(lam[:, 1])
        return detector_for(float(minor.min()), float(area.min()), "red")

    def _pnp_points(self) -> Array:
        """(l, 3) the feature markers where the plan puts them (F_o): the model's settled
        positions with compensation, the rest design without."""
        if not self.compensate:
            return self.c.feat_rest
        return self.pred.features.positions(self.c.mesh, self.pred.obj.node_pos)

    def _estimate_object(self) -> None:
        """The object's pose from the rest frames so far (online mode): PnP of the stacked
        frames, then (with the table prior) the MAP refinement on the mean image positions.
        With the prior, once a MAP pose exists for the current camera, the next refinement
        starts from it instead of a new PnP: the stacked PnP grows with every frame and is
        only the MAP's starting point."""
        uv = np.array(self._rest_uv)
        if self.c.table_sd is None or self._pose_camera is not self.camera:
            P = np.broadcast_to(self._pnp_points(), (len(uv),) + self.c.feat_rest.shape)
            try:
                est = estimate_object_pose(self.camera.K, P.reshape(-1, 3), uv.reshape(-1, 2), T_guess=self.T_cam_obj)
            except CalibrationError:
                return  # too few markers seen so far: keep the current estimate
            start = est.T_cam_obj
            fresh = True
        else:
            start, fresh = self.T_cam_obj, False
        if self.c.table_sd is not None:  # the object lies on the table: MAP with its height/tilt prior
            # the markers' mean image positions over the rest frames, weighted as one frame: the
            # marker model's errors are systematic and do not average out over frames, so N
            # stacked frames must not outweigh the prior N times; the believed placement on the
            # table (x, y, yaw) enters by its own sd, so the image and the belief are fused by
            # what each knows
            h, a = self.c.table_sd
            sp, sy = self.c.placement_sd
            with np.errstate(all="ignore"):
                mean_uv = np.nanmean(uv, axis=0)
            try:
                est = self._refine_on_table(mean_uv, (sp, sp, h, a, a, sy), start)
            except CalibrationError:
                if not fresh:
                    return
        self._pose_camera = self.camera
        self.object_estimate = est
        self.T_cam_obj = est.T_cam_obj
        self._update_projections()

    def _refine_on_table(self, mean_uv: Array, sd: tuple, start: Array) -> PoseEstimate:
        """The MAP object pose on the table; with ``estimate_sag`` (and a calibrated camera),
        jointly with the amount of the model's sag, which then scales the sag ratio."""
        K, T_cw, P = self.camera.K, self.camera.T_cam_world, self._pnp_points()
        calibrated = self.excitation is None or self.camera_estimate is not None
        touch = self._touch_constraint()

        def pose_only() -> PoseEstimate:
            return refine_pose_with_prior(K, T_cw, P, mean_uv, self.c.T_world_obj, sd, start, touch=touch)

        if not (self.estimate_sag and calibrated and touch is not None):
            # one camera alone does not resolve the sag (it slides the object along the line
            # of sight instead): without a touch the believed material stays
            return pose_only()
        # the model's sag of the markers at the current ratio (F_o), vertical only: the ratio
        # scales how far the top sinks; the markers' sideways spread under their own weight
        # depends on a Poisson effect the spring model gets only roughly (an FEM plant
        # spreads 0.6x as much for the same sag), and the image sees it better than the sag
        D = np.zeros_like(P)
        D[:, 2] = P[:, 2] - self.c.feat_rest[:, 2]
        # the sag is what the table leaves of the touched top
        est = refine_pose_with_prior(K, T_cw, P, mean_uv, self.c.T_world_obj, sd, start, shape=D, touch=touch)
        sag_mm = float(np.mean(-D[:, 2])) * 1e3
        scale = 1.0 + est.shape
        # what the image (and a touch, if there was one) resolves of the sag with the table's
        # height as believed: the table's own uncertainty is in the reported sd, not here
        if not scale > SAG_RESOLVED_SD * est.shape_sd_image:
            # a stiff object (the sag below what the image resolves), or a measured sag at or
            # below zero (the top above its rest height: the marker model does not fit); a
            # ratio measured before stays
            if not self._sag_measured:
                self.material_note = (
                    f"believed material: the sag is not measurable (measured "
                    f"{scale * sag_mm:.3f} mm against the believed material's {sag_mm:.3f} mm; "
                    f"resolved to {est.shape_sd_image * sag_mm:.3f} mm)"
                )
            return pose_only()
        implied = self.ratio * scale / self.ratio_nominal
        if not 1.0 / MATERIAL_FACTOR <= implied <= MATERIAL_FACTOR:
            # a material misjudged by more than that is less likely than a table prior that is
            # off (its height or tilt): the sag would absorb the table's error
            self.material_note = (
                f"believed material: the sag measured implies a material {implied:.2f}x the "
                f"believed one, beyond a factor {MATERIAL_FACTOR:g}; the object's height or tilt "
                "on the table is more likely off"
            )
            self.ratio = self.ratio_nominal
            self.ratio_sigma = np.inf
            self._sag_measured = False
            self.pred.set_ratio(self.ratio)
            return pose_only()
        # its sd: what the touches and the image resolve, and the table height's own sd
        self.ratio_sigma = self.ratio * float(np.hypot(est.shape_sd_image, sd[2] / max(sag_mm * 1e-3, 1e-12)))  # s^2
        self.ratio *= scale
        self._sag_measured = True
        self.pred.set_ratio(self.ratio)
        self.material_note = (
            f"sag ratio measured at rest: {self.ratio:.4g} s^2 (sd "
            f"{100 * self.ratio_sigma / self.ratio:.0f} % with the table height's), "
            f"{self.ratio / self.ratio_nominal:.3f}x the believed material's"
        )
        return est

    # -- the probing touch ------------------------------------------------------------------
    def _touch_constraint(self) -> list[tuple] | None:
        """The measured touches as :func:`~viscut.controller.calib.refine_pose_with_prior` takes them:
        for each, the top node the blade met first (the model's at the current ratio), its
        sag displacement, its measured height and the sd."""
        if not self._touches:
            return None
        pos, rest = self.pred.obj.node_pos, self.c.mesh.node_rest
        return [(pos[i], np.array([0.0, 0.0, pos[i, 2] - rest[i, 2]]), z, sd) for i, z, sd in self._touches]

    def _probe_place(self, point: Array, tan: Array, away: float) -> tuple[Array, Array] | None:
        """Where the blade, held flat, touches the top beyond one end of the path (``point``,
        the path's tangent ``tan`` there; ``away`` -1 at the start, +1 at the end: the side
        the footprint lies on): (R, X_R) in F_o, the blade's face level,
        its edge along the path, its footprint on the top face ``PROBE_MARGIN`` inside its
        border and from every feature marker's disc; centred on the path's line if there is
        room (a tilt then has no lever across the path), else beside it; None if no room."""
        c = self.c
        n = np.array([0.0, 0.0, 1.0])
        perp = np.cross(n, tan)
        L, H = c.blade.length, c.blade.height
        top = c.mesh.node_rest[np.unique(c.mesh.top_tris)]
        lo, hi = top[:, :2].min(axis=0) + PROBE_MARGIN, top[:, :2].max(axis=0) - PROBE_MARGIN
        feat = c.feat_rest[:, :2]
        for across in (-0.5, 0.0, -1.0):  # the edge's offset across the path, in blade heights
            for back in (0.005, 0.010, 0.015, 0.0, 0.020):
                for side in (-1.0, 1.0):
                    z = side * perp
                    # the footprint runs from X_R back along -tan by L
                    X_R = point - back * tan if away < 0 else point + (back + L) * tan
                    X_R = X_R + across * H * z
                    corners = np.array([X_R[:2] + a * -L * tan[:2] + b * H * z[:2] for a in (0, 1) for b in (0, 1)])
                    if np.any(corners < lo) or np.any(corners > hi):
                        continue
                    rel = feat - X_R[:2]
                    u = np.clip(-(rel @ tan[:2]), 0.0, L)
                    v = np.clip(rel @ z[:2], 0.0, H)
                    nearest = X_R[:2] - u[:, None] * tan[:2] + v[:, None] * z[:2]
                    if np.min(np.linalg.norm(feat - nearest, axis=1)) < self.r_feat + PROBE_MARGIN:
                        continue
                    return np.column_stack([tan, np.cross(z, tan), z]), X_R
        return None

    def _skip_probe(self, reason: str) -> None:
        """No touch: the reason goes into the report, and the believed material stays."""
        self.touch_report = {"status": f"skipped: {reason}"}
        self.material_note = f"believed material: no touch ({reason})"

    def _plan_probe(self, t: float, q: Array) -> None:
        """Plan the touches (once the camera is calibrated and the object's pose measured in
        it): the blade, held flat (its face level), is lowered slowly onto the top beyond each
        end of the path (:meth:`_probe_place`) from ``PROBE_ABOVE`` above the believed surface
        to ``PROBE_BELOW`` below it; its face presses the material without cutting it. Two
        touches give the top's height and its slope along the path; the arm then goes back to
        where it was. The model's force on the blade over the first descent is computed now,
        on a copy of the predictor's object (its slope against the measured one says how stiff
        the material is against the belief; :mod:`viscut.controller.probe`)."""
        self._probe_due = False
        c = self.c
        t0 = t + 1.0 / c.vision_hz
        t_end = self.phases.start - 0.2
        if t_end - t0 < 1.0:
            self._skip_probe(f"{t_end - t0:.2f} s left for it before the approach")
            return
        pos = self.pred.obj.node_pos
        sag = float(np.mean(self.c.feat_rest[:, 2] - self.pred.features.positions(c.mesh, pos)[:, 2]))
        if sag < PROBE_MIN_SAG:
            self._skip_probe(f"the believed material sags {sag * 1e3:.3f} mm: too stiff to sag measurably")
            return
        traj = c.traj_embed.positions(c.mesh, pos)
        ends = [(traj[0], self._tan_rest[0], -1.0), (traj[-1], self._tan_rest[-1], 1.0)]
        n = np.array([0.0, 0.0, 1.0])
        T_wo = self.T_world_obj
        top = np.unique(c.mesh.top_tris)
        touches: list[dict[str, Any]] = []
        qs, q_prev = [q], q
        for point, tan, away in ends:
            place = self._probe_place(point, tan, away)
            if place is None:
                continue
            R, X_R = place
            X_R = X_R.copy()
            X_R[2] = point[2]  # on the believed surface there
            try:
                q_above = self.arm.ik(T_wo @ make_T(R, X_R + PROBE_ABOVE * n), q_prev, tol=1e-7)
                q_below = self.arm.ik(T_wo @ make_T(R, X_R - PROBE_BELOW * n), q_above, tol=1e-7)
            except Exception:  # out of reach: this touch is left out
                continue
            rel = c.mesh.node_rest[top, :2] - X_R[:2]
            u, v = -(rel @ R[:2, 0]), rel @ R[:2, 2]
            under = top[(u >= 0) & (u <= c.blade.length) & (v >= 0) & (v <= c.blade.height)]
            if not len(under):
                under = top[[int(np.argmin(np.linalg.norm(rel, axis=1)))]]
            node = int(under[np.argmax(pos[under, 2])])  # the model's highest: the first met
            surf = T_wo[:3, :3] @ pos[node] + T_wo[:3, 3]
            touches.append(
                {
                    "R": R,
                    "X_R": X_R,
                    "node": node,
                    "under": under,
                    "z_surface": float(surf[2]),
                    "h_offset": float(X_R[2] - pos[node, 2]),
                    "h": [],
                    "f": [],
                    "wrench": [],
                    "X_w": [],
                }
            )
            qs += [q_above, q_below, q_above]
            q_prev = q_above
        if not touches:
            self._skip_probe(
                "no room for the blade on the top beyond the path's ends, away from the markers, or out of reach"
            )
            return
        qs.append(q)
        seq = [PROBE_SHARES[0]] + [PROBE_SHARES[1], PROBE_SHARES[2], PROBE_SHARES[0]] * len(touches)
        shares = np.array(seq[:-1] + [PROBE_SHARES[3]])
        path = JointPath.timed(qs, t0, (t_end - t0) * shares / shares.sum(), self.arm.qd_limit)
        if path.peak_velocity_ratio > PROBE_MAX_SPEED:
            self._skip_probe(
                f"{t_end - t0:.2f} s is too short for the touches (joint speed "
                f"{path.peak_velocity_ratio:.2f} of the limits)"
            )
            return
        for i, tc in enumerate(touches):
            tc["t_down"] = (float(path.knots[1 + 3 * i]), float(path.knots[2 + 3 * i]))
        # the model's force over the first descent, heights above its first node
        tc = touches[0]
        heights = np.arange(PROBE_ABOVE, -PROBE_MODEL_BELOW - 1e-9, -PROBE_STEP)
        obj = copy.deepcopy(self.pred.obj)
        f_model = []
        for h in heights:
            rep = obj.settle(make_T(tc["R"], tc["X_R"] + h * n), 0.0)
            f_model.append(float(T_wo[2, :3] @ rep.contact.force))
        tc["h_model"], tc["f_model"] = heights + tc["h_offset"], np.array(f_model)
        self._probes = touches
        self.probe = path
        self.touch_report = {"status": "planned", "touches": len(touches)}

    def _probe_record(self, t: float, q: Array, force: Array | None) -> None:
        """One frame of the touches: during a descent, the blade face's height above the
        node it should meet first (encoders, calibrated mount) and the force-torque sensor's
        reading; after the last descent, the fits (once)."""
        if not self._probes:
            return
        for tc in self._probes:
            t_a, t_b = tc["t_down"]
            if t_a <= t <= t_b and force is not None:
                T_wk = self.arm.knife_pose(q)
                w = np.asarray(force, dtype=float)
                tc["h"].append(float(T_wk[2, 3]) - tc["z_surface"])
                tc["f"].append(float(w[2]))
                tc["wrench"].append(w.copy())
                tc["X_w"].append(T_wk[:3, 3].copy())
        if t > self._probes[-1]["t_down"][1] and not self._probed:
            self._finish_probe()

    def _finish_probe(self) -> None:
        """Fit each touch's contact (:func:`~viscut.controller.probe.fit_touch`): the face meets the
        first node at its contact radius above it. The touches resolved give the object's pose
        measured heights (and the sag what the table leaves of them)."""
        self._probed = True
        sigma = max(self.c.force_sigma, 1e-6)
        r0 = self.c.blade.contact_radius
        reports: list[dict[str, Any]] = []
        for tc in self._probes:
            if len(tc["h"]) < 8:
                reports.append({"status": f"no measurement ({len(tc['h'])} readings)"})
                continue
            fit = fit_touch(np.array(tc["h"]), np.array(tc["f"]), noise=sigma)
            rep: dict[str, Any] = {
                "offset_mm": round((fit.contact - r0) * 1e3, 4),
                "sd_mm": round(min(fit.sd, 1.0) * 1e3, 4),
                "peak_force_n": round(fit.peak, 5),
                "rms_n": round(fit.rms, 5),
                "readings": len(tc["h"]),
            }
            if "f_model" in tc:
                model = fit_touch(tc["h_model"], tc["f_model"], noise=1e-6)
                rep["model_offset_mm"] = round((model.contact - r0) * 1e3, 4)
                rep["stiffness_ratio"] = round(fit.slope / model.slope, 4) if model.slope > 0 else None
            inside = tc["h"][-1] + PROBE_STEP < fit.contact < tc["h"][0] - PROBE_STEP
            if not (fit.peak >= PROBE_MIN_SNR * sigma and fit.sd <= PROBE_MAX_SD and inside):
                reports.append({"status": "no contact resolved", **rep})
                continue
            node = self._first_node(tc, fit.contact, sigma)
            node = tc["node"] if node is None else node
            self._touches.append((node, tc["z_surface"] + fit.contact - r0, max(fit.sd, PROBE_SD_FLOOR)))
            reports.append({"status": "measured", "node": node, **rep})
        n_ok = sum(r["status"] == "measured" for r in reports)
        self.touch_report = {"status": f"{n_ok} of {len(reports)} touches measured", "touches": reports}
        if n_ok:
            self._reanchor()
        else:
            self.material_note = f"believed material: no touch measured ({self.touch_report['status']})"

    def _first_node(self, tc: dict, contact: float, sigma: float) -> int | None:
        """The top node the blade's face met first, from where the sensor's torque puts the
        force's line of action on the readings just past the contact (the face may not lie
        quite level on the true top: a believed tilt that is off makes it meet the material at
        an edge first); None if the force there is too weak to say."""
        h = np.array(tc["h"])
        wr = np.array(tc["wrench"])
        X = np.array(tc["X_w"])
        sel = (h <= contact) & (h >= contact - PROBE_COP_DEPTH) & (wr[:, 2] >= PROBE_MIN_SNR * sigma)
        if not np.any(sel):
            return None
        f, m = wr[sel, :3], wr[sel, 3:]
        r = np.cross(f, m) / np.sum(f * f, axis=1)[:, None]  # the line of action's point nearest X_R
        wgt = f[:, 2] ** 2
        p_w = np.sum((X[sel] + r) * wgt[:, None], axis=0) / wgt.sum()
        p_o = self.T_obj_world[:3, :3] @ p_w + self.T_obj_world[:3, 3]
        under = tc["under"]
        d = np.linalg.norm(self.c.mesh.node_rest[under, :2] - p_o[:2], axis=1)
        return int(under[int(np.argmin(d))])

    def _reanchor(self) -> None:
        """The object's pose and the predictor's anchor again from the rest frames so far."""
        self._estimate_object()
        self._anchor_predictor(np.array(self._rest_uv), np.array(self._rest_vis))

    def _anchor_predictor(self, uv: Array, vis: NDArray[np.bool_]) -> None:
        """The incremental prediction anchored on the mean measured rest positions (f, l, 2)
        of the frames seen (f, l) so far, in the current object pose."""
        with np.errstate(all="ignore"):
            mean_uv = np.nanmean(np.where(vis[:, :, None], uv, np.nan), axis=0)
        self.pred.start(mean_uv, self.M_o, np.any(vis, axis=0))
        self.feat_rest_believed = self.pred.rest_features()

    def _calibrate_camera(self, t: float, q: Array) -> None:
        """Camera and knife mount from the calibration motion (online mode). An estimate
        whose covariance is above the limits, with time left of ``EXCITATION_MAX``, gets one
        more motion planned through it (for its own residual's noise), and all the frames are
        calibrated again at its end."""
        c = self.c
        n = len(self._calib_T)
        try:
            est = calibrate_camera_arm(
                np.array(self._calib_T),
                c.arm.markers_knife,
                np.array(self._calib_uv),
                self.camera.K,
                self.arm.T_flange_knife,
                (self.camera.width, self.camera.height),
                dist0=self.camera.dist,
                lens_sd=c.lens_sd,
            )
        except CalibrationError as e:
            self.stop_reason = f"calibration did not converge ({e}; {n} frames)"
            return
        sd = est.sd
        figures = (
            f"reprojection {est.rms_px:.2f} px, camera position sd {sd['position'] * 1e3:.2f} mm, "
            f"rotation sd {np.degrees(sd['rotation']):.3f} deg, focal sd {sd['focal'] * 100:.2f} %, "
            f"{est.n_frames} frames"
        )
        # an estimate above the limits (noisier markers than the motion was planned for) gets
        # one more motion, if time is left, before the limits decide; a second motion for an
        # estimate already within them was measured to cost the cut more than it gave
        rms_ok = est.rms_px <= c.max_reprojection_px
        pos_ok = sd["position"] <= c.max_position_sd
        rot_ok = sd["rotation"] <= c.max_rotation_sd
        left = EXCITATION_MAX - sum(p.t_end - p.t0 for p in self._excitations)
        if not (pos_ok and rot_ok) and rms_ok and left >= 1.5 and len(self._excitations) == 1:
            self._excite_again(t, q, est, left)
            return
        checks = (
            (
                rms_ok,
                f"reprojection {est.rms_px:.3g} px above calibration.max_reprojection_px ({c.max_reprojection_px:g})",
            ),
            (pos_ok, f"position sd {sd['position']:.3g} m above calibration.max_position_sd ({c.max_position_sd:g})"),
            (rot_ok, f"rotation sd {sd['rotation']:.3g} rad above calibration.max_rotation_sd ({c.max_rotation_sd:g})"),
        )
        over = [why for ok, why in checks if not ok]
        if over:
            lens = (
                f", the lens estimated (k1 sd {sd['k1']:.3f}), which widens the pose's sd"
                if sd.get("k1", 0.0) > 0
                else ""
            )
            self.stop_reason = f"calibration did not converge ({figures}{lens}; {'; '.join(over)})"
            self.camera_estimate = est
            return
        self.camera_estimate = est
        self.camera = est.camera(self.camera.width, self.camera.height)
        self.arm = c.arm.with_mount(est.T_flange_knife) if est.T_flange_knife is not None else self.arm
        # the object pose the controller believes in the world stays where the belief put it
        # until PnP (below) measures it in the new camera
        self.T_cam_obj = self.camera.T_cam_world @ self.T_world_obj
        self.obs.set_model(self.arm, self.camera, est.sd, hold=True)
        self.joint.arm = self.arm
        self.jvel.arm = self.arm
        self._update_projections()

    # -- per frame -------------------------------------------------------------------------
    def _rest_update(self, t: float, fuv: Array, fvis: NDArray[np.bool_]) -> None:
        """While the knife is away: (given mode) the equilibrium ratio r = theta2/theta1 from
        all frames so far (:func:`~viscut.controller.estimate.equilibrium_ratio`), (online mode) the
        object's pose by PnP; then the incremental prediction re-anchored on the mean measured
        positions.

        The object pose is estimated on each of the first 5 rest frames, then on every 5th,
        at once when the camera estimate changed (the calibration motion ended), and always on
        the last one before the approach (one more frame in a mean over many moves
        the pose by little, and the plan of the approach uses the last)."""
        if self.online and len(self._rest_uv) == SMALL_MARKER_FRAMES and not self._object_measured():
            if self._use_small_markers():
                return
        self._rest_uv.append(np.where(fvis[:, None], fuv, np.nan))
        self._rest_vis.append(fvis.copy())
        n = len(self._rest_uv)
        last = t + 1.0 / self.c.vision_hz >= self.phases.t_approach
        if self.online and (n <= 5 or n % 5 == 0 or last or self._pose_camera is not self.camera):
            self._estimate_object()
        uv = np.array(self._rest_uv)
        vis = np.array(self._rest_vis)
        if self.estimate_ratio and self._U is not None:
            r, sig = equilibrium_ratio(self.M_o, uv, self.c.feat_rest, self._U, vis)
            self.ratio, self.ratio_sigma = max(r, 0.0), sig
            self.pred.set_ratio(self.ratio)
            self.material_note = (
                f"sag ratio measured at rest through the given calibration: {self.ratio:.4g} s^2, "
                f"{self.ratio / self.ratio_nominal:.3f}x the believed material's"
            )
        self._anchor_predictor(uv, vis)

    def _object_measured(self) -> bool:
        """Whether the object's pose is measured in the current camera within
        ``max_reprojection_px``."""
        est = self.object_estimate
        return self._pose_camera is self.camera and est is not None and bool(est.rms_px <= self.c.max_reprojection_px)

    def _use_small_markers(self) -> bool:
        """Turn the run to the small-marker detector (:meth:`_small_detector`), if the believed
        geometry asks for one: the feature markers image too thin for the default detector's opening,
        which then finds too few of them, or fragments, for the object's pose. The rest frames
        so far are dropped and the pose is measured afresh from the frames that follow. The
        switch is for the whole run, and only then: where the default detector measures the
        pose, its opening, which removes stray pixels and the slivers of a marker the blade
        half hides, is kept."""
        if self._small_detector() == DetectorConfig():
            return False
        self.small_markers = True
        self._rest_uv.clear()
        self._rest_vis.clear()
        self._pose_camera = None
        self.object_estimate = None
        self.T_cam_obj = self.camera.T_cam_world @ self.c.T_world_obj  # the believed pose again
        self._update_projections()
        return True

    def _check_object_measured(self) -> None:
        """Before the plunge (online mode): no cut on the believed object pose, since the plan
        is anchored on the measured one; stop, saying why, if it was not measured or its
        markers do not reproject within ``max_reprojection_px``."""
        if self.stop_reason is not None:
            return
        vis = np.array(self._rest_vis) if self._rest_vis else np.zeros((1, len(self.c.feat_rest)), bool)
        seen = int(np.floor(np.median(vis.sum(axis=1))))
        est = self.object_estimate
        if self._pose_camera is not self.camera or est is None:
            self.stop_reason = (
                f"object pose not measured: {seen} of {vis.shape[1]} feature markers found apart in "
                "the image at rest (from this camera they are too small or oblique to detect, overlap, "
                "or leave the image); place the camera higher or nearer (camera.position)"
            )
        elif not est.rms_px <= self.c.max_reprojection_px:
            self.stop_reason = (
                f"object pose not measured: its feature markers reproject at {est.rms_px:.2f} px RMS, "
                f"above {self.c.max_reprojection_px:g} (from this camera {seen} of {vis.shape[1]} are found "
                "apart: too small or oblique to detect, overlapping, or out of the image); place the "
                "camera higher or nearer (camera.position)"
            )

    def _prediction(self) -> PathPrediction:
        if not self.compensate:
            return self._rest_pred
        R, tg, N = self.pred.trajectory_now(self._tan_rest)
        return PathPrediction(self.c.traj_sigma, R, N, tg)

    def _first_frame(self, t: float, q: Array, kdet: Array) -> None:
        """Decide whether to run the calibration motion (online mode)."""
        y_b = project(self.M, self.arm.markers(q))[0]
        match = match_aligned(y_b, kdet, 3.0)
        if np.all(np.isfinite(match)):
            self.calibration_reprojection_px = float(np.sqrt(np.mean(np.sum((match - y_b) ** 2, axis=1))))
        c = self.c
        probe = c.probe if self.estimate_sag else 0.0
        self._probe_due = probe > 0
        self.touch_report = {"status": "scheduled"} if probe > 0 else {"status": "off"}
        excite = (
            self.online and c.excitation > 0 and not (self.calibration_reprojection_px <= c.excite_above_px)
        )  # NaN (not seen) excites too
        if excite:
            self.excitation = self._plan_excitation(t, q, c.excitation)
            self.phases = c.phases.shifted(self.excitation.t_end + probe)
        elif probe > 0:
            # no calibration motion: the touches once a few rest frames have given the pose
            self._probe_after = t + PROBE_REST
            self.phases = c.phases.shifted(t + PROBE_REST + probe)

    @property
    def calibration_motions(self) -> tuple[ExcitationPlan, ...]:
        """The calibration motions planned so far (online mode): none, one, or two when the
        first estimate's covariance asked for more. (A controller that adopted its state from
        another, as the real-time runner's control process does, knows the last one.)"""
        known = list(self._excitations)
        if self.excitation is not None and all(p is not self.excitation for p in known):
            known.append(self.excitation)
        return tuple(known)

    def _excite_again(self, t: float, q: Array, est: CameraEstimate, left: float) -> None:
        """A second calibration motion, planned through the first estimate for its noise."""
        c = self.c
        camera = est.camera(self.camera.width, self.camera.height)
        arm = c.arm.with_mount(est.T_flange_knife) if est.T_flange_knife is not None else self.arm
        plan = self._plan_excitation(
            t, q, min(c.excitation, left), camera=camera, arm=arm, sigma_px=max(est.rms_px, 0.3), max_duration=left
        )
        self.excitation = plan
        probe = c.probe if self.estimate_sag else 0.0
        self.phases = c.phases.shifted(plan.t_end + probe)

    def _plan_excitation(
        self,
        t: float,
        q: Array,
        duration: float,
        camera: Camera | None = None,
        arm: Arm | None = None,
        sigma_px: float | None = None,
        max_duration: float | None = None,
    ) -> ExcitationPlan:
        """The calibration motion from ``q`` at ``t`` for the believed camera: the designed
        poses, and as many more as the camera's view needs for the covariance limits
        (up to ``EXCITATION_MAX`` s in all), the blade kept 2 cm above the object's top."""
        c = self.c
        top = float((self.T_world_obj[:3, :3] @ c.feat_rest.T).T[:, 2].max() + self.T_world_obj[2, 3])
        plan = ExcitationPlan(
            arm or self.arm,
            q,
            t,
            duration,
            camera=camera or self.camera,
            sd_limit=(c.max_position_sd, c.max_rotation_sd),
            floor_z=top + 0.02,
            max_duration=max(EXCITATION_MAX, duration) if max_duration is None else max_duration,
            vision_hz=c.vision_hz,
            lens_sd=c.lens_sd,
            table_points=c.feat_rest @ self.T_world_obj[:3, :3].T + self.T_world_obj[:3, 3],
            **({} if sigma_px is None else {"sigma_px": sigma_px}),
        )
        self._excitations = self._excitations + (plan,)  # replaced, not changed: sent as new state
        return plan

    def _start_visual(self, t: float, q: Array) -> None:
        """Hand over to the visual tracking controller: plan from the knife's pose now."""
        T_ok = self.T_obj_world @ self.arm.knife_pose(q)
        self.ctl = (
            VisualVelocityController(self.arm, self.camera, self.gains)
            if self.velocity
            else VisualTrackingController(self.arm, self.camera, self.gains, q)
        )
        # each frame's new plan is blended in over 0.1 s (or one frame interval, if longer): a
        # burst of predicted cuts can move the predicted path by a millimetre between two
        # frames, and blending that in over one 30 Hz frame saturated the arm's torques
        # (stiff sponge: depth error max 1.37 mm; over 0.1 s: 0.37 mm)
        self.planner = Planner(
            self.M_o,
            np.eye(4),
            self.arm.markers_knife,
            self.phases,
            self.c.depth,
            T_ok,
            blend=max(0.1, 1.0 / self.c.vision_hz),
        )

    def _detect_near(
        self, img: NDArray[np.uint8], uv: Array, r_px: Array, slack: Array | float = 0.0
    ) -> Detections | None:
        """Detection in windows around the predicted markers, or None (detect on
        the whole frame) when a prediction is unknown or a blob reaches a window's edge.

        A window reaches the trackers' gate plus the marker's diameter (plus ``slack`` px, per
        marker, for a prediction that may still move by that much) beyond its prediction.
        The trackers accept only a detection within the gate of a prediction, so every blob
        they could accept from the whole frame lies wholly inside a window and is found there
        with the same centroid; blobs elsewhere in the frame are never looked at."""
        if not np.all(np.isfinite(uv)) or not np.all(np.isfinite(r_px)):
            return None
        half = max(self.green.gate, self.red.gate) + 2.0 * r_px + 8.0 + slack
        uv = self.camera.distort(uv)  # the windows are in the raw image
        det = detect(img, self.detector, np.column_stack([uv - half[:, None], uv + half[:, None]]))
        return None if det.clipped else det

    def _points(self, det: Detections) -> tuple[Array, Array]:
        """The knife (green) and feature (red) markers' detected centres, undistorted with
        the believed lens: ideal pinhole points, as every equation downstream takes them."""
        return self.camera.undistort(det.points("green")), self.camera.undistort(det.points("red"))

    def on_frame(
        self,
        t: float,
        img: NDArray[np.uint8],
        q: Array,
        qd: Array,
        t_now: float | None = None,
        force: Array | None = None,
    ) -> FrameReport:
        """A camera frame captured at time t with the encoders reading q, qd at capture.

        ``t_now``: when its results take effect (the frame processed late, e.g. after the
        camera's latency); the new plan is blended in from then. Everything else uses the
        capture time and the capture-time encoders, so a late frame is a correct, older
        measurement, not a wrong current one. ``force``: the wrist force-torque sensor's
        reading at capture (6,): the object's force on the blade (N) and its torque about the
        cutting point X_R (N m), robot base axes; used by the probing touches."""
        calibrating = self.excitation is not None and t < self.phases.start
        T_wk = self.arm.knife_pose(q)
        T_ok = self.T_obj_world @ T_wk
        # knife markers: predicted from the encoders (plus the observer's tracked offset)
        y_pred = self.obs.predict_image(q)
        # before the approach the knife calibrates or touches the top: the predictor and the
        # estimator follow it from the approach on
        away = t < self.phases.start and (self.excitation is not None or self._probe_due or self.probe is not None)
        if self.started and not away:  # deformation predictor with the knife where the encoders say
            self.pred.update(T_ok, t, self.est.theta)
        f_pred = self.pred.features_now()
        f_uv = project(self.M_o, f_pred, on_behind="nan")[0]
        X_k = (T_wk[:3, :3] @ self.arm.markers_knife.T).T + T_wk[:3, 3]
        z_k, z_f = depth(self.M, X_k), depth(self.M_o, f_pred)
        r_px = self.f_px * np.concatenate([self.r_knife / z_k, self.r_feat / z_f])
        # before any marker was seen, or while a rough calibration is being refined, the
        # predictions are first aligned on the detections by a 2D similarity
        aligned_k = not self.obs.has_offset or (calibrating and self.camera_estimate is None)
        aligned_f = self.online and self.object_estimate is None
        det = None
        k_guess = None  # windows around the knife markers' tracks instead of their predictions
        if self.started and not aligned_f:
            if not aligned_k:
                det = self._detect_near(img, np.vstack([y_pred, f_uv]), r_px)
            elif self.green.visible is not None and self.green.visible.all():
                # a rough calibration: the prediction is aligned on the detections below, so
                # look around where the tracks go (constant velocity), with room for the
                # aligned prediction to differ; checked after the alignment
                k_guess = self.green.predict(t)
                slack = np.concatenate([np.full(3, _ALIGN_SLACK_PX), np.zeros(len(f_uv))])
                det = self._detect_near(img, np.vstack([k_guess, f_uv]), r_px, slack)
        if det is None:
            k_guess = None
            det = detect(img, self.detector)
        kdet, fdet = self._points(det)
        if not self.started:
            self._first_frame(t, q, kdet)
            calibrating = self.excitation is not None and t < self.phases.start
            aligned_k = not self.obs.has_offset or (calibrating and self.camera_estimate is None)
        if aligned_k:
            y_al = align_predictions(y_pred, kdet)
            if k_guess is not None and not np.all(np.linalg.norm(y_al - k_guess, axis=1) <= _ALIGN_SLACK_PX):
                det = detect(img, self.detector)  # the windows may not hold what the alignment needs
                kdet, fdet = self._points(det)
                y_al = align_predictions(y_pred, kdet)
            y_pred = y_al
        kuv, kvis = self.green.update(t, kdet, y_pred)
        # feature markers: tracked against the predictor's positions
        if aligned_f:
            f_uv = align_predictions(f_uv, fdet)
        fuv, fvis = self.red.update(t, fdet, f_uv)
        # markers whose predicted discs overlap in the image (the knife seen end-on, a knife
        # marker in front of a feature marker) give biased centroids: treat them as missing
        # a knife marker in front of a feature marker stays measured (colours keep them apart)
        # the feature markers are discs on the top: seen at an angle, ellipses
        T_co = self.T_cam_obj
        f_cam = f_pred @ T_co[:3, :3].T + T_co[:3, 3]
        shapes = np.full((3 + len(f_pred), 2, 2), np.nan)
        shapes[3:] = disc_shapes(self.camera.K, f_cam, np.tile(T_co[:3, 2], (len(f_pred), 1)), self.r_feat)
        hidden = overlapping(
            np.vstack([y_pred, f_uv]),
            r_px,
            depths=np.concatenate([z_k, z_f]),
            colours=np.repeat([0, 1], [3, len(z_f)]),
            shapes=shapes,
        )
        kvis = kvis & ~hidden[:3]
        fvis = fvis & ~hidden[3:]
        kuv[~kvis] = np.nan
        fuv[~fvis] = np.nan
        self.hidden_frames += int(hidden.any())
        self.obs.measure(t, q, np.where(kvis[:, None], kuv, 0.0), kvis)
        self._watch_vision(t, q, bool(kvis.any()))
        if calibrating:
            if self.camera_estimate is None and self.stop_reason is None:
                self._calib_T.append(self.arm.flange_pose(q))
                self._calib_uv.append(self.camera.distort(kuv))  # raw: the lens is estimated too
                if self.excitation is not None and t >= self.excitation.motion_end:
                    self._calibrate_camera(t, q)
        # the object's pose is measured at rest until the approach ends (or the touches begin):
        # checked before the plunge, the knife still above the object
        if self.online and not self._object_checked and t + 1.0 / self.c.vision_hz >= self.phases.t_approach:
            self._object_checked = True
            self._check_object_measured()
        probing = self.probe is not None and t < self.phases.start
        if probing:
            self._probe_record(t, q, force)
        elif t < self.phases.t_approach and not self._probed:  # the knife away: the sag / the object's pose
            self._rest_update(t, fuv, fvis)
        if (
            self._probe_due
            and (self.camera_estimate is not None or self.excitation is None)
            and t >= self._probe_after
            and self.stop_reason is None
        ):
            self._plan_probe(t, q)
        feat_now = self.pred.features_now()
        if self.started and not away and self._prev_nodes is not None and self._prev_feat is not None:
            # estimator, eq. (9)-(11): P(t-1) the previous prediction, S at the t-1 nodes
            S = self.pred.feature_delta_sums(self._prev_nodes)
            e0, W = regressor(
                self.M_o, np.where(fvis[:, None], fuv, 0.0), self._prev_feat, S, self.T_obj_world[:3, :3] @ GRAVITY
            )
            self.est.update(e0, W, fvis)
        self._prev_feat = feat_now
        self._prev_nodes = self.pred.obj.node_pos.copy()
        # the visual controller takes over once the camera is calibrated (it holds the knife
        # still until the approach) or at once when no calibration motion is run
        if (
            (not calibrating or self.camera_estimate is not None)
            and self.stop_reason is None
            and not self._probe_due
            and not (self.probe is not None and t < self.probe.motion_end)
        ):
            if self.planner is None:
                self._start_visual(t, q)
            assert self.planner is not None
            # replanned at every frame; without compensation the prediction is the rest shape
            self.planner.replan(t, self._prediction(), t_now)
            self.planner.collapse(t)
            # the control steps until a few frames later read the plan from a table
            t_eff = t if t_now is None else max(t, t_now)
            self.planner.precompute(t_eff + self.lead, 3.0 / self.c.vision_hz, self.dt)
        self.started = True
        return FrameReport(fuv, fvis, kuv, kvis, feat_now)

    # -- what the frame path hands to the control path ---------------------------------------
    #: attributes a frame changes in place or replaces and that the control path, the loop or
    #: the run's records read: sent after every frame when the frame path runs in another
    #: process (:mod:`viscut.sim.frame_path`)
    FRAME_STATE = (
        "obs",
        "planner",
        "est",
        "phases",
        "started",
        "stop_reason",
        "ratio",
        "ratio_sigma",
        "material_note",
        "feat_rest_believed",
        "touch_report",
        "hidden_frames",
        "small_markers",
        "longest_blind",
        "calibration_reprojection_px",
        "T_cam_obj",
        "joint",
        "jvel",
    )
    #: attributes a frame only ever replaces (sent when replaced): the calibration, the
    #: calibration motion, the visual controller (created once, then stepped by the control
    #: path alone) and a safe stop the frame path began
    FRAME_STATE_NEW = (
        "arm",
        "camera",
        "camera_estimate",
        "object_estimate",
        "excitation",
        "_excitations",
        "probe",
        "ctl",
        "safe_stop",
    )

    def frame_state(self, sent: dict) -> dict:
        """The state the last frame left for the control path (see :attr:`FRAME_STATE`);
        ``sent`` holds what was handed over before and is updated."""
        st = {n: getattr(self, n) for n in self.FRAME_STATE}
        for n in self.FRAME_STATE_NEW:
            v = getattr(self, n)
            if n not in sent or sent[n] is not v:
                st[n] = v
                sent[n] = v
        if "safe_stop" in st:
            st["_safe_reason"] = self._safe_reason
        st["_pred_pos"] = self.pred.obj.node_pos  # the predicted object (the run's 3D log)
        return st

    def adopt_frame_state(self, st: dict) -> None:
        """Take the state a frame processed elsewhere left (:meth:`frame_state`), as if
        :meth:`on_frame` had run here. What the control path decided itself stays: a safe
        stop it began (torque saturation) and a stop reason it set."""
        st = dict(st)
        safe, reason = st.pop("safe_stop", None), st.pop("_safe_reason", None)
        if safe is not None and self.safe_stop is None:
            self.safe_stop, self._safe_reason = safe, reason
        if self.stop_reason is not None:
            st.pop("stop_reason", None)
        self.pred.obj.node_pos = st.pop("_pred_pos")
        for n, v in st.items():
            setattr(self, n, v)
        self._update_projections()

    def phase(self, t: float) -> str:
        """The controller's phase at time t (its schedule, after any calibration motion;
        ``"calibrate"`` until the first frame's results arrive, the arm held; ``"withdraw"``
        once a safe stop has begun)."""
        if self.safe_stop is not None and t >= self.safe_stop.t0:
            return "withdraw"
        if not self.started:  # no frame's results yet (latency): the arm is held
            return "calibrate"
        return self.phases.phase(t)

    def _watch_vision(self, t: float, q: Array, seen: bool) -> None:
        """Blind time: since the last frame that showed a knife marker (or since the first
        frame); past ``max_blind`` in plunge or cut, the safe stop."""
        if self._t_first is None:
            self._t_first = t
        if seen:
            self._last_knife_seen = t
        ref = self._last_knife_seen if self._last_knife_seen is not None else self._t_first
        blind = t - ref
        self.longest_blind = max(self.longest_blind, blind)
        if blind > self.max_blind and self.phase(t) in ("plunge", "cut"):
            self._begin_safe_stop(t, q, f"vision lost at t = {t:.3f} s (no knife marker seen for {blind:.2f} s)")

    def begin_safe_stop(self, t: float, q: Array, reason: str) -> None:
        """Withdraw the knife and stop (see :meth:`_begin_safe_stop`): for a supervisor that
        finds a fault the controller cannot see itself (no frames arriving at all)."""
        self._begin_safe_stop(t, q, reason)

    def _begin_safe_stop(self, t: float, q: Array, reason: str) -> None:
        """Withdraw the knife along the blade's up direction (from the encoders only: the
        camera may be what failed) by the cut depth plus the hover clearance, then stop."""
        if self.safe_stop is not None:
            return
        if self.velocity:  # it starts where the arm will be when its first command acts
            q, t = self.hist.ahead(q), t + self.lead
        T = self.arm.knife_pose(q)
        T_up = T.copy()
        T_up[:3, 3] += (self.c.depth + self.phases.clearance) * T[:3, 2]
        try:
            q_up = self.arm.ik(T_up, q, tol=1e-7)
        except Exception:  # unreachable: hold where it is (the stop still happens)
            q_up = np.asarray(q, dtype=float).copy()
        self.safe_stop = JointPath([q, q_up], t, 1.0, self.arm.qd_limit)
        self._safe_reason = reason

    def _track(self, t: float, q: Array, qd: Array, path) -> ControlOutput:
        """Follow the joint trajectory ``path(t) -> (q_d, qd_d, qdd_d)``: computed torque, or
        (velocity) the velocity tracker on the configuration predicted ``lead`` s ahead."""
        if self.velocity:
            return self.jvel.step(self.hist.ahead(q), *path(t + self.lead)[:2])
        return self.joint.step(q, qd, *path(t))

    def control(self, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
        """This control period's command (``out.tau``, or for an arm that takes velocities
        ``out.qd_cmd``); also returns y_d (6,) (NaN while a joint trajectory is tracked: the
        calibration motion, the touches, a hold, a safe stop)."""
        out, y_d = self._control(t, q, qd)
        if self.velocity and out.qd_cmd is not None:
            self.hist.push(out.qd_cmd)
        return out, y_d

    def _control(self, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
        nan6 = np.full(6, np.nan)
        if self.safe_stop is not None:
            out = self._track(t, q, qd, self.safe_stop)
            if t >= self.safe_stop.motion_end + 0.2 + self.lead and self.stop_reason is None:
                self.stop_reason = self._safe_reason + "; knife withdrawn"
            return out, nan6
        if self.planner is None:
            if self.probe is not None and t >= self.probe.t0:  # the touches
                return self._track(t, q, qd, self.probe), nan6
            if self.excitation is None:
                if self.started and t >= self.phases.start:
                    raise RuntimeError("control before the first camera frame")
                # no frame has arrived yet (capture-to-result latency), or the touches are not
                # planned yet: hold where the arm is
                if self._hold_q is None:
                    self._hold_q = np.asarray(q, dtype=float).copy()
                hold, z = self._hold_q, np.zeros_like(self._hold_q)
                return self._track(t, q, qd, lambda _t: (hold, z, z)), nan6
            return self._track(t, q, qd, self.excitation), nan6
        if self.ctl is None:
            raise RuntimeError("control before the first camera frame")
        if isinstance(self.ctl, VisualVelocityController):
            q_a = self.hist.ahead(q)
            kin = self.arm.kinematics(q_a)
            y, _ = self.obs.estimate(q_a, np.zeros_like(q_a), kin)
            y_a, yd_a, _ = self.planner(t + self.lead)
            out = self.ctl.step(y, y_a, yd_a, self.dt, kin)
            y_d = self.planner(t)[0]  # the plan now, for the records
        else:
            kin = self.arm.kinematics(q, qd)  # one forward-kinematics pass for the whole step
            y, yd = self.obs.estimate(q, qd, kin)
            y_d, yd_d, ydd_d = self.planner(t)
            out = self.ctl.step(q, qd, y, yd, y_d, yd_d, ydd_d, self.dt, kin)  # eq. (29)
        if out.saturated:
            self._sat_since = t if self._sat_since is None else self._sat_since
            if t - self._sat_since > self.max_saturated:
                what = "joint speeds" if self.velocity else "torques"
                self._begin_safe_stop(t, q, f"{what} saturated for {t - self._sat_since:.2f} s at t = {t:.3f} s")
        else:
            self._sat_since = None
        return out, y_d
