"""The FEM plant (issue #16): stable Neo-Hookean tetrahedra against independent solutions,
its kernels against numpy references, its knife contact, and cutting by element removal."""

from dataclasses import replace

import numpy as np
import pytest

from viscut.deform import Blade, blade_vector
from viscut.plant.fem import (
    FemObject,
    LinearElasticPreconditioner,
    energy_grad_ref,
    fem_contact,
    fem_from_mesh,
    lame,
    linear_stiffness,
)
from viscut.deform.solve import EquilibriumSolver
from viscut.geometry import make_T, rot_rpy
from viscut.mesh import box_mesh

G = 9.81


def _solver(**kw) -> EquilibriumSolver:
    return EquilibriumSolver(preconditioner=LinearElasticPreconditioner(), **kw)


def _bar(nx=6, L=0.06, a=0.01):
    return box_mesh((L, a, a), L / nx, 100.0, "bottom", mirrored=True)


def test_small_strain_sag_matches_scikit_fem_linear_elasticity():
    """Fixed-bottom box under gravity, strain ~1e-4: the sag matches a linear-elastic solution
    assembled by scikit-fem on the same mesh (an independent FE code), and so does the
    displacement field; the rest Hessian is scikit-fem's stiffness matrix. Achieved: sag
    -0.024 %, field 0.027 % of its largest value (the nonlinear model's second-order strain at
    1e-4); bounds 0.1 %, so node masses or a modulus 0.3 % off fail."""
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    mesh = box_mesh((0.16, 0.08, 0.04), 0.01, 600.0, "bottom", mirrored=True)
    E, nu, rho = 2.0e5, 0.3, 600.0
    mod = fem_from_mesh(mesh, E, nu, 1.0)
    u = _solver(tol=1e-10).solve(mod, mesh.node_rest.copy()).pos - mesh.node_rest
    sk = skfem.MeshTet(mesh.node_rest.T.copy(), mesh.tets.T.copy())
    basis = skfem.Basis(sk, skfem.ElementVector(skfem.ElementTetP1()))
    K = skfem.asm(linear_elasticity(*lame_parameters(E, nu)), basis)

    @skfem.LinearForm
    def weight(v, w):
        return -rho * G * v[2]

    f = skfem.asm(weight, basis)
    x = skfem.solve(*skfem.condense(K, f, D=basis.get_dofs(lambda p: np.isclose(p[2], 0.0)).all()))
    U = x[basis.nodal_dofs].T
    top = np.abs(mesh.node_rest[:, 2] - mesh.top_z) < 1e-9
    sag, sag_ref = -u[top, 2].mean(), -U[top, 2].mean()
    assert sag_ref > 1e-6
    assert abs(sag / sag_ref - 1.0) < 1e-3
    assert np.abs(u - U).max() < 1e-3 * np.abs(U).max()
    assert abs(linear_stiffness(mod) - K).max() < 1e-10 * abs(K).max()


@pytest.mark.parametrize("mirrored", [True, False])
def test_node_masses_are_the_lumped_density(mirrored):
    """The FEM model's node masses sum to density x the box's volume (closed form), and each is
    a quarter of the density times the volumes of the tets it belongs to (computed here from the
    vertices' determinants)."""
    L, W, H, rho = 0.16, 0.08, 0.04, 600.0
    mesh = box_mesh((L, W, H), 0.01, rho, "bottom", mirrored=mirrored)
    mod = fem_from_mesh(mesh, 2.0e5, 0.3, 1.0)
    assert mod.node_mass.sum() == pytest.approx(rho * L * W * H, rel=1e-12)
    X = mesh.node_rest[mesh.tets]
    vol = np.abs(np.linalg.det(X[:, 1:] - X[:, :1])) / 6.0
    ref = np.zeros(mesh.n_nodes)
    np.add.at(ref, mesh.tets.ravel(), np.repeat(rho * vol / 4.0, 4))
    np.testing.assert_allclose(mod.node_mass, ref, rtol=1e-12)


@pytest.mark.parametrize("s", [1.3, 0.6])
def test_stretched_bar_force_matches_the_closed_form(s):
    """Uniaxial stress F = diag(s, t, t) with t from P22 = 0: the nodal forces of the mesh are
    the closed form's, P11 times the end area on each end face, and zero inside and on the
    sides (to 1e-6 relative)."""
    mesh = _bar()
    E, nu = 5.0e4, 0.3
    mod = fem_from_mesh(mesh, E, nu, 1.0, gravity=np.zeros(3))
    lam0, mu = lame(E, nu)
    lam = lam0 + mu
    alpha = 1.0 + mu / lam
    # P22 = mu t + lam (s t^2 - alpha) s t = 0
    t = np.sqrt((alpha - mu / (lam * s)) / s)
    P11 = mu * s + lam * (s * t * t - alpha) * t * t
    pos = mesh.node_rest * [s, t, t]
    g = np.empty_like(pos)
    mod.energy_and_grad(pos, None, g, np.empty(mod.n_springs, np.int8))
    x = mesh.node_rest[:, 0]
    A = 0.01 * 0.01
    end = np.isclose(x, x.max())
    start = np.isclose(x, x.min())
    # the gradient is minus the internal force: pulling the end face out needs +P11 A on it
    assert abs(g[end, 0].sum() / (P11 * A) - 1.0) < 1e-6
    assert abs(g[start, 0].sum() / (-P11 * A) - 1.0) < 1e-6
    scale = abs(P11) * A
    assert np.abs(g[~end & ~start]).max() < 1e-6 * scale
    assert np.abs(g[:, 1:]).max() < 1e-6 * scale


