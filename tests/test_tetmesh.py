"""Cell geometry, quality, boundary facets and the Kuhn background grid."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.sparse import csgraph

from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.tetmesh import (
    TetMesh,
    all_valid,
    boundary_facets,
    cell_diameters,
    cell_rings,
    dihedral_angles,
    mean_ratio,
    unique_edges,
    unique_rows,
)

# The regular tetrahedron inscribed in the cube [-1, 1]^3, positively oriented (edge 2 sqrt 2).
REGULAR = np.array([[1.0, 1.0, 1.0], [-1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, -1.0, -1.0]])
ONE = np.array([[0, 1, 2, 3]])
CORNER = np.vstack([np.zeros(3), np.eye(3)])  # the unit right-corner tetrahedron


def rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_cells(seed: int, m: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """``m`` independent random cells, positively oriented."""
    p = np.random.default_rng(seed).normal(size=(m, 4, 3))
    tets = np.arange(4 * m).reshape(m, 4)
    x = p.reshape(-1, 3)
    neg = np.linalg.det(p[:, 1:] - p[:, :1]) < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    return x, tets


def test_regular_tet_has_unit_quality_and_arccos_one_third_dihedrals():
    assert np.linalg.det(REGULAR[1:] - REGULAR[0]) > 0
    assert mean_ratio(REGULAR, ONE) == pytest.approx([1.0], abs=1e-14)
    np.testing.assert_allclose(dihedral_angles(REGULAR, ONE), np.arccos(1 / 3), atol=1e-14)


def test_corner_tet_dihedral_angles():
    # Right angles at the three axis edges, arccos(1/sqrt 3) at the three slanted ones.
    ang = np.sort(dihedral_angles(CORNER, ONE)[0])
    np.testing.assert_allclose(ang[:3], np.arccos(1 / np.sqrt(3)), atol=1e-14)
    np.testing.assert_allclose(ang[3:], np.pi / 2, atol=1e-14)


def test_mean_ratio_is_invariant_under_similarities():
    x, tets = random_cells(0)
    q = mean_ratio(x, tets)
    assert np.all((q > 0) & (q <= 1 + 1e-12))
    moved = 3.7 * x @ rotation(1).T + np.array([10.0, -4.0, 2.5])
    np.testing.assert_allclose(mean_ratio(moved, tets), q, rtol=1e-10)
    tiny = 1e-4 * x  # scale-free down to small meshes
    np.testing.assert_allclose(mean_ratio(tiny, tets), q, rtol=1e-10)


def test_mean_ratio_is_its_definition_through_the_jacobian():
    # mu = 3 |det J|^(2/3) / |J|_F^2, J mapping the unit equilateral tetrahedron onto the cell.
    x, tets = random_cells(4)
    W = np.array([[1.0, 0.5, 0.5], [0.0, 3**0.5 / 2, 3**0.5 / 6], [0.0, 0.0, (2 / 3) ** 0.5]])
    E = (x[tets[:, 1:]] - x[tets[:, :1]]).transpose(0, 2, 1)  # edge columns
    J = E @ np.linalg.inv(W)
    expected = 3 * np.abs(np.linalg.det(J)) ** (2 / 3) / (J**2).sum(axis=(1, 2))
    np.testing.assert_allclose(mean_ratio(x, tets), expected, rtol=1e-12)


def test_all_valid_says_whether_every_cell_has_positive_quality():
    x, tets = random_cells(5)
    assert all_valid(x, tets)
    one_flipped = tets.copy()
    one_flipped[7] = one_flipped[7, [1, 0, 2, 3]]
    assert not all_valid(x, one_flipped)
    flat = np.vstack([x, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]])
    with_flat = np.vstack([tets, len(x) + np.arange(4)[None]])
    assert not all_valid(flat, with_flat)
    for t in (tets, one_flipped, with_flat):
        pts = flat if t is with_flat else x
        assert all_valid(pts, t) == bool((mean_ratio(pts, t) > 0).all())


def test_mean_ratio_of_inverted_cells_is_negative_with_the_same_magnitude():
    x, tets = random_cells(2)
    flipped = tets[:, [1, 0, 2, 3]]
    np.testing.assert_allclose(mean_ratio(x, flipped), -mean_ratio(x, tets), rtol=1e-12)
    mesh = TetMesh(x, flipped)
    assert np.all(mesh.signed_volumes < 0)
    assert np.all(mesh.quality() < 0)


@pytest.mark.parametrize("eps", [1e-1, 1e-2, 1e-3])
def test_sliver_quality_tends_to_zero(eps):
    # Four nearly coplanar points on a square: all edges have length ~1, the volume ~eps.
    sliver = np.array([[0, 0, 0], [1, 1, 0], [1, 0, eps], [0, 1, eps]], dtype=float)
    tets = ONE if np.linalg.det(sliver[1:] - sliver[0]) > 0 else ONE[:, [1, 0, 2, 3]]
    q = mean_ratio(sliver, tets)[0]
    assert 0 < q < 4 * eps ** (2 / 3)
    assert dihedral_angles(sliver, tets).min() < 2 * eps


def test_degenerate_cell_has_zero_quality():
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    good = REGULAR + 5.0
    x = np.vstack([flat, good])
    q = mean_ratio(x, np.array([[0, 1, 2, 3], [4, 5, 6, 7]]))
    assert q[0] == 0.0
    assert q[1] == pytest.approx(1.0)


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 3, 4), (5, 2, 3)])
def test_kuhn_grid_cells_positive_and_tile_the_box(shape):
    g = BoxGrid(np.array([0.5, -1.0, 2.0]), 0.25, shape)
    m = g.mesh
    assert m.n_tets == g.n_tets == 6 * np.prod(shape)
    assert m.n_points == g.n_points
    vol = m.signed_volumes
    np.testing.assert_allclose(vol, 0.25**3 / 6, rtol=1e-12)
    assert m.volume == pytest.approx(np.prod(np.array(shape) * 0.25), rel=1e-12)


def test_boundary_facets_of_a_box_are_outward_and_close_it():
    shape = (3, 4, 2)
    g = BoxGrid(np.array([1.0, 2.0, -1.0]), 0.5, shape)
    m = g.mesh
    f = m.boundary_facets()
    nx, ny, nz = shape
    assert len(f) == 4 * (nx * ny + ny * nz + nz * nx)
    x = m.points[f]
    cross = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])  # 2 * area * outward normal
    centroid = x.mean(axis=1)
    np.testing.assert_allclose(cross.sum(axis=0), 0.0, atol=1e-12)
    # Divergence theorem with F = x / 3: volume = sum over facets of (c . n) A / 3.
    assert np.einsum("ij,ij->", centroid, cross) / 6.0 == pytest.approx(m.volume, rel=1e-12)
    centre = g.origin + 0.5 * g.h * np.array(shape)
    assert np.all(np.einsum("ij,ij->i", cross, centroid - centre) > 0)
    on_box = g.is_boundary_point
    np.testing.assert_array_equal(m.boundary_vertices(), np.flatnonzero(on_box))


def test_edges_and_euler_characteristic_of_a_box():
    g = BoxGrid(np.zeros(3), 1.0, (3, 2, 2))
    m = g.mesh
    e = m.edges
    assert np.all(e[:, 0] < e[:, 1])
    assert np.all(np.diff(e[:, 0]) >= 0)
    faces = unique_rows(
        np.sort(m.tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]], axis=2).reshape(-1, 3)
    )
    # A ball: V - E + F - C = 1.
    assert m.n_points - len(e) + len(faces) - m.n_tets == 1
    brute = {
        tuple(sorted((int(t[i]), int(t[j]))))
        for t in m.tets
        for i in range(4)
        for j in range(i + 1, 4)
    }
    assert sorted(brute) == [tuple(r) for r in e.tolist()]


@given(
    arrays(np.int64, st.tuples(st.integers(0, 60), st.integers(1, 4)), elements=st.integers(0, 9))
)
def test_unique_rows_matches_numpy(rows):
    for kw in ({}, {"return_index": True, "return_inverse": True, "return_counts": True}):
        ours = unique_rows(rows, **kw)
        ref = np.unique(rows, axis=0, **kw)
        ours, ref = (ours, ref) if kw else ((ours,), (ref,))
        for a, b in zip(ours, ref, strict=True):
            np.testing.assert_array_equal(a.ravel(), b.ravel())


def test_unique_rows_falls_back_for_huge_indices():
    rows = np.array([[2**40, 1, 2**40], [0, 0, 0], [2**40, 1, 2**40]])
    u, inv = unique_rows(rows, return_inverse=True)
    np.testing.assert_array_equal(u, [[0, 0, 0], [2**40, 1, 2**40]])
    np.testing.assert_array_equal(inv.ravel(), [1, 0, 1])


def test_boundary_facets_of_two_cells():
    x = np.vstack([CORNER, [[1.0, 1.0, 1.0]]])
    # Cell 1 lies on the other side of face (1, 2, 3) of the corner cell.
    tets = np.array([[0, 1, 2, 3], [4, 1, 3, 2]])
    assert np.all(TetMesh(x, tets).signed_volumes > 0)
    f = boundary_facets(tets)
    assert len(f) == 6
    assert not any(set(r) == {1, 2, 3} for r in f.tolist())


def test_the_boundary_is_computed_once_per_connectivity_and_read_only():
    m = BoxGrid(np.zeros(3), 1.0, (2, 2, 2)).mesh
    moved = m.with_points(2.0 * m.points)
    assert moved.boundary_facets() is m.boundary_facets()  # a fit asks on every stage's mesh
    assert moved.boundary_vertices() is m.boundary_vertices()
    for a in (m.boundary_facets(), m.boundary_vertices()):
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 0
    # Other connectivity, other boundary: one cell of the grid alone has four facets.
    one = TetMesh(m.points, m.tets[:1])
    assert len(one.boundary_facets()) == 4
    assert len(m.boundary_facets()) == 4 * 3 * 4


def test_cell_diameter_is_longest_edge():
    assert cell_diameters(REGULAR, ONE) == pytest.approx([2 * np.sqrt(2)])
    assert cell_diameters(CORNER, ONE) == pytest.approx([np.sqrt(2)])


def test_mesh_rejects_bad_indices():
    with pytest.raises(ValueError, match=r"tets\[0\] = \[0, 1, 2, 9\] indexes outside the 4"):
        TetMesh(CORNER, [[0, 1, 2, 9]])


# --- the background grid: point location ------------------------------------------------


def linear(x: np.ndarray) -> np.ndarray:
    return x @ np.array([1.5, -2.0, 0.25]) + 0.7


@pytest.mark.parametrize("rings", [1, 2, 4])
def test_cell_rings_are_the_vertices_within_rings_minus_one_edges(rings):
    # Every two vertices of a cell share an edge, so growing by the cells that share a vertex
    # is one breadth-first step on the edge graph.
    mesh = BoxGrid(np.zeros(3), 1.0, (6, 5, 4)).mesh
    cells = np.zeros(mesh.n_tets, dtype=bool)
    cells[[7, 100]] = True
    edges = unique_edges(mesh.tets)
    graph = sp.coo_matrix((np.ones(len(edges)), edges.T), shape=(mesh.n_points,) * 2)
    hops = csgraph.shortest_path(
        graph, directed=False, unweighted=True, indices=mesh.tets[cells].ravel()
    )
    expected = hops.min(axis=0) <= rings - 1
    got = cell_rings(mesh.tets, cells, rings, mesh.n_points)
    np.testing.assert_array_equal(got, expected)
    assert 8 <= got.sum() < mesh.n_points


def test_grid_locate_returns_the_containing_cell():
    g = BoxGrid(np.array([-1.0, 0.0, 0.5]), 0.2, (6, 5, 4))
    x = g.origin + np.random.default_rng(3).uniform(size=(500, 3)) * 0.2 * np.array(g.shape)
    cells, verts, bary = g.locate(x)
    assert np.all(bary >= -1e-12)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("qi,qid->qd", bary, g.mesh.points[verts]), x, atol=1e-12)
    np.testing.assert_array_equal(np.sort(verts, axis=1), np.sort(g.mesh.tets[cells], axis=1))


def test_grid_interpolation_is_exact_for_linear_fields():
    g = BoxGrid(np.zeros(3), 0.1, (4, 7, 3))
    x = np.random.default_rng(4).uniform(size=(300, 3)) * 0.1 * np.array(g.shape)
    u = linear(g.mesh.points)
    np.testing.assert_allclose(g.interpolate(u, x), linear(x), atol=1e-12)
    U = np.stack([u, 2 * u], axis=1)
    np.testing.assert_allclose(g.interpolate(U, x), np.stack([linear(x), 2 * linear(x)], 1))
    # Grid vertices themselves (faces and edges of the cubes) are located exactly too.
    np.testing.assert_allclose(g.interpolate(u, g.mesh.points), u, atol=1e-12)


def test_grid_clamps_points_outside_onto_the_box():
    g = BoxGrid(np.zeros(3), 0.5, (2, 2, 2))
    out = np.array([[-3.0, 0.2, 0.4], [0.3, 7.0, 0.1], [5.0, 5.0, -5.0]])
    lo, hi = g.origin, g.origin + g.h * np.array(g.shape)
    u = linear(g.mesh.points)
    np.testing.assert_allclose(g.interpolate(u, out), linear(np.clip(out, lo, hi)), atol=1e-12)


def test_grid_around_covers_the_box_with_margin():
    lo, hi = np.array([0.0, -1.0, 2.0]), np.array([1.0, 1.0, 2.5])
    g = BoxGrid.around(lo, hi, 0.3, margin=0.1)
    top = g.origin + g.h * np.array(g.shape)
    assert np.all(g.origin <= lo - 0.1 + 1e-12)
    assert np.all(top >= hi + 0.1 - 1e-12)
    assert np.all(g.h * np.array(g.shape) < (hi - lo) + 0.2 + g.h + 1e-12)
