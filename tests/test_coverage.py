"""Keeping the target covered: quality smoothing that slides boundary vertices on a sphere,
guarded by :class:`KeepsCover`, never widens a probe's gap past its limit."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.coverage import KeepsCover, probes
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.optimize import smooth_quality
from lvstudio.engine.phantom import _fibonacci as fibonacci
from lvstudio.engine.surface import Surface
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import TetMesh


def onto_sphere(p: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    return p / np.linalg.norm(p, axis=1, keepdims=True)


onto_sphere.by_vertex = True


def gaps(mesh: TetMesh, probe: np.ndarray) -> np.ndarray:
    return SurfaceDistance(Surface(mesh.points, mesh.boundary_facets())).query(probe).distance


@pytest.fixture(scope="module")
def rough() -> TetMesh:
    """The 3.8k ball with its boundary vertices slid at random along the sphere and its
    interior jittered: poor cells at the boundary, whose vertices want to slide."""
    ball = load_template("ball-3.8k")
    rng = np.random.default_rng(1)
    p = ball.points.copy()
    b = ball.boundary_vertices()
    p[b] = onto_sphere(p[b] + rng.normal(scale=0.008, size=(len(b), 3)), b)
    inner = np.setdiff1d(np.arange(ball.n_points), b)
    p[inner] += rng.normal(scale=0.004, size=(len(inner), 3))
    m = ball.with_points(p)
    assert m.quality().min() > 0
    return m


def test_guarded_sliding_keeps_every_probe_within_its_limit(rough):
    probe = fibonacci(4000)  # the 'target' the ball's boundary covers
    before = gaps(rough, probe)
    free = np.ones(rough.n_points, dtype=bool)
    plain = smooth_quality(rough, free, iterations=4, project=onto_sphere)
    guard = KeepsCover(onto_sphere, rough.points, rough.boundary_facets(), probe, 0.0)
    kept = smooth_quality(rough, free, iterations=4, project=guard)
    # Unguarded, sliding for the cells' sake widens some gaps (the test could fail) ...
    assert (gaps(plain, probe) > before * (1 + 1e-6) + 1e-12).sum() > 10
    # ... guarded, no gap grows (the allowance is zero: each limit is the gap before) ...
    assert (gaps(kept, probe) <= before * (1 + 1e-9) + 1e-12).all()
    # ... while the boundary still slid on the sphere and the cells still improved.
    b = rough.boundary_vertices()
    np.testing.assert_allclose(np.linalg.norm(kept.points[b], axis=1), 1.0, rtol=1e-14)
    assert np.abs(kept.points[b] - rough.points[b]).max() > 1e-3
    assert kept.quality().min() >= rough.quality().min()
    assert kept.quality().mean() > rough.quality().mean() + 0.003


def test_an_allowance_lets_small_gaps_grow_up_to_it_and_no_further(rough):
    probe = fibonacci(4000)  # the 'target' the ball's boundary covers
    before = gaps(rough, probe)
    allowance = float(np.median(before))
    guard = KeepsCover(onto_sphere, rough.points, rough.boundary_facets(), probe, allowance)
    free = np.ones(rough.n_points, dtype=bool)
    kept = smooth_quality(rough, free, iterations=4, project=guard)
    after = gaps(kept, probe)
    assert (after <= np.maximum(before, allowance) * (1 + 1e-9)).all()
    assert (after > before * (1 + 1e-6) + 1e-12).any()  # some used the allowance


def test_admits_is_exact_for_one_vertex_moved():
    # One facet, one probe above its centre at height 0.1: moving a corner is admitted while
    # the probe stays within 0.15 of the facet, measured exactly.
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    facets = np.array([[0, 1, 2]])
    probe = np.array([[0.3, 0.3, 0.1]])
    guard = KeepsCover(onto_sphere, points, facets, probe, 0.15)
    to = np.array([[0.0, 0.0, 0.04], [0.0, 0.0, -0.2], [-1.0, -1.0, 0.0], [3.0, 3.0, 0.0]])
    # A small lift keeps it near (0.08), a drop tilts the facet away (0.17); moved far out in
    # its plane the facet still spans the probe (0.1), or no longer does (0.3).
    got = [bool(guard.admits(np.array([0]), to[i : i + 1], points)[0]) for i in range(4)]
    assert got == [True, False, True, False]
    # A vertex no probe's facet has is free to go anywhere.
    assert guard.admits(np.array([0, 3]), np.array([to[0], [9.0, 9, 9]]), points).all()


def test_probes_are_the_vertices_then_the_face_centres():
    s = Surface(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]), np.array([[0, 1, 2]]))
    p = probes(s)
    assert p.shape == (5, 3)
    np.testing.assert_allclose(p[4], [1 / 3, 1 / 3, 0])
