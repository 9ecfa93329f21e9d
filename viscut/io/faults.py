"""Faults a rig has, injected on any backend: a robot and a camera wrapped so that, from a
given time on the run's clock, they misbehave as real ones do.

:class:`FaultyRobot` and :class:`FaultyCamera` implement the same Protocols as what they wrap
(:mod:`viscut.io.base`), so the runner cannot tell them from a rig with the fault. The kinds
(``fault.kind`` in a scenario, :data:`FAULT_KINDS`):

* ``robot_drop``: the robot connection is lost for good at ``at``: every read and command
  from then on raises :class:`RobotConnectionLost`;
* ``encoder_nan``: the joint angles read NaN for ``duration``;
* ``encoder_jump``: the first joint reads ``size`` rad off for ``duration``;
* ``camera_stall``: no frame arrives for ``duration`` (the camera still open);
* ``camera_stale``: for ``duration``, every frame is the last one before ``at`` again, its
  image and its timestamp;
* ``camera_reorder``: for ``duration``, frames arrive in swapped pairs, the later first;
* ``force_spike``: the wrist sensor's force reads ``size`` N more along the world's z for
  ``duration`` (the readings that come with the frames, which the touches use).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.io.base import CommandKind, Frame, FrameSource, JointState, Robot, RobotConnectionLost

Array = NDArray[np.float64]

__all__ = ["FAULT_KINDS", "Fault", "FaultyCamera", "FaultyRobot", "RobotConnectionLost", "wrap_backends"]

#: the faults :class:`FaultyRobot` and :class:`FaultyCamera` inject
FAULT_KINDS: tuple[str, ...] = (
    "robot_drop",
    "encoder_nan",
    "encoder_jump",
    "camera_stall",
    "camera_stale",
    "camera_reorder",
    "force_spike",
)
ROBOT_FAULTS = ("robot_drop", "encoder_nan", "encoder_jump")


class Fault:
    """One fault: ``kind`` (:data:`FAULT_KINDS`) from ``at`` (s, the run's clock) for
    ``duration`` s (``robot_drop``: for good), of ``size`` (rad for ``encoder_jump``, N for
    ``force_spike``)."""

    def __init__(self, kind: str, at: float, duration: float, size: float):
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        if not (at >= 0 and duration > 0 and math.isfinite(size)):
            raise ValueError(f"fault: at >= 0, duration > 0 and a finite size, got {at}, {duration}, {size}")
        self.kind, self.at, self.duration, self.size = kind, float(at), float(duration), float(size)

    def active(self, t: float) -> bool:
        """Whether the fault acts at the run's time ``t``."""
        return t >= self.at if self.kind == "robot_drop" else self.at <= t < self.at + self.duration

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "at_s": self.at, "duration_s": self.duration, "size": self.size}


class FaultyRobot:
    """A :class:`~viscut.io.base.Robot` that passes everything to ``robot`` except what the
    ``fault`` changes (the module docstring)."""

    def __init__(self, robot: Robot, fault: Fault):
        self.robot, self.fault = robot, fault
        self._t = 0.0  # the last reading's time: the clock a command is judged by

    @property
    def command_kind(self) -> CommandKind:
        return self.robot.command_kind

    @property
    def period(self) -> float:
        return self.robot.period

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    def _dropped(self, t: float) -> bool:
        return self.fault.kind == "robot_drop" and self.fault.active(t)

    def read(self) -> JointState:
        if self._dropped(self._t):
            raise RobotConnectionLost(f"no reading from the robot since t = {self.fault.at:.3f} s")
        js = self.robot.read()
        self._t = js.t
        f = self.fault
        if self._dropped(js.t):
            raise RobotConnectionLost(f"no reading from the robot since t = {f.at:.3f} s")
        if f.kind == "encoder_nan" and f.active(js.t):
            return replace(js, q=np.full_like(js.q, np.nan))
        if f.kind == "encoder_jump" and f.active(js.t):
            q = js.q.copy()
            q[0] += f.size
            return replace(js, q=q)
        return js

    def command(self, u: Array) -> None:
        if self._dropped(self._t):
            raise RobotConnectionLost(f"commands no longer reach the robot (since t = {self.fault.at:.3f} s)")
        self.robot.command(u)

    def wait_period(self) -> float:
        return self.robot.wait_period()

    def stop(self) -> None:
        # a lost connection cannot stop the arm: its own controller holds it (a protective stop)
        if not self._dropped(self._t):
            self.robot.stop()

    def __getattr__(self, name: str) -> Any:  # the backend's own extras (read_truth, ...)
        return getattr(self.robot, name)


class FaultyCamera:
    """A :class:`~viscut.io.base.FrameSource` that passes ``source``'s frames on except as the
    ``fault`` changes them (the module docstring)."""

    def __init__(self, source: FrameSource, fault: Fault):
        self.source, self.fault = source, fault
        self._last_good: Frame | None = None
        self._held: Frame | None = None  # camera_reorder: the frame kept back to follow the next
        self._queue: list[Frame] = []  # frames to deliver before the source's next

    @property
    def size(self) -> tuple[int, int]:
        return self.source.size

    @property
    def ended(self) -> bool:
        return self.source.ended and self._held is None and not self._queue

    @property
    def dropped(self) -> int:
        return self.source.dropped

    def grab(self, timeout: float = 1.0) -> Frame | None:
        if self._queue:
            return self._queue.pop(0)
        fr = self.source.grab(timeout)
        if fr is None:
            out, self._held = self._held, None
            return out
        f = self.fault
        if not f.active(fr.t):
            self._last_good = fr
            if self._held is not None:  # the window ended with a frame held back: it comes first
                out, self._held = self._held, None
                self._queue.append(fr)
                return out
            return fr
        if f.kind == "camera_stall":
            return None
        if f.kind == "camera_stale":
            return self._last_good
        if f.kind == "camera_reorder":
            if self._held is None:
                self._held = fr
                return None
            self._queue.append(self._held)  # the earlier frame after the later one
            self._held = None
            return fr
        if f.kind == "force_spike" and fr.joints is not None and fr.joints.force is not None:
            force = fr.joints.force.copy()
            force[2] += f.size
            return replace(fr, joints=replace(fr.joints, force=force))
        return fr

    def close(self) -> None:
        self.source.close()

    def __getattr__(self, name: str) -> Any:  # the backend's own extras (truth_at, ...)
        return getattr(self.source, name)


def wrap_backends(robot: Robot, camera: Any, fault: Fault | None) -> tuple[Any, Any]:
    """``robot`` and ``camera`` with ``fault`` injected into the one it belongs to."""
    if fault is None:
        return robot, camera
    if fault.kind in ROBOT_FAULTS:
        return FaultyRobot(robot, fault), camera
    return robot, FaultyCamera(camera, fault)
