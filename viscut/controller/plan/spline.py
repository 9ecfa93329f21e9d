"""Cardinal splines (section 3.2): piecewise cubic Hermite curves through knots with tangents
m_i = (1 - c) (P_{i+1} - P_{i-1}) / (t_{i+1} - t_{i-1}) (one-sided at the ends); tension
c = 0 is the Catmull-Rom spline, c = 1 gives zero tangents. The curve passes through every
knot and is C1. Works for any number of dimensions (3D paths, 6-vectors of image points over
time).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["CardinalSpline", "chord_parameter"]


def chord_parameter(points: ArrayLike) -> Array:
    """Cumulative chord length of a polyline (k, d): a parameter close to arc length."""
    P = np.asarray(points, dtype=float)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


class CardinalSpline:
    """Cardinal spline through ``values`` (k, d) at strictly increasing ``knots`` (k,).

    ``__call__(t, nu)`` evaluates the value (nu = 0), first (1) or second (2) derivative at
    ``t`` (scalar or (n,)); outside the knot range the end segments are extrapolated as
    cubics unless ``clamp`` is True, in which case t is clamped to the range.
    """

    def __init__(self, knots: ArrayLike, values: ArrayLike, tension: float = 0.0, clamp: bool = True):
        t = np.asarray(knots, dtype=float)
        P = np.asarray(values, dtype=float)
        if P.ndim == 1:
            P = P[:, None]
        if t.ndim != 1 or len(t) < 2 or len(t) != len(P):
            raise ValueError(f"need >= 2 knots matching the values, got {t.shape} and {P.shape}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("knots must be strictly increasing")
        if not 0.0 <= tension <= 1.0:
            raise ValueError(f"tension must be in [0, 1], got {tension}")
        m = np.empty_like(P)
        m[1:-1] = (P[2:] - P[:-2]) / (t[2:] - t[:-2])[:, None]
        m[0] = (P[1] - P[0]) / (t[1] - t[0])
        m[-1] = (P[-1] - P[-2]) / (t[-1] - t[-2])
        self.knots, self.values, self.tangents = t, P, (1.0 - tension) * m
        self.clamp = clamp
        # power-basis coefficients per segment, in the local variable s = (t - t_i) / h_i
        h = np.diff(t)[:, None]
        p0, p1 = P[:-1], P[1:]
        m0, m1 = self.tangents[:-1] * h, self.tangents[1:] * h
        self._c = np.stack([2 * p0 - 2 * p1 + m0 + m1, -3 * p0 + 3 * p1 - 2 * m0 - m1, m0, p0])  # (4, k-1, d)
        self._h = h[:, 0]
        self._klist = t.tolist()

    def eval3(self, t: float) -> tuple[Array, Array, Array]:
        """Value, first and second derivative at one scalar t (fast path for control loops)."""
        import bisect

        k = self._klist
        tc = min(max(t, k[0]), k[-1]) if self.clamp else t
        i = min(max(bisect.bisect_right(k, tc) - 1, 0), len(k) - 2)
        h = self._h[i]
        s = (tc - k[i]) / h
        a, b, c, d = self._c[:, i]
        y = ((a * s + b) * s + c) * s + d
        if self.clamp and (t < k[0] or t > k[-1]):
            z = np.zeros_like(y)
            return y, z, z
        return y, ((3 * a * s + 2 * b) * s + c) / h, (6 * a * s + 2 * b) / (h * h)

    def eval3_many(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """Value, first and second derivative at many times (n,) at once: (n, d) each, the
        values of :meth:`eval3` (one segment search for all three; the power-basis form). One
        numba kernel (the planner tabulates nested blends of these at every
        frame); :meth:`_eval3_many_ref` is the numpy reference, to the bit."""
        ts = np.ascontiguousarray(np.asarray(t, dtype=float).reshape(-1))
        d = self.values.shape[1]
        out = np.empty((3, len(ts), d))
        _eval3_kernel(self.knots, self._h, self._c, ts, self.clamp, out)
        return out[0], out[1], out[2]

    def _eval3_many_ref(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """Numpy reference of :meth:`eval3_many`."""
        ts = np.asarray(t, dtype=float).reshape(-1)
        k = self.knots
        tc = np.clip(ts, k[0], k[-1]) if self.clamp else ts
        i = np.clip(np.searchsorted(k, tc, side="right") - 1, 0, len(k) - 2)
        h = self._h[i][:, None]
        s = ((tc - k[i]) / self._h[i])[:, None]
        a, b, c, d = self._c[0][i], self._c[1][i], self._c[2][i], self._c[3][i]
        y = ((a * s + b) * s + c) * s + d
        yd = ((3 * a * s + 2 * b) * s + c) / h
        ydd = (6 * a * s + 2 * b) / (h * h)
        if self.clamp:
            out = (ts < k[0]) | (ts > k[-1])
            yd[out] = 0.0
            ydd[out] = 0.0
        return y, yd, ydd

    def __call__(self, t: ArrayLike, nu: int = 0) -> Array:
        ts = np.asarray(t, dtype=float)
        scalar = ts.ndim == 0
        ts = np.atleast_1d(ts)
        k = self.knots
        if self.clamp:
            ts = np.clip(ts, k[0], k[-1])
        i = np.clip(np.searchsorted(k, ts, side="right") - 1, 0, len(k) - 2)
        h = (k[i + 1] - k[i])[:, None]
        s = ((ts - k[i])[:, None]) / h
        p0, p1 = self.values[i], self.values[i + 1]
        m0, m1 = self.tangents[i] * h, self.tangents[i + 1] * h
        if nu == 0:
            h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
            out = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
        elif nu == 1:
            h00, h10, h01, h11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
            out = (h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1) / h
        elif nu == 2:
            h00, h10, h01, h11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
            out = (h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1) / h**2
        else:
            raise ValueError("nu must be 0, 1 or 2")
        if self.clamp and nu > 0:
            outside = (np.asarray(t, dtype=float).reshape(-1) < k[0]) | (np.asarray(t, dtype=float).reshape(-1) > k[-1])
            out[outside] = 0.0
        return out[0] if scalar else out


@njit(cache=True, nogil=True)
def _eval3_kernel(knots, hs, coef, ts, clamp, out):  # pragma: no cover - jitted
    """out[0], out[1], out[2] (n, d): value, first and second derivative of the power-basis
    segments ``coef`` (4, k-1, d) at times ts (n,); the same operations, in the same order,
    as :meth:`CardinalSpline._eval3_many_ref`."""
    k = knots.shape[0]
    d = coef.shape[2]
    lo = knots[0]
    hi = knots[k - 1]
    for n in range(ts.shape[0]):
        t = ts[n]
        tc = min(max(t, lo), hi) if clamp else t
        # searchsorted(side="right") - 1, clipped to a segment
        a_, b_ = 0, k
        while a_ < b_:
            m = (a_ + b_) // 2
            if knots[m] <= tc:
                a_ = m + 1
            else:
                b_ = m
        i = min(max(a_ - 1, 0), k - 2)
        h = hs[i]
        s = (tc - knots[i]) / h
        outside = clamp and (t < lo or t > hi)
        for j in range(d):
            a = coef[0, i, j]
            b = coef[1, i, j]
            c = coef[2, i, j]
            out[0, n, j] = ((a * s + b) * s + c) * s + coef[3, i, j]
            if outside:
                out[1, n, j] = 0.0
                out[2, n, j] = 0.0
            else:
                out[1, n, j] = ((3 * a * s + 2 * b) * s + c) / h
                out[2, n, j] = (6 * a * s + 2 * b) / (h * h)
