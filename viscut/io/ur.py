"""A Universal Robots arm through ur_rtde (``pip install ur-rtde``; the arm runs the External
Control URCap or accepts ur_rtde's uploaded script).

The backend takes joint velocities with ``speedJ`` (every UR arm; 500 Hz on e-Series, 125 Hz
on CB3) or joint torques with ``directTorque`` (recent e-Series software only; the backend
refuses torque mode where the installed ur_rtde lacks it). :meth:`URRobot.stop` decelerates
with ``speedStop`` and ends the control script with ``stopScript``.

A command is checked before it is sent: finite, within the speed (or torque) limits, and, in
velocity mode, not driving the tool centre out of the workspace box over the next period (the
box is checked on the measured pose by the runner too). A refused command stops the arm and
raises :class:`CommandRefused`.
"""

from __future__ import annotations

from viscut.errors import MissingExtra

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscut.io.base import CommandKind, JointState, RobotConnectionLost, command_problem, sleep_until

Array = NDArray[np.float64]

__all__ = ["URRobot", "CommandRefused", "connect", "connect_receive"]


class CommandRefused(RuntimeError):
    """A command outside the limits: the arm was stopped instead."""


#: why a UR arm cannot be driven here
_NO_RTDE = "--robot ur_rtde: the ur-rtde package is not installed (pip install 'viscut[hardware]')"


def connect_receive(host: str) -> Any:
    """ur_rtde's receive interface only, for the arm at ``host``: it reads the arm and takes no
    control of it (a dry run). Raises as :func:`connect`."""
    try:
        import rtde_receive
    except ImportError:
        raise MissingExtra(_NO_RTDE) from None
    try:
        return rtde_receive.RTDEReceiveInterface(host)
    except RuntimeError as e:
        raise RuntimeError(f"--robot ur_rtde:{host}: no connection ({e})") from None


def connect(host: str) -> tuple[Any, Any]:
    """ur_rtde's control and receive interfaces for the arm at ``host``. Raises MissingExtra when
    ur_rtde is not installed, RuntimeError with the reason when the arm does not answer."""
    rcv = connect_receive(host)
    try:
        import rtde_control
    except ImportError:
        raise MissingExtra(_NO_RTDE) from None
    try:
        ctl = rtde_control.RTDEControlInterface(host)
    except RuntimeError as e:
        raise RuntimeError(f"--robot ur_rtde:{host}: no connection ({e})") from None
    return ctl, rcv


class URRobot:
    """The :class:`~viscut.io.base.Robot` Protocol on a UR arm.

    ``control``, ``receive``: ur_rtde's ``RTDEControlInterface`` and ``RTDEReceiveInterface``
    (:func:`connect`), or stand-ins with the same methods. ``qd_limit`` (rad/s) and
    ``tau_limit`` (N m) bound every command; ``acceleration`` (rad/s^2) is ``speedJ``'s.
    ``workspace``: ((x, y, z) min, (x, y, z) max) of the tool centre in the robot base (m), with
    ``tool_position(q)`` giving it from joint angles; None skips the check.
    """

    def __init__(
        self,
        control: Any,
        receive: Any,
        command: CommandKind = "velocity",
        period: float = 0.002,
        qd_limit: Array | None = None,
        tau_limit: Array | None = None,
        acceleration: float = 4.0,
        workspace: tuple[Array, Array] | None = None,
        tool_position: Callable[[Array], Array] | None = None,
    ):
        if command not in ("torque", "velocity"):
            raise ValueError(f"robot.command: must be 'torque' or 'velocity', got {command!r}")
        if command == "torque" and not hasattr(control, "directTorque"):
            raise RuntimeError(
                "robot.command: 'torque' needs ur_rtde's directTorque (ur_rtde 1.6 and PolyScope "
                "5.23 or later); use 'velocity'"
            )
        if not period > 0:
            raise ValueError(f"robot.command_hz: the period must be > 0, got {period}")
        self._c, self._r = control, receive
        self._kind: CommandKind = command
        self._period = float(period)
        self.n = len(receive.getActualQ())
        self.qd_limit = np.full(self.n, np.pi) if qd_limit is None else np.asarray(qd_limit, float)
        self.tau_limit = np.full(self.n, 28.0) if tau_limit is None else np.asarray(tau_limit, float)
        self.acceleration = float(acceleration)
        self.workspace = (
            None if workspace is None else (np.asarray(workspace[0], float), np.asarray(workspace[1], float))
        )
        self.tool_position = tool_position
        self._tick: float | None = None
        self._stopped = False

    @property
    def command_kind(self) -> CommandKind:
        return self._kind

    @property
    def period(self) -> float:
        return self._period

    @property
    def n_joints(self) -> int:
        return self.n

    def read(self) -> JointState:
        """The latest RTDE sample (``getActualQ``, ``getActualQd``, ``getActualTCPForce``), timed
        on this host's monotonic clock at the read (the arm's own ``getTimestamp`` runs on
        another clock)."""
        t = time.monotonic()
        connected = getattr(self._r, "isConnected", None)
        if connected is not None and not connected():
            raise RobotConnectionLost("the RTDE receive interface lost its connection to the arm")
        q = np.asarray(self._r.getActualQ(), float)
        qd = np.asarray(self._r.getActualQd(), float)
        f = np.asarray(self._r.getActualTCPForce(), float)
        return JointState(t, q, qd, f)

    def check(self, u: Array, q: Array | None = None) -> str | None:
        """Why command ``u`` may not be sent (at joint angles ``q``, for the workspace), or None
        (:func:`~viscut.io.base.command_problem`)."""
        return command_problem(
            self._kind, u, self._period, self.qd_limit, self.tau_limit, q, self.workspace, self.tool_position
        )

    def command(self, u: Array, q: Array | None = None) -> None:
        """Send ``u`` (rad/s with ``speedJ``, or N m with ``directTorque``) after :meth:`check`;
        a refused command stops the arm and raises :class:`CommandRefused`."""
        if self._stopped:
            raise CommandRefused("the arm was stopped")
        why = self.check(u, q)
        if why is not None:
            self.stop()
            raise CommandRefused(f"command refused and the arm stopped: {why}")
        vals = [float(v) for v in u]
        if self._kind == "velocity":
            ok = self._c.speedJ(vals, self.acceleration, self._period)
        else:
            ok = self._c.directTorque(vals)
        if ok is False:
            self.stop()
            raise CommandRefused("the arm did not take the command (is the control script running?)")

    def wait_period(self) -> float:
        """Sleep to the next period on this host's monotonic clock (``speedJ``'s ``time`` keeps the
        arm moving across a late period); returns the period's start."""
        now = time.monotonic()
        self._tick = now if self._tick is None else self._tick + self._period
        if self._tick < now - self._period:  # far behind (a stall): restart the schedule
            self._tick = now
        sleep_until(self._tick)
        return self._tick

    def stop(self) -> None:
        """``speedStop`` (velocity mode) and ``stopScript``; idempotent."""
        if self._stopped:
            return
        self._stopped = True
        try:
            if self._kind == "velocity":
                self._c.speedStop(10.0)
        finally:
            self._c.stopScript()
