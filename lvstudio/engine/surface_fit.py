"""Bidirectional fitting of the template's boundary surface to the target.

A closest-point snap puts every template vertex *on* the target but need not *cover* it: a part
of the target that no template vertex is nearest to -- the outflow tract of a real LV, the apex
of an elongated end-systolic frame -- stays uncovered, and the target-to-mesh Hausdorff distance
is large there. So before the snap, the boundary surface ``x (nb, 3)`` minimises

    sum_b a_b |x_b - P(x_b)|^2          each vertex towards its closest target point,
  + sum_t a_t |Q_t(x) - p_t|^2          each target point towards its closest mesh point,
  + lam h^2 sum_b a_b |(L (x - x_prev))_b|^2 / h^4   a smooth update (umbrella Laplacian L),

with the correspondences ``P`` and ``Q_t(x) = sum_i beta_ti x_{f_t i}`` (barycentric on the
mesh triangle nearest to target point ``p_t``) frozen per iteration: a sparse SPD solve of size
``nb`` per iteration, the non-rigid ICP of registration with a membrane regulariser. Areas ``a``
weight both data terms alike, so neither direction dominates; ``lam`` is dimensionless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .distance import SurfaceDistance
from .surface import Surface, barycentric


@dataclass(frozen=True)
class SurfaceFitInfo:
    iterations: int
    #: max distance target -> boundary surface (sampled at target vertices) per iteration
    coverage: list[float]
    #: max distance boundary vertices -> target per iteration
    deviation: list[float]


def vertex_areas(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) a third of the area of the triangles around each vertex."""
    t = x[faces]
    a = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    return np.bincount(faces.ravel(), np.repeat(a / 3.0, 3), minlength=len(x))


def fit_boundary(
    x0: np.ndarray,
    faces: np.ndarray,
    umbrella: sp.csr_matrix,
    target: Surface,
    dist: SurfaceDistance,
    *,
    iterations: int = 15,
    smoothness: float = 1.0,
    tol: float = 1e-3,
) -> tuple[np.ndarray, SurfaceFitInfo]:
    """Fit the boundary surface ``(x0 (nb, 3), faces (b, 3))`` to ``target`` both ways.

    ``umbrella`` is the boundary's row-normalised adjacency (``BoundaryTopology.umbrella``);
    iteration stops when the largest update is below ``tol`` mean edge lengths.
    """
    nb = len(x0)
    x = x0.copy()
    lap = umbrella - sp.identity(nb, format="csr")
    p_t = target.points
    a_t = vertex_areas(target.points, target.faces)
    coverage, deviation = [], []
    for _ in range(iterations):
        a_b = vertex_areas(x, faces)
        h2 = float(a_b.mean()) * 4.0  # ~ (mean edge)^2
        near = dist.query(x)
        mesh = SurfaceDistance(Surface(x, faces))
        back = mesh.query(p_t)
        bary = barycentric(back.closest, x[faces[back.face]])
        rows = np.repeat(np.arange(len(p_t)), 3)
        B = sp.csr_matrix((bary.ravel(), (rows, faces[back.face].ravel())), shape=(len(p_t), nb))
        coverage.append(float(back.distance.max()))
        deviation.append(float(near.distance.max()))
        W = sp.diags(a_b)
        R = smoothness * (lap.T @ sp.diags(a_b / h2) @ lap)
        A = (W + B.T @ sp.diags(a_t) @ B + R).tocsc()
        rhs = W @ near.closest + B.T @ (a_t[:, None] * p_t) + R @ x
        new = spla.splu(A).solve(rhs)
        step = float(np.linalg.norm(new - x, axis=1).max())
        x = new
        if step < tol * np.sqrt(h2):
            break
    return x, SurfaceFitInfo(len(coverage), coverage, deviation)
