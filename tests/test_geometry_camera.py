"""Camera model (eq. 2, 6-7, 14-16, 20-21) and rigid-transform helpers."""

import cv2
import numpy as np
import pytest

from viscut import camera as cam
from viscut.geometry import compose, inv_T, is_rotation, look_at, make_T, rot_rpy, rpy_of, transform_points


def _random_pose(rng):
    R = rot_rpy(*rng.uniform(-np.pi, np.pi, 3))
    return make_T(R, rng.uniform(-1, 1, 3))


def test_inverse_and_composition(rng=np.random.default_rng(1)):
    for _ in range(20):
        T_a_b, T_b_c = _random_pose(rng), _random_pose(rng)
        np.testing.assert_allclose(compose(T_a_b, inv_T(T_a_b)), np.eye(4), atol=1e-12)
        p_c = rng.normal(size=(5, 3))
        np.testing.assert_allclose(
            transform_points(compose(T_a_b, T_b_c), p_c),
            transform_points(T_a_b, transform_points(T_b_c, p_c)),
            atol=1e-12,
        )


def test_rpy_round_trip_and_convention():
    rpy = np.array([0.3, -0.4, 1.2])
    R = rot_rpy(*rpy)
    assert is_rotation(R)
    np.testing.assert_allclose(rpy_of(R), rpy, atol=1e-12)
    # URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)
    cr, sr = np.cos(0.3), np.sin(0.3)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    np.testing.assert_allclose(rot_rpy(0.3, 0, 0), Rx, atol=1e-15)


def test_look_at_points_optical_axis_at_target():
    T_w_c = look_at([1.0, -0.5, 0.8], [0.3, 0.1, 0.0])
    assert is_rotation(T_w_c[:3, :3])
    p_c = transform_points(inv_T(T_w_c), np.array([0.3, 0.1, 0.0]))
    np.testing.assert_allclose(p_c[:2], 0.0, atol=1e-12)
    assert p_c[2] > 0
    # world up appears upwards in the image: camera y (down) has a negative world-z component
    assert T_w_c[2, 1] < 0
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 1], [0, 0, 0])


def test_projection_matches_opencv():
    rng = np.random.default_rng(7)
    for _ in range(25):
        K = cam.intrinsic_matrix(*rng.uniform(300, 900, 2), *rng.uniform(200, 400, 2))
        T_cam_obj = make_T(rot_rpy(*rng.uniform(-0.5, 0.5, 3)), [0.0, 0.0, 0.0])
        P = rng.uniform(-0.3, 0.3, (40, 3)) + [0, 0, 1.5]
        T_cam_obj[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        uv, z = cam.project(cam.projection_matrix(K, T_cam_obj), P)
        rvec, _ = cv2.Rodrigues(T_cam_obj[:3, :3])
        ref, _ = cv2.projectPoints(P, rvec, T_cam_obj[:3, 3], K, None)
        np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9, rtol=0)
        np.testing.assert_allclose(z, transform_points(T_cam_obj, P)[:, 2], atol=1e-12)


def test_split_and_depth_eq7():
    rng = np.random.default_rng(3)
    K = cam.intrinsic_matrix(600, 610, 320, 240)
    M = cam.projection_matrix(K, _random_pose(rng))
    m12, m3 = cam.split_projection(M)
    X = rng.normal(size=(6, 3))
    Xh = np.column_stack([X, np.ones(6)])
    np.testing.assert_allclose(cam.depth(M, X), Xh @ m3, atol=1e-14)
    z = Xh @ m3
    y = (Xh @ m12.T) / z[:, None]
    uv, _ = cam.project(M, X, on_behind="nan")
    ok = z > 1e-6
    np.testing.assert_allclose(uv[ok], y[ok], atol=1e-12)
    assert np.all(np.isnan(uv[~ok]))


def _eq20_rig(seed=11):
    rng = np.random.default_rng(seed)
    K = cam.intrinsic_matrix(600, 655, 331.0, 236.0)  # fx != fy, principal point off centre
    T_cam_world = inv_T(look_at([1.0, -0.4, 0.7], [0.45, 0.0, 0.05]))
    M = cam.projection_matrix(K, T_cam_world)
    X = rng.uniform(-0.1, 0.1, (10, 3)) + [0.45, 0.0, 0.05]
    return rng, M, X


