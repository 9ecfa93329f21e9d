"""The calibration motion: a short excitation of the knife before the approach (issue #13).

Self-calibration of the camera against the arm needs the knife markers seen in many distinct
poses spread over centimetres and tens of degrees (FIELD-NOTES: 30 poses over +-5 cm and
+-20 deg pin the camera to about a millimetre; the approach alone, +-1 cm and +-3 deg, does
not). The motion is planned from the encoders and the arm model only, never from the camera,
so a rough calibration cannot make it go astray: knife poses offset from the initial one
(translations up and sideways, rotations about the markers' centroid, so the blade's tip
only rises), solved by inverse kinematics and joined in joint space by minimum-jerk segments
that start and stop at rest. It ends back at the initial configuration and holds there.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..geometry import make_T, rot_rpy
from ..robot import Arm, IKError

Array = NDArray[np.float64]

__all__ = ["ExcitationPlan", "EXCITATION_OFFSETS"]

#: (dx, dy, dz) m in the world, (rx, ry, rz) rad about the world axes through the markers'
#: centroid: the knife poses visited, relative to the initial one.
EXCITATION_OFFSETS = np.array([
    [0.045, 0.000, 0.010, 0.00, 0.00, 0.35],
    [-0.040, 0.025, 0.035, 0.30, 0.00, 0.00],
    [0.000, -0.030, 0.045, 0.00, 0.30, -0.25],
    [0.035, 0.030, 0.005, -0.25, -0.25, 0.00],
    [-0.035, -0.020, 0.025, 0.00, 0.30, 0.30],
    [0.020, 0.000, 0.040, 0.25, -0.20, -0.30],
])


class ExcitationPlan:
    """Joint trajectory q_d(t), qd_d(t), qdd_d(t) through the excitation poses over
    [t0, t0 + duration - hold], then holding q0 until t0 + duration.

    Poses that inverse kinematics cannot reach within the joint limits are visited at half,
    then a quarter of their offset, or dropped.
    """

    def __init__(self, arm: Arm, q0: ArrayLike, t0: float, duration: float, hold: float = 0.3,
                 offsets: ArrayLike = EXCITATION_OFFSETS):
        q0 = np.asarray(q0, dtype=float)
        T0 = arm.knife_pose(q0)
        c = arm.markers(q0).mean(axis=0)
        qs = [q0]
        for off in np.asarray(offsets, dtype=float):
            for scale in (1.0, 0.5, 0.25):
                o = scale * off
                R = rot_rpy(*o[3:])
                T = make_T(R, R @ (T0[:3, 3] - c) + c + o[:3])
                T[:3, :3] = R @ T0[:3, :3]
                try:
                    qs.append(arm.ik(T, qs[-1], tol=1e-7))
                    break
                except IKError:
                    continue
        qs.append(q0)
        self.q = np.array(qs)
        self.t0 = float(t0)
        self.t_motion = max(float(duration) - hold, 1e-3)
        self.t_end = self.t0 + float(duration)
        self.seg = self.t_motion / (len(self.q) - 1)

    @property
    def motion_end(self) -> float:
        """Time at which the motion is over (the arm holds q0 from then on)."""
        return self.t0 + self.t_motion

    def __call__(self, t: float) -> tuple[Array, Array, Array]:
        """(q_d, qd_d, qdd_d) at time t."""
        u = (t - self.t0) / self.seg
        n = len(self.q) - 1
        if u <= 0.0:
            return self.q[0].copy(), np.zeros_like(self.q[0]), np.zeros_like(self.q[0])
        if u >= n:
            return self.q[-1].copy(), np.zeros_like(self.q[0]), np.zeros_like(self.q[0])
        i = int(u)
        s = u - i
        dq = self.q[i + 1] - self.q[i]
        b = s**3 * (10 - 15 * s + 6 * s * s)
        bd = 30 * s**2 * (1 - s) ** 2 / self.seg
        bdd = (60 * s - 180 * s**2 + 120 * s**3) / self.seg**2
        return self.q[i] + b * dq, bd * dq, bdd * dq
