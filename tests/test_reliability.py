"""Every input gets an answer, every failure keeps its data, the controller stops safely
(issue #15)."""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from viscut.cli import main

from conftest import SHORT, load, run_cli, sets


@pytest.mark.parametrize(
    "setting, field",
    [
        ("object.spacing=0.5", "object.spacing"),
        ("object.spacing=0.001", "object.spacing"),
        ("path.points=[[0,0],[0,0]]", "path.points[1]"),
        ("camera.look_at=[0,0,5]", "camera:"),
        ("camera.position=[0.45,0,0.02]", "camera.up"),
        ('robot.model="/nonexistent.urdf"', "robot.model"),
        ('object.mesh_file="/etc/passwd"', "object.mesh_file: /etc/passwd"),
        ("path.duration=0.6", "path.duration"),
        ("camera.position=[0.45,-0.20,0.20]", "camera: 1 of the 3 knife markers in the 640x480 image"),
        # a focal length below a pixel (found by the property test below: 3.5e-279 px underflowed
        # in the controller's setup, exit 1 with nothing recorded)
        ("camera.fx=3.47855381533261e-279", "camera.fx"),
        ("camera.fy=0.5", "camera.fy"),
        ("object.density=5e-324", "object.density"),  # its node masses underflowed to 0: exit 1 before
        # found by fuzzing: a NaN or an infinity in a vector passed validation and the resolved
        # scenario could not be written (a traceback); a phase of 1e12 s exhausted the memory of
        # the motion's preflight check
        ("camera.position=[0.45,-0.42,inf]", "camera.position[2]: input should be a finite number"),
        ("calibration.principal_point=[3.0,nan]", "calibration.principal_point[1]"),
        ("object.stiffness=inf", "object.stiffness: input should be a finite number"),
        ("path.plunge=1e12", "path.plunge: must be <= 3600"),
        ("path.approach=1e300", "path.approach"),
        # the markers' search tree returned its "no neighbour" index for a marker at 1e300 m
        # (an IndexError); a 5e-324 N/m stiffness printed overflow warnings before the error line
        ("object.markers.offset=1e300", "object.markers.offset: 1e+300 m is more than 1 m: lengths are in metres"),
        ("object.stiffness=5e-324", "object.stiffness"),
        # exit 1 at the controller's setup or the first frame before (fuzzing)
        ("estimator.gamma=5.0", "estimator.gamma: must be < 2"),
        ("knife.height=1e300", "knife.height: must be <= 1"),
        ("calibration.knife_xyz=[0.0,1e12,0.0]", "calibration.knife_xyz[1]: must be <= 0.5"),
        ("calibration.camera_xyz=[0.0,0.0,-1.0]", "calibration.camera_xyz[2]"),
        ('name="../../etc"', "name: '../../etc' is not a folder name"),  # the default folder left runs/
        ("seed=99999999999999999999", "seed: must be <="),
        ("noise.blur=1e300", "noise.blur: must be <= 20"),  # the frame worker was killed for its memory
        ("noise.image_sigma=300", "noise.image_sigma: must be <= 255"),
        ("noise.encoder_sigma=1e12", "noise.encoder_sigma: must be <= 0.1"),
        ("calibration.table_sd=[0.001,5e-324]", "calibration.table_sd[1]: must be >= 1e-06"),
        ("camera.up=[0.0,0.0,0.0]", "camera.up: camera up vector must be a finite, nonzero direction"),
        # the arm ran into its velocity guard in the calibration motion (exit 1)
        ("calibration.excitation=1.0", "calibration.excitation: 1 s moves the joints at 3.4"),
    ],
)
def test_inputs_that_cannot_work_are_refused_before_running(setting, field, tmp_path, capsys):
    t0 = time.perf_counter()
    code = main(["run", "--no-video", "--out", str(tmp_path / "x"), "--set", setting])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"scenario error: {field}"), err
    assert "Traceback" not in err
    assert not (tmp_path / "x" / "metrics.json").exists()
    assert time.perf_counter() - t0 < 30.0


