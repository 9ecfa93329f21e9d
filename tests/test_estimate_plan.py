"""Estimator (eq. 8-11), equilibrium ratio, deformation predictor, splines and the planner."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.interpolate import CubicHermiteSpline

from viscut.camera import Camera, intrinsic_matrix, project
from viscut.deform import delta_sum, explicit_step, from_mesh
from viscut.controller.estimate import Estimator, EstimatorConfig, equilibrium_ratio, regressor
from viscut.geometry import look_at, make_T
from viscut.mesh import box_mesh
from viscut.controller.plan import CardinalSpline, PathPrediction, Phases, Planner, PosePlan, knife_pose, knife_poses

THETA = np.array([0.03, 3.06e-6])


def one_step_plant(n_rest=16, n_plunge=16, n_cut=400, noise_px=0.0, seed=0):
    """The paper's own model (eq. 1) with known theta*, a knife modelled as prescribed
    displacements of the top nodes under it (3 mm down, then along x). Returns per sample the
    regressor inputs: M_o, image points p(t), true P(t-1), neighbour sums S, gravity."""
    mesh = box_mesh((0.16, 0.08, 0.04), 0.01)
    rng = np.random.default_rng(seed)
    top = np.flatnonzero(np.isclose(mesh.node_rest[:, 2], mesh.top_z))
    rest = mesh.node_rest
    knife = top[(np.abs(rest[top, 1]) < 1e-9) & (np.abs(rest[top, 0] + 0.03) < 0.011)]
    fixed = mesh.node_fixed.copy()
    fixed[knife] = True
    model = replace(from_mesh(mesh, 1.0), node_fixed=fixed)
    feats = top[(np.abs(np.abs(rest[top, 1]) - 0.01) < 1e-9) & (np.abs(rest[top, 0]) <= 0.05)]
    cam = Camera(
        intrinsic_matrix(600, 600, 319.5, 239.5), look_at((0.0, -0.38, 0.35), (0, 0, 0.03), (0, 0, 1)), 640, 480
    )
    M = cam.M()
    pos = rest.copy()
    samples = []
    N = n_rest + n_plunge + n_cut
    for k in range(N):
        prev = pos.copy()
        if k >= n_rest:
            a = min((k - n_rest + 1) / n_plunge, 1.0)
            b = max(k - n_rest - n_plunge + 1, 0) / n_cut
            pos[knife] = rest[knife] + np.array([0.02 * b, 0.0, -0.003 * a])
        with_knife = prev.copy()
        with_knife[knife] = pos[knife]
        S = delta_sum(model, with_knife, weight=np.ones(model.n_springs))
        pos = explicit_step(model, with_knife, THETA)
        p = project(M, pos[feats])[0] + rng.normal(0.0, noise_px, (len(feats), 2))
        samples.append((p, prev[feats], S[feats]))
    return M, samples, model, n_rest


def run_estimator(cfg, M, samples):
    est = Estimator(cfg)
    hist = []
    exc = []
    for p, P_prev, S in samples:
        e0, W = regressor(M, p, P_prev, S, np.array([0.0, 0.0, -9.81]))
        est.update(e0, W)
        hist.append(est.theta.copy())
        exc.append(est.excitation)
    return np.array(hist), np.array(exc), est


def first_within(hist, tol=0.01):
    rel = np.abs(hist / THETA - 1).max(axis=1)
    ok = rel < tol
    # first sample after which it stays within tol
    for k in range(len(ok)):
        if ok[k:].all():
            return k
    return None


def test_identification_rls_and_scaled_gradient():
    M, samples, model, n_rest = one_step_plant()
    scale = (0.02, 2e-6)  # nominal guesses, not the truth
    h_rls, _, _ = run_estimator(EstimatorConfig("rls", scale=scale, forgetting=0.99, max_degree=14), M, samples)
    h_gr, _, _ = run_estimator(EstimatorConfig("gradient", scale=scale, gamma=1.0, max_degree=14), M, samples)
    k_rls = first_within(h_rls)
    k_gr = first_within(h_gr)
    print(
        f"within 1 % for good from sample {k_rls} (RLS) and {k_gr} (scaled gradient); the knife starts at "
        f"{n_rest} (the model's own sag transient at rest already excites it)"
    )
    assert k_rls is not None and k_rls - n_rest <= 30
    assert k_gr is not None and k_gr - n_rest <= 300


def test_printed_scalar_gain_does_not_learn_alpha_k():
    """Eq. (11) with the paper's printed gain: each step is theta - Gamma B W^T e (checked
    against that closed form), and on data from which the scaled gradient learns theta1 to 1 %
    the printed gain leaves theta1 under 10 % of the truth: its step is too small for the
    regressor's scale in SI units."""
    M, samples, model, n_rest = one_step_plant(n_cut=100)
    cfg = EstimatorConfig("gradient_paper", gamma_paper=6e-9, B=0.1, max_degree=14)
    est = Estimator(cfg)
    g = np.array([0.0, 0.0, -9.81])
    for p, P_prev, S in samples:
        e0, W = regressor(M, p, P_prev, S, g)
        expect = est.theta - 6e-9 * 0.1 * (W.T @ (e0 + W @ est.theta))
        est.update(e0, W)
        np.testing.assert_allclose(est.theta, np.clip(expect, 0.0, [est.theta1_max, np.inf]), rtol=1e-12, atol=1e-300)
    assert abs(est.theta[0]) < 0.1 * THETA[0]
    h, _, _ = run_estimator(EstimatorConfig("gradient", scale=(0.02, 2e-6), gamma=1.0, max_degree=14), M, samples)
    assert abs(h[-1, 0] / THETA[0] - 1) < 0.01