def test_eq20_against_finite_difference():
    """y_dot = D X_dot / z (eq. 20) against central differences of the projection along a
    random velocity, and D itself against z times the projection's Jacobian dy/dX taken by
    finite differences column by column: a D scaled by any factor, with the velocity divided
    by the same factor, passes the first check and fails the second. Achieved: 5e-8 of
    |D| ~ 500 px/m; the bound is 1e-6 relative (the differences' truncation error)."""
    rng, M, X = _eq20_rig()
    V = rng.normal(size=(10, 3))
    h = 1e-6
    fd = (cam.project(M, X + h * V)[0] - cam.project(M, X - h * V)[0]) / (2 * h)
    ana = cam.image_velocity(M, X, V)
    np.testing.assert_allclose(ana, fd, rtol=1e-7, atol=1e-6)
    y, z = cam.project(M, X)
    D = cam.interaction_matrix(M, y)
    jac = np.stack(
        [(cam.project(M, X + h * e)[0] - cam.project(M, X - h * e)[0]) / (2 * h) for e in np.eye(3)], axis=-1
    )  # (N, 2, 3) dy/dX
    np.testing.assert_allclose(D, z[:, None, None] * jac, rtol=0, atol=1e-6 * np.abs(D).max())


def test_eq20_D_is_unchanged_along_the_viewing_ray():
    """D_i depends on the image point only: a point slid along its viewing ray (to 0.3-3x
    its depth) keeps y and D; its image velocity for the same X_dot scales as 1/z. The
    closed form D = m12^T - y m3^T is checked entry by entry against the rows of M."""
    rng, M, X = _eq20_rig(12)
    c = -np.linalg.solve(M[:, :3], M[:, 3])  # camera centre: M [c; 1] = 0
    y, z = cam.project(M, X)
    D = cam.interaction_matrix(M, y)
    V = rng.normal(size=(10, 3))
    for s in (0.3, 1.7, 3.0):
        Xs = c + s * (X - c)
        ys, zs = cam.project(M, Xs)
        np.testing.assert_allclose(ys, y, atol=1e-9)
        np.testing.assert_allclose(zs, s * z, rtol=1e-12)
        np.testing.assert_allclose(cam.interaction_matrix(M, ys), D, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cam.image_velocity(M, Xs, V), cam.image_velocity(M, X, V) / s, rtol=1e-9)
    for i in range(len(X)):
        for a in range(2):
            np.testing.assert_allclose(D[i, a], M[a, :3] - y[i, a] * M[2, :3], rtol=1e-14, atol=1e-12)


def test_points_behind_camera_are_reported():
    M = cam.projection_matrix(cam.intrinsic_matrix(500, 500, 320, 240), np.eye(4))
    X = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, -0.5], [0.0, 0.0, 0.0]])
    with pytest.raises(cam.PointsBehindCamera) as info:
        cam.project(M, X)
    assert list(info.value.indices) == [1, 2]
    uv, z = cam.project(M, X, on_behind="nan")
    np.testing.assert_allclose(uv[0], [320, 240])
    assert np.isnan(uv[1:]).all() and z[1] == -0.5


def test_camera_object_world_frame_and_in_image():
    c = cam.Camera(cam.intrinsic_matrix(600, 600, 319.5, 239.5), look_at([0.5, -0.5, 0.5], [0.5, 0, 0]), 640, 480)
    uv, z = c.project(np.array([[0.5, 0.0, 0.0]]))
    np.testing.assert_allclose(uv, [[319.5, 239.5]], atol=1e-9)
    np.testing.assert_allclose(z, [np.sqrt(0.5)])
    T_w_o = make_T(rot_rpy(0, 0, 0.3), [0.5, 0.0, 0.0])
    # M_o (eq. 2) applied to object points equals M (eq. 16) applied to their world positions
    P_o = np.array([[0.01, 0.02, 0.03], [-0.02, 0.0, 0.01]])
    np.testing.assert_allclose(cam.project(c.M(T_w_o), P_o)[0], c.project(transform_points(T_w_o, P_o))[0], atol=1e-10)
    assert list(c.in_image(np.array([[0, 0], [639.4, 479.4], [-1, 5], [100, 480]]))) == [True, True, False, False]


def test_look_at_does_not_depend_on_the_scale_of_up():
    """up = 1e300 overflowed the cross product's norm: a zero rotation column and a division
    by zero in the controller's setup (found by fuzzing)."""
    from viscut.geometry import look_at

    eye, target = (0.45, -0.42, 0.36), (0.45, 0.0, 0.06)
    ref = look_at(eye, target, (0.1, 0.3, 1.0))
    for k in (1e-300, 1e-12, 1e12, 1e300):
        T = look_at(eye, target, (0.1 * k, 0.3 * k, 1.0 * k))
        assert np.allclose(T, ref, atol=1e-15)
    with pytest.raises(ValueError, match="nonzero"):
        look_at(eye, target, (0.0, 0.0, 0.0))


