"""Faults a rig has (viscut.io.faults), injected on the simulated backends, and what the
real-time runner makes of them: the safe stop, or a stop that names the fault, with the run's
files kept."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_cli, run_cut_on_a_shared_host, sets

from viscut.controller.probe import fit_touch
from viscut.controller.touch import despike
from viscut.io.base import Frame, JointState, RobotConnectionLost
from viscut.io.faults import Fault, FaultyCamera, FaultyRobot, wrap_backends
from viscut.controller.phases import Phase
from viscut.sim.realtime.runner import PATH_BLIND, _Cut


class _Arm:
    """A robot whose clock advances a period per read."""

    command_kind, period, n_joints = "velocity", 0.002, 6

    def __init__(self):
        self.t, self.sent, self.stopped = 0.0, [], False

    def read(self) -> JointState:
        self.t += self.period
        return JointState(self.t, np.full(6, 0.1), np.zeros(6), np.zeros(6))

    def command(self, u):
        self.sent.append(u)

    def wait_period(self) -> float:
        return self.t

    def stop(self):
        self.stopped = True


class _Cam:
    """Frames at 30 Hz, numbered in their image's first pixel."""

    size = (4, 4)
    dropped = 0

    def __init__(self, n: int):
        self.k, self.n = 0, n

    @property
    def ended(self) -> bool:
        return self.k >= self.n

    def grab(self, timeout: float = 1.0):
        if self.k >= self.n:
            return None
        img = np.full((4, 4, 3), self.k, np.uint8)
        t = self.k / 30.0
        self.k += 1
        return Frame(t, img, JointState(t, np.zeros(6), np.zeros(6), np.zeros(6)))

    def close(self):
        pass


def _drain(cam) -> list[Frame]:
    out = []
    while not cam.ended:
        fr = cam.grab()
        if fr is not None:
            out.append(fr)
    return out


def test_encoder_faults_act_in_their_window_only():
    r = FaultyRobot(_Arm(), Fault("encoder_nan", 0.01, 0.004, 0.0))
    qs = [r.read().q for _ in range(10)]  # t = 0.002 ... 0.020
    bad = [bool(np.isnan(q).all()) for q in qs]
    assert bad == [False] * 4 + [True, True] + [False] * 4
    j = FaultyRobot(_Arm(), Fault("encoder_jump", 0.0, 0.003, 0.05))
    assert abs(j.read().q[0] - 0.15) < 1e-12 and abs(j.read().q[0] - 0.1) < 1e-12
    assert j.read().q[1] == 0.1


def test_a_dropped_robot_raises_from_then_on_and_its_stop_does_not():
    arm = _Arm()
    r = FaultyRobot(arm, Fault("robot_drop", 0.005, 0.001, 0.0))
    r.read(), r.read()
    r.command(np.zeros(6))
    with pytest.raises(RobotConnectionLost):
        r.read()  # t = 0.006
    with pytest.raises(RobotConnectionLost):
        r.command(np.zeros(6))
    r.stop()
    assert not arm.stopped and len(arm.sent) == 1


def test_camera_faults_change_the_frames_in_their_window():
    clean = [fr.t for fr in _drain(_Cam(12))]
    stall = [fr.t for fr in _drain(FaultyCamera(_Cam(12), Fault("camera_stall", 0.1, 0.1, 0.0)))]
    assert stall == [t for t in clean if not 0.1 <= t < 0.2]
    stale = [fr.t for fr in _drain(FaultyCamera(_Cam(12), Fault("camera_stale", 0.1, 0.1, 0.0)))]
    # the frames in the window repeat the last before it (t = 2/30), timestamp and image
    assert stale[:6] == clean[:3] + [clean[2]] * 3 and stale[6:] == clean[6:]
    order = [fr.t for fr in _drain(FaultyCamera(_Cam(12), Fault("camera_reorder", 0.1, 0.2, 0.0)))]
    assert sorted(order) == clean and order != clean
    assert order[3:5] == [clean[4], clean[3]]  # the pair swapped, the later first
    spike = _drain(FaultyCamera(_Cam(12), Fault("force_spike", 0.1, 0.05, 0.5)))
    fz = [fr.joints.force[2] for fr in spike]
    assert fz == [0.0, 0.0, 0.0, 0.5, 0.5] + [0.0] * 7


def test_a_fault_goes_to_the_backend_it_belongs_to():
    arm, cam = _Arm(), _Cam(1)
    r, c = wrap_backends(arm, cam, Fault("encoder_nan", 1.0, 0.1, 0.0))
    assert isinstance(r, FaultyRobot) and c is cam
    r, c = wrap_backends(arm, cam, Fault("camera_stall", 1.0, 0.1, 0.0))
    assert r is arm and isinstance(c, FaultyCamera)
    with pytest.raises(ValueError, match="fault kind"):
        Fault("gremlin", 0.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="duration > 0"):
        Fault("camera_stall", 0.0, 0.0, 0.0)


