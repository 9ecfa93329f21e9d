"""The object's pose in the camera, measured at rest (online mode).

While the knife is away, T_cam_obj is estimated by PnP
(:func:`~viscut.controller.calib.estimate_object_pose`) from the feature markers, all rest
frames stacked, against the model's positions of the markers (rest shape plus the predictor's
sag), then refined with the table prior (:func:`~viscut.controller.calib.refine_pose_with_prior`);
once a refined pose exists for the current camera, later refinements start from it. It is then
held: the object is fixed on its support, and during the cut its markers move with a
deformation the model predicts only approximately.

With the pose, M_o = K T_cam_obj: the desired knife-marker images (eq. 13-15) are computed
through what the camera saw, so errors of the camera-to-base transform cancel to first order.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera
from viscut.controller.belief import Belief
from viscut.controller.calib import CalibrationError, PoseEstimate, estimate_object_pose, refine_pose_with_prior
from viscut.controller.material import MaterialBelief, SagVerdict
from viscut.controller.setup import ControllerSetup

Array = NDArray[np.float64]

__all__ = ["ObjectPose"]


class ObjectPose:
    """The rest frames seen so far and the object's pose estimated from them."""

    def __init__(self, c: ControllerSetup):
        self.c = c
        self.rest_uv: list[Array] = []  # (l, 2) per rest frame, NaN where not seen
        self.rest_vis: list[NDArray[np.bool_]] = []
        self.estimate: PoseEstimate | None = None
        self.camera: Camera | None = None  # the camera the last refined pose was made in
        self.checked = False  # whether the pose was checked before the plunge

    def add(self, fuv: Array, fvis: NDArray[np.bool_]) -> int:
        """A rest frame's feature markers; returns how many rest frames there are."""
        self.rest_uv.append(np.where(fvis[:, None], fuv, np.nan))
        self.rest_vis.append(fvis.copy())
        return len(self.rest_uv)

    def clear(self) -> None:
        """Forget the rest frames and the pose (the detector changed)."""
        self.rest_uv.clear()
        self.rest_vis.clear()
        self.camera = None
        self.estimate = None

    def measure(
        self, belief: Belief, P: Array, touch: list[tuple] | None, material: MaterialBelief, sag: bool
    ) -> Belief | None:
        """The object's pose from the rest frames so far, against the model's marker positions
        ``P`` (l, 3): PnP of the stacked frames, then (with the table prior) the MAP refinement
        on the mean image positions (:meth:`refine`, with the touches ``touch`` and, if ``sag``,
        the sag for ``material``). With the prior, once a MAP pose exists for the current
        camera, the refinement starts from it instead of a new PnP: the stacked PnP grows with
        every frame and is only the MAP's starting point. Returns the new belief, or None (too
        few markers seen so far: the current one stays)."""
        c = self.c
        uv = np.array(self.rest_uv)
        if c.calibration.table_sd is None or self.camera is not belief.camera:
            Ps = np.broadcast_to(P, (len(uv),) + c.feat_rest.shape)
            try:
                est = estimate_object_pose(
                    belief.camera.K, Ps.reshape(-1, 3), uv.reshape(-1, 2), T_guess=belief.T_cam_obj
                )
            except CalibrationError:
                return None
            start = est.T_cam_obj
            fresh = True
        else:
            start, fresh = belief.T_cam_obj, False
        if c.calibration.table_sd is not None:  # the object lies on the table: MAP with its height/tilt prior
            # the markers' mean image positions over the rest frames, weighted as one frame: the
            # marker model's errors are systematic and do not average out over frames, so N
            # stacked frames must not outweigh the prior N times; the believed placement on the
            # table (x, y, yaw) enters by its own sd, so the image and the belief are fused by
            # what each knows
            h, a = c.calibration.table_sd
            sp, sy = c.calibration.placement_sd
            with np.errstate(all="ignore"):
                mean_uv = np.nanmean(uv, axis=0)
            try:
                est = self.refine(belief, P, mean_uv, (sp, sp, h, a, a, sy), start, touch, material, sag)
            except CalibrationError:
                if not fresh:
                    return None
        self.camera = belief.camera
        self.estimate = est
        return belief.with_object(est.T_cam_obj)

    def refine(
        self,
        belief: Belief,
        P: Array,
        mean_uv: Array,
        sd: tuple,
        start: Array,
        touch: list[tuple] | None,
        material: MaterialBelief,
        sag: bool,
    ) -> PoseEstimate:
        """The MAP object pose on the table; with ``sag`` and a touch, jointly with the amount
        of the model's sag, which then scales the sag ratio
        (:meth:`~viscut.controller.material.MaterialBelief.judge_sag`)."""
        c = self.c
        K, T_cw = belief.camera.K, belief.camera.T_cam_world

        def pose_only() -> PoseEstimate:
            return refine_pose_with_prior(K, T_cw, P, mean_uv, c.T_world_obj, sd, start, touch=touch)

        if not (sag and touch is not None):
            # one camera alone does not resolve the sag (it slides the object along the line
            # of sight instead): without a touch the believed material stays
            return pose_only()
        # the model's sag of the markers at the current ratio (F_o), vertical only: the ratio
        # scales how far the top sinks; the markers' sideways spread under their own weight
        # depends on a Poisson effect the spring model gets only roughly, and the image sees
        # it better than the sag
        D = np.zeros_like(P)
        D[:, 2] = P[:, 2] - c.feat_rest[:, 2]
        # the sag is what the table leaves of the touched top
        est = refine_pose_with_prior(K, T_cw, P, mean_uv, c.T_world_obj, sd, start, shape=D, touch=touch)
        sag_mm = float(np.mean(-D[:, 2])) * 1e3
        # what the image (and the touches) resolve of the sag with the table's height as
        # believed: the table's own uncertainty is in the reported sd, not here
        verdict = material.judge_sag(1.0 + est.shape, est.shape_sd_image, sag_mm, sd[2])
        return est if verdict is SagVerdict.MEASURED else pose_only()

    def measured(self, belief: Belief) -> bool:
        """Whether the pose is measured in the current camera within ``max_reprojection_px``."""
        est = self.estimate
        return (
            self.camera is belief.camera
            and est is not None
            and bool(est.rms_px <= self.c.calibration.max_reprojection_px)
        )

    def mean_uv(self) -> tuple[Array, NDArray[np.bool_]]:
        """The rest frames as arrays: (f, l, 2) and (f, l)."""
        return np.array(self.rest_uv), np.array(self.rest_vis)

    def check(self, belief: Belief, sag: float = 0.0) -> str | None:
        """Before the plunge: the reason to stop if the pose was not measured in this camera or
        its markers do not reproject within ``max_reprojection_px`` (no cut on the believed
        pose: the plan is anchored on the measured one); None if it was. ``sag`` (m): how far
        the object's model sags at rest under its own weight, which names the cause when every
        marker is found and the model still does not fit them."""
        c = self.c
        vis = np.array(self.rest_vis) if self.rest_vis else np.zeros((1, len(c.feat_rest)), bool)
        seen = int(np.floor(np.median(vis.sum(axis=1))))
        n = vis.shape[1]
        est = self.estimate
        limit = c.calibration.max_reprojection_px
        if est is not None and self.camera is belief.camera and est.rms_px <= limit:
            return None
        if seen >= n and n >= 4:  # every marker found apart: the camera sees them, the model does not fit
            height = float(np.ptp(c.mesh.node_rest[:, 2]))
            fit = f"{est.rms_px:.2f} px RMS" if est is not None else "no pose"
            return (
                f"object pose not measured: all {n} feature markers are found, but the object's model at rest "
                f"fits them to {fit} (above {limit:g}): the object is not the shape its model says. The "
                f"model sags {sag * 1e3:.1f} mm of the object's {height * 1e3:.0f} mm under its own weight; a "
                "sponge that soft does not keep its shape (object.stiffness, or the believed material: "
                "calibration.stiffness / calibration.density)"
            )
        if self.camera is not belief.camera or est is None:
            return (
                f"object pose not measured: {seen} of {n} feature markers found apart in "
                "the image at rest (from this camera they are too small or oblique to detect, overlap, "
                "or leave the image); place the camera higher or nearer (camera.position)"
            )
        return (
            f"object pose not measured: its feature markers reproject at {est.rms_px:.2f} px RMS, "
            f"above {limit:g} (from this camera {seen} of {n} are found "
            "apart: too small or oblique to detect, overlapping, or out of the image); place the "
            "camera higher or nearer (camera.position)"
        )
