"""The dual-weighted residual estimate of the GVF: exactness of its pieces, its effectivity on
a manufactured problem, where its indicators point, and the ``validate gvf-error`` report."""

from __future__ import annotations

import itertools
import json
import math
import re
from argparse import Namespace

import numpy as np
import pytest

from lvstudio.engine.adapt import AdaptiveBackground, adaptive_gvf
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.gvf import solve_gvf
from lvstudio.engine.gvf_error import (
    QUAD_POINTS,
    QUAD_WEIGHTS,
    GVFProblem,
    P2Space,
    ProblemData,
    goal_density,
    gvf_error,
)

ALPHA = 0.2


def unit_cube(n: int) -> BoxGrid:
    return BoxGrid(np.zeros(3), 1.0 / n, (n, n, n))


def test_quadrature_is_exact_to_degree_five():
    assert QUAD_WEIGHTS.min() > 0
    assert np.allclose(QUAD_POINTS.sum(axis=1), 1.0)
    for e in itertools.product(range(6), repeat=4):
        if sum(e) > 5:
            continue
        # int over the unit-volume reference of prod lam_i^e_i = 3! prod e_i! / (|e| + 3)!
        exact = 6 * math.prod(math.factorial(k) for k in e) / math.factorial(sum(e) + 3)
        got = QUAD_WEIGHTS @ np.prod(QUAD_POINTS ** np.array(e), axis=1)
        assert got == pytest.approx(exact, rel=1e-13, abs=1e-16), e


def test_p2_forms_are_exact_for_quadratics():
    mesh = unit_cube(3).mesh
    space = P2Space.of(mesh)
    nodes = np.concatenate([mesh.points, mesh.points[space.edges].mean(axis=1)])
    u = nodes[:, 0] ** 2 + nodes[:, 1] * nodes[:, 2]  # u = x^2 + yz, nodal P2 values
    q = len(QUAD_WEIGHTS)
    A = space.operator(1.0, np.zeros((mesh.n_tets, q)))
    M = space.operator(1e-300, np.ones((mesh.n_tets, q)))
    # int |grad u|^2 = int 4x^2 + z^2 + y^2 = 2; int u^2 = 1/5 + 2/12 + 1/9 over the cube.
    assert u @ A @ u == pytest.approx(2.0, rel=1e-12)
    assert u @ M @ u == pytest.approx(1 / 5 + 1 / 6 + 1 / 9, rel=1e-12)
    assert space.load(np.ones((mesh.n_tets, q, 1)))[:, 0] @ u == pytest.approx(1 / 3 + 1 / 4)


def test_p2_dirichlet_dofs_are_those_on_the_box():
    grid = unit_cube(3)
    mesh = grid.mesh
    space = P2Space.of(mesh)
    nodes = np.concatenate([mesh.points, mesh.points[space.edges].mean(axis=1)])
    on_box = (np.isclose(nodes, 0.0) | np.isclose(nodes, 1.0)).any(axis=1)
    assert np.array_equal(space.fixed_dofs(np.flatnonzero(grid.is_boundary_point)), on_box)
    # Some edges join two boundary vertices through the interior: their midpoints are free.
    ends_fixed = grid.is_boundary_point[space.edges].all(axis=1)
    assert (ends_fixed & ~on_box[mesh.n_points :]).any()


def test_problem_solve_is_solve_gvf():
    grid = unit_cube(8)
    mesh = grid.mesh
    r = np.linalg.norm(mesh.points - 0.5, axis=1)
    f = np.exp(-((r - 0.3) ** 2) / (2 * 0.1**2))
    ref = solve_gvf(mesh, f, ALPHA, fixed_boundary=grid.is_boundary_point).U
    U, est = gvf_error(mesh, f, None, ALPHA, fixed=grid.is_boundary_point)
    assert np.abs(U - ref).max() <= 1e-10 * np.abs(ref).max()
    # Same data, same discretisation: Galerkin orthogonality leaves nothing but the solver's.
    assert abs(est.data_term) < 1e-6 * abs(est.estimate)


# -- a manufactured problem: -alpha lap u + c u = g, u = sin(pi x) sin(pi y) sin(pi z) ----------

