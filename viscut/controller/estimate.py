"""Online estimation of the material parameters theta = [alpha k, alpha m] (eq. 8-11).

The one-step regression (eq. 9-10)
----------------------------------
With the homogeneous model, feature point i (an embedded point with weights w_in on mesh
nodes n, or a node itself) is predicted one sample ahead by eq. (9)::

    P_hat_i(t) = P_i(t-1) - theta1 S_i(t) + theta2 g,     S_i = sum_n w_in sum_j Delta_nj(t)

where Delta_nj(t) is evaluated at the t-1 positions with the knife already at t, and g is
gravity pointing down (the paper's "- m g" assumes g points up). The
depth-independent estimation error of eq. (10), for the object-frame projection
M_o = [m12; m3] (eq. 2) and the measured image point p_i = (u, v, 1), is::

    e_i = (p_i m3^T - m12) [P_hat_i; 1]            (2 rows per marker; 7 markers -> 14 rows)
        = e0_i + W_i theta,   e0_i = (p_i m3^T - m12) [P_i(t-1); 1],
                              W_i  = (p_i m3^T - m12)[:, :3] [ -S_i , g ]   (2 x 2)

so e is linear in theta: e(theta*) = 0 for the true parameters and noise-free images, and
e(theta_hat) = W (theta_hat - theta*) = W Delta_theta, eq. (10). Stacking the visible markers
gives W (2l x 2). Markers the vision reports missing drop their two rows for that sample.

Update laws
-----------
* ``gradient_paper``: the printed law read as a discrete update (eq. 11 lacks theta_hat(t-1)):
  theta_hat(t) = theta_hat(t-1) - Gamma W^T B e with scalar Gamma and B. Kept for reproduction;
  a scalar Gamma cannot learn alpha k (its column of W is ~1e-4 times the other).
* ``gradient`` (default among the gradient laws): the same law with the per-parameter scaled,
  normalised gain Gamma = gamma S^2 / (tr(S W^T B W S) + eps), S = diag(s1, s2) the parameter
  scales (the nominal theta), 0 < gamma < 2. It is eq. (11) with Gamma chosen per
  parameter and normalised by the regressor's energy (a normalised LMS step in the scaled
  coordinates theta/s). A normaliser of 1 + tr(...) would assume a regressor of order one;
  e here is in px m, so viscut uses eps = 1e-3 max_t tr(...) and the law is independent of the image and length units.
* ``rls``: recursive least squares with exponential forgetting on the same regression, in the
  scaled coordinates; the initial covariance is ``rls_p0`` over the first informative
  sample's information (a prior worth 1/rls_p0 samples, whatever the units).
* ``known`` / ``none``: no estimation (theta_hat fixed at the nominal / at theta0).

Every update keeps theta_hat inside the explicit model's stability bound theta1 max_degree < 1
(and theta >= 0); each clip is counted in :attr:`Estimator.clipped`. The smallest singular
value of the scaled regressor stacked over a window (:attr:`Estimator.excitation`) is reported
with the estimate: at rest it is 0 when nothing moves (rank 1: only the ratio m / (alpha k)
is identifiable at rest), positive once the knife excites the model.

The equilibrium ratio (:func:`equilibrium_ratio`)
-------------------------------------------------
At a converged equilibrium, eq. (1) gives theta1 S = theta2 g: only r = theta2 / theta1 =
m / k (s^2 ... per unit stiffness: the sag) is identifiable. For small displacements the model's
equilibrium displacement of each marker is linear in r, u_i = r U_i (U from one solve with
unit ratio), and eq. (10) with P_i = P_i0 + r U_i is linear in r: one least-squares solve
over all markers and frames.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscut.controller.setup import ControllerSetup

Array = NDArray[np.float64]

__all__ = ["regressor", "Estimator", "EstimatorConfig", "equilibrium_ratio", "MODES"]

MODES = ("gradient", "gradient_paper", "rls", "known", "none")


def regressor(M_o: ArrayLike, p: ArrayLike, P_prev: ArrayLike, S: ArrayLike, g: ArrayLike) -> tuple[Array, Array]:
    """Eq. (10) for l markers: (2l,) e0 and (2l, 2) W such that e(theta) = e0 + W theta.

    M_o: 3x4 object-frame projection; p: (l, 2) measured px; P_prev: (l, 3) positions at t-1
    (F_o, m); S: (l, 3) weighted neighbour sums at the t-1 positions with the knife at t;
    g: (3,) gravity in F_o.
    """
    M = np.asarray(M_o, dtype=float)
    p = np.asarray(p, dtype=float).reshape(-1, 2)
    P_prev = np.asarray(P_prev, dtype=float).reshape(-1, 3)
    S = np.asarray(S, dtype=float).reshape(-1, 3)
    m12, m3 = M[:2], M[2]
    A = p[:, :, None] * m3[None, None, :] - m12[None]  # (l, 2, 4): p_i m3^T - m12
    e0 = np.einsum("iak,ik->ia", A[:, :, :3], P_prev) + A[:, :, 3]
    cols = np.stack([-S, np.broadcast_to(np.asarray(g, float), S.shape)], axis=2)  # (l, 3, 2)
    W = np.einsum("iak,ikn->ian", A[:, :, :3], cols)
    return e0.reshape(-1), W.reshape(-1, 2)


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`Estimator`; see the module docstring for the laws."""

    mode: str = "rls"
    theta0: tuple[float, float] = (0.0, 0.0)
    scale: tuple[float, float] = (1.0, 1.0)  # s1, s2: parameter scales (the nominal theta)
    gamma: float = 0.5
    gamma_paper: float = 6e-9
    B: float = 0.1
    forgetting: float = 0.99
    rls_p0: float = 1e4  # initial covariance, relative to the first sample's information
    max_degree: int = 26  # for the stability bound theta1 * max_degree < 1
    window: int = 10  # samples in the excitation window
    theta_known: tuple[float, float] | None = None


