"""``viscut cut``: the controller against wall-clock time, on a robot and a camera behind the
Protocols of :mod:`viscut.io.base`.

The controller's two paths run in two processes, each with its own copy of the controller
built from the scenario (Python threads share one interpreter lock, and a vision thread held
the control loop past its deadlines):

* the **control loop** (this process, pinned to the first core) wakes at every robot period
  (:meth:`~viscut.io.base.Robot.wait_period`), reads the joints, computes the command
  (:meth:`~viscut.controller.side.ControllerSide.control`), checks it against the speed
  limits and the workspace box, and sends it. With half the period left it then takes the
  vision's results that have arrived, without waiting for any, and adopts the newest
  (:meth:`~viscut.controller.side.ControllerSide.adopt_frame_state`).
* the **vision process** takes each frame (the newest, when frames queue up), runs
  :meth:`~viscut.controller.side.ControllerSide.on_frame` on its copy and sends back the state
  the frame left for the control path
  (:meth:`~viscut.controller.side.ControllerSide.frame_state`). A state that brings an object
  sent only once (a calibration, the calibration motion, the visual controller) is never
  skipped.

With ``--robot sim --camera sim`` the plant runs in a third process (:class:`PlantProcess`),
stepping the physics against the wall clock; joint readings and commands cross in shared
memory and frames through a pipe, ``rates.vision_latency`` after their capture. The truth the
metrics need (the cut, the true joint angles) comes back from the plant process beside the
controller's inputs, never through them.

The arm is stopped (``Robot.stop``) on Ctrl-C, on a command outside the limits or the
workspace, on missed deadlines in a row for ``MISS_STREAK`` s, and when no frame arrives for the
controller's ``max_blind`` during the plunge or the cut (the controller then withdraws the
knife first).
"""

from __future__ import annotations

import gc
import multiprocessing as mp
import os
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

from viscut.controller.side import ControllerSide
from viscut.controller.state import Shared
from viscut.errors import RunFailed, interrupt, one_line
from viscut.io.base import CommandKind, Frame, FrameSource, JointState, Robot, command_problem
from viscut.plant.arm import ArmStopped
from viscut.plant.render import render
from viscut.scenario import Scenario, command_rate
from viscut.sim.frame_path import _dumps, _known_models, _loads, _model_list, _new_models
from viscut.sim.loop import RunRecord, finish_record, record_frame
from viscut.sim.plant_side import Capture, SimPlant
from viscut.sim.scene import frame_view
from viscut.sim.world import World, build_world

Array = NDArray[np.float64]

__all__ = ["PlantProcess", "SimRobot", "SimCamera", "CutResult", "run_cut", "workspace_box", "MISS_STREAK"]

#: s: control deadlines missed in a row for this long stop the arm
MISS_STREAK = 0.05
#: how much lower the plant's process runs than the control thread (the plant stands for the
#: world: on a rig it is not on this computer) and how much lower the vision process runs
NICE_PLANT = 19
NICE_VISION = 0


# -- the simulated plant in its own process ----------------------------------------------------
_END = pickle.dumps(None)


def _cores() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return []


def _control_core() -> set[int] | None:
    """Keep the control thread's process on the first core it may use, the others for the
    plant and the vision (a core of its own is what a real-time host gives its control loop);
    returns the previous set, or None if there is only one core."""
    cores = _cores()
    if len(cores) < 2:
        return None
    before = set(cores)
    os.sched_setaffinity(0, {cores[0]})
    return before


def _other_cores() -> None:
    cores = _cores()
    if len(cores) >= 2:
        os.sched_setaffinity(0, set(cores[1:]))


def _lower_priority(by: int) -> None:
    """Run this process ``by`` nice levels below the control thread's (no privileges needed),
    so that the control thread preempts it when both cores are busy."""
    _other_cores()
    if by <= 0:
        return
    try:
        os.nice(by)
    except OSError:  # pragma: no cover - a platform without nice
        pass


