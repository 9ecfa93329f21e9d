"""The controller side of the loop (Fig. 2 of the paper): it gets camera images, encoder
readings and the wrist force sensor's, and its :class:`~viscut.controller.setup.ControllerSetup`
(the design and its *belief* of the calibration), nothing else.

:class:`ControllerSide` wires the concerns, each a unit with its own state:

* the running calibration, one immutable :class:`~viscut.controller.belief.Belief`;
* the marker front end (:mod:`viscut.controller.frontend`) and the marker observer;
* camera calibration (:mod:`viscut.controller.camera_calibration`, online mode);
* the object's pose at rest (:mod:`viscut.controller.object_pose`);
* the touches (:mod:`viscut.controller.touch`) and the material belief
  (:mod:`viscut.controller.material`);
* the deformation predictor, the estimator (eq. 8-11) and the planner (eq. 12-15);
* the commander (:mod:`viscut.controller.commander`, eq. 24-29) and the safe stop
  (:mod:`viscut.controller.safety`).

Per camera frame (:meth:`ControllerSide.on_frame`, the frame path): detection and tracking,
the observer, the predictor driven by the knife pose from the encoders, then the work of the
phase the run is in (calibration frames, rest frames, touch readings), the estimator, and the
plan made again. Per control period (:meth:`ControllerSide.control`, the control path): the
current phase's command (:mod:`viscut.controller.phases`). What the frame path leaves for the
control path is one object, :class:`~viscut.controller.state.Shared`.

Calibration (``calibration.mode``):

* ``"given"``: the believed camera, object pose and knife mount are used as they are. The
  desired knife-marker images are the desired pose relative to the object projected through
  the believed M_o = Omega T_cam_world T_world_obj, so any calibration error moves the cut.
* ``"online"``: vision anchors the plan: the calibration motion when the knife markers miss
  the belief, the object's pose in the camera from the rest frames, M_o = K T_cam_obj, and
  (estimating ``estimator.mode``) the touches and the sag.
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import Callable

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera, depth, project
from viscut.controller.belief import Belief
from viscut.controller.camera_calibration import CameraCalibration
from viscut.controller.commander import Commander, warm_up
from viscut.controller.correction import FeatureCorrection
from viscut.controller.control import (
    ControllerGains,
    ControlOutput,
    VisualTrackingController,
    VisualVelocityController,
)
from viscut.controller.observer import MarkerObserver
from viscut.controller.estimate import Estimator, equilibrium_ratio, estimator_for, nominal_theta, regressor
from viscut.controller.frontend import MarkerFrontEnd, small_detector
from viscut.controller.material import MaterialBelief
from viscut.controller.object_pose import ObjectPose
from viscut.controller.commands import COMMANDS
from viscut.controller.phases import Event, Phase, next_phase
from viscut.controller.plan import PathPrediction, Phases, Planner
from viscut.controller.plan.excitation import ExcitationPlan, JointPath
from viscut.controller.predict import DeformationPredictor
from viscut.controller.safety import SafeStop, withdrawal
from viscut.controller.setup import ControllerSetup
from viscut.controller.state import Shared
from viscut.controller.touch import PROBE_REST, TouchProbe
from viscut.controller.vision.markers import DetectorConfig
from viscut.deform import GRAVITY
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["ControllerSide", "FrameReport", "nominal_theta"]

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
    theta: Array  # (2,) the estimator's theta after the frame (eq. 11)
    excitation: float  # the estimator's excitation (the smallest singular value of its data)
    touch_window: tuple[float, float] | None  # the touches' joint path (t0, motion end), s
    ratio: float  # the sag ratio the predictor uses (s^2)


class ControllerSide:
    """Everything the controller runs; see the module docstring."""

    def __init__(self, c: ControllerSetup, dt_control: float):
        self.c = c
        self.online = c.calibration.mode == "online"
        g = c.controller
        self.gains = ControllerGains(g.lambda_, g.kappa, g.k2, g.ki, damping=g.damping)
        self.theta_nominal = nominal_theta(c)
        self.ratio_nominal = float(self.theta_nominal[1] / self.theta_nominal[0])
        material = MaterialBelief.from_setup(c, self.ratio_nominal)
        self.shared = Shared(
            obs=MarkerObserver(c.arm, c.camera),
            est=estimator_for(c, self.theta_nominal),
            schedule=c.phases,
            material=material,
            feat_rest_believed=c.feat_rest.copy(),
            belief=Belief.initial(c.camera, c.arm, c.T_world_obj),
        )
        self.commander = Commander(c.arm, c.command == "velocity", c.actuation_latency, dt_control)
        self.safety = SafeStop(g.max_blind, g.max_saturated)
        self.front = MarkerFrontEnd(len(c.feat_rest), DetectorConfig(colours=c.colours))
        self.calib = CameraCalibration(c)
        self.pose = ObjectPose(c)
        self.touch = TouchProbe(c)
        self.pred = DeformationPredictor(
            c.mesh,
            c.stiffness,
            c.blade,
            c.fracture_strain,
            c.feat_embed,
            c.traj_embed,
            ratio=material.ratio,
            iterations=c.planner.predictor_iterations,
            gravity=c.gravity_obj,
            budget=c.planner.predictor_budget,
        )
        self._U = self.pred.unit_displacement(self.ratio_nominal) if material.estimate_ratio else None
        self.correction = FeatureCorrection.for_setup(c)
        self._prev_feat: Array | None = None
        self._prev_nodes: Array | None = None
        rest = c.traj_embed.positions(c.mesh, c.mesh.node_rest)
        self._tan_rest = c.path(c.traj_sigma, 1)
        self._tan_rest /= np.linalg.norm(self._tan_rest, axis=1, keepdims=True)
        self._rest_pred = PathPrediction(c.traj_sigma, rest, np.tile([0.0, 0.0, 1.0], (len(rest), 1)), self._tan_rest)
        if self.online:
            self.pred.obj.settle(None)
        self._set_belief(self.belief)
        warm_up(self.arm, self.camera, self.gains)
        #: the robot's time now, where the frames are processed apart from the control loop
        #: (the real-time runner's vision process); None where the results act at ``t_now``
        self.clock: Callable[[], float | None] | None = None

    # -- what the rest of the program reads --------------------------------------------------
    @property
    def belief(self) -> Belief:
        """The running calibration."""
        b = self.shared.belief
        assert b is not None
        return b

    @property
    def camera(self) -> Camera:
        return self.belief.camera

    @property
    def arm(self) -> Arm:
        return self.belief.arm

    @property
    def phases(self) -> Phases:
        """The schedule (after any calibration motion and touches)."""
        return self.shared.schedule

    @property
    def t_end(self) -> float:
        """When the run is over: the schedule's end or, with a safe stop begun, a period after
        the knife is withdrawn, whichever is later."""
        s, end = self.shared, self.shared.schedule.t_end
        if s.withdrawal is None:
            return end
        return max(end, s.withdrawal.done_at(self.commander.lead) + self.commander.dt)

    @property
    def stop_reason(self) -> str | None:
        return self.shared.stop_reason

    @property
    def planner(self) -> Planner | None:
        return self.shared.planner

    @property
    def probe(self) -> JointPath | None:
        """The touches' joint path, once planned."""
        return self.shared.probe

    @property
    def est(self) -> Estimator:
        return self.shared.est

    @property
    def obs(self) -> MarkerObserver:
        return self.shared.obs

    @property
    def calibration_motions(self) -> tuple[ExcitationPlan, ...]:
        """The calibration motions planned so far (online mode): none, one, or two when the
        first estimate's covariance asked for more."""
        return self.shared.excitations

    @property
    def safe_stop(self) -> JointPath | None:
        """The safe stop's withdrawal path, once begun."""
        w = self.shared.withdrawal
        return None if w is None else w.path

    def phase(self, t: float) -> str:
        """The schedule's phase at time t (``"calibrate"`` until the first frame's results
        arrive, the arm held; ``"withdraw"`` once a safe stop has begun)."""
        s = self.shared
        if s.withdrawal is not None and t >= s.withdrawal.path.t0:
            return "withdraw"
        if not s.started:  # no frame's results yet (latency): the arm is held
            return "calibrate"
        return s.schedule.phase(t)

    # -- the running calibration -----------------------------------------------------------
    def _set_belief(self, b: Belief) -> None:
        """Replace the running calibration; the plan projects through its M_o."""
        s = self.shared
        s.belief = b
        if s.planner is not None:
            s.planner.M = b.M_o
        self.front.set_detector(b, self.c.feat_rest, self.c.feat_radius)

    def _enter(self, event: Event) -> None:
        self.shared.phase = next_phase(self.shared.phase, event)

    def _reschedule(self, start: float) -> None:
        """The approach put off to ``start`` (a calibration motion or touches before it)."""
        self.shared.schedule = self.c.phases.shifted(start)

    # -- per frame -------------------------------------------------------------------------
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
        cutting point X_R (N m), robot base axes; used by the touches."""
        s = self.shared
        paths = (self.calib.motion, s.probe)
        away = self._knife_away(t)  # calibrating or touching: the predictor does not follow it
        if s.started and not away:  # the deformation predictor with the knife where the encoders say
            self.pred.update(self.belief.T_obj_world @ self.arm.knife_pose(q), t, s.est.theta)
        kuv, kvis, fuv, fvis, calibrating = self._markers(t, img, q)
        s.obs.measure(t, q, np.where(kvis[:, None], kuv, 0.0), kvis)
        self._watch_vision(t, q, bool(kvis.any()))
        if calibrating:
            self._calibration_frame(t, q, kuv)
        self._check_object_before_plunge(t)
        if s.probe is not None and t < s.schedule.start:
            self._touch_frame(t, q, force)
        elif t < s.schedule.t_approach and not self.touch.fitted:  # the knife away: the object at rest
            self._rest_frame(t, fuv, fvis)
        self._plan_touches_when_due(t, q)
        feat_model = self._estimator_step(away, fuv, fvis)
        feat_now = self._corrected(feat_model)  # this frame's prediction as made before its image
        if self.correction is not None and s.started and not away and self.pred.anchored:
            self.correction.update(self.belief.M_o, feat_model, fuv, fvis, s.obs.pixel_sigma)
        now = None if self.clock is None else self.clock()
        if now is not None:
            self._no_start_passed(paths, now)
            t_now = max(t_now or t, now)
        if self._ready_for_visual(t, calibrating):
            self._replan(t, q, t_now)
        s.started = True
        self._publish()
        pb = s.probe
        window = None if pb is None else (pb.t0, pb.motion_end)
        return FrameReport(
            fuv, fvis, kuv, kvis, feat_now, s.est.theta.copy(), s.est.excitation, window, s.material.ratio
        )

    def _no_start_passed(self, before: tuple[JointPath | None, JointPath | None], now: float) -> None:
        """A joint path planned in this frame (a calibration motion, the touches) starts no
        earlier than the robot's time ``now`` (``clock``), and the schedule after it moves as much:
        the arm holds where such a path begins, and a path whose start has passed while the
        frame was processed (a calibration's solve can take most of a second) would command it
        to where it should be by now. (The results reach the control loop a period or two
        later: the path then starts a few ms in, where a minimum-jerk segment has barely
        moved.)"""
        s = self.shared
        motion = self.calib.motion if self.calib.motion is not before[0] else None
        probe = s.probe if s.probe is not before[1] else None
        new = [p for p in (motion, probe) if p is not None]
        late = now - min(p.t0 for p in new) if new else 0.0
        if late <= 0.0:
            return
        if motion is not None:
            moved = motion.shifted(late)
            self.calib.motion = moved
            self.calib.motions = tuple(moved if m is motion else m for m in self.calib.motions)
        if probe is not None:
            s.probe = probe.shifted(late)
            self.touch.shift(late)
        self._reschedule(s.schedule.start + late)
        s.vision.late_starts.append(round(late, 4))

    def _calibrating(self, t: float) -> bool:
        return self.calib.motion is not None and t < self.shared.schedule.start

    def _knife_away(self, t: float) -> bool:
        """Before the approach the knife calibrates or touches the top: the predictor and the
        estimator follow it from the approach on."""
        s = self.shared
        return t < s.schedule.start and (self.calib.motion is not None or self.touch.due or s.probe is not None)

    def _markers(
        self, t: float, img: NDArray[np.uint8], q: Array
    ) -> tuple[Array, NDArray[np.bool_], Array, NDArray[np.bool_], bool]:
        """Detection and identities: the knife markers predicted from the encoders (plus the
        observer's tracked offset), the feature markers from the predictor; at the first frame,
        the calibration decision. Returns the knife and feature points with their visibility
        and whether the calibration motion is running."""
        s, b, c = self.shared, self.belief, self.c
        calibrating = self._calibrating(t)
        T_wk = b.arm.knife_pose(q)
        y_pred = s.obs.predict_image(q)
        f_pred = self._corrected(self.pred.features_now())
        f_uv = project(b.M_o, f_pred, on_behind="nan")[0]
        X_k = (T_wk[:3, :3] @ b.arm.markers_knife.T).T + T_wk[:3, 3]
        z_k, z_f = depth(b.M, X_k), depth(b.M_o, f_pred)
        r_px = b.f_px * np.concatenate([c.knife_marker_radius / z_k, c.feat_radius / z_f])
        # before any marker was seen, or while a rough calibration is being refined, the
        # predictions are first aligned on the detections by a 2D similarity
        aligned_k = not s.obs.has_offset or (calibrating and self.calib.estimate is None)
        aligned_f = self.online and self.pose.estimate is None
        det, k_guess = self.front.find(img, t, b.camera, y_pred, f_uv, r_px, s.started and not aligned_f, aligned_k)
        if not s.started:
            self._first_frame(t, q, self.front.points(det, b.camera)[0])
            calibrating = self._calibrating(t)
            aligned_k = not s.obs.has_offset or (calibrating and self.calib.estimate is None)
        kuv, kvis, fuv, fvis, y_pred, f_uv = self.front.track(
            img, t, b.camera, det, k_guess, y_pred, f_uv, aligned_k, aligned_f
        )
        kvis, fvis = self.front.drop_hidden(
            b, c.feat_radius, f_pred, np.vstack([y_pred, f_uv]), r_px, np.concatenate([z_k, z_f]), kuv, kvis, fuv, fvis
        )
        return kuv, kvis, fuv, fvis, calibrating

    def _corrected(self, feat: Array) -> Array:
        """The model's feature positions ``feat`` (l, 3, F_o) with the in-cut correction, if any."""
        return feat if self.correction is None else feat + self.correction.at_features

    def _first_frame(self, t: float, q: Array, kdet: Array) -> None:
        """Whether to run the calibration motion (online mode) and the touches, and the
        schedule they need."""
        c = self.c
        excite = self.calib.first_look(self.belief, q, kdet)
        probe = c.calibration.probe if self.shared.material.estimate_sag else 0.0
        self.touch.schedule(probe)
        if excite:
            plan = self.calib.plan(self.belief, t, q, c.calibration.excitation)
            self._enter(Event.NEEDS_CALIBRATION)
            self._reschedule(plan.t_end + probe)
        elif probe > 0:
            # no calibration motion: the touches once a few rest frames have given the pose
            self.touch.after = t + PROBE_REST
            self._enter(Event.TOUCHES_DUE)
            self._reschedule(t + PROBE_REST + probe)

    def _calibration_frame(self, t: float, q: Array, kuv: Array) -> None:
        """A frame of the calibration motion; at its end, the camera and the knife mount."""
        s = self.shared
        if self.calib.estimate is not None or s.stop_reason is not None:
            return
        self.calib.collect(self.arm.flange_pose(q), self.camera.distort(kuv))  # raw: the lens is estimated too
        motion = self.calib.motion
        if motion is None or t < motion.motion_end:
            return
        out = self.calib.calibrate(self.belief, t, q)
        if out.again is not None:
            probe = self.c.calibration.probe if s.material.estimate_sag else 0.0
            self._enter(Event.MOTION_AGAIN)
            self._reschedule(out.again.t_end + probe)
        elif out.stop is not None:
            s.stop_reason = out.stop
        elif out.belief is not None and out.estimate is not None:
            s.obs.set_model(out.belief.arm, out.belief.camera, out.estimate.sd, hold=True)
            self.commander.set_arm(out.belief.arm)
            self._set_belief(out.belief)
            if self.touch.due:
                self._enter(Event.CALIBRATED)

    def _check_object_before_plunge(self, t: float) -> None:
        """The object's pose is measured at rest until the approach ends (or the touches
        begin); it is checked once before the plunge, the knife still above the object: no
        cut on the believed pose (online mode)."""
        s = self.shared
        if not self.online or self.pose.checked or t + 1.0 / self.c.vision_hz < s.schedule.t_approach:
            return
        self.pose.checked = True
        if s.stop_reason is None:
            model = self.pred.features.positions(self.c.mesh, self.pred.obj.node_pos)
            s.stop_reason = self.pose.check(self.belief, float(np.mean(self.c.feat_rest[:, 2] - model[:, 2])))

    def _rest_frame(self, t: float, fuv: Array, fvis: NDArray[np.bool_]) -> None:
        """While the knife is away: (online mode) the object's pose; (given mode, estimating)
        the equilibrium ratio r = theta2/theta1 from all frames so far
        (:func:`~viscut.controller.estimate.equilibrium_ratio`); then the incremental
        prediction re-anchored on the mean measured positions.

        The object pose is estimated on each of the first 5 rest frames, then on every 5th,
        at once when the camera estimate changed (the calibration motion ended), and always on
        the last one before the approach (one more frame in a mean over many moves the pose
        by little, and the plan of the approach uses the last)."""
        s, c = self.shared, self.c
        if self.online and len(self.pose.rest_uv) == SMALL_MARKER_FRAMES and not self.pose.measured(self.belief):
            if self._use_small_markers():
                return
        n = self.pose.add(fuv, fvis)
        last = t + 1.0 / c.vision_hz >= s.schedule.t_approach
        if self.online and (n <= 5 or n % 5 == 0 or last or self.pose.camera is not self.camera):
            self._measure_object()
        uv, vis = self.pose.mean_uv()
        if s.material.estimate_ratio and self._U is not None:
            r, sig = equilibrium_ratio(self.belief.M_o, uv, c.feat_rest, self._U, vis)
            s.material.measured_at_rest(r, sig)
            self.pred.set_ratio(s.material.ratio)
        self._anchor_predictor(uv, vis)

    def _use_small_markers(self) -> bool:
        """Turn the run to the small-marker detector
        (:func:`~viscut.controller.frontend.small_detector`), if the believed geometry asks
        for one: the feature markers image too thin for the default detector's opening, which
        then finds too few of them, or fragments, for the object's pose. The rest frames so far
        are dropped and the pose is measured afresh from the frames that follow. The switch is
        for the whole run, and only then: where the default detector measures the pose, its
        opening, which removes stray pixels and the slivers of a marker the blade half hides,
        is kept."""
        b = self.belief
        if small_detector(b, self.c.feat_rest, self.c.feat_radius, self.front.base) == self.front.base:
            return False
        self.front.small_markers = True
        self.pose.clear()
        self._set_belief(Belief.initial(b.camera, b.arm, self.c.T_world_obj))  # the believed pose again
        return True

    def _pnp_points(self) -> Array:
        """(l, 3) the feature markers where the plan puts them (F_o): the model's settled
        positions with compensation, the rest design without."""
        if not self.c.planner.compensate_deformation:
            return self.c.feat_rest
        return self.pred.features.positions(self.c.mesh, self.pred.obj.node_pos)

    def _measure_object(self) -> None:
        """The object's pose from the rest frames so far (:class:`ObjectPose`); with the
        touches (and a calibrated camera), the sag with it."""
        s, c = self.shared, self.c
        calibrated = self.calib.motion is None or self.calib.estimate is not None
        touch = self.touch.constraint(self.pred.obj.node_pos, c.mesh.node_rest)
        sag = s.material.estimate_sag and calibrated
        new = self.pose.measure(self.belief, self._pnp_points(), touch, s.material, sag)
        self.pred.set_ratio(s.material.ratio)  # a no-op unless the sag changed it
        if new is not None:
            self._set_belief(new)

    def _anchor_predictor(self, uv: Array, vis: NDArray[np.bool_]) -> None:
        """The incremental prediction anchored on the mean measured rest positions (f, l, 2)
        of the frames seen (f, l) so far, in the current object pose."""
        with np.errstate(all="ignore"):
            mean_uv = np.nanmean(np.where(vis[:, :, None], uv, np.nan), axis=0)
        self.pred.start(mean_uv, self.belief.M_o, np.any(vis, axis=0))
        if self.correction is not None:
            self.correction.reset()
        self.shared.feat_rest_believed = self.pred.rest_features()

    def _plan_touches_when_due(self, t: float, q: Array) -> None:
        """The touches, once the camera is calibrated and the object's pose measured in it."""
        s = self.shared
        if not (
            self.touch.due
            and (self.calib.estimate is not None or self.calib.motion is None)
            and t >= self.touch.after
            and s.stop_reason is None
        ):
            return
        path = self.touch.plan(
            t, q, s.schedule.start - 0.2, self.pred, (self._tan_rest[0], self._tan_rest[-1]), self.belief
        )
        if isinstance(path, str):
            s.material.keep(f"no touch ({path})")
            return
        s.probe = path
        self._enter(Event.TOUCHES_PLANNED)

    def _touch_frame(self, t: float, q: Array, force: Array | None) -> None:
        """A frame of the touches; after the last descent, the fits, and the object's pose and
        the predictor's anchor again with the heights they measured."""
        self.touch.model_step()
        if not self.touch.record(t, self.arm.knife_pose(q), force):
            return
        if self.touch.finish(self.belief.T_obj_world):
            self._measure_object()
            self._anchor_predictor(*self.pose.mean_uv())
        else:
            self.shared.material.keep(f"no touch measured ({self.touch.report['status']})")

    def _estimator_step(self, away: bool, fuv: Array, fvis: NDArray[np.bool_]) -> Array:
        """The estimator, eq. (9)-(11): P(t-1) the previous prediction, S at the t-1 nodes.
        Returns the predicted feature positions now (F_o)."""
        s = self.shared
        feat_now = self.pred.features_now()
        if s.started and not away and self._prev_nodes is not None and self._prev_feat is not None:
            S = self.pred.feature_delta_sums(self._prev_nodes)
            b = self.belief
            e0, W = regressor(
                b.M_o, np.where(fvis[:, None], fuv, 0.0), self._prev_feat, S, b.T_obj_world[:3, :3] @ GRAVITY
            )
            s.est.update(e0, W, fvis)
        self._prev_feat = feat_now
        self._prev_nodes = self.pred.obj.node_pos.copy()
        return feat_now

    def _ready_for_visual(self, t: float, calibrating: bool) -> bool:
        """The visual controller takes over once the camera is calibrated (it holds the knife
        still until the approach) or at once when no calibration motion is run, after any
        touches."""
        s = self.shared
        return (
            (not calibrating or self.calib.estimate is not None)
            and s.stop_reason is None
            and not self.touch.due
            and not (s.probe is not None and t < s.probe.motion_end)
        )

    def _replan(self, t: float, q: Array, t_now: float | None) -> None:
        """The plan made again at every frame (eq. 12-15); without compensation the prediction
        is the rest shape. The control steps until a few frames later read it from a table."""
        s = self.shared
        if s.planner is None:
            self._start_visual(t, q)
        assert s.planner is not None
        s.planner.replan(t, self.predicted_path(), t_now)
        s.planner.collapse(t)
        t_eff = t if t_now is None else max(t, t_now)
        s.planner.precompute(t_eff + self.commander.lead, 3.0 / self.c.vision_hz, self.commander.dt)

    def _start_visual(self, t: float, q: Array) -> None:
        """Hand over to the visual tracking controller: plan from the knife's pose now."""
        s, b = self.shared, self.belief
        T_ok = b.T_obj_world @ b.arm.knife_pose(q)
        s.ctl = (
            VisualVelocityController(b.arm, b.camera, self.gains)
            if self.commander.velocity
            else VisualTrackingController(b.arm, b.camera, self.gains, q)
        )
        # each frame's new plan is blended in over 0.1 s (or one frame interval, if longer): a
        # burst of predicted cuts can move the predicted path by a millimetre between two
        # frames, and blended in over one 30 Hz frame it saturated the arm's torques
        s.planner = Planner(
            b.M_o,
            np.eye(4),
            b.arm.markers_knife,
            s.schedule,
            self.c.depth,
            T_ok,
            # the plan reaches past the longest the controller goes on without a frame: with
            # the frames' results late it still moves along the path, never held at its end
            horizon=max(1.0, self.safety.max_blind + 2.0 / self.c.vision_hz),
            blend=max(0.1, 1.0 / self.c.vision_hz),
        )
        self._enter(Event.READY)

    def predicted_path(self) -> PathPrediction:
        """The path the plan follows now, as the controller predicts it: its points, normals
        and tangents (F_o)."""
        if not self.c.planner.compensate_deformation:
            return self._rest_pred
        R, tg, N = self.pred.trajectory_now(self._tan_rest)
        if self.correction is not None:
            R = R + self.correction.across_path(N, tg)
        scale = self.pred.depth_scale(self.c.depth) if self.c.planner.material_depth else None
        return PathPrediction(self.c.traj_sigma, R, N, tg, scale)

    def _publish(self) -> None:
        """What the units measured, into the state the control path and the records read."""
        s = self.shared
        s.excitation = self.calib.motion
        s.excitations = self.calib.motions
        s.camera_estimate = self.calib.estimate
        s.object_estimate = self.pose.estimate
        s.touch_report = self.touch.report
        v = s.vision
        v.hidden_frames = self.front.hidden_frames
        v.small_markers = self.front.small_markers
        v.longest_blind = self.safety.longest_blind
        v.reprojection_px = self.calib.reprojection_px

    # -- what the frame path hands to the control path ---------------------------------------
    def frame_state(self, sent: dict) -> dict:
        """The state the last frame left for the control path
        (:meth:`~viscut.controller.state.Shared.outgoing`), with the predicted object's node
        positions (the run's 3D log); ``sent`` holds the ``once`` fields handed over before
        and is updated."""
        st = self.shared.outgoing(sent)
        st["pred_pos"] = self.pred.obj.node_pos
        return st

    def adopt_frame_state(self, st: dict) -> None:
        """Take the state a frame processed elsewhere left (:meth:`frame_state`), as if
        :meth:`on_frame` had run here; what the control path decided itself stays
        (:meth:`~viscut.controller.state.Shared.adopt`)."""
        st = dict(st)
        self.pred.obj.node_pos = st.pop("pred_pos")
        self.shared.adopt(st)
        self.commander.set_arm(self.arm)
        self._set_belief(self.belief)

    # -- the safe stop -------------------------------------------------------------------------
    def _watch_vision(self, t: float, q: Array, seen: bool) -> None:
        """Blind time: since the last frame that showed a knife marker (or since the first
        frame); past ``max_blind`` in plunge or cut, the safe stop."""
        blind = self.safety.blind_for(t, seen)
        if blind > self.safety.max_blind and self.phase(t) in ("plunge", "cut"):
            self.begin_safe_stop(t, q, f"vision lost at t = {t:.3f} s (no knife marker seen for {blind:.2f} s)")

    def begin_safe_stop(self, t: float, q: Array, reason: str) -> None:
        """Withdraw the knife along the blade's up direction (from the encoders only: the
        camera may be what failed) by the cut depth plus the hover clearance, then stop. For
        the controller's own watches and for a supervisor that finds a fault the controller
        cannot see itself (no frames arriving at all)."""
        s = self.shared
        if s.withdrawal is not None:
            return
        cm = self.commander
        if cm.velocity:  # it starts where the arm will be when its first command acts
            q, t = cm.hist.ahead(q), t + cm.lead
        s.withdrawal = withdrawal(self.arm, q, t, self.c.depth + s.schedule.clearance, reason)
        self._enter(Event.SAFE_STOP)

    # -- per control period ------------------------------------------------------------------
    def control(self, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
        """This control period's command (``out.tau``, or for an arm that takes velocities
        ``out.qd_cmd``): the current phase's (:data:`~viscut.controller.commands.COMMANDS`);
        also returns y_d (6,) (NaN while a joint path is tracked: the calibration motion, the
        touches, a hold, a safe stop)."""
        out, y_d = COMMANDS[self.shared.phase](self, t, q, qd)
        self.commander.sent(out)
        return out, y_d

    @property
    def current_phase(self) -> Phase:
        """The phase the controller commands in (:class:`~viscut.controller.phases.Phase`)."""
        return self.shared.phase