def test_at_rest_nothing_moves_and_excitation_is_zero():
    M, samples, model, n_rest = one_step_plant(n_rest=16, n_plunge=1, n_cut=1)
    rest = samples[:1]  # the first sample: the model at rest, theta0 = 0 (no gravity step yet)
    # a static object with theta0 = 0: P(t) = P(t-1), S = 0 -> e = 0 exactly
    p, P_prev, S = rest[0]
    p_static = project(M, P_prev)[0]
    for mode in ("rls", "gradient", "gradient_paper"):
        est = Estimator(EstimatorConfig(mode, scale=(0.02, 2e-6), max_degree=14))
        for _ in range(10):
            e0, W = regressor(M, p_static, P_prev, np.zeros_like(P_prev), np.array([0, 0, -9.81]))
            assert np.allclose(est.error(e0, W), 0.0, atol=1e-9)
            est.update(e0, W)
        assert np.all(np.abs(est.theta) <= 1e-9 * np.array([0.02, 2e-6])), (mode, est.theta)  # round-off only
        # S = 0 at rest: the regressor has rank 1 (only gravity), so the excitation is 0
        assert est.excitation < 1e-12, mode


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_noise_does_not_diverge_and_masks_drop_rows(seed):
    """0.5 px noise, 10 % of the markers missing per sample. Rows a mask drops are left out
    exactly: the same samples with those markers 40 px off and masked give bit for bit the
    theta of the samples without them (NaN rows, dropped as non-finite), and using the 40 px rows
    gives another theta. RLS's theta1 stays within 20 % of the truth (achieved 1.2-6.5 % over
    seeds 4-6; theta2, the gravity term, is weakly excited by 150 samples and is not bounded)."""
    M, samples, model, n_rest = one_step_plant(n_cut=150, noise_px=0.5, seed=seed)
    g = np.array([0, 0, -9.81])
    for mode in ("rls", "gradient", "gradient_paper"):
        cfg = EstimatorConfig(mode, scale=(0.02, 2e-6), max_degree=14)
        masked, dropped, used = Estimator(cfg), Estimator(cfg), Estimator(cfg)
        rng = np.random.default_rng(1)
        for p, P_prev, S in samples:
            mask = rng.random(len(p)) > 0.1
            bad = p.copy()
            bad[~mask] += 40.0  # finite garbage where the markers are missing
            nan = p.copy()
            nan[~mask] = np.nan
            masked.update(*regressor(M, bad, P_prev, S, g), mask)
            dropped.update(*regressor(M, nan, P_prev, S, g))
            used.update(*regressor(M, bad, P_prev, S, g))
            assert np.all(np.isfinite(masked.theta))
        assert np.array_equal(masked.theta, dropped.theta), mode
        assert not np.allclose(used.theta, masked.theta, rtol=1e-3), mode
        assert masked.samples == len(samples)
        if mode == "rls":
            assert abs(masked.theta[0] / THETA[0] - 1) < 0.2, masked.theta


def test_theta_clip_is_reported():
    est = Estimator(EstimatorConfig("gradient", scale=(1.0, 1e-6), gamma=1.9, max_degree=14))
    # a regression that pulls theta1 far beyond the stability bound
    W = np.array([[1.0, 0.0], [0.0, 1.0]])
    for _ in range(20):
        est.update(np.array([-10.0, 0.0]), W)
    assert est.theta[0] == pytest.approx(est.theta1_max)
    assert est.clipped > 0


def test_equilibrium_ratio_within_5_percent_under_noise():
    """Default scenario's object: plant with +-20 % stiffness variation settles under gravity;
    30 frames of 0.5 px noisy marker projections give the ratio within 5 %."""
    from viscut.controller.predict import DeformationPredictor
    from viscut.scenario import default_scenario
    from viscut.controller import nominal_theta
    from viscut.sim import build_world, make_plant_object

    s = default_scenario()
    w = build_world(s)
    plant = make_plant_object(w, np.random.default_rng(7))
    plant.settle(None)
    true = w.feat_embed.positions(w.mesh, plant.node_pos)
    th = nominal_theta(w.controller_setup)
    r_nom = th[1] / th[0]
    pred = DeformationPredictor(
        w.mesh, s.object.stiffness, w.blade, s.object.fracture_strain, w.feat_embed, w.traj_embed, gravity=w.gravity_obj
    )
    U = pred.unit_displacement(r_nom)
    d = true - w.feat_rest
    r_true = float(np.sum(U * d) / np.sum(U * U))  # the best homogeneous ratio for this plant
    rng = np.random.default_rng(0)
    M = w.M_obj
    p = np.array([project(M, true)[0] + rng.normal(0, 0.5, (len(true), 2)) for _ in range(30)])
    r, sig = equilibrium_ratio(M, p, w.feat_rest, U)
    print(f"ratio estimate {r:.4e} vs true {r_true:.4e} ({100 * (r / r_true - 1):+.2f} %), nominal {r_nom:.4e}")
    assert abs(r / r_true - 1) < 0.05


