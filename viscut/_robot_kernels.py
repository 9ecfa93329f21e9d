"""numba kernel of the arm's marker kinematics (eq. 22), run at every control step; its
numpy reference is :meth:`viscut.robot.Arm._kinematics_ref`. Private to viscut."""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def marker_kinematics(T_wb, oMk, Jk, markers, T, X, J, Jk_w, r_base):  # pragma: no cover - jitted
    """Eq. (22) from the knife frame's pose ``oMk`` (4, 4, base frame) and its Jacobian ``Jk``
    (6, nv, base-aligned, at X_R): the knife pose T = T_wb oMk, the marker offsets
    r_i = R_k X_i (base-aligned), the markers X_i = p + R_wb r_i, their Jacobians
    J_i = R_wb (Jv - [r_i]x Jw) and the world-aligned knife Jacobian, into the outputs.
    Reference: ``viscut.robot.Arm._kinematics_ref``."""
    nv = Jk.shape[1]
    for a in range(4):
        for b in range(4):
            s = 0.0
            for c in range(4):
                s += T_wb[a, c] * oMk[c, b]
            T[a, b] = s
    for i in range(3):
        for a in range(3):
            r_base[i, a] = oMk[a, 0] * markers[i, 0] + oMk[a, 1] * markers[i, 1] + oMk[a, 2] * markers[i, 2]
    for i in range(3):
        for a in range(3):
            X[i, a] = T[a, 3] + T_wb[a, 0] * r_base[i, 0] + T_wb[a, 1] * r_base[i, 1] + T_wb[a, 2] * r_base[i, 2]
    for n in range(nv):
        v0, v1, v2 = Jk[0, n], Jk[1, n], Jk[2, n]
        w0, w1, w2 = Jk[3, n], Jk[4, n], Jk[5, n]
        for a in range(3):
            Jk_w[a, n] = T_wb[a, 0] * v0 + T_wb[a, 1] * v1 + T_wb[a, 2] * v2
            Jk_w[3 + a, n] = T_wb[a, 0] * w0 + T_wb[a, 1] * w1 + T_wb[a, 2] * w2
        for i in range(3):
            r0, r1, r2 = r_base[i, 0], r_base[i, 1], r_base[i, 2]
            b0 = v0 - (r1 * w2 - r2 * w1)
            b1 = v1 - (r2 * w0 - r0 * w2)
            b2 = v2 - (r0 * w1 - r1 * w0)
            for a in range(3):
                J[i, a, n] = T_wb[a, 0] * b0 + T_wb[a, 1] * b1 + T_wb[a, 2] * b2