class _Seqlock:
    """A shared array of doubles written by one process and read by others without a lock or a
    wait: two slots written in turn, each with a write counter (odd while a write is under
    way) and the write's number. A reader takes the newest complete slot (a writer preempted
    mid-write never holds a reader up: the other slot is whole)."""

    def __init__(self, ctx, n: int):
        self.n = n
        self.w = n + 2  # counter, write number, values
        self.a = ctx.RawArray("d", 2 * self.w)
        self._k = 0

    def write(self, vals: Array, stamp: int | None = None) -> None:
        """Publish ``vals``; ``stamp``: the index of a value to set to the monotonic time at
        the moment the write completes (when a reader can first see it)."""
        a = self.a
        self._k += 1
        i = (self._k % 2) * self.w
        a[i] += 1.0
        a[i + 1] = float(self._k)
        a[i + 2 : i + self.w] = vals.tolist()
        if stamp is not None:
            a[i + 2 + stamp] = time.monotonic()
        a[i] += 1.0

    def read(self) -> tuple[float, Array]:
        """(write number, values) of the newest complete write; (0, zeros) before any."""
        a, w = self.a, self.w
        while True:
            best: tuple[float, Array] | None = None
            for i in (0, w):
                c = a[i]
                if c % 2 == 0:
                    k = a[i + 1]
                    v = np.array(a[i + 2 : i + w])
                    if a[i] == c and (best is None or k > best[0]):
                        best = (k, v)
            if best is not None:
                return best
            time.sleep(0)  # both slots changed under the read: read again


