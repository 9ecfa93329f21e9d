"""Desired knife poses (eq. 12-13) and desired image trajectories (eq. 14-15).

The desired path is a Cardinal spline through the predicted trajectory points R_i (F_o),
parameterised by the rest arc length sigma of the path (so a point of the plan always refers
to the same material point however the object deforms). At each sigma the desired knife pose
of eq. (12) is ``[s n a p]``: s the path tangent (made orthogonal to a), a the deformed
surface normal (interpolated along the path with the same spline, then normalised), n = a x s
(right-handed), and p = R(sigma) - depth lambda(sigma) a: the cutting point X_R that far below
the deformed surface, where lambda is the material's compression under gravity
(``PathPrediction.depth_scale``: the desired depth is a depth into the material, and a soft
top layer is thinner once sagged). The three knife markers follow by eq. (13) and are
projected by eq. (14-15).

Phases (times from the start of the run): approach (from the initial knife pose to
``clearance`` above the path start, translation and rotation by a minimum-jerk law), plunge
(down to the desired depth at the start), cut (sigma from 0 to the path length by a
minimum-jerk law, so the knife starts and stops smoothly) and withdraw (straight up along a
by depth + clearance).

The image trajectory is a Cardinal spline in time through the projected markers at knots
``knot_dt`` apart over a ``horizon`` ahead; it is rebuilt at each vision sample (online
replanning) and the new plan is blended into the old one with a quintic smooth step over
``blend`` seconds, so y_d and yd_d (and ydd_d) are continuous at every switch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from viscut.camera import project
from viscut.controller.plan.spline import CardinalSpline

Array = NDArray[np.float64]

__all__ = ["knife_pose", "knife_poses", "PathPrediction", "Phases", "PosePlan", "ImagePlan", "Planner", "min_jerk"]


def min_jerk(s: ArrayLike) -> Array:
    """Minimum-jerk blend 10 s^3 - 15 s^4 + 6 s^5 of s clipped to [0, 1]; the result is in
    [0, 1] too (near s = 1 the polynomial's rounding gave 1 + 2e-16, which the approach's
    rotation interpolation refuses: found with a 1e-12 s calibration motion)."""
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return np.clip(s**3 * (10 - 15 * s + 6 * s * s), 0.0, 1.0)


def knife_pose(point: ArrayLike, tangent: ArrayLike, normal: ArrayLike, depth: float) -> Array:
    """Eq. (12): the 4x4 desired knife pose for a trajectory point, its path tangent and the
    surface normal; X_R lies ``depth`` below the point along the normal."""
    return knife_poses(
        np.asarray(point, float)[None], np.asarray(tangent, float)[None], np.asarray(normal, float)[None], depth
    )[0]


def knife_poses(points: Array, tangents: Array, normals: Array, depth: float | Array) -> Array:
    """Eq. (12) for many points at once: (n, 4, 4) knife poses from (n, 3) trajectory points,
    path tangents and surface normals (``depth`` scalar or (n,))."""
    a = normals / np.sqrt(np.sum(normals * normals, axis=1))[:, None]
    s = tangents - np.sum(tangents * a, axis=1)[:, None] * a
    ns = np.sqrt(np.sum(s * s, axis=1))
    if np.any(ns < 1e-12):
        raise ValueError("path tangent is parallel to the surface normal")
    s = s / ns[:, None]
    n = np.cross(a, s)
    T = np.zeros((len(points), 4, 4))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = s, n, a
    T[:, :3, 3] = points - np.asarray(depth, float).reshape(-1, 1) * a
    T[:, 3, 3] = 1.0
    return T


@dataclass(frozen=True)
class PathPrediction:
    """Predicted trajectory points (k, 3), path tangents (k, 3) and surface normals (k, 3)
    in F_o, at rest arc lengths ``sigma`` (k,) along the path. ``tangents`` None: use the
    derivative of the spline through the points. ``depth_scale`` (k,): the cutting depth
    below the deformed surface is the desired depth times this (the material's compression,
    :meth:`~viscut.controller.predict.DeformationPredictor.depth_scale`); None: 1."""

    sigma: Array
    points: Array
    normals: Array
    tangents: Array | None = None
    depth_scale: Array | None = None


class PosePlan:
    """The desired knife pose in F_o over time for one path prediction."""

    def __init__(self, pred: PathPrediction, phases: "Phases", T0: ArrayLike, depth: float, tension: float = 0.0):
        self.P = CardinalSpline(pred.sigma, pred.points, tension)
        self.N = CardinalSpline(pred.sigma, pred.normals, tension)
        self.Tg = None if pred.tangents is None else CardinalSpline(pred.sigma, pred.tangents, tension)
        self.length = float(pred.sigma[-1])
        self.ph = phases
        self.depth = depth
        self._scale = None if pred.depth_scale is None else (np.asarray(pred.sigma), np.asarray(pred.depth_scale))
        self.T0 = np.asarray(T0, dtype=float)
        # the hover pose above the start, the start at depth and the end, in one evaluation
        ends = np.array([0.0, self.length])
        d0, d1 = self.depth_at(ends)
        self._hover, self._start, self._end = self.at_sigmas(
            np.array([0.0, 0.0, self.length]), np.array([-phases.clearance, d0, d1])
        )
        self._slerp_cache: Slerp | None = None

    @property
    def _slerp(self) -> Slerp:
        """The approach's rotation from T0 to the hover pose (built on first use: a plan made
        after the approach never needs it, and its construction was a quarter of a replan)."""
        if self._slerp_cache is None:
            rots = Rotation.from_matrix(np.stack([self.T0[:3, :3], self._hover[:3, :3]]))
            self._slerp_cache = Slerp([0.0, 1.0], rots)
        return self._slerp_cache

    def depth_at(self, sigma: Array) -> Array:
        """(n,) the cutting depth below the deformed surface at rest arc lengths sigma."""
        if self._scale is None:
            return np.full(len(sigma), self.depth)
        return self.depth * np.interp(sigma, *self._scale)

    def at_sigmas(self, sigma: Array, depth: float | Array) -> Array:
        """(n, 4, 4) knife poses at rest arc lengths sigma (n,), ``depth`` scalar or (n,)."""
        tg = self.P(sigma, 1) if self.Tg is None else self.Tg(sigma)
        return knife_poses(self.P(sigma), tg, self.N(sigma), depth)

    def __call__(self, t: float) -> Array:
        return self.many(np.array([float(t)]))[0]

    def many(self, ts: ArrayLike) -> Array:
        """(n, 4, 4) desired knife poses at times ts (n,), vectorised (the planner
        evaluates the plan at every knot of every frame)."""
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        ph = self.ph
        out = np.empty((len(ts), 4, 4))
        app = ts < ph.t_approach
        plu = ~app & (ts < ph.t_plunge)
        cut = ~app & ~plu & (ts < ph.t_cut)
        wd = ~app & ~plu & ~cut
        if app.any():
            s = min_jerk((ts[app] - ph.start) / ph.approach) if ph.approach > 0 else np.ones(int(app.sum()))
            T = np.zeros((len(s), 4, 4))
            T[:, :3, :3] = self._slerp(s).as_matrix()
            T[:, :3, 3] = (1 - s)[:, None] * self.T0[:3, 3] + s[:, None] * self._hover[:3, 3]
            T[:, 3, 3] = 1.0
            out[app] = T
        if plu.any():
            s = min_jerk((ts[plu] - ph.t_approach) / ph.plunge)[:, None]
            T = np.broadcast_to(self._hover, (len(s), 4, 4)).copy()
            T[:, :3, 3] = (1 - s) * self._hover[:3, 3] + s * self._start[:3, 3]
            out[plu] = T
        if cut.any():
            s = min_jerk((ts[cut] - ph.t_plunge) / ph.cut)
            sig = s * self.length
            out[cut] = self.at_sigmas(sig, self.depth_at(sig))
        if wd.any():
            s = min_jerk((ts[wd] - ph.t_cut) / ph.withdraw) if ph.withdraw > 0 else np.ones(int(wd.sum()))
            T = np.broadcast_to(self._end, (len(s), 4, 4)).copy()
            T[:, :3, 3] += (s * (self.depth_at(np.array([self.length]))[0] + ph.clearance))[:, None] * self._end[:3, 2]
            out[wd] = T
        return out


@dataclass(frozen=True)
class Phases:
    """Durations (s) of approach, plunge, cut and withdraw, and the hover clearance (m).

    ``start`` (s) is when the approach begins: before it, the controller may run a calibration
    motion (phase ``"calibrate"``, :meth:`shifted`)."""

    approach: float
    plunge: float
    cut: float
    withdraw: float
    clearance: float = 0.02
    start: float = 0.0

    def shifted(self, start: float) -> "Phases":
        """The same phases, the approach beginning at ``start``."""
        return replace(self, start=float(start))

    @property
    def t_approach(self) -> float:
        return self.start + self.approach

    @property
    def t_plunge(self) -> float:
        return self.t_approach + self.plunge

    @property
    def t_cut(self) -> float:
        return self.t_plunge + self.cut

    @property
    def t_end(self) -> float:
        return self.t_cut + self.withdraw

    def phase(self, t: float) -> str:
        if t < self.start:
            return "calibrate"
        if t < self.t_approach:
            return "approach"
        if t < self.t_plunge:
            return "plunge"
        if t < self.t_cut:
            return "cut"
        return "withdraw" if t < self.t_end else "done"


class ImagePlan:
    """y_d(t) (6,) for the three knife markers: a Cardinal spline in time (eq. 14-15)."""

    def __init__(self, times: Array, y: Array, tension: float = 0.0):
        self.spline = CardinalSpline(times, y, tension, clamp=True)

    def __call__(self, t: float) -> tuple[Array, Array, Array]:
        return self.spline.eval3(float(t))


def _eval_many(plan, ts: Array) -> tuple[Array, Array, Array]:
    """y_d, yd_d, ydd_d (n, 6) of an :class:`ImagePlan` or a :class:`_Blend` at times ``ts``
    (n,), vectorised (the same values as calling it at each time)."""
    if isinstance(plan, ImagePlan):
        return plan.spline.eval3_many(ts)
    s = (ts - plan.t0) / plan.T
    y0, v0, a0 = _eval_many(plan.old, ts)
    y1, v1, a1 = _eval_many(plan.new, ts)
    sc = np.clip(s, 0.0, 1.0)[:, None]
    inside = ((s > 0.0) & (s < 1.0))[:, None]
    b = sc**3 * (10 - 15 * sc + 6 * sc * sc)
    bd = np.where(inside, 30 * sc**2 * (1 - sc) ** 2 / plan.T, 0.0)
    bdd = np.where(inside, (60 * sc - 180 * sc**2 + 120 * sc**3) / plan.T**2, 0.0)
    dy, dv = y1 - y0, v1 - v0
    return y0 + b * dy, v0 + b * dv + bd * dy, a0 + b * (a1 - a0) + 2 * bd * dv + bdd * dy


class _Blend:
    """Quintic smooth-step blend from ``old`` to ``new`` over [t0, t0 + T]."""

    def __init__(self, old, new, t0: float, T: float):
        self.old, self.new, self.t0, self.T = old, new, t0, T

    def __call__(self, t: float) -> tuple[Array, Array, Array]:
        s = (t - self.t0) / self.T
        if s >= 1.0:
            return self.new(t)
        if s <= 0.0:
            return self.old(t)
        b = s**3 * (10 - 15 * s + 6 * s * s)
        bd = 30 * s**2 * (1 - s) ** 2 / self.T
        bdd = (60 * s - 180 * s**2 + 120 * s**3) / self.T**2
        y0, v0, a0 = self.old(t)
        y1, v1, a1 = self.new(t)
        dy, dv = y1 - y0, v1 - v0
        return y0 + b * dy, v0 + b * dv + bd * dy, a0 + b * (a1 - a0) + 2 * bd * dv + bdd * dy


class Planner:
    """Online planner: rebuilds the image plan from each new path prediction (see module doc).

    M: 3x4 world projection (eq. 16); T_world_obj: object pose; markers_knife: (3, 3) X_j in
    F_k (eq. 13).
    """

    def __init__(
        self,
        M: ArrayLike,
        T_world_obj: ArrayLike,
        markers_knife: ArrayLike,
        phases: Phases,
        depth: float,
        T0_obj_knife: ArrayLike,
        knot_dt: float = 0.04,
        horizon: float = 1.0,
        blend: float = 0.05,
        tension: float = 0.0,
    ):
        self.M = np.asarray(M, dtype=float)
        self.T_world_obj = np.asarray(T_world_obj, dtype=float)
        self.Xk = np.asarray(markers_knife, dtype=float)
        self.phases = phases
        self.depth = float(depth)
        self.T0 = np.asarray(T0_obj_knife, dtype=float)
        self.knot_dt, self.horizon, self.blend, self.tension = knot_dt, horizon, blend, tension
        self.plan: Any = None  # the ImagePlan in use, or a blend of two
        self.replans = 0
        self._table: tuple | None = None  # the plan on the control grid (``precompute``)

    def markers_image(self, T_obj_knife: ArrayLike) -> Array:
        """Eq. (13)-(15): (6,) image points of the three knife markers at a knife pose."""
        return self.markers_images(np.asarray(T_obj_knife, dtype=float)[None])[0]

    def markers_images(self, T_obj_knife: Array) -> Array:
        """(n, 6) the knife markers' image points at n knife poses (n, 4, 4), vectorised."""
        T = self.T_world_obj @ T_obj_knife
        X = np.einsum("nab,jb->nja", T[:, :3, :3], self.Xk) + T[:, None, :3, 3]  # (n, 3, 3)
        return project(self.M, X.reshape(-1, 3))[0].reshape(len(T), 6)

    def replan(self, t: float, pred: PathPrediction, t_apply: float | None = None) -> None:
        """New plan from a new prediction made at time t, blended in from ``t_apply`` (when it
        takes effect: t, or later when the frame's results arrive late)."""
        pp = PosePlan(pred, self.phases, self.T0, self.depth, self.tension)
        t_lo = max(t - 2 * self.knot_dt, 0.0)
        t_hi = min(t + self.horizon, self.phases.t_end)
        n = max(int(np.ceil((t_hi - t_lo) / self.knot_dt)), 1)
        times = np.linspace(t_lo, t_lo + n * self.knot_dt, n + 1)
        # knots at the phase boundaries keep the plan exact where the phases meet
        bounds = [
            b
            for b in (
                self.phases.start,
                self.phases.t_approach,
                self.phases.t_plunge,
                self.phases.t_cut,
                self.phases.t_end,
            )
            if times[0] < b < times[-1]
        ]
        times = np.unique(np.concatenate([times, bounds]))
        times = times[np.concatenate([[True], np.diff(times) > 1e-6])]
        y = self.markers_images(pp.many(times))
        new = ImagePlan(times, y, self.tension)
        t0 = t if t_apply is None else max(float(t_apply), t)
        self.plan = new if self.plan is None else _Blend(self.plan, new, t0, self.blend)
        self._table = None
        self.replans += 1

    def precompute(self, t0: float, duration: float, dt: float) -> None:
        """Tabulate the current plan on the control grid (multiples of ``dt``) from ``t0`` for
        ``duration`` s, so that each control step reads a row instead of evaluating nested
        blends of splines (the plan changes only when a frame's results arrive).
        Times off the table are evaluated directly."""
        if self.plan is None:
            raise RuntimeError("planner has no plan yet: call replan first")
        k0 = int(np.ceil(t0 / dt - 1e-9))
        n = max(int(np.ceil(duration / dt)), 1)
        ts = ((k0 + np.arange(n)) * dt).astype(np.float64)
        self._table = (k0, dt, _eval_many(self.plan, ts))

    def __call__(self, t: float) -> tuple[Array, Array, Array]:
        if self.plan is None:
            raise RuntimeError("planner has no plan yet: call replan first")
        tab = self._table
        if tab is not None:
            k0, dt, (Y, V, A) = tab
            x = t / dt - k0
            i = int(round(x))
            if 0 <= i < len(Y) and abs(x - i) < 1e-6:
                return Y[i], V[i], A[i]
        return self.plan(t)

    def collapse(self, t: float) -> None:
        """Drop blends that have finished by time t (keeps evaluation cheap)."""
        p = self.plan
        while isinstance(p, _Blend) and t >= p.t0 + p.T:
            p = p.new
        self.plan = p
        # prune finished blends nested inside
        q = p
        while isinstance(q, _Blend):
            o = q.old
            if isinstance(o, _Blend) and t >= o.t0 + o.T:
                q.old = o.new
                continue
            q = o
