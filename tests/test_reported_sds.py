"""The standard deviations a run reports beside its errors (metrics.json)."""

from __future__ import annotations

import numpy as np

from viscut.controller.calib import PoseEstimate
from viscut.geometry import make_T, rot_rpy
from viscut.sim.loop import _height_sd, believed_sds


def test_the_tops_height_sd_is_the_pose_covariance_along_the_world_vertical():
    """A pose whose translation in the camera is uncertain by (1, 2, 3) mm: with the camera's
    z axis pointing down, the height's sd is the camera-z sd; turned to look horizontally
    (camera y down), the camera-y sd; a rotation's sd adds the lever of the markers' mean."""
    cov = np.diag([0.0, 0.0, 0.0, 1e-6, 4e-6, 9e-6])
    feat = np.zeros((3, 3))
    down = make_T(rot_rpy(np.pi, 0.0, 0.0), [0.0, 0.0, 0.5])  # camera z -> world -z
    est = PoseEstimate(make_T(np.eye(3), [0.0, 0.0, 0.5]), 0.1, 7, cov)
    assert abs(_height_sd(est, down, feat) - 3e-3) < 1e-9
    side = make_T(rot_rpy(-np.pi / 2, 0.0, 0.0), [0.0, -0.5, 0.1])  # camera y -> world -z
    assert abs(_height_sd(est, side, feat) - 2e-3) < 1e-9
    # 1 mrad about the camera's x axis at 0.1 m along its y (the world's horizontal here)
    rot = PoseEstimate(make_T(np.eye(3), [0.0, 0.0, 0.5]), 0.1, 7, np.diag([1e-6, 0, 0, 0, 0, 0]))
    lever = np.tile([0.0, 0.1, 0.0], (3, 1))
    assert abs(_height_sd(rot, down, lever) - 1e-4) < 1e-9


def test_a_given_calibration_reports_no_sd():
    out = believed_sds(None, None)
    assert set(out) >= {"camera_position_sd_mm", "object_in_camera_sd_mm", "knife_mount_sd_deg"}
    assert all(v is None for v in out.values())
