"""Run folder contents: metrics.json, the time series, plots (the paper's Fig. 7 and 8 and
more) and the camera video with overlays.

metrics.json keys (stable; documented in README):

* ``status``, ``seed``, ``scenario_sha256``
* ``image_error_px``: ``rms``, ``rms_last_2s``, ``max_after_settle`` over the three knife
  markers' u and v: true projection (plant) minus the desired y_d; "after settle" skips the
  first 0.5 s
* ``cut``: ``depth_error_mm`` {``rms``, ``max``}, ``path_deviation_mm`` {``rms``, ``max``},
  ``length_mm``: the cutting point X_R pulled back into material coordinates at every object
  update of the cut phase (``viscut.plant.measure``); length is the material polyline length
* ``estimate``: ``mode``, ``theta_final``, ``theta_nominal``, ``ratio_final``,
  ``ratio_nominal`` (theta2/theta1 = m/k, s^2), ``excitation_final``, ``clipped``,
  ``feature_prediction_error_mm`` {``rms``, ``final``} (frames outside the probing touches)
* ``planner``: ``compensate_deformation``, ``replans``
* ``vision``: ``identity_swaps``, ``knife_found_fraction``, ``feature_found_fraction``,
  ``overlap_frames`` (frames in which predicted marker discs overlapped, so those markers
  were treated as missing), ``small_marker_detector`` (whether the feature markers imaged
  too small for the default detector and were detected without its opening),
  ``longest_blind_s`` (longest time without any knife marker seen),
  ``pixel_sigma_px`` (the knife markers' detection noise as the observer measured it)
* ``object``: ``springs_cut``, ``solves_unconverged``, ``mean_iterations``
* ``calibration``: ``mode``, ``excitation_s``, ``motions``, ``initial_reprojection_px``,
  ``camera_reprojection_px``, ``object_reprojection_px`` and the controller's final estimates
  against the plant's truth: ``camera_position_mm``, ``camera_rotation_deg``, ``focal_pct``,
  ``principal_point_px``, ``lens_k1_error``, ``lens_k2_error``, ``lens_px`` (the believed
  lens's worst undistortion error across the image), ``object_position_mm``, ``object_rotation_deg``,
  ``object_in_camera_mm``, ``object_in_camera_deg``, ``knife_mount_mm``, ``knife_mount_deg``
* ``material``: ``note`` (what the controller made of the material: the sag ratio measured,
  or why the believed one was kept), ``ratio`` (the sag ratio m/k the predictor used, s^2),
  ``ratio_sd``, ``ratio_believed`` (the believed material's), ``ratio_true`` (the plant's
  sag as a spring ratio: the ratio at which the controller's model sags the markers as far
  as the plant does; reporting only), ``ratio_error_pct``, ``surface_height_mm`` (the top
  surface's height in the robot base at the feature markers, as the controller ends up
  believing it), ``surface_height_true_mm``, ``surface_height_error_mm``,
  ``object_height_error_mm`` (the believed object pose's height against the truth)
* ``timing``: ``sim_time_s``, ``wall_time_s``, ``realtime_factor`` (the only keys that may
  differ between two runs of the same scenario and seed)

A run whose setup failed has only ``status`` (``"failed: ..."``), ``seed``,
``scenario_sha256`` and ``timing`` (:func:`setup_failure_metrics`).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.scenario import scenario_sha256

Array = NDArray[np.float64]

__all__ = [
    "METRICS",
    "flatten",
    "metric_problem",
    "metrics",
    "write_metrics",
    "write_timeseries",
    "write_plots",
    "VideoWriter",
    "PLOTS",
    "summary_table",
    "save_figure_to",
]

PLOTS = ("image_errors.png", "image_trajectories.png", "parameters.png", "cut.png", "deformation.png")
SETTLE_S = 0.5

#: The keys of metrics.json (dotted paths to its leaves) and what each holds. A sweep's
#: ``collect`` names paths from here; the tests check that a run writes no key missing here.
METRICS: dict[str, str] = {
    "status": '"completed", "stopped: <reason>" or "failed: <reason>"',
    "run.phase_reached": "the last phase the run reached (calibrate, approach, plunge, cut, withdraw, done)",
    "warnings": "what made the run degraded though it completed (touches that resolved nothing, a material "
    "left at its belief, errors above 0.5 mm RMS); empty for a sound run",
    "run.ended_s": "simulated time when the run ended (s)",
    "run.planned_end_s": "when the controller's schedule ends (s)",
    "run.cut_start_s": "when the cut was due to start on that schedule (s)",
    "run.cut_end_s": "when the cut was due to end (s)",
    "run.cut_short": "null for a whole run, else duration, interrupted, stopped or failed",
    "run.duration_s": "the --duration asked for (s), or null",
    "run.cut_made": "whether any cut was measured",
    "seed": "the run's seed",
    "scenario_sha256": "hash of the resolved scenario",
    "image_error_px.rms": "knife markers' true image position minus y_d, RMS (px)",
    "image_error_px.rms_last_2s": "the same over the last 2 s (px)",
    "image_error_px.max_after_settle": "its largest value after the first 0.5 s (px)",
    "cut.depth_error_mm.rms": "depth of X_R below the rest top minus the desired depth, RMS (mm)",
    "cut.depth_error_mm.max": "the same, largest (mm)",
    "cut.depth_error_mm.mean": "the same, mean (mm; positive: too deep)",
    "cut.path_deviation_mm.rms": "lateral distance of X_R from the desired path, RMS (mm)",
    "cut.path_deviation_mm.max": "the same, largest (mm)",
    "cut.path_deviation_mm.mean": "the same, signed mean (mm; positive: left of the path)",
    "error_budget.samples": "cut measurements with a known plan pose (the lockstep loop; 0 in viscut cut)",
    "error_budget.plan.depth_mm.mean": "the plan's cutting point X_R* (the knife pose the true camera shows at "
    "y_d), its depth error in the material, mean (mm)",
    "error_budget.plan.depth_mm.rms": "the same, RMS (mm)",
    "error_budget.plan.path_mm.mean": "X_R*'s signed distance from the path in the material, mean (mm)",
    "error_budget.plan.path_mm.rms": "the same, RMS (mm)",
    "error_budget.plan.path_mm.max": "the same, largest (mm)",
    "error_budget.tracking.depth_mm.mean": "the cut's depth error minus the plan's, mean (mm)",
    "error_budget.tracking.depth_mm.rms": "the same, RMS (mm)",
    "error_budget.tracking.path_mm.mean": "the cut's deviation minus the plan's, mean (mm)",
    "error_budget.tracking.path_mm.rms": "the same, RMS (mm)",
    "error_budget.tracking.path_mm.max": "the same, largest (mm)",
    "error_budget.tracking.knife_to_plan_mm.rms": "|X_R - X_R*| in 3D, RMS (mm)",
    "error_budget.tracking.knife_to_plan_mm.max": "the same, largest (mm)",
    "error_budget.blade_offset_mm.mean": "depth at which the material parts near X_R (its deepest severed "
    "crossing within a mesh spacing) minus X_R's depth, mean (mm)",
    "error_budget.blade_offset_mm.rms": "the same, RMS (mm)",
    "cut.length_mm": "length of the cut in material coordinates (mm)",
    "estimate.mode": "the estimator",
    "estimate.theta_final": "final theta_hat = [alpha k, alpha m] (eq. 8)",
    "estimate.theta_nominal": "the nominal theta",
    "estimate.ratio_final": "theta2/theta1 = m/k used by the predictor (s^2)",
    "estimate.ratio_nominal": "the believed material's ratio (s^2)",
    "estimate.excitation_final": "smallest singular value of the scaled regressor over the last frames",
    "estimate.clipped": "number of stability clips of theta_hat",
    "estimate.feature_prediction_error_mm.rms": "predicted minus true feature marker positions, RMS (mm)",
    "estimate.feature_prediction_error_mm.final": "the same at the last frame (mm)",
    "estimate.feature_prediction_error_mm.cut_rms": "the same over the frames captured during the cut (mm)",
    "planner.compensate_deformation": "the switch",
    "planner.correction": "the in-cut model correction: 'none' or 'features'",
    "planner.replans": "number of replans",
    "vision.identity_swaps": "marker identities swapped by the tracker",
    "vision.knife_found_fraction": "fraction of knife markers found",
    "vision.feature_found_fraction": "fraction of feature markers found",
    "vision.overlap_frames": "frames with overlapping predicted marker discs",
    "vision.small_marker_detector": "whether the feature markers were detected without the opening (too small for it)",
    "vision.longest_blind_s": "longest time without a knife marker seen (s)",
    "vision.pixel_sigma_px": "the knife markers' detection noise the observer measured (px)",
    "object.springs_cut": "springs cut (FEM: elements removed)",
    "object.solves_unconverged": "plant solves that did not converge",
    "object.mean_iterations": "iterations per plant solve",
    "calibration.mode": "given or online",
    "calibration.excitation_s": "length of the calibration motions (s)",
    "calibration.motions": "calibration motions run (0, 1, or 2 when the first estimate asked for more)",
    "calibration.initial_reprojection_px": "knife markers against the belief's projection at the first frame (px)",
    "calibration.camera_reprojection_px": "residual of the camera calibration (px)",
    "calibration.object_reprojection_px": "residual of the object's pose (px)",
    "calibration.camera_position_mm": "final camera position against the truth (mm)",
    "calibration.camera_rotation_deg": "final camera rotation against the truth (deg)",
    "calibration.focal_pct": "final focal length against the truth (%)",
    "calibration.principal_point_px": "final principal point against the truth (px)",
    "calibration.lens_k1_error": "final lens k1 minus the truth's",
    "calibration.lens_k2_error": "final lens k2 minus the truth's",
    "calibration.lens_px": "worst distance between the final and the true lens's undistortion of a pixel (px)",
    "calibration.object_position_mm": "object pose in the robot base against the truth (mm)",
    "calibration.object_rotation_deg": "the same, rotation (deg)",
    "calibration.object_in_camera_mm": "object pose in the camera against the truth (mm)",
    "calibration.object_in_camera_deg": "the same, rotation (deg)",
    "calibration.knife_mount_mm": "knife mount against the truth (mm)",
    "calibration.knife_mount_deg": "the same, rotation (deg)",
    "calibration.camera_position_sd_mm": (
        "the sd the controller believed of the camera's centre, weakest direction (mm; None: not estimated)"
    ),
    "calibration.camera_rotation_sd_deg": "the same, of its rotation (deg)",
    "calibration.focal_sd_pct": "the same, of the focal length (%)",
    "calibration.principal_point_sd_px": "the same, of the principal point, weakest direction (px)",
    "calibration.knife_mount_sd_mm": "the same, of the knife mount's position (mm)",
    "calibration.knife_mount_sd_deg": "the same, of its rotation (deg)",
    "calibration.object_in_camera_sd_mm": "the same, of the object's position in the camera, weakest direction (mm)",
    "calibration.object_in_camera_sd_deg": "the same, of its rotation (deg)",
    "calibration.camera_pose_nees": (
        "the camera pose's error against the truth normalised by its believed covariance (chi-square 6 dof)"
    ),
    "material.surface_height_sd_mm": (
        "the sd the object pose's covariance gives the top's height in the robot base (mm)"
    ),
    "material.note": "what the controller made of the material",
    "material.touch.status": "off, skipped: <why>, or N of M touches measured",
    "material.touch.touches": "per touch: offset_mm, sd_mm, node, peak_force_n, rms_n, readings",
    "material.ratio": "the sag ratio m/k the predictor used (s^2)",
    "material.ratio_sd": "its standard deviation (s^2)",
    "material.ratio_believed": "the believed material's ratio (s^2)",
    "material.ratio_true": "the plant's sag as a spring ratio (s^2), reporting only",
    "material.ratio_error_pct": "the used ratio against the plant's (%)",
    "material.surface_height_mm": "top surface height at the feature markers, as believed at the end (mm)",
    "material.surface_height_true_mm": "the same, true (mm)",
    "material.surface_height_error_mm": "the difference (mm)",
    "material.object_height_error_mm": "height error of the object pose (mm)",
    "timing.sim_time_s": "simulated time (s)",
    "timing.wall_time_s": "wall time of the loop (s)",
    "timing.realtime_factor": "simulated over wall time",
    "timing.frame_path": "where camera frames were rendered and processed (worker or inline)",
}


def flatten(m: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The leaves of a nested dictionary by dotted path."""
    out: dict[str, Any] = {}
    for k, v in m.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def metric_problem(path: str) -> str | None:
    """Why ``path`` names no metrics.json number (None if it does), with the nearest key."""
    from viscut.errors import did_you_mean

    if path in METRICS:
        return None
    tops = ", ".join(dict.fromkeys(k.split(".")[0] for k in METRICS))
    hint = did_you_mean(path, METRICS) or f" (its top-level keys: {tops})"
    return f"{path!r} is not a metrics.json key{hint}"


