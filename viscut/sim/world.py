"""Build everything a run needs from a validated :class:`~viscut.scenario.Scenario`.

The :class:`World` holds the fixed geometry both sides of the loop agree on (the calibrated
camera, the object's rest mesh and pose, the path, where the markers were put, the arm
model); the plant's hidden truth (the per-spring stiffness draw) is made by
:func:`make_plant_object` and handed only to the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..camera import Camera, intrinsic_matrix
from ..deform import GRAVITY, Blade, DeformableObject, from_mesh
from ..geometry import look_at, make_T, rot_rpy
from ..mesh import Embedding, SurfaceEmbedding, TetMesh, box_mesh, embed_points, embed_top, load_mesh
from ..plan import CardinalSpline, Phases, chord_parameter, knife_pose
from ..robot import Arm, IKError
from ..errors import RunFailed
from ..scenario import Scenario

Array = NDArray[np.float64]

__all__ = ["World", "build_world", "make_plant_object", "RunFailed"]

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

    @property
    def M_world(self) -> Array:
        return self.camera.M()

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


def build_world(s: Scenario) -> World:
    """Geometry, camera, arm and initial configuration for scenario ``s``."""
    o = s.object
    try:
        mesh = load_mesh(o.mesh_file, o.density, o.fixed) if o.mesh_file else box_mesh(o.size, o.spacing, o.density, o.fixed)
    except (OSError, ValueError) as e:
        raise RunFailed(f"object mesh: {e}") from e
    c = s.camera
    cam = Camera(intrinsic_matrix(c.fx, c.fy, c.cx, c.cy), look_at(c.position, c.look_at, c.up), c.width, c.height)
    k = s.knife
    arm = Arm(s.robot.model, make_T(rot_rpy(*k.mount.rpy), k.mount.xyz), k.markers, s.robot.flange_frame,
              make_T(rot_rpy(*s.robot.base.rpy), s.robot.base.xyz))
    blade = Blade(k.length, k.height)
    T_wo = make_T(rot_rpy(*o.pose.rpy), o.pose.xyz)
    path, L = _path(s, mesh.top_z)
    dense = path(np.linspace(0.0, L, 400))[:, :2]
    n_traj = max(int(np.ceil(L / 0.005)), 3) + 1
    sig = np.linspace(0.0, L, n_traj)
    try:
        traj = embed_top(mesh, path(sig)[:, :2])
    except ValueError as e:
        raise RunFailed(f"path: {e}") from e
    m = o.markers
    if m.layout == "zigzag":
        ss = L * (np.arange(m.count) + 0.5) / m.count
        P = path(ss)
        tng = path(ss, 1)
        left = np.column_stack([-tng[:, 1], tng[:, 0]])
        left /= np.linalg.norm(left, axis=1, keepdims=True)
        sign = np.where(np.arange(m.count) % 2 == 0, 1.0, -1.0)
        xy = P[:, :2] + (sign * m.offset)[:, None] * left
    else:
        xy = np.asarray(m.points, dtype=float)
    feat = np.column_stack([xy, np.full(len(xy), mesh.top_z)])
    try:
        fe = embed_points(mesh, feat)
        fs = embed_top(mesh, xy)
    except ValueError as e:
        raise RunFailed(f"object.markers: {e}") from e
    ph = Phases(s.path.approach, s.path.plunge, s.path.duration, s.path.withdraw)
    # initial knife pose: above the path start, hover clearance plus 3 cm
    T_start = knife_pose(path(0.0), path(0.0, 1), [0.0, 0.0, 1.0], -(ph.clearance + 0.03))
    if s.robot.q0:
        q0 = np.asarray(s.robot.q0, dtype=float)
        if q0.shape != (arm.nq,):
            raise RunFailed(f"robot.q0: needs {arm.nq} joint values, got {len(q0)}")
        T0 = np.linalg.inv(T_wo) @ arm.knife_pose(q0)
    else:
        seed = Q_SEED if arm.nq == 6 else np.zeros(arm.nq)
        try:
            q0 = arm.ik(T_wo @ T_start, seed)
        except IKError as e:
            raise RunFailed(f"robot.q0: cannot place the knife above the path start: {e}") from e
        T0 = T_start
    return World(s, mesh, cam, arm, blade, T_wo, path, L, dense, sig, traj, feat, fe, fs, ph, q0, T0)


def make_plant_object(w: World, rng: np.random.Generator) -> DeformableObject:
    """The plant's object: per-spring stiffness drawn about the nominal value (hidden truth)."""
    o = w.scenario.object
    model = from_mesh(w.mesh, o.stiffness, o.stiffness_variation, rng, gravity=w.gravity_obj)
    # the fracture strain varies per spring too (drawn after the stiffness), so the
    # controller's nominal value is never exactly the plant's
    v = o.fracture_variation
    frac = o.fracture_strain * (1.0 + (rng.uniform(-v, v, model.n_springs) if v > 0 else 0.0))
    return DeformableObject(w.mesh, model, w.blade, np.broadcast_to(frac, (model.n_springs,)).copy())
