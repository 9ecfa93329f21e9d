"""The hardware backends: the UR arm through ur_rtde (against a stand-in), the camera through
OpenCV's VideoCapture on a video viscut writes, and the recording player."""

from __future__ import annotations

import numpy as np
import pytest

from viscut.io.base import FrameSource, JointState, Robot
from viscut.io.ur import CommandRefused, URRobot


class FakeRTDE:
    """A stand-in for ur_rtde's ``RTDEControlInterface`` and ``RTDEReceiveInterface`` (ur_rtde
    1.6): the methods URRobot calls, with their names and signatures, recording each call.
    It is not an RTDE simulator: the arm does not move. This one has no ``directTorque`` (an
    older ur_rtde); :class:`FakeRTDETorque` adds it."""

    def __init__(self, q=None):
        self.q = list(np.linspace(-1.0, 1.0, 6) if q is None else q)
        self.calls: list[tuple] = []

    # RTDEReceiveInterface
    def getActualQ(self) -> list[float]:
        return list(self.q)

    def getActualQd(self) -> list[float]:
        return [0.0] * 6

    def getActualTCPForce(self) -> list[float]:
        return [0.0, 0.0, 1.5, 0.0, 0.0, 0.0]

    # RTDEControlInterface
    def speedJ(self, qd: list[float], acceleration: float = 0.5, time: float = 0.0) -> bool:
        self.calls.append(("speedJ", list(qd), acceleration, time))
        return True

    def speedStop(self, a: float = 10.0) -> bool:
        self.calls.append(("speedStop", a))
        return True

    def stopScript(self) -> None:
        self.calls.append(("stopScript",))


class FakeRTDETorque(FakeRTDE):
    def directTorque(
        self, torque: list[float], viscous_scale: list[float] | None = None, coulomb_scale: list[float] | None = None
    ) -> bool:
        self.calls.append(("directTorque", list(torque)))
        return True


def test_ur_robot_is_a_robot_and_sends_speedj():
    ur = FakeRTDE()
    r = URRobot(ur, ur, "velocity", period=0.002, qd_limit=np.full(6, 3.0), acceleration=4.0)
    assert isinstance(r, Robot)
    js = r.read()
    assert isinstance(js, JointState)
    np.testing.assert_allclose(js.q, ur.q)
    np.testing.assert_allclose(js.force, [0, 0, 1.5, 0, 0, 0])
    u = np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.05])
    r.command(u)
    name, qd, acc, t = ur.calls[-1]
    assert name == "speedJ" and acc == 4.0 and t == 0.002
    np.testing.assert_allclose(qd, u)
    r.stop()
    r.stop()  # idempotent
    assert [c[0] for c in ur.calls[-2:]] == ["speedStop", "stopScript"]
    assert sum(c[0] == "stopScript" for c in ur.calls) == 1


def test_ur_robot_torque_mode_uses_direct_torque_and_refuses_without_it():
    ur = FakeRTDETorque()
    r = URRobot(ur, ur, "torque", tau_limit=np.full(6, 28.0))
    r.command(np.full(6, 1.0))
    assert ur.calls[-1][0] == "directTorque"
    r.stop()
    assert ur.calls[-1] == ("stopScript",)  # no speedStop in torque mode
    with pytest.raises(RuntimeError, match="directTorque"):
        URRobot(FakeRTDE(), ur, "torque")


@pytest.mark.parametrize(
    "u, why",
    [
        (np.array([0.0, 0.0, 3.5, 0.0, 0.0, 0.0]), "joint 3: 3.5 rad/s beyond its limit 3"),
        (np.array([np.nan, 0, 0, 0, 0, 0]), "non-finite"),
        (np.array([0.0, 0.0, 9.0, 0.0, -np.inf, 0.0]), "non-finite"),  # said before any limit
        (np.zeros(5), "5 values for 6 joints"),
    ],
)
def test_ur_robot_refuses_a_command_beyond_the_limits_and_stops(u, why):
    ur = FakeRTDE()
    r = URRobot(ur, ur, "velocity", qd_limit=np.full(6, 3.0))
    with pytest.raises(CommandRefused, match=why):
        r.command(u)
    assert not any(c[0] == "speedJ" for c in ur.calls)
    assert [c[0] for c in ur.calls] == ["speedStop", "stopScript"]
    with pytest.raises(CommandRefused):
        r.command(np.zeros(6))  # stopped for good


