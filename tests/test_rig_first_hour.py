"""A rig's first hour: the calibration reaches the controller, rigs record, bad outputs and
missing extras are refused in one line, runs warn, and the README's tour runs as written."""

from __future__ import annotations

import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import load, run_cli, run_cut_on_a_shared_host, sets
from viscut.cli import main

ROOT = Path(__file__).resolve().parent.parent


def _one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], lines[0]


# -- outputs that cannot be written --------------------------------------------------------------
@pytest.mark.parametrize(
    "args, words",
    [
        (["run", "--out", "/proc/x", "--duration", "0.01"], ["--out", "/proc/x"]),
        (["run", "--out", "README.md/sub", "--duration", "0.01"], ["--out", "README.md is a file"]),
        (["cut", "--out", "/proc/y", "--duration", "0.01"], ["--out", "/proc/y"]),
    ],
)
def test_an_output_that_cannot_be_written_is_refused_in_one_line(args, words):
    r = run_cli(*args, cwd=ROOT)
    _one_line_error(r, *words)


def test_calibrate_refuses_an_unwritable_output_before_any_work(tmp_path):
    import time

    rec = tmp_path / "rec"
    rec.mkdir()
    t0 = time.perf_counter()
    r = run_cli("calibrate", str(rec), "--out", "/proc/c.toml")
    _one_line_error(r, "--out", "/proc/c.toml")
    assert time.perf_counter() - t0 < 30.0  # no calibration was attempted


# -- the small ones ----------------------------------------------------------------------------
def test_python_dash_m_viscut_is_the_command():
    r = subprocess.run([sys.executable, "-m", "viscut", "scenario", "show"], capture_output=True, text=True)
    assert r.returncode == 0 and 'name = "default"' in r.stdout, r.stderr


def test_scenario_validate_takes_what_run_takes(tmp_path):
    frag = tmp_path / "frag.toml"
    frag.write_text("[object]\nstiffness = 40.0\n")
    r = run_cli("scenario", "validate", "--scenario", str(frag), "--preset", "exact", "--set", "seed=3")
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
    r = run_cli("scenario", "validate", "--scenario", str(frag), "--set", "object.stiffness=-1")
    assert r.returncode == 2 and "object.stiffness" in r.stderr


def test_a_typo_in_a_sweep_axis_gets_a_suggestion():
    from viscut.sweep import SweepError, sweep_from_dict

    with pytest.raises(SweepError) as e:
        sweep_from_dict({"axis": [{"key": "object.stifness", "values": [10.0, 20.0]}]})
    assert "did you mean 'object.stiffness'?" in str(e.value)


