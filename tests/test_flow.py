"""The GVF flow: the boundary driven by a force field, the interior carried, no cell inverted."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.events import run_to_end
from lvstudio.engine.flow import BoundaryTopology, gvf_flow
from lvstudio.engine.params import FlowParams
from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import mean_ratio

R0 = 0.7  # the target sphere's radius; the template is the unit ball
SIGMA = 0.2  # 0.1 L for the unit ball's L = 2


@pytest.fixture(scope="module")
def ball():
    return load_template("3.8k")


def towards_sphere(x: np.ndarray) -> np.ndarray:
    """What the normalised edge map's GVF is near a sphere: ``-(g / sigma^2) n``."""
    r = np.linalg.norm(x, axis=1, keepdims=True)
    return -(r - R0) / SIGMA**2 * x / r


def sphere_distance(x: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(x, axis=1) - R0)


def flow(mesh, force, params=None, fit=sphere_distance):
    steps = []
    outcome = run_to_end(gvf_flow(mesh, force, params or FlowParams(), SIGMA, fit), steps.append)
    return steps, outcome


def test_boundary_topology_of_the_ball(ball):
    bnd = BoundaryTopology.of(ball)
    xb = ball.points[bnd.vertices]
    np.testing.assert_array_equal(bnd.vertices, ball.boundary_vertices())
    np.testing.assert_array_equal(bnd.vertices[bnd.local], bnd.facets)
    n = bnd.normals(xb)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", n, xb) > 0.9).all()  # outward, nearly radial on a ball
    # The boundary encloses exactly the mesh's volume.
    assert bnd.enclosed_volume(xb) == pytest.approx(ball.volume, rel=1e-12)
    np.testing.assert_allclose(np.asarray(bnd.umbrella.sum(axis=1)).ravel(), 1.0)
    assert bnd.area(xb) == pytest.approx(4 * np.pi, rel=0.02)


def test_zero_force_stops_at_once(ball):
    steps, outcome = flow(ball, np.zeros_like)
    assert steps == []
    assert outcome.steps == 0
    assert outcome.reason == "no force on the boundary"
    np.testing.assert_array_equal(outcome.points, ball.points)


def test_force_towards_a_sphere_fits_it_without_inverting(ball):
    bnd = BoundaryTopology.of(ball)
    start = sphere_distance(ball.points[bnd.vertices]).mean()
    steps, outcome = flow(ball, towards_sphere)
    assert steps
    assert [s.step for s in steps] == list(range(1, outcome.steps + 1))
    for s in steps:
        assert s.quality.min() > 0  # no accepted step inverts a cell
        assert 0 < s.tau <= 0.5 * SIGMA**2  # never more than half the gap-closing step
        np.testing.assert_array_equal(s.quality, mean_ratio(s.points, ball.tets))
    assert mean_ratio(outcome.points, ball.tets).min() > 0
    final = sphere_distance(outcome.points[bnd.vertices])
    assert final.mean() < 0.01 * start
    assert steps[-1].fit_mean == pytest.approx(final.mean())
    assert steps[-1].volume == pytest.approx(4 / 3 * np.pi * R0**3, rel=0.02)
    assert outcome.reason in (
        "converged: boundary moves below move_tol",
        "relative volume change below volume_tol",
    )
    assert [row["step"] for row in outcome.history] == [s.step for s in steps]


def test_a_force_that_only_worsens_the_fit_keeps_the_start(ball):
    params = FlowParams(stagnation=3)
    steps, outcome = flow(ball, lambda x: -towards_sphere(x), params)
    assert len(steps) == params.stagnation == outcome.steps
    assert "stagnated" in outcome.reason
    np.testing.assert_array_equal(outcome.points, ball.points)  # the best fit was the start


def test_step_limit(ball):
    steps, outcome = flow(ball, towards_sphere, FlowParams(max_steps=2))
    assert (len(steps), outcome.steps, outcome.reason) == (2, 2, "step limit")
