"""Running one point: a scenario simulated into a run folder (metrics.json, timeseries.csv,
plots, video, optionally a recording and a Rerun file). ``viscut run``, ``viscut ablate`` and
``viscut sweep`` all run their points through :func:`run_to_folder`."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from viscut.errors import RunFailed
from viscut.scenario import Scenario, apply_overrides, command_rate, default_scenario, dumps_scenario

__all__ = ["run_to_folder", "duration_problem"]


def duration_problem(duration: object, scen: Scenario) -> str | None:
    """Why ``duration`` (s, "simulate only the first S seconds") cannot be used with ``scen``,
    or None: it must be a finite number of at least one control period (a shorter one
    simulates nothing, and a run of no steps has nothing to measure or plot)."""
    if isinstance(duration, bool) or not isinstance(duration, (int, float)):
        return f"must be a number of seconds, got {duration!r}"
    if not math.isfinite(duration):
        return f"must be a finite number of seconds, got {duration!r}"
    period = 1.0 / command_rate(scen)
    if not duration >= period:
        return f"must be at least one control period ({period:g} s), got {duration!r}"
    return None


def _recording_scenario(scen: Scenario) -> str:
    """The setup as the controller believes it (camera, knife mount, object pose; no
    calibration errors): what a rig's recording knows, and nothing of the simulated truth."""
    from viscut.recording import belief_tables, pose_table
    from viscut.scenario import PRESETS, to_dict
    from viscut.sim.belief import scenario_calibration

    _, belief = scenario_calibration(scen)
    d = to_dict(scen)
    d.pop("belief", None)
    t = belief_tables(belief.camera, belief.T_flange_knife)
    d["camera"] = t["camera"]
    d["knife"]["mount"] = t["knife"]["mount"]
    T = belief.T_world_obj  # where the object was believed, not where the plant put it
    d["object"]["pose"] = pose_table(T)
    d["calibration"] = {**PRESETS["exact"]["calibration"], "mode": "given"}
    return dumps_scenario(apply_overrides(default_scenario(), d))


def run_to_folder(
    scen: Scenario,
    out: Path,
    video: bool = True,
    progress: bool = True,
    rerun_path: str | None = None,
    plots: bool = True,
    duration: float | None = None,
    record: Path | None = None,
    frame_path: str = "auto",
    raw_video: bool = False,
) -> dict[str, Any]:
    """Simulate ``scen`` and write the run folder (and a recording in ``record``); returns the
    metrics. ``frame_path``: see :func:`viscut.sim.simulate`."""
    from viscut import report
    from viscut.sim import simulate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(dumps_scenario(scen), encoding="utf-8")
    sink = None
    writer = None
    if video:
        writer = report.VideoWriter(out / "camera.mp4", fps=min(scen.rates.vision_hz, 30.0), raw=raw_video)
        sink = writer
    logger = None
    if rerun_path:
        from viscut.rerun_log import RerunLogger

        logger = RerunLogger(rerun_path)
    recorder = None
    if record is not None:
        from viscut.recording import RecordingWriter

        recorder = RecordingWriter(record, _recording_scenario(scen))
    try:
        rec = simulate(
            scen,
            progress=progress,
            keep_frames=1 if video or logger else 0,
            frame_sink=_tee(sink, logger),
            duration=duration,
            record_sink=recorder,
            frame_path=frame_path,
        )
    except RunFailed as exc:  # the setup failed: nothing was simulated, the folder says so
        report.write_metrics(report.setup_failure_metrics(scen, str(exc)), out / "metrics.json")
        raise
    finally:
        if writer is not None:
            writer.close()
        if recorder is not None:
            recorder.close()
    m = report.metrics(rec)
    report.write_run_files(rec, m, out, plots)
    if logger is not None:
        logger.finish(rec)
    return m


def _tee(*sinks):
    live = [s for s in sinks if s is not None]
    if not live:
        return None

    def f(*a):
        for s in live:
            s(*a)

    return f
