"""Mass-spring model (eq. 1), equilibrium solver, knife contact and cutting, embedding."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from viscut.deform import Blade, DeformableObject, EquilibriumSolver, blade_vector, contact, from_mesh, sever
from viscut.deform.knife import segment_crosses_blade
from viscut.deform.model import (
    SpringModel,
    delta_sum,
    delta_sum_ref,
    energy_grad,
    energy_grad_ref,
    explicit_step,
    explicit_step_ref,
)
from viscut.geometry import make_T, rot_rpy
from viscut.mesh import box_mesh, embed_points, pull_back

G = 9.81


def chain(n: int, k: float, m: float, L: float) -> SpringModel:
    """A vertical chain: node 0 fixed at the top, n springs below it."""
    z = -L * np.arange(n + 1)
    node = np.column_stack([np.zeros(n + 1), np.zeros(n + 1), z])
    springs = np.column_stack([np.arange(n), np.arange(1, n + 1)])
    fixed = np.zeros(n + 1, bool)
    fixed[0] = True
    return SpringModel(node, springs, np.full(n, L), np.full(n, k), np.arange(n), np.full(n + 1, m), fixed, k_nominal=k)


def chain_analytic(n, k, m, L):
    # spring i (between node i and i+1) carries the weight of nodes i+1..n
    elong = (n - np.arange(n)) * m * G / k
    return -np.concatenate([[0.0], np.cumsum(L + elong)])


def test_hanging_chain_equilibrium_matches_analytic():
    n, k, m, L = 12, 50.0, 0.02, 0.01
    mod = chain(n, k, m, L)
    res = EquilibriumSolver(tol=1e-12).solve(mod, mod.node_rest.copy())
    assert res.converged
    elong = -np.diff(res.pos[:, 2]) - L
    exact = -np.diff(chain_analytic(n, k, m, L)) - L
    np.testing.assert_allclose(elong, exact, rtol=1e-6)
    np.testing.assert_allclose(res.pos[:, :2], 0.0, atol=1e-15)


def test_eq1_iteration_converges_to_the_same_equilibrium():
    n, k, m, L = 6, 50.0, 0.02, 0.01
    mod = chain(n, k, m, L)
    alpha = 0.4 / (k * 2)  # theta1 * max_degree = 0.4 < 1
    th = np.array([alpha * k, alpha * m])
    x = mod.node_rest.copy()
    for _ in range(4000):
        x = explicit_step(mod, x, th)
    np.testing.assert_allclose(x[:, 2], chain_analytic(n, k, m, L), rtol=1e-9)


def newton_reference(mod: SpringModel, x0: np.ndarray, iters: int = 30) -> np.ndarray:
    """Independent equilibrium: Newton on the exact (dense) spring Hessian, numpy only."""
    free = np.flatnonzero(mod.node_free)
    dof = (3 * free[:, None] + np.arange(3)).ravel()
    i, j = mod.spring_nodes.T
    k, L = mod.spring_stiffness, mod.spring_rest_len
    x = x0.copy()
    n3 = 3 * mod.n_nodes
    for _ in range(iters):
        d = x[i] - x[j]
        l = np.linalg.norm(d, axis=1)
        e = d / l[:, None]
        f = (k * (l - L))[:, None] * e
        g = -mod.node_mass[:, None] * mod.gravity
        np.add.at(g, i, f)
        np.add.at(g, j, -f)
        B = k[:, None, None] * (
            e[:, :, None] * e[:, None, :] * (L / l)[:, None, None] + (1 - L / l)[:, None, None] * np.eye(3)
        )
        H = np.zeros((n3, n3))
        for a_, b_, sg in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            for r in range(3):
                for c in range(3):
                    np.add.at(H, (3 * a_ + r, 3 * b_ + c), sg * B[:, r, c])
        step = np.linalg.solve(H[np.ix_(dof, dof)], g.ravel()[dof])
        x.reshape(-1)[dof] -= step
        if np.abs(step).max() < 1e-16:
            break
    return x


def test_lattice_column_settles_to_its_static_elongations():
    # a column of the tet lattice hanging from its top face, stretched ~2-10 % by its weight
    mesh = box_mesh((0.02, 0.02, 0.12), 0.01, density=100.0, fixed="none")
    top = mesh.node_rest[:, 2] > mesh.top_z - 1e-9
    mod = replace(from_mesh(mesh, 5.0), node_fixed=top)
    for pre in ("twogrid", "pd"):
        res = EquilibriumSolver(tol=1e-11, max_iter=3000, preconditioner=pre).solve(mod, mod.node_rest.copy())
        assert res.converged, pre
        ref = newton_reference(mod, res.pos)
        i, j = mod.spring_nodes.T
        elong = np.linalg.norm(res.pos[i] - res.pos[j], axis=1) - mod.spring_rest_len
        elong_ref = np.linalg.norm(ref[i] - ref[j], axis=1) - mod.spring_rest_len
        assert np.abs(elong_ref).max() > 0.02 * mod.spring_rest_len.min()  # a real deformation
        np.testing.assert_allclose(elong, elong_ref, rtol=1e-6, atol=1e-6 * np.abs(elong_ref).max())
        # statics, analytic for any lattice: across every horizontal cut between layers the
        # springs' vertical forces carry exactly the weight of the nodes below
        z0 = mod.node_rest[:, 2]
        f = mod.spring_stiffness * elong
        uz = (res.pos[i, 2] - res.pos[j, 2]) / np.linalg.norm(res.pos[i] - res.pos[j], axis=1)
        for zc in np.unique(z0)[:-1] + 0.005:
            below_i, below_j = z0[i] < zc, z0[j] < zc
            crossing = below_i != below_j
            sign = np.where(below_i, 1.0, -1.0)  # force on the lower node, upwards positive
            carried = np.sum((-f * uz * sign)[crossing])
            weight = mod.node_mass[z0 < zc].sum() * G
            assert carried == pytest.approx(weight, rel=1e-6), (pre, zc)


def test_bar_compressed_between_fixed_ends_has_uniform_strain():
    n, L, k = 10, 0.01, 30.0
    x = L * np.arange(n + 1)
    node = np.column_stack([x, np.zeros(n + 1), np.zeros(n + 1)])
    fixed = np.zeros(n + 1, bool)
    fixed[[0, n]] = True
    mod = SpringModel(
        node,
        np.column_stack([np.arange(n), np.arange(1, n + 1)]),
        np.full(n, L),
        np.full(n, k) * (1 + 0.5 * np.sin(np.arange(n))),
        np.arange(n),
        np.full(n + 1, 1e-3),
        fixed,
        gravity=np.zeros(3),
        k_nominal=k,
    )
    start = node.copy()
    start[:, 0] *= 0.8  # the end face moved in by 20 %
    start[1:n, 0] += np.random.default_rng(3).uniform(-0.002, 0.002, n - 1)
    res = EquilibriumSolver(tol=1e-12).solve(mod, start)
    # springs in series: equal force, so strain is inversely proportional to stiffness
    strain = np.diff(res.pos[:, 0]) / L - 1.0
    force = mod.spring_stiffness * strain * L
    np.testing.assert_allclose(force, force.mean(), rtol=1e-7)
    # homogeneous stiffness: exactly uniform strain
    mod2 = replace(mod, spring_stiffness=np.full(n, k))
    res2 = EquilibriumSolver(tol=1e-12).solve(mod2, start)
    np.testing.assert_allclose(np.diff(res2.pos[:, 0]) / L - 1.0, -0.2, rtol=1e-9)


@pytest.mark.parametrize(
    "A", [np.diag([1.1, 0.95, 1.02]), np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.05], [0.02, 0.0, 0.97]])]
)
def test_patch_test_affine_deformation_is_equilibrium(A):
    mesh = box_mesh((0.06, 0.05, 0.04), 0.01)
    r = mesh.node_rest
    lo, hi = r.min(axis=0), r.max(axis=0)
    boundary = np.any(np.isclose(r, lo) | np.isclose(r, hi), axis=1)
    mod = replace(from_mesh(mesh, 50.0), node_fixed=boundary, gravity=np.zeros(3))
    affine = r @ A.T
    start = affine.copy()
    start[~boundary] += np.random.default_rng(0).normal(0, 1e-3, (int((~boundary).sum()), 3))
    res = EquilibriumSolver(tol=1e-12).solve(mod, start)
    assert res.converged
    np.testing.assert_allclose(res.pos, affine, atol=1e-9)
    # and the affine state itself has zero net force on interior nodes
    f = delta_sum(mod, affine, mod.spring_stiffness)
    assert np.abs(f[~boundary]).max() < 1e-12 * 50.0


@pytest.mark.parametrize("spacing", [0.02, 0.011, 0.007])
def test_numba_kernels_match_reference(spacing):
    rng = np.random.default_rng(int(spacing * 1e4))
    mesh = box_mesh((0.1, 0.06, 0.04), spacing)
    mod = from_mesh(mesh, 40.0, 0.3, rng)
    pos = mesh.node_rest + rng.normal(0, 2e-3, mesh.node_rest.shape)
    ref = delta_sum_ref(mod, pos)
    np.testing.assert_allclose(delta_sum(mod, pos), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    th = np.array([0.02, 3e-6])
    ref = explicit_step_ref(mod, pos, th)
    np.testing.assert_allclose(explicit_step(mod, pos, th), ref, rtol=1e-12, atol=0)
    E, g = energy_grad(mod, pos)
    Er, gr = energy_grad_ref(mod, pos)
    assert abs(E - Er) <= 1e-12 * abs(Er)
    np.testing.assert_allclose(g, gr, rtol=1e-12, atol=1e-12 * np.abs(gr).max())


def test_lbfgs_kernels_match_the_numpy_two_loop_recursion():
    from viscut.deform import _kernels

    rng = np.random.default_rng(11)
    h, n = 5, 40
    S, Y = rng.normal(size=(h, n, 3)), rng.normal(size=(h, n, 3))
    Y += 3 * S  # positive curvature s.y > 0
    rho = 1.0 / np.einsum("kij,kij->k", S, Y)
    g = rng.normal(size=(n, 3))
    for count, head in ((0, 0), (3, 3), (5, 2)):
        order = [(head - 1 - k) % h for k in range(count)]  # newest first
        q = g.copy()
        al = {}
        for p in order:
            al[p] = rho[p] * np.vdot(S[p], q)
            q -= al[p] * Y[p]
        r = 0.5 * q  # any H0
        for p in reversed(order):
            r += S[p] * (al[p] - rho[p] * np.vdot(Y[p], r))
        for blas in (False, True):  # the dot products by a loop or by BLAS (the one-call solve)
            qk, alpha = np.empty_like(g), np.zeros(h)
            _kernels.lbfgs_first_loop(g, S, Y, rho, count, head, alpha, qk, blas)
            np.testing.assert_allclose(qk, q, rtol=1e-12, atol=1e-12 * np.abs(q).max())
            rk = 0.5 * qk
            _kernels.lbfgs_second_loop(rk, S, Y, rho, count, head, alpha, blas)
            np.testing.assert_allclose(rk, r, rtol=1e-12, atol=1e-12 * np.abs(r).max())


def test_contact_energy_gradient_matches_finite_difference():
    rng = np.random.default_rng(5)
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, rng)
    bv = blade_vector(make_T(rot_rpy(0.05, -0.1, 0.2), [0.021, 0.0013, mesh.top_z - 0.006]), Blade(0.04, 0.05))
    pos = mesh.node_rest + rng.normal(0, 5e-4, mesh.node_rest.shape)
    E, g = energy_grad(mod, pos, bv)
    assert np.any(energy_grad(mod, pos, bv)[1] != energy_grad(mod, pos)[1])
    h = 1e-7
    for _ in range(30):
        i, d = rng.integers(mod.n_nodes), rng.integers(3)
        p1, p2 = pos.copy(), pos.copy()
        p1[i, d] += h
        p2[i, d] -= h
        fd = (energy_grad(mod, p1, bv)[0] - energy_grad(mod, p2, bv)[0]) / (2 * h)
        assert fd == pytest.approx(g[i, d], rel=1e-4, abs=1e-7)


def test_blade_wrench_kernels_match_the_numpy_reference_and_the_energy():
    """The contact's wrench on the blade (numba kernels, issue #14) against the numpy
    reference, and its force against Newton's third law from the energy: the object's force
    on the blade is the sum over nodes of the gradient of the contact's share of the energy
    (the straight springs' gradients sum to zero)."""
    from viscut.deform.knife import _blade_wrench_ref, blade_wrench

    rng = np.random.default_rng(9)
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, rng)
    blade = Blade(0.04, 0.05, contact_radius=0.004)
    seen_nodes = 0
    for k in range(12):
        T = make_T(
            rot_rpy(*rng.normal(0, 0.1, 3)),
            [rng.uniform(0.01, 0.07), rng.uniform(-0.01, 0.01), mesh.top_z - rng.uniform(0.0, 0.01)],
        )
        bv = blade_vector(T, blade)
        pos = mesh.node_rest + rng.normal(0, 5e-4, mesh.node_rest.shape)
        c = contact(mod, pos, bv)
        assert len(c.springs) > 0
        F = _routed_forces(mod, pos, bv, c)
        f_ref, t_ref = _blade_wrench_ref(pos, bv, c.points, F)
        f, t = blade_wrench(pos, bv, c.points, F)
        scale = np.abs(f_ref).max() + 1e-12
        np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(c.force, f, rtol=0, atol=1e-12 * scale)
        g_with = energy_grad(mod, pos, bv)[1]
        g_without = energy_grad(mod, pos)[1]
        np.testing.assert_allclose(c.force, (g_with - g_without).sum(axis=0), rtol=1e-9, atol=1e-9 * scale)
        # the node penalty is exercised: nodes within the contact radius of the quad
        loc = (pos - T[:3, 3]) @ T[:3, :3]
        da = loc[:, 0] - np.clip(loc[:, 0], -blade.length, 0.0)
        dc = loc[:, 2] - np.clip(loc[:, 2], 0.0, blade.height)
        seen_nodes += int(np.sum(np.sqrt(da**2 + loc[:, 1] ** 2 + dc**2) < blade.contact_radius))
    assert seen_nodes > 10


