"""Scenario schema: everything a run needs, typed and validated (pydantic v2).

A scenario is a TOML file whose tables mirror the classes below. SI units throughout
(metres, seconds, radians, kilograms, newtons); pixels only for image quantities.
Unknown keys, wrong types and out-of-range values are refused with one message per
problem naming the dotted field path (:class:`ScenarioError`).

The built-in default (:func:`default_scenario`) is the paper's experiment (section V): a
sponge fixed on its bottom face with 7 red feature markers zig-zagging around a straight
desired cut, a knife with 3 green markers held by a 6-DOF revolute arm (UR5), and a fixed
640x480 camera. The paper samples vision every 0.125 s; that is the ``paper`` preset
(:data:`PRESETS`). viscut's default vision rate is 30 Hz.

Validation is strict: a TOML string where a number belongs is an error, not a silent
conversion (the TOML is validated through pydantic's JSON mode with ``strict=True``,
which still accepts integers for floats and arrays for tuples).
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from viscut.errors import not_a_file

__all__ = [
    "Scenario",
    "ScenarioError",
    "default_scenario",
    "load_scenario",
    "loads_scenario",
    "scenario_from_dict",
    "dumps_scenario",
    "scenario_sha256",
    "apply_overrides",
    "PRESETS",
    "UNITS",
]

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Pos = Annotated[float, Field(gt=0)]
Focal = Annotated[float, Field(ge=1.0, le=1e6)]  # px: below 1 px no camera (and 1/f underflows)
#: a loop rate (Hz): at least one event per 1000 s, so that its period is a finite number of steps
Rate = Annotated[float, Field(ge=1e-3, le=1e7)]
NonNeg = Annotated[float, Field(ge=0)]
Prob = Annotated[float, Field(ge=0, le=1)]
#: a phase of the motion (s): up to an hour (the preflight samples the whole motion, and a run
#: of 1e12 s cannot be checked, let alone simulated)
Phase = Annotated[float, Field(ge=0, le=3600)]
PhasePos = Annotated[float, Field(gt=0, le=3600)]
#: a blade dimension or marker radius (m): a knife, not a building (a 1e300 m blade made NaN
#: image sizes in the first frame)
Blade = Annotated[float, Field(gt=0, le=1.0)]
#: calibration errors (``[calibration]``): what a belief gets wrong, not another setup; a
#: 1e12 m error put every knife marker behind the believed camera at the first frame
_ErrM = Annotated[float, Field(ge=-0.5, le=0.5)]
_ErrRad = Annotated[float, Field(ge=-3.141592653589793, le=3.141592653589793)]
ErrXyz = tuple[_ErrM, _ErrM, _ErrM]
ErrRpy = tuple[_ErrRad, _ErrRad, _ErrRad]
ErrPx = Annotated[float, Field(ge=-1000.0, le=1000.0)]


#: The unit of each scenario field that has one (SI; "1" for a relative error), for labels
#: and messages. Fields not listed are counts, names, switches or dimensionless.
UNITS: dict[str, str] = {
    "object.size": "m",
    "object.spacing": "m",
    "object.stiffness": "N/m",
    "object.density": "kg/m^3",
    "object.pose.xyz": "m",
    "object.pose.rpy": "rad",
    "object.markers.offset": "m",
    "object.markers.points": "m",
    "object.markers.radius": "m",
    "object.youngs_modulus": "Pa",
    "object.fracture_energy": "J/m^3",
    "path.points": "m",
    "path.depth": "m",
    "path.approach": "s",
    "path.plunge": "s",
    "path.duration": "s",
    "path.withdraw": "s",
    "camera.fx": "px",
    "camera.fy": "px",
    "camera.cx": "px",
    "camera.cy": "px",
    "camera.width": "px",
    "camera.height": "px",
    "camera.position": "m",
    "camera.look_at": "m",
    "robot.base.xyz": "m",
    "robot.base.rpy": "rad",
    "robot.q0": "rad",
    "robot.friction": "N m s/rad",
    "robot.command_hz": "Hz",
    "robot.actuation_latency": "s",
    "robot.max_acceleration": "rad/s^2",
    "knife.length": "m",
    "knife.height": "m",
    "knife.mount.xyz": "m",
    "knife.mount.rpy": "rad",
    "knife.markers": "m",
    "knife.marker_radius": "m",
    "controller.lambda": "1/s",
    "controller.ki": "1/s^2",
    "controller.max_blind": "s",
    "controller.max_saturated": "s",
    "rates.physics_hz": "Hz",
    "rates.control_hz": "Hz",
    "rates.vision_hz": "Hz",
    "rates.object_hz": "Hz",
    "rates.vision_latency": "s",
    "noise.image_sigma": "grey levels",
    "noise.pixel_sigma": "px",
    "noise.encoder_sigma": "rad",
    "noise.blur": "px",
    "noise.force_sigma": "N",
    "calibration.camera_xyz": "m",
    "calibration.camera_rpy": "rad",
    "calibration.focal": "1",
    "calibration.principal_point": "px",
    "calibration.object_xyz": "m",
    "calibration.object_rpy": "rad",
    "calibration.knife_xyz": "m",
    "calibration.knife_rpy": "rad",
    "calibration.excitation": "s",
    "calibration.probe": "s",
    "calibration.excite_above_px": "px",
    "calibration.max_reprojection_px": "px",
    "calibration.max_position_sd": "m",
    "calibration.max_rotation_sd": "rad",
    "calibration.stiffness": "1",
    "calibration.density": "1",
}


_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


class ScenarioError(ValueError):
    """Bad scenario input. ``problems`` holds one ``"field.path: reason"`` line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("\n".join(f"scenario error: {p}" for p in problems))


