"""The control loop of ``viscut cut``: one process, pinned to its own core, waking at every
robot period.

Each period (:meth:`_Cut.period`) reads the joints, commands through the controller
(:meth:`~viscut.controller.side.ControllerSide.control`), checks the command against the
speed limits and the workspace box, sends it, and then, with half the period left, takes the
vision process's results that have arrived, without waiting for any, and adopts the newest
(:meth:`~viscut.controller.side.ControllerSide.adopt_frame_state`). A state that brings an
object sent only once is never skipped.

The arm is stopped (``Robot.stop``) on Ctrl-C, on a command outside the limits or the
workspace, on missed deadlines in a row for ``MISS_STREAK`` s, and when no frame arrives for
the controller's ``max_blind`` during the plunge or the cut (the controller then withdraws the
knife first).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import pickle
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from viscut.controller.phases import Phase
from viscut.controller.side import ControllerSide
from viscut.errors import RunFailed, interrupt, one_line
from viscut.io._checks import reading_fault, warm_checks
from viscut.io.base import FrameSource, JointState, Robot, RobotConnectionLost, command_problem
from viscut.scenario import Scenario
from viscut.sim.frame_path import FrameAdopter, _model_list
from viscut.sim.loop import RunRecord, finish_record, record_frame
from viscut.sim.plant_side import Capture
from viscut.sim.realtime.plant_process import PlantProcess
from viscut.sim.realtime.shm import Readings
from viscut.sim.realtime.vision_process import VisionResult, vision_main
from viscut.sim.sched import control_core, fork, realtime_allowed, restore_cores
from viscut.sim.world import World, build_world

Array = NDArray[np.float64]

__all__ = ["CutResult", "run_cut", "workspace_box", "MISS_STREAK"]

#: s: control deadlines missed in a row for this long stop the arm
MISS_STREAK = 0.05
#: s: encoder readings that are not finite or jump for longer than this stop the arm where it
#: is; shorter, the last good reading carries the safe stop's withdrawal through them
ENCODER_BLIND = 0.1
#: s: the frames' results are taken and adopted at the latest this long after the last time,
#: even in a period with less than half of it left
RESULTS_WAIT = 0.05
#: s: no camera frame by this time on the run's clock stops the run
FIRST_FRAME_WAIT = 10.0
#: s: while the arm follows a joint path planned ahead (the calibration motion, the touches,
#: a hold), no frame's results for this long (or ``controller.max_blind``, if longer) is vision
#: lost. The path needs no frame to be safe, and one frame's processing can take most of a
#: second there (the calibration's solve and the touches' model forces): under visual control
#: ``controller.max_blind`` holds
PATH_BLIND = 3.0


def workspace_box(w: World) -> tuple[Array, Array]:
    """Where the knife's cutting point may go (robot base, m): the believed object's top face
    with 0.3 m around it, from the cut's depth (plus 1 cm) below the top to 0.5 m above it."""
    c = w.controller_setup
    pts = c.mesh.node_rest @ c.T_world_obj[:3, :3].T + c.T_world_obj[:3, 3]
    top = float(pts[:, 2].max())
    lo = np.array([pts[:, 0].min() - 0.3, pts[:, 1].min() - 0.3, top - c.depth - 0.01])
    hi = np.array([pts[:, 0].max() + 0.3, pts[:, 1].max() + 0.3, top + 0.5])
    return lo, hi


@dataclass
class CutResult:
    """What ``viscut cut`` recorded: the run record (as ``viscut run``'s, with the plant's truth
    when the plant is simulated) and the real-time figures."""

    rec: RunRecord
    realtime: dict[str, Any] = field(default_factory=dict)
    simulated: bool = True


