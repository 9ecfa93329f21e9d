"""The multi-rate closed loop in lockstep, and its records.

Rates (scenario ``rates``): physics (arm forward dynamics, default 1 kHz), control (default 1
kHz, at most the physics rate), object (the plant's sponge solved to equilibrium with the
knife's contact and cuts, default 100 Hz: the knife moves at most ~2.5 cm/s here, so 0.25 mm
between solves, a third of the blade's contact radius; the object's reaction on the blade is
held between solves), vision (camera frames, default 30 Hz; the ``paper`` preset has the
paper's 0.125 s). Every rate's events fall on physics steps.

The plant (arm, object, camera, encoders) and the controller side meet only through images
and encoder readings (:class:`~viscut.controller.side.ControllerSide`). Everything the
metrics need from the plant's truth is recorded by the loop, never given to the controller.
"""

from __future__ import annotations

import gc
import sys
import time
from collections import deque
from dataclasses import dataclass, field


import numpy as np
from numpy.typing import NDArray

from viscut.camera import project
from viscut.controller.calib import _T_rvec, pose_error, rvec_T
from viscut.controller.plan import Phases
from viscut.controller.predict import DeformationPredictor
from viscut.controller.side import ControllerSide, FrameReport
from viscut.console import progress_bar
from viscut.errors import RunFailed, interrupt, one_line
from viscut.plant.arm import ArmStopped
from viscut.scenario import Scenario, command_rate
from viscut.sim.frame_path import FramePathFailed, make_frame_path
from viscut.sim.plant_side import Capture, ObjectRecord, SimPlant
from viscut.sim.world import World, build_world

Array = NDArray[np.float64]

__all__ = ["RunRecord", "simulate", "true_knife_image", "CPU_PARTS"]

#: The parts of the loop whose CPU time a run records (``viscut bench loop --json``).
CPU_PARTS = ("controller_control", "controller_frame", "plant_object", "plant_render", "plant_arm", "measure")
cpu = time.process_time


@dataclass
class FrameRecord:
    """What the runs record per delivered camera frame: the controller's estimates after it
    against the truth at its capture."""

    t_vis: list = field(default_factory=list)  # capture times (s)
    theta: list = field(default_factory=list)  # (2,) the estimator's theta (eq. 11)
    excitation: list = field(default_factory=list)
    feat_err: list = field(default_factory=list)  # (l,) |predicted - true| (m)
    feat_touching: list = field(default_factory=list)  # the frame was captured during the touches
    feat_true_disp: list = field(default_factory=list)  # (l, 3) true displacement from rest
    feat_pred_disp: list = field(default_factory=list)
    feat_vis: list = field(default_factory=list)
    knife_vis: list = field(default_factory=list)
    ratio: list = field(default_factory=list)  # the sag ratio the predictor used (s^2)
    swaps: int = 0  # identity swaps against the true image positions


@dataclass
class RunRecord:
    """Everything a run recorded. Arrays are per control step unless named otherwise; the
    object's per object update (``obj``, :class:`~viscut.sim.plant_side.ObjectRecord`), the
    frames' per delivered frame (``frames``, :class:`FrameRecord`)."""

    world: World
    status: str = "completed"
    t: list = field(default_factory=list)
    phase: list = field(default_factory=list)
    #: true image positions of the knife markers (6,) per control step, from ``q`` after the run
    y: list = field(default_factory=list)
    q: list = field(default_factory=list)  # the plant's joint angles at each control step (truth)
    y_d: list = field(default_factory=list)
    tau_sat: list = field(default_factory=list)
    obj: ObjectRecord = field(default_factory=ObjectRecord)
    frames: FrameRecord = field(default_factory=FrameRecord)
    wall_time: float = 0.0
    sim_time: float = 0.0
    controller: ControllerSide | None = None
    phases: Phases | None = None  # the controller's schedule (after any calibration motion)
    calibration: dict = field(default_factory=dict)  # the controller's estimates against the truth
    material: dict = field(default_factory=dict)  # the controller's material and surface against the truth
    feat_rest_true: Array | None = None  # (l, 3) the plant's feature markers settled at rest (F_o)
    #: CPU seconds spent in each part of the loop (process time; BLAS is one thread)
    cpu: dict = field(default_factory=lambda: dict.fromkeys(CPU_PARTS, 0.0))
    control_step_s: list = field(default_factory=list)  # wall time of each controller step
    frame_wait_s: float = 0.0  # wall s the loop waited for the frame-path worker's results
    frame_path: str = "inline"  # where the frames were rendered and processed (``simulate``)
    duration: float | None = None  # the run was asked to stop after this many seconds (``--duration``)


