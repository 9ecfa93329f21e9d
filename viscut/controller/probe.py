"""Finding the object's top surface with the knife: a probing touch.

One camera cannot tell a lower object from a sagging one, nor either from the object sliding
along the camera's line of sight: the feature markers are nearly coplanar and seen
obliquely. The knife's height in the robot base, though, is known from the encoders and the
calibrated mount to a fraction of a millimetre. Lowered slowly onto the top, held flat so
that its face presses the material without cutting it, the blade meets the material's
resistance from the height of first contact on (:func:`fit_touch`: a hinge, whatever the
material's stiffness). The controller's own model, pressed the same way, gives the contact
height over the surface it believes in; the difference is the offset of the true surface
from the believed one.

The force is small: the default sponge resists the flat blade with about 0.17 N per mm (a
20 kPa foam 0.7 N per mm), and a sharp edge with 3-30 mN. That takes a wrist force sensor (a
few mN of noise); an arm's joint torques do not resolve it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["TouchFit", "fit_touch"]


@dataclass(frozen=True)
class TouchFit:
    """The result of :func:`fit_touch`.

    Attributes:
        contact: the blade's height (m) at first contact: where the force starts to grow.
        sd: its standard deviation (m), from the fit's cost profile.
        slope: the force's growth below it (N/m): the material's stiffness under the blade.
        peak: the largest force read (N).
        rms: the fit's residual (N).
        n: the readings the fit used (those above the contact and down to ``window`` below it).
    """

    contact: float
    sd: float
    slope: float
    peak: float
    rms: float
    n: int


def _hinge(h: Array, f: Array, grid: Array) -> tuple[Array, Array]:
    """Cost and slope of ``f = k max(0, c - h)`` for each contact height c of ``grid``."""
    cost = np.empty(len(grid))
    slope = np.empty(len(grid))
    for i, c in enumerate(grid):
        x = np.maximum(c - h, 0.0)
        xx = float(x @ x)
        k = max(float(x @ f) / xx, 0.0) if xx > 0 else 0.0
        r = f - k * x
        cost[i], slope[i] = float(r @ r), k
    return cost, slope


def fit_touch(h: ArrayLike, f: ArrayLike, window: float = 0.0015, step: float = 1e-5, noise: float = 0.005) -> TouchFit:
    """The height of first contact from a probing touch: the blade lowered at heights ``h``
    (m, (n,)) read forces ``f`` (N, (n,), the material's push on the blade, positive). The
    force is zero above the contact and grows steadily below it:
    ``f = k max(0, contact - h)``, fitted by a search over the contact height at ``step``
    with k by least squares, on the readings above ``window`` below the highest one that
    clearly presses (ten times the noise and a fifth of the largest force: deeper, the
    material's response bends and a blade may start to cut), the contact searched between
    that reading and ``window`` above it. The standard
    deviation comes from the cost's curvature with the residual as the noise (at least
    ``noise``). The same fit of the model's force curve gives the model's contact; their
    difference is the surface's offset (the contact's own geometry, a blade's contact radius
    above the surface, cancels)."""
    h = np.asarray(h, dtype=float).ravel()
    f = np.asarray(f, dtype=float).ravel()
    if len(h) != len(f) or len(h) < 4:
        raise ValueError(f"fit_touch: needs at least 4 readings of height and force, got {len(h)} and {len(f)}")
    if not (window > 0 and step > 0 and noise > 0):
        raise ValueError("fit_touch: window, step and noise must be > 0")
    # the highest reading that clearly presses: well above the noise and a fifth of the peak
    pressed = f >= max(10.0 * noise, 0.2 * float(np.max(f)))
    if not np.any(pressed):
        return TouchFit(float("nan"), float("inf"), 0.0, float(np.max(np.abs(f))), float("nan"), 0)
    h_star = float(np.max(h[pressed]))
    keep = h >= h_star - window
    hk, fk = h[keep], f[keep]
    grid = np.arange(h_star, min(h_star + window, float(h.max())) + 0.5 * step, step)
    cost, slope = _hinge(hk, fk, grid)
    i = int(np.argmin(cost))
    var = max(cost[i] / max(len(hk) - 2, 1), noise**2)
    w = max(1, int(round(1e-4 / step)))
    curv = (cost[i - w] - 2 * cost[i] + cost[i + w]) / (w * step) ** 2 if w <= i < len(grid) - w else 0.0
    sd = float(np.sqrt(2.0 * var / curv)) if curv > 0 else float("inf")
    return TouchFit(
        float(grid[i]), sd, float(slope[i]), float(np.max(np.abs(f))), float(np.sqrt(cost[i] / len(hk))), int(len(hk))
    )
