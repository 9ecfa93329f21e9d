"""`viscut sweep`: validation, a local Ray run, resume, timeouts, and results equal to single
runs (issue #17)."""

from __future__ import annotations

import json
import textwrap

import pytest

from viscut.cli import main

SHORT_BASE = textwrap.dedent("""
    [base]
    preset = "exact"
    set = ["path.points=[[-0.02, 0.0], [0.0, 0.003], [0.02, 0.0]]", "path.approach=0.4", "path.plunge=0.5",
           "path.duration=1.5", "path.withdraw=0.3", "object.markers.count=4"]
""")


def write(tmp_path, body: str, name="s.toml"):
    p = tmp_path / name
    p.write_text(SHORT_BASE + textwrap.dedent(body), encoding="utf-8")
    return p


@pytest.mark.parametrize(
    "body, expected",
    [
        ("[[axis]]\nkey = 'camera.zoom'\nvalues = [1.0]\n", "axis[0].key: 'camera.zoom' is not a scenario field"),
        ("[[axis]]\nkey = 'camera.fx'\nvalues = [600.0, -5.0]\n", "axis camera.fx: value -5: camera.fx: must be >= 1"),
        ("[[axis]]\nkey = 'camera.fx'\nrange = [500.0]\ncount = 3\n", "axis camera.fx.range[1]: required"),
        (
            "[[axis]]\nkey = 'camera.fx'\ndistribution = 'uniform'\nlow = 1.0\nhigh = 2.0\n",
            "axis camera.fx: a distribution needs combine.mode = 'random'",
        ),
        ("[combine]\nseeds = 0\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n", "combine.seeds"),
        ("[run]\nvideos = true\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n", "run.videos: unknown key"),
        # found by fuzzing: a string or a list here was a traceback, a negative or NaN duration
        # failed every point, a boolean ran them for 1 s
        (
            "[run]\nduration = 'abc'\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n",
            "run.duration: input should be a valid number, got 'abc'",
        ),
        (
            "[run]\nduration = nan\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n",
            "run.duration: input should be a finite number",
        ),
        (
            "[run]\nduration = 1e-9\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n",
            "run.duration: must be at least one control period (0.001 s)",
        ),
        ("[run]\nduration = true\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n", "run.duration"),
        (
            "[run]\ntimeout = [1]\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n",
            "run.timeout: input should be a valid number",
        ),
        ("[run]\ntimeout = -2.0\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n", "run.timeout"),
        (
            "[run]\nvideo = 1\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n",
            "run.video: input should be a valid boolean",
        ),
        ("[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\nrange = [1.0, 2.0]\n", "axis camera.fx: give exactly one"),
        (
            "[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\nlabels = ['a', 'b']\n",
            "axis camera.fx.labels: one label per value",
        ),
        ("[[axis]]\nkey = 'camera.fx'\nrange = [500.0, 600.0]\n", "axis camera.fx: range needs count"),
        ("[combine]\nmode = 'random'\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n", "combine.count: random mode"),
        (
            "[combine]\nmode = 'random'\ncount = 2\n[[axis]]\nkey = 'camera.fx'\ndistribution = 'loguniform'\n"
            "low = 0.0\nhigh = 1.0\n",
            "axis camera.fx: loguniform needs 0 < low < high",
        ),
        (
            "[combin]\nmode = 'grid'\n[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n",
            "combin: unknown key; did you mean 'combine'?",
        ),
    ],
)
def test_bad_sweep_files_name_the_axis(tmp_path, capsys, body, expected):
    code = main(["sweep", str(write(tmp_path, body)), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert any(ln.startswith(f"sweep error: {expected}") for ln in err.splitlines()), err
    assert not (tmp_path / "o" / "results.csv").exists()


def test_grid_random_and_seeds_make_the_points(tmp_path):
    from viscut.sweep import load_sweep

    sw = load_sweep(
        write(
            tmp_path,
            """
        [combine]
        seeds = [0, 4]
        [[axis]]
        key = "noise.pixel_sigma"
        range = [0.0, 0.5]
        count = 3
        [[axis]]
        key = "calibration"
        values = [{mode = "given"}, {mode = "online", focal = 0.01}]
        labels = ["given", "online 1 %"]
    """,
        )
    )
    assert len(sw.points) == 3 * 2 * 2 and len({p.id for p in sw.points}) == 12
    assert {p.scenario.noise.pixel_sigma for p in sw.points} == {0.0, 0.25, 0.5}
    assert {p.scenario.seed for p in sw.points} == {0, 4}
    assert {p.labels["calibration"] for p in sw.points} == {"given", "online 1 %"}
    sw = load_sweep(
        write(
            tmp_path,
            """
        [combine]
        mode = "random"
        count = 5
        [[axis]]
        key = "object.stiffness"
        distribution = "loguniform"
        low = 10.0
        high = 40.0
    """,
        )
    )
    k = [p.scenario.object.stiffness for p in sw.points]
    assert len(k) == 5 and all(10.0 <= v <= 40.0 for v in k) and len(set(k)) == 5


@pytest.mark.slow
@pytest.mark.long
def test_sweep_on_ray_resumes_and_matches_single_runs(tmp_path):
    """Two points on a local Ray instance; the same scenario run alone gives the same metrics;
    a point killed by the timeout is recorded, and the resumed sweep runs only that one."""
    import pyarrow.parquet as pq

    from conftest import run_cli
    from viscut.sweep import load_sweep

    f = write(
        tmp_path,
        """
        [[axis]]
        key = "object.stiffness"
        values = [20.0, 40.0]
        [metrics]
        collect = ["cut.depth_error_mm.rms", "image_error_px.rms", "object.springs_cut"]
        [run]
        duration = 1.2
    """,
    )
    out = tmp_path / "sw"
    assert main(["sweep", str(f), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["object.stiffness"] for r in rows] == [20.0, 40.0]
    assert all(r["status"] == "completed" and r["wall_time_s"] > 0 for r in rows)
    assert (out / "summary.md").read_text().count("| 20 |") == 1
    assert any((out / "plots").glob("*.png"))
    # each row's metric columns are its point's metrics.json, read here by hand
    for row in rows:
        m = json.loads((out / "points" / row["id"] / "metrics.json").read_text())
        assert row["cut.depth_error_mm.rms"] == m["cut"]["depth_error_mm"]["rms"]
        assert row["image_error_px.rms"] == m["image_error_px"]["rms"]
        assert row["object.springs_cut"] == float(m["object"]["springs_cut"]) and row["object.springs_cut"] > 0
    # the same scenario and seed run alone by `viscut run`: identical metrics (timing aside)
    sw = load_sweep(f)
    (tmp_path / "p1.toml").write_text((out / "points" / sw.points[1].id / "scenario.toml").read_text())
    r = run_cli(
        "run",
        "--scenario",
        str(tmp_path / "p1.toml"),
        "--duration",
        "1.2",
        "--no-video",
        "--out",
        str(tmp_path / "alone"),
    )
    assert r.returncode == 0, r.stderr
    alone = json.loads((tmp_path / "alone" / "metrics.json").read_text())
    swept = json.loads((out / "points" / sw.points[1].id / "metrics.json").read_text())
    alone.pop("timing"), swept.pop("timing"), swept.pop("_wall_time_s", None)
    assert swept == alone
    # a timeout kills a point; finished points are not run again
    g = write(
        tmp_path,
        """
        [[axis]]
        key = "object.stiffness"
        values = [20.0, 40.0, 30.0]
        [metrics]
        collect = ["cut.depth_error_mm.rms"]
        [run]
        duration = 1.2
    """,
        "g.toml",
    )
    kept = (out / "points" / sw.points[0].id / "metrics.json").stat().st_mtime_ns
    code = main(["sweep", str(g), "--out", str(out), "--workers", "1", "--timeout", "0.5", "--no-progress"])
    assert code == 1
    rows = {r["object.stiffness"]: r for r in pq.read_table(out / "results.parquet").to_pylist()}
    assert rows[30.0]["status"].startswith("timeout") and rows[20.0]["status"] == "completed"
    assert (out / "points" / sw.points[0].id / "metrics.json").stat().st_mtime_ns == kept
    assert main(["sweep", str(g), "--out", str(out), "--workers", "1", "--no-progress"]) == 0
    rows = {r["object.stiffness"]: r for r in pq.read_table(out / "results.parquet").to_pylist()}
    assert rows[30.0]["status"] == "completed"
    assert (out / "points" / sw.points[0].id / "metrics.json").stat().st_mtime_ns == kept


def test_summary_gives_the_median_and_worst_per_axis_value(tmp_path):
    """summarise() on hand-made rows: per value of each axis, the median and the largest of each
    metric over the completed points, the count of points that did not complete, and the list
    of those points with their status."""
    from viscut.sweep import load_sweep, summarise

    sw = load_sweep(
        write(
            tmp_path,
            """
        [[axis]]
        key = "object.stiffness"
        values = [20.0, 40.0]
        [[axis]]
        key = "noise.pixel_sigma"
        values = [0.0, 0.5]
        [metrics]
        collect = ["cut.depth_error_mm.rms"]
    """,
        )
    )
    rows = []
    vals = {(20.0, 0.0): 0.1, (20.0, 0.5): 0.3, (40.0, 0.0): 0.2, (40.0, 0.5): None}
    for i, ((k, n), v) in enumerate(vals.items()):
        rows.append(
            {
                "id": f"p{i}",
                "object.stiffness": k,
                "noise.pixel_sigma": n,
                "seed": 0,
                "status": "completed" if v is not None else "failed: boom",
                "cut.depth_error_mm.rms": v,
            }
        )
    rows.append(
        {
            "id": "p4",
            "object.stiffness": 20.0,
            "noise.pixel_sigma": 0.5,
            "seed": 1,
            "status": "completed",
            "cut.depth_error_mm.rms": 0.5,
        }
    )
    md = summarise(sw, rows)
    assert "4 completed, 1 not" in md
    # stiffness 20: 0.1, 0.3, 0.5 -> median 0.3, worst 0.5; stiffness 40: 0.2 only (one failed)
    assert "| 20 | 3 | 0 | 0.3 / 0.5 |" in md
    assert "| 40 | 2 | 1 | 0.2 / 0.2 |" in md
    # noise 0: 0.1, 0.2 -> median 0.15; noise 0.5: 0.3, 0.5 (one failed) -> 0.4 / 0.5
    assert "| 0 | 2 | 0 | 0.15 / 0.2 |" in md
    assert "| 0.5 | 3 | 1 | 0.4 / 0.5 |" in md
    assert "- `p3` (object.stiffness = 40.0, noise.pixel_sigma = 0.5, seed 0): failed: boom" in md


def test_the_shipped_example_sweep_is_valid():
    from pathlib import Path

    from viscut.sweep import load_sweep

    sw = load_sweep(Path(__file__).parent.parent / "examples" / "sweeps" / "calibration.toml")
    assert len(sw.points) == 4 * 2 * 3
    focal = sorted({p.scenario.calibration.focal for p in sw.points})
    assert focal == [0.0, 0.005, 0.01, 0.02]


def test_the_convergence_sweeps_vary_a_field_the_default_leaves_unset():
    """object.plant_refine and belief.* are unset in the default scenario (so that its hash
    stays what it was): an axis may still vary them."""
    from pathlib import Path

    from viscut.sweep import load_sweep

    ex = Path(__file__).parent.parent / "examples" / "sweeps"
    sw = load_sweep(ex / "plant_convergence.toml")
    assert [p.scenario.object.refine for p in sw.points] == [1, 2, 3]
    sw = load_sweep(ex / "plant_convergence_fem.toml")
    assert [p.scenario.object.refine for p in sw.points] == [1, 2]
    assert {p.scenario.object.model for p in sw.points} == {"fem"}


def test_an_address_where_no_cluster_listens_is_refused(tmp_path, capsys):
    f = write(tmp_path, "[[axis]]\nkey = 'camera.fx'\nvalues = [600.0]\n")
    code = main(["sweep", str(f), "--out", str(tmp_path / "o"), "--address", "127.0.0.1:1"])
    err = capsys.readouterr().err
    assert code == 2 and "sweep error: --address: nothing answers at 127.0.0.1:1" in err