@pytest.mark.parametrize("command", ["run", "ablate"])
@pytest.mark.parametrize(
    "value, why",
    [
        ("0", "must be at least one control period (0.001 s), got 0.0"),
        ("-1", "must be at least one control period"),
        ("1e-6", "must be at least one control period"),  # no step: a traceback from the plots before
        ("nan", "must be a finite number of seconds, got nan"),
        ("inf", "must be a finite number of seconds"),
    ],
)
def test_a_duration_that_simulates_nothing_is_refused(command, value, why, tmp_path, capsys):
    code = main([command, "--out", str(tmp_path / "x"), "--duration", value])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"error: --duration: {why}"), err
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


def test_odd_values_print_only_the_error_line(tmp_path):
    """In a real process (pytest would swallow the warnings in-process): numpy's overflow
    warnings from the checks of extreme values no longer precede the one-line error."""
    r = run_cli(
        "run",
        "--no-video",
        "--out",
        str(tmp_path / "x"),
        "--set",
        "object.stiffness=5e-324",
        "--set",
        "knife.mount.xyz=[0.02,1e300,0.03]",
    )
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("scenario error: "), r.stderr


@pytest.mark.parametrize(
    "kind, why",
    [
        ("nan", "mesh has 1 nodes with non-finite coordinates"),
        ("lone", "mesh has no flat top face"),  # before: "path.points: attempt to get argmax of an empty sequence"
    ],
)
def test_mesh_files_that_cannot_hold_a_cut_are_refused(kind, why, tmp_path, capsys):
    import meshio

    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]])
    if kind == "nan":
        pts[0, 0] = np.nan
    f = tmp_path / "m.msh"
    meshio.write(f, meshio.Mesh(pts, [("tetra", np.array([[0, 1, 2, 3]]))]), file_format="gmsh22")
    capsys.readouterr()  # meshio's warnings on writing a file without tags
    code = main(["run", "--no-video", "--out", str(tmp_path / "x"), "--set", f'object.mesh_file="{f}"'])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    # one line: meshio's own warnings about the file's missing tags are not printed either
    assert code == 2 and len(lines) == 1 and lines[0].startswith("scenario error: object.mesh_file:"), err
    assert why in lines[0]


def test_a_file_that_is_not_a_urdf_names_the_file(tmp_path, capsys):
    bad = tmp_path / "arm.urdf"
    bad.write_text("this is not xml\n")
    code = main(["scenario", "show", "--set", f'robot.model="{bad}"'])
    assert code == 0  # the schema alone accepts a path...
    code = main(["render", "--out", str(tmp_path / "a.png"), "--set", f'robot.model="{bad}"'])
    err = capsys.readouterr().err
    assert code == 2 and f"robot.model: {bad}" in err and "Traceback" not in err  # ...the model does not


