"""Tests of the port of Unicorn's ElasticSmoother (lvstudio.engine.elastic_smoother)."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine import fem
from lvstudio.engine.elastic_smoother import (
    ElasticSmoother,
    hooke,
    initial_tensor,
    lame,
    tensor_load,
    tensor_rate,
    unsigned_quality,
    volume_equivalent_h0,
)
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.tetmesh import TetMesh, cell_diameters


def grid_ball(n: int = 8) -> TetMesh:
    """The Kuhn cells of an ``n^3`` grid on ``[-1, 1]^3`` whose centroids lie in the unit ball."""
    g = BoxGrid(np.full(3, -1.0), 2.0 / n, (n, n, n)).mesh
    keep = np.linalg.norm(g.points[g.tets].mean(axis=1), axis=1) < 1.0
    used, inverse = np.unique(g.tets[keep], return_inverse=True)
    return TetMesh(g.points[used], inverse.reshape(-1, 4))


def perturbed(mesh: TetMesh, amplitude: float = 0.3, seed: int = 0) -> TetMesh:
    """``mesh`` with its interior vertices moved by up to ``amplitude`` grid spacings."""
    rng = np.random.default_rng(seed)
    interior = np.ones(mesh.n_points, dtype=bool)
    interior[mesh.boundary_vertices()] = False
    h = 0.25
    shift = rng.uniform(-amplitude * h, amplitude * h, mesh.points.shape)
    return mesh.with_points(mesh.points + interior[:, None] * shift)


def regular_tet(edge: float) -> TetMesh:
    """A positively oriented regular tetrahedron (alternate corners of a cube)."""
    pts = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1]], float)
    return TetMesh(pts * edge / np.sqrt(8.0), [[0, 1, 2, 3]])


def random_rotation(seed: int = 3) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def unicorn_map(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m, 3, 3): ``EquiAffineMap::updateTetrahedron``'s Jacobian, written out independently."""
    p0, p1, p2, p3 = np.transpose(points[tets], (1, 0, 2))
    a, c = 1.0 / np.sqrt(3.0), np.sqrt(3.0) / np.sqrt(2.0)
    b = a / np.sqrt(2.0)
    cols = [-a * p0 + 2 * a * p1 - a * p2, p2 - p0, -b * (p0 + p1 + p2) + c * p3]
    return np.stack(cols, axis=2)


# -- the Unicorn formulas -------------------------------------------------------------------


def test_initial_tensor_and_quality_are_unicorns():
    mesh = perturbed(grid_ball(4), 0.3)
    Bmap = unicorn_map(mesh.points, mesh.tets)
    h0 = cell_diameters(mesh.points, mesh.tets)
    C = np.linalg.inv(Bmap)
    expected = (h0**2 / 3.0)[:, None, None] * np.einsum("kra,krb->kab", C, C)
    assert np.allclose(initial_tensor(fem.P1Basis.of(mesh), h0), expected, rtol=1e-12)
    det = np.abs(np.linalg.det(Bmap))
    mu = 3.0 * det ** (2.0 / 3.0) / np.einsum("kij,kij->k", Bmap, Bmap)
    assert np.allclose(unsigned_quality(mesh.points, mesh.tets), mu, rtol=1e-12)


def test_tensor_is_identity_for_an_equilateral_cell_of_the_default_size():
    tet = regular_tet(0.37)
    basis = fem.P1Basis.of(tet)
    assert np.allclose(initial_tensor(basis, volume_equivalent_h0(tet.points, tet.tets)), np.eye(3))
    # Unicorn's demos pass the longest edge: an equilateral cell then has B = I / 3.
    assert np.allclose(initial_tensor(basis, cell_diameters(tet.points, tet.tets)), np.eye(3) / 3)


def test_default_tensor_has_unit_determinant():
    mesh = perturbed(grid_ball(4), 0.3)
    B = initial_tensor(fem.P1Basis.of(mesh), volume_equivalent_h0(mesh.points, mesh.tets))
    assert np.allclose(np.linalg.det(B), 1.0, rtol=1e-10)
    assert np.all(np.linalg.eigvalsh(B).max(axis=1) > 1.0 + 1e-3)  # shape is measured


def test_lame_of_unicorns_material():
    assert lame(1.0, 0.0) == (0.0, 0.5)


# -- rigid motions ---------------------------------------------------------------------------


