"""The edge map: peak, width, normalisation, and a gradient that points at the target."""

from __future__ import annotations

import numpy as np
import pytest

from lvstudio.engine.edgemap import edge_map
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.fem import P1Basis, gradient_p0
from lvstudio.engine.grid import BoxGrid


@pytest.mark.parametrize("sigma", [0.05, 1.0, 250.0])
def test_peak_and_half_width(sigma):
    assert edge_map(np.zeros(1), sigma)[0] == 1.0
    assert edge_map(np.zeros(1), sigma, normalise=False)[0] == pytest.approx(
        1 / (sigma * np.sqrt(2 * np.pi))
    )
    half = sigma * np.sqrt(2 * np.log(2))  # half width at half maximum
    np.testing.assert_allclose(edge_map(np.array([half, -half]), sigma), 0.5, rtol=1e-14)
    g = np.linspace(0, 5 * sigma, 1001)
    assert np.all(np.diff(edge_map(g, sigma)) < 0)


def test_thesis_normalisation_is_a_density_across_the_surface():
    # exp(-g^2 / 2 sigma^2) / (sigma sqrt(2 pi)) integrates to 1 along a line through it.
    sigma = 0.3
    g = np.linspace(-10 * sigma, 10 * sigma, 20001)
    f = edge_map(g, sigma, normalise=False)
    assert np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(g)) == pytest.approx(1.0, rel=1e-10)
    np.testing.assert_allclose(f * sigma * np.sqrt(2 * np.pi), edge_map(g, sigma), rtol=1e-14)


def test_gradient_points_at_the_zero_set():
    grid = BoxGrid(np.full(3, -2.0), 0.125, (32, 32, 32))
    mesh = grid.mesh
    r = np.linalg.norm(mesh.points, axis=1)
    sigma = 0.3
    f = edge_map(np.abs(r - 1.0), sigma)
    grad = gradient_p0(P1Basis.of(mesh), f)
    c = mesh.points[mesh.tets].mean(axis=1)
    rc = np.linalg.norm(c, axis=1)
    radial = np.einsum("kd,kd->k", grad, c / rc[:, None])
    rv = r[mesh.tets]
    outside = rv.min(axis=1) > 1.0  # cells entirely on one side of the sphere
    inside = (rv.max(axis=1) < 1.0) & (rc > 0.3)
    assert np.all(radial[outside] < 0)
    assert np.all(radial[inside] > 0)


@pytest.mark.parametrize("sigma", [0.0, -1.0, np.nan, np.inf])
def test_bad_sigma_is_refused(sigma):
    with pytest.raises(ParameterError, match="sigma must be positive"):
        edge_map(np.zeros(3), sigma)
