"""Everything a rig runs: the setup (design and belief), marker detection and tracking, the
calibration estimators, the material estimator (eq. 8-11), the deformation predictor, the
planner (eq. 12-15), the control law (eq. 24-29) and the safe stop.

It sees only camera frames, joint readings and the wrist force sensor, and imports nothing of
the plant (:mod:`viscut.plant`) or of the simulation (:mod:`viscut.sim`); an import-linter
contract checks this."""

from viscut.controller.setup import Calibration, ControllerSetup
from viscut.controller.side import ControllerSide, FrameReport, nominal_theta

__all__ = ["Calibration", "ControllerSetup", "ControllerSide", "FrameReport", "nominal_theta"]
