"""The simulated arm: forward dynamics under joint torques, with the URDF's limits (the
plant's; the controller knows the arm only through :class:`viscut.robot.Arm`)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from viscut.plant._arm_kernels import arm_state_fault, clip_torques
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["ArmSim", "ArmStopped", "Actuator"]


class ArmStopped(RuntimeError):
    """The arm simulation stopped: a joint limit, a velocity limit or a non-finite value."""


class ArmSim:
    """Forward dynamics of the arm (Pinocchio ABA), semi-implicit Euler at ``dt`` (the viscous
    friction implicit, so that any ``friction`` >= 0 only dissipates; :meth:`_advance`).

    ``step(tau, f_knife)`` saturates the torques at the URDF limits, adds viscous joint
    friction ``-friction * qd`` and the torques of an external force ``f_knife`` (world, N)
    applied at the cutting point X_R (and an optional torque, world, N m), and advances one
    step. It raises :class:`ArmStopped` at a joint limit, a velocity twice the URDF limit or a
    non-finite value, so a run stops cleanly instead of producing NaN.
    """

    def __init__(self, arm: Arm, q0: ArrayLike, dt: float = 1e-3, friction: float = 0.0):
        self.arm = arm
        self.data = arm.new_data()
        self.q = np.asarray(q0, dtype=float).copy()
        self.qd = np.zeros(arm.nv)
        self.dt = float(dt)
        self.friction = float(friction)
        self.t = 0.0
        self.tau_applied = np.zeros(arm.nv)
        self.saturated = False

    def step(self, tau: ArrayLike, f_knife: ArrayLike | None = None, m_knife: ArrayLike | None = None) -> None:
        """One step (see the class docstring). The torque and state checks are numba kernels
        (:mod:`viscut.plant._arm_kernels`: numpy's reductions on 6-vectors would be a third of a
        step), and a zero knife wrench adds no joint torques, so its Jacobian is not computed;
        :meth:`_step_ref` is the numpy reference."""
        arm, m, d = self.arm, self.arm.model, self.data
        tau = np.ascontiguousarray(tau, dtype=float)
        tau_s = np.empty_like(tau)
        finite, self.saturated = clip_torques(tau, arm.tau_limit, tau_s)
        if not finite:
            raise ArmStopped(f"non-finite joint torque commanded at t = {self.t:.3f} s")
        self.tau_applied = tau_s
        tau_tot = tau_s
        w = None
        if f_knife is not None or m_knife is not None:
            w = np.zeros(6)
            Rb = arm._R_wb
            if f_knife is not None:
                w[:3] = Rb.T @ np.asarray(f_knife, dtype=float)
            if m_knife is not None:
                w[3:] = Rb.T @ np.asarray(m_knife, dtype=float)
        if w is not None and w.any():
            pin.computeJointJacobians(m, d, self.q)
            pin.updateFramePlacements(m, d)
            Jk = pin.getFrameJacobian(m, d, arm.knife_frame, pin.LOCAL_WORLD_ALIGNED)
            tau_tot = tau_tot + Jk.T @ w
        self._advance(tau_tot)
        fault, j = arm_state_fault(self.q, self.qd, arm.q_lower, arm.q_upper, arm.qd_limit)
        if fault == 1:
            raise ArmStopped(f"non-finite joint state at t = {self.t:.3f} s")
        if fault == 2:
            raise ArmStopped(f"joint {j + 1} reached its position limit at t = {self.t:.3f} s")
        if fault == 3:
            raise ArmStopped(f"joint {j + 1} exceeded twice its velocity limit at t = {self.t:.3f} s")

    def _advance(self, tau: Array) -> None:
        """One semi-implicit Euler step under the joint torques ``tau`` (N m), with the viscous
        friction ``-friction * qd`` taken at the new velocity (implicit): (I + dt b M^-1)
        qd+ = qd + dt ABA(q, qd, tau). Explicit friction is unstable once dt b lambda_max(M^-1)
        exceeds 2 (b = 40 N m s/rad on the UR5's light wrist runs away within 0.1 s); the
        implicit step only dissipates. Without
        friction it is the plain semi-implicit step."""
        m, d = self.arm.model, self.data
        qdd = pin.aba(m, d, self.q, self.qd, tau)
        if self.friction > 0.0:
            Minv = pin.computeMinverse(m, d, self.q)  # the upper triangle
            Minv = np.triu(Minv) + np.triu(Minv, 1).T
            self.qd = np.linalg.solve(np.eye(self.arm.nv) + (self.dt * self.friction) * Minv, self.qd + self.dt * qdd)
        else:
            self.qd = self.qd + self.dt * qdd
        self.q = pin.integrate(m, self.q, self.dt * self.qd)
        self.t += self.dt

    def _step_ref(self, tau: ArrayLike, f_knife: ArrayLike | None = None, m_knife: ArrayLike | None = None) -> None:
        """Numpy reference of :meth:`step`."""
        arm, m, d = self.arm, self.arm.model, self.data
        tau = np.asarray(tau, dtype=float)
        if not np.all(np.isfinite(tau)):
            raise ArmStopped(f"non-finite joint torque commanded at t = {self.t:.3f} s")
        tau_s = np.clip(tau, -arm.tau_limit, arm.tau_limit)
        self.saturated = bool(np.any(tau_s != tau))
        self.tau_applied = tau_s
        tau_tot = tau_s
        if f_knife is not None or m_knife is not None:
            pin.computeJointJacobians(m, d, self.q)
            pin.updateFramePlacements(m, d)
            Jk = pin.getFrameJacobian(m, d, arm.knife_frame, pin.LOCAL_WORLD_ALIGNED)
            Rb = arm._R_wb
            w = np.zeros(6)
            if f_knife is not None:
                w[:3] = Rb.T @ np.asarray(f_knife, dtype=float)
            if m_knife is not None:
                w[3:] = Rb.T @ np.asarray(m_knife, dtype=float)
            tau_tot = tau_tot + Jk.T @ w
        self._advance(tau_tot)
        if not (np.all(np.isfinite(self.q)) and np.all(np.isfinite(self.qd))):
            raise ArmStopped(f"non-finite joint state at t = {self.t:.3f} s")
        if np.any(self.q < arm.q_lower) or np.any(self.q > arm.q_upper):
            j = int(np.flatnonzero((self.q < arm.q_lower) | (self.q > arm.q_upper))[0])
            raise ArmStopped(f"joint {j + 1} reached its position limit at t = {self.t:.3f} s")
        if np.any(np.abs(self.qd) > 2 * arm.qd_limit):
            j = int(np.flatnonzero(np.abs(self.qd) > 2 * arm.qd_limit)[0])
            raise ArmStopped(f"joint {j + 1} exceeded twice its velocity limit at t = {self.t:.3f} s")


class Actuator:
    """How the simulated arm obeys its commands, as a real arm does: a command arrives every
    ``period`` s and acts ``latency`` s after the reading it was computed from (rounded to
    the arm's steps), and is held until the next one acts.

    ``kind = "torque"``: the command is the joint torque of :meth:`ArmSim.step`.
    ``kind = "velocity"``: the arm's own joint-velocity servo follows it at every step,
    ``qdd = clip(kv e + ki int e, +-max_acceleration)`` with e the velocity error to the
    command clipped to the URDF's velocity limits, by computed torque on the arm's model
    (``H qdd + C qd + G``, plus the friction it knows of). The integral takes out what the
    cutting force leaves; the servo sees that force only through its effect, like a real one.
    """

    def __init__(
        self, sim: ArmSim, kind: str = "torque", latency: float = 0.0, max_acceleration: float = 20.0, kv: float = 150.0
    ):
        if kind not in ("torque", "velocity"):
            raise ValueError(f"robot.command: must be 'torque' or 'velocity', got {kind!r}")
        self.sim = sim
        self.kind = kind
        self.delay_steps = max(int(round(latency / sim.dt)), 0)
        self.max_acceleration = float(max_acceleration)
        self.kv = float(kv)
        self.ki = self.kv * self.kv / 4.0  # critically damped velocity loop
        nv = sim.arm.nv
        self._pending: deque = deque()  # (step at which it acts, command)
        self._k = 0
        self.u = np.zeros(nv)
        self._int = np.zeros(nv)
        self.saturated = False

    def command(self, u: ArrayLike) -> None:
        """A command computed from the reading of the current step."""
        self._pending.append((self._k + self.delay_steps, np.array(u, dtype=float)))

    def step(self, f_knife: ArrayLike | None = None, m_knife: ArrayLike | None = None) -> None:
        """One arm step with the command that acts now."""
        while self._pending and self._pending[0][0] <= self._k:
            self.u = self._pending.popleft()[1]
        sim = self.sim
        if self.kind == "torque":
            sim.step(self.u, f_knife, m_knife)
        else:
            arm, m, d = sim.arm, sim.arm.model, sim.data
            target = np.clip(self.u, -arm.qd_limit, arm.qd_limit)
            e = target - sim.qd
            a_raw = self.kv * e + self.ki * self._int
            a = np.clip(a_raw, -self.max_acceleration, self.max_acceleration)
            # conditional integration: the integral charges only while the servo is not at its
            # acceleration limit (no wind-up during a long ramp)
            self._int += np.where(a == a_raw, e, 0.0) * sim.dt
            tau = pin.rnea(m, d, sim.q, sim.qd, a) + sim.friction * sim.qd
            sim.step(tau, f_knife, m_knife)
        self.saturated = sim.saturated
        self._k += 1
