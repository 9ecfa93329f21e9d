"""What the frame path leaves for the control path and the run's records, declared as data.

:class:`Shared` is the one object a frame changes that the control path reads. When the
frames run in another process (:mod:`viscut.sim.frame_path`, :mod:`viscut.sim.realtime`) it is
what crosses: :meth:`Shared.outgoing` picks its fields (those marked ``once`` only when the frame
replaced them: the camera estimate, the calibration motions, the touches' path, the visual
controller, which the control path steps alone after its creation, and a safe stop; the
belief's arm and camera models travel by reference once both sides hold them), and
:meth:`Shared.adopt` takes them in.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from viscut.controller.belief import Belief
from viscut.controller.calib import PoseEstimate
from viscut.controller.camera_arm import CameraEstimate
from viscut.controller.control import VisualTrackingController, VisualVelocityController
from viscut.controller.observer import MarkerObserver
from viscut.controller.estimate import Estimator
from viscut.controller.material import MaterialBelief
from viscut.controller.phases import Phase
from viscut.controller.plan import Phases, Planner
from viscut.controller.plan.excitation import ExcitationPlan, JointPath
from viscut.controller.safety import Withdrawal

Array = NDArray[np.float64]

__all__ = ["Shared", "VisionStats"]

_ONCE = {"once": True}


@dataclass
class VisionStats:
    """What the front end and the vision watch measured, for the records."""

    hidden_frames: int = 0  # frames in which some marker was dropped as hidden
    small_markers: bool = False  # the run detects with the small-marker detector
    longest_blind: float = 0.0  # s: the longest time without a knife marker seen
    reprojection_px: float = float("nan")  # the knife markers through the belief, first frame
    late_starts: list[float] = field(default_factory=list)  # s: joint paths started later (clock)


@dataclass
class Shared:
    """The controller's state that the control path reads (see the module docstring)."""

    obs: MarkerObserver
    est: Estimator
    schedule: Phases  # the approach, plunge, cut and withdrawal (after any calibration motion)
    material: MaterialBelief
    feat_rest_believed: Array  # (l, 3) the feature markers at rest as last anchored (F_o)
    phase: Phase = Phase.HOLD
    started: bool = False  # a frame's results have arrived
    stop_reason: str | None = None
    planner: Planner | None = None
    touch_report: dict[str, Any] = field(default_factory=dict)
    vision: VisionStats = field(default_factory=VisionStats)
    belief: Belief | None = None
    camera_estimate: CameraEstimate | None = field(default=None, metadata=_ONCE)
    object_estimate: PoseEstimate | None = field(default=None, metadata=_ONCE)
    excitation: ExcitationPlan | None = field(default=None, metadata=_ONCE)  # the current calibration motion
    excitations: tuple[ExcitationPlan, ...] = field(default=(), metadata=_ONCE)  # all planned
    probe: JointPath | None = field(default=None, metadata=_ONCE)  # the touches' path
    ctl: VisualTrackingController | VisualVelocityController | None = field(default=None, metadata=_ONCE)
    withdrawal: Withdrawal | None = field(default=None, metadata=_ONCE)

    #: the fields sent only when replaced
    ONCE: ClassVar[tuple[str, ...]] = ()

    def outgoing(self, sent: dict[str, Any]) -> dict[str, Any]:
        """The fields to send after a frame: every field, except a ``once`` field that is the
        object already sent (``sent`` holds those and is updated)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.metadata.get("once"):
                if f.name in sent and sent[f.name] is v:
                    continue
                sent[f.name] = v
            out[f.name] = v
        return out

    def first_sent(self) -> dict[str, Any]:
        """What a process that forked from this state already holds of the ``once`` fields."""
        return {n: getattr(self, n) for n in Shared.ONCE}

    def adopt(self, st: dict[str, Any]) -> None:
        """Take the fields a frame processed elsewhere sent (:meth:`outgoing`). What the control
        path decided itself stays: a safe stop it began and a stop reason it set."""
        st = dict(st)
        if self.withdrawal is not None:
            st.pop("withdrawal", None)
        if self.stop_reason is not None:
            st.pop("stop_reason", None)
        for name, v in st.items():
            setattr(self, name, v)
        if self.withdrawal is not None:
            self.phase = Phase.WITHDRAWING


Shared.ONCE = tuple(f.name for f in fields(Shared) if f.metadata.get("once"))
