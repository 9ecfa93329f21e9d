"""Where the loop runs each camera frame's work: inline, or in a worker process beside it.

A frame's work is the plant's rendering of the image and the controller side's
:meth:`~viscut.controller.side.ControllerSide.on_frame`. Its results take effect
``rates.vision_latency`` after the capture (docs/design.md), and nothing the frame path
computes depends on what the loop does in between (the arm, the object, the control steps), so
the work can start at the capture and run in parallel with the next physics and control steps:

* :class:`InlineFramePath`: the image is rendered at the capture and the frame processed when
  it is delivered, in the loop's own process (one core; the only choice where ``fork`` is not
  available, and what sweeps use: their workers already fill the cores);
* :class:`WorkerFramePath`: a process forked when the first frame is captured renders and
  processes every frame as soon as it is captured; at the delivery the loop takes the
  state the frame left for the control path (:meth:`ControllerSide.frame_state`: the
  observer's offsets, the plan, the estimator, the phases, a new calibration or safe stop) and
  adopts it (:meth:`ControllerSide.adopt_frame_state`). This is the two-thread structure of a
  real controller (README, "Real time"), with processes: Python threads share one interpreter
  lock.

Both give the same records and metrics, to the bit (tested): the worker is a copy of the
controller side made by ``fork`` before any frame, it processes the same frames in the same
order with the same inputs, and the random numbers are all drawn in the loop's process (the
noise bank's offsets included). The arm and camera models are not copied back and forth:
objects both processes already hold are sent as references (:class:`_Pickler`).

One difference: an exception while rendering (a marker sphere around the camera, say) fails
an inline run at the frame's capture, and a run with a worker at its delivery, with the same
status otherwise. An exception in ``on_frame`` fails both at the delivery, alike.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import os
import pickle
import queue
import signal
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera, project
from viscut.robot import Arm
from viscut.plant.render import NoiseBank, render
from viscut.sim.scene import frame_view
from viscut.sim.sched import fork
from viscut.controller.side import ControllerSide, FrameReport

Array = NDArray[np.float64]

__all__ = [
    "FrameResult",
    "FrameWorker",
    "FrameAdopter",
    "InlineFramePath",
    "WorkerFramePath",
    "FramePathFailed",
    "worker_available",
    "check_mode",
    "make_frame_path",
]

cpu = time.process_time


@dataclass
class FrameResult:
    """One frame's outcome as the loop gets it at the delivery."""

    report: FrameReport
    image: NDArray[np.uint8] | None  # the rendered image (inline: always; worker: when asked for)
    overlay: tuple | None  # (y_d (6,), path image (n, 2)) for the video, when asked for
    cpu_render: float  # CPU s of the rendering (in whichever process rendered)
    cpu_frame: float  # CPU s of the frame's processing (and, with a worker, of handing it over)
    wait: float = 0.0  # wall s the loop waited for the worker's result at the delivery (inline: 0)


class FramePathFailed(RuntimeError):
    """An exception inside the worker's frame work, re-raised in the loop at the frame's
    delivery under the original type's name (``name``)."""

    def __init__(self, name: str, message: str):
        super().__init__(message)
        self.name = name


def overlay_of(ctrl: ControllerSide, t_capture: float) -> tuple[Array, Array]:
    """The video overlay's plan and predicted path after a frame, as the controller sees them."""
    y_d = ctrl.planner(t_capture)[0] if ctrl.planner is not None else np.full(6, np.nan)
    return y_d, project(ctrl.belief.M_o, ctrl.predicted_path().points, on_behind="nan")[0]


class InlineFramePath:
    """Render at the capture, process at the delivery, in the loop's process."""

    name = "inline"

    def __init__(self, ctrl: ControllerSide, world, blur: float):
        self.ctrl, self.world, self.blur = ctrl, world, blur
        self._queue: deque = deque()

    def capture(
        self,
        t: float,
        t_now: float,
        scene: tuple,
        bank: NoiseBank | None,
        offset: tuple | None,
        q: Array,
        qd: Array,
        overlay: bool,
        force: Array | None = None,
    ) -> NDArray[np.uint8]:
        """The frame captured at t (delivered at ``t_now``; ``scene`` as :func:`frame_view`):
        rendered now; returns the image. ``force``: the wrist force sensor's reading at capture."""
        img = render(self.world.camera, frame_view(self.world, scene), blur=self.blur, noise=bank, noise_offset=offset)
        self._queue.append((t, t_now, img, q, qd, overlay, force))
        return img

    def deliver(self) -> FrameResult:
        """The oldest frame not yet delivered, processed now."""
        t, t_now, img, q, qd, overlay, force = self._queue.popleft()
        c0 = cpu()
        rep = self.ctrl.on_frame(t, img, q, qd, t_now=t_now, force=force)
        c_frame = cpu() - c0
        return FrameResult(rep, img, overlay_of(self.ctrl, t) if overlay else None, 0.0, c_frame)

    def close(self) -> None:
        self._queue.clear()


