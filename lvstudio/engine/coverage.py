"""Keeping the target covered while quality optimisation slides boundary vertices.

The report's target-to-mesh Hausdorff distance samples the target at its *probes*: its
vertices and face centres. The boundary map places the mesh to cover them; the optimiser then
slides boundary vertices for their cells' sake alone, and near a sharp feature (the 20-degree
lip of the 160-degree cap) it carried them off it: the largest gap grew 0.64 -> 0.96 % of L
(with 50 relaxation passes everywhere instead of a band's, 0.64 -> 1.23 % while the minimum
quality rose 0.02 -> 0.21).

:class:`KeepsCover` makes every sliding move answer for the probes it could uncover. Each probe
is given the boundary facet nearest to it when the guard is made; a move of one of that
facet's corners is admitted only if the probe stays within its limit of the facet (its gap
then, or an allowance if that is larger). The distance to that one facet bounds the distance
to the whole boundary from above, so the bound holds however far the other vertices go, as
long as each of their moves was admitted too.
"""

from __future__ import annotations

import numpy as np

from ._arrays import ramp
from .distance import SurfaceDistance, closest_point_on_triangles
from .optimize import Projector, project_points
from .surface import Surface


def probes(surface: Surface) -> np.ndarray:
    """(n + k, 3) the points at which the target's coverage is measured: its vertices, then
    its face centres."""
    return np.concatenate([surface.points, surface.triangles.mean(axis=1)])


class KeepsCover:
    """A ``by_vertex`` projector (``project``'s images) that also says which moves keep the
    target covered (:meth:`admits`).

    Parameters
    ----------
    project : where sliding vertices go (a projector onto the target's regions).
    points : (n, 3) float64, the mesh's points now.
    facets : (b, 3) int, its boundary facets.
    probe : (p, 3) float64, the target's probes (:func:`probes`).
    allowance : a probe's gap may grow up to this (length units) where it is smaller now.
    """

    by_vertex = True

    def __init__(
        self,
        project: Projector,
        points: np.ndarray,
        facets: np.ndarray,
        probe: np.ndarray,
        allowance: float,
    ):
        self.project = project
        near = SurfaceDistance(Surface(points, facets)).query(probe)
        corners = facets[near.face]  # (p, 3)
        # One (vertex, probe, corner) row per corner of every probe's facet, by vertex.
        vertex = corners.ravel()
        order = np.argsort(vertex, kind="stable")
        self._probe = np.repeat(np.arange(len(probe)), 3)[order]
        self._slot = np.tile(np.arange(3), len(probe))[order]
        self._starts = np.searchsorted(vertex[order], np.arange(len(points) + 1))
        self._points = probe
        self._corners = corners
        self._limit2 = np.maximum(near.distance, allowance) ** 2

    def __call__(self, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        return project_points(self.project, points, vertices)

    def admits(self, vertices: np.ndarray, to: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(k,) bool: whether ``vertices (k,)`` may move to ``to (k, 3)``, the other corners of
        their probes' facets at ``points (n, 3)`` (no two of ``vertices`` share a facet)."""
        lo, hi = self._starts[vertices], self._starts[vertices + 1]
        count = hi - lo
        if not count.any():
            return np.ones(len(vertices), bool)
        owner = np.repeat(np.arange(len(vertices)), count)
        rows = np.repeat(lo, count) + ramp(count)
        p = self._probe[rows]
        tri = np.take(points, self._corners[p], axis=0)
        tri[np.arange(len(rows)), self._slot[rows]] = to[owner]
        _, d2 = closest_point_on_triangles(np.take(self._points, p, axis=0), tri)
        return np.bincount(owner[d2 > self._limit2[p]], minlength=len(vertices)) == 0
