"""Mistakes a new user makes get an answer that points the right way, before anything is
written: unit slips, misspelled keys and metric names, folders of earlier runs."""

from __future__ import annotations

import textwrap

import pytest

from viscut.cli import main

MM = [  # each value given in millimetres or degrees, with the line that says so
    (
        "camera.position=[450,-420,360]",
        "camera.position: 450 m is more than 20 m: lengths are in metres; did you give millimetres?",
    ),
    (
        "object.size=[160,80,40]",
        "object.size: 160 m is more than 5 m: lengths are in metres; did you give millimetres?",
    ),
    (
        "object.pose.rpy=[0,0,90]",
        "object.pose.rpy: 90 rad is more than 2 pi: angles are in radians; did you give degrees?",
    ),
    ("knife.mount.xyz=[30,0,160]", "knife.mount.xyz: 160 m is more than 2 m"),
    # ten times too far: the markers image below the detector's smallest blob
    (
        "camera.position=[4.5,-4.2,3.6]",
        "object.markers.radius: a feature marker of radius 3 mm seen from 6.86 m images at 0.52 px across",
    ),
]


@pytest.mark.parametrize("setting, line", MM)
def test_unit_slips_are_refused_before_the_folder_is_made(setting, line, tmp_path, capsys):
    """run refuses (exit 2) with the unit named, and leaves no folder behind; validate says the
    same of the same scenario in a file."""
    out = tmp_path / "r"
    assert main(["run", "--no-video", "--out", str(out), "--set", setting]) == 2
    err = capsys.readouterr().err
    assert f"scenario error: {line}" in err, err
    assert not out.exists()
    key, value = setting.split("=", 1)
    *tables, leaf = key.split(".")
    f = tmp_path / "s.toml"
    f.write_text(f"[{'.'.join(tables)}]\n{leaf} = {value}\n", encoding="utf-8")
    assert main(["scenario", "validate", str(f)]) == 2
    assert f"scenario error: {line}" in capsys.readouterr().err


def test_validate_runs_the_preflight(tmp_path, capsys):
    """A scenario the schema accepts but the model refuses (a path too fast for the arm):
    validate says so as run does."""
    f = tmp_path / "fast.toml"
    f.write_text("[path]\nduration = 0.6\n", encoding="utf-8")
    assert main(["scenario", "validate", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("scenario error: path.duration: 0.6 s needs joint"), err
    assert main(["run", "--no-video", "--scenario", str(f), "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err == err and not (tmp_path / "r").exists()


def test_force_empties_the_folder_and_only_a_viscut_one(tmp_path, capsys):
    """--force leaves only this run's files (a stale camera.mp4 is gone); a folder with no
    viscut output in it is never emptied."""
    out = tmp_path / "r"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    (out / "camera.mp4").write_bytes(b"old")
    (out / "old").mkdir()
    (out / "old" / "x").write_text("x")
    args = ["run", "--no-video", "--duration", "0.05", "--out", str(out)]
    assert main(args) == 2 and "is not empty (use --force" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0
    files = sorted(p.name for p in out.iterdir())
    assert "camera.mp4" not in files and "old" not in files and "metrics.json" in files
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(["run", "--no-video", "--duration", "0.05", "--out", str(mine), "--force"]) == 2
    assert "holds no viscut output" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "keep me"


def test_unknown_keys_and_presets_name_the_nearest(tmp_path, capsys):
    assert main(["run", "--out", str(tmp_path / "x"), "--preset", "lb"]) == 2
    assert "unknown preset 'lb'; did you mean 'lab'? (known: paper, lab, exact, rough)" in capsys.readouterr().err
    assert main(["run", "--out", str(tmp_path / "x"), "--set", "object.stifness=3"]) == 2
    err = capsys.readouterr().err
    assert "object.stifness: unknown key; did you mean 'stiffness'? (known here: size, spacing," in err
    assert main(["run", "--out", str(tmp_path / "x"), "--set", "object.markers.cont=3"]) == 2
    assert "did you mean 'count'?" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def _sweep(tmp_path, body):
    f = tmp_path / "sw.toml"
    f.write_text(textwrap.dedent(body), encoding="utf-8")
    return f


def test_a_misspelled_metric_is_refused_before_any_point_runs(tmp_path, capsys):
    f = _sweep(
        tmp_path,
        """
        [[axis]]
        key = "object.stiffness"
        values = [20.0, 40.0]
        [metrics]
        collect = ["cut.depth_error.rms"]
    """,
    )
    out = tmp_path / "sw"
    assert main(["sweep", str(f), "--out", str(out), "--no-progress"]) == 2
    assert (
        "metrics.collect[0]: 'cut.depth_error.rms' is not a metrics.json key; did you mean 'cut.depth_error_mm.rms'?"
    ) in capsys.readouterr().err
    assert not out.exists()


def test_a_sweep_point_the_preflight_refuses_stops_the_sweep_before_it_runs(tmp_path, capsys):
    f = _sweep(
        tmp_path,
        """
        [[axis]]
        key = "path.duration"
        values = [6.0, 0.6]
    """,
    )
    out = tmp_path / "sw"
    assert main(["sweep", str(f), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "sweep error: point path.duration = 0.6: path.duration: 0.6 s needs joint" in err, err
    assert not out.exists()


def test_every_metric_a_run_writes_is_documented(tmp_path):
    """The keys a run writes are the documented ones (report.METRICS, which sweeps check their
    collect paths against), so a new key cannot go undocumented."""
    import json

    from viscut.report import METRICS, flatten

    assert main(["run", "--no-video", "--duration", "0.05", "--out", str(tmp_path / "r")]) == 0
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert set(flatten(m)) <= set(METRICS), set(flatten(m)) - set(METRICS)


def test_scenario_show_writes_arrays_on_one_line(capsys):
    assert main(["scenario", "show"]) == 0
    out = capsys.readouterr().out
    assert "size = [0.16, 0.08, 0.04]\n" in out
    assert "points = [[-0.05, 0.0], [-0.017, 0.006], [0.017, -0.006], [0.05, 0.0]]\n" in out
    assert len(out.splitlines()) < 140


def test_sweep_axes_and_metrics_have_units():
    from viscut.scenario import UNITS
    from viscut.sweep import metric_unit

    assert UNITS["object.stiffness"] == "N/m" and UNITS["path.duration"] == "s"
    assert metric_unit("cut.depth_error_mm.rms") == "mm" and metric_unit("image_error_px.rms_last_2s") == "px"
    assert metric_unit("material.ratio_error_pct") == "%" and metric_unit("object.springs_cut") is None
