"""Build everything a run needs from a validated :class:`~viscut.scenario.Scenario`.

One builder turns a scenario into design, truth and belief:

* the :class:`World` is the plant's: the design (rest mesh, path, markers, blade, arm model,
  schedule) with the *true* calibration (camera, object pose, knife mount), the scenario and
  the initial configuration; the material's hidden draw is made by
  :func:`make_plant_object`;
* the :class:`~viscut.controller.setup.ControllerSetup` (``World.controller_setup``) is all the controller side may
  know: the same design, its *belief* of the calibration (the truth changed by the
  scenario's ``[calibration]`` errors, :func:`viscut.sim.belief.believed_calibration`), the nominal material
  and its own settings. It holds no reference to the scenario or to the truth, so the
  controller cannot read them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera
from viscut.controller.plan import CardinalSpline, Phases, chord_parameter, knife_pose
from viscut.controller.setup import Calibration, ControllerSetup, OnlineCalibration
from viscut.controller.vision.markers import GREEN, RED, ColourRange
from viscut.deform import GRAVITY, Blade, DeformableObject, EquilibriumSolver, from_mesh
from viscut.errors import one_line
from viscut.geometry import make_T, rot_rpy
from viscut.mesh import Embedding, SurfaceEmbedding, TetMesh, box_mesh, embed_points, embed_top, load_mesh
from viscut.robot import Arm, IKError
from viscut.scenario import Scenario, ScenarioError, actuation_latency
from viscut.sim.belief import scenario_calibration
from viscut.sim.preflight import motion_problems, static_problems

if TYPE_CHECKING:
    from viscut.plant.fem import FemObject

Array = NDArray[np.float64]

__all__ = ["World", "build_world", "make_plant_object"]

#: A well-conditioned UR5 configuration with the tool pointing down, used as the IK seed.
Q_SEED = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])


@dataclass
class World:
    scenario: Scenario
    mesh: TetMesh
    camera: Camera
    arm: Arm
    blade: Blade
    T_world_obj: Array
    path: CardinalSpline  # material (x, y, top_z) as a function of rest arc length
    path_length: float
    path_dense: Array  # (k, 2) material polyline for measurement
    traj_sigma: Array  # rest arc lengths of the trajectory points
    traj_embed: SurfaceEmbedding
    feat_rest: Array  # (l, 3) rest positions of the feature markers (material)
    feat_embed: Embedding
    feat_surface: SurfaceEmbedding
    phases: Phases
    q0: Array
    T0_obj_knife: Array
    truth: Calibration
    belief: Calibration
    controller_setup: ControllerSetup
    #: the plant's own rest mesh (``object.plant_refine`` times finer than ``mesh``, the
    #: controller's; the same object when 1) and the feature markers embedded in it
    plant_mesh: TetMesh
    plant_feat_embed: Embedding
    plant_feat_surface: SurfaceEmbedding

    @property
    def gravity_obj(self) -> Array:
        """Gravity (m/s^2) in the object frame."""
        return self.T_world_obj[:3, :3].T @ GRAVITY

    @property
    def M_obj(self) -> Array:
        return self.camera.M(self.T_world_obj)


def _path(s: Scenario, top_z: float) -> tuple[CardinalSpline, float]:
    P = np.array([(x, y, top_z) for x, y in s.path.points], dtype=float)
    knots = chord_parameter(P)
    sp0 = CardinalSpline(knots, P, s.path.tension)
    # re-parameterise by arc length (dense sampling of the chord-parameter spline)
    u = np.linspace(0.0, knots[-1], 2001)
    Q = sp0(u)
    arc = chord_parameter(Q)
    idx = np.linspace(0, len(u) - 1, 4 * len(P) + 17).round().astype(int)
    sp = CardinalSpline(arc[idx], Q[idx], 0.0)
    return sp, float(arc[-1])


def marker_colours(s: Scenario) -> tuple[ColourRange, ColourRange]:
    """The detector's (red, green) colours: the scenario's ``[vision]``, else the defaults."""
    if s.vision is None:
        return RED, GREEN
    v = s.vision

    def colour(name: str, c) -> ColourRange:
        return ColourRange(name, tuple((int(a), int(b)) for a, b in c.hues), (c.sat[0], c.sat[1]), (c.val[0], c.val[1]))

    return colour("red", v.red), colour("green", v.green)


def _mesh(s: Scenario, refine: int = 1):
    """The object's rest mesh: a file's, or the box lattice (``refine`` times finer)."""
    o = s.object
    try:
        return (
            load_mesh(o.mesh_file, o.density, o.fixed)
            if o.mesh_file
            else box_mesh(o.size, o.spacing / refine, o.density, o.fixed, mirrored=o.lattice == "mirrored")
        )
    except FileNotFoundError:
        raise ScenarioError([f"object.mesh_file: {o.mesh_file}: no such file"]) from None
    except Exception as e:  # meshio raises its own ReadError, or anything a foreign file provokes
        raise ScenarioError(
            [f"object.mesh_file: {o.mesh_file}: not a tetrahedral mesh viscut can read ({one_line(e, 200)})"]
        ) from None


def _marker_xy(s: Scenario, path, L: float) -> Array:
    """(l, 2) the feature markers on the top (F_o): alternately left and right of the path at
    ``offset``, or the points given."""
    m = s.object.markers
    if m.layout != "zigzag":
        return np.asarray(m.points, dtype=float)
    ss = L * (np.arange(m.count) + 0.5) / m.count
    P = path(ss)
    tng = path(ss, 1)
    left = np.column_stack([-tng[:, 1], tng[:, 0]])
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    sign = np.where(np.arange(m.count) % 2 == 0, 1.0, -1.0)
    return P[:, :2] + (sign * m.offset)[:, None] * left


def _start(s: Scenario, arm: Arm, path, ph: Phases, T_wo: Array) -> tuple[Array, Array]:
    """The arm's start (q0) and the knife's start pose in F_o: ``robot.q0``, or the knife above
    the path's start by the hover clearance plus 3 cm."""
    T_start = knife_pose(path(0.0), path(0.0, 1), [0.0, 0.0, 1.0], -(ph.clearance + 0.03))
    if s.robot.q0:
        q0 = np.asarray(s.robot.q0, dtype=float)
        if q0.shape != (arm.nq,):
            raise ScenarioError([f"robot.q0: needs {arm.nq} joint values, got {len(q0)}"])
        return q0, np.linalg.inv(T_wo) @ arm.knife_pose(q0)
    seed = Q_SEED if arm.nq == 6 else np.zeros(arm.nq)
    try:
        q0 = arm.ik(T_wo @ T_start, seed)
    except IKError as e:
        raise ScenarioError([f"robot.q0: cannot place the knife above the path start: {e}"]) from None
    return q0, T_start


