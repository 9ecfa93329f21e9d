"""Every fault kind, at seeded random times in each phase, on ``viscut cut``'s simulated rig:
does each run end in the safe stop or in completion, with its files and no traceback?

    python tools/fault_matrix.py [--times N] [--seed S] [--kinds K ...] [--out FILE.md] [WORKDIR]

The scenario is the short path (tests/conftest.py's) with the lab calibration errors, online:
a calibration motion and the touches, then the approach, the plunge and the cut, on a
velocity arm at 500 Hz. The phases' times (calibrate, the touches within it, plunge, cut)
come from the lockstep run of the same scenario.
Each case is one ``viscut cut`` in a subprocess (they share the two cores with nothing
else: run it on a quiet machine). The table gives each case's outcome.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from conftest import SHORT  # noqa: E402

from viscut.io.faults import FAULT_KINDS  # noqa: E402

EXTRA = ['robot.command="velocity"']
#: s: each kind's duration: a camera that stops for good, frames stale for longer than the
#: blind limit, a reordering and the other faults brief (the run rides them out or stops)
DURATION = {
    "robot_drop": 1.0,
    "encoder_nan": 0.05,
    "encoder_jump": 0.05,
    "camera_stall": 100.0,
    "camera_stale": 3.0,
    "camera_reorder": 1.0,
    "force_spike": 0.1,
}
#: each kind's size: the encoder's jump (rad), the force spike (N)
SIZE = {"encoder_jump": 0.05, "force_spike": 0.5}
#: the phases studied, as the run's timeseries names them (and the touches, within calibrate)
PHASES = ("calibrate", "plunge", "cut")


def phase_windows() -> dict[str, tuple[float, float]]:
    """Each phase's (start, end) in the lockstep run of the study's scenario."""
    from conftest import short_overrides

    from viscut.scenario import apply_overrides, default_scenario
    from viscut.sim import simulate

    rec = simulate(apply_overrides(default_scenario(), short_overrides(*EXTRA)), frame_path="inline")
    t, ph = np.asarray(rec.t), np.asarray(rec.phase)
    wins = {p: (float(t[ph == p].min()), float(t[ph == p].max())) for p in PHASES if np.any(ph == p)}
    probe = rec.controller.shared.probe if rec.controller is not None else None
    if probe is not None:  # the touches, inside the calibrate phase: the wrist sensor's readings count there
        wins["touch"] = (float(probe.t0), float(probe.motion_end))
    return wins


def one_case(kind: str, phase: str, at: float, work: Path, max_blind: float) -> dict:
    out = work / f"{kind}-{phase}-{at:.3f}"
    args = ["--out", str(out), "--force"]
    fault = [f'fault.kind="{kind}"', f"fault.at={at:.4f}", f"fault.duration={DURATION[kind]}"]
    if kind in SIZE:
        fault.append(f"fault.size={SIZE[kind]}")
    for s in [*SHORT, *EXTRA, f"controller.max_blind={max_blind}", *fault]:
        args += ["--set", s]
    r = subprocess.run([sys.executable, "-m", "viscut.cli", "cut", *args], capture_output=True, text=True)
    files = {p.name for p in out.iterdir()} if out.is_dir() else set()
    row = {"kind": kind, "phase": phase, "at": at, "exit": r.returncode, "traceback": "Traceback" in r.stderr}
    row["files"] = {"metrics.json", "scenario.toml", "timeseries.csv"} <= files
    try:
        m = json.loads((out / "metrics.json").read_text())
        row["status"] = m["status"]
    except (OSError, ValueError, KeyError):
        row["status"] = "no metrics.json"
    st = row["status"]
    row["ok"] = bool(
        row["files"] and not row["traceback"] and (st == "completed" or st.startswith("stopped:")) and "guard" not in st
    )
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workdir", nargs="?", help="where the run folders go (default: a temporary folder)")
    ap.add_argument("--times", type=int, default=3, help="random times per kind and phase (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinds", nargs="+", default=list(FAULT_KINDS), choices=list(FAULT_KINDS))
    ap.add_argument(
        "--max-blind",
        type=float,
        default=0.5,
        help="controller.max_blind (s; default the scenario's 0.5): no frame for this long is vision lost",
    )
    ap.add_argument("--out", help="write the table to this file too")
    a = ap.parse_args(argv)
    if a.times < 1:
        print("fault_matrix: --times must be >= 1", file=sys.stderr)
        return 2
    work = Path(a.workdir) if a.workdir else Path(tempfile.mkdtemp(prefix="viscut-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    wins = phase_windows()
    rng = np.random.default_rng(a.seed)
    rows = []
    for kind in a.kinds:
        for phase, (t0, t1) in wins.items():
            for at in np.sort(rng.uniform(t0, t1, a.times)):
                row = one_case(kind, phase, float(at), work, a.max_blind)
                rows.append(row)
                print(
                    f"{kind:15s} {phase:9s} t = {at:6.3f} s: {'ok ' if row['ok'] else 'BAD'} {row['status']}",
                    flush=True,
                )
    lines = [
        "| fault | phase | at (s) | lasting (s) | outcome | files, no traceback |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        clean = "yes" if r["files"] and not r["traceback"] else "NO"
        dur = DURATION[r["kind"]]
        lines.append(f"| `{r['kind']}` | {r['phase']} | {r['at']:.2f} | {dur:g} | {r['status']} | {clean} |")
    n_ok = sum(r["ok"] for r in rows)
    lines.append(
        f"\n{n_ok} of {len(rows)} cases ended in completion or a stop that names the fault; run folders in {work}"
    )
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n", encoding="utf-8")
    return 0 if n_ok == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