def test_predictor_beats_zero_parameter_prediction():
    """Plant at equilibrium (+-20 % stiffness), knife along the rest plan: the default
    predictor's feature error is <= 20 % of the zero-parameter prediction's (markers assumed
    to stay where they were first seen). The paper's one step per sample is reported."""
    from viscut.controller.predict import DeformationPredictor
    from viscut.scenario import default_scenario
    from viscut.sim import build_world, make_plant_object
    from viscut.scenario import apply_overrides
    from viscut.controller.side import ControllerSide

    # the condition: stiffness varying +-20 % per spring; the fracture strain exact
    # (with +-20 % fracture variation too the ratio measured 0.25: the plant then breaks
    # springs the model does not)
    # the controller believes the plant's material (its mean): this test is about the predictor
    s = apply_overrides(
        default_scenario(), {"object": {"fracture_variation": 0.0}, "calibration": {"stiffness": 0.0, "density": 0.0}}
    )
    w = build_world(s)
    plant = make_plant_object(w, np.random.default_rng(1))
    plant.settle(None)
    c = ControllerSide(w.controller_setup, 1e-3)
    pp = PosePlan(c._rest_pred, w.phases, w.T0_obj_knife, s.path.depth)
    res = {}
    for iters in (0, 1):
        pr = DeformationPredictor(
            w.mesh,
            s.object.stiffness,
            w.blade,
            s.object.fracture_strain,
            w.feat_embed,
            w.traj_embed,
            ratio=c.ratio_nominal,
            iterations=iters,
            gravity=w.gravity_obj,
        )
        res[iters] = pr
    p0 = project(w.M_obj, w.feat_embed.positions(w.mesh, plant.node_pos))[0]
    for pr in res.values():
        pr.start(p0, w.M_obj)
    init = w.feat_embed.positions(w.mesh, plant.node_pos)
    errs = {0: [], 1: [], "zero": []}
    for t in np.arange(1.0, 7.0, 1 / 30):
        T = pp(t)
        plant.settle(T, t)
        truth = w.feat_embed.positions(w.mesh, plant.node_pos)
        for k, pr in res.items():
            pr.update(T, t)
            errs[k].append(np.linalg.norm(pr.features_now() - truth, axis=1))
        errs["zero"].append(np.linalg.norm(init - truth, axis=1))
    last = slice(-30, None)  # the last second, after convergence
    rms = {k: float(np.sqrt(np.mean(np.square(v[last])))) for k, v in errs.items()}
    frac = rms[0] / rms["zero"]
    print(
        f"feature error rms: predictor {rms[0] * 1e3:.3f} mm, one step/sample {rms[1] * 1e3:.3f} mm, "
        f"zero-parameter {rms['zero'] * 1e3:.3f} mm; ratio {frac:.2f} (one-step {rms[1] / rms['zero']:.2f})"
    )
    assert rms["zero"] > 1e-4  # the knife moved the markers
    assert frac <= 0.2


def test_cardinal_spline_matches_scipy_and_is_c1():
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.2, 1.0, 9))
    P = rng.normal(size=(9, 3))
    for c in (0.0, 0.4, 1.0):
        sp = CardinalSpline(t, P, c)
        m = np.empty_like(P)
        m[1:-1] = (P[2:] - P[:-2]) / (t[2:] - t[:-2])[:, None]
        m[0] = (P[1] - P[0]) / (t[1] - t[0])
        m[-1] = (P[-1] - P[-2]) / (t[-1] - t[-2])
        ref = CubicHermiteSpline(t, P, (1 - c) * m)
        ts = np.linspace(t[0], t[-1], 777)
        for nu in (0, 1, 2):
            assert np.allclose(sp(ts, nu), ref(ts, nu), atol=1e-12, rtol=0), (c, nu)
        # the planner's forms: three derivatives at once, vectorised and scalar (clamped
        # outside the knots: the end value, zero derivatives)
        tx = np.concatenate([ts, [t[0] - 1.0, t[-1] + 1.0]])
        many = sp.eval3_many(tx)
        for j, tj in enumerate(tx):
            for nu, (m_, s_) in enumerate(zip(many, sp.eval3(float(tj)))):
                assert np.allclose(m_[j], s_, atol=1e-12), (c, nu, tj)
        for nu in (0, 1, 2):
            assert np.allclose(many[nu][:-2], ref(ts, nu), atol=1e-9, rtol=1e-9)
        assert np.allclose(many[0][-2], P[0]) and np.allclose(many[0][-1], P[-1])
        assert not np.any(many[1][-2:]) and not np.any(many[2][-2:])
        # the numba kernel against its numpy reference, to the bit (knots included, where
        # the segment search decides), clamped and extrapolated
        tk = np.concatenate([tx, t])
        for sp_ in (sp, CardinalSpline(t, P, c, clamp=False)):
            for a_, b_ in zip(sp_.eval3_many(tk), sp_._eval3_many_ref(tk)):
                assert np.array_equal(a_, b_)
        assert np.allclose(sp(t), P, atol=1e-14)
        eps = 1e-9
        for tk in t[1:-1]:
            assert np.allclose(sp(tk - eps, 1), sp(tk + eps, 1), atol=1e-6)


