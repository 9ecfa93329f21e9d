"""The safe stop: withdraw the knife along the blade's up direction, from the encoders only
(the camera may be what failed), then stop.

It begins when no knife marker was seen for ``controller.max_blind`` s in the plunge or the cut
(:meth:`SafeStop.watch_vision`, frame path), when the law's command saturated for
``controller.max_saturated`` s (:meth:`SafeStop.watch_saturation`, control path), or when a
supervisor asks (no frames arriving at all).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from viscut.controller.plan.excitation import JointPath
from viscut.robot import Arm

Array = NDArray[np.float64]

__all__ = ["Withdrawal", "SafeStop", "withdrawal"]


@dataclass(frozen=True)
class Withdrawal:
    """A safe stop begun: the joint path up and why."""

    path: JointPath
    reason: str

    def done_at(self, lead: float) -> float:
        """When the knife is withdrawn and the run stops: the path's end, ``SETTLE`` s for the
        arm to come to rest on it, and the commands' ``lead`` (s) across the actuation."""
        return self.path.motion_end + SETTLE + lead


#: s: after the withdrawal's path ends, the arm comes to rest on it for this long
SETTLE = 0.2


def withdrawal(arm: Arm, q: Array, t: float, lift: float, reason: str) -> Withdrawal:
    """The path that lifts the knife by ``lift`` m along the blade's up direction from ``q`` at
    ``t`` in one second (held where it is if that is out of reach)."""
    T = arm.knife_pose(q)
    T_up = T.copy()
    T_up[:3, 3] += lift * T[:3, 2]
    try:
        q_up = arm.ik(T_up, q, tol=1e-7)
    except Exception:  # unreachable: hold where it is (the stop still happens)
        q_up = np.asarray(q, dtype=float).copy()
    return Withdrawal(JointPath([q, q_up], t, 1.0, arm.qd_limit), reason)


class SafeStop:
    """The watches that begin a safe stop, and the blind time they measured."""

    def __init__(self, max_blind: float, max_saturated: float):
        self.max_blind = float(max_blind)
        self.max_saturated = float(max_saturated)
        self.longest_blind = 0.0
        self._t_first: float | None = None
        self._last_seen: float | None = None
        self._sat_since: float | None = None

    def blind_for(self, t: float, seen: bool) -> float:
        """The frame path's watch: s since the last frame that showed a knife marker (or since
        the first frame); the longest is kept."""
        if self._t_first is None:
            self._t_first = t
        if seen:
            self._last_seen = t
        ref = self._last_seen if self._last_seen is not None else self._t_first
        blind = t - ref
        self.longest_blind = max(self.longest_blind, blind)
        return blind

    def saturated_for(self, t: float, saturated: bool) -> float:
        """The control path's watch: s the command has been saturated (0 when it is not)."""
        if not saturated:
            self._sat_since = None
            return 0.0
        self._sat_since = t if self._sat_since is None else self._sat_since
        return t - self._sat_since