def _rms(x: Array) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def _max(x: Array) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.max(np.abs(x))) if x.size else float("nan")


def _mean(x: Array) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def budget_series(rec) -> dict[str, Array]:
    """The error budget per cut measurement (mm; :mod:`viscut.sim.budget`): the cut's depth
    error and deviation, the plan's, the tracking's (their differences), |X_R - X_R*|, and
    the blade's offset; NaN where the plan's pose is not known."""
    from viscut.plant.measure import kerf_offset

    o, s = rec.obj, rec.world.scenario
    n = len(o.cut_depth)
    dep = (np.asarray(o.cut_depth, dtype=float) - s.path.depth) * 1e3
    dev = np.asarray(o.cut_dev, dtype=float) * 1e3
    known = len(o.plan_depth) == n
    p_dep = (np.asarray(o.plan_depth, dtype=float) - s.path.depth) * 1e3 if known else np.full(n, np.nan)
    p_dev = np.asarray(o.plan_dev, dtype=float) * 1e3 if known else np.full(n, np.nan)
    k3 = np.asarray(o.track_3d, dtype=float) * 1e3 if known else np.full(n, np.nan)
    w = rec.world
    # the plant's spacing: the median of its tetrahedra's first edges
    X, tets = w.plant_mesh.node_rest, w.plant_mesh.tets
    spacing = float(np.median(np.linalg.norm(X[tets[:, 0]] - X[tets[:, 1]], axis=1))) if n and len(tets) else 0.0
    blade = kerf_offset(o.cut_material, o.cut_points, w.plant_mesh.top_z, spacing) * 1e3 if n else np.zeros(0)
    return {
        "s": np.asarray(o.cut_s, dtype=float) * 1e3,
        "depth": dep,
        "dev": dev,
        "plan_depth": p_dep,
        "plan_dev": p_dev,
        "track_depth": dep - p_dep,
        "track_dev": dev - p_dev,
        "knife_to_plan": k3,
        "blade": blade,
    }


