"""Deformable object: the mass-spring model of eq. (1), its equilibrium solver, knife
contact and cutting, and cut-quality measurement in material coordinates."""

from .knife import Blade, Contact, CutEvent, blade_vector, contact, sever
from .model import GRAVITY, SpringModel, delta_sum, energy_grad, explicit_step, from_mesh
from .object import DeformableObject, SettleReport
from .solve import EquilibriumResult, EquilibriumSolver

__all__ = [
    "Blade", "Contact", "CutEvent", "blade_vector", "contact", "sever",
    "GRAVITY", "SpringModel", "delta_sum", "energy_grad", "explicit_step", "from_mesh",
    "DeformableObject", "SettleReport", "EquilibriumResult", "EquilibriumSolver",
]
