"""The closed loop end to end on a short scenario: metrics, determinism, run folder, ablation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import load, run_cli, sets

# the fixture's run writes a video, for which ``auto`` keeps the frames inline: its frames go
# through the worker here where that can run, so that the same-seed test compares the two
WORKER = ["--frame-path", "worker"] if "fork" in __import__("multiprocessing").get_all_start_methods() else []


# the tests of the fixture's run go to one pytest-xdist worker (``--dist loadgroup``), which
# then makes the run once
SHARES_RUN = pytest.mark.xdist_group("short_run")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    r = run_cli("run", "--out", str(d / "a"), *WORKER, *sets())
    assert r.returncode == 0, r.stderr
    return d, r


@pytest.mark.slow
@SHARES_RUN
def test_short_run_meets_the_targets(short_run):
    d, r = short_run
    m = load(d / "a")
    print(json.dumps(m, indent=1))
    # achieved over seeds 0-3: image 0.023-0.027 px, depth 0.097-0.132 mm, path 0.16-0.20 mm
    # RMS, 40.6-40.7 mm cut; the bounds are 3x the worst seed
    assert m["status"] == "completed"
    assert m["image_error_px"]["rms_last_2s"] <= 0.08
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.4
    assert m["cut"]["path_deviation_mm"]["rms"] <= 0.6
    assert 39.0 < m["cut"]["length_mm"] < 42.0  # the 40 mm path was cut, no more
    assert m["run"]["cut_short"] is None and m["run"]["phase_reached"] == "withdraw" and m["run"]["cut_made"]
    from viscut.report import METRICS, flatten

    assert set(flatten(m)) <= set(METRICS), set(flatten(m)) - set(METRICS)  # every key documented
    assert m["vision"]["identity_swaps"] == 0
    assert "realtime factor" in r.stdout and "metrics.json" in r.stdout  # the summary


@pytest.mark.slow
@SHARES_RUN
def test_same_seed_same_metrics(short_run, tmp_path):
    # the fixture's run had its frames in the worker process (where fork exists), this one
    # inline, without video: the same metrics
    d, _ = short_run
    r = run_cli("run", "--out", str(tmp_path / "b"), "--no-video", "--frame-path", "inline", *sets())
    assert r.returncode == 0, r.stderr
    a, b = load(d / "a"), load(tmp_path / "b")
    print("frame paths:", a["timing"]["frame_path"], b["timing"]["frame_path"])
    assert b["timing"]["frame_path"] == "inline"
    a.pop("timing"), b.pop("timing")
    assert a == b


@pytest.mark.slow
def test_noise_and_dropouts(tmp_path):
    """0.5 px marker noise and 5 % dropouts. Achieved over seeds 3-6: depth 0.06-0.25 mm, path
    0.14-0.23 mm RMS (seed 3: 0.25 / 0.17); the bounds are 2x seed 3's and above the worst
    seed's."""
    r = run_cli(
        "run",
        "--out",
        str(tmp_path / "n"),
        "--no-video",
        *sets(["noise.pixel_sigma=0.5", "noise.dropout=0.05", "seed=3"]),
    )
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "n")
    assert m["status"] == "completed"
    assert m["vision"]["identity_swaps"] == 0
    assert m["vision"]["feature_found_fraction"] < 1.0  # the dropouts happened
    assert m["image_error_px"]["rms_last_2s"] <= 0.5
    assert m["cut"]["depth_error_mm"]["rms"] <= 0.5 and m["cut"]["path_deviation_mm"]["rms"] <= 0.4