def worker_available() -> bool:
    """A worker process helps and is safe to fork: Linux (on macOS a forked child may crash in
    the system's libraries, which is why Python spawns there), and this process may run on 2
    or more CPUs."""
    if not sys.platform.startswith("linux") or "fork" not in mp.get_all_start_methods():
        return False
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        n = os.cpu_count() or 1
    return n >= 2


class _Pickler(pickle.Pickler):
    """Sends the arm and camera models both processes already hold as references (their ids
    in the forked copy, which are the ids of the same objects in the parent)."""

    def __init__(self, file, known: dict[int, Any]):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.known = known

    def persistent_id(self, obj):
        if isinstance(obj, (Arm, Camera)) and self.known.get(id(obj)) is obj:
            return id(obj)
        return None


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, known: dict[int, Any]):
        super().__init__(file)
        self.known = known

    def persistent_load(self, pid):
        return self.known[pid]


def _model_list(ctrl: ControllerSide) -> list:
    """The arm and camera objects a controller's states refer to, in a fixed order (a state
    sent to another process refers to them by reference, :class:`_Pickler`): the running
    calibration's and the setup's."""
    return [ctrl.arm, ctrl.camera, ctrl.c.arm, ctrl.c.camera]


def _known_models(ctrl: ControllerSide) -> dict[int, Any]:
    return {id(o): o for o in _model_list(ctrl)}


def _dumps(obj, known: dict[int, Any]) -> bytes:
    f = io.BytesIO()
    _Pickler(f, known).dump(obj)
    return f.getvalue()


def _loads(data: bytes, known: dict[int, Any]):
    return _Unpickler(io.BytesIO(data), known).load()


def _new_models(st: dict, known: dict[int, Any]) -> dict[int, Any]:
    """The arm and camera of the state's belief that the other process does not hold yet."""
    b = st["belief"]
    return {id(o): o for o in (b.arm, b.camera) if known.get(id(o)) is not o}


class FrameWorker:
    """A controller's frames processed where they arrive (a worker process, the real-time
    vision process), and what each leaves for the control path, packed for the process that
    adopts it (:class:`FrameAdopter`): arm and camera models both hold go by reference."""

    def __init__(self, ctrl: ControllerSide):
        self.ctrl = ctrl
        self.known = _known_models(ctrl)
        self.sent = ctrl.shared.first_sent()

    def process(
        self, t: float, img: NDArray[np.uint8], q: Array, qd: Array, t_now: float | None, force: Array | None
    ) -> tuple[FrameReport, dict, dict]:
        """:meth:`ControllerSide.on_frame`, then the state it left
        (:meth:`ControllerSide.frame_state`) and the models in it the other side lacks."""
        rep = self.ctrl.on_frame(t, img, q, qd, t_now=t_now, force=force)
        st = self.ctrl.frame_state(self.sent)
        return rep, st, _new_models(st, self.known)

    def pack(self, obj: Any, new: dict | None = None) -> bytes:
        """``obj`` pickled with the known models by reference; ``new`` models known after."""
        data = _dumps(obj, self.known)
        if new:
            self.known.update(new)
        return data


class FrameAdopter:
    """The other end of a :class:`FrameWorker`: its packed states unpacked onto this process's
    models, and adopted by this process's controller."""

    def __init__(self, ctrl: ControllerSide, known: dict[int, Any] | None = None):
        self.ctrl = ctrl
        self.known = _known_models(ctrl) if known is None else known

    def unpack(self, data: bytes) -> Any:
        return _loads(data, self.known)

    def learn(self, new: dict) -> None:
        """Models the worker sent, under its ids."""
        self.known.update(new)