def test_sweep_without_its_extra_says_how_to_install_it(monkeypatch, capsys, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "ray" else real(n, *a))
    assert main(["sweep", str(ROOT / "examples/sweeps/tour.toml"), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "viscut[sweep]" in err and "ray" in err


def test_the_docs_name_no_made_up_address():
    cfg = (ROOT / "mkdocs.yml").read_text()
    assert "repo_url" not in cfg and "github.com/viscut" not in cfg
    assert "github.com/viscut" not in (ROOT / "README.md").read_text()


def test_the_console_says_what_the_ratio_compares():
    from viscut.report import summary_table

    m = {
        "status": "completed",
        "run": {"cut_short": None},
        "image_error_px": {"rms_last_2s": 0.01},
        "cut": {
            "depth_error_mm": {"rms": 0.1, "max": 0.2},
            "path_deviation_mm": {"rms": 0.2, "max": 0.4},
            "length_mm": 1,
        },
        "estimate": {"feature_prediction_error_mm": {"rms": 0.1}, "ratio_final": 2e-5, "ratio_nominal": 1e-5},
        "material": {},
        "vision": {"identity_swaps": 0},
        "timing": {"realtime_factor": 1.0},
    }
    assert "used / believed" in summary_table(m)


def test_the_hardware_extra_missing_is_bad_input(tmp_path):
    import importlib.util

    if importlib.util.find_spec("rtde_control") is not None:
        pytest.skip("ur-rtde is installed here")
    rig = tmp_path / "rig.toml"
    rig.write_text(run_cli("scenario", "rig").stdout)
    r = run_cli("cut", "--robot", "ur_rtde:127.0.0.1", "--camera", "0", "--scenario", str(rig), "--dry-run")
    _one_line_error(r, "viscut[hardware]")


# -- the belief on a rig -----------------------------------------------------------------------
def test_a_real_arm_refuses_a_simulated_belief_and_names_the_fix():
    r = run_cli("cut", "--robot", "ur_rtde:127.0.0.1", "--camera", "0", "--dry-run")
    _one_line_error(r, "belief.camera", "viscut scenario rig")


def test_the_rig_template_holds_a_belief_and_no_simulated_errors(tmp_path):
    r = run_cli("scenario", "rig")
    assert r.returncode == 0, r.stderr
    d = tomllib.loads(r.stdout)
    assert d["name"] == "rig" and {"camera", "knife", "object"} <= set(d["belief"])
    assert d["calibration"]["camera_xyz"] == [0.0, 0.0, 0.0] and d["calibration"]["focal"] == 0.0
    cam = d["belief"]["camera"]
    assert cam["fx"] == 600.0 and cam["position"] == [0.45, -0.42, 0.36]  # the scenario's own camera
    (tmp_path / "rig.toml").write_text(r.stdout)
    assert run_cli("scenario", "validate", str(tmp_path / "rig.toml")).returncode == 0


def test_a_belief_table_is_what_the_controller_believes_over_any_errors():
    from viscut.scenario import apply_overrides, default_scenario
    from viscut.sim.belief import scenario_calibration

    s = default_scenario()  # the lab's errors
    b = {
        "camera": {"fx": 612.0, "fy": 612.0, "position": [0.46, -0.41, 0.37]},
        "knife": {"mount": {"xyz": [0.03, 0.001, 0.16]}},
    }
    s2 = apply_overrides(s, {"belief": b})
    truth, belief = scenario_calibration(s2)
    assert belief.camera.K[0, 0] == 612.0 and np.allclose(belief.camera.T_world_cam[:3, 3], [0.46, -0.41, 0.37])
    assert np.allclose(belief.T_flange_knife[:3, 3], [0.03, 0.001, 0.16])
    assert truth.camera.K[0, 0] == 600.0  # the simulated truth is the scenario's camera still
    # the object, not given, is the truth changed by the lab's error
    _, lab = scenario_calibration(s)
    assert np.array_equal(belief.T_world_obj, lab.T_world_obj)
    with pytest.raises(Exception, match="belief.camera: its image is 320x480"):
        apply_overrides(s, {"belief": {"camera": {"width": 320}}})


def test_the_calibration_fragment_selects_given_and_the_dry_run_says_so(tmp_path):
    frag = tmp_path / "calib.toml"
    frag.write_text("[belief.knife.mount]\nxyz = [0.03, 0.0, 0.16]\nrpy = [3.141592653589793, 0.0, 0.0]\n")
    r = run_cli("cut", "--calibration", str(frag), "--dry-run")
    assert r.returncode == 0, r.stderr
    assert f"calibration: given from {frag}" in r.stdout
    r = run_cli("cut", "--calibration", str(frag), "--set", 'calibration.mode="online"', "--dry-run")
    assert r.returncode == 0 and f"calibration: online from {frag}" in r.stdout, r.stderr
    old = tmp_path / "old.toml"
    old.write_text("[camera]\nfx = 600.0\n")
    _one_line_error(run_cli("cut", "--calibration", str(old), "--dry-run"), "--calibration", "[belief]")


# -- recording, calibrating, cutting -------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.realtime
def test_a_cut_on_the_simulated_rig_records_and_calibrates(tmp_path):
    """viscut cut --record writes a recording that viscut calibrate takes; the camera comes out
    within 0.5 mm and 0.05 deg of the simulated truth."""
    from viscut.controller.calib import pose_error
    from viscut.geometry import look_at
    from viscut.scenario import default_scenario

    rec = tmp_path / "rec"
    # a velocity arm: the torque law can trip a joint's velocity guard when deadlines are missed
    # on a loaded machine (at 8 % missed, once, in the calibration motion); what this tests is
    # the recording and the calibration from it
    velocity = ['robot.command="velocity"']
    r = run_cut_on_a_shared_host(
        "--out", str(tmp_path / "rt"), "--record", str(rec), "--force", "--duration", "9", *sets(velocity)
    )
    assert r.returncode == 0, r.stderr + r.stdout
    assert (rec / "frames.csv").is_file() and (rec / "scenario.toml").is_file()
    r = run_cli("calibrate", str(rec), "--out", str(tmp_path / "calib.toml"))
    assert r.returncode == 0, r.stderr
    cam = tomllib.loads((tmp_path / "calib.toml").read_text())["belief"]["camera"]
    tc = default_scenario().camera
    dp, dr = pose_error(look_at(cam["position"], cam["look_at"], cam["up"]), look_at(tc.position, tc.look_at, tc.up))
    print(dp * 1e3, np.degrees(dr))
    assert dp < 0.5e-3 and np.degrees(dr) < 0.05


# -- runs that warn ------------------------------------------------------------------------------
def test_warnings_name_what_degraded_a_run():
    from viscut.report import run_warnings
    from viscut.scenario import default_scenario

    s = default_scenario()
    sound = {
        "material": {
            "note": "sag ratio measured at rest: 1e-5 s^2",
            "touch": {"status": "2 of 2 touches measured", "touches": [{"status": "measured"}] * 2},
        },
        "cut": {"depth_error_mm": {"rms": 0.12}, "path_deviation_mm": {"rms": 0.26}},
        "estimate": {"feature_prediction_error_mm": {"rms": 0.29}},
    }
    assert run_warnings(sound, s) == []
    bad = {
        "material": {
            "note": "believed material: no touch measured (0 of 2 touches measured)",
            "touch": {"status": "0 of 2 touches measured", "touches": [{"status": "no contact resolved"}] * 2},
        },
        "cut": {"depth_error_mm": {"rms": 1.54}, "path_deviation_mm": {"rms": 0.3}},
        "estimate": {"feature_prediction_error_mm": {"rms": 1.9}},
    }
    w = run_warnings(bad, s)
    assert any(x.startswith("touches: 0 of 2") and "no contact resolved" in x for x in w)
    assert any(x.startswith("material: believed material") for x in w)
    assert any("depth error 1.54 mm" in x for x in w) and not any("path error" in x for x in w)
    assert any(x.startswith("model:") for x in w)


@pytest.mark.slow
def test_a_sponge_that_cannot_stand_is_named_in_the_stop(tmp_path):
    """A sponge so soft its model sags several mm under its own weight stops before the
    plunge, and the reason names the sponge, not the camera (the warnings of a sponge soft
    but standing are test_warnings_name_what_degraded_a_run's)."""
    r = run_cli("run", "--out", str(tmp_path / "s2"), "--no-video", *sets(["object.stiffness=2"]))
    m = load(tmp_path / "s2")
    assert r.returncode == 1 and m["status"].startswith("stopped: object pose not measured"), m["status"]
    assert "sponge" in m["status"] and "camera.position" not in m["status"], m["status"]


def test_track_warns_when_it_finds_fewer_markers_than_asked(tmp_path):
    import cv2

    from viscut.recording import RecordingWriter
    from viscut.plant.render import render
    from viscut.sim import build_world, make_plant_object, scene_view
    from viscut.scenario import apply_overrides, default_scenario

    w = build_world(apply_overrides(default_scenario(), {}))
    obj = make_plant_object(w, np.random.default_rng(0))
    obj.settle(None)
    img = render(w.camera, scene_view(w, obj.node_pos, w.arm.knife_pose(w.q0)))
    wr = RecordingWriter(tmp_path / "rec", "")
    for k in range(3):
        wr(k / 30, img, w.q0)
    wr.close()
    assert cv2.imread(str(tmp_path / "rec" / "frames" / "000000.png")) is not None
    r = run_cli(
        "track", f"recording:{tmp_path / 'rec'}", "--out", str(tmp_path / "t.csv"), "--red", "7", "--green", "3"
    )
    assert r.returncode == 0, r.stderr  # every marker of the rendered scene is found
    r = run_cli("track", f"recording:{tmp_path / 'rec'}", "--out", str(tmp_path / "t.csv"), "--red", "9")
    assert r.returncode == 1 and "warning: red: 0 of 9 markers" in r.stderr, r.stderr


# -- the README's tour -------------------------------------------------------------------------
def _tour_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    tour = text[text.index("## A tour") : text.index("## Headline results")]
    cmds, block = [], False
    for line in tour.splitlines():
        if line.startswith("```"):
            block = line.strip() == "```sh" and not block
            continue
        if block and line.strip():
            cmds.append(line.split("  #")[0].strip())
    return cmds


def test_the_tour_is_what_the_test_runs():
    cmds = _tour_commands()
    assert cmds[0] == "viscut run --out runs/first" and any(c.startswith("viscut calibrate") for c in cmds)
    outs = [shlex.split(c)[shlex.split(c).index("--out") + 1] for c in cmds if "--out" in c]
    assert len(outs) == len(set(outs))  # every step has its own folder


@pytest.mark.slow
@pytest.mark.long
def test_the_readme_tour_runs_as_written(tmp_path):
    """Each command of the README's tour, in a fresh folder, shortened by --duration where a
    step takes it (the recording long enough for the calibration motion); the arm's dry run
    stops where this machine has no ur-rtde or no arm. (The calibrate chain's accuracy is
    test_calib's test_rough_start_calibrates_then_cuts_and_calibrate_round_trip's.)"""
    # the examples as the checkout has them, the tour's sweep shortened as its [run] allows
    (tmp_path / "examples" / "sweeps").mkdir(parents=True)
    (tmp_path / "examples" / "scenarios").symlink_to(ROOT / "examples" / "scenarios")
    tour = (ROOT / "examples" / "sweeps" / "tour.toml").read_text()
    (tmp_path / "examples" / "sweeps" / "tour.toml").write_text(tour + "\n[run]\nduration = 0.5\n")
    for cmd in _tour_commands():
        argv = shlex.split(cmd)
        out_file = None
        if ">" in argv:
            out_file = tmp_path / argv[argv.index(">") + 1]
            argv = argv[: argv.index(">")]
        assert argv[0] == "viscut"
        if argv[1] in ("run", "cut") and "--dry-run" not in argv:
            # the recording long enough for the calibration motion, the rest a moment each
            argv += ["--duration", "6" if "--record" in argv else "0.5"]
        r = subprocess.run(
            [sys.executable, "-m", "viscut", *argv[1:]], capture_output=True, text=True, cwd=tmp_path, timeout=900
        )
        if "ur_rtde:" in cmd:
            assert r.returncode in (1, 2) and ("ur-rtde" in r.stderr or "connection" in r.stderr), r.stderr
            continue
        if argv[1] == "cut" and r.returncode == 1 and "control deadlines missed in a row" in r.stderr:
            continue  # next to other tests, a real-time run may stop safely on its missed deadlines
        assert r.returncode == 0, (cmd, r.stderr[-2000:])
        if out_file is not None:
            out_file.write_text(r.stdout)
    assert (tmp_path / "runs" / "given" / "metrics.json").is_file()
    assert load(tmp_path / "runs" / "given")["calibration"]["mode"] == "given"
    assert (tmp_path / "runs" / "sweep" / "summary.md").is_file()


# -- the camera check --------------------------------------------------------------------------
def test_the_camera_check_counts_the_markers_and_writes_the_frame(tmp_path):
    r = run_cli("camera", "--out", str(tmp_path / "check.png"))
    assert r.returncode == 0, r.stderr
    assert "red: 7 found of 7" in r.stdout and "green: 3 found of 3" in r.stdout
    assert (tmp_path / "check.png").is_file() and "[vision.red]" in r.stdout
    # a colour range the markers' pixels miss: too few found, a warning and exit 1
    r = run_cli("camera", "--out", str(tmp_path / "c2.png"), "--set", "vision.red.sat=[250, 255]")
    assert r.returncode == 1 and "warning: red: 0 of 7 markers found" in r.stderr, r.stderr + r.stdout


def test_the_suggested_colour_range_keeps_every_marker_pixel_and_never_narrows():
    from viscut.camera_check import SV_SLACK, _suggest
    from viscut.controller.vision.markers import GREEN, RED

    h = np.array([176, 178, 2, 12])  # red's hues across 0, one beyond the range's 10
    h = np.where(h > 90, h - 180, h)
    s, v = np.array([100, 200, 210, 220]), np.array([30, 150, 160, 170])
    sug = _suggest(h, s, v, RED)
    assert sug["hues"][0][1] >= 12 and sug["hues"][1][0] <= 176
    assert sug["sat"][0] == 100 - SV_SLACK and sug["val"][0] == 0
    sug = _suggest(np.array([60, 62]), np.array([200, 210]), np.array([150, 160]), GREEN)
    assert sug["hues"] == [[40, 88]] and sug["sat"][0] == GREEN.sat[0] and sug["val"][0] == GREEN.val[0]


def test_vision_colours_reach_the_controllers_detector():
    from viscut.controller.vision.markers import DetectorConfig
    from viscut.scenario import apply_overrides, default_scenario
    from viscut.sim.world import build_world

    s = apply_overrides(default_scenario(), {"vision": {"red": {"sat": [90, 255]}}})
    c = build_world(s).controller_setup
    assert c.colours[0].sat == (90, 255) and c.colours[1].hues == ((40, 88),)
    from viscut.controller.side import ControllerSide

    assert ControllerSide(c, 1e-3).front.base == DetectorConfig(colours=c.colours)
    with pytest.raises(Exception, match="vision.red.sat"):
        apply_overrides(default_scenario(), {"vision": {"red": {"sat": [200, 100]}}})
