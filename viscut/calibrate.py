"""``viscut calibrate``: what the controller should believe, measured from a recording.

The camera and the knife mount come from the knife markers over the recording's frames
(:func:`viscut.recording.calibrate_recording`). The object's pose comes from the first frames,
while the object is still at rest, through the controller's own measurement of it (PnP of the
feature markers with the table prior, :mod:`viscut.controller.object_pose`) in the calibrated
camera: so that a run with ``calibration.mode = "given"`` anchors its plan on the object where
the camera saw it, not where it was believed to lie.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from viscut.controller.side import ControllerSide
from viscut.recording import BadRecording, _read_frames
from viscut.scenario import Scenario, ScenarioError, apply_overrides

Array = NDArray[np.float64]

__all__ = ["measure_object", "REST_SECONDS"]

#: s: the recording's first frames taken as the object at rest (the knife is at its start pose
#: or on its calibration motion above the object then)
REST_SECONDS = 0.4


def measure_object(scen: Scenario, folder: Path, seconds: float = REST_SECONDS) -> tuple[Array, float] | None:
    """The object's pose in the robot base (4, 4) and its markers' RMS reprojection (px),
    measured from the recording's first ``seconds`` s through the belief of ``scen`` (its
    calibrated camera and mount); None where the object's pose cannot be measured (fewer than 4
    feature markers, or a pose that does not reproject within ``max_reprojection_px``)."""
    from viscut.sim import build_world

    files, ts, qs = _read_frames(Path(folder))
    try:
        s = apply_overrides(scen, {"calibration": {"mode": "online", "excitation": 0.0, "probe": 0.0}})
        w = build_world(s)
    except ScenarioError:  # too few feature markers for the online measurement
        return None
    ctrl = ControllerSide(w.controller_setup, 1.0 / s.rates.control_hz)
    zero = np.zeros(qs.shape[1])
    for f, t, q in zip(files, ts, qs):
        if t - ts[0] > seconds:
            break
        img = cv2.imread(str(Path(folder) / f), cv2.IMREAD_COLOR)
        if img is None:
            raise BadRecording(f"{Path(folder) / f}: missing or not an image")
        ctrl.on_frame(float(t - ts[0]), img, q, zero)
    est = ctrl.shared.object_estimate
    if est is None or not ctrl.pose.measured(ctrl.belief):
        return None
    return ctrl.belief.T_world_obj.copy(), float(est.rms_px)
