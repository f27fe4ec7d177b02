"""The thesis's validation case: the icosphere, the ellipsoid target and the exact distance to
the analytic ellipsoid that the issue-3 floors are measured with."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lvstudio.engine.surface import WALL, Surface
from lvstudio.engine.topology import surface_report
from lvstudio.engine.validation import (
    SEMI_AXES,
    VOLUME,
    distance_to_ellipsoid,
    ellipsoid_target,
    icosphere,
)


def ellipsoid_normals(p: np.ndarray, semi) -> np.ndarray:
    """Unit outward normals of the ellipsoid at its points ``p``."""
    n = p / np.asarray(semi, float) ** 2
    return n / np.linalg.norm(n, axis=1, keepdims=True)


@pytest.mark.parametrize("level", [0, 1, 3])
def test_icosphere_is_a_closed_outward_unit_sphere(level):
    v, f = icosphere(level)
    assert len(f) == 20 * 4**level
    assert len(v) == 10 * 4**level + 2  # Euler: V - E + F = 2 with E = 3F/2
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-15)
    surf = Surface(v, f)
    assert surface_report(surf).watertight
    assert 0 < surf.signed_volume < 4 / 3 * np.pi


def test_ellipsoid_target_converges_to_the_thesis_volume():
    assert pytest.approx(1.4074, abs=5e-5) == VOLUME
    errors = []
    for level in (3, 4, 5):
        t = ellipsoid_target(level)
        assert t.markers == {WALL: "wall"}
        assert (t.surface.face_tags == WALL).all()
        np.testing.assert_allclose(distance_to_ellipsoid(t.surface.points), 0.0, atol=1e-12)
        errors.append(abs(t.volume - VOLUME) / VOLUME)
    assert errors[0] / errors[1] > 3.5
    assert errors[1] / errors[2] > 3.5


def test_distance_along_axes_and_normals_is_exact():
    a = np.asarray(SEMI_AXES)
    for axis in range(3):
        e = np.eye(3)[axis]
        # Outside the tip, and inside it by less than the smallest radius of curvature there.
        for delta in (0.3, 1e-3, -1e-3, -0.1):
            got = distance_to_ellipsoid(((a[axis] + delta) * e)[None])[0]
            assert got == pytest.approx(abs(delta), rel=1e-10)
    # A point pushed off the surface along the normal is that far from it.
    v, _ = icosphere(2)
    q = v * a
    n = ellipsoid_normals(q, a)
    for delta in (1e-3, -1e-3, 1e-6):
        np.testing.assert_allclose(distance_to_ellipsoid(q + delta * n), abs(delta), rtol=1e-8)


def test_distance_to_a_sphere_is_radial():
    x = np.random.default_rng(1).normal(size=(500, 3))
    r = np.linalg.norm(x, axis=1)
    np.testing.assert_allclose(distance_to_ellipsoid(x, (1.0, 1.0, 1.0)), np.abs(r - 1), atol=1e-12)


def test_distance_agrees_with_a_dense_sampling():
    v, f = icosphere(6)
    samples = v * np.asarray(SEMI_AXES)
    spacing = np.linalg.norm(samples[f[:, 0]] - samples[f[:, 1]], axis=1).max()
    x = np.random.default_rng(2).uniform(-1.2, 1.2, size=(1000, 3))
    exact = distance_to_ellipsoid(x)
    sampled, _ = cKDTree(samples).query(x)
    assert (sampled >= exact - 1e-12).all()  # no sample is closer than the closest point
    assert (sampled <= exact + spacing).all()