def error_budget(rec) -> dict[str, Any]:
    """metrics.json's ``error_budget`` (see :data:`METRICS`)."""
    b = budget_series(rec)
    ok = np.isfinite(b["plan_depth"])

    def stats(x: Array, peak: bool = False) -> dict[str, float | None]:
        x = x[ok]
        out = {"mean": _num(_mean(x)), "rms": _num(_rms(x))}
        if peak:
            out["max"] = _num(_max(x))
        return out

    bl = b["blade"][np.isfinite(b["blade"])]
    return {
        "samples": int(ok.sum()),
        "plan": {"depth_mm": stats(b["plan_depth"]), "path_mm": stats(b["plan_dev"], True)},
        "tracking": {
            "depth_mm": stats(b["track_depth"]),
            "path_mm": stats(b["track_dev"], True),
            "knife_to_plan_mm": {"rms": _num(_rms(b["knife_to_plan"][ok])), "max": _num(_max(b["knife_to_plan"][ok]))},
        },
        "blade_offset_mm": {"mean": _num(_mean(bl)), "rms": _num(_rms(bl))},
    }


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)


def run_extent(rec, cut_length_mm: float) -> dict[str, Any]:
    """How far the run went: the last phase reached, when it ended against its schedule's end,
    when the cut was due (the controller's schedule, after any calibration motion and touches),
    and ``cut_short``: None for a whole run, else ``"duration"`` (``--duration``),
    ``"interrupted"`` (Ctrl-C), ``"stopped"`` (a safe stop or a refused calibration) or
    ``"failed"``."""
    ph = rec.phases
    ended = float(rec.sim_time)
    planned = float(ph.t_end) if ph is not None else None
    status = rec.status
    if status == "completed":
        whole = planned is None or ended >= planned - 0.5 / rec.world.scenario.rates.physics_hz
        short = None if whole else "duration"
    elif status == "stopped: interrupted":
        short = "interrupted"
    else:
        short = "stopped" if status.startswith("stopped") else "failed"
    return {
        "phase_reached": rec.phase[-1] if rec.phase else "calibrate",
        "ended_s": ended,
        "planned_end_s": planned,
        "cut_start_s": float(ph.t_plunge) if ph is not None else None,
        "cut_end_s": float(ph.t_cut) if ph is not None else None,
        "cut_short": short,
        "duration_s": rec.duration,
        "cut_made": bool(cut_length_mm > 0.0),
    }


