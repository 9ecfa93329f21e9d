"""The controller's phase machine and its concerns, each alone: the transition table, the
running calibration, the material's sag decision, the safe stop's watches, the touches' fit,
the state handed to the control path, and the first frame's decision on real images."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from viscut.camera import projection_matrix
from viscut.controller.belief import Belief
from viscut.controller.material import MATERIAL_FACTOR, MaterialBelief, SagVerdict
from viscut.controller.commands import COMMANDS
from viscut.controller.plan import PosePlan
from viscut.controller.phases import TRANSITIONS, Event, Phase, PhaseError, next_phase
from viscut.controller.safety import SafeStop
from viscut.controller.side import ControllerSide
from viscut.controller.state import Shared
from viscut.controller.touch import PROBE_SD_FLOOR, Touch, TouchProbe
from viscut.geometry import make_T, rot_rpy
from viscut.plant.render import render
from viscut.scenario import apply_overrides, default_scenario
from viscut.sim import build_world, make_plant_object, scene_view


@pytest.fixture(scope="module")
def world():
    return build_world(default_scenario())


# -- the transition table ----------------------------------------------------------------------
def test_every_phase_has_a_command_and_reaches_the_visual_controller_or_a_safe_stop():
    assert set(COMMANDS) == set(Phase)
    # from the hold, every phase is reachable, and from every phase the visual controller is
    seen, todo = {Phase.HOLD}, [Phase.HOLD]
    while todo:
        p = todo.pop()
        for (a, _), b in TRANSITIONS.items():
            if a is p and b not in seen:
                seen.add(b)
                todo.append(b)
    assert seen == set(Phase)
    for p in (Phase.HOLD, Phase.CALIBRATING, Phase.AT_REST, Phase.TOUCHING):
        assert next_phase(p, Event.READY) is Phase.VISUAL
        assert next_phase(p, Event.SAFE_STOP) is Phase.WITHDRAWING


def test_the_withdrawal_is_final_and_an_unlisted_transition_is_refused():
    for e in Event:
        assert next_phase(Phase.WITHDRAWING, e) is Phase.WITHDRAWING
    with pytest.raises(PhaseError, match="no transition from 'visual' on TOUCHES_PLANNED"):
        next_phase(Phase.VISUAL, Event.TOUCHES_PLANNED)
    with pytest.raises(PhaseError):
        next_phase(Phase.HOLD, Event.CALIBRATED)


def test_the_calibration_then_touches_sequence():
    p = Phase.HOLD
    for e, want in (
        (Event.NEEDS_CALIBRATION, Phase.CALIBRATING),
        (Event.MOTION_AGAIN, Phase.CALIBRATING),
        (Event.CALIBRATED, Phase.AT_REST),
        (Event.TOUCHES_PLANNED, Phase.TOUCHING),
        (Event.READY, Phase.VISUAL),
    ):
        p = next_phase(p, e)
        assert p is want, e


# -- the running calibration -------------------------------------------------------------------
def test_belief_derives_its_projections_and_is_replaced_not_changed(world):
    c = world.controller_setup
    b = Belief.initial(c.camera, c.arm, c.T_world_obj)
    assert np.allclose(b.T_world_obj, c.T_world_obj, atol=1e-12)
    assert np.allclose(b.T_obj_world @ b.T_world_obj, np.eye(4), atol=1e-12)
    assert np.array_equal(b.M_o, projection_matrix(c.camera.K, b.T_cam_obj))
    assert np.allclose(b.M @ np.append(c.T_world_obj[:3, 3], 1.0), b.M_o @ [0, 0, 0, 1.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.T_cam_obj = np.eye(4)  # type: ignore[misc]
    # a new camera keeps the object where the old belief put it in the base
    moved = dataclasses.replace(
        c.camera, T_world_cam=make_T(rot_rpy(0.01, 0.0, 0.0), [0.0, 0.01, 0.0]) @ c.camera.T_world_cam
    )
    b2 = b.with_camera(moved, c.arm)
    assert b2.camera is moved and np.allclose(b2.T_world_obj, b.T_world_obj, atol=1e-12)
    assert not np.allclose(b2.T_cam_obj, b.T_cam_obj)
    b3 = b.with_object(b2.T_cam_obj)
    assert b3.camera is b.camera and np.allclose(b3.M_o, projection_matrix(c.camera.K, b2.T_cam_obj))


# -- the material's sag decision ---------------------------------------------------------------
def _material(ratio=2e-3):
    return MaterialBelief(ratio, ratio, "believed", estimate_sag=True)


def test_a_sag_below_what_the_image_resolves_keeps_the_belief():
    m = _material()
    assert m.judge_sag(0.05, 0.1, 0.3, 1e-4) is SagVerdict.UNRESOLVED
    assert m.ratio == 2e-3 and np.isinf(m.sigma) and "not measurable" in m.note
    assert m.judge_sag(-0.2, 0.01, 0.3, 1e-4) is SagVerdict.UNRESOLVED  # the top above its rest height


def test_a_measured_sag_scales_the_ratio_with_its_sd():
    m = _material()
    assert m.judge_sag(1.25, 0.02, 0.5, 1e-4) is SagVerdict.MEASURED
    assert m.ratio == pytest.approx(2.5e-3, rel=1e-12) and m.sag_measured
    # the sd: the image's share and the table height's (0.1 mm of a 0.5 mm sag)
    assert m.sigma == pytest.approx(2e-3 * np.hypot(0.02, 0.2), rel=1e-12)
    assert "1.250x" in m.note
    # a later unresolved sag keeps what was measured, note included
    note = m.note
    assert m.judge_sag(0.01, 0.1, 0.5, 1e-4) is SagVerdict.UNRESOLVED
    assert m.ratio == pytest.approx(2.5e-3) and m.note == note


def test_a_sag_beyond_the_material_factor_goes_back_to_the_belief():
    m = _material()
    m.judge_sag(1.25, 0.02, 0.5, 1e-4)
    assert m.judge_sag(MATERIAL_FACTOR * 1.1, 0.02, 0.5, 1e-4) is SagVerdict.REFUSED
    assert m.ratio == m.nominal and np.isinf(m.sigma) and not m.sag_measured
    assert "height or tilt" in m.note


def test_the_material_belief_from_the_setup(world):
    c = world.controller_setup
    m = MaterialBelief.from_setup(c, 1e-3)
    assert m.estimate_sag and not m.estimate_ratio and m.ratio == 1e-3
    off = dataclasses.replace(c, calibration=dataclasses.replace(c.calibration, table_sd=None))
    m = MaterialBelief.from_setup(off, 1e-3)
    assert not m.estimate_sag and "without the table prior" in m.note
    given = dataclasses.replace(c, calibration=dataclasses.replace(c.calibration, mode="given"))
    m = MaterialBelief.from_setup(given, 1e-3)
    assert m.estimate_ratio and not m.estimate_sag


# -- the safe stop's watches -------------------------------------------------------------------
def test_blind_time_counts_from_the_last_marker_seen_or_the_first_frame():
    s = SafeStop(max_blind=0.3, max_saturated=0.1)
    assert s.blind_for(1.0, False) == 0.0
    assert s.blind_for(1.2, False) == pytest.approx(0.2)
    assert s.blind_for(1.3, True) == 0.0
    assert s.blind_for(1.8, False) == pytest.approx(0.5)
    assert s.longest_blind == pytest.approx(0.5)
    assert s.saturated_for(2.0, True) == 0.0
    assert s.saturated_for(2.15, True) == pytest.approx(0.15)
    assert s.saturated_for(2.2, False) == 0.0
    assert s.saturated_for(2.3, True) == 0.0  # counted afresh


# -- the touches' fit --------------------------------------------------------------------------
def test_a_touch_fits_the_contact_height_of_a_hinge(world):
    c = world.controller_setup
    probe = TouchProbe(c)
    rng = np.random.default_rng(3)
    contact, k, z_surf = 0.0012, 40.0, 0.05
    h = np.arange(0.008, -0.004, -2.5e-5)
    f = k * np.maximum(0.0, contact - h) + rng.normal(0.0, c.force_sigma, len(h))
    tc = Touch(np.eye(3), np.zeros(3), 5, np.array([5]), z_surf, 0.0, (0.0, 1.0))
    tc.h, tc.f = list(h), list(f)
    tc.wrench = [np.array([0.0, 0.0, x, 0.0, 0.0, 0.0]) for x in f]
    tc.X_w = [np.zeros(3) for _ in f]
    tc.n_w = [np.array([0.0, 0.0, 1.0]) for _ in f]  # the face level
    probe.touches = [tc]
    assert probe.finish(np.eye(4)) == 1
    (m,) = probe.measured
    r0 = c.blade.contact_radius
    assert m.node == 5 and m.sd >= PROBE_SD_FLOOR
    assert m.z == pytest.approx(z_surf + contact - r0, abs=3 * max(m.sd, 2e-5))
    assert probe.report["status"] == "1 of 1 touches measured"


@pytest.mark.parametrize("tilt", [0.026, -0.026, 0.0])
def test_a_touch_with_its_face_tilted_on_the_top_measures_the_node_it_met(world, tilt):
    """A believed tilt across the path that is off tilts the blade's face on the true top: the
    face meets the top node 15 mm across from its cutting point X_R, at a height that differs
    from X_R's by tan(tilt) 15 mm (0.39 mm at 1.5 deg). The touch reports the node's own
    height, not X_R's."""
    c = world.controller_setup
    probe = TouchProbe(c)
    rng = np.random.default_rng(4)
    node, r0, k = 5, c.blade.contact_radius, 40.0
    z_node = 0.0502  # the node's true height (world = object frame here)
    X = c.mesh.node_rest[node] - np.array([0.0, 0.015, 0.0])  # X_R 15 mm across from the node
    n = np.array([0.0, -np.sin(tilt), np.cos(tilt)])  # the face tilted about the path (x)
    rise = np.tan(tilt) * 0.015  # the face over the node, above X_R
    z_surf = 0.0497
    h = np.arange(0.008, -0.004, -2.5e-5)  # X_R's height above z_surf
    contact = z_node + r0 - rise - z_surf  # X_R's height when the face meets the node
    f = k * np.maximum(0.0, contact - h) + rng.normal(0.0, c.force_sigma, len(h))
    tc = Touch(np.eye(3), X, node, np.array([node]), z_surf, 0.0, (0.0, 1.0))
    tc.h, tc.f = list(h), list(f)
    tc.wrench = [np.array([0.0, 0.0, x, 0.0, 0.0, 0.0]) for x in f]
    tc.X_w = [X.copy() for _ in f]
    tc.n_w = [n for _ in f]
    probe.touches = [tc]
    assert probe.finish(np.eye(4)) == 1
    (m,) = probe.measured
    assert m.z == pytest.approx(z_node, abs=3 * max(m.sd, 2e-5))