def test_rigid_motion_rotates_the_tensor_and_the_stress_load():
    mesh = perturbed(grid_ball(4), 0.3)
    R, t = random_rotation(), np.array([0.3, -1.2, 2.0])
    moved = mesh.with_points(mesh.points @ R.T + t)
    b0, b1 = fem.P1Basis.of(mesh), fem.P1Basis.of(moved)
    B0 = initial_tensor(b0, volume_equivalent_h0(mesh.points, mesh.tets))
    B1 = initial_tensor(b1, volume_equivalent_h0(moved.points, moved.tets))
    assert np.allclose(B1, R @ B0 @ R.T, atol=1e-12)
    assert np.allclose(
        unsigned_quality(moved.points, moved.tets), unsigned_quality(mesh.points, mesh.tets)
    )
    w = unsigned_quality(mesh.points, mesh.tets) ** -2
    lam, mu = lame(1.0, 0.3)
    load0 = tensor_load(b0, hooke(0.5 * (np.eye(3) - B0), w * w * lam, w * w * mu))
    load1 = tensor_load(b1, hooke(0.5 * (np.eye(3) - B1), w * w * lam, w * w * mu))
    assert np.abs(load0).max() > 0.1
    assert np.allclose(load1, load0 @ R.T, atol=1e-10)


def test_rigid_velocity_only_transports_the_tensor():
    mesh = perturbed(grid_ball(4), 0.3)
    basis = fem.P1Basis.of(mesh)
    omega = np.array([0.4, -1.0, 0.7])
    W = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    U = np.cross(omega, mesh.points) + np.array([1.0, 2.0, 3.0])
    identity = np.broadcast_to(np.eye(3), (mesh.n_tets, 3, 3))
    assert np.abs(tensor_rate(basis, identity, U)).max() < 1e-12
    B = initial_tensor(basis, volume_equivalent_h0(mesh.points, mesh.tets))
    # A spin rotates B with the body: dB/dt = W B - B W (its eigenvalues are constant).
    assert np.allclose(tensor_rate(basis, B, U), W @ B - B @ W, atol=1e-10)


def test_tensor_rate_is_the_derivative_along_the_motion():
    mesh = perturbed(grid_ball(4), 0.3)
    h0 = volume_equivalent_h0(mesh.points, mesh.tets)
    basis = fem.P1Basis.of(mesh)
    B = initial_tensor(basis, h0)
    U = np.sin(3 * mesh.points[:, [1, 2, 0]])
    errors = []
    for t in (1e-3, 5e-4):
        moved = fem.P1Basis.of(mesh.with_points(mesh.points + t * U))
        errors.append(np.abs(initial_tensor(moved, h0) - B - t * tensor_rate(basis, B, U)).max())
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.05)  # second order remainder


# -- steps -----------------------------------------------------------------------------------


def test_an_equilateral_cell_at_rest_stays_at_rest():
    tet = regular_tet(0.5)
    s = ElasticSmoother(tet, fixed=np.zeros(4, dtype=bool))
    for step in s.run(max_steps=5):
        assert np.abs(step.velocity).max() < 1e-13
    assert np.allclose(step.points, tet.points, atol=1e-13, rtol=0)


def test_nothing_moves_when_every_vertex_is_fixed():
    mesh = perturbed(grid_ball(6))
    s = ElasticSmoother(mesh, fixed=np.ones(mesh.n_points, dtype=bool))
    for step in s.run(max_steps=3):
        assert not step.velocity.any()
    assert np.array_equal(step.points, mesh.points)


def test_stock_smoothing_raises_min_and_mean_quality_deterministically():
    mesh = perturbed(grid_ball(8))
    q = mesh.quality()

    def run():
        return list(ElasticSmoother(mesh).run(max_steps=20))

    first, second = run(), run()
    assert first[-1].min_quality > q.min() + 0.1
    assert first[-1].mean_quality > q.mean() + 0.01
    boundary = mesh.boundary_vertices()
    assert np.array_equal(first[-1].points[boundary], mesh.points[boundary])
    assert all(s.inverted == 0 for s in first)
    assert all(np.array_equal(a.points, b.points) for a, b in zip(first, second, strict=True))


def test_time_steps_follow_unicorn():
    mesh = perturbed(grid_ball(6))
    s = ElasticSmoother(mesh)
    mu0 = unsigned_quality(mesh.points, mesh.tets).min()
    assert s.k == pytest.approx(0.5 * cell_diameters(mesh.points, mesh.tets).min() * mu0)
    first = s.step()
    hh = np.cbrt(np.abs(s.current_mesh().signed_volumes)).min()
    mu = unsigned_quality(first.points, mesh.tets).min()
    expected = hh * mu / (8 * (np.abs(first.velocity).max() + hh))
    assert s.step().k == pytest.approx(expected, rel=1e-12)


