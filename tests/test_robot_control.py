"""Arm model (eq. 22-23) and the visual tracking controller (eq. 24-29) on the UR5."""

import numpy as np
import pinocchio as pin
import pytest

import _tracking as tr
from viscut.camera import Camera, image_velocity, project
from viscut.controller.control import ControllerGains, VisualTrackingController
from viscut.controller.observer import MarkerObserver
from viscut.geometry import make_T
from viscut.plant.arm import ArmSim, ArmStopped
from viscut.robot import IKError


@pytest.fixture(scope="module")
def rig():
    return tr.setup()


def _q(arm, rng):
    return arm.ik(tr.T_des(0.0), tr.Q_SEED) + rng.uniform(-0.3, 0.3, 6)


def test_marker_jacobians_against_finite_differences(rig):
    arm, _ = rig
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd = _q(arm, rng), rng.normal(0, 0.5, 6)
        kin = arm.kinematics(q, qd)
        h = 1e-6
        fd = (arm.markers(q + h * qd) - arm.markers(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(np.einsum("ikn,n->ik", kin.J, qd), fd, atol=1e-8)
        # Jdot qd: the second derivative of the markers along q(t) = q + t qd
        fd2 = (arm.markers(q + h * qd) - 2 * arm.markers(q) + arm.markers(q - h * qd)) / h**2
        np.testing.assert_allclose(kin.Jdot_qd, fd2, atol=2e-3)
        Jp = arm.kinematics(q + 1e-6 * qd).J
        Jm = arm.kinematics(q - 1e-6 * qd).J
        np.testing.assert_allclose(kin.Jdot_qd, np.einsum("ikn,n->ik", (Jp - Jm) / 2e-6, qd), atol=1e-6)
        # the numba assembly of eq. (22) against its numpy reference
        for got, ref in zip((kin.T_world_knife, kin.X, kin.J, kin.J_knife, kin.r_base), arm._kinematics_ref(q)):
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)


def test_Hdot_equals_C_plus_CT(rig):
    arm, _ = rig
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, qd = _q(arm, rng), rng.normal(0, 1.0, 6)
        h = 1e-6
        Hdot = (arm.H(q + h * qd) - arm.H(q - h * qd)) / (2 * h)
        C = arm.C(q, qd)
        np.testing.assert_allclose(Hdot, C + C.T, atol=1e-7 * max(1.0, np.abs(Hdot).max()))
        assert np.allclose(arm.H(q), arm.H(q).T) and np.all(np.linalg.eigvalsh(arm.H(q)) > 0)
        # eq. (23) with Pinocchio's C reproduces RNEA
        qdd = rng.normal(0, 1, 6)
        np.testing.assert_allclose(
            arm.H(q) @ qdd + arm.C(q, qd) @ qd + arm.G(q), pin.rnea(arm.model, arm.data, q, qd, qdd), atol=1e-9
        )


def test_eq20_chained_with_eq22_against_projected_markers(rig):
    arm, cam = rig
    rng = np.random.default_rng(2)
    M = cam.M()
    for _ in range(5):
        q, qd = _q(arm, rng), rng.normal(0, 0.5, 6)
        kin = arm.kinematics(q)
        ydot = image_velocity(M, kin.X, np.einsum("ikn,n->ik", kin.J, qd))
        h = 1e-6
        fd = (project(M, arm.markers(q + h * qd))[0] - project(M, arm.markers(q - h * qd))[0]) / (2 * h)
        np.testing.assert_allclose(ydot, fd, rtol=1e-6, atol=1e-5)
        # the observer's per-step form of the same (eq. 16, 20-22 written out, issue #14)
        obs = MarkerObserver(arm, cam)
        y, yd = obs.estimate(q, qd, arm.kinematics(q, qd))
        np.testing.assert_allclose(y, project(M, arm.markers(q))[0].ravel(), atol=1e-9)
        np.testing.assert_allclose(yd, fd.ravel(), rtol=1e-6, atol=1e-5)


def test_free_space_tracking_converges(rig):
    """From about 20 px off, the image error falls below 0.5 px within 2 s (achieved: 0.32 s)
    and keeps falling: 0.012 px at 2 s and 0.0007 px from 3 s on (bounds 3x those)."""
    arm, cam = rig
    r = tr.run(arm, cam, duration=6.0)
    assert 12.0 < r["init_err"] < 30.0  # starts about 20 px off
    first = np.argmax(r["err"] < 0.5)
    assert r["err"][first] < 0.5 and first * 1e-3 < 1.0
    assert r["err"][first:].max() < 0.5, "the error must stay below 0.5 px once there"
    assert r["err"][2000:].max() < 0.036
    assert r["err"][3000:].max() < 0.002
    # torques are clipped at the limits; the clip engages only in the first moments
    assert r["tau_max"] <= 1.0 + 1e-12
    assert np.flatnonzero(r["sat"]).max(initial=0) * 1e-3 < 0.2
    assert r["damped"] == 0


@pytest.mark.slow
def test_constant_force_on_knife(rig):
    """10 N along the cut: the paper's law (k_i = 0) settles 1.15 px off (achieved 1.146 px, the
    stiffness lambda K1 gives against that force); the integral removes it, to 0.038 px
    from 2 s and 0.003 px from 5 s (bounds 3x those)."""
    arm, cam = rig
    F = np.array([10.0, 0.0, 0.0])  # along the cut direction
    r = tr.run(arm, cam, duration=6.0, force=F)  # viscut's default gains (with k_i)
    assert r["err"][2000:].max() < 0.12
    assert r["err"][5000:].max() < 0.01
    rp = tr.run(arm, cam, duration=6.0, force=F, ki=0.0)
    steady = rp["err"][5000:]
    assert 0.9 < steady.min() and steady.max() < 1.4, (steady.min(), steady.max())


@pytest.mark.parametrize("seed", [3, 6])
def test_30hz_vision_with_noise(rig, seed, capsys):
    """30 Hz vision with 0.3 px marker noise between 1 kHz steps. Achieved over seeds 3-7:
    steady image RMS 0.086-0.094 px and knife 3D RMS 0.31-0.46 mm; bounds 0.2 px and 1.2 mm
    (about 2.5x the worst seed)."""
    arm, cam = rig
    r = tr.run(arm, cam, duration=6.0, vision_hz=30.0, noise_px=0.3, seed=seed)
    rms = np.sqrt(np.mean(r["rms"][2000:] ** 2))
    e3 = 1e3 * np.sqrt(np.mean(r["e3"][2000:] ** 2))
    with capsys.disabled():
        print(f"\n30 Hz vision, 0.3 px noise, seed {seed}: steady image RMS {rms:.3f} px, knife 3D RMS {e3:.2f} mm")
    assert rms <= 0.2
    assert e3 < 1.2


def test_unreachable_and_non_finite_requests_stop_cleanly(rig):
    arm, cam = rig
    with pytest.raises(IKError, match="not reached"):
        arm.ik(make_T(np.eye(3), [2.0, 0.0, 0.5]), tr.Q_SEED, max_iter=200)
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    sim = ArmSim(arm, q0)
    with pytest.raises(ArmStopped, match="non-finite"):
        sim.step(np.full(6, np.nan))
    # falling under gravity with no torque ends at a joint limit with a message, not NaN
    sim = ArmSim(arm, q0)
    with pytest.raises(ArmStopped, match="limit"):
        for _ in range(5000):
            sim.step(np.zeros(6))
    assert np.all(np.isfinite(sim.q))


def test_arm_step_kernels_match_the_numpy_reference(rig):
    # ArmSim.step (numba torque clip and state checks, no Jacobian for a zero wrench) against
    # ArmSim._step_ref: the same states to the bit and the same stops, with random torques
    # (some past the limits), knife forces and torques, zero wrenches and none
    arm, _ = rig
    rng = np.random.default_rng(5)
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    for trial in range(6):
        a, b = ArmSim(arm, q0, friction=0.5), ArmSim(arm, q0, friction=0.5)
        stops = []
        for k in range(400):
            tau = rng.normal(0.0, 1.5, 6) * arm.tau_limit * (0.2 if trial < 3 else 1.0)
            f = (None, np.zeros(3), rng.normal(0.0, 5.0, 3))[k % 3]
            m = None if k % 2 else rng.normal(0.0, 0.2, 3)
            out = []
            for sim, fn in ((a, ArmSim.step), (b, ArmSim._step_ref)):
                try:
                    fn(sim, tau, f, m)
                    out.append(None)
                except ArmStopped as e:
                    out.append(str(e))
            assert out[0] == out[1]
            assert np.array_equal(a.q, b.q) and np.array_equal(a.qd, b.qd)
            assert np.array_equal(a.tau_applied, b.tau_applied) and a.saturated == b.saturated
            if out[0] is not None:
                stops.append(out[0])
                break
        if trial >= 3:
            assert stops  # the large torques end at a limit, both ways alike


@pytest.mark.parametrize("b", [0.5, 40.0, 1e4])
def test_viscous_friction_only_dissipates_at_any_value(rig, b):
    """Gravity compensated (tau = G(q)), the arm's kinetic energy obeys dT/dt = -b |qd|^2
    (H-dot - 2C is skew). Checked against the friction's work summed over the steps at a
    moderate b; at any b it never grows (with the friction explicit, b = 40 ran away at the
    wrist and 1e4 at the first step)."""
    arm, _ = rig
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    sim = ArmSim(arm, q0, dt=1e-3, friction=b)
    sim.qd = np.full(6, 0.3)
    T = [0.5 * sim.qd @ arm.H(sim.q) @ sim.qd]
    work = 0.0
    for _ in range(200):
        sim.step(arm.G(sim.q))
        work += b * float(sim.qd @ sim.qd) * sim.dt
        T.append(0.5 * sim.qd @ arm.H(sim.q) @ sim.qd)
    T = np.array(T)
    assert np.all(np.isfinite(T)) and np.all(np.diff(T) <= 1e-12 * T[0])
    if b == 0.5:
        assert T[-1] < 0.95 * T[0]  # it does dissipate
        assert abs((T[0] - T[-1]) - work) < 0.03 * work
    else:
        assert T[-1] < 1e-3 * T[0]


def test_singular_DJ_is_damped_and_reported(rig):
    arm, cam = rig
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    ctl = VisualTrackingController(arm, cam, ControllerGains(), q0)
    A = np.random.default_rng(0).normal(size=(6, 6))
    A[5] = A[4]  # rank 5
    inv, damped, cond = ctl._inv(A)
    assert damped and np.all(np.isfinite(inv)) and cond > 1e12
    inv, damped, _ = ctl._inv(np.eye(6))
    assert not damped and np.allclose(inv, np.eye(6))


def _random_6x6(rng, decades: float) -> np.ndarray:
    """A random 6x6 whose singular values span up to ``decades`` orders of magnitude."""
    U, _, Vt = np.linalg.svd(rng.normal(size=(6, 6)))
    return U @ np.diag(np.logspace(0, -rng.uniform(1, decades), 6)) @ Vt


def test_jacobi_singular_values_match_lapack():
    """The control kernel's one-sided Jacobi singular values (issue #14) against
    numpy.linalg.svd: random, ill-conditioned (down to 1e-14) and rank-deficient 6x6."""
    from viscut.controller._kernels import singular_values

    rng = np.random.default_rng(11)
    for k in range(300):
        A = _random_6x6(rng, 14) if k % 3 == 0 else rng.normal(size=(6, 6))
        if k % 5 == 0:
            A[:, 2] = 2.0 * A[:, 1]
        ref = np.linalg.svd(A, compute_uv=False)
        np.testing.assert_allclose(singular_values(A), ref, rtol=0, atol=1e-14 * ref[0])


def test_gauss_jordan_inverse_matches_lapack():
    """The control kernel's small-matrix inverse (issue #14) against numpy.linalg.inv: random,
    ill-conditioned (to 1e-10) and permuted 6x6 (pivoting needed); a singular one is refused."""
    from viscut.controller._kernels import inverse

    rng = np.random.default_rng(12)
    out = np.empty((6, 6))
    for k in range(200):
        A = _random_6x6(rng, 10) if k % 4 == 0 else rng.normal(size=(6, 6))
        if k % 4 == 1:
            A = np.triu(A, 1)[rng.permutation(6)] + 1e-3 * np.eye(6)[rng.permutation(6)]
        assert inverse(A, out)
        ref = np.linalg.inv(A)
        cond = np.linalg.cond(A)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13 * cond * np.abs(ref).max())
        np.testing.assert_allclose(out @ A, np.eye(6), rtol=0, atol=1e-12 * cond)
    S = rng.normal(size=(6, 6))
    S[3] = 0.0
    assert not inverse(S, out)


