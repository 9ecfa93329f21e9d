"""The velocity form of the control law, the command history it predicts across, and the
simulated arm's actuation (rate, latency, velocity servo, limits)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import short_overrides
from tests._tracking import Q_SEED, T_des, setup
from viscut.camera import interaction_matrix, project
from viscut.controller.control import (
    CommandHistory,
    ControllerGains,
    JointVelocityTracker,
    VisualVelocityController,
)
from viscut.controller.observer import MarkerObserver
from viscut.geometry import make_T, rot_rpy
from viscut.plant.arm import Actuator, ArmSim


def test_command_history_predicts_the_commands_in_flight():
    """ahead(q) = q + period * (sum of the last latency/period commands), and older commands
    drop out of it."""
    h = CommandHistory(2, latency=0.006, period=0.002)
    assert h.steps == 3 and h.latency == pytest.approx(0.006)
    cmds = [np.array([1.0, -2.0]), np.array([0.5, 0.0]), np.array([0.0, 3.0]), np.array([4.0, 1.0])]
    q = np.array([0.1, 0.2])
    for i, c in enumerate(cmds):
        h.push(c)
        last = cmds[max(0, i - 2) : i + 1]
        np.testing.assert_allclose(h.ahead(q), q + 0.002 * np.sum(last, axis=0), atol=1e-15)
    z = CommandHistory(2, latency=0.0, period=0.002)
    z.push(np.ones(2))
    np.testing.assert_array_equal(z.ahead(q), q)


def test_velocity_law_is_eq26_in_closed_form():
    """D J qd_cmd = Z yd_r with yd_r = yd_d - lambda dy - k_i dt dy (eq. 24, 26) at a regular
    configuration, and the law's error output is y - y_d."""
    arm, cam = setup()
    q = arm.ik(T_des(1.0), Q_SEED)
    kin = arm.kinematics(q)
    y = project(cam.M(), kin.X)[0].ravel()
    rng = np.random.default_rng(2)
    y_d = y + rng.normal(0.0, 1.0, 6)  # within the integral's band
    yd_d = rng.normal(0.0, 5.0, 6)
    g = ControllerGains(lambda_=7.0, ki=30.0)
    ctl = VisualVelocityController(arm, cam, g)
    out = ctl.step(y, y_d, yd_d, 0.002, kin)
    assert not out.damped and not out.saturated
    M = cam.M()
    D = interaction_matrix(M, y.reshape(3, 2))
    DJ = np.einsum("iak,ikn->ian", D, kin.J).reshape(6, arm.nv)
    z = kin.X @ M[2, :3] + M[2, 3]
    dy = y - y_d
    yd_r = yd_d - 7.0 * dy - 30.0 * 0.002 * dy
    np.testing.assert_allclose(DJ @ out.qd_cmd, np.repeat(z, 2) * yd_r, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(out.image_error, dy)


def test_velocity_law_clips_to_the_speed_limits_and_says_so():
    arm, cam = setup()
    q = arm.ik(T_des(1.0), Q_SEED)
    kin = arm.kinematics(q)
    y = project(cam.M(), kin.X)[0].ravel()
    out = VisualVelocityController(arm, cam, ControllerGains()).step(y, y + 5000.0, np.zeros(6), 0.002, kin)
    assert out.saturated
    assert np.all(np.abs(out.qd_cmd) <= arm.qd_limit)


def test_joint_velocity_tracker():
    arm, _ = setup()
    q, q_d, qd_d = np.zeros(6), np.full(6, 0.01), np.full(6, 0.2)
    out = JointVelocityTracker(arm, kp=8.0).step(q, q_d, qd_d)
    np.testing.assert_allclose(out.qd_cmd, qd_d + 8.0 * q_d)


def _sim(arm, q0):
    return ArmSim(arm, q0, 1e-3)


def test_actuator_holds_a_command_until_it_acts_after_the_latency():
    """A velocity step commanded at step 0 leaves the arm at rest for exactly the latency's
    steps, then the servo ramps at most at max_acceleration and settles on the command."""
    arm, _ = setup()
    q0 = arm.ik(T_des(0.0), Q_SEED)
    act = Actuator(_sim(arm, q0), "velocity", latency=0.035, max_acceleration=5.0)
    target = np.array([0.1, -0.1, 0.1, 0.2, -0.2, 0.2])
    act.command(target)
    qd = []
    for _ in range(400):
        act.step()
        qd.append(act.sim.qd.copy())
    qd = np.array(qd)
    # gravity is compensated by the servo: the arm holds still until the command acts (35 steps)
    assert np.abs(qd[:35]).max() < 1e-9
    assert np.abs(qd[35]).max() > 0
    acc = np.abs(np.diff(qd, axis=0)) / 1e-3
    assert acc.max() <= 5.0 * (1 + 1e-6)
    np.testing.assert_allclose(qd[-1], target, atol=1e-9)  # 5e-12 measured


def test_actuator_velocity_servo_rejects_a_constant_force():
    """The servo's integral takes out a constant 22 N on the blade: the velocity error after
    0.5 s is below 1e-8 rad/s on every joint (5e-17 measured)."""
    arm, _ = setup()
    q0 = arm.ik(T_des(0.0), Q_SEED)
    act = Actuator(_sim(arm, q0), "velocity", latency=0.0)
    act.command(np.zeros(6))
    f = np.array([20.0, 0.0, -10.0])
    for _ in range(500):
        act.step(f)
    assert np.abs(act.sim.qd).max() < 1e-8


def test_actuator_torque_mode_is_the_arm_delayed():
    """Torque mode with a latency of n steps applies each torque n steps after it was given."""
    arm, _ = setup()
    q0 = arm.ik(T_des(0.0), Q_SEED)
    direct, late = _sim(arm, q0), Actuator(_sim(arm, q0), "torque", latency=0.003)
    taus = [arm.G(q0) + np.random.default_rng(k).normal(0, 2.0, 6) for k in range(20)]
    G = arm.G(q0)
    for k in range(23):
        if k < 20:
            late.command(taus[k])
        late.step()
        if k >= 3:
            direct.step(taus[k - 3])
        else:
            # the delayed arm's first three steps have no torque at all (zero command)
            direct.step(np.zeros(6))
    np.testing.assert_allclose(late.sim.q, direct.q, atol=1e-12)
    assert G.shape == (6,)


def _servo_free_space(latency: float, believed: float) -> np.ndarray:
    """Free-space tracking of T_des through a velocity arm at 500 Hz (30 Hz marker updates):
    the true image error RMS (px) at each 1 ms step over 5 s."""
    arm, cam = setup()
    M = cam.M()
    qs = arm.ik(T_des(0.0), Q_SEED)
    q0 = arm.ik(make_T(rot_rpy(0.03, 0.0, 0.05), [0.39, 0.01, 0.09]), qs)
    period = 0.002
    act = Actuator(_sim(arm, q0), "velocity", latency=latency)
    ctl = VisualVelocityController(arm, cam, ControllerGains())
    obs = MarkerObserver(arm, cam)
    hist = CommandHistory(arm.nv, believed, period)
    lead = hist.latency

    def ydes(t):
        T = T_des(t)
        return project(M, arm.markers_knife @ T[:3, :3].T + T[:3, 3])[0].ravel()

    errs = []
    for k in range(5000):
        t = k * 1e-3
        ytrue = project(M, arm.markers(act.sim.q))[0]
        if k % 2 == 0:
            if k % 33 == 0:
                obs.measure(t, act.sim.q, ytrue, np.ones(3, bool))
            q_a = hist.ahead(act.sim.q)
            kin = arm.kinematics(q_a)
            y, _ = obs.estimate(q_a, np.zeros(6), kin)
            h = 1e-4
            vd = (ydes(t + lead + h) - ydes(t + lead - h)) / (2 * h)
            out = ctl.step(y, ydes(t + lead), vd, period, kin)
            act.command(out.qd_cmd)
            hist.push(out.qd_cmd)
        act.step()
        errs.append(np.sqrt(np.mean((ytrue.ravel() - ydes(t)) ** 2)))
    return np.array(errs)


def test_velocity_servoing_converges_across_the_latency_it_predicts():
    """70 ms between reading and motion, from a 14 px start. With the latency known (the
    commands in flight predicted) the error from 3 s on stays below 0.0035 px and below 1.05
    px after 0.5 s; believed zero, the loop still converges at lambda = 10 (the delay margin
    holds) but its error from 3 s on is over 10x larger.

    Measured: known 0.0011 px from 3 s, 0.35 px peak after 0.5 s (35 ms: 0.0014 / 0.36);
    believed zero 0.053 / 0.96 px."""
    known = _servo_free_space(0.07, 0.07)
    blind = _servo_free_space(0.07, 0.0)
    assert known[3000:].max() < 0.0035, known[3000:].max()
    assert known[500:].max() < 1.05, known[500:].max()
    assert blind[3000:].max() > 10 * known[3000:].max()
    assert blind[3000:].max() < 0.16, blind[3000:].max()


SHORT = short_overrides()


@pytest.mark.parametrize("latency, depth_max, path_max", [(None, 0.34, 0.57), (0.07, 0.31, 0.56)])
@pytest.mark.slow
def test_a_velocity_arm_cuts_the_short_path(latency, depth_max, path_max):
    """The whole method (lab calibration errors, online mode) on an arm that takes joint
    velocities at 500 Hz and obeys them 35 ms (the default) or 70 ms late.

    Measured (seeds 0-1): 35 ms depth / path RMS 0.109-0.113 / 0.182-0.189 mm; 70 ms
    0.097-0.104 / 0.170-0.185 mm (torque at 1 kHz: 0.097-0.132 / 0.16-0.20 over seeds 0-3).
    The bounds are 3x the worse seed."""
    from viscut.report import metrics
    from viscut.scenario import apply_overrides, command_rate, default_scenario
    from viscut.sim import simulate

    robot = {"command": "velocity"} if latency is None else {"command": "velocity", "actuation_latency": latency}
    s = apply_overrides(default_scenario(), {**SHORT, "robot": robot})
    assert command_rate(s) == 500.0
    m = metrics(simulate(s, frame_path="inline"))
    assert m["status"] == "completed", m["status"]
    assert m["cut"]["depth_error_mm"]["rms"] <= depth_max, m["cut"]
    assert m["cut"]["path_deviation_mm"]["rms"] <= path_max, m["cut"]
    assert 39.0 < m["cut"]["length_mm"] < 42.0
