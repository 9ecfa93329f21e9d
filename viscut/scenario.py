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
import math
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
    "apply_preset",
    "schema_fields",
    "scenario_reference",
]

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Pos = Annotated[float, Field(gt=0)]
#: a focal length (px): below 1 px there is no camera, and 1/f would underflow
Focal = Annotated[float, Field(ge=1.0, le=1e6)]
#: a loop rate (Hz): at least one event per 1000 s, so that its period is a finite number of steps
Rate = Annotated[float, Field(ge=1e-3, le=1e7)]
NonNeg = Annotated[float, Field(ge=0)]
Prob = Annotated[float, Field(ge=0, le=1)]
#: a phase of the motion (s): up to an hour, because the preflight samples the whole motion
Phase = Annotated[float, Field(ge=0, le=3600)]
PhasePos = Annotated[float, Field(gt=0, le=3600)]
#: a blade dimension or marker radius (m): a knife's, at most a metre
Blade = Annotated[float, Field(gt=0, le=1.0)]
#: calibration errors (``[calibration]``): what a belief gets wrong about this setup, not
#: another setup; half a metre or a half turn at most keeps the believed markers in front
#: of the believed camera
_ErrM = Annotated[float, Field(ge=-0.5, le=0.5)]
_ErrRad = Annotated[float, Field(ge=-3.141592653589793, le=3.141592653589793)]
ErrXyz = tuple[_ErrM, _ErrM, _ErrM]
ErrRpy = tuple[_ErrRad, _ErrRad, _ErrRad]
ErrPx = Annotated[float, Field(ge=-1000.0, le=1000.0)]
#: lens coefficients (OpenCV's model): radial k1, k2, k3 and tangential p1, p2; a webcam's k1
#: is -0.1 to -0.3, a fisheye's model is another one
_Radial = Annotated[float, Field(ge=-2.0, le=2.0)]
_Tangential = Annotated[float, Field(ge=-0.2, le=0.2)]
Lens = tuple[_Radial, _Radial, _Tangential, _Tangential, _Radial]


def _f(default: Any, description: str, unit: str | None = None, **kw: Any) -> Any:
    """A scenario field: its default, its description and its unit. The descriptions are the
    one source of the scenario reference (``docs/scenario.md``) and of ``viscut scenario
    --help``; the units label plots and messages (:data:`UNITS`)."""
    extra: dict[str, Any] | None = {"unit": unit} if unit else None
    return Field(default, description=description, json_schema_extra=extra, **kw)


_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


