"""P1 finite elements and the SPD solvers: exactness, invariants and convergence orders."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import roots_jacobi, roots_legendre

from lvstudio.engine import fem
from lvstudio.engine.fem import P1Basis
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.refine import refine_uniform
from lvstudio.engine.solvers import SPDSolver, rigid_body_modes, solve_spd
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import TetMesh
from lvstudio.engine.tolerances import TOL


def unit_cube(n: int) -> BoxGrid:
    return BoxGrid(np.zeros(3), 1.0 / n, (n, n, n))


def tet_quadrature(n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A collapsed (Duffy) Gauss rule on the reference tetrahedron, exact to degree ``2n - 1``.

    Returns barycentric points ``(p, 4)`` and weights ``(p,)`` summing to 1 (the fraction of
    the cell's volume).
    """
    # x = u, y = (1-u) v, z = (1-u)(1-v) w; the Jacobian (1-u)^2 (1-v) goes into Gauss-Jacobi.
    u, wu = roots_jacobi(n, 2, 0)
    v, wv = roots_jacobi(n, 1, 0)
    w, ww = roots_legendre(n)
    u, v, w = (0.5 * (t + 1) for t in (u, v, w))
    U, V, W = np.meshgrid(u, v, w, indexing="ij")
    weight = np.einsum("i,j,k->ijk", wu / 8, wv / 4, ww / 2).ravel() * 6.0
    x = U.ravel()
    y = (1 - U.ravel()) * V.ravel()
    z = (1 - U.ravel()) * (1 - V.ravel()) * W.ravel()
    return np.stack([1 - x - y - z, x, y, z], axis=1), weight


def test_quadrature_integrates_monomials_exactly():
    from math import factorial

    bary, w = tet_quadrature(3)
    x, y, z = bary[:, 1], bary[:, 2], bary[:, 3]
    for a, b, c in [(0, 0, 0), (2, 1, 0), (1, 1, 1), (0, 0, 5), (3, 2, 0), (1, 2, 2)]:
        exact = factorial(a) * factorial(b) * factorial(c) / factorial(a + b + c + 3)
        assert np.sum(w * x**a * y**b * z**c) / 6.0 == pytest.approx(exact, rel=1e-12)


def errors(mesh: TetMesh, uh: np.ndarray) -> tuple[float, float]:
    """True L2 and H1-seminorm errors of the P1 field ``uh`` against :func:`sines`, by the
    degree-5 rule on every cell."""
    bary, w = tet_quadrature(3)
    basis = P1Basis.of(mesh)
    x = bary @ mesh.points[mesh.tets]  # (m, p, 3)
    uh_q = uh[mesh.tets] @ bary.T  # (m, p)
    duh = fem.gradient_p0(basis, uh)  # (m, 3)
    s, c = np.sin(np.pi * x), np.cos(np.pi * x)
    u = s[..., 0] * s[..., 1] * s[..., 2]
    du = np.pi * np.stack(
        [
            c[..., 0] * s[..., 1] * s[..., 2],
            s[..., 0] * c[..., 1] * s[..., 2],
            s[..., 0] * s[..., 1] * c[..., 2],
        ],
        axis=-1,
    )
    vol = basis.volumes[:, None] * w[None, :]
    l2 = np.sqrt(np.sum(vol * (uh_q - u) ** 2))
    h1 = np.sqrt(np.sum(vol * np.sum((duh[:, None, :] - du) ** 2, axis=2)))
    return l2, h1


def sines(x):
    return np.prod(np.sin(np.pi * x), axis=-1)


def solve_poisson(mesh: TetMesh, fixed: np.ndarray) -> np.ndarray:
    """P1 solution of -Δu = 3π² sines with u = sines on the vertices ``fixed``."""
    basis = P1Basis.of(mesh)
    K = fem.stiffness(basis)
    b = fem.load_p1(basis, 3 * np.pi**2 * sines(mesh.points))
    K_II, b_I, free = fem.condense(K, b, fixed, sines(mesh.points[fixed]))
    return fem.expand(solve_spd(K_II, b_I, rtol=1e-12), free, fixed, sines(mesh.points[fixed]))