def test_the_touchs_model_force_is_solved_a_step_a_frame_and_completed_before_the_fit(world):
    """Planning the touches costs no model solve; each frame of the touches solves one height
    of the model's force over the first descent, and the fit completes the rest: the force is
    the same as solving them all at once."""
    import copy

    ctrl = ControllerSide(world.controller_setup, 1e-3)
    before = copy.deepcopy(ctrl.pred.obj)
    path = ctrl.touch.plan(0.0, world.q0, 8.0, ctrl.pred, (ctrl._tan_rest[0], ctrl._tan_rest[-1]), ctrl.belief)
    assert not isinstance(path, str), path
    tc = ctrl.touch.touches[0]
    assert tc.f_model is None and tc.h_model is not None
    for _ in range(5):
        ctrl.touch.model_step()
    assert tc.f_model is None and len(ctrl.touch._model.f) == 5  # type: ignore[union-attr]
    ctrl.touch.finish(ctrl.belief.T_obj_world)  # no readings: nothing measured, the force done
    assert tc.f_model is not None and len(tc.f_model) == len(tc.h_model)
    n_up = np.array([0.0, 0.0, 1.0])
    once = [
        float(ctrl.belief.T_world_obj[2, :3] @ before.settle(make_T(tc.R, tc.X_R + h * n_up), 0.0).contact.force)
        for h in tc.h_model - tc.h_offset
    ]
    np.testing.assert_array_equal(tc.f_model, once)
    assert np.max(tc.f_model) > 0.1  # the model's blade pressed the top