@dataclass
class _Timing:
    """The control loop's own figures."""

    starts: list[float] = field(default_factory=list)  # s: each period's wake-up after its tick
    computes: list[float] = field(default_factory=list)  # s: from the wake-up to the command sent
    works: list[float] = field(default_factory=list)  # s: from the wake-up to the period's end
    misses: int = 0
    streak: int = 0  # deadlines missed in a row now
    skipped: int = 0  # robot periods passed without a control period
    last_t: float | None = None  # the robot's time of the last period's reading
    frames: int = 0
    frame_errors: int = 0
    frames_dropped: int = 0
    frames_out_of_order: int = 0
    vision_errors: list[str] = field(default_factory=list)
    encoder_faults: list[str] = field(default_factory=list)  # the first bad reading of each run of them
    ages: list[float] = field(default_factory=list)  # s: each frame's result's age on arrival
    took: list[float] = field(default_factory=list)  # s: each frame's processing in the vision process
    took_max: float = 0.0
    took_at: float | None = None  # s: the capture time of the frame that took longest
    gap_max: float = 0.0  # s: the longest time between two frames' results (robot's clock)
    gap_at: float | None = None  # s: when the longest gap ended
    last_result: float | None = None  # s: when the last result arrived (robot's clock)


class _Stop(Exception):
    """The loop ends, with this status."""