def rates(h: list[float], e: list[float]) -> float:
    """Least-squares slope of log e against log h."""
    return float(np.polyfit(np.log(h), np.log(e), 1)[0])


def test_poisson_convergence_on_kuhn_grids():
    h, l2, h1 = [], [], []
    for n in (4, 8, 16, 24):
        g = unit_cube(n)
        uh = solve_poisson(g.mesh, np.flatnonzero(g.is_boundary_point))
        e0, e1 = errors(g.mesh, uh)
        h.append(1.0 / n)
        l2.append(e0)
        h1.append(e1)
    assert 1.8 < rates(h, l2) < 2.3
    assert 0.85 < rates(h, h1) < 1.2
    assert 1.9 < rates(h[-2:], l2[-2:]) < 2.1  # asymptotic at the finest pair


def test_poisson_convergence_on_perturbed_grids():
    # Unstructured geometry on a nested-size sequence: interior vertices jittered by 0.2 h.
    h, l2, h1 = [], [], []
    for n in (8, 12, 16, 20):
        g = unit_cube(n)
        rng = np.random.default_rng(n)
        inner = ~g.is_boundary_point
        p = g.mesh.points.copy()
        p[inner] += rng.uniform(-0.2, 0.2, size=(inner.sum(), 3)) / n
        mesh = g.mesh.with_points(p)
        assert np.all(mesh.signed_volumes > 0)
        uh = solve_poisson(mesh, np.flatnonzero(g.is_boundary_point))
        e0, e1 = errors(mesh, uh)
        h.append(1.0 / n)
        l2.append(e0)
        h1.append(e1)
    assert 1.8 < rates(h, l2) < 2.3
    assert 0.85 < rates(h, h1) < 1.2


def test_poisson_convergence_on_the_template_ball():
    # The 3.8k ball, and its red refinement (same polyhedral domain, half the mesh size);
    # Dirichlet data on the boundary vertices, so the domain is meshed exactly.
    coarse = load_template("ball-3.8k")
    ref = refine_uniform(coarse).mesh
    res = []
    for mesh in (coarse, ref):
        uh = solve_poisson(mesh, mesh.boundary_vertices())
        res.append(errors(mesh, uh))
    assert 1.8 < np.log2(res[0][0] / res[1][0]) < 2.3
    assert 0.85 < np.log2(res[0][1] / res[1][1]) < 1.2


# --- forms -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ball() -> P1Basis:
    return P1Basis.of(load_template("ball-3.8k"))


@pytest.fixture(scope="module")
def cube() -> P1Basis:
    return P1Basis.of(unit_cube(3).mesh)


def linear(x: np.ndarray) -> np.ndarray:
    return x @ np.array([0.3, -1.2, 2.0]) - 0.4


def test_mass_matrices_sum_to_the_volume(ball):
    V = ball.mesh.volume
    assert fem.mass(ball).sum() == pytest.approx(V, rel=1e-12)
    lumped = fem.mass(ball, lumped=True)
    assert lumped.shape == (ball.n,)
    assert lumped.sum() == pytest.approx(V, rel=1e-12)
    np.testing.assert_allclose(np.asarray(fem.mass(ball).sum(axis=1)).ravel(), lumped, rtol=1e-12)
    w = 1.0 + ball.mesh.points[ball.mesh.tets].mean(axis=1)[:, 0] ** 2  # P0 weight
    assert fem.mass(ball, w).sum() == pytest.approx(np.sum(w * ball.volumes), rel=1e-12)
    assert fem.mass(ball, w, lumped=True).sum() == pytest.approx(np.sum(w * ball.volumes))


def test_mass_matrix_integrates_products_of_p1_fields_exactly(cube):
    # ∫ x y over the unit cube is 1/4; both factors are P1.
    x, y = cube.mesh.points[:, 0], cube.mesh.points[:, 1]
    assert x @ fem.mass(cube) @ y == pytest.approx(0.25, rel=1e-12)