def _worker_main(
    conn_in, conn_out, parent_ends, ctrl: ControllerSide, world, blur: float, bank: NoiseBank | None
) -> None:
    """The worker's loop: frames in, the state they leave out, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the loop's to handle
    for c in parent_ends:  # the fork's copies of the loop's ends: with them open, no EOF
        c.close()
    worker = FrameWorker(ctrl)
    # the pipes are drained and filled by two threads, so neither side ever waits for the
    # other's reading (with a long latency many frames are in flight, and a result with an
    # image is larger than a pipe's buffer)
    inbox: queue.Queue = queue.Queue()
    outbox: queue.Queue = queue.Queue()

    def read() -> None:
        while True:
            try:
                m = conn_in.recv()
            except (EOFError, OSError):
                m = None
            inbox.put(m)
            if m is None:
                return

    def write() -> None:
        while True:
            d = outbox.get()
            if d is None:
                return
            try:
                conn_out.send_bytes(d)
            except (OSError, BrokenPipeError):
                return

    threading.Thread(target=read, daemon=True).start()
    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    while True:
        msg = inbox.get()
        if msg is None:
            outbox.put(None)
            writer.join()
            return
        t, t_now, scene, offset, q, qd, overlay, force = msg  # overlay: the video wants this frame
        try:
            c0 = cpu()
            img = render(world.camera, frame_view(world, scene), blur=blur, noise=bank, noise_offset=offset)
            c1 = cpu()
            rep, st, new = worker.process(t, img, q, qd, t_now, force)
            out = (rep, img if overlay else None, overlay_of(ctrl, t) if overlay else None, new, st)
            inner = worker.pack(out, new)
            data = pickle.dumps(("ok", c1 - c0, cpu() - c1, inner), protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as e:  # sent to the loop, which fails the run at this frame's delivery
            data = pickle.dumps(("error", type(e).__name__, str(e), traceback.format_exc()))
        outbox.put(data)


class WorkerFramePath:
    """Render and process each frame in a forked worker from its capture on (see the module
    docstring); the loop adopts the state it left at the delivery."""

    name = "worker"

    def __init__(self, ctrl: ControllerSide, world, blur: float):
        self.ctrl, self.world, self.blur = ctrl, world, blur
        self._proc: Any = None  # the worker process, once started
        self._adopter = FrameAdopter(ctrl)

    def _start(self, bank: NoiseBank | None) -> None:
        ctx = mp.get_context("fork")
        req_r, req_w = ctx.Pipe(duplex=False)
        res_r, res_w = ctx.Pipe(duplex=False)
        # the worker runs OpenCV on one thread (:func:`~viscut.sim.sched.fork`): the other core
        # is the loop's
        args = (req_r, res_w, (req_w, res_r), self.ctrl, self.world, self.blur, bank)
        self._proc = fork(ctx, _worker_main, args, "viscut-frame-path")
        req_r.close()
        res_w.close()
        self._send, self._recv = req_w, res_r

    def capture(
        self,
        t: float,
        t_now: float,
        scene: tuple,
        bank: NoiseBank | None,
        offset: tuple | None,
        q: Array,
        qd: Array,
        overlay: bool,
        force: Array | None = None,
    ) -> None:
        """The frame captured at t (delivered at ``t_now``), sent to the worker (forked at the
        first frame, when the noise bank exists). Returns None: the image is the worker's."""
        if self._proc is None:
            self._start(bank)
        try:
            self._send.send((t, t_now, scene, offset, q, qd, overlay, force))
        except OSError:  # BrokenPipeError included
            self._died()
        return None

    def _died(self):
        self._proc.join(timeout=2.0)
        raise FramePathFailed(
            "FramePathFailed", f"the frame-path worker died (exit code {self._proc.exitcode})"
        ) from None

    def deliver(self) -> FrameResult:
        """The oldest frame not yet delivered: waits for the worker, adopts the state it left."""
        w0 = time.perf_counter()
        try:
            if not self._recv.poll():  # not ready: the loop is ahead of the worker
                self._recv.poll(None)
            wait = time.perf_counter() - w0
            data = self._recv.recv_bytes()
        except (EOFError, OSError):
            self._died()
        c0 = cpu()
        msg = pickle.loads(data)
        if msg[0] == "error":
            _, name, text, tb = msg
            if os.environ.get("VISCUT_DEBUG"):
                sys.stderr.write(tb)
            raise FramePathFailed(name, text)
        _, c_render, c_work, inner = msg
        rep, img, overlay, new, st = self._adopter.unpack(inner)
        self._adopter.learn(new)
        self.ctrl.adopt_frame_state(st)
        return FrameResult(rep, img, overlay, c_render, c_work + cpu() - c0, wait)

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            self._send.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._send.close()
        self._recv.close()  # results still in flight are dropped (the worker's writer ends)
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=5.0)
        self._proc = None


def check_mode(mode: str) -> None:
    """Refuse a frame-path mode that is not one, or a worker where ``fork`` is missing
    (ValueError, one line)."""
    if mode not in ("auto", "inline", "worker"):
        raise ValueError(f"frame_path must be 'auto', 'inline' or 'worker', got {mode!r}")
    if mode == "worker" and "fork" not in mp.get_all_start_methods():
        raise ValueError(
            "frame_path = 'worker' needs the 'fork' start method, which this platform lacks (use auto or inline)"
        )


def make_frame_path(
    mode: str, ctrl: ControllerSide, world, blur: float, recording: bool = False, video: bool = False
) -> InlineFramePath | WorkerFramePath:
    """``mode``: ``"inline"``, ``"worker"`` or ``"auto"`` (checked by :func:`check_mode`).

    ``auto`` is a worker where one helps (:func:`worker_available`), but inline when the images
    go to a ``video`` (or Rerun): its encoder already takes the second core, and a worker that
    sends every image back gains nothing then (docs/benchmarks.md). A
    ``recording`` needs every image at its capture: its frames are always inline."""
    check_mode(mode)
    if recording:
        return InlineFramePath(ctrl, world, blur)
    if mode == "worker" or (mode == "auto" and not video and worker_available()):
        return WorkerFramePath(ctrl, world, blur)
    return InlineFramePath(ctrl, world, blur)
