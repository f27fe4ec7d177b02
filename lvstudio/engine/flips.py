"""Topological improvement of the poorest cells: edge removal, face removal (2-3) and edge
contraction.

Moving vertices cannot mend a cell whose shape is fixed by its connectivity. An example is a
sliver on a flat stretch of the boundary, across an edge that only two cells share: its
vertices are held on the target, and no position of them inside the target unflattens it.
Another is two interior vertices crowded into a narrow wedge of the target, whose every
shared cell is flat. Replacing the cells round one of its edges or faces by a better set
(Shewchuk, "Two discrete optimization algorithms for the topological improvement of
tetrahedral meshes", 2002; Klingner & Shewchuk, "Aggressive tetrahedral mesh improvement",
2007), or merging an interior vertex into a neighbour, can. A change is taken only if the
worst of its new cells is better than the worst of the cells it replaces, so the minimum
quality cannot fall. Only contractions move a vertex (the merged one, to the edge's
midpoint, when both ends are interior); the vertex merged away is left in no cell
(:meth:`~lvstudio.engine.tetmesh.TetMesh.compacted` drops it).

Edge removal. The ``m`` cells round an edge ``ab`` are ``(a, b, c_i, c_{i+1})`` for the
consecutive vertices of its link: a cycle ``c_0 .. c_{m-1}`` if ``ab`` is interior, a path
``c_0 .. c_m`` if it is on the boundary. They are replaced by the cells ``(a, p, q, r)`` and
``(b, q, p, r)`` of every triangle ``p < q < r`` (positions along the link) of a
triangulation of the link polygon; the best triangulation (largest minimum quality) is found
by dynamic programming over the polygon's sub-chains. The same rule covers both cases: for a
path, the triangle on the closing side ``c_m c_0`` gives the new boundary facets
``(a, c_0, c_m)`` and ``(b, c_0, c_m)``; a lone cell on a boundary edge (``m = 1``) goes
without replacement.

A boundary edge is removed only where its two facets have the same tag and are within
:data:`~lvstudio.engine.tolerances.TOL` ``.flip_crease`` of coplanar, and the new facets are
too. The surface then keeps its regions, its rims and, to within that angle, its shape.

Face removal. The two cells on an interior face ``pqr``, with apexes ``d`` and ``e``, become
the three cells round the new edge ``de``.

Edge contraction. Interior vertex ``v`` is merged into its neighbour ``u`` where the links
of ``u`` and ``v`` meet exactly in the link of ``uv`` (the link condition), so that the
merged star fills the region of the two stars once.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .tetmesh import TetMesh, mean_ratio
from .tolerances import TOL

#: Edges with more cells round them than this are not removed (a link polygon of 8 or more
#: vertices rarely has a triangulation better than its cells, and the search grows as m^3).
MAX_RING = 7


def _even_permutations() -> list[tuple[int, ...]]:
    def inversions(p):
        return sum(p[i] > p[j] for i, j in itertools.combinations(range(4), 2))

    return [p for p in itertools.permutations(range(4)) if inversions(p) % 2 == 0]


# For local vertices (i, j) of a cell: the other two (k, l) with (i, j, k, l) an even
# permutation, so that the cell is (v_i, v_j, v_k, v_l) with its orientation.
_AFTER_PAIR = {p[:2]: p[2:] for p in _even_permutations()}
# For local vertex l: the face (i, j, k) with (i, j, k, l) an even permutation.
_FACE_BEFORE = {p[3]: p[:3] for p in _even_permutations() if p[0] == min(p[:3])}


@dataclass(frozen=True)
class FlipInfo:
    """What :func:`flip_poor_cells` did: the changes taken (edge removals, of them on the
    boundary, face removals, contractions), the rounds, and the minimum quality before and
    after."""

    edges: int
    boundary_edges: int
    faces: int
    contractions: int
    rounds: int
    min_before: float
    min_after: float

    @property
    def flips(self) -> int:
        return self.edges + self.faces + self.contractions

    def to_dict(self) -> dict:
        return {
            "flips": self.flips,
            "edge_removals": self.edges,
            "boundary_edge_removals": self.boundary_edges,
            "face_removals": self.faces,
            "contractions": self.contractions,
            "rounds": self.rounds,
            "min_quality_before": self.min_before,
            "min_quality_after": self.min_after,
        }


class _Cells:
    """The cells while they are being flipped: removed cells are marked dead, new ones are
    appended, and each vertex keeps the cells it had at the start (``ptr``/``order``, CSR)
    and those it gained (``gained``)."""

    def __init__(self, points: np.ndarray, tets: np.ndarray, facets: np.ndarray, tags):
        self.points = points.copy()
        self.inside = np.ones(len(points), dtype=bool)
        self.inside[facets.ravel()] = False
        self.tets = tets.copy()
        self.q = mean_ratio(points, tets)
        self.alive = np.ones(len(tets), dtype=bool)
        by_vertex = np.argsort(tets.ravel(), kind="stable")
        self.order = by_vertex // 4
        self.ptr = np.searchsorted(tets.ravel()[by_vertex], np.arange(len(points) + 1))
        self.gained: dict[int, list[int]] = {}
        # A cell's flips depend only on the cells round its vertices: each vertex's stamp is
        # the count of flips when its cells last changed, each cell's the count when it was
        # last tried, so a cell whose neighbourhood has not changed is not tried again.
        self.flips = 0
        self.changed = np.zeros(len(points), dtype=np.int64)
        self.tried: dict[int, int] = {}
        self.tags = dict(zip(_keys(facets), np.asarray(tags).tolist(), strict=True))
        # Each vertex's living cells and link, as last computed: a poor cell's changes look
        # at its four vertices' stars a dozen times over. Dropped when the vertex's cells change.
        self._stars: dict[int, np.ndarray] = {}
        self._links: dict[int, tuple[set, set, set]] = {}

    def cell(self, c: int) -> tuple[int, ...]:
        return tuple(self.tets[c].tolist())

    def star(self, v: int) -> np.ndarray:
        """The living cells round vertex ``v``, ascending."""
        if v not in self._stars:
            cand = self.order[self.ptr[v] : self.ptr[v + 1]]
            if v in self.gained:
                cand = np.concatenate([cand, self.gained[v]])
            self._stars[v] = np.sort(cand[self.alive[cand]])
        return self._stars[v]

    def around(self, *vertices: int) -> list[int]:
        """The living cells that have every one of ``vertices``, ascending."""
        cand = self.star(vertices[0])
        if len(vertices) > 1:
            rows = self.tets[cand]
            keep = np.ones(len(cand), dtype=bool)
            for v in vertices[1:]:
                keep &= (rows == v).any(axis=1)
            cand = cand[keep]
        return cand.tolist()

    def link(self, v: int) -> tuple[set, set, set]:
        """The vertices, edges and triangles of the link of vertex ``v``."""
        if v not in self._links:
            tris = {frozenset(self.cell(c)) - {v} for c in self.star(v).tolist()}
            edges = {frozenset(e) for t in tris for e in itertools.combinations(t, 2)}
            self._links[v] = set().union(*tris), edges, tris
        return self._links[v]

    def untried(self, c: int) -> bool:
        """Whether cell ``c`` has not been tried since its neighbourhood last changed."""
        return self.tried.get(c, -1) < self.changed[self.tets[c]].max()

    def replace(self, old: list[int], new: np.ndarray, q: np.ndarray) -> None:
        """Cells ``new (k, 4)`` of quality ``q (k,)`` in place of the cells ``old``."""
        self.flips += 1
        # Every vertex of the new cells is one of the old cells' vertices.
        touched = self.tets[old].ravel()
        self.changed[touched] = self.flips
        for v in set(touched.tolist()):
            self._stars.pop(v, None)
            self._links.pop(v, None)
        self.alive[old] = False
        first = len(self.tets)
        self.tets = np.concatenate([self.tets, new])
        self.q = np.concatenate([self.q, q])
        self.alive = np.concatenate([self.alive, np.ones(len(new), dtype=bool)])
        for c, t in enumerate(new.tolist(), start=first):
            for v in t:
                self.gained.setdefault(v, []).append(c)

    def living(self) -> np.ndarray:
        return self.tets[self.alive]


def _keys(facets: np.ndarray) -> list[tuple[int, ...]]:
    """The facets ``(b, 3)`` as sorted vertex tuples, the keys of the tags."""
    return list(map(tuple, np.sort(facets, axis=1).tolist()))


def _quality(points: np.ndarray, cells: np.ndarray, moved=None) -> np.ndarray:
    """(k,) mean ratio of a few ``cells (k, 4)`` (with vertex ``moved[0]`` at ``moved[1]``),
    computed on their own corners (:func:`mean_ratio` lays out all of ``points`` first)."""
    corners = points[cells.ravel()]
    if moved is not None:
        corners[cells.ravel() == moved[0]] = moved[1]
    return mean_ratio(corners, np.arange(cells.size).reshape(-1, 4))


def _edge_link(cells: _Cells, ring: list[int], a: int, b: int) -> tuple[list[int], bool] | None:
    """The link of edge ``ab`` in order (``(a, b, c_i, c_{i+1})`` positive for every ``i``) and
    whether it is closed; None where the ring is not one cycle or one path."""
    succ = {}
    for c in ring:
        t = cells.cell(c)
        k, m = _AFTER_PAIR[(t.index(a), t.index(b))]
        if t[k] in succ:
            return None
        succ[t[k]] = t[m]
    starts = set(succ) - set(succ.values())
    if len(starts) > 1:
        return None
    closed = not starts
    start = min(succ) if closed else starts.pop()
    path = [start]
    while path[-1] in succ and len(path) <= len(ring):
        path.append(succ[path[-1]])
    if closed:
        if path[-1] != start:
            return None
        path.pop()
    return (path, closed) if len(path) == len(ring) + (not closed) else None


def _best_triangulation(points: np.ndarray, a: int, b: int, link: list[int]):
    """The triangulation of the polygon ``link`` whose cells ``(a, p, q, r)``,
    ``(b, q, p, r)`` have the largest minimum quality: ``(that minimum, (k, 4) cells, (k,)
    their qualities)``."""
    m = len(link)
    trip = [(i, k, j) for i in range(m) for k in range(i + 1, m) for j in range(k + 1, m)]
    idx = np.array(trip)
    c = np.asarray(link)[idx]
    top = np.column_stack([np.full(len(c), a), c[:, 0], c[:, 1], c[:, 2]])
    bottom = np.column_stack([np.full(len(c), b), c[:, 1], c[:, 0], c[:, 2]])
    q_tb = _quality(points, np.concatenate([top, bottom])).reshape(2, -1)
    q_of = {t: float(v) for t, v in zip(trip, q_tb.min(axis=0), strict=True)}
    best: dict[tuple[int, int], tuple[float, int]] = {}
    for span in range(2, m):
        for i in range(m - span):
            j = i + span
            best[(i, j)] = max(
                (
                    min(
                        q_of[(i, k, j)],
                        best[(i, k)][0] if k - i > 1 else np.inf,
                        best[(k, j)][0] if j - k > 1 else np.inf,
                    ),
                    k,
                )
                for k in range(i + 1, j)
            )
    tris = []
    stack = [(0, m - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = best[(i, j)][1]
        tris.append((i, k, j))
        stack += [(i, k), (k, j)]
    sel = np.array([trip.index(t) for t in sorted(tris)])
    cells = np.concatenate([top[sel], bottom[sel]])
    return best[(0, m - 1)][0], cells, q_tb[:, sel].ravel()


@dataclass
class _Flip:
    """One change: cells ``old`` become ``new`` of quality ``q``, raising their minimum by
    ``gain``."""

    old: list[int]
    new: np.ndarray
    q: np.ndarray
    gain: float
    #: the boundary facets made (with their tags) and removed
    facets: dict[tuple[int, ...], int]
    gone: list[tuple[int, ...]]
    kind: str
    #: a vertex that moves, and where to (a contraction's)
    moved: tuple[int, np.ndarray] | None = None


def _outward(points: np.ndarray, tri, inside: int) -> np.ndarray:
    """The unit normal of triangle ``tri`` pointing away from vertex ``inside``."""
    p = points[list(tri)]
    n = np.cross(p[1] - p[0], p[2] - p[0])
    n /= max(np.linalg.norm(n), np.finfo(float).tiny)
    return -n if np.dot(n, points[inside] - p[0]) > 0 else n


def _new_edges_free(cells: _Cells, link: list[int], closed: bool, new: np.ndarray) -> bool:
    """Whether no edge that ``new`` adds between link vertices is already in the mesh."""
    adjacent = {frozenset(e) for e in zip(link, link[1:] + link[:1] * closed, strict=False)}
    on_link = set(link)
    for t in new:
        for u, v in itertools.combinations(t, 2):
            new_edge = u in on_link and v in on_link and frozenset((u, v)) not in adjacent
            if new_edge and cells.around(u, v):
                return False
    return True


def _edge_removal(cells: _Cells, a: int, b: int) -> _Flip | None:
    """The best removal of edge ``ab``, if it raises the worst of the cells round it."""
    ring = cells.around(a, b)
    if len(ring) > MAX_RING:
        return None
    found = _edge_link(cells, ring, a, b)
    if found is None:
        return None
    link, closed = found
    old_min = float(cells.q[ring].min())
    if closed and len(ring) < 3:
        return None
    if len(link) >= 3:
        new_min, new, q = _best_triangulation(cells.points, a, b, link)
    else:
        new_min, new, q = np.inf, np.zeros((0, 4), dtype=np.int64), np.zeros(0)
    if new_min <= old_min + TOL.flip_gain or not _new_edges_free(cells, link, closed, new):
        return None
    facets, gone = {}, []
    if not closed:
        facets = _boundary_facets_after(cells, a, b, link, new)
        if facets is None:
            return None
        gone = [tuple(sorted((a, b, c))) for c in (link[0], link[-1])]
    kind = "edge" if closed else "boundary edge"
    return _Flip(ring, new, q, new_min - old_min, facets, gone, kind)


def _boundary_facets_after(cells, a, b, link, new) -> dict | None:
    """The tags of the two boundary facets that removing boundary edge ``ab`` makes, if the
    facets it removes share a tag and all four are within the crease angle of coplanar."""
    first, last = link[0], link[-1]
    old = [tuple(sorted((a, b, first))), tuple(sorted((a, b, last)))]
    tag = {cells.tags.get(f) for f in old}
    if len(tag) != 1 or None in tag:
        return None
    made = [tuple(sorted((a, first, last))), tuple(sorted((b, first, last)))]
    if any(f in cells.tags for f in made):
        return None
    pts = cells.points
    # Old facets point away from their cell's fourth vertex, new ones from the fourth vertex
    # of the new cell they bound; where the one cell round ab goes and none is made, the new
    # facets point where it was, towards b and a.
    normals = [
        _outward(pts, (a, b, first), link[1]),
        _outward(pts, (a, b, last), link[-2]),
    ]
    for apex, other in ((a, b), (b, a)):
        cell = next((t for t in new.tolist() if {apex, first, last} <= set(t)), None)
        if cell is None:
            normals.append(-_outward(pts, (apex, first, last), other))
        else:
            inside = next(v for v in cell if v not in (apex, first, last))
            normals.append(_outward(pts, (apex, first, last), inside))
    n = np.array(normals)
    if (n @ n.T).min() < np.cos(np.radians(TOL.flip_crease)):
        return None
    return dict.fromkeys(made, tag.pop())


def _face_removal(cells: _Cells, c: int, d: int) -> _Flip | None:
    """The 2-3 flip of cell ``c``'s face opposite vertex ``d``, if it raises both cells'
    worst."""
    t = cells.cell(c)
    p, q, r = (t[i] for i in _FACE_BEFORE[t.index(d)])
    other = [x for x in cells.around(p, q, r) if x != c]
    if len(other) != 1:
        return None
    e = next(v for v in cells.cell(other[0]) if v not in (p, q, r))
    if cells.around(d, e):
        return None
    new = np.array([(y, x, d, e) for x, y in ((p, q), (q, r), (r, p))], dtype=np.int64)
    qn = _quality(cells.points, new)
    old_min = float(min(cells.q[c], cells.q[other[0]]))
    if qn.min() <= old_min + TOL.flip_gain:
        return None
    return _Flip([c, other[0]], new, qn, float(qn.min()) - old_min, {}, [], "face")


def _contraction(cells: _Cells, u: int, v: int) -> _Flip | None:
    """Interior vertex ``v`` merged into ``u``: at ``u``, or half way if ``u`` is interior too.

    Taken only where the links of ``u`` and ``v`` meet in the link of the edge (the link
    condition: the merged vertex's cells then fill the same region once over).
    """
    if not cells.inside[v]:
        return None
    star_u, star_v = cells.around(u), cells.around(v)
    both = set(star_u) & set(star_v)
    vu, eu, tu = cells.link(u)
    vv, ev, tv = cells.link(v)
    ring = [frozenset(cells.cell(c)) - {u, v} for c in both]
    if (vu & vv) != set().union(*ring) or (eu & ev) != set(ring) or (tu & tv):
        return None
    kept = [cells.cell(c) for c in star_u if c not in both]
    moved = [tuple(u if w == v else w for w in cells.cell(c)) for c in star_v if c not in both]
    new = np.array(kept + moved, dtype=np.int64)
    old = sorted(set(star_u) | set(star_v))
    old_min = float(cells.q[old].min())
    places = [cells.points[u]]
    if cells.inside[u]:
        places.append(0.5 * (cells.points[u] + cells.points[v]))
    x, q = max(((x, _quality(cells.points, new, (u, x))) for x in places), key=lambda p: p[1].min())
    if q.min() <= old_min + TOL.flip_gain:
        return None
    return _Flip(old, new, q, float(q.min()) - old_min, {}, [], "contraction", (u, x))


def _best_flip(cells: _Cells, c: int) -> _Flip | None:
    """Of every change round cell ``c`` (its edges, faces and contractions), the one that
    raises the worst of the cells it replaces most."""
    t = cells.cell(c)
    found = [_edge_removal(cells, a, b) for a, b in itertools.combinations(t, 2)]
    found += [_face_removal(cells, c, d) for d in t]
    found += [_contraction(cells, a, b) for a, b in itertools.permutations(t, 2)]
    found = [f for f in found if f is not None]
    return max(found, key=lambda f: f.gain, default=None)


def flip_poor_cells(
    mesh: TetMesh, facet_tags: np.ndarray, below: float, rounds: int = 4
) -> tuple[TetMesh, np.ndarray, FlipInfo]:
    """Flip round the cells of quality below ``below`` while that raises their quality, for
    at most ``rounds`` passes over them (poorest first).

    ``facet_tags (b,)`` are the tags of ``mesh.boundary_facets()``. Returns the mesh (the
    same vertices, contracted ones moved or left unused; new cells), the tags of its
    boundary facets and what was done; ``mesh`` itself if nothing was.
    """
    cells = _Cells(mesh.points, mesh.tets, mesh.boundary_facets(), facet_tags)
    before = float(cells.q.min())
    counts = {"edge": 0, "boundary edge": 0, "face": 0, "contraction": 0}
    done = 0
    while done < rounds:
        done += 1
        poor = np.flatnonzero(cells.alive & (cells.q < below))
        poor = poor[np.argsort(cells.q[poor], kind="stable")].tolist()
        taken = 0
        for c in poor:
            if not (cells.alive[c] and cells.untried(c)):
                continue
            cells.tried[c] = cells.flips
            flip = _best_flip(cells, c)
            if flip is None:
                continue
            if flip.moved is not None:
                cells.points[flip.moved[0]] = flip.moved[1]
            cells.replace(flip.old, flip.new, flip.q)
            for f in flip.gone:
                del cells.tags[f]
            cells.tags.update(flip.facets)
            counts[flip.kind] += 1
            taken += 1
        if not taken:
            break
    out = TetMesh(cells.points, cells.living()) if sum(counts.values()) else mesh
    facets = out.boundary_facets()
    tags = np.array([cells.tags[k] for k in _keys(facets)], dtype=np.int32)
    q = cells.q[cells.alive].min()
    info = FlipInfo(
        counts["edge"] + counts["boundary edge"],
        counts["boundary edge"],
        counts["face"],
        counts["contraction"],
        done,
        before,
        float(q),
    )
    return out, tags, info
