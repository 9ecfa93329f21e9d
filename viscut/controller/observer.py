"""The marker observer: the knife markers' image positions and velocities between camera
frames, from the encoders through the calibration (eq. 16, 20, 22) and a per-marker offset
fused from each frame's detections."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import chdtri

from viscut.camera import Camera, project
from viscut.controller._kernels import observe
from viscut.robot import Arm, Kinematics

Array = NDArray[np.float64]

__all__ = ["MarkerObserver", "PRIOR_CALIBRATION_SD"]

_NO_OFFSET = np.zeros((3, 2))  # the observer kernel's offset for a bare prediction


#: The calibration's uncertainty the observer assumes until a calibration reports its own
#: (:meth:`MarkerObserver.set_model`): a careful lab's, as standard deviations: ``focal``
#: (relative), ``position`` (m, camera centre), ``rotation`` (rad), ``mount_position`` (m),
#: ``mount_rotation`` (rad), ``principal`` (px, the principal point), ``k1`` and ``k2``
#: (the lens's radial coefficients; 0: a lens taken as known).
PRIOR_CALIBRATION_SD: dict[str, float] = {
    "focal": 0.01,
    "position": 0.002,
    "rotation": 0.005,
    "mount_position": 0.001,
    "mount_rotation": 0.01,
    "principal": 2.0,
    "k1": 0.0,
    "k2": 0.0,
}

#: px: the observer's first guess of the detector's noise, before it has measured it
PIXEL_SIGMA0 = 0.3
#: px: the smallest pixel noise the observer assumes (the detector's quantisation and blur)
PIXEL_SIGMA_FLOOR = 0.01
#: innovations kept per coordinate for the online estimate of the pixel noise
NOISE_WINDOW = 90
#: a held calibration is released when the tracked biases are this improbable under the
#: calibration's covariance (the chi-square test's false-alarm probability per frame) ...
HOLD_FALSE_ALARM = 1e-4
#: ... in this many frames in a row
HOLD_RELEASE_FRAMES = 3
#: the held calibration's test thresholds by the degrees of freedom (2 per marker seen)
_HOLD_CHI2 = {n: float(chdtri(n, HOLD_FALSE_ALARM)) for n in (2, 4, 6)}  # chi2.isf


@dataclass
class MarkerObserver:
    """The controller's estimate of the marker image positions and velocities between frames.

    The knife markers' image positions come from two sources: forward kinematics through the
    current calibration (eq. 16; smooth, at the encoders' rate, but biased by the
    calibration's error) and detection (unbiased, with the pixel noise). The observer keeps
    y = FK projection + a per-marker offset (the bias), with velocity D J qd / z (eq. 20, 22),
    and updates the offset at each camera frame with the measured - predicted position.

    ``mode = "fuse"`` (default): the offset is a Kalman filter's state, one per marker. Between
    two frames its variance grows by what the calibration's covariance says the bias can
    change as the marker moves (``calib_sd``: a focal-length or camera-position error changes
    the bias in proportion to the image motion, a mount error with the knife's rotation), plus
    a random walk of each marker of ``drift`` m/sqrt(s) in space (``f drift / z`` px/sqrt(s) in
    the image) for what no calibration models: an arm's flex, thermal drift and encoder
    offsets, which move the knife tens of micrometres against its kinematics, not
    millimetres. The detection's noise is measured online from the
    innovations (the detections against the fused estimate) over the last
    ``NOISE_WINDOW`` frames, as :attr:`pixel_sigma`. So the gain is high for a rough
    calibration and sharp markers, and small for a good calibration and noisy ones. A marker
    whose detection is 3 sd off its prediction in two frames in a row has its variance
    reopened, so a bias that jumps is followed within a few frames.
    **Held calibration.** After a calibration that met its limits (:meth:`set_model` with
    ``hold=True``) the controller gets the encoders' prediction through it, without the
    offset. The object's pose is then measured in the same frame (PnP through the calibrated
    camera, with the table's height and the touches, which are world measurements), so the
    knife and the object share the calibration's error, which the knife markers resolve in
    the image plane at the object; the offset would add the camera's error along the line of
    sight, where one camera resolves least, as a knife placed off the object's believed
    pose. The offsets are still tracked (for the detection windows, :meth:`predict_image`)
    and tested against the bias the calibration's covariance allows (:meth:`bias_var`): when
    the tracked biases are improbable under it (chi-square, false alarm ``HOLD_FALSE_ALARM``
    per frame) in ``HOLD_RELEASE_FRAMES`` frames in a row (a camera knocked, a mount that
    slipped), the hold is released and the offsets are used from then on (:attr:`released`
    says why).
    ``mode = "predict"``: a fixed gain 1 - exp(-dt/``offset_tau``) per frame (an
    exponential moving average; ``offset_tau = 0`` takes the latest frame).
    ``mode = "hold"``: y is the last measurement (zero-order hold) and the velocity the
    low-passed finite difference of measurements. A marker missing from a frame keeps its
    previous offset (its prediction continues from the encoders).
    """

    arm: Arm
    camera: Camera
    mode: str = "fuse"
    offset_tau: float = 0.15
    drift: float = 2e-5
    offset: Array = field(default_factory=lambda: np.zeros((3, 2)))
    _seen: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(3, bool))
    _last_y: Array | None = None
    _last_t: float | None = None
    _vel: Array = field(default_factory=lambda: np.zeros((3, 2)))

    def __post_init__(self) -> None:
        if self.offset_tau < 0.0:
            raise ValueError(f"observer offset_tau must be >= 0, got {self.offset_tau}")
        if not self.drift >= 0.0:
            raise ValueError(f"observer drift must be >= 0 m/sqrt(s), got {self.drift}")
        self._t_offset: float | None = None
        if self.mode not in ("fuse", "predict", "hold"):
            raise ValueError(f"observer mode must be 'fuse', 'predict' or 'hold', got {self.mode!r}")
        self.M = self.camera.M()
        self.calib_sd = dict(PRIOR_CALIBRATION_SD)
        self.var = np.zeros(3)  # px^2: the offset's variance per marker (per coordinate)
        self.R = PIXEL_SIGMA0**2  # px^2: the detection noise's variance per coordinate
        # the last innovations, a ring of (innovation^2, its prior variance) rows: one array, so
        # that handing the observer to another process each frame stays cheap
        self._innov = np.zeros((2 * 3 * NOISE_WINDOW, 2))
        self._n_innov = 0
        self._t_mk = np.full(3, np.nan)  # each marker's last update time
        self._y_mk = np.full((3, 2), np.nan)  # its FK image position then
        self._R_knife: Array | None = None  # the knife's rotation at the last frame
        self._surprise = np.zeros(3, int)  # frames in a row each marker was far off its prediction
        self.held = False  # the control gets the calibration's prediction, without the offset
        self.released: str | None = None  # why a held calibration was released
        self._doubt = 0  # frames in a row the held calibration failed its test
        Tfk = self.arm.T_flange_knife
        # the markers' largest distance from the flange: the lever arm of a mount rotation error
        self._lever = float(np.max(np.linalg.norm(self.arm.markers_knife @ Tfk[:3, :3].T + Tfk[:3, 3], axis=1)))

    @property
    def pixel_sigma(self) -> float:
        """The detection noise (px, per coordinate) as measured from the innovations."""
        return float(np.sqrt(self.R))

    @property
    def has_offset(self) -> bool:
        """Whether any marker has been measured since the start (or the last :meth:`set_model`)."""
        return bool(self._seen.any())

    def set_model(self, arm: Arm, camera: Camera, sd: dict[str, float] | None = None, hold: bool = False) -> None:
        """Use a new calibration, with its standard deviations ``sd`` (the keys of
        :data:`PRIOR_CALIBRATION_SD`; missing ones keep theirs); the offsets restart from the
        next frame's measurement. The measured pixel noise is kept. ``hold`` (mode
        ``"fuse"``): give the control the calibration's prediction until the detections
        refute it (the class docstring)."""
        self.arm, self.camera = arm, camera
        self.M = camera.M()
        self._seen[:] = False
        self.offset[:] = 0.0
        if sd is not None:
            self.calib_sd.update({k: float(v) for k, v in sd.items() if k in PRIOR_CALIBRATION_SD})
        self._n_innov = 0
        self.held, self.released, self._doubt = bool(hold) and self.mode == "fuse", None, 0

    def _observe(self, q: Array, qd: Array, kin: Kinematics | None, offset: Array) -> tuple[Array, Array]:
        """(6,) y + ``offset`` and (6,) yd by eq. (16), (20)-(22) in one numba kernel call
        (``viscut.controller._kernels.observe``; this runs at every control step)."""
        kin = self.arm.kinematics(q) if kin is None else kin
        out = np.empty((2, 6))
        if not observe(self.M, kin.X, kin.J, np.asarray(qd, float), offset, out[0], out[1]):
            project(self.M, kin.X)  # raises PointsBehindCamera, naming the markers
            y, yd = self._predict_ref(q, qd, kin)  # NaN positions: NaN out, as the reference
            return (y + offset).ravel(), yd.ravel()
        return out[0], out[1]

    def _predict(self, q: Array, qd: Array, kin: Kinematics | None = None) -> tuple[Array, Array]:
        """Eq. (16) and (20)-(22): y = m12 X / m3 X and yd = D J qd / z, (3, 2) each (the
        kernel of :meth:`_observe`); :meth:`_predict_ref` is the numpy reference."""
        y, yd = self._observe(q, qd, kin, _NO_OFFSET)
        return y.reshape(3, 2), yd.reshape(3, 2)

    def _predict_ref(self, q: Array, qd: Array, kin: Kinematics | None = None) -> tuple[Array, Array]:
        """Numpy reference of :meth:`_predict`: D v written out as m12 v - y (m3 v)."""
        kin = self.arm.kinematics(q) if kin is None else kin
        M = self.M
        Xh = kin.X @ M[:, :3].T + M[:, 3]
        z = Xh[:, 2]
        if not np.all(z > 1e-6):
            project(M, kin.X)  # raises PointsBehindCamera, naming the markers
        y = Xh[:, :2] / z[:, None]
        Mv = (kin.J @ qd) @ M[:, :3].T  # (3, 3): M's rows applied to each marker's velocity
        yd = (Mv[:, :2] - y * Mv[:, 2:3]) / z[:, None]
        return y, yd

    def measure(self, t: float, q: Array, y_meas: Array, visible: NDArray[np.bool_]) -> None:
        """A camera frame at time t: (3, 2) measured positions and a visibility mask."""
        if self.mode == "fuse":
            self._fuse(t, q, y_meas, np.asarray(visible, bool))
        elif self.mode == "predict":
            y_pred, _ = self._predict(q, np.zeros_like(q))
            vis = np.asarray(visible, bool)
            new = y_meas - y_pred
            first = vis & ~self._seen
            upd = vis & self._seen
            dt = 0.0 if self._t_offset is None else max(t - self._t_offset, 0.0)
            gain = 1.0 if self.offset_tau == 0.0 else 1.0 - np.exp(-dt / self.offset_tau)
            self.offset[first] = new[first]
            self.offset[upd] += gain * (new[upd] - self.offset[upd])
            self._seen |= vis
            self._t_offset = t
        else:
            if self._last_y is not None and self._last_t is not None and t > self._last_t:
                v = (y_meas - self._last_y) / (t - self._last_t)
                self._vel[visible] = 0.5 * self._vel[visible] + 0.5 * v[visible]
            if self._last_y is None:
                self._last_y = y_meas.copy()
            self._last_y[visible] = y_meas[visible]
            self._last_t = t

    def bias_var(self, y_fk: Array, z: Array) -> Array:
        """(3,) px^2: the variance per coordinate of each marker's bias (detection -
        prediction) that the calibration's covariance allows at image positions ``y_fk``
        (3, 2) and depths ``z`` (3,) m: the focal length's error scales the distance from the
        principal point, the camera's position error makes f sd / z, its rotation's f sd, the
        principal point's its own, the mount's f (sd_p + lever sd_r) / z and the lens's the
        radial terms f (sd_k1 r^3 + sd_k2 r^5). The marginal sds are summed as if
        independent, which overstates the variance where the calibration's errors are
        correlated (a camera moved along its axis and turned to compensate): the test that
        uses it errs on the side of keeping the calibration."""
        sd = self.calib_sd
        f = float(self.camera.K[0, 0])
        r = np.linalg.norm(self.camera.normalized(y_fk), axis=1)
        lens = sd["k1"] * r**3 + sd["k2"] * r**5
        g2 = (
            (sd["focal"] * r) ** 2
            + (sd["position"] / z) ** 2
            + sd["rotation"] ** 2
            + ((sd["mount_position"] + self._lever * sd["mount_rotation"]) / z) ** 2
            + lens**2
        )
        # each term is the expected squared shift of the point; per coordinate, half of it
        return 0.5 * f * f * g2 + sd["principal"] ** 2

    def predict_image(self, q: Array) -> Array:
        """(3, 2) where the markers are expected in the next image at joint angles q: the
        prediction plus the tracked offset (also while the calibration is held)."""
        return self._observe(q, np.zeros_like(q), None, self.offset)[0].reshape(3, 2)

    def _test_hold(self, y_fk: Array, z: Array) -> None:
        """Release a held calibration that the tracked offsets refute (the class docstring)."""
        seen = self._seen
        if not seen.any():
            return
        v = self.bias_var(y_fk, z)[seen] + self.var[seen]
        stat = float(np.sum(np.sum(self.offset[seen] ** 2, axis=1) / v))
        n = 2 * int(seen.sum())
        self._doubt = self._doubt + 1 if stat > _HOLD_CHI2[n] else 0
        if self._doubt >= HOLD_RELEASE_FRAMES:
            worst = float(np.max(np.linalg.norm(self.offset[seen], axis=1)))
            self.held = False
            self.released = (
                f"the knife markers' detections are off the calibration's prediction by up to "
                f"{worst:.2f} px, beyond what its covariance allows (chi-square {stat:.1f} with {n} dof)"
            )

    def drift_px(self, z: Array) -> Array:
        """The random walk's rate in the image (px/sqrt(s)) of markers at depths ``z`` (m)."""
        return float(self.camera.K[0, 0]) * self.drift / np.asarray(z, float)

    def _bias_change_var(self, y_fk: Array, z: Array, R_knife: Array) -> Array:
        """(3,) px^2: how much each marker's bias can have changed since its last update, by the
        calibration's covariance: a focal error (relative) scales the image motion, a camera
        position error makes a parallax of the motion over the depth, and a mount error
        (position, and rotation at the markers' lever arm) turns with the knife."""
        sd = self.calib_sd
        f = float(self.camera.K[0, 0])
        dy = np.linalg.norm(y_fk - self._y_mk, axis=1)
        # a lens error moves a point radially by f (dk1 r^3 + dk2 r^5): over an image motion
        # its change is the motion times the derivative, 3 dk1 r^2 + 5 dk2 r^4 (relative)
        r2 = np.sum(self.camera.normalized(y_fk) ** 2, axis=1)
        lens = 3.0 * sd.get("k1", 0.0) * r2 + 5.0 * sd.get("k2", 0.0) * r2**2
        g2 = sd["focal"] ** 2 + (sd["position"] / z) ** 2 + sd["rotation"] ** 2 + lens**2
        if self._R_knife is None:
            dth = 0.0
        else:
            c = (np.trace(self._R_knife.T @ R_knife) - 1.0) / 2.0
            dth = float(np.arccos(np.clip(c, -1.0, 1.0)))
        h = f / z * (sd["mount_position"] + self._lever * sd["mount_rotation"])
        return np.where(np.isfinite(dy), g2 * dy**2, 0.0) + (h * dth) ** 2

    def _fuse(self, t: float, q: Array, y_meas: Array, vis: NDArray[np.bool_]) -> None:
        """The Kalman update of each visible marker's offset (see the class docstring)."""
        kin = self.arm.kinematics(q)
        y_fk, _ = self._predict(q, np.zeros_like(q), kin)
        z = kin.X @ self.M[2, :3] + self.M[2, 3]
        grow = self._bias_change_var(y_fk, z, kin.T_world_knife[:3, :3])
        walk = self.drift_px(z) ** 2
        new = y_meas - y_fk
        for i in np.flatnonzero(vis):
            if not self._seen[i]:
                self.offset[i] = new[i]
                self.var[i] = self.R
                self._surprise[i] = 0
            else:
                dt = max(t - self._t_mk[i], 0.0) if np.isfinite(self._t_mk[i]) else 0.0
                P = self.var[i] + grow[i] + walk[i] * dt
                nu = new[i] - self.offset[i]
                nu2 = float(nu @ nu) / 2.0
                # a bias that jumped (a marker re-identified, the arm knocked): two frames in a
                # row 3 sd off the prediction reopen the variance, so the filter follows it; a
                # single stray detection does not
                self._surprise[i] = self._surprise[i] + 1 if nu2 > 9.0 * (P + self.R) else 0
                if self._surprise[i] >= 2:
                    P = max(P, nu2)
                else:
                    for c in range(2):
                        self._innov[self._n_innov % len(self._innov)] = (nu[c] ** 2, P)
                        self._n_innov += 1
                K = P / (P + self.R)
                self.offset[i] += K * nu
                self.var[i] = (1.0 - K) * P
            self._t_mk[i], self._y_mk[i] = t, y_fk[i]
        self._seen |= vis
        self._R_knife = kin.T_world_knife[:3, :3].copy()
        if self.held:
            self._test_hold(y_fk, z)
        n = min(self._n_innov, len(self._innov))
        if n >= 20:
            # E[nu^2] = P + R per coordinate; the median of a chi-square(1) is 0.455 of its mean,
            # which keeps an occasional mismatched detection from inflating the estimate
            sq = self._innov[:n, 0]
            P_mean = float(np.mean(self._innov[:n, 1]))
            self.R = max(float(np.median(sq)) / 0.4549 - P_mean, PIXEL_SIGMA_FLOOR**2)

    def estimate(self, q: Array, qd: Array, kin: Kinematics | None = None) -> tuple[Array, Array]:
        """(6,) y and (6,) yd for the controller now (``kin``: the kinematics at q if known)."""
        if self.mode in ("fuse", "predict"):  # eq. (16), (20)-(22) plus the offset, one kernel call
            return self._observe(q, qd, kin, _NO_OFFSET if self.held else self.offset)
        if self._last_y is None:
            y, yd = self._predict(q, qd)
            return y.ravel(), yd.ravel()
        return self._last_y.ravel().copy(), self._vel.ravel().copy()
