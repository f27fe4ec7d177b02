"""Surface topology: edges, components, boundary loops, manifoldness, orientation, a report.

Everything works on a triangle array ``faces (k, 3) int64`` (plus the points where geometry is
needed) and is vectorised with numpy and :mod:`scipy.sparse.csgraph`; only the short loop over
boundary loops runs in Python.

Half-edge ``h = 3 f + j`` of face ``f`` runs from ``faces[f, j]`` to ``faces[f, (j + 1) % 3]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from .ranges import format_ranges
from .surface import Surface
from .tolerances import TOL

_NEXT = np.array([1, 2, 0])


def half_edges(faces: np.ndarray) -> np.ndarray:
    """(3k, 2) int64: the directed edges of every face, half-edge ``3 f + j`` at row ``3 f + j``."""
    return np.stack([faces, faces[:, _NEXT]], axis=-1).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class EdgeTable:
    """The unique undirected edges of a triangle array and their incident faces.

    Attributes
    ----------
    edges : (e, 2) int64, each row sorted, rows sorted lexicographically.
    half_edge_edge : (3k,) int64, the edge of every half-edge (``face_edges.ravel()``).
    counts : (e,) int64, the number of faces incident to each edge (1 boundary, 2 manifold
        interior, > 2 non-manifold).
    n_faces : k.
    """

    edges: np.ndarray
    half_edge_edge: np.ndarray
    counts: np.ndarray
    n_faces: int

    @property
    def face_edges(self) -> np.ndarray:
        """(k, 3) int64: the edge index of each face's three half-edges."""
        return self.half_edge_edge.reshape(-1, 3)

    @cached_property
    def incidence(self) -> sp.csr_matrix:
        """(e, k) CSR matrix: 1 where edge ``i`` is a side of face ``f``."""
        h = np.arange(self.half_edge_edge.size)
        return sp.csr_matrix(
            (np.ones(h.size), (self.half_edge_edge, h // 3)), shape=(len(self.edges), self.n_faces)
        )

    @cached_property
    def _grouped(self) -> tuple[np.ndarray, np.ndarray]:
        """Half-edges sorted by edge (stable), and the first of each edge's group."""
        order = np.argsort(self.half_edge_edge, kind="stable")
        return order, order[np.cumsum(self.counts) - self.counts]

    def partner_pairs(self) -> np.ndarray:
        """(p, 2) int64: pairs of half-edges on one edge (each joined to its edge's first).

        Enough pairs to connect all faces around every edge; on a manifold edge it is the one
        pair of opposite half-edges.
        """
        order, first = self._grouped
        pairs = np.stack([first[self.half_edge_edge[order]], order], axis=1)
        return pairs[pairs[:, 0] != pairs[:, 1]]

    @property
    def boundary(self) -> np.ndarray:
        """(b,) int64: half-edges whose edge has exactly one face (self-loops excluded)."""
        e = self.half_edge_edge
        return np.flatnonzero((self.counts[e] == 1) & (self.edges[e, 0] != self.edges[e, 1]))

    @property
    def non_manifold(self) -> np.ndarray:
        """(q,) int64: indices of edges with more than two incident faces."""
        return np.flatnonzero(self.counts > 2)


def edge_table(faces: np.ndarray) -> EdgeTable:
    """Build the :class:`EdgeTable` of ``faces (k, 3) int64``."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    he = half_edges(faces)
    n = int(faces.max()) + 1 if faces.size else 1
    key = he.min(axis=1) * n + he.max(axis=1)
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    edges = np.stack([uniq // n, uniq % n], axis=1)
    return EdgeTable(edges, inverse.ravel().astype(np.int64), counts.astype(np.int64), len(faces))


def _graph_labels(n: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of the undirected graph on ``n`` nodes with edges ``pairs (p, 2)``.

    Labels are renumbered in order of each component's smallest node, so they do not depend
    on scipy's traversal order.
    """
    g = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, raw = csgraph.connected_components(g, directed=False)
    _, first = np.unique(raw, return_index=True)
    rank = np.zeros(count, dtype=np.int64)
    rank[raw[np.sort(first)]] = np.arange(count)
    return count, rank[raw]


def face_components(faces: np.ndarray, table: EdgeTable | None = None) -> tuple[int, np.ndarray]:
    """Components of faces connected through shared edges (a shared vertex does not connect).

    Returns
    -------
    n : number of components.
    labels : (k,) int64, the component of each face; component 0 holds face 0, and components
        are numbered in order of their first face.
    """
    table = table or edge_table(faces)
    pairs = table.partner_pairs() // 3
    return _graph_labels(table.n_faces, pairs)


def non_manifold_vertices(faces: np.ndarray, table: EdgeTable | None = None) -> np.ndarray:
    """(v,) int64: vertices whose incident faces form more than one edge-connected fan.

    Corners (face, vertex) are joined across every shared edge at both of the edge's ends; a
    vertex is non-manifold when its corners fall into more than one group (two cones touching
    at a tip, two holes sharing a vertex).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    table = table or edge_table(faces)
    pairs = table.partner_pairs()
    if faces.size == 0:
        return np.zeros(0, dtype=np.int64)
    corners = faces.ravel()
    ha, hb = pairs[:, 0], pairs[:, 1]
    a_start, a_end = ha, 3 * (ha // 3) + _NEXT[ha % 3]
    b_start, b_end = hb, 3 * (hb // 3) + _NEXT[hb % 3]
    same = corners[a_start] == corners[b_start]
    joins = np.concatenate(
        [
            np.stack([a_start, np.where(same, b_start, b_end)], axis=1),
            np.stack([a_end, np.where(same, b_end, b_start)], axis=1),
        ]
    )
    _, group = _graph_labels(corners.size, joins)
    fans = np.unique(np.stack([corners, group], axis=1), axis=0)[:, 0]
    per_vertex = np.bincount(fans)
    return np.flatnonzero(per_vertex > 1)


def degenerate_faces(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(d,) int64: faces with a repeated vertex index or area below ``TOL.degenerate_area * D**2``.

    ``D`` is the bounding-box diagonal of ``points (n, 3)``.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    t = points[faces]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    diag = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
    repeated = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    )
    return np.flatnonzero(repeated | (area <= TOL.degenerate_area * diag**2))


def signed_volume_terms(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(k,) float64: each face's signed-volume contribution ``det(a, b, c) / 6``.

    Relative to the mean of ``points`` so that round-off does not grow with the distance from
    the origin; their sum over a closed component is its signed volume.
    """
    t = points[faces] - points.mean(axis=0)
    return np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0


@dataclass(frozen=True, eq=False)
class Orientation:
    """Result of :func:`orient_faces`.

    Attributes
    ----------
    faces : (k, 3) int64, consistently oriented per component wherever that is possible;
        closed components outward (positive signed volume).
    flipped : (k,) bool, the faces whose vertex order was reversed.
    orientable : (k,) bool, False for faces of a non-orientable component (left as given).
    consistent : the input already had neighbouring faces agreeing across every manifold edge.
    """

    faces: np.ndarray
    flipped: np.ndarray
    orientable: np.ndarray
    consistent: bool


def orient_faces(
    points: np.ndarray,
    faces: np.ndarray,
    table: EdgeTable | None = None,
    components: tuple[int, np.ndarray] | None = None,
) -> Orientation:
    """Flip faces so that neighbours agree (per component), then closed components outward.

    Two faces across a manifold edge agree when they run through it in opposite directions.
    Agreement is solved for all faces at once on the doubled graph whose nodes are (face, kept)
    and (face, flipped): each manifold edge joins the two states that would make its faces
    agree, so a component of that graph is one consistent choice. Of the two choices for a
    face component the one that flips fewer faces is taken (ties: the one keeping the lowest
    face); closed components (no boundary edge) are then flipped as a whole if their signed
    volume is negative. Non-manifold edges do not constrain the orientation.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    table = table or edge_table(faces)
    n_comp, comp = components or face_components(faces, table)
    k = len(faces)
    he = half_edges(faces)
    pairs = table.partner_pairs()
    pairs = pairs[table.counts[table.half_edge_edge[pairs[:, 0]]] == 2]
    fa, fb = pairs[:, 0] // 3, pairs[:, 1] // 3
    agree = he[pairs[:, 0], 0] != he[pairs[:, 1], 0]
    joins = np.concatenate(
        [
            np.stack([fa, np.where(agree, fb, fb + k)], axis=1),
            np.stack([fa + k, np.where(agree, fb + k, fb)], axis=1),
        ]
    )
    _, state = _graph_labels(2 * k, joins)
    keep, flip = state[:k], state[k:]
    orientable = keep != flip
    n_kept = np.bincount(keep, minlength=2 * k)
    flipped = orientable & (
        (n_kept[keep] < n_kept[flip]) | ((n_kept[keep] == n_kept[flip]) & (keep > flip))
    )
    out = np.where(flipped[:, None], faces[:, ::-1], faces)
    open_comp = np.zeros(n_comp, dtype=bool)
    open_comp[comp[table.boundary // 3]] = True
    vol = np.bincount(comp, weights=signed_volume_terms(points, out), minlength=n_comp)
    orientable_comp = np.bincount(comp, weights=~orientable, minlength=n_comp) == 0
    inward = ~open_comp & (vol < 0) & orientable_comp
    turn = inward[comp]
    out = np.where(turn[:, None], out[:, ::-1], out)
    return Orientation(out, flipped ^ turn, orientable, consistent=bool(agree.all()))


def boundary_cycles(faces: np.ndarray, table: EdgeTable | None = None) -> list[np.ndarray]:
    """The boundary of ``faces`` as loops of vertex indices, one per boundary component.

    A loop that is a simple cycle is ordered along the boundary half-edges (the direction of
    its faces' orientation; by majority if the faces disagree), starting at its smallest
    vertex. A boundary component that passes a vertex more than once (two holes touching) is
    returned as its sorted vertex set (:attr:`LoopInfo.simple` tells the two apart). Loops are
    listed in order of their smallest vertex.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    table = table or edge_table(faces)
    bhe = half_edges(faces)[table.boundary]
    if bhe.size == 0:
        return []
    verts, local = np.unique(bhe, return_inverse=True)
    local = local.reshape(-1, 2)
    m = len(verts)
    graph = sp.csr_matrix(
        (np.ones(2 * len(local)), (local.ravel(), local[:, ::-1].ravel())), shape=(m, m)
    )
    n, labels = _graph_labels(m, local)
    degree = np.bincount(local.ravel(), minlength=m)
    directed = np.unique(local[:, 0] * m + local[:, 1])
    order = np.argsort(labels, kind="stable")
    splits = np.cumsum(np.bincount(labels, minlength=n))[:-1]
    loops = []
    for members in np.split(order, splits):
        if np.any(degree[members] != 2):
            loops.append(verts[members])
            continue
        cycle = csgraph.depth_first_order(
            graph, members[0], directed=False, return_predecessors=False
        )
        forward = np.isin(cycle * m + np.roll(cycle, -1), directed).sum()
        if 2 * forward < len(cycle):
            cycle = np.roll(cycle[::-1], 1)
        loops.append(verts[cycle])
    return loops


@dataclass(frozen=True, eq=False)
class LoopInfo:
    """Geometry of one boundary loop.

    Attributes
    ----------
    vertices : (m,) int64, ordered along the loop if ``simple`` (else the sorted vertex set).
    simple : the loop is a simple cycle (no vertex visited twice).
    perimeter : total edge length, file units.
    centroid : (3,) float64, the edge-length-weighted mean of edge midpoints.
    normal : (3,) unit float64, Newell's normal of the loop taken against its direction: the
        outward normal a cap of the hole has on a surface oriented outward.
    planarity : largest distance of a loop vertex from the plane through ``centroid`` normal to
        ``normal``, file units (0 for a planar loop).
    """

    vertices: np.ndarray
    simple: bool
    perimeter: float
    centroid: np.ndarray
    normal: np.ndarray
    planarity: float

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def to_dict(self) -> dict:
        return {
            "n_vertices": self.n_vertices,
            "simple": self.simple,
            "perimeter": self.perimeter,
            "centroid": self.centroid.tolist(),
            "normal": self.normal.tolist(),
            "planarity": self.planarity,
        }


def loop_info(points: np.ndarray, loop: np.ndarray, directed_edges: np.ndarray) -> LoopInfo:
    """Geometry of ``loop`` from its boundary half-edges ``directed_edges (m, 2) int64``."""
    a, b = points[directed_edges[:, 0]], points[directed_edges[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    perimeter = float(length.sum())
    mid = 0.5 * (a + b)
    centroid = (length @ mid) / perimeter if perimeter > 0 else mid.mean(axis=0)
    # Newell's vector area, taken against the half-edge direction (see LoopInfo.normal).
    area_vec = -0.5 * np.cross(a - centroid, b - centroid).sum(axis=0)
    norm = np.linalg.norm(area_vec)
    normal = area_vec / norm if norm > 0 else np.zeros(3)
    planarity = float(np.abs((points[loop] - centroid) @ normal).max())
    return LoopInfo(
        np.asarray(loop, dtype=np.int64),
        simple=len(np.unique(directed_edges[:, 0])) == len(directed_edges),
        perimeter=perimeter,
        centroid=centroid,
        normal=normal,
        planarity=planarity,
    )


def boundary_loops(points: np.ndarray, faces: np.ndarray, table: EdgeTable | None = None):
    """The :class:`LoopInfo` of every boundary loop of ``faces`` (see :func:`boundary_cycles`)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    table = table or edge_table(faces)
    bhe = half_edges(faces)[table.boundary]
    infos = []
    for loop in boundary_cycles(faces, table):
        mine = bhe[np.isin(bhe[:, 0], loop)]
        infos.append(loop_info(points, loop, mine))
    return infos


@dataclass(frozen=True, eq=False)
class ComponentInfo:
    """One face-connected component.

    Attributes
    ----------
    n_faces : triangles in the component.
    face_ranges : the file faces (``Surface.face_source``) it holds, as selection text.
    closed : it has no boundary edge.
    volume : enclosed volume once oriented outward (cubic file units) if closed and
        orientable, else None.
    """

    n_faces: int
    face_ranges: str
    closed: bool
    volume: float | None

    def to_dict(self) -> dict:
        return {
            "n_faces": self.n_faces,
            "face_ranges": self.face_ranges,
            "closed": self.closed,
            "volume": self.volume,
        }


@dataclass(frozen=True, eq=False)
class SurfaceReport:
    """What :func:`surface_report` found (lengths in file units).

    ``oriented`` is about the surface as given (neighbours agree across every manifold edge);
    ``outward`` is whether every closed component as given has positive signed volume (None
    if none is closed); ``volume`` is the enclosed volume after orienting outward, None unless
    every component is closed and orientable. Loops follow the outward-oriented faces.
    """

    n_vertices: int
    n_unused_vertices: int
    n_faces: int
    n_source_faces: int
    components: tuple[ComponentInfo, ...]
    loops: tuple[LoopInfo, ...]
    n_boundary_edges: int
    n_non_manifold_edges: int
    n_non_manifold_vertices: int
    n_degenerate_faces: int
    area: float
    orientable: bool
    oriented: bool
    outward: bool | None
    volume: float | None
    bounds: np.ndarray

    @property
    def n_components(self) -> int:
        return len(self.components)

    @property
    def n_boundary_loops(self) -> int:
        return len(self.loops)

    @property
    def closed(self) -> bool:
        return self.n_boundary_edges == 0

    @property
    def manifold(self) -> bool:
        return self.n_non_manifold_edges == 0 and self.n_non_manifold_vertices == 0

    @property
    def watertight(self) -> bool:
        return self.closed and self.manifold

    def to_dict(self) -> dict:
        """JSON-ready dictionary (lists and Python scalars only)."""
        return {
            "n_vertices": self.n_vertices,
            "n_unused_vertices": self.n_unused_vertices,
            "n_faces": self.n_faces,
            "n_source_faces": self.n_source_faces,
            "n_components": self.n_components,
            "components": [c.to_dict() for c in self.components],
            "n_boundary_loops": self.n_boundary_loops,
            "loops": [loop.to_dict() for loop in self.loops],
            "n_boundary_edges": self.n_boundary_edges,
            "n_non_manifold_edges": self.n_non_manifold_edges,
            "n_non_manifold_vertices": self.n_non_manifold_vertices,
            "n_degenerate_faces": self.n_degenerate_faces,
            "area": self.area,
            "closed": self.closed,
            "manifold": self.manifold,
            "watertight": self.watertight,
            "orientable": self.orientable,
            "oriented": self.oriented,
            "outward": self.outward,
            "volume": self.volume,
            "bounds": self.bounds.tolist(),
        }

    def format(self, max_items: int = 20) -> str:
        """Multi-line human-readable summary (at most ``max_items`` components and loops)."""
        lo, hi = self.bounds
        yes = {True: "yes", False: "no", None: "n/a"}
        lines = [
            f"vertices: {self.n_vertices} ({self.n_unused_vertices} unused)",
            f"faces: {self.n_faces} triangles from {self.n_source_faces} file faces",
            f"bounds: [{lo[0]:.6g}, {lo[1]:.6g}, {lo[2]:.6g}] .. "
            f"[{hi[0]:.6g}, {hi[1]:.6g}, {hi[2]:.6g}]",
            f"area: {self.area:.6g}",
            f"components: {self.n_components}",
        ]
        for i, c in enumerate(self.components[:max_items]):
            vol = f", volume {c.volume:.6g}" if c.volume is not None else ""
            state = "closed" if c.closed else "open"
            lines.append(f"  {i}: {c.n_faces} faces, file faces {c.face_ranges}, {state}{vol}")
        if self.n_components > max_items:
            lines.append(f"  ... {self.n_components - max_items} more")
        lines.append(f"boundary loops: {self.n_boundary_loops}")
        for i, loop in enumerate(self.loops[:max_items]):
            c, n = loop.centroid, loop.normal
            lines.append(
                f"  {i}: {loop.n_vertices} vertices, perimeter {loop.perimeter:.6g}, "
                f"centroid [{c[0]:.6g}, {c[1]:.6g}, {c[2]:.6g}], "
                f"normal [{n[0]:.3f}, {n[1]:.3f}, {n[2]:.3f}], "
                f"planarity {loop.planarity:.3g}" + ("" if loop.simple else ", NOT simple")
            )
        if self.n_boundary_loops > max_items:
            lines.append(f"  ... {self.n_boundary_loops - max_items} more")
        lines += [
            f"non-manifold edges: {self.n_non_manifold_edges}",
            f"non-manifold vertices: {self.n_non_manifold_vertices}",
            f"degenerate faces: {self.n_degenerate_faces}",
            f"consistently oriented: {yes[self.oriented]}"
            + ("" if self.orientable else " (not orientable)"),
            f"outward: {yes[self.outward]}",
            f"watertight: {yes[self.watertight]}",
            "volume: " + (f"{self.volume:.10g}" if self.volume is not None else "n/a (open)"),
        ]
        return "\n".join(lines)


def surface_report(surface: Surface) -> SurfaceReport:
    """Topology and geometry summary of ``surface`` (see :class:`SurfaceReport`)."""
    faces, points = surface.faces, surface.points
    table = edge_table(faces)
    n_comp, comp = face_components(faces, table)
    orient = orient_faces(points, faces, table, (n_comp, comp))
    open_comp = np.zeros(n_comp, dtype=bool)
    open_comp[comp[table.boundary // 3]] = True
    good_comp = np.bincount(comp, weights=~orient.orientable, minlength=n_comp) == 0
    given = np.bincount(comp, weights=signed_volume_terms(points, faces), minlength=n_comp)
    fixed = np.bincount(comp, weights=signed_volume_terms(points, orient.faces), minlength=n_comp)
    order = np.argsort(comp, kind="stable")
    splits = np.cumsum(np.bincount(comp, minlength=n_comp))[:-1]
    components = tuple(
        ComponentInfo(
            n_faces=len(members),
            face_ranges=format_ranges(surface.face_source[members]),
            closed=not open_comp[c],
            volume=float(fixed[c]) if not open_comp[c] and good_comp[c] else None,
        )
        for c, members in enumerate(np.split(order, splits) if n_comp else [])
    )
    closed_comp = ~open_comp
    all_closed = n_comp > 0 and bool(closed_comp.all())
    return SurfaceReport(
        n_vertices=surface.n_points,
        n_unused_vertices=surface.n_points - len(np.unique(faces)),
        n_faces=surface.n_faces,
        n_source_faces=len(np.unique(surface.face_source)),
        components=components,
        loops=tuple(boundary_loops(points, orient.faces)),
        n_boundary_edges=len(table.boundary),
        n_non_manifold_edges=len(table.non_manifold),
        n_non_manifold_vertices=len(non_manifold_vertices(faces, table)),
        n_degenerate_faces=len(degenerate_faces(points, faces)),
        area=surface.area,
        orientable=bool(orient.orientable.all()),
        oriented=orient.consistent,
        outward=bool((given[closed_comp] > 0).all()) if closed_comp.any() else None,
        volume=float(fixed.sum()) if all_closed and good_comp.all() else None,
        bounds=surface.bounds if surface.n_points else np.zeros((2, 3)),
    )
