"""Exact distance from points to a triangle surface.

:func:`closest_point_on_triangles` is Ericson's region-based closest point on a triangle
(*Real-Time Collision Detection*, 5.1.5), vectorised over point–triangle pairs, with a segment
fallback for degenerate triangles. :class:`SurfaceDistance` finds, for every query point, the
*exact* nearest point on a whole surface: a branch-and-bound search over a bounding-volume
hierarchy of the triangles, vectorised over all queries at once.

The hierarchy is a recursive coordinate bisection of the triangles (oversized triangles, such as
the fans of a valve cap, are first split into similar sub-triangles so that no leaf is huge).
Each node is bounded by an oriented box whose axes are the principal axes of the node's corners:
for a small, nearly flat patch one axis is its normal and the box is thin along it, so the
distance to the box is tight to second order in the patch size for a point far from the patch,
where a ball's is off by the patch radius. That keeps the search cheap for background-grid
points far from the surface, where thousands of triangles lie within one triangle size of the
nearest distance: on a 6.5k-triangle LV, ~85 box tests and ~10 exact point-triangle tests per
query. The upper bound that drives the pruning is the distance to the triangle with the nearest
centroid (a KD-tree); a node is discarded only when its lower bound exceeds it, so the answer is
exact whatever that seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .errors import InputError
from .surface import Surface
from .tolerances import TOL

#: Queries searched together: small enough that the temporaries of the vectorised search stay
#: in cache (measured: 3x faster than one pass over 100k queries), large enough to amortise the
#: per-level Python overhead.
_CHUNK = 2048
#: Queries of at most this many points search a KD-tree ball instead of the hierarchy: below
#: it the ball's smaller cost per query wins, above it the hierarchy's smaller cost per point
#: (5 points: 0.5 vs 1.3 ms; 30: about even; 500: 18 vs 3.5 ms).
_FEW = 16
#: :func:`distance_within` measures faces whose longest edge exceeds this many times the
#: median's apart, with their own reach.
_LONG_EDGE = 2.0


# Geometry below is in structure-of-arrays layout: a point set is (3, q), components first, so
# that every operation runs over contiguous rows.
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    return np.divide(num, den, out=np.zeros_like(num), where=den != 0)


def _closest(p, a, b, c):
    """Closest points of ``p (3, q)`` on the triangles ``(a, b, c)``, each ``(3, q)``.

    Returns ``closest (3, q)``, ``sqdist (q,)`` and the barycentric weights ``(3, q)`` of
    ``a, b, c`` at the closest point.
    """
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    # Ericson's Voronoi regions in his order of precedence: the first that holds wins.
    regions = [
        (d1 <= 0) & (d2 <= 0),  # vertex a
        (d3 >= 0) & (d4 <= d3),  # vertex b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
        (d6 >= 0) & (d5 <= d6),  # vertex c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ac
        (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),  # edge bc
    ]
    t_ab = _div(d1, d1 - d3)
    t_ac = _div(d2, d2 - d6)
    t_bc = _div(d4 - d3, (d4 - d3) + (d5 - d6))
    den = va + vb + vc
    v = np.select(regions, [0.0, 1.0, t_ab, 0.0, 0.0, 1.0 - t_bc], _div(vb, den))
    w = np.select(regions, [0.0, 0.0, 0.0, 1.0, t_ac, t_bc], _div(vc, den))
    # A degenerate triangle is the union of its edges; Ericson's divisions are meaningless there.
    n = _cross(ab, ac)
    scale = np.maximum(_dot(ab, ab), _dot(ac, ac))
    degenerate = _dot(n, n) <= TOL.degenerate_area * scale**2
    if degenerate.any():
        sub = (p[:, degenerate], a[:, degenerate], b[:, degenerate], c[:, degenerate])
        v[degenerate], w[degenerate] = _closest_on_edges(*sub)
    closest = a + v * ab + w * ac
    diff = p - closest
    return closest, _dot(diff, diff), np.stack([1.0 - v - w, v, w])


def _closest_on_edges(p, a, b, c) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric weights ``v, w`` (of ``b, c``) of the closest point on the three edges."""
    best = np.full(p.shape[1], np.inf)
    bary = np.zeros((3, p.shape[1]))
    corners = (a, b, c)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        e = corners[j] - corners[i]
        t = np.clip(_div(_dot(p - corners[i], e), _dot(e, e)), 0.0, 1.0)
        diff = p - corners[i] - t * e
        d2 = _dot(diff, diff)
        better = d2 < best
        best[better] = d2[better]
        bary[:, better] = 0.0
        bary[i, better] = 1 - t[better]
        bary[j, better] = t[better]
    return bary[1], bary[2]


