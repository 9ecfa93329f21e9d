"""The vision process of ``viscut cut``: its own copy of the controller, built from the
scenario as the control process builds its own; each frame from the camera through it
(:class:`~viscut.sim.frame_path.FrameWorker`, as the lockstep loop's worker does), and the
state it leaves sent to the control process."""

from __future__ import annotations

import pickle
import queue
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from viscut.controller.side import ControllerSide, FrameReport
from viscut.controller.state import Shared
from viscut.errors import one_line
from viscut.io.base import FrameSource
from viscut.scenario import Scenario
from viscut.sim.frame_path import FrameWorker, _model_list
from viscut.sim.plant_side import Capture
from viscut.sim.realtime.shm import Readings
from viscut.sim.sched import lower_priority
from viscut.sim.world import build_world

__all__ = ["VisionResult", "vision_main", "NICE_VISION"]

#: how much lower the vision process runs than the control thread
NICE_VISION = 0


@dataclass(frozen=True)
class VisionResult:
    """One processed frame as the control process gets it: the packed state (``models``, the
    models it brings, first), whether it may not be skipped (``sticky``: it replaces an object
    sent once), the report, the truth at capture (simulated plant only) and the frames the
    camera dropped so far."""

    t: float
    models: bytes
    state: bytes
    sticky: bool
    report: FrameReport
    truth: Capture | None
    dropped: int
    out_of_order: int = 0
    took: float = 0.0  # s: the frame's processing time (wall clock), from its grab to its result


def _send(out: Any, *msg: Any) -> bool:
    try:
        out.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        return True
    except (OSError, BrokenPipeError):
        return False


class _Recorder:
    """Frames written to a recording folder by a thread of their own, so that the PNG encoding
    does not hold the frames' processing up."""

    def __init__(self, folder: Path, scenario_toml: str):
        from viscut.recording import RecordingWriter

        self.writer = RecordingWriter(folder, scenario_toml)
        self.box: queue.Queue = queue.Queue()
        self.error: str | None = None
        self.thread = threading.Thread(target=self._write, daemon=True, name="viscut-recorder")
        self.thread.start()

    def _write(self) -> None:
        while (item := self.box.get()) is not None:
            if self.error is None:
                try:
                    self.writer(*item)
                except OSError as e:
                    self.error = str(e)
        self.writer.close()

    def __call__(self, t: float, img: Any, q: Any) -> None:
        self.box.put((t, img, q))

    def close(self) -> None:
        self.box.put(None)
        self.thread.join(timeout=30.0)


def vision_main(
    scen: Scenario,
    period: float,
    camera: FrameSource | Callable[[], FrameSource],
    truth: Callable[[float], Capture | None] | None,
    ring: Readings,
    out: Any,
    parent_end: Any,
    record: tuple[Path, str] | None = None,
) -> None:
    """The vision process's loop: frames from ``camera`` (or from ``camera()``, a factory called
    here: a device is opened in the process that reads it), the joint reading at capture from
    the frame or the ``ring``, the results to ``out``. ``truth(t)``: the plant's truth at the
    capture of the frame captured at t, for the records (simulated plant only). ``record``:
    (folder, scenario.toml) of a recording of the frames taken."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    lower_priority(NICE_VISION)
    parent_end.close()
    try:
        ctrl = ControllerSide(build_world(scen).controller_setup, period)
    except Exception as e:
        _send(out, "error", f"{type(e).__name__}: {one_line(e)}")
        return
    _send(out, "ids", [id(o) for o in _model_list(ctrl)])
    # the control loop's latest reading is the robot's time now: a joint path planned by a
    # frame whose processing took long starts after it, not in its past
    ctrl.clock = ring.latest_t
    worker = FrameWorker(ctrl)
    try:
        cam = camera() if callable(camera) and not hasattr(camera, "grab") else camera
    except Exception as e:
        _send(out, "error", f"camera: {type(e).__name__}: {one_line(e)}")
        return
    assert isinstance(cam, FrameSource)
    recorder = _Recorder(*record) if record is not None else None
    try:
        _frames(cam, worker, ring, out, truth, recorder)
    finally:
        if recorder is not None:
            recorder.close()


def _frames(cam: FrameSource, worker: FrameWorker, ring: Readings, out: Any, truth, recorder) -> None:
    """Each frame through the controller, its result to ``out``, until the camera ends or a
    failure (sent as an error)."""
    ema, n = 0.0, 0
    last_t, late = float("-inf"), 0
    while True:
        try:
            fr = cam.grab(timeout=0.5)
        except Exception as e:
            _send(out, "error", f"camera: {type(e).__name__}: {one_line(e)}")
            return
        if fr is None:
            if cam.ended:
                _send(out, "end")
                return
            continue
        if not fr.t > last_t:  # a stale or out-of-order frame: older than what was seen
            late += 1
            continue
        js = fr.joints if fr.joints is not None else ring.nearest(fr.t)
        if js is None:
            continue
        last_t = fr.t
        if recorder is not None:
            if recorder.error is not None:
                _send(out, "error", f"--record: {recorder.error}")
                return
            recorder(fr.t, fr.image, js.q)
        t_start = time.monotonic()
        # the results act about ``ema`` s (the last frames' processing time) from the latest
        # joint reading, on the robot's clock
        now = ring.latest_t()
        try:
            t_now = (fr.t if now is None else now) + ema
            rep, st, new = worker.process(fr.t, fr.image, js.q, js.qd, t_now, js.force)
            # new models (a calibration's arm and camera) travel once, on their own, so that a
            # state the control thread skips does not take them with it
            models = worker.pack(new, new) if new else b""
            res = VisionResult(
                fr.t,
                models,
                worker.pack(st),
                any(k in st for k in Shared.ONCE),
                rep,
                None if truth is None else truth(fr.t),
                cam.dropped,
                late,
                time.monotonic() - t_start,
            )
        except Exception as e:
            _send(out, "error", f"{type(e).__name__}: {one_line(e)} at t = {fr.t:.3f} s")
            return
        took = res.took
        ema = took if n == 0 else 0.8 * ema + 0.2 * took
        n += 1
        if not _send(out, "ok", res):
            return
