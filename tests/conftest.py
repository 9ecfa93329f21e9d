"""What several test files share: the short scenario, the command line in a subprocess, a run
folder's metrics, and marker layouts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from viscut.scenario import parse_set

#: a 4 cm S cut in 2.7 s of schedule, 4 feature markers: the end-to-end tests' scenario
SHORT = [
    "path.points=[[-0.02, 0.0], [0.0, 0.003], [0.02, 0.0]]",
    "path.approach=0.4",
    "path.plunge=0.5",
    "path.duration=1.5",
    "path.withdraw=0.3",
    "object.markers.count=4",
]


def short_overrides(*extra: str) -> dict:
    """The short scenario (and ``extra`` ``--set`` strings, which win) as overrides."""
    return parse_set(list(SHORT) + list(extra))


def run_cli(*args: str, cwd=None, plots: bool = False) -> subprocess.CompletedProcess:
    """``viscut ARGS`` in a subprocess, its output captured. A ``run`` processes its frames
    inline unless told otherwise: the tests run in two workers, which a run's frame worker
    would only contend with (the frame paths give the same metrics; test_loop tests the
    worker's); one without video draws no plots either, unless ``plots``."""
    if args and args[0] == "run" and "--frame-path" not in args:
        args = (*args, "--frame-path", "inline")
    if args and args[0] == "run" and "--no-video" in args and not plots:
        args = (*args, "--no-plots")
    return subprocess.run(
        [sys.executable, "-m", "viscut.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=900
    )


#: how a ``viscut cut`` run says the host starved its control loop (its safe stop)
HOST_STARVED = "control deadlines missed in a row"


def run_cut_on_a_shared_host(*args: str) -> subprocess.CompletedProcess:
    """``viscut cut ARGS`` against the wall clock, run once more if the first run's control
    loop was starved by this 2-core host (a miss streak: its safe stop did what it is for,
    and the run said so). A second failure of any kind is returned as it is."""
    r = run_cli("cut", *args)
    if r.returncode != 0 and HOST_STARVED in r.stdout + r.stderr:
        print("first run starved by the host, run again:", (r.stdout + r.stderr).strip().splitlines()[-1])
        r = run_cli("cut", *args)
    return r


def cut_summary(m: dict) -> str:
    """The stages a real-time cut's quality rests on, in one line, for an assertion's message:
    the calibration, the touches, the material, and how the host ran the loop."""
    c, mt, rt = m.get("calibration", {}), m.get("material", {}), m.get("realtime", {})
    keys = ("camera_position_mm", "camera_rotation_deg", "object_in_camera_mm", "knife_mount_mm")
    parts = [f"calibration {', '.join(f'{k} {c.get(k)}' for k in keys)}"]
    parts.append(f"surface error {mt.get('surface_height_error_mm')} mm, ratio error {mt.get('ratio_error_pct')} %")
    parts.append(f"touches {[(t.get('status'), t.get('offset_mm')) for t in mt.get('touch', {}).get('touches', [])]}")
    rkeys = (
        "scheduler",
        "deadline_miss_pct",
        "stale_command_pct",
        "plant_lag_max_ms",
        "plant_slip_ms",
        "frames",
        "frames_dropped",
        "frame_age_ms",
        "frame_compute_ms",
        "frame_gap_max_ms",
        "frame_gap_at_s",
        "encoder_faults",
    )
    parts.append(f"realtime {', '.join(f'{k} {rt.get(k)}' for k in rkeys)}")
    return "; ".join(parts)


def sets(extra=()) -> list[str]:
    """``--set`` arguments for the short scenario and ``extra``."""
    out: list[str] = []
    for s in list(SHORT) + list(extra):
        out += ["--set", s]
    return out


def load(d) -> dict:
    """A run folder's metrics.json."""
    return json.loads((Path(d) / "metrics.json").read_text())


def zigzag(n: int = 7, half: float = 0.05, y: float = 0.012) -> np.ndarray:
    """n markers on the default sponge's top (z = 4 cm), alternately y left and right of x from
    -half to half."""
    x = np.linspace(-half, half, n)
    return np.column_stack([x, np.where(np.arange(n) % 2 == 0, y, -y), np.full(n, 0.04)])