def test_load_vectors(ball):
    V = ball.mesh.volume
    b = fem.load_p1(ball, np.full(ball.n, 2.5))
    assert b.sum() == pytest.approx(2.5 * V, rel=1e-12)
    np.testing.assert_allclose(fem.load_p1(ball, np.ones(ball.n)), fem.mass(ball, lumped=True))
    f = linear(ball.mesh.points)
    np.testing.assert_allclose(fem.load_p1(ball, f), fem.mass(ball) @ f, rtol=1e-10, atol=1e-14)
    F = np.stack([f, -f, np.ones(ball.n)], axis=1)
    np.testing.assert_allclose(fem.load_p1(ball, F)[:, 1], -fem.load_p1(ball, f), atol=1e-14)
    c = fem.load_p0(ball, np.full(ball.mesh.n_tets, 3.0))
    assert c.sum() == pytest.approx(3.0 * V, rel=1e-12)


def test_stiffness_is_symmetric_psd_and_annihilates_constants(cube, ball):
    for basis in (cube, ball):
        K = fem.stiffness(basis)
        assert abs(K - K.T).max() < 1e-12 * abs(K).max()
        np.testing.assert_allclose(K @ np.ones(basis.n), 0.0, atol=1e-12 * abs(K).max())
    lam = np.linalg.eigvalsh(fem.stiffness(cube).toarray())
    assert lam.min() > -1e-12 * lam.max()
    assert np.sum(lam < 1e-10 * lam.max()) == 1  # only the constants


def test_stiffness_energy_of_a_linear_field(ball):
    u = linear(ball.mesh.points)
    g2 = np.sum(np.array([0.3, -1.2, 2.0]) ** 2)
    assert u @ fem.stiffness(ball) @ u == pytest.approx(g2 * ball.mesh.volume, rel=1e-12)
    w = np.linspace(1.0, 2.0, ball.mesh.n_tets)
    weighted = u @ fem.stiffness(ball, w) @ u
    assert weighted == pytest.approx(g2 * np.sum(w * ball.volumes), rel=1e-12)


def test_gradients_of_linear_fields_are_exact(ball):
    g = np.array([0.3, -1.2, 2.0])
    u = linear(ball.mesh.points)
    np.testing.assert_allclose(fem.gradient_p0(ball, u), np.broadcast_to(g, (ball.mesh.n_tets, 3)))
    np.testing.assert_allclose(
        fem.gradient_p1(ball, u), np.broadcast_to(g, (ball.n, 3)), atol=1e-12
    )
    U = np.stack([u, 2 * u], axis=1)
    G = fem.gradient_p0(ball, U)
    assert G.shape == (ball.mesh.n_tets, 2, 3)
    np.testing.assert_allclose(G[:, 1], np.broadcast_to(2 * g, (ball.mesh.n_tets, 3)), atol=1e-12)


def test_recovered_gradient_of_a_quadratic_is_exact_inside_a_kuhn_grid():
    # The vertex stars of the Kuhn grid are point-symmetric: averaging the cell gradients of
    # the interpolant of a quadratic recovers its exact gradient at interior vertices.
    g = unit_cube(4)
    x = g.mesh.points
    u = x[:, 0] ** 2 + x[:, 0] * x[:, 1] - 3 * x[:, 2] ** 2
    grad = np.stack([2 * x[:, 0] + x[:, 1], x[:, 0], -6 * x[:, 2]], axis=1)
    rec = fem.gradient_p1(P1Basis.of(g.mesh), u)
    inner = ~g.is_boundary_point
    np.testing.assert_allclose(rec[inner], grad[inner], atol=1e-12)
    assert np.abs(rec[~inner] - grad[~inner]).max() > 1e-3  # not at the boundary


# --- elasticity --------------------------------------------------------------------------


