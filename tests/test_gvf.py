"""The gradient vector flow: steady solve vs the thesis's pseudo-time stepping, the limits of
small alpha and far field, boundary condition, symmetry and the scale-free units of alpha."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lvstudio.engine.edgemap import edge_map
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.gvf import solve_gvf

SIGMA = 0.25


def sphere_problem(n: int, scale: float = 1.0, sigma: float = SIGMA, normalise: bool = True):
    """A unit sphere (times ``scale``) in the box [-2, 2]^3 (times ``scale``), its edge map
    from the analytic distance (so that the problem has the grid's symmetries exactly)."""
    grid = BoxGrid(np.full(3, -2.0 * scale), 4.0 * scale / n, (n, n, n))
    r = np.linalg.norm(grid.mesh.points, axis=1)
    f = edge_map(np.abs(r - scale), sigma * scale, normalise=normalise)
    return grid, r, f


@pytest.fixture(scope="module")
def sphere24():
    grid, r, f = sphere_problem(24)
    return grid, r, f, solve_gvf(grid.mesh, f, 0.2, fixed_boundary=grid.is_boundary_point)


def test_zero_on_the_outer_boundary_and_the_default_boundary_is_the_box(sphere24):
    grid, _, f, res = sphere24
    assert np.all(res.U[grid.is_boundary_point] == 0.0)
    assert np.any(res.U[~grid.is_boundary_point] != 0.0)
    default = solve_gvf(grid.mesh, f, 0.2)
    np.testing.assert_allclose(default.U, res.U, rtol=0, atol=1e-9 * np.abs(res.U).max())
    assert res.stats.steps == 1
    assert res.stats.unknowns == np.count_nonzero(~grid.is_boundary_point)


def test_points_at_the_sphere_from_both_sides_everywhere(sphere24):
    grid, r, _, res = sphere24
    g = np.abs(r - 1.0)
    away = (g >= grid.h) & ~grid.is_boundary_point & (r > grid.h)  # off f's peak, U = 0
    U, x, r = res.U[away], grid.mesh.points[away], r[away]
    cos = np.einsum("nd,nd->n", U, x) / (np.linalg.norm(U, axis=1) * r)
    assert np.all(cos[r > 1] < -0.99)  # inward outside the sphere, out to the box
    assert np.all(cos[(r < 1) & (r > grid.h)] > 0.99)  # outward inside it


def test_small_alpha_gives_grad_f_where_it_dominates(sphere24):
    grid, r, f, _ = sphere24
    g = np.abs(r - 1.0)
    dfdg = -g / SIGMA**2 * f
    grad_f = (dfdg * np.sign(r - 1.0) / np.maximum(r, 1e-300))[:, None] * grid.mesh.points
    strong = dfdg**2 > 0.5 * np.max(dfdg**2)
    errors = []
    for alpha in (1e-3, 1e-2, 1e-1):
        U = solve_gvf(grid.mesh, f, alpha).U
        errors.append(np.linalg.norm(U[strong] - grad_f[strong]) / np.linalg.norm(grad_f[strong]))
    assert errors[0] < 0.1, errors  # the P1 discretisation error of grad f at h = 2 sigma / 3
    assert np.all(np.diff(errors) > 0), errors


def test_decays_away_from_the_sphere(sphere24):
    grid, r, _, res = sphere24
    norm = np.linalg.norm(res.U, axis=1)
    g = r - 1.0
    # Mean |U| over shells outside the sphere, from the edge (2 sigma) to the box's faces.
    edges = np.arange(2 * SIGMA, 1.0, grid.h)
    shells = [norm[(g >= a) & (g < b)].mean() for a, b in itertools.pairwise(edges)]
    assert np.all(np.diff(shells) < 0), shells


def test_symmetric_under_the_grid_symmetries(sphere24):
    grid, _, _, res = sphere24
    n = grid.point_shape[0]
    U = res.U.reshape(n, n, n, 3)
    scale = np.abs(U).max()
    # Point reflection through the centre: U(-x) = -U(x).
    np.testing.assert_allclose(U[::-1, ::-1, ::-1], -U, atol=1e-6 * scale)
    # Swapping x and y (the Kuhn split is invariant under axis permutations).
    np.testing.assert_allclose(U.transpose(1, 0, 2, 3)[..., [1, 0, 2]], U, atol=1e-6 * scale)


def test_pseudo_time_reaches_the_steady_field(record_property):
    grid, _, f = sphere_problem(16)
    steady = solve_gvf(grid.mesh, f, 0.2)
    stepped = solve_gvf(grid.mesh, f, 0.2, method="pseudo-time")
    s = stepped.stats
    diff = np.linalg.norm(stepped.U - steady.U) / np.linalg.norm(steady.U)
    record_property("gvf_pseudo_time", {"steps": s.steps, "dt": s.dt, "rel_diff": diff})
    assert s.converged
    assert s.steps > 10  # many steps for what the steady solve does in one
    assert diff < 1e-4
    short = solve_gvf(grid.mesh, f, 0.2, method="pseudo-time", max_steps=3).stats
    assert not short.converged
    assert short.steps == 3


def test_same_field_in_millimetres():
    # Lengths x1000 (grid, sphere, sigma), the same alpha: f is unchanged as a function of the
    # scaled point and U is scaled by 1/1000 (it has the units of grad f).
    small_grid, _, f_small = sphere_problem(16)
    big_grid, _, f_big = sphere_problem(16, scale=1000.0)
    np.testing.assert_allclose(f_big, f_small, rtol=1e-12)
    U_small = solve_gvf(small_grid.mesh, f_small, 0.2).U
    U_big = solve_gvf(big_grid.mesh, f_big, 0.2).U
    np.testing.assert_allclose(1000.0 * U_big, U_small, atol=1e-6 * np.abs(U_small).max())


def test_thesis_normalisation_rescales_alpha_and_u():
    # The thesis's f = f_hat / (sigma sqrt(2 pi)) with alpha equals the normalised problem with
    # alpha_hat = 2 pi sigma^2 alpha, its U divided by sigma sqrt(2 pi) (see edgemap).
    grid, _, f_hat = sphere_problem(16)
    _, _, f_thesis = sphere_problem(16, normalise=False)
    alpha = 0.2
    c = SIGMA * np.sqrt(2 * np.pi)
    U_thesis = solve_gvf(grid.mesh, f_thesis, alpha).U
    U_hat = solve_gvf(grid.mesh, f_hat, 2 * np.pi * SIGMA**2 * alpha).U
    np.testing.assert_allclose(c * U_thesis, U_hat, atol=1e-6 * np.abs(U_hat).max())


def test_recovered_gradient_converges_to_the_same_field(sphere24):
    # The two quadratures of |grad f|^2 differ by discretisation error only: it falls with h.
    def gap(grid, f, U):
        rec = solve_gvf(grid.mesh, f, 0.2, gradient="recovered").U
        return np.linalg.norm(rec - U) / np.linalg.norm(U)

    grid, _, f, res = sphere24
    coarse, _, f12 = sphere_problem(12)
    fine_gap = gap(grid, f, res.U)
    coarse_gap = gap(coarse, f12, solve_gvf(coarse.mesh, f12, 0.2).U)
    assert fine_gap < 0.5 * coarse_gap, (coarse_gap, fine_gap)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"alpha": 0.0}, "alpha must be positive"),
        ({"method": "explicit"}, "expected 'steady' or 'pseudo-time'"),
        ({"gradient": "p2"}, "expected 'p0' or 'recovered'"),
        ({"method": "pseudo-time", "dt": -1.0}, "dt must be positive"),
    ],
)
def test_bad_parameters_are_refused(kwargs, message):
    grid, _, f = sphere_problem(4)
    args = {"alpha": 0.2, **kwargs}
    with pytest.raises(ParameterError, match=message):
        solve_gvf(grid.mesh, f, **args)
    with pytest.raises(ParameterError, match="len"):
        solve_gvf(grid.mesh, f[:-1], 0.2)
