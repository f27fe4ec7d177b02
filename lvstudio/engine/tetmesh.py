"""Tetrahedral meshes: geometry of P1 cells, boundary facets, and element quality.

All functions are vectorised over cells. Shapes follow one layout: ``points (n, 3) float64``,
``tets (m, 4) int64``; a cell is positively oriented when ``det[x1-x0, x2-x0, x3-x0] > 0``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ._arrays import as_cells, as_points, frozen
from .tolerances import TOL


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A tetrahedral mesh.

    Attributes
    ----------
    points : (n, 3) float64
        Vertex coordinates, in the units of the geometry (file units for patient meshes).
    tets : (m, 4) int64
        Vertex indices of each cell.
    """

    points: np.ndarray
    tets: np.ndarray
    #: What depends on the connectivity only (the boundary), computed once and shared by
    #: every :meth:`with_points` copy: a fit asks for it on every stage's mesh.
    _topology: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        pts = as_points(self.points)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "tets", as_cells(self.tets, len(pts), 4, "tets"))

    def with_points(self, points: np.ndarray) -> TetMesh:
        """The same connectivity at new coordinates ``points (n, 3)``."""
        out = replace(self, points=points)
        object.__setattr__(out, "_topology", self._topology)
        return out

    def used(self) -> np.ndarray:
        """(n,) bool: the vertices that some cell uses (an edge contraction leaves the vertex
        it merged away in none)."""
        used = np.zeros(self.n_points, dtype=bool)
        used[self.tets.ravel()] = True
        return used

    def compacted(self) -> TetMesh:
        """Without the vertices that no cell uses, the others renumbered in their order;
        ``self`` if every vertex is used."""
        used = self.used()
        if used.all():
            return self
        index = np.cumsum(used) - 1
        return TetMesh(self.points[used], index[self.tets])

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_tets(self) -> int:
        return len(self.tets)

    @property
    def edge_matrices(self) -> np.ndarray:
        """(m, 3, 3) float64: columns ``x1-x0, x2-x0, x3-x0`` of every cell."""
        x = self.points[self.tets]
        return np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))

    @property
    def signed_volumes(self) -> np.ndarray:
        """(m,) float64: signed cell volumes (negative for inverted cells)."""
        return signed_volumes(self.points, self.tets)

    @property
    def volume(self) -> float:
        """Total volume, the sum of the signed cell volumes."""
        return float(self.signed_volumes.sum())

    @property
    def edges(self) -> np.ndarray:
        """(e, 2) int64: unique edges, each sorted, in lexicographic order."""
        return unique_edges(self.tets)

    def topology(self, key: str, compute: Callable[[np.ndarray], Any]) -> Any:
        """``compute(tets)``, computed once per connectivity under ``key`` (and shared with
        every :meth:`with_points` copy); ``compute`` must not depend on the points."""
        if key not in self._topology:
            self._topology[key] = compute(self.tets)
        return self._topology[key]

    def boundary_facets(self) -> np.ndarray:
        """(b, 3) int64 (read-only): the faces that belong to one cell only, ordered so that
        their normal (right-hand rule) points out of that cell."""
        return self.topology("facets", boundary_facets)

    def boundary_vertices(self) -> np.ndarray:
        """(nb,) int64 (read-only): sorted indices of the vertices on the boundary."""
        return self.topology("vertices", lambda _: frozen(np.unique(self.boundary_facets())))

    def quality(self) -> np.ndarray:
        """(m,) float64: signed mean-ratio quality, see :func:`mean_ratio`."""
        return mean_ratio(self.points, self.tets)

    def min_dihedral_degrees(self) -> float:
        """Smallest dihedral angle over all cells, in degrees."""
        return float(np.degrees(dihedral_angles(self.points, self.tets).min()))


def signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m,) float64: signed volumes of the cells ``tets (m, 4)`` over ``points (n, 3)``."""
    return _corners_and_det(points, tets)[1] / 6.0


def _corners_and_det(points: np.ndarray, tets: np.ndarray):
    """The corners ``(x0, x1, x2, x3)``, each ``(3, m)``, and ``det [x1-x0, x2-x0, x3-x0]``
    ``(m,)`` (six times the signed volume). Every gather is one coordinate of one corner, so
    all the arithmetic runs on contiguous (m,) rows (~3x faster than on ``(m, 3)`` rows)."""
    pt = np.ascontiguousarray(points.T)
    # np.take, not pt[:, idx]: the same gather, ~3x faster (numpy's fancy indexing takes a
    # general path when a slice comes with the index array).
    x = tuple(np.take(pt, tets[:, k], axis=1) for k in range(4))
    a, b, c = x[1] - x[0], x[2] - x[0], x[3] - x[0]
    det = (
        a[0] * (b[1] * c[2] - b[2] * c[1])
        + a[1] * (b[2] * c[0] - b[0] * c[2])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
    )
    return x, det


def all_valid(points: np.ndarray, tets: np.ndarray) -> bool:
    """Whether no cell is inverted or degenerate (``mean_ratio(points, tets) > 0`` everywhere)."""
    return bool(_valid(_corners_and_det(points, tets)[1]).all())


def _valid(det: np.ndarray) -> np.ndarray:
    """(m,) bool: cells whose ``det (m,)`` is positive beyond round-off (:data:`TOL.inverted`
    of the mean ``|det|``), the one test of validity."""
    return det > TOL.inverted * (np.abs(det).mean() if len(det) else 0.0)


def barycentric_gradients(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the four P1 basis functions of every cell.

    Returns
    -------
    grads : (m, 4, 3) float64
        ``grads[k, i]`` is the (constant) gradient of the barycentric coordinate of vertex ``i``
        in cell ``k``, in inverse length units.
    volumes : (m,) float64
        Signed cell volumes.
    """
    # Component-major gathers keep every operation on contiguous (m,) rows (~1.5x faster).
    X = np.take(np.ascontiguousarray(points.T), tets, axis=1)  # (3, m, 4)
    a, b, c = (X[:, :, k] - X[:, :, 0] for k in (1, 2, 3))
    bc, ca, ab = _cross(b, c), _cross(c, a), _cross(a, b)
    det = (a * bc).sum(axis=0)
    # The rows of inv([a b c]) are (b x c, c x a, a x b) / det.
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
    grads = np.zeros((len(det), 4, 3))
    for k, row in enumerate((bc, ca, ab), start=1):
        grads[:, k] = (row * inv).T
    grads[:, 0] = -(grads[:, 1] + grads[:, 2] + grads[:, 3])
    return grads, det / 6.0


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross product of component-major ``(3, m)`` vectors."""
    return np.stack(
        [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
    )


def mean_ratio(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed mean-ratio quality of every cell.

    ``mu = 3 |det J|^(2/3) / ||J||_F^2`` with ``J`` the map from the unit equilateral tetrahedron
    onto the cell (Unicorn's ``MeshQuality``; the thesis's eq. 2.7 prints its reciprocal).
    ``mu`` is 1 for an equilateral cell, tends to 0 as the cell degenerates and is scale-free.

    Returns
    -------
    (m,) float64
        ``mu`` for positively oriented cells; ``-mu`` for inverted ones and ``0`` for degenerate
        ones, so ``q <= 0`` counts the invalid cells.
    """
    # With the unit equilateral reference, mu = 12 (3 V)^(2/3) / (sum of the squared edge
    # lengths): no 3x3 products per cell.
    (x0, x1, x2, x3), det = _corners_and_det(points, tets)
    length2 = sum(_norm2(u - v) for u, v in itertools.combinations((x0, x1, x2, x3), 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = 12.0 * np.cbrt(0.5 * np.abs(det)) ** 2 / length2
    mu = np.where(length2 > 0, mu, 0.0)
    return np.where(_valid(det), mu, np.where(det < 0, -mu, 0.0))


def _norm2(u: np.ndarray) -> np.ndarray:
    """Squared lengths of component-major ``(3, m)`` vectors."""
    return u[0] * u[0] + u[1] * u[1] + u[2] * u[2]


def dihedral_angles(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m, 6) float64: the six interior dihedral angles of every cell, in radians.

    The gradient of barycentric coordinate ``i`` is the inward normal of the face opposite
    vertex ``i``, scaled; the dihedral angle at the edge shared by faces ``i`` and ``j`` is
    ``pi - angle(grad_i, grad_j)``.
    """
    g, _ = barycentric_gradients(points, tets)
    n = g / np.linalg.norm(g, axis=2, keepdims=True)
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    cos = np.stack([-np.einsum("ij,ij->i", n[:, i], n[:, j]) for i, j in pairs], axis=1)
    return np.arccos(np.clip(cos, -1.0, 1.0))


# Local faces opposite vertex 0..3, ordered so that the right-hand normal points away from the
# opposite vertex for a positively oriented cell.
_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def all_faces(tets: np.ndarray) -> np.ndarray:
    """(4m, 3) int64: the four outward-ordered faces of every cell, cell by cell."""
    return tets[:, _FACES].reshape(-1, 3)


def boundary_facets(tets: np.ndarray) -> np.ndarray:
    """(b, 3) int64: faces of exactly one cell, outward for positively oriented cells."""
    faces = all_faces(tets)
    return frozen(faces[single_faces(faces)])


def single_faces(faces: np.ndarray) -> np.ndarray:
    """(b,) int64, ascending: the rows of ``faces`` (:func:`all_faces`) that no other row
    repeats, in any vertex order; row ``i`` is a face of cell ``i // 4``."""
    _, inverse, counts = unique_rows(
        np.sort(faces, axis=1), return_inverse=True, return_counts=True
    )
    return np.flatnonzero(counts[inverse.ravel()] == 1)


def cell_rings(tets: np.ndarray, cells: np.ndarray, rings: int, n_points: int) -> np.ndarray:
    """(n_points,) bool: the vertices of the cells where ``cells (m,)`` holds (ring 1), and of
    every cell that shares a vertex with ring ``k``'s (ring ``k + 1``), up to ring ``rings``;
    so every vertex within ``rings - 1`` edges of those cells' vertices."""
    near = np.zeros(n_points, dtype=bool)
    near[tets[cells].ravel()] = True
    for _ in range(rings - 1):
        near[tets[near[tets].any(axis=1)].ravel()] = True
    return near


def unique_edges(tets: np.ndarray) -> np.ndarray:
    """(e, 2) int64: the sorted unique edges of ``tets (m, 4)``."""
    e = tets[:, _EDGES].reshape(-1, 2)
    return unique_rows(np.stack([e.min(axis=1), e.max(axis=1)], axis=1))


def unique_rows(
    rows: np.ndarray,
    return_index: bool = False,
    return_inverse: bool = False,
    return_counts: bool = False,
):
    """``np.unique(rows, axis=0, ...)`` for ``rows (k, w)`` of non-negative integers.

    Same results in the same order, many times faster: each row is packed into one int64 key
    (its digits in base ``rows.max() + 1``) whenever that cannot overflow, and the keys are
    sorted directly (``np.unique`` with ``axis=0`` sorts the rows as structured records).
    """
    rows = np.asarray(rows, dtype=np.int64)
    flags = (return_index, return_inverse, return_counts)
    base = int(rows.max()) + 1 if rows.size else 1
    if base ** rows.shape[1] >= 2**63:
        return np.unique(
            rows,
            axis=0,
            return_index=return_index,
            return_inverse=return_inverse,
            return_counts=return_counts,
        )
    key = np.zeros(len(rows), dtype=np.int64)
    for j in range(rows.shape[1]):
        key = key * base + rows[:, j]
    # A stable sort makes the index of each key its first occurrence, as np.unique's is; it is
    # also the faster one on mesh keys, which come partly sorted (2.3M entries: 0.13 vs 0.25 s).
    order = np.argsort(key, kind="stable") if any(flags) else None
    sk = key[order] if order is not None else np.sort(key)
    first = np.r_[True, sk[1:] != sk[:-1]] if len(sk) else np.zeros(0, dtype=bool)
    keys = sk[first]
    digits = np.zeros((len(keys), rows.shape[1]), dtype=np.int64)
    for j in range(rows.shape[1] - 1, -1, -1):
        keys, digits[:, j] = np.divmod(keys, base)
    if order is None:
        return digits
    out = [digits]
    if return_index:
        out.append(order[first])
    if return_inverse:
        inverse = np.zeros(len(rows), dtype=np.int64)
        inverse[order] = np.cumsum(first) - 1
        out.append(inverse)
    if return_counts:
        out.append(np.diff(np.r_[np.flatnonzero(first), len(sk)]))
    return tuple(out)


def cell_diameters(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m,) float64: the longest edge of every cell, the local mesh size ``h``."""
    x = points[tets]
    d = x[:, _EDGES[:, 0]] - x[:, _EDGES[:, 1]]
    return np.sqrt(np.einsum("kij,kij->ki", d, d).max(axis=1))