def test_knife_pose_orthonormal_depth_and_projection():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a = rng.normal(size=3) * 0.2 + [0, 0, 1]
        tg = rng.normal(size=3)
        R = rng.normal(size=3) * 0.05
        T = knife_pose(R, tg, a, 0.01)
        Rm = T[:3, :3]
        assert np.allclose(Rm.T @ Rm, np.eye(3), atol=1e-12) and np.linalg.det(Rm) == pytest.approx(1.0)
        an = a / np.linalg.norm(a)
        assert np.allclose(T[:3, 2], an, atol=1e-12)
        assert abs((R - T[:3, 3]) @ an - 0.01) < 1e-9
        assert np.linalg.norm(np.cross(R - T[:3, 3], an)) < 1e-9
        # s: the tangent's part orthogonal to a, normalised (in the plane of t and a, along t)
        s_ref = tg - (tg @ an) * an
        np.testing.assert_allclose(T[:3, 0], s_ref / np.linalg.norm(s_ref), atol=1e-12)
        np.testing.assert_allclose(T[:3, 1], np.cross(an, T[:3, 0]), atol=1e-12)
    # the closed form: a level surface and a path along x give the identity rotation
    np.testing.assert_allclose(
        knife_pose([0.1, 0.2, 0.3], [2.0, 0, 0], [0, 0, 5.0], 0.004), make_T(np.eye(3), [0.1, 0.2, 0.296]), atol=1e-15
    )
    # many at once, with a depth per point, equals one at a time
    P, Tg, N = rng.normal(size=(6, 3)), rng.normal(size=(6, 3)), rng.normal(size=(6, 3)) * 0.2 + [0, 0, 1]
    d = rng.uniform(0, 0.01, 6)
    many = knife_poses(P, Tg, N, d)
    for i in range(6):
        np.testing.assert_allclose(many[i], knife_pose(P[i], Tg[i], N[i], d[i]), atol=1e-15)
    with pytest.raises(ValueError, match="parallel"):
        knife_pose([0, 0, 0], [0, 0, 2.0], [0, 0, 1.0], 0.0)
    # eq. (13)-(15): the planner's projected markers equal the camera's projection
    cam = Camera(
        intrinsic_matrix(600, 600, 319.5, 239.5), look_at((0.45, -0.42, 0.36), (0.45, 0, 0.06), (0, 0, 1)), 640, 480
    )
    T_wo = np.eye(4)
    T_wo[:3, 3] = (0.45, 0.0, 0.0)
    Xk = np.array([[0.02, 0, 0.09], [-0.1, 0, 0.09], [-0.04, -0.05, 0.14]])
    pl = Planner(cam.M(), T_wo, Xk, Phases(1, 1, 2, 1), 0.01, np.eye(4))
    T = knife_pose([0.01, 0.0, 0.04], [1, 0.2, 0], [0, 0.1, 1], 0.01)
    X = (T_wo @ T)[:3, :3] @ Xk.T
    X = X.T + (T_wo @ T)[:3, 3]
    assert np.allclose(pl.markers_image(T), cam.project(X)[0].ravel(), atol=1e-12)


def _straight_rig():
    """A camera, object pose, knife markers and a straight predicted path for planner tests."""
    cam = Camera(
        intrinsic_matrix(600, 600, 319.5, 239.5), look_at((0.45, -0.42, 0.36), (0.45, 0, 0.06), (0, 0, 1)), 640, 480
    )
    T_wo = np.eye(4)
    T_wo[:3, 3] = (0.45, 0.0, 0.0)
    Xk = np.array([[0.02, 0, 0.09], [-0.1, 0, 0.09], [-0.04, -0.05, 0.14]])
    sig = np.linspace(0, 0.1, 11)
    pts = np.column_stack([sig - 0.05, np.zeros(11), np.full(11, 0.04)])
    nrm = np.tile([0.0, 0.0, 1.0], (11, 1))
    T0 = knife_pose(pts[0] + [0, 0, 0.05], [1, 0, 0], [0, 0, 1], 0.0)
    return cam, T_wo, Xk, sig, pts, nrm, T0


def test_replanning_is_continuous():
    cam, T_wo, Xk, sig, pts, nrm, T0 = _straight_rig()
    pl = Planner(cam.M(), T_wo, Xk, Phases(0.5, 0.5, 2.0, 0.5), 0.01, T0, blend=0.05)
    pl.replan(0.0, PathPrediction(sig, pts, nrm))
    t_s = 1.3
    before = pl(t_s - 1e-9)
    bump = pts + np.array([0.0, 0.002, -0.003])  # a perturbed prediction
    pl.replan(t_s, PathPrediction(sig, bump, nrm))
    after = pl(t_s)
    assert np.allclose(before[0], after[0], atol=1e-5)  # y_d continuous
    assert np.allclose(before[1], after[1], atol=1e-3)  # yd_d continuous
    later = pl(t_s + 0.2)[0]
    pl2 = Planner(cam.M(), T_wo, Xk, Phases(0.5, 0.5, 2.0, 0.5), 0.01, T0, blend=0.05)
    pl2.replan(t_s, PathPrediction(sig, bump, nrm))
    assert np.allclose(later, pl2(t_s + 0.2)[0], atol=1e-9)  # the new plan has taken over
    assert np.abs(later - pl.plan.old(t_s + 0.2)[0]).max() > 1.0  # and it differs from the old


def test_tabulated_plan_matches_direct_evaluation():
    """Planner.precompute (the control grid's table, issue #14) returns what evaluating the
    nested blends of splines returns, on the grid and (falling back) off it."""
    cam, T_wo, Xk, sig, pts, nrm, T0 = _straight_rig()
    pl = Planner(cam.M(), T_wo, Xk, Phases(0.5, 0.5, 2.0, 0.5), 0.01, T0, blend=0.1)
    rng = np.random.default_rng(0)
    for k, t in enumerate((0.0, 1.20, 1.233, 1.266, 1.30)):  # blends still running when the next comes
        pl.replan(t, PathPrediction(sig, pts + rng.normal(0, 0.002, pts.shape), nrm), t_apply=t + 0.04)
    pl.precompute(1.34, 0.15, 1e-3)
    for t in np.concatenate([np.arange(1340, 1490) * 1e-3, [1.3405, 1.6]]):
        a, b = pl(t), pl.plan(t)
        for x, y in zip(a, b):
            assert np.allclose(x, y, rtol=1e-10, atol=1e-9)