class _Block(BaseModel):
    # no NaN or infinity anywhere: a bound like gt=0 lets inf through, and a NaN in a vector
    # passed validation and failed later (the resolved scenario could not
    # even be written as TOML)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Pose(_Block):
    """A rigid pose: position (m) and roll-pitch-yaw (rad, URDF convention Rz Ry Rx)."""

    xyz: Vec3 = (0.0, 0.0, 0.0)
    rpy: Vec3 = (0.0, 0.0, 0.0)


class Markers(_Block):
    """Red feature markers on the object's top surface (the paper's P, eq. 5).

    ``layout = "zigzag"`` places ``count`` markers evenly along the desired path, alternately
    ``offset`` metres to its left and right. ``layout = "points"`` uses ``points``: (x, y) on
    the rest top surface in object coordinates.
    """

    layout: Literal["zigzag", "points"] = "zigzag"
    count: Annotated[int, Field(ge=1, le=64)] = 7
    offset: Annotated[float, Field(ge=0)] = 0.012
    points: list[Vec2] = []
    radius: Pos = 0.003

    @model_validator(mode="after")
    def _points_given(self) -> "Markers":
        if self.layout == "points" and not self.points:
            raise ValueError("layout 'points' needs a non-empty 'points' list")
        return self


class ObjectSpec(_Block):
    """The deformable object: a box ``size`` (m) meshed at ``spacing`` (m).

    The object frame F_o has its origin at the centre of the bottom face, x along the
    length, z up; the top surface is at z = size[2]. ``stiffness`` is the nominal spring
    stiffness k (N/m), ``density`` (kg/m^3) gives the node masses. The plant draws every
    spring's stiffness as ``k * (1 + U(-v, v))`` with v = ``stiffness_variation``, so the
    controller's homogeneous model is never exactly right. A spring breaks when the blade
    has crossed it and its strain exceeds its fracture strain, drawn per spring as
    ``fracture_strain * (1 + U(-w, w))`` with w = ``fracture_variation``.
    """

    size: tuple[Pos, Pos, Pos] = (0.16, 0.08, 0.04)
    spacing: Pos = 0.008
    mesh_file: str = ""
    stiffness: Pos = 20.0
    density: Annotated[float, Field(ge=1.0)] = 600.0  # kg/m^3: lighter than air is no object (and masses underflow)
    stiffness_variation: Annotated[float, Field(ge=0, lt=1)] = 0.2
    fixed: Literal["bottom", "none"] = "bottom"
    fracture_strain: NonNeg = 0.05
    fracture_variation: Annotated[float, Field(ge=0, lt=1)] = 0.2
    pose: Pose = Pose(xyz=(0.45, 0.0, 0.0))
    markers: Markers = Markers()
    #: box tiling: "mirrored" (cells reflected across shared faces: the lattice has the box's
    #: symmetries and sags straight down) or "kuhn" (every cell split along the same diagonal:
    #: the lattice shears sideways under gravity, by more than it sags); ignored with mesh_file
    lattice: Literal["kuhn", "mirrored"] = "mirrored"
    #: the plant's material model: "springs" (the paper's mass-spring model, eq. 1, with
    #: ``stiffness`` per spring) or "fem" (linear tetrahedra, stable Neo-Hookean, with
    #: ``youngs_modulus``, ``poisson_ratio`` and element removal past ``fracture_energy``).
    #: The controller keeps the mass-spring model with the nominal ``stiffness`` either way.
    model: Literal["springs", "fem"] = "springs"
    #: FEM plant only: Young's modulus (Pa; varied per element by ``stiffness_variation``)
    youngs_modulus: Pos = 20000.0
    #: FEM plant only: Poisson's ratio
    poisson_ratio: Annotated[float, Field(gt=-1, lt=0.5)] = 0.3
    #: FEM plant only: critical strain-energy density (J/m^3) past which an element the blade
    #: bears on is removed (varied per element by ``fracture_variation``)
    fracture_energy: Pos = 100.0
    #: refuse box meshes with more nodes than this (a 1 mm lattice of the default sponge has
    #: half a million nodes and would not finish); raise it to run a finer mesh anyway
    max_nodes: Annotated[int, Field(ge=8)] = 60000

    @model_validator(mode="after")
    def _supported(self) -> "ObjectSpec":
        if self.fixed == "none":
            raise ValueError(
                "fixed: 'none' leaves the object unsupported under gravity, with no static "
                "equilibrium to cut against; use 'bottom' (a free mesh is available in "
                "viscut.mesh for other uses)"
            )
        return self