def run_note(m: dict[str, Any]) -> str | None:
    """One sentence for a run cut short (None for a whole run): where it ended, and where the
    cut was due when the run ended before the cut was over."""
    r = m.get("run") or {}
    why = r.get("cut_short")
    if why is None:
        return None
    how = {
        "duration": f"by --duration {r['duration_s']:g} s" if r.get("duration_s") is not None else "early",
        "interrupted": "by an interrupt",
        "stopped": "by a stop",
        "failed": "by a failure",
    }[why]
    text = f"cut short {how} at {r['ended_s']:.2f} s, in the {r['phase_reached']} phase"
    if r.get("cut_start_s") is not None and r["phase_reached"] in ("calibrate", "approach", "plunge"):
        text += f": no cut (the cut was due at {r['cut_start_s']:.2f} s"
        text += f"; the whole run is {r['planned_end_s']:.2f} s)" if r.get("planned_end_s") else ")"
    elif r["phase_reached"] == "cut":
        text += f": the cut was not finished (it was due to end at {r['cut_end_s']:.2f} s)"
    return text


def _image_errors(rec) -> dict[str, Any]:
    """The knife markers' image errors while the visual controller runs (not during a
    calibration motion, which tracks joints and has no y_d)."""
    t = np.asarray(rec.t)
    e = np.asarray(rec.y) - np.asarray(rec.y_d) if rec.t else np.zeros((0, 6))
    servo = np.all(np.isfinite(e), axis=1) if len(e) else np.zeros(0, bool)
    t, e = t[servo], e[servo]
    t_end = float(t[-1]) if len(t) else 0.0
    last = t >= t_end - 2.0
    settled = t >= (t[0] if len(t) else 0.0) + SETTLE_S
    return {"rms": _num(_rms(e)), "rms_last_2s": _num(_rms(e[last])), "max_after_settle": _num(_max(e[settled]))}


def _vision(rec) -> dict[str, Any]:
    """How the markers were seen."""
    c = rec.controller
    fv = np.asarray(rec.frames.feat_vis)
    kv = np.asarray(rec.frames.knife_vis)
    return {
        "identity_swaps": int(rec.frames.swaps),
        "knife_found_fraction": float(kv.mean()) if kv.size else 0.0,
        "feature_found_fraction": float(fv.mean()) if fv.size else 0.0,
        "overlap_frames": int(c.shared.vision.hidden_frames),
        "small_marker_detector": bool(c.shared.vision.small_markers),
        "longest_blind_s": float(c.shared.vision.longest_blind),
        "pixel_sigma_px": _num(float(c.obs.pixel_sigma)) if hasattr(c, "obs") else None,
    }


def metrics(rec) -> dict[str, Any]:
    """The metrics.json dictionary of a :class:`~viscut.sim.loop.RunRecord`."""
    s = rec.world.scenario
    dep = (np.asarray(rec.obj.cut_depth) - s.path.depth) * 1e3
    dev = np.asarray(rec.obj.cut_dev) * 1e3
    if rec.obj.cut_material:
        mat = np.asarray(rec.obj.cut_material)[:, :2]
        length = float(np.sum(np.linalg.norm(np.diff(mat, axis=0), axis=1)) * 1e3)
    else:
        length = 0.0
    # the predictor does not follow the probing touches (the blade's face pressing the top
    # beside the markers): their frames do not count
    fe = np.asarray([e for e, tc in zip(rec.frames.feat_err, rec.frames.feat_touching) if not tc]) * 1e3
    # the frames captured while the knife cuts (the cut measurements' span)
    ct = rec.obj.cut_t
    fe_cut = (
        np.asarray([e for e, tv in zip(rec.frames.feat_err, rec.frames.t_vis) if ct and ct[0] <= tv <= ct[-1]]) * 1e3
    )
    c = rec.controller
    m = {
        "status": rec.status,
        "run": run_extent(rec, length),
        "seed": s.seed,
        "scenario_sha256": scenario_sha256(s),
        "image_error_px": _image_errors(rec),
        "cut": {
            "depth_error_mm": {"rms": _num(_rms(dep)), "max": _num(_max(dep)), "mean": _num(_mean(dep))},
            "path_deviation_mm": {"rms": _num(_rms(dev)), "max": _num(_max(dev)), "mean": _num(_mean(dev))},
            "length_mm": length,
        },
        "error_budget": error_budget(rec),
        "estimate": {
            "mode": s.estimator.mode,
            "theta_final": [float(x) for x in (rec.frames.theta[-1] if rec.frames.theta else c.est.theta)],
            "theta_nominal": [float(x) for x in c.theta_nominal],
            "ratio_final": float(c.shared.material.ratio),
            "ratio_nominal": float(c.ratio_nominal),
            "excitation_final": float(rec.frames.excitation[-1]) if rec.frames.excitation else 0.0,
            "clipped": int(c.est.clipped),
            "feature_prediction_error_mm": {
                "rms": _num(_rms(fe)),
                "cut_rms": _num(_rms(fe_cut)),
                "final": _num(float(np.mean(fe[-1]))) if len(fe) else None,
            },
        },
        "planner": {
            "compensate_deformation": bool(s.planner.compensate_deformation),
            "correction": s.planner.correction,
            "replans": int(c.planner.replans) if c.planner is not None else 0,
        },
        "vision": _vision(rec),
        "object": {
            "springs_cut": int(rec.obj.springs_cut),
            "solves_unconverged": int(rec.obj.solve_unconverged),
            "mean_iterations": float(np.mean(rec.obj.solve_iters)) if rec.obj.solve_iters else 0.0,
        },
        "calibration": rec.calibration,
        "material": rec.material,
        "warnings": [],
        "timing": {
            "sim_time_s": float(rec.sim_time),
            "wall_time_s": float(rec.wall_time),
            "realtime_factor": float(rec.sim_time / rec.wall_time) if rec.wall_time > 0 else 0.0,
            "frame_path": rec.frame_path,
        },
    }
    m["warnings"] = run_warnings(m, s)
    return m


