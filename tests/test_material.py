"""The material the controller believes and the sag it measures: the believed material of
``[calibration]``, the joint estimate of the object's pose and its sag on the table
(``refine_pose_with_prior`` with a shape) against known truth, and the closed loop with a
misjudged material, believed and estimated."""

from __future__ import annotations

import numpy as np
import pytest

from viscut.calib import refine_pose_with_prior
from viscut.camera import intrinsic_matrix, project
from viscut.geometry import look_at, make_T, rot_rpy
from viscut.scenario import PRESETS, apply_overrides, default_scenario, loads_scenario
from viscut.sim.world import build_world

from test_loop import SHORT, load, run_cli, sets

K = intrinsic_matrix(600.0, 600.0, 319.5, 239.5)
T_CW = np.linalg.inv(look_at([0.45, -0.42, 0.36], [0.45, 0.0, 0.06]))
T_WO = make_T(np.eye(3), [0.45, 0.0, 0.0])
REST = np.column_stack([np.linspace(-0.05, 0.05, 7), np.where(np.arange(7) % 2 == 0, 0.012, -0.012),
                        np.full(7, 0.04)])
SAG = np.tile([0.0, 0.0, -0.001], (7, 1))  # the model's sag of the markers: 1 mm down
TABLE_SD = (np.inf, np.inf, 0.001, 0.005, 0.005, np.inf)


def _observe(T_wo_true, true_sag, rng, noise_px):
    X = (REST + true_sag) @ T_wo_true[:3, :3].T + T_wo_true[:3, 3]
    uv = project(K @ T_CW[:3], X)[0]
    return uv + rng.normal(0.0, noise_px, uv.shape)


def test_sag_is_measured_with_the_pose_on_the_table():
    """The model sags 1 mm, the truth 2 mm, and the object lies 1.5 mm and 1 deg off in x, y,
    yaw where it was believed (height and tilt as believed). Image noise 0.08 px (the
    detector's). The joint estimate of the sag's amount (+1: twice the model's) is unbiased
    (mean of 30 trials within 3 standard errors of 1; measured 1.04) and its stated standard
    deviation (``shape_sd_image``, 0.26) matches the scatter over the trials (0.26) within a
    factor of 1.5 either way: one camera resolves a 1 mm sag only to about a quarter of it.
    The object's position: median error 0.23 mm, bound 0.5 mm."""
    rng = np.random.default_rng(3)
    T_true = T_WO @ make_T(rot_rpy(0.0, 0.0, 0.0175), [0.0015, -0.0013, 0.0])
    amounts, sds, pos = [], [], []
    for _ in range(30):
        uv = _observe(T_true, 2.0 * SAG, rng, 0.08)
        est = refine_pose_with_prior(K, T_CW, REST + SAG, uv, T_WO, TABLE_SD, T_CW @ T_WO, shape=SAG)
        T_w = np.linalg.inv(T_CW) @ est.T_cam_obj
        pos.append(np.linalg.norm(T_w[:3, 3] - T_true[:3, 3]))
        amounts.append(est.shape)
        sds.append(est.shape_sd_image)
    amounts = np.array(amounts)
    sd = float(np.median(sds))
    print(f"amount {amounts.mean():.3f} +- {amounts.std():.3f}, stated sd {sd:.3f}, position {np.median(pos):.5f} m")
    assert abs(amounts.mean() - 1.0) < 3.0 * sd / np.sqrt(len(amounts))
    assert 1 / 1.5 < amounts.std() / sd < 1.5
    assert np.median(pos) < 5e-4


def test_without_a_shape_the_pose_absorbs_the_sag():
    """The same observation without the shape: a height that the prior holds and a sag the
    model gets wrong by 1 mm leave the pose visibly off (the case the joint estimate is
    for), and with the shape the reprojection is at the noise."""
    rng = np.random.default_rng(4)
    uv = _observe(T_WO, 2.0 * SAG, rng, 0.0)
    plain = refine_pose_with_prior(K, T_CW, REST + SAG, uv, T_WO, TABLE_SD, T_CW @ T_WO)
    joint = refine_pose_with_prior(K, T_CW, REST + SAG, uv, T_WO, TABLE_SD, T_CW @ T_WO, shape=SAG)
    assert joint.shape == pytest.approx(1.0, abs=0.02)
    assert joint.rms_px < 0.01 < plain.rms_px
    assert plain.shape == 0.0 and plain.shape_sd == np.inf


