"""Do the controller's stated uncertainties match its errors? A consistency study over seeded
runs of the default scenario (lab calibration errors, online calibration).

    python tools/nees_study.py [--seeds N] [--noise PX ...] [--cameras NAME ...]
                               [--duration S] [--workers W] [--out FILE.md]

For each camera, marker noise (``noise.pixel_sigma``, px) and seed, the run's camera
calibration is compared with the truth: the camera pose's NEES (normalised estimation error
squared, ``calibration.camera_pose_nees``), which for a consistent estimator is chi-square
with 6 degrees of freedom. The table gives, per camera and noise, the mean NEES with the 95 %
band the mean of N consistent runs falls in (chi-square with 6 N dof, over N), and the share
of runs whose NEES lies in the single run's 95 % band. With the whole run (``--duration`` 0,
the default) it also gives the sag ratio's scatter against the truth beside the sd the
controller stated (median over the runs), both relative to the true ratio. The lab preset
places the object at the believed height; ``--draw-table`` draws its height and tilt from the
table prior (``calibration.table_sd``) per seed, which the sag's stated sd includes.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from typing import Any

import numpy as np
from scipy.stats import chi2

#: the cameras of the study: the default and two moved ones (low in front, and to the side)
CAMERAS: dict[str, dict[str, Any]] = {
    "default": {},
    "front-low": {
        "look_at": [0.468, -0.016, 0.033],
        "orbit": {"distance": 0.484, "azimuth": -0.122, "height": 0.225},
    },
    "side": {
        "look_at": [0.454, -0.030, 0.076],
        "orbit": {"distance": 0.559, "azimuth": 1.178, "height": 0.194},
    },
}


def one_run(args: tuple[str, float, int, float, bool]) -> dict[str, Any]:
    """One seeded run; returns its camera NEES and the sag ratio's error and stated sd."""
    from viscut.scenario import apply_overrides, default_scenario
    from viscut.sim import simulate

    cam, sigma, seed, duration, draw_table = args
    over: dict[str, Any] = {"seed": seed, "noise": {"pixel_sigma": sigma}}
    if draw_table:
        # the object's height and tilt on the table off the belief as the table prior says they
        # may be (calibration.table_sd), drawn per seed: the lab preset leaves them exact
        base = default_scenario().calibration
        h, a = base.table_sd
        rng = np.random.default_rng([seed, 7])
        dz, droll, dpitch = rng.normal(0.0, [h, a, a])
        over["calibration"] = {
            "object_xyz": [base.object_xyz[0], base.object_xyz[1], float(dz)],
            "object_rpy": [float(droll), float(dpitch), base.object_rpy[2]],
        }
    if CAMERAS[cam]:
        over["camera"] = CAMERAS[cam]
    rec = simulate(apply_overrides(default_scenario(), over), duration=duration or None, frame_path="inline")
    nees = (rec.calibration or {}).get("camera_pose_nees")
    out: dict[str, Any] = {"camera": cam, "sigma": sigma, "seed": seed, "status": rec.status}
    out["nees"] = float("nan") if nees is None else float(nees)
    m = rec.material or {}
    if m.get("ratio_true") and m.get("ratio_sd") is not None:
        out["ratio_err"] = float(m["ratio"] / m["ratio_true"] - 1.0)
        out["ratio_sd"] = float(m["ratio_sd"] / m["ratio_true"])
    return out


def table(rows: list[dict[str, Any]]) -> str:
    """The study's markdown table."""
    lines = [
        "| camera | noise (px) | runs | mean NEES (95 % band of the mean) | runs in the 95 % band | "
        "sag ratio: scatter / stated sd (relative) |",
        "|---|---|---|---|---|---|",
    ]
    lo1, hi1 = chi2.ppf([0.025, 0.975], 6)
    for cam in CAMERAS:
        for sigma in sorted({r["sigma"] for r in rows}):
            rs = [r for r in rows if r["camera"] == cam and r["sigma"] == sigma]
            if not rs:
                continue
            nees = np.array([r["nees"] for r in rs], dtype=float)
            nees = nees[np.isfinite(nees)]
            n = len(nees)
            if n:
                lo, hi = chi2.ppf([0.025, 0.975], 6 * n) / n
                inside = float(np.mean((nees >= lo1) & (nees <= hi1)))
                nees_s = f"{nees.mean():.2f} ({lo:.2f}-{hi:.2f})"
                band_s = f"{100 * inside:.0f} %"
            else:
                nees_s, band_s = "no calibration", "-"
            errs = np.array([r["ratio_err"] for r in rs if "ratio_err" in r])
            sds = np.array([r["ratio_sd"] for r in rs if "ratio_sd" in r])
            ratio_s = f"{np.sqrt(np.mean(errs**2)):.3f} / {np.median(sds):.3f}" if len(errs) >= 2 else "-"
            done = sum(r["status"] == "completed" for r in rs)
            lines.append(f"| {cam} | {sigma:g} | {len(rs)} ({done} completed) | {nees_s} | {band_s} | {ratio_s} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30, help="seeds 0..N-1 per camera and noise (default 30)")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.3, 0.5, 1.0], help="noise.pixel_sigma values (px)")
    ap.add_argument("--cameras", nargs="+", default=list(CAMERAS), choices=list(CAMERAS))
    ap.add_argument("--duration", type=float, default=0.0, help="simulated seconds per run (0: the whole run)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--draw-table",
        action="store_true",
        help="draw the object's height and tilt on the table from the table prior per seed (default: exact)",
    )
    ap.add_argument("--out", help="write the table to this file too")
    a = ap.parse_args(argv)
    if a.seeds < 1 or a.workers < 1 or a.duration < 0 or min(a.noise) < 0:
        print("nees_study: --seeds and --workers must be >= 1, --duration and --noise >= 0", file=sys.stderr)
        return 2
    jobs = [(c, s, k, a.duration, a.draw_table) for c in a.cameras for s in a.noise for k in range(a.seeds)]
    with mp.get_context("fork").Pool(a.workers) as pool:
        rows = []
        for i, r in enumerate(pool.imap_unordered(one_run, jobs), 1):
            rows.append(r)
            print(
                f"[{i}/{len(jobs)}] {r['camera']} {r['sigma']:g} px seed {r['seed']}: NEES {r['nees']:.2f}", flush=True
            )
    text = table(rows)
    print(text)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
