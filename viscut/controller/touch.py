"""The probing touches: the blade, held flat, lowered onto the top beyond each end of the path,
a wrist force-torque sensor's readings giving the height of the top node it met first.

One camera cannot tell a uniform sag of the top from a lower object, nor either from the object
sliding along the line of sight; two touches give the top's height and its slope along the path,
and join the table prior in the object's pose refinement
(:func:`~viscut.controller.calib.refine_pose_with_prior`). The contact is fitted by
:func:`~viscut.controller.probe.fit_touch`.

:class:`TouchProbe` holds the touches' state: planned (:meth:`TouchProbe.plan`), recorded frame
by frame during each descent (:meth:`TouchProbe.record`), fitted once after the last
(:meth:`TouchProbe.finish`), with a report of each.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.controller.belief import Belief
from viscut.controller.plan.excitation import JointPath
from viscut.controller.predict import DeformationPredictor
from viscut.controller.probe import fit_touch
from viscut.controller.setup import ControllerSetup
from viscut.geometry import inv_T, make_T
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["Touch", "TouchProbe", "MeasuredTouch"]

#: the probing touch: the blade starts this far (m) above the believed surface and goes this
#: far below it (the believed surface may be off by the table's and the sag's errors); the
#: model's force is computed down to PROBE_MODEL_BELOW at PROBE_STEP
PROBE_ABOVE = 0.008
PROBE_BELOW = 0.004
PROBE_MODEL_BELOW = 0.009
PROBE_STEP = 2.5e-4
#: shares of the touch's time: to above the point, down (the measurement), up, back
PROBE_SHARES = (1.3, 2.0, 0.4, 1.3)
#: a touch is believed if the largest force read is this many times the sensor's noise and
#: the fit's sd is below PROBE_MAX_SD (m); its sd is taken as at least PROBE_SD_FLOOR (m)
PROBE_MIN_SNR = 5.0
PROBE_MAX_SD = 0.001
PROBE_SD_FLOOR = 1e-4
#: m: a believed material that sags less than this is too stiff for the sag to be measured:
#: no touch
PROBE_MIN_SAG = 1e-4
#: m: the touch's footprint stays this far inside the top face and from the markers' discs
PROBE_MARGIN = 0.003
#: s: without a calibration motion, the touches start this long after the first frame (the
#: object's pose from the rest frames first)
PROBE_REST = 0.5
#: the touches' joint path may reach this fraction of the joints' speed limits
PROBE_MAX_SPEED = 0.8
#: m: the readings this far past the contact locate it (the face's first contact still local)
PROBE_COP_DEPTH = 0.0004


@dataclass
class Touch:
    """One planned touch and what the sensor read during its descent (object frame F_o unless
    named: ``_w`` robot base)."""

    R: Array  # (3, 3) the blade's orientation, face level, edge along the path
    X_R: Array  # (3,) its cutting point over the footprint, on the believed surface
    node: int  # the model's highest top node under the footprint: the first met
    under: NDArray[np.int_]  # the top nodes under the footprint
    z_surface: float  # m: that node's believed height in the base
    h_offset: float  # m: the cutting point's height above that node in the model
    t_down: tuple[float, float] = (np.inf, np.inf)  # the descent's window (s)
    h: list[float] = field(default_factory=list)  # the face's height above z_surface per reading
    f: list[float] = field(default_factory=list)  # the vertical force read (N)
    wrench: list[Array] = field(default_factory=list)  # (6,) the full reading
    X_w: list[Array] = field(default_factory=list)  # (3,) the cutting point in the base
    n_w: list[Array] = field(default_factory=list)  # (3,) the blade face's normal in the base
    #: the model's force over the descent (the first touch only), heights above its first node
    h_model: Array | None = None
    f_model: Array | None = None


@dataclass(frozen=True)
class MeasuredTouch:
    """A touch resolved: the top node the blade met first, its height in the base and its sd
    (m)."""

    node: int
    z: float
    sd: float


def probe_place(c: ControllerSetup, point: Array, tan: Array, away: float) -> tuple[Array, Array] | None:
    """Where the blade, held flat, touches the top beyond one end of the path (``point``,
    the path's tangent ``tan`` there; ``away`` -1 at the start, +1 at the end: the side
    the footprint lies on): (R, X_R) in F_o, the blade's face level,
    its edge along the path, its footprint on the top face ``PROBE_MARGIN`` inside its
    border and from every feature marker's disc; centred on the path's line if there is
    room (a tilt then has no lever across the path), else beside it; None if no room."""
    n = np.array([0.0, 0.0, 1.0])
    perp = np.cross(n, tan)
    L, H = c.blade.length, c.blade.height
    top = c.mesh.node_rest[np.unique(c.mesh.top_tris)]
    lo, hi = top[:, :2].min(axis=0) + PROBE_MARGIN, top[:, :2].max(axis=0) - PROBE_MARGIN
    feat = c.feat_rest[:, :2]
    for across in (-0.5, 0.0, -1.0):  # the edge's offset across the path, in blade heights
        for back in (0.005, 0.010, 0.015, 0.0, 0.020):
            for side in (-1.0, 1.0):
                z = side * perp
                # the footprint runs from X_R back along -tan by L
                X_R = point - back * tan if away < 0 else point + (back + L) * tan
                X_R = X_R + across * H * z
                corners = np.array([X_R[:2] + a * -L * tan[:2] + b * H * z[:2] for a in (0, 1) for b in (0, 1)])
                if np.any(corners < lo) or np.any(corners > hi):
                    continue
                rel = feat - X_R[:2]
                u = np.clip(-(rel @ tan[:2]), 0.0, L)
                v = np.clip(rel @ z[:2], 0.0, H)
                nearest = X_R[:2] - u[:, None] * tan[:2] + v[:, None] * z[:2]
                if np.min(np.linalg.norm(feat - nearest, axis=1)) < c.feat_radius + PROBE_MARGIN:
                    continue
                return np.column_stack([tan, np.cross(z, tan), z]), X_R
    return None


class TouchProbe:
    """The touches of one run: due (scheduled at the first frame), planned, recorded, fitted.

    ``report`` is what metrics.json shows of them; ``measured`` the touches resolved, which the
    object's pose refinement takes."""

    def __init__(self, c: ControllerSetup):
        self.c = c
        self.due = False  # scheduled and not yet planned or given up
        self.after = 0.0  # not planned before (s)
        self.touches: list[Touch] = []
        self.fitted = False
        self.measured: list[MeasuredTouch] = []
        self.report: dict[str, Any] = {}
        self._model: _ModelForce | None = None

    def schedule(self, duration: float) -> None:
        """At the first frame: touches for ``duration`` s before the approach, or none."""
        self.due = duration > 0
        self.report = {"status": "scheduled"} if duration > 0 else {"status": "off"}

    def skip(self, reason: str) -> str:
        """No touch: the reason goes into the report, and is returned for the material's note."""
        self.report = {"status": f"skipped: {reason}"}
        return reason

    def plan(
        self,
        t: float,
        q: Array,
        t_end: float,
        pred: DeformationPredictor,
        tan_ends: tuple[Array, Array],
        belief: Belief,
    ) -> JointPath | str:
        """Plan the touches from ``q`` at ``t``, to end by ``t_end``: the blade, held flat (its
        face level), is lowered slowly onto the top beyond each end of the path
        (:func:`probe_place`) from ``PROBE_ABOVE`` above the believed surface to
        ``PROBE_BELOW`` below it; its face presses the material without cutting it. The arm
        then goes back to where it was. The model's force on the blade over the first descent
        is computed on a copy of the predictor's object taken now, a solve a frame during the
        touches (:meth:`model_step`) and the rest before the fits (its slope against the
        measured one says how stiff the material is against the belief;
        :mod:`viscut.controller.probe`).

        ``tan_ends``: the path's rest tangents at its two ends. Returns the joint path, or the
        reason there is none (then also in the report)."""
        self.due = False
        c = self.c
        obj, arm, T_wo = pred.obj, belief.arm, belief.T_world_obj
        t0 = t + 1.0 / c.vision_hz
        if t_end - t0 < 1.0:
            return self.skip(f"{t_end - t0:.2f} s left for it before the approach")
        pos = obj.node_pos
        sag = float(np.mean(c.feat_rest[:, 2] - pred.features.positions(c.mesh, pos)[:, 2]))
        if sag < PROBE_MIN_SAG:
            return self.skip(f"the believed material sags {sag * 1e3:.3f} mm: too stiff to sag measurably")
        touches, qs = self._at_ends(q, pos, tan_ends, T_wo, arm)
        if not touches:
            return self.skip(
                "no room for the blade on the top beyond the path's ends, away from the markers, or out of reach"
            )
        qs.append(q)
        seq = [PROBE_SHARES[0]] + [PROBE_SHARES[1], PROBE_SHARES[2], PROBE_SHARES[0]] * len(touches)
        shares = np.array(seq[:-1] + [PROBE_SHARES[3]])
        path = JointPath.timed(qs, t0, (t_end - t0) * shares / shares.sum(), arm.qd_limit)
        if path.peak_velocity_ratio > PROBE_MAX_SPEED:
            return self.skip(
                f"{t_end - t0:.2f} s is too short for the touches (joint speed "
                f"{path.peak_velocity_ratio:.2f} of the limits)"
            )
        for i, tc in enumerate(touches):
            tc.t_down = (float(path.knots[1 + 3 * i]), float(path.knots[2 + 3 * i]))
        # the model's force over the first descent, heights above its first node: solved a
        # step a frame during the touches (:meth:`model_step`), on a copy of the object now
        tc = touches[0]
        heights = np.arange(PROBE_ABOVE, -PROBE_MODEL_BELOW - 1e-9, -PROBE_STEP)
        tc.h_model = heights + tc.h_offset
        self._model = _ModelForce(copy.deepcopy(obj), tc, heights, T_wo)
        self.touches = touches
        self.report = {"status": "planned", "touches": len(touches)}
        return path

    def _at_ends(
        self, q: Array, pos: Array, tan_ends: tuple[Array, Array], T_wo: Array, arm: Arm
    ) -> tuple[list[Touch], list[Array]]:
        """A touch beyond each end of the path where the blade has room and the arm reaches
        (the model's node positions ``pos``), and the joint configurations of the path through
        them: from ``q`` to above, down, up for each."""
        c = self.c
        traj = c.traj_embed.positions(c.mesh, pos)
        ends = [(traj[0], tan_ends[0], -1.0), (traj[-1], tan_ends[1], 1.0)]
        n = np.array([0.0, 0.0, 1.0])
        top = np.unique(c.mesh.top_tris)
        touches: list[Touch] = []
        qs, q_prev = [q], q
        for point, tan, away in ends:
            place = probe_place(c, point, tan, away)
            if place is None:
                continue
            R, X_R = place
            X_R = X_R.copy()
            X_R[2] = point[2]  # on the believed surface there
            try:
                q_above = arm.ik(T_wo @ make_T(R, X_R + PROBE_ABOVE * n), q_prev, tol=1e-7)
                q_below = arm.ik(T_wo @ make_T(R, X_R - PROBE_BELOW * n), q_above, tol=1e-7)
            except Exception:  # out of reach: this touch is left out
                continue
            rel = c.mesh.node_rest[top, :2] - X_R[:2]
            u, v = -(rel @ R[:2, 0]), rel @ R[:2, 2]
            under = top[(u >= 0) & (u <= c.blade.length) & (v >= 0) & (v <= c.blade.height)]
            if not len(under):
                under = top[[int(np.argmin(np.linalg.norm(rel, axis=1)))]]
            node = int(under[np.argmax(pos[under, 2])])  # the model's highest: the first met
            surf = T_wo[:3, :3] @ pos[node] + T_wo[:3, 3]
            touches.append(Touch(R, X_R, node, under, float(surf[2]), float(X_R[2] - pos[node, 2])))
            qs += [q_above, q_below, q_above]
            q_prev = q_above
        return touches, qs

    def model_step(self, n: int = 1) -> None:
        """Up to ``n`` more of the model's solves for the first descent's force (a frame's share:
        all of them in one frame would stall the frame path for most of a second)."""
        if self._model is not None:
            self._model.step(n)

    def shift(self, dt: float) -> None:
        """The planned touches ``dt`` s later (their path moved as much)."""
        for tc in self.touches:
            tc.t_down = (tc.t_down[0] + dt, tc.t_down[1] + dt)

    def record(self, t: float, T_wk: Array, force: Array | None) -> bool:
        """One frame of the touches (``T_wk`` the knife's pose from the encoders and the
        calibrated mount): during a descent, the blade face's height above the node it should
        meet first and the sensor's reading. Returns whether the last descent is over and the
        fits are due (once)."""
        if not self.touches:
            return False
        for tc in self.touches:
            t_a, t_b = tc.t_down
            if t_a <= t <= t_b and force is not None:
                w = np.asarray(force, dtype=float)
                tc.h.append(float(T_wk[2, 3]) - tc.z_surface)
                tc.f.append(float(w[2]))
                tc.wrench.append(w.copy())
                tc.X_w.append(T_wk[:3, 3].copy())
                tc.n_w.append(T_wk[:3, 1].copy())
        return t > self.touches[-1].t_down[1] and not self.fitted

    def finish(self, T_obj_world: Array) -> int:
        """Fit each touch's contact (:func:`~viscut.controller.probe.fit_touch`): the face
        meets the first node at its contact radius above it. Returns how many resolved."""
        self.fitted = True
        if self._model is not None:  # the model's force over the first descent, all of it
            self._model.step(len(self._model.heights))
        c = self.c
        sigma = max(c.force_sigma, 1e-6)
        r0 = c.blade.contact_radius
        reports: list[dict[str, Any]] = []
        for tc in self.touches:
            if len(tc.h) < 8:
                reports.append({"status": f"no measurement ({len(tc.h)} readings)"})
                continue
            f, spikes = despike(np.array(tc.f), sigma)
            fit = fit_touch(np.array(tc.h), f, noise=sigma)
            rep: dict[str, Any] = {
                "offset_mm": round((fit.contact - r0) * 1e3, 4),
                "sd_mm": round(min(fit.sd, 1.0) * 1e3, 4),
                "peak_force_n": round(fit.peak, 5),
                "rms_n": round(fit.rms, 5),
                "readings": len(tc.h),
                "spikes": spikes,
            }
            if tc.h_model is not None and tc.f_model is not None:
                model = fit_touch(tc.h_model, tc.f_model, noise=1e-6)
                rep["model_offset_mm"] = round((model.contact - r0) * 1e3, 4)
                rep["stiffness_ratio"] = round(fit.slope / model.slope, 4) if model.slope > 0 else None
            inside = tc.h[-1] + PROBE_STEP < fit.contact < tc.h[0] - PROBE_STEP
            if not (fit.peak >= PROBE_MIN_SNR * sigma and fit.sd <= PROBE_MAX_SD and inside):
                reports.append({"status": "no contact resolved", **rep})
                continue
            node = first_node(c, tc, fit.contact, sigma, T_obj_world)
            node = tc.node if node is None else node
            z = tc.z_surface + fit.contact - r0 + face_rise(c, tc, node, fit.contact, T_obj_world)
            self.measured.append(MeasuredTouch(node, z, max(fit.sd, PROBE_SD_FLOOR)))
            reports.append({"status": "measured", "node": node, **rep})
        n_ok = sum(r["status"] == "measured" for r in reports)
        self.report = {"status": f"{n_ok} of {len(reports)} touches measured", "touches": reports}
        return n_ok

    def constraint(self, pos: Array, rest: Array) -> list[tuple] | None:
        """The measured touches as :func:`~viscut.controller.calib.refine_pose_with_prior`
        takes them: for each, the top node the blade met first (the model's ``pos`` at the
        current ratio), its sag displacement from ``rest``, its measured height and the sd."""
        if not self.measured:
            return None
        return [(pos[m.node], np.array([0.0, 0.0, pos[m.node, 2] - rest[m.node, 2]]), m.z, m.sd) for m in self.measured]