def test_calibration_table_keeps_the_built_in_belief_and_the_material_is_believed():
    """A ``[calibration]`` table changes only the keys it gives; the controller's material is
    the believed one (stiffness and node masses), the plant's the scenario's."""
    s = loads_scenario('[calibration]\nmode = "given"\n')
    lab = PRESETS["lab"]["calibration"]
    assert s.calibration.mode == "given"
    assert list(s.calibration.camera_xyz) == lab["camera_xyz"] and s.calibration.stiffness == lab["stiffness"]
    exact = apply_overrides(default_scenario(), PRESETS["exact"])
    assert exact.calibration.stiffness == 0.0 and exact.calibration.camera_xyz == (0.0, 0.0, 0.0)
    s = apply_overrides(default_scenario(), {**_short(), "calibration": {"stiffness": 1.0, "density": -0.5}})
    w = build_world(s)
    c = w.controller_setup
    assert c.stiffness == pytest.approx(2.0 * s.object.stiffness)
    np.testing.assert_allclose(c.mesh.node_mass, 0.5 * w.mesh.node_mass)
    np.testing.assert_array_equal(c.mesh.node_rest, w.mesh.node_rest)


def _short() -> dict:
    from viscut.scenario import parse_set

    return parse_set(SHORT)


def _material(d):
    m = load(d)
    return m, m["material"]


@pytest.fixture(scope="module")
def misjudged(tmp_path_factory):
    """The short scenario with the default path and markers (with 4 markers along 40 mm one
    camera does not resolve the default sponge's 0.9 mm sag) with a material believed 2x stiffer than it is (sag ratio 0.5x), used as believed (estimator mode ``known``) and estimated (``rls``)."""
    d = tmp_path_factory.mktemp("material")
    out = {}
    for mode in ("known", "rls"):
        r = run_cli("run", "--out", str(d / mode), "--no-video",
                    *sets(["object.markers.count=7", "path.points=[[-0.05, 0.0], [-0.017, 0.006], [0.017, -0.006], "
                           "[0.05, 0.0]]", "path.duration=3.0", "calibration.stiffness=1.0", "calibration.density=0.0",
                           f"estimator.mode='{mode}'"]))
        assert r.returncode == 0, r.stderr
        out[mode] = _material(d / mode)
    return out


def test_misjudged_material_believed_fails_a_bound_the_estimated_meets(misjudged):
    (mk, known), (me, est) = misjudged["known"], misjudged["rls"]
    print({k: (m["cut"]["depth_error_mm"]["rms"], m["cut"]["path_deviation_mm"]["rms"], a.get("ratio_error_pct"),
               a.get("surface_height_error_mm"), a["note"]) for k, (m, a) in misjudged.items()})
    assert mk["status"] == me["status"] == "completed"
    assert known["ratio"] == known["ratio_believed"] and known["note"].startswith("believed material")
    assert known["ratio_error_pct"] == pytest.approx(-50.0, abs=3.0)  # 2x stiffer: half the sag
    assert est["note"].startswith("sag ratio measured")
    assert abs(est["ratio_error_pct"]) <= 25.0
    assert abs(est["surface_height_error_mm"]) < 0.5 * abs(known["surface_height_error_mm"])
    assert me["cut"]["depth_error_mm"]["rms"] < 0.6 * mk["cut"]["depth_error_mm"]["rms"]


def test_stiff_object_keeps_the_believed_material_and_says_so(tmp_path):
    """A sponge 1000x stiffer sags 1 um: nothing to measure; the believed ratio is kept and
    metrics.json says why."""
    r = run_cli("run", "--out", str(tmp_path / "r"), "--no-video", "--duration", "6.0",
                *sets(["object.stiffness=20000.0"]))
    assert r.returncode == 0, r.stderr
    m, a = _material(tmp_path / "r")
    assert a["ratio"] == a["ratio_believed"]
    assert a["note"].startswith("believed material: the sag is not measurable"), a["note"]