def _progress(t: float, T: float, wall: float, phase: str) -> None:
    progress_bar(t / T, f"{t:5.2f}/{T:.2f} s sim, {wall:5.1f} s wall, {phase:<9}")


def _chain_has(e: BaseException, kind: type) -> bool:
    """Whether ``e`` or an exception in its cause/context chain is a ``kind`` (numba re-raises
    a KeyboardInterrupt that arrived inside a kernel as a SystemError with it as context)."""
    seen = set()
    x: BaseException | None = e
    while x is not None and id(x) not in seen:
        if isinstance(x, kind):
            return True
        seen.add(id(x))
        x = x.__cause__ or x.__context__
    return False


def simulate(
    s: Scenario,
    progress: bool = False,
    keep_frames: int = 0,
    duration: float | None = None,
    frame_sink=None,
    record_sink=None,
    frame_path: str = "auto",
) -> RunRecord:
    """Run scenario ``s`` to the end (or ``duration`` s); Ctrl-C stops cleanly.

    ``frame_path``: where each camera frame is rendered and processed
    (:mod:`viscut.sim.frame_path`): ``"worker"``, a second process from the capture on, in
    parallel with the loop; ``"inline"``, in this process; ``"auto"`` (default), a worker
    on Linux with two or more CPUs available, unless the images go to a ``frame_sink`` (a
    video's encoder takes the second core) or a ``record_sink``. Both give the same records.

    ``record_sink(t, image, q)``: every raw camera frame with the encoder reading at capture
    (a recording, :class:`~viscut.recording.RecordingWriter`).

    ``keep_frames``: pass every n-th camera frame to ``frame_sink(t, image, y_d, knife_uv,
    feat_uv, path_uv)`` (e.g. the video writer of :mod:`viscut.report`); 0 none.
    """
    return _Lockstep(s, keep_frames, duration, frame_sink, record_sink, frame_path).run(progress)


