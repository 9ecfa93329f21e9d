"""Standard deviations the estimators state, against the scatter of their estimates.

Each test repeats an estimate over many noisy trials with the truth known, and compares the
covariance the estimator reports with the sample covariance of its errors, two-sided: a
stated sd more than 1.6x or less than 0.6x the scatter fails. With 30-40 trials the sample sd
itself scatters by about 12 %, so the factor leaves room for that and no more. The image noise
is given at the nominal 0.3 px and at twice that (the estimators scale by the residual).
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import zigzag
from viscut.controller.calib import _T_rvec, estimate_object_pose
from viscut.controller.camera_arm import calibrate_camera_arm
from viscut.camera import intrinsic_matrix, project
from viscut.controller.estimate import equilibrium_ratio
from viscut.geometry import inv_T, look_at, make_T, rot_rpy, transform_points

K = intrinsic_matrix(600.0, 600.0, 319.5, 239.5)
LO, HI = 0.6, 1.6
T_WC = look_at([0.45, -0.42, 0.36], [0.45, 0.0, 0.06])  # the default camera
T_FK = make_T(rot_rpy(np.pi, 0.0, 0.0), [0.03, 0.0, 0.16])  # the default knife mount
XK = np.array([[0.02, 0.0, 0.09], [-0.1, 0.0, 0.09], [-0.04, -0.05, 0.14]])  # the knife markers


def _ratio(stated, scatter):
    r = np.asarray(stated, float) / np.asarray(scatter, float)
    print("stated / scatter", np.round(r, 2))
    assert np.all((LO < r) & (r < HI)), r
    return r


@pytest.mark.parametrize("noise", [0.3, 0.6])
def test_pnp_covariance_matches_the_scatter(noise):
    """estimate_object_pose's covariance over (rotation vector, translation) against 40 trials of
    the 7 feature markers seen from the default camera: each parameter's sd, and the mean
    squared Mahalanobis distance (6 for a right covariance; 40 trials put it in 4-8)."""
    rng = np.random.default_rng(40)
    T = inv_T(T_WC) @ make_T(rot_rpy(0.0, 0.0, 0.1), [0.45, 0.0, 0.0])
    P = zigzag(7, 0.06, 0.02)
    uv = project(K @ T[:3], P)[0]
    p_true = np.concatenate(_T_rvec(T))
    errs, covs = [], []
    for _ in range(40):
        est = estimate_object_pose(K, P, uv + rng.normal(0, noise, uv.shape), T_guess=T, noise_px=0.3)
        errs.append(np.concatenate(_T_rvec(est.T_cam_obj)) - p_true)
        covs.append(est.cov)
    errs, C = np.array(errs), np.mean(covs, axis=0)
    _ratio(np.sqrt(np.diag(C)), errs.std(axis=0))
    # against the mean covariance: each trial's own scales by its residual over 8 degrees of
    # freedom, which alone would inflate the distance by 8 / 6
    d2 = np.mean([e @ np.linalg.solve(C, e) for e in errs])
    assert 4.0 < d2 < 8.0, d2


def _flange_poses(rng, n=24):
    """Knife poses over a 20 cm box in front of the default camera, the knife pointing down and
    turned by up to 0.35 rad about each axis (a calibration motion's spread)."""
    T = []
    for _ in range(n):
        R = rot_rpy(np.pi, 0.0, 0.0) @ rot_rpy(*rng.uniform(-0.35, 0.35, 3))
        T.append(make_T(R, [0.45, 0.0, 0.12] + rng.uniform(-0.1, 0.1, 3) * [1.0, 0.5, 0.5]))
    return np.array(T)


@pytest.mark.parametrize("noise", [0.3, 0.6])
def test_camera_and_mount_sd_match_the_scatter(noise):
    """calibrate_camera_arm's stated sd (camera centre along its weakest direction, rotation,
    focal length, knife mount position) against 30 trials of 24 noisy frames of the three knife
    markers, started from a believed camera and mount a few mm and tenths of a degree off."""
    rng = np.random.default_rng(41)
    T_wc, T_fk, Xk = T_WC, T_FK, XK
    c_true = T_wc[:3, 3]
    stated, dc, df, dm = [], [], [], []
    for _ in range(30):
        Tf = _flange_poses(rng)
        X = np.stack([transform_points(Tf[i] @ T_fk, Xk) for i in range(len(Tf))])
        uv = project(K @ inv_T(T_wc)[:3], X.reshape(-1, 3))[0].reshape(len(Tf), 3, 2)
        uv = uv + rng.normal(0, noise, uv.shape)
        K0 = intrinsic_matrix(606.0, 606.0, 322.0, 237.0)
        T_fk0 = T_fk @ make_T(rot_rpy(0.004, -0.003, 0.002), [0.002, -0.001, 0.002])
        est = calibrate_camera_arm(Tf, Xk, uv, K0, T_fk0, (640, 480), noise_px=0.3)
        stated.append([est.sd["position"], est.sd["focal"], est.sd["mount_position"]])
        dc.append(est.T_world_cam[:3, 3] - c_true)
        df.append(est.K[0, 0] / 600.0 - 1.0)
        dm.append(est.T_flange_knife[:3, 3] - T_fk[:3, 3])

    def weakest(e):  # the scatter's sd along its largest principal direction
        return np.sqrt(np.linalg.eigvalsh(np.cov(np.array(e).T)).max())

    s = np.mean(stated, axis=0)
    _ratio(s, [weakest(dc), np.std(df), weakest(dm)])


@pytest.mark.parametrize("noise", [0.3, 0.6])
def test_equilibrium_ratio_sd_matches_the_scatter(noise):
    """equilibrium_ratio's standard error against 40 trials of 10 frames of markers that sag by
    exactly r U (the model's own shape, so the residual is the image noise alone)."""
    rng = np.random.default_rng(42)
    M = K @ (inv_T(T_WC) @ make_T(np.eye(3), [0.45, 0.0, 0.0]))[:3]
    P0 = zigzag(9, 0.06, 0.02)
    x = P0[:, 0]
    U = np.column_stack([0.01 * x, 0.05 * P0[:, 1], -(1.0 - (x / 0.08) ** 2)]) * 80.0  # m per s^2 of ratio
    r_true = 1.1e-5
    uv = project(M, P0 + r_true * U)[0]
    est, sds = [], []
    for _ in range(40):
        p = uv[None] + rng.normal(0, noise, (10, *uv.shape))
        r, sd = equilibrium_ratio(M, p, P0, U)
        est.append(r)
        sds.append(sd)
    assert abs(np.mean(est) / r_true - 1) < 3 * np.std(est) / np.sqrt(40) / r_true  # unbiased
    _ratio(np.mean(sds), np.std(est))


def test_camera_calibration_with_fixed_intrinsics_or_mount():
    """With the intrinsics known (estimate_intrinsics=False) K stays K0 and its sd entries are
    0; with the mount known (estimate_mount=False) none is returned and its sd entries are 0;
    either way the camera is found to within 3 of its stated sd, the other part started off
    the truth (the mount by 2-3 mm and 0.3 deg, or the focal length by 1 %)."""
    rng = np.random.default_rng(43)
    T_wc, T_fk, Xk = T_WC, T_FK, XK
    Tf = _flange_poses(rng)
    X = np.stack([transform_points(Tf[i] @ T_fk, Xk) for i in range(len(Tf))])
    uv = project(K @ inv_T(T_wc)[:3], X.reshape(-1, 3))[0].reshape(len(Tf), 3, 2) + rng.normal(0, 0.3, (len(Tf), 3, 2))
    T_fk0 = T_fk @ make_T(rot_rpy(0.004, -0.003, 0.002), [0.002, -0.001, 0.003])
    K0 = intrinsic_matrix(606.0, 606.0, 322.0, 237.0)
    for kw, start in (({"estimate_intrinsics": False}, (K, T_fk0)), ({"estimate_mount": False}, (K0, T_fk))):
        est = calibrate_camera_arm(Tf, Xk, uv, *start, (640, 480), **kw)
        dc = np.linalg.norm(est.T_world_cam[:3, 3] - T_wc[:3, 3])
        assert dc < 3 * est.sd["position"], (kw, dc, est.sd)
        if "estimate_intrinsics" in kw:
            np.testing.assert_array_equal(est.K, K)
            assert est.sd["focal"] == 0.0 and est.sd["principal"] == 0.0
            assert np.linalg.norm(est.T_flange_knife[:3, 3] - T_fk[:3, 3]) < 3 * est.sd["mount_position"]
        else:
            assert est.T_flange_knife is None and est.sd["mount_position"] == 0.0
            assert abs(est.K[0, 0] / 600.0 - 1) < 3 * est.sd["focal"]


def test_pose_covariance_floor_and_the_residual_scale():
    """_cov: the residual's variance over its degrees of freedom, never below noise_px^2:
    noise-free data give noise_px^2 (J^T J)^-1 (the default noise_px is 0.3 px), so doubling
    noise_px quadruples the covariance; a residual above the floor sets the scale itself."""
    from viscut.controller.calib import _cov

    T = inv_T(T_WC) @ make_T(rot_rpy(0.0, 0.0, 0.1), [0.45, 0.0, 0.0])
    P = zigzag(7, 0.06, 0.02)
    uv = project(K @ T[:3], P)[0]
    a, b = estimate_object_pose(K, P, uv), estimate_object_pose(K, P, uv, noise_px=0.6)
    c = estimate_object_pose(K, P, uv, noise_px=0.3)
    np.testing.assert_allclose(b.cov, 4.0 * a.cov, rtol=1e-6)
    np.testing.assert_allclose(c.cov, a.cov, rtol=1e-12)
    assert a.n_points == 7 and a.rms_px < 1e-6
    rng = np.random.default_rng(5)
    J, r = rng.normal(size=(20, 3)), rng.normal(0, 2.0, 20)
    np.testing.assert_allclose(_cov(J, r, 3, 0.3), (r @ r) / 17 * np.linalg.inv(J.T @ J), rtol=1e-12)
    np.testing.assert_allclose(_cov(J, 0.01 * r, 3, 0.3), 0.09 * np.linalg.inv(J.T @ J), rtol=1e-12)
    assert np.all(_cov(np.zeros((20, 3)), r, 3, 0.3) == np.inf)


def test_prior_pins_a_direction_with_sd_zero_and_leaves_it_free_with_inf():
    """refine_pose_with_prior: a direction with sd 0 stays at the prior (here the height, 2 mm
    wrong in the prior); with sd inf the image alone sets it; fewer than 3 points are
    refused, and shape_sd must be positive. The fit starts at the prior up to round-off, where
    the least squares' first trust region must not be scaled to the round-off."""
    from viscut.controller.calib import CalibrationError, refine_pose_with_prior

    T_cw = inv_T(T_WC)
    T_wo = make_T(np.eye(3), [0.45, 0.0, 0.0])
    P = zigzag(7, 0.05, 0.012)
    uv = project(K @ (T_cw @ T_wo)[:3], P)[0]
    prior = T_wo @ make_T(np.eye(3), [0.0, 0.0, 0.002])
    pinned = refine_pose_with_prior(K, T_cw, P, uv, prior, (np.inf, np.inf, 0.0, np.inf, np.inf, np.inf), T_cw @ prior)
    free = refine_pose_with_prior(K, T_cw, P, uv, prior, (np.inf,) * 6, T_cw @ prior)
    z_pinned = (inv_T(T_cw) @ pinned.T_cam_obj)[2, 3]
    z_free = (inv_T(T_cw) @ free.T_cam_obj)[2, 3]
    assert abs(z_pinned - 0.002) < 1e-8 and abs(z_free) < 1e-7
    with pytest.raises(CalibrationError, match="need at least 3"):
        refine_pose_with_prior(K, T_cw, P[:2], uv[:2], prior, (np.inf,) * 6, T_cw @ prior)
    with pytest.raises(ValueError, match="shape_sd must be > 0"):
        refine_pose_with_prior(K, T_cw, P, uv, prior, (np.inf,) * 6, T_cw @ prior, shape=np.zeros((7, 3)), shape_sd=0.0)
