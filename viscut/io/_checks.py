"""numba kernels of the per-period checks on what crosses to and from an arm (a reading's
joints, a command's values): a few comparisons on six numbers, which as numpy calls cost tens
of microseconds of a 1 ms period. Private to viscut; their callers
(:func:`viscut.io.base.command_problem`, the real-time runner's reading check) give the
messages."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def reading_fault(q, qd, q_last, speed, dt, slack):  # pragma: no cover (numba)
    """The first fault of a joint reading: (0, -1) none, (1, -1) a value not finite, (2, j)
    joint j moved more than ``speed[j] dt + slack`` from ``q_last`` (j the joint furthest
    beyond its limit, relative to it). An empty ``q_last`` skips the jump check."""
    for i in range(q.shape[0]):
        if not (np.isfinite(q[i]) and np.isfinite(qd[i])):
            return 1, -1
    worst, j = 1.0, -1
    for i in range(q_last.shape[0]):
        r = abs(q[i] - q_last[i]) / (speed[i] * dt + slack)
        if r > worst:
            worst, j = r, i
    if j >= 0:
        return 2, j
    return 0, -1


@njit(cache=True, nogil=True)
def value_fault(u, lim):  # pragma: no cover (numba)
    """The first fault of a command: (0, -1) none, (1, -1) a value not finite, (2, j) joint j
    (the first) beyond ``+-lim[j]``."""
    for i in range(u.shape[0]):
        if not np.isfinite(u[i]):
            return 1, -1
    for i in range(u.shape[0]):
        if abs(u[i]) > lim[i]:
            return 2, i
    return 0, -1


@njit(cache=True, nogil=True)
def inside_box(p, lo, hi):  # pragma: no cover (numba)
    """Whether every ``lo[i] <= p[i] <= hi[i]`` (False for a value not finite)."""
    for i in range(p.shape[0]):
        if not (lo[i] <= p[i] <= hi[i]):
            return False
    return True


def warm_checks() -> None:
    """Call each kernel once on throwaway values, so that it is compiled or loaded from numba's
    cache now and not in a control period."""
    z = np.zeros(6)
    one = np.ones(6)
    reading_fault(z, z, z, one, 1e-3, 1e-3)
    value_fault(z, one)
    inside_box(z, -one, one)
