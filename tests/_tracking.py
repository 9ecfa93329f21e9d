"""A free-space tracking harness shared by the controller tests (not a test module)."""

from __future__ import annotations

import numpy as np

from viscut.camera import Camera, intrinsic_matrix, project
from viscut.controller.control import ControllerGains, VisualTrackingController
from viscut.controller.observer import MarkerObserver
from viscut.geometry import look_at, make_T, rot_rpy
from viscut.plant.arm import ArmSim
from viscut.robot import Arm
from viscut.scenario import default_scenario

Q_SEED = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])


def setup(markers=None, cam_position=None):
    s = default_scenario()
    k, c = s.knife, s.camera
    arm = Arm("ur5", make_T(rot_rpy(*k.mount.rpy), k.mount.xyz), k.markers if markers is None else markers)
    cam = Camera(
        intrinsic_matrix(c.fx, c.fy, c.cx, c.cy),
        look_at(c.position if cam_position is None else cam_position, c.look_at, c.up),
        c.width,
        c.height,
    )
    return arm, cam


def T_des(t: float, T_total: float = 5.0) -> np.ndarray:
    """Knife pose: a 5 cm translation and a 0.25 rad turn over 5 s, min-jerk."""
    s = min(max(t / T_total, 0.0), 1.0)
    s = 10 * s**3 - 15 * s**4 + 6 * s**5
    return make_T(rot_rpy(0.0, 0.0, 0.25 * s), [0.40 + 0.05 * s, 0.01 * s, 0.08 - 0.02 * s])


def run(arm, cam, duration=6.0, force=None, ki=20.0, vision_hz=None, noise_px=0.0, seed=0, q0=None):
    """Simulate at 1 kHz; returns dict of per-step image error (px), 3D error (m), torques."""
    rng = np.random.default_rng(seed)
    M = cam.M()

    def ydes(t):
        T = T_des(t)
        return project(M, arm.markers_knife @ T[:3, :3].T + T[:3, 3])[0].ravel()

    qs = arm.ik(T_des(0.0), Q_SEED)
    if q0 is None:
        q0 = arm.ik(make_T(rot_rpy(0.03, 0.0, 0.05), [0.39, 0.01, 0.09]), qs)
    sim = ArmSim(arm, q0, 1e-3)
    ctl = VisualTrackingController(arm, cam, ControllerGains(ki=ki), q0)
    obs = MarkerObserver(arm, cam)
    h = 1e-4
    n = int(round(duration * 1000))
    err = np.empty(n)
    rms = np.empty(n)
    e3 = np.empty(n)
    sat = np.zeros(n, bool)
    tau_max = 0.0
    next_vis = 0.0
    for k in range(n):
        t = k * 1e-3
        yd = ydes(t)
        yp, ym = ydes(t + h), ydes(t - h)
        v = (yp - ym) / (2 * h)
        a = (yp - 2 * yd + ym) / h**2
        ytrue = project(M, arm.markers(sim.q))[0]
        if vision_hz is None:
            obs.measure(t, sim.q, ytrue, np.ones(3, bool))
        elif t >= next_vis - 1e-12:
            obs.measure(t, sim.q, ytrue + rng.normal(0.0, noise_px, (3, 2)), np.ones(3, bool))
            next_vis += 1.0 / vision_hz
        y, ydot = obs.estimate(sim.q, sim.qd)
        out = ctl.step(sim.q, sim.qd, y, ydot, yd, v, a, 1e-3)
        sat[k] = out.saturated
        tau_max = max(tau_max, float(np.max(np.abs(out.tau) / arm.tau_limit)))
        sim.step(out.tau, force)
        e = ytrue.ravel() - yd
        err[k] = np.abs(e).max()
        rms[k] = np.sqrt(np.mean(e**2))
        e3[k] = np.linalg.norm(arm.knife_pose(sim.q)[:3, 3] - T_des(t)[:3, 3])
    return {
        "err": err,
        "rms": rms,
        "e3": e3,
        "sat": sat,
        "tau_max": tau_max,
        "damped": ctl.damped_steps,
        "init_err": err[0],
    }
