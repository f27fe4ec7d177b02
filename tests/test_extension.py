"""The quality-weighted extension of boundary motion into the interior."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lvstudio.engine.extension import (
    Extension,
    extend_in_increments,
    quality_weights,
)
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import mean_ratio


def min_quality(points: np.ndarray, tets: np.ndarray) -> float:
    return float(mean_ratio(points, tets).min())


#: The extension solves to a relative residual of 1e-6; displacements are that accurate.
ACCURACY = 1e-5

ROT = Rotation.from_euler("xyz", [25, -40, 60], degrees=True).as_matrix()
SHIFT = np.array([0.3, -0.7, 1.1])


@pytest.fixture(scope="module")
def ball():
    mesh = load_template("3.8k")
    return mesh, mesh.boundary_vertices()


@pytest.fixture(scope="module")
def jittered():
    """A 6^3-cube Kuhn mesh with its interior vertices jittered (seeded): cells of varying
    quality, so that the weights 1/Q^p vary from cell to cell."""
    mesh = BoxGrid(np.zeros(3), 1.0 / 6, (6, 6, 6)).mesh
    bv = mesh.boundary_vertices()
    inner = np.setdiff1d(np.arange(mesh.n_points), bv)
    x = mesh.points.copy()
    x[inner] += np.random.default_rng(7).uniform(-0.02, 0.02, (len(inner), 3))
    mesh = mesh.with_points(x)
    assert min_quality(mesh.points, mesh.tets) > 0
    return mesh, bv


def dimple(p: np.ndarray, depth: float) -> np.ndarray:
    """Push the ball's top in by ``depth`` of its height, smoothly around the pole."""
    q = p.copy()
    bump = np.exp(-(p[:, 0] ** 2 + p[:, 1] ** 2) / 0.25) * (p[:, 2] > 0)
    q[:, 2] -= depth * bump * p[:, 2]
    return q


def test_weights_are_one_over_quality_to_the_p(ball):
    mesh, _ = ball
    q = mean_ratio(mesh.points, mesh.tets)
    np.testing.assert_array_equal(quality_weights(mesh.points, mesh.tets, 0), 1.0)
    np.testing.assert_allclose(quality_weights(mesh.points, mesh.tets, 2), q**-2.0)
    # Inverted cells get a finite weight, so the system stays well posed.
    flipped = mesh.tets.copy()
    flipped[0, [0, 1]] = flipped[0, [1, 0]]
    w = quality_weights(mesh.points, flipped, 2)
    assert np.isfinite(w).all()
    assert w[0] == w.max()


@pytest.mark.parametrize("model", ["harmonic", "elastic"])
@pytest.mark.parametrize("p", [0.0, 2.0])
def test_zero_boundary_motion_moves_nothing(jittered, model, p):
    mesh, bv = jittered
    d = Extension(mesh.tets, bv, p=p, model=model).solve(mesh.points, np.zeros((len(bv), 3)))
    assert d.shape == mesh.points.shape
    assert np.abs(d).max() == 0.0


@pytest.mark.parametrize("model", ["harmonic", "elastic"])
def test_rigid_motion_is_reproduced_in_the_interior(jittered, model):
    """With uniform weights (p = 0) the extension of an affine boundary motion is that affine
    motion: constant gradient, hence constant flux/stress, which P1 balances exactly. (With
    p > 0 only translations are: a rotation's constant gradient is not balanced by varying
    weights.)"""
    mesh, bv = jittered
    x = mesh.points
    motion = x @ ROT.T + SHIFT - x
    d = Extension(mesh.tets, bv, p=0.0, model=model).solve(x, motion[bv])
    np.testing.assert_array_equal(d[bv], motion[bv])
    assert np.abs(d - motion).max() <= ACCURACY * np.abs(motion).max()
    assert min_quality(x + d, mesh.tets) == pytest.approx(min_quality(x, mesh.tets), rel=ACCURACY)


@pytest.mark.parametrize("model", ["harmonic", "elastic"])
def test_translation_is_reproduced_whatever_the_weights(jittered, model):
    mesh, bv = jittered
    w = quality_weights(mesh.points, mesh.tets, 2.0)
    assert w.max() > 1.5 * w.min()
    d = Extension(mesh.tets, bv, p=2.0, model=model).solve(
        mesh.points, np.tile(SHIFT, (len(bv), 1))
    )
    assert np.abs(d - SHIFT).max() <= ACCURACY * np.abs(SHIFT).max()