def build_world(s: Scenario) -> World:
    """Geometry, camera, arm and initial configuration for scenario ``s``."""
    problems = static_problems(s)
    if problems:
        raise ScenarioError(problems)
    o = s.object
    mesh = _mesh(s)
    truth, belief = scenario_calibration(s)
    cam, T_wo, T_fk = truth.camera, truth.T_world_obj, truth.T_flange_knife
    k = s.knife
    T_wb = make_T(rot_rpy(*s.robot.base.rpy), s.robot.base.xyz)
    arm = _arm(s, T_fk, T_wb)
    blade = Blade(k.length, k.height)
    path, L = _path(s, mesh.top_z)
    dense = path(np.linspace(0.0, L, 400))[:, :2]
    n_traj = max(int(np.ceil(L / 0.005)), 3) + 1
    sig = np.linspace(0.0, L, n_traj)
    try:
        traj = embed_top(mesh, path(sig)[:, :2])
    except ValueError as e:
        raise ScenarioError([f"path.points: {e}"]) from None
    xy = _marker_xy(s, path, L)
    feat = np.column_stack([xy, np.full(len(xy), mesh.top_z)])
    try:
        fe = embed_points(mesh, feat)
        fs = embed_top(mesh, xy)
    except ValueError as e:
        raise ScenarioError([f"object.markers: {e}"]) from None
    ph = Phases(s.path.approach, s.path.plunge, s.path.duration, s.path.withdraw)
    q0, T0 = _start(s, arm, path, ph, T_wo)
    cal = s.calibration
    # the believed material: the nominal stiffness and the node masses of the believed density
    believed_mesh = replace(mesh, node_mass=mesh.node_mass * (1.0 + cal.density))
    setup = ControllerSetup(
        believed_mesh,
        blade,
        path,
        sig,
        traj,
        feat,
        fe,
        ph,
        s.path.depth,
        belief.camera,
        belief.T_world_obj,
        arm.with_mount(belief.T_flange_knife),
        o.stiffness * (1.0 + cal.stiffness),
        o.fracture_strain,
        o.markers.radius,
        k.marker_radius,
        s.controller,
        s.estimator,
        s.planner,
        s.rates.vision_hz,
        OnlineCalibration(
            cal.mode,
            cal.excitation,
            cal.probe,
            cal.excite_above_px,
            cal.max_reprojection_px,
            cal.max_position_sd,
            cal.max_rotation_sd,
            (float(cal.table_sd[0]), float(cal.table_sd[1])) if cal.table_prior else None,
            (float(cal.lens_sd[0]), float(cal.lens_sd[1])),
            (float(cal.placement_sd[0]), float(cal.placement_sd[1])),
        ),
        s.noise.force_sigma,
        s.robot.command,
        actuation_latency(s),
        marker_colours(s),
    )
    plant_mesh, pfe, pfs = mesh, fe, fs
    if o.refine > 1:  # a box lattice: the preflight refuses a refined mesh file
        plant_mesh = _mesh(s, o.refine)
        try:
            pfe, pfs = embed_points(plant_mesh, feat), embed_top(plant_mesh, xy)
        except ValueError as e:
            raise ScenarioError([f"object.markers: {e}"]) from None
    w = World(
        s,
        mesh,
        cam,
        arm,
        blade,
        T_wo,
        path,
        L,
        dense,
        sig,
        traj,
        feat,
        fe,
        fs,
        ph,
        q0,
        T0,
        truth,
        belief,
        setup,
        plant_mesh,
        pfe,
        pfs,
    )
    problems = motion_problems(w)
    if problems:
        raise ScenarioError(problems)
    return w


