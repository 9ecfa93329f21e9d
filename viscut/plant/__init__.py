"""The simulated truth: the arm's dynamics and actuation, the FEM object, the renderer and the
cut's measurement in material coordinates. The mass-spring plant is :mod:`viscut.deform`'s
model with the true material. Nothing here is visible to the controller."""
