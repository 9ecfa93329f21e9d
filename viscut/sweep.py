"""``viscut sweep``: robustness studies over many scenario points, run on Ray.

A sweep file (TOML) says what to vary and what to collect::

    name = "calibration"
    [base]                      # the scenario every point starts from
    scenario = "setup.toml"     # optional, relative to the sweep file
    preset = "lab"              # optional
    set = ["path.duration=4.0"] # optional, --set syntax
    [combine]
    mode = "grid"               # "grid": every combination; "random": count draws
    count = 10                  # random only
    seed = 0                    # random only: the sampling seed
    seeds = 3                   # scenario seeds per point (0, 1, 2), or a list [0, 5]
    [[axis]]                    # one table per axis; key: a scenario field (dotted path)
    key = "noise.pixel_sigma"
    values = [0.0, 0.5]         # a list of values (any TOML value valid for the field) ...
    labels = ["none", "0.5 px"] # optional names for the values
    [[axis]]
    key = "calibration.focal"
    range = [0.0, 0.05]         # ... or a range with a count ...
    count = 3
    [[axis]]
    key = "object.stiffness"
    distribution = "loguniform" # ... or a distribution (random mode): uniform, loguniform, normal
    low = 10.0                  # (normal: mean, sd)
    high = 60.0
    [metrics]
    collect = ["cut.depth_error_mm.rms", "cut.path_deviation_mm.rms"]
    [run]
    video = false
    duration = 0.0              # s; 0 = the whole run
    timeout = 0.0               # s per point; 0 = none

Every point's scenario is resolved and validated before anything runs (exit 2, one line
naming the axis). Each point writes its run folder ``DIR/points/<id>/`` (``id``: the resolved
scenario's hash, which includes its seed) and a row of ``results.parquet`` / ``results.csv``
(the axis values, seed, status, the collected metrics, wall time). A failing point, or one
that exceeds the timeout, is recorded with its status and never stops the sweep; the same
command again resumes, skipping points whose folder holds a finished ``metrics.json``.
``summary.md`` gives the median and worst of each metric per axis value, and ``plots/`` each
metric against each numeric axis.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from viscut.console import one_thread_env, progress_bar
from viscut.errors import RunFailed, did_you_mean, not_a_file, one_line
from viscut.runner import duration_problem
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from viscut.scenario import (
    UNITS,
    Scenario,
    ScenarioError,
    apply_overrides,
    apply_preset,
    default_scenario,
    dumps_scenario,
    format_validation_error,
    get_dotted,
    load_scenario,
    parse_set,
    scenario_sha256,
    schema_fields,
    to_dict,
)

__all__ = ["SweepError", "SweepFile", "Sweep", "Point", "load_sweep", "run_sweep", "summarise"]


class SweepError(ValueError):
    """A bad sweep file: one ``"where: reason"`` line per problem."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("\n".join(problems))


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple[Any, ...]
    labels: tuple[str, ...]
    distribution: dict[str, Any] | None = None  # random mode: drawn instead of listed


@dataclass(frozen=True)
class Point:
    """One run: its axis values (by key), labels, the scenario seed and the resolved scenario."""

    values: dict[str, Any]
    labels: dict[str, str]
    seed: int
    scenario: Scenario

    @property
    def id(self) -> str:
        return scenario_sha256(self.scenario)[:16]


@dataclass
class Sweep:
    name: str
    axes: list[Axis]
    points: list[Point]
    metrics: list[str]
    video: bool = False
    duration: float | None = None
    timeout: float | None = None
    source: Path | None = None
    mode: str = "grid"  # how the points were combined (``combine.mode``)