class ScenarioError(ValueError):
    """Bad scenario input. ``problems`` holds one ``"field.path: reason"`` line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("\n".join(f"scenario error: {p}" for p in problems))


class _Block(BaseModel):
    # no NaN or infinity anywhere: a bound like gt=0 lets inf through, and a NaN in a vector
    # would pass validation, fail later and make the resolved scenario unwritable as TOML
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Pose(_Block):
    """A rigid pose: position (m) and roll-pitch-yaw (rad, URDF convention Rz Ry Rx)."""

    xyz: Vec3 = _f((0.0, 0.0, 0.0), "position", "m")
    rpy: Vec3 = _f((0.0, 0.0, 0.0), "roll, pitch, yaw (URDF convention: R = Rz Ry Rx)", "rad")


class Markers(_Block):
    """Red feature markers on the object's top surface (the paper's P, eq. 5)."""

    layout: Literal["zigzag", "points"] = _f(
        "zigzag",
        "'zigzag': `count` markers evenly along the desired path, alternately `offset` to its "
        "left and right; 'points': at `points`",
    )
    count: Annotated[int, Field(ge=1, le=64)] = _f(7, "number of markers in the zigzag layout")
    offset: Annotated[float, Field(ge=0)] = _f(0.012, "zigzag layout: distance of each marker from the path", "m")
    points: list[Vec2] = _f([], "points layout: (x, y) of each marker on the rest top surface, object frame", "m")
    radius: Pos = _f(0.003, "marker radius", "m")

    @model_validator(mode="after")
    def _points_given(self) -> "Markers":
        if self.layout == "points" and not self.points:
            raise ValueError("layout 'points' needs a non-empty 'points' list")
        return self


class ObjectSpec(_Block):
    """The deformable object: a box ``size`` meshed at ``spacing``, or a mesh file.

    The object frame F_o has its origin at the centre of the bottom face, x along the
    length, z up; the top surface is at z = size[2]. The plant varies the material per
    spring (or element), so the controller's homogeneous model is never exactly right.
    """

    size: tuple[Pos, Pos, Pos] = _f((0.16, 0.08, 0.04), "box dimensions along x, y, z of the object frame", "m")
    spacing: Pos = _f(0.008, "lattice spacing of the box mesh", "m")
    mesh_file: str = _f("", "a tetrahedral mesh (.msh, .vtu) used instead of the box; empty: the box")
    stiffness: Pos = _f(20.0, "nominal spring stiffness k of the mass-spring model (eq. 1)", "N/m")
    density: Annotated[float, Field(ge=1.0)] = _f(
        600.0, "density, which gives the node masses; at least 1 (lighter than air is no object)", "kg/m^3"
    )
    stiffness_variation: Annotated[float, Field(ge=0, lt=1)] = _f(
        0.2, "the plant draws each spring's stiffness (each element's modulus) as k (1 + U(-v, v)) with v this"
    )
    fixed: Literal["bottom", "none"] = _f(
        "bottom", "which nodes are held: 'bottom' (the bottom face lies fixed on the table)"
    )
    fracture_strain: NonNeg = _f(
        0.05, "a spring the blade has crossed breaks when its strain exceeds this (varied by `fracture_variation`)"
    )
    fracture_variation: Annotated[float, Field(ge=0, lt=1)] = _f(
        0.2, "each spring's fracture strain is drawn as e (1 + U(-w, w)) with w this"
    )
    pose: Pose = _f(Pose(xyz=(0.45, 0.0, 0.0)), "pose of the object frame in the world (the robot base frame)")
    markers: Markers = _f(Markers(), "the feature markers on the top surface")
    lattice: Literal["kuhn", "mirrored"] = _f(
        "mirrored",
        "box tiling: 'mirrored' (cells reflected across shared faces: the lattice has the box's "
        "symmetries and sags straight down) or 'kuhn' (every cell split along the same diagonal: "
        "the lattice shears sideways under gravity); ignored with `mesh_file`",
    )
    model: Literal["springs", "fem"] = _f(
        "springs",
        "the plant's material: 'springs' (the paper's mass-spring model, eq. 1, with `stiffness`) "
        "or 'fem' (linear tetrahedra, stable Neo-Hookean, with `youngs_modulus`, `poisson_ratio` "
        "and element removal past `fracture_energy`); the controller keeps the mass-spring model",
    )
    youngs_modulus: Pos = _f(20000.0, "FEM plant: Young's modulus, varied per element by `stiffness_variation`", "Pa")
    poisson_ratio: Annotated[float, Field(gt=-1, lt=0.5)] = _f(0.3, "FEM plant: Poisson's ratio")
    fracture_energy: Pos = _f(
        100.0,
        "FEM plant: strain-energy density past which an element the blade bears on is removed "
        "(varied by `fracture_variation`)",
        "J/m^3",
    )
    plant_refine: Annotated[int, Field(ge=1, le=4)] | None = _f(
        None,
        "the plant's box lattice is this many times finer than the controller's (`spacing` / this), "
        "with the spring stiffness scaled by its inverse so that the material is the same; unset "
        "or 1: the plant on the model's own lattice; a mesh file's plant runs on the file's mesh",
    )
    max_nodes: Annotated[int, Field(ge=8)] = _f(
        60000,
        "refuse box meshes with more nodes than this (a 1 mm lattice of the default sponge has "
        "half a million nodes and would not finish); raise it to run a finer mesh anyway",
    )

    @property
    def refine(self) -> int:
        """``plant_refine``, 1 when unset."""
        return self.plant_refine or 1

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
    """Desired cut: a Cardinal spline through control points on the rest top surface
    (object frame), cut to a depth into the material, and the motion's phases."""

    points: list[Vec2] = _f(
        [(-0.05, 0.0), (-0.017, 0.006), (0.017, -0.006), (0.05, 0.0)],
        "control points (x, y) on the rest top surface, object frame; at least 2",
        "m",
    )
    depth: Pos = _f(
        0.01,
        "desired cutting depth into the material: below the top surface at rest, in material "
        "coordinates (see planner.material_depth)",
        "m",
    )
    tension: Annotated[float, Field(ge=0, le=1)] = _f(0.0, "the Cardinal spline's tension (0: Catmull-Rom)")
    approach: Phase = _f(1.0, "duration of the move to above the path's start", "s")
    plunge: PhasePos = _f(1.0, "duration of the descent to the cutting depth", "s")
    duration: PhasePos = _f(6.0, "duration of the cut along the path", "s")
    withdraw: Phase = _f(1.0, "duration of the lift out of the object", "s")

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


class Orbit(_Block):
    """A camera placement around its ``look_at`` point: the front of the object is the -y
    side of the world (the default camera's), azimuth turns towards +x."""

    distance: Annotated[float, Field(gt=0, le=10)] = _f(0.42, "horizontal distance from the look-at point", "m")
    azimuth: Annotated[float, Field(ge=-3.141592653589793, le=3.141592653589793)] = _f(
        0.0, "angle from the front (-y) about the vertical, positive towards +x", "rad"
    )
    height: Annotated[float, Field(ge=-10, le=10)] = _f(0.36, "the camera's height in the world", "m")

    def position(self, look_at: Vec3) -> Vec3:
        """The camera centre this placement gives for ``look_at`` (world, m)."""
        import math

        return (
            look_at[0] + self.distance * math.sin(self.azimuth),
            look_at[1] - self.distance * math.cos(self.azimuth),
            self.height,
        )