def test_a_force_spike_is_removed_before_the_touch_is_fitted():
    """A hinge force curve with the sensor's noise: the clean readings pass unchanged, and a
    two-reading spike above the contact, which alone moves the fitted contact by millimetres,
    is removed."""
    rng = np.random.default_rng(0)
    sigma = 0.005
    h = np.linspace(0.004, -0.004, 80)  # the blade face above the first node (m)
    f = 40.0 * np.maximum(0.0, 0.001 - h) + rng.normal(0, sigma, len(h))
    same, n = despike(f, sigma)
    assert n == 0 and np.array_equal(same, f)
    g = f.copy()
    g[10:12] += 0.3  # 2 mm above the contact
    assert abs(fit_touch(h, g, noise=sigma).contact - 0.001) > 0.001
    fixed, n = despike(g, sigma)
    assert n == 2
    assert abs(fit_touch(h, fixed, noise=sigma).contact - fit_touch(h, f, noise=sigma).contact) < 1e-5


def test_viscut_run_refuses_a_fault(tmp_path):
    r = run_cli("run", "--out", str(tmp_path / "r"), "--set", 'fault.kind="encoder_nan"')
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "fault: faults are injected on viscut cut's real-time runner" in r.stderr
    assert not (tmp_path / "r").exists()


def _cut_with(tmp_path, kind: str, at: float, *extra: str) -> dict:
    """``viscut cut`` of the short path with the exact calibration given (the cut runs from
    0.9 s to 2.4 s), a velocity arm, and the fault ``kind`` at ``at`` s."""
    out = tmp_path / kind
    faults = [f'fault.kind="{kind}"', f"fault.at={at}", *extra]
    r = run_cut_on_a_shared_host(
        "--out",
        str(out),
        "--force",
        "--preset",
        "exact",
        *sets(['robot.command="velocity"', 'calibration.mode="given"', "controller.max_blind=2.0", *faults]),
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr + r.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert {"metrics.json", "scenario.toml", "timeseries.csv"} <= {p.name for p in out.iterdir()}
    assert m["fault"]["kind"] == kind and m["fault"]["outcome"] == m["status"]
    return m


@pytest.mark.realtime
def test_bad_encoder_readings_in_the_cut_withdraw_the_knife(tmp_path):
    """NaN joint angles for 50 ms in the middle of the cut: the safe stop withdraws the knife
    on the last good reading carried on, and the run says why."""
    m = _cut_with(tmp_path, "encoder_nan", 1.5, "fault.duration=0.05")
    assert m["status"].startswith("stopped: encoder reading not finite at t = 1.5"), m["status"]
    assert "knife withdrawn" in m["status"]
    assert m["realtime"]["encoder_faults"][0].startswith("not finite at t = 1.5")


@pytest.mark.realtime
def test_a_dropped_robot_connection_stops_the_run_and_says_so(tmp_path):
    m = _cut_with(tmp_path, "robot_drop", 1.5)
    assert m["status"].startswith("stopped: robot connection lost after t = 1.49"), m["status"]


class _Watched:
    """What the frame watch of the real-time loop reads of its controller: the phase, the
    blind limit, and the safe stops it begins."""

    def __init__(self, phase: Phase, sched: str):
        self.current_phase, self._sched = phase, sched
        self.safety = type("S", (), {"max_blind": 0.5})()
        self.safe_stop = None
        self.stops: list[str] = []

    def phase(self, t):
        return self._sched

    def begin_safe_stop(self, t, q, reason):
        self.stops.append(reason)


@pytest.mark.parametrize(
    "phase, sched, gap, lost",
    [
        (Phase.VISUAL, "cut", 0.49, False),
        (Phase.VISUAL, "cut", 0.51, True),
        (Phase.VISUAL, "approach", 0.51, True),
        (Phase.CALIBRATING, "calibrate", 0.51, False),  # one frame's processing can take this long
        (Phase.TOUCHING, "calibrate", PATH_BLIND - 0.01, False),
        (Phase.TOUCHING, "calibrate", PATH_BLIND + 0.01, True),
    ],
)
def test_vision_is_lost_after_max_blind_under_visual_control_and_later_on_a_joint_path(phase, sched, gap, lost):
    ctrl = _Watched(phase, sched)
    loop = type("L", (), {"ctrl": ctrl, "last_frame": 10.0})()
    _Cut._watch_frames(loop, 10.0 + gap, np.zeros(6))
    assert bool(ctrl.stops) == lost
    if lost:
        assert ctrl.stops[0].startswith("vision lost at t = ")
