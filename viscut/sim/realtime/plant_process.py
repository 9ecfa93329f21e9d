"""The simulated plant in its own process, stepping against the wall clock, and the
:class:`~viscut.io.base.Robot` and :class:`~viscut.io.base.FrameSource` on it.

Joint readings and commands cross in shared memory (:class:`~viscut.sim.realtime.shm.Seqlock`),
frames through a pipe, ``rates.vision_latency`` after their capture. The plant runs the same
stages as the lockstep loop (:class:`~viscut.sim.plant_side.SimPlant`: the object's update and
its records, the encoders, a frame's capture, the arm's step). The truth the metrics need (the
cut, the true joint angles, each frame's truth at capture) stays beside the controller's
inputs, never in them.
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import pickle
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.errors import one_line
from viscut.io.base import CommandKind, Frame, JointState
from viscut.plant.arm import ArmStopped
from viscut.plant.render import render
from viscut.scenario import Scenario, command_rate
from viscut.sim.plant_side import Capture, ObjectRecord, SimPlant
from viscut.sim.sched import fork, lower_priority
from viscut.sim.realtime.shm import Seqlock
from viscut.sim.scene import frame_view
from viscut.sim.world import build_world

Array = NDArray[np.float64]

__all__ = ["PlantProcess", "PlantRecord", "SimRobot", "SimCamera", "NICE_PLANT", "stale_command"]

#: how much lower the plant's process runs than the control thread (the plant stands for the
#: world: on a rig it is not on this computer)
NICE_PLANT = 19

_END = pickle.dumps(None)

#: s: a plant step later than this behind the wall clock sets the plant's clock back by its
#: lag instead of catching up. A world does not run fast to make up for a slow simulation:
#: catching up would run the plant's time faster than the wall clock's for a while, and the
#: frames' processing, which takes wall time, would be late by more plant time than a rig's.
SLIP = 0.00025

#: s: the plant process's GIL switch interval (see :class:`_ObjectThread`)
SWITCH_INTERVAL = 2e-4


@dataclass(kw_only=True)
class PlantRecord(ObjectRecord):
    """What the plant process records: the object's updates, and how it ran."""

    status: str | None = None  # why it ended early ("stopped: ...", "failed: plant: ...")
    lag_max: float = 0.0  # s: how far a step fell behind the wall clock at most
    lag_at: float | None = None  # s: the plant's time of that step
    step_max: dict[str, float] = field(default_factory=lambda: {"object": 0.0, "frame": 0.0, "arm": 0.0})
    slip: float = 0.0  # s: how far the plant's clock was set back in all (see SLIP)
    steps: int = 0
    #: arm steps taken on a stale command: the newest was computed from a reading more than two
    #: control periods less a step old, so the one a period later had not arrived in its period
    #: (the arm's side of a missed deadline)
    stale_steps: int = 0
    commanded_steps: int = 0  # arm steps taken on a command (after the first one arrived)
    object_waits: int = 0  # object updates the arm waited for: the one before was still solving
    object_wait: float = 0.0  # s: how long the arm waited for them in all
    frames_dropped: int = 0  # frames the camera's queue had no room for
    feat_rest_true: Array | None = None


class _Camera:
    """The plant's camera driver: frames leave through a sender thread, as a camera's driver
    buffers them, so the physics never waits for the reader."""

    def __init__(self, out: Any):
        self.out = out
        self.box: queue.Queue = queue.Queue(maxsize=8)
        threading.Thread(target=self._send, daemon=True, name="viscut-plant-camera").start()

    def _send(self) -> None:
        while True:
            m = self.box.get()
            try:
                self.out.send_bytes(m)
            except (OSError, BrokenPipeError):
                return
            if m == _END:
                return

    def put(self, cap: Capture, img: NDArray[np.uint8], rec: PlantRecord) -> None:
        try:
            self.box.put_nowait(pickle.dumps((cap, img), protocol=pickle.HIGHEST_PROTOCOL))
        except queue.Full:  # the reader is far behind: the camera drops the frame
            rec.frames_dropped += 1

    def end(self) -> None:
        try:
            self.box.put_nowait(_END)
        except Exception:
            pass