def test_observer_kernel_matches_the_numpy_reference(rig):
    """The observer's per-step prediction (one numba kernel, issue #14) against the numpy
    form of eq. (16), (20)-(22), with and without the per-marker offset."""
    arm, cam = rig
    rng = np.random.default_rng(13)
    obs = MarkerObserver(arm, cam)
    for k in range(10):
        q, qd = _q(arm, rng), rng.normal(0, 0.5, 6)
        kin = arm.kinematics(q, qd)
        y, yd = obs._predict(q, qd, kin)
        y_ref, yd_ref = obs._predict_ref(q, qd, kin)
        np.testing.assert_allclose(y, y_ref, rtol=1e-14, atol=1e-10)
        np.testing.assert_allclose(yd, yd_ref, rtol=1e-12, atol=1e-9)
        obs.offset[:] = rng.normal(0, 3.0, (3, 2))
        ye, yde = obs.estimate(q, qd, kin)
        np.testing.assert_allclose(ye, (y_ref + obs.offset).ravel(), rtol=1e-14, atol=1e-10)
        np.testing.assert_allclose(yde, yd_ref.ravel(), rtol=1e-12, atol=1e-9)
    # a camera looking away: the kernel refuses and the observer names the markers
    from viscut.camera import Camera, PointsBehindCamera

    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    away = MarkerObserver(arm, Camera(cam.K, cam.T_world_cam @ flip, cam.width, cam.height))
    with pytest.raises(PointsBehindCamera):
        away.estimate(q, qd, kin)
    # NaN joints: NaN out (never the kernel's unwritten buffer), as the reference gives
    y_nan, yd_nan = obs.estimate(np.full_like(q, np.nan), qd)
    assert np.isnan(y_nan).all() and np.isnan(yd_nan).all()


