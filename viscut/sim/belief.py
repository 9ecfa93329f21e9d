"""A scenario's calibration: the truth the plant is built with, and the belief the
controller starts from (the truth changed by the scenario's ``[calibration]`` errors, or
the absolute values of its ``[belief]``)."""

from __future__ import annotations

import numpy as np

from viscut.camera import Camera, intrinsic_matrix
from viscut.controller.setup import Calibration
from viscut.geometry import look_at, make_T, rot_rpy
from viscut.scenario import CalibrationSpec, CameraSpec, Pose, Scenario

__all__ = ["believed_calibration", "scenario_calibration", "camera_of"]


def believed_calibration(truth: Calibration, c: CalibrationSpec) -> Calibration:
    """The truth changed by the scenario's calibration errors (see
    :class:`~viscut.scenario.CalibrationSpec` for the frames of each error)."""
    cam = truth.camera
    K = cam.K.copy()
    K[0, 0] *= 1.0 + c.focal
    K[1, 1] *= 1.0 + c.focal
    K[0, 2] += c.principal_point[0]
    K[1, 2] += c.principal_point[1]
    T_wc = cam.T_world_cam @ make_T(rot_rpy(*c.camera_rpy))
    T_wc[:3, 3] += np.asarray(c.camera_xyz, dtype=float)
    T_wo = truth.T_world_obj @ make_T(rot_rpy(*c.object_rpy), c.object_xyz)
    T_fk = truth.T_flange_knife @ make_T(rot_rpy(*c.knife_rpy))
    T_fk[:3, 3] += np.asarray(c.knife_xyz, dtype=float)
    dist = np.asarray(cam.dist, dtype=float) + np.asarray(c.distortion, dtype=float)
    return Calibration(Camera(K, T_wc, cam.width, cam.height, dist), T_wo, T_fk)


def camera_of(c: CameraSpec) -> Camera:
    """The pinhole camera (with its lens) a ``[camera]`` table describes."""
    return Camera(
        intrinsic_matrix(c.fx, c.fy, c.cx, c.cy),
        look_at(c.position, c.look_at, c.up),
        c.width,
        c.height,
        np.asarray(c.distortion, dtype=float),
    )


def _T(p: Pose) -> np.ndarray:
    return make_T(rot_rpy(*p.rpy), p.xyz)


def scenario_calibration(s: Scenario) -> tuple[Calibration, Calibration]:
    """(truth, belief) of the calibration of scenario ``s``: the belief is the truth changed
    by ``[calibration]``'s errors, except for what ``[belief]`` gives, which is believed as
    written."""
    truth = Calibration(camera_of(s.camera), _T(s.object.pose), _T(s.knife.mount))
    belief = believed_calibration(truth, s.calibration)
    b = s.belief
    if b is None:
        return truth, belief
    return truth, Calibration(
        camera_of(b.camera) if b.camera is not None else belief.camera,
        _T(b.object.pose) if b.object is not None else belief.T_world_obj,
        _T(b.knife.mount) if b.knife is not None else belief.T_flange_knife,
    )
