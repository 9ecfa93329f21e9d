"""The material the controller believes and the sag it measures: the believed material of
``[calibration]``, the joint estimate of the object's pose and its sag on the table
(``refine_pose_with_prior`` with a shape and touches) against known truth, the probing
touch's contact fit (``viscut.controller.probe``), and the closed loop with a misjudged material,
believed and estimated."""

from __future__ import annotations

import numpy as np
import pytest

from viscut.controller.calib import refine_pose_with_prior
from viscut.controller.plan.excitation import JointPath
from viscut.controller.probe import fit_touch
from viscut.camera import intrinsic_matrix, project
from viscut.geometry import look_at, make_T, rot_rpy
from viscut.scenario import PRESETS, apply_overrides, default_scenario, loads_scenario
from viscut.sim.world import build_world

from conftest import SHORT, load, run_cli, sets

K = intrinsic_matrix(600.0, 600.0, 319.5, 239.5)
T_CW = np.linalg.inv(look_at([0.45, -0.42, 0.36], [0.45, 0.0, 0.06]))
T_WO = make_T(np.eye(3), [0.45, 0.0, 0.0])
REST = np.column_stack([np.linspace(-0.05, 0.05, 7), np.where(np.arange(7) % 2 == 0, 0.012, -0.012), np.full(7, 0.04)])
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


def test_touch_pins_the_height_and_the_slope_along_the_path():
    """Two touches at the ends of the path (heights measured to 0.05 mm) on an object whose
    pitch is believed 1.5 deg off (five times the table prior's sd) and whose model sags half
    as much as it does: the joint estimate finds the sag's amount (+1) within 0.05 and the
    pitch within 0.1 deg (measured 0.99 and 0.02 deg); without the touches most of the prior's
    wrong pitch stays (1.0 deg of its 1.5)."""
    rng = np.random.default_rng(5)
    T_true = T_WO
    T_bel = T_WO @ make_T(rot_rpy(0.0, 0.026, 0.0))
    uv = _observe(T_true, 2.0 * SAG, rng, 0.05)
    ends = np.array([[-0.065, 0.0, 0.04], [0.065, 0.0, 0.04]])
    touches = [
        (p + SAG[0], SAG[0], float((T_true[:3, :3] @ (p + 2.0 * SAG[0]) + T_true[:3, 3])[2]), 5e-5) for p in ends
    ]
    sd = (np.inf, np.inf, 0.001, 0.005, 0.005, np.inf)
    with_touch = refine_pose_with_prior(K, T_CW, REST + SAG, uv, T_bel, sd, T_CW @ T_bel, shape=SAG, touch=touches)
    plain = refine_pose_with_prior(K, T_CW, REST + SAG, uv, T_bel, sd, T_CW @ T_bel, shape=SAG)

    def pitch(est):
        R = (np.linalg.inv(T_CW) @ est.T_cam_obj)[:3, :3]
        return float(np.degrees(np.arcsin(-R[2, 0])))

    print(
        f"with touches: amount {with_touch.shape:.3f}, pitch {pitch(with_touch):.3f} deg; "
        f"without: {plain.shape:.3f}, {pitch(plain):.3f} deg"
    )
    assert with_touch.shape == pytest.approx(1.0, abs=0.05)
    assert abs(pitch(with_touch)) < 0.1
    assert abs(pitch(plain)) > 0.8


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
    """The short scenario with a material believed 2x stiffer than it is (sag ratio 0.5x), used
    as believed (estimator mode ``known``: no touch, no sag measured) and estimated
    (``rls``: the two touches and the sag)."""
    d = tmp_path_factory.mktemp("material")
    out = {}
    for mode in ("known", "rls"):
        r = run_cli(
            "run",
            "--out",
            str(d / mode),
            "--no-video",
            *sets(["calibration.stiffness=1.0", "calibration.density=0.0", f"estimator.mode='{mode}'"]),
        )
        assert r.returncode == 0, r.stderr
        out[mode] = _material(d / mode)
    return out


