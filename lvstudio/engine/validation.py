"""The thesis's validation case (chapter 4): the unit ball deformed into an ellipsoid.

The target is the ellipsoid with semi-axes 0.7, 0.8, 0.6 (volume 4/3 pi 0.336 = 1.4074),
triangulated finely enough that its own discretisation error (~1e-4 of its size) is far below
the floors the fit is checked against; the template is the unit ball, left where it is
(placement ``none``), as in the thesis. Distances to the *analytic* ellipsoid are computed by
the exact closest-point root solve, so the report can say how close the mesh is to the true
surface, not only to its triangulation.
"""

from __future__ import annotations

import numpy as np

from .surface import WALL, Surface
from .target import Target

#: The thesis's ellipsoid.
SEMI_AXES = (0.7, 0.8, 0.6)
VOLUME = 4.0 / 3.0 * np.pi * 0.7 * 0.8 * 0.6


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: ``(points (n, 3), faces (k, 3))``, ``k = 20 * 4^level``, outward."""
    t = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(level):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        edges, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[edges].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(v) + inv.reshape(3, -1).T  # midpoints of edges (01, 12, 20) of each face
        a, b, c = f.T
        f = np.concatenate(
            [
                np.stack(s, 1)
                for s in (
                    (a, m[:, 0], m[:, 2]),
                    (b, m[:, 1], m[:, 0]),
                    (c, m[:, 2], m[:, 1]),
                    (m[:, 0], m[:, 1], m[:, 2]),
                )
            ]
        )
        v = np.concatenate([v, mid])
    return v, f


def ellipsoid_target(level: int = 6, semi_axes=SEMI_AXES) -> Target:
    """The triangulated ellipsoid (``20 * 4^level`` faces, all wall) as a fit target."""
    v, f = icosphere(level)
    surface = Surface(
        v * np.asarray(semi_axes),
        f,
        face_tags=np.full(len(f), WALL),
        path=f"ellipsoid{tuple(semi_axes)}",
    )
    return Target(surface, {WALL: "wall"}, selection="")


def distance_to_ellipsoid(x: np.ndarray, semi_axes=SEMI_AXES, iterations: int = 60):
    """(q,) float64: exact distance of points ``x (q, 3)`` to the analytic ellipsoid.

    The closest point ``p = x_i a_i^2 / (a_i^2 + t)`` solves ``sum (a_i x_i / (a_i^2 + t))^2 = 1``
    for the Lagrange multiplier ``t``, a monotone function on the bracket that contains the
    root; bisection to machine precision (vectorised) is robust for points inside and outside.
    """
    a2 = np.asarray(semi_axes, float) ** 2
    x = np.asarray(x, float)

    def phi(t):
        return (((np.sqrt(a2) * x) / (a2 + t[:, None])) ** 2).sum(axis=1) - 1.0

    r = np.linalg.norm(x, axis=1)
    lo = np.full(len(x), -a2.min() * (1 - 1e-15))
    hi = np.maximum(r * np.sqrt(a2.max()), a2.max())
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        pos = phi(mid) > 0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
    t = 0.5 * (lo + hi)
    p = x * a2 / (a2 + t[:, None])
    return np.linalg.norm(x - p, axis=1)