def test_a_touch_that_reads_nothing_is_not_believed(world):
    c = world.controller_setup
    probe = TouchProbe(c)
    tc = Touch(np.eye(3), np.zeros(3), 5, np.array([5]), 0.05, 0.0, (0.0, 1.0))
    h = np.arange(0.008, -0.004, -2.5e-4)
    tc.h, tc.f = list(h), list(np.random.default_rng(0).normal(0.0, c.force_sigma, len(h)))
    tc.wrench = [np.array([0.0, 0.0, x, 0, 0, 0]) for x in tc.f]
    tc.X_w = [np.zeros(3) for _ in h]
    tc.n_w = [np.array([0.0, 0.0, 1.0]) for _ in h]
    probe.touches = [tc, Touch(np.eye(3), np.zeros(3), 6, np.array([6]), 0.05, 0.0, (0.0, 1.0))]
    assert probe.finish(np.eye(4)) == 0
    assert [r["status"] for r in probe.report["touches"]] == ["no contact resolved", "no measurement (0 readings)"]
    assert probe.constraint(np.zeros((10, 3)), np.zeros((10, 3))) is None


# -- what crosses to the control path ----------------------------------------------------------
def test_the_shared_state_sends_once_fields_only_when_replaced(world):
    ctrl = ControllerSide(world.controller_setup, 1e-3)
    sent = ctrl.shared.first_sent()
    st = ctrl.shared.outgoing(sent)
    assert not set(Shared.ONCE) & set(st) and {"belief", "obs", "planner", "schedule", "material"} <= set(st)
    ctrl.begin_safe_stop(1.0, world.q0, "test")
    st = ctrl.shared.outgoing(sent)
    assert set(st) & set(Shared.ONCE) == {"withdrawal"}
    assert "withdrawal" not in ctrl.shared.outgoing(sent)
    assert ctrl.current_phase is Phase.WITHDRAWING and ctrl.phase(1.5) == "withdraw"


