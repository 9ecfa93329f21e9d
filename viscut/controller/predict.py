"""The controller's deformation predictor (section 3.1, Fig. 4).

A homogeneous mass-spring model of the object (eq. 1) that the controller runs on what it
knows: the object's rest geometry and pose (calibration), the nominal stiffness, the
estimated ratio r = theta2 / theta1 (the only parameter combination an equilibrium depends
on), and the knife pose from forward kinematics of the joint encoders. The knife's contact
and the cuts it believes it has made (springs the blade crossed past the believed fracture
strain) are modelled as in the plant's law, with the controller's own, homogeneous model. It
never reads the plant.

Default (``iterations = 0``): the model is solved to equilibrium at each vision sample, and the
feature markers are predicted incrementally: their measured initial positions (image
points back-projected onto the calibrated rest top surface) plus the model's displacement
since the start, which cancels the model's error in the initial shape. ``iterations = k > 0``
instead applies k iterations of eq. (1) per sample with theta_hat (the paper's one step per
sample is k = 1); these lag behind a fast knife (the slowest mode needs ~245
samples).

Real-time budget (``budget``, the scenario's ``planner.predictor_budget``, default 3): the
first solve of each update with the knife gets at most that many L-BFGS iterations, and one
cut short goes on from where it stopped at the next frame; it is warm-started from the last
state (and its extrapolation), so a few iterations per frame keep it close to the
equilibrium. The re-solves after the predictor's own cuts, and the knife-free solves (the sag
at rest), always converge: a cut changes the model, and with those re-solves capped too the
predictor fell behind after every cut. The budget keeps the cut's figures and takes about a
third off the predictor's time per frame (docs/benchmarks.md, "Figures behind the design").
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.deform import Blade, DeformableObject, EquilibriumSolver, blade_vector, delta_sum, explicit_step, from_mesh
from viscut.deform.knife import sever
from viscut.mesh import Embedding, SurfaceEmbedding, SurfacePatches, TetMesh, embed_points

Array = NDArray[np.float64]

__all__ = ["DeformationPredictor", "backproject_to_plane"]


def backproject_to_plane(M: ArrayLike, uv: ArrayLike, z: float | ArrayLike) -> Array:
    """Intersect the viewing rays of image points (l, 2) with the planes z = const of the
    frame M projects from (eq. 6-7 with the depth fixed by the plane): one z for all points,
    or one per point (l,). Returns (l, 3)."""
    M = np.asarray(M, dtype=float)
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    z = np.broadcast_to(np.asarray(z, dtype=float), (len(uv),))
    # (u m3 - m1) X = 0, (v m3 - m2) X = 0, X = (x, y, z, 1) with z given: one 2x2 system per
    # point, solved as a stack
    A = uv[:, :, None] * M[2][None, None, :] - M[None, :2, :]  # (l, 2, 4)
    rhs = -(A[:, :, 2] * z[:, None] + A[:, :, 3])
    xy = np.linalg.solve(A[:, :, :2], rhs[:, :, None])[:, :, 0] if len(uv) else np.zeros((0, 2))
    return np.column_stack([xy, z])


class DeformationPredictor:
    """The controller-side model; see the module docstring."""

    def __init__(
        self,
        mesh: TetMesh,
        k_nominal: float,
        blade: Blade,
        fracture_strain: float,
        features: Embedding,
        trajectory: SurfaceEmbedding,
        ratio: float = 0.0,
        iterations: int = 0,
        gravity: ArrayLike = (0.0, 0.0, -9.81),
        patch_radius: float = 0.02,
        solver_tol: float = 1e-5,
        budget: int = 0,
    ):
        self.mesh = mesh
        base = from_mesh(mesh, k_nominal, 0.0, None, gravity=gravity)
        self._w = mesh.node_mass / mesh.node_mass.mean()
        self.k = float(k_nominal)
        # the controller's model: relative residual 1e-5 is far below what the camera resolves.
        # ``budget`` > 0 caps the L-BFGS iterations of the first solve of each update with the
        # knife (a real-time budget, ``DeformableObject``); knife-free solves (the sag at rest,
        # the unit displacement) and re-solves after a cut always converge
        self.obj = DeformableObject(
            mesh, base, blade, fracture_strain, EquilibriumSolver(tol=solver_tol), budget=budget
        )
        self.features = features
        self.trajectory = trajectory
        self.iterations = int(iterations)
        rest_xy = trajectory.positions(mesh, mesh.node_rest)[:, :2]
        self.patches = SurfacePatches.build(mesh, rest_xy, patch_radius)
        self.local_path = False
        self.ratio = -1.0
        self.set_ratio(ratio)
        self._feat0_model: Array | None = None
        self._feat0_meas: Array | None = None
        self.prev_pos = self.obj.node_pos.copy()
        self._depth_scale: tuple[tuple[float, float], Array] | None = None

    def set_ratio(self, ratio: float) -> None:
        """Use r = theta2/theta1 = m_mean / k (s^2) for gravity; refactors only on a change > 1 %."""
        r = max(float(ratio), 0.0)
        if self.ratio >= 0 and abs(r - self.ratio) <= 0.01 * max(self.ratio, 1e-300):
            return
        self.ratio = r
        m = self.obj.model
        self.obj.model = replace(m, node_mass=r * self.k * self._w, version=m.version)
        # the new ratio's equilibrium is solved from the rest shape: solved from the state of a
        # much larger ratio (a lattice sagged flat) it can end in a folded equilibrium
        self.obj.node_pos = self.mesh.node_rest.copy()

    def theta(self) -> Array:
        """theta of the explicit model for the current ratio at the stability-safe step."""
        th1 = 0.9 / int(self.obj.model.degree().max())
        return np.array([th1, th1 * self.ratio])

    def unit_displacement(self, r_ref: float) -> Array:
        """(l, 3) the feature markers' equilibrium displacement under gravity per unit ratio r
        (solved at ``r_ref`` without the knife, from the rest shape); restores the model."""
        keep_ratio, keep_pos = self.ratio, self.obj.node_pos.copy()
        self.set_ratio(r_ref)
        self.obj.node_pos = self.mesh.node_rest.copy()
        self.obj.settle(None)
        U = (
            self.features.positions(self.mesh, self.obj.node_pos)
            - self.features.positions(self.mesh, self.mesh.node_rest)
        ) / r_ref
        self.ratio = -1.0
        self.set_ratio(keep_ratio)
        self.obj.node_pos = keep_pos
        return U

    def start(self, feat_uv: ArrayLike, M_o: ArrayLike, visible: ArrayLike | None = None) -> None:
        """Settle without the knife and anchor the incremental prediction on the measured
        initial feature image points (l, 2), back-projected onto the model's settled height of
        each marker (for a marker not seen, the model's own position is used)."""
        self.obj.settle(None)
        self.prev_pos = self.obj.node_pos.copy()
        self._feat0_model = self.features.positions(self.mesh, self.obj.node_pos)
        uv = np.asarray(feat_uv, dtype=float)
        vis = np.ones(len(uv), bool) if visible is None else np.asarray(visible, bool)
        meas = self._feat0_model.copy()
        seen = np.flatnonzero(vis & np.all(np.isfinite(uv), axis=1))
        meas[seen] = backproject_to_plane(M_o, uv[seen], self._feat0_model[seen, 2])
        self._feat0_meas = meas

    def update(self, T_obj_knife: ArrayLike | None, time: float, theta: ArrayLike | None = None) -> None:
        """Advance the model to the knife pose (F_o) known from the encoders."""
        self.prev_pos = self.obj.node_pos.copy()
        if self.iterations == 0:
            self.obj.settle(None if T_obj_knife is None else np.asarray(T_obj_knife, float), time)
            return
        th = self.theta() if theta is None else np.asarray(theta, float)
        pos = self.obj.node_pos
        for _ in range(self.iterations):
            pos = explicit_step(self.obj.model, pos, th)
        self.obj.node_pos = pos
        if T_obj_knife is not None:
            bv = blade_vector(T_obj_knife, self.obj.blade)
            self.obj.model, ev = sever(self.obj.model, pos, bv, self.obj.fracture_strain, time)
            self.obj.cuts.extend(ev)

    @property
    def anchored(self) -> bool:
        """Whether :meth:`start` has anchored the prediction on measured rest features."""
        return self._feat0_meas is not None

    def rest_features(self) -> Array:
        """(l, 3) the feature markers at rest as last anchored by :meth:`start` (F_o): the
        measured image points on the model's settled height; the model's own settled
        positions before any start."""
        if self._feat0_meas is not None:
            return self._feat0_meas.copy()
        return self.features.positions(self.mesh, self.obj.node_pos)

    def features_now(self) -> Array:
        """(l, 3) predicted feature positions in F_o (incremental when started)."""
        cur = self.features.positions(self.mesh, self.obj.node_pos)
        if self._feat0_model is None or self._feat0_meas is None:
            return cur
        return self._feat0_meas + (cur - self._feat0_model)

    def feature_delta_sums(self, pos: Array) -> Array:
        """(l, 3) the embedded weighted neighbour sums S_i of eq. (9) at nodal positions pos."""
        S = delta_sum(self.obj.model, pos, weight=np.ones(self.obj.model.n_springs))
        idx = self.mesh.tets[self.features.tet]
        return np.einsum("mk,mkd->md", self.features.weights, S[idx])

    def depth_scale(self, depth: float) -> Array:
        """(k,) per trajectory point: how far below the deformed surface the material point
        ``depth`` below it at rest lies, over ``depth``, at the model's equilibrium under
        gravity without the knife.

        The cut's depth is a depth into the material. Gravity compresses a soft sponge's top
        layers: on the default sponge the top 10 mm of material are 9.93 mm thick once it has
        sagged, so a knife held 10 mm under the deformed surface cuts 10.07 mm of material.
        The plan scales its depth by this ratio. It is taken without the knife: the material
        the blade itself presses down moves with the blade, and a plan that followed it would
        push the blade deeper the more it pressed. Solved once per ratio, on the model as it is
        then (before the cut: the model's own cuts would change it at every frame)."""
        m = self.obj.model
        key = (self.ratio, float(depth))
        if self._depth_scale is not None and self._depth_scale[0] == key:
            return self._depth_scale[1]
        mesh = self.mesh
        top = self.trajectory.positions(mesh, mesh.node_rest)
        deep = embed_points(mesh, top - np.array([0.0, 0.0, depth]))
        pos = self.obj.solver.solve(m, mesh.node_rest.copy()).pos
        gap = np.linalg.norm(self.trajectory.positions(mesh, pos) - deep.positions(mesh, pos), axis=1)
        scale = gap / depth if depth > 0 else np.ones(len(top))
        self._depth_scale = (key, scale)
        return scale

    def trajectory_now(self, tangents_rest: ArrayLike) -> tuple[Array, Array, Array]:
        """Predicted trajectory points R (k, 3), path tangents (k, 3) and surface normals
        (k, 3) there, F_o, for the rest path tangents (k, 2).

        Tangent and normal come from the surface's deformation gradient averaged over a patch
        of ``patch_radius`` around each point (:meth:`~viscut.mesh.SurfacePatches.frames`):
        the knife drags the few millimetres of material at its front edge, and a tangent
        taken from those dragged points would turn with the knife (a positive feedback on its
        yaw); the patch average follows the object's deformation, not the blade's."""
        pos = self.obj.node_pos
        rest = self.trajectory.positions(self.mesh, self.mesh.node_rest)
        tan, nrm, pts = self.patches.frames(self.mesh.node_rest, pos, tangents_rest, rest)
        if self.local_path:
            pts = self.trajectory.positions(self.mesh, pos)
        return pts, tan, nrm
