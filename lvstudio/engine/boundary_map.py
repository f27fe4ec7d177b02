"""The feature-aware map of the template's boundary onto the target.

1. **A sphere for the target** (:mod:`lvstudio.engine.sphere_map`): target vertices take the
   sphere positions of their closest points on a proxy (the template's boundary after
   placement and flow); flipped triangles are repaired and the embedding is made
   area-preserving, so that the template's evenly spread sphere points land evenly on the
   target.
2. **Rims as template edges**: each cap's rim (the loop where cap and wall meet) is a curve on
   that sphere. A closed path of template boundary edges is laid along it (shortest paths
   between the template vertices nearest to the curve), and its vertices are moved onto the
   curve, evenly by arc length. The paths cut the template's boundary into regions: the wall
   and one region per cap.
3. **Map and relax by region**: every template vertex goes to its sphere point's image on the
   target; a vertex whose image fell on the wrong side of a rim is pulled onto its own region;
   then each region is relaxed tangentially on its own part of the target (fold-protected),
   rim vertices fixed on the rim. Facets are tagged by region, so every cap facet lies on its
   cap.

The map is fold-free by construction (a composition of bijections), so it covers the whole
target, and the interior only has to follow a boundary motion that is, after the placement on
the inertia ellipsoid, mostly normal to it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .capping import triangle_quality
from .coverage import probes
from .distance import SurfaceDistance
from .flow import BoundaryTopology
from .optimize import relax_on_surface
from .sphere_map import (
    SphereLocator,
    equalise_areas,
    induced_embedding,
    map_to_target,
    unit,
    untangle_on_sphere,
)
from .surface import WALL, Surface, barycentric, face_cross, vertex_normals
from .target import Target

log = logging.getLogger(__name__)

#: A coverage pull is undone where it would leave a facet of mean ratio below this.
_COVER_QUALITY = 0.25
#: The coverage pulls stop after this many rounds without a smaller largest gap (it wanders
#: by a few per cent once the template's resolution is reached) and keep the best round.
_COVER_PATIENCE = 5
#: The fractions of the way to its probe that a pulled vertex tries, longest first.
_COVER_STEPS = (0.5, 0.25, 0.125)
#: Boundary vertices on target faces bent more than this stay put during quality optimisation.
_PIN_BEND = np.radians(15.0)
#: Rims closer than this many template edges keep a row of wall vertices between them: any
#: closer and one facet can span them. Edges are counted at the rims (:func:`_edge_at`), as the
#: graded templates are finer there than on average. Measured: the close-orifices variant's
#: rims are 0.84 edges apart on its graded 27.6k template (0.66 mean edges on the uniform
#: one); without the row a facet from rim to rim cut the ridge between them by 1.1 % of D
#: (1.5 % on the uniform one). The phantom's are 1.22 apart at 3.8k, where a row lowered the
#: coverage (2.1 -> 3.8 % of D) in the one orientation whose paths met.
_SPACE_BELOW = 1.0
#: Cost factor of a rim path's edges at another rim or next to it.
_AVOID = 20.0
#: Weight of the distance to the rim curve in the rim paths' edge costs (per edge length^2).
_RIM_PENALTY = 20.0
#: The template vertices within this many target length scales of a rim path (counted in
#: the template's edges at the rims) get more passes of tangential relaxation,
#: :data:`_RIM_RELAX` times the square of the band's width in edges (relaxation spreads like
#: diffusion): 12 edges and 58 passes on the phantom's graded 27.6k templates. The outcome
#: near the 160-degree cap's lip is sensitive to both. In trials on the uniform 27.6k template
#: (10 edges and 40 passes by default) 6-12 edges at 40 passes met every floor on every case,
#: 3 and 5 left a poor cell on the close-orifices variant (min quality 0.15, 0.03); 11 edges
#: and 48 passes left the 160-degree cap's smallest dihedral angle at 4.5 degrees.
_RIM_BAND = 0.23
_RIM_RELAX = 0.4


@dataclass(frozen=True, eq=False)
class BoundaryMap:
    """Where the template's boundary vertices go.

    Attributes
    ----------
    points : (nb, 3) float64, the mapped boundary vertices, on the target.
    region : (nb,) int32, the target tag each vertex lies on (a rim vertex: its cap's tag).
    rim : (nb,) bool, vertices laid on a rim.
    facet_tags : (b,) int32, the region of every boundary facet (wall 0, cap k).
    info : figures for the report.
    """

    points: np.ndarray
    region: np.ndarray
    rim: np.ndarray
    facet_tags: np.ndarray
    info: dict
    parts: _Regions | None = None
    #: (nb,) bool, vertices on strongly curved parts of the target (grooves, ridges), where
    #: sliding would carry them off the feature they were placed to cover
    pinned: np.ndarray | None = None

    def sliding(self, boundary_vertices: np.ndarray, n_points: int, offset: float = 0.0):
        """``(slide (n_points,) bool, projector)``: the boundary vertices that may slide
        during quality optimisation -- rim vertices along their rim curve, the others (but
        the pinned ones) on their region -- and the projector that keeps them there (and
        ``offset`` off the target)."""
        region = np.full(n_points, -1, np.int32)
        region[boundary_vertices] = self.region
        rim = np.zeros(n_points, bool)
        rim[boundary_vertices[self.rim]] = True
        slide = np.zeros(n_points, bool)
        slide[boundary_vertices[self.rim | ~self.pinned]] = True
        return slide, RegionProjector(self.parts, region, offset, rim)


def sliding_by_tags(
    target: Target,
    points: np.ndarray,
    facets: np.ndarray,
    facet_tags: np.ndarray,
    offset: float = 0.0,
    dist: SurfaceDistance | None = None,
):
    """:meth:`BoundaryMap.sliding` for a mesh whose facets are tagged already (a series frame
    that follows a reference fit): a vertex's region is its facets' tag, a vertex whose facets
    carry two tags is a rim vertex of the cap's (the larger) tag; ``points (n, 3)``."""
    n = len(points)
    hi = np.full(n, -1, np.int32)
    lo = np.full(n, np.iinfo(np.int32).max, np.int32)
    t = np.repeat(facet_tags.astype(np.int32), 3)
    np.maximum.at(hi, facets.ravel(), t)
    np.minimum.at(lo, facets.ravel(), t)
    on = hi >= 0
    rim = on & (lo != hi)
    parts = _Regions(target, dist)
    pinned = np.zeros(n, bool)
    pinned[on] = _pinned(target, parts, points[on])
    slide = on & (rim | ~pinned)
    return slide, RegionProjector(parts, hi, offset, rim)


def _pinned(target: Target, parts: _Regions, x: np.ndarray) -> np.ndarray:
    """(q,) bool: points ``x (q, 3)`` whose closest target face is bent more than
    :data:`_PIN_BEND` against a neighbour (a groove or ridge they were placed to cover)."""
    return face_bend(target.surface)[parts.whole.query(x).face] > _PIN_BEND


def template_sphere(points: np.ndarray) -> np.ndarray:
    """(q, 3) the template's own sphere positions of its (reference) boundary ``points``:
    radial projection after whitening by its inertia ellipsoid (exact for balls/spheroids)."""
    c = points.mean(axis=0)
    d = points - c
    w, v = np.linalg.eigh(d.T @ d / len(d))
    if np.linalg.det(v) < 0:  # a rotation, not a reflection: orientation must survive
        v[:, 0] = -v[:, 0]
    return unit((d @ v) / np.sqrt(w) @ v.T)


class _Regions:
    """The target split by tag, with one exact projector per part."""

    def __init__(self, target: Target, whole: SurfaceDistance | None = None):
        self.target = target
        surf = target.surface
        self.tags = np.unique(surf.face_tags)
        self._normals: dict[int, np.ndarray] = {}
        self.whole = whole if whole is not None else SurfaceDistance(surf)
        if len(self.tags) == 1:  # one part: it is the whole target
            self._dist = {int(self.tags[0]): self.whole}
        else:
            self._dist = {
                int(k): SurfaceDistance(Surface(surf.points, surf.faces[surf.face_tags == k]))
                for k in self.tags
            }

    def project(self, tag: int, offset: float = 0.0):
        """Closest points on part ``tag``, moved ``offset`` along the part's normal there (the
        barycentric blend of its area-weighted vertex normals: continuous across edges, so
        points with one closest point get one image)."""
        d = self._dist[int(tag)]
        part = d.surface

        def onto(p: np.ndarray) -> np.ndarray:
            res = d.query(p)
            if not offset:
                return res.closest
            tri = part.faces[res.face]
            bary = barycentric(res.closest, part.points[tri])
            n = unit(np.einsum("qi,qid->qd", bary, self._vertex_normals(int(tag))[tri]))
            return res.closest + offset * n

        return onto

    def project_rim(self, tag: int):
        """Closest points on the rim curve of cap ``tag`` (the closed polyline of its loop)."""
        cap = next(c for c in self.target.caps if c.tag == tag)
        a = self.target.surface.points[cap.loop]
        ab = np.roll(a, -1, axis=0) - a
        ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), np.finfo(float).tiny)

        def onto(p: np.ndarray) -> np.ndarray:
            # (q, m) segment parameters: a rim has a few hundred segments, and only the rim
            # vertices of poor cells slide, so all pairs are cheap.
            t = np.clip(np.einsum("qmi,mi->qm", p[:, None] - a, ab) / ab2, 0.0, 1.0)
            c = a + t[..., None] * ab
            best = np.argmin(((c - p[:, None]) ** 2).sum(axis=2), axis=1)
            return c[np.arange(len(p)), best]

        return onto

    def _vertex_normals(self, tag: int) -> np.ndarray:
        if tag not in self._normals:
            part = self._dist[tag].surface
            self._normals[tag] = vertex_normals(part.points, part.faces)
        return self._normals[tag]


