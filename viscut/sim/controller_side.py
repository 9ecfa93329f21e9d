"""The controller side of the loop (DESIGN.md, Fig. 2): it gets camera images and encoder
readings, nothing else.

Per camera frame: marker detection and identity tracking (red feature markers predicted from
the deformation predictor, green knife markers from forward kinematics), the marker observer,
the deformation predictor driven by the knife pose from the encoders, the estimator (eq.
8-11), and online replanning (eq. 12-15). Per control period: the visual tracking controller
(eq. 24-29) on the observer's marker estimate and the current plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..camera import depth, project
from ..control import ControllerGains, ControlOutput, MarkerObserver, VisualTrackingController
from ..estimate import Estimator, EstimatorConfig, equilibrium_ratio, regressor
from ..geometry import inv_T
from ..plan import PathPrediction, Planner
from ..predict import DeformationPredictor
from ..vision.markers import DetectorConfig, Tracker, detect, overlapping
from .world import World

Array = NDArray[np.float64]

__all__ = ["ControllerSide", "FrameReport", "nominal_theta"]


def nominal_theta(w: World) -> Array:
    """theta = [alpha k, alpha m] (eq. 8) of the nominal material at the step size alpha that
    puts theta1 at half the stability bound (theta1 max_degree = 1/2)."""
    deg = int(np.bincount(w.mesh.edges.ravel()).max())
    th1 = 0.5 / deg
    ratio = float(w.mesh.node_mass.mean()) / w.scenario.object.stiffness
    return np.array([th1, th1 * ratio])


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

    def __init__(self, w: World, q0: Array, dt_control: float):
        s = w.scenario
        self.w = w
        self.M_o = w.M_obj
        self.M = w.M_world
        self.T_obj_world = inv_T(w.T_world_obj)
        g = s.controller
        self.ctl = VisualTrackingController(w.arm, w.camera, ControllerGains(g.lambda_, g.kappa, g.k2, g.ki,
                                                                             damping=g.damping), q0)
        self.obs = MarkerObserver(w.arm, w.camera)
        self.detector = DetectorConfig()
        # for predicting marker discs in the image (known tool and marker design, calibrated camera)
        self.f_px = float(max(w.camera.K[0, 0], w.camera.K[1, 1]))
        self.r_knife = float(s.knife.marker_radius)
        self.r_feat = float(s.object.markers.radius)
        self.hidden_frames = 0
        nl = len(w.feat_rest)
        self.red = Tracker(nl)
        self.green = Tracker(3)
        self.theta_nominal = nominal_theta(w)
        e = s.estimator
        self.est = Estimator(EstimatorConfig(
            mode=e.mode, theta0=tuple(e.theta0), scale=tuple(self.theta_nominal), gamma=e.gamma,
            gamma_paper=e.gamma_paper, B=e.B, forgetting=e.forgetting,
            max_degree=int(np.bincount(w.mesh.edges.ravel()).max()),
            theta_known=tuple(self.theta_nominal)))
        self.ratio_nominal = float(self.theta_nominal[1] / self.theta_nominal[0])
        th0 = np.asarray(e.theta0, float)
        if e.mode == "known":
            r0 = self.ratio_nominal
        else:
            r0 = float(th0[1] / th0[0]) if th0[0] > 0 else 0.0
        self.ratio = r0
        self.estimate_ratio = e.mode in ("rls", "gradient", "gradient_paper")
        self.pred = DeformationPredictor(w.mesh, s.object.stiffness, w.blade, s.object.fracture_strain,
                                         w.feat_embed, w.traj_embed, ratio=r0,
                                         iterations=s.planner.predictor_iterations, gravity=w.gravity_obj)
        self._U = self.pred.unit_displacement(self.ratio_nominal) if self.estimate_ratio else None
        self._rest_uv: list[Array] = []
        self._rest_vis: list[NDArray[np.bool_]] = []
        self.ratio_sigma = np.inf
        self.compensate = s.planner.compensate_deformation
        # each frame's new plan is blended in over 0.1 s (or one frame interval, if longer): a
        # burst of predicted cuts can move the predicted path by a millimetre between two
        # frames, and blending that in over one 30 Hz frame saturated the arm's torques
        # (stiff sponge: depth error max 1.37 mm; over 0.1 s: 0.37 mm)
        self.planner = Planner(self.M, w.T_world_obj, w.arm.markers_knife, w.phases, s.path.depth,
                               w.T0_obj_knife, blend=max(0.1, 1.0 / s.rates.vision_hz))
        self.dt = dt_control
        self.started = False
        self._prev_feat: Array | None = None
        self._prev_nodes: Array | None = None
        rest = w.traj_embed.positions(w.mesh, w.mesh.node_rest)
        self._tan_rest = w.path(w.traj_sigma, 1)
        self._tan_rest /= np.linalg.norm(self._tan_rest, axis=1, keepdims=True)
        self._rest_pred = PathPrediction(w.traj_sigma, rest, np.tile([0.0, 0.0, 1.0], (len(rest), 1)),
                                         self._tan_rest)

    def _rest_update(self, fuv: Array, fvis: NDArray[np.bool_]) -> None:
        """While the knife is away (approach phase): the equilibrium ratio r = theta2/theta1 from
        all frames so far (:func:`~viscut.estimate.equilibrium_ratio`), the predictor re-solved
        with it and the incremental prediction re-anchored on the mean measured positions."""
        self._rest_uv.append(np.where(fvis[:, None], fuv, np.nan))
        self._rest_vis.append(fvis.copy())
        uv = np.array(self._rest_uv)
        vis = np.array(self._rest_vis)
        if self.estimate_ratio and self._U is not None:
            r, sig = equilibrium_ratio(self.M_o, uv, self.w.feat_rest, self._U, vis)
            self.ratio, self.ratio_sigma = max(r, 0.0), sig
            self.pred.set_ratio(self.ratio)
        mean_uv = np.nanmean(np.where(vis[:, :, None], uv, np.nan), axis=0)
        self.pred.start(mean_uv, self.M_o, np.any(vis, axis=0))

    def _prediction(self) -> PathPrediction:
        if not self.compensate:
            return self._rest_pred
        R, tg, N = self.pred.trajectory_now(self._tan_rest)
        return PathPrediction(self.w.traj_sigma, R, N, tg)

    def on_frame(self, t: float, img: NDArray[np.uint8], q: Array, qd: Array) -> FrameReport:
        """A camera frame taken at time t with the encoders reading q, qd."""
        det = detect(img, self.detector)
        T_wk = self.w.arm.knife_pose(q)
        T_ok = self.T_obj_world @ T_wk
        # knife markers: predicted from the encoders (plus the observer's calibration offset)
        y_pred, _ = self.obs.estimate(q, np.zeros_like(q))
        kuv, kvis = self.green.update(t, det.points("green"), y_pred.reshape(3, 2))
        if self.started:  # deformation predictor with the knife where the encoders say
            self.pred.update(T_ok, t, self.est.theta)
        # feature markers: tracked against the predictor's positions
        f_pred = self.pred.features_now()
        f_uv = project(self.M_o, f_pred)[0]
        fuv, fvis = self.red.update(t, det.points("red"), f_uv)
        # markers whose predicted discs overlap in the image (the knife seen end-on, a knife
        # marker in front of a feature marker) give biased centroids: treat them as missing
        X_k = (T_wk[:3, :3] @ self.w.arm.markers_knife.T).T + T_wk[:3, 3]
        r_px = self.f_px * np.concatenate([self.r_knife / depth(self.M, X_k), self.r_feat / depth(self.M_o, f_pred)])
        hidden = overlapping(np.vstack([y_pred.reshape(3, 2), f_uv]), r_px)
        kvis = kvis & ~hidden[:3]
        fvis = fvis & ~hidden[3:]
        kuv[~kvis] = np.nan
        fuv[~fvis] = np.nan
        self.hidden_frames += int(hidden.any())
        self.obs.measure(t, q, np.where(kvis[:, None], kuv, 0.0), kvis)
        if not self.started or t < self.w.phases.t_approach:  # the knife is away: learn the sag
            self._rest_update(fuv, fvis)
        feat_now = self.pred.features_now()
        if self.started:
            # estimator, eq. (9)-(11): P(t-1) the previous prediction, S at the t-1 nodes
            S = self.pred.feature_delta_sums(self._prev_nodes)
            e0, W = regressor(self.M_o, np.where(fvis[:, None], fuv, 0.0), self._prev_feat, S, self.w.gravity_obj)
            self.est.update(e0, W, fvis)
        self._prev_feat = feat_now
        self._prev_nodes = self.pred.obj.node_pos.copy()
        # replanned at every frame; without compensation the prediction is the rest shape
        self.planner.replan(t, self._prediction())
        self.planner.collapse(t)
        self.started = True
        return FrameReport(fuv, fvis, kuv, kvis, feat_now)

    def control(self, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
        """Torque for this control period; also returns y_d (6,)."""
        y, yd = self.obs.estimate(q, qd)
        y_d, yd_d, ydd_d = self.planner(t)
        return self.ctl.step(q, qd, y, yd, y_d, yd_d, ydd_d, self.dt), y_d
