"""The Python API: a scenario in, metrics out.

    import viscut

    scen = viscut.make_scenario(set=["object.stiffness=40", 'robot.command="velocity"'])
    m = viscut.run(scen)                      # the metrics.json dictionary
    m = viscut.run(scen, out="runs/stiff")    # and a run folder, as `viscut run` writes

Scenarios are validated pydantic models (:class:`~viscut.scenario.Scenario`); a bad value is
refused with :class:`~viscut.scenario.ScenarioError`, whose ``problems`` name each field.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from viscut.scenario import (
    Scenario,
    apply_overrides,
    apply_preset,
    default_scenario,
    dumps_scenario,
    load_scenario,
    parse_set,
)

__all__ = ["run", "make_scenario", "Scenario", "dumps_scenario"]


def make_scenario(
    files: str | Path | Sequence[str | Path] = (),
    *,
    preset: str | None = None,
    set: Sequence[str] = (),
    overrides: dict[str, Any] | None = None,
) -> Scenario:
    """A scenario as ``viscut run`` resolves it: the built-in default (or the first of
    ``files``), the later files merged over it in order, then ``preset``, then the ``set``
    strings (``"object.stiffness=40"``, TOML values) and the ``overrides`` dict."""
    paths = [files] if isinstance(files, (str, Path)) else list(files)
    scen = load_scenario(paths[0]) if paths else default_scenario()
    for p in paths[1:]:
        import tomllib

        scen = apply_overrides(scen, tomllib.loads(Path(p).read_text(encoding="utf-8")))
    if preset:
        scen = apply_preset(scen, preset)
    if set:
        scen = apply_overrides(scen, parse_set(list(set)))
    if overrides:
        scen = apply_overrides(scen, overrides)
    return scen


def run(
    scen: Scenario | None = None,
    out: str | Path | None = None,
    *,
    video: bool = False,
    duration: float | None = None,
    frame_path: str = "auto",
) -> dict[str, Any]:
    """Simulate ``scen`` (default: the built-in scenario) in closed loop; returns the
    metrics.json dictionary (its keys: docs/run.md). With ``out``, the run folder is written
    too (metrics.json, scenario.toml, timeseries.csv, the plots and, with ``video``, the
    camera's view); ``out`` must not hold another run. ``duration``: simulate only the first
    seconds."""
    from viscut import report
    from viscut.runner import run_to_folder
    from viscut.sim import simulate

    scen = scen if scen is not None else default_scenario()
    if out is not None:
        folder = Path(out)
        if folder.is_dir() and any(folder.iterdir()):
            raise FileExistsError(f"out: {folder} is not empty")
        folder.mkdir(parents=True, exist_ok=True)
        return run_to_folder(scen, folder, video=video, progress=False, duration=duration, frame_path=frame_path)
    return report.metrics(simulate(scen, duration=duration, frame_path=frame_path))
