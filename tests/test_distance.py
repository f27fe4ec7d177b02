"""Exact point-to-surface distance: optimality of the triangle kernel, agreement with brute force
on every kind of point, the O(h^2) gap between a triangulated and an analytic ellipsoid, signs."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.optimize import brentq

from lvstudio.engine.distance import SurfaceDistance, closest_point_on_triangles
from lvstudio.engine.errors import InputError
from lvstudio.engine.surface import Surface

AXES = np.array([0.7, 0.8, 0.6])


def ellipsoid(subdivisions: int, axes=AXES) -> Surface:
    """An icosphere scaled onto the ellipsoid: every vertex lies on the analytic surface."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return Surface(m.vertices * axes, m.faces)


def brute_force(surface: Surface, x: np.ndarray) -> np.ndarray:
    """(q,) distance from every point to every triangle, minimised: the reference."""
    tri = surface.triangles
    out = np.zeros(len(x))
    for i, p in enumerate(x):
        _, d2 = closest_point_on_triangles(np.broadcast_to(p, (len(tri), 3)), tri)
        out[i] = np.sqrt(d2.min())
    return out


def analytic_ellipsoid_distance(p: np.ndarray, axes=AXES) -> float:
    """Distance from ``p`` to the ellipsoid: the closest point is ``a^2 p / (a^2 + t)`` with
    ``t`` the root of ``sum (a p / (a^2 + t))^2 = 1``, monotone on ``t > -min a^2``."""
    a2 = axes**2

    def f(t):
        return np.sum((axes * p / (a2 + t)) ** 2) - 1.0

    lo = -a2.min() * (1 - 1e-12)
    t = brentq(f, lo, np.linalg.norm(p) * axes.max() + 1.0, xtol=1e-15, rtol=1e-15)
    return float(np.linalg.norm(p - a2 * p / (a2 + t)))


def mixed_points(surface: Surface, rng: np.random.Generator, n: int) -> np.ndarray:
    """Near, inside, far and very far points, vertices and edge midpoints."""
    near = rng.uniform(-1.2, 1.2, (n, 3))
    far = rng.normal(size=(n // 4, 3)) * 30.0
    very_far = rng.normal(size=(4, 3)) * 1e4
    verts = surface.points[rng.choice(surface.n_points, 20, replace=False)]
    f = surface.faces[rng.choice(surface.n_faces, 20, replace=False)]
    mids = 0.5 * (surface.points[f[:, 0]] + surface.points[f[:, 1]])
    return np.concatenate([near, far, very_far, verts, mids])


def test_closest_point_is_optimal_for_random_triangles():
    # c is the closest point of a convex set iff c is in it and (p - c).(v - c) <= 0 for its
    # corners v: an exact certificate, independent of how c was found.
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(5000, 3, 3))
    p = rng.normal(size=(5000, 3)) * 2.0
    c, d2 = closest_point_on_triangles(p, tri)
    np.testing.assert_allclose(d2, ((p - c) ** 2).sum(axis=1), rtol=1e-12)
    kkt = np.einsum("qd,qkd->qk", p - c, tri - c[:, None])
    assert kkt.max() < 1e-10
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    G = np.stack([e1, e2], axis=2)
    rhs = np.einsum("qdi,qd->qi", G, c - tri[:, 0])[..., None]
    uv = np.linalg.solve(np.einsum("qdi,qdj->qij", G, G), rhs)[..., 0]
    assert uv.min() >= -1e-9
    assert uv.sum(axis=1).max() <= 1 + 1e-9
    np.testing.assert_allclose(np.einsum("qdi,qi->qd", G, uv) + tri[:, 0], c, atol=1e-9)


def segment_distance(p, a, b):
    t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - a - t * (b - a))


@pytest.mark.parametrize(
    "corners",
    [
        [[0, 0, 0], [2, 0, 0], [1, 0, 0]],  # collinear, third corner in the middle
        [[0, 0, 0], [2, 0, 0], [3, 0, 0]],  # collinear, third corner outside
        [[1, 1, 1], [1, 1, 1], [3, 2, 1]],  # two coincident corners
        [[1, 1, 1], [1, 1, 1], [1, 1, 1]],  # a point
    ],
)
def test_degenerate_triangles_are_their_longest_segment(corners):
    tri = np.array(corners, dtype=float)
    span = max(((tri[i], tri[j]) for i in range(3) for j in range(3)), key=lambda s: np.ptp(s))
    rng = np.random.default_rng(2)
    p = rng.normal(size=(200, 3)) * 3
    c, d2 = closest_point_on_triangles(p, np.broadcast_to(tri, (200, 3, 3)))
    ref = np.array([segment_distance(q, *span) for q in p])
    np.testing.assert_allclose(np.sqrt(d2), ref, atol=1e-12)
    assert np.all(np.isfinite(c))