CENTRE, WIDTH = np.array([0.6, 0.45, 0.5]), 0.2


def manufactured(x: np.ndarray):
    """``c`` from a smooth ``|grad f|^2`` (f a Gaussian), and ``g`` for the exact ``u``."""
    d = x - CENTRE
    f = np.exp(-np.einsum("qd,qd->q", d, d) / (2 * WIDTH**2))
    grad = -d / WIDTH**2 * f[:, None]
    c = 10.0 * np.einsum("qd,qd->q", grad, grad)
    u = np.prod(np.sin(np.pi * x), axis=1)
    return c, ((3 * ALPHA * np.pi**2 + c) * u)[:, None]


#: ``J(u) = int u`` over the unit cube (the goal psi = 1).
J_EXACT = 8 / np.pi**3


def manufactured_estimate(n: int, dual: str = "p2", jumps: bool = True):
    grid = unit_cube(n)
    mesh = grid.mesh
    problem = GVFProblem.of(
        mesh, ALPHA, ProblemData.from_function(mesh, manufactured), grid.is_boundary_point
    )
    U = problem.solve()
    psi = goal_density(mesh)
    est = problem.estimate(U, problem.dual(psi, dual), psi, jumps)
    return est, J_EXACT - est.goal


def test_estimate_converges_at_order_two_with_effectivity_near_one():
    rows = [manufactured_estimate(n) for n in (4, 8, 16)]
    for est, true in rows:
        assert 1 / 3 <= est.estimate / true <= 3
        assert abs(est.estimate / true - 1) < 0.05  # P2 dual: asymptotically exact
        assert est.bound >= abs(est.estimate)
    for (a, _), (b, _) in itertools.pairwise(rows):
        assert 1.8 <= np.log2(a.estimate / b.estimate) <= 2.2  # P1, a smooth L2-type goal


def test_recovered_dual_is_cheaper_and_within_a_factor_three():
    for n in (8, 16):
        est, true = manufactured_estimate(n, "recovered")
        assert 1 / 3 <= est.estimate / true <= 3


def test_facet_jumps_are_needed():
    with_jumps, true = manufactured_estimate(12)
    without, _ = manufactured_estimate(12, jumps=False)
    assert abs(with_jumps.estimate / true - 1) < 0.05
    assert without.jump == 0.0
    assert without.estimate / true < 0.8  # the thesis's simplification misses the diffusion
    assert without.element == pytest.approx(with_jumps.element)


def test_estimate_is_the_weak_residual_tested_with_phi_minus_pi_phi():
    grid = unit_cube(5)
    mesh = grid.mesh
    data = ProblemData.from_function(mesh, manufactured)
    problem = GVFProblem.of(mesh, ALPHA, data, grid.is_boundary_point)
    U = problem.solve()
    psi = goal_density(mesh)
    dual = problem.dual(psi)
    est = problem.estimate(U, dual, psi)
    space = dual.space
    fixed = space.fixed_dofs(np.flatnonzero(grid.is_boundary_point))
    r = space.load(data.g) - space.operator(ALPHA, data.c) @ space.from_p1(U)
    r[fixed] = 0.0
    z = dual.phi - space.from_p1(dual.phi[: mesh.n_points])
    assert est.estimate == pytest.approx(float((r * z).sum()), rel=1e-10)


def test_plain_mean_goal_vanishes_by_symmetry():
    grid = BoxGrid(-np.ones(3), 0.25, (8, 8, 8))
    mesh = grid.mesh
    r = np.linalg.norm(mesh.points, axis=1)
    f = np.exp(-((r - 0.3) ** 2) / (2 * 0.2**2))
    U, plain = gvf_error(mesh, f, None, ALPHA, goal="mean")
    n = mesh.points / np.maximum(r, 1e-300)[:, None]  # 0 at the centre
    _, normal = gvf_error(mesh, f, U, ALPHA, goal="mean", direction=n)
    assert abs(plain.goal) < 1e-12 * abs(normal.goal)
    assert abs(plain.estimate) < 1e-6 * abs(normal.estimate)
    with pytest.raises(ParameterError, match="'middle'"):
        gvf_error(mesh, f, U, ALPHA, goal="middle")


