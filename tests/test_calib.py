"""Calibration: truth vs belief, the pose and camera estimators against known truth, and the
online mode end to end (issue #13)."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest

from viscut.controller.calib import CalibrationError, estimate_object_pose, pose_error
from viscut.controller.camera_arm import calibrate_camera_arm
from viscut.camera import intrinsic_matrix, project
from viscut.geometry import inv_T, look_at, make_T, rot_rpy
from viscut.scenario import apply_overrides, default_scenario
from viscut.controller.vision.markers import align_predictions

from conftest import SHORT, load, run_cli, sets, zigzag

K = intrinsic_matrix(600.0, 600.0, 319.5, 239.5)


def _T_cam_obj():
    T_wc = look_at([0.45, -0.42, 0.36], [0.45, 0.0, 0.06])
    T_wo = make_T(rot_rpy(0.0, 0.0, 0.1), [0.45, 0.0, 0.0])
    return inv_T(T_wc) @ T_wo


def test_object_pose_recovers_the_truth_with_noise():
    rng = np.random.default_rng(0)
    T = _T_cam_obj()
    P = zigzag()
    uv = project(K @ T[:3], P)[0]
    est = estimate_object_pose(K, P, uv)
    dp, dr = pose_error(est.T_cam_obj, T)
    assert dp < 1e-7 and dr < 1e-7 and est.rms_px < 1e-6
    # 60 frames of a static object with 0.3 px noise: the stacked estimate is near the truth, and
    # its error is within 3 of its own standard deviations
    frames = [uv + rng.normal(0, 0.3, uv.shape) for _ in range(60)]
    est = estimate_object_pose(K, np.tile(P, (60, 1)), np.vstack(frames), T_guess=T @ make_T(rot_rpy(0.05, 0, 0.05)))
    dp, dr = pose_error(est.T_cam_obj, T)
    assert dp < 3 * est.sd_position + 1e-4 and dp < 2e-3
    assert np.degrees(dr) < 0.3 and dr < 3 * est.sd_rotation + 1e-4
    assert 0.2 < est.rms_px < 0.4


def test_object_pose_refuses_degenerate_input():
    T = _T_cam_obj()
    P = zigzag()
    uv = project(K @ T[:3], P)[0]
    with pytest.raises(CalibrationError, match="need at least 4"):
        estimate_object_pose(K, P[:3], uv[:3])
    uv_missing = uv.copy()
    uv_missing[:4] = np.nan  # markers not seen
    with pytest.raises(CalibrationError, match="3 visible"):
        estimate_object_pose(K, P, uv_missing)
    line = P.copy()
    line[:, 1] = 1e-5 * np.arange(len(P))  # markers nearly on a line
    with pytest.raises(CalibrationError, match="collinear"):
        estimate_object_pose(K, line, project(K @ T[:3], line)[0])


@pytest.fixture(scope="module")
def arm_motion():
    """Knife-marker images over 90 random arm poses about the default start (true camera and mount)."""
    from viscut.sim import build_world

    s = default_scenario("exact")
    w = build_world(s)
    rng = np.random.default_rng(0)
    Tf, uv = [], []
    for _ in range(90):
        q = w.q0 + rng.normal(0, 1, 6) * np.array([0.06, 0.06, 0.06, 0.2, 0.2, 0.2])
        Tf.append(w.arm.flange_pose(q))
        uv.append(w.camera.project(w.arm.markers(q))[0] + rng.normal(0, 0.3, (3, 2)))
    return s, w, np.array(Tf), np.array(uv)


@pytest.mark.parametrize("preset", ["lab", "rough"])
def test_camera_and_mount_from_the_knife_markers(arm_motion, preset):
    from viscut.sim.belief import believed_calibration

    s, w, Tf, uv = arm_motion
    b = believed_calibration(
        w.truth, apply_overrides(s, {"calibration": default_scenario(preset).calibration.model_dump()}).calibration
    )
    est = calibrate_camera_arm(Tf, w.arm.markers_knife, uv, b.camera.K, b.T_flange_knife, (640, 480))
    dp, dr = pose_error(est.T_world_cam, w.camera.T_world_cam)
    assert dp < 1e-3 and np.degrees(dr) < 0.3, (dp, np.degrees(dr))
    assert abs(est.K[0, 0] / w.camera.K[0, 0] - 1) < 0.003
    mp, mr = pose_error(est.T_flange_knife, w.truth.T_flange_knife)
    assert mp < 0.5e-3 and np.degrees(mr) < 0.2
    assert 0.2 < est.rms_px < 0.4
    # without the mount in the fit, the mount error is blamed on the camera
    est2 = calibrate_camera_arm(
        Tf, w.arm.markers_knife, uv, b.camera.K, b.T_flange_knife, (640, 480), estimate_mount=False
    )
    assert pose_error(est2.T_world_cam, w.camera.T_world_cam)[0] > 2 * dp


def test_camera_calibration_estimates_a_lens_the_belief_does_not_know(arm_motion):
    """The fixture's poses seen through a lens (k1 -0.2, k2 0.05) that the belief takes for a
    pinhole: with the lens in the fit, k1 and k2 come out within 3 of their reported standard
    deviations and the camera within 3 of its own (1 mm and 0.3 deg); without it the residual is
    above the noise and the camera 3x farther off. The planner's predicted information
    gives the same k1 sd within 30 %. A pinhole's images keep the belief's lens (the
    likelihood-ratio test finds no lens)."""
    from viscut.camera import Camera
    from viscut.controller.plan.excitation import calibration_information, calibration_prior
    from viscut.sim.belief import believed_calibration

    s, w, Tf, _ = arm_motion
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    lens = Camera(w.camera.K, w.camera.T_world_cam, 640, 480, dist)
    rng = np.random.default_rng(0)  # the fixture's poses, drawn in its order
    qs = []
    for _ in range(90):
        qs.append(w.q0 + rng.normal(0, 1, 6) * np.array([0.06, 0.06, 0.06, 0.2, 0.2, 0.2]))
        rng.normal(0, 0.3, (3, 2))
    assert np.allclose([w.arm.flange_pose(q) for q in qs], Tf)
    uv = np.array([lens.distort(lens.project(w.arm.markers(q))[0]) + rng.normal(0, 0.3, (3, 2)) for q in qs])
    inside = np.array([lens.in_image(lens.project(w.arm.markers(q))[0]) for q in qs])
    uv[~inside] = np.nan  # the lens's information is largest at the border: only what the image shows
    b = believed_calibration(w.truth, s.calibration.model_copy(update=default_scenario("lab").calibration.__dict__))
    assert not b.camera.has_distortion
    args = (Tf, w.arm.markers_knife, uv, b.camera.K, b.T_flange_knife, (640, 480))
    est = calibrate_camera_arm(*args, lens_sd=(0.3, 0.3))
    dk = est.dist[:2] - dist[:2]
    assert abs(dk[0]) < 3 * est.sd["k1"] and abs(dk[1]) < 3 * est.sd["k2"], (dk, est.sd)
    assert est.sd["k1"] < 0.02 and np.all(est.dist[2:] == 0.0)
    dp, dr = pose_error(est.T_world_cam, w.camera.T_world_cam)
    assert dp < 3 * est.sd["position"] and dr < 3 * est.sd["rotation"], (dp, dr, est.sd)
    assert dp < 1e-3 and np.degrees(dr) < 0.3, (dp, np.degrees(dr))
    assert est.rms_px < 0.35
    pin = calibrate_camera_arm(*args)
    pp, pr = pose_error(pin.T_world_cam, w.camera.T_world_cam)
    assert pin.rms_px > 0.5 and pp > 3 * dp and pr > 3 * dr, (pin.rms_px, pp, pr)
    # a pinhole's images (the fixture's): the lens does not fit them significantly better, so
    # the belief's is kept and the camera is as good as without the lens in the fit
    none = calibrate_camera_arm(
        Tf, w.arm.markers_knife, arm_motion[3], b.camera.K, b.T_flange_knife, (640, 480), lens_sd=(0.3, 0.3)
    )
    assert np.all(none.dist == 0.0) and none.sd["k1"] == 0.0 and none.sd["k2"] == 0.0
    info, _ = calibration_information(w.controller_setup.arm, lens, qs, 0.3)
    C = np.linalg.inv(info + calibration_prior(lens_sd=(0.3, 0.3)))
    assert abs(np.sqrt(C[15, 15]) / est.sd["k1"] - 1) < 0.3, (np.sqrt(C[15, 15]), est.sd["k1"])


def test_camera_calibration_refuses_a_knife_that_does_not_move(arm_motion):
    _, w, Tf, uv = arm_motion
    still = np.repeat(Tf[:1], 30, axis=0)
    uv_still = np.repeat(uv[:1], 30, axis=0)
    with pytest.raises(CalibrationError, match="plane"):
        calibrate_camera_arm(still, w.arm.markers_knife, uv_still, K, w.truth.T_flange_knife, (640, 480))
    with pytest.raises(CalibrationError, match="need at least 9 in 3 frames"):
        calibrate_camera_arm(Tf[:2], w.arm.markers_knife, uv[:2], K, w.truth.T_flange_knife, (640, 480))
    one = uv.copy()
    one[:, 1:] = np.nan  # only marker 0 ever seen
    with pytest.raises(CalibrationError, match=r"knife marker\(s\) 1, 2 never seen"):
        calibrate_camera_arm(Tf, w.arm.markers_knife, one, K, w.truth.T_flange_knife, (640, 480))


def test_camera_calibration_uses_partial_frames(arm_motion):
    """Every marker seen enters the least squares: with one knife marker hidden in every frame
    the camera still calibrates from the other two and the encoders (0.3-0.95 mm and
    0.05-0.33 deg over the three choices; all three markers give 0.22 mm / 0.20 deg on this
    motion), within 3.5 of its own standard deviations, which say it knows less (the position
    sd 1.2-1.4x the full data's). With a third of the frames missing one marker each, the
    partial frames add to the full ones (a smaller position sd than the full frames alone)."""
    _, w, Tf, uv = arm_motion
    b = w.belief
    full = calibrate_camera_arm(Tf, w.arm.markers_knife, uv, b.camera.K, b.T_flange_knife, (640, 480))
    for hide in range(3):
        two = uv.copy()
        two[:, hide] = np.nan
        est = calibrate_camera_arm(Tf, w.arm.markers_knife, two, b.camera.K, b.T_flange_knife, (640, 480))
        dp, dr = pose_error(est.T_world_cam, w.camera.T_world_cam)
        assert dp < 2e-3 and np.degrees(dr) < 0.6, (hide, dp, np.degrees(dr))
        assert dp < 3.5 * est.sd["position"] and dr < 3.5 * est.sd["rotation"], (hide, dp, dr, est.sd)
        assert est.sd["position"] > full.sd["position"]
        assert est.n_points == 2 * len(Tf) and est.n_frames == len(Tf)
    mixed = uv.copy()
    rng = np.random.default_rng(5)
    drop = rng.random(len(Tf)) < 1 / 3
    mixed[drop, rng.integers(0, 3, int(drop.sum()))] = np.nan
    part = calibrate_camera_arm(Tf, w.arm.markers_knife, mixed, b.camera.K, b.T_flange_knife, (640, 480))
    only_full = calibrate_camera_arm(
        Tf[~drop], w.arm.markers_knife, uv[~drop], b.camera.K, b.T_flange_knife, (640, 480)
    )
    assert part.sd["position"] < only_full.sd["position"]


def test_align_predictions_undoes_a_rough_calibration():
    rng = np.random.default_rng(2)
    th = 0.06
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    for n in (3, 7):
        P = rng.uniform(150, 450, (n, 2)) if n == 3 else project(K @ _T_cam_obj()[:3], zigzag())[0]
        D = P @ R.T * 1.05 + [35.0, -28.0]
        perm = rng.permutation(n)
        A = align_predictions(P, D[perm])
        assert np.abs(A - D).max() < 1e-6


def test_align_predictions_with_markers_missing():
    """Two or one of three knife markers detected (one merged with another, or out of the
    image), predictions a rough calibration (a shift of tens of px and a small turn) away: the
    aligned predictions of the detected markers land on them. The shift of the centroids,
    which compared three predictions with two detections, put them 30 px off, and the tracker
    lost every knife marker for seconds (found with another camera pose)."""
    rng = np.random.default_rng(4)
    th = 0.02
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    for trial in range(30):
        P = rng.uniform(100, 540, (3, 2))
        if min(np.linalg.norm(P[i] - P[j]) for i in range(3) for j in range(i)) < 60:
            continue  # markers that far apart in the image, as the knife's are
        D = (P - P.mean(axis=0)) @ R.T + P.mean(axis=0) + rng.uniform(-35, 35, 2)
        keep = rng.permutation(3)[: int(rng.integers(1, 3))]
        A = align_predictions(P, D[keep][rng.permutation(len(keep))])
        assert np.abs(A[keep] - D[keep]).max() < 6.0, (trial, A[keep] - D[keep])


def test_similarity_closed_form_matches_umeyama_svd_and_alignment_picks_the_same_fit():
    """Issue #14: the 2D similarity's closed form equals Umeyama's SVD form (reflected and
    noisy point sets included), and the alignment's all-assignments search, now fitted at
    once, picks what fitting one assignment after another with the SVD picked."""
    from itertools import permutations

    from tests._references import _similarity_svd
    from viscut.controller.vision.markers import _plausible, _similarity

    rng = np.random.default_rng(5)
    for k in range(300):
        n = int(rng.integers(2, 8))
        src = rng.normal(size=(n, 2)) * 100
        th, sc = rng.uniform(-np.pi, np.pi), rng.uniform(0.5, 2.0)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        dst = src @ (sc * R).T + rng.normal(size=2) * 50 + rng.normal(size=(n, 2)) * rng.uniform(0, 30)
        if k % 4 == 0:
            dst[:, 1] *= -1.0  # a reflection: the nearest proper rotation
        (A1, r1), (A2, r2) = _similarity(src, dst), _similarity_svd(src, dst)
        assert np.abs(A1 - A2).max() <= 1e-9 * (1 + np.abs(A2).max()) and abs(r1 - r2) <= 1e-9 * (1 + r2)

    def reference(P, D):  # the loop the alignment had, with the SVD form
        best = None
        for cols in permutations(range(len(D)), len(P)):
            A, rms = _similarity_svd(P, D[list(cols)])
            if _plausible(A) and (best is None or rms < best[1]):
                best = (A, rms)
        return None if best is None else P @ best[0][:, :2].T + best[0][:, 2]

    th = 0.1
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    for trial in range(40):
        P = rng.uniform(150, 450, (3, 2))
        D = P @ R.T * rng.uniform(0.9, 1.1) + rng.normal(0, 20, 2) + rng.normal(0, 2.0, (3, 2))
        D = np.vstack([D, rng.uniform(100, 500, (int(rng.integers(0, 3)), 2))])  # and stray blobs
        D = D[rng.permutation(len(D))]
        ref = reference(P, D)
        if ref is not None:
            assert np.abs(align_predictions(P, D) - ref).max() < 1e-9


def test_controller_side_gets_only_the_belief():
    """The plant renders with the truth; the controller's setup is the belief and holds no
    reference to the scenario or the truth."""
    from viscut.sim import build_world, make_plant_object, scene_view
    from viscut.controller.side import ControllerSide
    from viscut.scenario import Scenario
    from viscut.controller.vision.markers import detect
    from viscut.plant.render import render

    s = apply_overrides(default_scenario("exact"), {"calibration": {"camera_xyz": [0.01, 0.0, 0.0], "focal": 0.03}})
    w = build_world(s)
    setup = w.controller_setup
    assert np.allclose(setup.camera.K[0, 0], 1.03 * w.camera.K[0, 0])
    assert np.allclose(setup.camera.T_world_cam[:3, 3] - w.camera.T_world_cam[:3, 3], [0.01, 0, 0])
    # the plant's image shows the markers where the true camera projects them
    obj = make_plant_object(w, np.random.default_rng(0))
    obj.settle(None)
    img = render(w.camera, scene_view(w, obj.node_pos, w.arm.knife_pose(w.q0)), noise_sigma=0.0)
    green = detect(img).points("green")
    truth = w.camera.project(w.arm.markers(w.q0))[0]
    belief = setup.camera.project(setup.arm.markers(w.q0))[0]
    d_truth = np.linalg.norm(green[:, None] - truth[None], axis=2).min(axis=0)
    d_belief = np.linalg.norm(green[:, None] - belief[None], axis=2).min(axis=0)
    assert d_truth.max() < 0.5 and d_belief.min() > 5.0
    # nothing the controller holds is the scenario, the world or the truth
    ctrl = ControllerSide(setup, 1e-3)
    forbidden = [w, s, w.truth, w.camera, w.arm, w.truth.T_world_obj, w.truth.T_flange_knife]
    seen = set()

    def walk(x, depth=0):
        if id(x) in seen or depth > 4:
            return
        seen.add(id(x))
        assert not any(x is f for f in forbidden), type(x)
        assert not isinstance(x, Scenario)
        for v in vars(x).values() if hasattr(x, "__dict__") else (x if isinstance(x, (list, tuple)) else ()):
            walk(v, depth + 1)

    walk(ctrl)


@pytest.fixture(scope="module")
def lab_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("lab")
    out = {}
    for mode in ("online", "given"):
        # the material believed as it is: these runs are about the calibration errors
        r = run_cli(
            "run",
            "--out",
            str(d / mode),
            "--no-video",
            *sets([f"calibration.mode='{mode}'", "calibration.stiffness=0.0", "calibration.density=0.0"]),
        )
        assert r.returncode == 0, r.stderr
        out[mode] = load(d / mode)
    return out


@pytest.mark.slow
@pytest.mark.long
def test_lab_errors_online_meets_a_bound_given_fails(lab_runs):
    on, given = lab_runs["online"], lab_runs["given"]
    print({k: (m["cut"]["depth_error_mm"], m["cut"]["path_deviation_mm"]) for k, m in lab_runs.items()})
    assert on["status"] == "completed" and given["status"] == "completed"
    # achieved (seeds 0, 1): online 0.09-0.12 / 0.14-0.15 mm, camera 0.28 mm / 0.0067-0.0085 deg /
    # -0.05 % focal; given 2.7 / 4.5 mm. Bounds 3x the online figures
    assert on["cut"]["depth_error_mm"]["rms"] <= 0.35 and on["cut"]["path_deviation_mm"]["rms"] <= 0.45
    assert given["cut"]["depth_error_mm"]["rms"] > 1.0 or given["cut"]["path_deviation_mm"]["rms"] > 1.0
    c = on["calibration"]
    assert c["mode"] == "online" and c["excitation_s"] > 0  # the lab belief reprojects several px off
    assert c["camera_position_mm"] < 0.85 and c["camera_rotation_deg"] < 0.025 and abs(c["focal_pct"]) < 0.15
    assert given["calibration"]["camera_position_mm"] == pytest.approx(1.99, abs=0.01)  # the lab belief
    # the predictor follows the feature markers from the frame the camera is calibrated on: the
    # object's pose is re-estimated in the new camera at once (left standing for a few frames,
    # the believed pose gave 0.26 mm RMS here; 0.15 mm with it)
    assert on["estimate"]["feature_prediction_error_mm"]["rms"] <= 0.2


@pytest.mark.slow
@pytest.mark.long
def test_a_lens_the_belief_does_not_know_is_estimated_online_and_by_calibrate(tmp_path):
    """A webcam's lens (k1 -0.2, k2 0.05) the belief takes for a pinhole: the online mode
    estimates it during the calibration motion and cuts as without a lens (achieved on this
    short path: k1 off by 0.0002, the lens's worst undistortion error 0.5 px, 0.09 / 0.16 mm);
    with the lens kept at the belief the calibration is 20 px off at the image's edge and the
    same run's path 2.3x as far off (0.37 mm). ``viscut calibrate`` on
    the run's recording writes the lens into the fragment."""
    lens = ["camera.distortion=[-0.2, 0.05, 0.0, 0.0, 0.0]", "calibration.distortion=[0.2, -0.05, 0.0, 0.0, 0.0]"]
    rec = tmp_path / "rec"
    r = run_cli("run", "--out", str(tmp_path / "on"), "--no-video", "--record", str(rec), *sets(lens))
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "on")
    c = m["calibration"]
    print(m["cut"]["depth_error_mm"], m["cut"]["path_deviation_mm"], c)
    assert m["status"] == "completed" and c["motions"] >= 1
    assert abs(c["lens_k1_error"]) < 0.01 and abs(c["lens_k2_error"]) < 0.03 and c["lens_px"] < 1.0
    assert c["camera_position_mm"] < 0.5 and c["camera_rotation_deg"] < 0.06
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.3 and m["cut"]["path_deviation_mm"]["rms"] <= 0.45
    r = run_cli("run", "--out", str(tmp_path / "off"), "--no-video", *sets(lens + ["calibration.lens_sd=[0, 0]"]))
    off = load(tmp_path / "off")
    assert off["calibration"]["lens_px"] > 20.0
    assert off["cut"]["path_deviation_mm"]["rms"] > 2 * m["cut"]["path_deviation_mm"]["rms"]
    r = run_cli("calibrate", str(rec), "--out", str(tmp_path / "calib.toml"))
    assert r.returncode == 0, r.stderr
    assert "lens: k1 = " in r.stdout
    k1, k2 = tomllib.loads((tmp_path / "calib.toml").read_text())["belief"]["camera"]["distortion"][:2]
    assert abs(k1 + 0.2) < 0.01 and abs(k2 - 0.05) < 0.03, (k1, k2)