def _plant_main(
    scen: Scenario, state: Seqlock, cmd: Seqlock, flags, frames_out, result_out, t0_box, every_core: bool
) -> None:
    """The plant process: after its setup it says it is ready (``flags[1]``) and waits for
    the clock's start ``t0_box[0]`` (monotonic); then the physics is stepped against the wall
    clock, readings published at every step, frames rendered and sent
    ``rates.vision_latency`` after their capture, commands taken as they arrive, the object
    solved beside the steps (:class:`_ObjectThread`). Ends when ``flags[0]`` is set, and sends
    its records. ``every_core``: the process may run on the control thread's core too (it runs
    at a real-time priority)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the runner's to handle
    lower_priority(NICE_PLANT, every_core)
    rec = PlantRecord()
    camera: _Camera | None = None
    objects: _ObjectThread | None = None
    # the object's thread holds the GIL between its kernels: hand it back to the arm's steps
    # within a fraction of a step, not the interpreter's default 5 ms
    sys.setswitchinterval(SWITCH_INTERVAL)
    try:
        w = build_world(scen)
        plant = SimPlant(w, np.random.default_rng(scen.seed))
        plant.load_kernels()
        rec.feat_rest_true = plant.settle_rest()
        plant.draw_noise_bank()  # not in the first step
        r = scen.rates
        dt = plant.dt
        n_obj = max(int(round(r.physics_hz / r.object_hz)), 1)
        n_vis = max(int(round(r.physics_hz / r.vision_hz)), 1)
        period = 1.0 / command_rate(scen)
        cmd_from = -1.0  # the time of the reading the arm's command was computed from
        nv = w.arm.nv
        pending: deque = deque()
        last_seq = 0.0
        camera = _Camera(frames_out)
        objects = _ObjectThread(plant, rec)
        gc.collect()
        gc.freeze()
        flags[1] = 1.0  # ready
        while t0_box[0] == 0.0 and not flags[0]:
            time.sleep(0.001)
        t0 = float(t0_box[0])
        k = 0
        while not flags[0]:
            t = k * dt
            lag = time.monotonic() - (t0 + t)
            if lag < 0:
                time.sleep(-lag)
            else:
                if lag > rec.lag_max:
                    rec.lag_max, rec.lag_at = lag, t
                if lag > SLIP:
                    t0 += lag
                    rec.slip += lag
            if k % n_obj == 0:
                objects.request(t, plant.sim.q, bool(flags[2]))  # flags[2]: the controller cuts
            q_enc, qd_enc = plant.read_encoders()
            state.write(np.concatenate([[t, 0.0], q_enc, qd_enc, plant.sim.q]), stamp=1)
            if k % n_vis == 0:
                w0 = time.monotonic()
                cap = plant.capture(t, q_enc, qd_enc)
                img = render(
                    w.camera, frame_view(w, cap.scene), blur=scen.noise.blur, noise=cap.bank, noise_offset=cap.offset
                )
                cap.scene = ()  # the node positions are the plant's, not sent
                cap.bank = None
                pending.append((t + r.vision_latency, cap, img))
                _longest(rec, "frame", w0)
            while pending and pending[0][0] <= t + 1e-12:
                _, cap, img = pending.popleft()
                camera.put(cap, img, rec)
            seq, c = cmd.read()
            if seq != last_seq and seq > 0:
                last_seq = seq
                cmd_from = float(c[0])
                plant.command(c[1 : 1 + nv])
            try:
                if last_seq > 0:  # before its first command the arm is held where it is
                    rec.commanded_steps += 1
                    rec.stale_steps += int(stale_command(cmd_from, t, period, dt))
                    w0 = time.monotonic()
                    plant.step_arm()
                    _longest(rec, "arm", w0)
            except ArmStopped as e:
                rec.status = f"stopped: {e}"
                break
            k += 1
        rec.steps = k
    except BaseException as e:  # the runner reports it and stops the controller
        rec.status = f"failed: plant: {type(e).__name__}: {one_line(e)}"
    finally:
        if objects is not None:
            objects.stop()
        flags[3] = 1.0  # ended
        # the records first (the runner waits for them); the camera's end only if its queue has
        # room: nothing here may block on a pipe nobody reads any more
        try:
            result_out.send(rec)
        except (OSError, BrokenPipeError):
            pass
        if camera is not None:
            camera.end()


class _ObjectThread:
    """The object's updates beside the arm's steps: a thread solves the object at the knife
    pose of the step that asked (the solver's kernels release the GIL), while the arm steps on
    with the last update's reaction on the blade. An update is due every object period, as in
    the lockstep loop; one asked for while the one before is still solving waits for it
    (``rec.object_waits``), so the blade's reaction is never more than one object period
    older than in the lockstep loop."""

    def __init__(self, plant: SimPlant, rec: PlantRecord):
        self.plant, self.rec = plant, rec
        self._job: tuple[float, Array, bool] | None = None
        self._ready = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._quit = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="viscut-plant-object")
        self._thread.start()

    def request(self, t: float, q: Array, cutting: bool) -> None:
        if not self._idle.is_set():  # the update before is still solving: the world waits
            w0 = time.monotonic()
            self._idle.wait()
            self.rec.object_waits += 1
            self.rec.object_wait += time.monotonic() - w0
        if self.error is not None:
            raise self.error
        self._idle.clear()
        self._job = (t, q, cutting)
        self._ready.set()

    def _run(self) -> None:
        while True:
            self._ready.wait()
            self._ready.clear()
            if self._quit or self._job is None:
                return
            t, q, cutting = self._job
            w0 = time.monotonic()
            try:
                self.plant.update_and_record(t, self.rec, cutting, q=q)
            except BaseException as e:  # the main loop raises it at its next request
                self.error = e
            _longest(self.rec, "object", w0)
            self._idle.set()

    def stop(self) -> None:
        """Wait for the update being solved, then end the thread."""
        self._idle.wait(timeout=30.0)
        self._quit = True
        self._ready.set()
        self._thread.join(timeout=5.0)


def stale_command(cmd_from: float, t: float, period: float, dt: float) -> bool:
    """Whether the arm's step at ``t`` runs on a stale command: the newest one arrived was
    computed from the reading at ``cmd_from``, and the reading one control ``period`` after
    it (at the latest ``t - period``, give or take the plant's step ``dt``) has had its period
    to send a newer one."""
    return cmd_from < t - (2.0 * period - dt) - 0.5 * dt


def _longest(rec: PlantRecord, stage: str, w0: float) -> None:
    """The wall time since ``w0`` kept if it is the longest ``stage`` has taken."""
    d = time.monotonic() - w0
    if d > rec.step_max[stage]:
        rec.step_max[stage] = d


class PlantProcess:
    """The plant of scenario ``scen`` stepping in real time in a forked process; its robot and
    camera are :meth:`robot` and :meth:`camera`."""

    def __init__(self, scen: Scenario, nv: int):
        self.scen = scen
        ctx = mp.get_context("fork")
        self.nv = nv
        # t (the plant's clock), the monotonic time it was published, q_enc, qd_enc, q (the
        # truth, for the records)
        self.state = Seqlock(ctx, 2 + 3 * nv)
        self.cmd = Seqlock(ctx, 1 + nv)  # the time of the reading it was computed from, u
        self.flags = ctx.RawArray("d", 4)  # stop, ready, cutting, ended
        self._frames_r, frames_w = ctx.Pipe(duplex=False)
        self._result_r, result_w = ctx.Pipe(duplex=False)
        self.t0 = time.monotonic() + 3600.0  # set at start
        self._ctx = ctx
        self._ends = (frames_w, result_w)
        self._proc: Any = None

    def launch(self, every_core: bool = False) -> None:
        """Fork the plant (it builds itself and waits for :meth:`start`); ``every_core``: it may
        use the control thread's core too (see :func:`viscut.sim.sched.lower_priority`)."""
        if self._proc is not None:
            return
        frames_w, result_w = self._ends
        t0_box = self._t0_box = self._ctx.RawArray("d", 1)
        # the plant's clock starts once the plant is ready (its setup takes about a second), so
        # that its first steps are not run late
        args = (self.scen, self.state, self.cmd, self.flags, frames_w, result_w, t0_box, every_core)
        self._proc = fork(self._ctx, _plant_main, args, "viscut-plant")
        frames_w.close()
        result_w.close()

    def start(self, lead: float = 0.5) -> float:
        """Start the plant's clock ``lead`` s after it is ready (launching it if need be);
        returns that monotonic time."""
        self.launch()
        deadline = time.monotonic() + 120.0
        while not self.flags[1] and not self.flags[3]:
            if time.monotonic() > deadline or not self._proc.is_alive():
                break
            time.sleep(0.005)
        self.t0 = time.monotonic() + lead
        self._t0_box[0] = self.t0
        return self.t0

    def wait_first_reading(self, timeout: float = 10.0) -> None:
        """Until the plant's first reading is published (or it ended)."""
        end = time.monotonic() + timeout
        while self.state.read()[0] == 0 and not self.ended and time.monotonic() < end:
            time.sleep(0.0005)

    def robot(self, period: float, kind: CommandKind) -> SimRobot:
        return SimRobot(self, period, kind)

    def camera(self, size: tuple[int, int]) -> SimCamera:
        return SimCamera(self, size)

    @property
    def ended(self) -> bool:
        return bool(self.flags[3])

    def set_cutting(self, on: bool) -> None:
        self.flags[2] = 1.0 if on else 0.0

    def read_truth(self) -> Array:
        """The plant's true joint angles now (for the run's records, never the controller's)."""
        _, v = self.state.read()
        n = self.nv
        return v[2 + 2 * n : 2 + 3 * n].copy()

    def finish(self, timeout: float = 10.0) -> PlantRecord | None:
        """Stop the plant and return its records (None if it never sent them)."""
        self.flags[0] = 1.0
        res: PlantRecord | None = None
        if self._proc is None:
            return res
        end = time.monotonic() + timeout
        try:
            while time.monotonic() < end:
                # frames still in flight are drained, so the plant never blocks on a full pipe
                while self._frames_r.poll(0):
                    self._frames_r.recv_bytes()
                if self._result_r.poll(0.01):
                    res = self._result_r.recv()
                    break
        except (EOFError, OSError):
            pass
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():  # its camera thread blocked on the frames' pipe, say
            self._proc.kill()
            self._proc.join(timeout=5.0)
        return res


class SimRobot:
    """The :class:`~viscut.io.base.Robot` Protocol on the plant process's arm."""

    def __init__(self, plant: PlantProcess, period: float, kind: CommandKind):
        self.plant = plant
        self._period = float(period)
        self._kind: CommandKind = kind
        self._next: float | None = None
        self._read_t = 0.0  # the plant's time of the last reading
        self._stopped = False

    @property
    def command_kind(self) -> CommandKind:
        return self._kind

    @property
    def period(self) -> float:
        return self._period

    @property
    def n_joints(self) -> int:
        return self.plant.nv

    def read(self) -> JointState:
        _, v = self.plant.state.read()
        n = self.plant.nv
        self._read_t = float(v[0])
        return JointState(self._read_t, v[2 : 2 + n].copy(), v[2 + n : 2 + 2 * n].copy())

    def command(self, u: Array) -> None:
        if self._stopped:
            return
        self.plant.cmd.write(np.concatenate([[self._read_t], np.asarray(u, float)]))

    def wait_period(self) -> float:
        """Block until the plant's clock reaches the next period; returns the monotonic time the
        plant published that step (the tick the period's jitter counts from). The controller
        keeps the plant's time, as it keeps a real arm's: a plant that falls behind the wall
        clock (its object's solves during the cut on a busy machine) slows the run down, it
        does not squeeze the periods. The next period is one period after the reading this
        returns: a loop that fell behind wakes on the newest reading, as on a real arm, and
        never runs a period again on a reading it has had."""
        st = self.plant.state
        if self._next is None:
            _, v = st.read()
            self._next = float(v[0])
        while True:
            _, v = st.read()
            if v[0] >= self._next - 1e-9 or self.plant.ended:
                self._next = float(v[0]) + self._period
                return float(v[1])
            time.sleep(0.0001)

    def stop(self) -> None:
        """Hold the arm: a zero velocity (velocity mode), or the last torque replaced by none
        (the plant then ends)."""
        if self._stopped:
            return
        if self._kind == "velocity":
            self.command(np.zeros(self.plant.nv))
        self._stopped = True


class SimCamera:
    """The :class:`~viscut.io.base.FrameSource` Protocol on the plant process's camera. Each
    frame comes with the encoders and the wrist sensor at capture; the truth at capture is
    kept aside for the records (:meth:`truth_at`)."""

    def __init__(self, plant: PlantProcess, size: tuple[int, int]):
        self.plant = plant
        self._size = size
        self._truth: dict[float, Capture] = {}
        self._dropped = 0
        self._ended = False

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def ended(self) -> bool:
        return self._ended

    @property
    def dropped(self) -> int:
        """Frames skipped because a newer one had arrived."""
        return self._dropped

    def truth_at(self, t: float) -> Capture | None:
        """The plant's truth at the capture of the frame captured at ``t`` (once)."""
        return self._truth.pop(t, None)

    def grab(self, timeout: float = 1.0) -> Frame | None:
        """The newest frame that has arrived (older ones are counted in :attr:`dropped`), or None."""
        r = self.plant._frames_r
        if self._ended:
            return None
        try:
            if not r.poll(timeout):
                return None
            msg = pickle.loads(r.recv_bytes())
            while msg is not None and r.poll(0):
                nxt = pickle.loads(r.recv_bytes())
                if nxt is None:
                    break
                self._dropped += 1
                msg = nxt
        except (EOFError, OSError):
            self._ended = True
            return None
        if msg is None:
            self._ended = True
            return None
        cap, img = msg
        self._truth[cap.t] = cap
        return Frame(cap.t, img, JointState(cap.t, cap.q, cap.qd, cap.force))

    def close(self) -> None:
        self._ended = True