def _plant_main(scen: Scenario, state: _Seqlock, cmd: _Seqlock, flags, frames_out, result_out, t0_box) -> None:
    """The plant process: after its setup it says it is ready (``flags[1]``) and waits for
    the clock's start ``t0_box[0]`` (monotonic); then the physics is stepped against the wall
    clock, readings published at every step, frames rendered and sent
    ``rates.vision_latency`` after their capture, commands taken as they arrive. Ends when
    ``flags[0]`` is set, and sends its records."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the runner's to handle
    _lower_priority(NICE_PLANT)
    rec: dict[str, Any] = {
        "t_obj": [],
        "force": [],
        "cut_t": [],
        "cut_depth": [],
        "cut_dev": [],
        "cut_s": [],
        "cut_material": [],
        "solve_iters": [],
        "solve_unconverged": 0,
        "springs_cut": 0,
        "status": None,
        "lag_max": 0.0,
        "steps": 0,
    }
    try:
        w = build_world(scen)
        plant = SimPlant(w, np.random.default_rng(scen.seed))
        plant.load_kernels()
        rec["feat_rest_true"] = plant.settle_rest()
        r = scen.rates
        dt = plant.dt
        n_obj = max(int(round(r.physics_hz / r.object_hz)), 1)
        n_vis = max(int(round(r.physics_hz / r.vision_hz)), 1)
        nv = w.arm.nv
        pending: deque = deque()
        last_seq = 0.0
        # frames leave through a sender thread, as a camera's driver buffers them: the physics
        # never waits for the reader
        outbox: queue.Queue = queue.Queue(maxsize=8)

        def send() -> None:
            while True:
                m = outbox.get()
                try:
                    frames_out.send_bytes(m)
                except (OSError, BrokenPipeError):
                    return
                if m == _END:
                    return

        sender = threading.Thread(target=send, daemon=True, name="viscut-plant-camera")
        sender.start()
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
                rec["lag_max"] = max(rec["lag_max"], lag)
            if k % n_obj == 0:
                rep = plant.update_object(t)
                if rep.rounds:
                    rec["solve_iters"].append(rep.result.iterations)
                    rec["solve_unconverged"] += int(not rep.result.converged)
                rec["springs_cut"] += rep.cut
                rec["t_obj"].append(t)
                rec["force"].append(plant.f_w.copy())
                if flags[2]:  # the controller's phase is the cut: the cut measured
                    cs = plant.measure()
                    for key, v in (
                        ("cut_t", t),
                        ("cut_depth", cs.depth),
                        ("cut_dev", cs.deviation),
                        ("cut_s", cs.arclength),
                        ("cut_material", cs.material),
                    ):
                        rec[key].append(v)
            q_enc, qd_enc = plant.read_encoders()
            state.write(np.concatenate([[t, 0.0], q_enc, qd_enc, plant.sim.q]), stamp=1)
            if k % n_vis == 0:
                cap = plant.capture(t, q_enc, qd_enc)
                img = render(
                    w.camera, frame_view(w, cap.scene), blur=scen.noise.blur, noise=cap.bank, noise_offset=cap.offset
                )
                cap.scene = ()  # the node positions are the plant's, not sent
                cap.bank = None
                pending.append((t + r.vision_latency, cap, img))
            while pending and pending[0][0] <= t + 1e-12:
                _, cap, img = pending.popleft()
                try:
                    outbox.put_nowait(pickle.dumps((cap, img), protocol=pickle.HIGHEST_PROTOCOL))
                except queue.Full:  # the reader is far behind: the camera drops the frame
                    rec["frames_dropped"] = rec.get("frames_dropped", 0) + 1
            seq, c = cmd.read()
            if seq != last_seq and seq > 0:
                last_seq = seq
                plant.command(c[1 : 1 + nv])
            try:
                if last_seq > 0:  # before its first command the arm is held where it is
                    plant.step_arm()
            except ArmStopped as e:
                rec["status"] = f"stopped: {e}"
                break
            k += 1
        rec["steps"] = k
    except BaseException as e:  # the runner reports it and stops the controller
        rec["status"] = f"failed: plant: {type(e).__name__}: {one_line(e)}"
    finally:
        flags[3] = 1.0  # ended
        # the records first (the runner waits for them); the camera's end only if its queue has
        # room: nothing here may block on a pipe nobody reads any more
        try:
            result_out.send(rec)
        except (OSError, BrokenPipeError):
            pass
        try:
            outbox.put_nowait(_END)
        except Exception:
            pass


class PlantProcess:
    """The plant of scenario ``scen`` stepping in real time in a forked process; its robot and
    camera are :meth:`robot` and :meth:`camera`."""

    def __init__(self, scen: Scenario, nv: int):
        self.scen = scen
        ctx = mp.get_context("fork")
        self.nv = nv
        # t (the plant's clock), the monotonic time it was published, q_enc, qd_enc, q (the
        # truth, for the records)
        self.state = _Seqlock(ctx, 2 + 3 * nv)
        self.cmd = _Seqlock(ctx, 1 + nv)  # t_sent, u
        self.flags = ctx.RawArray("d", 4)  # stop, ready, cutting, ended
        self._frames_r, frames_w = ctx.Pipe(duplex=False)
        self._result_r, result_w = ctx.Pipe(duplex=False)
        self.t0 = time.monotonic() + 3600.0  # set at start
        self._ctx = ctx
        self._ends = (frames_w, result_w)
        self._proc: Any = None

    def launch(self) -> None:
        """Fork the plant (it builds itself and waits for :meth:`start`)."""
        import cv2

        if self._proc is not None:
            return
        frames_w, result_w = self._ends
        t0_box = self._t0_box = self._ctx.RawArray("d", 1)
        n_cv = cv2.getNumThreads()
        cv2.setNumThreads(1)
        sys.stdout.flush()
        sys.stderr.flush()
        # the plant's clock starts once the plant is ready (its setup takes about a second), so
        # that its first steps are not run late
        self._proc = self._ctx.Process(
            target=_plant_main,
            daemon=True,
            name="viscut-plant",
            args=(self.scen, self.state, self.cmd, self.flags, frames_w, result_w, t0_box),
        )
        try:
            self._proc.start()
        finally:
            cv2.setNumThreads(n_cv)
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

    def robot(self, period: float, kind: CommandKind) -> SimRobot:
        return SimRobot(self, period, kind)

    def camera(self, size: tuple[int, int]) -> SimCamera:
        return SimCamera(self, size)

    @property
    def ended(self) -> bool:
        return bool(self.flags[3])

    def set_cutting(self, on: bool) -> None:
        self.flags[2] = 1.0 if on else 0.0

    def finish(self, timeout: float = 10.0) -> dict[str, Any]:
        """Stop the plant and return its records."""
        self.flags[0] = 1.0
        res: dict[str, Any] = {}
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
        return JointState(float(v[0]), v[2 : 2 + n].copy(), v[2 + n : 2 + 2 * n].copy())

    def read_truth(self) -> Array:
        """The plant's true joint angles now (for the run's records, never the controller's)."""
        _, v = self.plant.state.read()
        n = self.plant.nv
        return v[2 + 2 * n : 2 + 3 * n].copy()

    def command(self, u: Array) -> None:
        if self._stopped:
            return
        self.plant.cmd.write(np.concatenate([[time.monotonic() - self.plant.t0], np.asarray(u, float)]))

    def wait_period(self) -> float:
        """Block until the plant's clock reaches the next period; returns the monotonic time the
        plant published that step (the tick the period's jitter counts from). The controller
        keeps the plant's time, as it keeps a real arm's: a plant that falls behind the wall
        clock (its object's solves during the cut on a busy machine) slows the run down, it
        does not squeeze the periods."""
        st = self.plant.state
        if self._next is None:
            _, v = st.read()
            self._next = float(v[0])
        else:
            self._next += self._period
        while True:
            _, v = st.read()
            if v[0] >= self._next - 1e-9 or self.plant.ended:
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
    kept aside for the records (:attr:`truth`)."""

    def __init__(self, plant: PlantProcess, size: tuple[int, int]):
        self.plant = plant
        self._size = size
        self.truth: dict[float, Capture] = {}
        self.dropped = 0
        self._ended = False

    @property
    def size(self) -> tuple[int, int]:
        return self._size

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
                self.dropped += 1
                msg = nxt
        except (EOFError, OSError):
            self._ended = True
            return None
        if msg is None:
            self._ended = True
            return None
        cap, img = msg
        self.truth[cap.t] = cap
        return Frame(cap.t, img, JointState(cap.t, cap.q, cap.qd, cap.force))

    def close(self) -> None:
        self._ended = True


# -- the runner --------------------------------------------------------------------------------
def workspace_box(w: World) -> tuple[Array, Array]:
    """Where the knife's cutting point may go (robot base, m): the believed object's top face
    with 0.3 m around it, from the cut's depth (plus 1 cm) below the top to 0.5 m above it."""
    c = w.controller_setup
    pts = c.mesh.node_rest @ c.T_world_obj[:3, :3].T + c.T_world_obj[:3, 3]
    top = float(pts[:, 2].max())
    lo = np.array([pts[:, 0].min() - 0.3, pts[:, 1].min() - 0.3, top - c.depth - 0.01])
    hi = np.array([pts[:, 0].max() + 0.3, pts[:, 1].max() + 0.3, top + 0.5])
    return lo, hi


