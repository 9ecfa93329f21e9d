"""Simulation: world setup from a scenario, the controller side, the multi-rate loop."""

from .controller_side import ControllerSide, nominal_theta
from .loop import RunRecord, scene_view, simulate
from .world import RunFailed, World, build_world, make_plant_object

__all__ = ["ControllerSide", "nominal_theta", "RunRecord", "scene_view", "simulate", "RunFailed", "World",
           "build_world", "make_plant_object"]
