"""Camera and knife-mount calibration from a motion of the knife (online mode).

At the first frame the knife markers are compared with their projection through the belief
(:meth:`CameraCalibration.first_look`); if they miss by more than
``calibration.excite_above_px`` (RMS), the arm runs the calibration motion
(:class:`~viscut.controller.plan.excitation.ExcitationPlan`) in joint space, which needs no
camera. Over it the camera's intrinsics and pose in the robot base and the knife mount are
estimated from the knife markers and forward kinematics
(:func:`~viscut.controller.camera_arm.calibrate_camera_arm`). An estimate whose covariance is above
the limits, with time left of ``EXCITATION_MAX``, gets one more motion planned through it; an
estimate that does not reproject within ``max_reprojection_px`` or whose standard deviations
exceed ``max_position_sd`` / ``max_rotation_sd`` stops the run before the approach: no blind
cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera, project
from viscut.controller.belief import Belief
from viscut.controller.calib import CalibrationError
from viscut.controller.camera_arm import CameraEstimate, calibrate_camera_arm
from viscut.controller.plan.excitation import ExcitationPlan
from viscut.controller.setup import ControllerSetup
from viscut.controller.vision.markers import match_aligned
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["CameraCalibration", "CalibrationOutcome", "EXCITATION_MAX"]

#: s: the longest calibration motion planned for a camera that needs more than the designed poses
EXCITATION_MAX = 8.0


@dataclass(frozen=True)
class CalibrationOutcome:
    """What the end of a calibration motion gave: a passed estimate (``belief`` the new
    calibration), one more motion (``again``), or a failure (``stop``, the reason)."""

    estimate: CameraEstimate | None = None
    belief: Belief | None = None
    again: ExcitationPlan | None = None
    stop: str | None = None


class CameraCalibration:
    """The calibration motions planned, the frames gathered over them, and the estimate."""

    def __init__(self, c: ControllerSetup):
        self.c = c
        self.motion: ExcitationPlan | None = None  # the current calibration motion
        self.motions: tuple[ExcitationPlan, ...] = ()  # all planned so far (replaced, not changed)
        self.estimate: CameraEstimate | None = None
        self.reprojection_px = float("nan")  # knife markers through the belief, first frame
        self._T: list[Array] = []  # flange poses (belief FK) during the motion
        self._uv: list[Array] = []  # the knife markers' raw image points then

    def first_look(self, belief: Belief, q: Array, kdet: Array) -> bool:
        """The knife markers seen at the first frame against the belief's projection; returns
        whether the calibration motion is needed (a marker not seen asks for it too)."""
        y_b = project(belief.M, belief.arm.markers(q))[0]
        match = match_aligned(y_b, kdet, 3.0)
        if np.all(np.isfinite(match)):
            self.reprojection_px = float(np.sqrt(np.mean(np.sum((match - y_b) ** 2, axis=1))))
        c = self.c
        k = c.calibration
        return k.mode == "online" and k.excitation > 0 and not (self.reprojection_px <= k.excite_above_px)

    def plan(
        self,
        belief: Belief,
        t: float,
        q: Array,
        duration: float,
        camera: Camera | None = None,
        arm: Arm | None = None,
        sigma_px: float | None = None,
        max_duration: float | None = None,
    ) -> ExcitationPlan:
        """The calibration motion from ``q`` at ``t`` for the believed camera (or ``camera``):
        the designed poses, and as many more as the camera's view needs for the covariance
        limits (up to ``EXCITATION_MAX`` s in all), the blade kept 2 cm above the object's
        top."""
        c = self.c
        k = c.calibration
        T_wo = belief.T_world_obj
        top = float((T_wo[:3, :3] @ c.feat_rest.T).T[:, 2].max() + T_wo[2, 3])
        plan = ExcitationPlan(
            arm or belief.arm,
            q,
            t,
            duration,
            camera=camera or belief.camera,
            sd_limit=(k.max_position_sd, k.max_rotation_sd),
            floor_z=top + 0.02,
            max_duration=max(EXCITATION_MAX, duration) if max_duration is None else max_duration,
            vision_hz=c.vision_hz,
            lens_sd=k.lens_sd,
            table_points=c.feat_rest @ T_wo[:3, :3].T + T_wo[:3, 3],
            **({} if sigma_px is None else {"sigma_px": sigma_px}),
        )
        self.motion = plan
        self.motions = self.motions + (plan,)
        return plan

    def collect(self, T_flange: Array, uv_raw: Array) -> None:
        """One frame of the motion: the flange's pose and the knife markers' raw image points
        (the lens is estimated too)."""
        self._T.append(T_flange)
        self._uv.append(uv_raw)

    @property
    def frames_uv(self) -> list[Array]:
        """The knife markers' raw image points (3, 2) of every calibration frame gathered."""
        return self._uv

    def calibrate(self, belief: Belief, t: float, q: Array) -> CalibrationOutcome:
        """Camera and knife mount from the frames of the motions so far."""
        c = self.c
        k = c.calibration
        n = len(self._T)
        cam = belief.camera
        try:
            est = calibrate_camera_arm(
                np.array(self._T),
                c.arm.markers_knife,
                np.array(self._uv),
                cam.K,
                belief.arm.T_flange_knife,
                (cam.width, cam.height),
                dist0=cam.dist,
                lens_sd=k.lens_sd,
            )
        except CalibrationError as e:
            return CalibrationOutcome(stop=f"calibration did not converge ({e}; {n} frames)")
        sd = est.sd
        # an estimate above the limits (noisier markers than the motion was planned for) gets
        # one more motion, if time is left, before the limits decide; a second motion for an
        # estimate already within them was measured to cost the cut more than it gave
        rms_ok = est.rms_px <= k.max_reprojection_px
        pos_ok = sd["position"] <= k.max_position_sd
        rot_ok = sd["rotation"] <= k.max_rotation_sd
        left = EXCITATION_MAX - sum(p.t_end - p.t0 for p in self.motions)
        if not (pos_ok and rot_ok) and rms_ok and left >= 1.5 and len(self.motions) == 1:
            camera = est.camera(cam.width, cam.height)
            arm = c.arm.with_mount(est.T_flange_knife) if est.T_flange_knife is not None else belief.arm
            plan = self.plan(
                belief,
                t,
                q,
                min(k.excitation, left),
                camera=camera,
                arm=arm,
                sigma_px=max(est.rms_px, 0.3),
                max_duration=left,
            )
            return CalibrationOutcome(again=plan)
        over = [why for ok, why in self._checks(est, rms_ok, pos_ok, rot_ok) if not ok]
        self.estimate = est
        if over:
            figures = (
                f"reprojection {est.rms_px:.2f} px, camera position sd {sd['position'] * 1e3:.2f} mm, "
                f"rotation sd {np.degrees(sd['rotation']):.3f} deg, focal sd {sd['focal'] * 100:.2f} %, "
                f"{est.n_frames} frames"
            )
            lens = (
                f", the lens estimated (k1 sd {sd['k1']:.3f}), which widens the pose's sd"
                if sd.get("k1", 0.0) > 0
                else ""
            )
            why = f"calibration did not converge ({figures}{lens}; {'; '.join(over)})"
            return CalibrationOutcome(estimate=est, stop=why)
        camera = est.camera(cam.width, cam.height)
        arm = c.arm.with_mount(est.T_flange_knife) if est.T_flange_knife is not None else belief.arm
        # the object pose the controller believes in the world stays where the belief put it
        # until PnP measures it in the new camera
        return CalibrationOutcome(estimate=est, belief=belief.with_camera(camera, arm))

    def _checks(self, est: CameraEstimate, rms_ok: bool, pos_ok: bool, rot_ok: bool) -> tuple:
        k, sd = self.c.calibration, est.sd
        return (
            (
                rms_ok,
                f"reprojection {est.rms_px:.3g} px above calibration.max_reprojection_px ({k.max_reprojection_px:g})",
            ),
            (
                pos_ok,
                f"position sd {sd['position']:.3g} m above calibration.max_position_sd ({k.max_position_sd:g})",
            ),
            (
                rot_ok,
                f"rotation sd {sd['rotation']:.3g} rad above calibration.max_rotation_sd ({k.max_rotation_sd:g})",
            ),
        )
