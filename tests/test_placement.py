"""Placement: exact solid moments, the length scale, and the map onto the inertia ellipsoid."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.placement import (
    apply_map,
    mesh_moments,
    placing_map,
    solid_moments,
)
from lvstudio.engine.surface import Surface
from lvstudio.engine.templates import load_template
from lvstudio.engine.validation import distance_to_ellipsoid, icosphere

SEMI = np.array([0.6, 0.8, 0.7])  # deliberately not sorted
CENTRE = np.array([1.0, -2.0, 0.5])
ROT = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()


def ellipsoid_surface(level: int) -> Surface:
    """The ellipsoid ``SEMI`` rotated by ``ROT`` about the origin and centred at ``CENTRE``."""
    v, f = icosphere(level)
    return Surface((v * SEMI) @ ROT.T + CENTRE, f)


@pytest.fixture(scope="module")
def ball():
    return load_template("3.8k")


def test_ellipsoid_moments_converge_at_second_order():
    exact_volume = 4.0 / 3.0 * np.pi * SEMI.prod()
    exact_axes = np.sort(SEMI)[::-1]
    vol_err, axis_err = [], []
    for level in (2, 3, 4, 5):
        m = solid_moments(ellipsoid_surface(level))
        semi, directions = m.axes
        vol_err.append(abs(m.volume - exact_volume) / exact_volume)
        axis_err.append(np.abs(semi - exact_axes).max() / exact_axes.max())
        # The icosphere is centrally symmetric: the centroid is exact at every level.
        np.testing.assert_allclose(m.centroid, CENTRE, rtol=0, atol=1e-12)
        # Principal directions: the rotated coordinate axes, longest first (y, z, x).
        np.testing.assert_allclose(
            np.abs(directions.T @ ROT), np.eye(3)[[1, 2, 0]], rtol=0, atol=1e-6
        )
        assert np.linalg.det(directions) == pytest.approx(1.0)
    # Each level halves the edge length: an inscribed polyhedron's error drops 4x.
    assert all(r > 3.5 for r in np.divide(vol_err[:-1], vol_err[1:]))
    assert all(r > 3.5 for r in np.divide(axis_err[:-1], axis_err[1:]))
    m = solid_moments(ellipsoid_surface(5))
    assert m.length_scale == pytest.approx((6 * m.volume / np.pi) ** (1 / 3))
    # Covariance of a solid ellipsoid: R diag(a^2 / 5) R^T.
    np.testing.assert_allclose(m.covariance, ROT @ np.diag(SEMI**2 / 5) @ ROT.T, atol=1e-3)


def test_tetrahedron_moments_are_exact():
    v = np.array([[0.1, 0.0, 0.2], [1.3, 0.1, 0.0], [0.2, 0.9, 0.1], [0.3, 0.2, 1.1]])
    # Outward faces of the positively oriented tet (0, 1, 2, 3).
    faces = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    m = solid_moments(Surface(v, faces))
    volume = np.linalg.det((v[1:] - v[0]).T) / 6.0
    g = v.mean(axis=0)
    d = v - g
    assert m.volume == pytest.approx(volume, rel=1e-13)
    np.testing.assert_allclose(m.centroid, g, atol=1e-14)
    np.testing.assert_allclose(m.covariance, d.T @ d / 20.0, atol=1e-14)


def test_cube_mesh_moments_are_exact():
    cube = BoxGrid(np.array([2.0, 0.0, -1.0]), 0.25, (4, 8, 12)).mesh  # 1 x 2 x 3 box
    m = mesh_moments(cube)
    assert m.volume == pytest.approx(6.0, rel=1e-13)
    np.testing.assert_allclose(m.centroid, [2.5, 1.0, 0.5], atol=1e-13)
    np.testing.assert_allclose(m.covariance, np.diag([1.0, 4.0, 9.0]) / 12.0, atol=1e-13)


def test_mesh_moments_equal_the_moments_of_its_boundary(ball):
    mesh = ball.with_points(apply_map(ball.points, 1.7 * ROT, CENTRE))
    inside = mesh_moments(mesh)
    boundary = solid_moments(Surface(mesh.points, mesh.boundary_facets()))
    assert inside.volume == pytest.approx(boundary.volume, rel=1e-12)
    np.testing.assert_allclose(inside.centroid, boundary.centroid, atol=1e-12)
    np.testing.assert_allclose(inside.covariance, boundary.covariance, atol=1e-12)
    assert inside.length_scale == pytest.approx(2 * 1.7, rel=0.01)  # a ball of radius 1.7


def test_placing_map_puts_the_inertia_ellipsoid_on_the_targets(ball):
    template = mesh_moments(ball)
    target = solid_moments(ellipsoid_surface(5))
    A, b = placing_map(template, target, "inertia")
    assert np.linalg.det(A) > 0  # a placement never mirrors the template
    placed = ball.with_points(apply_map(ball.points, A, b))
    pm = mesh_moments(placed)
    np.testing.assert_allclose(pm.centroid, target.centroid, atol=1e-12)
    np.testing.assert_allclose(pm.covariance, target.covariance, atol=1e-12)

    # The placed ball's boundary lies on the target's inertia ellipsoid as closely as the
    # ball's boundary lies on its own, times the map's largest stretch (an analytic bound).
    bv = ball.boundary_vertices()
    t_semi, t_dir = template.axes
    own = distance_to_ellipsoid((ball.points[bv] - template.centroid) @ t_dir, t_semi)
    semi, directions = target.axes
    placed_d = distance_to_ellipsoid((placed.points[bv] - target.centroid) @ directions, semi)
    assert placed_d.max() <= np.linalg.norm(A, 2) * own.max() * (1 + 1e-9)
    # ... and so on the analytic ellipsoid, up to discretisation: a small part of an edge.
    facets = placed.boundary_facets()
    edge = np.linalg.norm(placed.points[facets] - placed.points[np.roll(facets, 1, 1)], axis=2)
    analytic = distance_to_ellipsoid((placed.points[bv] - CENTRE) @ ROT, SEMI)
    assert analytic.max() < 0.05 * edge.mean()


def test_scale_and_identity_placements(ball):
    template = mesh_moments(ball)
    target = solid_moments(ellipsoid_surface(4))
    A, b = placing_map(template, target, "inertia", scale=1.5)
    pm = mesh_moments(ball.with_points(apply_map(ball.points, A, b)))
    np.testing.assert_allclose(pm.centroid, target.centroid, atol=1e-12)
    np.testing.assert_allclose(pm.covariance, 2.25 * target.covariance, atol=1e-12)
    A, b = placing_map(template, target, "none", scale=2.0)
    np.testing.assert_array_equal(A, 2.0 * np.eye(3))
    np.testing.assert_array_equal(b, np.zeros(3))
    with pytest.raises(ValueError, match="'landmarks'"):
        placing_map(template, target, "landmarks")


def test_axes_are_a_deterministic_right_handed_frame():
    m = solid_moments(ellipsoid_surface(3))
    semi, directions = m.axes
    assert (np.diff(semi) <= 0).all()
    np.testing.assert_allclose(directions.T @ directions, np.eye(3), atol=1e-12)
    assert np.linalg.det(directions) == pytest.approx(1.0)
    again = solid_moments(ellipsoid_surface(3)).axes[1]
    np.testing.assert_array_equal(directions, again)


def test_placing_map_follows_a_rotated_target(ball, ct_target):
    template = mesh_moments(ball)
    surf = ct_target.surface
    R = Rotation.from_euler("xyz", [30, -50, 70], degrees=True).as_matrix()
    t = np.array([0.3, -0.2, 0.5])
    A, b = placing_map(template, ct_target.moments, "inertia")
    moved = solid_moments(surf.replace(points=surf.points @ R.T + t))
    A2, b2 = placing_map(template, moved, "inertia")
    np.testing.assert_allclose(A2, R @ A, atol=1e-9)
    np.testing.assert_allclose(b2, R @ b + t, atol=1e-9)