@dataclass
class Estimator:
    """theta_hat with one of the update laws; call :meth:`update` once per vision sample."""

    config: EstimatorConfig
    theta: Array = field(init=False)
    clipped: int = field(init=False, default=0)
    samples: int = field(init=False, default=0)
    _P: Array = field(init=False)
    _win: deque = field(init=False)

    def __post_init__(self) -> None:
        c = self.config
        if c.mode not in MODES:
            raise ValueError(f"estimator mode must be one of {MODES}, got {c.mode!r}")
        if not 0 < c.gamma < 2:
            raise ValueError(f"gamma must be in (0, 2), got {c.gamma}")
        if c.mode == "known":
            if c.theta_known is None:
                raise ValueError("mode 'known' needs theta_known")
            self.theta = np.array(c.theta_known, dtype=float)
        else:
            self.theta = np.array(c.theta0, dtype=float)
        self._s = np.array(c.scale, dtype=float)
        if np.any(self._s <= 0):
            raise ValueError("parameter scales must be > 0")
        self._P = np.eye(2)
        self._P_init = False
        self._tr_max = 0.0
        self._win = deque(maxlen=c.window)

    @property
    def theta1_max(self) -> float:
        """Largest theta1 inside the stability bound theta1 * max_degree < 1 (with 1 % margin)."""
        return 0.99 / self.config.max_degree

    @property
    def excitation(self) -> float:
        """Smallest singular value of the scaled regressor W S stacked over the window."""
        if not self._win:
            return 0.0
        A = np.concatenate(list(self._win))
        return float(np.linalg.svd(A, compute_uv=False)[-1])

    def error(self, e0: Array, W: Array) -> Array:
        """Eq. (10) at the current theta_hat."""
        return e0 + W @ self.theta

    def update(self, e0: ArrayLike, W: ArrayLike, mask: ArrayLike | None = None) -> Array:
        """One sample: e0 (2l,), W (2l, 2) from :func:`regressor`; ``mask`` (l,) drops the rows
        of missing markers. Rows with non-finite entries are dropped too. Returns theta_hat."""
        e0 = np.asarray(e0, dtype=float).reshape(-1)
        W = np.asarray(W, dtype=float).reshape(-1, 2)
        keep = np.isfinite(e0) & np.all(np.isfinite(W), axis=1)
        if mask is not None:
            keep &= np.repeat(np.asarray(mask, dtype=bool), 2)
        e0, W = e0[keep], W[keep]
        self.samples += 1
        c = self.config
        if len(e0) == 0 or c.mode in ("known", "none"):
            if len(e0):
                self._win.append(W * self._s)
            return self.theta.copy()
        Ws = W * self._s  # regressor in scaled coordinates phi = theta / s
        self._win.append(Ws)
        e = e0 + W @ self.theta
        if c.mode == "gradient_paper":
            new = self.theta - c.gamma_paper * c.B * (W.T @ e)
        elif c.mode == "gradient":
            tr = float(np.sum(Ws * Ws))
            self._tr_max = max(self._tr_max, tr)
            norm = c.B * (tr + 1e-3 * self._tr_max) + 1e-300
            new = self.theta - (c.gamma / norm) * c.B * self._s * (Ws.T @ e)
        else:  # rls in scaled coordinates on y = -e0 = Ws phi
            lam = c.forgetting
            if not self._P_init:
                tr = float(np.sum(Ws * Ws))
                if tr == 0.0:
                    return self.theta.copy()
                self._P = np.eye(2) * (c.rls_p0 / (tr / 2.0))
                self._P_init = True
            phi = self.theta / self._s
            PW = self._P @ Ws.T
            Sm = lam * np.eye(len(e0)) + Ws @ PW
            K = np.linalg.solve(Sm, PW.T).T
            phi = phi - K @ (e0 + Ws @ phi)
            self._P = (self._P - K @ Ws @ self._P) / lam
            self._P = 0.5 * (self._P + self._P.T)
            new = phi * self._s
        lo = np.zeros(2)
        hi = np.array([self.theta1_max, np.inf])
        clipped = np.clip(new, lo, hi)
        if not np.all(np.isfinite(clipped)):
            raise FloatingPointError("estimator produced a non-finite theta_hat")
        if np.any(clipped != new):
            self.clipped += 1
        self.theta = clipped
        return self.theta.copy()