class _Lockstep:
    """One lockstep run: the plant, the controller and the frame path, stepped together."""

    def __init__(self, s: Scenario, keep_frames: int, duration: float | None, frame_sink, record_sink, frame_path: str):
        self.w = w = build_world(s)
        self.plant = SimPlant(w, np.random.default_rng(s.seed))
        self.rec = RunRecord(w, duration=duration)
        self.duration = duration
        self.frame_sink, self.record_sink = frame_sink, record_sink
        self.keep_frames = keep_frames if frame_sink is not None else 0
        r = s.rates
        self.dt = dt = self.plant.dt
        self.n_ctl = max(int(round(r.physics_hz / command_rate(s))), 1)
        self.n_obj = max(int(round(r.physics_hz / r.object_hz)), 1)
        self.n_vis = max(int(round(r.physics_hz / r.vision_hz)), 1)
        self.n_lat = int(round(r.vision_latency / dt))  # capture to results, in physics steps
        try:
            self.ctrl = ControllerSide(w.controller_setup, dt * self.n_ctl)
        except Exception as e:
            raise RunFailed(f"setting up the controller: {type(e).__name__}: {one_line(e)}") from e
        self.rec.controller = self.ctrl
        self.frames = make_frame_path(
            frame_path, self.ctrl, w, s.noise.blur, recording=record_sink is not None, video=self.keep_frames > 0
        )
        self.rec.frame_path = self.frames.name
        self.pending: deque = deque()  # frames captured, not yet delivered: (step due, capture)
        self.n_captured = 0

    def t_end(self) -> float:
        """The schedule is the controller's (a calibration motion may put the approach off); the
        loop runs until it is over, or for ``duration`` s."""
        t_end = self.ctrl.t_end
        return t_end if self.duration is None else min(self.duration, t_end)

    def capture(self, k: int, q_enc: Array, qd_enc: Array) -> None:
        """A camera frame at step k: rendered now (inline) or from now on in the worker, with
        the frame's work; it reaches the controller ``vision_latency`` after its capture, with
        its capture time and the encoders at capture, and its truth stays here, for the
        records."""
        rec, dt = self.rec, self.dt
        t = k * dt
        c0 = cpu()
        cap = self.plant.capture(t, q_enc, qd_enc)
        overlay = self.keep_frames > 0 and self.n_captured % self.keep_frames == 0
        img = self.frames.capture(
            t, (k + self.n_lat) * dt, cap.scene, cap.bank, cap.offset, cap.q, cap.qd, overlay, cap.force
        )
        rec.cpu["plant_render"] += cpu() - c0
        self.n_captured += 1
        if self.record_sink is not None:
            self.record_sink(t, img, cap.q)
        self.pending.append((k + self.n_lat, cap))

    def deliver(self, k: int) -> None:
        """The frames due at step k, processed (or taken from the worker) and recorded."""
        rec = self.rec
        while self.pending and self.pending[0][0] <= k:
            cap = self.pending.popleft()[1]
            fr = self.frames.deliver()
            rec.cpu["plant_render"] += fr.cpu_render  # the worker's (inline: counted at the capture)
            rec.cpu["controller_frame"] += fr.cpu_frame
            rec.frame_wait_s += fr.wait
            record_frame(rec, self.w, cap, fr.report)
            if fr.overlay is not None:
                r = fr.report
                self.frame_sink(cap.t, fr.image, fr.overlay[0], r.knife_uv, r.feat_uv, fr.overlay[1])

    def control(self, t: float, q_enc: Array, qd_enc: Array) -> None:
        """One control period: the controller's command to the arm, and the records."""
        rec, ctrl = self.rec, self.ctrl
        c0, w0 = cpu(), time.perf_counter()
        out, y_d = ctrl.control(t, q_enc, qd_enc)
        rec.control_step_s.append(time.perf_counter() - w0)
        rec.cpu["controller_control"] += cpu() - c0
        self.plant.command(out.command(self.plant.arm.kind))
        rec.t.append(t)
        rec.phase.append(ctrl.phase(t))  # after this step's frame (the first frame sets the schedule)
        rec.q.append(self.plant.sim.q.copy())  # y from these after the run (true_knife_image)
        rec.y_d.append(y_d.copy())
        rec.tau_sat.append(out.saturated)

    def step(self, k: int) -> bool:
        """Physics step k with the rates' events on it; False once the controller stopped."""
        plant, ctrl, rec = self.plant, self.ctrl, self.rec
        t = k * self.dt
        if k % self.n_obj == 0:
            plant.update_and_record(t, rec.obj, ctrl.phase(t) == "cut", rec.y_d[-1] if rec.y_d else None)
        q_enc, qd_enc = plant.read_encoders()
        if k % self.n_vis == 0:
            self.capture(k, q_enc, qd_enc)
        self.deliver(k)
        if k % self.n_ctl == 0:
            self.control(t, q_enc, qd_enc)
        if ctrl.stop_reason is not None:  # calibration did not converge, or a safe stop is done
            rec.status = f"stopped: {ctrl.stop_reason}"
            return False
        c0 = cpu()
        plant.step_arm()
        rec.cpu["plant_arm"] += cpu() - c0
        return True

    def run(self, progress: bool) -> RunRecord:
        """To the end of the schedule (or ``duration``), a stop, a failure or Ctrl-C; what was
        recorded is kept in every case."""
        rec, ctrl, dt = self.rec, self.ctrl, self.dt
        tty = progress and sys.stderr.isatty()
        log = progress and not tty  # no terminal: a line per phase, not a redrawn bar
        last_prog = -1.0
        last_phase = ""
        k = 0
        self.plant.load_kernels()
        # everything built so far lives for the whole run: moved out of the garbage collector's
        # generations, a full collection no longer walks it (one takes 15-30 ms, inside a control
        # step); a real-time host does the same before it starts its control thread
        gc.collect()
        gc.freeze()
        wall0 = time.perf_counter()
        stop = interrupt
        with stop.installed():
            try:
                rec.feat_rest_true = self.plant.settle_rest()
                # the run's wall time (``wall_time``, the realtime factor) starts after the setup
                wall0 = time.perf_counter()
                while k < int(round(self.t_end() / dt)):
                    if stop.requested:  # Ctrl-C, taken here between two steps
                        raise KeyboardInterrupt
                    if not self.step(k):
                        break
                    t = k * dt
                    if tty and t - last_prog >= 0.25:
                        _progress(t, self.t_end(), time.perf_counter() - wall0, ctrl.phase(t))
                        last_prog = t
                    elif log and k % self.n_ctl == 0 and rec.phase and rec.phase[-1] != last_phase:
                        last_phase = rec.phase[-1]
                        sys.stderr.write(f"  t = {t:6.2f} s: {last_phase}\n")
                    k += 1
                rec.sim_time = k * dt
            except Exception as e:  # the run ends, keeping what it recorded
                rec.status = self._failure(e, stop.requested, k * dt)
                rec.sim_time = rec.t[-1] if rec.t else 0.0
            except KeyboardInterrupt:
                rec.status = "stopped: interrupted"
                rec.sim_time = rec.t[-1] if rec.t else 0.0
            finally:
                self.frames.close()
        rec.wall_time = time.perf_counter() - wall0
        rec.cpu["plant_object"], rec.cpu["measure"] = rec.obj.cpu_object, rec.obj.cpu_measure
        gc.unfreeze()
        finish_record(rec, ctrl)
        if tty:
            _progress(rec.sim_time, self.t_end(), rec.wall_time, rec.phase[-1] if rec.phase else "calibrate")
            sys.stderr.write("\n")
        return rec

    @staticmethod
    def _failure(e: Exception, interrupted: bool, t: float) -> str:
        """The status of a run that an exception ended."""
        if isinstance(e, ArmStopped):
            return f"stopped: {e}"
        if interrupted or _chain_has(e, KeyboardInterrupt):  # a second Ctrl-C inside a kernel
            return "stopped: interrupted"
        name = e.name if isinstance(e, FramePathFailed) else type(e).__name__
        return f"failed: {name}: {one_line(e)} at t = {t:.3f} s"