def test_rigid_motions_produce_no_force(ball):
    K = fem.elasticity(ball, lam=0.7, mu=0.5)
    R = rigid_body_modes(ball.mesh.points)
    assert R.shape == (3 * ball.n, 6)
    assert np.linalg.matrix_rank(R) == 6
    scale = abs(K).max() * np.abs(R).max()
    np.testing.assert_allclose(K @ R, 0.0, atol=1e-11 * scale)
    # A stretch is not rigid: it costs energy.
    stretch = np.zeros((ball.n, 3))
    stretch[:, 0] = ball.mesh.points[:, 0]
    assert stretch.ravel() @ K @ stretch.ravel() > 0.1


def test_elasticity_is_symmetric(ball):
    K = fem.elasticity(ball, lam=np.linspace(0, 1, ball.mesh.n_tets), mu=0.5)
    assert abs(K - K.T).max() < 1e-12 * abs(K).max()


def test_zero_force_with_zero_displacement_gives_zero_motion(ball):
    K = fem.elasticity(ball, lam=0.0, mu=0.5)
    fixed = (3 * ball.mesh.boundary_vertices()[:, None] + np.arange(3)).ravel()
    A, b, free = fem.condense(K, np.zeros(3 * ball.n), fixed, np.zeros(len(fixed)))
    u = SPDSolver(A, "amg", near_nullspace=rigid_body_modes(ball.mesh.points)[free]).solve(b)
    np.testing.assert_array_equal(fem.expand(u, free, fixed, np.zeros(len(fixed))), 0.0)


@pytest.mark.parametrize(("lam", "mu"), [(0.0, 0.5), (1.0, 0.4), (3.0, 1.0)])
def test_uniaxial_stretch_patch_test(lam, mu):
    # Symmetry planes x=0, y=0, z=0 and a traction E eps on x=1: the exact displacement is
    # (eps x, -nu eps y, -nu eps z), which P1 reproduces to rounding.
    g = BoxGrid(np.zeros(3), 0.25, (4, 3, 2))
    mesh = g.mesh
    x = mesh.points
    K = fem.elasticity(P1Basis.of(mesh), lam=lam, mu=mu)
    E, nu = mu * (3 * lam + 2 * mu) / (lam + mu), lam / (2 * (lam + mu))
    eps = 1e-2
    f = np.zeros((mesh.n_points, 3))
    facets = mesh.boundary_facets()
    right = facets[np.all(np.isclose(x[facets, 0], 1.0), axis=1)]
    area = 0.5 * np.linalg.norm(
        np.cross(x[right[:, 1]] - x[right[:, 0]], x[right[:, 2]] - x[right[:, 0]]), axis=1
    )
    np.add.at(f[:, 0], right.ravel(), np.repeat(E * eps * area / 3, 3))
    assert f[:, 0].sum() == pytest.approx(E * eps * 0.75 * 0.5)
    fixed = np.concatenate([3 * np.flatnonzero(np.isclose(x[:, a], 0.0)) + a for a in range(3)])
    A, b, free = fem.condense(K, f.ravel(), fixed, np.zeros(len(fixed)))
    u = fem.expand(solve_spd(A, b, "direct"), free, fixed, np.zeros(len(fixed))).reshape(-1, 3)
    exact = eps * x * np.array([1.0, -nu, -nu])
    np.testing.assert_allclose(u, exact, atol=1e-12)


def test_dirichlet_patch_test_reproduces_any_linear_displacement(ball):
    K = fem.elasticity(ball, lam=0.3, mu=0.5)
    G = np.array([[0.1, 0.02, -0.03], [0.0, -0.05, 0.04], [0.07, 0.01, 0.02]])
    exact = ball.mesh.points @ G.T + np.array([0.1, 0.0, -0.2])
    fixed = (3 * ball.mesh.boundary_vertices()[:, None] + np.arange(3)).ravel()
    A, b, free = fem.condense(K, np.zeros(3 * ball.n), fixed, exact.ravel()[fixed])
    u = fem.expand(SPDSolver(A, "amg", rtol=1e-12).solve(b), free, fixed, exact.ravel()[fixed])
    np.testing.assert_allclose(u.reshape(-1, 3), exact, atol=1e-9)


