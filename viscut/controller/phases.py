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
the control path only commands in the phase it is given
(:data:`viscut.controller.commands.COMMANDS`), and may begin the safe stop.
"""

from __future__ import annotations

from enum import Enum

__all__ = ["Phase", "Event", "TRANSITIONS", "next_phase", "PhaseError"]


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