def test_failure_mid_run_keeps_what_was_recorded(tmp_path, monkeypatch):
    from viscut.cli import run_to_folder
    from viscut.scenario import apply_overrides, default_scenario, parse_set
    from viscut.controller import side as controller_side

    calls = {"n": 0}
    orig = controller_side.ControllerSide.on_frame

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 20:
            raise np.linalg.LinAlgError("injected failure")
        return orig(self, *a, **k)

    monkeypatch.setattr(controller_side.ControllerSide, "on_frame", flaky)
    s = apply_overrides(default_scenario("exact"), parse_set(SHORT))
    m = run_to_folder(s, tmp_path, video=False, progress=False)
    assert m["status"].startswith("failed: LinAlgError: injected failure at t = 0.6")
    assert json.loads((tmp_path / "metrics.json").read_text())["status"] == m["status"]
    ts = np.genfromtxt(tmp_path / "timeseries.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert 500 < len(ts) < 700  # 0.6 s at 1 kHz: everything up to the failure
    assert (tmp_path / "image_errors.png").is_file()


def test_failure_mid_run_is_one_line_and_exit_1(tmp_path, monkeypatch, capsys):
    from viscut.controller import side as controller_side

    def broken(self, *a, **k):
        raise RuntimeError("camera driver gone")

    monkeypatch.setattr(controller_side.ControllerSide, "control", broken)
    code = main(["run", "--no-video", "--preset", "exact", "--out", str(tmp_path / "f"), *sets()])
    err = capsys.readouterr().err
    assert code == 1
    assert [ln for ln in err.splitlines() if ln.startswith("run failed")] == [
        "run failed: failed: RuntimeError: camera driver gone at t = 0.000 s "
        f"(what was recorded is in {tmp_path / 'f'})"
    ]
    assert "Traceback" not in err and (tmp_path / "f" / "metrics.json").is_file()


@pytest.mark.parametrize(
    "where, target",
    [
        ("the plant's object", "viscut.sim.plant_side.make_plant_object"),
        ("the controller", "viscut.sim.loop.ControllerSide"),
    ],
)
def test_a_setup_failure_says_so_in_its_folder_and_exits_1(where, target, tmp_path, monkeypatch, capsys):
    """A setup that fails (nothing simulated) still leaves a metrics.json that says why, with
    no result keys to be mistaken for a measurement; before, only scenario.toml was there."""

    def broken(*a, **k):
        raise FloatingPointError("injected underflow")

    monkeypatch.setattr(target, broken)
    out = tmp_path / "f"
    code = main(["run", "--no-video", "--out", str(out), *sets()])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err, err
    msg = f"setting up {where}: FloatingPointError: injected underflow"
    assert [ln for ln in err.splitlines() if ln.startswith("run failed")] == [f"run failed: {msg}"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == f"failed: {msg}"
    assert set(m) == {"status", "seed", "scenario_sha256", "timing"} and m["timing"]["sim_time_s"] == 0.0
    assert not (out / "timeseries.csv").exists()
    # a sweep's point reports the same status (its row says why, the sweep goes on)
    from viscut.scenario import default_scenario, dumps_scenario
    from viscut.sweep import _run_point

    pm = _run_point(dumps_scenario(default_scenario()), str(tmp_path / "pt"), False, 0.3)
    assert pm["status"] == f"failed: {msg}"
    assert json.loads((tmp_path / "pt" / "metrics.json").read_text())["status"] == pm["status"]


def test_blind_controller_withdraws_and_stops(tmp_path):
    r = run_cli(
        "run",
        "--out",
        str(tmp_path / "b"),
        "--no-video",
        "--preset",
        "exact",
        *sets(["noise.dropout=1.0", "calibration.mode='given'"]),
        plots=True,
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr
    m = load(tmp_path / "b")
    assert m["status"].startswith("stopped: vision lost at t = ") and "knife withdrawn" in m["status"]
    t_stop = float(m["status"].split("t = ")[1].split(" s")[0])
    plunge = 0.4  # SHORT: approach 0.4 s, then plunge
    assert plunge < t_stop <= plunge + 0.5 + 0.04  # within max_blind (+ one frame) of the plunge start
    assert m["vision"]["longest_blind_s"] > 0.5 and m["cut"]["length_mm"] == 0.0
    ts = np.genfromtxt(tmp_path / "b" / "timeseries.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert ts["phase"][-1] == "withdraw"
    assert (tmp_path / "b" / "image_errors.png").is_file()


@pytest.mark.slow
def test_a_half_second_outage_is_ridden_through(tmp_path):
    """A shorter outage than max_blind does not stop the run (the encoders carry it)."""
    r = run_cli(
        "run",
        "--out",
        str(tmp_path / "o"),
        "--no-video",
        "--preset",
        "exact",
        *sets(["controller.max_blind=2.0", "noise.dropout=0.3", "seed=2"]),
    )
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "o")
    assert m["status"] == "completed" and 0.0 < m["vision"]["longest_blind_s"] < 2.0


def test_detect_rejects_a_disc_far_larger_than_the_markers(tmp_path):
    from test_vision import scene
    from viscut.controller.vision.markers import detect
    from viscut.plant.render import render

    cam, view = scene((0.0, -0.42, 0.36), knife=False)
    img = render(cam, view, noise_sigma=2.0, rng=np.random.default_rng(0))
    d0 = detect(img)
    areas = [b.area for b in d0.blobs["red"]]
    r = int(np.sqrt(20 * np.median(areas) / np.pi))  # twenty times a marker's area
    cv2.circle(img, (560, 400), r, (30, 20, 210), -1, cv2.LINE_AA)
    d = detect(img)
    assert len(d.blobs["red"]) == 7 and d.rejected["red"]["size"] == 1
    assert not any(np.hypot(b.u - 560, b.v - 400) < r for b in d.blobs["red"])
    path = tmp_path / "big.png"
    cv2.imwrite(str(path), img)
    out = run_cli("detect", str(path), "--json")
    assert out.returncode == 0 and len(json.loads(out.stdout)["red"]) == 7


FIELDS = {
    "object.spacing": st.floats(-0.01, 0.2),
    "object.stiffness": st.floats(-5.0, 500.0),
    "object.density": st.floats(-10.0, 5000.0),
    "object.fracture_strain": st.floats(-0.1, 2.0),
    "object.markers.count": st.integers(-2, 70),
    "object.markers.offset": st.floats(-0.01, 0.1),
    "path.depth": st.floats(-0.01, 0.06),
    "path.duration": st.floats(-1.0, 8.0),
    "camera.fx": st.floats(-100.0, 3000.0),
    "camera.cx": st.floats(-500.0, 1500.0),
    "camera.position": st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-0.5, 1.5)),
    "rates.vision_hz": st.floats(-1.0, 200.0),
    "noise.dropout": st.floats(-0.2, 1.2),
    "calibration.focal": st.floats(-0.6, 0.6),
    "calibration.camera_xyz": st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)),
}