# --- Dirichlet elimination and solvers ----------------------------------------------------


def test_condense_expand_round_trip(ball):
    K = fem.stiffness(ball) + fem.mass(ball)
    rng = np.random.default_rng(0)
    x_true = rng.normal(size=(ball.n, 2))
    b = K @ x_true
    fixed = ball.mesh.boundary_vertices()
    A, b_I, free = fem.condense(K, b, fixed, x_true[fixed])
    assert len(free) + len(fixed) == ball.n
    assert A.shape == (len(free), len(free))
    x = fem.expand(SPDSolver(A, "direct").solve(b_I), free, fixed, x_true[fixed])
    np.testing.assert_allclose(x, x_true, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(x[fixed], x_true[fixed])


@pytest.mark.parametrize("k", [4, 12])
def test_assembly_sums_every_local_entry_into_a_sorted_csr_pattern(k):
    # Cells that repeat a dof, and dofs no cell uses, included: the pattern is built from the
    # cells' distinct pairs, and these are its corner cases.
    rng = np.random.default_rng(0)
    n = 60
    dofs = rng.integers(0, 50, (200, k))
    dofs[5, 1] = dofs[5, 0]
    local = rng.standard_normal((200, k, k))
    A = fem.assemble(dofs, local, n)
    rows, cols = np.repeat(dofs, k, axis=1).ravel(), np.tile(dofs, (1, k)).ravel()
    B = sp.csr_matrix((local.ravel(), (rows, cols)), shape=(n, n))
    B.sum_duplicates()
    np.testing.assert_array_equal(A.indptr, B.indptr)
    np.testing.assert_array_equal(A.indices, B.indices)
    np.testing.assert_allclose(A.data, B.data, rtol=1e-13, atol=1e-13)


@pytest.fixture(scope="module")
def spd_system(ball):
    K = fem.stiffness(ball)
    fixed = ball.mesh.boundary_vertices()
    B = np.stack([np.ones(ball.n), linear(ball.mesh.points), ball.mesh.points[:, 2] ** 2], 1)
    A, b, _ = fem.condense(K, fem.load_p1(ball, B), fixed, np.zeros((len(fixed), 3)))
    return A, b


def test_amg_and_direct_agree_for_several_right_hand_sides(spd_system):
    A, b = spd_system
    direct = SPDSolver(A, "direct")
    amg = SPDSolver(A, "amg", rtol=1e-11)
    xd, xa = direct.solve(b), amg.solve(b)
    assert xd.shape == xa.shape == b.shape
    np.testing.assert_allclose(xa, xd, rtol=1e-8, atol=1e-10 * np.abs(xd).max())
    np.testing.assert_allclose(A @ xd, b, atol=1e-10 * np.abs(b).max())
    assert len(amg.stats.iterations) == 3
    assert max(amg.stats.iterations) < 50
    np.testing.assert_allclose(amg.solve(b[:, 1]), xd[:, 1], rtol=1e-8)
    np.testing.assert_array_equal(amg.solve(np.zeros(A.shape[0])), 0.0)


def test_auto_method_follows_the_size_threshold(spd_system):
    A, _ = spd_system
    expected = "direct" if A.shape[0] <= TOL.direct_solver_max_unknowns else "amg"
    assert SPDSolver(A).stats.method == expected
    small = sp.identity(10, format="csr") * 2.0
    assert SPDSolver(small).stats.method == "direct"
    with pytest.raises(ValueError, match="method = 'lu'"):
        SPDSolver(small, "lu")


def test_with_matrix_reuses_the_preconditioner(spd_system):
    A, b = spd_system
    s = SPDSolver(A, "amg", rtol=1e-10)
    A2 = A * 1.1
    x = s.with_matrix(A2).solve(b[:, 0])
    np.testing.assert_allclose(A2 @ x, b[:, 0], atol=1e-8 * np.abs(b[:, 0]).max())
