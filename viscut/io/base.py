"""The robot and the camera as the controller meets them: typed Protocols, and the records
they exchange.

A backend implements one Protocol; the controller and the real-time runner
(:mod:`viscut.sim.realtime`) use nothing else of it, so the same code drives the simulated
arm and camera, a UR arm through ur_rtde, a USB camera or a video file through OpenCV, and
a recorded run.

Times are seconds on one clock per run, the runner's: :func:`time.monotonic` on hardware,
the plant's clock in simulation. A reading carries the time it was taken, a frame the time
it was captured; the controller uses those times, never the time it received them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from collections.abc import Callable
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from viscut.io._checks import inside_box, value_fault

Array = NDArray[np.float64]

__all__ = [
    "JointState",
    "Frame",
    "Robot",
    "FrameSource",
    "CommandKind",
    "COMMAND_KINDS",
    "sleep_until",
    "command_problem",
    "RobotConnectionLost",
]

#: s: :func:`sleep_until` sleeps until this long before the deadline, then spins
SPIN = 0.0004


def sleep_until(t: float) -> None:
    """Return at monotonic time ``t``: a sleep to just before it (the scheduler's wake-up is
    late by up to a few hundred microseconds), then a spin."""
    d = t - time.monotonic()
    if d > SPIN:
        time.sleep(d - SPIN)
    while time.monotonic() < t:
        pass


#: What a robot takes each period: joint torques (N m) or joint velocities (rad/s).
CommandKind = Literal["torque", "velocity"]
COMMAND_KINDS: tuple[str, ...] = ("torque", "velocity")


class RobotConnectionLost(ConnectionError):
    """The robot stopped answering: its readings and the commands no longer reach it."""


@dataclass(frozen=True)
class JointState:
    """One reading of the arm: joint angles ``q`` (rad), velocities ``qd`` (rad/s), taken at
    ``t`` (s); ``force``: the wrist force-torque sensor (6,), force (N) and torque (N m) in
    the robot base's axes, if the arm has one."""

    t: float
    q: Array
    qd: Array
    force: Array | None = None


@dataclass(frozen=True)
class Frame:
    """One camera image (H, W, 3) uint8 in OpenCV's BGR order, captured at ``t`` (s). A source that knows the
    joint reading at capture (a recording, the simulation) gives it as ``joints``; a plain
    camera leaves it None and the runner takes the reading nearest ``t``."""

    t: float
    image: NDArray[np.uint8]
    joints: JointState | None = None


@runtime_checkable
class Robot(Protocol):
    """An arm that takes one command per period."""

    @property
    def command_kind(self) -> CommandKind:
        """``"torque"`` or ``"velocity"``: what :meth:`command` takes."""
        ...

    @property
    def period(self) -> float:
        """The command period (s): 0.002 for a UR e-Series at 500 Hz."""
        ...

    @property
    def n_joints(self) -> int: ...

    def read(self) -> JointState:
        """The latest joint reading, with the time it was taken."""
        ...

    def command(self, u: Array) -> None:
        """Send this period's command: (n,) joint torques or joint velocities."""
        ...

    def wait_period(self) -> float:
        """Block until the next period starts (on the robot's clock, where it keeps one);
        returns the :func:`time.monotonic` time it started, from which the period's jitter and
        deadline count."""
        ...

    def stop(self) -> None:
        """Bring the arm to rest and release it; safe to call more than once."""
        ...


@runtime_checkable
class FrameSource(Protocol):
    """A camera, a video file or a recording."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of its images, px."""
        ...

    def grab(self, timeout: float = 1.0) -> Frame | None:
        """The next frame; None at the end of a file, or if none arrived within ``timeout`` s."""
        ...

    @property
    def ended(self) -> bool:
        """Whether no frame will come any more (a file or recording played to its end, a
        closed stream); a live camera that is only slow has not ended."""
        ...

    @property
    def dropped(self) -> int:
        """Frames this source skipped so far because a newer one had arrived (0 for a source
        that delivers every frame)."""
        ...

    def close(self) -> None: ...


def command_problem(
    kind: str,
    u: Array,
    period: float,
    qd_limit: Array,
    tau_limit: Array,
    q: Array | None = None,
    workspace: tuple[Array, Array] | None = None,
    tool_position: Callable[[Array], Array] | None = None,
) -> str | None:
    """Why command ``u`` (joint velocities or torques, as ``kind`` says) may not go to an arm,
    or None: one value per joint, finite, within the joints' speed (or torque) limits, and, given
    the joint angles ``q``, the tool point (``tool_position(q)``) inside the ``workspace`` box
    (min, max) one period on (velocity: q + u period; torque: where it is)."""
    # it runs every control period: the values' checks are one compiled call
    u = np.asarray(u, float)
    n = len(qd_limit)
    if u.shape != (n,):
        return f"{u.shape[0] if u.ndim == 1 else u.shape} values for {n} joints"
    lim = qd_limit if kind == "velocity" else tau_limit
    fault, j = value_fault(u, np.asarray(lim, float))
    if fault == 1:
        return "a non-finite value"
    if fault == 2:
        unit = "rad/s" if kind == "velocity" else "N m"
        return f"joint {j + 1}: {u[j]:.4g} {unit} beyond its limit {lim[j]:.4g}"
    if workspace is not None and tool_position is not None and q is not None:
        q = np.asarray(q, float)
        ahead = q + u * period if kind == "velocity" else q
        p = np.asarray(tool_position(ahead), float)
        lo, hi = workspace
        if not inside_box(p, np.asarray(lo, float), np.asarray(hi, float)):
            return f"the tool point {np.round(p, 4).tolist()} m would leave the workspace box"
    return None