def _routed_forces(mod, pos, bv, c):
    """The routed springs' forces on the blade, from the kernel's full output."""
    from viscut.deform import _kernels

    s = mod.n_springs
    strain, pts, frc = np.empty(s), np.zeros((s, 3)), np.zeros((s, 3))
    _kernels.blade_contact(pos, mod.spring_nodes, mod.spring_rest_len, mod.spring_stiffness, bv, strain, pts, frc)
    return frc[c.springs]


def test_contact_energy_is_smooth_where_routed_springs_slip_off_an_edge():
    # springs whose crossing point is within the contact radius of a blade edge are partly
    # engaged; the energy gradient there must match finite differences (no kink), and along a
    # path that carries a crossing point across the edge the energy has no jump
    rng = np.random.default_rng(8)
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, rng)
    blade = Blade(0.04, 0.05, contact_radius=0.004)
    T = make_T(rot_rpy(0.03, -0.05, 0.15), [0.021, 0.0013, mesh.top_z - 0.0055])
    bv = blade_vector(T, blade)
    pos = mesh.node_rest + rng.normal(0, 5e-4, mesh.node_rest.shape)
    R, p = T[:3, :3], T[:3, 3]
    loc = (pos - p) @ R
    i, j = mod.spring_nodes.T
    cross = (loc[i, 1] >= 0) != (loc[j, 1] >= 0)
    sc = loc[i, 1] / np.where(cross, loc[i, 1] - loc[j, 1], 1.0)
    c = loc[i] + sc[:, None] * (loc[j] - loc[i])
    dmin = np.minimum.reduce([c[:, 2], -c[:, 0], c[:, 0] + blade.length, blade.height - c[:, 2]])
    band = np.flatnonzero(cross & (dmin > 0) & (dmin < blade.contact_radius))
    assert len(band) >= 3
    E, g = energy_grad(mod, pos, bv)
    h = 1e-8
    for s_ in band:
        for node in mod.spring_nodes[s_]:
            for d in range(3):
                p1, p2 = pos.copy(), pos.copy()
                p1[node, d] += h
                p2[node, d] -= h
                fd = (energy_grad(mod, p1, bv)[0] - energy_grad(mod, p2, bv)[0]) / (2 * h)
                assert fd == pytest.approx(g[node, d], rel=1e-5, abs=1e-9)
    # one spring through the blade: (a) stretched, its free end lowered so the crossing point
    # slips off the cutting edge; (b) compressed, its free end moved so the shortest route
    # switches from the cutting edge to the back edge (a tie of two routes: with a hard
    # minimum the slope jumps there and a compressed spring comes to rest on the kink).
    # Along both paths the energy's slope has no jump.
    bv1 = blade_vector(np.eye(4), Blade(0.04, 0.05, contact_radius=0.002))
    for rest, start, axis, stop in (
        (0.01, [-0.02, -0.006, 0.004], 2, -0.012),
        (0.012, [-0.034, -0.004, 0.003], 0, -0.040),
    ):
        node = np.array([[start[0], 0.004 if rest > 0.01 else 0.006, start[2]], start])
        one = SpringModel(
            node,
            np.array([[0, 1]]),
            np.array([rest]),
            np.array([40.0]),
            np.array([0]),
            np.full(2, 1e-3),
            np.array([True, False]),
            gravity=np.zeros(3),
            k_nominal=40.0,
        )
        slope = []
        for v in np.linspace(start[axis], stop, 801):
            x = node.copy()
            x[1, axis] = v
            slope.append(energy_grad(one, x, bv1)[1][1, axis])
        jumps = np.abs(np.diff(slope))
        assert jumps.max() < 5 * np.median(jumps) + 1e-12, rest