class _Readings:
    """The latest joint readings in shared memory (a ring), for a camera whose frames come
    without their own: the vision process takes the one nearest each capture."""

    SIZE = 256

    def __init__(self, ctx, nv: int):
        self.nv = nv
        self.a = ctx.RawArray("d", self.SIZE * (1 + 2 * nv))
        self.count = ctx.RawValue("q", 0)

    def write(self, js: JointState) -> None:
        i = self.count.value % self.SIZE
        w = 1 + 2 * self.nv
        self.a[i * w : (i + 1) * w] = [js.t, *js.q.tolist(), *js.qd.tolist()]
        self.count.value += 1

    def latest_t(self) -> float | None:
        n = self.count.value
        if n == 0:
            return None
        return float(self.a[((n - 1) % self.SIZE) * (1 + 2 * self.nv)])

    def nearest(self, t: float) -> JointState | None:
        n = min(self.count.value, self.SIZE)
        if n == 0:
            return None
        w = 1 + 2 * self.nv
        A = np.frombuffer(self.a, dtype=float).reshape(self.SIZE, w)[:n].copy()
        i = int(np.argmin(np.abs(A[:, 0] - t)))
        return JointState(float(A[i, 0]), A[i, 1 : 1 + self.nv], A[i, 1 + self.nv :])


