"""Mesh optimisation: smoothing never lowers the minimum quality, untangling repairs inverted
cells, boundary vertices slide on their surface, results are deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.optimize import (
    _UNTANGLE_RINGS,
    Leashed,
    _colouring,
    relax_on_surface,
    smooth_quality,
    untangle,
)
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import TetMesh, cell_rings


def onto_sphere(p: np.ndarray) -> np.ndarray:
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def ball() -> TetMesh:
    return load_template("ball-3.8k")


def interior(mesh: TetMesh) -> np.ndarray:
    free = np.ones(mesh.n_points, dtype=bool)
    free[mesh.boundary_vertices()] = False
    return free


def jittered(mesh: TetMesh, amplitude: float, seed: int, count: int | None = None) -> TetMesh:
    """``mesh`` with (some) interior vertices moved at random by ``amplitude``."""
    rng = np.random.default_rng(seed)
    idx = np.flatnonzero(interior(mesh))
    if count is not None:
        idx = rng.choice(idx, count, replace=False)
    p = mesh.points.copy()
    p[idx] += rng.normal(scale=amplitude, size=(len(idx), 3))
    return mesh.with_points(p)


@pytest.fixture(scope="module")
def rough(ball) -> TetMesh:
    """A valid but poor mesh: every interior vertex jittered by ~0.2 h, no cell inverted."""
    m = jittered(ball, 0.015, 0)
    assert 0 < m.quality().min() < 0.2
    return m


def test_colouring_gives_independent_sets(ball):
    free = interior(ball)
    colour = _colouring(ball.edges, free)
    assert np.all((colour >= 0) == free)
    c = np.where(ball.tets >= 0, colour[ball.tets], -1)
    for i in range(4):
        for j in range(i + 1, 4):
            both = (c[:, i] >= 0) & (c[:, j] >= 0)
            assert not np.any(c[both, i] == c[both, j])
    assert colour.max() < 30


def test_smoothing_raises_quality_and_never_lowers_the_minimum(rough):
    q0 = rough.quality()
    free = interior(rough)
    out = smooth_quality(rough, free, iterations=4)
    q = out.quality()
    assert q.min() >= q0.min()
    assert q.min() > 2 * q0.min()
    assert q.mean() > q0.mean() + 0.03
    np.testing.assert_array_equal(out.points[~free], rough.points[~free])
    np.testing.assert_array_equal(out.tets, rough.tets)


def test_each_sweep_keeps_the_minimum(rough):
    m = rough
    prev = m.quality().min()
    for _ in range(3):
        m = smooth_quality(m, iterations=1)
        q = m.quality().min()
        assert q >= prev
        prev = q


def test_smoothing_respects_the_free_mask(rough):
    free = interior(rough)
    free[: rough.n_points // 2] = False
    out = smooth_quality(rough, free, iterations=2)
    np.testing.assert_array_equal(out.points[~free], rough.points[~free])
    assert np.any(out.points[free] != rough.points[free])
    with pytest.raises(ValueError, match=r"free has shape \(3,\)"):
        smooth_quality(rough, np.ones(3, dtype=bool))


def test_smoothing_is_deterministic(rough):
    a = smooth_quality(rough, iterations=2)
    b = smooth_quality(rough, iterations=2)
    np.testing.assert_array_equal(a.points, b.points)


def test_boundary_slides_on_the_sphere(rough):
    free = np.ones(rough.n_points, dtype=bool)
    out = smooth_quality(rough, free, iterations=3, project=onto_sphere)
    b = rough.boundary_vertices()
    np.testing.assert_allclose(np.linalg.norm(out.points[b], axis=1), 1.0, rtol=1e-14)
    assert np.any(np.abs(out.points[b] - rough.points[b]) > 1e-4)  # they did move
    assert out.quality().min() >= rough.quality().min()
    assert out.volume == pytest.approx(rough.volume, rel=2e-3)


def test_unconstrained_boundary_vertices_move_freely():
    # Without a projection a free boundary vertex is like an interior one: a flattened cube
    # corner relaxes outwards.
    g = BoxGrid(np.zeros(3), 1.0, (2, 2, 2))
    p = g.mesh.points.copy()
    corner = np.flatnonzero(np.all(p == 2.0, axis=1))[0]
    p[corner] = [1.2, 1.2, 1.2]
    mesh = g.mesh.with_points(p)
    free = np.zeros(mesh.n_points, dtype=bool)
    free[corner] = True
    out = smooth_quality(mesh, free, iterations=5)
    assert np.all(out.points[corner] > 1.2)
    assert out.quality().min() > mesh.quality().min()


@pytest.mark.parametrize(("count", "amplitude"), [(10, 0.2), (150, 0.1)])
def test_untangle_repairs_randomly_inverted_cells(ball, count, amplitude):
    tangled = jittered(ball, amplitude, seed=count, count=count)
    assert np.sum(tangled.quality() <= 0) > count // 2
    out = untangle(tangled)
    assert np.all(out.quality() > 0)
    np.testing.assert_array_equal(
        out.points[ball.boundary_vertices()], ball.points[ball.boundary_vertices()]
    )
    # And smoothing takes it from there.
    smooth = smooth_quality(out, iterations=5)
    assert smooth.quality().min() > 0.3


def test_untangle_with_the_boundary_sliding(ball):
    tangled = jittered(ball, 0.15, seed=7, count=40)
    out = untangle(tangled, np.ones(ball.n_points, dtype=bool), project=onto_sphere)
    assert np.all(out.quality() > 0)
    b = ball.boundary_vertices()
    np.testing.assert_allclose(np.linalg.norm(out.points[b], axis=1), 1.0, rtol=1e-14)


def test_untangling_stays_near_the_cells_it_cannot_mend():
    # A cell whose vertices may not move stays inverted. The untangling energy smooths too:
    # unbounded, on this rough ball it moved 20,566 of its 21,053 interior vertices.
    mesh = load_template("ball-27.6k")
    tangled = jittered(jittered(mesh, 0.005, seed=0), 0.1, seed=1, count=1)
    bad = tangled.quality() <= 0
    assert bad.any()
    free = interior(mesh)
    free[tangled.tets[bad].ravel()] = False
    out = untangle(tangled, free)
    assert (out.quality() <= 0).sum() == bad.sum()
    near = cell_rings(tangled.tets, bad, _UNTANGLE_RINGS, mesh.n_points)
    moved = np.any(out.points != tangled.points, axis=1)
    assert moved.any()
    assert not (moved & ~near).any()


def test_untangle_leaves_a_valid_mesh_alone(ball):
    out = untangle(ball)
    np.testing.assert_array_equal(out.points, ball.points)


def test_smoothing_does_not_move_vertices_of_inverted_cells(ball):
    tangled = jittered(ball, 0.2, seed=3, count=5)
    out = smooth_quality(tangled, iterations=2)
    bad = np.unique(tangled.tets[tangled.quality() <= 0])
    np.testing.assert_array_equal(out.points[bad], tangled.points[bad])
    assert np.all(np.isfinite(out.points))


# --- tangential relaxation of surfaces ---------------------------------------------------


def min_angle(points: np.ndarray, faces: np.ndarray) -> float:
    x = points[faces]
    out = np.pi
    for i in range(3):
        a, b = x[:, (i + 1) % 3] - x[:, i], x[:, (i + 2) % 3] - x[:, i]
        c = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        out = min(out, float(np.arccos(np.clip(c, -1, 1)).min()))
    return out


def outward(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    x = points[faces]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    return np.einsum("ij,ij->i", n, x.mean(axis=1)) > 0


def noisy_boundary(ball: TetMesh, scale: float, seed: int):
    """``(facets, boundary vertices, points)``: the ball with its boundary vertices moved at
    random by ``scale`` and put back on the sphere."""
    faces = ball.boundary_facets()
    rng = np.random.default_rng(seed)
    p = ball.points.copy()
    b = np.unique(faces)
    p[b] = onto_sphere(p[b] + rng.normal(scale=scale, size=(len(b), 3)))
    return faces, b, p


def test_relax_on_surface_keeps_points_on_the_sphere_and_unfolds_triangles(ball):
    faces, b, p = noisy_boundary(ball, 0.02, 5)
    assert not outward(p, faces).all()  # the noise folded some triangles
    fixed = np.zeros(len(p), dtype=bool)
    fixed[b[:10]] = True
    before = p.copy()
    out = relax_on_surface(p, faces, onto_sphere, iterations=10, fixed=fixed)
    np.testing.assert_array_equal(p, before)  # input untouched
    np.testing.assert_allclose(np.linalg.norm(out[b], axis=1), 1.0, rtol=1e-14)
    np.testing.assert_array_equal(out[b[:10]], p[b[:10]])
    assert outward(out, faces).all()
    assert min_angle(out, faces) > np.radians(20)


def test_relax_on_surface_never_folds_a_good_surface(ball):
    faces = ball.boundary_facets()
    # A large step on an already good surface: the fold guard must hold every iteration.
    out = ball.points
    for _ in range(5):
        out = relax_on_surface(out, faces, onto_sphere, iterations=1, step=1.0)
        assert outward(out, faces).all()
    assert min_angle(out, faces) >= 0.9 * min_angle(ball.points, faces)


def test_relax_on_a_patch_moves_its_vertices_as_on_the_whole_surface(ball):
    # The boundary map relaxes a band near the rims on the facets within a ring of it only:
    # the moving vertices' neighbours and their facets' vertex normals are all there.
    faces, b, p = noisy_boundary(ball, 0.01, 6)
    moving = np.zeros(len(p), dtype=bool)
    moving[b[p[b, 2] > 0.6]] = True  # a cap of the sphere
    ring = moving.copy()
    ring[faces[moving[faces].any(axis=1)].ravel()] = True
    patch = faces[ring[faces].any(axis=1)]
    assert len(patch) < len(faces) / 2
    whole = relax_on_surface(p, faces, onto_sphere, iterations=8, fixed=~moving)
    part = relax_on_surface(p, patch, onto_sphere, iterations=8, fixed=~moving)
    assert np.abs(whole[moving] - p[moving]).max() > 1e-3  # they moved
    np.testing.assert_array_equal(part, whole)


def test_a_high_power_raises_the_minimum_where_the_sum_has_settled(rough):
    # The sum of 1/mu settles where a vertex's one poor cell is outweighed by its good ones
    # (20 sweeps end where 4 did); (1/mu)^8 on the worst cells' vertices weighs that cell
    # most and lifts the minimum further, without lowering it on the way.
    free = interior(rough)
    settled = smooth_quality(rough, free, iterations=4)
    assert smooth_quality(rough, free, iterations=20).quality().min() == settled.quality().min()
    m, lows = settled, [settled.quality().min()]
    for _ in range(5):
        q = m.quality()
        worst = np.zeros(m.n_points, dtype=bool)
        worst[m.tets[q < q.min() + 0.1].ravel()] = True
        m = smooth_quality(m, worst & free, iterations=4, power=8.0)
        lows.append(m.quality().min())
    assert np.all(np.diff(lows) >= 0)
    assert lows[-1] > lows[0] + 0.02
    assert m.quality().mean() == pytest.approx(settled.quality().mean(), abs=1e-3)


def test_a_leashed_projector_keeps_its_vertices_near_their_anchors_on_the_target():
    # Onto the unit sphere; anchors on it, images asked for up to a radian away.
    def onto_sphere(p, vertices):
        return p / np.linalg.norm(p, axis=1, keepdims=True)

    onto_sphere.by_vertex = True
    rng = np.random.default_rng(3)
    anchor = rng.normal(size=(200, 3))
    anchor /= np.linalg.norm(anchor, axis=1, keepdims=True)
    wanted = anchor + rng.uniform(0.0, 1.0, (200, 1)) * rng.normal(size=(200, 3))
    ids = np.arange(200)
    reach = 0.1
    out = Leashed(onto_sphere, anchor, reach)(wanted, ids)
    free = onto_sphere(wanted, ids)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    step = np.linalg.norm(out - anchor, axis=1)
    near = np.linalg.norm(free - anchor, axis=1) <= reach
    assert 0 < near.sum() < 200
    np.testing.assert_array_equal(out[near], free[near])  # within reach: the plain image
    # Beyond it: drawn back to about the reach at most (less where the image is far round the
    # sphere and the line to it dives inside), and still towards the image.
    assert (step[~near] <= 1.01 * reach).all()
    assert (step[~near] >= 0.5 * reach).mean() > 0.8
    closer = np.linalg.norm(out - free, axis=1) < np.linalg.norm(anchor - free, axis=1)
    assert closer[~near].all()
