"""The controller's belief of the material: the predictor's sag ratio m/k (eq. 8's
theta2 / theta1), how sure it is, and a note saying where it came from.

In given mode with an estimating ``estimator.mode`` the ratio is measured at rest through the
given calibration (:func:`~viscut.controller.estimate.equilibrium_ratio`). In online mode it is
the sag measured with the touches and the object's pose on the table
(:func:`~viscut.controller.calib.refine_pose_with_prior` with ``shape``):
:meth:`MaterialBelief.judge_sag` takes that measurement or keeps the belief, with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from viscut.controller.setup import ControllerSetup

__all__ = ["MaterialBelief", "SagVerdict", "SAG_RESOLVED_SD", "MATERIAL_FACTOR"]

#: the sag measured with the touches and the object's pose (online mode) is used when it
#: exceeds this many standard deviations of what they resolve of it (the table's height held
#: as believed: its own sd is reported with the ratio); a sag at or below zero is refused
SAG_RESOLVED_SD = 1.0

#: the sag measured online is believed only if it puts the material within this factor of the
#: believed one (users misjudge a sponge's stiffness or density by a factor of about 2); beyond
#: it, a table height or tilt that is off explains the image better
MATERIAL_FACTOR = 3.0

ESTIMATING = ("rls", "gradient", "gradient_paper")


class SagVerdict(Enum):
    """What :meth:`MaterialBelief.judge_sag` made of a sag measurement."""

    UNRESOLVED = "unresolved"  # below what the image resolves: the belief stays, pose only
    REFUSED = "refused"  # beyond MATERIAL_FACTOR: back to the believed material, pose only
    MEASURED = "measured"  # the ratio scaled by it


@dataclass
class MaterialBelief:
    """The sag ratio in use (s^2), its sd, and what it is (``note``).

    ``estimate_ratio``: measured at rest through a given calibration; ``estimate_sag``: measured
    online with the touches; ``sag_measured``: the ratio in use was measured online."""

    ratio: float
    nominal: float
    note: str
    estimate_ratio: bool = False
    estimate_sag: bool = False
    sigma: float = np.inf
    sag_measured: bool = False

    @classmethod
    def from_setup(cls, c: ControllerSetup, ratio_nominal: float) -> "MaterialBelief":
        """The belief a run starts with, and which measurement (if any) may change it."""
        e = c.estimator
        online = c.calibration.mode == "online"
        th0 = np.asarray(e.theta0, float)
        if e.mode == "known" or (online and e.mode != "none"):
            r0 = ratio_nominal
        else:
            r0 = float(th0[1] / th0[0]) if th0[0] > 0 else 0.0
        estimating = e.mode in ESTIMATING
        note = (
            "believed material (estimator mode " + repr(e.mode) + ")"
            if not estimating
            else "believed material: no sag measured yet"
        )
        sag = estimating and online and r0 > 0 and c.planner.compensate_deformation
        if estimating and online and not c.planner.compensate_deformation:
            note = "believed material: deformation compensation is off (the plan uses the rest shape)"
        if sag and c.calibration.table_sd is None:
            sag = False
            note = "believed material: without the table prior the sag cannot be told apart from the object's height"
        return cls(r0, ratio_nominal, note, estimate_ratio=estimating and not online, estimate_sag=sag)

    def keep(self, why: str) -> None:
        """The believed material stays, for ``why``."""
        self.note = f"believed material: {why}"

    def judge_sag(self, scale: float, sd_image: float, sag_mm: float, table_sd: float) -> SagVerdict:
        """A sag measured at ``scale`` times the model's at the current ratio (``sag_mm`` at
        scale 1), resolved by the touches and the image to ``sd_image`` (relative), the table's
        height known to ``table_sd`` (m): taken, refused, or not resolved."""
        if not scale > SAG_RESOLVED_SD * sd_image:
            # a stiff object (the sag below what the image resolves), or a measured sag at or
            # below zero (the top above its rest height: the marker model does not fit); a
            # ratio measured before stays
            if not self.sag_measured:
                self.note = (
                    f"believed material: the sag is not measurable (measured "
                    f"{scale * sag_mm:.3f} mm against the believed material's {sag_mm:.3f} mm; "
                    f"resolved to {sd_image * sag_mm:.3f} mm)"
                )
            return SagVerdict.UNRESOLVED
        implied = self.ratio * scale / self.nominal
        if not 1.0 / MATERIAL_FACTOR <= implied <= MATERIAL_FACTOR:
            # a material misjudged by more than that is less likely than a table prior that is
            # off (its height or tilt): the sag would absorb the table's error
            self.note = (
                f"believed material: the sag measured implies a material {implied:.2f}x the "
                f"believed one, beyond a factor {MATERIAL_FACTOR:g}; the object's height or tilt "
                "on the table is more likely off"
            )
            self.ratio = self.nominal
            self.sigma = np.inf
            self.sag_measured = False
            return SagVerdict.REFUSED
        # its sd: what the touches and the image resolve, and the table height's own sd
        self.sigma = self.ratio * float(np.hypot(sd_image, table_sd / max(sag_mm * 1e-3, 1e-12)))  # s^2
        self.ratio *= scale
        self.sag_measured = True
        self.note = (
            f"sag ratio measured at rest: {self.ratio:.4g} s^2 (sd "
            f"{100 * self.sigma / self.ratio:.0f} % with the table height's), "
            f"{self.ratio / self.nominal:.3f}x the believed material's"
        )
        return SagVerdict.MEASURED

    def measured_at_rest(self, ratio: float, sigma: float) -> None:
        """The equilibrium ratio measured through the given calibration."""
        self.ratio, self.sigma = max(ratio, 0.0), sigma
        self.note = (
            f"sag ratio measured at rest through the given calibration: {self.ratio:.4g} s^2, "
            f"{self.ratio / self.nominal:.3f}x the believed material's"
        )