@pytest.mark.slow
def test_misjudged_material_believed_fails_a_bound_the_estimated_meets(misjudged):
    (mk, known), (me, est) = misjudged["known"], misjudged["rls"]
    print(
        {
            k: (
                m["cut"]["depth_error_mm"]["rms"],
                m["cut"]["path_deviation_mm"]["rms"],
                a.get("ratio_error_pct"),
                a.get("surface_height_error_mm"),
                a["note"],
            )
            for k, (m, a) in misjudged.items()
        }
    )
    assert mk["status"] == me["status"] == "completed"
    assert known["ratio"] == known["ratio_believed"] and known["note"].startswith("believed material")
    assert known["ratio_error_pct"] == pytest.approx(-50.0, abs=3.0)  # 2x stiffer: half the sag
    assert known["touch"]["status"] == "off"
    assert est["touch"]["status"] == "2 of 2 touches measured", est["touch"]
    for tc in est["touch"]["touches"]:
        assert abs(tc["offset_mm"]) < 1.0 and tc["sd_mm"] < 0.1
    # the sponge is 2x softer than believed: the face's force grows 0.61x as fast as the
    # model's (half, stiffened by the contact's own penalty in series); the model's contact
    # lies at its contact radius above its first node (0.03-0.11 mm measured)
    first = est["touch"]["touches"][0]
    assert 0.4 < first["stiffness_ratio"] < 0.8 and abs(first["model_offset_mm"]) < 0.2
    assert est["note"].startswith("sag ratio measured")
    assert abs(est["ratio_error_pct"]) <= 15.0
    assert abs(est["surface_height_error_mm"]) < 0.1 < abs(known["surface_height_error_mm"])
    assert me["cut"]["depth_error_mm"]["rms"] < 0.5 * mk["cut"]["depth_error_mm"]["rms"]


def test_stiff_object_keeps_the_believed_material_and_says_so(tmp_path):
    """A sponge 1000x stiffer sags 1 um: nothing to measure, no touch; the believed ratio is
    kept and metrics.json says why."""
    r = run_cli(
        "run", "--out", str(tmp_path / "r"), "--no-video", "--duration", "6.0", *sets(["object.stiffness=20000.0"])
    )
    assert r.returncode == 0, r.stderr
    m, a = _material(tmp_path / "r")
    assert a["ratio"] == a["ratio_believed"]
    assert a["touch"]["status"].startswith("skipped: the believed material sags 0.00"), a["touch"]
    assert a["note"] == "believed material: no touch (" + a["touch"]["status"][len("skipped: ") :] + ")"


def test_fit_touch_finds_the_contact_and_its_uncertainty():
    """A flat face pressed into a foundation: zero force above the contact at 0.73 mm, then
    150 N/m (the default sponge's), read at 30 Hz while the face descends 8 mm in 1.6 s with
    5 mN of noise. Over 30 trials the fit finds the contact unbiased (mean within 3 standard
    errors) and its stated sd (about 0.03 mm) matches the scatter within a factor of 1.5; the
    slope within 10 %."""
    rng = np.random.default_rng(2)
    h = np.linspace(0.004, -0.004, 48)
    c, k = 0.00073, 150.0
    found, sds, slopes = [], [], []
    for _ in range(30):
        f = k * np.maximum(c - h, 0.0) + rng.normal(0.0, 0.005, len(h))
        fit = fit_touch(h, f, noise=0.005)
        found.append(fit.contact)
        sds.append(fit.sd)
        slopes.append(fit.slope)
    found = np.array(found)
    sd = float(np.median(sds))
    print(f"contact {found.mean() * 1e3:.4f} +- {found.std() * 1e3:.4f} mm, stated {sd * 1e3:.4f} mm")
    assert abs(found.mean() - c) < 3.0 * sd / np.sqrt(len(found))
    assert 1 / 1.5 < found.std() / sd < 1.5
    assert np.all(np.abs(np.array(slopes) / k - 1.0) < 0.1)


def test_fit_touch_ignores_what_follows_a_cut_and_refuses_bad_input():
    """Past the window below the contact the force may drop (the material gives way): the
    contact is still found to 0.02 mm. No force above the noise: no contact (NaN). Mismatched
    lengths are refused."""
    h = np.linspace(0.004, -0.006, 60)
    f = 200.0 * np.maximum(0.001 - h, 0.0)
    f[h < -0.002] *= 0.3
    assert fit_touch(h, f, noise=1e-4).contact == pytest.approx(0.001, abs=2e-5)
    none = fit_touch(h, np.zeros_like(h), noise=0.005)
    assert np.isnan(none.contact) and none.n == 0
    with pytest.raises(ValueError, match="at least 4"):
        fit_touch(h[:3], f[:3])
    with pytest.raises(ValueError, match="at least 4"):
        fit_touch(h, f[:-1])


