"""numba kernels of the arm simulation's per-step checks (torque limits, state faults); their
numpy reference is :meth:`viscut.plant.arm.ArmSim._step_ref`. Private to viscut."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def clip_torques(tau, lim, out):  # pragma: no cover (numba)
    """out = tau clipped to [-lim, lim]; returns (all finite, any clipped). The arm
    simulation's per-step torque check (``ArmSim.step``; reference ``ArmSim._step_ref``)."""
    finite = True
    clipped = False
    for i in range(tau.shape[0]):
        v = tau[i]
        if not np.isfinite(v):
            finite = False
        lo, hi = -lim[i], lim[i]
        c = min(max(v, lo), hi)
        if c != v:
            clipped = True
        out[i] = c
    return finite, clipped


@njit(cache=True, nogil=True)
def arm_state_fault(q, qd, q_lower, q_upper, qd_limit):  # pragma: no cover (numba)
    """The first fault of the arm's state after a step: (0, -1) none, (1, -1) a non-finite
    value, (2, j) joint j past its position limit, (3, j) joint j past twice its velocity
    limit (checked in this order, as ``ArmSim._step_ref``)."""
    for i in range(q.shape[0]):
        if not np.isfinite(q[i]):
            return 1, -1
    for i in range(qd.shape[0]):
        if not np.isfinite(qd[i]):
            return 1, -1
    for i in range(q.shape[0]):
        if q[i] < q_lower[i] or q[i] > q_upper[i]:
            return 2, i
    for i in range(qd.shape[0]):
        if abs(qd[i]) > 2 * qd_limit[i]:
            return 3, i
    return 0, -1
