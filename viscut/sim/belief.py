"""A scenario's calibration: the truth the plant is built with, and the belief the
controller starts from (the truth changed by the scenario's ``[calibration]`` errors)."""

from __future__ import annotations

import numpy as np

from viscut.camera import Camera, intrinsic_matrix
from viscut.controller.setup import Calibration
from viscut.geometry import look_at, make_T, rot_rpy
from viscut.scenario import CalibrationSpec, Scenario

__all__ = ["believed_calibration", "scenario_calibration"]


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


def scenario_calibration(s: Scenario) -> tuple[Calibration, Calibration]:
    """(truth, belief) of the calibration of scenario ``s``."""
    c, k, o = s.camera, s.knife, s.object
    cam = Camera(
        intrinsic_matrix(c.fx, c.fy, c.cx, c.cy),
        look_at(c.position, c.look_at, c.up),
        c.width,
        c.height,
        np.asarray(c.distortion, dtype=float),
    )
    truth = Calibration(cam, make_T(rot_rpy(*o.pose.rpy), o.pose.xyz), make_T(rot_rpy(*k.mount.rpy), k.mount.xyz))
    return truth, believed_calibration(truth, s.calibration)
