"""The commander: one control period's command, in the arm's form (joint torques, eq. 26-29,
or joint velocities), for a joint path or for the visual tracking law.

An arm that takes joint velocities gets the velocity forms, closed on the configuration
predicted for when the command acts: the commands still in flight (:class:`CommandHistory`)
carry the encoders ``lead`` s ahead.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera, PointsBehindCamera
from viscut.controller.control import (
    CommandHistory,
    ControllerGains,
    ControlOutput,
    JointTracker,
    JointVelocityTracker,
    VisualTrackingController,
    VisualVelocityController,
)
from viscut.controller.observer import MarkerObserver
from viscut.controller.plan import Planner
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["Commander", "warm_up"]

JointPathLike = Callable[[float], tuple[Array, ...]]


class Commander:
    """The law's torque and velocity forms, and the joint trackers, on the current arm."""

    def __init__(self, arm: Arm, velocity: bool, actuation_latency: float, dt: float):
        self.velocity = velocity
        self.dt = dt
        self.joint = JointTracker(arm)
        self.jvel = JointVelocityTracker(arm)
        self.hist = CommandHistory(arm.nv, actuation_latency if velocity else 0.0, dt)
        self.lead = self.hist.latency  # s: how far ahead the commands act
        self._hold_q: Array | None = None

    def set_arm(self, arm: Arm) -> None:
        """The calibrated knife mount for the joint trackers."""
        self.joint.arm = arm
        self.jvel.arm = arm

    def track(self, t: float, q: Array, qd: Array, path: JointPathLike) -> ControlOutput:
        """Follow the joint trajectory ``path(t) -> (q_d, qd_d, qdd_d)``: computed torque, or
        (velocity) the velocity tracker on the configuration predicted ``lead`` s ahead."""
        if self.velocity:
            return self.jvel.step(self.hist.ahead(q), *path(t + self.lead)[:2])
        return self.joint.step(q, qd, *path(t))

    def hold(self, t: float, q: Array, qd: Array) -> ControlOutput:
        """Hold the arm where it was at the first call."""
        if self._hold_q is None:
            self._hold_q = np.asarray(q, dtype=float).copy()
        hold, z = self._hold_q, np.zeros_like(self._hold_q)
        return self.track(t, q, qd, lambda _t: (hold, z, z))

    def visual(
        self,
        t: float,
        q: Array,
        qd: Array,
        ctl: VisualTrackingController | VisualVelocityController,
        planner: Planner,
        obs: MarkerObserver,
        arm: Arm,
    ) -> tuple[ControlOutput, Array]:
        """The visual tracking law on the observer's marker estimate and the plan: eq. (29)
        (torque), or its velocity form on the configuration ``lead`` s ahead; also y_d now."""
        if isinstance(ctl, VisualVelocityController):
            q_a = self.hist.ahead(q)
            kin = arm.kinematics(q_a)
            y, _ = obs.estimate(q_a, np.zeros_like(q_a), kin)
            y_a, yd_a, _ = planner(t + self.lead)
            out = ctl.step(y, y_a, yd_a, self.dt, kin)
            return out, planner(t)[0]  # the plan now, for the records
        kin = arm.kinematics(q, qd)  # one forward-kinematics pass for the whole step
        y, yd = obs.estimate(q, qd, kin)
        y_d, yd_d, ydd_d = planner(t)
        return ctl.step(q, qd, y, yd, y_d, yd_d, ydd_d, self.dt, kin), y_d

    def sent(self, out: ControlOutput) -> None:
        """A velocity command sent: it acts ``lead`` s from now."""
        if self.velocity and out.qd_cmd is not None:
            self.hist.push(out.qd_cmd)


def warm_up(arm: Arm, camera: Camera, gains: ControllerGains) -> None:
    """Run the visual control step's kernels once on throwaway objects, so that they are
    compiled or loaded from numba's cache now and not inside a control period (with the frames
    in a worker process the visual controller is built there, and the loop's process would
    otherwise load them in its first visual control step)."""
    q = arm.neutral()
    qd = np.zeros(arm.nv)
    try:
        MarkerObserver(arm, camera).estimate(q, qd, arm.kinematics(q, qd))
        VisualTrackingController(arm, camera, gains, q)  # it takes one step itself
    except (PointsBehindCamera, FloatingPointError, np.linalg.LinAlgError):
        pass  # a warm-up only (markers behind the camera at this pose): the kernels ran