class RegionProjector:
    """Projects each boundary vertex onto its own region of the target (``by_vertex``), for
    the optimiser's sliding boundary vertices; ``offset`` keeps the volume-matching offset.
    Vertices marked ``rim`` go onto their cap's rim curve instead, so that they slide along
    it and every facet stays on its own part."""

    by_vertex = True

    def __init__(
        self,
        parts: _Regions,
        region: np.ndarray,
        offset: float = 0.0,
        rim: np.ndarray | None = None,
    ):
        self.parts = parts
        self.region = region  # (n_mesh,) target tag of every boundary vertex, -1 inside
        self.rim = np.zeros(len(region), bool) if rim is None else rim  # (n_mesh,) bool
        self._onto = {int(k): parts.project(k, offset) for k in parts.tags}
        self._along = {int(c.tag): parts.project_rim(c.tag) for c in parts.target.caps}

    def __call__(self, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        out = np.array(points, dtype=np.float64)
        tags = self.region[vertices]
        rim = self.rim[vertices]
        for k in np.unique(tags):
            sel = (tags == k) & ~rim
            out[sel] = self._onto[int(k)](points[sel])
            sel = (tags == k) & rim
            if sel.any():
                out[sel] = self._along[int(k)](points[sel])
        return out


def map_boundary(
    target: Target,
    bnd: BoundaryTopology,
    u: np.ndarray,
    proxy: np.ndarray,
    *,
    equalise: int = 30,
    relax: int = 20,
    dist: SurfaceDistance | None = None,
    cover: int = 25,
) -> BoundaryMap:
    """Map the template's boundary (sphere positions ``u (nb, 3)``, topology ``bnd``) onto
    ``target`` through the target's sphere induced by ``proxy (nb, 3)``, the boundary's current
    positions near the target (see the module docstring). ``dist`` is the target's distance
    structure, if the caller has one already."""
    surf = target.surface
    s = induced_embedding(surf.points, proxy, u, bnd.local)
    s, flips = untangle_on_sphere(s, surf.faces)
    if equalise:  # never flips a triangle, so the embedding stays as valid as it is now
        s = equalise_areas(s, surf.faces, curvature_weighted_areas(surf), iterations=equalise)
    info = {"sphere_flips_left": flips}
    locator = SphereLocator(s, surf.faces)
    u = u.copy()
    rim = np.zeros(len(u), bool)
    rim_tag = np.zeros(len(u), np.int32)
    rim_edges = []
    # A copy: comparing a sparse matrix sorts its indices in place, and this one is cached
    # with the connectivity; its next product would then sum in another order.
    ring = (bnd.umbrella.copy() > 0).astype(np.float64)  # the 0/1 vertex adjacency
    # The edge length by which rims' spacing and band are counted: the template's at the rims.
    loops = [c.loop for c in target.caps]
    edge = (
        _edge_at(bnd, proxy, surf.points[np.concatenate(loops)]) if loops else bnd.mean_edge(proxy)
    )
    spaced = False
    for i, cap in enumerate(target.caps):
        avoid = np.zeros(len(u), bool)
        if _rims_closer_than(target, i, _SPACE_BELOW * edge):
            # A facet from rim to rim would cut the wall's ridge between them: this rim
            # keeps a row of wall vertices off the others.
            avoid = rim | (ring @ rim > 0)
            spaced = True
        path = _rim_path(bnd, u, s[cap.loop], avoid)
        if len(path) < 3:
            log.warning("cap %s: its rim is too small for the template to follow", cap.name)
            continue
        u[path] = _onto_curve(u[path], s[cap.loop])
        rim[path] = True
        rim_tag[path] = cap.tag
        rim_edges.append(np.sort(np.stack([path, np.roll(path, -1)], axis=1), axis=1))
    cuts = np.concatenate(rim_edges) if rim_edges else np.zeros((0, 2), np.int64)
    if spaced:  # the row between two rims goes midway
        between = _between_rims(ring, rim_tag, rim)
        on_rim = ring[between][:, rim]
        u[between] = unit(on_rim @ u[rim] / on_rim.sum(axis=1))
    facet_region = _facet_regions(bnd, u, cuts, locator, surf.face_tags)
    region = np.full(len(u), WALL, np.int32)
    for k in np.unique(facet_region):  # caps after the wall, so a cap's region wins at rims
        region[bnd.local[facet_region == k].ravel()] = k
    region[rim] = rim_tag[rim]
    x, face, _ = map_to_target(u, locator, surf.points)
    parts = _Regions(target, dist)
    wrong = (surf.face_tags[face] != region) & ~rim
    for k in np.unique(region[wrong]):
        sel = wrong & (region == k)
        x[sel] = parts.project(k)(x[sel])
    info["pulled_into_region"] = int(wrong.sum())
    apex = _apex_vertex(x, target, region, rim)
    held = rim.copy()  # what the coverage pulls may not move: the rims and the apex landmark
    if apex is not None:
        x[apex[0]] = surf.points[apex[1]]
        held[apex[0]] = True
    if relax:
        mapped = x
        for k in np.unique(region):
            mine = (region == k) & ~held
            x = relax_on_surface(x, bnd.local, parts.project(k), iterations=relax, fixed=~mine)
        x = _undo_turned_over(x, mapped, bnd.local, parts)
        # The rim paths were moved onto the rim curves by arc length, past the rows of wall
        # and cap vertices next to them; these take more passes to even out than the rest,
        # where more passes only round off the target's tips (the end-systolic apex: 0.8 ->
        # 1.2 % of D at 50 passes everywhere). The 160-degree cap's wall row stayed a facet
        # away from the lip's valley: its mapped boundary's largest gap was 1.4 % of D at 10
        # passes, 0.64 with these.
        # Their turned facets are undone on their own: undone together with the first passes'
        # (back to the sphere's image), the ridge between the rims of a rotated copy of the
        # phantom stayed uncovered at 3.8k (3.4 % of D against 2.0).
        rings = max(1, round(_RIM_BAND * target.length_scale / edge))
        band = rim.copy()
        for _ in range(rings):
            band |= ring @ band > 0
        passes = round(_RIM_RELAX * rings**2)
        evened = x
        for k in np.unique(region):
            mine = (region == k) & ~held & band
            x = relax_on_surface(x, bnd.local, parts.project(k), iterations=passes, fixed=~mine)
        x = _undo_turned_over(x, evened, bnd.local, parts)
        info["rim_band"] = {"edges": rings, "passes": passes}
    x, info["coverage"] = _cover(x, bnd.local, region, held, target, parts, cover)
    info["rim_vertices"] = int(rim.sum())
    info["regions"] = {int(k): int((facet_region == k).sum()) for k in np.unique(facet_region)}
    pinned = _pinned(target, parts, x)
    if apex is not None:
        pinned[apex[0]] = True
        info["apex"] = surf.points[apex[1]].tolist()
    info["pinned"] = int(pinned.sum())
    return BoundaryMap(x, region, rim, facet_region.astype(np.int32), info, parts, pinned)


def face_bend(surface: Surface) -> np.ndarray:
    """(k,) the largest angle between each face's normal and its neighbours', in radians."""
    from .topology import edge_table

    pairs = edge_table(surface.faces).partner_pairs() // 3
    n = surface.face_normals
    theta = np.arccos(np.clip(np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]]), -1, 1))
    worst = np.zeros(surface.n_faces)
    np.maximum.at(worst, pairs[:, 0], theta)
    np.maximum.at(worst, pairs[:, 1], theta)
    return worst