class _SweepBlock(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SweepBase(_SweepBlock):
    """``[base]``: the scenario every point starts from."""

    scenario: str | None = Field(None, description="a scenario file, relative to the sweep file")
    preset: str | None = Field(None, description="a preset merged over it")
    set: list[str] = Field([], description="overrides in --set syntax (KEY=VALUE)")


class SweepCombine(_SweepBlock):
    """``[combine]``: how the axes' values combine into points."""

    mode: Literal["grid", "random"] = Field("grid", description="'grid': every combination; 'random': `count` draws")
    count: Annotated[int, Field(ge=1)] | None = Field(None, description="random mode: the number of draws")
    seed: Annotated[int, Field(ge=0)] = Field(0, description="random mode: the sampling seed")
    seeds: Any = Field(
        1, validate_default=True, description="scenario seeds per point: a count n (seeds 0..n-1) or a list of seeds"
    )

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v: Any) -> list[int]:
        if isinstance(v, int) and not isinstance(v, bool) and v >= 1:
            return list(range(v))
        if isinstance(v, list) and v and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v):
            return list(v)
        raise ValueError(f"a count >= 1 or a list of seeds >= 0, got {v!r}")

    @model_validator(mode="after")
    def _count(self) -> "SweepCombine":
        if self.mode == "random" and self.count is None:
            raise ValueError("count: random mode needs count >= 1")
        return self


class SweepAxis(_SweepBlock):
    """``[[axis]]``: one scenario field and the values it takes: a list, a range with a
    count, or (random mode) a distribution."""

    key: str = Field(description="the scenario field, as a dotted path")
    values: list[Any] | None = Field(None, min_length=1, description="the values (any TOML value valid for the field)")
    range: tuple[float, float] | None = Field(None, description="[low, high], with `count` values evenly spaced")
    count: Annotated[int, Field(ge=1)] | None = Field(None, description="the number of values in `range`")
    labels: list[str] | None = Field(None, description="names for the values, one per value")
    distribution: Literal["uniform", "loguniform", "normal"] | None = Field(
        None, description="random mode: draw the value from this distribution"
    )
    low: float | list[float] | None = Field(
        None, description="uniform and loguniform: the lower bound (uniform: a list for a vector field)"
    )
    high: float | list[float] | None = Field(
        None, description="uniform and loguniform: the upper bound (uniform: a list for a vector field)"
    )
    mean: float | None = Field(None, description="normal: the mean")
    sd: float | None = Field(None, description="normal: the standard deviation")

    @model_validator(mode="after")
    def _one_kind(self) -> "SweepAxis":
        kinds = [k for k in ("values", "range", "distribution") if getattr(self, k) is not None]
        if len(kinds) != 1:
            raise ValueError("give exactly one of values, range (with count) or distribution")
        if self.range is not None and self.count is None:
            raise ValueError("range needs count >= 1")
        if self.distribution is not None:
            need = ("mean", "sd") if self.distribution == "normal" else ("low", "high")
            if any(getattr(self, k) is None for k in need):
                raise ValueError(f"{self.distribution} needs {' and '.join(need)}")
            lo, hi = self.low, self.high
            if isinstance(lo, list) or isinstance(hi, list):
                if self.distribution != "uniform" or not (
                    isinstance(lo, list) and isinstance(hi, list) and len(lo) == len(hi) > 0
                ):
                    raise ValueError("low, high: lists only for a uniform distribution, both of one length")
                if not all(a <= b for a, b in zip(lo, hi)):
                    raise ValueError("low, high: each low must be <= its high")
            elif self.distribution == "loguniform" and not 0 < lo < hi:  # type: ignore[operator]
                raise ValueError("loguniform needs 0 < low < high")
        n = len(self.values) if self.values is not None else (self.count if self.range is not None else 0)
        if self.labels is not None and len(self.labels) != n:
            raise ValueError("labels: one label per value")
        return self


class SweepMetrics(_SweepBlock):
    """``[metrics]``: what each point's row collects."""

    collect: list[str] = Field(
        ["cut.depth_error_mm.rms", "cut.path_deviation_mm.rms", "image_error_px.rms_last_2s"],
        description="dotted paths into metrics.json",
    )


class SweepRun(_SweepBlock):
    """``[run]``: how each point runs."""

    video: bool = Field(False, description="write each point's video")
    duration: Annotated[float, Field(ge=0)] = Field(
        0.0, description="simulated seconds per point (s); 0: the whole run"
    )
    timeout: Annotated[float, Field(ge=0)] = Field(0.0, description="wall seconds per point (s); 0: none")