def record_frame(rec: RunRecord, w: World, cap: Capture, rep_f: FrameReport) -> None:
    """What a delivered frame adds to the records: the controller's estimates after it
    (``rep_f``), against the truth at the frame's capture (``cap``)."""
    t_c, feat_true = cap.t, cap.feat_true
    fr = rec.frames
    fr.t_vis.append(t_c)
    fr.theta.append(rep_f.theta)
    fr.excitation.append(rep_f.excitation)
    fr.feat_err.append(np.linalg.norm(rep_f.feat_pred - feat_true, axis=1))
    win = rep_f.touch_window
    fr.feat_touching.append(win is not None and win[0] <= t_c <= win[1])
    fr.feat_true_disp.append(feat_true - w.feat_rest)
    fr.feat_pred_disp.append(rep_f.feat_pred - w.feat_rest)
    fr.feat_vis.append(rep_f.feat_vis.copy())
    fr.knife_vis.append(rep_f.knife_vis.copy())
    fr.swaps += _swaps(rep_f.knife_uv, rep_f.knife_vis, cap.ytrue_knife) + _swaps(
        rep_f.feat_uv, rep_f.feat_vis, cap.ytrue_feat
    )
    fr.ratio.append(rep_f.ratio)


def finish_record(rec: RunRecord, ctrl: ControllerSide) -> None:
    """After the run: the true knife images, the controller's schedule, and its calibration and
    material against the truth."""
    w = rec.world
    rec.y = list(true_knife_image(w, rec.q))
    rec.phases = ctrl.phases
    try:
        rec.calibration = calibration_errors(w, ctrl)
    except Exception:  # a failed run may not have the estimates to compare
        rec.calibration = {"mode": ctrl.c.calibration.mode}
    try:
        rec.material = material_errors(w, ctrl, rec.feat_rest_true)
    except Exception:
        rec.material = {"note": ctrl.shared.material.note, "touch": dict(ctrl.shared.touch_report)}