class _ModelForce:
    """The model's vertical force on the blade over the first touch's descent, one height a
    step, on its own copy of the predictor's object (warm-started from the height before);
    ``touch.f_model`` once all are solved."""

    def __init__(self, model: Any, touch: Touch, heights: Array, T_wo: Array):
        self.model, self.touch, self.heights, self.T_wo = model, touch, heights, T_wo
        self.f: list[float] = []

    def step(self, n: int) -> None:
        tc, n_up = self.touch, np.array([0.0, 0.0, 1.0])
        while n > 0 and len(self.f) < len(self.heights):
            h = self.heights[len(self.f)]
            rep = self.model.settle(make_T(tc.R, tc.X_R + h * n_up), 0.0)
            self.f.append(float(self.T_wo[2, :3] @ rep.contact.force))
            n -= 1
        if len(self.f) == len(self.heights) and tc.f_model is None:
            tc.f_model = np.array(self.f)
            self.model = None  # the copy is done with


def first_node(c: ControllerSetup, tc: Touch, contact: float, sigma: float, T_obj_world: Array) -> int | None:
    """The top node the blade's face met first, from where the sensor's torque puts the
    force's line of action on the readings just past the contact (the face may not lie
    quite level on the true top: a believed tilt that is off makes it meet the material at
    an edge first); None if the force there is too weak to say."""
    h = np.array(tc.h)
    wr = np.array(tc.wrench)
    X = np.array(tc.X_w)
    sel = (h <= contact) & (h >= contact - PROBE_COP_DEPTH) & (wr[:, 2] >= PROBE_MIN_SNR * sigma)
    if not np.any(sel):
        return None
    f, m = wr[sel, :3], wr[sel, 3:]
    r = np.cross(f, m) / np.sum(f * f, axis=1)[:, None]  # the line of action's point nearest X_R
    wgt = f[:, 2] ** 2
    p_w = np.sum((X[sel] + r) * wgt[:, None], axis=0) / wgt.sum()
    p_o = T_obj_world[:3, :3] @ p_w + T_obj_world[:3, 3]
    under = tc.under
    d = np.linalg.norm(c.mesh.node_rest[under, :2] - p_o[:2], axis=1)
    return int(under[int(np.argmin(d))])


