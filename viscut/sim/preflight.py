"""Checks a scenario must pass before anything runs: values each valid on its own
that together cannot work.

:func:`static_problems` needs no model (mesh size and memory, the camera's view of the path);
:func:`motion_problems` runs on a built :class:`~viscut.sim.world.World` (can the arm follow the
nominal motion at the requested speed). Each problem is one ``"field: reason"`` line, as
:class:`~viscut.scenario.ScenarioError` reports them (exit code 2).
"""

from __future__ import annotations

import numpy as np

from viscut.camera import project
from viscut.scenario import Scenario, get_dotted

__all__ = ["static_problems", "motion_problems", "BYTES_PER_NODE"]

#: Memory of a run per mesh node, plant and predictor together (about; measured order of magnitude).
BYTES_PER_NODE = 6_000


#: (field, largest plausible value) of the lengths (m) in a scenario: a value past its bound
#: by a factor near 1000 was most likely given in millimetres
_LENGTHS = (
    ("camera.position", 20.0),
    ("camera.look_at", 20.0),
    ("object.pose.xyz", 20.0),
    ("robot.base.xyz", 20.0),
    ("object.size", 5.0),
    ("object.spacing", 1.0),
    ("knife.mount.xyz", 2.0),
    ("path.points", 5.0),
    ("object.markers.points", 5.0),
    ("object.markers.offset", 1.0),
    ("object.markers.radius", 0.2),
)
#: angles (rad): roll-pitch-yaw beyond 2 pi were most likely given in degrees
_ANGLES = ("object.pose.rpy", "knife.mount.rpy", "robot.base.rpy")


def unit_problems(s: Scenario) -> list[str]:
    """Values off by the factor of a unit: lengths (m) far past what a bench holds, and angles
    (rad) beyond 2 pi, each named with the unit it must be in."""
    out: list[str] = []
    for path, bound in _LENGTHS:
        v = np.abs(np.asarray(get_dotted(s, path), dtype=float)).ravel()
        if v.size and v.max() > bound:
            hint = "; did you give millimetres?" if v.max() / 1000.0 <= bound else ""
            out.append(f"{path}: {v.max():g} m is more than {bound:g} m: lengths are in metres{hint}")
    for path in _ANGLES:
        v = np.abs(np.asarray(get_dotted(s, path), dtype=float))
        if v.max() > 2 * np.pi:
            out.append(f"{path}: {v.max():g} rad is more than 2 pi: angles are in radians; did you give degrees?")
    return out


def static_problems(s: Scenario) -> list[str]:
    """Problems found from the scenario's values alone."""
    out: list[str] = unit_problems(s)
    if out:  # the checks below would only repeat the unit's mistake in other words
        return out
    o = s.object
    if not o.mesh_file:
        size = np.asarray(o.size, dtype=float)
        nc = np.maximum(1, np.round(size / o.spacing).astype(int))
        coarse = False
        for ax, name in enumerate(("length", "width", "height")):
            if nc[ax] < 2:
                out.append(
                    f"object.spacing: {o.spacing:g} m leaves fewer than 2 cells across the object's {name} "
                    f"({size[ax]:g} m): the path and markers cannot be embedded; use <= {size[ax] / 2:g} m"
                )
                coarse = True
                break
        # static sag of the top under the object's weight, with the lattice's Young's modulus
        # E ~ k / spacing: rho g H^2 / (2 E) (1.9 mm for the default sponge; measured 1.8 mm)
        E = o.stiffness / float(np.mean(size / nc))
        sag = o.density * 9.81 * size[2] ** 2 / (2.0 * E)
        if not coarse and not sag < 0.5 * size[2]:
            out.append(
                f"object.stiffness: {o.stiffness:g} N/m is too soft for density {o.density:g} kg/m^3: the "
                f"object would collapse under its own weight (estimated sag {sag:.3g} m of its "
                f"{size[2]:g} m height)"
            )
        nodes = int(np.prod(nc + 1))
        plant_nodes = int(np.prod(np.maximum(1, np.round(size * o.refine / o.spacing).astype(int)) + 1))
        if nodes > o.max_nodes:
            out.append(
                f"object.spacing: {o.spacing:g} m gives {nodes} nodes (about "
                f"{nodes * BYTES_PER_NODE / 1e9:.1f} GB), above object.max_nodes = {o.max_nodes}; "
                f"use a coarser spacing or raise object.max_nodes"
            )
        elif plant_nodes > o.max_nodes:
            out.append(
                f"object.plant_refine: {o.refine} gives the plant {plant_nodes} nodes (about "
                f"{plant_nodes * BYTES_PER_NODE / 1e9:.1f} GB), above object.max_nodes = {o.max_nodes}; "
                f"use a smaller refinement or raise object.max_nodes"
            )
    elif o.refine != 1:
        out.append(
            f"object.plant_refine: {o.refine} needs the box lattice; with object.mesh_file the plant "
            f"runs on the file's own mesh (refine the file, or set plant_refine = 1)"
        )
    from viscut.sim.belief import scenario_calibration

    c = s.camera
    try:
        truth, _ = scenario_calibration(s)
    except ValueError as e:  # look_at: up parallel to the view, or position = look_at
        field = "camera.up" if "up vector" in str(e) else "camera.look_at"
        out.append(f"{field}: {e}")
        return out
    cam, T_wo = truth.camera, truth.T_world_obj
    top = o.size[2]
    P = np.array([[x, y, top] for x, y in s.path.points])
    P = P @ T_wo[:3, :3].T + T_wo[:3, 3]
    uv, z = project(cam.M(), P, on_behind="nan")
    seen = np.all(np.isfinite(uv), axis=1) & cam.in_image(uv)
    if not seen.all():
        out.append(
            f"camera: {int((~seen).sum())} of {len(P)} path points are behind the camera or outside its "
            f"{c.width}x{c.height} image (camera.position {list(c.position)}, look_at {list(c.look_at)})"
        )
        return out
    out += _marker_size_problems(s, cam, z)
    return out


