"""The controller's running calibration as one immutable value.

The controller believes a camera (intrinsics, lens and pose in the robot base), a knife mount
(inside the :class:`~viscut.robot.Arm` it uses) and the object's pose in the camera. Every
projection it uses is derived from those three: M = Omega T_cam_world (eq. 2),
M_o = K T_cam_obj (eq. 13-16, the desired images), and the object's pose in the base. A
calibration step replaces the value (:meth:`Belief.with_object`, :meth:`Belief.with_camera`)
instead of updating the objects that hold copies of it, so whoever holds a :class:`Belief`
holds a consistent one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera, projection_matrix
from viscut.geometry import inv_T
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["Belief"]


@dataclass(frozen=True, eq=False)
class Belief:
    """The camera, the arm with its knife mount, and the object's pose in the camera
    ``T_cam_obj``; the derived projections are computed once, at construction."""

    camera: Camera
    arm: Arm
    T_cam_obj: Array
    #: (3, 4) Omega T_cam_world: robot base to image (eq. 2)
    M: Array = field(init=False, repr=False)
    #: (3, 4) K T_cam_obj: object frame to image (the desired knife-marker images, eq. 13-16)
    M_o: Array = field(init=False, repr=False)
    T_world_obj: Array = field(init=False, repr=False)
    T_obj_world: Array = field(init=False, repr=False)
    #: px: the larger focal length (a marker's image radius is f r / z)
    f_px: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "M", self.camera.M())
        set_(self, "M_o", projection_matrix(self.camera.K, self.T_cam_obj))
        T_wo = self.camera.T_world_cam @ self.T_cam_obj
        set_(self, "T_world_obj", T_wo)
        set_(self, "T_obj_world", inv_T(T_wo))
        set_(self, "f_px", float(max(self.camera.K[0, 0], self.camera.K[1, 1])))

    @classmethod
    def initial(cls, camera: Camera, arm: Arm, T_world_obj: Array) -> "Belief":
        """The belief a setup starts from: the object where it is believed on the table."""
        return cls(camera, arm, camera.T_cam_world @ T_world_obj)

    def with_object(self, T_cam_obj: Array) -> "Belief":
        """The same camera and mount, the object measured at ``T_cam_obj`` in the camera."""
        return Belief(self.camera, self.arm, T_cam_obj)

    def with_camera(self, camera: Camera, arm: Arm) -> "Belief":
        """A new camera and mount; the object stays where this belief puts it in the base until
        it is measured in the new camera."""
        return Belief(camera, arm, camera.T_cam_world @ self.T_world_obj)