def test_collapse_drops_finished_blends_and_keeps_the_plan():
    """ImagePlan.collapse at t: finished blends (outer and nested) are dropped, unfinished
    ones kept, and the plan's values from t on are unchanged."""
    from viscut.controller.plan.trajectory import ImagePlan, _Blend

    cam, T_wo, Xk, sig, pts, nrm, T0 = _straight_rig()
    pl = Planner(cam.M(), T_wo, Xk, Phases(0.5, 0.5, 2.0, 0.5), 0.01, T0, blend=0.1)
    rng = np.random.default_rng(4)
    for t in (0.0, 1.2, 1.25, 1.4):
        pl.replan(t, PathPrediction(sig, pts + rng.normal(0, 0.002, pts.shape), nrm))

    def depth(p):
        n = 0
        while isinstance(p, _Blend):
            n, p = n + 1, p.old
        return n

    assert depth(pl.plan) == 3
    ts = np.linspace(1.42, 2.5, 40)
    ref = [pl.plan(t) for t in ts]
    pl.collapse(1.42)  # the 1.2 and 1.25 blends have ended; the 1.4 one runs to 1.5
    assert isinstance(pl.plan, _Blend) and depth(pl.plan) == 1
    for t, r in zip(ts, ref):
        for x, y in zip(pl.plan(t), r):
            np.testing.assert_array_equal(x, y)
    pl.collapse(1.5)
    assert isinstance(pl.plan, ImagePlan)
    for t, r in zip(ts[ts >= 1.5], [r for t, r in zip(ts, ref) if t >= 1.5]):
        for x, y in zip(pl.plan(t), r):
            np.testing.assert_array_equal(x, y)


def test_chord_parameter_is_the_cumulative_segment_length():
    """Closed forms: a 3-4-5 polyline, and a finely sampled circle's chord sum approaching its
    arc length (2 n sin(pi / (2 n)) of pi for n chords of a half circle)."""
    from viscut.controller.plan.spline import chord_parameter

    np.testing.assert_allclose(chord_parameter([[0, 0], [3, 4], [3, 10], [0, 6]]), [0, 5, 11, 16], atol=1e-15)
    n = 200
    a = np.linspace(0, np.pi, n + 1)
    c = chord_parameter(np.column_stack([np.cos(a), np.sin(a), np.zeros(n + 1)]))
    assert c[-1] == pytest.approx(2 * n * np.sin(np.pi / (2 * n)), rel=1e-12)
    np.testing.assert_allclose(c, a * c[-1] / np.pi, rtol=1e-12)  # equal chords: linear in the angle


@pytest.mark.parametrize("scaled", [False, True])
def test_vectorised_pose_plan_matches_its_definition(scaled):
    """PosePlan.many (every knot of every frame at once) against eq. (12) written point by
    point: approach from T0 to the hover pose (slerp), plunge straight down to the cut depth,
    the cut along the spline, the withdraw up the blade's axis; and Planner.markers_images
    against projecting each pose's markers. ``scaled``: the depth below the deformed surface
    varies along the path (the material's compression), linearly between the knots."""
    from scipy.spatial.transform import Rotation, Slerp

    cam, T_wo, Xk, sig, pts, nrm, T0 = _straight_rig()
    rng = np.random.default_rng(3)
    pts = pts + rng.normal(0, 0.002, pts.shape)
    nrm = nrm + rng.normal(0, 0.05, nrm.shape)
    ph = Phases(0.5, 0.5, 2.0, 0.5, clearance=0.02, start=0.3)
    depth = 0.01
    scale = rng.uniform(0.97, 1.0, len(sig)) if scaled else None
    pp = PosePlan(PathPrediction(sig, pts, nrm, None, scale), ph, T0, depth)
    P, N = CardinalSpline(sig, pts), CardinalSpline(sig, nrm)

    def pose(sg: float, d: float) -> np.ndarray:
        if scale is not None and d == depth:
            d = depth * float(np.interp(sg, sig, scale))
        return knife_pose(P(sg), P(sg, 1), N(sg), d)

    def mj(s: float) -> float:
        s = min(max(s, 0.0), 1.0)
        return s**3 * (10 - 15 * s + 6 * s * s)

    hover, start, end = pose(0.0, -ph.clearance), pose(0.0, depth), pose(sig[-1], depth)
    slerp = Slerp([0, 1], Rotation.from_matrix([T0[:3, :3], hover[:3, :3]]))
    ts = np.concatenate([rng.uniform(0.0, ph.t_end + 0.2, 200), [ph.start, ph.t_approach, ph.t_plunge, ph.t_cut]])
    got = pp.many(ts)
    for t, G in zip(ts, got):
        if t < ph.t_approach:
            s = mj((t - ph.start) / ph.approach)
            ref = np.eye(4)
            ref[:3, :3] = slerp(s).as_matrix()
            ref[:3, 3] = (1 - s) * T0[:3, 3] + s * hover[:3, 3]
        elif t < ph.t_plunge:
            s = mj((t - ph.t_approach) / ph.plunge)
            ref = hover.copy()
            ref[:3, 3] = (1 - s) * hover[:3, 3] + s * start[:3, 3]
        elif t < ph.t_cut:
            ref = pose(mj((t - ph.t_plunge) / ph.cut) * sig[-1], depth)
        else:
            ref = end.copy()
            d_end = depth * (scale[-1] if scale is not None else 1.0)
            ref[:3, 3] += mj((t - ph.t_cut) / ph.withdraw) * (d_end + ph.clearance) * end[:3, 2]
        assert np.allclose(G, ref, atol=1e-12), t
        assert np.allclose(pp(t), G, atol=1e-15)
    pl = Planner(cam.M(), T_wo, Xk, ph, depth, T0)
    Y = pl.markers_images(got)
    for T, y in zip(got, Y):
        Tw = T_wo @ T
        assert np.allclose(y, cam.project(Xk @ Tw[:3, :3].T + Tw[:3, 3])[0].ravel(), atol=1e-9)