def test_a_reused_solver_gives_the_same_answer(ball):
    mesh, bv = ball
    ext = Extension(mesh.tets, bv, p=2.0)
    target = dimple(mesh.points[bv], 0.3) - mesh.points[bv]
    first = ext.solve(mesh.points, target)
    again = ext.solve(mesh.points, target)  # hierarchy and initial guess reused
    assert np.abs(first - again).max() <= ACCURACY * np.abs(target).max()


def test_increments_keep_every_cell_valid_where_one_solve_folds(ball):
    mesh, bv = ball
    x = mesh.points
    target = dimple(x[bv], 0.8)
    one_solve = x + Extension(mesh.tets, bv, p=2.0).solve(x, target - x[bv])
    assert min_quality(one_solve, mesh.tets) <= 0  # the motion is large enough to fold ...
    moved, info = extend_in_increments(x, mesh.tets, bv, target, increments=1, p=2.0)
    assert min_quality(moved, mesh.tets) > 0  # ... and the split increments do not
    assert info["split"] > 0
    assert info["increments"] > 1
    np.testing.assert_allclose(moved[bv], target, rtol=0, atol=1e-12)


def test_increments_reach_an_affine_target_exactly(jittered):
    mesh, bv = jittered
    x = mesh.points
    target = x[bv] @ (1.3 * ROT).T + SHIFT
    moved, info = extend_in_increments(x, mesh.tets, bv, target, increments=3, p=0.0)
    assert info == {"increments": 3, "split": 0, "folded": False}
    expected = x @ (1.3 * ROT).T + SHIFT
    assert np.abs(moved - expected).max() <= 3 * ACCURACY * np.abs(expected - x).max()


def test_after_a_fold_of_the_boundary_s_own_making_the_rest_goes_in_one_step(jittered):
    # A lone cell with all four vertices prescribed, turned inside out two thirds along the
    # path: no increment can keep it valid, as where the boundary map turns a facet over.
    # The increments before it are split down to the smallest; after it, "split" crawls on
    # at the smallest step (each folds the lone cell again), "rest" takes one more step.
    mesh, bv = jittered
    n = mesh.n_points
    lone = np.array([[2.0, 0, 0], [3, 0, 0], [2, 1, 0], [2, 0, 1]])
    x = np.vstack([mesh.points, lone])
    tets = np.vstack([mesh.tets, n + np.arange(4)[None]])
    fixed = np.r_[bv, n + np.arange(4)]
    flipped = lone.copy()
    flipped[3, 2] = -0.5
    target = np.vstack([x[bv] @ (1.3 * ROT).T + SHIFT, flipped])
    expected = mesh.points @ (1.3 * ROT).T + SHIFT
    taken = {}
    for after_fold in ("rest", "split"):
        moved, info = extend_in_increments(
            x, tets, fixed, target, increments=4, p=0.0, after_fold=after_fold
        )
        assert info["folded"]
        taken[after_fold] = info["increments"]
        np.testing.assert_allclose(moved[fixed], target, rtol=0, atol=1e-12)
        assert min_quality(moved[:n], mesh.tets) > 0
        assert np.abs(moved[:n] - expected).max() <= 3 * ACCURACY * np.abs(expected - x[:n]).max()
    assert taken["rest"] <= 8 < 20 <= taken["split"], taken


@pytest.mark.parametrize("model", ["harmonic", "elastic"])
def test_the_extension_is_linear_in_the_boundary_motion(jittered, model):
    # What lets a split increment scale its displacement instead of solving again.
    mesh, bv = jittered
    x = mesh.points
    d = dimple(x[bv], 0.3) - x[bv]
    ext = Extension(mesh.tets, bv, p=2.0, model=model)
    full = ext.solve(x, d, reuse=False)
    part = ext.solve(x, 0.375 * d, reuse=False)
    assert np.abs(part - 0.375 * full).max() <= ACCURACY * np.abs(d).max()
