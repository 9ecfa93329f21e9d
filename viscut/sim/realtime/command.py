"""The ``viscut cut`` command's side: the robot named on the command line, the dry run's
report, and the run folder written from a real-time run."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.errors import RunFailed
from viscut.io.faults import Fault, wrap_backends
from viscut.io.base import FrameSource, Robot
from viscut.scenario import Scenario, command_rate
from viscut.sim.realtime.plant_process import PlantProcess
from viscut.sim.realtime.runner import run_cut, workspace_box
from viscut.sim.world import build_world

Array = NDArray[np.float64]

__all__ = ["parse_robot", "dry_run_report", "robot_line", "cut_to_folder"]


def parse_robot(spec: str) -> tuple[str, str | None]:
    """``sim`` or ``ur_rtde:HOST`` -> (kind, host); ValueError naming the problem."""
    if spec == "sim":
        return "sim", None
    if spec.startswith("ur_rtde:") and len(spec) > len("ur_rtde:"):
        return "ur_rtde", spec.split(":", 1)[1]
    raise ValueError(f"--robot: {spec!r} is not 'sim' or 'ur_rtde:HOST'")


def dry_run_report(scen: Scenario, q_now: Array) -> str:
    """What the cut would do, without moving: the schedule, the knife's start and path in the
    robot base, and the joints' range along the planned motion (inverse kinematics of the
    desired knife poses through the controller's belief)."""
    from viscut.controller.plan import PathPrediction, PosePlan

    w = build_world(scen)
    c = w.controller_setup
    ph = c.phases
    arm = c.arm
    lines = [
        f"robot: {robot_line(scen)}",
        f"joints now (rad): {np.round(q_now, 4).tolist()}",
        f"schedule (s, before any calibration motion and touches): approach {ph.start:.2f}-{ph.t_approach:.2f}, "
        f"plunge to {ph.t_plunge:.2f}, cut to {ph.t_cut:.2f}, withdraw to {ph.t_end:.2f}",
    ]
    T0 = arm.knife_pose(q_now)
    lines.append(f"knife now (base, m): {np.round(T0[:3, 3], 4).tolist()}")
    rest = c.traj_embed.positions(c.mesh, c.mesh.node_rest)
    tan = c.path(c.traj_sigma, 1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    pred = PathPrediction(c.traj_sigma, rest, np.tile([0.0, 0.0, 1.0], (len(rest), 1)), tan)
    plan = PosePlan(pred, ph, np.linalg.inv(c.T_world_obj) @ T0, c.depth)
    ts = np.linspace(ph.start, ph.t_end, 60)
    q = np.asarray(q_now, float)
    qs = []
    for t in ts:
        T = c.T_world_obj @ plan(t)
        q = arm.ik(T, q, tol=1e-7)
        qs.append(q)
    Q = np.array(qs)
    P = np.array([c.T_world_obj @ plan(t) for t in ts])[:, :3, 3]
    lines.append(
        f"cutting point along the plan (base, m): from {np.round(P[0], 4).tolist()} "
        f"to {np.round(P[-1], 4).tolist()}, lowest z {P[:, 2].min():.4f}"
    )
    lo, hi = workspace_box(w)
    lines.append(f"workspace box (base, m): {np.round(lo, 3).tolist()} to {np.round(hi, 3).tolist()}")
    for j in range(Q.shape[1]):
        lines.append(f"  joint {j + 1}: {Q[:, j].min():+.4f} to {Q[:, j].max():+.4f} rad")
    return "\n".join(lines + motion_lines(scen, q_now))


def _motion_line(name: str, path, arm, camera, table_z: float, blade_corners) -> str:
    """A joint path's reach: its length, peak joint speed against the limits, how near the
    knife's markers come to the camera and how low the blade goes above the table."""
    ts = np.linspace(path.t0, path.t0 + path.t_motion, 200)
    C = camera.T_world_cam[:3, 3]
    near, low, pts = np.inf, np.inf, []
    for t in ts:
        q = path(t)[0]
        near = min(near, float(np.min(np.linalg.norm(arm.markers(q) - C, axis=1))))
        T = arm.knife_pose(q)
        low = min(low, float(np.min((blade_corners @ T[:3, :3].T + T[:3, 3])[:, 2])) - table_z)
        pts.append(T[:3, 3])
    P = np.array(pts)
    reach = float(np.max(np.linalg.norm(P - P[0], axis=1)))
    return (
        f"{name}: {path.t_motion:.2f} s, the cutting point up to {reach * 100:.1f} cm from its start, joint "
        f"speeds up to {path.peak_velocity_ratio:.2f} of the limits, the knife's markers {near * 100:.1f} cm "
        f"from the camera at the nearest, the blade {low * 100:.1f} cm above the table at the lowest"
    )


def motion_lines(scen: Scenario, q_now: Array) -> list[str]:
    """The largest motions of a first run, planned from ``q_now`` as the controller plans them:
    the calibration motion (online mode, when the knife markers miss their belief) and the
    touches (online mode, estimating the sag)."""
    from viscut.controller.side import ControllerSide

    w = build_world(scen)
    c = w.controller_setup
    k = c.calibration
    if k.mode != "online":
        return ["calibration motion, touches: none (calibration given)"]
    ctrl = ControllerSide(c, 1.0 / command_rate(scen))
    T_wo = ctrl.belief.T_world_obj
    table_z = float(np.min((c.mesh.node_rest @ T_wo[:3, :3].T + T_wo[:3, 3])[:, 2]))
    L, H = c.blade.length, c.blade.height
    corners = np.array([[0.0, 0.0, 0.0], [-L, 0.0, 0.0], [-L, 0.0, H], [0.0, 0.0, H]])
    lines = []
    if k.excitation > 0:
        plan = ctrl.calib.plan(ctrl.belief, 0.0, np.asarray(q_now, float), k.excitation)
        lines.append(
            _motion_line(
                "calibration motion (if the knife markers miss their belief)", plan, c.arm, c.camera, table_z, corners
            )
        )
    else:
        lines.append("calibration motion: none (calibration.excitation = 0)")
    if k.probe > 0 and ctrl.shared.material.estimate_sag:
        ends = (ctrl._tan_rest[0], ctrl._tan_rest[-1])
        path = ctrl.touch.plan(0.0, np.asarray(q_now, float), k.probe - 0.2, ctrl.pred, ends, ctrl.belief)
        if isinstance(path, str):
            lines.append(f"touches: none ({path})")
        else:
            lines.append(_motion_line(f"touches ({len(ctrl.touch.touches)})", path, c.arm, c.camera, table_z, corners))
    else:
        lines.append("touches: none")
    return lines


def robot_line(scen: Scenario) -> str:
    r = scen.robot
    return f"{r.model}, {r.command} commands at {command_rate(scen):g} Hz"


def _backends(
    scen: Scenario, kind: str, host: str | None, camera_spec: str, period: float, t0: float
) -> tuple[PlantProcess | None, Robot, Any]:
    """The simulated plant with its robot and camera, or a UR arm and a camera factory (the
    camera is opened in the vision process: a device opened before a fork is shared)."""
    if kind == "sim":
        plant = PlantProcess(scen, build_world(scen).arm.nv)
        return plant, plant.robot(period, scen.robot.command), plant.camera((scen.camera.width, scen.camera.height))
    from viscut.io.ur import URRobot, connect
    from viscut.io.video import RecordingPlayer, VideoCamera

    w = build_world(scen)
    ctl, rcv = connect(str(host))
    arm = w.controller_setup.arm
    robot = URRobot(
        ctl,
        rcv,
        scen.robot.command,
        period,
        qd_limit=arm.qd_limit,
        tau_limit=arm.tau_limit,
        acceleration=scen.robot.max_acceleration,
        workspace=workspace_box(w),
        tool_position=lambda q: arm.knife_pose(q)[:3, 3],
    )

    def clock() -> float:
        return time.monotonic() - t0

    def camera() -> FrameSource:
        if camera_spec.startswith("recording:"):
            return RecordingPlayer(camera_spec.split(":", 1)[1], realtime=True, clock=clock)
        return VideoCamera(camera_spec, latency=scen.rates.vision_latency, clock=clock)

    return None, robot, camera


def cut_to_folder(
    scen: Scenario,
    out,
    robot_spec: str = "sim",
    camera_spec: str = "sim",
    duration: float | None = None,
    progress: bool = True,
    record: tuple[Path, str] | None = None,
) -> dict[str, Any]:
    """``viscut cut``: run the controller in real time on the robot and camera named, and write
    the run folder (as ``viscut run``'s, with a ``realtime`` block in metrics.json; the cut's
    errors only when the plant is simulated). ``record``: (folder, its scenario.toml) for the
    frames the vision process took, with their capture times and joint readings, as ``viscut
    run --record`` writes them. Returns the metrics."""
    from viscut import report
    from viscut.scenario import dumps_scenario

    out = Path(out)
    kind, host = parse_robot(robot_spec)
    period = 1.0 / command_rate(scen)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(dumps_scenario(scen), encoding="utf-8")
    t0 = time.monotonic()
    plant, robot, camera = _backends(scen, kind, host, camera_spec, period, t0)
    fault = None
    if scen.fault is not None:
        f = scen.fault
        fault = Fault(f.kind, f.at, f.duration, f.size)
        robot, camera = wrap_backends(robot, camera, fault)
    try:
        res = run_cut(
            scen,
            robot,
            camera,
            plant=plant,
            duration=duration,
            progress=progress,
            clock_t0=None if plant is not None else t0,
            truth=camera.truth_at if plant is not None else None,
            truth_q=plant.read_truth if plant is not None else None,
            record=record,
        )
    except RunFailed as exc:
        report.write_metrics(report.setup_failure_metrics(scen, str(exc)), out / "metrics.json")
        raise
    rec = res.rec
    m = report.metrics(rec)
    if not res.simulated:  # no truth on a rig: the cut is measured by the user, not here
        m["cut"] = {k: None for k in m["cut"]}
        m["image_error_px"] = {k: None for k in m["image_error_px"]}
    m["timing"]["frame_path"] = "process"
    m["realtime"] = {k: v for k, v in res.realtime.items() if not k.startswith("_")}
    m["realtime"]["robot"] = robot_spec
    m["realtime"]["camera"] = camera_spec
    if fault is not None:  # what was injected, and what the run made of it
        m["fault"] = {**fault.describe(), "outcome": rec.status}
    report.write_run_files(rec, m, out, plots=res.simulated)
    return m