def test_energy_is_at_rest_at_identity_and_finite_when_inverted():
    mesh = _bar(nx=2)
    mod = fem_from_mesh(mesh, 1.0e4, 0.45, 1.0, gravity=np.zeros(3))
    w = np.empty(mod.n_springs, np.int8)
    g = np.empty_like(mesh.node_rest)
    assert abs(mod.energy_and_grad(mesh.node_rest, None, g, w)) < 1e-15 and np.abs(g).max() < 1e-12
    inv = mesh.node_rest * [1.0, 1.0, -0.5]  # every element inverted (J = -0.5)
    E = mod.energy_and_grad(inv, None, g, w)
    assert np.isfinite(E) and E > 0 and np.all(np.isfinite(g))
    # under gravity the solver finds the same equilibrium from the inverted start as from rest
    mod = replace(mod, gravity=np.array([0.0, 0.0, -G]))
    inv[mesh.node_fixed] = mesh.node_rest[mesh.node_fixed]
    r = _solver(max_iter=3000, tol=1e-9).solve(mod, inv)
    r0 = _solver(tol=1e-9).solve(mod, mesh.node_rest.copy())
    sag = np.abs(r0.pos - mesh.node_rest).max()
    assert r.converged and r0.converged and sag > 1e-6
    assert np.abs(r.pos - r0.pos).max() < 1e-4 * sag


def test_kernel_matches_numpy_reference_and_knife_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01, 600.0, "bottom", mirrored=True)
    mod = fem_from_mesh(mesh, 2.0e4, 0.3, 1.0, 0.2, rng)
    pos = mesh.node_rest + rng.normal(0, 1e-3, mesh.node_rest.shape)
    g = np.empty_like(pos)
    w = np.empty(mod.n_springs, np.int8)
    E = mod.energy_and_grad(pos, None, g, w)
    E_ref, g_ref = energy_grad_ref(mod, pos)
    assert abs(E - E_ref) < 1e-12 * abs(E_ref) and np.abs(g - g_ref).max() < 1e-10 * np.abs(g_ref).max()
    # with the blade pressed into the top: node penalty and routed edges
    T = make_T(rot_rpy(0.0, 0.0, 0.3), [0.012, 0.0031, 0.033])
    bv = blade_vector(T, Blade(0.05, 0.03))
    E0 = mod.energy_and_grad(pos, bv, g, w)
    assert w.sum() > 0 and E0 > E
    d = rng.normal(size=pos.shape)
    h = 1e-8
    gp = np.empty_like(pos)
    Ep = mod.energy_and_grad(pos + h * d, bv, gp, w)
    Em = mod.energy_and_grad(pos - h * d, bv, gp, w)
    assert abs((Ep - Em) / (2 * h) - np.sum(g * d)) < 1e-5 * abs(np.sum(g * d))


def test_isotropic_lattice_fem_sags_straight_down():
    """Target of issue #16: mean lateral displacement of the top <= 5 % of its sag."""
    mesh = box_mesh((0.16, 0.08, 0.04), 0.008, 6000.0, "bottom", mirrored=True)
    mod = fem_from_mesh(mesh, 2.0e4, 0.3, 1.0)
    u = _solver().solve(mod, mesh.node_rest.copy()).pos - mesh.node_rest
    top = np.abs(mesh.node_rest[:, 2] - mesh.top_z) < 1e-9
    d = u[top].mean(axis=0)
    assert 1.5e-3 < -d[2] < 3e-3  # the example scenario's sponge: about 2 mm
    assert np.linalg.norm(d[:2]) <= 0.05 * abs(d[2])


def test_blade_presses_then_cuts_and_the_object_pushes_back():
    mesh = box_mesh((0.1, 0.06, 0.04), 0.008, 600.0, "bottom", mirrored=True)
    mod = fem_from_mesh(mesh, 2.0e3, 0.3, 400.0)
    obj = FemObject(mesh, mod, Blade(0.03, 0.03))
    obj.settle(None)
    top = obj.node_pos[:, 2].max()
    forces, removed = [], []
    for z in np.linspace(top + 0.002, top - 0.012, 15):
        rep = obj.settle(make_T(np.eye(3), [0.011, 0.0013, z]), 0.0)
        assert rep.result.converged
        forces.append(rep.contact.force[2])
        removed.append(len(obj.cuts))
    forces, removed = np.array(forces), np.array(removed)
    assert forces[0] == 0.0 and removed[0] == 0
    assert forces.max() > 0.05  # the sponge pushes the blade up (N)
    assert removed[-1] > 0 and np.all(np.diff(removed) >= 0)
    # the cut is recorded where the blade went, in material coordinates
    X = np.array([c.point_material for c in obj.cuts])
    assert np.all(np.abs(X[:, 0] - 0.011 + 0.015) < 0.015 + 0.008)
    assert np.all(np.abs(X[:, 1] - 0.0013) < 0.008)
    assert obj.intact_tets().sum() == mesh.n_tets - removed[-1]


