"""The controller's phases as objects, and the one table of their transitions.

A run goes through these, each commanding the arm in its own way:

* **hold**: before the first frame's results arrive (the capture-to-result latency), the arm is
  held where it is;
* **calibrating**: the calibration motion, tracked in joint space
  (:mod:`viscut.controller.camera_calibration`);
* **at rest**: the knife held still while the object's pose is measured from the rest frames
  and the touches are planned;
* **touching**: the touches' joint path (:mod:`viscut.controller.touch`);
* **visual**: the visual tracking controller (eq. 24-29) on the plan (eq. 12-15), through
  approach, plunge, cut and withdrawal on the schedule (:class:`~viscut.controller.plan.Phases`);
* **withdrawing**: the safe stop's path up (:mod:`viscut.controller.safety`), from any phase.

The frame path decides every transition (:data:`TRANSITIONS`, with the event that takes it);
the control path only commands in the phase it is given, and may begin the safe stop.
"""

from __future__ import annotations

from enum import Enum
from typing import TYPE_CHECKING, Callable

import numpy as np
from numpy.typing import NDArray

from viscut.controller.control import ControlOutput

if TYPE_CHECKING:  # pragma: no cover
    from viscut.controller.side import ControllerSide

Array = NDArray[np.float64]

__all__ = ["Phase", "Event", "TRANSITIONS", "next_phase", "PhaseError", "COMMANDS"]


class Phase(str, Enum):
    HOLD = "hold"
    CALIBRATING = "calibrating"
    AT_REST = "at rest"
    TOUCHING = "touching"
    VISUAL = "visual"
    WITHDRAWING = "withdrawing"


class Event(str, Enum):
    """What the frame path saw that moves the controller on."""

    NEEDS_CALIBRATION = "the knife markers miss the belief's projection: calibration motion planned"
    TOUCHES_DUE = "the touches are due before the approach"
    CALIBRATED = "the calibration passed, the touches due"
    MOTION_AGAIN = "the estimate's covariance asks for a second motion"
    TOUCHES_PLANNED = "the touches planned"
    READY = "nothing left before the approach: the visual controller takes over"
    SAFE_STOP = "a safe stop begun"


class PhaseError(RuntimeError):
    """A transition the table does not have (a bug, not a run's failure)."""


#: (phase, event) -> the next phase: every transition a run can take
TRANSITIONS: dict[tuple[Phase, Event], Phase] = {
    (Phase.HOLD, Event.NEEDS_CALIBRATION): Phase.CALIBRATING,
    (Phase.HOLD, Event.TOUCHES_DUE): Phase.AT_REST,
    (Phase.HOLD, Event.READY): Phase.VISUAL,
    (Phase.CALIBRATING, Event.MOTION_AGAIN): Phase.CALIBRATING,
    (Phase.CALIBRATING, Event.CALIBRATED): Phase.AT_REST,
    (Phase.CALIBRATING, Event.READY): Phase.VISUAL,
    (Phase.AT_REST, Event.TOUCHES_PLANNED): Phase.TOUCHING,
    (Phase.AT_REST, Event.READY): Phase.VISUAL,
    (Phase.TOUCHING, Event.READY): Phase.VISUAL,
}
for _p in Phase:
    # a safe stop takes every phase to the withdrawal, which is final: what the frame path
    # still sees (a plan made late, say) leaves it there
    TRANSITIONS[(_p, Event.SAFE_STOP)] = Phase.WITHDRAWING
for _e in Event:
    TRANSITIONS[(Phase.WITHDRAWING, _e)] = Phase.WITHDRAWING


def next_phase(phase: Phase, event: Event) -> Phase:
    """The phase ``event`` takes ``phase`` to (:data:`TRANSITIONS`); PhaseError if none."""
    try:
        return TRANSITIONS[(phase, event)]
    except KeyError:
        raise PhaseError(f"no transition from {phase.value!r} on {event.name}") from None


Command = Callable[["ControllerSide", float, Array, Array], tuple[ControlOutput, Array]]

_NAN6 = np.full(6, np.nan)


def _hold(side: "ControllerSide", t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    """The arm held: at the calibration motion's end if there was one, else where it was when
    the hold began."""
    s = side.shared
    if s.excitation is not None:
        return side.commander.track(t, q, qd, s.excitation), _NAN6
    if s.started and t >= s.schedule.start:
        raise RuntimeError("control before the first camera frame")
    return side.commander.hold(t, q, qd), _NAN6


def _calibrating(side: "ControllerSide", t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    assert s.excitation is not None
    return side.commander.track(t, q, qd, s.excitation), _NAN6


def _touching(side: "ControllerSide", t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    if s.probe is not None and t >= s.probe.t0:
        return side.commander.track(t, q, qd, s.probe), _NAN6
    return _hold(side, t, q, qd)  # the touches' path starts at the next frame


def _visual(side: "ControllerSide", t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    if s.ctl is None or s.planner is None:
        raise RuntimeError("control before the first camera frame")
    out, y_d = side.commander.visual(t, q, qd, s.ctl, s.planner, s.obs, side.arm)
    d = side.safety.saturated_for(t, out.saturated)
    if out.saturated and d > side.safety.max_saturated:
        what = "joint speeds" if side.commander.velocity else "torques"
        side.begin_safe_stop(t, q, f"{what} saturated for {d:.2f} s at t = {t:.3f} s")
    return out, y_d


def _withdrawing(side: "ControllerSide", t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    assert s.withdrawal is not None
    out = side.commander.track(t, q, qd, s.withdrawal.path)
    if t >= s.withdrawal.path.motion_end + 0.2 + side.commander.lead and s.stop_reason is None:
        s.stop_reason = s.withdrawal.reason + "; knife withdrawn"
    return out, _NAN6


#: each phase's command for one control period: (out, y_d), y_d NaN while a joint path is tracked
COMMANDS: dict[Phase, Command] = {
    Phase.HOLD: _hold,
    Phase.CALIBRATING: _calibrating,
    Phase.AT_REST: _hold,
    Phase.TOUCHING: _touching,
    Phase.VISUAL: _visual,
    Phase.WITHDRAWING: _withdrawing,
}