@pytest.mark.parametrize("pre", ["twogrid", "pd", "factor"])
def test_solver_reports_true_residual(pre):
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(0))
    solver = EquilibriumSolver(tol=1e-6, preconditioner=pre)
    blade = Blade(0.06, 0.06)
    bv = blade_vector(make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - 0.003]), blade)
    res = solver.solve(mod, mesh.node_rest.copy(), bv)
    assert res.converged and res.residual <= 1e-6
    _, g = energy_grad(mod, res.pos, bv)
    free = mod.node_free
    i, j = mod.spring_nodes.T
    f = mod.spring_stiffness * np.abs(np.linalg.norm(res.pos[i] - res.pos[j], axis=1) - mod.spring_rest_len)
    mag = np.bincount(i, f, mod.n_nodes) + np.bincount(j, f, mod.n_nodes)
    scale = max(np.linalg.norm(mod.node_mass[free, None] * mod.gravity), np.linalg.norm(mag[free]))
    assert np.linalg.norm(g[free]) / scale <= 1e-6
    # an iteration cap that is hit is reported, never passed off as converged
    capped = EquilibriumSolver(tol=1e-12, max_iter=2, preconditioner=pre).solve(mod, mesh.node_rest.copy(), bv)
    assert not capped.converged and capped.iterations == 2 and capped.residual > 1e-12


def test_preconditioners_reach_the_same_equilibrium_and_twogrid_needs_fewer_iterations():
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(1))
    blade = Blade(0.06, 0.06)
    T = make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - 0.002])
    T2 = make_T(np.eye(3), [0.0301, 0.0013, mesh.top_z - 0.0021])
    out = {}
    for pre in ("twogrid", "pd"):
        s = EquilibriumSolver(tol=1e-10, max_iter=2000, preconditioner=pre)
        base = s.solve(mod, s.solve(mod, mesh.node_rest.copy()).pos, blade_vector(T, blade)).pos
        res = s.solve(mod, base, blade_vector(T2, blade))
        assert res.converged
        out[pre] = res
    np.testing.assert_allclose(out["twogrid"].pos, out["pd"].pos, atol=1e-9)
    assert out["twogrid"].iterations < 0.5 * out["pd"].iterations


