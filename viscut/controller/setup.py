"""What the controller may know (the design and its belief of the calibration), and the
calibration type both sides use: the plant holds the truth, the controller a belief of it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera
from viscut.controller.plan import CardinalSpline, Phases
from viscut.controller.vision.markers import GREEN, RED, ColourRange
from viscut.deform import GRAVITY, Blade
from viscut.mesh import Embedding, SurfaceEmbedding, TetMesh
from viscut.robot import Arm
from viscut.scenario import ControllerSpec, EstimatorSpec, PlannerSpec

Array = NDArray[np.float64]

__all__ = ["Calibration", "ControllerSetup", "OnlineCalibration"]


@dataclass(frozen=True)
class Calibration:
    """Camera (intrinsics and T_world_cam), object pose T_world_obj, knife mount T_flange_knife:
    the plant's truth or the controller's belief of it."""

    camera: Camera
    T_world_obj: Array
    T_flange_knife: Array


@dataclass(frozen=True)
class OnlineCalibration:
    """How the controller measures what it believes (the scenario's ``[calibration]``):
    ``mode`` ``"online"`` (measured) or ``"given"`` (believed as it is); the calibration motion
    (``excitation`` s, run when the knife markers miss the belief by more than
    ``excite_above_px``) and the limits its estimate must meet; the touches (``probe`` s, 0
    none); the priors on the object's height and tilt on the table (``table_sd``, m and rad,
    None: no table prior) and on its placement (``placement_sd``: m along x, y; rad yaw); the
    prior sds of the lens's k1 and k2 (0: kept)."""

    mode: str
    excitation: float
    probe: float
    excite_above_px: float
    max_reprojection_px: float
    max_position_sd: float
    max_rotation_sd: float
    table_sd: tuple[float, float] | None
    lens_sd: tuple[float, float] = (0.0, 0.0)
    placement_sd: tuple[float, float] = (np.inf, np.inf)


@dataclass(frozen=True)
class ControllerSetup:
    """What the controller side may know: the design and its belief of the calibration.

    Design (exact, both sides): ``mesh`` (rest geometry; its node masses are those of the
    believed density), the path and where its trajectory points and the feature markers were put, the
    blade, the schedule, the knife's marker design (inside ``arm``) and the marker radii.
    Belief: ``camera``, ``T_world_obj`` and the knife mount inside ``arm`` (an :class:`Arm`
    built with the believed mount); the material: ``stiffness`` (believed), the node masses
    (believed density) and ``fracture_strain`` (nominal).
    """

    mesh: TetMesh
    blade: Blade
    path: CardinalSpline
    traj_sigma: Array
    traj_embed: SurfaceEmbedding
    feat_rest: Array
    feat_embed: Embedding
    phases: Phases
    depth: float
    camera: Camera
    T_world_obj: Array
    arm: Arm
    stiffness: float
    fracture_strain: float
    feat_radius: float
    knife_marker_radius: float
    controller: ControllerSpec
    estimator: EstimatorSpec
    planner: PlannerSpec
    vision_hz: float
    calibration: OnlineCalibration
    force_sigma: float  # N: the wrist force sensor's noise (its datasheet's)
    #: what the arm takes ("torque" or "velocity") and the time from a reading to its command
    #: acting (s): the robot's, which the controller knows and predicts across
    command: str = "torque"
    actuation_latency: float = 0.0
    #: the detector's colours (red: feature markers, green: knife markers)
    colours: tuple[ColourRange, ColourRange] = (RED, GREEN)

    @property
    def gravity_obj(self) -> Array:
        """Gravity (m/s^2) in the believed object frame."""
        return self.T_world_obj[:3, :3].T @ GRAVITY