class PathSpec(_Block):
    """Desired cut: control points (x, y) on the rest top surface, object frame (m).

    The path is a Cardinal spline through the points with ``tension`` (0 = Catmull-Rom).
    ``depth`` is the desired cutting depth below the (deformed) top surface; the cut phase
    lasts ``duration`` seconds, after ``approach`` and ``plunge`` phases and before
    ``withdraw``.
    """

    points: list[Vec2] = [(-0.05, 0.0), (-0.017, 0.006), (0.017, -0.006), (0.05, 0.0)]
    depth: Pos = 0.01
    tension: Annotated[float, Field(ge=0, le=1)] = 0.0
    approach: Phase = 1.0
    plunge: PhasePos = 1.0
    duration: PhasePos = 6.0
    withdraw: Phase = 1.0

    @model_validator(mode="after")
    def _enough_points(self) -> "PathSpec":
        if len(self.points) < 2:
            raise ValueError("points: needs at least 2 control points")
        for i in range(1, len(self.points)):
            (x0, y0), (x1, y1) = self.points[i - 1], self.points[i]
            if (x1 - x0) ** 2 + (y1 - y0) ** 2 < 1e-10:
                raise ValueError(
                    f"points[{i}]: repeats points[{i - 1}] ({x1}, {y1}); consecutive control "
                    "points must differ (by 10 um at least)"
                )
        return self


class CameraSpec(_Block):
    """Fixed pinhole camera: intrinsics (px) and pose (world = robot base frame).

    The pose is given by the camera ``position`` and a ``look_at`` point (m), with ``up``
    the world direction shown upwards in the image.
    """

    fx: Focal = 600.0
    fy: Focal = 600.0
    cx: float = 319.5
    cy: float = 239.5
    width: Annotated[int, Field(gt=0, le=8192)] = 640
    height: Annotated[int, Field(gt=0, le=8192)] = 480
    position: Vec3 = (0.45, -0.42, 0.36)
    look_at: Vec3 = (0.45, 0.0, 0.06)
    up: Vec3 = (0.0, 0.0, 1.0)


class RobotSpec(_Block):
    """The arm: a URDF model name (``ur3``, ``ur5``, ``ur10`` from example-robot-data) or a
    path to a URDF file; its base pose in the world; the initial joint configuration (rad).
    An empty ``q0`` means: solve inverse kinematics for the knife above the path start.

    Actuation: ``command`` is what the arm takes each period, ``"torque"`` (eq. 29, the
    paper's law) or ``"velocity"`` (joint velocities from eq. 24-26, as UR arms take them
    with ``speedJ``). ``command_hz`` is the arm's command rate, at which the controller runs
    (when given it overrides ``rates.control_hz``; default: ``rates.control_hz`` for torque,
    500 Hz for velocity). ``actuation_latency`` is
    the time from the joint reading a command was computed from to the command acting (s;
    default 0 for torque, 0.035 for velocity: a UR arm's command-to-motion delay); the
    controller knows it and predicts across it. ``max_acceleration`` (rad/s^2) bounds the
    joint velocity servo's acceleration (``speedJ``'s acceleration)."""

    model: str = "ur5"
    base: Pose = Pose()
    q0: list[float] = []
    flange_frame: str = "tool0"
    friction: NonNeg = 0.0
    command: Literal["torque", "velocity"] = "torque"
    command_hz: Rate | None = None
    actuation_latency: Annotated[float, Field(ge=0, le=0.5)] | None = None
    max_acceleration: Annotated[float, Field(gt=0, le=1000)] = 20.0