def test_twogrid_preconditioner_is_symmetric_positive_definite_with_the_knife():
    from viscut.deform.precond import TwoGrid

    mesh = box_mesh((0.04, 0.03, 0.02), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(2))
    pos = mesh.node_rest + np.random.default_rng(3).normal(0, 5e-4, mesh.node_rest.shape) * mod.node_free[:, None]
    bv = blade_vector(make_T(np.eye(3), [0.02, 0.002, mesh.top_z - 0.006]), Blade(0.02, 0.02))
    for nu in (1, 2):
        pc = TwoGrid(nu=nu, coarse_ratio=1.5)
        pc.build(mod, np.zeros(mod.n_nodes))
        pc.update(mod, pos, bv, np.zeros(mod.n_nodes))
        assert pc._wslot.sum() > 0 and pc._nc > 0  # the knife and the coarse grid both take part
        free = np.flatnonzero(mod.node_free)
        cols = []
        for k in range(3 * len(free)):
            e = np.zeros((mod.n_nodes, 3))
            e[free[k // 3], k % 3] = 1.0
            z = pc.apply(e)
            assert np.all(z[mod.node_fixed] == 0.0)
            cols.append(z[free].ravel())
        M = np.array(cols).T
        np.testing.assert_allclose(M, M.T, atol=1e-12 * np.abs(M).max())
        assert np.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0


def test_twogrid_fine_operator_is_the_spring_hessian():
    # numba Hessian blocks against central differences of the gradient, on a stretched mesh
    # (all springs in tension, so the PSD projection is inactive and the blocks are exact)
    from viscut.deform.precond import TwoGrid

    mesh = box_mesh((0.03, 0.02, 0.02), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(6))
    rng = np.random.default_rng(7)
    c = mesh.node_rest.mean(axis=0)
    pos = c + 1.08 * (mesh.node_rest - c) + rng.normal(0, 1e-4, mesh.node_rest.shape)
    pc = TwoGrid(reg=0.0)
    pc.build(mod, np.zeros(mod.n_nodes))
    pc.update(mod, pos, None, np.zeros(mod.n_nodes))
    free = np.flatnonzero(mod.node_free)
    loc = -np.ones(mod.n_nodes, int)
    loc[free] = np.arange(len(free))
    H = np.zeros((3 * len(free), 3 * len(free)))
    sym = [(0, 0, 0), (1, 1, 1), (2, 2, 2), (0, 1, 3), (1, 0, 3), (0, 2, 4), (2, 0, 4), (1, 2, 5), (2, 1, 5)]
    for i in free:
        for a, b, k in sym:
            H[3 * loc[i] + a, 3 * loc[i] + b] = pc._D[i, k]
        for p in range(pc._adj_ptr[i], pc._adj_ptr[i + 1]):
            j = pc._adj_other[p]
            if loc[j] >= 0:
                for a, b, k in sym:
                    H[3 * loc[i] + a, 3 * loc[j] + b] -= pc._AB[p, k]
    h = 1e-7
    Hfd = np.zeros_like(H)
    for col in range(3 * len(free)):
        xp, xm = pos.copy(), pos.copy()
        xp[free[col // 3], col % 3] += h
        xm[free[col // 3], col % 3] -= h
        Hfd[:, col] = (energy_grad(mod, xp)[1][free].ravel() - energy_grad(mod, xm)[1][free].ravel()) / (2 * h)
    np.testing.assert_allclose(H, Hfd, atol=1e-6 * np.abs(Hfd).max())


def test_extrapolated_warm_start_reaches_the_same_equilibrium_in_fewer_iterations():
    """Issue #14: the object update starts from the last equilibrium moved on by its last
    change when that has the lower energy. A knife pressing steadily into the surface (no
    cut): the same equilibria to the solver's tolerance, fewer iterations; a guess with a
    higher energy is not used."""
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(1))
    Ts = [make_T(np.eye(3), [0.03 + 3e-4 * k, 0.0013, mesh.top_z - 0.0005 - 1e-4 * k]) for k in range(12)]
    objs = {}
    for extrapolate in (True, False):
        obj = DeformableObject(mesh, mod, Blade(0.06, 0.06), fracture_strain=10.0, solver=EquilibriumSolver(tol=1e-6))
        if not extrapolate:
            obj._extrapolated = lambda T: None
        obj.settle(None)
        its, pos = [], []
        for T in Ts:
            rep = obj.settle(T)
            assert rep.result.converged and rep.cut == 0
            its.append(rep.result.iterations)
            pos.append(obj.node_pos.copy())
        objs[extrapolate] = (its, pos)
    sag = mesh.top_z - objs[False][1][-1][:, 2].min()
    for a, b in zip(objs[True][1], objs[False][1]):
        assert np.abs(a - b).max() < 1e-4 * sag
    print("iterations with / without the extrapolated start:", objs[True][0], objs[False][0])
    assert sum(objs[True][0][2:]) < 0.9 * sum(objs[False][0][2:])
    solver = EquilibriumSolver(tol=1e-8)
    bv = blade_vector(Ts[-1], Blade(0.06, 0.06))
    base = objs[False][1][-2]
    plain = solver.solve(mod, base, bv)
    bad = solver.solve(mod, base, bv, guess=base + np.random.default_rng(0).normal(0, 0.003, base.shape))
    assert bad.iterations == plain.iterations and np.array_equal(bad.pos, plain.pos)


def test_twogrid_coarse_update_after_cuts_equals_a_rebuild():
    from viscut.deform.precond import TwoGrid

    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(5))
    solver = EquilibriumSolver()
    pos = solver.solve(mod, mesh.node_rest.copy()).pos
    Rh = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # horizontal: frees the top slab
    for T in (make_T(np.eye(3), [0.06, 0.001, 0.025]), make_T(Rh, [0.06, -0.05, 0.0251])):
        mod, ev = sever(mod, pos, blade_vector(T, Blade(0.12, 0.1)), fracture_strain=-1.0)
        assert ev
        res = solver.solve(mod, pos)
        assert res.converged
        pos = res.pos
    pc = solver.precond
    assert pc.coarse_updates == 2 and pc.coarse_rebuilds == 1 and res.floating_nodes > 0
    fresh = TwoGrid()
    fresh.build(mod, solver._prox)
    np.testing.assert_allclose(pc._Ac, fresh._Ac, rtol=0, atol=1e-12 * np.abs(fresh._Ac).max())
    # the smoother's adjacency, carried over the cuts (issue #14), is the one a rebuild makes
    for name in ("_adj_spring", "_adj_other", "_adj_first", "_adj_ptr", "_adj_mid"):
        assert np.array_equal(getattr(pc, name), getattr(fresh, name)), name
    # and so is the operator: the same preconditioned vector at the current state
    bv = blade_vector(make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - 0.004]), Blade(0.06, 0.06))
    for p_ in (pc, fresh):
        p_.update(mod, pos, bv, solver._prox)
    r = np.random.default_rng(1).normal(size=pos.shape)
    r[mod.node_fixed] = 0.0
    np.testing.assert_allclose(pc.apply(r), fresh.apply(r), rtol=1e-9, atol=1e-12)


def test_twogrid_keeps_its_coarse_factor_over_small_cuts():
    """Issue #14: a cut of fewer than ``refactor_fraction`` of the springs updates the coarse
    matrix but keeps its factorisation; the solve still reaches the equilibrium a freshly
    built preconditioner reaches; past the fraction, it is factorised again."""
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(5))
    solver = EquilibriumSolver(tol=1e-9)
    pos = solver.solve(mod, mesh.node_rest.copy()).pos
    pc = solver.precond
    assert pc.coarse_factorisations == 1
    few = mod.without_springs(np.arange(0, int(0.005 * mod.n_springs)))  # 0.5 % of the springs
    res = solver.solve(few, pos)
    assert res.converged and pc.coarse_updates == 1 and pc.coarse_factorisations == 1
    ref = EquilibriumSolver(tol=1e-9).solve(few, pos)
    np.testing.assert_allclose(res.pos, ref.pos, atol=1e-9)
    more = few.without_springs(np.arange(0, int(0.01 * mod.n_springs)))  # 1.5 % in all since the factor
    assert solver.solve(more, res.pos).converged and pc.coarse_factorisations == 2


def test_blade_pushes_surface_down_before_it_cuts():
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(1))
    obj = DeformableObject(mesh, mod, Blade(0.06, 0.06), fracture_strain=0.08)
    obj.settle(None)
    under = (np.abs(mesh.node_rest[:, 1]) < 0.005) & (np.abs(mesh.node_rest[:, 0] + 0.0) < 0.02)
    under &= mesh.node_rest[:, 2] > mesh.top_z - 1e-9
    rep = obj.settle(make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - 0.002]))
    assert rep.result.converged and rep.cut == 0
    sink = mesh.top_z - obj.node_pos[under, 2].min()
    assert sink > 3e-4  # the surface sinks under the edge
    assert rep.contact.force[2] > 0.01  # and pushes the knife up
    # deeper, it gives way: springs are severed and recorded in material coordinates
    for d in np.linspace(0.003, 0.012, 10):
        rep = obj.settle(make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - d]))
        assert rep.result.converged
    assert len(obj.cuts) > 10
    X = np.array([c.point_material for c in obj.cuts])
    assert np.all(np.abs(X[:, 1] - 0.0013) < 0.008) and np.all(X[:, 0] < 0.03 + 1e-9)