def test_numba_controller_step_matches_the_numpy_reference(rig):
    """VisualTrackingController.step (the fused numba kernel) against step_ref (the equations in
    numpy) at random states, and a near-singular D J (the damped branch); the integral state
    evolves identically."""
    arm, cam = rig
    rng = np.random.default_rng(3)
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    a = VisualTrackingController(arm, cam, ControllerGains(), q0)
    b = VisualTrackingController(arm, cam, ControllerGains(), q0)
    for k in range(30):
        q = _q(arm, rng)
        qd = rng.normal(0, 0.3, 6)
        y = project(cam.M(), arm.markers(q))[0].ravel() + rng.normal(0, 2.0, 6)
        yd = rng.normal(0, 20.0, 6)
        y_d = y + rng.normal(0, 2.0, 6)
        yd_d, ydd_d = rng.normal(0, 20.0, 6), rng.normal(0, 50.0, 6)
        if k == 29:  # the markers nearly in a line through the camera centre: D J near-singular
            a.gains = b.gains = ControllerGains(sigma_min=0.5)
        oa = a.step(q, qd, y, yd, y_d, yd_d, ydd_d, 1e-3)
        ob = b.step_ref(q, qd, y, yd, y_d, yd_d, ydd_d, 1e-3)
        for f in ("qd_r", "qdd_r", "S_q", "S_y", "image_error"):
            va, vb = getattr(oa, f), getattr(ob, f)
            assert np.allclose(va, vb, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(vb).max())), f
        scale = max(1.0, np.abs(ob.tau).max())
        assert np.abs(oa.tau - ob.tau).max() < 1e-9 * scale
        assert oa.damped == ob.damped and oa.saturated == ob.saturated
        assert np.isclose(oa.cond_DJ, ob.cond_DJ, rtol=1e-9)
        assert np.array_equal(a.int_err, b.int_err)
    assert a.damped_steps == b.damped_steps == 1