class CameraSpec(_Block):
    """The fixed pinhole camera: intrinsics and pose in the world (the robot base frame),
    given by its position (or an ``orbit`` placement) and the point it looks at."""

    fx: Focal = _f(600.0, "horizontal focal length (along u, the image columns)", "px")
    fy: Focal = _f(600.0, "vertical focal length (along v, the image rows)", "px")
    cx: float = _f(319.5, "principal point, u", "px")
    cy: float = _f(239.5, "principal point, v", "px")
    width: Annotated[int, Field(gt=0, le=8192)] = _f(640, "image width", "px")
    height: Annotated[int, Field(gt=0, le=8192)] = _f(480, "image height", "px")
    position: Vec3 = _f((0.45, -0.42, 0.36), "the camera centre in the world", "m")
    look_at: Vec3 = _f((0.45, 0.0, 0.06), "the world point on the optical axis", "m")
    up: Vec3 = _f((0.0, 0.0, 1.0), "the world direction shown upwards in the image")
    orbit: Orbit | None = _f(
        None, "a placement by distance, azimuth and height around `look_at`; when given it sets `position`"
    )
    distortion: Lens = _f(
        (0.0, 0.0, 0.0, 0.0, 0.0),
        "the lens's distortion [k1, k2, p1, p2, k3] (OpenCV's model, on normalized image points); "
        "the images are rendered through it; zeros: a pinhole",
    )

    @model_validator(mode="after")
    def _place(self) -> "CameraSpec":
        if self.orbit is not None:
            # the model is frozen: the derived position is set once, here, as validation
            object.__setattr__(self, "position", self.orbit.position(self.look_at))
        return self

    @model_validator(mode="after")
    def _lens_images_the_corners(self) -> "CameraSpec":
        from viscut.camera import lens_limit

        k1, k2, _, _, k3 = self.distortion
        r = lens_limit(self.distortion)
        corner = max(
            math.hypot((u - self.cx) / self.fx, (v - self.cy) / self.fy)
            for u in (-0.5, self.width - 0.5)
            for v in (-0.5, self.height - 0.5)
        )
        reach = r * (1.0 + r * r * (k1 + r * r * (k2 + r * r * k3))) if math.isfinite(r) else math.inf
        if reach < 1.02 * corner:
            raise ValueError(
                f"distortion: this lens folds back at normalized radius {r:.3g} and reaches only "
                f"{reach:.3g} of the image's corners' {corner:.3g}; a real lens's k1, k2, k3 keep "
                "the radial map growing out to the corners"
            )
        return self


class RobotSpec(_Block):
    """The arm: its model, base pose and start, and how it is commanded. Torque is the
    paper's law (eq. 29); velocity is eq. 24-26 at joint-velocity level, as UR arms take
    commands with ``speedJ``."""

    model: str = _f("ur5", "a URDF model name from example-robot-data ('ur3', 'ur5', 'ur10') or a URDF file's path")
    base: Pose = _f(Pose(), "pose of the robot base in the world")
    q0: list[float] = _f(
        [], "initial joint configuration; empty: inverse kinematics for the knife above the path's start", "rad"
    )
    flange_frame: str = _f("tool0", "the URDF frame the knife is mounted on")
    friction: NonNeg = _f(0.0, "viscous joint friction of the plant's arm", "N m s/rad")
    command: Literal["torque", "velocity"] = _f("torque", "what the arm takes each period: 'torque' or 'velocity'")
    command_hz: Rate | None = _f(
        None,
        "the arm's command rate, at which the controller runs; overrides `rates.control_hz` "
        "when given (default: `rates.control_hz` for torque, 500 for velocity)",
        "Hz",
    )
    actuation_latency: Annotated[float, Field(ge=0, le=0.5)] | None = _f(
        None,
        "time from the joint reading a command is computed from to the command acting; the "
        "controller predicts across it (default: 0 for torque, 0.035 for velocity, a UR arm's delay)",
        "s",
    )
    max_acceleration: Annotated[float, Field(gt=0, le=1000)] = _f(
        20.0, "bound on the joint velocity servo's acceleration (speedJ's acceleration)", "rad/s^2"
    )