def test_ur_robot_checks_the_workspace_one_period_ahead():
    """With the tool centre taken as the first three joint values (to make the arithmetic
    plain), a command that would carry it out of the box within one period is refused; one
    that stays inside is sent."""
    ur = FakeRTDE(q=[0.0] * 6)
    r = URRobot(
        ur,
        ur,
        "velocity",
        period=0.01,
        qd_limit=np.full(6, 3.0),
        workspace=(np.full(3, -0.05), np.full(3, 0.05)),
        tool_position=lambda q: q[:3],
    )
    r.command(np.array([2.0, 0, 0, 0, 0, 0]), q=np.zeros(6))  # to 0.02 m
    assert ur.calls[-1][0] == "speedJ"
    with pytest.raises(CommandRefused, match="workspace"):
        r.command(np.array([1.0, 0, 0, 0, 0, 0]), q=np.array([0.045, 0, 0, 0, 0, 0]))  # to 0.055 m
    assert ur.calls[-1] == ("stopScript",)


def test_ur_robot_wait_period_keeps_its_schedule():
    ur = FakeRTDE()
    r = URRobot(ur, ur, "velocity", period=0.004)
    ticks = [r.wait_period() for _ in range(30)]
    d = np.diff(ticks)
    np.testing.assert_allclose(d, 0.004, atol=1e-9)  # the schedule, not the wake-ups


def _video_of_the_default_scene(path, n=12):
    """A video written as ``viscut run`` writes camera.mp4 (report.VideoWriter), of the
    default scene's first frame with the knife moving 1 mm per frame; returns the frames'
    true knife-marker image positions."""
    from viscut import report
    from viscut.plant.render import render
    from viscut.scenario import default_scenario
    from viscut.sim import build_world, make_plant_object, scene_view

    w = build_world(default_scenario())
    obj = make_plant_object(w, np.random.default_rng(0))
    T = w.arm.knife_pose(w.q0)
    vw = report.VideoWriter(path, fps=30.0)
    truth = []
    for k in range(n):
        Tk = T.copy()
        Tk[0, 3] += 0.001 * k
        img = render(w.camera, scene_view(w, obj.node_pos, Tk))
        nan = np.full((3, 2), np.nan)  # no overlay: the plan, tracks and path unknown
        vw(k / 30.0, img, np.full(6, np.nan), nan, np.zeros((0, 2)), np.zeros((0, 2)))
        truth.append(w.camera.project(w.arm.markers_knife @ Tk[:3, :3].T + Tk[:3, 3])[0])
    vw.close()
    return w, np.array(truth)


def test_video_camera_reads_a_video_viscut_wrote(tmp_path):
    """Through OpenCV's VideoCapture: every frame, in order, timed by the container's clock,
    at the video's size, and the detector finds the three knife markers in the decoded frames
    within 0.4 px of their true positions (the encoder's loss; 0.19 px measured, mean 0.08)."""
    from viscut.controller.vision.markers import detect, match_aligned
    from viscut.io.video import VideoCamera

    path = tmp_path / "camera.mp4"
    w, truth = _video_of_the_default_scene(path)
    cam = VideoCamera(str(path))
    assert isinstance(cam, FrameSource)
    frames = []
    while (fr := cam.grab()) is not None:
        frames.append(fr)
    cam.close()
    assert len(frames) == len(truth)
    t = np.array([f.t for f in frames])
    np.testing.assert_allclose(t, np.arange(len(truth)) / 30.0, atol=1e-3)
    assert frames[0].image.shape[1::-1] == cam.size
    errs = []
    for fr, y in zip(frames, truth):
        uv = match_aligned(y, detect(fr.image).points("green"), 5.0)
        errs.append(np.linalg.norm(uv - y, axis=1))
    assert np.nanmax(errs) < 0.4, np.nanmax(errs)


def test_video_camera_refuses_a_missing_file(tmp_path):
    from viscut.io.video import BadSource, VideoCamera

    with pytest.raises(BadSource, match="nope.mp4"):
        VideoCamera(str(tmp_path / "nope.mp4"))


def test_recording_player_gives_each_frame_its_time_and_joints(tmp_path):
    from viscut.io.video import RecordingPlayer
    from viscut.recording import RecordingWriter

    rw = RecordingWriter(tmp_path, "name = 'x'\n")
    rng = np.random.default_rng(1)
    qs = rng.normal(size=(5, 6))
    for k in range(5):
        rw(0.1 * k, np.full((8, 10, 3), 10 * k, np.uint8), qs[k])
    rw.close()
    p = RecordingPlayer(tmp_path)
    assert isinstance(p, FrameSource) and len(p) == 5 and p.size == (10, 8)
    for k in range(5):
        fr = p.grab()
        assert fr.t == pytest.approx(0.1 * k, abs=1e-6)
        np.testing.assert_allclose(fr.joints.q, qs[k], atol=1e-8)
        assert fr.image[0, 0, 0] == 10 * k
    assert p.grab() is None
