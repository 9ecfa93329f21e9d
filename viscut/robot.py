"""The 6-DOF arm holding the knife: its Pinocchio model, kinematics and dynamics (both sides
use it: the plant simulates it, :mod:`viscut.plant.arm`; the controller inverts it).

Dynamics (eq. 23): ``H(q) qdd + [1/2 Hdot + C_skew] qd + G(q) = tau``. Pinocchio's Coriolis
matrix ``C(q, qd)`` (``computeCoriolisMatrix``) satisfies ``Hdot = C + C^T``, so
``C - 1/2 Hdot`` is skew-symmetric and the paper's bracket is exactly Pinocchio's C:
``[1/2 Hdot + C_skew] = C``.

The knife frame F_k is fixed to the flange (``tool0`` for the UR arms) by ``T_flange_knife``.
The three marked points X_1..3 (eq. 17) and the cutting point X_R are fixed in F_k. Their
position Jacobians (eq. 22) are expressed in the world (= robot base) frame.

The default arm is the UR5 of example-robot-data, loaded by path (its 6.x package ships
only data). Joint limits, velocity limits and torque limits (150, 150, 150, 28, 28, 28 N m)
come from the URDF.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from viscut._robot_kernels import marker_kinematics
from viscut.geometry import cross, inv_T

Array = NDArray[np.float64]

__all__ = ["Arm", "Kinematics", "IKError", "urdf_path"]


class IKError(RuntimeError):
    """Inverse kinematics did not reach the requested pose."""


def urdf_path(model: str) -> Path:
    """Path of a URDF: ``ur3``, ``ur5``, ``ur10`` from example-robot-data, or a file path."""
    p = Path(model)
    if p.suffix == ".urdf":
        if not p.is_file():
            raise FileNotFoundError(f"robot.model: URDF file not found: {p}")
        # check the XML before Pinocchio's parser sees it (which prints C++ errors to stderr)
        import xml.etree.ElementTree as ET

        try:
            root = ET.parse(p).getroot()
        except (ET.ParseError, OSError, UnicodeDecodeError) as e:
            raise ValueError(f"robot.model: {p}: not a URDF (not XML: {e})") from None
        if root.tag != "robot":
            raise ValueError(f"robot.model: {p}: not a URDF (root element <{root.tag}>, expected <robot>)")
        return p
    rel = Path("cmeel.prefix/share/example-robot-data/robots/ur_description/urdf") / f"{model}_robot.urdf"
    for base in sys.path:
        cand = Path(base) / rel
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"robot.model: no URDF for {model!r} (known: ur3, ur5, ur10, or a .urdf path)")


def marker_jdot_times(dJ: Array, w: Array, wv: Array, r: Array, v: Array) -> Array:
    """Jdot_i v for points at offsets ``r`` (k, 3) from a frame origin, base-aligned.

    ``dJ`` (6, nv) is the frame Jacobian's time variation (world-aligned), ``w = Jw qd`` the
    frame's angular velocity and ``wv = Jw v``. Since J_i = Jv - [r_i]x Jw and
    r_i' = w x r_i: Jdot_i v = dJv v - r_i x (dJw v) - (w x r_i) x (Jw v). Returns (k, 3).
    """
    return (dJ[:3] @ v)[None, :] - cross(r, (dJ[3:] @ v)[None, :]) - cross(cross(w[None, :], r), wv[None, :])


@dataclass
class Kinematics:
    """Knife kinematics at one (q, qd): all in the world frame.

    Attributes:
        T_world_knife: (4, 4) knife pose.
        X: (3, 3) marker positions X_1..3 (rows, m).
        J: (3, 3, nv) marker position Jacobians (eq. 22).
        Jdot_qd: (3, 3) Jdot qd of each marker (m/s^2), when velocities were given.
        J_knife: (6, nv) knife-frame Jacobian (linear; angular), world-aligned, at X_R.
        dJ_knife: (6, nv) its time variation at the given qd (base-aligned), or None.
        r_base: (3, 3) marker offsets from X_R, base-aligned.
        R_world_base: (3, 3) base orientation in the world.
    """

    T_world_knife: Array
    X: Array
    J: Array
    J_knife: Array
    dJ_knife: Array | None = None
    r_base: Array | None = None
    R_world_base: Array | None = None
    _Jw_qd: Array | None = None
    _qd: Array | None = None
    _Jw: Array | None = None  # base-aligned angular Jacobian (``Jw_base``)

    @property
    def Jdot_qd(self) -> Array | None:
        """(3, 3) Jdot qd of each marker (m/s^2), when velocities were given (computed on use)."""
        return None if self.dJ_knife is None or self._qd is None else self.jdot_times(self._qd)

    @property
    def Jw_base(self) -> Array:
        """(3, nv) the knife frame's angular Jacobian, base-aligned."""
        if self._Jw is not None:
            return self._Jw
        if self.R_world_base is None:
            raise ValueError("kinematics was computed without the base orientation")
        return self.R_world_base.T @ self.J_knife[3:]

    def jdot_times(self, v: Array) -> Array:
        """Jdot_i(q, qd) v for the three markers (3, 3), world frame; needs ``qd`` given."""
        if self.dJ_knife is None or self._Jw_qd is None or self.r_base is None or self.R_world_base is None:
            raise ValueError("kinematics was computed without joint velocities")
        return marker_jdot_times(self.dJ_knife, self._Jw_qd, self.Jw_base @ v, self.r_base, v) @ self.R_world_base.T