@pytest.mark.slow
def test_a_camera_that_never_sees_one_knife_marker_calibrates_and_cuts():
    """The low camera above (0.48 m away, 0.23 m high), 0.3 px of marker noise, lab errors: one
    knife marker stays out of its view for the whole calibration motion, which calibrates from
    the other two with the encoders, and the cut stays within 0.3 mm in depth and 0.3 mm off
    the path (achieved on this short path: 0.21 / 0.15 mm, 0.20 mm shallow on average, camera
    0.6 mm / 0.25 deg after a 7.5 s motion; with the depth held under the deformed surface,
    0.12 / 0.21 mm: the top's compression had offset the shallow bias)."""
    from viscut.report import metrics
    from viscut.scenario import parse_set
    from viscut.sim import simulate

    s = apply_overrides(
        default_scenario(),
        {
            "camera": {
                "look_at": [0.468, -0.016, 0.033],
                "orbit": {"distance": 0.484, "azimuth": -0.122, "height": 0.225},
            },
            "noise": {"pixel_sigma": 0.3},
            **parse_set(SHORT),
        },
    )
    rec = simulate(s, frame_path="inline")
    m = metrics(rec)
    print(m["status"], m["cut"], m["calibration"])
    assert m["status"] == "completed"
    seen = np.isfinite(np.array(rec.controller.calib.frames_uv)).all(axis=2)  # (frames, 3)
    assert seen.shape[0] > 100 and int(np.count_nonzero(seen.any(axis=0))) == 2
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.3 and m["cut"]["path_deviation_mm"]["rms"] <= 0.3