@SHARES_RUN
def test_run_folder_has_plots_with_data_and_video(short_run):
    import imageio.v2 as iio

    from viscut.report import PLOTS

    d, _ = short_run
    a = d / "a"
    for name in ["metrics.json", "scenario.toml", "timeseries.csv", "camera.mp4", *PLOTS]:
        assert (a / name).is_file(), name
    for name in PLOTS:
        img = iio.imread(a / name)[:, :, :3].astype(int)
        # coloured (non-grey) pixels: data lines, not just axes and text
        chroma = img.max(axis=2) - img.min(axis=2)
        assert np.count_nonzero(chroma > 60) > 500, name
    rd = iio.get_reader(a / "camera.mp4")
    n = sum(1 for _ in rd)
    assert n >= 60  # ~2.7 s at 30 Hz
    ts = np.genfromtxt(a / "timeseries.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    # the default (lab) belief starts with a calibration motion, which tracks joints: no y_d
    servo = ts["phase"] != "calibrate"
    assert (~servo).sum() > 2000 and servo.sum() > 2000
    assert np.isfinite(ts["err_u1"][servo]).all() and np.isnan(ts["err_u1"][~servo]).sum() > 2000


@SHARES_RUN
def test_refuses_to_overwrite_and_bad_set(short_run, tmp_path):
    d, _ = short_run
    r = run_cli("run", "--out", str(d / "a"))
    assert r.returncode == 2 and "--force" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("run", "--out", str(tmp_path / "x"), "--set", "rates.vision_hz=-3")
    assert r.returncode == 2 and "rates.vision_hz" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x" / "metrics.json").exists()


@pytest.mark.slow
@pytest.mark.long
def test_ablate_writes_seven_rows(tmp_path):
    """The seven variants on the short scenario, run to the end, with every belief exact (so
    "calibration used as believed" and "exact calibration" are the same run). Each row is
    its variant's metrics.json; every variant cuts; without the sag compensation the depth error
    is many times the full method's (achieved 0.78 against 0.06 mm); with the depth held under
    the deformed surface the cut is deeper on average; the two estimators give the same cut
    (both predict with the measured sag ratio; they differ only in theta_hat)."""
    r = run_cli("ablate", "--out", str(tmp_path / "abl"), "--preset", "exact", *sets())
    assert r.returncode == 0, r.stderr
    j = json.loads((tmp_path / "abl" / "ablation.json").read_text())
    rows = {row["variant"]: row for row in j["rows"]}
    assert list(rows) == [
        "full",
        "no_compensation",
        "surface_depth",
        "known_parameters",
        "second_estimator",
        "calibration_given",
        "exact_calibration",
    ]
    assert [row["calibration_mode"] for row in j["rows"]] == ["online"] * 5 + ["given"] * 2
    for name, row in rows.items():
        m = load(tmp_path / "abl" / name)
        assert row["status"] == m["status"] == "completed", name
        assert row["depth_error_rms_mm"] == m["cut"]["depth_error_mm"]["rms"], name
        assert row["path_deviation_rms_mm"] == m["cut"]["path_deviation_mm"]["rms"], name
        assert m["cut"]["length_mm"] > 39.0, name  # every variant cut the 40 mm path
    full = rows["full"]["depth_error_rms_mm"]
    assert rows["no_compensation"]["depth_error_rms_mm"] > 4 * full
    assert rows["full"]["depth_error_rms_mm"] < 0.2
    # the top's compression: 10 mm under the deformed surface is deeper in the material
    assert rows["surface_depth"]["depth_error_mean_mm"] > rows["full"]["depth_error_mean_mm"] + 0.02
    assert rows["second_estimator"]["depth_error_rms_mm"] == full
    assert rows["second_estimator"]["theta_final"] != rows["full"]["theta_final"]
    assert rows["calibration_given"]["depth_error_rms_mm"] == rows["exact_calibration"]["depth_error_rms_mm"]
    md = (tmp_path / "abl" / "ablation.md").read_text()
    assert md.count("\n| ") == 8  # header + 7 rows


def test_rerun_recording(tmp_path):
    """Only where the optional extra is installed (``pip install 'viscut[rerun]'``)."""
    pytest.importorskip("rerun")
    rrd = tmp_path / "run.rrd"
    r = run_cli(
        "run",
        "--out",
        str(tmp_path / "r"),
        "--no-video",
        "--rerun",
        str(rrd),
        *sets(["path.duration=0.5", "path.withdraw=0.0"]),
    )
    assert r.returncode == 0, r.stderr
    assert rrd.stat().st_size > 10_000


def test_true_knife_image_is_the_projection_at_each_recorded_joint_angle():
    """Issue #14: the loop records the plant's joint angles and projects the knife markers
    after the run: the same image points as projecting at each step through the plant's
    camera, and NaN (not a failed run) for a marker behind the camera."""
    from viscut.camera import project
    from viscut.scenario import default_scenario
    from viscut.sim.loop import true_knife_image
    from viscut.sim.world import build_world

    w = build_world(default_scenario())
    rng = np.random.default_rng(0)
    q = w.q0 + rng.normal(0.0, 0.05, (50, len(w.q0)))
    Y = true_knife_image(w, q)
    ref = np.array([project(w.camera.M(), w.arm.markers(qk))[0].ravel() for qk in q])
    assert Y.shape == (50, 6) and np.abs(Y - ref).max() < 1e-9
    assert true_knife_image(w, []).shape == (0, 6)
    # a camera turned away: every marker behind it
    from dataclasses import replace

    from viscut.geometry import make_T, rot_rpy

    back = replace(w, camera=replace(w.camera, T_world_cam=w.camera.T_world_cam @ make_T(rot_rpy(np.pi, 0.0, 0.0))))
    assert np.isnan(true_knife_image(back, q[:3])).all()


@pytest.mark.slow
def test_a_high_camera_cuts_to_the_depth(tmp_path):
    """A camera high above the object (0.68 m, looking down steeply), calibration exact, a 6 cm
    cut: depth error 0.14 mm RMS (max 0.34). With the detector's refinement weighing the
    object's yellow beside a knife marker as marker (centroids up to 0.9 px off), the same run
    cut 1.30 mm RMS off (max 2.91): the closed loop tracks whatever the centroids say."""
    r = run_cli(
        "run",
        "--no-video",
        "--preset",
        "exact",
        "--out",
        str(tmp_path / "h"),
        "--set",
        "camera.position=[0.6523,-0.1770,0.6824]",
        "--set",
        "camera.look_at=[0.4402,-0.0381,0.04]",
        "--set",
        "path.points=[[-0.03, 0.0], [0.0, 0.003], [0.03, 0.0]]",
        "--set",
        "path.approach=0.4",
        "--set",
        "path.plunge=0.5",
        "--set",
        "path.duration=2.5",
        "--set",
        "path.withdraw=0.3",
    )
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "h")
    # achieved 0.17 / 0.42 mm depth RMS / max and 0.26 mm path RMS
    assert m["cut"]["depth_error_mm"]["rms"] < 0.5 and m["cut"]["depth_error_mm"]["max"] < 1.0, m["cut"]
    assert m["cut"]["path_deviation_mm"]["rms"] < 0.5, m["cut"]