def _vision_main(scen: Scenario, period: float, camera, ring: _Readings, out, parent_end) -> None:
    """The vision process: its own copy of the controller, built from the scenario as the
    control process builds its own; each frame from ``camera`` (or from ``camera()``, a
    factory called here) through it, and the state it leaves sent to the control process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _lower_priority(NICE_VISION)
    parent_end.close()
    try:
        ctrl = ControllerSide(build_world(scen).controller_setup, period)
    except Exception as e:
        out.send_bytes(pickle.dumps(("error", f"{type(e).__name__}: {one_line(e)}")))
        return
    out.send_bytes(pickle.dumps(("ids", [id(o) for o in _model_list(ctrl)])))
    known = _known_models(ctrl)
    sent: dict = ctrl.shared.first_sent()
    try:
        cam = camera() if callable(camera) and not hasattr(camera, "grab") else camera
    except Exception as e:
        out.send_bytes(pickle.dumps(("error", f"camera: {type(e).__name__}: {one_line(e)}")))
        return
    ema, n = 0.0, 0
    while True:
        try:
            fr = cam.grab(timeout=0.5)
        except Exception as e:
            out.send_bytes(pickle.dumps(("error", f"camera: {type(e).__name__}: {one_line(e)}")))
            return
        if fr is None:
            if getattr(cam, "_ended", False):
                out.send_bytes(pickle.dumps(("end",)))
                return
            continue
        js = fr.joints if fr.joints is not None else ring.nearest(fr.t)
        if js is None:
            continue
        t_start = time.monotonic()
        # the results act about ``ema`` s (the last frames' processing time) from the latest
        # joint reading, on the robot's clock
        now = ring.latest_t()
        try:
            rep = ctrl.on_frame(fr.t, fr.image, js.q, js.qd, t_now=(fr.t if now is None else now) + ema, force=js.force)
            st = ctrl.frame_state(sent)
            new = _new_models(st, known)
            # new models (a calibration's arm and camera) travel once, on their own, so that a
            # state the control thread skips does not take them with it
            new_b = _dumps(new, known) if new else b""
            known.update(new)
            # a state that replaces one of the objects sent once (Shared.ONCE) must not be
            # skipped by the control thread: it says so
            sticky = any(n in st for n in Shared.ONCE)
            inner = (new_b, _dumps(st, known), sticky)
            cap = getattr(cam, "truth", {}).pop(fr.t, None)
            note = (rep, cap, getattr(cam, "dropped", 0))
        except Exception as e:
            out.send_bytes(pickle.dumps(("error", f"{type(e).__name__}: {one_line(e)} at t = {fr.t:.3f} s")))
            return
        took = time.monotonic() - t_start
        ema = took if n == 0 else 0.8 * ema + 0.2 * took
        n += 1
        try:
            out.send_bytes(pickle.dumps(("ok", fr.t, inner, note), protocol=pickle.HIGHEST_PROTOCOL))
        except (OSError, BrokenPipeError):
            return


@dataclass
class CutResult:
    """What ``viscut cut`` recorded: the run record (as ``viscut run``'s, with the plant's truth
    when the plant is simulated) and the real-time figures."""

    rec: RunRecord
    realtime: dict[str, Any] = field(default_factory=dict)
    simulated: bool = True


def run_cut(
    scen: Scenario,
    robot: Robot,
    camera: FrameSource,
    *,
    plant: PlantProcess | None = None,
    duration: float | None = None,
    progress: bool = False,
    clock_t0: float | None = None,
) -> CutResult:
    """Run the controller of ``scen`` on ``robot`` and ``camera`` against the wall clock until
    its schedule ends (or ``duration`` s), a stop, or Ctrl-C.

    ``plant``: the simulated plant behind them (not started yet: its clock starts once the
    controller is built), whose truth goes into the records. ``clock_t0``: the monotonic time
    the backends' times count from (hardware; default now)."""
    w = build_world(scen)
    period = robot.period
    ctx = mp.get_context("fork")
    # the plant and the vision are forked first, while this process is small: a fork copies its
    # pages on their next write, and pages written in the control loop after a fork late in
    # the setup stalled it for milliseconds. Each child builds its own part from the scenario.
    ring = _Readings(ctx, robot.n_joints)
    res_r, res_w = ctx.Pipe(duplex=False)
    vproc = ctx.Process(
        target=_vision_main, daemon=True, name="viscut-vision", args=(scen, period, camera, ring, res_w, res_r)
    )
    import cv2

    n_cv = cv2.getNumThreads()
    cv2.setNumThreads(1)  # OpenCV's thread pool does not survive a fork
    try:
        vproc.start()
    finally:
        cv2.setNumThreads(n_cv)
    res_w.close()
    if plant is not None:
        plant.launch()
    try:
        ctrl = ControllerSide(w.controller_setup, period)
    except Exception as e:
        vproc.terminate()
        if plant is not None:
            plant.finish(timeout=1.0)
        raise RunFailed(f"setting up the controller: {type(e).__name__}: {one_line(e)}") from e
    # the vision's models (the arm and camera objects its states refer to) map onto ours
    known: dict = {}
    if res_r.poll(120.0):
        msg = pickle.loads(res_r.recv_bytes())
        if msg[0] == "ids":
            known = {i: o for i, o in zip(msg[1], _model_list(ctrl))}
        elif msg[0] == "error":
            vproc.terminate()
            if plant is not None:
                plant.finish(timeout=1.0)
            raise RunFailed(f"setting up the vision: {msg[1]}")
    rec = RunRecord(w, duration=duration, frame_path="process")
    rec.controller = ctrl
    lo, hi = workspace_box(w)

    def cutting_point(q: Array) -> Array:
        return ctrl.arm.knife_pose(q)[:3, 3]

    t0 = clock_t0 if clock_t0 is not None else time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    pending: list = []  # frames' results not yet adopted: (state bytes, sticky)
    done = threading.Event()
    status: list[str] = ["completed"]
    rt: dict[str, Any] = {"frames": 0, "frame_errors": 0}
    vision_err: list = []
    last_frame = [None]  # the capture time of the last frame processed

    def stop_with(why: str) -> None:
        if status[0] == "completed":
            status[0] = why
        done.set()

    n_results = [0]

    def take_results() -> None:
        """The vision process's results that have arrived (never waiting for one): each
        frame's records now, the newest state kept as bytes to adopt."""
        while res_r.poll(0):
            try:
                data = res_r.recv_bytes()
            except (EOFError, OSError):
                return
            msg = pickle.loads(data)
            if msg[0] == "end":
                return
            if msg[0] == "error":
                vision_err.append(msg[1])
                rt["frame_errors"] += 1
                stop_with(f"failed: {msg[1]}")
                return
            _, t_c, inner, (rep, cap, dropped) = msg
            n_results[0] += 1
            rt["frames"] = n_results[0]
            rt["frames_dropped"] = int(dropped)
            new_b, st_b, sticky = inner
            if new_b:
                known.update(_loads(new_b, known))
            # the newest state supersedes the others not yet adopted, except those that carry
            # an object sent only once
            pending[:] = [x for x in pending if x[1]] + [(st_b, sticky)]
            last_frame[0] = t_c
            if cap is not None:
                record_frame(rec, w, cap, rep)

    starts: list[float] = []
    computes: list[float] = []
    misses = 0
    streak = 0
    sim_robot = isinstance(robot, SimRobot)
    gc.collect()
    gc.freeze()
    gc.disable()  # a full collection would stop the control loop for 15-30 ms
    if plant is not None:  # the plant's clock starts now that the controller is all set up
        t0 = plant.start()
        wait_until = time.monotonic() + 10.0
        while plant.state.read()[0] == 0 and not plant.ended and time.monotonic() < wait_until:
            time.sleep(0.0005)  # the plant's first reading
    cores_before = _control_core()
    k = 0
    t_end = lambda: ctrl.phases.t_end if duration is None else min(duration, ctrl.phases.t_end)  # noqa: E731
    t_first = clock()
    last_prog = -1.0
    try:
        with interrupt.installed():
            while not done.is_set():
                t_sched = robot.wait_period()  # the tick, monotonic time
                t_wake = time.monotonic()
                starts.append(t_wake - t_sched)
                if interrupt.requested:
                    stop_with("stopped: interrupted")
                    break
                if plant is not None and plant.ended:
                    stop_with("plant ended")
                    break
                js = robot.read()
                ring.write(js)
                t = js.t
                # no frame at all for max_blind during the plunge or the cut: withdraw and stop
                seen = last_frame[0]
                if (
                    ctrl.phase(t) in ("plunge", "cut")
                    and ctrl.safe_stop is None
                    and (seen is None or t - seen > ctrl.safety.max_blind)
                ):
                    ctrl.begin_safe_stop(
                        t, js.q, f"vision lost at t = {t:.3f} s (no frame for {ctrl.safety.max_blind:g} s)"
                    )
                out, y_d = ctrl.control(t, js.q, js.qd)
                u = out.command(robot.command_kind)
                arm = ctrl.arm  # the current calibration's (the knife mount)
                why = command_problem(
                    robot.command_kind, u, period, arm.qd_limit, arm.tau_limit, js.q, (lo, hi), cutting_point
                )
                if why is not None:
                    robot.stop()
                    stop_with(f"stopped: command refused: {why} at t = {t:.3f} s")
                    break
                robot.command(u)
                t_done = time.monotonic()
                computes.append(t_done - t_wake)
                # the frames' results that have arrived, the newest adopted after the command: it
                # acts from the next period on (the frame's capture time and encoders are in it)
                # (only with half the period left: a late period puts them off to the next)
                if time.monotonic() - t_sched < 0.5 * period:
                    take_results()
                if pending and time.monotonic() - t_sched < 0.5 * period:
                    for st_b, _ in pending:
                        ctrl.adopt_frame_state(_loads(st_b, known))
                    pending.clear()
                if t_done > t_sched + period:
                    misses += 1
                    streak += 1
                    if streak * period >= MISS_STREAK:
                        robot.stop()
                        stop_with(
                            f"stopped: {streak} control deadlines missed in a row ({streak * period:.3f} s) "
                            f"at t = {t:.3f} s"
                        )
                        break
                else:
                    streak = 0
                if plant is not None:
                    plant.set_cutting(ctrl.phase(t) == "cut")
                rec.t.append(t)
                rec.phase.append(ctrl.phase(t))
                rec.q.append(robot.read_truth() if sim_robot else js.q.copy())  # type: ignore[attr-defined]
                rec.y_d.append(y_d.copy())
                rec.tau_sat.append(out.saturated)
                if ctrl.stop_reason is not None:
                    stop_with(f"stopped: {ctrl.stop_reason}")
                    break
                if t >= t_end():
                    break
                if progress and sys.stderr.isatty() and t - last_prog >= 0.25:
                    sys.stderr.write(f"\r  {t:6.2f} / {t_end():.2f} s  {ctrl.phase(t):<9}")
                    sys.stderr.flush()
                    last_prog = t
                k += 1
    except Exception as e:
        stop_with(f"failed: {type(e).__name__}: {one_line(e)}")
    finally:
        done.set()
        robot.stop()
        vproc.terminate()
        vproc.join(timeout=5.0)
        if cores_before:
            os.sched_setaffinity(0, cores_before)
        gc.enable()
        gc.unfreeze()
        if progress and sys.stderr.isatty():
            sys.stderr.write("\n")
    res = plant.finish() if plant is not None else {}
    if res.get("status") and status[0] in ("completed", "plant ended"):
        status[0] = res["status"]
    if status[0] == "plant ended":
        status[0] = "failed: the plant process ended"
    rec.status = status[0]
    rec.sim_time = rec.t[-1] if rec.t else 0.0
    rec.wall_time = clock() - t_first
    for key in ("t_obj", "force", "cut_t", "cut_depth", "cut_dev", "cut_s", "cut_material", "solve_iters"):
        setattr(rec, key, list(res.get(key, [])))
    rec.solve_unconverged = int(res.get("solve_unconverged", 0))
    rec.springs_cut = int(res.get("springs_cut", 0))
    rec.feat_rest_true = res.get("feat_rest_true")
    if plant is not None:
        finish_record(rec, ctrl)
    else:  # on a rig the scenario's calibration is no truth: nothing to compare against
        rec.y = [np.full(6, np.nan) for _ in rec.t]
        rec.phases = ctrl.phases
        rec.calibration = {"mode": ctrl.c.calibration_mode}
        rec.material = {"note": ctrl.shared.material.note, "touch": dict(ctrl.shared.touch_report)}
    st = np.asarray(starts) * 1e3
    cp = np.asarray(computes) * 1e3
    n = len(st)
    rt.update(
        {
            "period_s": period,
            "command": robot.command_kind,
            "control_steps": n,
            "deadline_misses": int(misses),
            "deadline_miss_pct": round(100.0 * misses / n, 4) if n else None,
            "jitter_ms": {"p50": _pct(st, 50), "p99": _pct(st, 99), "max": _pct(st, 100)},
            "compute_ms": {"p50": _pct(cp, 50), "p99": _pct(cp, 99), "max": _pct(cp, 100)},
            "frames_dropped": int(rt.get("frames_dropped", 0)),
            "plant_lag_max_ms": round(float(res.get("lag_max", 0.0)) * 1e3, 3) if res else None,
            "vision_errors": vision_err[:5],
        }
    )
    return CutResult(rec, rt, plant is not None)