@pytest.mark.slow
def test_a_far_low_camera_turns_to_the_small_marker_detector_and_cuts():
    """A camera 0.56 m away and 0.19 m high, 67 deg to the side, 0.3 px of marker noise, lab
    errors: the feature discs image about 1 px across, which the default detector's opening
    erases, so it cannot measure the object's pose at rest; the run turns to the detector made
    for small markers, measures the pose within 0.3 px and cuts within 0.2 mm in depth and
    0.45 mm off the path (achieved 0.14 px and 0.12 / 0.34 mm on this path; with the default
    detector alone the run stops before the approach with "object pose not measured")."""
    from viscut.report import metrics
    from viscut.scenario import parse_set
    from viscut.sim import simulate

    s = apply_overrides(
        default_scenario(),
        {
            "camera": {
                "look_at": [0.454, -0.030, 0.076],
                "orbit": {"distance": 0.559, "azimuth": 1.178, "height": 0.194},
            },
            "noise": {"pixel_sigma": 0.3},
            **parse_set(SHORT),
        },
    )
    m = metrics(simulate(s, frame_path="inline"))
    print(m["status"], m["cut"], m["vision"], m["calibration"])
    assert m["status"] == "completed"
    assert m["vision"]["small_marker_detector"] is True
    assert m["calibration"]["object_reprojection_px"] <= 0.3
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.2 and m["cut"]["path_deviation_mm"]["rms"] <= 0.45


