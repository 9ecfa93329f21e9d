"""Simulation wiring: a scenario built into plant and controller, and the loop that runs them."""

from viscut.sim.loop import RunRecord, simulate
from viscut.sim.scene import scene_view
from viscut.sim.world import World, build_world, make_plant_object

__all__ = ["RunRecord", "simulate", "scene_view", "World", "build_world", "make_plant_object"]