def test_per_spring_fracture_strain_is_honoured_after_cuts():
    """Thresholds given per spring of the uncut model (by spring_id) decide which springs break,
    also after earlier cuts renumbered the springs."""
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    mod = from_mesh(mesh, 40.0)
    obj = DeformableObject(mesh, mod, Blade(0.06, 0.06), fracture_strain=0.08)
    obj.settle(None)
    for d in np.linspace(0.002, 0.008, 4):
        obj.settle(make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - d]))
    assert obj.cuts  # some springs are gone: current indices differ from spring ids
    T = make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - 0.010])
    bv = blade_vector(T, obj.blade)
    c = contact(obj.model, obj.node_pos, bv)
    assert len(c.springs) >= 2
    ids = obj.model.spring_id[c.springs]
    thr = np.full(mod.n_springs, np.inf)
    thr[ids[0]] = -1.0  # only this one may break
    new, events = sever(obj.model, obj.node_pos, bv, thr)
    assert [e.spring_id for e in events] == [int(ids[0])]
    assert new.n_springs == obj.model.n_springs - 1


def _full_blade(x0: float, depth_from_bottom: float) -> tuple[np.ndarray, Blade]:
    # blade plane x = x0 (knife y = world x), edge along world y, from below the bottom up
    R = np.column_stack([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return make_T(R, [x0, -0.06, depth_from_bottom]), Blade(0.12, 0.2)


def test_cut_through_leaves_two_pieces_halfway_one_and_matches_brute_force():
    mesh = box_mesh((0.1, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.1, np.random.default_rng(2))
    # halfway: the blade's edge at mid height
    T, blade = _full_blade(0.0037, 0.02)
    half, ev = sever(mod, mesh.node_rest, blade_vector(T, blade), fracture_strain=-1.0)
    brute = {s for s in range(mod.n_springs) if segment_crosses_blade(*mesh.node_rest[mod.spring_nodes[s]], T, blade)}
    assert {e.spring_id for e in ev} == brute and len(brute) > 0
    assert half.components()[0] == 1
    # all the way through
    T, blade = _full_blade(0.0037, -0.001)
    full, ev = sever(mod, mesh.node_rest, blade_vector(T, blade), fracture_strain=-1.0)
    brute = {s for s in range(mod.n_springs) if segment_crosses_blade(*mesh.node_rest[mod.spring_nodes[s]], T, blade)}
    assert {e.spring_id for e in ev} == brute
    ncomp, label = full.components()
    assert ncomp == 2
    assert set(np.unique(label[mesh.node_rest[:, 0] < 0.0037])) != set(np.unique(label[mesh.node_rest[:, 0] > 0.0037]))
    # the solver keeps working on the new topology (its factorisation is refreshed)
    solver = EquilibriumSolver()
    r1 = solver.solve(mod, mesh.node_rest.copy())
    r2 = solver.solve(full, mesh.node_rest.copy())
    assert solver.factorisations() == (id(full), full.version)
    assert r1.converged and r2.converged and np.isfinite(r2.pos).all()


@pytest.mark.parametrize("pre", ["twogrid", "pd", "factor"])
def test_solver_survives_many_cuts_and_floating_pieces(pre):
    rng = np.random.default_rng(9)
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, rng)
    # slivers left hanging on one or two springs swing down (a mechanism): slow, but solved
    solver = EquilibriumSolver(max_iter=5000, preconditioner=pre)
    pos = solver.solve(mod, mesh.node_rest.copy()).pos
    # vertical cuts through at random angles, then a horizontal one that slices off the top
    for _ in range(5):
        R = rot_rpy(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        T = make_T(R, R @ [0.06, 0.0, 0.0] + [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), -0.001])
        mod, ev = sever(mod, pos, blade_vector(T, Blade(0.12, 0.1)), fracture_strain=-1.0)
        assert ev
        res = solver.solve(mod, pos)
        assert res.converged and np.isfinite(res.pos).all()
        pos = res.pos
    Rh = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # blade plane z = const
    T = make_T(Rh, [0.06, -0.05, 0.0251])
    mod, ev = sever(mod, pos, blade_vector(T, Blade(0.12, 0.1)), fracture_strain=-1.0)
    res = solver.solve(mod, pos)
    assert res.converged and np.isfinite(res.pos).all()
    assert res.floating_nodes > 0  # the top slab was cut free and is held, not lost
    assert np.isfinite(res.energy)


def test_assembled_hessian_is_the_energys_when_stretched_and_psd_under_the_blade():
    from viscut.deform.precond import hessian_matrix

    mesh = box_mesh((0.04, 0.03, 0.02), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    # every spring stretched (5 % plus a jitter): the projected Hessian is the exact one
    x = 1.05 * mesh.node_rest + rng.normal(0, 2e-5, mesh.node_rest.shape)
    H = hessian_matrix(mod, x, None).toarray()
    h = 1e-7
    fd = np.empty_like(H)
    for c in range(H.shape[0]):
        xp, xm = x.copy(), x.copy()
        xp.reshape(-1)[c] += h
        xm.reshape(-1)[c] -= h
        fd[:, c] = (energy_grad(mod, xp)[1] - energy_grad(mod, xm)[1]).ravel() / (2 * h)
    assert np.abs(H - fd).max() <= 1e-6 * np.abs(H).max()
    # the blade 3 mm into the top, with nodes on its penalty band and springs routed over it:
    # symmetric and positive semi-definite, with the penalty in it
    bv = blade_vector(make_T(np.eye(3), [0.02, 0.0, mesh.top_z - 0.003]), Blade(0.04, 0.04, contact_radius=0.004))
    Hb = hessian_matrix(mod, mesh.node_rest, bv).toarray()
    assert np.abs(Hb - Hb.T).max() <= 1e-12 * np.abs(Hb).max()
    ev = np.linalg.eigvalsh(Hb)
    assert ev.min() >= -1e-9 * ev.max()
    assert np.abs(Hb - hessian_matrix(mod, mesh.node_rest, None).toarray()).max() > 0


def test_a_kept_factor_meets_the_two_grids_equilibrium_through_a_cut():
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(3))
    blade = Blade(0.06, 0.06)
    from viscut.deform.precond import DirectFactor

    # at tol 1e-11 a solve takes 10-30 iterations: refactor only past 40
    pres = {"twogrid": "twogrid", "factor": DirectFactor(refactor_iterations=40)}
    solvers = {p: EquilibriumSolver(tol=1e-11, max_iter=2000, preconditioner=pre) for p, pre in pres.items()}
    pos = {p: mesh.node_rest.copy() for p in solvers}
    models = {p: mod for p in solvers}
    for k in range(12):
        T = make_T(np.eye(3), [0.03 + 0.002 * k, 0.0013, mesh.top_z - 0.0005 * min(k, 6)])
        bv = blade_vector(T, blade)
        for p, solver in solvers.items():
            if k >= 6:  # the springs over the blade break from the 7th update on
                models[p], _ = sever(models[p], pos[p], bv, fracture_strain=0.1)
            r = solver.solve(models[p], pos[p], bv)
            assert r.converged, (p, k)
            pos[p] = r.pos
        assert models["factor"].n_springs == models["twogrid"].n_springs
        disp = np.abs(pos["twogrid"] - mesh.node_rest).max()
        assert np.abs(pos["factor"] - pos["twogrid"]).max() <= 1e-8 * disp, k
    assert models["factor"].n_springs < mod.n_springs  # it did cut
    f = solvers["factor"].precond
    assert 1 < f.factorisations < 12  # a factor is kept across solves, and remade after a cut


def test_pull_back_recovers_material_coordinates():
    rng = np.random.default_rng(4)
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    P = rng.uniform([-0.075, -0.035, 0.002], [0.075, 0.035, 0.038], (60, 3))
    P[:5, 2] = mesh.top_z  # on the top surface, as markers are
    emb = embed_points(mesh, P)
    pos = mesh.node_rest + 0.004 * np.sin(25 * mesh.node_rest[:, [1, 2, 0]])
    X, inside = pull_back(mesh, pos, emb.positions(mesh, pos))
    np.testing.assert_allclose(X, P, atol=1e-9)
    assert inside.min() > -1e-9
    with pytest.raises(ValueError, match="outside"):
        embed_points(mesh, [[0.5, 0.0, 0.01]])
    # only usable tetrahedra are searched: without a point's own tetrahedron it is mapped
    # through a neighbour (an extrapolation, inside < 0); all usable again: exact
    usable = np.ones(mesh.n_tets, bool)
    usable[emb.tet[10:20]] = False
    Xu, insu = pull_back(mesh, pos, emb.positions(mesh, pos)[10:20], usable)
    interior = np.all(emb.weights[10:20] > 1e-3, axis=1)  # not on a face shared with a neighbour
    assert interior.sum() >= 5 and np.all(insu[interior] < -1e-4)
    np.testing.assert_allclose(
        pull_back(mesh, pos, emb.positions(mesh, pos)[10:20], np.ones(mesh.n_tets, bool))[0], P[10:20], atol=1e-9
    )
    with pytest.raises(ValueError, match="usable"):
        pull_back(mesh, pos, P[:2], usable[:5])


def test_pull_back_kernel_matches_brute_force_barycentric_search():
    """The numba search (issue #14) against numpy: barycentric weights of every point in
    every usable, non-inverted tetrahedron (``mesh.barycentric``), the largest smallest
    weight chosen; points inside, outside the mesh and in a region of unusable tetrahedra."""
    from viscut.mesh import barycentric

    rng = np.random.default_rng(7)
    mesh = box_mesh((0.06, 0.04, 0.03), 0.008)
    pos = mesh.node_rest + 0.002 * np.sin(40 * mesh.node_rest[:, [2, 0, 1]])
    usable = rng.random(mesh.n_tets) > 0.2
    pts = np.vstack(
        [
            rng.uniform([-0.03, -0.02, 0.0], [0.03, 0.02, 0.03], (25, 3)),
            rng.uniform([-0.05, -0.04, -0.02], [0.05, 0.04, 0.05], (15, 3)),
        ]
    )  # many outside
    X, inside = pull_back(mesh, pos, pts, usable)
    ids = np.flatnonzero(usable)
    for x, Xk, ik in zip(pts, X, inside):
        w = barycentric(pos, mesh.tets[ids], x)
        best = int(np.argmax(w.min(axis=1)))
        assert ik == pytest.approx(w[best].min(), abs=1e-12)
        np.testing.assert_allclose(Xk, w[best] @ mesh.node_rest[mesh.tets[ids[best]]], atol=1e-12)
    assert (inside < 0).sum() >= 10 and (inside >= 0).sum() >= 10


def test_intact_tets_exclude_every_tetrahedron_with_a_cut_spring():
    from viscut.mesh import tet_edge_ids

    mesh = box_mesh((0.06, 0.04, 0.03), 0.01)
    mod = from_mesh(mesh, 40.0)
    te = tet_edge_ids(mesh)
    e = mesh.edges[te]  # (t, 6, 2): every tet edge is one of the tet's node pairs
    assert np.all(np.isin(e, mesh.tets[:, None, :]).all(axis=2))
    obj = DeformableObject(mesh, mod, Blade(0.02, 0.02), 0.05)
    assert obj.intact_tets().all()
    T, blade = _full_blade(0.0037, 0.015)
    obj.model, _ = sever(mod, mesh.node_rest, blade_vector(T, blade), fracture_strain=-1.0)
    cut = ~np.isin(np.arange(len(mesh.edges)), obj.model.spring_id)
    np.testing.assert_array_equal(obj.intact_tets(), ~cut[te].any(axis=1))
    assert 0 < (~obj.intact_tets()).sum() < mesh.n_tets


def test_cut_measurement_is_in_material_coordinates():
    from viscut.plant.measure import distance_to_polyline, measure_cut

    mesh = box_mesh((0.16, 0.08, 0.04), 0.008)
    path = np.column_stack([np.linspace(-0.05, 0.05, 50), np.zeros(50)])
    # the whole object slid 5 mm sideways and sank 2 mm: a knife point that "follows" the
    # moved path is, in the material, 5 mm off and 2 mm shallower than it looks
    shift = np.array([0.0, 0.005, -0.002])
    pos = mesh.node_rest + shift
    x_r = np.array([0.01, 0.005, mesh.top_z - 0.010 - 0.002])  # 10 mm below the moved surface
    c = measure_cut(mesh, pos, x_r - np.array([0, 0.005, 0]), path)
    assert c.depth == pytest.approx(0.010, abs=1e-9)
    assert c.deviation == pytest.approx(-0.005, abs=1e-9)
    assert c.arclength == pytest.approx(0.06, abs=1e-9)
    d, s = distance_to_polyline([0.0, 0.003], path)
    assert d == pytest.approx(0.003) and s == pytest.approx(0.05)


@pytest.mark.parametrize("ext", [".vtu", ".msh"])
def test_meshes_load_from_files_and_solve(tmp_path, ext):
    import meshio

    from viscut.mesh import load_mesh

    box = box_mesh((0.06, 0.04, 0.03), 0.01)
    # an unstructured variant: interior nodes jittered (the lattice regularity is not assumed),
    # orientation of the tetrahedra flipped, plus a stray triangle and an unused point
    rng = np.random.default_rng(12)
    r = box.node_rest
    lo, hi = r.min(axis=0), r.max(axis=0)
    interior = np.all((r > lo + 1e-9) & (r < hi - 1e-9), axis=1)
    pts = r + 0.002 * rng.uniform(-1, 1, r.shape) * interior[:, None]
    pts = np.vstack([pts, [[1.0, 1.0, 1.0]]])
    cells = [("tetra", box.tets[:, [0, 2, 1, 3]]), ("triangle", box.tets[:1, :3])]
    f = tmp_path / f"sponge{ext}"
    meshio.write(f, meshio.Mesh(pts, cells), **({"file_format": "gmsh22", "binary": False} if ext == ".msh" else {}))
    mesh = load_mesh(f, density=100.0)
    assert mesh.n_nodes == box.n_nodes and mesh.n_tets == box.n_tets
    np.testing.assert_allclose(mesh.node_rest, pts[:-1], atol=1e-12)
    np.testing.assert_array_equal(mesh.node_fixed, box.node_fixed)  # the bottom face
    mod = from_mesh(mesh, 40.0)
    for pre in ("twogrid", "pd"):
        res = EquilibriumSolver(tol=1e-8, preconditioner=pre).solve(mod, mesh.node_rest.copy())
        assert res.converged and res.pos[:, 2].min() < mesh.node_rest[:, 2].min() + 1e-12
        assert res.pos[mesh.node_fixed].tolist() == mesh.node_rest[mesh.node_fixed].tolist()
        assert np.all(res.pos[~mesh.node_fixed, 2] < mesh.node_rest[~mesh.node_fixed, 2])  # sag
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "missing.vtu")
    meshio.write(tmp_path / "tri.vtu", meshio.Mesh(pts, [("triangle", box.tets[:, :3])]))
    with pytest.raises(ValueError, match="no tetrahedra"):
        load_mesh(tmp_path / "tri.vtu")


def test_mirrored_lattice_is_conforming_and_sags_straight_down():
    """Issue #16 item 1: the Kuhn lattice drifts sideways under gravity (every cell split along
    the same diagonal); the mirrored one has the box's reflection symmetries, so the top's mean
    lateral displacement vanishes. Both tilings are conforming (interior faces shared by two)."""
    from viscut.deform import Blade, DeformableObject, from_mesh
    from viscut.mesh import box_mesh

    out = {}
    for mirrored in (False, True):
        m = box_mesh((0.16, 0.08, 0.04), 0.008, 600.0, "bottom", mirrored=mirrored)
        f = np.sort(
            np.concatenate([m.tets[:, [1, 2, 3]], m.tets[:, [0, 3, 2]], m.tets[:, [0, 1, 3]], m.tets[:, [0, 2, 1]]]),
            axis=1,
        )
        uf, cnt = np.unique(f, axis=0, return_counts=True)
        assert cnt.max() == 2  # no face shared by three tets
        # a face seen once lies on one face of the box (a non-conforming split would leave
        # faces seen once inside)
        P = m.node_rest[uf[cnt == 1]]  # (faces, 3 vertices, 3)
        planes = [
            np.isclose(P[..., 0], -0.08),
            np.isclose(P[..., 0], 0.08),
            np.isclose(P[..., 1], -0.04),
            np.isclose(P[..., 1], 0.04),
            np.isclose(P[..., 2], 0.0),
            np.isclose(P[..., 2], 0.04),
        ]
        assert np.all(np.any([pl.all(axis=1) for pl in planes], axis=0))
        obj = DeformableObject(m, from_mesh(m, 20.0, 0.0, None, gravity=(0, 0, -9.81)), Blade(0.02, 0.03), 0.05)
        obj.settle(None)
        top = np.flatnonzero(np.isclose(m.node_rest[:, 2], m.top_z))
        d = (obj.node_pos - m.node_rest)[top].mean(axis=0)
        out[mirrored] = np.linalg.norm(d[:2]) / abs(d[2])
    assert out[False] > 1.0  # the Kuhn lattice: lateral drift larger than the sag (111 %)
    assert out[True] <= 0.05  # the bound: <= 5 % of the sag


def test_settle_skips_the_solve_only_when_no_blade_or_a_clear_one_and_nothing_changed():
    """A knife pose clear of the object's bounding box cannot change its equilibrium: settle
    returns the last result without a solve (rounds 0). A blade near the object, a replaced
    model or positions set from outside solve again, and the skip gives what the solve would."""
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01, 600.0, "bottom", mirrored=True)
    mod = from_mesh(mesh, 20.0, 0.2, np.random.default_rng(0))
    obj = DeformableObject(mesh, mod, Blade(0.03, 0.03), 0.05)
    obj.settle(None)
    far = make_T(np.eye(3), [0.0, 0.0, 0.2])
    rep = obj.settle(far)
    assert rep.rounds == 0 and rep.cut == 0 and not np.any(rep.contact.force)
    ref = DeformableObject(mesh, mod, Blade(0.03, 0.03), 0.05)
    ref.settle(None)
    ref._free_result = None
    assert np.array_equal(obj.node_pos, ref.node_pos)
    near = make_T(np.eye(3), [0.011, 0.0013, 0.0385])  # pressing into the top
    assert obj.settle(near).rounds >= 1
    obj.settle(None)
    obj.model = replace(obj.model, node_mass=2.0 * obj.model.node_mass)  # a new ratio
    assert obj.settle(far).rounds >= 1
    obj.node_pos = obj.node_pos.copy()  # positions set from outside
    assert obj.settle(far).rounds >= 1
    # no knife at all: the same skip (the predictor re-anchors on every rest frame)
    obj.settle(None)
    assert obj.settle(None).rounds == 0
    obj.node_pos = obj.node_pos.copy()
    assert obj.settle(None).rounds >= 1