def curvature_weighted_areas(surface: Surface, bend: float = np.radians(20.0)) -> np.ndarray:
    """(k,) face areas times ``1 + (theta / bend)^2`` (``theta`` from :func:`face_bend`):
    curved parts of the target (grooves, ridges) get more of the template's vertices than
    their area alone would give them."""
    return surface.face_areas * (1.0 + (face_bend(surface) / bend) ** 2)


def _apex_vertex(x, target: Target, region, rim) -> tuple[int, int] | None:
    """``(template vertex, target vertex)`` for the apex landmark: the target's wall vertex
    farthest from the orifices' mean centroid (a capped LV's base), and the template's
    movable wall vertex nearest to it. ``None`` without caps (no base to measure from).

    A pointed apex (end-systole) is a single point of high curvature that an even spread of
    template vertices straddles; putting one vertex on it keeps the tip in the mesh.
    """
    if not target.caps:
        return None
    surf = target.surface
    base = np.mean([c.centroid for c in target.caps], axis=0)
    wall = np.unique(surf.faces[surf.face_tags == WALL])
    tip = wall[np.argmax(np.linalg.norm(surf.points[wall] - base, axis=1))]
    cand = np.flatnonzero((region == WALL) & ~rim)
    near = cand[np.argmin(np.linalg.norm(x[cand] - surf.points[tip], axis=1))]
    return int(near), int(tip)


