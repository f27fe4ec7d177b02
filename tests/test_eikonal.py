"""The FEM Eikonal (thesis Algorithm 1): the right viscosity sign, second-order convergence to
the viscous profile, quadratic Newton, and a distance error that falls with h on a sphere."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.eikonal import solve_eikonal, surface_band
from lvstudio.engine.errors import InputError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.surface import Surface


@pytest.fixture(scope="module")
def sphere() -> SurfaceDistance:
    m = trimesh.creation.icosphere(subdivisions=4)
    return SurfaceDistance(Surface(m.vertices, m.faces))


def test_converges_at_second_order_to_the_viscous_profile_of_a_plane():
    # g = 0 on x = 0, natural boundary at x = L: the 1-D viscous solution is
    # g = beta (ln cosh(L / beta) - ln cosh((L - x) / beta)); it is the distance x up to an
    # O(beta) layer at x = L. The other sign of the viscosity would give no such solution.
    beta, L = 0.1, 1.0
    errors = []
    for n in (10, 20, 40, 80):
        grid = BoxGrid(np.zeros(3), L / n, (n, 2, 2))
        x = grid.mesh.points[:, 0]
        r = solve_eikonal(grid.mesh, np.isclose(x, 0.0), beta=beta)
        exact = beta * (np.log(np.cosh(L / beta)) - np.log(np.cosh((L - x) / beta)))
        errors.append(np.abs(r.g - exact).max())
        assert r.converged
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.diff(errors) < 0), errors
    assert orders[-1] > 1.7, (errors, orders)


@pytest.mark.slow  # ~3-6 s: three grids up to 36k nodes, five Newton solves each
def test_sphere_error_falls_with_h(sphere, record_property):
    rows = []
    for n in (8, 16, 32):
        grid = BoxGrid(np.full(3, -2.0), 4.0 / n, (n, n, n))
        pts = grid.mesh.points
        r = solve_eikonal(grid.mesh, sphere)
        rad = np.linalg.norm(pts, axis=1)
        err = r.g - np.abs(rad - 1.0)
        rows.append((grid.h, np.abs(err).max(), np.sqrt(np.mean(err**2)), r.newton_iterations))
        assert r.converged
        assert r.g.min() >= 0  # a distance, not an anti-distance
        # The viscosity rounds the ridge at the centre off downwards and adds ~beta ln r
        # outside: the viscous solution lies below the distance inside, above it outside
        # (away from the box's natural boundary, where it bends flat).
        inner = rad < 1 - grid.h / 2
        outer = (rad > 1 + grid.h / 2) & (np.abs(pts).max(axis=1) < 2 - 1.5 * grid.h)
        assert err[inner].max() < 0.01 * grid.h
        assert err[outer].min() > -0.01 * grid.h
    h, emax, erms, its = map(np.array, zip(*rows, strict=True))
    orders_max = np.log(emax[:-1] / emax[1:]) / np.log(h[:-1] / h[1:])
    orders_rms = np.log(erms[:-1] / erms[1:]) / np.log(h[:-1] / h[1:])
    table = {"h": h, "max": emax, "rms": erms, "order max": orders_max, "order rms": orders_rms}
    record_property("eikonal_sphere", {k: np.round(v, 4).tolist() for k, v in table.items()})
    assert np.all(np.diff(emax) < 0), table
    assert np.all(np.diff(erms) < 0), table
    assert np.all(its <= 8), table


def test_newton_converges_quadratically(sphere):
    grid = BoxGrid(np.full(3, -2.0), 0.25, (16, 16, 16))
    r = solve_eikonal(grid.mesh, sphere)
    res = np.array(r.residuals)
    assert res[-1] < 1e-12
    # Once in the basin, each residual is of the order of the square of the previous one.
    tail = (res[:-1] < 1e-2) & (res[1:] > 1e-13)
    assert tail.any()
    assert np.all(res[1:][tail] < 10 * res[:-1][tail] ** 2), res


def test_band_holds_every_vertex_of_every_cut_cell(sphere):
    grid = BoxGrid(np.full(3, -2.0), 0.25, (16, 16, 16))
    mesh = grid.mesh
    nodes, values = surface_band(mesh, sphere)
    signed = sphere.query(mesh.points, signed=True).distance
    s = signed[mesh.tets]
    cut = (s.min(axis=1) <= 0) & (s.max(axis=1) >= 0)
    assert np.isin(mesh.tets[cut], nodes).all()
    np.testing.assert_allclose(values, np.abs(signed[nodes]), rtol=1e-12, atol=1e-15)
    assert len(nodes) < 0.3 * mesh.n_points  # a band, not the whole box


def test_prescribed_values_are_kept(sphere):
    grid = BoxGrid(np.full(3, -2.0), 0.5, (8, 8, 8))
    nodes, values = surface_band(grid.mesh, sphere)
    r = solve_eikonal(grid.mesh, (nodes, values))
    np.testing.assert_array_equal(r.g[nodes], values)


def test_bad_inputs_are_refused(sphere):
    grid = BoxGrid(np.full(3, 10.0), 0.5, (4, 4, 4))  # far from the sphere
    with pytest.raises(InputError, match="outside the background mesh"):
        solve_eikonal(grid.mesh, sphere)
    with pytest.raises(InputError, match="at least one node"):
        solve_eikonal(grid.mesh, np.zeros(grid.n_points, dtype=bool))
    with pytest.raises(InputError, match="beta must be positive"):
        solve_eikonal(grid.mesh, grid.is_boundary_point, beta=0.0)