def test_graph_components_match_scipy_on_random_graphs():
    # the union-find kernel against scipy's connected components: the same count and the
    # same label per vertex (numbered by each component's smallest vertex), on random graphs
    # with isolated vertices, repeated edges and self-loops, and on a cut sponge's springs
    from viscut.deform.model import _graph_components_ref, graph_components

    @settings(max_examples=200, deadline=None)
    @given(
        st.integers(1, 60).flatmap(
            lambda n: st.tuples(
                st.just(n), st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=80)
            )
        )
    )
    def check(case):
        n, edges = case
        pairs = np.array(edges, dtype=np.int64).reshape(-1, 2)
        c, lab = graph_components(n, pairs)
        c_ref, lab_ref = _graph_components_ref(n, pairs)
        assert c == c_ref and np.array_equal(lab, lab_ref)

    check()
    mesh = box_mesh((0.08, 0.04, 0.02), 0.005)
    sp = mesh.edges[np.random.default_rng(3).random(len(mesh.edges)) < 0.55]  # many pieces
    c, lab = graph_components(mesh.n_nodes, sp)
    c_ref, lab_ref = _graph_components_ref(mesh.n_nodes, sp)
    assert c == c_ref > 1 and np.array_equal(lab, lab_ref)


def _cutting_poses(mesh, n: int = 40) -> list:
    """A knife pressing into the top surface, then cutting along x at a fixed depth."""
    z0 = mesh.top_z
    Ts = [make_T(np.eye(3), [0.02, 0.0013, z0 + 0.001 - 0.0008 * k]) for k in range(8)]
    Ts += [make_T(np.eye(3), [0.02 + 0.0015 * k, 0.0013, z0 - 0.0054]) for k in range(1, n - 7)]
    return Ts