#: mm: a completed run whose cut, or whose model's markers against the camera's, are off by
#: more than this (RMS) is reported as degraded (the default cuts at 0.1-0.3 mm)
DEGRADED_MM = 0.5


def run_warnings(m: dict[str, Any], s) -> list[str]:
    """What made a run degraded though it completed: touches that resolved nothing, a material
    left at its belief when it was to be measured, errors far above the method's."""
    out: list[str] = []
    mat = m.get("material") or {}
    touch = mat.get("touch") or {}
    status = str(touch.get("status", ""))
    reports = touch.get("touches") if isinstance(touch.get("touches"), list) else []
    if reports and "touches measured" in status and not status.startswith(f"{len(reports)} of"):
        why = sorted({str(r.get("status")) for r in reports if r.get("status") != "measured"})
        out.append(f"touches: {status} ({'; '.join(why)}): the surface's height and the sag were not all measured")
    note = str(mat.get("note", ""))
    online = s.calibration.mode == "online"
    if online and s.estimator.mode in ("rls", "gradient", "gradient_paper") and note.startswith("believed material"):
        out.append(f"material: {note}")
    cut = m.get("cut") or {}
    for key, what in (("depth_error_mm", "depth"), ("path_deviation_mm", "path")):
        rms = (cut.get(key) or {}).get("rms")
        if rms is not None and rms > DEGRADED_MM:
            out.append(f"cut: {what} error {rms:.2f} mm RMS, above {DEGRADED_MM:g} mm")
    fe = ((m.get("estimate") or {}).get("feature_prediction_error_mm") or {}).get("rms")
    if fe is not None and fe > DEGRADED_MM:
        out.append(
            f"model: the predictor's feature markers are {fe:.2f} mm RMS off where they are (its material or "
            "its surface is off)"
        )
    return out


def setup_failure_metrics(scen, reason: str) -> dict[str, Any]:
    """The metrics.json of a run whose setup failed (the plant's object or the controller
    could not be built): nothing was simulated, so it holds only ``status`` (``"failed:
    <reason>"``), ``seed``, ``scenario_sha256`` and a zero ``timing``; no result key is
    present to be mistaken for a measurement."""
    return {
        "status": f"failed: {reason}",
        "seed": scen.seed,
        "scenario_sha256": scenario_sha256(scen),
        "timing": {"sim_time_s": 0.0, "wall_time_s": 0.0, "realtime_factor": 0.0, "frame_path": None},
    }


def write_metrics(m: dict[str, Any], path: Path) -> None:
    Path(path).write_text(json.dumps(m, indent=2) + "\n", encoding="utf-8")


def _ffill(t_src: Array, v_src: Array, t: Array) -> Array:
    """Value of the last sample at or before each t (NaN before the first)."""
    v_src = np.asarray(v_src, dtype=float)
    if len(t_src) == 0:
        return np.full((len(t),) + v_src.shape[1:], np.nan)
    idx = np.searchsorted(np.asarray(t_src), t, side="right") - 1
    out = v_src[np.clip(idx, 0, None)].astype(float)
    out[idx < 0] = np.nan
    return out