class KnifeSpec(_Block):
    """The knife: a thin planar blade and three non-collinear green markers.

    Knife frame F_k: origin at the cutting point X_R (the front-most point of the blade's
    edge), x forward along the cut, z up the blade (the surface normal when cutting), y
    completing a right-handed frame. The blade is the quadrilateral from (0,0,0) back to
    (-length,0,0) and up to ``height``.
    """

    length: Blade = _f(0.02, "blade length along -x of the knife frame", "m")
    height: Blade = _f(0.03, "blade height along z of the knife frame", "m")
    mount: Pose = _f(
        Pose(xyz=(0.03, 0.0, 0.16), rpy=(3.141592653589793, 0.0, 0.0)), "pose of the knife frame in the flange frame"
    )
    markers: tuple[Vec3, Vec3, Vec3] = _f(
        ((0.02, 0.0, 0.09), (-0.10, 0.0, 0.09), (-0.04, -0.05, 0.14)),
        "the three marked points X_1..3 (eq. 17) in the knife frame; non-collinear",
        "m",
    )
    marker_radius: Blade = _f(0.006, "radius of the knife's markers", "m")

    @model_validator(mode="after")
    def _non_collinear(self) -> "KnifeSpec":
        import numpy as np

        a, b, c = (np.asarray(m) for m in self.markers)
        area2 = np.linalg.norm(np.cross(b - a, c - a))
        if area2 < 1e-6:
            raise ValueError("markers: the three knife markers must be non-collinear")
        return self


class EstimatorSpec(_Block):
    """Online estimation of theta = [alpha*k, alpha*m] (eq. 8-11)."""

    mode: Literal["gradient", "gradient_paper", "rls", "known", "none"] = _f(
        "rls",
        "'gradient' (eq. 11 with a per-parameter scaled, normalised gain), 'gradient_paper' "
        "(eq. 11 with the printed scalar Gamma), 'rls' (recursive least squares), 'known' "
        "(the true nominal parameters, an oracle) or 'none'",
    )
    gamma: Annotated[float, Field(gt=0, lt=2)] = _f(0.5, "the normalised gradient gain, in its stable range (0, 2)")
    gamma_paper: Pos = _f(6e-9, "the scalar Gamma of eq. 11 for 'gradient_paper'")
    B: Pos = _f(0.1, "the constant B of eq. 11's normalisation")
    theta0: tuple[NonNeg, NonNeg] = _f((0.0, 0.0), "initial theta; zeros: the believed material's")
    forgetting: Annotated[float, Field(gt=0, le=1)] = _f(0.99, "RLS forgetting factor per update (1: none)")


class PlannerSpec(_Block):
    """Desired trajectories (eq. 12-15) and the deformation predictor that shapes them."""

    compensate_deformation: bool = _f(
        True, "plan on the predicted deformed path; false plans on the rest path (the ablation)"
    )
    material_depth: bool = _f(
        True,
        "scale the plan's depth under the deformed surface by the model's compression under "
        "gravity, so that path.depth is cut into the material; false holds the knife "
        "path.depth under the deformed surface",
    )
    correction: Literal["none", "features"] = _f(
        "none",
        "'features': correct the predicted path during the cut by the feature markers' image "
        "residuals against the model (a Gaussian-process estimate of the model's error field); "
        "'none': the model's prediction as it is",
    )
    correction_sd: Pos = _f(5e-4, "the prior sd of the model's error field for 'features'", "m")
    correction_length: Pos = _f(0.015, "the error field's correlation length over the object for 'features'", "m")
    predictor_iterations: Annotated[int, Field(ge=0)] = _f(
        0, "0: solve the predictor to equilibrium at each frame; k > 0: apply k steps of eq. 1 instead"
    )
    predictor_budget: Annotated[int, Field(ge=0)] = _f(
        3,
        "with the equilibrium solve: at most this many L-BFGS iterations for a frame's first "
        "solve with the knife (a real-time budget), warm-started at the next frame; 0: solve "
        "to the tolerance every frame",
    )


class ControllerSpec(_Block):
    """Visual tracking controller (eq. 24-29) in SI units. The paper's gains (K1 = 3.4e-10
    I6, K2 = 1.5e-12 I6, lambda = 10) are for its own robot and units and give no feedback
    in SI units on a UR5; K1 here is scaled by the inertia because a uniform K1 cannot suit
    both the shoulder and wrist 3."""

    lambda_: Pos = Field(
        10.0, alias="lambda", description="the paper's lambda (eq. 24)", json_schema_extra={"unit": "1/s"}
    )
    kappa: Pos = _f(300.0, "K1 = kappa H(q0) (eq. 29)", "1/s")
    k2: NonNeg = _f(1e-5, "K2 = k2 I6 (eq. 29)")
    ki: NonNeg = _f(20.0, "integral gain on the image error (not in the paper; 0 gives the paper's law)", "1/s^2")
    damping: NonNeg = _f(1e-4, "damping of the pseudo-inverse in the velocity law")
    max_blind: Pos = _f(
        0.5,
        "with no knife marker seen for longer than this during plunge or cut, the knife is "
        "withdrawn along the blade and the run stops ('vision lost')",
        "s",
    )
    max_saturated: Pos = _f(0.25, "torques saturated this long without a break stop the run the same way", "s")

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True, allow_inf_nan=False)