def _pct(x: Array, q: float) -> float | None:
    return round(float(np.percentile(x, q)), 4) if len(x) else None


# -- the command -------------------------------------------------------------------------------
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
        f"calibration: {c.calibration_mode}"
        + (
            f", excitation motion {c.excitation:g} s if the knife markers "
            f"miss their belief by more than {c.excite_above_px:g} px"
            if c.calibration_mode == "online"
            else ""
        ),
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
    return "\n".join(lines)


def robot_line(scen: Scenario) -> str:
    r = scen.robot
    return f"{r.model}, {r.command} commands at {command_rate(scen):g} Hz"


def cut_to_folder(
    scen: Scenario,
    out,
    robot_spec: str = "sim",
    camera_spec: str = "sim",
    duration: float | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """``viscut cut``: run the controller in real time on the robot and camera named, and write
    the run folder (as ``viscut run``'s, with a ``realtime`` block in metrics.json; the cut's
    errors only when the plant is simulated). Returns the metrics."""
    from pathlib import Path

    from viscut import report
    from viscut.scenario import dumps_scenario

    out = Path(out)
    kind, host = parse_robot(robot_spec)
    period = 1.0 / command_rate(scen)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(dumps_scenario(scen), encoding="utf-8")
    plant = None
    t0 = time.monotonic()
    if kind == "sim":
        plant = PlantProcess(scen, build_world(scen).arm.nv)
        robot: Robot = plant.robot(period, scen.robot.command)
        camera: Any = plant.camera((scen.camera.width, scen.camera.height))
    else:
        from viscut.io.ur import URRobot, connect
        from viscut.io.video import RecordingPlayer, VideoCamera

        w = build_world(scen)
        ctl, rcv = connect(str(host))
        robot = URRobot(
            ctl,
            rcv,
            scen.robot.command,
            period,
            qd_limit=w.controller_setup.arm.qd_limit,
            tau_limit=w.controller_setup.arm.tau_limit,
            acceleration=scen.robot.max_acceleration,
            workspace=workspace_box(w),
            tool_position=lambda q: w.controller_setup.arm.knife_pose(q)[:3, 3],
        )
        spec = camera_spec

        def clock() -> float:
            return time.monotonic() - t0

        # the camera is opened in the vision process (a device opened before a fork is shared)
        def camera() -> FrameSource:
            if spec.startswith("recording:"):
                return RecordingPlayer(spec.split(":", 1)[1], realtime=True, clock=clock)
            return VideoCamera(spec, latency=scen.rates.vision_latency, clock=clock)

    try:
        res = run_cut(
            scen,
            robot,
            camera,
            plant=plant,
            duration=duration,
            progress=progress,
            clock_t0=None if plant is not None else t0,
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
    report.write_run_files(rec, m, out, plots=res.simulated)
    return m