def equilibrium_ratio(
    M_o: ArrayLike, p: ArrayLike, P0: ArrayLike, U: ArrayLike, mask: ArrayLike | None = None
) -> tuple[float, float]:
    """Least-squares ratio r = theta2 / theta1 from equilibrium observations.

    p: (f, l, 2) measured image points over f frames; P0: (l, 3) positions with no gravity
    (F_o); U: (l, 3) the model's equilibrium displacement per unit ratio; mask: (f, l) visible.
    Returns (r, standard error estimate from the residual).
    """
    M = np.asarray(M_o, dtype=float)
    p = np.asarray(p, dtype=float).reshape(-1, np.asarray(P0).shape[0], 2)
    P0 = np.asarray(P0, dtype=float)
    U = np.asarray(U, dtype=float)
    seen = np.ones(p.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    m12, m3 = M[:2], M[2]
    rows_a, rows_b = [], []
    for f in range(p.shape[0]):
        A = p[f][:, :, None] * m3[None, None, :] - m12[None]
        a = np.einsum("iak,ik->ia", A[:, :, :3], U)
        b = np.einsum("iak,ik->ia", A[:, :, :3], P0) + A[:, :, 3]
        ok = seen[f] & np.all(np.isfinite(p[f]), axis=1)
        rows_a.append(a[ok].ravel())
        rows_b.append(b[ok].ravel())
    a = np.concatenate(rows_a)
    b = np.concatenate(rows_b)
    aa = float(a @ a)
    if aa == 0:
        return 0.0, np.inf
    r = -float(a @ b) / aa
    res = b + a * r
    dof = max(len(a) - 1, 1)
    return r, float(np.sqrt((res @ res) / dof / aa))


def nominal_theta(c: ControllerSetup) -> Array:
    """theta = [alpha k, alpha m] (eq. 8) of the nominal material at the step size alpha that
    puts theta1 at half the stability bound (theta1 max_degree = 1/2)."""
    deg = int(np.bincount(c.mesh.edges.ravel()).max())
    th1 = 0.5 / deg
    ratio = float(c.mesh.node_mass.mean()) / c.stiffness
    return np.array([th1, th1 * ratio])


def estimator_for(c: ControllerSetup, theta_nominal: Array) -> Estimator:
    """The estimator of eq. (8-11) for a setup's ``[estimator]``, scaled by the nominal
    material's theta."""
    e = c.estimator
    return Estimator(
        EstimatorConfig(
            mode=e.mode,
            theta0=(float(e.theta0[0]), float(e.theta0[1])),
            scale=tuple(theta_nominal),
            gamma=e.gamma,
            gamma_paper=e.gamma_paper,
            B=e.B,
            forgetting=e.forgetting,
            max_degree=int(np.bincount(c.mesh.edges.ravel()).max()),
            theta_known=tuple(theta_nominal),
        )
    )