def write_timeseries(rec, path: Path) -> None:
    """timeseries.csv at the control rate: time, phase, y, y_d and error per knife marker
    coordinate; estimator (theta, ratio, excitation), feature prediction error and the blade
    force held from their own rates; cut depth and deviation (NaN outside the cut phase);
    whether the commanded torque was clipped at the URDF limits."""
    t = np.asarray(rec.t)
    y = np.asarray(rec.y)
    yd = np.asarray(rec.y_d)
    names = [f"{a}{i}" for i in range(1, 4) for a in ("u", "v")]
    th = _ffill(rec.frames.t_vis, np.asarray(rec.frames.theta).reshape(-1, 2), t)
    ra = _ffill(rec.frames.t_vis, np.asarray(rec.frames.ratio), t)
    ex = _ffill(rec.frames.t_vis, np.asarray(rec.frames.excitation), t)
    fe = _ffill(rec.frames.t_vis, np.asarray([np.mean(f) for f in rec.frames.feat_err]), t)
    fo = _ffill(rec.obj.t_obj, np.asarray(rec.obj.force).reshape(-1, 3), t)
    dep = _ffill(rec.obj.cut_t, np.asarray(rec.obj.cut_depth), t)
    dev = _ffill(rec.obj.cut_t, np.asarray(rec.obj.cut_dev), t)
    incut = np.array([p == "cut" for p in rec.phase], dtype=bool)
    dep[~incut] = np.nan
    dev[~incut] = np.nan
    header = (
        ["t", "phase"]
        + [f"y_{n}" for n in names]
        + [f"yd_{n}" for n in names]
        + [f"err_{n}" for n in names]
        + [
            "theta1",
            "theta2",
            "ratio",
            "excitation",
            "feature_err_m",
            "force_x",
            "force_y",
            "force_z",
            "cut_depth_m",
            "cut_deviation_m",
            "torque_saturated",
        ]
    )
    n = len(t)
    err = y - yd if n else np.zeros((0, 6))

    def fixed(col) -> list[str]:
        return [f"{v:.4f}" for v in col.tolist()]

    def general(col) -> list[str]:
        return [f"{v:.6g}" for v in col.tolist()]

    # column by column (a row's csv.writer call per control step took most of the file's time)
    cols: list[list[str]] = [fixed(t), [str(p) for p in rec.phase[:n]]]
    cols += [fixed(a[:, j]) for a in (y, yd, err) for j in range(6)] if n else [[] for _ in range(18)]
    cols += [general(c) for c in (th[:, 0], th[:, 1], ra, ex, fe, fo[:, 0], fo[:, 1], fo[:, 2], dep, dev)]
    cols.append([str(int(v)) for v in rec.tau_sat[:n]])
    with open(path, "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh).writerow(header)
        fh.writelines(",".join(r) + "\r\n" for r in zip(*cols))


def save_figure_to(fig, path: Path) -> Path:
    """Lay out, save (PNG, 110 dpi) and close a matplotlib figure; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


class _PlotsAside:
    """The first plots of :data:`_PLOTTERS` drawn in a forked process while this one goes on
    (the time series written, the other plots drawn): the run's files take the longer of the
    two, not their sum. Where fork is not available, nothing is forked and :meth:`wait` draws
    them here."""

    def __init__(self, rec, out: Path, n: int):
        import multiprocessing as mp
        import sys

        self.rec, self.out, self.n = rec, Path(out), n
        self.proc: Any = None
        if sys.platform != "linux" or "fork" not in mp.get_all_start_methods():
            return
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=self._draw, args=(child,), daemon=True, name="viscut-plots")
        self.proc.start()
        child.close()

    def _draw(self, conn) -> None:
        try:
            write_plots(self.rec, self.out, _PLOTTERS[: self.n])
            conn.send(None)
        except BaseException as e:
            conn.send(str(e) if isinstance(e, RuntimeError) else f"{type(e).__name__}: {e}")

    def wait(self) -> None:
        """Until the forked plots are drawn; raises RuntimeError with the child's error."""
        if self.proc is None:
            write_plots(self.rec, self.out, _PLOTTERS[: self.n])
            return
        try:
            err = self.conn.recv()
        except EOFError:
            err = f"the plotting process ended with exit code {self.proc.exitcode}"
        self.proc.join()
        if err is not None:
            raise RuntimeError(err)


def write_run_files(rec, m: dict[str, Any], out: Path, plots: bool = True) -> None:
    """A run folder's metrics.json, timeseries.csv and (``plots``) its plots. A run that ended
    early may not have what every plot needs: the plots that can be drawn are, and the console
    says which could not; a completed run's plot failure is an error. The first three plots
    are drawn in a process of their own meanwhile (:class:`_PlotsAside`)."""
    aside = _PlotsAside(rec, out, 3) if plots else None
    write_metrics(m, out / "metrics.json")
    write_timeseries(rec, out / "timeseries.csv")
    if aside is None:
        return
    failed = []
    for draw in (lambda: write_plots(rec, out, _PLOTTERS[aside.n :]), aside.wait):
        try:
            draw()
        except RuntimeError as exc:
            failed.append(str(exc))
    if failed:
        if m["status"] == "completed":
            raise RuntimeError("; ".join(failed))
        import sys

        print(f"  (plots not all drawn: {'; '.join(failed)})", file=sys.stderr)


def _shade(ax, ph) -> None:
    """The calibration motion, the plunge and the withdrawal shaded grey."""
    for a, b, lab in (
        (0, ph.start, "calibrate"),
        (ph.start, ph.t_approach, "approach"),
        (ph.t_approach, ph.t_plunge, "plunge"),
        (ph.t_plunge, ph.t_cut, "cut"),
        (ph.t_cut, ph.t_end, "withdraw"),
    ):
        if lab in ("calibrate", "plunge", "withdraw") and b > a:
            ax.axvspan(a, b, color="0.92", zorder=0)


_COLS = ["tab:red", "tab:green", "tab:blue"]


def _knife_images(rec) -> tuple[Array, Array]:
    """The knife markers' true and desired image positions (k, 6); (0, 6) for a run stopped
    before its first step."""
    return np.asarray(rec.y, dtype=float).reshape(-1, 6), np.asarray(rec.y_d, dtype=float).reshape(-1, 6)


def _plot_image_errors(plt, rec):
    """Fig. 7 of the paper: the image errors over time."""
    t = np.asarray(rec.t)
    y, yd = _knife_images(rec)
    e = y - yd
    fig, axs = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for i in range(3):
        axs[0].plot(t, e[:, 2 * i], color=_COLS[i], lw=0.8, label=f"marker {i + 1}")
        axs[1].plot(t, e[:, 2 * i + 1], color=_COLS[i], lw=0.8, label=f"marker {i + 1}")
    for ax, lab in zip(axs, ("u", "v")):
        _shade(ax, rec.phases)
        ax.set_ylabel(f"error in {lab} (px)")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8)
    axs[1].set_xlabel("time (s)")
    fig.suptitle("Image tracking errors of the knife markers (y - y_d; grey: calibration motion, plunge, withdraw)")
    return fig


