"""Point location in an unstructured tetrahedral mesh, and P1 transfer between meshes.

A KD-tree over the cell centroids proposes the ``k`` nearest cells of each query point and
their barycentric coordinates are tested all at once. A point in none of them walks from the
best candidate towards itself, cell to cell across the face opposite its most negative
coordinate; a walk that leaves the mesh (possible in a non-convex mesh) is retried with more
candidates. Points outside the mesh get the candidate cell nearest to them, with their
barycentric coordinates clamped to the cell (non-negative, renormalised) and a flag.
The structured background has its own O(1) location (:meth:`.grid.BoxGrid.locate`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .tetmesh import TetMesh, all_faces, unique_rows
from .tolerances import TOL

#: Nearest cells tested first, and for the points whose walk left the mesh.
_CANDIDATES = (8, 48)
#: A walk gives up after this many cells (cycles are possible around degenerate cells).
_WALK_STEPS = 64


class Locator:
    """Locate points in the cells of ``mesh`` (built once, queried many times).

    Parameters
    ----------
    mesh : a mesh with positively oriented, non-degenerate cells.
    """

    def __init__(self, mesh: TetMesh):
        self.mesh = mesh
        x = mesh.points[mesh.tets]
        self._tree = cKDTree(x.mean(axis=1))
        # Barycentrics of q in cell k: lambda_{1..3} = inv(E_k) (q - x0_k), lambda_0 = 1 - sum.
        self._x0 = x[:, 0]
        self._inv = np.linalg.inv(mesh.edge_matrices)
        self._neighbours = cell_neighbours(mesh.tets)

    def barycentric(self, cells: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(..., 4) barycentric coordinates of ``points (..., 3)`` w.r.t. ``cells (...)``,
        unclamped (negative outside the cell)."""
        lam = np.einsum("...ij,...j->...i", self._inv[cells], points - self._x0[cells])
        return np.concatenate([1.0 - lam.sum(axis=-1, keepdims=True), lam], axis=-1)

    def _candidates(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Of the ``k`` cells nearest to each point, the one it is least outside of, and its
        barycentrics."""
        k = min(k, self.mesh.n_tets)
        cand = self._tree.query(q, k=k)[1].reshape(len(q), k)
        b = self.barycentric(cand, q[:, None, :])
        best = np.argmax(b.min(axis=2), axis=1)
        rows = np.arange(len(q))
        return cand[rows, best], b[rows, best]

    def _walk(self, q: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Walk from ``cells`` towards ``q``; returns the cells reached and whether each walk
        ended inside a cell (``False``: it left the mesh or ran out of steps)."""
        cells = cells.copy()
        found = np.zeros(len(q), dtype=bool)
        live = np.arange(len(q))
        for _ in range(_WALK_STEPS):
            b = self.barycentric(cells[live], q[live])
            done = b.min(axis=1) >= -TOL.barycentric
            found[live[done]] = True
            step = self._neighbours[cells[live], np.argmin(b, axis=1)]
            go = ~done & (step >= 0)
            cells[live[go]] = step[go]
            live = live[go]
            if not len(live):
                break
        return cells, found

    def locate(self, points: np.ndarray, *, return_inside: bool = False):
        """The cell containing each point and the point's barycentric coordinates in it.

        Parameters
        ----------
        points : (q, 3) float64 query points.
        return_inside : also return the flag of the points found inside the mesh.

        Returns
        -------
        cells : (q,) int64, indices into ``mesh.tets``.
        bary : (q, 4) float64, coordinates w.r.t. ``mesh.tets[cells]``, summing to 1; they are
            ``>= -TOL.barycentric`` inside the mesh and clamped to ``>= 0`` outside it.
        inside : (q,) bool, only with ``return_inside``: ``False`` where the point lies outside
            every cell and ``cells`` is the nearest candidate.
        """
        q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cells, bary = self._candidates(q, _CANDIDATES[0])
        inside = bary.min(axis=1) >= -TOL.barycentric
        todo = np.flatnonzero(~inside)
        walked, found = self._walk(q[todo], cells[todo])
        cells[todo[found]] = walked[found]
        todo = todo[~found]
        if len(todo):
            c, b = self._candidates(q[todo], _CANDIDATES[1])
            hit = b.min(axis=1) >= -TOL.barycentric
            cells[todo[hit]] = c[hit]
            todo = todo[~hit]
        inside[:] = True
        inside[todo] = False
        bary = self.barycentric(cells, q)
        if len(todo):
            cells[todo], bary[todo] = self._nearest(q[todo])
        return (cells, bary, inside) if return_inside else (cells, bary)

    def _nearest(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For points outside: the candidate cell whose clamped barycentric point is closest."""
        k = min(_CANDIDATES[0], self.mesh.n_tets)
        cand = self._tree.query(q, k=k)[1].reshape(len(q), k)
        b = np.clip(self.barycentric(cand, q[:, None, :]), 0.0, None)
        b /= b.sum(axis=2, keepdims=True)
        x = np.einsum("tki,tkid->tkd", b, self.mesh.points[self.mesh.tets[cand]])
        best = np.argmin(np.linalg.norm(x - q[:, None, :], axis=2), axis=1)
        rows = np.arange(len(q))
        return cand[rows, best], b[rows, best]

    def interpolate(self, values: np.ndarray, points: np.ndarray) -> np.ndarray:
        """P1 interpolation of vertex ``values (n[, c])`` at ``points (q, 3)``."""
        cells, bary = self.locate(points)
        return np.einsum("qi,qi...->q...", bary, np.asarray(values)[self.mesh.tets[cells]])


def cell_neighbours(tets: np.ndarray) -> np.ndarray:
    """(m, 4) int64: the cell across the face opposite each local vertex, ``-1`` on the
    boundary."""
    key = np.sort(all_faces(tets), axis=1)
    _, inverse, counts = unique_rows(key, return_inverse=True, return_counts=True)
    order = np.argsort(inverse, kind="stable")  # the two sides of each face, adjacent
    out = np.full(len(key), -1, dtype=np.int64)
    pair = counts[inverse[order]] == 2
    a = order[pair][0::2]
    b = order[pair][1::2]
    out[a], out[b] = b // 4, a // 4
    return out.reshape(-1, 4)


def p1_weights(
    coarse: TetMesh, points: np.ndarray, extrapolate: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (q, 4) int64, weights (q, 4) float64)``: the vertices of the cell of
    ``coarse`` that holds each of ``points (q, 3)`` and the point's barycentric coordinates in
    it (summing to 1), so that ``sum(weights * u[vertices], 1)`` is the P1 interpolant of
    vertex values ``u`` there.

    Points outside ``coarse`` (the fine ball's boundary vertices lie on the sphere, just outside
    the coarse ball's inscribed polyhedron) take the linear extension of their nearest cell
    (``extrapolate=True``: exact for linear fields) or its clamped value (``False``).
    """
    loc = Locator(coarse)
    points = np.asarray(points, dtype=np.float64)
    cells, bary, inside = loc.locate(points, return_inside=True)
    if extrapolate:
        bary[~inside] = loc.barycentric(cells[~inside], points[~inside])
    return coarse.tets[cells], bary


def weights_matrix(vertices: np.ndarray, weights: np.ndarray, n: int) -> sp.csr_matrix:
    """``P (q, n)`` whose row ``i`` has ``weights[i]`` in the columns ``vertices[i]``
    (both ``(q, k)``)."""
    q, k = vertices.shape
    rows = np.repeat(np.arange(q), k)
    return sp.coo_matrix((weights.ravel(), (rows, vertices.ravel())), shape=(q, n)).tocsr()


def prolongation_matrix(
    coarse: TetMesh, fine_points: np.ndarray, extrapolate: bool = True
) -> sp.csr_matrix:
    """``P (q, n_coarse)`` with ``P @ u`` the P1 interpolant of coarse vertex values ``u`` at
    ``fine_points (q, 3)`` (:func:`p1_weights`). Rows sum to 1."""
    vertices, weights = p1_weights(coarse, fine_points, extrapolate)
    return weights_matrix(vertices, weights, coarse.n_points)