class KnifeSpec(_Block):
    """The knife: a thin planar blade and three non-collinear green markers.

    Knife frame F_k: origin at the cutting point X_R (the front-most point of the blade's
    edge), x forward along the cut, z up the blade (the surface normal when cutting), y
    completing a right-handed frame. The blade is the quadrilateral from (0,0,0) back to
    (-length,0,0) and up to height ``height``. ``mount`` is the pose of F_k in the flange
    frame. ``markers`` are the 3 marked points X_1..3 (eq. 17) in F_k (m).
    """

    length: Blade = 0.02
    height: Blade = 0.03
    mount: Pose = Pose(xyz=(0.03, 0.0, 0.16), rpy=(3.141592653589793, 0.0, 0.0))
    markers: tuple[Vec3, Vec3, Vec3] = (
        (0.02, 0.0, 0.09),
        (-0.10, 0.0, 0.09),
        (-0.04, -0.05, 0.14),
    )
    marker_radius: Blade = 0.006

    @model_validator(mode="after")
    def _non_collinear(self) -> "KnifeSpec":
        import numpy as np

        a, b, c = (np.asarray(m) for m in self.markers)
        area2 = np.linalg.norm(np.cross(b - a, c - a))
        if area2 < 1e-6:
            raise ValueError("markers: the three knife markers must be non-collinear")
        return self


class EstimatorSpec(_Block):
    """Online estimation of theta = [alpha*k, alpha*m] (eq. 8-11).

    ``mode``: ``gradient`` (eq. 11 with the per-parameter scaled, normalised gain),
    ``gradient_paper`` (eq. 11 with the printed scalar Gamma), ``rls`` (recursive least
    squares with ``forgetting``), ``known`` (true nominal parameters, an oracle), ``none``.
    """

    mode: Literal["gradient", "gradient_paper", "rls", "known", "none"] = "rls"
    gamma: Annotated[float, Field(gt=0, lt=2)] = 0.5  # the normalised gain's stable range
    gamma_paper: Pos = 6e-9
    B: Pos = 0.1
    theta0: tuple[NonNeg, NonNeg] = (0.0, 0.0)
    forgetting: Annotated[float, Field(gt=0, le=1)] = 0.99


class PlannerSpec(_Block):
    """Desired trajectories (eq. 12-15). ``compensate_deformation = false`` plans on the
    rest-shape path (the ablation that shows what the prediction is worth).

    ``predictor_iterations``: 0 (default) solves the predictor to equilibrium at each frame;
    k > 0 applies k steps of eq. (1) instead. ``predictor_budget``: with the equilibrium solve,
    at most this many L-BFGS iterations for the first solve of each frame with the knife
    (a real-time budget); a solve cut short goes on from where it stopped at the
    next frame, warm-started; the re-solves after the predictor's cuts always converge. 0:
    solve to the tolerance every frame."""

    compensate_deformation: bool = True
    predictor_iterations: Annotated[int, Field(ge=0)] = 0
    predictor_budget: Annotated[int, Field(ge=0)] = 3


class ControllerSpec(_Block):
    """Visual tracking controller (eq. 24-29) with SI units.

    ``lambda_`` is the paper's lambda (1/s). K1 = ``kappa`` * H(q0) (1/s), scaled by the
    inertia because a uniform K1 cannot suit both the shoulder and wrist 3; K2 = ``k2`` I6.
    ``ki`` is an integral gain on the image error (not in the paper; 0 gives the paper's law). The
    paper's gains (K1 = 3.4e-10 I6, K2 = 1.5e-12 I6, lambda = 10) are for its own robot and
    units and give no feedback at all in SI units on a UR5.
    """

    lambda_: Pos = Field(10.0, alias="lambda")
    kappa: Pos = 300.0
    k2: NonNeg = 1e-5
    ki: NonNeg = 20.0
    damping: NonNeg = 1e-4
    #: with no knife marker seen for longer than this (s) during plunge or cut, the knife is
    #: withdrawn along the blade's up direction and the run stops ("vision lost")
    max_blind: Pos = 0.5
    #: torques saturated for longer than this (s) without a break stop the run the same way
    max_saturated: Pos = 0.25

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True, allow_inf_nan=False)