def closest_point_on_triangles(p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest point of each point on its own triangle.

    Parameters
    ----------
    p : (q, 3) float64, points.
    tri : (q, 3, 3) float64, one triangle (three corners) per point; degenerate triangles
        (collinear or coincident corners) are handled as the union of their edges.

    Returns
    -------
    closest : (q, 3) float64, the closest point on the triangle.
    sqdist : (q,) float64, the squared distance, in squared length units.
    """
    p = np.asarray(p, dtype=np.float64).T
    tri = np.asarray(tri, dtype=np.float64).transpose(1, 2, 0)
    closest, sqdist, _ = _closest(p, tri[0], tri[1], tri[2])
    return np.ascontiguousarray(closest.T), sqdist


def distance_within(
    points: np.ndarray, faces: np.ndarray, x: np.ndarray, bound: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact distances of ``x (q, 3)`` to the triangle surface ``points (n, 3)``, ``faces
    (f, 3)``, for points known to lie within ``bound (q,)`` of it; returns ``(distance (q,),
    face (q,))``, the face where each is reached.

    Only the faces with a corner within ``bound`` plus their longest edge are measured: every
    corner of the face holding the nearest point is that close. For a few points next to a
    moving surface this costs less than refitting a :class:`SurfaceDistance`.
    """
    tri = points[faces]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    # Two reaches: one for the typical faces, one for the few long ones. A single reach of
    # the longest edge anywhere made every ball ~15x larger than it needs to be where a
    # stretched facet or two lie on the surface.
    long = longest > _LONG_EDGE * np.median(longest)
    reach = np.asarray(bound, dtype=np.float64)
    pairs = _faces_near(points, faces, ~long, x, reach + longest[~long].max(initial=0.0))
    if long.any():
        pairs = pairs + _faces_near(points, faces, long, x, reach + longest[long].max())
    pairs = pairs.tocsr()  # (q, f): the candidate faces of each point, by row
    pairs.sort_indices()
    row = np.repeat(np.arange(len(x)), np.diff(pairs.indptr))
    if (np.diff(pairs.indptr) == 0).any():
        raise ValueError("distance_within: a point is farther from the surface than its bound")
    t = tri[pairs.indices].transpose(1, 2, 0)
    _, sq, _ = _closest(np.ascontiguousarray(x[row].T), t[0], t[1], t[2])
    take = _nearest_candidates(row, pairs.indices, sq)
    return np.sqrt(sq[take]), pairs.indices[take]


def _faces_near(points, faces, which, x, reach) -> sp.csr_matrix:
    """(q, f) nonzero where face ``f`` is one of ``which (f,) bool`` and has a corner within
    ``reach (q,)`` of ``x[q]``."""
    used = np.unique(faces[which])
    near = cKDTree(points[used]).query_ball_point(x, reach)
    count = np.fromiter(map(len, near), dtype=np.int64, count=len(near))
    hit = sp.csr_matrix(
        (
            np.ones(count.sum()),
            used[np.concatenate([*near, []]).astype(np.int64)],
            np.r_[0, count.cumsum()],
        ),
        shape=(len(x), len(points)),
    )
    f = np.flatnonzero(which)
    incident = sp.csr_matrix(
        (np.ones(3 * len(f)), (faces[f].ravel(), np.repeat(f, 3))),
        shape=(len(points), len(faces)),
    )
    return hit @ incident


def _nearest_candidates(query: np.ndarray, cand: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Per query (``0..q-1``, each with a candidate), the position in the pair arrays
    ``query, cand, d2 (p,)`` of its candidate at the smallest ``d2``, ties to the lowest
    candidate (as a search in index order reports it)."""
    order = np.lexsort((cand, d2, query))
    return order[np.r_[True, query[order][1:] != query[order][:-1]]]


@dataclass(frozen=True, eq=False)
class DistanceResult:
    """Nearest points on a surface.

    Attributes
    ----------
    distance : (q,) float64, distance to the surface (signed, negative inside, if asked for).
    closest : (q, 3) float64, the nearest point on the surface.
    face : (q,) int64, the surface face that contains it.
    exact : (q,) bool, False only for points skipped beyond ``band``, whose distance is an
        upper bound (and ``closest`` a point on the surface at that distance).
    """

    distance: np.ndarray
    closest: np.ndarray
    face: np.ndarray
    exact: np.ndarray


def _split_large(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split triangles much larger than the typical one into similar sub-triangles.

    Returns the primitives ``(p, 3, 3)``, their parent face ``(p,)``, grouped by parent, and
    their corners' barycentric coordinates in the parent ``(p, 3, 3)``. A triangle of radius
    ``r`` (largest corner-to-centroid distance) becomes ``n^2`` similar triangles ``1/n`` its
    size, ``n = ceil(r / (2 median r))``, so that no leaf is huge.
    """
    cen = tri.mean(axis=1, keepdims=True)
    radius = np.sqrt(((tri - cen) ** 2).sum(axis=2).max(axis=1))
    ref = 2.0 * np.median(radius)
    n = np.ones(len(tri), dtype=np.int64) if ref == 0 else np.ceil(radius / ref).astype(np.int64)
    n = np.maximum(n, 1)
    keep = n == 1
    prims, parents = [tri[keep]], [np.flatnonzero(keep)]
    bary = [np.broadcast_to(np.eye(3), (int(keep.sum()), 3, 3))]
    for k in np.unique(n[~keep]):
        faces = np.flatnonzero(n == k)
        sub = _subdivision(int(k))  # (k*k, 3, 3) barycentric corners
        corners = np.einsum("sjc,fcd->fsjd", sub, tri[faces]).reshape(-1, 3, 3)
        prims.append(corners)
        parents.append(np.repeat(faces, len(sub)))
        bary.append(np.tile(sub, (len(faces), 1, 1)))
    order = np.argsort(np.concatenate(parents), kind="stable")
    return np.concatenate(prims)[order], np.concatenate(parents)[order], np.concatenate(bary)[order]


def _subdivision(k: int) -> np.ndarray:
    """(k*k, 3, 3): barycentric corners of the regular split of a triangle into ``k*k``
    similar ones (upright copies scaled by ``1/k`` and their point reflections)."""
    out = []
    for i in range(k):
        for j in range(k - i):
            out.append([(i, j), (i + 1, j), (i, j + 1)])
            if j < k - i - 1:
                out.append([(i + 1, j), (i + 1, j + 1), (i, j + 1)])
    ij = np.array(out, dtype=np.float64) / k
    return np.concatenate([1 - ij.sum(axis=2, keepdims=True), ij], axis=2)


def _bisection_levels(centroids: np.ndarray, depth: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Recursive coordinate bisection of ``centroids (p, 3)``: the order of the primitives
    and, per level, the boundaries ``(2**level + 1,)`` of its nodes in that order (each node
    halves its parent, split at the median along the parent's longest extent)."""
    n = len(centroids)
    order = np.arange(n)
    bounds = [np.array([0, n])]
    for _ in range(depth):
        b = bounds[-1]
        node = np.repeat(np.arange(len(b) - 1), np.diff(b))
        c = centroids[order]
        extent = np.maximum.reduceat(c, b[:-1], axis=0) - np.minimum.reduceat(c, b[:-1], axis=0)
        key = c[np.arange(n), np.argmax(extent, axis=1)[node]]
        order = order[np.lexsort((key, node))]
        mids = b[:-1] + np.diff(b) // 2
        bounds.append(np.sort(np.concatenate([b, mids])))
    return order, bounds


def _boxes(verts, s, owner, axes, origin) -> np.ndarray:
    """``(k, 15)`` boxes (centre, axes, half-extents; see :class:`_Hierarchy`) of the ``k``
    runs of ``verts (3p, 3)`` starting at ``s (k,)`` (``owner (3p,)``: each vertex's run),
    along the orthonormal rows of ``axes (k, 3, 3)``; ``origin (k, 3)`` is any point per run
    (the projections are taken relative to it, for round-off)."""
    proj = np.einsum("ij,ikj->ik", verts - origin[owner], axes[owner])
    lo, hi = np.minimum.reduceat(proj, s, axis=0), np.maximum.reduceat(proj, s, axis=0)
    centre = origin + np.einsum("ik,ikj->ij", 0.5 * (lo + hi), axes)
    return np.concatenate([centre, axes.reshape(-1, 9), 0.5 * (hi - lo)], axis=1)


@dataclass(frozen=True, eq=False)
class _Hierarchy:
    """Oriented bounding boxes of a binary tree in heap layout (children of ``i``: ``2i+1``,
    ``2i+2``; the leaves are the last ``2**depth`` nodes).

    ``box (15, N)``: per node its centre (rows 0-2), three orthonormal axes (rows 3-11, axis
    ``a`` in rows ``3+3a .. 5+3a``) and half-extents (rows 12-14); every primitive of node ``i``
    lies inside its box. ``start, stop (N,)`` index the node's primitives.
    """

    box: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    depth: int

    @classmethod
    def build(cls, prims: np.ndarray, bounds: list[np.ndarray]) -> _Hierarchy:
        """The boxes of the nodes ``bounds`` (from :func:`_bisection_levels`) over the
        primitives ``prims (p, 3, 3)``, already in bisection order. The axes are the principal
        axes of the node's corners: for a small, nearly flat patch one of them is its normal
        and the box is thin along it."""
        verts = prims.reshape(-1, 3)
        boxes = []
        for b in bounds:
            s, count = 3 * b[:-1], 3 * np.diff(b)
            owner = np.repeat(np.arange(len(s)), count)
            mean = np.add.reduceat(verts, s, axis=0) / count[:, None]
            d = verts - mean[owner]
            cov = np.add.reduceat(d[:, :, None] * d[:, None, :], s, axis=0)
            axes = np.linalg.eigh(cov)[1].transpose(0, 2, 1)  # rows are the axes
            boxes.append(_boxes(verts, s, owner, axes, mean))
        box = np.ascontiguousarray(np.concatenate(boxes).T)
        start = np.concatenate([b[:-1] for b in bounds])
        stop = np.concatenate([b[1:] for b in bounds])
        return cls(box, start, stop, len(bounds) - 1)

    def refit(self, prims: np.ndarray) -> _Hierarchy:
        """The same tree over moved primitives ``prims (p, 3, 3)`` (same order): every node
        keeps its axes and gets the box its primitives now span along them -- still a bound,
        if a looser one the farther they moved, with no sorting and no eigen-decompositions."""
        verts = prims.reshape(-1, 3)
        boxes = []
        for level in range(self.depth + 1):
            nodes = np.arange(2**level - 1, 2 ** (level + 1) - 1)  # heap layout, level by level
            s, count = 3 * self.start[nodes], 3 * (self.stop[nodes] - self.start[nodes])
            owner = np.repeat(np.arange(len(s)), count)
            axes = self.box[3:12, nodes].T.reshape(-1, 3, 3)
            boxes.append(_boxes(verts, s, owner, axes, verts[s]))
        return _Hierarchy(
            np.ascontiguousarray(np.concatenate(boxes).T), self.start, self.stop, self.depth
        )

    def lower_bound(self, x: np.ndarray, node: np.ndarray) -> np.ndarray:
        """(k,) lower bounds of the distance from ``x (3, k)`` to the primitives of ``node``:
        the distance to the node's box."""
        nd = self.box.take(node, axis=1)
        d = x - nd[0:3]
        out = np.zeros(len(node))
        for a in range(3):
            gap = np.maximum(np.abs(_dot(d, nd[3 + 3 * a : 6 + 3 * a])) - nd[12 + a], 0.0)
            out += gap * gap
        return np.sqrt(out)


class SurfaceDistance:
    """Exact nearest points on one triangle surface, set up once for many queries.

    Parameters
    ----------
    surface : the target; any triangle soup works for unsigned queries (open, non-manifold,
        several components); signed queries need a closed, consistently oriented surface.
    leaf_size : primitives per leaf of the hierarchy (a speed knob, not an accuracy one).

    Notes
    -----
    The result is exact up to round-off: the nearest triangle is the one the search finds, not
    an approximation of it. ``query(x, band=b)`` keeps exactness for every point within ``b``
    of the surface and skips the search beyond it, returning there an upper bound that exceeds
    the true distance by at most :attr:`max_radius` (the largest primitive's
    corner-to-centroid distance, about an edge length).
    """

    def __init__(self, surface: Surface, leaf_size: int = 2):
        if surface.n_faces == 0:
            where = surface.path or "the surface"
            raise InputError(f"{where}: has no faces to measure a distance to")
        prims, parent, bary = _split_large(surface.triangles)
        centroids = prims.mean(axis=1)
        # Deep enough for leaves of at most leaf_size, shallow enough that none is empty.
        depth = int(np.ceil(np.log2(max(len(prims) / leaf_size, 1.0))))
        depth = min(depth, int(np.floor(np.log2(len(prims)))))
        order, bounds = _bisection_levels(centroids, depth)
        self._parent, self._bary = parent[order], bary[order]
        self._set(surface, prims[order], _Hierarchy.build(prims[order], bounds))

    def _set(self, surface: Surface, prims: np.ndarray, tree: _Hierarchy) -> None:
        self.surface = surface
        self._tree = tree
        self._prims = np.ascontiguousarray(prims.transpose(1, 2, 0))  # (corner, xyz, p)
        centroids = prims.mean(axis=1)
        self._kd = cKDTree(centroids)
        r2 = ((prims - centroids[:, None]) ** 2).sum(axis=2).max(axis=1)
        #: Largest distance from a primitive's centroid to its corners, in length units.
        self.max_radius = float(np.sqrt(r2.max()))
        # Round-off allowance of the pruning test, so that a node at exactly the best distance
        # is kept.
        self._slack = TOL.merge * surface.diagonal

    def moved(self, points: np.ndarray) -> SurfaceDistance:
        """The same surface with its vertices at ``points (n, 3)``, for a surface that moves a
        little between queries: the hierarchy keeps its tree and axes and only refits its
        boxes (~3x cheaper than a new one). Exact all the same; its searches slow down as
        the motion loosens the boxes, so rebuild after large motions."""
        surface = Surface(points, self.surface.faces)
        prims = np.einsum("pjc,pcd->pjd", self._bary, surface.triangles[self._parent])
        new = object.__new__(SurfaceDistance)
        new._parent, new._bary = self._parent, self._bary
        new._set(surface, prims, self._tree.refit(prims))
        return new

    def query(
        self, x: np.ndarray, band: float | None = None, signed: bool = False
    ) -> DistanceResult:
        """Nearest surface points of ``x (q, 3)``.

        Parameters
        ----------
        x : (q, 3) float64, query points, in the surface's length unit.
        band : exact only within this distance of the surface (see the class notes); ``None``
            (the default) is exact everywhere.
        signed : negative distances inside a closed surface (Bærentzen & Aanæs angle-weighted
            pseudo-normals at the nearest face, edge or vertex); raises :class:`InputError` for
            a surface that is not closed.
        """
        xt, face, closest, sq, bary, exact = self._nearest(x, band)
        dist = np.sqrt(sq)
        closest = np.ascontiguousarray(closest.T)
        if signed:
            dist = dist * self._sign(xt.T, closest, face, bary.T)
        return DistanceResult(dist, closest, face, exact)

    def _nearest(self, x: np.ndarray, band: float | None):
        """``(xt (3, q), face (q,), closest (3, q), squared distance (q,), barycentric
        (3, q), exact (q,))`` of the points ``x (q, 3)``."""
        xt = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3).T)
        q = xt.shape[1]
        prim = np.zeros(q, dtype=np.int64)
        exact = np.ones(q, dtype=bool)
        for s in range(0, q, _CHUNK):
            sl = slice(s, s + _CHUNK)
            prim[sl], exact[sl] = self._search(np.ascontiguousarray(xt[:, sl]), band)
        face = self._parent[prim]
        tri = self.surface.points[self.surface.faces[face]].transpose(1, 2, 0)
        closest, sq, bary = _closest(xt, tri[0], tri[1], tri[2])
        return xt, face, closest, sq, bary, exact

    def _search(self, x: np.ndarray, band: float | None) -> tuple[np.ndarray, np.ndarray]:
        """The nearest primitive ``(q,)`` of each point ``x (3, q)`` and whether it is exact."""
        q = x.shape[1]
        if q <= _FEW and band is None:
            return self._ball_search(x), np.ones(q, dtype=bool)
        _, seed = self._kd.query(x.T, k=1)
        _, ub, _ = _closest(x, *self._prims[:, :, seed])
        ub = np.sqrt(ub)
        exact = np.ones(q, dtype=bool) if band is None else ub - self.max_radius <= band
        cut = ub + self._slack
        tree = self._tree
        qi = np.flatnonzero(exact)
        node = np.zeros(len(qi), dtype=np.int64)
        for level in range(tree.depth + 1):
            keep = tree.lower_bound(x[:, qi], node) <= cut[qi]
            qi, node = qi[keep], node[keep]
            if level < tree.depth:
                qi = np.repeat(qi, 2)
                node = 2 * np.repeat(node, 2) + 1 + np.tile([0, 1], len(node))
        # Expand the surviving leaves into (query, primitive) pairs, sorted by query.
        count = tree.stop[node] - tree.start[node]
        pq = np.concatenate([np.repeat(qi, count), np.arange(q)])
        offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        pp = np.concatenate([np.repeat(tree.start[node], count) + offset, seed])
        order = np.argsort(pq, kind="stable")
        pq, pp = pq[order], pp[order]
        _, d2, _ = _closest(x[:, pq], *self._prims[:, :, pp])
        # Per query, the smallest distance; ties go to the first pair (a deterministic order).
        starts = np.flatnonzero(np.r_[True, pq[1:] != pq[:-1]])
        best = np.repeat(np.minimum.reduceat(d2, starts), np.diff(np.r_[starts, len(pq)]))
        first = np.flatnonzero(d2 == best)
        _, take = np.unique(pq[first], return_index=True)
        return pp[first[take]], exact

    def _ball_search(self, x: np.ndarray) -> np.ndarray:
        """:meth:`_search` for a few points ``x (3, q)``, exact, the same primitives. The
        nearest centroid is at most ``r`` away, so the nearest primitive has a point within
        ``r`` and its centroid within ``r + max_radius``; the KD-tree's ball query finds those
        in compiled code. (A descent of the hierarchy costs tens of array operations per
        level however few the points, and the optimiser's line searches project a handful.)"""
        r, _ = self._kd.query(x.T, k=1)
        balls = self._kd.query_ball_point(x.T, r + self._slack + self.max_radius)
        count = np.fromiter(map(len, balls), np.int64, len(balls))
        pp = np.concatenate(balls).astype(np.int64, copy=False)
        pq = np.repeat(np.arange(x.shape[1]), count)
        _, d2, _ = _closest(x[:, pq], *self._prims[:, :, pp])
        return pp[_nearest_candidates(pq, pp, d2)]  # ties as the hierarchy's search breaks them

    @cached_property
    def _pseudo_normals(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Face normals ``(k, 3)``, edge pseudo-normals ``(e, 3)``, the edge opposite each
        corner of each face ``(k, 3)`` and angle-weighted vertex pseudo-normals ``(n, 3)``."""
        s = self.surface
        faces = s.faces
        edges = np.sort(faces[:, [[1, 2], [2, 0], [0, 1]]], axis=2).reshape(-1, 2)
        uniq, inv, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
        bad = counts != 2
        if bad.any():
            e = uniq[np.flatnonzero(bad)[0]]
            where = s.path or "the surface"
            raise InputError(
                f"{where}: a signed distance needs a closed surface, but {int(bad.sum())} "
                f"edges do not have exactly two faces (e.g. the edge {e.tolist()} has "
                f"{int(counts[bad][0])})"
            )
        fn = s.face_normals
        edge_n = np.zeros((len(uniq), 3))
        np.add.at(edge_n, inv.ravel(), np.repeat(fn, 3, axis=0))
        tri = s.triangles
        vert_n = np.zeros((s.n_points, 3))
        for i in range(3):
            u = tri[:, (i + 1) % 3] - tri[:, i]
            v = tri[:, (i + 2) % 3] - tri[:, i]
            norms = np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1)
            cos = _div(np.einsum("ij,ij->i", u, v), norms)
            angle = np.arccos(np.clip(cos, -1.0, 1.0))
            np.add.at(vert_n, faces[:, i], angle[:, None] * fn)
        return fn, edge_n, inv.reshape(-1, 3), vert_n

    def normals(self, x: np.ndarray) -> np.ndarray:
        """(q, 3) the surface's unit normal at the points nearest ``x (q, 3)``: the face's own
        inside a face, the angle-weighted pseudo-normal of the edge or vertex a nearest point
        lies on (closed surfaces only, as for signed queries). A point equally near two faces
        -- the nearest point on their edge -- so gets one normal, not the normal of whichever
        face round-off reports."""
        _, face, _, _, bary, _ = self._nearest(x, None)
        n = self._feature_normals(face, bary.T)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def _feature_normals(self, face, bary) -> np.ndarray:
        """(q, 3) the (unnormalised) pseudo-normal of the nearest feature: face ``face (q,)``
        itself, or the edge or vertex of it that barycentric ``bary (q, 3)`` lie on."""
        fn, edge_n, face_edge, vert_n = self._pseudo_normals
        on = bary > TOL.barycentric  # the corners the nearest feature involves
        k = on.sum(axis=1)
        n = fn[face].copy()
        edge = k == 2
        n[edge] = edge_n[face_edge[face[edge], np.argmin(on[edge], axis=1)]]
        vert = k == 1
        n[vert] = vert_n[self.surface.faces[face[vert], np.argmax(on[vert], axis=1)]]
        return n

    def _sign(self, x, closest, face, bary) -> np.ndarray:
        """(q,) +1 outside, -1 inside, from the pseudo-normal of the nearest feature."""
        outward = 1.0 if self.surface.signed_volume >= 0 else -1.0
        side = outward * np.einsum("ij,ij->i", x - closest, self._feature_normals(face, bary))
        return np.where(side < 0, -1.0, 1.0)
