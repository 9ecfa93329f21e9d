"""A deformable object as the plant sees it: model + state + solver + cut record.

:meth:`DeformableObject.settle` is one object update: with the knife held at a pose, solve
to equilibrium, sever the springs the blade has stretched past the fracture strain, and
re-solve until nothing more breaks (at most ``max_rounds`` rounds; the report says if that
cap was hit).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.mesh import TetMesh, pull_back, tet_edge_ids
from viscut.deform.knife import Blade, Contact, CutEvent, blade_clear_of, blade_vector, contact, sever
from viscut.deform.model import SpringModel
from viscut.deform.solve import EquilibriumResult, EquilibriumSolver

Array = NDArray[np.float64]

__all__ = ["DeformableObject", "SettleReport", "Settling"]


@dataclass(frozen=True)
class SettleReport:
    """Outcome of one object update: last solve, springs cut, contact, rounds used."""

    result: EquilibriumResult
    cut: int
    contact: Contact
    rounds: int
    round_cap_hit: bool


def _no_contact() -> Contact:
    e = np.zeros(0)
    return Contact(np.zeros(0, np.int64), e, np.zeros((0, 3)), np.zeros(3), np.zeros(3))


class Settling:
    """The object update both plants share (:class:`DeformableObject`, the FEM plant's
    ``FemObject``): :meth:`settle` calls the plant's ``_settle`` unless nothing can change.

    When the object is already at its equilibrium without the knife and there is no knife or
    the blade is clear of it (:func:`~viscut.deform.knife.blade_clear_of`), the last result
    is returned without a solve (``rounds = 0``). The cached result is tied to the model and
    the positions it holds for: a new model (a new ratio, a cut) or positions set from
    outside make it stale.
    """

    model: Any  # the plant's model (SpringModel, or the FEM plant's FemModel)
    node_pos: Array
    blade: Any  # the knife.Blade the object is cut with
    _free_result: tuple | None = None  # (model, last result) of a solve without contact
    _motion: tuple | None = None  # (knife position, equilibrium) of the last two solves with the knife

    def _extrapolated(self, T_obj_knife: ArrayLike | None) -> Array | None:
        """A second warm start for the next solve: the last equilibrium moved on
        by its last change, scaled by how far the knife moves now against how far it moved
        then (the knife moves steadily between object updates, and so does the material in
        front of it). The solver starts from it only if its energy is lower."""
        hist = self._motion
        if T_obj_knife is None or hist is None or len(hist) < 2:
            return None
        (p0, x0), (p1, x1) = hist
        if x1 is not self.node_pos or x0.shape != x1.shape:
            return None  # positions set from outside since
        d_prev = p1 - p0
        dd = float(d_prev @ d_prev)
        if dd <= 0.0:
            return None
        alpha = min(max(float((np.asarray(T_obj_knife, float)[:3, 3] - p1) @ d_prev) / dd, 0.0), 1.5)
        return x1 + alpha * (x1 - x0)

    def _record_motion(self, T_obj_knife: ArrayLike | None) -> None:
        if T_obj_knife is None:
            self._motion = None
            return
        entry = (np.asarray(T_obj_knife, float)[:3, 3].copy(), self.node_pos)
        self._motion = (self._motion[-1], entry) if self._motion else (entry,)

    def _settle(self, T_obj_knife: ArrayLike | None, time: float) -> SettleReport:
        raise NotImplementedError

    def settle(self, T_obj_knife: ArrayLike | None, time: float = 0.0) -> SettleReport:
        """One object update with the knife at ``T_obj_knife`` (F_o; None: no knife)."""
        free = self._free_result
        if (
            free is not None
            and free[0] is self.model
            and free[1].pos is self.node_pos
            and (T_obj_knife is None or blade_clear_of(self.node_pos, T_obj_knife, self.blade))
        ):
            return SettleReport(free[1], 0, _no_contact(), 0, False)
        rep = self._settle(T_obj_knife, time)
        self._record_motion(T_obj_knife)
        self._free_result = (
            (self.model, rep.result)
            if (
                rep.cut == 0
                and len(rep.contact.springs) == 0
                and not np.any(rep.contact.force)
                and rep.result.converged
            )
            else None
        )
        return rep


class DeformableObject(Settling):
    """The object: an immutable-per-version :class:`SpringModel` and its node positions."""

    def __init__(
        self,
        mesh: TetMesh,
        model: SpringModel,
        blade: Blade,
        fracture_strain: float | ArrayLike,
        solver: EquilibriumSolver | None = None,
        max_rounds: int = 8,
        budget: int = 0,
    ):
        self.mesh = mesh
        self.model = model
        self.blade = blade
        # one value, or one per spring of the uncut model (see ``knife.sever``)
        fs = np.asarray(fracture_strain, dtype=float)
        self.fracture_strain: float | Array = float(fs) if fs.ndim == 0 else fs
        self.solver = solver or EquilibriumSolver()
        self.max_rounds = max_rounds
        # L-BFGS iterations for the first solve of an update with the knife (0: to the
        # tolerance; the controller's predictor sets a real-time budget). A solve cut short
        # goes on from where it stopped at the next update; the re-solves after a cut always
        # converge, since the next cut test needs the new model's equilibrium
        if budget < 0:
            raise ValueError(f"budget must be >= 0, got {budget}")
        self.budget = int(budget)
        self.node_pos = model.node_rest.copy()
        self.cuts: list[CutEvent] = []
        self._tet_edges = tet_edge_ids(mesh)
        self._intact_key: tuple[int, int] | None = None
        self._intact = np.ones(mesh.n_tets, dtype=bool)

    def _settle(self, T_obj_knife: ArrayLike | None, time: float) -> SettleReport:
        """Solve to equilibrium with the knife at ``T_obj_knife`` (None: no knife) and cut."""
        bv = None if T_obj_knife is None else blade_vector(T_obj_knife, self.blade)
        cut = 0
        rounds = 0
        start = self.node_pos
        guess = self._extrapolated(T_obj_knife)
        while True:
            rounds += 1
            if rounds == 1 and bv is not None and self.budget > 0:
                full, self.solver.max_iter = self.solver.max_iter, self.budget
                try:
                    res = self.solver.solve(self.model, start, bv, guess)
                finally:
                    self.solver.max_iter = full
            else:
                res = self.solver.solve(self.model, start, bv, guess if rounds == 1 else None)
            start = res.pos
            self.node_pos = res.pos
            if bv is None:
                return SettleReport(res, 0, _no_contact(), rounds, False)
            c = contact(self.model, self.node_pos, bv)
            new_model, events = sever(self.model, self.node_pos, bv, self.fracture_strain, time, at=c)
            if not events:
                return SettleReport(res, cut, c, rounds, False)
            self.model = new_model
            self.cuts.extend(events)
            cut += len(events)
            if rounds >= self.max_rounds:
                res = self.solver.solve(self.model, self.node_pos, bv)
                self.node_pos = res.pos
                return SettleReport(res, cut, contact(self.model, self.node_pos, bv), rounds, True)

    def intact_tets(self) -> NDArray[np.bool_]:
        """(t,) tetrahedra none of whose springs has been cut (cached per model version)."""
        key = (id(self.model), self.model.version)
        if self._intact_key != key:
            alive = np.zeros(len(self.mesh.edges), dtype=bool)
            alive[self.model.spring_id] = True
            self._intact = np.asarray(alive[self._tet_edges].all(axis=1))
            self._intact_key = key
        return self._intact

    def material_of(self, points_obj: ArrayLike) -> tuple[Array, Array]:
        """Pull deformed points (F_o) back to material coordinates through the intact
        tetrahedra; see :func:`mesh.pull_back`."""
        return pull_back(self.mesh, self.node_pos, points_obj, self.intact_tets())