def true_knife_image(w: World, q: list | Array) -> Array:
    """(steps, 6) true image positions (u1, v1, u2, v2, u3, v3) of the knife markers at the
    plant's joint angles ``q`` (steps, nq), through the plant's camera; NaN where a marker is
    behind it. The loop records q and projects them all after the run (projecting
    at every control step was 40 us of each, 7 % of the loop's time)."""
    if not len(q):
        return np.zeros((0, 6))
    q = np.asarray(q, dtype=float).reshape(len(q), -1)
    T = np.array([w.arm.knife_pose(qk) for qk in q])
    X = np.einsum("mk,njk->nmj", w.arm.markers_knife, T[:, :3, :3]) + T[:, None, :3, 3]
    return project(w.camera.M(), X.reshape(-1, 3), on_behind="nan")[0].reshape(len(q), -1)


def calibration_errors(w: World, ctrl: ControllerSide) -> dict:
    """The controller's final calibration against the plant's truth (for metrics.json)."""

    def mm_deg(T_est, T_true) -> tuple[float, float]:
        dp, dr = pose_error(T_est, T_true)
        return round(dp * 1e3, 6), round(float(np.degrees(dr)), 6)

    tr, cam = w.truth, ctrl.camera
    cp, cr = mm_deg(cam.T_world_cam, tr.camera.T_world_cam)
    op, orot = mm_deg(ctrl.belief.T_world_obj, tr.T_world_obj)
    ip, ir = mm_deg(ctrl.belief.T_cam_obj, tr.camera.T_cam_world @ tr.T_world_obj)
    kp, kr = mm_deg(ctrl.arm.T_flange_knife, tr.T_flange_knife)
    f_est = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    f_true = 0.5 * (tr.camera.K[0, 0] + tr.camera.K[1, 1])
    ce, oe = ctrl.shared.camera_estimate, ctrl.shared.object_estimate
    r0 = ctrl.shared.vision.reprojection_px
    # the believed lens against the true one: how far apart they put the ideal point of a
    # raw pixel, at worst over a grid across the image
    gu, gv = np.meshgrid(np.linspace(0, cam.width - 1, 9), np.linspace(0, cam.height - 1, 7))
    grid = np.column_stack([gu.ravel(), gv.ravel()])
    lens_px = float(np.max(np.linalg.norm(cam.undistort(grid) - tr.camera.undistort(grid), axis=1)))
    return {
        "mode": ctrl.c.calibration.mode,
        "excitation_s": float(sum(p.t_end - p.t0 for p in ctrl.calibration_motions)),
        "motions": len(ctrl.calibration_motions),
        "initial_reprojection_px": None if not np.isfinite(r0) else round(float(r0), 6),
        "camera_reprojection_px": None if ce is None else round(float(ce.rms_px), 6),
        "object_reprojection_px": None if oe is None else round(float(oe.rms_px), 6),
        "camera_position_mm": cp,
        "camera_rotation_deg": cr,
        "focal_pct": round(float((f_est / f_true - 1.0) * 100.0), 6),
        "principal_point_px": round(float(np.linalg.norm(cam.K[:2, 2] - tr.camera.K[:2, 2])), 6),
        "lens_k1_error": round(float(cam.dist[0] - tr.camera.dist[0]), 6),
        "lens_k2_error": round(float(cam.dist[1] - tr.camera.dist[1]), 6),
        "lens_px": round(lens_px, 6),
        "object_position_mm": op,
        "object_rotation_deg": orot,
        "object_in_camera_mm": ip,
        "object_in_camera_deg": ir,
        "knife_mount_mm": kp,
        "knife_mount_deg": kr,
        **believed_sds(ce, oe),
        "camera_pose_nees": None if ce is None else _round_or_none(pose_nees(ce, tr.camera.T_cam_world), 6),
    }