class RatesSpec(_Block):
    """Loop rates (Hz). ``object_hz`` is how often the plant's sponge is re-solved.

    ``vision_latency`` (s): from a frame's capture to its results (marker estimate, plan,
    predictor state) taking effect in the controller; the frame carries its capture time and
    the encoder reading at capture, which the controller uses (a USB camera delivers frames
    30-60 ms late). Rounded to physics steps.
    """

    physics_hz: Rate = 1000.0
    control_hz: Rate = 1000.0
    vision_hz: Rate = 30.0
    object_hz: Rate = 100.0
    vision_latency: Annotated[float, Field(ge=0, le=1.0)] = 0.04


class NoiseSpec(_Block):
    """Sensor noise: image grey-level noise sigma, marker centre noise (px), dropout
    probability per marker per frame, encoder noise (rad), wrist force sensor noise (N)."""

    image_sigma: Annotated[float, Field(ge=0, le=255)] = 2.0  # grey levels of an 8-bit image
    pixel_sigma: NonNeg = 0.0
    dropout: Prob = 0.0
    #: joint encoder noise (rad), at most 0.1: an encoder's noise, not a broken encoder (1e12
    #: put the knife's predicted markers behind the camera)
    encoder_sigma: Annotated[float, Field(ge=0, le=0.1)] = 0.0
    #: Gaussian blur sigma (px), at most 20: the blur's cost grows with its kernel (20 px: 60 ms a
    #: frame, markers long undetectable), and 1e300 exhausted the memory
    blur: Annotated[float, Field(ge=0, le=20)] = 0.0
    #: the wrist force sensor's noise (N, per reading at a frame's capture): a small
    #: force-torque sensor resolves a few mN; at most 10 N
    force_sigma: Annotated[float, Field(ge=0, le=10)] = 0.005


class CalibrationSpec(_Block):
    """How the controller's *belief* of the calibration differs from the plant's truth
    (docs/design.md), and what the controller does about it.

    The ``[camera]``, ``[object.pose]`` and ``[knife.mount]`` tables are the physical truth the
    plant renders and simulates with; the controller believes them changed by these errors:
    ``camera_xyz`` (m, world frame), ``camera_rpy`` (rad, a rotation of the camera about its
    own axes), ``focal`` (relative: 0.01 = believed fx and fy 1 % longer), ``principal_point``
    ([du, dv] px), ``object_xyz`` (m, object frame), ``object_rpy`` (rad, object frame),
    ``knife_xyz`` (m, flange frame), ``knife_rpy`` (rad, knife frame).

    ``mode``: ``"given"`` uses the belief as it is; ``"online"`` anchors the plan on what the
    camera sees (object pose by PnP from the feature markers, desired knife-marker images
    through that estimate) and, when the knife markers do not reproject within
    ``excite_above_px`` at the start, first runs an ``excitation`` (s) motion in joint space
    and calibrates the camera (intrinsics and pose in the robot base) and the knife mount
    from the knife markers and the encoders. The cut does not start unless that calibration
    reprojects within ``max_reprojection_px`` with standard deviations below
    ``max_position_sd`` (m) and ``max_rotation_sd`` (rad).

    ``table_sd`` (m, rad): online mode's prior on the object lying on the robot's table, the
    standard deviation of its believed height and tilt (roll, pitch); x, y and yaw come from
    the image alone. The feature markers are nearly coplanar and seen obliquely, so without
    it a marker model a fraction of a millimetre off moves the PnP pose sideways by
    millimetres. ``table_prior = false`` uses plain PnP.

    ``stiffness``, ``density`` (relative, as ``focal``): the material the controller believes,
    ``object.stiffness * (1 + stiffness)`` and ``object.density * (1 + density)``; the spring
    plant keeps ``object.stiffness`` and ``object.density`` (the FEM plant its own
    parameters). The controller's predictor starts from the believed sag ratio m/k and, in an
    estimating ``estimator.mode``, measures it from the markers' sag at rest (online: jointly
    with the object's pose on the table, :func:`viscut.controller.calib.refine_pose_with_prior`).
    """

    mode: Literal["given", "online"] = "online"
    camera_xyz: ErrXyz = (0.0, 0.0, 0.0)
    camera_rpy: ErrRpy = (0.0, 0.0, 0.0)
    focal: Annotated[float, Field(gt=-0.5, lt=0.5)] = 0.0
    principal_point: tuple[ErrPx, ErrPx] = (0.0, 0.0)
    object_xyz: ErrXyz = (0.0, 0.0, 0.0)
    object_rpy: ErrRpy = (0.0, 0.0, 0.0)
    knife_xyz: ErrXyz = (0.0, 0.0, 0.0)
    knife_rpy: ErrRpy = (0.0, 0.0, 0.0)
    excitation: Annotated[float, Field(ge=0, le=30)] = 4.5
    #: s: the probing touch after the calibration motion (online mode, estimating): the knife
    #: is lowered onto the top beside a feature marker and the marker's response gives the
    #: surface's height (:mod:`viscut.controller.probe`); 0: no touch
    probe: Annotated[float, Field(ge=0, le=30)] = 8.0
    excite_above_px: NonNeg = 1.0
    max_reprojection_px: Pos = 1.5
    max_position_sd: Pos = 0.003
    max_rotation_sd: Pos = 0.005
    table_prior: bool = True
    #: at least 1 um and 1 urad: the prior's weight is 1/sd^2 (5e-324 made it infinite and the
    #: object's pose refinement failed at the first frame)
    table_sd: tuple[Annotated[float, Field(ge=1e-6)], Annotated[float, Field(ge=1e-6)]] = (0.001, 0.005)
    #: relative errors of the believed material: a factor of 10 either way at most (a sponge
    #: misjudged, not another material)
    stiffness: Annotated[float, Field(ge=-0.9, le=9.0)] = 0.0
    density: Annotated[float, Field(ge=-0.9, le=9.0)] = 0.0