def test_positions_lag_the_velocity_by_one_iterate():
    # Unicorn moves the mesh with the iterate before the solve: the first step only
    # computes a velocity, the second moves by k times it.
    mesh = perturbed(grid_ball(6))
    s = ElasticSmoother(mesh)
    first = s.step()
    assert np.array_equal(first.points, mesh.points)
    assert np.abs(first.velocity).max() > 0
    second = s.step()
    assert np.allclose(second.points, mesh.points + second.k * first.velocity, atol=1e-14)


def test_newton_second_residual_is_smaller():
    mesh = perturbed(grid_ball(6))
    stock = ElasticSmoother(mesh).step()
    assert len(stock.newton_residuals) == 1  # Unicorn's increment tolerance 2.0 stops at once
    forced = ElasticSmoother(mesh, newton_tol=0.0).step()
    first, second = forced.newton_residuals
    assert second < 0.5 * first


def test_the_force_pushes_the_mesh_along_itself():
    mesh = grid_ball(6)
    free = np.zeros(mesh.n_points, dtype=bool)
    identity = np.broadcast_to(np.eye(3), (mesh.n_tets, 3, 3))
    push = np.array([1.0, 0.0, 0.0])
    s = ElasticSmoother(
        mesh, fixed=free, B0=identity, force=lambda x: np.broadcast_to(push, x.shape)
    )
    steps = list(s.run(max_steps=4))
    drift = steps[-1].points.mean(axis=0) - mesh.points.mean(axis=0)
    assert drift[0] > 0
    assert np.abs(drift[1:]).max() < 1e-3 * drift[0]


def test_inward_force_on_a_free_ball_shrinks_it_monotonically():
    mesh = grid_ball(8)
    identity = np.broadcast_to(np.eye(3), (mesh.n_tets, 3, 3))

    def inward(x):
        return -2.0 * x

    free = np.zeros(mesh.n_points, dtype=bool)
    s = ElasticSmoother(mesh, fixed=free, force=inward, B0=identity, no_inversion=True)
    steps = list(s.run(max_steps=15))
    volumes = np.array([mesh.volume] + [st.volume for st in steps])
    assert volumes[1] == pytest.approx(volumes[0], rel=1e-14)  # the first step does not move
    assert np.all(np.diff(volumes[1:]) < 0)
    assert volumes[-1] < 0.9 * volumes[0]
    assert all(st.inverted == 0 and st.min_quality > 0 for st in steps)


def test_no_inversion_halves_a_step_that_would_invert():
    mesh = grid_ball(6)
    free = np.zeros(mesh.n_points, dtype=bool)
    force = np.random.default_rng(0).normal(size=mesh.points.shape)
    results = {}
    for no_inversion in (False, True):
        s = ElasticSmoother(
            mesh, fixed=free, force=lambda x: force, no_inversion=no_inversion, solver="direct"
        )
        s.step(), s.step()
        s.k = 5.0
        results[no_inversion] = s.step()
    assert results[False].inverted > 0
    assert results[False].min_quality < 0
    assert results[True].inverted == 0
    assert results[True].min_quality > 0
    assert results[True].halvings >= 1
    assert results[True].k == pytest.approx(5.0 * 0.5 ** results[True].halvings)


def test_volume_stop_waits_for_min_steps():
    # With the boundary pinned the volume never changes: the thesis's criterion would stop
    # at once, Unicorn's minimum step count holds it off.
    steps = list(ElasticSmoother(perturbed(grid_ball(6))).run(max_steps=50, volume_tol=1e-6))
    assert len(steps) == 5


def test_bad_arguments_name_the_value():
    mesh = grid_ball(4)
    with pytest.raises(ParameterError, match=r"fixed has shape \(3,\)"):
        ElasticSmoother(mesh, fixed=np.zeros(3, dtype=bool))
    with pytest.raises(ParameterError, match=r"nu = 0\.5"):
        ElasticSmoother(mesh, nu=0.5)
    s = ElasticSmoother(mesh, fixed=np.zeros(mesh.n_points, dtype=bool), force=lambda x: x[:, :2])
    with pytest.raises(ParameterError, match=rf"shape \({mesh.n_points}, 2\)"):
        s.step()