def test_the_plans_depth_scale_is_the_plants_compression_under_gravity():
    """The predictor with the plant's own sag ratio puts the material 10 mm under the top at
    the depth under the deformed top that the plant's settled sponge has it (within 1 % of the
    compression); a massless model is not compressed."""
    from viscut.controller.predict import DeformationPredictor
    from viscut.controller.side import ControllerSide
    from viscut.mesh import embed_points
    from viscut.scenario import apply_overrides, default_scenario
    from viscut.sim import build_world, make_plant_object

    s = apply_overrides(default_scenario("exact"), {"object": {"stiffness_variation": 0.0}})
    w = build_world(s)
    plant = make_plant_object(w, np.random.default_rng(0))
    plant.settle(None)
    c = ControllerSide(w.controller_setup, 1e-3)

    def predictor(ratio: float) -> DeformationPredictor:
        return DeformationPredictor(
            w.mesh,
            s.object.stiffness,
            w.blade,
            s.object.fracture_strain,
            w.feat_embed,
            w.traj_embed,
            ratio=ratio,
            gravity=w.gravity_obj,
        )

    d = s.path.depth
    top = w.traj_embed.positions(w.mesh, w.mesh.node_rest)
    deep = embed_points(w.mesh, top - [0.0, 0.0, d])
    gap = np.linalg.norm(
        w.traj_embed.positions(w.mesh, plant.node_pos) - deep.positions(w.mesh, plant.node_pos), axis=1
    )
    truth = gap / d
    got = predictor(c.ratio_nominal).depth_scale(d)
    assert truth.max() < 0.995  # the sponge's top is compressed by its weight
    assert np.abs(got - truth).max() <= 0.01 * np.abs(1.0 - truth).max(), (got, truth)
    assert np.allclose(predictor(0.0).depth_scale(d), 1.0)


def test_predictor_budget_caps_each_update_and_catches_up():
    """planner.predictor_budget (issue #14): an update with the knife runs at most that many
    L-BFGS iterations, the knife-free sag converges regardless, and with the knife held still
    the capped predictor reaches the uncapped one's equilibrium within a few updates."""
    from viscut.geometry import make_T
    from viscut.controller.predict import DeformationPredictor
    from viscut.scenario import default_scenario
    from viscut.sim import build_world

    s = default_scenario()
    w = build_world(s)
    preds = {
        b: DeformationPredictor(
            w.mesh,
            s.object.stiffness,
            w.blade,
            10.0,
            w.feat_embed,
            w.traj_embed,
            ratio=1e-5,
            gravity=w.gravity_obj,
            budget=b,
        )
        for b in (0, 2)
    }
    its = {b: [] for b in preds}
    for b, pr in preds.items():
        orig = pr.obj.solver.solve

        def solve(*a, _orig=orig, _b=b, **k):
            r = _orig(*a, **k)
            its[_b].append(r.iterations)
            return r

        pr.obj.solver.solve = solve
        pr.obj.settle(None)
    assert its[2][-1] > 2 and preds[2].obj.node_pos == pytest.approx(preds[0].obj.node_pos, abs=1e-12)
    top = w.mesh.top_z
    poses = [make_T(np.eye(3), [0.0, 0.0013, top - d]) for d in np.linspace(0.0005, 0.003, 6)]
    for T in poses + [poses[-1]] * 12:  # pressing in, then held
        for b, pr in preds.items():
            pr.update(T, 0.0)
    assert max(its[2][1:]) <= 2 and max(its[0][1:]) > 2
    sink = top - preds[0].obj.node_pos[:, 2].min()
    assert sink > 1e-3  # the knife pressed the surface down
    np.testing.assert_allclose(preds[2].obj.node_pos, preds[0].obj.node_pos, atol=1e-3 * sink)
    # with cuts: the first solve of each update is capped, the re-solves after a cut are not
    pr = DeformationPredictor(
        w.mesh,
        s.object.stiffness,
        w.blade,
        0.05,
        w.feat_embed,
        w.traj_embed,
        ratio=1e-5,
        gravity=w.gravity_obj,
        budget=2,
    )
    pr.obj.settle(None)
    calls = []
    orig = pr.obj.solver.solve

    def counted(*a, **k):
        r = orig(*a, **k)
        calls.append(r.iterations)
        return r

    pr.obj.solver.solve = counted
    for d in np.linspace(0.001, 0.012, 12):
        n0, cuts0 = len(calls), len(pr.obj.cuts)
        pr.update(make_T(np.eye(3), [0.0, 0.0013, top - d]), 0.0)
        assert calls[n0] <= 2  # the update's first solve
        if len(pr.obj.cuts) > cuts0:
            assert len(calls) > n0 + 1  # a cut: solved again
    assert len(pr.obj.cuts) > 0 and max(calls) > 2


def test_backprojection_to_planes_inverts_the_projection():
    """``predict.backproject_to_plane`` (eq. 6-7 with the depth fixed by a plane z = const):
    projected points come back, with one plane for all or one per point."""
    from viscut.controller.predict import backproject_to_plane

    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    th = 0.3
    R = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    M = K @ np.hstack([R, [[0.01], [0.02], [0.6]]])
    X = np.column_stack([rng.uniform(-0.1, 0.1, (9, 2)), rng.uniform(0.0, 0.05, 9)])
    uv = project(M, X)[0]
    assert np.abs(backproject_to_plane(M, uv, X[:, 2]) - X).max() < 1e-12
    flat = X.copy()
    flat[:, 2] = 0.02
    assert np.abs(backproject_to_plane(M, project(M, flat)[0], 0.02) - flat).max() < 1e-12
    assert backproject_to_plane(M, np.zeros((0, 2)), 0.0).shape == (0, 3)


