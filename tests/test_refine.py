"""Uniform red refinement, refined balls, point location and transfer between meshes."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.locate import Locator, cell_neighbours, prolongation_matrix
from lvstudio.engine.refine import prolong, refine_ball, refine_uniform
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import TetMesh, all_faces, unique_rows
from lvstudio.engine.tolerances import TOL


@pytest.fixture(scope="module")
def ball() -> TetMesh:
    return load_template("ball-3.8k")


def random_cells(m: int, seed: int) -> TetMesh:
    p = np.random.default_rng(seed).normal(size=(m, 4, 3))
    tets = np.arange(4 * m).reshape(m, 4)
    neg = np.linalg.det(p[:, 1:] - p[:, :1]) < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    return TetMesh(p.reshape(-1, 3), tets)


def face_counts(tets: np.ndarray) -> np.ndarray:
    return unique_rows(np.sort(all_faces(tets), axis=1), return_counts=True)[1]


def euler_characteristic(mesh: TetMesh) -> int:
    n_faces = len(face_counts(mesh.tets))
    return mesh.n_points - len(mesh.edges) + n_faces - mesh.n_tets


def test_counts_and_parents(ball):
    ref = refine_uniform(ball)
    fine = ref.mesh
    e = ball.edges
    assert fine.n_tets == 8 * ball.n_tets
    assert fine.n_points == ball.n_points + len(e) == ref.n_coarse + len(ref.edge_parents)
    np.testing.assert_array_equal(fine.points[: ball.n_points], ball.points)
    np.testing.assert_array_equal(np.sort(ref.edge_parents, axis=1), e)
    mid = 0.5 * (ball.points[ref.edge_parents[:, 0]] + ball.points[ref.edge_parents[:, 1]])
    np.testing.assert_array_equal(fine.points[ball.n_points :], mid)
    np.testing.assert_array_equal(ref.parent_cell, np.repeat(np.arange(ball.n_tets), 8))


def test_children_tile_their_parents(ball):
    ref = refine_uniform(ball)
    vol = ref.mesh.signed_volumes
    assert np.all(vol > 0)
    parent_vol = np.bincount(ref.parent_cell, vol)
    np.testing.assert_allclose(parent_vol, ball.signed_volumes, rtol=1e-12)
    assert ref.mesh.volume == pytest.approx(ball.volume, rel=1e-13)
    # Each child lies inside its parent: its centroid has positive barycentrics there.
    centroid = ref.mesh.points[ref.mesh.tets].mean(axis=1)
    loc = Locator(ball)
    b = loc.barycentric(ref.parent_cell, centroid)
    assert b.min() > 0


def test_refined_mesh_is_conforming(ball):
    fine = refine_uniform(ball).mesh
    counts = face_counts(fine.tets)
    assert counts.max() == 2  # every face has at most two cells: no hanging nodes
    assert np.sum(counts == 1) == 4 * len(ball.boundary_facets())
    assert euler_characteristic(fine) == euler_characteristic(ball) == 1

    # The refined boundary covers the same surface: the same area, every facet a quarter.
    def area(m):
        x = m.points[m.boundary_facets()]
        return 0.5 * np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)

    assert area(fine).sum() == pytest.approx(area(ball).sum(), rel=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_children_keep_a_fixed_fraction_of_their_parents_quality(seed):
    mesh = random_cells(2000, seed)
    ref = refine_uniform(mesh)
    q_parent = mesh.quality()
    q_child = ref.mesh.quality().reshape(-1, 8).min(axis=1)
    assert np.all(ref.mesh.signed_volumes > 0)
    assert np.all(q_child >= 0.5 * q_parent)


def test_repeated_refinement_keeps_the_quality_bounded():
    regular = np.array([[1.0, 1.0, 1.0], [-1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, -1.0, -1.0]])
    mesh = TetMesh(regular, [[0, 1, 2, 3]])
    mins = []
    for _ in range(3):
        mesh = refine_uniform(mesh).mesh
        mins.append(mesh.quality().min())
    assert mesh.n_tets == 8**3
    assert mins[-1] >= mins[0] - 1e-12 > 0.8


def test_prolong_interpolates_linear_fields_exactly(ball):
    ref = refine_uniform(ball)
    A = np.array([[1.0, 2.0, -1.0], [0.5, 0.0, 3.0]])
    u = ball.points @ A.T
    np.testing.assert_allclose(prolong(ref, u), ref.mesh.points @ A.T, atol=1e-14)
    np.testing.assert_allclose(prolong(ref, u[:, 0]), ref.mesh.points @ A[0], atol=1e-14)


def test_refine_ball_keeps_the_boundary_on_the_sphere(ball):
    center, radius = np.array([0.5, -1.0, 2.0]), 3.0
    placed = ball.with_points(center + radius * ball.points)
    fine = refine_ball(placed, center, radius, iterations=3)
    r = np.linalg.norm(fine.points[fine.boundary_vertices()] - center, axis=1)
    np.testing.assert_allclose(r, radius, rtol=1e-14)
    assert fine.n_tets == 8 * ball.n_tets
    q = fine.quality()
    assert q.min() >= 0.8 * ball.quality().min()
    assert q.mean() >= ball.quality().mean()
    sphere = 4 / 3 * np.pi * radius**3
    assert abs(fine.volume - sphere) < abs(placed.volume - sphere)


# --- point location ----------------------------------------------------------------------


def test_cell_neighbours_are_mutual(ball):
    nb = cell_neighbours(ball.tets)
    cells, faces = np.nonzero(nb >= 0)
    back = nb[nb[cells, faces]]
    assert np.all(np.any(back == cells[:, None], axis=1))
    assert np.sum(nb < 0) == len(ball.boundary_facets())
    # The neighbour across face i shares the three vertices other than vertex i.
    shared = [
        np.isin(ball.tets[c], ball.tets[nb[c, f]]).sum()
        for c, f in zip(cells[:50], faces[:50], strict=True)
    ]
    assert shared == [3] * 50


def sample_inside(mesh: TetMesh, q: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, mesh.n_tets, q)
    b = rng.dirichlet(np.ones(4), q)
    return cells, np.einsum("qi,qid->qd", b, mesh.points[mesh.tets[cells]])


def test_locate_finds_the_containing_cell(ball):
    cells, x = sample_inside(ball, 3000, 0)
    found, bary, inside = Locator(ball).locate(x, return_inside=True)
    assert np.all(inside)
    assert bary.min() >= -TOL.barycentric
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        np.einsum("qi,qid->qd", bary, ball.points[ball.tets[found]]), x, atol=1e-12
    )
    # Points in the interior of a cell (not on a face) have one answer.
    assert np.mean(found == cells) > 0.99


def test_locate_walks_in_a_distorted_mesh():
    # A grid sheared strongly along x: the nearest centroids are mostly the wrong cells.
    g = BoxGrid(np.zeros(3), 0.1, (10, 10, 10))
    p = g.mesh.points.copy()
    p[:, 0] += 3.0 * p[:, 1] ** 2
    mesh = g.mesh.with_points(p)
    _, x = sample_inside(mesh, 2000, 1)
    cells, bary, inside = Locator(mesh).locate(x, return_inside=True)
    assert np.all(inside)
    assert bary.min() >= -TOL.barycentric
    np.testing.assert_allclose(np.einsum("qi,qid->qd", bary, p[mesh.tets[cells]]), x, atol=1e-12)


def test_points_outside_get_the_nearest_cell_clamped_and_flagged(ball):
    rng = np.random.default_rng(2)
    d = rng.normal(size=(200, 3))
    x = 1.3 * d / np.linalg.norm(d, axis=1, keepdims=True)
    cells, bary, inside = Locator(ball).locate(x, return_inside=True)
    assert not inside.any()
    assert bary.min() >= 0
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    # The clamped point lies on the boundary, no farther than the sphere's distance plus h.
    y = np.einsum("qi,qid->qd", bary, ball.points[ball.tets[cells]])
    assert np.all(np.linalg.norm(x - y, axis=1) < 0.3 + 0.35)
    assert np.all(np.linalg.norm(y, axis=1) > 0.85)
    c2, b2 = Locator(ball).locate(x)
    np.testing.assert_array_equal(c2, cells)
    np.testing.assert_array_equal(b2, bary)


def test_prolongation_matrix_is_exact_for_linear_fields(ball):
    fine = load_template("ball-27.6k")
    P = prolongation_matrix(ball, fine.points)
    assert P.shape == (fine.n_points, ball.n_points)
    np.testing.assert_allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    A = np.array([[1.0, -2.0, 0.5], [0.0, 1.0, 2.0], [3.0, 0.0, -1.0]])
    u = ball.points @ A.T + 0.25
    # Fine boundary vertices lie on the sphere, outside the coarse polyhedron: extrapolated.
    np.testing.assert_allclose(P @ u, fine.points @ A.T + 0.25, atol=1e-12)
    clamped = prolongation_matrix(ball, fine.points, extrapolate=False)
    assert clamped.min() >= -TOL.barycentric
    inner = np.setdiff1d(np.arange(fine.n_points), fine.boundary_vertices())
    np.testing.assert_allclose((clamped @ u)[inner], (P @ u)[inner], atol=1e-12)