def _arm(s: Scenario, T_fk: Array, T_wb: Array) -> Arm:
    """The arm of ``s``; a URDF that is missing or not one is bad input (names the file)."""
    try:
        return Arm(s.robot.model, T_fk, s.knife.markers, s.robot.flange_frame, T_wb)
    except FileNotFoundError as e:
        raise ScenarioError([str(e)]) from None
    except Exception as e:  # Pinocchio's parser raises ValueError or RuntimeError on a file that is not URDF
        msg = one_line(e, 200)
        raise ScenarioError(
            [
                msg
                if msg.startswith("robot.")
                else f"robot.model: {s.robot.model}: not a URDF Pinocchio can read ({msg})"
            ]
        ) from None


#: relative force residual of the plant's equilibrium solves (``EquilibriumSolver.tol``).
#: On 30 states of the default cut (t = 8-11 s, each solved from the previous equilibrium)
#: 1e-5 leaves the nodes at most 0.18 um (median 0.09 um) from the equilibrium solved to
#: 1e-10, for updates of 80 um (median) between solves, in 5.0 L-BFGS iterations against
#: 6.7 at 1e-6 (0.03 um): a pixel here is about 0.7 mm.
PLANT_TOL = 1e-5


def make_plant_object(w: World, rng: np.random.Generator) -> DeformableObject | FemObject:
    """The plant's object (hidden truth): the mass-spring model with per-spring stiffness and
    fracture strain drawn about the nominal values, or (``object.model = "fem"``) the FEM plant
    with per-element Young's modulus and fracture energy drawn likewise."""
    o = w.scenario.object
    mesh = w.plant_mesh
    if o.model == "fem":
        from viscut.plant.fem import FemObject, fem_from_mesh

        fm = fem_from_mesh(
            mesh, o.youngs_modulus, o.poisson_ratio, 1.0, o.stiffness_variation, rng, gravity=w.gravity_obj
        )
        v = o.fracture_variation
        Wc = o.fracture_energy * (1.0 + (rng.uniform(-v, v, fm.n_tets) if v > 0 else 0.0))
        return FemObject(mesh, replace(fm, fracture_energy=np.asarray(Wc, dtype=float)), w.blade)
    # a lattice's Young's modulus is about k / spacing: a finer plant's springs are softer by
    # the refinement, so that it is the same material resolved finer
    k = o.stiffness / o.refine
    model = from_mesh(mesh, k, o.stiffness_variation, rng, gravity=w.gravity_obj)
    # the fracture strain varies per spring too (drawn after the stiffness), so the
    # controller's nominal value is never exactly the plant's
    v = o.fracture_variation
    frac = o.fracture_strain * (1.0 + (rng.uniform(-v, v, model.n_springs) if v > 0 else 0.0))
    return DeformableObject(
        mesh, model, w.blade, np.broadcast_to(frac, (model.n_springs,)).copy(), EquilibriumSolver(tol=PLANT_TOL)
    )
