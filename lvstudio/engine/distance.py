"""Exact distance from points to a triangle surface.

:func:`closest_point_on_triangles` is Ericson's region-based closest point on a triangle
(*Real-Time Collision Detection*, 5.1.5), vectorised over point–triangle pairs, with a segment
fallback for degenerate triangles. :class:`SurfaceDistance` finds, for every query point, the
*exact* nearest point on a whole surface: libigl's axis-aligned bounding-box tree finds the
nearest face and point in compiled code (a branch-and-bound search, exact whatever the tree's
shape). Where the nearest *feature* matters -- the sign of a distance, a normal -- Ericson's
routine above recomputes the point on that face with its barycentric weights, so that every
such query tells a face, an edge and a vertex apart the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import igl
import numpy as np

from .errors import InputError
from .surface import Surface
from .tolerances import TOL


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


@dataclass(frozen=True, eq=False)
class DistanceResult:
    """Nearest points on a surface.

    Attributes
    ----------
    distance : (q,) float64, distance to the surface (signed, negative inside, if asked for).
    closest : (q, 3) float64, the nearest point on the surface.
    face : (q,) int64, a surface face that contains it.
    """

    distance: np.ndarray
    closest: np.ndarray
    face: np.ndarray


class SurfaceDistance:
    """Exact nearest points on one triangle surface, set up once for many queries.

    Parameters
    ----------
    surface : the target; any triangle soup works for unsigned queries (open, non-manifold,
        several components, degenerate triangles); signed queries and :meth:`normals` need a
        closed, consistently oriented surface.

    Notes
    -----
    The result is exact up to round-off. Where several faces are nearest (a point whose
    nearest point is on an edge or a vertex), which of them is reported is deterministic; the
    closest point, the distance, its sign and the normal do not depend on it.
    """

    def __init__(self, surface: Surface):
        if surface.n_faces == 0:
            where = surface.path or "the surface"
            raise InputError(f"{where}: has no faces to measure a distance to")
        self.surface = surface
        self._points = np.ascontiguousarray(surface.points, dtype=np.float64)
        self._faces = np.ascontiguousarray(surface.faces, dtype=np.int64)
        self._tree = igl.AABB()
        self._tree.init(self._points, self._faces)

    def query(self, x: np.ndarray, signed: bool = False) -> DistanceResult:
        """Nearest surface points of ``x (q, 3)``.

        Parameters
        ----------
        x : (q, 3) float64, query points, in the surface's length unit.
        signed : negative distances inside a closed surface (Bærentzen & Aanæs angle-weighted
            pseudo-normals at the nearest face, edge or vertex); raises :class:`InputError` for
            a surface that is not closed.
        """
        if not signed:
            _, sq, face, closest = self._tree_query(x)
            return DistanceResult(np.sqrt(sq), closest, face)
        xt, face, closest, sq, bary = self._nearest(x)
        closest = np.ascontiguousarray(closest.T)
        dist = np.sqrt(sq) * self._sign(xt.T, closest, face, bary.T)
        return DistanceResult(dist, closest, face)

    def _tree_query(self, x: np.ndarray):
        """libigl's answer for the points ``x (q, 3)``: ``(x (q, 3) float64, squared distance
        (q,), face (q,), closest (q, 3))``."""
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        sq, face, closest = self._tree.squared_distance(self._points, self._faces, x)
        return x, sq, face, closest

    def _nearest(self, x: np.ndarray):
        """``(xt (3, q), face (q,), closest (3, q), squared distance (q,), barycentric
        (3, q))`` of the points ``x (q, 3)``: Ericson's point on libigl's face."""
        x, _, face, _ = self._tree_query(x)
        xt = np.ascontiguousarray(x.T)
        tri = self._points[self._faces[face]].transpose(1, 2, 0)
        closest, sq, bary = _closest(xt, tri[0], tri[1], tri[2])
        return xt, face, closest, sq, bary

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
        _, face, _, _, bary = self._nearest(x)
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