def test_fused_solve_follows_the_python_reference_through_a_cut(monkeypatch):
    """Issue #14: the one-call solve (``_lbfgs.solve_twogrid``) is the Python loop's
    algorithm. A knife pressing in and cutting: at every object update (extrapolated warm
    starts, cuts and their re-solves) the same iterations, cuts and routed springs, and
    equilibria within 1e-11 m (their sums differ in order only); the fused path was taken."""
    from viscut.deform import _lbfgs

    calls = []
    fused = _lbfgs.solve_twogrid
    monkeypatch.setattr(_lbfgs, "solve_twogrid", lambda *a: calls.append(1) or fused(*a))
    mesh = box_mesh((0.08, 0.04, 0.03), 0.006)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(3))
    frac = 0.05 * (1.0 + np.random.default_rng(4).uniform(-0.2, 0.2, mod.n_springs))
    objs = [
        DeformableObject(mesh, mod, Blade(0.03, 0.05), frac, solver=EquilibriumSolver(tol=1e-8, fused=f))
        for f in (True, False)
    ]
    for o in objs:
        o.settle(None)
    n_ref = len(calls)
    cuts = 0
    for T in _cutting_poses(mesh):
        a, b = (o.settle(T) for o in objs)
        assert a.result.iterations == b.result.iterations and a.cut == b.cut and a.rounds == b.rounds
        assert a.result.converged and b.result.converged
        assert np.array_equal(a.result.wrapped, b.result.wrapped)
        assert np.abs(objs[0].node_pos - objs[1].node_pos).max() < 1e-11
        assert abs(a.result.energy - b.result.energy) <= 1e-12 * abs(b.result.energy)
        cuts += a.cut
    assert cuts > 10 and len(calls) > n_ref + 30


