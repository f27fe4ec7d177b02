"""Conforming bisection refinement of the Kuhn background, and location in the refined mesh."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from lvstudio.engine.adapt import AdaptiveBackground, adaptive_gvf, mark
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.gvf import solve_gvf
from lvstudio.engine.gvf_error import gvf_error
from lvstudio.engine.tetmesh import all_faces, boundary_facets, signed_volumes, unique_rows

GRID = BoxGrid(np.array([0.1, -0.2, 0.3]), 0.25, (4, 3, 5))
BOX_LO = GRID.origin
BOX_HI = GRID.origin + GRID.h * np.array(GRID.shape)
SPOT = np.array([0.55, 0.15, 0.85])


def refined(levels: int, radius: float = 0.3, grid: BoxGrid = GRID) -> list[AdaptiveBackground]:
    """The background after each of ``levels`` refinements of the cells near ``SPOT``."""
    bg = AdaptiveBackground.of(grid)
    out = []
    for _ in range(levels):
        c = bg.mesh.points[bg.mesh.tets].mean(axis=1)
        bg = bg.refine(np.linalg.norm(c - SPOT, axis=1) < radius)
        out.append(bg)
    return out


@pytest.fixture(scope="module")
def levels() -> list[AdaptiveBackground]:
    return refined(10)


def test_unrefined_background_is_the_grid():
    bg = AdaptiveBackground.of(GRID)
    assert np.array_equal(bg.mesh.points, GRID.mesh.points)
    assert np.array_equal(np.sort(bg.mesh.tets, axis=1), np.sort(GRID.mesh.tets, axis=1))
    assert np.array_equal(bg.is_boundary_point, GRID.is_boundary_point)
    x = np.random.default_rng(1).uniform(BOX_LO - 0.1, BOX_HI + 0.1, (500, 3))
    for a, b in zip(bg.locate(x), GRID.locate(x), strict=True):
        assert np.array_equal(a, b)


def test_refinement_is_conforming(levels):
    for bg in levels:
        mesh = bg.mesh
        _, counts = unique_rows(np.sort(all_faces(mesh.tets), axis=1), return_counts=True)
        assert counts.max() == 2  # no face is shared by three cells
        # A hanging node leaves an unmatched face inside the box: every face of one cell only
        # must lie on one face of the box (its three vertices share a box-face bit).
        on = bg.faces[boundary_facets(mesh.tets)]
        assert np.all(np.bitwise_and.reduce(on, axis=1) != 0)
        a, b, c = (mesh.points[boundary_facets(mesh.tets)][:, i] for i in range(3))
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
        ext = BOX_HI - BOX_LO
        assert area == pytest.approx(2 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2]))


def test_refinement_is_local_and_grows(levels):
    n = [bg.n_points for bg in levels]
    assert all(b > a for a, b in pairwise(n))
    last = levels[-1]
    c = last.mesh.points[last.mesh.tets].mean(axis=1)
    far = np.linalg.norm(c - SPOT, axis=1) > 0.8
    assert last.leaf_depth[far].max() <= 3  # far away only closure, no deep cells
    # The spot was bisected once per level (closure may cut a child once more).
    assert 10 <= last.leaf_depth.max() <= 12


def test_volumes_are_preserved_exactly(levels):
    bg = levels[-1]
    cells = np.abs(signed_volumes(bg.points, bg.nodes))  # every cell ever made
    cut = bg.children[:, 0] >= 0
    assert np.allclose(cells[bg.children[cut]], 0.5 * cells[cut][:, None], rtol=1e-12, atol=0)
    vol = bg.mesh.signed_volumes
    assert vol.min() > 0
    assert vol.sum() == pytest.approx(np.prod(BOX_HI - BOX_LO), rel=1e-13)


def test_quality_stays_in_three_similarity_classes(levels):
    # The three shapes: a Kuhn cell and its first two generations of bisection.
    one = AdaptiveBackground.of(GRID).refine(np.array([0]), times=2)
    shapes = {round(float(q), 9) for q in one.mesh.quality()}
    assert len(shapes) == 3
    seen = set()
    for bg in levels:
        seen |= {round(float(q), 9) for q in bg.mesh.quality()}
    assert seen == shapes  # ten levels deep, no new shape and no degradation
    assert min(seen) > 0.75


def test_three_bisections_halve_the_cell():
    bg = AdaptiveBackground.of(GRID).refine(np.array([7]), times=3)
    parent = GRID.mesh.points[GRID.mesh.tets[7]]
    kids = bg.leaves[bg.leaf_depth == 3]
    assert len(kids) >= 8
    edges = lambda x: np.sort(np.linalg.norm(x[:, None] - x[None], axis=2).ravel())  # noqa: E731
    for k in kids:
        assert np.allclose(edges(bg.points[bg.nodes[k]]), 0.5 * edges(parent))


def test_refine_checks_the_mask():
    with pytest.raises(ParameterError, match=r"shape \(3,\), the mesh 360 cells"):
        AdaptiveBackground.of(GRID).refine(np.ones(3, dtype=bool))


def test_refinement_is_deterministic():
    a, b = refined(6)[-1], refined(6)[-1]
    for name in ("points", "nodes", "depth", "children", "leaves", "faces"):
        assert np.array_equal(getattr(a, name), getattr(b, name))


def test_boundary_flags_are_geometric(levels):
    bg = levels[-1]
    on_box = (np.isclose(bg.points, BOX_LO, atol=1e-12) | np.isclose(bg.points, BOX_HI)).any(1)
    assert np.array_equal(bg.is_boundary_point, on_box)
    # The refinement made midpoints of interior edges between two boundary vertices.
    interior_new = ~on_box[GRID.n_points :]
    assert interior_new.any()


def test_locate_and_interpolate_in_the_refined_mesh(levels):
    bg = levels[-1]
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [rng.uniform(BOX_LO, BOX_HI, (3000, 3)), SPOT + rng.normal(0, 0.05, (3000, 3))]
    )
    cells, verts, bary = bg.locate(x)
    assert bary.min() >= 0
    assert np.allclose(bary.sum(axis=1), 1.0)
    assert np.allclose(np.einsum("qi,qid->qd", bary, bg.points[verts]), x, atol=1e-12)
    assert np.array_equal(np.sort(bg.mesh.tets[cells], axis=1), np.sort(verts, axis=1))
    linear = bg.points @ np.array([1.0, -2.0, 0.5]) + 3.0
    assert np.allclose(bg.interpolate(linear, x), x @ np.array([1.0, -2.0, 0.5]) + 3.0)
    # Outside the box, points are clamped onto it, as on the grid.
    out = np.array([[-5.0, 0.0, 0.5], [9.0, 9.0, 9.0]])
    assert np.allclose(bg.interpolate(bg.points, out), np.clip(out, BOX_LO, BOX_HI))


def test_mark_by_tolerance_and_bulk():
    eta = np.array([0.1, 0.5, 0.05, 0.3, 0.05])
    assert mark(eta, tol=0.08).tolist() == [True, True, False, True, False]
    # Doerfler: the fewest largest indicators carrying 80 % of the sum (0.8 of 1.0).
    assert mark(eta, fraction=0.8).tolist() == [False, True, False, True, False]
    assert mark(eta, fraction=0.85).tolist() == [True, True, False, True, False]
    assert mark(eta, fraction=1.0).all()
    with pytest.raises(ParameterError, match="exactly one"):
        mark(eta)
    with pytest.raises(ParameterError, match="exactly one"):
        mark(eta, tol=0.1, fraction=0.5)
    with pytest.raises(ParameterError, match=r"got 1\.5"):
        mark(eta, fraction=1.5)


def _sphere_fields(x):
    r = np.linalg.norm(x - 0.5, axis=1)
    g = np.abs(r - 0.25)
    d = x - 0.5
    d = d / np.maximum(np.linalg.norm(d, axis=1), 1e-300)[:, None]
    return g, np.exp(-(g**2) / (2 * 0.08**2)), d


def test_adaptive_gvf_refines_at_the_target_and_stops_on_budget():
    def step(mesh, f, direction, fixed, estimate):
        return gvf_error(mesh, f, None, 0.2, direction=direction, fixed=fixed, dual="recovered")

    grid = BoxGrid(np.zeros(3), 1 / 6, (6, 6, 6))
    bg, U, report = adaptive_gvf(
        AdaptiveBackground.of(grid), _sphere_fields, step, budget=3000, max_depth=6
    )
    assert report.stopped == f"{bg.n_points} vertices: the budget of 3000 is spent"
    assert report.levels[-1]["n_vertices"] == bg.n_points
    assert 2700 <= bg.n_points <= 3000 * 1.05
    # The field is the GVF of the final background, and the fields are its vertices'.
    g, f, _ = _sphere_fields(bg.points)
    assert np.allclose(report.g, g)
    assert np.allclose(report.f, f)
    ref = solve_gvf(bg.mesh, f, 0.2, fixed_boundary=bg.is_boundary_point).U
    assert np.allclose(U, ref, atol=1e-7 * np.abs(ref).max())
    # The deep cells lie in the edge map's band around the sphere.
    c = bg.mesh.points[bg.mesh.tets].mean(axis=1)
    deep = bg.leaf_depth >= 3
    assert np.abs(np.linalg.norm(c[deep] - 0.5, axis=1) - 0.25).max() < 0.25