class _Cut:
    """One run of ``viscut cut``: the processes, the controller, the records."""

    def __init__(
        self,
        scen: Scenario,
        robot: Robot,
        camera: FrameSource | Callable[[], FrameSource],
        plant: PlantProcess | None,
        duration: float | None,
        truth: Callable[[float], Capture | None] | None,
        truth_q: Callable[[], Array] | None,
        record: tuple[Path, str] | None = None,
    ):
        self.scen, self.robot, self.plant, self.duration = scen, robot, plant, duration
        self.truth_q = truth_q
        self.w = build_world(scen)
        self.period = robot.period
        self.timing = _Timing()
        self.status = "completed"
        self.pending: list[tuple[bytes, bool]] = []  # states not yet adopted: (bytes, sticky)
        self.last_frame: float | None = None  # the capture time of the last frame processed
        self._taken = -np.inf  # s: when the frames' results were last taken (robot's clock)
        self._good: JointState | None = None  # the last encoder reading that passed the checks
        self._bad_since: float | None = None  # when the readings went bad, if they are
        #: whether the control thread runs at a real-time priority (SCHED_FIFO) where allowed
        self.realtime = realtime_allowed()
        self._fork_children(camera, truth, record)
        self.ctrl = self._build_controller()
        warm_checks()  # the per-period checks' kernels, before the first period
        self.rec = RunRecord(self.w, duration=duration, frame_path="process")
        self.rec.controller = self.ctrl
        self.box = workspace_box(self.w)

    # -- setup ---------------------------------------------------------------------------------
    def _fork_children(self, camera: Any, truth: Any, record: tuple[Path, str] | None) -> None:
        """The vision and the plant are forked first, while this process is small: a fork
        copies its pages on their next write, and pages written in the control loop after a fork
        late in the setup stalled it for milliseconds. Each child builds its own part from the
        scenario."""
        ctx = mp.get_context("fork")
        self.ring = Readings(ctx, self.robot.n_joints)
        self.res_r, res_w = ctx.Pipe(duplex=False)
        args = (self.scen, self.period, camera, truth, self.ring, res_w, self.res_r, record)
        self.vproc = fork(ctx, vision_main, args, "viscut-vision")
        res_w.close()
        if self.plant is not None:
            self.plant.launch(every_core=self.realtime)

    def _abort(self) -> None:
        self.vproc.terminate()
        if self.plant is not None:
            self.plant.finish(timeout=1.0)

    def _build_controller(self) -> ControllerSide:
        """This process's controller, and the vision's models (the arm and camera objects its
        states refer to) mapped onto its own."""
        try:
            ctrl = ControllerSide(self.w.controller_setup, self.period)
        except Exception as e:
            self._abort()
            raise RunFailed(f"setting up the controller: {type(e).__name__}: {one_line(e)}") from e
        known: dict = {}
        if self.res_r.poll(120.0):
            msg = pickle.loads(self.res_r.recv_bytes())
            if msg[0] == "ids":
                known = {i: o for i, o in zip(msg[1], _model_list(ctrl))}
            elif msg[0] == "error":
                self._abort()
                raise RunFailed(f"setting up the vision: {msg[1]}")
        self.adopter = FrameAdopter(ctrl, known)
        return ctrl

    # -- the loop ------------------------------------------------------------------------------
    def t_end(self) -> float:
        t_end = self.ctrl.t_end
        return t_end if self.duration is None else min(self.duration, t_end)

    def run(self, progress: bool, clock_t0: float | None) -> CutResult:
        gc.collect()
        gc.freeze()
        gc.disable()  # a full collection would stop the control loop for 15-30 ms
        t0 = clock_t0 if clock_t0 is not None else time.monotonic()
        if self.plant is not None:  # the plant's clock starts now that the controller is all set up
            t0 = self.plant.start()
            self.plant.wait_first_reading()
        cores_before = control_core(self.realtime)
        t_first = time.monotonic() - t0
        tty = progress and sys.stderr.isatty()
        last_prog = -1.0
        try:
            with interrupt.installed():
                while True:
                    t = self.period_step()
                    if t >= self.t_end():
                        break
                    if tty and t - last_prog >= 0.25:
                        sys.stderr.write(f"\r  {t:6.2f} / {self.t_end():.2f} s  {self.ctrl.phase(t):<9}")
                        sys.stderr.flush()
                        last_prog = t
        except _Stop as s:
            self._stop_with(str(s))
        except RobotConnectionLost as e:  # the arm's own controller holds it (a protective stop)
            t_last = self.rec.t[-1] if self.rec.t else 0.0
            self._stop_with(f"stopped: robot connection lost after t = {t_last:.3f} s: {one_line(e)}")
        except Exception as e:
            self._stop_with(f"failed: {type(e).__name__}: {one_line(e)}")
        finally:
            self.robot.stop()
            self.vproc.terminate()
            self.vproc.join(timeout=5.0)
            restore_cores(cores_before)
            gc.enable()
            gc.unfreeze()
            if tty:
                sys.stderr.write("\n")
        self.rec.wall_time = time.monotonic() - t0 - t_first
        return self._finish()

    def _stop_with(self, why: str) -> None:
        if self.status == "completed":
            self.status = why

    def period_step(self) -> float:
        """One control period: wait, read, guard, command, check, adopt, record. Returns its
        time; raises :class:`_Stop` to end the run."""
        robot, ctrl = self.robot, self.ctrl
        t_sched = robot.wait_period()  # the tick, monotonic time
        t_wake = time.monotonic()
        self.timing.starts.append(t_wake - t_sched)
        if interrupt.requested:
            raise _Stop("stopped: interrupted")
        if self.plant is not None and self.plant.ended:
            raise _Stop("plant ended")
        js = self._checked(robot.read())
        self.ring.write(js)
        t = js.t
        self._count_skipped(t)
        self._watch_frames(t, js.q)
        out, y_d = ctrl.control(t, js.q, js.qd)
        u = out.command(robot.command_kind)
        self._check_command(t, u, js.q)
        robot.command(u)
        t_done = time.monotonic()
        self.timing.computes.append(t_done - t_wake)
        # the frames' results that have arrived, the newest adopted after the command: it acts
        # from the next period on (the frame's capture time and encoders are in it), with half
        # the period left: a late period puts them off to the next, but for no longer than
        # RESULTS_WAIT (a loop busy period after period must not starve itself of frames)
        due = t - self._taken >= RESULTS_WAIT
        if due or time.monotonic() - t_sched < 0.5 * self.period:
            self._take_results(t)
            self._taken = t
        if self.pending and (due or time.monotonic() - t_sched < 0.5 * self.period):
            for st_b, _ in self.pending:
                ctrl.adopt_frame_state(self.adopter.unpack(st_b))
            self.pending.clear()
        self._count_deadline(t, t_done > t_sched + self.period)
        self._record(t, js.q, out.saturated, y_d)
        self.timing.works.append(time.monotonic() - t_wake)
        if ctrl.stop_reason is not None:
            raise _Stop(f"stopped: {ctrl.stop_reason}")
        return t

    def _watch_frames(self, t: float, q: Array) -> None:
        """No frame for max_blind once frames have come (``PATH_BLIND`` while a joint path is
        followed), or during the plunge or the cut at all, or none in the first
        ``FIRST_FRAME_WAIT`` s: withdraw and stop."""
        ctrl, seen = self.ctrl, self.last_frame
        blind = ctrl.safety.max_blind
        if ctrl.safe_stop is not None:
            return
        if ctrl.current_phase is not Phase.VISUAL:
            blind = max(blind, PATH_BLIND)
        if seen is None:
            lost = ctrl.phase(t) in ("plunge", "cut") or t > FIRST_FRAME_WAIT
        else:
            lost = t - seen > blind
        if lost:
            ctrl.begin_safe_stop(t, q, f"vision lost at t = {t:.3f} s (no frame for {blind:g} s)")

    def _checked(self, js: JointState) -> JointState:
        """The reading, or, when it is not finite or jumps faster than the joints can move, the
        last good one carried on at its velocity, the safe stop begun (a withdrawal needs only
        a few good readings to go on from). Readings bad for longer than ``ENCODER_BLIND``
        stop the arm where it is."""
        q, qd, good = js.q, js.qd, self._good
        why = None
        # one compiled call: the finite values, and no joint faster than twice its limit (plus
        # a milliradian, the encoders' noise) since the last good reading
        dt = max(js.t - good.t, self.period) if good is not None else self.period
        last = good.q if good is not None else _NO_JOINTS
        fault, j = reading_fault(q, qd, last, self.ctrl.arm.qd_limit, 2.0 * dt, 1e-3)
        if fault == 1:
            why = "not finite"
        elif fault == 2:
            jump = abs(q[j] - good.q[j])  # type: ignore[union-attr]
            why = f"joint {j + 1} jumped {jump:.4f} rad in {dt * 1e3:.1f} ms"
        if why is None:
            self._good, self._bad_since = js, None
            return js
        if good is None:
            raise _Stop(f"stopped: encoder reading {why} at t = {js.t:.3f} s, before any good one")
        if self._bad_since is None:
            self._bad_since = js.t
            self.timing.encoder_faults.append(f"{why} at t = {js.t:.3f} s")
        if js.t - self._bad_since > ENCODER_BLIND:
            raise _Stop(
                f"stopped: encoder readings bad for {js.t - self._bad_since:.3f} s from t = {self._bad_since:.3f} s "
                f"({self.timing.encoder_faults[-1]}); the arm is held where it is"
            )
        if self.ctrl.safe_stop is None:
            self.ctrl.begin_safe_stop(js.t, good.q, f"encoder reading {why} at t = {js.t:.3f} s")
        return JointState(js.t, good.q + good.qd * (js.t - good.t), good.qd.copy(), js.force)

    def _count_skipped(self, t: float) -> None:
        """The periods the robot's clock passed without a control period (a loop that fell
        behind wakes on the newest reading)."""
        tm = self.timing
        if tm.last_t is not None:
            tm.skipped += max(int(round((t - tm.last_t) / self.period)) - 1, 0)
        tm.last_t = t

    def _check_command(self, t: float, u: Array, q: Array) -> None:
        arm = self.ctrl.arm  # the current calibration's (the knife mount)
        why = command_problem(
            self.robot.command_kind,
            u,
            self.period,
            arm.qd_limit,
            arm.tau_limit,
            q,
            self.box,
            lambda q_: arm.knife_pose(q_)[:3, 3],
        )
        if why is not None:
            self.robot.stop()
            raise _Stop(f"stopped: command refused: {why} at t = {t:.3f} s")

    def _count_deadline(self, t: float, missed: bool) -> None:
        tm = self.timing
        if not missed:
            tm.streak = 0
            return
        tm.misses += 1
        tm.streak += 1
        if tm.streak * self.period >= MISS_STREAK:
            self.robot.stop()
            raise _Stop(
                f"stopped: {tm.streak} control deadlines missed in a row ({tm.streak * self.period:.3f} s) "
                f"at t = {t:.3f} s"
            )

    def _record(self, t: float, q: Array, saturated: bool, y_d: Array) -> None:
        ctrl, rec = self.ctrl, self.rec
        if self.plant is not None:
            self.plant.set_cutting(ctrl.phase(t) == "cut")
        rec.t.append(t)
        rec.phase.append(ctrl.phase(t))
        rec.q.append(self.truth_q() if self.truth_q is not None else q.copy())
        rec.y_d.append(y_d.copy())
        rec.tau_sat.append(saturated)

    def _take_results(self, t: float) -> None:
        """The vision process's results that have arrived by the control time ``t`` (never
        waiting for one): each frame's records now, the newest state kept as bytes to adopt,
        its age and the gap since the last result counted."""
        tm = self.timing
        while self.res_r.poll(0):
            try:
                msg = pickle.loads(self.res_r.recv_bytes())
            except (EOFError, OSError):
                return
            if msg[0] == "end":
                return
            if msg[0] == "error":
                tm.vision_errors.append(msg[1])
                tm.frame_errors += 1
                raise _Stop(f"failed: {msg[1]}")
            res: VisionResult = msg[1]
            tm.frames += 1
            tm.ages.append(t - res.t)
            if res.took > tm.took_max:
                tm.took_max, tm.took_at = res.took, res.t
            tm.took.append(res.took)
            if tm.last_result is not None and t - tm.last_result > tm.gap_max:
                tm.gap_max, tm.gap_at = t - tm.last_result, t
            tm.last_result = t
            tm.frames_dropped = int(res.dropped)
            tm.frames_out_of_order = int(res.out_of_order)
            if res.models:
                self.adopter.learn(self.adopter.unpack(res.models))
            # the newest state supersedes the others not yet adopted, except those that carry
            # an object sent only once
            self.pending[:] = [x for x in self.pending if x[1]] + [(res.state, res.sticky)]
            self.last_frame = res.t
            if res.truth is not None:
                record_frame(self.rec, self.w, res.truth, res.report)

    # -- after the loop ------------------------------------------------------------------------
    def _finish(self) -> CutResult:
        rec, ctrl = self.rec, self.ctrl
        res = self.plant.finish() if self.plant is not None else None
        if res is not None and res.status and self.status in ("completed", "plant ended"):
            self.status = res.status
        if self.status == "plant ended":
            self.status = "failed: the plant process ended"
        rec.status = self.status
        rec.sim_time = rec.t[-1] if rec.t else 0.0
        if res is not None:
            rec.obj.take(res)
            rec.feat_rest_true = res.feat_rest_true
        if self.plant is not None:
            finish_record(rec, ctrl)
        else:  # on a rig the scenario's calibration is no truth: nothing to compare against
            rec.y = [np.full(6, np.nan) for _ in rec.t]
            rec.phases = ctrl.phases
            rec.calibration = {"mode": ctrl.c.calibration.mode}
            rec.material = {"note": ctrl.shared.material.note, "touch": dict(ctrl.shared.touch_report)}
        return CutResult(rec, self._figures(res), self.plant is not None)

    def _figures(self, res: Any) -> dict[str, Any]:
        tm = self.timing
        st = np.asarray(tm.starts) * 1e3
        cp = np.asarray(tm.computes) * 1e3
        wk = np.asarray(tm.works) * 1e3
        ag = np.asarray(tm.ages) * 1e3
        tk = np.asarray(tm.took) * 1e3
        n = len(st)
        return {
            "frames": tm.frames,
            "frame_errors": tm.frame_errors,
            "period_s": self.period,
            "command": self.robot.command_kind,
            "scheduler": "fifo" if self.realtime else "normal",
            "control_steps": n,
            "deadline_misses": int(tm.misses),
            "deadline_miss_pct": round(100.0 * tm.misses / n, 4) if n else None,
            "periods_skipped": int(tm.skipped),
            "jitter_ms": {"p50": _pct(st, 50), "p99": _pct(st, 99), "max": _pct(st, 100)},
            "compute_ms": {"p50": _pct(cp, 50), "p99": _pct(cp, 99), "max": _pct(cp, 100)},
            "period_work_ms": {"p50": _pct(wk, 50), "p99": _pct(wk, 99), "max": _pct(wk, 100)},
            "frame_age_ms": {"p50": _pct(ag, 50), "p99": _pct(ag, 99), "max": _pct(ag, 100)},
            "frame_compute_ms": {
                "p50": _pct(tk, 50),
                "p99": _pct(tk, 99),
                "max": _pct(tk, 100),
                "max_at_s": tm.took_at,
            },
            "frame_gap_max_ms": round(tm.gap_max * 1e3, 3),
            "frame_gap_at_s": None if tm.gap_at is None else round(tm.gap_at, 4),
            "frames_dropped": int(tm.frames_dropped),
            "frames_out_of_order": int(tm.frames_out_of_order),
            "encoder_faults": tm.encoder_faults[:5],
            "late_starts_s": list(self.ctrl.shared.vision.late_starts[:5]),
            "plant_lag_max_ms": round(float(res.lag_max) * 1e3, 3) if res is not None else None,
            "plant_lag_at_s": None if res is None or res.lag_at is None else round(float(res.lag_at), 3),
            "plant_step_max_ms": None if res is None else {k: round(v * 1e3, 3) for k, v in res.step_max.items()},
            "plant_slip_ms": round(float(res.slip) * 1e3, 3) if res is not None else None,
            "stale_command_steps": None if res is None else int(res.stale_steps),
            "object_waits": None if res is None else int(res.object_waits),
            "object_wait_ms": None if res is None else round(float(res.object_wait) * 1e3, 3),
            "stale_command_pct": _share(res.stale_steps, res.commanded_steps) if res is not None else None,
            "vision_errors": tm.vision_errors[:5],
        }


