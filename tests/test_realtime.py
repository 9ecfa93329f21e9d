"""``viscut cut`` with the simulated robot and camera: the plant in its own process stepping in
real time, the vision in another, the control loop on the robot's periods. Timings are not
asserted (the machines are noisy: ``viscut cut`` reports them in metrics.json); the cut and
the records are."""

from __future__ import annotations

import json
import multiprocessing as mp
import sys

import numpy as np
import pytest

from conftest import cut_summary, run_cli, run_cut_on_a_shared_host, sets
from viscut.sim.realtime.shm import Seqlock as _Seqlock


def test_seqlock_reads_the_newest_complete_write_even_mid_write():
    s = _Seqlock(mp.get_context("fork"), 3)
    assert s.read()[0] == 0
    for k in range(1, 6):
        s.write(np.full(3, float(k)))
        n, v = s.read()
        assert n == k and np.all(v == k)
    # a writer stopped mid-write (its slot's counter odd) leaves the previous write readable
    i = (6 % 2) * s.w
    s.a[i] += 1.0
    n, v = s.read()
    assert n == 5 and np.all(v == 5.0)


needs_fork = pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="needs fork")


@needs_fork
@pytest.mark.slow
@pytest.mark.realtime
def test_cut_on_the_simulated_rig_in_real_time(tmp_path):
    """The short path, online calibration from the lab errors, a velocity arm at 500 Hz with
    35 ms latency, against the wall clock: it completes, and cuts as the lockstep run of the
    same scenario does (depth / path RMS 0.109 / 0.182 mm there; 0.078-0.087 / 0.146-0.168 mm
    measured here over five runs: the bounds are 3x the worst). The run folder is viscut
    run's, with the real-time figures."""
    out = tmp_path / "cut"
    # the simulated rig's plant shares the two cores with the controller and the vision: its
    # frames can pause while it solves the first cuts (0.5 s once, in CI), which a rig's camera
    # does not; the blind limit is raised for the simulated rig, the cut's bounds are not
    r = run_cut_on_a_shared_host(
        "--out", str(out), "--force", *sets(['robot.command="velocity"', "controller.max_blind=2.0"])
    )
    assert r.returncode == 0, r.stderr + r.stdout
    m = json.loads((out / "metrics.json").read_text())
    why = cut_summary(m)
    assert m["status"] == "completed", why
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.27, why
    assert m["cut"]["path_deviation_mm"]["rms"] <= 0.51, why
    assert 39.0 < m["cut"]["length_mm"] < 42.0
    rt = m["realtime"]
    assert rt["command"] == "velocity" and rt["period_s"] == 0.002
    # every period of the run was one control step or skipped by a loop that fell behind (the
    # plant's clock: the schedule's length)
    assert abs((rt["control_steps"] + rt["periods_skipped"]) * 0.002 - m["run"]["ended_s"]) < 0.05
    assert rt["frames"] > 0.9 * 30 * m["run"]["ended_s"]
    for k in ("p50", "p99", "max"):
        assert rt["jitter_ms"][k] is not None and rt["jitter_ms"][k] >= 0
    assert {"metrics.json", "scenario.toml", "timeseries.csv", "cut.png"} <= {p.name for p in out.iterdir()}
    assert "jitter p50 / p99 / max" in r.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--robot", "sim", "--camera", "0"], "--camera: '0': the simulated arm is seen only by the simulated camera"),
        (["--robot", "ur_rtde:10.0.0.9", "--camera", "sim"], "--camera: a real arm needs a real camera"),
        (["--robot", "abb:1"], "--robot: 'abb:1' is not 'sim' or 'ur_rtde:HOST'"),
        (
            ["--robot", "ur_rtde:10.0.0.9", "--camera", "0", "--set", 'calibration.mode="given"'],
            "--scenario: a real arm needs belief.camera and belief.knife.mount",
        ),
        (["--robot", "ur_rtde:10.0.0.9", "--camera", "nope.mp4"], "--camera: nope.mp4:"),
        (["--duration", "-1"], "--duration:"),
    ],
)
def test_cut_refuses_bad_input_before_anything_moves(args, message, tmp_path):
    r = run_cli("cut", "--out", str(tmp_path / "o"), *args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_dry_run_prints_the_motion_and_moves_nothing(tmp_path):
    r = run_cli("cut", "--dry-run", "--out", str(tmp_path / "o"))
    assert r.returncode == 0, r.stderr
    assert "dry run: nothing was moved" in r.stdout
    assert "joint 6:" in r.stdout and "workspace box" in r.stdout
    assert not (tmp_path / "o").exists()
    # the largest motions of a first run, as the controller plans them, and the camera's view
    assert "calibration: online" in r.stdout
    assert "calibration motion (if the knife markers miss their belief):" in r.stdout and "of the limits" in r.stdout
    assert "touches (2):" in r.stdout and "from the camera at the nearest" in r.stdout
    assert "camera sim: 1 frame(s) 640x480 px, markers found: red 7 of 7, green 3 of 3" in r.stdout


def test_a_dry_run_on_an_arm_only_reads_it(tmp_path, monkeypatch, capsys):
    """The dry run opens ur_rtde's receive interface only: it takes no control of the arm."""
    import types

    from viscut.cli import main

    class Receive:
        def __init__(self, host):
            self.host = host

        def getActualQ(self):
            from viscut.sim import build_world
            from viscut.scenario import default_scenario

            return list(build_world(default_scenario()).q0)

    def no_control(host):
        raise AssertionError("the dry run took control of the arm")

    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=Receive))
    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=no_control))
    assert main(["scenario", "rig"]) == 0
    rig = tmp_path / "rig.toml"
    rig.write_text(capsys.readouterr().out)
    code = main(["cut", "--robot", "ur_rtde:10.0.0.9", "--camera", "0", "--scenario", str(rig), "--dry-run"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "dry run: nothing was moved" in out.out and "joint 6:" in out.out


class _Published:
    """A stand-in for the plant process: its readings' Seqlock, written by the test."""

    nv = 1

    def __init__(self):
        self.state = _Seqlock(mp.get_context("fork"), 2 + 3 * self.nv)
        self.ended = False

    def publish(self, t: float) -> None:
        self.state.write(np.array([t, 0.0, 0.0, 0.0, 0.0]), stamp=1)


def test_a_loop_that_fell_behind_wakes_on_the_newest_reading_and_never_on_one_twice():
    import threading

    from viscut.sim.realtime.plant_process import SimRobot

    plant = _Published()
    robot = SimRobot(plant, 1e-3, "torque")  # type: ignore[arg-type]
    plant.publish(0.0)
    robot.wait_period()
    assert robot.read().t == 0.0
    plant.publish(0.005)  # the plant stepped on while the loop was busy
    robot.wait_period()
    assert robot.read().t == 0.005  # at once, on the newest
    later = threading.Timer(0.05, plant.publish, args=(0.006,))
    later.start()
    t0 = __import__("time").monotonic()
    robot.wait_period()  # not again on 0.005: the next period is one after it
    waited = __import__("time").monotonic() - t0
    later.join()
    assert robot.read().t == 0.006
    assert waited > 0.03


@pytest.mark.parametrize(
    "period, cmd_from, t, stale",
    [
        (1e-3, 0.010, 0.011, False),  # torque: the last reading's command, in time
        (1e-3, 0.009, 0.011, True),  # the command of 0.010 did not come in its period
        (2e-3, 0.010, 0.012, False),  # velocity at 500 Hz: the next reading is at 0.012
        (2e-3, 0.010, 0.013, False),  # ... and its command is due at 0.014
        (2e-3, 0.010, 0.014, True),
    ],
)
def test_an_arm_step_on_a_command_whose_successor_is_overdue_is_stale(period, cmd_from, t, stale):
    from viscut.sim.realtime.plant_process import stale_command

    assert stale_command(cmd_from, t, period, 1e-3) is stale


def test_the_control_thread_takes_a_realtime_priority_where_allowed_and_gives_it_back():
    import os

    from viscut.sim.sched import control_core, realtime_allowed, restore_cores

    policy = os.sched_getscheduler(0)
    allowed = realtime_allowed()
    assert os.sched_getscheduler(0) == policy  # the probe leaves it as it was
    cores = control_core(allowed)
    try:
        assert (os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK) == (os.SCHED_FIFO if allowed else policy)
    finally:
        restore_cores(cores)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_the_plants_object_solves_beside_the_arm_and_the_arm_waits_for_an_overdue_one():
    import time

    from viscut.sim.realtime.plant_process import PlantRecord, _ObjectThread

    class Slow:
        def __init__(self):
            self.calls: list[tuple[float, float]] = []

        def update_and_record(self, t, rec, cutting, q=None):
            time.sleep(0.05)
            self.calls.append((t, float(q[0])))
            if t >= 0.02:
                raise ValueError("solver broke")

    plant, rec = Slow(), PlantRecord()
    th = _ObjectThread(plant, rec)  # type: ignore[arg-type]
    t0 = time.monotonic()
    th.request(0.0, np.array([1.0]), False)
    assert time.monotonic() - t0 < 0.02  # the arm steps on while it solves
    th.request(0.01, np.array([2.0]), False)  # still solving the first: waits for it
    assert rec.object_waits == 1 and rec.object_wait > 0.02
    assert plant.calls[0] == (0.0, 1.0)
    th.request(0.02, np.array([3.0]), True)
    with pytest.raises(ValueError, match="solver broke"):
        th.request(0.03, np.array([4.0]), True)  # the error reaches the plant's loop
    th.stop()
    assert [c[0] for c in plant.calls] == [0.0, 0.01, 0.02]