def test_timed_joint_path_keeps_its_durations():
    """``JointPath.timed``: segment ends at the given times, rest to rest, and a peak speed
    ratio that is min-jerk's 1.875 times the mean over the fastest segment."""
    qs = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, -0.2]])
    p = JointPath.timed(qs, 1.0, [0.5, 2.0], np.array([1.0, 1.0]))
    np.testing.assert_allclose(p.knots, [1.0, 1.5, 3.5])
    np.testing.assert_allclose(p(1.5)[0], qs[1], atol=1e-12)
    np.testing.assert_allclose(p(1.5)[1], 0.0, atol=1e-12)
    assert p.peak_velocity_ratio == pytest.approx(1.875 * 0.3 / 0.5)
    with pytest.raises(ValueError, match="segments"):
        JointPath.timed(qs, 0.0, [1.0], np.ones(2))


# the FEM plant with the softer belief is left out: its belief's direction is the spring plant's
# case, its plant the stiffer belief's
@pytest.mark.parametrize("plant,prior", [("springs", -0.5), pytest.param("fem", 1.0, marks=pytest.mark.long)])
@pytest.mark.slow
def test_surface_and_ratio_against_the_plants_truth(tmp_path, plant, prior):
    """The short scenario with the material believed 2x stiff or 2x soft (``calibration.stiffness``
    1.0 / -0.5, density as it is), on the spring plant and on the FEM plant (whose sag the
    spring model matches only as a ratio: ``material.ratio_true`` is the spring ratio that
    sags the markers as far). Both touches measured; the ratio within 15 % (measured 9 %, 5 %,
    12 %); the top surface within 0.1 mm of the truth on the spring plant (measured 0.05 mm),
    0.35 mm on the FEM plant (0.09, 0.27 mm: the spring model's sag, scaled to the touches at
    the path's ends, is not quite the FEM's shape between them). The spring plant's 2x-stiff
    case is :func:`test_misjudged_material_believed_fails_a_bound_the_estimated_meets`.
    The cut closes the loop on either plant: on the FEM sponge it achieved 0.22 / 0.22 mm and
    0.34 / 0.20 mm depth / path RMS (0.36 / 0.22 mm at seed 1); bounds 0.75 / 0.6 mm."""
    extra = [f"calibration.stiffness={prior}", "calibration.density=0.0"]
    args = ["--scenario", "examples/scenarios/fem_sponge.toml"] if plant == "fem" else []
    r = run_cli(
        "run",
        "--out",
        str(tmp_path / "r"),
        "--no-video",
        *args,
        *sets(extra),
        cwd=str(__import__("pathlib").Path(__file__).parents[1]),
    )
    assert r.returncode == 0, r.stderr
    m, a = _material(tmp_path / "r")
    print(plant, prior, a["ratio_error_pct"], a["surface_height_error_mm"], a["touch"]["status"], a["note"])
    assert m["status"] == "completed"
    assert a["touch"]["status"] == "2 of 2 touches measured"
    assert a["note"].startswith("sag ratio measured")
    assert abs(a["surface_height_error_mm"]) < (0.1 if plant == "springs" else 0.35)
    assert abs(a["ratio_error_pct"]) < 15.0
    cut = m["cut"]
    assert cut["depth_error_mm"]["rms"] < 0.75 and cut["path_deviation_mm"]["rms"] < 0.6, cut
    assert 39.0 < cut["length_mm"] < 42.0