def _cover(x, faces, region, held, target: Target, parts: _Regions, rounds: int):
    """Pull mesh vertices towards the parts of the target the mesh does not cover yet.

    Each target vertex farther than a tenth of a mean edge from the mesh attracts its nearest
    movable mesh vertex (``held`` ones -- rims, landmarks -- stay); attracted vertices move halfway,
    along the target (re-projected onto their own region), unless the move would turn a
    facet against its neighbours' or, in that round, against the target
    (:func:`_undo_turned_over`). Returns the positions and the largest gap per round.
    """
    surf = target.surface
    h = float(np.linalg.norm(x[faces] - np.roll(x[faces], 1, axis=1), axis=2).mean())
    movable = np.flatnonzero(~held)
    # The target's vertices and face centres (what the report's Hausdorff distance samples);
    # a target much finer than the template says nothing more: at most four per mesh vertex
    # (every k-th, deterministic).
    probe = probes(surf)
    every = max(1, len(probe) // (4 * len(x)))
    on, part = _probe_parts(surf, region)
    probe, on = probe[::every], on[::every]
    gaps = []
    back = SurfaceDistance(Surface(x, faces)).query(probe)
    gap, face = back.distance, back.face
    best, stalled, last = (np.inf, x), 0, x
    for _ in range(rounds):
        if x is not last:
            # A probe's distance to its last nearest facet grew by at most that facet's
            # largest corner move: that bounds where its nearest facet now is, and where the
            # bound is still covered it is not measured again.
            gap = gap + np.linalg.norm(x - last, axis=1)[faces[face]].max(axis=1)
            ask = np.flatnonzero(gap > 0.1 * h)  # ``gap`` is a new array; ``face`` ours alone
            if len(ask):
                again = SurfaceDistance(Surface(x, faces)).query(probe[ask])
                gap[ask], face[ask] = again.distance, again.face
        gaps.append(float(gap.max()))
        if gaps[-1] < best[0]:
            best, stalled = (gaps[-1], x), 0
        else:
            stalled += 1
        far = np.flatnonzero(gap > 0.1 * h)
        if not len(far) or stalled >= _COVER_PATIENCE:
            break
        pick, v = _distinct_nearest(x[movable], probe[far], gap[far], on[far], part[movable])
        far, v = far[pick], movable[v]
        pull = probe[far] - x[v]
        trial, pending = x.copy(), np.ones(len(v), bool)
        # Halfway, or a quarter or an eighth of the way for a vertex whose longer move folds
        # a facet or squeezes it below _COVER_QUALITY.
        for step in _COVER_STEPS:
            w = v[pending]
            trial[w] = x[w] + step * pull[pending]
            for k in np.unique(region[w]):
                sel = w[region[w] == k]
                trial[sel] = parts.project(k)(trial[sel])
            # Only the facets around this step's moves can have changed.
            moving = np.zeros(len(x), bool)
            moving[w] = True
            near = faces[moving[faces].any(axis=1)]
            bad = _folded(trial, near, x) | (triangle_quality(trial[near]) < _COVER_QUALITY)
            undo = np.zeros(len(x), bool)
            undo[near[bad].ravel()] = True
            pending &= undo[v]
            trial[v[pending]] = x[v[pending]]
            if not pending.any():
                break
        last, x = x, _undo_turned_over(trial, x, faces, parts)
    return best[1], gaps


def _probe_parts(surf: Surface, region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which probes (the target's vertices, then its face centres) lie on which part:
    ``(on (p, k) bool, part (n,) int)``, with ``part`` the column of each mesh vertex's
    ``region`` in ``on`` (-1 for a region the target has not). A face centre is on its face's
    part, a vertex on the part of every face around it (a rim vertex on both sides)."""
    tags, where = np.unique(surf.face_tags, return_inverse=True)
    on = np.zeros((surf.n_points + surf.n_faces, len(tags)), bool)
    on[surf.faces.ravel(), np.repeat(where, 3)] = True
    on[surf.n_points + np.arange(surf.n_faces), where] = True
    col = np.searchsorted(tags, region).clip(0, len(tags) - 1)
    return on, np.where(tags[col] == region, col, -1)


def _distinct_nearest(x, probes, gap, on, part, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """``(probe index, vertex index)`` pairs: each probe ``(m, 3)`` gets the nearest of its
    ``k`` nearest vertices ``x (n, 3)`` that no probe with a larger ``gap`` took, one on the
    probe's own part if there is one (``on``, ``part``: :func:`_probe_parts`); probes left
    with none are left out.

    A vertex nearest to several uncovered probes would move to their mean, which on a sharp
    tip lies between them, and the tip stays uncovered; one probe per vertex recruits the
    vertices behind it too.
    """
    _, near = cKDTree(x).query(probes, k=min(k, len(x)))
    near = near.reshape(len(probes), -1)
    taken = np.zeros(len(x), bool)
    pick, vert = [], []
    col = part[near]
    ok = (col >= 0) & np.take_along_axis(on, col.clip(0), axis=1)
    for i in np.argsort(-gap, kind="stable"):
        free = ~taken[near[i]]
        cand = near[i][free & ok[i]]
        if not len(cand):
            cand = near[i][free]
        if len(cand):
            taken[cand[0]] = True
            pick.append(i)
            vert.append(cand[0])
    return np.array(pick, np.int64), np.array(vert, np.int64)


def _undo_turned_over(x, before, faces, parts: _Regions) -> np.ndarray:
    """``x`` with the moves from ``before`` undone around the facets they turned against the
    target (:func:`_against`) or left poorer than ``_COVER_QUALITY`` (and than before); only
    facets with a moved vertex are looked at.

    Next to a rim at 90 degrees the coverage pulls, each turning a facet a little, turned
    facets over, and the interior extension then crawled through every increment to fold the
    cells behind them; the tangential relaxation slid wall vertices onto the rim between two
    rim vertices (facets of mean ratio 0.003 at 3.8k). Undoing a vertex turns or squeezes its
    other facets too, so this repeats.
    """
    x = x.copy()
    moved = (x != before).any(axis=1)
    t = np.flatnonzero(moved[faces].any(axis=1))
    was = _against(before, faces[t], parts)
    floor = np.minimum(triangle_quality(before[faces[t]]), _COVER_QUALITY)
    look = np.arange(len(t))  # the facets of t whose corners changed since the last look
    while len(look):
        f = faces[t[look]]
        harmed = (_against(x, f, parts) & ~was[look]) | (triangle_quality(x[f]) < floor[look])
        v = f[harmed].ravel()
        v = v[(x[v] != before[v]).any(axis=1)]
        if not len(v):
            break
        x[v] = before[v]
        undone = np.zeros(len(x), bool)
        undone[v] = True
        look = np.flatnonzero(undone[faces[t]].any(axis=1))
    return x


def _against(x, faces, parts: _Regions) -> np.ndarray:
    """(b,) facets whose normal is against the target's at the point nearest their centre
    (:meth:`SurfaceDistance.normals`: well defined where that point is on an edge)."""
    return (
        np.einsum("ij,ij->i", _normals(x, faces), parts.whole.normals(x[faces].mean(axis=1))) <= 0
    )


def _normals(x, faces) -> np.ndarray:
    """(b, 3) unit normals of the facets ``faces`` at ``x``."""
    return unit(face_cross(x, faces))


def _folded(x, faces, before) -> np.ndarray:
    """(b,) facets whose normal turned by more than 37 degrees (cosine 0.8) from ``before``,
    or that collapsed (no normal)."""
    with np.errstate(invalid="ignore"):  # a collapsed facet's normal is nan
        return ~(np.einsum("ij,ij->i", _normals(x, faces), _normals(before, faces)) >= 0.8)


def _rims_closer_than(target: Target, i: int, gap: float) -> bool:
    """Whether cap ``i``'s rim comes within ``gap`` of an earlier cap's rim (on the target)."""
    loop = target.surface.points[target.caps[i].loop]
    return any(
        cKDTree(target.surface.points[c.loop]).query(loop)[0].min() < gap for c in target.caps[:i]
    )


def _between_rims(ring: sp.csr_matrix, rim_tag: np.ndarray, rim: np.ndarray) -> np.ndarray:
    """(nb,) bool, the vertices off the rims with neighbours on two different rims."""
    tags = np.unique(rim_tag[rim])
    if len(tags) < 2:
        return np.zeros(len(rim), bool)
    touch = np.stack([ring @ (rim & (rim_tag == t)) > 0 for t in tags], axis=1)
    return ~rim & (touch.sum(axis=1) >= 2)


def _edge_at(bnd: BoundaryTopology, xb: np.ndarray, points: np.ndarray) -> float:
    """Mean length of the boundary edges (at positions ``xb (nb, 3)``) that touch the vertices
    nearest to ``points (k, 3)``."""
    near = np.zeros(len(xb), bool)
    near[cKDTree(xb).query(points)[1]] = True
    e = _edges(bnd)
    e = e[near[e].any(axis=1)]
    return float(np.linalg.norm(xb[e[:, 0]] - xb[e[:, 1]], axis=1).mean())


def _edges(bnd: BoundaryTopology) -> np.ndarray:
    f = bnd.local
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _rim_path(
    bnd: BoundaryTopology, u: np.ndarray, curve: np.ndarray, avoid: np.ndarray
) -> np.ndarray:
    """A simple closed path of template vertices along the spherical polyline ``curve``,
    off the vertices ``avoid (nb,) bool`` (the other rims and their neighbours)."""
    e = _edges(bnd)
    length = np.linalg.norm(u[e[:, 0]] - u[e[:, 1]], axis=1)
    h = float(length.mean())
    dense = _resample(curve, h / 4)
    off, _ = cKDTree(dense).query(0.5 * (u[e[:, 0]] + u[e[:, 1]]))
    w = length * (1.0 + _RIM_PENALTY * (off / h) ** 2)
    w[avoid[e].any(axis=1)] *= _AVOID
    n = len(u)
    G = sp.coo_matrix(
        (np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    ).tocsr()
    allowed = np.flatnonzero(~avoid)
    seeds = allowed[cKDTree(u[allowed]).query(_resample(curve, h))[1]]
    seeds = seeds[np.r_[True, seeds[1:] != seeds[:-1]]]
    if len(seeds) > 1 and seeds[0] == seeds[-1]:
        seeds = seeds[:-1]
    if len(seeds) < 3:
        return seeds
    # A leg between two seeds is a few edges, or a detour round the avoided vertices; the
    # search stops there, and a leg not reached by then is searched for on the whole graph.
    reach = 40 * h * (_AVOID if avoid.any() else 1.0)
    length, pred = dijkstra(G, indices=seeds, return_predecessors=True, limit=reach)
    walk: list[int] = []
    for i, a in enumerate(seeds):
        b = seeds[(i + 1) % len(seeds)]
        back = (
            pred[i]
            if np.isfinite(length[i, b])
            else dijkstra(G, indices=a, return_predecessors=True)[1]
        )
        leg = [b]
        while leg[-1] != a:
            leg.append(back[leg[-1]])
        walk += leg[::-1][:-1]
    return _no_ear(_simple_cycle(np.array(walk)), bnd.local)


def _simple_cycle(walk: np.ndarray) -> np.ndarray:
    """The closed walk without repeated vertices: at a vertex it passes twice, the walk is two
    loops, and the shorter one (an excursion) is dropped. Which loop is the excursion is not
    which one comes first: where the walk's last leg passes a vertex of its first, dropping the
    part in between left a path of two vertices round a whole mitral rim (phantom frame 6)."""
    out = [int(v) for v in walk]
    while True:
        seen: dict[int, int] = {}
        for j, v in enumerate(out):
            if v in seen:
                break
            seen[v] = j
        else:
            return np.array(out, dtype=np.int64)
        i = seen[v]
        # Drop out[i + 1 : j + 1] (the loop since the first visit), or keep only it.
        out = out[i:j] if 2 * (j - i) > len(out) else out[: i + 1] + out[j + 1 :]


def _no_ear(path: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The cycle with its *ears* cut: where three consecutive path vertices span one template
    triangle, the middle one is dropped (the path takes the triangle's third edge). Laid on
    the rim, an ear would flatten that triangle into a segment of the rim."""
    tri = {tuple(sorted(f)) for f in faces.tolist()}
    path = list(path)
    changed = True
    while changed and len(path) > 3:
        changed = False
        for i in range(len(path)):
            a, b, c = path[i - 1], path[i], path[(i + 1) % len(path)]
            if tuple(sorted((a, b, c))) in tri:
                del path[i]
                changed = True
                break
    return np.array(path, dtype=np.int64)


def _resample(curve: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` along the closed polyline ``curve (m, 3)``."""
    closed = np.vstack([curve, curve[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    t = np.r_[0.0, np.cumsum(seg)]
    n = max(int(np.ceil(t[-1] / spacing)), 3)
    q = np.linspace(0.0, t[-1], n, endpoint=False)
    return np.stack([np.interp(q, t, closed[:, d]) for d in range(3)], axis=1)


def _onto_curve(path_u: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """The path's vertices moved onto the closed curve, evenly by arc length, keeping their
    order and the curve's direction."""
    closed = np.vstack([curve, curve[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    t = np.r_[0.0, np.cumsum(seg)]
    total = t[-1]
    dense = _resample(curve, total / (20 * len(curve)))
    _, idx = cKDTree(dense).query(path_u)
    tau = idx / len(dense)  # each path vertex's nearest curve parameter in [0, 1)
    # The path's direction along the curve: the sign of its mean parameter step.
    steps = (np.diff(np.r_[tau, tau[:1]]) + 0.5) % 1.0 - 0.5
    direction = 1.0 if steps.sum() >= 0 else -1.0
    k = np.arange(len(path_u)) / len(path_u)
    start = (tau - direction * k) % 1.0
    # Circular mean of the start so one outlier cannot shift the whole path.
    phase = np.angle(np.exp(2j * np.pi * start).mean()) / (2 * np.pi) % 1.0
    q = ((phase + direction * k) % 1.0) * total
    return unit(np.stack([np.interp(q, t, closed[:, d]) for d in range(3)], axis=1))


def _facet_regions(bnd, u, cuts, locator: SphereLocator, face_tags) -> np.ndarray:
    """(b,) tag of every template boundary facet: components of the facets not joined across a
    rim edge, each tagged by the target tag most of its facets' centres fall on."""
    f = bnd.local
    nf = len(f)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(he, axis=1)
    owner = np.tile(np.arange(nf), 3)
    order = np.lexsort((key[:, 1], key[:, 0]))
    k_sorted = key[order]
    same = (k_sorted[1:] == k_sorted[:-1]).all(axis=1)
    a, b = owner[order][:-1][same], owner[order][1:][same]
    e = k_sorted[:-1][same]
    n = len(u)
    cut = np.isin(e[:, 0] * n + e[:, 1], cuts[:, 0] * n + cuts[:, 1])
    G = sp.coo_matrix((np.ones(int((~cut).sum())), (a[~cut], b[~cut])), shape=(nf, nf))
    n_comp, comp = connected_components(G, directed=False)
    face, _ = locator.locate(unit(u[f].mean(axis=1)))
    tag_of_facet = face_tags[face]
    comp_tag = np.zeros(n_comp, np.int64)
    for c in range(n_comp):
        comp_tag[c] = np.bincount(tag_of_facet[comp == c]).argmax()
    return comp_tag[comp]