#: What a careful lab still gets wrong: camera 2 mm and 0.3 deg, focal 1 %, principal point 3 px,
#: object 2 mm and 1 deg, knife mount 1 mm and 0.5 deg (directions mixed on purpose), and the
#: material: a sponge judged 1.6x stiffer and 0.8x as dense as it is (its sag ratio m/k half
#: the truth's).
_LAB_ERRORS: dict[str, Any] = {
    "stiffness": 0.6,
    "density": -0.2,
    "camera_xyz": (0.0014, -0.0010, 0.0010),
    "camera_rpy": (0.0030, -0.0035, 0.0025),
    "focal": 0.01,
    "principal_point": (3.0, -2.0),
    "object_xyz": (0.0015, -0.0013, 0.0),
    "object_rpy": (0.0, 0.0, 0.0175),
    "knife_xyz": (0.0007, 0.0, -0.0007),
    "knife_rpy": (0.0, 0.0087, 0.0),
}
_NO_ERRORS: dict[str, Any] = {k: (0.0,) * len(v) if isinstance(v, tuple) else 0.0 for k, v in _LAB_ERRORS.items()}


class Scenario(_Block):
    """A complete, validated run description. See the module docstring."""

    #: the run's default folder is runs/<name>: letters, digits and ._+- only, starting with a
    #: letter or digit (a name like "../../etc" put the default folder outside runs/)
    name: Annotated[str, Field(min_length=1, max_length=100)] = "default"
    #: a seed fits in 64 bits (the sweep's results table stores it as int64)
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    object: ObjectSpec = ObjectSpec()
    path: PathSpec = PathSpec()
    camera: CameraSpec = CameraSpec()
    robot: RobotSpec = RobotSpec()
    knife: KnifeSpec = KnifeSpec()
    estimator: EstimatorSpec = EstimatorSpec()
    planner: PlannerSpec = PlannerSpec()
    controller: ControllerSpec = ControllerSpec()
    rates: RatesSpec = RatesSpec()
    noise: NoiseSpec = NoiseSpec()
    # the built-in belief is a real lab's: the lab preset's errors (see PRESETS), with or without
    # a [calibration] table (one changes only the keys it gives, :func:`scenario_from_dict`)
    calibration: CalibrationSpec = Field(default_factory=lambda: CalibrationSpec(**_LAB_ERRORS))

    @model_validator(mode="after")
    def _safe_name(self) -> "Scenario":
        if not _NAME.fullmatch(self.name):
            raise ValueError(
                f"name: {self.name!r} is not a folder name (letters, digits and ._+- only, "
                "starting with a letter or digit)"
            )
        return self

    @model_validator(mode="after")
    def _path_on_object(self) -> "Scenario":
        hx, hy = self.object.size[0] / 2, self.object.size[1] / 2
        for i, (x, y) in enumerate(self.path.points):
            if not (-hx < x < hx and -hy < y < hy):
                raise ValueError(
                    f"path.points[{i}]: ({x}, {y}) lies outside the object's top face (|x| < {hx}, |y| < {hy})"
                )
        if self.path.depth >= self.object.size[2]:
            raise ValueError(f"path.depth: must be < object height {self.object.size[2]}, got {self.path.depth}")
        for name in ("control_hz", "vision_hz", "object_hz"):
            if getattr(self.rates, name) > self.rates.physics_hz:
                raise ValueError(
                    f"rates.{name}: must be <= rates.physics_hz ({self.rates.physics_hz} Hz), "
                    f"got {getattr(self.rates, name)}"
                )
        if command_rate(self) > self.rates.physics_hz:
            raise ValueError(
                f"robot.command_hz: must be <= rates.physics_hz ({self.rates.physics_hz} Hz), got {command_rate(self)}"
            )
        m = self.object.markers
        n_feat = m.count if m.layout == "zigzag" else len(m.points)
        if self.calibration.mode == "online" and n_feat < 4:
            raise ValueError(
                f"calibration.mode: 'online' measures the object's pose from at least 4 feature "
                f"markers, the scenario has {n_feat} (add markers or use mode 'given')"
            )
        return self