def test_fracture_threshold_is_honoured_per_element():
    """Only elements whose energy density exceeds their own threshold are removed."""
    mesh = box_mesh((0.1, 0.06, 0.04), 0.008, 600.0, "bottom", mirrored=True)
    rng = np.random.default_rng(4)
    mod = fem_from_mesh(mesh, 2.0e3, 0.3, 1.0)
    Wc = rng.uniform(50.0, 400.0, mod.n_tets)
    obj = FemObject(mesh, replace(mod, fracture_energy=Wc), Blade(0.03, 0.03), max_rounds=1)
    obj.settle(None)
    bv_T = make_T(np.eye(3), [0.011, 0.0013, 0.03])
    res = obj.solver.solve(obj.model, obj.node_pos, blade_vector(bv_T, obj.blade))
    obj.node_pos = res.pos
    c, _ = fem_contact(obj.model, obj.node_pos, blade_vector(bv_T, obj.blade))
    W = obj.model.energy_density(obj.node_pos)
    gone = obj._fracture(c, 0.0)
    assert len(gone) > 0
    assert np.all(W[gone] > Wc[gone])
    # every element with a routed edge and W above its threshold is in the removed set
    routed = set(map(tuple, np.sort(obj.model.spring_nodes[c.springs], axis=1)))
    for t in range(obj.model.n_tets):
        tet = obj.model.tets[t]
        edges = {tuple(sorted((tet[a], tet[b]))) for a in range(4) for b in range(a + 1, 4)}
        if edges & routed and W[t] > Wc[t]:
            assert t in gone


def test_random_through_cuts_keep_the_solver_working():
    """Vertical through-cuts at random angles and a horizontal slice (the spring plant's test):
    element removal separates the pieces, the cut-free top is held by the proximal term, every
    solve converges."""
    rng = np.random.default_rng(9)
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01, 600.0, "bottom", mirrored=True)
    mod = fem_from_mesh(mesh, 2.0e3, 0.3, 1e-9, 0.2, rng)  # any crushed element breaks
    obj = FemObject(mesh, mod, Blade(0.12, 0.1), _solver(max_iter=5000), max_rounds=30)
    obj.settle(None)
    for _ in range(4):
        R = rot_rpy(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        T = make_T(R, R @ [0.06, 0.0, 0.0] + [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), -0.001])
        n0 = len(obj.cuts)
        rep = obj.settle(T)
        assert rep.result.converged and np.isfinite(obj.node_pos).all()
        assert len(obj.cuts) > n0
        # the blade passes freely: nothing left for it to route
        c, _ = fem_contact(obj.model, obj.node_pos, blade_vector(T, obj.blade))
        assert len(c.springs) == 0
        obj.settle(None)
    assert obj.model.components()[0] >= 2


def test_horizontal_slice_separates_the_top_and_every_solve_converges():
    """The blade (plane z = const) pushed in from the side through the whole object removes
    the layer of elements across its plane, and every solve converges.

    Tolerance 2e-5 instead of the plant's 1e-6: this 12 cm blade routes the edges it crosses
    centimetres round its far edges, a stiff contact on which L-BFGS stalls near 6e-6."""
    mesh = box_mesh((0.08, 0.06, 0.04), 0.01, 600.0, "bottom", mirrored=True)
    mod = fem_from_mesh(mesh, 2.0e3, 0.3, 1e-9)
    obj = FemObject(mesh, mod, Blade(0.12, 0.1), _solver(max_iter=5000, tol=2e-5), max_rounds=30)
    obj.settle(None)
    Rh = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    for xf in np.arange(-0.045, 0.0651, 0.005):
        rep = obj.settle(make_T(Rh, [xf, -0.05, 0.0251]))
        assert rep.result.converged and np.isfinite(obj.node_pos).all()
    assert len(obj.cuts) > 0
    rep = obj.settle(None)
    assert rep.result.converged and np.isfinite(obj.node_pos).all()
    # no element is left spanning the cut plane (the slab is separated from the support but
    # for elements at its far end, on which it may hang: there is no self-contact)
    z = mesh.node_rest[obj.model.tets][:, :, 2]
    spanning = (z.min(axis=1) < 0.0251) & (z.max(axis=1) > 0.0251)
    assert (
        spanning.sum()
        <= 0.1
        * (
            (mesh.node_rest[mesh.tets][:, :, 2].min(axis=1) < 0.0251)
            & (mesh.node_rest[mesh.tets][:, :, 2].max(axis=1) > 0.0251)
        ).sum()
    )