@pytest.mark.slow
@pytest.mark.long
def test_rough_start_calibrates_then_cuts_and_calibrate_round_trip(tmp_path):
    rec = tmp_path / "rec"
    r = run_cli("run", "--out", str(tmp_path / "r"), "--no-video", "--preset", "rough", "--record", str(rec), *sets())
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "r")
    assert m["status"] == "completed"
    assert m["calibration"]["initial_reprojection_px"] > 10.0  # the belief misses by tens of px
    # achieved 0.11 / 0.17 mm, about what the lab belief's run does (the rough start costs nothing)
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.35 and m["cut"]["path_deviation_mm"]["rms"] <= 0.5
    # the recording holds raw frames and joints; viscut calibrate finds the true camera from it
    assert (rec / "frames.csv").is_file() and (rec / "frames" / "000000.png").is_file()
    r = run_cli("calibrate", str(rec), "--out", str(tmp_path / "calib.toml"))
    assert r.returncode == 0, r.stderr
    assert "reprojection error" in r.stdout
    text = (tmp_path / "calib.toml").read_text()
    frag = tomllib.loads(text)
    truth = default_scenario()
    cam, tc = frag["belief"]["camera"], truth.camera
    T_est = look_at(cam["position"], cam["look_at"], cam["up"])
    T_true = look_at(tc.position, tc.look_at, tc.up)
    dp, dr = pose_error(T_est, T_true)
    mount, tm = frag["belief"]["knife"]["mount"], truth.knife.mount
    mp, mr = pose_error(make_T(rot_rpy(*mount["rpy"]), mount["xyz"]), make_T(rot_rpy(*tm.rpy), tm.xyz))
    df = abs(cam["fx"] / tc.fx - 1)
    # achieved: camera 0.22 mm / 0.0064 deg, focal 0.033 %, mount 0.029 mm / 0.0029 deg; bounds ~3x
    assert dp < 0.75e-3 and np.degrees(dr) < 0.03, (dp, np.degrees(dr))
    assert df < 0.0015 and cam["fy"] == cam["fx"]
    assert abs(cam["cx"] - tc.cx) < 1.0 and abs(cam["cy"] - tc.cy) < 1.0
    assert np.all(np.abs(cam["distortion"][:2]) < 0.02) and cam["distortion"][2:] == [0.0, 0.0, 0.0]  # no lens
    assert mp < 0.15e-3 and np.degrees(mr) < 0.015, (mp, np.degrees(mr))
    # and within 3 of the standard deviations the file states
    sd = dict(re.findall(r"(position|focal|knife mount) ([0-9.]+)", text))
    assert dp * 1e3 < 3 * float(sd["position"]) and df * 100 < 3 * float(sd["focal"])
    assert mp * 1e3 < 3 * float(sd["knife mount"])
    # the fragment merges over a scenario
    r = run_cli(
        "scenario", "show", "--scenario", str(rec / "scenario.toml"), "--scenario", str(tmp_path / "calib.toml")
    )
    assert r.returncode == 0, r.stderr
    assert f"fx = {cam['fx']}" in r.stdout
    # and the controller believes it: merged over the rough scenario (camera 2 cm and 3 deg
    # off, focal 5 %, object 1 cm and 5 deg off), a run given the calibration cuts as a
    # calibrated one (the rough belief given as it is cuts centimetres off)
    assert "object: at" in r.stdout or frag["belief"].get("object") is not None
    args = ["--preset", "rough", "--scenario", str(tmp_path / "calib.toml"), *sets(['calibration.mode="given"'])]
    r = run_cli("run", "--out", str(tmp_path / "given"), "--no-video", *args)
    assert r.returncode == 0, r.stderr
    g = load(tmp_path / "given")
    print(g["cut"], g["calibration"])
    assert g["calibration"]["mode"] == "given"
    assert g["cut"]["depth_error_mm"]["rms"] <= 0.2 and g["cut"]["path_deviation_mm"]["rms"] <= 0.35