def _plot_image_trajectories(plt, rec):
    """Fig. 8 of the paper: desired and actual image trajectories."""
    w = rec.world
    y, yd = _knife_images(rec)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    for i in range(3):
        ax.plot(yd[:, 2 * i], yd[:, 2 * i + 1], "--", color=_COLS[i], lw=1.5, label=f"desired {i + 1}")
        ax.plot(y[:, 2 * i], y[:, 2 * i + 1], "-", color=_COLS[i], lw=0.8, alpha=0.8, label=f"actual {i + 1}")
    ax.set_xlim(0, w.camera.width)
    ax.set_ylim(w.camera.height, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.legend(fontsize=7, ncol=3, loc="lower center")
    ax.set_title("Desired and actual image trajectories of the knife markers")
    ax.grid(alpha=0.3)
    return fig


def _plot_parameters(plt, rec):
    """The estimator's theta (eq. 11) and the ratio the predictor used."""
    c = rec.controller
    tv = np.asarray(rec.frames.t_vis)
    th = np.asarray(rec.frames.theta).reshape(-1, 2)
    fig, axs = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    for k, name in enumerate(("theta1 = alpha k (-)", "theta2 = alpha m (s^2)")):
        axs[k].plot(tv, th[:, k], color="tab:blue", label="estimate (eq. 11)")
        axs[k].axhline(c.theta_nominal[k], color="k", ls="--", lw=1, label="nominal")
        axs[k].set_ylabel(name)
        axs[k].grid(alpha=0.3)
        axs[k].legend(fontsize=8)
    axs[2].plot(tv, np.asarray(rec.frames.ratio), color="tab:orange", label="ratio used by the predictor")
    axs[2].axhline(c.ratio_nominal, color="k", ls="--", lw=1, label="nominal")
    axs[2].set_ylabel("theta2/theta1 (s^2)")
    axs[2].set_xlabel("time (s)")
    axs[2].grid(alpha=0.3)
    axs[2].legend(fontsize=8)
    fig.suptitle(f"Parameter estimates (mode {rec.world.scenario.estimator.mode})")
    return fig


def _plot_cut(plt, rec):
    """The cut in material coordinates: its path from above; its depth and its deviation from
    the path along the path, each beside the plan's (the error budget, :mod:`viscut.sim.budget`)."""
    w = rec.world
    s = w.scenario
    fig, axs = plt.subplots(3, 1, figsize=(8, 9))
    P = w.path_dense * 1e3
    axs[0].plot(P[:, 0], P[:, 1], "k--", lw=1.2, label="desired path")
    if rec.obj.cut_material:
        mat = np.asarray(rec.obj.cut_material) * 1e3
        axs[0].plot(mat[:, 0], mat[:, 1], color="tab:red", lw=1.5, label="achieved cut (X_R in material)")
    fr = w.feat_rest * 1e3
    axs[0].plot(fr[:, 0], fr[:, 1], "o", color="tab:red", mfc="none", label="feature markers")
    hx, hy = s.object.size[0] * 500, s.object.size[1] * 500
    axs[0].plot([-hx, hx, hx, -hx, -hx], [-hy, -hy, hy, hy, -hy], color="0.6", lw=1)
    axs[0].set_aspect("equal")
    axs[0].set_xlabel("x (mm, material)")
    axs[0].set_ylabel("y (mm)")
    axs[0].legend(fontsize=8, loc="upper right")
    axs[0].set_title("Top view in material coordinates")
    b = budget_series(rec)
    if len(b["s"]):
        d0 = s.path.depth * 1e3
        axs[1].plot(b["s"], b["depth"] + d0, color="tab:red", label="achieved (X_R)")
        axs[1].plot(b["s"], b["plan_depth"] + d0, color="tab:blue", lw=1.0, label="the plan (X_R*)")
        axs[2].plot(b["s"], b["dev"], color="tab:red", label="achieved: plan + tracking")
        axs[2].plot(b["s"], b["plan_dev"], color="tab:blue", lw=1.0, label="the plan's")
        axs[2].plot(b["s"], b["track_dev"], color="tab:green", lw=1.0, label="the tracking's")
    axs[1].axhline(s.path.depth * 1e3, color="k", ls="--", label="desired")
    axs[1].set_ylabel("cutting depth (mm)")
    axs[1].invert_yaxis()
    axs[2].axhline(0.0, color="k", ls="--", lw=0.8)
    axs[2].set_ylabel("deviation from the path (mm, left +)")
    axs[2].set_xlabel("arc length along the path (mm)")
    for ax in axs[1:]:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # nothing labelled when no cut was measured
            ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _plot_deformation(plt, rec):
    """The feature markers' displacement from rest: predicted against true."""
    tv = np.asarray(rec.frames.t_vis)
    td = np.asarray(rec.frames.feat_true_disp) * 1e3
    pd = np.asarray(rec.frames.feat_pred_disp) * 1e3
    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    n = td.shape[1] if td.ndim == 3 else 0
    cmap = plt.get_cmap("viridis")
    for k, ax in enumerate(axs):
        for i in range(n):
            col = cmap(i / max(n - 1, 1))
            ax.plot(tv, td[:, i, k], color=col, lw=1.2, label=f"true {i + 1}" if k == 0 else None)
            ax.plot(tv, pd[:, i, k], "--", color=col, lw=1.0)
        ax.set_ylabel(f"{'xyz'[k]} displacement (mm)")
        ax.grid(alpha=0.3)
    if n:  # no frame delivered (a run that ended at once): nothing to label
        axs[0].legend(fontsize=7, ncol=4, title="solid: true, dashed: predicted", title_fontsize=7)
    axs[2].set_xlabel("time (s)")
    fig.suptitle("Feature marker displacement from the rest shape: predicted vs true")
    return fig


#: each plot's file and the function that draws it
_PLOTTERS = (
    ("image_errors.png", _plot_image_errors),
    ("image_trajectories.png", _plot_image_trajectories),
    ("parameters.png", _plot_parameters),
    ("cut.png", _plot_cut),
    ("deformation.png", _plot_deformation),
)


def write_plots(rec, out: Path, which: tuple | None = None) -> list[Path]:
    """The five PNG plots (see :data:`PLOTS`; ``which``: some of :data:`_PLOTTERS`); returns
    their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    done, failed = [], []
    for name, plot in _PLOTTERS if which is None else which:
        try:  # each plot drawn if it can be, whatever the others do
            done.append(save_figure_to(plot(plt, rec), out / name))
        except Exception as e:
            plt.close("all")
            failed.append(f"{name}: {type(e).__name__}: {e}")
    if failed:
        raise RuntimeError("; ".join(failed))
    return done


class VideoWriter:
    """camera.mp4 (H.264 through imageio-ffmpeg) with overlays; camera.gif if no encoder.

    Overlays: desired knife-marker positions (blue circles, as in the paper's video), detected
    markers (small crosses), the controller's predicted path (thin cyan polyline)."""

    def __init__(self, path: Path, fps: float, raw: bool = False):
        import imageio.v2 as iio

        self.path = Path(path)
        self.fps = fps
        self.raw = raw  # the camera's view as it is, without the overlays (for viscut track)
        self._frames_gif: list = []
        self._w: Any = None
        try:
            self._w = iio.get_writer(str(self.path), fps=fps, codec="libx264", macro_block_size=1, quality=7)
        except Exception:  # no ffmpeg: keep frames for a GIF
            self._w = None
            self.path = self.path.with_suffix(".gif")
            self._frames_gif = []
        self.count = 0

    def __call__(self, t, img, y_d, knife_uv, feat_uv, path_uv) -> None:
        import cv2

        f = img.copy()
        if self.raw:
            self._append(f)
            return
        pts = np.asarray(path_uv)
        ok = np.all(np.isfinite(pts), axis=1)
        if ok.sum() >= 2:
            cv2.polylines(f, [np.round(pts[ok] * 16).astype(np.int32)], False, (255, 255, 0), 1, cv2.LINE_AA, 4)
        for u, v in np.asarray(y_d).reshape(3, 2):
            if not (np.isfinite(u) and np.isfinite(v)):  # calibration motion: no desired image
                continue
            cv2.circle(f, (int(round(u * 16)), int(round(v * 16))), 9 * 16, (255, 60, 0), 2, cv2.LINE_AA, 4)
        for uv in list(np.asarray(knife_uv)) + list(np.asarray(feat_uv)):
            if np.all(np.isfinite(uv)):
                c = (int(round(uv[0])), int(round(uv[1])))
                cv2.drawMarker(f, c, (255, 255, 255), cv2.MARKER_CROSS, 7, 1)
        cv2.putText(f, f"t = {t:5.2f} s", (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        self._append(f)

    def _append(self, bgr) -> None:
        rgb = bgr[:, :, ::-1]
        if self._w is not None:
            self._w.append_data(rgb)
        else:
            self._frames_gif.append(rgb[::2, ::2].copy())
        self.count += 1

    def close(self) -> Path:
        if self._w is not None:
            self._w.close()
        else:
            import imageio.v2 as iio

            iio.mimsave(str(self.path), self._frames_gif, duration=1.0 / self.fps)
        return self.path


def summary_table(m: dict[str, Any]) -> str:
    """A short text table of the key metrics."""

    def f(v, nd=3):
        return "n/a" if v is None else f"{v:.{nd}f}"

    rows = [
        ("status", m["status"]),
        ("run", run_note(m) or "whole run"),
        ("image error rms, last 2 s (px)", f(m["image_error_px"]["rms_last_2s"])),
        (
            "cut depth error rms / max (mm)",
            f"{f(m['cut']['depth_error_mm']['rms'])} / {f(m['cut']['depth_error_mm']['max'])}",
        ),
        (
            "path deviation rms / max (mm)",
            f"{f(m['cut']['path_deviation_mm']['rms'])} / {f(m['cut']['path_deviation_mm']['max'])}",
        ),
        ("cut length (mm)", f(m["cut"]["length_mm"], 1)),
        ("feature prediction error rms (mm)", f(m["estimate"]["feature_prediction_error_mm"]["rms"])),
        (
            "ratio theta2/theta1 used / believed",
            f"{m['estimate']['ratio_final']:.3e} / {m['estimate']['ratio_nominal']:.3e}",
        ),
        ("sag ratio vs the plant's (%)", f(m.get("material", {}).get("ratio_error_pct"), 1)),
        ("top surface height error (mm)", f(m.get("material", {}).get("surface_height_error_mm"))),
        ("identity swaps", str(m["vision"]["identity_swaps"])),
        ("realtime factor", f(m["timing"]["realtime_factor"], 2)),
    ]
    wd = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a:<{wd}}  {b}" for a, b in rows)