@pytest.mark.parametrize("method", ["step", "step_ref"])
def test_eq26_qdd_r_is_the_time_derivative_of_qd_r(rig, method):
    """qdd_r (the analytic derivative of eq. 26) against central differences of qd_r along one
    consistent trajectory: the joints follow q(t) = q0 + v t + a t^2 / 2, y and yd are the
    markers' true projections and image velocities there, the desired image trajectory is a
    quadratic in t, and the integral state grows at Delta_y. Every term of the derivative
    (Z ydd_r, Zdot yd_r, Ddot J qd_r, D Jdot qd_r, the integral's k_i Delta_y) moves qd_r;
    dropping any one of them fails this. Achieved: 3e-10 to 9e-10 of |qdd_r| over the four
    states; the bound, 1e-8, leaves room for the differences' round-off at h = 1e-5 s."""
    arm, cam = rig
    rng = np.random.default_rng(21)
    M = cam.M()
    for _ in range(4):
        q0, v, acc = _q(arm, rng), rng.normal(0, 0.4, 6), rng.normal(0, 2.0, 6)
        y0 = project(M, arm.markers(q0))[0].ravel()
        c0, c1, c2 = rng.normal(0, 3.0, 6), rng.normal(0, 30.0, 6), rng.normal(0, 40.0, 6)
        I0 = rng.normal(0, 0.05, 6)
        ctl = VisualTrackingController(arm, cam, ControllerGains(ki=20.0, ki_band=1e9), q0)

        def at(t, dy0=None):
            q, qd = q0 + v * t + 0.5 * acc * t * t, v + acc * t
            kin = arm.kinematics(q, qd)
            y = project(M, kin.X)[0].ravel()
            yd = image_velocity(M, kin.X, np.einsum("ikn,n->ik", kin.J, qd)).ravel()
            y_d = y0 + c0 + c1 * t + c2 * t * t
            if dy0 is not None:  # the integral as it grows through t = 0
                ctl.int_err[:] = I0 + dy0 * t
            out = getattr(ctl, method)(q, qd, y, yd, y_d, c1 + 2 * c2 * t, 2 * c2, 0.0)
            return out, y - y_d

        _, dy0 = at(0.0)
        mid, _ = at(0.0, dy0)
        h = 1e-5
        fd = (at(h, dy0)[0].qd_r - at(-h, dy0)[0].qd_r) / (2 * h)
        assert not mid.damped
        np.testing.assert_allclose(mid.qdd_r, fd, rtol=0, atol=1e-8 * np.abs(fd).max())


def test_observer_offset_filter_follows_its_closed_form(rig):
    """MarkerObserver.measure in predict mode: the first frame sets each marker's offset to
    measured - predicted; later frames move it by the gain 1 - exp(-dt / offset_tau), so a step
    of the true offset is followed as 1 - (1 - g)^n; a marker missing from a frame keeps its
    offset; offset_tau = 0 takes the latest frame; white pixel noise is cut to the EMA's
    stationary sd sigma sqrt(g / (2 - g)) (checked against 4000 frames, within 10 %)."""
    arm, cam = rig
    rng = np.random.default_rng(31)
    q = _q(arm, rng)
    y0 = project(cam.M(), arm.markers(q))[0]
    c, d = rng.normal(0, 4.0, (3, 2)), rng.normal(0, 2.0, (3, 2))
    obs = MarkerObserver(arm, cam, mode="predict", offset_tau=0.15)
    assert not obs.has_offset
    obs.measure(0.0, q, y0 + c, np.ones(3, bool))
    np.testing.assert_allclose(obs.offset, c, atol=1e-9)
    assert obs.has_offset
    dt = 1 / 30
    g = 1 - np.exp(-dt / 0.15)
    vis = np.array([True, False, True])
    for n in range(1, 11):
        obs.measure(n * dt, q, y0 + c + d, vis)
        np.testing.assert_allclose(obs.offset[vis], (c + d * (1 - (1 - g) ** n))[vis], atol=1e-9)
        np.testing.assert_allclose(obs.offset[1], c[1], atol=1e-9)  # missing: unchanged
    # the estimate is the prediction plus the offset
    y, yd = obs.estimate(q, np.zeros(6))
    np.testing.assert_allclose(y, (y0 + obs.offset).ravel(), atol=1e-9)
    np.testing.assert_allclose(yd, 0.0, atol=1e-9)
    # a new calibration restarts the offsets from the next frame
    obs.set_model(arm, cam)
    assert not obs.has_offset and np.all(obs.offset == 0)
    obs.measure(1.0, q, y0 - c, np.ones(3, bool))
    np.testing.assert_allclose(obs.offset, -c, atol=1e-9)
    # tau = 0: no filter
    raw = MarkerObserver(arm, cam, mode="predict", offset_tau=0.0)
    for n in range(3):
        raw.measure(n * dt, q, y0 + n * d, np.ones(3, bool))
    np.testing.assert_allclose(raw.offset, 2 * d, atol=1e-9)
    # white noise: the EMA's stationary sd
    noisy = MarkerObserver(arm, cam, mode="predict", offset_tau=0.15)
    sigma = 0.5
    off = []
    for n in range(4000):
        noisy.measure(n * dt, q, y0 + rng.normal(0, sigma, (3, 2)), np.ones(3, bool))
        off.append(noisy.offset.copy())
    sd = np.std(np.array(off[100:]))
    assert abs(sd / (sigma * np.sqrt(g / (2 - g))) - 1) < 0.1, sd
    with pytest.raises(ValueError, match="offset_tau"):
        MarkerObserver(arm, cam, offset_tau=-1.0)
    with pytest.raises(ValueError, match="mode"):
        MarkerObserver(arm, cam, mode="kalman")
    with pytest.raises(ValueError, match="drift"):
        MarkerObserver(arm, cam, drift=-0.1)