class SweepFile(_SweepBlock):
    """A sweep file, as TOML: what to vary and what to collect (the module docstring)."""

    name: str | None = Field(None, description="the sweep's name (default: the file's stem)")
    base: SweepBase = SweepBase()
    combine: SweepCombine = SweepCombine()
    axis: list[SweepAxis] = Field([], description="the axes")
    metrics: SweepMetrics = SweepMetrics()
    run: SweepRun = SweepRun()


def _sweep_problems(exc: ValidationError, d: dict[str, Any]) -> list[str]:
    """The sweep file's validation errors, an axis named by its key where it has one."""
    raw = d.get("axis")
    axes: list[Any] = raw if isinstance(raw, list) else []
    out = []
    for e in exc.errors():
        line = format_validation_error(e, SweepFile)
        loc = e["loc"]
        if len(loc) >= 2 and loc[0] == "axis" and isinstance(loc[1], int) and loc[1] < len(axes):
            key = axes[loc[1]].get("key") if isinstance(axes[loc[1]], dict) else None
            if isinstance(key, str):
                line = line.replace(f"axis[{loc[1]}]", f"axis {key}", 1)
        out.append(line)
    return out


def _nested(key: str, value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _is_field(s: Scenario, key: str) -> bool:
    """A key of the scenario's values, or of its schema (an optional field unset in ``s``)."""
    if key in _schema_keys():
        return True
    node: Any = to_dict(s)
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def _label(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, dict):
        return json.dumps(v, sort_keys=True)
    if isinstance(v, list) and all(isinstance(x, float) for x in v):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return str(v)


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file; every point's scenario is resolved here."""
    p = Path(path)
    if not p.is_file():
        raise SweepError([f"{p}: " + not_a_file(p)])
    try:
        d = tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SweepError([f"{p}: {e}"]) from None
    return sweep_from_dict(d, p.parent, p)


def sweep_from_dict(d: dict[str, Any], base_dir: Path = Path("."), source: Path | None = None) -> Sweep:
    """Validate a sweep file's contents (:class:`SweepFile`, then each axis key against the
    scenario, the metrics against metrics.json's keys) and resolve every point."""
    try:
        f = SweepFile.model_validate_json(json.dumps(d), strict=True)
    except ValidationError as exc:
        raise SweepError(_sweep_problems(exc, d)) from None
    scen = _base_scenario(f, base_dir)
    problems: list[str] = []
    axes = _axes(f, scen, problems)
    metrics = list(f.metrics.collect)
    from viscut.report import metric_problem

    for i, m in enumerate(metrics):
        if (why := metric_problem(m)) is not None:
            problems.append(f"metrics.collect[{i}]: {why}")
    duration = f.run.duration or None  # 0: the whole run
    if duration is not None and (why := duration_problem(duration, scen)) is not None:
        problems.append(f"run.duration: {why}")
    timeout = f.run.timeout or None  # 0: no timeout
    if problems:
        raise SweepError(problems)
    points = _points(scen, _combinations(f, axes), f.combine.seeds)
    name = f.name or (source.stem if source else "sweep")
    return Sweep(name, axes, points, metrics, f.run.video, duration, timeout, source, f.combine.mode)


def _base_scenario(f: SweepFile, base_dir: Path) -> Scenario:
    """The scenario every point starts from: the base file (or the default), its preset and
    its ``set`` overrides."""
    try:
        scen = load_scenario(base_dir / f.base.scenario) if f.base.scenario else default_scenario()
        if f.base.preset:
            scen = apply_preset(scen, f.base.preset, "preset")
        if f.base.set:
            scen = apply_overrides(scen, parse_set(list(f.base.set)))
    except ScenarioError as e:
        raise SweepError([f"base: {m}" for m in e.problems]) from None
    return scen


def _schema_keys() -> set[str]:
    return {k for k, _, _ in schema_fields()}


def _scenario_keys(node: Any, prefix: str = "") -> list[str]:
    """Every dotted key of a scenario's dict, tables and leaves."""
    out: list[str] = []
    if isinstance(node, dict):
        for k, v in node.items():
            key = f"{prefix}{k}"
            out.append(key)
            out += _scenario_keys(v, key + ".")
    return out


def _axes(f: SweepFile, scen: Scenario, problems: list[str]) -> list[Axis]:
    """The sweep's axes, each checked against the scenario; what is wrong goes to
    ``problems``."""
    axes: list[Axis] = []
    mode = f.combine.mode
    for i, a in enumerate(f.axis):
        if not _is_field(scen, a.key):
            hint = did_you_mean(a.key, sorted(set(_scenario_keys(to_dict(scen))) | _schema_keys()))
            problems.append(f"axis[{i}].key: {a.key!r} is not a scenario field{hint}")
            continue
        where = f"axis {a.key}"
        if a.key == "seed":
            problems.append(f"{where}: vary seeds with combine.seeds")
            continue
        dist = None
        if a.values is not None:
            vals = list(a.values)
        elif a.range is not None:
            n = a.count or 1
            vals = [float(x) for x in np.linspace(a.range[0], a.range[1], n)] if n > 1 else [float(a.range[0])]
        else:
            if mode != "random":
                problems.append(f"{where}: a distribution needs combine.mode = 'random'")
                continue
            dist = {
                k: getattr(a, k) for k in ("distribution", "low", "high", "mean", "sd") if getattr(a, k) is not None
            }
            vals = []
        labels = tuple(a.labels) if a.labels else tuple(_label(v) for v in vals)
        axes.append(Axis(a.key, tuple(vals), labels, dist))
    if not f.axis and not problems:
        problems.append("axis: a sweep needs at least one [[axis]]")
    return axes


def _combinations(f: SweepFile, axes: list[Axis]) -> list[dict[str, tuple[Any, str]]]:
    """Every point's (value, label) per axis: the grid's product, or ``combine.count`` random
    draws (``combine.seed``)."""
    combos: list[dict[str, tuple[Any, str]]] = []
    if f.combine.mode == "grid":
        for vs in itertools.product(*[list(zip(a.values, a.labels)) for a in axes]):
            combos.append({a.key: v for a, v in zip(axes, vs)})
        return combos
    rng = np.random.default_rng(f.combine.seed)
    for _ in range(f.combine.count or 1):
        c = {}
        for ax in axes:
            if ax.distribution is None:
                j = int(rng.integers(len(ax.values)))
                c[ax.key] = (ax.values[j], ax.labels[j])
            else:
                v = _draw(ax.distribution, rng)
                c[ax.key] = (v, _label(v) if isinstance(v, list) else f"{v:.4g}")
        combos.append(c)
    return combos


def _points(scen: Scenario, combos: list[dict[str, tuple[Any, str]]], seeds: list[int]) -> list[Point]:
    """Each combination at each seed, its scenario resolved (a value the scenario refuses is
    named by its axis)."""
    points: list[Point] = []
    bad: dict[str, str] = {}
    for c in combos:
        over: dict[str, Any] = {}
        for k, (v, _) in c.items():
            over = _merge(over, _nested(k, v))
        for sd in seeds:
            try:
                sc = apply_overrides(scen, _merge(over, {"seed": sd}))
            except ScenarioError as e:
                for m in e.problems:
                    k = next((k for k in c if m.startswith(k)), None) or ", ".join(c)
                    bad.setdefault(f"axis {k}: value {_label(c[k][0]) if k in c else ''}".rstrip(), m)
                continue
            points.append(Point({k: v for k, (v, _) in c.items()}, {k: lab for k, (_, lab) in c.items()}, sd, sc))
    if bad:
        raise SweepError([f"{k}: {m}" for k, m in bad.items()])
    return points


def _draw(dist: dict[str, Any], rng: np.random.Generator) -> float | list[float]:
    kind = dist["distribution"]
    if kind == "uniform":
        if isinstance(dist["low"], list):  # a vector field: each component in its own range
            return [float(v) for v in rng.uniform(dist["low"], dist["high"])]
        return float(rng.uniform(dist["low"], dist["high"]))
    if kind == "loguniform":
        return float(np.exp(rng.uniform(np.log(dist["low"]), np.log(dist["high"]))))
    return float(rng.normal(dist["mean"], dist["sd"]))


def _finished(folder: Path) -> dict[str, Any] | None:
    p = folder / "metrics.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def _run_point(scenario_toml: str, folder: str, video: bool, duration: float | None) -> dict[str, Any]:
    """Ray task: one point into its run folder (imports inside: runs in a worker process)."""
    import cv2

    from viscut.runner import run_to_folder
    from viscut.scenario import loads_scenario

    cv2.setNumThreads(1)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        # inline frames: the sweep's workers already fill the cores (and a Ray worker is not a
        # process to fork)
        m = run_to_folder(
            loads_scenario(scenario_toml), out, video=video, progress=False, duration=duration, frame_path="inline"
        )
    except ScenarioError as e:  # refused by the checks that need the built model
        m = {"status": "refused: " + "; ".join(e.problems)}
        (out / "metrics.json").write_text(json.dumps(m, indent=2) + "\n", encoding="utf-8")
    except RunFailed:  # its setup failed: run_to_folder wrote the metrics.json that says so
        m = _finished(out) or {"status": "failed: setup"}
    except Exception as e:  # a point never stops the sweep
        m = {"status": f"failed: {type(e).__name__}: {one_line(e)}"}
        (out / "metrics.json").write_text(json.dumps(m, indent=2) + "\n", encoding="utf-8")
    m["_wall_time_s"] = time.perf_counter() - t0
    return m


def _row(
    sw: Sweep, pt: Point, m: dict[str, Any] | None, status: str | None = None, wall: float | None = None
) -> dict[str, Any]:
    row: dict[str, Any] = {"id": pt.id}
    for a in sw.axes:
        v = pt.values[a.key]
        row[a.key] = v if isinstance(v, (int, float, str, bool)) else pt.labels[a.key]
    row["seed"] = pt.seed
    row["status"] = status if status is not None else (m or {}).get("status", "missing")
    for k in sw.metrics:
        v = get_dotted(m or {}, k)
        row[k] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None
    row["wall_time_s"] = wall if wall is not None else get_dotted(m or {}, "timing.wall_time_s")
    return row


def _write_tables(rows: list[dict[str, Any]], out: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not rows:
        return
    cols = list(rows[0].keys())
    with open(out / "results.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    pq.write_table(pa.Table.from_pylist(rows), out / "results.parquet")


class _Progress:
    def __init__(self, total: int, enabled: bool, tty: bool = True):
        self.total, self.enabled, self.tty = total, enabled, tty
        self.t0 = time.perf_counter()
        self.done = self.failed = self.running = 0
        self.times: list[float] = []
        self._said = -1  # points done at the last line written (no terminal)

    def show(self) -> None:
        if not self.enabled:
            return
        if not self.tty:  # a log: one line per point done, no redraws
            if self.done != self._said:
                self._said = self.done
                took = time.perf_counter() - self.t0
                sys.stderr.write(f"  {self.done}/{self.total} done, {self.failed} failed ({took:.0f} s)\n")
                sys.stderr.flush()
            return
        left = ""
        if self.times and self.done < self.total:
            rate = (time.perf_counter() - self.t0) / max(self.done, 1)
            left = f", ~{rate * (self.total - self.done):.0f} s left"
        progress_bar(
            self.done / max(self.total, 1),
            f"{self.done}/{self.total} done, {self.failed} failed, {self.running} running{left}   ",
        )

    def end(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


def run_sweep(
    sw: Sweep,
    out: Path,
    workers: int | None = None,
    address: str | None = None,
    timeout: float | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every point not already finished in ``out``; write the tables, summary and plots."""
    import ray

    out = Path(out)
    (out / "points").mkdir(parents=True, exist_ok=True)
    timeout = timeout if timeout is not None else sw.timeout
    rows: dict[str, dict[str, Any]] = {}
    todo: list[Point] = []
    seen: set[str] = set()
    for pt in sw.points:
        if pt.id in seen:  # the same resolved scenario twice (e.g. an axis value equal to the base)
            continue
        seen.add(pt.id)
        m = _finished(out / "points" / pt.id)
        if m is not None and not str(m.get("status", "")).startswith("timeout"):
            rows[pt.id] = _row(sw, pt, m, wall=m.get("_wall_time_s", get_dotted(m, "timing.wall_time_s")))
        else:
            todo.append(pt)
    pts = {pt.id: pt for pt in sw.points}
    prog = _Progress(len(seen), progress, sys.stderr.isatty())
    prog.done = len(rows)
    if todo:
        _start_ray(address, workers)
        try:
            _run_on_ray(sw, out, todo, pts, rows, prog, timeout)
        finally:
            prog.end()
            ray.shutdown()
    table = _ordered(sw, rows)
    _write_tables(table, out)
    (out / "summary.md").write_text(summarise(sw, table), encoding="utf-8")
    plot_sweep(sw, table, out / "plots")
    return table


def _start_ray(address: str | None, workers: int | None) -> None:
    """Join the Ray cluster at ``address``, or start a local one of ``workers`` CPUs (default
    the cores), each worker's BLAS, OpenMP and numba on one thread."""
    import os

    import ray

    if address:
        _reachable(address)
        try:
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        except Exception as e:  # no cluster there
            raise SweepError([f"--address: cannot join a Ray cluster at {address!r} ({one_line(e, 200)})"]) from None
        return
    n = workers or os.cpu_count() or 1
    # one core per point: keep BLAS, OpenMP and numba in each worker to one thread, or two
    # points on two cores fight over four threads
    ray.init(
        num_cpus=n,
        include_dashboard=False,
        ignore_reinit_error=True,
        log_to_driver=False,
        configure_logging=False,
        runtime_env={"env_vars": one_thread_env()},
    )


def _run_on_ray(
    sw: Sweep,
    out: Path,
    todo: list[Point],
    pts: dict[str, Point],
    rows: dict[str, dict[str, Any]],
    prog: "_Progress",
    timeout: float | None,
) -> None:
    """The points ``todo`` on Ray, as many at a time as it has CPUs; each row into ``rows``
    and the tables written as it ends; a point past ``timeout`` s is killed and says so."""
    import ray

    task = ray.remote(num_cpus=1, max_retries=0)(_run_point)
    started: dict[Any, tuple[str, float]] = {}
    pending = list(todo)
    cap = int(ray.available_resources().get("CPU", 1)) or 1
    while pending or started:
        while pending and len(started) < cap:
            pt = pending.pop(0)
            ref = task.remote(dumps_scenario(pt.scenario), str(out / "points" / pt.id), sw.video, sw.duration)
            started[ref] = (pt.id, time.perf_counter())
        prog.running = len(started)
        prog.show()
        ready, _ = ray.wait(list(started), num_returns=1, timeout=0.5)
        now = time.perf_counter()
        for ref in ready:
            pid, t0 = started.pop(ref)
            try:
                m = ray.get(ref)
                rows[pid] = _row(sw, pts[pid], m, wall=m.get("_wall_time_s"))
            except Exception as e:  # the worker died
                rows[pid] = _row(sw, pts[pid], None, status=f"failed: {type(e).__name__}", wall=now - t0)
            prog.done += 1
            prog.failed += int(rows[pid]["status"] != "completed")
            prog.times.append(now - t0)
            _write_tables(_ordered(sw, rows), out)
        if timeout:
            for ref, (pid, t0) in list(started.items()):
                if now - t0 > timeout:
                    ray.cancel(ref, force=True)
                    started.pop(ref)
                    m = {"status": f"timeout: killed after {timeout:g} s"}
                    (out / "points" / pid).mkdir(parents=True, exist_ok=True)
                    (out / "points" / pid / "metrics.json").write_text(json.dumps(m) + "\n", encoding="utf-8")
                    rows[pid] = _row(sw, pts[pid], m, wall=now - t0)
                    prog.done += 1
                    prog.failed += 1
                    _write_tables(_ordered(sw, rows), out)


def _reachable(address: str, timeout: float = 3.0) -> None:
    """Refuse a ``host:port`` Ray address nobody listens on (Ray itself retries for minutes)."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" or a name Ray resolves itself
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise SweepError([f"--address: nothing answers at {address} ({one_line(e, 120)})"]) from None


def _ordered(sw: Sweep, rows: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    order, seen = [], set()
    for pt in sw.points:
        if pt.id in rows and pt.id not in seen:
            order.append(rows[pt.id])
            seen.add(pt.id)
    return order


def _fmt(v: float | None) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def summarise(sw: Sweep, rows: list[dict[str, Any]]) -> str:
    """summary.md: per axis value, the median and worst (largest) of each metric and the
    number of points that did not complete."""
    lines = [f"# Sweep `{sw.name}`: {len(rows)} points", ""]
    n_bad = sum(r["status"] != "completed" for r in rows)
    lines.append(f"{len(rows) - n_bad} completed, {n_bad} not (failed, stopped, refused or timed out).")
    for a in sw.axes:
        lines += ["", f"## {a.key}", ""]
        head = ["value", "points", "not completed"] + [f"{m} median / worst" for m in sw.metrics]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        groups: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            groups.setdefault(_label(r[a.key]) if not isinstance(r[a.key], str) else r[a.key], []).append(r)
        keys = list(groups)
        try:
            keys.sort(key=float)
        except ValueError:
            pass
        for k in keys:
            g = groups[k]
            cells = [k, str(len(g)), str(sum(r["status"] != "completed" for r in g))]
            for m in sw.metrics:
                v = np.array([r[m] for r in g if r["status"] == "completed" and r[m] is not None], dtype=float)
                cells.append(f"{_fmt(float(np.median(v)))} / {_fmt(float(np.max(v)))}" if v.size else "n/a")
            lines.append("| " + " | ".join(cells) + " |")
    fails = [r for r in rows if r["status"] != "completed"]
    if fails:
        lines += ["", "## Points that did not complete", ""]
        for r in fails:
            lines.append(
                f"- `{r['id']}` ("
                + ", ".join(f"{a.key} = {r[a.key]}" for a in sw.axes)
                + f", seed {r['seed']}): {r['status']}"
            )
    return "\n".join(lines) + "\n"


def _with_unit(name: str, unit: str | None) -> str:
    return f"{name} ({unit})" if unit and unit != "1" else name


def metric_unit(path: str) -> str | None:
    """A metrics.json key's unit, from its name (``..._mm``, ``image_error_px...``)."""
    for tag, unit in (("_mm", "mm"), ("_px", "px"), ("_pct", "%"), ("_deg", "deg"), ("_s", "s"), ("_n", "N")):
        if any(part.endswith(tag) for part in path.split(".")):
            return unit
    return None


def plot_sweep(sw: Sweep, rows: list[dict[str, Any]], folder: Path) -> list[Path]:
    """Each metric against each numeric axis: one line (median over seeds and the remaining
    axes) per value of another axis, with the spread (min to max) shaded."""
    from viscut.report import save_figure_to

    folder.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    ok = [r for r in rows if r["status"] == "completed"]
    if not ok:
        return paths
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numeric = [
        a for a in sw.axes if all(isinstance(r[a.key], (int, float)) and not isinstance(r[a.key], bool) for r in ok)
    ]
    for a in numeric:
        others = [b for b in sw.axes if b.key != a.key]
        by = others[0] if others else None
        for m in sw.metrics:
            fig, ax = plt.subplots(figsize=(6.4, 4.2))
            groups: dict[str, list[dict[str, Any]]] = {}
            for r in ok:
                groups.setdefault(str(r[by.key]) if by else "all", []).append(r)
            for gname, g in groups.items():
                xs = sorted({r[a.key] for r in g})
                med, lo, hi = [], [], []
                for x in xs:
                    v = np.array([r[m] for r in g if r[a.key] == x and r[m] is not None], dtype=float)
                    med.append(np.median(v) if v.size else np.nan)
                    lo.append(v.min() if v.size else np.nan)
                    hi.append(v.max() if v.size else np.nan)
                (line,) = ax.plot(xs, med, "o-", label=f"{by.key} = {gname}" if by else "median")
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
            ax.set_xlabel(_with_unit(a.key, UNITS.get(a.key)))
            ax.set_ylabel(_with_unit(m, metric_unit(m)))
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
            ax.set_title(f"{m} (median, band: min-max over seeds)", fontsize=9)
            paths.append(save_figure_to(fig, folder / f"{m}__{a.key}.png"))
    return paths
