"""Each phase's command for one control period (:mod:`viscut.controller.phases`): a joint
path tracked (the hold, the calibration motion, the touches, the safe stop's withdrawal), or
the visual tracking law on the plan (eq. 24-29)."""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np
from numpy.typing import NDArray

from viscut.controller.commander import Commander
from viscut.controller.control import ControlOutput
from viscut.controller.phases import Phase
from viscut.controller.safety import SafeStop
from viscut.controller.state import Shared
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["COMMANDS", "Context"]


class Context(Protocol):
    """What a phase's command uses of the controller (:class:`~viscut.controller.side.ControllerSide`)."""

    shared: Shared
    commander: Commander
    safety: SafeStop

    @property
    def arm(self) -> Arm: ...

    def begin_safe_stop(self, t: float, q: Array, reason: str) -> None: ...


Command = Callable[[Context, float, Array, Array], tuple[ControlOutput, Array]]

_NAN6 = np.full(6, np.nan)


def _hold(side: Context, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    """The arm held: at the calibration motion's end if there was one, else where it was when
    the hold began."""
    s = side.shared
    if s.excitation is not None:
        return side.commander.track(t, q, qd, s.excitation), _NAN6
    if s.started and t >= s.schedule.start:
        raise RuntimeError("control before the first camera frame")
    return side.commander.hold(t, q, qd), _NAN6


def _calibrating(side: Context, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    assert s.excitation is not None
    return side.commander.track(t, q, qd, s.excitation), _NAN6


def _touching(side: Context, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    if s.probe is not None and t >= s.probe.t0:
        return side.commander.track(t, q, qd, s.probe), _NAN6
    return _hold(side, t, q, qd)  # the touches' path starts at the next frame


def _visual(side: Context, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    if s.ctl is None or s.planner is None:
        raise RuntimeError("control before the first camera frame")
    out, y_d = side.commander.visual(t, q, qd, s.ctl, s.planner, s.obs, side.arm)
    d = side.safety.saturated_for(t, out.saturated)
    if out.saturated and d > side.safety.max_saturated:
        what = "joint speeds" if side.commander.velocity else "torques"
        side.begin_safe_stop(t, q, f"{what} saturated for {d:.2f} s at t = {t:.3f} s")
    return out, y_d


def _withdrawing(side: Context, t: float, q: Array, qd: Array) -> tuple[ControlOutput, Array]:
    s = side.shared
    assert s.withdrawal is not None
    out = side.commander.track(t, q, qd, s.withdrawal.path)
    if t >= s.withdrawal.done_at(side.commander.lead) and s.stop_reason is None:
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