def face_rise(c: ControllerSetup, tc: Touch, node: int, contact: float, T_obj_world: Array) -> float:
    """How much higher the blade's face is over the top node ``node`` than at its cutting
    point X_R (m), at the reading nearest the contact. The face is held level in the believed
    object frame; where that belief is tilted, the face is tilted on the true top by as much,
    and the height of X_R the readings give is not the face's height where it met the node
    (a 1.5 deg tilt across a 30 mm face: 0.8 mm from edge to edge). The face's plane is
    through X_R with the knife frame's y axis as its normal (:meth:`TouchProbe.plan`)."""
    h = np.array(tc.h)
    i = int(np.argmin(np.abs(h - contact)))
    n, X = tc.n_w[i], tc.X_w[i]
    if abs(n[2]) < 1e-6:  # pragma: no cover - a face on edge; never planned
        return 0.0
    T_wo = inv_T(T_obj_world)
    p = T_wo[:3, :3] @ c.mesh.node_rest[node] + T_wo[:3, 3]
    return float(-(n[0] * (p[0] - X[0]) + n[1] * (p[1] - X[1])) / n[2])


#: a force reading this many sensor sds off the median of its neighbourhood is a spike
SPIKE_SDS = 5.0


def despike(f: Array, sigma: float, half: int = 2) -> tuple[Array, int]:
    """The touch's force readings ``f`` (n,) with spikes replaced by the median of the
    readings within ``half`` of each, and how many there were: a reading more than
    ``SPIKE_SDS`` sds (``sigma``, N) off that median. A touch's force rises steadily
    with the depth, so a smooth curve is its own running median and stays as it is; a spike
    of up to ``half`` readings in a row (an electrical glitch, a knock on the sensor) is
    removed."""
    f = np.asarray(f, dtype=float)
    n = len(f)
    if n < 2 * half + 1:
        return f.copy(), 0
    pad = np.pad(f, half, mode="edge")
    med = np.median(np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1), axis=1)
    bad = np.abs(f - med) > SPIKE_SDS * sigma
    return np.where(bad, med, f), int(bad.sum())
