"""``viscut ablate``: the same scenario and seed under the method's variants.

(a) the full method; (b) no deformation compensation (plan on the rest shape); (c) the
believed material used as it is (estimator mode ``known``: no sag measured); (d) the second estimator (RLS if the
scenario uses a gradient law, else the scaled gradient law); (e) the scenario's calibration
errors used as believed (mode ``given``: what vision does not correct); (f) the exact
calibration (the plant's own, mode ``given``: the best a calibration can be). One run folder per variant
(metrics, time series, plots; no video) and a table in ``ablation.md`` / ``ablation.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from viscut.scenario import PRESETS, Scenario, apply_overrides

__all__ = ["variants", "ablate"]


def variants(s: Scenario) -> list[tuple[str, str, dict[str, Any]]]:
    """(key, description, overrides) of the seven variants."""
    second = "gradient" if s.estimator.mode == "rls" else "rls"
    return [
        ("full", f"full method ({s.estimator.mode}, compensation on)", {}),
        ("no_compensation", "no deformation compensation", {"planner": {"compensate_deformation": False}}),
        (
            "surface_depth",
            "depth held under the deformed surface (no compression)",
            {"planner": {"material_depth": False}},
        ),
        ("known_parameters", "believed material used as it is (no sag measured)", {"estimator": {"mode": "known"}}),
        ("second_estimator", f"second estimator ({second})", {"estimator": {"mode": second}}),
        ("calibration_given", "calibration used as believed (given)", {"calibration": {"mode": "given"}}),
        (
            "exact_calibration",
            "exact calibration (given)",
            {"calibration": {**PRESETS["exact"]["calibration"], "mode": "given"}},
        ),
    ]


def _row(key: str, desc: str, m: dict[str, Any]) -> dict[str, Any]:
    return {
        "variant": key,
        "description": desc,
        "status": m["status"],
        "image_error_rms_last_2s_px": m["image_error_px"]["rms_last_2s"],
        "depth_error_rms_mm": m["cut"]["depth_error_mm"]["rms"],
        "depth_error_max_mm": m["cut"]["depth_error_mm"]["max"],
        "depth_error_mean_mm": m["cut"]["depth_error_mm"]["mean"],
        "path_deviation_rms_mm": m["cut"]["path_deviation_mm"]["rms"],
        "feature_prediction_error_rms_mm": m["estimate"]["feature_prediction_error_mm"]["rms"],
        "ratio_final": m["estimate"]["ratio_final"],
        "theta_final": m["estimate"]["theta_final"],
        "theta_nominal": m["estimate"]["theta_nominal"],
        "ratio_nominal": m["estimate"]["ratio_nominal"],
        "realtime_factor": m["timing"]["realtime_factor"],
        "calibration_mode": m["calibration"]["mode"],
    }


def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{nd}e}" if (v != 0 and abs(v) < 1e-3) else f"{v:.{nd}f}"
    return str(v)


def ablate(s: Scenario, out: Path, duration: float | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Run the seven variants into ``out``/<variant>; write ablation.md and ablation.json."""
    from viscut.runner import run_to_folder

    out = Path(out)
    rows = []
    for key, desc, over in variants(s):
        sv = apply_overrides(s, over) if over else s
        d = out / key
        d.mkdir(parents=True, exist_ok=True)
        if progress:
            print(f"variant {key}: {desc}")
        m = run_to_folder(sv, d, video=False, progress=progress, duration=duration)
        rows.append(_row(key, desc, m))
    (out / "ablation.json").write_text(
        json.dumps({"scenario": s.name, "seed": s.seed, "duration_s": duration, "rows": rows}, indent=2) + "\n",
        encoding="utf-8",
    )
    head = [
        "variant",
        "status",
        "image err rms last 2 s (px)",
        "depth err rms (mm)",
        "depth err max (mm)",
        "depth err mean (mm)",
        "path dev rms (mm)",
        "feature pred err rms (mm)",
        "ratio used (s^2)",
        "theta_hat / nominal (eq. 11)",
    ]
    keys = [
        "description",
        "status",
        "image_error_rms_last_2s_px",
        "depth_error_rms_mm",
        "depth_error_max_mm",
        "depth_error_mean_mm",
        "path_deviation_rms_mm",
        "feature_prediction_error_rms_mm",
        "ratio_final",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        th = "[" + ", ".join(f"{a / b:.2f}" for a, b in zip(r["theta_final"], r["theta_nominal"])) + "]"
        lines.append("| " + " | ".join(_fmt(r[k]) for k in keys) + f" | {th} |")
    nominal = rows[0]["ratio_nominal"]
    text = (
        f"# Ablation: scenario `{s.name}`, seed {s.seed}"
        + (f", first {duration} s" if duration else "")
        + "\n\n"
        + "\n".join(lines)
        + f"\n\nBelieved ratio theta2/theta1 = {nominal:.3e} s^2. Errors in material coordinates"
        " (viscut.plant.measure). In every estimating mode the predictor uses the ratio measured"
        " from the markers' sag at rest (given: through the given calibration; online: jointly with"
        " the object's pose on the table, unless the image does not resolve the sag); the two"
        " estimators differ only in theta_hat.\n"
    )
    (out / "ablation.md").write_text(text, encoding="utf-8")
    return rows
