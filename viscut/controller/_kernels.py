"""numba kernels of the control step, each with a numpy reference that
``tests/test_robot_control.py`` checks it against:

* ``vtc_core``: the visual tracking controller's algebra (eq. 24-29); reference
  :meth:`viscut.controller.control.VisualTrackingController.step_ref` (the equations as written). The
  numpy version spends about 0.3 ms per step in a few dozen small-array calls (einsum, SVD,
  inverse on 6x6 matrices); fused here it takes about 6 us. Its helpers
  ``singular_values`` (one-sided Jacobi) and ``inverse`` (Gauss-Jordan) are tested against
  LAPACK.
* ``observe``: the marker observer's prediction (eq. 16, 20-22); reference
  :meth:`viscut.controller.control.MarkerObserver._predict_ref`.

Private to viscut.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def singular_values(A):  # pragma: no cover - jitted
    """Singular values of a small square matrix, descending: one-sided Jacobi (Hestenes
    1958) on the columns of a copy, sweeps until every pair is orthogonal to 1e-15 (a few
    sweeps for 6x6). Accurate for small singular values too (relative to the column norms),
    and without LAPACK's workspace allocation and call: the control step needs only these.
    Tested against ``numpy.linalg.svd``."""
    n = A.shape[1]
    m = A.shape[0]
    U = A.copy()
    for _ in range(30):
        off = 0.0
        for p in range(n - 1):
            for q in range(p + 1, n):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for i in range(m):
                    alpha += U[i, p] * U[i, p]
                    beta += U[i, q] * U[i, q]
                    gamma += U[i, p] * U[i, q]
                if gamma == 0.0:
                    continue
                c = abs(gamma) / np.sqrt(alpha * beta)
                if c > off:
                    off = c
                if c < 1e-15:
                    continue
                zeta = (beta - alpha) / (2.0 * gamma)
                t = np.sign(zeta) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta)) if zeta != 0.0 else 1.0
                cs = 1.0 / np.sqrt(1.0 + t * t)
                sn = cs * t
                for i in range(m):
                    up = U[i, p]
                    uq = U[i, q]
                    U[i, p] = cs * up - sn * uq
                    U[i, q] = sn * up + cs * uq
        if off < 1e-15:
            break
    sv = np.empty(n)
    for j in range(n):
        s = 0.0
        for i in range(m):
            s += U[i, j] * U[i, j]
        sv[j] = np.sqrt(s)
    return -np.sort(-sv)


@njit(cache=True, inline="always")
def _matvec(A, b):  # pragma: no cover - jitted
    """A b for a small matrix, summed in column order."""
    out = np.empty(A.shape[0])
    for n in range(A.shape[0]):
        s = 0.0
        for r in range(A.shape[1]):
            s += A[n, r] * b[r]
        out[n] = s
    return out


@njit(cache=True, nogil=True)
def inverse(A, Ainv):  # pragma: no cover - jitted
    """Ainv = A^-1 for a small square matrix: Gauss-Jordan elimination with partial pivoting
    (no LAPACK call or workspace: the control step inverts a 6x6 at 1 kHz). Returns False if
    A is singular to working precision (a zero pivot). Tested against ``numpy.linalg.inv``."""
    n = A.shape[0]
    W = np.empty((n, 2 * n))
    for i in range(n):
        for j in range(n):
            W[i, j] = A[i, j]
            W[i, n + j] = 1.0 if i == j else 0.0
    for c in range(n):
        p = c
        best = abs(W[c, c])
        for r in range(c + 1, n):
            if abs(W[r, c]) > best:
                best = abs(W[r, c])
                p = r
        if best == 0.0:
            return False
        if p != c:
            for j in range(2 * n):
                tmp = W[c, j]
                W[c, j] = W[p, j]
                W[p, j] = tmp
        piv = 1.0 / W[c, c]
        for j in range(2 * n):
            W[c, j] *= piv
        for r in range(n):
            if r != c:
                f = W[r, c]
                if f != 0.0:
                    for j in range(2 * n):
                        W[r, j] -= f * W[c, j]
    for i in range(n):
        for j in range(n):
            Ainv[i, j] = W[i, n + j]
    return True


@njit(cache=True, nogil=True)
def vtc_core(
    M,
    y,
    yd,
    y_d,
    yd_d,
    ydd_d,
    int_err,
    X,
    J,
    dJ,
    Jw,
    w,
    r_base,
    Rb,
    H,
    C,
    G,
    K1,
    K2,
    qd,
    lam,
    ki,
    ki_band,
    dt,
    sigma_min,
    damping,
    tau_limit,
    out,
):  # pragma: no cover - jitted
    """Eq. (24)-(29) after forward kinematics. Updates ``int_err`` in place; writes
    ``out`` (7, nv): rows tau, qd_r, qdd_r, S_q, S_y and dy (first 6 columns of rows 4, 5),
    and tau clipped to +-``tau_limit`` (row 6). Returns (damped, cond, finite, saturated):
    finite is False if tau has a NaN or inf (nothing else is then meaningful).

    J: (3, 3, nv) marker Jacobians (world); X: (3, 3) markers; dJ: (6, nv) knife Jacobian's
    time variation (base-aligned); Jw: (3, nv) its angular part (base-aligned); w = Jw qd.
    H: the joint-space inertia matrix; only its upper triangle is read (Pinocchio's ``crba``
    fills only that).
    """
    nv = qd.shape[0]
    m3 = M[2, :3]
    D = np.empty((3, 2, 3))
    z = np.empty(3)
    zd = np.empty(3)
    for i in range(3):
        for a in range(2):
            for k in range(3):
                D[i, a, k] = M[a, k] - y[2 * i + a] * m3[k]
        z[i] = X[i, 0] * m3[0] + X[i, 1] * m3[1] + X[i, 2] * m3[2] + M[2, 3]
        s = 0.0
        for k in range(3):
            jq = 0.0
            for n in range(nv):
                jq += J[i, k, n] * qd[n]
            s += m3[k] * jq
        zd[i] = s
    DJ = np.zeros((6, nv))
    for i in range(3):
        for a in range(2):
            for n in range(nv):
                s = 0.0
                for k in range(3):
                    s += D[i, a, k] * J[i, k, n]
                DJ[2 * i + a, n] = s
    sv = singular_values(DJ)
    cond = sv[0] / sv[-1] if sv[-1] > 0 else np.inf
    damped = sv[-1] < sigma_min * sv[0]
    DJinv = np.empty((nv, 6))
    if damped:
        mu2 = (damping * sv[0]) ** 2
        A = np.empty((6, 6))
        for r in range(6):
            for c in range(6):
                s = 0.0
                for n in range(nv):
                    s += DJ[r, n] * DJ[c, n]
                A[r, c] = s
            A[r, r] += mu2
        Ai = np.empty((6, 6))
        ok = inverse(A, Ai)
        for n in range(nv):
            for c in range(6):
                s = 0.0
                for r in range(6):
                    s += DJ[r, n] * Ai[r, c]
                DJinv[n, c] = s if ok else np.nan
    else:
        if not inverse(DJ, DJinv):
            DJinv[:] = np.nan
    dy = np.empty(6)
    yd_r = np.empty(6)
    ydd_r = np.empty(6)
    b1 = np.empty(6)
    for r in range(6):
        dy[r] = y[r] - y_d[r]
        if abs(dy[r]) < ki_band:
            int_err[r] += dy[r] * dt
        yd_r[r] = yd_d[r] - lam * dy[r] - ki * int_err[r]
        ydd_r[r] = ydd_d[r] - lam * (yd[r] - yd_d[r]) - ki * dy[r]
        b1[r] = z[r // 2] * yd_r[r]
    qd_r = _matvec(DJinv, b1)
    # Jdot_i qd_r (world): Rb [dJv v - r_i x (dJw v) - (w x r_i) x (Jw v)], v = qd_r
    dJv = np.zeros(3)
    dJw = np.zeros(3)
    wv = np.zeros(3)
    for k in range(3):
        for n in range(nv):
            dJv[k] += dJ[k, n] * qd_r[n]
            dJw[k] += dJ[3 + k, n] * qd_r[n]
            wv[k] += Jw[k, n] * qd_r[n]
    b2 = np.empty(6)
    jdq = np.empty(3)
    for i in range(3):
        r0, r1, r2 = r_base[i, 0], r_base[i, 1], r_base[i, 2]
        # r x dJw
        c0 = r1 * dJw[2] - r2 * dJw[1]
        c1 = r2 * dJw[0] - r0 * dJw[2]
        c2 = r0 * dJw[1] - r1 * dJw[0]
        # (w x r) x wv
        e0 = w[1] * r2 - w[2] * r1
        e1 = w[2] * r0 - w[0] * r2
        e2 = w[0] * r1 - w[1] * r0
        f0 = e1 * wv[2] - e2 * wv[1]
        f1 = e2 * wv[0] - e0 * wv[2]
        f2 = e0 * wv[1] - e1 * wv[0]
        jb0 = dJv[0] - c0 - f0
        jb1 = dJv[1] - c1 - f1
        jb2 = dJv[2] - c2 - f2
        for k in range(3):
            jdq[k] = Rb[k, 0] * jb0 + Rb[k, 1] * jb1 + Rb[k, 2] * jb2
        # J_i qd_r . m3
        jm = 0.0
        for k in range(3):
            s = 0.0
            for n in range(nv):
                s += J[i, k, n] * qd_r[n]
            jm += s * m3[k]
        for a in range(2):
            dterm = 0.0
            for k in range(3):
                dterm += D[i, a, k] * jdq[k]
            r = 2 * i + a
            b2[r] = zd[i] * yd_r[r] + z[i] * ydd_r[r] - (-yd[r] * jm + dterm)
    qdd_r = _matvec(DJinv, b2)
    S_y = np.empty(6)
    for r in range(6):
        S_y[r] = yd[r] - yd_r[r]
    k2s = _matvec(K2, S_y)
    for n in range(nv):
        out[3, n] = qd[n] - qd_r[n]
    finite = True
    saturated = False
    for n in range(nv):
        s = G[n]
        for m in range(nv):
            h = H[n, m] if n <= m else H[m, n]
            s += h * qdd_r[m] + C[n, m] * qd_r[m] - K1[n, m] * out[3, m]
        for i in range(3):
            for a in range(2):
                jd = 0.0
                for k in range(3):
                    jd += J[i, k, n] * D[i, a, k]
                s -= jd * k2s[2 * i + a]
        out[0, n] = s
        out[1, n] = qd_r[n]
        out[2, n] = qdd_r[n]
        if not np.isfinite(s):
            finite = False
        lim = tau_limit[n]
        if abs(s) > lim:
            saturated = True
        out[6, n] = min(max(s, -lim), lim)
    for r in range(6):
        out[4, r] = S_y[r]
        out[5, r] = dy[r]
    return damped, cond, finite, saturated


@njit(cache=True, nogil=True)
def observe(M, X, J, qd, offset, y, yd):  # pragma: no cover - jitted
    """The marker observer's per-step prediction (eq. 16, 20-22): y_i = m12 X_i / m3 X_i plus
    the observer's offset, yd_i = (m12 v_i - y_i m3 v_i) / z_i with v_i = J_i qd, into ``y``,
    ``yd`` (6,). Returns False (nothing written) if a marker is not in front of the camera
    (or its depth is NaN).
    Reference: ``viscut.controller.control.MarkerObserver._predict_ref``."""
    nv = qd.shape[0]
    for i in range(3):
        if not X[i, 0] * M[2, 0] + X[i, 1] * M[2, 1] + X[i, 2] * M[2, 2] + M[2, 3] > 1e-6:  # NaN too
            return False
    for i in range(3):
        h0 = X[i, 0] * M[0, 0] + X[i, 1] * M[0, 1] + X[i, 2] * M[0, 2] + M[0, 3]
        h1 = X[i, 0] * M[1, 0] + X[i, 1] * M[1, 1] + X[i, 2] * M[1, 2] + M[1, 3]
        z = X[i, 0] * M[2, 0] + X[i, 1] * M[2, 1] + X[i, 2] * M[2, 2] + M[2, 3]
        u = h0 / z
        v = h1 / z
        w0 = 0.0
        w1 = 0.0
        w2 = 0.0
        for n in range(nv):
            w0 += J[i, 0, n] * qd[n]
            w1 += J[i, 1, n] * qd[n]
            w2 += J[i, 2, n] * qd[n]
        m0 = M[0, 0] * w0 + M[0, 1] * w1 + M[0, 2] * w2
        m1 = M[1, 0] * w0 + M[1, 1] * w1 + M[1, 2] * w2
        m2 = M[2, 0] * w0 + M[2, 1] * w1 + M[2, 2] * w2
        y[2 * i] = u + offset[i, 0]
        y[2 * i + 1] = v + offset[i, 1]
        yd[2 * i] = (m0 - u * m2) / z
        yd[2 * i + 1] = (m1 - v * m2) / z
    return True
