"""Closing the open boundary loops of a surface (the valve orifices) with triangulated caps.

Each loop is capped by a triangulated disc whose boundary is exactly the loop, so the capped
surface is watertight without moving or splitting any wall triangle:

1. The loop is projected onto its plane (centroid, Newell normal). If the projected outline is
   a simple polygon, interior points are laid on a hexagonal lattice of the loop's mean edge
   length ``h``, kept at least ``h / 2`` inside the outline and outside every loop edge's
   diametral circle (so that loop edges tend to be Delaunay edges), evened out by a few
   Laplacian passes and Delaunay-triangulated. Loop edges still missing (a jagged or
   foreshortened loop) are recovered by edge flips (Sloan's algorithm), and the triangles
   inside the outline are found by flooding from the loop. The result is checked to be a disc
   bounded by the loop.
2. The cap is lifted off the plane: the height of the interior points is the discrete harmonic
   extension (cotangent weights of the planar mesh) of the loop's heights. This is the limit of
   Laplacian smoothing with the loop fixed, a minimal-surface approximation for the gently
   curved (saddle) outlines of orifices. In-plane positions are unchanged, so the cap is a
   graph over a planar triangulation: it cannot intersect itself, and a planar loop gets a flat
   cap.
3. If the projected outline folds over itself, the loop is mapped by arc length onto a circle
   instead and the whole cap (all three coordinates) is the harmonic extension of the loop over
   that disc (``method = "disk"``). Such caps are valid (watertight, oriented) but their
   triangles are less regular (min angle ~14-19 degrees measured on a C-shaped slit).

Caps are tagged ``1..K`` by loop perimeter, largest first (ties: the loop with the smaller
first vertex). With exactly two loops they are named ``"mitral"`` (the larger) and
``"aortic"``: a naming by size only, since the mitral orifice is normally the larger; otherwise
``"cap<k>"``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay, QhullError, cKDTree

from .errors import InputError
from .surface import WALL, Surface
from .topology import (
    LoopInfo,
    boundary_loops,
    edge_table,
    half_edges,
    non_manifold_vertices,
    orient_faces,
)

log = logging.getLogger(__name__)

#: Interior cap points stay this far (in loop edge lengths) from the loop.
_CLEARANCE = 0.5
#: ... and outside each loop edge's diametral circle enlarged by this factor.
_GABRIEL_MARGIN = 1.05
#: Laplacian passes that even out the interior points before the final triangulation.
_SMOOTHING_PASSES = 8
#: Loop edges examined per point in the polygon tests (the nearest, found by a KD-tree).
_NEAREST_EDGES = 16
#: Point-edge pairs tested at once when all edges must be examined (bounds the memory).
_CHUNK = 1 << 20


@dataclass(frozen=True, eq=False)
class Cap:
    """One cap of a :class:`CappedSurface` (lengths in file units, angles in degrees).

    Attributes
    ----------
    tag : its face tag (1-based).
    name : ``"mitral"``, ``"aortic"`` or ``"cap<k>"`` (by size, see the module docstring).
    loop : (m,) int64, the loop's vertex indices in the capped surface, in the direction of
        the wall's (outward) orientation.
    n_new_vertices, n_new_faces : what the cap added.
    perimeter : the loop's length.
    area : the cap's area.
    centroid : (3,) float64, area-weighted centroid of the cap triangles.
    normal : (3,) float64, unit area-weighted mean normal of the cap (outward).
    min_angle : smallest angle of any cap triangle.
    min_quality : smallest mean ratio ``4 sqrt(3) A / (l1² + l2² + l3²)`` (1 equilateral).
    method : ``"plane"`` (lifted planar Delaunay cap) or ``"disk"`` (harmonic disc).
    """

    tag: int
    name: str
    loop: np.ndarray
    n_new_vertices: int
    n_new_faces: int
    perimeter: float
    area: float
    centroid: np.ndarray
    normal: np.ndarray
    min_angle: float
    min_quality: float
    method: str

    def to_dict(self) -> dict:
        return {
            "tag": self.tag,
            "name": self.name,
            "n_loop_vertices": len(self.loop),
            "n_new_vertices": self.n_new_vertices,
            "n_new_faces": self.n_new_faces,
            "perimeter": self.perimeter,
            "area": self.area,
            "centroid": self.centroid.tolist(),
            "normal": self.normal.tolist(),
            "min_angle_deg": self.min_angle,
            "min_quality": self.min_quality,
            "method": self.method,
        }


@dataclass(frozen=True, eq=False)
class CappedSurface:
    """A closed, outward-oriented surface with ``face_tags`` (:data:`WALL` = 0, cap k = k).

    ``volume`` is its enclosed volume (cubic file units).
    """

    surface: Surface
    caps: tuple[Cap, ...]
    volume: float

    def to_dict(self) -> dict:
        return {"volume": self.volume, "caps": [c.to_dict() for c in self.caps]}


def triangle_angles(tri: np.ndarray) -> np.ndarray:
    """(t, 3) float64: the corner angles (degrees) of triangles ``tri (t, 3, d)``."""
    a = np.roll(tri, -1, axis=1) - tri
    b = np.roll(tri, 1, axis=1) - tri
    cos = np.einsum("tij,tij->ti", a, b) / (np.linalg.norm(a, axis=2) * np.linalg.norm(b, axis=2))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def triangle_quality(tri: np.ndarray) -> np.ndarray:
    """(t,) float64: mean ratio ``4 sqrt(3) A / sum(l²)`` of triangles ``tri (t, 3, 3)``."""
    e = np.roll(tri, -1, axis=1) - tri
    area = 0.5 * np.linalg.norm(np.cross(e[:, 0], -e[:, 2]), axis=1)
    return 4.0 * np.sqrt(3.0) * area / np.einsum("tij,tij->t", e, e)


def _segments_cross(a: np.ndarray, b: np.ndarray) -> bool:
    """True if two non-adjacent edges of the closed polygon ``a -> b`` ((m, 2) each) cross."""
    m = len(a)
    i, j = np.triu_indices(m, 2)
    keep = (j - i) % m != m - 1
    i, j = i[keep], j[keep]

    d1, d2 = np.sign(_orient2d(a[i], b[i], a[j])), np.sign(_orient2d(a[i], b[i], b[j]))
    d3, d4 = np.sign(_orient2d(a[j], b[j], a[i])), np.sign(_orient2d(a[j], b[j], b[i]))
    return bool(np.any((d1 * d2 <= 0) & (d3 * d4 <= 0)))


def _edge_clearance(x: np.ndarray, poly: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Admissibility of points ``x (q, 2)`` near the edges of ``poly (m, 2)``.

    Returns ``ok``: at least ``_CLEARANCE * h`` from every edge and outside every edge's
    (enlarged) diametral circle; and ``reach``: a lower bound of the distance to the polygon
    (exact near it). Only the edges with the nearest midpoints (a KD-tree) are examined;
    points for which an unexamined edge could matter are redone against all edges.
    """
    m = len(poly)
    ab = np.roll(poly, -1, axis=0) - poly
    len2 = np.einsum("ij,ij->i", ab, ab)
    half = 0.5 * np.sqrt(len2.max())
    k = min(m, _NEAREST_EDGES)
    dmid, idx = cKDTree(poly + 0.5 * ab).query(x, k=k)
    idx, last = idx.reshape(len(x), k), dmid.reshape(len(x), k)[:, -1]

    def examine(points, edges):
        p = points[:, None, :] - poly[edges]
        e = ab[edges]
        t = np.clip(np.einsum("qkd,qkd->qk", p, e) / len2[edges], 0, 1)
        d = np.sqrt(((p - t[..., None] * e) ** 2).sum(axis=2).min(axis=1))
        gabriel = ((p - 0.5 * e) ** 2).sum(axis=2) > (0.5 * _GABRIEL_MARGIN) ** 2 * len2[edges]
        return d, gabriel.all(axis=1)

    d, gabriel = examine(x, idx)
    far = np.inf if k == m else last - half
    reach = np.minimum(d, far)
    unsure = np.flatnonzero(
        (d >= _CLEARANCE * h) & ((far < _CLEARANCE * h) | (last < half * _GABRIEL_MARGIN))
    )
    step = max(1, _CHUNK // m)
    for s in range(0, len(unsure), step):
        rows = unsure[s : s + step]
        d[rows], gabriel[rows] = examine(x[rows], np.broadcast_to(np.arange(m), (len(rows), m)))
        reach[rows] = d[rows]
    return (d >= _CLEARANCE * h) & gabriel, reach


def _lattice(poly: np.ndarray, h: float) -> np.ndarray:
    """(q, 2) float64: hexagonal lattice points of spacing ``h`` admissible in ``poly``.

    Inside-ness is decided row by row (each lattice row is one horizontal line): a point is
    inside if an odd number of polygon edges cross its row to its left.
    """
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    dy = h * np.sqrt(3.0) / 2.0
    ny = np.arange(np.floor(lo[1] / dy), np.ceil(hi[1] / dy) + 1)
    nx = np.arange(np.floor(lo[0] / h) - 1, np.ceil(hi[0] / h) + 1)
    gx, gy = np.meshgrid(nx, ny)
    pts = np.stack([(gx + 0.5 * (gy % 2)) * h, gy * dy], axis=-1).reshape(-1, 2)
    row = np.repeat(np.arange(len(ny)), len(nx))
    a, b = poly, np.roll(poly, -1, axis=0)
    y = ny[:, None] * dy
    straddle = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    r, e = np.nonzero(straddle)
    cross = a[e, 0] + (y[r, 0] - a[e, 1]) * (b[e, 0] - a[e, 0]) / (b[e, 1] - a[e, 1])
    # Sort all crossings by (row, x) once; count those left of each point in its row.
    width = 2.0 * (hi[0] - lo[0]) + 10.0 * h
    keys = np.sort(r * width + (cross - lo[0] + 2.0 * h))
    point_keys = row * width + (pts[:, 0] - lo[0] + 2.0 * h)
    row_start = np.searchsorted(keys, row * width)
    inside = (np.searchsorted(keys, point_keys) - row_start) % 2 == 1
    pts = pts[inside]
    return pts[_edge_clearance(pts, poly, h)[0]]


def _orient2d(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Twice the signed area of triangles ``(p, q, r)`` (positive when counter-clockwise)."""
    return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
        r[..., 0] - p[..., 0]
    )


def _delaunay(pts: np.ndarray) -> np.ndarray:
    """(t, 3) int64 counter-clockwise Delaunay triangles of ``pts (n, 2)``."""
    tri = Delaunay(pts).simplices.astype(np.int64)
    ccw = _orient2d(pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]) > 0
    return np.where(ccw[:, None], tri, tri[:, ::-1])


def _inside(tri: np.ndarray, m: int) -> np.ndarray:
    """The triangles of ``tri`` (CCW, containing every edge of the CW loop ``0..m-1``) inside it.

    Triangles are flooded across every edge that is not a loop edge, starting from those that
    run a loop edge against the loop (the inner side of a clockwise loop).
    """
    n = int(tri.max()) + 1
    he = half_edges(tri)
    key = np.minimum(he[:, 0], he[:, 1]) * n + np.maximum(he[:, 0], he[:, 1])
    loop = np.arange(m)
    on_loop = np.isin(
        key, np.minimum(loop, np.roll(loop, -1)) * n + np.maximum(loop, np.roll(loop, -1))
    )
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    pairs = np.stack([order[:-1][same], order[1:][same]], axis=1)
    pairs = pairs[~on_loop[pairs[:, 0]]] // 3
    _, comp = csgraph.connected_components(
        sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(tri),) * 2),
        directed=False,
    )
    seeds = (he[:, 0] == (he[:, 1] + 1) % m) & (he[:, 1] < m) & (he[:, 0] < m) & on_loop
    return tri[np.isin(comp, comp[np.flatnonzero(seeds) // 3])]


def _crosses(pts: np.ndarray, a: int, b: int, uv: np.ndarray) -> np.ndarray:
    """(e,) bool: edges ``uv (e, 2)`` that properly cross the segment ``a b``."""
    pa, pb, pu, pv = pts[a], pts[b], pts[uv[:, 0]], pts[uv[:, 1]]
    apart = np.all(uv != a, axis=1) & np.all(uv != b, axis=1)
    s1, s2 = _orient2d(pa, pb, pu), _orient2d(pa, pb, pv)
    s3, s4 = _orient2d(pu, pv, pa), _orient2d(pu, pv, pb)
    return apart & (s1 * s2 < 0) & (s3 * s4 < 0)


def _recover_edges(pts: np.ndarray, tri: np.ndarray, required: np.ndarray) -> np.ndarray | None:
    """Flip edges of the triangulation ``tri`` (CCW) until it contains every ``required`` edge.

    Sloan's edge-recovery: each triangulation edge crossing a missing edge is flipped when its
    quadrilateral is convex, otherwise retried later; in the plane this always terminates. Only
    the few loop edges that are not Delaunay edges go through this Python loop. Returns None if
    it does not finish within a generous number of flips.
    """
    n = len(pts)
    have = half_edges(tri)
    have = np.minimum(have[:, 0], have[:, 1]) * n + np.maximum(have[:, 0], have[:, 1])
    need = np.minimum(required[:, 0], required[:, 1]) * n + np.maximum(
        required[:, 0], required[:, 1]
    )
    required = required[~np.isin(need, have)]
    if len(required) == 0:
        return tri
    tri = tri.copy()
    owners: dict[tuple[int, int], list[int]] = {}
    for t, row in enumerate(tri.tolist()):
        for k in range(3):
            owners.setdefault(tuple(sorted((row[k], row[(k + 1) % 3]))), []).append(t)
    budget = 50 * len(tri)
    for a, b in required.tolist():
        if (min(a, b), max(a, b)) in owners:
            continue
        keys = np.array(list(owners), dtype=np.int64)
        queue = [tuple(e) for e in keys[_crosses(pts, a, b, keys)].tolist()]
        while queue:
            budget -= 1
            if budget < 0:
                return None
            u, v = queue.pop(0)
            t1, t2 = owners[(u, v)]
            p = int(sum(tri[t1]) - u - v)
            q = int(sum(tri[t2]) - u - v)
            if _orient2d(pts[p], pts[q], pts[u]) * _orient2d(pts[p], pts[q], pts[v]) >= 0:
                queue.append((u, v))
                continue
            for t in (t1, t2):
                for k in range(3):
                    owners[tuple(sorted((int(tri[t, k]), int(tri[t, (k + 1) % 3]))))].remove(t)
            del owners[(u, v)]
            tri[t1], tri[t2] = (p, q, u), (q, p, v)
            for t in (t1, t2):
                ccw = _orient2d(pts[tri[t, 0]], pts[tri[t, 1]], pts[tri[t, 2]]) > 0
                tri[t] = tri[t] if ccw else tri[t, ::-1]
                for k in range(3):
                    owners.setdefault(
                        tuple(sorted((int(tri[t, k]), int(tri[t, (k + 1) % 3])))), []
                    ).append(t)
            pq = np.array([[min(p, q), max(p, q)]])
            if _crosses(pts, a, b, pq)[0]:
                queue.append((min(p, q), max(p, q)))
    return tri


def _neighbour_mean(pts: np.ndarray, tri: np.ndarray, m: int) -> np.ndarray:
    """(n - m, d): the mean of the mesh neighbours of every point after the first ``m``."""
    n = len(pts)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.unique(np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1]))
    e = np.stack([key // n, key % n], axis=1)
    e = np.concatenate([e, e[:, ::-1]])
    count = np.bincount(e[:, 0], minlength=n)[m:]
    total = np.stack(
        [np.bincount(e[:, 0], weights=pts[e[:, 1], k], minlength=n) for k in range(pts.shape[1])]
    )
    return total[:, m:].T / np.maximum(count, 1)[:, None]


def _smooth(poly: np.ndarray, inner: np.ndarray, h: float) -> np.ndarray:
    """Move interior points to the mean of their Delaunay neighbours where still admissible.

    Points outside the polygon are all loop vertices, so the unrestricted Delaunay mesh gives
    interior points the same neighbours as the restricted one (up to missing loop edges).
    """
    m = len(poly)
    reach = _edge_clearance(inner, poly, h)[1]
    for _ in range(_SMOOTHING_PASSES):
        pts = np.concatenate([poly, inner])
        cand = _neighbour_mean(pts, _delaunay(pts), m)
        # A point moved by less than its distance to the loop cannot have left the polygon.
        ok, cand_reach = _edge_clearance(cand, poly, h)
        ok &= np.linalg.norm(cand - inner, axis=1) < reach
        inner = np.where(ok[:, None], cand, inner)
        reach = np.where(ok, cand_reach, reach)
    return inner


def _is_disc(tri: np.ndarray, m: int, n_inner: int) -> bool:
    """True if ``tri`` is a disc whose boundary is ``0 -> m-1 -> ... -> 0`` reversed (CW loop)."""
    if len(tri) != 2 * n_inner + m - 2:
        return False
    he = half_edges(tri)
    n = m + n_inner
    key = np.unique(he[:, 0] * n + he[:, 1], return_counts=True)
    if np.any(key[1] > 1):
        return False
    loop = np.arange(m)
    wanted = np.roll(loop, -1) * n + loop  # cap runs each loop edge against the loop
    return bool(np.isin(wanted, key[0]).all())


def _cotan_laplacian(pts: np.ndarray, tri: np.ndarray) -> sp.csr_matrix:
    """(n, n) cotangent Laplacian (positive semi-definite) of the planar mesh ``pts (n, 2)``."""
    n = len(pts)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = tri[:, (k + 1) % 3], tri[:, (k + 2) % 3], tri[:, k]
        u, v = pts[i] - pts[o], pts[j] - pts[o]
        cot = np.einsum("ij,ij->i", u, v) / np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        rows += [i, j, i, j]
        cols += [j, i, i, j]
        vals += [-0.5 * cot, -0.5 * cot, 0.5 * cot, 0.5 * cot]
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )


def _harmonic(pts2: np.ndarray, tri: np.ndarray, boundary_values: np.ndarray) -> np.ndarray:
    """(q, d) harmonic extension of ``boundary_values (m, d)`` to the interior points."""
    m = len(boundary_values)
    if len(pts2) == m:
        return np.zeros((0, boundary_values.shape[1]))
    L = _cotan_laplacian(pts2, tri)
    A, B = L[m:, m:].tocsc(), L[m:, :m]
    return np.asarray(spsolve(A, -(B @ boundary_values))).reshape(len(pts2) - m, -1)


def _planar_mesh(poly: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Interior points and disc triangles for the outline ``poly`` (CW), or None."""
    m = len(poly)
    try:
        inner = _smooth(poly, _lattice(poly, h), h)
        pts = np.concatenate([poly, inner])
        tri = _recover_edges(
            pts, _delaunay(pts), np.stack([np.arange(m), np.roll(np.arange(m), -1)], axis=1)
        )
    except QhullError:
        return None
    if tri is None:
        return None
    tri = _inside(tri, m)
    return (inner, tri) if _is_disc(tri, m, len(inner)) else None


def _cap_loop(x: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, str] | None:
    """Cap the loop ``x (m, 3)``; ``normal`` (unit, or zero if unknown) faces out of the cap.

    Returns the new interior points ``(q, 3)``, the triangles ``(t, 3)`` indexing
    ``[loop; interior]`` (they run every loop edge against the loop, so they continue the
    wall's orientation), and the method used; None if no cap could be made.
    """
    edge = np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)
    h = float(edge.mean())
    c = x.mean(axis=0)
    rel = x - c
    inplane = rel - np.outer(rel @ normal, normal)
    e1 = np.linalg.svd(inplane, full_matrices=False)[2][0]
    e2 = np.cross(normal, e1)
    # Seen along -normal the loop runs clockwise in (e1, e2): CCW triangles face +normal.
    poly = rel @ np.stack([e1, e2], axis=1)
    if np.any(normal) and not _segments_cross(poly, np.roll(poly, -1, axis=0)):
        mesh = _planar_mesh(poly, h)
        if mesh is not None:
            inner, tri = mesh
            height = _harmonic(np.concatenate([poly, inner]), tri, (rel @ normal)[:, None])
            lifted = c + inner @ np.stack([e1, e2]) + height * normal
            return lifted, tri, "plane"
    log.info(
        "loop of %d vertices has no planar cap (seen along its normal it folds over itself); "
        "capping it as a harmonic disc",
        len(x),
    )
    s = np.concatenate([[0.0], np.cumsum(edge)[:-1]]) / edge.sum()
    radius = edge.sum() / (2.0 * np.pi)
    disc = radius * np.stack([np.cos(-2 * np.pi * s), np.sin(-2 * np.pi * s)], axis=1)
    mesh = _planar_mesh(disc, h)
    if mesh is None:
        return None
    inner, tri = mesh
    return _harmonic(np.concatenate([disc, inner]), tri, x), tri, "disk"


def _check_cappable(surface: Surface) -> None:
    where = f"{surface.path}: " if surface.path else ""
    table = edge_table(surface.faces)
    bad = table.non_manifold
    if bad.size:
        a, b = table.edges[bad[0]]
        raise InputError(
            f"{where}{bad.size} non-manifold edges (the first joins vertices {a} and {b}, "
            f"{table.counts[bad[0]]} faces); capping needs a manifold surface"
        )
    pinched = non_manifold_vertices(surface.faces, table)
    if pinched.size:
        raise InputError(
            f"{where}{pinched.size} non-manifold vertices (the first is vertex {pinched[0]}); "
            "capping needs a manifold surface"
        )


def cap_holes(surface: Surface) -> CappedSurface:
    """Close every boundary loop of ``surface`` with a cap (see the module docstring).

    Returns the closed surface (the wall's points and triangles first, unchanged except for
    flips that make the orientation consistent and outward; then each cap's new points and
    triangles), with ``face_tags`` 0 for the wall and ``k`` for cap ``k``. Cap triangles get
    new ``face_source`` indices after the wall's and label -1 if the surface has labels.

    Raises
    ------
    InputError
        If the surface has non-manifold edges or vertices, is not orientable, or a loop cannot
        be triangulated.
    """
    _check_cappable(surface)
    orient = orient_faces(surface.points, surface.faces)
    if not orient.orientable.all():
        where = f"{surface.path}: " if surface.path else ""
        raise InputError(f"{where}the surface is not orientable; it cannot be capped")
    loops = boundary_loops(surface.points, orient.faces)
    order = sorted(range(len(loops)), key=lambda i: (-loops[i].perimeter, loops[i].vertices[0]))
    points, faces, tags = [surface.points], [orient.faces], [np.full(surface.n_faces, WALL)]
    methods = []
    n = surface.n_points
    for tag, i in enumerate(order, start=1):
        loop = loops[i].vertices
        made = _cap_loop(surface.points[loop], loops[i].normal)
        if made is None:
            raise InputError(
                f"{surface.path or 'the surface'}: cannot triangulate a cap for the boundary loop "
                f"of {len(loop)} vertices through vertex {loop[0]} "
                f"(perimeter {loops[i].perimeter:.6g})"
            )
        inner, tri, method = made
        index = np.concatenate([loop, n + np.arange(len(inner))])
        points.append(inner)
        faces.append(index[tri])
        tags.append(np.full(len(tri), tag))
        methods.append(method)
        n += len(inner)
    tags = np.concatenate(tags)
    n_wall = surface.n_faces
    new_faces = len(tags) - n_wall
    labels = surface.labels
    closed = Surface(
        points=np.concatenate(points),
        faces=np.concatenate(faces),
        face_source=np.concatenate(
            [surface.face_source, surface.n_source_faces + np.arange(new_faces)]
        ),
        labels=None if labels is None else np.concatenate([labels, np.full(new_faces, -1)]),
        face_tags=tags,
        path=surface.path,
    )
    final = orient_faces(closed.points, closed.faces)
    closed = closed.replace(faces=final.faces)
    caps = tuple(
        _describe(closed, tag, loops[i], final.flipped, methods[tag - 1], len(order))
        for tag, i in enumerate(order, start=1)
    )
    return CappedSurface(closed, caps, closed.signed_volume)


def _describe(
    closed: Surface, tag: int, info: LoopInfo, flipped: np.ndarray, method: str, n_caps: int
) -> Cap:
    loop = info.vertices
    mine = np.flatnonzero(closed.face_tags == tag)
    tri = closed.points[closed.faces[mine]]
    area = closed.face_areas[mine]
    vector_area = closed.face_cross[mine].sum(axis=0)
    new_vertices = np.setdiff1d(closed.faces[mine], loop)
    if flipped[mine[0]]:
        loop = np.roll(loop[::-1], 1)
    names = {1: "mitral", 2: "aortic"} if n_caps == 2 else {}
    return Cap(
        tag=tag,
        name=names.get(tag, f"cap{tag}"),
        loop=loop,
        n_new_vertices=len(new_vertices),
        n_new_faces=len(mine),
        perimeter=info.perimeter,
        area=float(area.sum()),
        centroid=(area @ tri.mean(axis=1)) / area.sum(),
        normal=vector_area / np.linalg.norm(vector_area),
        min_angle=float(triangle_angles(tri).min()),
        min_quality=float(triangle_quality(tri).min()),
        method=method,
    )