_NO_JOINTS = np.zeros(0)  # no reading before: no jump to check


def _share(k: int, n: int) -> float | None:
    """``k`` of ``n`` in percent, None if n is 0."""
    return round(100.0 * k / n, 4) if n else None


def _pct(x: Array, q: float) -> float | None:
    return round(float(np.percentile(x, q)), 4) if len(x) else None


def run_cut(
    scen: Scenario,
    robot: Robot,
    camera: FrameSource | Callable[[], FrameSource],
    *,
    plant: PlantProcess | None = None,
    duration: float | None = None,
    progress: bool = False,
    clock_t0: float | None = None,
    truth: Callable[[float], Capture | None] | None = None,
    truth_q: Callable[[], Array] | None = None,
    record: tuple[Path, str] | None = None,
) -> CutResult:
    """Run the controller of ``scen`` on ``robot`` and ``camera`` against the wall clock until
    its schedule ends (or ``duration`` s), a stop, or Ctrl-C.

    ``plant``: the simulated plant behind them (not started yet: its clock starts once the
    controller is built), whose truth goes into the records: ``truth(t)`` the truth at the
    capture of the frame captured at t (called in the vision process), ``truth_q()`` the true
    joint angles now. ``clock_t0``: the monotonic time the backends' times count from
    (hardware; default now). ``record``: (folder, its scenario.toml) to record every frame the
    vision process takes in (:class:`~viscut.recording.RecordingWriter`)."""
    return _Cut(scen, robot, camera, plant, duration, truth, truth_q, record).run(progress, clock_t0)