def test_fused_observer_measures_the_noise_and_weighs_it(rig):
    """The fused observer (the default): a bias that random-walks at the observer's drift rate,
    under white pixel noise, is estimated with the Kalman filter's own variance (checked over
    40 runs, within 25 %), the pixel noise
    is measured from the innovations (within 10 % of the truth, 0.5 px and 0.05 px), and the
    offset's error is smaller than the fixed-gain filter's (0.40x of it here). With sharp
    markers the gain stays high: a 2 px bias step is followed to 0.1 px within 8 frames."""
    arm, cam = rig
    rng = np.random.default_rng(7)
    q = _q(arm, rng)
    y0 = project(cam.M(), arm.markers(q))[0]
    c = rng.normal(0, 3.0, (3, 2))
    dt, sigma, n = 1 / 30, 0.5, 600
    z = arm.markers(q) @ cam.M()[2, :3] + cam.M()[2, 3]
    err_fused, err_ema, var, sig = [], [], [], []
    for trial in range(40):
        fused = MarkerObserver(arm, cam, drift=4e-5)  # m/sqrt(s): about 0.05 px/sqrt(s) here
        ema = MarkerObserver(arm, cam, mode="predict")
        rate = fused.drift_px(z)[:, None]
        assert np.all((rate > 0.03) & (rate < 0.08)), rate
        b = c.copy()
        for k in range(n):
            b = b + rng.normal(0, 1.0, (3, 2)) * rate * np.sqrt(dt)
            y = y0 + b + rng.normal(0, sigma, (3, 2))
            fused.measure(k * dt, q, y, np.ones(3, bool))
            ema.measure(k * dt, q, y, np.ones(3, bool))
        err_fused.append(fused.offset - b)
        err_ema.append(ema.offset - b)
        var.append(fused.var.copy())
        sig.append(fused.pixel_sigma)
    e2 = float(np.mean(np.square(err_fused)))
    assert abs(e2 / float(np.mean(var)) - 1) < 0.25, (e2, np.mean(var))
    assert abs(np.mean(sig) / sigma - 1) < 0.1, np.mean(sig)
    assert np.sqrt(e2) < 0.55 * np.sqrt(float(np.mean(np.square(err_ema))))
    # sharp markers: the noise is measured small and a bias step is followed within frames
    sharp = MarkerObserver(arm, cam)
    for k in range(200):
        c = c + rng.normal(0, 1.0, (3, 2)) * sharp.drift_px(z)[:, None] * np.sqrt(dt)
        sharp.measure(k * dt, q, y0 + c + rng.normal(0, 0.05, (3, 2)), np.ones(3, bool))
    assert abs(sharp.pixel_sigma / 0.05 - 1) < 0.1, sharp.pixel_sigma
    v0 = sharp.var.copy()
    stray = np.zeros((3, 2))
    stray[0] = 3.0  # one stray detection does not reopen the variance
    sharp.measure(200 * dt, q, y0 + c + stray, np.ones(3, bool))
    assert sharp.var[0] < 2 * v0[0]
    step = np.full((3, 2), 2.0)
    for k in range(201, 209):
        sharp.measure(k * dt, q, y0 + c + step + rng.normal(0, 0.05, (3, 2)), np.ones(3, bool))
    assert np.all(np.abs(sharp.offset - c - step) < 0.1), sharp.offset - c - step


def test_bias_var_is_the_calibrations_spread_of_the_image(rig):
    """The bias variance a calibration's covariance allows, per coordinate, against sampling
    the calibration: a focal sd of 1 % and a principal-point sd of 2 px, each alone and
    both, within 10 % of the sampled variance of (perturbed - believed) projections."""
    arm, cam = rig
    rng = np.random.default_rng(21)
    q = _q(arm, rng)
    X = arm.markers(q)
    y0 = project(cam.M(), X)[0]
    z = X @ cam.M()[2, :3] + cam.M()[2, 3]
    zero = {k: 0.0 for k in ("focal", "position", "rotation", "mount_position", "mount_rotation")}
    for sd in ({"focal": 0.01}, {"principal": 2.0}, {"focal": 0.01, "principal": 2.0}):
        obs = MarkerObserver(arm, cam)
        obs.set_model(arm, cam, {**zero, "principal": 0.0, **sd})
        d = []
        for _ in range(4000):
            K = cam.K.copy()
            K[:2, :2] *= 1.0 + rng.normal(0, sd.get("focal", 0.0))
            K[:2, 2] += rng.normal(0, sd.get("principal", 0.0), 2)
            d.append(project(Camera(K, cam.T_world_cam, cam.width, cam.height).M(), X)[0] - y0)
        sampled = np.mean(np.square(d), axis=(0, 2))  # per marker, per coordinate
        np.testing.assert_allclose(obs.bias_var(y0, z), sampled, rtol=0.1)