def test_exact_against_brute_force_on_every_kind_of_point():
    s = ellipsoid(3)
    x = mixed_points(s, np.random.default_rng(3), 300)
    r = SurfaceDistance(s).query(x)
    ref = brute_force(s, x)
    scale = np.maximum(1.0, np.linalg.norm(x, axis=1))
    assert np.max(np.abs(r.distance - ref) / scale) < 1e-13
    # The reported point is on the reported face, at the reported distance.
    c, d2 = closest_point_on_triangles(x, s.triangles[r.face])
    np.testing.assert_allclose(c, r.closest, atol=1e-12 * scale.max())
    np.testing.assert_allclose(np.sqrt(d2), r.distance, rtol=1e-12, atol=1e-15)
    assert np.all(r.distance[-40:] < 1e-14)  # the vertices and edge midpoints themselves


def test_agrees_with_analytic_sphere_up_to_the_facet_gap():
    m = trimesh.creation.icosphere(subdivisions=4)
    s = Surface(m.vertices, m.faces)
    x = np.random.default_rng(4).uniform(-2, 2, (2000, 3))
    d = SurfaceDistance(s).query(x).distance
    # The facets lie between the sphere and the sphere of their smallest inradius-from-centre.
    inner = np.abs(np.einsum("kd,kd->k", s.face_normals, s.triangles[:, 0])).min()
    err = d - np.abs(np.linalg.norm(x, axis=1) - 1.0)
    assert np.all(np.abs(err) <= (1 - inner) + 1e-12)


def test_gap_to_the_analytic_ellipsoid_falls_like_h_squared():
    rng = np.random.default_rng(5)
    u = rng.normal(size=(60, 3))
    on = u / np.linalg.norm(u / AXES, axis=1, keepdims=True)  # points on the ellipsoid
    x = on * rng.uniform(0.85, 1.15, (60, 1))
    exact = np.array([analytic_ellipsoid_distance(p) for p in x])
    gaps, sizes = [], []
    for k in (2, 3, 4):
        s = ellipsoid(k)
        r = SurfaceDistance(s).query(x)
        np.testing.assert_allclose(r.distance, brute_force(s, x), rtol=1e-12, atol=1e-14)
        gaps.append(np.abs(r.distance - exact).max())
        e = s.points[s.faces[:, [0, 1]]]
        sizes.append(np.linalg.norm(e[:, 0] - e[:, 1], axis=1).max())
    order = np.log(gaps[0] / gaps[-1]) / np.log(sizes[0] / sizes[-1])
    assert gaps[0] > gaps[1] > gaps[2]
    assert 1.8 < order < 2.2, (gaps, sizes, order)


def test_an_oversized_triangle_beside_a_fine_patch_stays_exact():
    # A finely triangulated square plus one huge triangle (a valve cap's fan, say).
    n = 20
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1)
    pts = np.concatenate([ij.reshape(-1, 2) / n, np.zeros(((n + 1) ** 2, 1))], axis=1)
    v = (ij[:-1, :-1, 0] * (n + 1) + ij[:-1, :-1, 1]).ravel()
    small = np.concatenate(
        [np.stack([v, v + n + 1, v + 1], 1), np.stack([v + 1, v + n + 1, v + n + 2], 1)]
    )
    big = np.array([[-2, -2, 0.5], [3, -2, 0.5], [0.5, 4, 0.5]])
    s = Surface(
        np.concatenate([pts, big]),
        np.concatenate([small, [[len(pts), len(pts) + 1, len(pts) + 2]]]),
    )
    x = np.random.default_rng(6).uniform(-3, 4, (300, 3))
    r = SurfaceDistance(s).query(x)
    np.testing.assert_allclose(r.distance, brute_force(s, x), rtol=1e-12, atol=1e-14)
    assert np.all((r.face == s.n_faces - 1) == np.isclose(r.closest[:, 2], 0.5))