def test_fit_touch_bounds_and_a_touch_that_never_pressed():
    """Exactly 4 readings are enough and 3 are refused; a zero window, step or noise is
    refused; forces that never clearly press give no contact (NaN, infinite sd, zero slope and
    readings used) with the peak reported."""
    h = np.linspace(0.002, -0.002, 4)
    f = 200.0 * np.maximum(0.0, 0.0005 - h)
    fit = fit_touch(h, f)
    assert fit.n == 4 and np.isfinite(fit.contact)
    with pytest.raises(ValueError, match="at least 4 readings"):
        fit_touch(h[:3], f[:3])
    for kw in ({"window": 0.0}, {"step": 0.0}, {"noise": 0.0}):
        with pytest.raises(ValueError, match="must be > 0"):
            fit_touch(h, f, **kw)
    weak = np.full(20, 0.01)  # under ten times the 5 mN noise everywhere
    none = fit_touch(np.linspace(0.002, -0.002, 20), weak)
    assert np.isnan(none.contact) and none.sd == np.inf and none.slope == 0.0 and none.n == 0
    assert none.peak == pytest.approx(0.01) and np.isnan(none.rms)


def test_joint_path_velocity_and_acceleration_are_the_derivatives():
    """JointPath (the calibration motion's and the touches' joint path, minimum-jerk segments):
    qd and qdd are the time derivatives of q and qd (central differences, to 1e-6 relative)
    across three segments, zero at the knots and the ends, and the path holds its end point
    before its start and after its end; the peak velocity ratio is 1.875 |dq| / (T qd_limit)
    of the fastest segment."""
    qs = np.array([[0.0, 0.1], [0.3, -0.2], [0.1, 0.4], [0.5, 0.0]])
    lim = np.array([1.0, 2.0])
    p = JointPath.timed(qs, 1.0, [0.5, 1.0, 0.8], lim)
    h = 1e-6
    for t in np.linspace(1.01, 3.29, 57):
        q, qd, qdd = p(t)
        qp, qdp, _ = p(t + h)
        qm, qdm, _ = p(t - h)
        np.testing.assert_allclose(qd, (qp - qm) / (2 * h), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), rtol=1e-5, atol=1e-5)
    for t, q_end in ((0.5, qs[0]), (1.0, qs[0]), (1.5, qs[1]), (2.5, qs[2]), (3.3, qs[3]), (9.0, qs[3])):
        q, qd, qdd = p(t)
        np.testing.assert_allclose(q, q_end, atol=1e-12)
        np.testing.assert_allclose(qd, 0.0, atol=1e-12)
    ratio = max(1.875 * np.max(np.abs(b - a) / lim) / T for a, b, T in zip(qs[:-1], qs[1:], [0.5, 1.0, 0.8]))
    assert p.peak_velocity_ratio == pytest.approx(ratio, rel=1e-12)


def test_the_placement_belief_and_the_image_are_fused_by_their_variances():
    """The object lies 2 mm off in x where it was believed, and the image (noise-free, weighed
    as 0.5 px) finds the truth alone. A prior of sd s on x pulls the estimate to
    x = 2 mm s^2 / (s^2 + v), the Gaussian fusion of the two, with v the image's own
    variance of x: the same v (within 3 %) explains the estimates under priors of 0.2, 0.5
    and 1 mm. A weak prior (5 mm on x and y) leaves the image's estimate within 1 % of it."""
    T_true = T_WO @ make_T(np.eye(3), [0.002, 0.0, 0.0])
    uv = _observe(T_true, np.zeros_like(SAG), np.random.default_rng(0), 0.0)

    def x_of(sd_x, sd_y=np.inf):
        sd = (sd_x, sd_y, 0.001, 0.005, 0.005, np.inf)
        e = refine_pose_with_prior(K, T_CW, REST, uv, T_WO, sd, T_CW @ T_true, noise_px=0.5)
        return float((np.linalg.inv(T_CW) @ e.T_cam_obj)[0, 3] - T_WO[0, 3])

    assert abs(x_of(np.inf) - 0.002) < 1e-7
    v = []
    for s_ in (0.0002, 0.0005, 0.001):
        x = x_of(s_)
        assert 0.0 < x < 0.002
        v.append(s_**2 * (0.002 / x - 1.0))
    assert max(v) / min(v) < 1.03, np.sqrt(v)
    assert 1e-5 < np.sqrt(v[0]) < 1e-3  # the image pins x to tens or hundreds of microns
    assert abs(x_of(0.005, 0.005) / 0.002 - 1) < 0.01