def test_held_calibration_gives_the_encoders_prediction_until_the_image_refutes_it(rig):
    """After a calibration held (``set_model(..., hold=True)``), the control gets the
    encoders' prediction through it, however the detections scatter: a bias within what the
    calibration's covariance allows (0.5 px) under 0.5 px noise keeps the hold for 900 frames
    while the tracked offset (the detection windows' prediction) finds the bias to 0.15 px. A
    6 px jump (a camera knocked) is beyond it: the hold is released within 6 frames, saying
    why, and the estimate then follows the detections to 0.3 px. Without the hold the
    estimate has the offset from the start."""
    arm, cam = rig
    rng = np.random.default_rng(22)
    q = _q(arm, rng)
    y0 = project(cam.M(), arm.markers(q))[0]
    sd = {
        "focal": 0.001,
        "position": 0.0005,
        "rotation": 0.0005,
        "mount_position": 0.0002,
        "mount_rotation": 0.002,
        "principal": 0.3,
    }
    obs = MarkerObserver(arm, cam)
    obs.set_model(arm, cam, sd, hold=True)
    bias = np.full((3, 2), 0.5 / np.sqrt(2))
    for k in range(900):
        obs.measure(k / 30, q, y0 + bias + rng.normal(0, 0.5, (3, 2)), np.ones(3, bool))
        assert obs.held, (k, obs.released)
    np.testing.assert_allclose(obs.estimate(q, np.zeros(6))[0], y0.ravel(), atol=1e-9)
    assert np.all(np.abs(obs.predict_image(q) - y0 - bias) < 0.15)
    jump = bias + np.array([6.0, 0.0])
    for k in range(900, 906):
        obs.measure(k / 30, q, y0 + jump + rng.normal(0, 0.5, (3, 2)), np.ones(3, bool))
    assert not obs.held and "px" in (obs.released or "")
    for k in range(906, 960):
        obs.measure(k / 30, q, y0 + jump + rng.normal(0, 0.5, (3, 2)), np.ones(3, bool))
    assert np.all(np.abs(obs.estimate(q, np.zeros(6))[0] - (y0 + jump).ravel()) < 0.3)
    free = MarkerObserver(arm, cam)
    free.set_model(arm, cam, sd)
    for k in range(60):
        free.measure(k / 30, q, y0 + bias + rng.normal(0, 0.5, (3, 2)), np.ones(3, bool))
    assert not free.held
    assert np.all(np.abs(free.estimate(q, np.zeros(6))[0] - (y0 + bias).ravel()) < 0.3)


def test_fused_observer_trusts_detection_more_when_the_calibration_is_rough(rig):
    """The offset's variance grows with the image motion in proportion to the calibration's
    uncertainty (a focal error scales the motion): the same moving marker with a 5 %
    focal sd gets a larger gain than with 0.05 %, and a marker at rest gets the drift alone."""
    arm, cam = rig
    rng = np.random.default_rng(8)
    q = _q(arm, rng)
    gains = {}
    for name, sd in (("rough", 0.05), ("good", 0.0005)):
        obs = MarkerObserver(arm, cam, drift=0.0)
        obs.set_model(
            arm, cam, {"focal": sd, "position": 0.0, "rotation": 0.0, "mount_position": 0.0, "mount_rotation": 0.0}
        )
        qk = q.copy()
        for k in range(60):
            qk = qk + 0.01  # every joint moves: the markers sweep the image
            y = project(cam.M(), arm.markers(qk))[0] + rng.normal(0, 0.3, (3, 2))
            obs.measure(k / 30, qk, y, np.ones(3, bool))
        grow = obs._bias_change_var(project(cam.M(), arm.markers(qk + 0.01))[0], np.full(3, 0.5), np.eye(3))
        gains[name] = float(np.mean(obs.var / (obs.var + obs.R)))
        assert np.all(grow > 0)
    assert gains["rough"] > 3 * gains["good"], gains
    still = MarkerObserver(arm, cam, drift=0.0)
    assert np.all(still._bias_change_var(np.zeros((3, 2)), np.full(3, 0.5), np.eye(3)) == 0)