def pose_nees(ce, T_cam_world_true: Array) -> float:
    """The normalised estimation error squared of a camera estimate ``ce``'s pose against the
    truth: ``e^T C^-1 e`` with ``e`` the difference of ``T_cam_world``'s rotation vector and
    translation (the fit's own parameters) and ``C`` their covariance (``ce.cov_pose``).
    For a consistent estimator it is chi-square with 6 degrees of freedom (mean 6)."""
    rv, tv = _T_rvec(ce.T_cam_world)
    rv0, tv0 = _T_rvec(T_cam_world_true)
    a = float(np.linalg.norm(rv0))
    if a > 0:  # the truth's rotation vector nearest the estimate's (the same rotation)
        rv0 = min((rv0, rv0 * (1.0 - 2.0 * np.pi / a)), key=lambda r: float(np.linalg.norm(r - rv)))
    e = np.r_[rv - rv0, tv - tv0]
    try:
        return float(e @ np.linalg.solve(ce.cov_pose, e))
    except np.linalg.LinAlgError:
        return float("nan")


def _round_or_none(v: float, digits: int) -> float | None:
    return round(float(v), digits) if np.isfinite(v) else None


def believed_sds(ce, oe) -> dict:
    """The standard deviations the controller believed of its calibration (for metrics.json,
    beside the errors): the camera estimate ``ce``'s (position of the centre and rotation
    along their weakest directions, focal, principal point, mount) and the object pose
    ``oe``'s in the camera; None for what was not estimated (a calibration given)."""

    def r(v: float | None, scale: float) -> float | None:
        return None if v is None else _round_or_none(float(v) * scale, 6)

    sd = {} if ce is None else ce.sd
    mm, deg = 1e3, float(np.degrees(1.0))
    return {
        "camera_position_sd_mm": r(sd.get("position"), mm),
        "camera_rotation_sd_deg": r(sd.get("rotation"), deg),
        "focal_sd_pct": r(sd.get("focal"), 100.0),
        "principal_point_sd_px": r(sd.get("principal"), 1.0),
        "knife_mount_sd_mm": r(sd.get("mount_position"), mm),
        "knife_mount_sd_deg": r(sd.get("mount_rotation"), deg),
        "object_in_camera_sd_mm": None if oe is None else r(oe.sd_position, mm),
        "object_in_camera_sd_deg": None if oe is None else r(oe.sd_rotation, deg),
    }