def _marker_size_problems(s: Scenario, cam, z) -> list[str]:
    """Markers the detector cannot see from where the camera stands: a disc of radius r at
    depth z images at most pi (f r / z)^2 px (face on); below the smallest blob the detector
    takes (for the feature markers, the one made for small markers), no frame can show it."""
    from viscut.controller.vision.markers import MIN_BLOB_AREA, DetectorConfig

    f = float(min(cam.K[0, 0], cam.K[1, 1]))
    zmax = float(np.max(z))
    out = []
    for name, field, r, min_area in (
        ("feature", "object.markers.radius", s.object.markers.radius, MIN_BLOB_AREA),
        ("knife", "knife.marker_radius", s.knife.marker_radius, DetectorConfig().min_area),
    ):
        area = np.pi * (f * r / zmax) ** 2
        if area < min_area:
            out.append(
                f"{field}: a {name} marker of radius {r * 1e3:g} mm seen from {zmax:.3g} m images at "
                f"{2 * f * r / zmax:.2g} px across at most ({area:.2g} px), below the detector's minimum of "
                f"{min_area:g} px; move the camera closer (camera.position is in metres) or use larger markers"
            )
    return out


def motion_problems(w, samples_per_s: float = 25.0) -> list[str]:
    """Can the arm follow the nominal motion (rest-shape plan, true calibration)? Joint speeds
    from inverse kinematics along each phase, against the URDF limits; and does the camera see
    the knife markers while the knife plunges and cuts?"""
    from viscut.controller.plan import PathPrediction, PosePlan
    from viscut.robot import IKError

    s = w.scenario
    rest = w.traj_embed.positions(w.mesh, w.mesh.node_rest)
    tan = w.path(w.traj_sigma, 1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    pred = PathPrediction(w.traj_sigma, rest, np.tile([0.0, 0.0, 1.0], (len(rest), 1)), tan)
    ph = w.phases
    plan = PosePlan(pred, ph, w.T0_obj_knife, s.path.depth)
    fields = {
        "approach": ("path.approach", 0.0, ph.t_approach),
        "plunge": ("path.plunge", ph.t_approach, ph.t_plunge),
        "cut": ("path.duration", ph.t_plunge, ph.t_cut),
        "withdraw": ("path.withdraw", ph.t_cut, ph.t_end),
    }
    q = w.q0.copy()
    out: list[str] = []
    lost = False
    for name, (field, a, b) in fields.items():
        if b - a <= 0:
            continue
        n = max(int(np.ceil((b - a) * samples_per_s)), 8)
        ts = np.linspace(a, b, n + 1)
        qs = []
        try:
            for t in ts:
                q = w.arm.ik(w.T_world_obj @ plan(float(t)), q, tol=1e-8)
                qs.append(q)
        except IKError as e:
            out.append(f"{field}: the arm cannot follow the {name} phase ({e})")
            continue
        if name in ("plunge", "cut") and not lost:
            # the camera must see the knife where it cuts: two of its markers at least (the
            # observer carries a third one out of view on the encoders and the calibration)
            for t, qq in zip(ts, qs):
                uv, _ = project(w.camera.M(), w.arm.markers(qq), on_behind="nan")
                inside = np.isfinite(uv).all(axis=1) & w.camera.in_image(np.nan_to_num(uv, nan=-1e9))
                if int(inside.sum()) < 2:
                    out.append(
                        f"camera: {int(inside.sum())} of the 3 knife markers in the {w.camera.width}x"
                        f"{w.camera.height} image during the {name} phase (at t = {t:.2f} s of the nominal "
                        "motion), two are needed; move or turn the camera (camera.position, camera.look_at)"
                    )
                    lost = True
                    break
        qd = np.abs(np.diff(np.array(qs), axis=0)) / np.diff(ts)[:, None]
        ratio = qd / w.arm.qd_limit
        j = int(np.argmax(ratio.max(axis=0)))
        worst = float(ratio.max())
        if worst > 1.0:
            out.append(
                f"{field}: {b - a:g} s needs joint {j + 1} at {qd[:, j].max():.2f} rad/s, above its "
                f"{w.arm.qd_limit[j]:.2f} rad/s limit; use {field} >= {(b - a) * worst * 1.1:.2g} s"
            )
    out += _excitation_problems(w)
    return out


def _excitation_problems(w) -> list[str]:
    """The calibration motion the controller would run from q0 (online mode; it runs when the
     knife markers do not reproject at the first frame): within the joint speed limits? A
     motion of 1 s needs 3.4 times the UR5's limits and ran the arm into its velocity guard
    ."""
    from viscut.controller.plan.excitation import ExcitationPlan

    c = w.scenario.calibration
    if c.mode != "online" or c.excitation <= 0:
        return []
    setup = w.controller_setup
    try:
        ex = ExcitationPlan(setup.arm, w.q0, 0.0, c.excitation, camera=setup.camera)
    except Exception:  # a motion that cannot be planned here is the run's to report
        return []
    r = ex.peak_velocity_ratio
    if r > 1.0:
        return [
            f"calibration.excitation: {c.excitation:g} s moves the joints at {r:.2f} times their speed "
            f"limits; use calibration.excitation >= {c.excitation * r * 1.1:.2g} s (or 0: no calibration "
            "motion)"
        ]
    return []
