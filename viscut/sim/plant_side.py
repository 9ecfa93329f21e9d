"""The simulated plant's stages, one function each: the object's update under the knife, the
sensors' readings, a camera frame's capture, the arm's step. The lockstep loop
(:func:`viscut.sim.loop.simulate`) and the real-time plant process behind ``viscut cut``
(:mod:`viscut.sim.realtime`) both run the plant through these.

Random numbers are drawn here in a fixed order per step (encoders, then at a frame the
dropouts, the marker jitter, the image noise's offset, then the force sensor's own stream), so
a scenario and seed give the same run however the plant is driven.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from viscut.deform import DeformableObject, blade_vector, contact
from viscut.errors import RunFailed, one_line
from viscut.geometry import inv_T
from viscut.plant.arm import Actuator, ArmSim, ArmStopped
from viscut.plant.measure import CutSample, measure_cut
from viscut.plant.render import NoiseBank
from viscut.scenario import actuation_latency
from viscut.sim.budget import plan_pose
from viscut.sim.world import World, make_plant_object

Array = NDArray[np.float64]

__all__ = ["SimPlant", "Capture", "ObjectRecord", "TORQUE_ARM"]

#: m: the wrist sensor's torque noise is its force noise times this lever
TORQUE_ARM = 0.02


@dataclass
class Capture:
    """One camera frame at its capture: what the renderer needs (``scene``, ``bank``,
    ``offset``), what the controller gets with it (encoders ``q``, ``qd`` and the wrist sensor
    ``force`` at capture), and the truth at capture for the records only (the feature markers
    in F_o, the knife's and the features' true image positions)."""

    t: float
    scene: tuple
    bank: NoiseBank | None
    offset: tuple | None
    q: Array
    qd: Array
    force: Array
    feat_true: Array
    ytrue_knife: Array
    ytrue_feat: Array


@dataclass(kw_only=True)
class ObjectRecord:
    """What the plant records at each object update: the solve, the knife's reaction (robot
    base, N) and, while the controller cuts, the cut measured in material coordinates."""

    t_obj: list = field(default_factory=list)
    force: list = field(default_factory=list)
    cut_t: list = field(default_factory=list)  # times of the cut measurements
    cut_depth: list = field(default_factory=list)
    cut_dev: list = field(default_factory=list)
    cut_s: list = field(default_factory=list)
    cut_material: list = field(default_factory=list)
    #: the error budget per cut measurement (:mod:`viscut.sim.budget`; NaN where the plan's
    #: pose is not known): the plan's cutting point X_R* in material coordinates, its depth
    #: and deviation, and |X_R - X_R*| (m)
    plan_material: list = field(default_factory=list)
    plan_depth: list = field(default_factory=list)
    plan_dev: list = field(default_factory=list)
    track_3d: list = field(default_factory=list)
    #: the material crossing points of every severed spring or removed element (m, F_o rest)
    cut_points: list = field(default_factory=list)
    solve_iters: list = field(default_factory=list)
    solve_unconverged: int = 0
    springs_cut: int = 0
    #: CPU seconds of the object's solves and of the cut's measurement
    cpu_object: float = 0.0
    cpu_measure: float = 0.0

    def take(self, other: "ObjectRecord") -> None:
        """This record's object fields set to ``other``'s (the plant's, from its process)."""
        for f in ObjectRecord.__dataclass_fields__:
            setattr(self, f, getattr(other, f))


class SimPlant:
    """The plant of world ``w``: its object (the material's hidden draw from ``rng``), the arm
    with its actuation, and the sensors with their noise."""

    def __init__(self, w: World, rng: np.random.Generator):
        s = w.scenario
        self.w = w
        self.rng = rng
        # the force sensor's own stream, so that its draws leave the other noise as it was
        self.rng_force = np.random.default_rng([s.seed, 1])
        try:
            self.obj = make_plant_object(w, rng)
        except Exception as e:  # nothing recorded yet: one line, exit 1
            raise RunFailed(f"setting up the plant's object: {type(e).__name__}: {one_line(e)}") from e
        self.dt = 1.0 / s.rates.physics_hz
        self.sim = ArmSim(w.arm, w.q0, self.dt, s.robot.friction)
        self.arm = Actuator(self.sim, s.robot.command, actuation_latency(s), s.robot.max_acceleration)
        self.noise = s.noise
        self.T_ow = inv_T(w.T_world_obj)
        self.R_wo = w.T_world_obj[:3, :3]
        self.f_w = np.zeros(3)
        self.m_w = np.zeros(3)
        self.wrench: tuple = (None, None)  # (f_w, m_w), or (None, None) for no wrench
        self.bank: NoiseBank | None = None  # the image noise, drawn at the first frame
        self.feat_rest_true: Array | None = None

    # -- stages ------------------------------------------------------------------------------
    def settle_rest(self) -> Array:
        """The object settled under gravity before the run; returns its feature markers (F_o)."""
        self.obj.settle(None, 0.0)
        self.feat_rest_true = self.w.plant_feat_embed.positions(self.w.plant_mesh, self.obj.node_pos)
        return self.feat_rest_true

    def update_object(self, t: float, q: Array | None = None):
        """The object solved to equilibrium with the knife where the arm is (at the joint
        angles ``q`` if given); the reaction on the blade is held until the next update.
        Returns the solve's report."""
        T_ok = self.T_ow @ self.w.arm.knife_pose(self.sim.q if q is None else q)
        rep = self.obj.settle(T_ok, t)
        self.f_w = self.R_wo @ rep.contact.force
        self.m_w = self.R_wo @ rep.contact.torque
        # no wrench (the knife away): the arm's step skips it
        self.wrench = (self.f_w, self.m_w) if (self.f_w.any() or self.m_w.any()) else (None, None)
        return rep

    def update_and_record(
        self, t: float, rec: ObjectRecord, cutting: bool, plan_y: Array | None = None, q: Array | None = None
    ) -> None:
        """One object update (:meth:`update_object`) into ``rec``; while ``cutting``, the cut
        measured too (:meth:`measure`), and, given the controller's image plan ``plan_y``
        (6,) of the last control step, the error budget (:mod:`viscut.sim.budget`). ``q``: the
        arm's joint angles to take the knife's pose at (default: the arm's now)."""
        q = self.sim.q if q is None else q
        c0 = time.thread_time()
        n_cuts = len(self.obj.cuts)
        rep = self.update_object(t, q)
        rec.cpu_object += time.thread_time() - c0
        for ev in self.obj.cuts[n_cuts:]:
            rec.cut_points.append(ev.point_material)
        if rep.rounds:  # a solve ran (not skipped: the blade clear of the object)
            rec.solve_iters.append(rep.result.iterations)
            rec.solve_unconverged += int(not rep.result.converged)
        rec.springs_cut += rep.cut
        rec.t_obj.append(t)
        rec.force.append(self.f_w.copy())
        if cutting:
            c0 = time.thread_time()
            # the knife's pose and the intact tetrahedra, once for the cut and its budget
            T_wk = self.w.arm.knife_pose(q)
            usable = self.obj.intact_tets()
            cs = self.measure(T_wk, usable)
            rec.cut_t.append(t)
            rec.cut_depth.append(cs.depth)
            rec.cut_dev.append(cs.deviation)
            rec.cut_s.append(cs.arclength)
            rec.cut_material.append(cs.material)
            self._budget(rec, plan_y, T_wk, usable)
            rec.cpu_measure += time.thread_time() - c0

    def _budget(self, rec: ObjectRecord, plan_y: Array | None, T_wk: Array, usable) -> None:
        """The plan's share of the cut measured just now with the knife at ``T_wk`` (world)
        through the intact tetrahedra ``usable`` (:mod:`viscut.sim.budget`)."""
        w = self.w
        T_star = None if plan_y is None else plan_pose(w.camera.M(), w.arm.markers_knife, plan_y, T_wk)
        if T_star is None:
            rec.plan_material.append(np.full(3, np.nan))
            rec.plan_depth.append(np.nan)
            rec.plan_dev.append(np.nan)
            rec.track_3d.append(np.nan)
            return
        x_star = (self.T_ow @ T_star)[:3, 3]
        ps = measure_cut(w.plant_mesh, self.obj.node_pos, x_star, w.path_dense, usable)
        rec.plan_material.append(ps.material)
        rec.plan_depth.append(ps.depth)
        rec.plan_dev.append(ps.deviation)
        rec.track_3d.append(float(np.linalg.norm(T_wk[:3, 3] - T_star[:3, 3])))

    def measure(self, T_wk: Array | None = None, usable=None) -> CutSample:
        """The cut so far, measured in material coordinates at the knife (the records' truth);
        ``T_wk`` the knife's pose and ``usable`` the intact tetrahedra, if already known."""
        T_wk = self.w.arm.knife_pose(self.sim.q) if T_wk is None else T_wk
        usable = self.obj.intact_tets() if usable is None else usable
        T_ok = self.T_ow @ T_wk
        return measure_cut(self.w.plant_mesh, self.obj.node_pos, T_ok[:3, 3], self.w.path_dense, usable)

    def read_encoders(self) -> tuple[Array, Array]:
        """The joint encoders now (noisy angles; velocities as the arm reports them)."""
        s = self.noise.encoder_sigma
        q = self.sim.q + (self.rng.normal(0.0, s, self.sim.q.shape) if s > 0 else 0.0)
        return np.array(q, dtype=float), self.sim.qd.copy()

    def capture(self, t: float, q_enc: Array, qd_enc: Array) -> Capture:
        """A camera frame captured now: the dropouts and marker jitter drawn, the scene fixed,
        the wrist sensor read (the object's force on the blade and its torque about the cutting
        point X_R, world axes, noisy: the torque as if the force's noise acted ``TORQUE_ARM``
        away)."""
        w, nz, rng = self.w, self.noise, self.rng
        n_feat = len(w.feat_rest)
        hidden = rng.random(n_feat) < nz.dropout if nz.dropout > 0 else None
        khidden = rng.random(3) < nz.dropout if nz.dropout > 0 else None
        T_wk = w.arm.knife_pose(self.sim.q)
        fj = kj = None
        if nz.pixel_sigma > 0:  # marker-centre noise of the camera (px)
            n_shown = n_feat - (int(hidden.sum()) if hidden is not None else 0)
            fj = rng.normal(0.0, nz.pixel_sigma, (n_shown, 2))
            kj = rng.normal(0.0, nz.pixel_sigma, (3, 2))
        self.draw_noise_bank()
        offset = self.bank.draw_offset(rng) if self.bank is not None else None
        scene = (self.obj.node_pos, T_wk, hidden, khidden, fj, kj)
        f_enc = np.concatenate([self.f_w, self.m_w])
        if nz.force_sigma > 0:
            f_enc = f_enc + self.rng_force.normal(0.0, nz.force_sigma, 6) * np.repeat([1.0, TORQUE_ARM], 3)
        feat_true = w.plant_feat_embed.positions(w.plant_mesh, self.obj.node_pos)
        yk = w.camera.project(w.arm.markers_knife @ T_wk[:3, :3].T + T_wk[:3, 3])[0]
        yf = w.camera.project(feat_true @ self.R_wo.T + w.T_world_obj[:3, 3])[0]
        return Capture(t, scene, self.bank, offset, q_enc.copy(), qd_enc, f_enc, feat_true, yk, yf)

    def draw_noise_bank(self) -> None:
        """The image noise's bank, drawn once (at the first frame, unless drawn before: the
        real-time plant draws it before its clock starts, as it takes 0.15 s at 640x480)."""
        nz = self.noise
        if self.bank is None and nz.image_sigma > 0:
            self.bank = NoiseBank((self.w.camera.height, self.w.camera.width, 3), nz.image_sigma, self.rng)

    def command(self, u: Array) -> None:
        """The controller's command, computed from this step's reading."""
        self.arm.command(u)

    def step_arm(self) -> None:
        """One physics step of the arm under its command and the object's wrench."""
        self.arm.step(*self.wrench)

    def load_kernels(self) -> None:
        """Call the plant's numba kernels that the run would first call inside it (the arm's
        step, the blade's contact with a spring plant, the cut measurement) once on throwaway
        inputs, so that they are loaded from numba's cache before the run's clock starts."""
        w, sim = self.w, self.sim
        try:
            ArmSim(w.arm, sim.q.copy(), sim.dt, sim.friction).step(np.zeros(w.arm.nv))
        except ArmStopped:  # a start at a joint limit: the run itself will say so
            pass
        if isinstance(self.obj, DeformableObject):
            far = np.eye(4)
            far[:3, 3] = self.obj.node_pos.max(axis=0) + 1.0  # a blade clear of the object
            contact(self.obj.model, self.obj.node_pos, blade_vector(far, w.blade))
        measure_cut(w.plant_mesh, self.obj.node_pos, self.obj.node_pos[0], w.path_dense, self.obj.intact_tets())