def _toml(v) -> str:
    return "[" + ", ".join(repr(float(x)) for x in v) + "]" if isinstance(v, tuple) else repr(v)


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.dictionaries(st.sampled_from(sorted(FIELDS)), st.none(), min_size=1, max_size=3).flatmap(
        lambda d: st.fixed_dictionaries({k: FIELDS[k] for k in d})
    )
)
@pytest.mark.slow
def test_any_scenario_value_gets_an_answer(tmp_path_factory, values):
    """Values across and beyond their ranges: exit code 0, 1 or 2, never a traceback, bounded
    time (0.3 s simulated)."""
    out = tmp_path_factory.mktemp("prop")
    args = ["run", "--no-video", "--force", "--out", str(out), "--duration", "0.3"]
    for k, v in values.items():
        args += ["--set", f"{k}={_toml(v)}"]
    t0 = time.perf_counter()
    r = run_cli(*args)
    assert r.returncode in (0, 1, 2), r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    assert time.perf_counter() - t0 < 120.0
    if r.returncode == 2:
        assert not (out / "metrics.json").exists()
    else:
        assert (out / "metrics.json").is_file()


def test_plots_of_a_run_that_ended_at_once(tmp_path):
    """A record of two control steps and no frame (a run stopped at its start): every plot is
    drawn, without warnings (a (0,) array of image errors was an IndexError, an empty legend a
    warning on stderr)."""
    import warnings

    from viscut import report
    from viscut.scenario import default_scenario
    from viscut.sim import simulate

    rec = simulate(default_scenario("exact"), duration=0.002, frame_path="inline")
    assert len(rec.t) == 2 and not rec.frames.t_vis
    rec.y, rec.y_d = [], []  # and one of no step at all
    rec.t = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report.write_plots(rec, tmp_path)
    assert {p.name for p in tmp_path.glob("*.png")} >= {"image_errors.png", "deformation.png", "cut.png"}


def test_a_plot_that_fails_in_the_plotting_process_is_reported(tmp_path, monkeypatch, capsys):
    """The plots drawn aside in their own process fail as those drawn here do: a completed
    run's failure is an error that names it; a stopped run keeps its other plots and its
    metrics, and says which could not be drawn."""
    from viscut import report
    from viscut.scenario import default_scenario
    from viscut.sim import simulate

    def broken(plt, rec):
        raise ValueError("no axes for this")

    rec = simulate(default_scenario("exact"), duration=0.002, frame_path="inline")
    monkeypatch.setattr(report, "_PLOTTERS", (("broken.png", broken),) + report._PLOTTERS[1:])
    m = {"status": "completed"}
    with pytest.raises(RuntimeError, match="broken.png: ValueError: no axes for this"):
        report.write_run_files(rec, m, tmp_path)
    m = {"status": "stopped: interrupted"}
    report.write_run_files(rec, m, tmp_path / ".." / tmp_path.name)
    assert "plots not all drawn: broken.png: ValueError: no axes for this" in capsys.readouterr().err
    names = {p.name for p in tmp_path.glob("*.png")}
    assert "broken.png" not in names and {"cut.png", "deformation.png", "parameters.png"} <= names
    assert (tmp_path / "metrics.json").is_file()