# -- the indicator where the error is known to be: a sharp peak ---------------------------------

PEAK, EPS = np.array([0.7, 0.35, 0.55]), 0.06


def peaked(x: np.ndarray):
    """``c = 1``, ``u = B G``: a bubble ``B`` (zero on the cube's faces) times a narrow
    Gaussian ``G`` at ``PEAK``; ``g = -alpha lap u + u``."""
    d = x - PEAK
    G = np.exp(-np.einsum("qd,qd->q", d, d) / EPS**2)
    t = x * (1 - x)
    B = 64 * np.prod(t, axis=1)
    dB = 64 * (1 - 2 * x) * np.stack([t[:, 1] * t[:, 2], t[:, 0] * t[:, 2], t[:, 0] * t[:, 1]], 1)
    lapB = -128 * (t[:, 1] * t[:, 2] + t[:, 0] * t[:, 2] + t[:, 0] * t[:, 1])
    dG = -2 * d / EPS**2 * G[:, None]
    lapG = G * (4 * np.einsum("qd,qd->q", d, d) / EPS**4 - 6 / EPS**2)
    lap = G * lapB + 2 * np.einsum("qd,qd->q", dB, dG) + B * lapG
    return np.ones(len(x)), (-ALPHA * lap + B * G)[:, None]


def _peaked_step(mesh, f, direction, fixed, estimate=True):
    problem = GVFProblem.of(mesh, ALPHA, ProblemData.from_function(mesh, peaked), fixed)
    U = problem.solve()
    psi = goal_density(mesh)
    return U, problem.estimate(U, problem.dual(psi, "recovered"), psi)


def test_indicators_point_at_the_peak_and_refinement_goes_there():
    grid = unit_cube(8)
    _, est = _peaked_step(grid.mesh, None, None, grid.is_boundary_point)
    c = grid.mesh.points[grid.mesh.tets].mean(axis=1)
    top = np.argsort(-est.eta, kind="stable")[:30]
    assert np.linalg.norm(c[top] - PEAK, axis=1).max() < 4 * EPS

    def fields(x):
        zero = np.zeros(len(x))
        return zero, zero, np.zeros((len(x), 3))

    bg, _, report = adaptive_gvf(
        AdaptiveBackground.of(grid), fields, _peaked_step, max_levels=2, budget=20_000
    )
    d = np.linalg.norm(bg.mesh.points[bg.mesh.tets].mean(axis=1) - PEAK, axis=1)
    assert bg.leaf_depth.max() == 6  # two levels of three bisections
    assert bg.leaf_depth[d < 2 * EPS].min() >= 4  # refined around the peak...
    assert bg.leaf_depth[d > 0.4].max() <= 1  # ...and hardly anywhere else
    bounds = [r["bound"] for r in report.levels]
    assert bounds[-1] < 0.5 * bounds[0]


# -- the validation command ---------------------------------------------------------------------


@pytest.mark.slow
def test_validate_gvf_error_writes_its_report(tmp_path, capsys):
    from lvstudio.cli.validate_gvf import run_gvf_error

    args = Namespace(
        output=tmp_path,
        sigma=0.5,
        levels=3,
        budget=3000,
        goal="band",
        dual="p2",
        no_jumps=False,
        fraction=0.5,
        cell_tol=None,
        bisections=3,
        reference="richardson",
    )
    assert run_gvf_error(args) == 0
    report = json.loads((tmp_path / "gvf_error.json").read_text())
    uniform, adaptive = report["uniform"], report["adaptive"]
    assert [r["n_vertices"] for r in uniform] == [125, 729, 4913]
    assert uniform[-1]["rate"] == pytest.approx(2.0, abs=0.25)
    for r in uniform[:-1] + adaptive:
        assert 0.8 <= r["effectivity"] <= 1.25
    assert adaptive[-1]["n_vertices"] <= 3000 * 1.05
    assert (tmp_path / "gvf_error.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # From 4^3 cubes on, J is not yet in the h^2 regime: the command says so.
    out = capsys.readouterr().out
    assert re.search(r"J converging at order 1\.[45]\d: not yet h\^2", out)
