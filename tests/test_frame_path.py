"""The frame path in a worker process (viscut.sim.frame_path): the same records as inline,
failures inside the worker reported as inline, and the worker never left behind."""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np
import pytest

from conftest import short_overrides
from viscut.scenario import apply_overrides, default_scenario
from viscut.sim import loop
from viscut.controller.phases import Phase
from viscut.controller.side import ControllerSide

pytestmark = pytest.mark.skipif("fork" not in mp.get_all_start_methods(), reason="needs the fork start method")

SHORT = short_overrides("path.duration=1.0", "path.withdraw=0.2")

RECORDS = (
    "t",
    "phase",
    "y",
    "y_d",
    "tau_sat",
    "obj.t_obj",
    "obj.force",
    "obj.cut_t",
    "obj.cut_depth",
    "obj.cut_dev",
    "obj.cut_s",
    "obj.cut_material",
    "obj.solve_iters",
    "frames.t_vis",
    "frames.theta",
    "frames.excitation",
    "frames.feat_err",
    "frames.feat_true_disp",
    "frames.feat_pred_disp",
    "frames.feat_vis",
    "frames.knife_vis",
    "frames.ratio",
)


def _get(rec, path: str):
    for part in path.split("."):
        rec = getattr(rec, part)
    return rec


def _eq(x, y) -> bool:
    x, y = np.asarray(x), np.asarray(y)
    return np.array_equal(x, y, equal_nan=x.dtype.kind == "f")


def _same(a, b) -> bool:
    return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))


def _compare(s, **kw):
    recs = {m: loop.simulate(s, frame_path=m, **kw) for m in ("inline", "worker")}
    a, b = recs["inline"], recs["worker"]
    assert (a.frame_path, b.frame_path) == ("inline", "worker")
    differ = [f for f in RECORDS if not _same(_get(a, f), _get(b, f))]
    assert not differ, f"records differ between inline and worker frames: {differ}"
    assert a.status == b.status and a.obj.springs_cut == b.obj.springs_cut and a.frames.swaps == b.frames.swaps
    ca, cb = a.controller, b.controller
    assert ca.shared.vision == cb.shared.vision
    assert ca.planner.replans == cb.planner.replans and ca.est.clipped == cb.est.clipped
    assert np.array_equal(ca.pred.obj.node_pos, cb.pred.obj.node_pos)
    assert a.calibration == b.calibration
    return a, b


@pytest.mark.slow
@pytest.mark.long
def test_worker_frames_give_the_inline_records_with_calibration_motion_noise_and_latency():
    # the online calibration (a new camera and knife mount handed over mid-run), image noise,
    # dropouts and a 0.1 s latency (three to four frames in flight)
    s = apply_overrides(
        default_scenario(),
        {**SHORT, "calibration": {"excitation": 3.0}, "noise": {"dropout": 0.05}, "rates": {"vision_latency": 0.1}},
    )
    a, b = _compare(s)
    assert a.status == "completed" and a.obj.springs_cut > 0
    assert a.calibration["camera_reprojection_px"] is not None  # the calibration motion ran
    assert b.cpu["controller_frame"] > 0 and b.cpu["plant_render"] > 0  # the worker's CPU time came back


def test_worker_frames_without_latency_and_with_the_video_overlay():
    s = apply_overrides(
        default_scenario(), {**SHORT, "calibration": {"excitation": 0.0}, "rates": {"vision_latency": 0.0}}
    )
    seen, recs = {}, {}
    for m in ("inline", "worker"):
        frames = []
        rec = loop.simulate(
            s,
            keep_frames=7,
            frame_path=m,
            duration=1.2,
            frame_sink=lambda t, img, yd, kuv, fuv, path: frames.append((t, img.copy(), yd, path)),
        )
        assert rec.status == "completed"
        seen[m], recs[m] = frames, rec
    # with no latency every delivery waits for the whole of its frame's work in the worker
    # (``frame_wait_s``, what ``viscut bench loop`` reports per simulated second); inline none
    w = recs["worker"]
    assert recs["inline"].frame_wait_s == 0.0
    assert w.frame_wait_s >= 0.5 * (w.cpu["plant_render"] + w.cpu["controller_frame"]) > 0
    assert len(seen["inline"]) == len(seen["worker"]) > 3
    for (t0, i0, y0, p0), (t1, i1, y1, p1) in zip(seen["inline"], seen["worker"]):
        assert t0 == t1 and np.array_equal(i0, i1)
        assert _eq(y0, y1) and _eq(p0, p1)