def command_rate(s: "Scenario") -> float:
    """The arm's command rate (Hz), at which the controller runs: ``robot.command_hz`` when
    given, else ``rates.control_hz`` for torque and 500 Hz (a UR e-Series) for velocity."""
    if s.robot.command_hz is not None:
        return float(s.robot.command_hz)
    return 500.0 if s.robot.command == "velocity" else float(s.rates.control_hz)


def actuation_latency(s: "Scenario") -> float:
    """Seconds from the reading a command is computed from to the command acting:
    ``robot.actuation_latency``, else 0 for torque and 0.035 for velocity."""
    if s.robot.actuation_latency is not None:
        return float(s.robot.actuation_latency)
    return 0.035 if s.robot.command == "velocity" else 0.0


#: Named partial scenarios merged over the default (``viscut run --preset NAME``).
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's sampling: vision (and estimation) every 0.125 s.
    "paper": {"rates": {"vision_hz": 8.0}},
    # Typical lab calibration errors (the built-in default's belief).
    "lab": {"calibration": {k: list(v) if isinstance(v, tuple) else v for k, v in _LAB_ERRORS.items()}},
    # The controller believes the plant's exact calibration.
    "exact": {"calibration": {k: list(v) if isinstance(v, tuple) else v for k, v in _NO_ERRORS.items()}},
    # A rough start: camera 2 cm and 3 deg, focal 5 %, principal point
    # 10 px, object 1 cm and 5 deg, knife mount 2 mm and 1 deg.
    "rough": {
        "calibration": {
            "camera_xyz": [0.014, -0.010, 0.010],
            "camera_rpy": [0.030, -0.035, 0.025],
            "focal": 0.05,
            "principal_point": [10.0, -7.0],
            "object_xyz": [0.007, -0.007, 0.0],
            "object_rpy": [0.0, 0.0, 0.087],
            "knife_xyz": [0.0014, 0.0, -0.0014],
            "knife_rpy": [0.0, 0.0175, 0.0],
        }
    },
}


def _nearest_key(loc: list[str]) -> str:
    """For an unknown key at ``loc``: the nearest key known there, and all of them."""
    import typing

    from viscut.errors import did_you_mean

    model: Any = Scenario
    for part in loc[:-1]:
        fld = model.model_fields.get(part) if isinstance(model, type) and issubclass(model, BaseModel) else None
        if fld is None:
            return ""
        ann = fld.annotation
        model = next(
            (a for a in (ann, *typing.get_args(ann)) if isinstance(a, type) and issubclass(a, BaseModel)), None
        )
        if model is None:
            return ""
    known = list(model.model_fields)
    return did_you_mean(loc[-1], known) + f" (known here: {', '.join(known)})"


def _format_error(err: dict[str, Any]) -> str:
    loc = ""
    for part in err["loc"]:
        if isinstance(part, int):
            loc += f"[{part}]"
        elif not part.startswith("function-"):
            loc += f".{part}" if loc else part
    typ = err["type"]
    ctx = err.get("ctx", {})
    given = err.get("input")
    ops = {
        "greater_than": ">",
        "greater_than_equal": ">=",
        "less_than": "<",
        "less_than_equal": "<=",
    }
    if typ in ops:
        bound = next(iter(ctx.values()))
        reason = f"must be {ops[typ]} {bound:g}, got {given!r}"
    elif typ == "extra_forbidden":
        reason = "unknown key" + _nearest_key([p for p in err["loc"] if isinstance(p, str)])
    elif typ == "missing":
        reason = "required"
    elif typ == "value_error":
        msg = str(ctx.get("error", err["msg"]))
        # a model-level validator names its own field as "field: reason"
        if ": " in msg and not loc:
            return msg
        if ": " in msg:
            sub, _, reason = msg.partition(": ")
            return f"{loc}.{sub}: {reason}" if loc else f"{sub}: {reason}"
        reason = msg
    else:
        reason = f"{err['msg'][0].lower()}{err['msg'][1:]}, got {given!r}"
    return f"{loc or '<root>'}: {reason}"


