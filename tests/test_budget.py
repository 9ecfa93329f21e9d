"""The cut's error budget (viscut.sim.budget): the plan's pose from its image, the blade's
offset, and the split of a run's cut error into the plan's and the tracking's."""

from __future__ import annotations

import numpy as np

from viscut.geometry import make_T, rot_rpy
from viscut.scenario import apply_overrides, default_scenario
from viscut.sim import build_world
from viscut.plant.measure import kerf_offset
from viscut.sim.budget import _image_and_jacobian, _rotvec, plan_pose


def test_the_plan_pose_is_the_pose_the_camera_shows_at_the_plan():
    w = build_world(default_scenario("exact"))
    M, Xk = w.camera.M(), w.arm.markers_knife
    T = w.arm.knife_pose(w.q0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        Tt = T @ make_T(rot_rpy(*rng.normal(0, 0.05, 3)), rng.normal(0, 0.01, 3))
        y = (M[:, :3] @ (Xk @ Tt[:3, :3].T + Tt[:3, 3]).T + M[:, 3:]).T
        y = (y[:, :2] / y[:, 2:]).ravel()
        # from the knife 2 mm and 1 deg away, as while it tracks its plan
        guess = Tt @ make_T(rot_rpy(0.017, -0.01, 0.01), [0.002, -0.001, 0.0015])
        Ts = plan_pose(M, Xk, y, guess)
        assert Ts is not None
        assert np.abs(Ts[:3, 3] - Tt[:3, 3]).max() < 1e-9 and np.abs(Ts[:3, :3] - Tt[:3, :3]).max() < 1e-9
    assert plan_pose(M, Xk, np.full(6, np.nan), T) is None  # no plan (a joint path is tracked)


def test_the_plan_pose_jacobian_is_the_image_derivative():
    """The analytic Jacobian against central differences of the projection, in translation
    and in a rotation vector applied on the left."""
    w = build_world(default_scenario("exact"))
    M, Xk = w.camera.M(), w.arm.markers_knife
    T = w.arm.knife_pose(w.q0) @ make_T(rot_rpy(0.1, -0.2, 0.3), [0.01, 0.0, -0.01])
    y0, J = _image_and_jacobian(M, Xk, T)
    h = 1e-6
    for c in range(6):
        e = np.zeros(6)
        e[c] = h
        ys = []
        for s in (1.0, -1.0):
            T1 = T.copy()
            T1[:3, :3] = _rotvec(s * e[3:]) @ T[:3, :3]
            T1[:3, 3] = T[:3, 3] + s * e[:3]
            ys.append(_image_and_jacobian(M, Xk, T1)[0])
        fd = (ys[0] - ys[1]) / (2 * h)
        assert np.allclose(J[:, c], fd, rtol=1e-6, atol=1e-6 * np.abs(J).max())
    # a knife behind the camera has no plan pose
    Tb = T.copy()
    Tb[:3, 3] = w.camera.T_world_cam[:3, 3] - 0.5 * w.camera.T_world_cam[:3, 2]
    assert plan_pose(M, Xk, y0, Tb, iters=1) is None


def test_the_blade_offset_is_the_deepest_parting_near_the_knife():
    top = 0.04
    Xr = np.array([[0.0, 0.0, top - 0.010], [0.05, 0.0, top - 0.010]])
    # crossings at 9 and 11.5 mm deep near the first sample, none near the second
    pts = np.array([[0.001, 0.0, top - 0.009], [-0.002, 0.001, top - 0.0115], [0.02, 0.0, top - 0.02]])
    off = kerf_offset(Xr, pts, top, 0.004)
    assert abs(off[0] - 0.0015) < 1e-12 and np.isnan(off[1])


def test_a_plan_on_the_rest_shape_carries_the_cuts_error():
    """Without the deformation's compensation the plan is the rest shape: the knife follows it
    (tracking 3D error small), and the cut's error is the plan's."""
    from conftest import short_overrides
    from viscut.report import budget_series, metrics
    from viscut.sim import simulate

    s = apply_overrides(
        default_scenario("exact"),
        short_overrides('calibration.mode="given"', "planner.compensate_deformation=false"),
    )
    rec = simulate(s, frame_path="inline")
    assert rec.status == "completed"
    m = metrics(rec)
    eb = m["error_budget"]
    assert eb["samples"] == len(rec.obj.cut_depth) > 50
    b = budget_series(rec)
    assert np.allclose(b["plan_depth"] + b["track_depth"], b["depth"])
    # the knife sits on its plan to a fraction of the cut's error
    assert eb["tracking"]["knife_to_plan_mm"]["rms"] < 0.3 * m["cut"]["depth_error_mm"]["rms"]
    assert abs(eb["plan"]["depth_mm"]["mean"] - m["cut"]["depth_error_mm"]["mean"]) < 0.3 * abs(
        m["cut"]["depth_error_mm"]["mean"]
    )