def test_min_jerk_stays_in_the_unit_interval():
    """Rounding near s = 1 gave 1 + 2e-16, which the approach's rotation interpolation refused
    (a run with a 1e-12 s calibration motion failed at its first plan)."""
    from viscut.controller.plan.trajectory import min_jerk

    s = np.concatenate([np.linspace(-0.5, 1.5, 20001), np.linspace(0.999, 1.0, 100001), [np.nextafter(1.0, 0.0)]])
    v = min_jerk(s)
    assert v.min() >= 0.0 and v.max() <= 1.0
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == 0.5
    assert np.all(np.diff(min_jerk(np.linspace(-0.5, 1.5, 20001))) >= 0.0)  # monotone


def test_eq10_regressor_is_the_weighted_reprojection_of_the_eq8_step():
    """e0 + W theta (eq. 10) equals z (p - y(P_hat)) for the one-step prediction
    P_hat = P(t-1) - theta1 S + theta2 g of eq. (8), projected by the camera module, for
    random theta; and P_hat is what the model's explicit step gives (eq. 1)."""
    M, samples, model, n_rest = one_step_plant(n_cut=5, noise_px=0.3, seed=9)
    rng = np.random.default_rng(9)
    g = np.array([0.0, 0.0, -9.81])
    for p, P_prev, S in samples[n_rest:]:
        e0, W = regressor(M, p, P_prev, S, g)
        for _ in range(3):
            th = THETA * rng.uniform(0.2, 3.0, 2)
            P_hat = P_prev - th[0] * S + th[1] * g
            y, z = project(M, P_hat)
            np.testing.assert_allclose(e0 + W @ th, (z[:, None] * (p - y)).ravel(), rtol=1e-10, atol=1e-12)
    # eq. (1)'s explicit step on the whole model: free nodes move by -theta1 S + theta2 g
    pos = model.node_rest + rng.normal(0, 1e-3, model.node_rest.shape)
    S_all = delta_sum(model, pos, weight=np.ones(model.n_springs))
    free = ~model.node_fixed
    step = explicit_step(replace(model, spring_stiffness=np.full(model.n_springs, model.k_nominal)), pos, THETA)
    np.testing.assert_allclose(step[free], (pos - THETA[0] * S_all + THETA[1] * g)[free], atol=1e-15)
    np.testing.assert_array_equal(step[~free], pos[~free])


def test_eq11_rls_equals_the_batch_least_squares():
    """RLS without forgetting (eq. 11's least-squares form) after N samples is the batch
    least-squares solution of all N regressions stacked, with its initial covariance as the
    prior (solved here by numpy's lstsq): to 1e-9 relative. The samples are the cut's, noisy
    (at rest the regression is nearly rank one, and the bounds clip theta, which no batch
    solution does); the start is 20 % off the truth, the prior's centre."""
    M, samples, model, n_rest = one_step_plant(n_cut=60, noise_px=0.05, seed=3)
    samples = samples[n_rest + 16 :]
    cfg = EstimatorConfig(
        "rls", theta0=tuple(1.2 * THETA), scale=(0.02, 2e-6), forgetting=1.0, rls_p0=1.0, max_degree=14
    )
    est = Estimator(cfg)
    g = np.array([0.0, 0.0, -9.81])
    A, b = [], []
    s = np.array(cfg.scale)
    for p, P_prev, S in samples:
        e0, W = regressor(M, p, P_prev, S, g)
        if not est._P_init and np.sum((W * s) ** 2) > 0:
            P0 = cfg.rls_p0 / (np.sum((W * s) ** 2) / 2.0)
        est.update(e0, W)
        A.append(W * s)
        b.append(-e0)
    A, b = np.vstack(A), np.concatenate(b)
    # prior phi ~ N(phi0, P0 I): rows sqrt(1 / P0) I with target sqrt(1 / P0) phi0
    A_aug = np.vstack([A, np.eye(2) / np.sqrt(P0)])
    b_aug = np.concatenate([b, 1.2 * THETA / s / np.sqrt(P0)])
    phi = np.linalg.lstsq(A_aug, b_aug, rcond=None)[0]
    assert est.clipped == 0
    np.testing.assert_allclose(est.theta, phi * s, rtol=1e-9)
    # and near the truth (achieved 0.14 % and 6 %: gravity's term is the weakly excited one)
    assert abs(est.theta[0] / THETA[0] - 1) < 0.01 and abs(est.theta[1] / THETA[1] - 1) < 0.2