def test_observer_hold_mode_holds_and_differences(rig):
    """Hold mode: before any frame, the encoders' prediction; then the last measurement, a
    missing marker keeping its last value; the velocity is the finite difference of frames,
    halved toward each new one: a constant image velocity v is reached as v (1 - 0.5^n)."""
    arm, cam = rig
    rng = np.random.default_rng(32)
    q = _q(arm, rng)
    obs = MarkerObserver(arm, cam, mode="hold")
    y, _ = obs.estimate(q, np.zeros(6))
    np.testing.assert_allclose(y, project(cam.M(), arm.markers(q))[0].ravel(), atol=1e-9)
    y0, v = rng.normal(300, 50, (3, 2)), rng.normal(0, 30.0, (3, 2))
    dt = 1 / 30
    obs.measure(0.0, q, y0, np.ones(3, bool))
    for n in range(1, 8):
        obs.measure(n * dt, q, y0 + v * n * dt, np.ones(3, bool))
        y, yd = obs.estimate(q, np.zeros(6))
        np.testing.assert_allclose(y, (y0 + v * n * dt).ravel(), atol=1e-9)
        np.testing.assert_allclose(yd, (v * (1 - 0.5**n)).ravel(), atol=1e-9)
    last = y.reshape(3, 2).copy()
    obs.measure(8 * dt, q, np.full((3, 2), 1e4), np.array([False, True, False]))
    y, _ = obs.estimate(q, np.zeros(6))
    np.testing.assert_allclose(y.reshape(3, 2)[[0, 2]], last[[0, 2]], atol=1e-12)
    assert np.all(y.reshape(3, 2)[1] == 1e4)


def test_damped_inverse_counts_and_its_condition_number(rig):
    """_inv: an exact inverse with its condition number when D J is well conditioned; the
    damped least-squares inverse (A^T (A A^T + mu^2 I)^-1, checked in closed form) below
    sigma_min; an infinite condition number for a singular matrix; each damped step counted
    once; a non-finite torque refused with its message."""
    arm, cam = rig
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    ctl = VisualTrackingController(arm, cam, ControllerGains(sigma_min=1e-3, damping=1e-2), q0)
    rng = np.random.default_rng(8)
    A = rng.normal(size=(6, 6))
    inv, damped, cond = ctl._inv(A)
    assert not damped and cond == pytest.approx(np.linalg.cond(A), rel=1e-12)
    np.testing.assert_allclose(inv @ A, np.eye(6), atol=1e-10)
    U, s, Vt = np.linalg.svd(A)
    s[-1] = 1e-6 * s[0]  # below sigma_min
    B = U @ np.diag(s) @ Vt
    inv, damped, cond = ctl._inv(B)
    mu2 = (1e-2 * s[0]) ** 2
    assert damped and cond == pytest.approx(1e6, rel=1e-6)
    np.testing.assert_allclose(inv, B.T @ np.linalg.inv(B @ B.T + mu2 * np.eye(6)), rtol=1e-10, atol=1e-14)
    s[-1] = 0.0
    _, damped, cond = ctl._inv(U @ np.diag(s) @ Vt)
    assert damped and cond > 1e15  # a singular matrix: its smallest singular value is round-off
    _, damped, cond = ctl._inv(np.diag([3.0, 2.0, 1.0, 1.0, 1.0, 0.0]))  # an exact zero singular value
    assert damped and cond == np.inf
    q = _q(arm, rng)
    y = project(cam.M(), arm.markers(q))[0].ravel()
    ctl.gains = ControllerGains(sigma_min=0.99)  # every step damped
    for k in range(3):
        ctl.step_ref(q, np.zeros(6), y, np.zeros(6), y, np.zeros(6), np.zeros(6), 1e-3)
        ctl.step(q, np.zeros(6), y, np.zeros(6), y, np.zeros(6), np.zeros(6), 1e-3)
    assert ctl.damped_steps == 6
    for fn in (ctl.step_ref, ctl.step):
        with pytest.raises(FloatingPointError, match="non-finite torque"):
            fn(q, np.zeros(6), y, np.full(6, np.nan), y, np.zeros(6), np.zeros(6), 1e-3)


def test_observer_reference_without_kinematics_and_behind_the_camera(rig):
    """_predict_ref computes the kinematics itself when not given them, and refuses markers
    behind the camera."""
    from viscut.camera import Camera, PointsBehindCamera

    arm, cam = rig
    obs = MarkerObserver(arm, cam)
    rng = np.random.default_rng(14)
    q, qd = _q(arm, rng), rng.normal(0, 0.5, 6)
    y, yd = obs._predict_ref(q, qd)
    y2, yd2 = obs._predict_ref(q, qd, arm.kinematics(q, qd))
    np.testing.assert_array_equal(y, y2)
    np.testing.assert_array_equal(yd, yd2)
    away = MarkerObserver(arm, Camera(cam.K, cam.T_world_cam @ np.diag([1.0, -1.0, -1.0, 1.0]), cam.width, cam.height))
    with pytest.raises(PointsBehindCamera):
        away._predict_ref(q, qd)