def equivalent_ratio(w: World, feat_rest_true: Array) -> float:
    """The plant's sag as a spring ratio m/k (s^2, for reporting only): the ratio at which
    the controller's homogeneous mass-spring model (eq. 1) sags the feature markers, on
    average, as far as the plant's settled object does. For the spring plant this is close
    to its mean node mass over ``object.stiffness``; for the FEM plant it is the spring
    material that matches its sag."""
    o = w.scenario.object
    model = DeformationPredictor(
        w.mesh,
        o.stiffness,
        w.blade,
        o.fracture_strain,
        w.feat_embed,
        w.traj_embed,
        gravity=w.gravity_obj,
        solver_tol=1e-8,
    )
    unit = float(np.mean(-model.unit_displacement(float(w.mesh.node_mass.mean()) / o.stiffness)[:, 2]))
    sag = float(np.mean(w.feat_rest[:, 2] - feat_rest_true[:, 2]))
    return sag / unit if unit > 0 else float("nan")


def material_errors(w: World, ctrl: ControllerSide, feat_rest_true: Array | None) -> dict:
    """The controller's material and top surface against the plant's (for metrics.json):
    the sag ratio used and its equivalent in the plant, the top surface's height in the robot
    base (mean over the feature markers at rest) as believed and as it is, and the height
    error of the believed object pose."""
    out: dict = {
        "note": ctrl.shared.material.note,
        "touch": dict(ctrl.shared.touch_report),
        "ratio": float(ctrl.shared.material.ratio),
        "ratio_sd": None if not np.isfinite(ctrl.shared.material.sigma) else float(ctrl.shared.material.sigma),
        "ratio_believed": float(ctrl.ratio_nominal),
    }
    if feat_rest_true is None:
        return out
    r_true = equivalent_ratio(w, feat_rest_true)
    out["ratio_true"] = _finite_or_none(r_true)
    out["ratio_error_pct"] = _finite_or_none(100.0 * (ctrl.shared.material.ratio / r_true - 1.0))
    true_top = float(np.mean((feat_rest_true @ w.T_world_obj[:3, :3].T + w.T_world_obj[:3, 3])[:, 2]))
    believed = ctrl.shared.feat_rest_believed
    T = ctrl.belief.T_world_obj
    est_top = float(np.mean((believed @ T[:3, :3].T + T[:3, 3])[:, 2]))
    out["surface_height_mm"] = round(est_top * 1e3, 6)
    out["surface_height_true_mm"] = round(true_top * 1e3, 6)
    out["surface_height_error_mm"] = round((est_top - true_top) * 1e3, 6)
    oe = ctrl.shared.object_estimate
    sd_top = None if oe is None else _height_sd(oe, ctrl.camera.T_world_cam, believed)
    out["surface_height_sd_mm"] = None if sd_top is None else round(sd_top * 1e3, 6)
    out["object_height_error_mm"] = round(float(T[2, 3] - w.T_world_obj[2, 3]) * 1e3, 6)
    return out


def _height_sd(oe, T_world_cam: Array, feat: Array) -> float | None:
    """The sd (m) of the top's height in the robot base (the mean of the feature markers
    ``feat`` (l, 3, F_o)) that the object pose ``oe``'s covariance gives, by central
    differences over its rotation vector and translation in the camera frame."""
    rv, tv = _T_rvec(oe.T_cam_obj)
    p = np.r_[rv, tv]
    c = feat.mean(axis=0)

    def z(x: Array) -> float:
        T = T_world_cam @ rvec_T(x[:3], x[3:])
        return float(T[2, :3] @ c + T[2, 3])

    J = np.empty(6)
    for j in range(6):
        d = np.zeros(6)
        d[j] = 1e-7
        J[j] = (z(p + d) - z(p - d)) / 2e-7
    v = float(J @ oe.cov @ J)
    return float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else None


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _swaps(uv: Array, vis: NDArray[np.bool_], truth: Array) -> int:
    """Identity swaps in one frame: a visible track nearer another marker's true position."""
    n = 0
    for i in np.flatnonzero(vis):
        d = np.linalg.norm(truth - uv[i], axis=1)
        if int(np.argmin(d)) != i:
            n += 1
    return n