def test_unconverged_calibration_stops_before_the_cut(tmp_path):
    r = run_cli(
        "run",
        "--out",
        str(tmp_path / "u"),
        "--no-video",
        "--duration",
        "12.0",
        *sets(["calibration.max_position_sd=1e-6"]),
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr
    m = load(tmp_path / "u")
    assert m["status"].startswith("stopped: calibration did not converge")
    assert "reprojection" in m["status"] and "mm" in m["status"]
    # the limit that was not met is named by its field, with its value
    assert "position sd" in m["status"] and "above calibration.max_position_sd (1e-06)" in m["status"]
    assert "max_rotation_sd" not in m["status"] and "max_reprojection_px" not in m["status"]
    # the limit cannot be met: the motion was planned as long as allowed (8 s) before giving up
    assert 7.0 <= m["calibration"]["excitation_s"] <= 8.0 and m["calibration"]["motions"] == 1
    assert m["cut"]["length_mm"] == 0.0  # it did not cut blind


def test_calibrate_refuses_a_bad_recording(tmp_path):
    r = run_cli("calibrate", str(tmp_path), "--out", str(tmp_path / "c.toml"))
    assert r.returncode == 2 and "frames.csv" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "edit, why",
    [
        (lambda rows: rows[2].__setitem__(3, "nan"), "line 3: t and the joint values must be finite numbers"),
        (lambda rows: rows[0].__setitem__(8, "qx"), "header must be frame,t,file,q1,...,qn"),
        (lambda rows: rows[2].__setitem__(2, "/etc/passwd"), "a frame's file must be inside the recording folder"),
        (lambda rows: rows[2].__setitem__(2, "../x.png"), "a frame's file must be inside the recording folder"),
    ],
)
def test_calibrate_refuses_a_recording_with_a_bad_row(tmp_path, edit, why):
    """A NaN joint value was read and used, a wrong header accepted, and a frame file could be
    any path on the machine (found by corrupting a recording)."""
    import csv

    rec = tmp_path / "rec"
    (rec / "frames").mkdir(parents=True)
    rows = [["frame", "t", "file", "q1", "q2", "q3", "q4", "q5", "q6"]]
    for i in range(3):
        rows.append([str(i), f"{0.033 * i:.3f}", f"frames/{i:06d}.png"] + ["0.1"] * 6)
    edit(rows)
    with open(rec / "frames.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    r = run_cli("calibrate", str(rec), "--out", str(tmp_path / "c.toml"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert why in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_excitation_motion_is_smooth_visible_and_above_the_object():
    from viscut.controller.plan.excitation import ExcitationPlan
    from viscut.sim import build_world

    w = build_world(default_scenario())
    c = w.controller_setup
    ex = ExcitationPlan(c.arm, w.q0, 0.5, 4.5, camera=c.camera)
    assert len(ex.q) == 8  # every pose reached: start, six offsets, back
    ts = np.arange(0.5, 5.0, 1e-3)
    qs = np.array([ex(t)[0] for t in ts])
    qd = np.array([ex(t)[1] for t in ts])
    assert np.allclose(qs[0], w.q0) and np.allclose(qs[-1], w.q0)
    # velocity is the derivative of position (finite differences), and stays under the URDF limits
    assert np.allclose(np.gradient(qs, ts, axis=0)[5:-5], qd[5:-5], atol=2e-3)
    assert np.abs(qd).max(axis=0).max() < 0.8 * c.arm.qd_limit.min() and ex.peak_velocity_ratio < 0.8
    spread = []
    for q in qs[::50]:
        uv = w.camera.project(w.arm.markers(q))[0]  # the true camera sees every marker
        assert np.all(w.camera.in_image(uv, 10.0))
        corners = w.blade.corners() @ w.arm.knife_pose(q)[:3, :3].T + w.arm.knife_pose(q)[:3, 3]
        # the blade stays well clear of the object's top (0.04 m; it starts 5 cm above it)
        assert corners[:, 2].min() > 0.04 + 0.03
        spread.append(w.arm.markers(q).mean(axis=0))
    spread = np.ptp(np.array(spread), axis=0)
    assert spread.max() > 0.08  # centimetres of motion, not a wiggle


def test_excitation_recentres_when_the_markers_start_near_the_border():
    """Camera on the other side: the markers start 16 px from the top of the image, where the
    moves (which go up) would leave the view; the motion first brings them towards the centre."""
    from viscut.controller.plan.excitation import ExcitationPlan
    from viscut.sim import build_world

    s = apply_overrides(default_scenario(), {"camera": {"position": [0.45, 0.42, 0.36]}})
    w = build_world(s)
    c = w.controller_setup
    assert w.camera.project(w.arm.markers(w.q0))[0][:, 1].min() < 40.0
    ex = ExcitationPlan(c.arm, w.q0, 0.0, 4.5, camera=c.camera)
    assert ex.full_offsets == 6 and len(ex.q) == 9  # start, the re-centred pose, six offsets, back
    assert ex.peak_velocity_ratio < 0.8
    for t in np.arange(0.0, 4.5, 0.05):
        assert np.all(w.camera.in_image(w.camera.project(w.arm.markers(ex(t)[0]))[0], 5.0))


def test_predicted_covariance_matches_the_calibrations(arm_motion):
    """The planner's predicted sd (the Fisher information of the poses at the believed
    calibration) agrees with what the calibration reports on those poses: position and
    rotation within 30 % (0.84 vs 0.71 mm, 0.0019 vs 0.0016 rad here; the planner also keeps
    weak priors and drops points at the image border)."""
    from viscut.controller.plan.excitation import calibration_information, calibration_prior, predicted_sd

    s, w, Tf, uv = arm_motion
    rng = np.random.default_rng(0)  # the fixture's poses, drawn in its order
    qs = []
    for _ in range(90):
        qs.append(w.q0 + rng.normal(0, 1, 6) * np.array([0.06, 0.06, 0.06, 0.2, 0.2, 0.2]))
        rng.normal(0, 0.3, (3, 2))
    b = w.belief
    est = calibrate_camera_arm(Tf, w.arm.markers_knife, uv, b.camera.K, b.T_flange_knife, (640, 480))
    info, n = calibration_information(w.controller_setup.arm, w.controller_setup.camera, qs, 0.3)
    pos, rot = predicted_sd(info + calibration_prior(), w.camera)
    assert n > 200
    assert abs(pos / est.sd["position"] - 1) < 0.3 and abs(rot / est.sd["rotation"] - 1) < 0.3, (pos, rot, est.sd)


def test_calibration_information_adds_over_configurations(arm_motion):
    """Fisher information is additive: the information of a motion is the sum of its
    configurations' (each with the markers it shows), with the observation counts likewise."""
    from viscut.controller.plan.excitation import calibration_information

    s, w, Tf, uv = arm_motion
    rng = np.random.default_rng(3)
    qs = w.q0 + rng.normal(0, 1, (12, 6)) * np.array([0.1, 0.1, 0.1, 0.4, 0.4, 0.4])
    cs = w.controller_setup
    info, n = calibration_information(cs.arm, cs.camera, qs, 0.3, margin_px=5.0)
    parts = [calibration_information(cs.arm, cs.camera, [q], 0.3, margin_px=5.0) for q in qs]
    assert 0 < sum(p[1] for p in parts) == n < 3 * len(qs)  # some markers left the image
    assert np.allclose(info, sum(p[0] for p in parts), rtol=1e-12, atol=1e-9 * np.abs(info).max())
    assert calibration_information(cs.arm, cs.camera, np.empty((0, 6)), 0.3)[1] == 0


def test_excitation_is_planned_for_a_camera_that_sees_two_markers():
    """A low camera in front (0.48 m away, 0.23 m high) that shows only two of the knife's
    markers at the start: the designed poses (all three markers in view) do not fit, so poses
    are added by their information until the predicted covariance is within the limits; the
    motion stays within 8 s and the joints' speed limits, every segment keeps the markers its
    ends show inside the image (true camera) and the knife 2 cm above the object's top."""
    from viscut.controller.plan.excitation import ExcitationPlan
    from viscut.sim import build_world

    s = apply_overrides(
        default_scenario(),
        {
            "camera": {
                "look_at": [0.468, -0.016, 0.033],
                "orbit": {"distance": 0.484, "azimuth": -0.122, "height": 0.225},
            }
        },
    )
    w = build_world(s)
    c = w.controller_setup
    uv0 = w.camera.project(w.arm.markers(w.q0))[0]
    assert (~w.camera.in_image(uv0)).sum() == 1  # one marker outside the view at the start
    ex = ExcitationPlan(c.arm, w.q0, 0.0, 4.5, camera=c.camera, sd_limit=(0.003, 0.005), floor_z=0.06)
    assert ex.added_poses >= 3 and ex.full_offsets == 0
    assert ex.predicted_sd[0] < 0.003 and ex.predicted_sd[1] < 0.005
    assert ex.t_end <= 8.0 and ex.peak_velocity_ratio < 0.8
    for a, b in zip(ex.q[:-1], ex.q[1:]):
        ends = w.camera.in_image(w.camera.project(w.arm.markers(a))[0]) & w.camera.in_image(
            w.camera.project(w.arm.markers(b))[0]
        )
        for u in np.linspace(0, 1, 21):
            qq = a + u * (b - a)
            assert np.all(w.camera.in_image(w.camera.project(w.arm.markers(qq))[0])[ends])
            assert w.arm.knife_pose(qq)[2, 3] > 0.06 - 1e-9


def test_predicted_table_sd_matches_cameras_drawn_from_the_covariance(arm_motion):
    """The planner's sd of the object's place on the table (a camera error slides a point
    whose image and height are measured along the table) against 800 cameras drawn from the
    same covariance, each point found again through OpenCV's undistortion and the ray's
    intersection with its horizontal plane: within 10 % (0.368 vs 0.373 mm here)."""
    import cv2
    from scipy.spatial.transform import Rotation

    from viscut.controller.plan.excitation import (
        _CAMERA_PARAMS,
        calibration_information,
        calibration_prior,
        predicted_table_sd,
        table_sensitivity,
    )
    from viscut.sim import build_world

    s = apply_overrides(default_scenario(), {"camera": {"distortion": [-0.1, 0.02, 0.0, 0.0, 0.0]}})
    w = build_world(s)
    cam = w.controller_setup.camera
    rng = np.random.default_rng(0)
    qs = [w.q0 + rng.normal(0, 1, 6) * np.array([0.06, 0.06, 0.06, 0.2, 0.2, 0.2]) for _ in range(60)]
    info = calibration_information(w.controller_setup.arm, cam, qs, 0.3)[0] + calibration_prior(lens_sd=(0.3, 0.3))
    cs = w.controller_setup
    X = cs.feat_rest @ cs.T_world_obj[:3, :3].T + cs.T_world_obj[:3, 3]
    predicted = predicted_table_sd(info, table_sensitivity(cam, X))
    u0 = cam.project(X)[0]
    C = np.linalg.inv(info)[np.ix_(_CAMERA_PARAMS, _CAMERA_PARAMS)]
    K, T = cam.K, cam.T_cam_world
    moved = []
    for d in rng.multivariate_normal(np.zeros(len(_CAMERA_PARAMS)), C, 800):
        f = K[0, 0] + d[0]
        K2 = np.array([[f, 0, K[0, 2] + d[1]], [0, f * K[1, 1] / K[0, 0], K[1, 2] + d[2]], [0, 0, 1]])
        R = Rotation.from_rotvec(d[3:6]).as_matrix() @ T[:3, :3]
        t = T[:3, 3] + d[6:9]
        dist = np.asarray(cam.dist, float) + np.array([d[9], d[10], 0, 0, 0])
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xn = cv2.undistortPoints(u0.reshape(-1, 1, 2), K2, dist, criteria=crit).reshape(-1, 2)
        rays = np.column_stack([xn, np.ones(len(xn))]) @ R  # world directions
        centre = -R.T @ t
        lam = (X[:, 2] - centre[2]) / rays[:, 2]
        moved.append(centre + lam[:, None] * rays - X)
    moved = np.array(moved)[:, :, :2]  # (draws, points, xy); z is on the plane
    drawn = max(np.sqrt(np.linalg.eigvalsh(np.cov(moved[:, k].T)).max()) for k in range(len(X)))
    assert np.abs(moved).max() < 0.01  # millimetres, not a diverged undistortion
    assert abs(predicted / drawn - 1) < 0.1, (predicted, drawn)


def test_excitation_adds_poses_for_the_objects_place_on_a_low_camera():
    """A camera 0.58 m away and 0.22 m high, 43 deg to the side: the designed poses meet the
    camera's covariance limits, but a rotation of the camera within them slides the object
    0.5 mm along the table (the knife markers ride 9-14 cm above the blade). Given the
    object's feature markers the planner adds poses until that sd is within ``TABLE_SD``
    (0.58 -> 0.17 mm here, 1 -> 5 poses added), still within 8 s, the joints' limits and the camera's view."""
    from viscut.controller.plan.excitation import ExcitationPlan, calibration_prior, predicted_table_sd
    from viscut.controller.plan.excitation import calibration_information, table_sensitivity
    from viscut.sim import build_world

    s = apply_overrides(
        default_scenario(),
        {
            "camera": {
                "look_at": [0.4757, 0.00314, 0.04083],
                "orbit": {"distance": 0.577, "azimuth": -0.751, "height": 0.222},
            }
        },
    )
    w = build_world(s)
    cs = w.controller_setup
    X = cs.feat_rest @ cs.T_world_obj[:3, :3].T + cs.T_world_obj[:3, 3]
    kw = dict(camera=cs.camera, sd_limit=(0.003, 0.005), floor_z=float(X[:, 2].max()) + 0.02)
    sens = table_sensitivity(cs.camera, X)
    prior = calibration_prior(f=float(cs.camera.K[0, 0]))

    def table_sd(ex):
        ts = np.arange(0.0, ex.t_end - 0.3, 1 / 30)
        info = calibration_information(cs.arm, cs.camera, [ex(t)[0] for t in ts], 0.3, margin_px=5.0)[0]
        return predicted_table_sd(prior + info, sens)

    plain = ExcitationPlan(cs.arm, w.q0, 0.0, 4.5, **kw)
    placed = ExcitationPlan(cs.arm, w.q0, 0.0, 4.5, table_points=X, **kw)
    before, after = table_sd(plain), table_sd(placed)
    assert before > 2 * ExcitationPlan.TABLE_SD
    assert placed.added_poses > plain.added_poses and after <= 1.05 * ExcitationPlan.TABLE_SD, (before, after)
    assert placed.t_end <= 8.0 and placed.peak_velocity_ratio < 0.8
    for t in np.arange(0.0, placed.t_end, 0.05):
        q = placed(t)[0]
        assert (w.camera.in_image(w.camera.project(w.arm.markers(q))[0])).sum() >= 2
        assert w.arm.knife_pose(q)[2, 3] > kw["floor_z"] - 1e-9
