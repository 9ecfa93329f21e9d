"""Multi-point visual tracking controller, eq. (24)-(29) (after Wang et al. [22]).

Given desired image trajectories y_d, yd_d, ydd_d of the three knife markers (6-vectors,
stacked u1 v1 u2 v2 u3 v3), the marker image positions y and velocities yd (from the
:class:`~viscut.controller.observer.MarkerObserver`), and the encoders q, qd, the torque is (eq. 29)::

    tau = H qdd_r + C qd_r + G - K1 S_q - J^T D^T K2 S_y

with the nominal references (eq. 24-26)::

    yd_r = yd_d - lambda Delta_y - k_i int Delta_y dt,   Delta_y = y - y_d
    qd_r = (D J)^-1 Z yd_r

``D`` (6x9) is block-diagonal with the depth-independent matrices D_i = m12^T - y_i m3^T
(eq. 20, first three columns), ``J`` (9x6) stacks the marker Jacobians J_i (eq. 22), and
``Z = diag(z1, z1, z2, z2, z3, z3)`` holds the marker depths z_i = m3^T X_i (eq. 21)
computed from forward kinematics and the calibrated camera. Eq. (26) as printed inverts a
3x6 J_i; the sound reading is this stacked 6x6 solve. Near a singular D J a damped
least-squares inverse is used and reported (``damped``). ``qdd_r`` is the analytic
derivative: ``(D J)^-1 [Zd yd_r + Z ydd_r - (Dd J + D Jd) qd_r]`` with Dd_i = -yd_i m3^T,
Zd_i = m3^T J_i qd. S_y = yd - yd_r and S_q = qd - qd_r (eq. 27-28). The bracket
``[1/2 Hdot + C_skew]`` is Pinocchio's Coriolis matrix C (see ``robot.py``).

Gains: the paper's K1 = 3.4e-10 I6, K2 = 1.5e-12 I6, lambda = 10 were for its own robot
and units (and a 0.125 s loop, surely around an inner servo); in SI units on a UR5 they are no
feedback at all. viscut's defaults: K1 = kappa H(q0) with kappa = 300 (a uniform K1 = k I is
capped near k = 34 by wrist 3's 0.017 kg m^2 inertia at 1 kHz), K2 = 1e-5 I6, lambda = 10.
The integral gain k_i (not in the paper; default 20 1/s^2, set 0 for the paper's law) removes
the steady image error a constant external force such as the cutting force leaves: measured
1.15 px for 10 N along the cut with k_i = 0 on the default rig (a first-order estimate
is about 2660 / (lambda kappa) px for a camera like the default's). The integral runs only on components
whose error is below ``ki_band`` px (conditional integration), so the approach transient does
not wind it up.

The torque is clipped to the URDF's limits (``saturated`` says when); a non-finite torque
raises instead of being sent. The controller never reads the plant: it takes images' marker positions and encoders only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from viscut.camera import Camera, interaction_matrix, project
from viscut.controller._kernels import vtc_core
from viscut.robot import Arm, Kinematics

Array = NDArray[np.float64]

__all__ = [
    "ControllerGains",
    "VisualTrackingController",
    "VisualVelocityController",
    "ControlOutput",
    "JointTracker",
    "JointVelocityTracker",
    "CommandHistory",
]


@dataclass(frozen=True)
class ControllerGains:
    """lambda (1/s), K1 = kappa H(q0), K2 = k2 I6, integral k_i (1/s^2), DLS damping."""

    lambda_: float = 10.0
    kappa: float = 300.0
    k2: float = 1e-5
    ki: float = 20.0
    ki_band: float = 3.0  # px: the integral runs only where |Delta_y| is below this (anti-windup)
    damping: float = 1e-4
    sigma_min: float = 1e-3  # relative smallest singular value of D J below which to damp


@dataclass
class ControlOutput:
    """One controller step: torque and diagnostics."""

    tau: Array
    qd_r: Array
    qdd_r: Array
    S_q: Array
    S_y: Array
    image_error: Array
    damped: bool
    cond_DJ: float
    saturated: bool = False
    #: the joint velocities to command (rad/s), for an arm that takes velocities; None for torque
    qd_cmd: Array | None = None

    def command(self, kind: str) -> Array:
        """What an arm that takes ``kind`` ("torque" or "velocity") is sent: ``tau`` or ``qd_cmd``."""
        if kind == "torque":
            return self.tau
        if self.qd_cmd is None:
            raise ValueError("a velocity command from a torque controller")
        return self.qd_cmd


class VisualTrackingController:
    """Eq. (24)-(29). State: the integral of the image error (if k_i > 0)."""

    def __init__(self, arm: Arm, camera: Camera, gains: ControllerGains, q0: ArrayLike):
        self.arm = arm
        self.camera = camera
        self.gains = gains
        self.M = camera.M()  # eq. (16): world = robot base frame
        self.m3 = self.M[2, :3]
        self.K1 = gains.kappa * arm.H(np.asarray(q0, dtype=float))
        self.K2 = gains.k2 * np.eye(6)
        self.int_err = np.zeros(6)
        self.damped_steps = 0
        self._out = np.empty((7, max(arm.nv, 6)))  # the kernel's output rows (see ``step``)
        # one step now, its state discarded: the numba kernel is compiled or loaded from the
        # cache here, not inside the first control period (a 15 ms step)
        q = np.asarray(q0, dtype=float)
        y = project(self.M, arm.markers(q), on_behind="nan")[0].ravel()
        y = np.where(np.isfinite(y), y, 0.0)
        try:
            self.step(q, np.zeros(arm.nv), y, np.zeros(6), y, np.zeros(6), np.zeros(6), 1e-3)
        except (FloatingPointError, np.linalg.LinAlgError):
            pass  # a warm-up only: the real steps report their own failures
        self.int_err[:] = 0.0
        self.damped_steps = 0

    def reset(self, q: ArrayLike | None = None) -> None:
        """Clear the integral (and, given ``q``, take K1 = kappa H(q) there)."""
        self.int_err[:] = 0.0
        self.damped_steps = 0
        if q is not None:
            self.K1 = self.gains.kappa * self.arm.H(np.asarray(q, dtype=float))

    def set_model(self, arm: Arm, camera: Camera) -> None:
        """Use a new calibration: the arm (knife mount) and camera the Jacobians come from."""
        self.arm, self.camera = arm, camera
        self.M = camera.M()
        self.m3 = self.M[2, :3]

    def _inv(self, A: Array) -> tuple[Array, bool, float]:
        s = np.linalg.svd(A, compute_uv=False)
        cond = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
        if s[-1] < self.gains.sigma_min * s[0]:
            mu2 = (self.gains.damping * s[0]) ** 2
            return np.asarray(A.T @ np.linalg.inv(A @ A.T + mu2 * np.eye(A.shape[0])), float), True, cond
        return np.asarray(np.linalg.inv(A), float), False, cond

    def step(
        self,
        q: Array,
        qd: Array,
        y: Array,
        yd: Array,
        y_d: Array,
        yd_d: Array,
        ydd_d: Array,
        dt: float,
        kin: Kinematics | None = None,
    ) -> ControlOutput:
        """Torque for one control period. y, yd, y_d, yd_d, ydd_d are (6,) px, px/s, px/s^2.

        ``kin``: the arm's kinematics at (q, qd) if the caller already has them (one forward
        kinematics pass per control step). The algebra runs in a numba kernel
        (``viscut.controller._kernels.vtc_core``); :meth:`step_ref` is the numpy reference."""
        g = self.gains
        if kin is None:
            kin = self.arm.kinematics(q, qd)
        arm = self.arm
        nv = arm.nv
        out = self._out
        qd = np.asarray(qd, float)
        # eq. (23)'s terms straight from Pinocchio's buffers (the kernel reads them at once):
        # H's upper triangle (crba), C, G
        m, d = arm.model, arm.data
        H = pin.crba(m, d, q)
        C = pin.computeCoriolisMatrix(m, d, q, qd)
        G = pin.computeGeneralizedGravity(m, d, q)
        damped, cond, finite, saturated = vtc_core(
            self.M,
            y,
            yd,
            y_d,
            yd_d,
            ydd_d,
            self.int_err,
            kin.X,
            kin.J,
            kin.dJ_knife,
            kin.Jw_base,
            kin._Jw_qd,
            kin.r_base,
            kin.R_world_base,
            H,
            C,
            G,
            self.K1,
            self.K2,
            qd,
            g.lambda_,
            g.ki,
            g.ki_band,
            dt,
            g.sigma_min,
            g.damping,
            arm.tau_limit,
            out,
        )
        if not finite:
            raise FloatingPointError("visual tracking controller produced a non-finite torque")
        self.damped_steps += int(damped)
        o = out.copy()  # the step's rows; the outputs are views of this copy
        return ControlOutput(
            o[6, :nv], o[1, :nv], o[2, :nv], o[3, :nv], o[4, :6], o[5, :6], bool(damped), float(cond), bool(saturated)
        )

    def step_ref(
        self, q: Array, qd: Array, y: Array, yd: Array, y_d: Array, yd_d: Array, ydd_d: Array, dt: float
    ) -> ControlOutput:
        """Numpy reference of :meth:`step` (the equations as written)."""
        g = self.gains
        kin = self.arm.kinematics(q, qd)
        Y = y.reshape(3, 2)
        Yd = yd.reshape(3, 2)
        D_i = interaction_matrix(self.M, Y)  # (3, 2, 3)
        z = kin.X @ self.m3 + self.M[2, 3]
        zd = np.einsum("k,ikn,n->i", self.m3, kin.J, qd)
        DJ = np.einsum("iak,ikn->ian", D_i, kin.J).reshape(6, self.arm.nv)
        DJinv, damped, cond = self._inv(DJ)
        self.damped_steps += int(damped)
        dy = y - y_d
        # conditional integration (anti-windup): large transients do not charge the integral
        self.int_err += np.where(np.abs(dy) < g.ki_band, dy, 0.0) * dt
        yd_r = yd_d - g.lambda_ * dy - g.ki * self.int_err  # eq. (24)
        ydd_r = ydd_d - g.lambda_ * (yd - yd_d) - g.ki * dy
        Z = np.repeat(z, 2)
        Zd = np.repeat(zd, 2)
        qd_r = DJinv @ (Z * yd_r)  # eq. (26), stacked
        # d/dt (D J) qd_r = (Dd J + D Jd) qd_r, Dd_i = -yd_i m3^T
        Jqr = np.einsum("ikn,n->ik", kin.J, qd_r)  # J_i qd_r (3, 3)
        Dd_term = -Yd * (Jqr @ self.m3)[:, None]  # (3, 2)
        Jd_qr = kin.jdot_times(qd_r)  # Jdot(q, qd) qd_r
        D_term = np.einsum("iak,ik->ia", D_i, Jd_qr)
        qdd_r = DJinv @ (Zd * yd_r + Z * ydd_r - (Dd_term + D_term).ravel())
        S_y = yd - yd_r  # eq. (27)
        S_q = qd - qd_r  # eq. (28)
        H = self.arm.H(q)
        C = self.arm.C(q, qd)
        G = self.arm.G(q)
        JD = np.einsum("ikn,iak->nia", kin.J, D_i).reshape(self.arm.nv, 6)  # J^T D^T
        tau = H @ qdd_r + C @ qd_r + G - self.K1 @ S_q - JD @ (self.K2 @ S_y)  # eq. (29)
        if not np.all(np.isfinite(tau)):
            raise FloatingPointError("visual tracking controller produced a non-finite torque")
        lim = self.arm.tau_limit
        saturated = bool(np.any(np.abs(tau) > lim))
        return ControlOutput(np.clip(tau, -lim, lim), qd_r, qdd_r, S_q, S_y, dy, damped, cond, saturated)


@dataclass
class JointTracker:
    """Computed-torque tracking of a joint trajectory (the calibration motion, which must not
    depend on the camera): ``tau = H (qdd_d + Kd (qd_d - qd) + Kp (q_d - q)) + C qd + G`` with
    ``Kp = omega^2``, ``Kd = 2 zeta omega`` (critically damped at ``omega`` rad/s), torques
    clipped to the URDF limits."""

    arm: Arm
    omega: float = 25.0
    zeta: float = 1.0

    def step(self, q: Array, qd: Array, q_d: Array, qd_d: Array, qdd_d: Array) -> ControlOutput:
        kp, kd = self.omega**2, 2.0 * self.zeta * self.omega
        a = qdd_d + kd * (qd_d - qd) + kp * (q_d - q)
        tau = self.arm.H(q) @ a + self.arm.C(q, qd) @ qd + self.arm.G(q)
        lim = self.arm.tau_limit
        z = np.zeros(6)
        return ControlOutput(
            np.minimum(np.maximum(tau, -lim), lim),
            qd_d,
            qdd_d,
            qd - qd_d,
            z,
            z,
            False,
            1.0,
            bool((np.abs(tau) > lim).any()),
        )


class CommandHistory:
    """The joint velocities commanded but not yet acting, for an arm that obeys a command
    ``latency`` s after the reading it was computed from.

    The reading q(t) shows the commands of up to ``latency`` ago; those sent since then will
    move the arm by ``period * sum`` of them before the next command acts. :meth:`ahead` is
    that predicted configuration, which the velocity controllers close their loop on (a Smith
    predictor: the delay leaves the feedback loop, which then behaves as without it)."""

    def __init__(self, nv: int, latency: float, period: float):
        if not period > 0:
            raise ValueError(f"command period must be > 0, got {period}")
        #: the latency on the control grid (what the controller predicts across)
        self.steps = max(int(round(latency / period)), 0)
        self.period = float(period)
        self.latency = self.steps * self.period
        self._buf = np.zeros((max(self.steps, 1), nv))
        self._sum = np.zeros(nv)
        self._i = 0

    def ahead(self, q: Array) -> Array:
        """q predicted at the time the next command acts."""
        return np.asarray(q, dtype=float) + self.period * self._sum

    def push(self, qd_cmd: Array) -> None:
        """Record the command just sent."""
        if self.steps == 0:
            return
        old = self._buf[self._i]
        self._sum += qd_cmd - old
        self._buf[self._i] = qd_cmd
        self._i = (self._i + 1) % self.steps

    def reset(self) -> None:
        self._buf[:] = 0.0
        self._sum[:] = 0.0


class VisualVelocityController:
    """The kinematic counterpart of eq. (24)-(26), for an arm that takes joint velocities:
    ``qd_cmd = (D J)^-1 Z yd_r`` with ``yd_r = yd_d - lambda Delta_y - k_i int Delta_y dt``
    (eq. 24 and 26 as in :class:`VisualTrackingController`; the arm's own velocity servo then
    plays the part of eq. 27-29). This is image-based visual servoing at velocity level, with
    the depth-independent matrices of eq. (20) and the marker depths of eq. (21).

    ``y`` and ``y_d`` are taken at the time the command acts (the caller predicts y at the
    configuration :meth:`CommandHistory.ahead` gives, and reads the plan ``latency`` ahead).
    The command is clipped to the joints' speed limits (``saturated`` says when)."""

    def __init__(self, arm: Arm, camera: Camera, gains: ControllerGains):
        self.arm = arm
        self.gains = gains
        self.set_model(arm, camera)
        self.int_err = np.zeros(6)
        self.damped_steps = 0

    def reset(self, q: ArrayLike | None = None) -> None:
        """Clear the integral."""
        self.int_err[:] = 0.0
        self.damped_steps = 0

    def set_model(self, arm: Arm, camera: Camera) -> None:
        """Use a new calibration: the arm (knife mount) and camera the Jacobians come from."""
        self.arm, self.camera = arm, camera
        self.M = camera.M()
        self.m3 = self.M[2, :3]

    def step(self, y: Array, y_d: Array, yd_d: Array, dt: float, kin: Kinematics) -> ControlOutput:
        """Joint velocities for one period; ``kin`` the kinematics at the predicted
        configuration, ``y`` (6,) px the markers there, ``y_d``, ``yd_d`` (6,) the plan then."""
        g = self.gains
        Y = np.asarray(y, float).reshape(3, 2)
        D_i = interaction_matrix(self.M, Y)  # (3, 2, 3), eq. (20)
        z = kin.X @ self.m3 + self.M[2, 3]  # eq. (21)
        DJ = np.einsum("iak,ikn->ian", D_i, kin.J).reshape(6, self.arm.nv)
        sv = np.linalg.svd(DJ, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else np.inf
        damped = bool(sv[-1] < g.sigma_min * sv[0])
        dy = y - y_d
        self.int_err += np.where(np.abs(dy) < g.ki_band, dy, 0.0) * dt
        yd_r = yd_d - g.lambda_ * dy - g.ki * self.int_err  # eq. (24)
        rhs = np.repeat(z, 2) * yd_r
        if damped:
            mu2 = (g.damping * sv[0]) ** 2
            qd = DJ.T @ np.linalg.solve(DJ @ DJ.T + mu2 * np.eye(6), rhs)
        else:
            qd = np.linalg.solve(DJ, rhs)  # eq. (26), stacked
        self.damped_steps += int(damped)
        if not np.all(np.isfinite(qd)):
            raise FloatingPointError("visual velocity controller produced a non-finite joint velocity")
        lim = self.arm.qd_limit
        saturated = bool(np.any(np.abs(qd) > lim))
        qd_c = np.clip(qd, -lim, lim)
        z6 = np.zeros(self.arm.nv)
        return ControlOutput(z6, qd, z6, z6, np.zeros(6), dy, damped, cond, saturated, qd_c)


@dataclass
class JointVelocityTracker:
    """Velocity tracking of a joint trajectory for an arm that takes joint velocities:
    ``qd_cmd = qd_d + kp (q_d - q)``, with q the configuration predicted for when the command
    acts and the trajectory read then; clipped to the speed limits."""

    arm: Arm
    kp: float = 10.0

    def step(self, q: Array, q_d: Array, qd_d: Array) -> ControlOutput:
        qd = np.asarray(qd_d, float) + self.kp * (np.asarray(q_d, float) - q)
        lim = self.arm.qd_limit
        z = np.zeros(6)
        zn = np.zeros(self.arm.nv)
        return ControlOutput(
            zn, qd, zn, q - q_d, z, z, False, 1.0, bool((np.abs(qd) > lim).any()), np.clip(qd, -lim, lim)
        )