class RatesSpec(_Block):
    """Loop rates. Every period is rounded to physics steps."""

    physics_hz: Rate = _f(1000.0, "the plant's arm integration rate; every other rate is at most this", "Hz")
    control_hz: Rate = _f(1000.0, "the controller's rate in torque mode (see `robot.command_hz`)", "Hz")
    vision_hz: Rate = _f(30.0, "camera frame rate (and the estimator's and planner's)", "Hz")
    object_hz: Rate = _f(100.0, "how often the plant's object is re-solved", "Hz")
    vision_latency: Annotated[float, Field(ge=0, le=1.0)] = _f(
        0.04,
        "from a frame's capture to its results acting in the controller; a frame carries its "
        "capture time and the encoders at capture (a USB camera delivers frames 30-60 ms late)",
        "s",
    )


_Hue = Annotated[int, Field(ge=0, le=179)]
_Byte = Annotated[int, Field(ge=0, le=255)]


class ColourSpec(_Block):
    """A marker colour in OpenCV's HSV (H 0-179, S and V 0-255): the hue intervals (two to
    wrap around red), the saturation and value ranges a pixel must fall in."""

    hues: list[tuple[_Hue, _Hue]] = _f([(0, 10), (168, 179)], "hue intervals [low, high], inclusive")
    sat: tuple[_Byte, _Byte] = _f((120, 255), "saturation range [low, high]")
    val: tuple[_Byte, _Byte] = _f((35, 255), "value (brightness) range [low, high]")

    @model_validator(mode="after")
    def _ordered(self) -> "ColourSpec":
        for i, (lo, hi) in enumerate(self.hues):
            if lo > hi:
                raise ValueError(f"hues[{i}]: low {lo} above high {hi}")
        if not self.hues:
            raise ValueError("hues: at least one interval")
        for name in ("sat", "val"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: low {lo} above high {hi}")
        return self


class VisionSpec(_Block):
    """The marker colours the detector takes, for the camera and lighting at hand
    (``viscut camera`` measures them and suggests ranges)."""

    red: ColourSpec = _f(ColourSpec(), "the feature markers' colour")
    green: ColourSpec = _f(ColourSpec(hues=[(40, 88)]), "the knife markers' colour")


class NoiseSpec(_Block):
    """Sensor noise of the plant's camera, encoders and wrist force sensor."""

    image_sigma: Annotated[float, Field(ge=0, le=255)] = _f(2.0, "grey-level noise of the 8-bit image", "grey levels")
    pixel_sigma: NonNeg = _f(0.0, "noise added to each detected marker centre", "px")
    dropout: Prob = _f(0.0, "probability that a marker is missed in a frame")
    encoder_sigma: Annotated[float, Field(ge=0, le=0.1)] = _f(
        0.0, "joint encoder noise; at most 0.1 (an encoder's noise, not a broken encoder)", "rad"
    )
    blur: Annotated[float, Field(ge=0, le=20)] = _f(
        0.0, "Gaussian blur sigma of the image; at most 20 (the blur's cost grows with its kernel)", "px"
    )
    force_sigma: Annotated[float, Field(ge=0, le=10)] = _f(
        0.005, "wrist force sensor noise per reading (a small force-torque sensor resolves a few mN)", "N"
    )


class FaultSpec(_Block):
    """A fault injected on ``viscut cut``'s simulated robot or camera (:mod:`viscut.io.faults`):
    for tests and fault studies of the safe stop."""

    kind: Literal[
        "robot_drop", "encoder_nan", "encoder_jump", "camera_stall", "camera_stale", "camera_reorder", "force_spike"
    ] = _f("camera_stall", "which fault (docs/hardware.md lists what each does)")
    at: NonNeg = _f(5.0, "when it begins, on the run's clock", "s")
    duration: Pos = _f(0.05, "how long it lasts (robot_drop: for good)", "s")
    size: Pos = _f(0.05, "encoder_jump: the first joint's jump (rad); force_spike: the spike along z (N)")


class CalibrationSpec(_Block):
    """How the controller's *belief* of the calibration and material differs from the
    plant's truth, and what the controller does about it.

    The ``[camera]``, ``[object.pose]`` and ``[knife.mount]`` tables are the physical truth the
    plant renders and simulates with; the controller believes them changed by the errors
    below. In ``online`` mode the plan is anchored on what the camera sees (the object's pose
    by PnP from the feature markers, the desired knife-marker images through that estimate);
    when the knife markers do not reproject within ``excite_above_px`` at the start, an
    excitation motion first calibrates the camera (intrinsics and pose in the robot base) and
    the knife mount from the knife markers and the encoders. The cut does not start unless
    that calibration meets ``max_reprojection_px``, ``max_position_sd`` and ``max_rotation_sd``;
    the knife is then placed through it by the encoders, in the frame the object's pose was
    measured in, until its markers' detections refute it.

    A ``[calibration]`` table in a file changes only the keys it gives; the others keep the
    built-in belief (the lab preset's errors).
    """

    mode: Literal["given", "online"] = _f(
        "online", "'given': use the belief as it is; 'online': anchor on the camera and calibrate (above)"
    )
    camera_xyz: ErrXyz = _f((0.0, 0.0, 0.0), "error of the believed camera position, world frame", "m")
    camera_rpy: ErrRpy = _f((0.0, 0.0, 0.0), "error of the believed camera rotation, about its own axes", "rad")
    focal: Annotated[float, Field(gt=-0.5, lt=0.5)] = _f(
        0.0, "relative error of the believed fx and fy (0.01: 1 % longer)", "1"
    )
    principal_point: tuple[ErrPx, ErrPx] = _f((0.0, 0.0), "error of the believed principal point [du, dv]", "px")
    distortion: tuple[float, float, float, float, float] = _f(
        (0.0, 0.0, 0.0, 0.0, 0.0),
        "error of the believed lens distortion [k1, k2, p1, p2, k3] (belief = camera.distortion + "
        "this; the negated camera.distortion: a lens the belief does not know)",
    )
    lens_sd: tuple[NonNeg, NonNeg] = _f(
        (0.3, 0.3),
        "online: standard deviations of the calibration's prior on k1 and k2 around the belief "
        "(the motion estimates them where its markers spread over the image; 0: keep the belief's)",
    )
    object_xyz: ErrXyz = _f((0.0, 0.0, 0.0), "error of the believed object position, object frame", "m")
    object_rpy: ErrRpy = _f((0.0, 0.0, 0.0), "error of the believed object rotation, object frame", "rad")
    knife_xyz: ErrXyz = _f((0.0, 0.0, 0.0), "error of the believed knife mount position, flange frame", "m")
    knife_rpy: ErrRpy = _f((0.0, 0.0, 0.0), "error of the believed knife mount rotation, knife frame", "rad")
    excitation: Annotated[float, Field(ge=0, le=30)] = _f(
        4.5, "online: duration of the joint-space calibration motion (0: none)", "s"
    )
    probe: Annotated[float, Field(ge=0, le=30)] = _f(
        8.0,
        "online, estimating: duration of the probing touch after the calibration motion; the "
        "knife is lowered onto the top beside a feature marker, and the marker's response "
        "gives the surface's height and the sag ratio (0: no touch)",
        "s",
    )
    excite_above_px: NonNeg = _f(
        1.0, "online: run the calibration motion when the knife markers reproject worse than this", "px"
    )
    max_reprojection_px: Pos = _f(1.5, "the calibration's largest accepted RMS reprojection error", "px")
    max_position_sd: Pos = _f(0.003, "the calibration's largest accepted position standard deviation", "m")
    max_rotation_sd: Pos = _f(0.005, "the calibration's largest accepted rotation standard deviation", "rad")
    table_prior: bool = _f(
        True,
        "online: weigh the object's PnP pose with a prior that it lies on the robot's table (the "
        "feature markers are nearly coplanar and seen obliquely, so without it a marker model a "
        "fraction of a millimetre off moves the pose sideways by millimetres); false: plain PnP",
    )
    table_sd: tuple[Annotated[float, Field(ge=1e-6)], Annotated[float, Field(ge=1e-6)]] = _f(
        (0.001, 0.005),
        "standard deviations of the table prior's height (m) and tilt (rad, roll and pitch); at "
        "least 1e-6, so that the prior's weight 1/sd^2 stays finite",
    )
    placement_sd: tuple[Annotated[float, Field(ge=1e-6, le=1.0)], Annotated[float, Field(ge=1e-6, le=3.2)]] = _f(
        (0.02, 0.2),
        "with the table prior: standard deviations of the believed object placement on the table "
        "(m, along x and y; rad, about the vertical), by which the PnP pose and the belief are "
        "fused; the default is an object placed by hand; a fixture that places it to a "
        "millimetre says 0.001",
    )
    stiffness: Annotated[float, Field(ge=-0.9, le=9.0)] = _f(
        0.0,
        "relative error of the believed stiffness, object.stiffness (1 + this); a factor of 10 "
        "either way at most (a sponge misjudged, not another material)",
        "1",
    )
    density: Annotated[float, Field(ge=-0.9, le=9.0)] = _f(
        0.0, "relative error of the believed density, object.density (1 + this)", "1"
    )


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


class BeliefKnife(_Block):
    """The believed knife."""

    mount: Pose = _f(Pose(), "the believed pose of the knife frame in the flange frame")


class BeliefObject(_Block):
    """The believed object."""

    pose: Pose = _f(Pose(), "the believed pose of the object frame in the world (the robot base frame)")


class BeliefSpec(_Block):
    """What the controller believes, as absolute values: a calibration (``viscut calibrate``
    writes ``[belief.camera]`` and ``[belief.knife.mount]``) or a rig's measured setup. Each
    part given is believed exactly as written, whatever the simulated truth and the
    ``[calibration]`` errors; a part left out is the truth changed by those errors. On a real
    arm only the belief means anything."""

    camera: CameraSpec | None = _f(None, "the believed camera (its image size must be the camera's)")
    knife: BeliefKnife | None = _f(None, "the believed knife mount")
    object: BeliefObject | None = _f(None, "the believed object pose")


class Scenario(_Block):
    """A complete, validated run description. See the module docstring."""

    name: Annotated[str, Field(min_length=1, max_length=100)] = _f(
        "default",
        "the run's name, and its default folder runs/<name>: letters, digits and ._+- only, "
        "starting with a letter or digit (so that the folder stays inside runs/)",
    )
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = _f(
        0, "seed of every random generator; fits in 64 bits (the sweep's table stores it as int64)"
    )
    object: ObjectSpec = _f(ObjectSpec(), "the deformable object")
    path: PathSpec = _f(PathSpec(), "the desired cut")
    camera: CameraSpec = _f(CameraSpec(), "the camera")
    robot: RobotSpec = _f(RobotSpec(), "the arm")
    knife: KnifeSpec = _f(KnifeSpec(), "the knife")
    estimator: EstimatorSpec = _f(EstimatorSpec(), "the material estimator")
    planner: PlannerSpec = _f(PlannerSpec(), "the planner")
    controller: ControllerSpec = _f(ControllerSpec(), "the tracking controller")
    rates: RatesSpec = _f(RatesSpec(), "loop rates")
    noise: NoiseSpec = _f(NoiseSpec(), "sensor noise")
    # the built-in belief is a real lab's: the lab preset's errors (see PRESETS), with or without
    # a [calibration] table (one changes only the keys it gives, :func:`scenario_from_dict`)
    calibration: CalibrationSpec = Field(
        default_factory=lambda: CalibrationSpec(**_LAB_ERRORS),
        description="the controller's belief and what it does about its errors",
    )
    belief: BeliefSpec | None = _f(
        None, "absolute believed values (a calibration's result) that replace the truth plus `calibration`'s errors"
    )
    vision: VisionSpec | None = _f(None, "the marker colours the detector takes (default: saturated red and green)")
    fault: FaultSpec | None = _f(None, "a fault injected on viscut cut's simulated robot or camera (none by default)")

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
        b = self.belief.camera if self.belief is not None else None
        if b is not None and (b.width, b.height) != (self.camera.width, self.camera.height):
            raise ValueError(
                f"belief.camera: its image is {b.width}x{b.height} px, the camera's "
                f"{self.camera.width}x{self.camera.height} (camera.width, camera.height)"
            )
        n_feat = feature_marker_count(self)
        if self.calibration.mode == "online" and n_feat < 4:
            raise ValueError(
                f"calibration.mode: 'online' measures the object's pose from at least 4 feature "
                f"markers, the scenario has {n_feat} (add markers or use mode 'given')"
            )
        return self


def feature_marker_count(s: "Scenario") -> int:
    """How many feature markers the object carries: the zigzag's count, or the points given."""
    m = s.object.markers
    return m.count if m.layout == "zigzag" else len(m.points)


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


def apply_preset(s: Scenario, name: str, field: str = "--preset") -> Scenario:
    """``s`` with the preset ``name`` merged over it; an unknown name is refused naming
    ``field`` (the CLI's ``--preset``, the sweep file's ``base.preset``)."""
    if name not in PRESETS:
        from viscut.errors import did_you_mean

        raise ScenarioError(
            [f"{field}: unknown preset {name!r}{did_you_mean(name, PRESETS, 0.5)} (known: {', '.join(PRESETS)})"]
        )
    return apply_overrides(s, PRESETS[name])


def _sub_model(annotation: Any) -> type[BaseModel] | None:
    import typing

    for a in (annotation, *typing.get_args(annotation)):
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a
    return None


def schema_fields(model: type[BaseModel] = Scenario, prefix: str = "") -> list[tuple[str, Any, bool]]:
    """Every scenario field as ``(dotted key, FieldInfo, is_table)``, depth first: a table
    before its keys. Keys use the TOML names (``controller.lambda``)."""
    out: list[tuple[str, Any, bool]] = []
    for name, f in model.model_fields.items():
        key = prefix + (f.alias or name)
        sub = _sub_model(f.annotation)
        out.append((key, f, sub is not None))
        if sub is not None:
            out.extend(schema_fields(sub, key + "."))
    return out


#: The unit of each scenario field that has one (SI; "1" for a relative error), for labels
#: and messages, from the schema's fields. Fields not listed are counts, names, switches or
#: dimensionless.
UNITS: dict[str, str] = {
    k: f.json_schema_extra["unit"]
    for k, f, table in schema_fields()
    if not table and isinstance(f.json_schema_extra, dict) and "unit" in f.json_schema_extra
}


def _allowed(f: Any) -> str:
    """The field's accepted values as text: choices, bounds or nothing."""
    import typing

    import annotated_types as at

    ann = f.annotation
    args = typing.get_args(ann)
    if typing.get_origin(ann) is Literal:
        return " | ".join(repr(a) for a in args)
    meta = list(f.metadata)
    for a in args:  # an optional field: Annotated[...] | None
        meta += list(getattr(a, "__metadata__", ()))
    ops = [("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")]
    parts = [
        f"{sym} {_num(getattr(m, attr))}" for m in meta for attr, sym in ops if isinstance(m, getattr(at, attr.title()))
    ]
    if ann is bool:
        return "true | false"
    return ", ".join(parts)


def _num(v: Any) -> str:
    return str(v) if isinstance(v, int) else f"{v:g}"


def _default_text(value: Any) -> str:
    if value is None:
        return "(unset)"
    return json.dumps(value)


def scenario_reference(markdown: bool = False) -> str:
    """The scenario reference from the schema: every table with its description, every key
    with its default (the built-in scenario's), unit, accepted values and description. Plain
    text for ``viscut scenario --help``, or Markdown for the documentation."""
    import inspect
    import textwrap

    defaults = to_dict(Scenario())
    rows = schema_fields()
    tables = [("", "top-level keys", Scenario)] + [
        (k, f.description or "", _sub_model(f.annotation)) for k, f, table in rows if table
    ]
    out: list[str] = []
    for tkey, tdesc, model in tables:
        keys = [(k, f) for k, f, table in rows if not table and k.rpartition(".")[0] == tkey]
        if not keys:
            continue
        doc = inspect.cleandoc(model.__doc__ or "") if tkey else ""
        if markdown:
            out.append(f"## `[{tkey}]`" if tkey else "## Top-level keys")
            out.append("")
            if doc:
                out += [doc, ""]
            out.append("| key | default | unit | accepted | description |")
            out.append("|---|---|---|---|---|")
            for k, f in keys:
                unit = UNITS.get(k, "")
                cells = [
                    f"`{k.rpartition('.')[2]}`",
                    f"`{_default_text(get_dotted(defaults, k))}`",
                    unit,
                    _allowed(f),
                    f.description or "",
                ]
                out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
            out.append("")
        else:
            head = f"[{tkey}]" if tkey else "(top level)"
            out.append(f"{head}  {tdesc}" if tkey else head)
            for k, f in keys:
                unit = UNITS.get(k, "")
                allowed = _allowed(f)
                tail = "; ".join(x for x in (unit and f"unit {unit}", allowed and f"accepts {allowed}") if x)
                out.append(f"  {k.rpartition('.')[2]} = {_default_text(get_dotted(defaults, k))}")
                text = (f.description or "") + (f" ({tail})" if tail else "")
                out.append(textwrap.fill(text, 95, initial_indent=" " * 6, subsequent_indent=" " * 6))
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def _nearest_key(loc: list[str], root: type[BaseModel]) -> str:
    """For an unknown key at ``loc`` under ``root``: the nearest key known there, and all of them."""
    import typing

    from viscut.errors import did_you_mean

    model: Any = root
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


def format_validation_error(err: Any, root: type[BaseModel] | None = None) -> str:
    """One pydantic error (an item of ``ValidationError.errors()``) as ``"dotted.field: reason"``;
    an unknown key is given the nearest key known under ``root`` (default: the scenario)."""
    root = root or Scenario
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
        reason = "unknown key" + _nearest_key([p for p in err["loc"] if isinstance(p, str)], root)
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
        raise ScenarioError([format_validation_error(e) for e in exc.errors()]) from None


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
    return apply_preset(Scenario(), preset, "preset")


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


def dumps_toml(d: dict[str, Any]) -> str:
    """A dict as TOML, arrays of numbers on one line (as scenario files are written)."""
    return _NUM_ARRAY.sub(_one_line, tomli_w.dumps(d))


def dumps_scenario(s: Scenario) -> str:
    """The fully resolved scenario as TOML, arrays of numbers on one line;
    :func:`loads_scenario` gives it back identically."""
    return dumps_toml(to_dict(s))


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