def test_fused_solve_holds_floating_pieces_like_the_reference():
    """The proximal term of pieces cut free (``EquilibriumSolver``) in the one-call solve: a
    horizontal cut slices the top off; both solves hold it, to the same equilibrium."""
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(9))
    pos = EquilibriumSolver(tol=1e-9).solve(mod, mesh.node_rest.copy()).pos
    Rh = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # blade plane z = const
    mod, ev = sever(mod, pos, blade_vector(make_T(Rh, [0.06, -0.05, 0.0251]), Blade(0.12, 0.1)), fracture_strain=-1.0)
    assert ev
    a, b = (EquilibriumSolver(tol=1e-9, max_iter=5000, fused=f).solve(mod, pos) for f in (True, False))
    assert a.floating_nodes == b.floating_nodes > 0
    assert a.converged and b.converged and a.iterations == b.iterations
    # the proximal term's sum is a loop there and numpy's pairwise sum here
    assert np.abs(a.pos - b.pos).max() < 1e-11


def test_split_sweeps_equal_plain_gauss_seidel_sweeps():
    """``_mg.gs_sweep_split`` (a sweep after one in the other direction sums half of each
    node's entries, reading the other half's sums from the previous sweep) gives the plain
    sweeps' iterates, to rounding: from zero (forward, backward, forward) and from a nonzero z
    (a full forward sweep, then a half backward one), with the knife's routed springs in the
    operator; and the cycle built from them is a symmetric positive definite operator (what
    L-BFGS's H0 must be)."""
    from viscut.deform import _mg
    from viscut.deform.precond import TwoGrid

    mesh = box_mesh((0.08, 0.04, 0.03), 0.006)
    mod = from_mesh(mesh, 40.0, 0.2, np.random.default_rng(3))
    T = make_T(np.eye(3), [0.03, 0.0013, mesh.top_z - 0.004])
    bv = blade_vector(T, Blade(0.03, 0.05))
    pos = EquilibriumSolver(tol=1e-8).solve(mod, mesh.node_rest.copy(), bv).pos
    pre = TwoGrid()
    prox = np.zeros(mod.n_nodes)
    pre.build(mod, prox)
    pre.update(mod, pos, bv, prox)
    assert pre._AW.any()  # springs routed over the blade: the non-symmetric couplings
    rng = np.random.default_rng(0)
    r = rng.normal(size=(mod.n_nodes, 3))
    r[mod.node_fixed] = 0.0
    fn = pre._free_nodes
    adj = (pre._adj_ptr, pre._adj_other, pre._AB, pre._AW)
    split = (pre._adj_ptr, pre._adj_mid, pre._adj_other, pre._AB, pre._AW, pre._Dinv)
    for z0 in (np.zeros_like(r), rng.normal(size=r.shape) * (~mod.node_fixed)[:, None]):
        plain, fast, part = z0.copy(), z0.copy(), np.zeros_like(r)
        start_zero = not z0.any()
        for k, forward in enumerate((True, False, True)):
            _mg.gs_sweeps(fn, forward, 1, r, plain, *adj, pre._Dinv)
            # from zero every sweep may reuse (part = 0 is the zero start's sum); from a
            # nonzero z the first must sum all of its entries
            _mg.gs_sweep_split(fn, forward, start_zero or k > 0, r, fast, part, *split)
            scale = np.abs(plain).max()
            assert scale > 0 and np.abs(fast - plain).max() <= 1e-12 * scale
    q1, q2 = rng.normal(size=(2, mod.n_nodes, 3))
    q1[mod.node_fixed] = q2[mod.node_fixed] = 0.0
    for nu in (1, 2, 3):
        pre.nu = nu
        a, b = np.sum(q2 * pre.apply(q1)), np.sum(q1 * pre.apply(q2))
        assert abs(a - b) <= 1e-12 * abs(a)
        assert np.sum(q1 * pre.apply(q1)) > 0 and np.sum(q2 * pre.apply(q2)) > 0


@settings(max_examples=300, deadline=None)
@given(st.integers(2, 40), st.integers(0, 2**32 - 1), st.booleans())
def test_distance_to_polyline_kernel_matches_the_numpy_reference(n, seed, on_vertex):
    """The cut measurement's lateral deviation and arc length (numba) against the numpy form,
    with zero-length segments and points on a vertex (where the sign is copysign's)."""
    from viscut.plant.measure import _distance_to_polyline_ref, distance_to_polyline

    rng = np.random.default_rng(seed)
    P = np.cumsum(rng.normal(size=(n, 2)), axis=0)
    P[int(rng.integers(1, n))] = P[int(rng.integers(0, n))] if n > 2 else P[1]
    p = P[int(rng.integers(0, n))].copy() if on_vertex else rng.normal(size=2) * 3
    (d, s), (d0, s0) = distance_to_polyline(p, P), _distance_to_polyline_ref(p, P)
    assert abs(d - d0) <= 1e-12 * (1 + abs(d0)) and abs(s - s0) <= 1e-12 * (1 + abs(s0))
    assert np.signbit(d) == np.signbit(d0) or d == 0.0


@pytest.mark.parametrize("fused", [True, False])
def test_an_unloaded_model_at_rest_is_converged(fused):
    """A massless model (a predictor's before its ratio is known) with no knife, at its rest
    shape turned by a rigid rotation (spring lengths equal to their rest lengths up to
    rounding), has rounding-size forces only: the solve reports it converged at once instead
    of chasing a ratio of two rounding errors to max_iter; loaded, it still solves."""
    mesh = box_mesh((0.08, 0.04, 0.03), 0.006)
    mod = replace(from_mesh(mesh, 40.0, 0.2, np.random.default_rng(3)), node_mass=np.zeros(mesh.n_nodes))
    R = rot_rpy(0.3, -0.2, 0.7)
    turned = mesh.node_rest @ R.T
    sol = EquilibriumSolver(tol=1e-5, max_iter=50, fused=fused)
    r = sol.solve(mod, turned)
    assert r.converged and r.iterations <= 1
    # the same model with gravity and a warm start away from equilibrium still has to iterate
    heavy = replace(mod, node_mass=np.full(mesh.n_nodes, 1e-3))
    r2 = EquilibriumSolver(tol=1e-5, fused=fused).solve(heavy, mesh.node_rest.copy())
    assert r2.converged and r2.iterations >= 3