class Arm:
    """A Pinocchio arm model with a knife. One model; :meth:`new_data` gives workspaces."""

    def __init__(
        self,
        model: str = "ur5",
        T_flange_knife: ArrayLike = np.eye(4),
        markers_knife: ArrayLike = ((0.0, 0.0, 0.1), (0.05, 0.0, 0.1), (0.0, 0.05, 0.1)),
        flange_frame: str = "tool0",
        T_world_base: ArrayLike = np.eye(4),
    ):
        self.urdf = urdf_path(model)
        self._model_name, self.flange_frame = model, flange_frame
        self.T_flange_knife = np.asarray(T_flange_knife, dtype=float).copy()
        self._T_knife_flange = inv_T(self.T_flange_knife)
        self.model = pin.buildModelFromUrdf(str(self.urdf))
        if not self.model.existFrame(flange_frame):
            raise ValueError(f"robot.flange_frame: frame {flange_frame!r} not in {self.urdf.name}")
        fl = self.model.getFrameId(flange_frame)
        fr = self.model.frames[fl]
        T_fk = np.asarray(T_flange_knife, dtype=float)
        placement = fr.placement * pin.SE3(T_fk[:3, :3], T_fk[:3, 3])
        self.knife_frame = self.model.addFrame(
            pin.Frame("knife", fr.parentJoint, fl, placement, pin.FrameType.OP_FRAME)
        )
        self.T_world_base = np.asarray(T_world_base, dtype=float)
        # contiguous: an unpickled arm's copy is, and the kernels take one array layout only
        # (a second one is compiled in the run)
        self._R_wb = np.ascontiguousarray(self.T_world_base[:3, :3])
        self.markers_knife = np.asarray(markers_knife, dtype=float)
        if self.markers_knife.shape != (3, 3):
            raise ValueError("knife.markers: need 3 points of 3 coordinates")
        self.data = self.model.createData()
        self.nq, self.nv = self.model.nq, self.model.nv
        self.q_lower = self.model.lowerPositionLimit.copy()
        self.q_upper = self.model.upperPositionLimit.copy()
        self.qd_limit = self.model.velocityLimit.copy()
        self.tau_limit = self.model.effortLimit.copy()
        self._lower = np.tril_indices(self.nv, -1)

    def with_mount(self, T_flange_knife: ArrayLike) -> "Arm":
        """The same arm and marker design with another knife mount (a calibrated one)."""
        return Arm(self._model_name, T_flange_knife, self.markers_knife, self.flange_frame, self.T_world_base)

    def neutral(self) -> Array:
        """The model's neutral configuration (Pinocchio's; zero angles for revolute joints)."""
        return pin.neutral(self.model)

    def flange_pose(self, q: Array) -> Array:
        """(4, 4) pose of the flange in the world at q."""
        return self.knife_pose(q) @ self._T_knife_flange

    def new_data(self) -> pin.Data:
        return self.model.createData()

    # -- dynamics (eq. 23) ---------------------------------------------------------------
    def H(self, q: Array) -> Array:
        """Joint-space inertia matrix H(q), symmetric (kg m^2)."""
        M = pin.crba(self.model, self.data, q).copy()  # upper triangle filled
        M[self._lower] = M.T[self._lower]
        return M

    def C(self, q: Array, qd: Array) -> Array:
        """Coriolis matrix C(q, qd) with Hdot = C + C^T (Pinocchio's)."""
        return pin.computeCoriolisMatrix(self.model, self.data, q, qd).copy()

    def G(self, q: Array) -> Array:
        """Gravity torques G(q) (N m)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    # -- kinematics (eq. 22) -------------------------------------------------------------
    def kinematics(self, q: Array, qd: Array | None = None) -> Kinematics:
        """Knife pose, marker positions and Jacobians (and Jdot qd if ``qd`` is given).

        Pinocchio's frame Jacobians, then eq. (22) for the three markers in one numba kernel
        (``viscut._robot_kernels.marker_kinematics``; numpy reference :meth:`_kinematics_ref`):
        this runs at every control step."""
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        if qd is not None:
            pin.computeJointJacobiansTimeVariation(m, d, q, qd)
        pin.updateFramePlacements(m, d)
        oMk = d.oMf[self.knife_frame].homogeneous
        Jk = pin.getFrameJacobian(m, d, self.knife_frame, pin.LOCAL_WORLD_ALIGNED)
        nv = self.nv
        T, X, r_base = np.empty((4, 4)), np.empty((3, 3)), np.empty((3, 3))
        J, Jk_w = np.empty((3, 3, nv)), np.empty((6, nv))
        marker_kinematics(self.T_world_base, oMk, Jk, self.markers_knife, T, X, J, Jk_w, r_base)
        Rb = self._R_wb
        if qd is None:
            return Kinematics(T, X, J, Jk_w, r_base=r_base, R_world_base=Rb)
        dJ = pin.getFrameJacobianTimeVariation(m, d, self.knife_frame, pin.LOCAL_WORLD_ALIGNED).copy()
        qd = np.asarray(qd, dtype=float)
        return Kinematics(T, X, J, Jk_w, dJ, r_base, Rb, Jk[3:] @ qd, qd, Jk[3:])

    def _kinematics_ref(self, q: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Numpy reference of :meth:`kinematics`'s eq. (22): (T, X, J, J_knife, r_base)."""
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        oMk = d.oMf[self.knife_frame]
        Jk = pin.getFrameJacobian(m, d, self.knife_frame, pin.LOCAL_WORLD_ALIGNED)
        Rb = self._R_wb
        T = self.T_world_base @ oMk.homogeneous
        r_base = self.markers_knife @ oMk.rotation.T  # offsets from X_R, base-aligned
        Jv, Jw = Jk[:3], Jk[3:]
        J = np.stack([Rb @ (Jv - np.cross(r, Jw.T).T) for r in r_base])
        X = T[:3, 3] + r_base @ Rb.T
        return T, X, J, np.vstack([Rb @ Jv, Rb @ Jw]), r_base

    def knife_pose(self, q: Array) -> Array:
        """T_world_knife at q."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.T_world_base @ self.data.oMf[self.knife_frame].homogeneous

    def markers(self, q: Array) -> Array:
        """(3, 3) marker positions in the world at q."""
        T = self.knife_pose(q)
        return self.markers_knife @ T[:3, :3].T + T[:3, 3]

    def ik(
        self, T_world_knife: ArrayLike, q0: ArrayLike, tol: float = 1e-9, max_iter: int = 500, damping: float = 1e-6
    ) -> Array:
        """Damped least squares inverse kinematics to place the knife at ``T_world_knife``.

        Raises :class:`IKError` if the pose is not reached within ``max_iter`` iterations or the
        solution leaves the joint limits.
        """
        T_base = inv_T(self.T_world_base) @ np.asarray(T_world_knife, dtype=float)
        target = pin.SE3(T_base[:3, :3], T_base[:3, 3])
        q = np.asarray(q0, dtype=float).copy()
        m, d = self.model, self.data
        for _ in range(max_iter):
            pin.framesForwardKinematics(m, d, q)
            err = pin.log6(d.oMf[self.knife_frame].actInv(target)).vector
            if np.linalg.norm(err) < tol:
                if np.any(q < self.q_lower) or np.any(q > self.q_upper):
                    raise IKError("inverse kinematics: solution outside the joint limits")
                return q
            pin.computeJointJacobians(m, d, q)
            Jl = pin.getFrameJacobian(m, d, self.knife_frame, pin.LOCAL)
            Jlog = pin.Jlog6(d.oMf[self.knife_frame].actInv(target))
            A = Jlog @ Jl
            dq = A.T @ np.linalg.solve(A @ A.T + damping * np.eye(6), err)
            step = min(1.0, 0.5 / max(np.abs(dq).max(), 1e-12))
            q = pin.integrate(m, q, step * dq)
        raise IKError(f"inverse kinematics: pose not reached (residual {np.linalg.norm(err):.2e}); is it out of reach?")
