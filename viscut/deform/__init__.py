"""The deformation model both sides run: the mass-spring model of eq. (1) and its equilibrium
solver, knife contact and cutting. The plant instantiates it with the true material (or uses
the FEM object of :mod:`viscut.plant.fem`); the controller's predictor with its belief."""

from viscut.deform.knife import Blade, Contact, CutEvent, blade_vector, contact, sever
from viscut.deform.model import GRAVITY, SpringModel, delta_sum, energy_grad, explicit_step, from_mesh
from viscut.deform.object import DeformableObject, SettleReport
from viscut.deform.solve import EquilibriumResult, EquilibriumSolver

__all__ = [
    "Blade",
    "Contact",
    "CutEvent",
    "blade_vector",
    "contact",
    "sever",
    "GRAVITY",
    "SpringModel",
    "delta_sum",
    "energy_grad",
    "explicit_step",
    "from_mesh",
    "DeformableObject",
    "SettleReport",
    "EquilibriumResult",
    "EquilibriumSolver",
]