def _failing(kind):
    orig = ControllerSide.on_frame

    def on_frame(self, t, *a, **k):
        if t > 0.3:
            if kind == "die" and mp.parent_process() is not None:
                os._exit(3)  # the worker dies without a word
            if kind == "raise":
                raise ValueError("feature marker 2 lost its colour")
        return orig(self, t, *a, **k)

    return on_frame


def test_an_exception_in_the_worker_fails_the_run_as_inline(monkeypatch):
    s = apply_overrides(default_scenario(), {**SHORT, "calibration": {"excitation": 0.0}})
    monkeypatch.setattr(ControllerSide, "on_frame", _failing("raise"))
    a = loop.simulate(s, frame_path="inline")
    b = loop.simulate(s, frame_path="worker")
    assert a.status.startswith("failed: ValueError: feature marker 2 lost its colour at t = ")
    assert b.status == a.status
    assert len(a.t) == len(b.t) > 0 and _same(a.y, b.y)  # what was recorded is kept


def test_a_dead_worker_fails_the_run_with_a_clear_status(monkeypatch):
    s = apply_overrides(default_scenario(), {**SHORT, "calibration": {"excitation": 0.0}})
    monkeypatch.setattr(ControllerSide, "on_frame", _failing("die"))
    rec = loop.simulate(s, frame_path="worker")
    assert rec.status.startswith("failed: FramePathFailed: the frame-path worker died (exit code 3) at t = ")
    assert len(rec.t) > 0
    assert not mp.active_children()  # nothing left behind


def test_bad_frame_path_is_refused():
    with pytest.raises(ValueError, match="frame_path must be"):
        loop.simulate(default_scenario(), frame_path="threads", duration=0.01)


def test_adopting_a_frame_keeps_what_the_control_path_decided():
    # the control path's own safe stop (torque saturation) and stop reason survive a frame's
    # state handed over from the worker; a safe stop the frame path began is taken when the
    # control path has none; the plan, observer and phases are the frame's
    from viscut.sim.world import build_world

    w = build_world(apply_overrides(default_scenario(), SHORT))
    main, worker = ControllerSide(w.controller_setup, 1e-3), ControllerSide(w.controller_setup, 1e-3)
    sent = worker.shared.first_sent()
    q = w.q0
    worker.begin_safe_stop(2.0, q, "vision lost (frame path)")
    worker.shared.stop_reason = "calibration did not converge (frame path)"
    worker.shared.schedule = worker.phases.shifted(1.25)
    st = worker.frame_state(sent)
    assert "withdrawal" in st and "ctl" not in st  # only what the frame replaced is sent whole

    main.begin_safe_stop(1.5, q, "torques saturated (control path)")
    own = main.shared.withdrawal
    main.shared.stop_reason = "knife withdrawn (control path)"
    main.adopt_frame_state(st)
    assert main.shared.withdrawal is own and own.reason == "torques saturated (control path)"
    assert main.stop_reason == "knife withdrawn (control path)"
    assert main.phases.start == 1.25 and main.obs is worker.obs
    assert main.current_phase is Phase.WITHDRAWING

    fresh = ControllerSide(w.controller_setup, 1e-3)
    assert fresh.current_phase is Phase.HOLD
    fresh.adopt_frame_state(st)
    assert fresh.safe_stop is worker.safe_stop and fresh.shared.withdrawal.reason == "vision lost (frame path)"
    assert fresh.stop_reason == "calibration did not converge (frame path)"
    assert fresh.phase(2.5) == "withdraw" and fresh.current_phase is Phase.WITHDRAWING
    # nothing new since: the next state sends no safe stop again
    assert "withdrawal" not in worker.frame_state(sent)
