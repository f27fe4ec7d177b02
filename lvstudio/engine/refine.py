"""Uniform red refinement of tetrahedral meshes, and refined balls for templates.

Every cell is split at its edge midpoints into four corner cells (the parent scaled by 1/2
about each vertex) and four cells around one diagonal of the inner octahedron. Taking the
shortest of the three diagonals keeps the quality of repeated refinements bounded away from
zero (Zhang 1995; Ong 1994), where a fixed choice can degrade.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .optimize import smooth_quality, untangle
from .tetmesh import _EDGES, TetMesh, signed_volumes, unique_rows


@dataclass(frozen=True, eq=False)
class Refinement:
    """A refined mesh and how it descends from the coarse one.

    Attributes
    ----------
    mesh : the fine mesh; its first ``n_coarse`` vertices are the coarse vertices, in order.
    edge_parents : (n_new, 2) int64, the coarse edge whose midpoint is fine vertex
        ``n_coarse + i``.
    parent_cell : (8 m,) int64, the coarse cell each fine cell lies in.
    """

    mesh: TetMesh
    edge_parents: np.ndarray
    parent_cell: np.ndarray

    @property
    def n_coarse(self) -> int:
        return self.mesh.n_points - len(self.edge_parents)


def _children() -> np.ndarray:
    """(3, 8, 4) local node indices of the children for each choice of inner diagonal.

    Nodes 0..3 are the parent's vertices, 4..9 the midpoints of its edges in ``_EDGES`` order.
    Orientations are fixed once on the reference cell; an affine map keeps them.
    """
    ref = np.vstack([np.zeros(3), np.eye(3)])
    nodes = np.vstack([ref, 0.5 * (ref[_EDGES[:, 0]] + ref[_EDGES[:, 1]])])
    corners = [[0, 4, 5, 6], [4, 1, 7, 8], [5, 7, 2, 9], [6, 8, 9, 3]]
    opposite = {4: 9, 5: 8, 6: 7, 7: 6, 8: 5, 9: 4}  # midpoints of opposite edges
    out = []
    for p in (4, 5, 6):
        q = opposite[p]
        a, b = (m for m in range(4, 10) if m not in (p, q) and m < opposite[m])
        ring = [a, b, opposite[a], opposite[b]]  # the equator around the diagonal p-q
        inner = [[p, q, ring[i], ring[(i + 1) % 4]] for i in range(4)]
        kids = np.array(corners + inner)
        flip = signed_volumes(nodes, kids) < 0
        kids[flip] = kids[flip][:, [1, 0, 2, 3]]
        out.append(kids)
    return np.array(out)


_CHILDREN = _children()
_DIAGONALS = np.array([[4, 9], [5, 8], [6, 7]])


def refine_uniform(mesh: TetMesh) -> Refinement:
    """Split every cell of ``mesh`` into eight (red refinement).

    The fine mesh has ``n + e`` vertices (``e`` the number of edges) and ``8 m`` cells; cell
    ``8 k + j`` is child ``j`` of coarse cell ``k``. Children of a positively oriented cell are
    positively oriented, the total volume is unchanged and the mesh stays conforming.
    """
    tets = mesh.tets
    n = mesh.n_points
    local = tets[:, _EDGES]  # (m, 6, 2)
    lo, hi = local.min(axis=2).ravel(), local.max(axis=2).ravel()
    edges, inverse = unique_rows(np.stack([lo, hi], axis=1), return_inverse=True)
    nodes = np.concatenate([tets, n + inverse.reshape(-1, 6)], axis=1)  # (m, 10)
    points = np.vstack([mesh.points, 0.5 * (mesh.points[edges[:, 0]] + mesh.points[edges[:, 1]])])
    d = points[nodes[:, _DIAGONALS[:, 0]]] - points[nodes[:, _DIAGONALS[:, 1]]]
    choice = np.argmin(np.einsum("kdi,kdi->kd", d, d), axis=1)
    children = np.take_along_axis(nodes[:, None, :], _CHILDREN[choice].reshape(-1, 1, 32), 2)
    fine = TetMesh(points, children.reshape(-1, 4))
    return Refinement(fine, edges, np.repeat(np.arange(len(tets)), 8))


def prolong(ref: Refinement, values: np.ndarray) -> np.ndarray:
    """P1 interpolation of coarse vertex ``values (n_coarse[, c])`` onto the fine vertices."""
    values = np.asarray(values)
    e = ref.edge_parents
    return np.concatenate([values, 0.5 * (values[e[:, 0]] + values[e[:, 1]])])


def refine_ball(
    mesh: TetMesh, center=(0.0, 0.0, 0.0), radius: float = 1.0, iterations: int = 5
) -> TetMesh:
    """Refine a tetrahedral ball uniformly, keeping its boundary on the sphere.

    The boundary vertices are put on the sphere radially (the new ones, midpoints of boundary
    edges, lie inside it), any cell that this inverts is untangled, and the quality is then
    optimised with the boundary vertices sliding on the sphere.

    Parameters
    ----------
    mesh : a ball meshed with positively oriented cells.
    center : (3,) float64, the sphere's centre.
    radius : the sphere's radius, in the mesh's units.
    iterations : quality-optimisation sweeps.

    Returns
    -------
    The refined mesh: ``8 m`` cells, boundary vertices on the sphere to rounding.
    """
    center = np.asarray(center, dtype=np.float64)

    def onto_sphere(p: np.ndarray) -> np.ndarray:
        r = p - center
        return center + radius * r / np.linalg.norm(r, axis=1, keepdims=True)

    fine = refine_uniform(mesh).mesh
    points = fine.points.copy()
    bnd = fine.boundary_vertices()
    points[bnd] = onto_sphere(points[bnd])
    fine = fine.with_points(points)
    free = np.ones(fine.n_points, dtype=bool)
    if np.any(fine.quality() <= 0):
        fine = untangle(fine, free, project=onto_sphere)
    return smooth_quality(fine, free, iterations=iterations, project=onto_sphere)
