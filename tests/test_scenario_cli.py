"""Scenario schema, TOML round trip and the CLI's bad-input contract (exit 2, one line)."""

import subprocess
import sys

import pytest

from conftest import run_cli
from viscut.cli import main
from viscut.scenario import (
    ScenarioError,
    apply_overrides,
    default_scenario,
    dumps_scenario,
    loads_scenario,
    parse_set,
    scenario_sha256,
)


def test_default_is_the_papers_experiment():
    s = default_scenario()
    assert s.object.markers.count == 7 and s.object.fixed == "bottom"
    assert len(s.knife.markers) == 3 and s.robot.model == "ur5"
    assert (s.camera.width, s.camera.height) == (640, 480)
    assert s.estimator.theta0 == (0.0, 0.0) and s.path.tension == 0.0
    assert default_scenario("paper").rates.vision_hz == pytest.approx(1 / 0.125)


def test_toml_round_trip_is_identical():
    s = apply_overrides(default_scenario(), {"camera": {"fx": 812.5}, "controller": {"lambda": 4.0}})
    s2 = loads_scenario(dumps_scenario(s))
    assert s2 == s and scenario_sha256(s2) == scenario_sha256(s)
    assert s2.controller.lambda_ == 4.0


@pytest.mark.parametrize(
    "text, expected",
    [
        ("[camera]\nfx = -5.0\n", "camera.fx: must be >= 1, got -5.0"),
        ("[camera]\nfx = '600'\n", "camera.fx: input should be a valid number"),
        ("[camera]\nzoom = 2\n", "camera.zoom: unknown key"),
        ("[noise]\ndropout = 1.5\n", "noise.dropout: must be <= 1, got 1.5"),
        ("[object]\nmodel = 'rubber'\n", "object.model: input should be 'springs' or 'fem'"),
        ("[object]\npoisson_ratio = 0.5\n", "object.poisson_ratio: must be < 0.5, got 0.5"),
        ("[object]\nyoungs_modulus = 0.0\n", "object.youngs_modulus: must be > 0"),
        ("[rates]\nvision_latency = -0.01\n", "rates.vision_latency: must be >= 0"),
        # a subnormal rate once made the loop's frame period infinite (found by hypothesis)
        ("[rates]\nvision_hz = 2.2e-311\n", "rates.vision_hz: must be >= 0.001"),
        ("[rates]\nobject_hz = 5000.0\n", "rates.object_hz: must be <= rates.physics_hz"),
        ("[planner]\npredictor_budget = -1\n", "planner.predictor_budget: must be >= 0"),
        ("[calibration]\ntable_sd = [0.0, 0.005]\n", "calibration.table_sd[0]: must be >= 1e-06"),
        ("[object]\nsize = [0.1, 0.1]\n", "object.size[2]: required"),
        ("[path]\npoints = [[0.5, 0.0], [0.0, 0.0]]\n", "path.points[0]"),
        (
            "[knife]\nmarkers = [[0,0,0],[1,0,0],[2,0,0]]\n",
            "knife.markers: the three knife markers must be non-collinear",
        ),
        ("camera = [\n", "<toml>:"),
    ],
)
def test_bad_scenarios_name_the_field(text, expected):
    with pytest.raises(ScenarioError) as info:
        loads_scenario(text)
    assert any(p.startswith(expected) for p in info.value.problems), info.value.problems


def test_several_problems_are_all_reported():
    with pytest.raises(ScenarioError) as info:
        loads_scenario("[camera]\nfx = -1.0\nfy = 'x'\n[rates]\nvision_hz = 0\n")
    assert len(info.value.problems) == 3


def test_parse_set_types():
    over = parse_set(
        ["camera.fx=800", "planner.compensate_deformation=false", "name=abc", "path.points=[[0,0],[0.01,0]]"]
    )
    assert over["camera"]["fx"] == 800 and over["planner"]["compensate_deformation"] is False
    assert over["name"] == "abc" and over["path"]["points"][1] == [0.01, 0]
    with pytest.raises(ScenarioError):
        parse_set(["novalue"])