def test_points_behind_message_names_five_and_counts_the_rest():
    """The error lists the first five points behind the camera with their depths and counts
    the others; Camera.project passes on_behind through."""
    M = cam.projection_matrix(cam.intrinsic_matrix(500, 500, 320, 240), np.eye(4))
    X = np.column_stack([np.zeros(8), np.zeros(8), -np.arange(1.0, 9.0)])
    with pytest.raises(cam.PointsBehindCamera) as info:
        cam.project(M, X)
    msg = str(info.value)
    assert msg == (
        "8 point(s) behind the camera: 0 (z=-1 m), 1 (z=-2 m), 2 (z=-3 m), 3 (z=-4 m), 4 (z=-5 m) and 3 more"
    )
    np.testing.assert_array_equal(info.value.depths, -np.arange(1.0, 9.0))
    with pytest.raises(cam.PointsBehindCamera) as info:
        cam.project(M, X[:5])
    assert str(info.value).endswith("4 (z=-5 m)")
    c = cam.Camera(cam.intrinsic_matrix(500, 500, 320, 240), np.eye(4), 640, 480)
    uv, z = c.project(X[:2], on_behind="nan")
    assert np.isnan(uv).all() and np.allclose(z, [-1, -2])


def test_lens_model_is_opencvs_and_undistortion_inverts_it():
    """Camera.distort against cv2.projectPoints (radial and tangential terms), undistort as its
    inverse to 1e-6 px out to the image corners, and the fold of a lens that stops growing."""
    from viscut.camera import Camera, lens_limit

    K = cam.intrinsic_matrix(600.0, 610.0, 322.0, 236.0)
    dist = np.array([-0.25, 0.07, 0.001, -0.002, 0.01])
    lens = Camera(K, np.eye(4), 640, 480, dist)
    X = np.random.default_rng(0).uniform([-0.35, -0.28, 1.0], [0.35, 0.28, 1.0], (200, 3))
    ideal = lens.project(X)[0]
    ref = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    assert np.abs(lens.distort(ideal) - ref).max() < 1e-9
    assert np.abs(lens.undistort(ref) - ideal).max() < 1e-6
    # NaN rows (markers not seen) stay NaN; a pinhole camera changes nothing
    raw = ref.copy()
    raw[3] = np.nan
    und = lens.undistort(raw)
    assert np.all(np.isnan(und[3])) and np.all(np.isfinite(np.delete(und, 3, axis=0)))
    pin = Camera(K, np.eye(4), 640, 480)
    assert np.array_equal(pin.distort(ideal), ideal) and np.array_equal(pin.undistort(ideal), ideal)
    # r (1 + k1 r^2) stops growing at r = 1/sqrt(-3 k1)
    assert abs(lens_limit([-0.2, 0, 0, 0, 0]) - 1 / np.sqrt(0.6)) < 1e-3
    assert lens_limit([-0.2, 0.05, 0, 0, 0]) == np.inf
    # in_image decides on the raw point: barrel distortion brings in points the pinhole puts
    # outside, and a ray beyond the fold is never in the image
    barrel = Camera(K, np.eye(4), 640, 480, np.array([-0.3, 0.0, 0.0, 0.0, 0.0]))
    just_out = np.array([[322.0 + 335.0, 236.0]])
    assert not pin.in_image(just_out)[0] and barrel.in_image(just_out)[0]
    far = np.array([[322.0 + 600.0 * 1.2, 236.0]])  # r = 1.2 > 1/sqrt(0.9): folded back to r = 0.68
    assert abs(barrel.distort(far)[0, 0] - 322.0 - 600.0 * 1.2 * (1 - 0.3 * 1.44)) < 1e-9
    assert not barrel.in_image(far)[0]


def test_a_lens_that_folds_inside_the_image_is_refused():
    from viscut.scenario import ScenarioError, apply_overrides, default_scenario

    s = apply_overrides(default_scenario(), {"camera": {"distortion": [-0.2, 0.05, 0.0, 0.0, 0.0]}})
    assert s.camera.distortion[0] == -0.2
    with pytest.raises(ScenarioError, match="camera.distortion: this lens folds back"):
        apply_overrides(default_scenario(), {"camera": {"distortion": [-0.9, 0.0, 0.0, 0.0, 0.0]}})
