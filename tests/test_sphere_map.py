"""Spherical embeddings: untangling, point location, area equalisation, induced embeddings."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.sphere_map import (
    SphereLocator,
    adjacency,
    equalise_areas,
    induced_embedding,
    map_to_target,
    orientation,
    spherical_areas,
    unit,
    untangle_on_sphere,
)
from lvstudio.engine.validation import icosphere


@pytest.fixture(scope="module")
def sphere():
    return icosphere(3)  # 642 vertices, 1280 outward triangles


def perturbed(v: np.ndarray, n: int = 20, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """``v`` with ``n`` vertices thrown about on the sphere (seeded), and their indices."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(v), n, replace=False)
    s = v.copy()
    s[idx] = unit(s[idx] + rng.normal(0.0, 0.3, (n, 3)))
    return s, idx


def energy(s, faces, wanted) -> float:
    """The symmetric area distortion, 1 when the areas are exactly the wanted ones."""
    a = spherical_areas(s, faces)
    A = wanted / wanted.sum() * a.sum()
    return float((a + A * A / a).sum() / (2 * a.sum()))


def test_icosphere_embedding_is_valid(sphere):
    v, f = sphere
    assert (orientation(v, f) > 0).all()
    assert (spherical_areas(v, f) > 0).all()
    np.testing.assert_allclose(np.asarray(adjacency(f, len(v)).sum(axis=1)).ravel(), 1.0)


def test_untangle_repairs_a_perturbed_embedding(sphere):
    v, f = sphere
    s, _ = perturbed(v)
    assert (orientation(s, f) <= 0).sum() > 0
    fixed, left = untangle_on_sphere(s, f)
    assert left == 0
    assert (orientation(fixed, f) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(fixed, axis=1), 1.0, atol=1e-15)
    np.testing.assert_array_equal(untangle_on_sphere(v, f)[0], v)  # nothing to repair


def test_untangle_leaves_fixed_vertices_alone(sphere):
    v, f = sphere
    s, idx = perturbed(v)
    near = np.zeros(len(v), bool)
    near[idx] = True
    ring = adjacency(f, len(v)).astype(bool)
    for _ in range(3):
        near |= np.asarray(ring @ near).astype(bool)
    out, left = untangle_on_sphere(s, f, fixed=~near)
    assert left == 0
    np.testing.assert_array_equal(out[~near], s[~near])


def test_locator_finds_the_containing_triangle(sphere):
    v, f = sphere
    u = unit(np.random.default_rng(5).normal(size=(2000, 3)))
    u = np.concatenate([u, v[:50]])  # vertices lie on several triangles' corners
    face, bary = SphereLocator(v, f).locate(u)
    assert (face >= 0).all()
    assert (bary >= 0).all()
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    # The barycentric point of the chord triangle lies on the ray through u.
    np.testing.assert_allclose(unit(np.einsum("qi,qid->qd", bary, v[f[face]])), u, atol=1e-12)
    # ... and u is inside the spherical triangle: on the inner side of its three edges' planes.
    a, b, c = (v[f[face, k]] for k in range(3))
    for p, q in ((a, b), (b, c), (c, a)):
        assert (np.einsum("ij,ij->i", np.cross(p, q), u) >= -1e-12).all()


def test_map_to_target_combines_the_target_corners(sphere):
    v, f = sphere
    target = v * np.array([0.7, 0.8, 0.6]) + 1.0
    u = unit(np.random.default_rng(6).normal(size=(300, 3)))
    x, face, bary = map_to_target(u, SphereLocator(v, f), target)
    np.testing.assert_allclose(x, np.einsum("qi,qid->qd", bary, target[f[face]]))
    np.testing.assert_allclose(map_to_target(v, SphereLocator(v, f), target)[0], target)


def test_equalise_areas_reduces_distortion_and_never_flips(sphere):
    v, f = sphere
    wanted = spherical_areas(v, f)
    squeezed = unit(v + np.array([0.0, 0.0, 0.6]))  # crowded at the north pole
    before = energy(squeezed, f, wanted)
    out = equalise_areas(squeezed, f, wanted, iterations=100)
    assert (spherical_areas(out, f) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
    assert energy(out, f, wanted) < 1 + 0.25 * (before - 1)

    def spread(s):
        r = spherical_areas(s, f) / wanted
        return r.max() / r.min()

    assert spread(out) < 0.5 * spread(squeezed)


def test_equalise_areas_keeps_fixed_vertices_and_a_good_embedding(sphere):
    v, f = sphere
    wanted = spherical_areas(v, f)
    np.testing.assert_array_equal(equalise_areas(v, f, wanted), v)  # already area-preserving
    squeezed = unit(v + np.array([0.0, 0.0, 0.6]))
    fixed = squeezed[:, 2] < 0
    out = equalise_areas(squeezed, f, wanted, iterations=20, fixed=fixed)
    assert np.abs(out[~fixed] - squeezed[~fixed]).max() > 1e-3  # the others did move
    # Fixed vertices are only renormalised (by an ulp) with the others.
    np.testing.assert_allclose(out[fixed], squeezed[fixed], rtol=0, atol=1e-15)


def test_induced_embedding_of_the_proxy_itself_is_the_proxy_sphere(sphere):
    v, f = sphere
    proxy = v * np.array([0.7, 0.8, 0.6])
    s = induced_embedding(proxy, proxy, v, f)
    np.testing.assert_allclose(s, v, atol=1e-12)
    # Points off the proxy take their closest point's sphere position.
    s_out = induced_embedding(1.1 * proxy, proxy, v, f)
    assert (orientation(s_out, f) > 0).mean() > 0.99


def collapsed(v: np.ndarray, f: np.ndarray, n: int = 10) -> np.ndarray:
    """``v`` with ``n`` edges collapsed (one end moved onto the other): exactly flat triangles,
    as an induced embedding makes where target vertices share a closest proxy point."""
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]]]), axis=1), axis=0)
    pick = edges[np.random.default_rng(0).choice(len(edges), n, replace=False)]
    s = v.copy()
    s[pick[:, 0]] = s[pick[:, 1]]
    return s


def rounding_noise(s: np.ndarray, seed: int) -> np.ndarray:
    return unit(s + 1e-15 * np.random.default_rng(seed).normal(size=s.shape))


def test_untangle_leaves_no_flat_triangle(sphere):
    v, f = sphere
    for seed in range(4):
        out, left = untangle_on_sphere(rounding_noise(collapsed(v, f), seed), f)
        o = orientation(out, f)
        assert left == 0
        assert (o > 1e-9 * np.abs(o).mean()).all()


def test_untangle_does_not_amplify_rounding(sphere):
    v, f = sphere
    s = collapsed(v, f)
    reference, _ = untangle_on_sphere(s, f)
    for seed in range(4):
        out, _ = untangle_on_sphere(rounding_noise(s, seed), f)
        np.testing.assert_allclose(out, reference, rtol=0, atol=1e-9)