def test_cli_show_validate_round_trip(tmp_path):
    r = run_cli("scenario", "show")
    assert r.returncode == 0
    f = tmp_path / "s.toml"
    f.write_text(r.stdout)
    r2 = run_cli("scenario", "validate", str(f))
    assert r2.returncode == 0, r2.stderr
    assert loads_scenario(r.stdout) == default_scenario()


@pytest.mark.parametrize(
    "body, field",
    [("[camera]\nfx = -5.0\n", "camera.fx"), ("[object]\nspacing = 'a'\n", "object.spacing"), ("bogus = 1\n", "bogus")],
)
def test_cli_bad_file_exit_2_one_line_no_traceback(tmp_path, body, field):
    f = tmp_path / "bad.toml"
    f.write_text(body)
    r = run_cli("scenario", "validate", str(f))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"scenario error: {field}:")
    assert "Traceback" not in r.stderr


def test_cli_missing_and_invalid_toml(tmp_path):
    r = run_cli("scenario", "validate", str(tmp_path / "nope.toml"))
    assert r.returncode == 2 and "no such file" in r.stderr and "Traceback" not in r.stderr
    f = tmp_path / "broken.toml"
    f.write_text("a = 1\nb = [\n")
    r = run_cli("scenario", "validate", str(f))
    assert r.returncode == 2 and "line" in r.stderr and "Traceback" not in r.stderr