# -- the first frame's decision, on rendered images --------------------------------------------
def _first_frame(scen, clock=None):
    w = build_world(scen)
    obj = make_plant_object(w, np.random.default_rng(0))
    obj.settle(None)
    img = render(w.camera, scene_view(w, obj.node_pos, w.arm.knife_pose(w.q0)), noise_sigma=0.0)
    ctrl = ControllerSide(w.controller_setup, 1e-3)
    ctrl.clock = clock
    assert ctrl.current_phase is Phase.HOLD
    ctrl.on_frame(0.0, img, w.q0, np.zeros_like(w.q0))
    return w, ctrl


def test_a_path_planned_by_a_late_frame_starts_after_the_robots_time_now():
    """Where the frames are processed apart from the control loop, a frame can hand its results
    over long after its capture (here the robot's clock reads 0.8 s when the first frame's
    processing ends). The calibration motion it plans then starts at the robot's time now, not
    at the capture, and the approach moves as much. Until that start the
    arm is held where the motion begins."""
    s = default_scenario()
    _, ref = _first_frame(s)
    w, late = _first_frame(s, clock=lambda: 0.8)
    m_ref, m_late = ref.shared.excitation, late.shared.excitation
    assert m_late.t0 == pytest.approx(0.8)
    dt = m_late.t0 - m_ref.t0
    assert late.calibration_motions == (m_late,)
    assert m_late.t_end == pytest.approx(m_ref.t_end + dt)
    assert late.phases.start == pytest.approx(ref.phases.start + dt)
    for t in np.linspace(m_ref.t0, m_ref.t_end, 7):
        for a, b in zip(m_ref(t), m_late(t + dt)):
            assert np.allclose(a, b)
    q0 = np.zeros_like(w.q0)
    assert np.allclose(m_late(0.799)[0], w.q0) and np.allclose(m_late(0.799)[1], q0)
    # with the frame processed in time (the clock at the capture) nothing moves
    _, on_time = _first_frame(s, clock=lambda: 0.0)
    assert on_time.shared.excitation.t0 == m_ref.t0 and on_time.phases.start == ref.phases.start


def test_a_camera_off_its_belief_calibrates_first():
    w, ctrl = _first_frame(default_scenario())
    assert ctrl.current_phase is Phase.CALIBRATING
    assert ctrl.shared.vision.reprojection_px > w.controller_setup.calibration.excite_above_px
    assert ctrl.phases.start == pytest.approx(ctrl.calibration_motions[0].t_end + w.controller_setup.calibration.probe)
    out, y_d = ctrl.control(0.05, w.q0, np.zeros_like(w.q0))
    assert np.all(np.isnan(y_d)) and np.all(np.isfinite(out.tau))


def test_an_exact_given_calibration_hands_over_at_once():
    s = apply_overrides(default_scenario("exact"), {"calibration": {"mode": "given"}})
    w, ctrl = _first_frame(s)
    assert ctrl.current_phase is Phase.VISUAL and ctrl.planner is not None
    assert ctrl.calibration_motions == () and ctrl.phases.start == w.controller_setup.phases.start
    assert ctrl.shared.vision.reprojection_px < 1.0
    out, y_d = ctrl.control(0.05, w.q0, np.zeros_like(w.q0))
    assert np.all(np.isfinite(y_d))


def test_an_exact_online_calibration_measures_the_object_before_touching():
    w, ctrl = _first_frame(default_scenario("exact"))
    assert ctrl.current_phase is Phase.AT_REST  # no calibration motion: the pose, then the touches
    assert ctrl.touch.due and ctrl.calibration_motions == ()
    assert ctrl.shared.object_estimate is not None and ctrl.shared.object_estimate.rms_px < 1.0


@pytest.mark.parametrize("max_blind", [0.5, 1.6])
def test_the_plan_reaches_past_the_longest_blind_stretch(max_blind):
    """With no frame after the first, the controller rides blind for up to max_blind: its image
    plan (eq. 13-15) still follows the predicted path's pose plan over all of that stretch (here
    through the plunge's start), not held at the end of a shorter horizon."""
    s = apply_overrides(
        default_scenario("exact"), {"calibration": {"mode": "given"}, "controller": {"max_blind": max_blind}}
    )
    _, ctrl = _first_frame(s)
    pl = ctrl.planner
    ts = np.linspace(0.0, max_blind + 1.0 / s.rates.vision_hz, 60)
    pose_plan = PosePlan(ctrl.predicted_path(), ctrl.phases, pl.T0, pl.depth, pl.tension)
    want = pl.markers_images(pose_plan.many(ts))
    got = np.array([pl(t)[0] for t in ts])
    assert np.abs(want[-1] - want[0]).max() > 5.0  # the knife moves over the stretch
    assert np.abs(got - want).max() < 0.02