def test_estimator_error_excitation_and_clip_count_in_closed_form():
    """error() is e0 + W theta (eq. 10); the excitation is the smallest singular value of the
    last ``window`` scaled regressors stacked; a NaN row is dropped even where the mask keeps
    it; the scaled gradient step (eq. 11 normalised) is theta - gamma s (Ws^T e) / (tr + 1e-3
    tr_max); each clipped update counts once."""
    M, samples, model, n_rest = one_step_plant(n_cut=20, noise_px=0.1, seed=2)
    g = np.array([0.0, 0.0, -9.81])
    s = np.array([0.02, 2e-6])
    cfg = EstimatorConfig("gradient", scale=tuple(s), gamma=0.7, window=4, max_degree=14)
    est = Estimator(cfg)
    Ws_all, tr_max = [], 0.0
    for p, P_prev, S in samples[n_rest:]:
        e0, W = regressor(M, p, P_prev, S, g)
        np.testing.assert_allclose(est.error(e0, W), e0 + W @ est.theta, rtol=1e-14)
        Ws = W * s
        tr = float(np.sum(Ws * Ws))
        tr_max = max(tr_max, tr)
        expect = est.theta - 0.7 / (cfg.B * (tr + 1e-3 * tr_max)) * cfg.B * s * (Ws.T @ (e0 + W @ est.theta))
        est.update(e0, W)
        np.testing.assert_allclose(est.theta, np.clip(expect, 0, [est.theta1_max, np.inf]), rtol=1e-12)
        Ws_all.append(Ws)
    last = np.concatenate(Ws_all[-4:])
    assert est.excitation == pytest.approx(np.linalg.svd(last, compute_uv=False)[-1], rel=1e-12)
    # NaN rows go whatever the mask says
    p, P_prev, S = samples[-1]
    e0, W = regressor(M, p, P_prev, S, g)
    e_nan = e0.copy()
    e_nan[:4] = np.nan
    a, b = Estimator(cfg), Estimator(cfg)
    a.update(e_nan, W, np.ones(len(p), bool))
    b.update(e0[4:], W[4:])
    np.testing.assert_array_equal(a.theta, b.theta)
    # the clip count: one per update that had to clip
    c = Estimator(EstimatorConfig("gradient", scale=(1.0, 1e-6), gamma=1.9, max_degree=14))
    for k in range(5):
        c.update(np.array([-10.0, 0.0]), np.eye(2))
        assert c.clipped == k + 1


def test_spline_clamps_or_extrapolates_outside_its_knots():
    """Outside the knots a clamped spline holds the end value with zero derivatives; an
    unclamped one continues the end segment's cubic (checked against scipy's Hermite cubic
    with the same end tangents); eval3_many gives eval3's values at every time."""
    t = np.array([0.0, 0.5, 1.5, 2.0])
    y = np.array([[0.0, 1.0], [1.0, -1.0], [0.5, 2.0], [2.0, 0.0]])
    cl, free = CardinalSpline(t, y, 0.3, clamp=True), CardinalSpline(t, y, 0.3, clamp=False)
    for tt in (-0.4, 2.3):
        v, d1, d2 = cl.eval3(tt)
        np.testing.assert_allclose(v, y[0] if tt < 0 else y[-1], atol=1e-15)
        assert np.all(d1 == 0) and np.all(d2 == 0)
    m = np.array([free(tt, 1) for tt in t]).reshape(4, 2)
    ref = CubicHermiteSpline(t, y, m, extrapolate=True)
    for tt in (-0.4, 2.3):
        np.testing.assert_allclose(free.eval3(tt)[0], ref(tt), rtol=1e-12)
        assert not np.allclose(free.eval3(tt)[0], cl.eval3(tt)[0])
    ts = np.array([-0.4, 0.0, 0.7, 2.0, 2.3])
    for sp in (cl, free):
        many = sp.eval3_many(ts)
        for k, tt in enumerate(ts):
            for j in range(3):
                np.testing.assert_allclose(many[j][k], sp.eval3(tt)[j], rtol=1e-13, atol=1e-13)


def test_phases_in_closed_form():
    """The phase at each time (calibrate before start, then approach, plunge, cut, withdraw,
    done at the boundaries' sums) and shifted, which moves only the start."""
    ph = Phases(1.0, 0.5, 2.0, 0.25, start=3.0)
    assert (ph.t_approach, ph.t_plunge, ph.t_cut, ph.t_end) == (4.0, 4.5, 6.5, 6.75)
    names = [ph.phase(t) for t in (2.999, 3.0, 3.999, 4.0, 4.499, 4.5, 6.499, 6.5, 6.749, 6.75, 9.0)]
    assert names == [
        "calibrate",
        "approach",
        "approach",
        "plunge",
        "plunge",
        "cut",
        "cut",
        "withdraw",
        "withdraw",
        "done",
        "done",
    ]
    sh = ph.shifted(5.0)
    assert (sh.start, sh.approach, sh.plunge, sh.cut, sh.withdraw, sh.clearance) == (5.0, 1.0, 0.5, 2.0, 0.25, 0.02)
    assert sh.t_end == 8.75 and sh.phase(4.9) == "calibrate"


def test_image_plan_follows_the_pose_plan_over_its_horizon():
    """After a replan at t, y_d (eq. 14-15) is the projection of the pose plan's knife markers
    (eq. 12-13) exactly at the knots (every knot_dt from t - 2 knot_dt, and the phase
    boundaries) and to 0.09 px between them, over [t, t + horizon]; past the horizon it holds
    the last knot; each replan counts once."""
    cam, T_wo, Xk, sig, pts, nrm, T0 = _straight_rig()
    ph = Phases(0.5, 0.5, 2.0, 0.5)
    depth = 0.01
    pl = Planner(cam.M(), T_wo, Xk, ph, depth, T0, knot_dt=0.04, horizon=1.0)
    pred = PathPrediction(sig, pts, nrm)
    pp = PosePlan(pred, ph, T0, depth)
    for k, t in enumerate((0.3, 0.9)):
        pl.replan(t, pred)
        assert pl.replans == k + 1
    t = 0.9
    knots = np.concatenate([t - 0.08 + 0.04 * np.arange(28), [ph.t_plunge]])
    knots = knots[(knots >= t) & (knots <= t + 1.0)]
    direct = pl.markers_images(pp.many(knots))
    got = np.array([pl(x)[0] for x in knots])
    np.testing.assert_allclose(got, direct, atol=1e-9)
    mid = np.linspace(t, t + 1.0, 101)
    err = np.abs(np.array([pl(x)[0] for x in mid]) - pl.markers_images(pp.many(mid))).max()
    assert err < 0.09, err  # achieved 0.030 px
    assert pl.plan(t + 1.5)[1].tolist() == [0.0] * 6  # clamped: no velocity past the horizon