def test_cli_run_refuses_non_empty_folder_and_bad_set(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("x")
    assert main(["run", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["run", "--out", str(tmp_path / "r2"), "--set", "camera.fx=-1"]) == 2
    assert not (tmp_path / "r2").exists()


def test_cli_bad_frame_path_exit_2(tmp_path):
    for cmd in (["run", "--out", str(tmp_path / "r")], ["bench", "loop", "--quick"]):
        r = run_cli(*cmd, "--frame-path", "threads")
        assert r.returncode == 2 and "--frame-path" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_bench_deform_json_shape():
    import json

    r = run_cli("bench", "deform", "--json", "--smoke")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {"explicit_step", "equilibrium", "jit_s"} <= set(out)
    e = out["explicit_step"][0]
    assert {"nodes", "springs", "ms_per_step", "springs_per_s"} <= set(e) and e["springs_per_s"] > 0
    q = out["equilibrium"][0]
    assert {"nodes", "ms", "iterations", "residual"} <= set(q) and q["converged"]
    # one row per size for the default solver; the projective-dynamics comparison apart
    assert [e["preconditioner"] for e in out["equilibrium"]] == ["twogrid"]
    assert [e["nodes"] for e in out["equilibrium_pd"]] == [e["nodes"] for e in out["equilibrium"]]
    # the sequence of a cut's updates, with the two-grid and with the kept factor
    seq = {e["preconditioner"]: e for e in out["equilibrium_sequence"]}
    assert set(seq) == {"twogrid", "factor"} and seq["factor"]["factorisations"] >= 1
    assert all(e["ms_per_step"] > 0 and e["iterations_mean"] > 0 for e in seq.values())


def test_unsupported_object_is_refused():
    from viscut.scenario import ScenarioError, apply_overrides, default_scenario

    with pytest.raises(ScenarioError) as e:
        apply_overrides(default_scenario(), {"object": {"fixed": "none"}})
    assert any(p.startswith("object.fixed:") and "unsupported" in p for p in e.value.problems)


def test_a_folder_given_as_a_file_and_a_file_with_a_bom(tmp_path, capsys):
    """A folder where a file belongs says so (it said "no such file"); a scenario saved with a
    UTF-8 byte-order mark (Windows editors) reads like any other."""
    from viscut.cli import main

    assert main(["run", "--scenario", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.strip() == f"scenario error: {tmp_path}: a folder, not a file"
    assert main(["detect", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == f"error: IMAGE: {tmp_path}: a folder, not an image"
    f = tmp_path / "bom.toml"
    f.write_bytes("\ufeffseed = 3\n".encode("utf-8"))
    assert main(["scenario", "show", "--scenario", str(f)]) == 0
    assert "seed = 3" in capsys.readouterr().out


def test_a_closed_pipe_ends_quietly(tmp_path):
    """``viscut detect img.png | true``: the reader is gone before the output is written; the
    command ends with exit 0 and nothing on stderr (before, a BrokenPipeError traceback)."""
    img = tmp_path / "f.png"
    assert main(["render", "--out", str(img)]) == 0
    p = subprocess.run(
        f"'{sys.executable}' -m viscut.cli detect '{img}' | true; echo ${{PIPESTATUS[0]}}",
        shell=True,
        executable="/bin/bash",
        capture_output=True,
        text=True,
    )
    assert p.stdout.strip() == "0", p.stdout
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr


def test_calibrate_refuses_to_overwrite_without_force(tmp_path, capsys):
    """``calibrate --out`` refuses an existing file before any work (exit 2, naming --out), as
    ``run --out`` refuses a non-empty folder; a folder is refused too."""
    out = tmp_path / "calib.toml"
    out.write_text("# mine\n")
    assert main(["calibrate", str(tmp_path / "no-recording"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "exists (use --force" in err
    assert out.read_text() == "# mine\n"
    assert main(["calibrate", str(tmp_path / "no-recording"), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    # with --force the next check speaks: the recording
    assert main(["calibrate", str(tmp_path / "no-recording"), "--out", str(out), "--force"]) == 2
    assert "--out" not in capsys.readouterr().err


def test_every_scenario_field_is_described_once_for_the_help_and_the_docs(capsys):
    """The schema's descriptions are the one source: every field has one, and the help text
    and the reference page show each key with it."""
    from viscut.scenario import UNITS, schema_fields, scenario_reference

    fields = schema_fields()
    leaves = [(k, f) for k, f, table in fields if not table]
    assert len(leaves) > 90
    missing = [k for k, f, _ in fields if not (f.description or "").strip()]
    assert missing == []
    with pytest.raises(SystemExit) as exc:
        main(["scenario", "--help"])
    assert exc.value.code == 0
    help_text = capsys.readouterr().out
    md = scenario_reference(markdown=True)
    for key, f in leaves:
        table, _, name = key.rpartition(".")
        first_words = " ".join(f.description.split()[:4])
        assert f"  {name} = " in help_text, key
        assert first_words in " ".join(help_text.split()), key
        row = next((ln for ln in md.splitlines() if ln.startswith(f"| `{name}` |") and first_words in ln), None)
        assert row is not None, key
        if key in UNITS:
            assert f"| {UNITS[key]} |" in row, key
    # a table's keys sit under its own header in the help
    block = help_text.split("[controller]")[1].split("\n[")[0]
    assert "  lambda = 10.0" in block and "unit 1/s" in block and "accepts > 0" in block
    assert "'rls'" in help_text.split("[estimator]")[1].split("\n[")[0]
    assert UNITS["controller.lambda"] == "1/s" and UNITS["camera.fx"] == "px" and "object.lattice" not in UNITS


def test_the_docs_page_is_generated_from_the_schema():
    from pathlib import Path

    import importlib.util

    root = Path(__file__).parent.parent
    spec = importlib.util.spec_from_file_location("hooks", root / "tools" / "mkdocs_hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    page = (root / "docs" / "scenario.md").read_text()
    assert hooks.MARKER in page
    out = hooks.on_page_markdown(page, None, {"repo_url": ""}, None)
    assert hooks.MARKER not in out and "## `[calibration]`" in out and "| `table_sd` |" in out


def test_the_docs_home_page_is_the_readme():
    import importlib.util
    from pathlib import Path

    root = Path(__file__).parent.parent
    spec = importlib.util.spec_from_file_location("hooks", root / "tools" / "mkdocs_hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    out = hooks.on_page_markdown((root / "docs" / "index.md").read_text(), None, {"repo_url": "https://x/y"}, None)
    readme = (root / "README.md").read_text()
    assert out.rstrip().splitlines()[0] == readme.splitlines()[0]
    assert len(out.rstrip().splitlines()) == len(readme.rstrip().splitlines())
    assert "](docs/" not in out and "](design.md)" in out and "](changelog.md)" in out