def scenario_from_dict(data: dict[str, Any]) -> Scenario:
    """Validate a plain dict (as from TOML) into a :class:`Scenario` or raise ScenarioError.

    A ``[calibration]`` table changes only the keys it gives: the others keep the built-in
    belief (the lab preset's errors), as with ``--set``; explicit zeros or ``--preset exact``
    make the belief exact."""
    cal = data.get("calibration") if isinstance(data, dict) else None
    if isinstance(cal, dict):
        data = {**data, "calibration": {**PRESETS["lab"]["calibration"], **cal}}
    try:
        return Scenario.model_validate_json(json.dumps(data), strict=True)
    except ValidationError as exc:
        raise ScenarioError([_format_error(e) for e in exc.errors()]) from None


def loads_scenario(text: str) -> Scenario:
    """Parse TOML text into a scenario (missing tables and keys take their defaults)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        if "(at end of document)" in msg:
            lines = text.splitlines() or [""]
            where = f"(at line {len(lines)}, column {len(lines[-1]) + 1}, end of document)"
            msg = msg.replace("(at end of document)", where)
        raise ScenarioError([f"<toml>: {msg}"]) from None
    return scenario_from_dict(data)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file."""
    p = Path(path)
    if not p.is_file():
        raise ScenarioError([f"{p}: " + not_a_file(p)])
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError([f"{p}: cannot read ({exc})"]) from None
    try:
        return loads_scenario(text)
    except ScenarioError as exc:
        raise ScenarioError([f"{p}: {m}" if m.startswith("<toml>") else m for m in exc.problems])


def default_scenario(preset: str | None = None) -> Scenario:
    """The built-in default scenario (the paper's experiment), optionally with a preset."""
    if preset is None:
        return Scenario()
    if preset not in PRESETS:
        raise ScenarioError([f"preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})"])
    return apply_overrides(Scenario(), PRESETS[preset])


def to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as a plain dict of TOML-able values (aliases used, tuples as lists)."""
    return json.loads(s.model_dump_json(by_alias=True, exclude_none=True))


#: a TOML array of numbers (nested or not) as tomli_w writes it, one element per line
_NUM_ARRAY = re.compile(r"\[(?:[\s\d.eE+\-,\[\]]|inf|nan)*\]")


def _one_line(m: re.Match) -> str:
    text = re.sub(r"\s+", " ", m.group(0))
    text = re.sub(r"\[\s+", "[", text)
    text = re.sub(r",?\s*\]", "]", text)
    return text.replace(" ,", ",")


def dumps_scenario(s: Scenario) -> str:
    """The fully resolved scenario as TOML, arrays of numbers on one line;
    :func:`loads_scenario` gives it back identically."""
    return _NUM_ARRAY.sub(_one_line, tomli_w.dumps(to_dict(s)))


def scenario_sha256(s: Scenario) -> str:
    """A stable hash of the resolved scenario (canonical JSON)."""
    return hashlib.sha256(json.dumps(to_dict(s), sort_keys=True).encode()).hexdigest()


def get_dotted(obj: Any, path: str) -> Any:
    """The value at a dotted path (``"cut.depth_error_mm.rms"``, ``"object.size"``) in nested
    dictionaries or models; None where a part of the path is missing."""
    node = obj
    for part in path.split("."):
        if isinstance(node, dict):
            if part not in node:
                return None
            node = node[part]
        elif isinstance(node, BaseModel) and part in type(node).model_fields:
            node = getattr(node, part)
        else:
            return None
    return node


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def apply_overrides(s: Scenario, over: dict[str, Any]) -> Scenario:
    """Merge a nested dict of overrides over ``s`` and validate the result."""
    return scenario_from_dict(_deep_merge(to_dict(s), over))


def parse_set(items: list[str]) -> dict[str, Any]:
    """Turn ``["a.b=1", "c=[1, 2]"]`` (values in TOML syntax; bare words are strings) into a
    nested dict for :func:`apply_overrides`."""
    over: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ScenarioError([f"--set {item!r}: expected key=value"])
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        node = over
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ScenarioError([f"--set {key}: conflicts with another --set"])
        node[parts[-1]] = value
    return over