def test_degenerate_faces_in_a_surface_are_measured_as_their_segments():
    # A sphere plus a zero-area sliver (three collinear corners) and a face that repeats a
    # corner, both far from the sphere: the nearest point on either is on its long segment.
    e = ellipsoid(2)
    line = np.array([[3.0, 0.0, 0.0], [4.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    k = e.n_points
    s = Surface(
        np.concatenate([e.points, line, [[3.0, 2.0, 0.0], [5.0, 2.0, 0.0]]]),
        np.concatenate([e.faces, [[k, k + 1, k + 2], [k + 3, k + 4, k + 4]]]),
    )
    x = np.array([[4.5, 0.3, 0.4], [6.0, 0.0, 0.0], [4.0, 2.0, 1.0], [2.5, 2.5, 0.0]])
    r = SurfaceDistance(s).query(x)
    np.testing.assert_allclose(r.distance, brute_force(s, x), rtol=1e-12)
    np.testing.assert_allclose(r.closest, [[4.5, 0, 0], [5, 0, 0], [4, 2, 0], [3, 2, 0]])
    assert r.face.tolist() == [s.n_faces - 2, s.n_faces - 2, s.n_faces - 1, s.n_faces - 1]


def test_a_point_gets_the_same_answer_alone_or_in_a_batch():
    # Points queried a few at a time and all together, including vertices and edge midpoints,
    # where several faces are nearest: the same face, distance and point either way.
    e = ellipsoid(3)
    big = np.array([[-2.0, -2, 1.5], [3, -2, 1.5], [0.5, 4, 1.5]])
    s = Surface(
        np.concatenate([e.points, big]), np.concatenate([e.faces, [e.n_points + np.arange(3)]])
    )
    x = np.concatenate([mixed_points(s, np.random.default_rng(9), 300), s.points[::3]])
    sd = SurfaceDistance(s)
    batch = sd.query(x)
    few = [sd.query(x[i : i + 5]) for i in range(0, len(x), 5)]
    np.testing.assert_array_equal(np.concatenate([r.face for r in few]), batch.face)
    np.testing.assert_array_equal(np.concatenate([r.distance for r in few]), batch.distance)
    np.testing.assert_array_equal(np.concatenate([r.closest for r in few]), batch.closest)
    np.testing.assert_allclose(batch.distance, brute_force(s, x), rtol=1e-12, atol=1e-14)


def winding_number(surface: Surface, x: np.ndarray) -> np.ndarray:
    """(q,) generalised winding number (Van Oosterom & Strackee solid angles): 1 inside a
    closed outward-oriented surface, 0 outside; an independent inside test."""
    a, b, c = (surface.triangles[None, :, i] - x[:, None] for i in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
    num = np.einsum("qkd,qkd->qk", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("qkd,qkd->qk", a, b) * lc
        + np.einsum("qkd,qkd->qk", b, c) * la
        + np.einsum("qkd,qkd->qk", c, a) * lb
    )
    return np.arctan2(num, den).sum(axis=1) / (2 * np.pi)


@pytest.mark.parametrize("flip", [False, True])
def test_signed_distance_is_negative_inside(flip):
    s = ellipsoid(3)
    rng = np.random.default_rng(8)
    verts = s.points[rng.choice(s.n_points, 60)]
    mids = s.points[s.faces[:60, :2]].mean(axis=1)
    # Points right next to vertices and edges, where the pseudo-normal matters, and anywhere.
    x = np.concatenate(
        [rng.uniform(-1.2, 1.2, (300, 3)), verts * 1.001, verts * 0.999, mids * 1.001, mids * 0.999]
    )
    inside = winding_number(s, x) > 0.5
    if flip:  # inward-facing triangles: the sign must not depend on the orientation
        s = Surface(s.points, s.faces[:, ::-1])
    r = SurfaceDistance(s).query(x, signed=True)
    np.testing.assert_array_equal(r.distance < 0, inside)
    np.testing.assert_allclose(np.abs(r.distance), SurfaceDistance(s).query(x).distance)


def test_normals_are_the_face_s_inside_faces_and_one_pseudo_normal_on_edges():
    cube = trimesh.creation.box()  # unit cube centred at 0, outward faces split in two
    s = Surface(cube.vertices, cube.faces)
    d = SurfaceDistance(s)
    # Off the middle of the +x face: the face normal.
    np.testing.assert_allclose(d.normals(np.array([[0.7, 0.1, 0.2]])), [[1.0, 0.0, 0.0]])
    # Equally near the +x and +y faces (their edge is the nearest point): the edge's
    # pseudo-normal, the same at both scales, however round-off breaks the tie.
    x = np.array([[0.6, 0.6, 0.1]])
    edge = np.array([[1.0, 1.0, 0.0]]) / np.sqrt(2.0)
    np.testing.assert_allclose(d.normals(x), edge, atol=1e-12)
    big = SurfaceDistance(Surface(1000.0 * cube.vertices, cube.faces))
    np.testing.assert_allclose(big.normals(1000.0 * x), edge, atol=1e-12)
    # Off a corner: the angle-weighted vertex normal, along the diagonal.
    c = d.normals(np.array([[0.7, 0.7, 0.7]]))
    np.testing.assert_allclose(c, np.ones((1, 3)) / np.sqrt(3.0), atol=1e-12)


def test_signed_distance_needs_a_closed_surface():
    s = ellipsoid(2)
    open_surface = Surface(s.points, s.faces[1:], path="lv.off")
    with pytest.raises(InputError, match=r"lv\.off: .*closed surface.*3 edges"):
        SurfaceDistance(open_surface).query(np.zeros((1, 3)), signed=True)


def test_empty_surface_is_refused():
    with pytest.raises(InputError, match="no faces"):
        SurfaceDistance(Surface(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)))