def test_eq26_and_eq29_against_the_camera_and_rnea(rig):
    """Eq. (26): the joint velocity qd_r moves the markers in the image at exactly yd_r
    (eq. 24, written out here), by the camera module's eq. (20); eq. (27)-(28) are the
    differences to the measured velocities. Eq. (29): on the reference (qd = qd_r, yd = yd_r,
    so S_q = S_y = 0) the torque is Pinocchio's inverse dynamics RNEA(q, qd, qdd_r)."""
    arm, cam = rig
    M = cam.M()
    rng = np.random.default_rng(23)
    g = ControllerGains()
    compared = 0
    for _ in range(4):
        q, qd = _q(arm, rng), rng.normal(0, 0.3, 6)
        ctl = VisualTrackingController(arm, cam, g, q)
        kin = arm.kinematics(q, qd)
        y = project(M, kin.X)[0].ravel()
        yd = image_velocity(M, kin.X, np.einsum("ikn,n->ik", kin.J, qd)).ravel()
        y_d, yd_d, ydd_d = y + rng.normal(0, 1.0, 6), rng.normal(0, 20.0, 6), rng.normal(0, 50.0, 6)
        out = ctl.step_ref(q, qd, y, yd, y_d, yd_d, ydd_d, 1e-3)
        dy = y - y_d
        yd_r = yd_d - g.lambda_ * dy - g.ki * (dy * 1e-3)  # the integral after its first step
        np.testing.assert_allclose(
            image_velocity(M, kin.X, np.einsum("ikn,n->ik", kin.J, out.qd_r)).ravel(),
            yd_r,
            rtol=1e-9,
            atol=1e-9 * np.abs(yd_r).max(),
        )
        np.testing.assert_allclose(out.S_q, qd - out.qd_r, atol=1e-15)
        np.testing.assert_allclose(out.S_y, yd - yd_r, atol=1e-9)
        # on the reference: qd = qd_r and yd = yd_r, with no image error and no integral
        ref = VisualTrackingController(arm, cam, g, q)
        yd0 = image_velocity(M, kin.X, np.einsum("ikn,n->ik", kin.J, qd)).ravel()
        on = ref.step_ref(q, qd, y, yd0, y, yd0, ydd_d, 0.0)
        np.testing.assert_allclose(on.qd_r, qd, atol=1e-10)
        assert np.abs(on.S_q).max() < 1e-10 and np.abs(on.S_y).max() < 1e-8
        tau_id = pin.rnea(arm.model, arm.data, q, qd, on.qdd_r)
        if np.all(np.abs(tau_id) < arm.tau_limit):  # (the torque is clipped at the limits)
            np.testing.assert_allclose(on.tau, tau_id, rtol=1e-9, atol=1e-9 * np.abs(tau_id).max())
            compared += 1
        kern = VisualTrackingController(arm, cam, g, q).step(q, qd, y, yd0, y, yd0, ydd_d, 0.0)
        np.testing.assert_allclose(kern.tau, on.tau, rtol=1e-9, atol=1e-9)
    assert compared >= 2


def test_joint_tracker_is_computed_torque_and_converges(rig):
    """JointTracker (the calibration motion's law): tau = H (qdd_d + Kd (qd_d - qd) + Kp (q_d -
    q)) + C qd + G with Kp = omega^2, Kd = 2 zeta omega, checked in closed form; on the arm it
    follows a smooth joint trajectory from 0.05 rad off to 1e-4 rad within 1 s."""
    arm, _ = rig
    from viscut.controller.control import JointTracker

    tracker = JointTracker(arm, omega=25.0, zeta=1.0)
    rng = np.random.default_rng(17)
    q, qd = _q(arm, rng), rng.normal(0, 0.2, 6)
    q_d, qd_d, qdd_d = q + rng.normal(0, 0.01, 6), rng.normal(0, 0.1, 6), rng.normal(0, 0.5, 6)
    out = tracker.step(q, qd, q_d, qd_d, qdd_d)
    a = qdd_d + 50.0 * (qd_d - qd) + 625.0 * (q_d - q)
    ref = arm.H(q) @ a + arm.C(q, qd) @ qd + arm.G(q)
    np.testing.assert_allclose(out.tau, np.clip(ref, -arm.tau_limit, arm.tau_limit), rtol=1e-12, atol=1e-12)
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    sim = ArmSim(arm, q0 + 0.05, 1e-3)
    errs = []
    for k in range(1500):
        t = k * 1e-3
        s = 0.1 * np.sin(2 * t)
        qr, qdr, qddr = q0 + s, np.full(6, 0.2 * np.cos(2 * t)), np.full(6, -0.4 * np.sin(2 * t))
        sim.step(tracker.step(sim.q, sim.qd, qr, qdr, qddr).tau)
        errs.append(np.abs(sim.q - q0 - 0.1 * np.sin(2 * (t + 1e-3))).max())
    assert max(errs[1000:]) < 1e-4, max(errs[1000:])


def test_controller_reset_and_a_new_calibration(rig):
    """reset clears the integral and the damped count and takes K1 = kappa H(q) at the given
    q; set_model makes the next step use the new camera (the same as a controller built with
    it)."""
    from viscut.camera import Camera
    from viscut.geometry import look_at

    arm, cam = rig
    q0 = arm.ik(tr.T_des(0.0), tr.Q_SEED)
    ctl = VisualTrackingController(arm, cam, ControllerGains(), q0)
    ctl.int_err[:] = 1.0
    ctl.damped_steps = 3
    q1 = q0 + 0.1
    ctl.reset(q1)
    assert np.all(ctl.int_err == 0) and ctl.damped_steps == 0
    np.testing.assert_allclose(ctl.K1, 300.0 * arm.H(q1), rtol=1e-12)
    cam2 = Camera(cam.K, look_at([0.47, -0.40, 0.37], [0.45, 0.0, 0.06]), cam.width, cam.height)
    ctl.set_model(arm, cam2)
    fresh = VisualTrackingController(arm, cam2, ControllerGains(), q0)
    fresh.K1 = ctl.K1.copy()
    y = project(cam2.M(), arm.markers(q1))[0].ravel()
    args = (q1, np.zeros(6), y + 1.0, np.zeros(6), y, np.zeros(6), np.zeros(6), 1e-3)
    np.testing.assert_allclose(ctl.step(*args).tau, fresh.step(*args).tau, rtol=1e-12)
