"""Mesh quality optimisation: untangling, quality smoothing and tangential surface relaxation.

Each free vertex solves a small local problem: move it to lower the sum, over its incident
cells, of the inverse mean ratio ``1/mu`` (Knupp's mean-ratio energy). Vertices that share no
cell do not interact, so the free vertices are split into independent sets (a greedy colouring,
computed set-parallel in the Jones–Plassmann way) and all vertices of one set take a damped
Newton step at once. A vertex accepts a step only if its energy decreases and the minimum
quality of its cells does not, so smoothing can neither invert a cell nor lower the global
minimum quality.

The local problem is cheap because, for a vertex at ``x0 + y`` and one incident cell whose other
vertices are ``a, b, c`` (relative to ``x0``, ordered so that the cell is positive), six times
the signed volume is affine in ``y`` and the sum of the squared edge lengths quadratic::

    6 V(y) = a . (b x c) - y . N,          N = a x b + b x c + c x a
    L(y)   = 3 |y|^2 - 2 (a + b + c) . y + |a|^2 + |b|^2 + |c|^2 + |a-b|^2 + |b-c|^2 + |c-a|^2
    1/mu   = L / (12 (3 V)^(2/3))

so every trial position costs a few flops per incident cell. Untangling replaces ``V`` by
``h(V) = (V + sqrt(V^2 + 4 delta^2)) / 2`` (Escobar et al., "Simultaneous untangling and
smoothing of tetrahedral meshes", 2003), which is positive for inverted cells too, so the same
energy pulls inverted cells back to positive volume.
"""

from __future__ import annotations

import itertools
import logging
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ._arrays import ramp
from .sphere_map import unit
from .surface import face_cross, vertex_normals
from .tetmesh import TetMesh, cell_rings, signed_volumes, unique_edges, unique_rows
from .tolerances import TOL

log = logging.getLogger(__name__)

Projector = Callable[[np.ndarray], np.ndarray]

#: Untangling stops after this many sweeps without fewer inverted cells.
_UNTANGLE_PATIENCE = 10
#: Untangling moves only the vertices within this many rings of cells round the cells still
#: inverted: its energy smooths too, and unbounded it spread from one cell that the free
#: vertices could not mend to 7,000 vertices in 11 sweeps (frame 18: 0.8 s in vain).
_UNTANGLE_RINGS = 5


def project_points(project: Projector, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """``project(points)``; or ``project(points, vertices)`` for a projector whose attribute
    ``by_vertex`` is true -- one that projects each vertex onto its own part of the target
    (a region between rims), which the position alone cannot tell near a rim."""
    if getattr(project, "by_vertex", False):
        return project(points, vertices)
    return project(points)


class Leashed:
    """A ``by_vertex`` projector whose vertices stay within ``reach`` of ``anchor (n, 3)``
    (their positions when it was made): an image farther out is drawn back along the line
    to the anchor and projected once more, so it lands about ``reach`` away, on the target.

    Quality optimisation slides boundary vertices for their cells' sake alone; unleashed, a
    vertex of a poor cell went 2.5 edges along a curved part of the target and uncovered it.
    """

    by_vertex = True

    def __init__(self, project: Projector, anchor: np.ndarray, reach: float):
        self.project, self.anchor, self.reach = project, anchor, reach

    def __call__(self, points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
        out = project_points(self.project, points, vertices)
        d = out - self.anchor[vertices]
        far = np.linalg.norm(d, axis=1) > self.reach
        if far.any():
            a = self.anchor[vertices[far]]
            pulled = a + self.reach * unit(d[far])
            out[far] = project_points(self.project, pulled, vertices[far])
        return out


# Even permutations putting local vertex k first: the other three keep the cell's orientation.
_STAR = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
# Step fractions of the line search, longest first.
_STEPS = 0.5 ** np.arange(5)


@dataclass(frozen=True)
class _Star:
    """The incident cells of one independent set of vertices, one row per (vertex, cell) pair.

    vertices : (k,) int64, the set, sorted. owner : (P,) int64, the row's vertex as an index
    into ``vertices`` (non-decreasing). others : (P, 3) int64, the cell's other vertices.
    starts : (k,) int64, first row of each vertex.
    """

    vertices: np.ndarray
    owner: np.ndarray
    others: np.ndarray
    starts: np.ndarray

    def subset(self, keep: np.ndarray) -> _Star:
        """The star of the vertices ``vertices[keep]``."""
        if keep.all():
            return self
        rows = keep[self.owner]
        owner = np.cumsum(keep)[self.owner[rows]] - 1
        starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]]) if len(owner) else owner
        return _Star(self.vertices[keep], owner, self.others[rows], starts)


@dataclass(frozen=True)
class _Terms:
    """Per-pair coefficients of ``6V(y) = alpha - y.N`` and ``L(y) = 3|y|^2 - 2 s.y + K``."""

    alpha: np.ndarray
    N: np.ndarray
    s: np.ndarray
    K: np.ndarray

    def take(self, rows: np.ndarray) -> _Terms:
        """The pairs where ``rows (p,) bool`` holds (index arrays, not masks: ~3x faster)."""
        i = np.flatnonzero(rows)
        return _Terms(self.alpha[i], np.take(self.N, i, 0), np.take(self.s, i, 0), self.K[i])

    def volume6(self, y: np.ndarray) -> np.ndarray:
        return self.alpha - np.einsum("pi,pi->p", y, self.N)

    def length2(self, y: np.ndarray) -> np.ndarray:
        return np.einsum("pi,pi->p", 3.0 * y - 2.0 * self.s, y) + self.K


def _terms(points: np.ndarray, star: _Star) -> _Terms:
    x0 = np.take(points, star.vertices[star.owner], axis=0)
    a, b, c = (np.take(points, star.others[:, i], axis=0) - x0 for i in range(3))
    N = np.cross(b - a, c - a)  # = a x b + b x c + c x a
    s = a + b + c
    # K = |a|^2 + |b|^2 + |c|^2 + |a-b|^2 + |b-c|^2 + |c-a|^2 = 4 (|a|^2 + |b|^2 + |c|^2) - |s|^2
    K = 4.0 * sum(np.einsum("pi,pi->p", u, u) for u in (a, b, c)) - np.einsum("pi,pi->p", s, s)
    return _Terms(np.einsum("pi,pi->p", a, N), N, s, K)


_STARS: dict[tuple[int, bytes], tuple[weakref.ref, list[_Star]]] = {}
_CACHE_MAX_CELLS = 500_000


@dataclass(frozen=True)
class _Incidence:
    """What the stars of every free mask of one connectivity share.

    edges : (e, 2) int64, the unique edges. rows : (4m, 4) int64, the rows ``tets[c, _STAR[k]]``
    (vertex ``tets[c, k]`` first) ordered by that vertex, and by cell for one vertex.
    starts : (n + 1,) int64, vertex ``v``'s rows are ``rows[starts[v]:starts[v + 1]]``.
    """

    edges: np.ndarray
    rows: np.ndarray
    starts: np.ndarray

    @classmethod
    def of(cls, tets: np.ndarray, n: int) -> _Incidence:
        rows = tets[:, _STAR].reshape(-1, 4)
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        starts = np.searchsorted(rows[:, 0], np.arange(n + 1))
        return cls(unique_edges(tets), rows, starts)


def _stars_cached(mesh: TetMesh, free: np.ndarray) -> list[_Star]:
    """:func:`_stars`, remembered per (read-only) connectivity and free mask: the pipeline
    optimises the same template connectivity at every frame."""
    tets = mesh.tets
    key = (id(tets), np.packbits(free).tobytes())
    hit = _STARS.get(key)
    if hit is not None and hit[0]() is tets:
        return hit[1]
    stars = _stars(mesh, free)
    # Not for huge meshes: the stars take ~130 bytes per cell.
    if not tets.flags.writeable and len(tets) <= _CACHE_MAX_CELLS:
        for k in [k for k, (ref, _) in _STARS.items() if ref() is None]:
            del _STARS[k]
        while len(_STARS) >= 4:
            del _STARS[next(iter(_STARS))]
        _STARS[key] = (weakref.ref(tets), stars)
    return stars


def _stars(mesh: TetMesh, free: np.ndarray) -> list[_Star]:
    """The independent sets of the free vertices, with their incident cells."""
    tets, n = mesh.tets, mesh.n_points
    touched = free[tets].any(axis=1)
    if 4 * np.count_nonzero(touched) < len(tets):
        # The vertices of a few poor cells (a few hundred of 10^5 cells): their cells have
        # every row and every edge of theirs, and are quicker to sort than all cells.
        inc = _Incidence.of(tets[touched], n)
    elif len(tets) <= _CACHE_MAX_CELLS:  # not for huge meshes: ~130 bytes per cell
        inc = mesh.topology("star incidence", lambda t: _Incidence.of(t, n))
    else:
        inc = _Incidence.of(tets, n)
    colour = _colouring(inc.edges, free)
    # The free vertices that have cells, by colour and then by index, and their rows.
    v = np.flatnonzero(free)
    count = inc.starts[v + 1] - inc.starts[v]
    v, count = v[count > 0], count[count > 0]
    order = np.argsort(colour[v], kind="stable")
    v, count = v[order], count[order]
    local = inc.rows[np.repeat(inc.starts[v], count) + ramp(count)]
    col = colour[local[:, 0]]
    bounds = np.searchsorted(col, np.arange(int(col.max()) + 2 if len(col) else 0))
    stars = []
    for lo, hi in itertools.pairwise(bounds):
        rows = local[lo:hi]
        first = np.r_[True, rows[1:, 0] != rows[:-1, 0]]
        owner = np.cumsum(first) - 1
        stars.append(_Star(rows[first, 0], owner, rows[:, 1:], np.flatnonzero(first)))
    return stars


def _colouring(edges: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(n,) int64 colour of every free vertex (``-1`` elsewhere); vertices of one colour never
    share an edge of ``edges (e, 2)`` (for a mesh's edges: never share a cell). Jones–Plassmann:
    in each round the uncoloured vertices whose (fixed, seeded) priority beats all uncoloured
    neighbours take the smallest colour their neighbours lack."""
    n = len(free)
    e = edges[free[edges[:, 0]] & free[edges[:, 1]]]
    src, dst = np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]]
    prio = np.random.default_rng(0).permutation(n)
    colour = np.full(n, -1, dtype=np.int64)
    todo = free.copy()
    while todo.any():
        # Edges out of coloured vertices are never looked at again.
        keep = todo[src]
        src, dst = src[keep], dst[keep]
        live = todo[dst]
        beaten = np.zeros(n, dtype=bool)
        beaten[src[live & (prio[dst] > prio[src])]] = True
        win = todo & ~beaten
        # Smallest colour absent among the already coloured neighbours of each winner.
        w_idx = np.flatnonzero(win)
        slot = np.full(n, -1, dtype=np.int64)
        slot[w_idx] = np.arange(len(w_idx))
        nb = win[src] & ~live
        used = np.zeros((len(w_idx), int(colour.max()) + 2), dtype=bool)
        used[slot[src[nb]], colour[dst[nb]]] = True
        colour[w_idx] = np.argmin(used, axis=1)
        todo &= ~win
    return colour


def _energy(V6: np.ndarray, L: np.ndarray, delta: np.ndarray):
    """Per-pair energy ``L G``, ``G = (h/2)^(-2/3) / 12``, with ``h(V6)`` and its derivatives."""
    if not delta.any():
        h, dh, d2h = V6, 1.0, 0.0
    else:
        r = np.sqrt(V6 * V6 + 4.0 * delta * delta)
        h = 0.5 * (V6 + r)
        dh = np.divide(h, r, out=np.zeros_like(r), where=r > 0)
        d2h = np.divide(2.0 * delta * delta, r**3, out=np.zeros_like(r), where=r > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        G = np.where(h > 0, 1.0 / (12.0 * np.cbrt(0.5 * h) ** 2), np.inf)
    return L * G, G, h, dh, d2h


def _newton_direction(t: _Terms, star: _Star, delta: np.ndarray, power: float = 1.0):
    """(k, 3) modified-Newton direction and (k, 3) gradient of every vertex's energy, the sum
    over its cells of the per-cell energy ``e`` to the ``power``."""
    V6, L = t.alpha, t.K
    e, G, h, dh, d2h = _energy(V6, L, delta[star.owner])
    gL, gV = -2.0 * t.s, -t.N
    # Inverted cells without regularisation give inf/nan here; their vertices are reset below.
    with np.errstate(divide="ignore", invalid="ignore"):
        dG = -2.0 / 3.0 * G / h
        d2G = 10.0 / 9.0 * G / h**2
        B = dG * dh
        C = L * (d2G * dh**2 + dG * d2h)
        grad = G[:, None] * gL + (L * B)[:, None] * gV
        # Hessian 6G I + B (gL gV' + gV gL') + C gV gV' = 6G I + M gV' + gV M',
        # with M = B gL + C/2 gV.
        M = B[:, None] * gL + (0.5 * C)[:, None] * gV
        G6 = 6.0 * G
        extra = None
        if power != 1.0:
            # e^p: gradient p e^(p-1) grad_e, Hessian p e^(p-1) H_e + p (p-1) e^(p-2) grad_e
            # grad_e'; scaling M, 6G and grad by p e^(p-1) gives the first term.
            w2 = power * (power - 1.0) * e ** (power - 2.0)
            extra = np.add.reduceat(
                (w2[:, None] * grad)[:, :, None] * grad[:, None, :], star.starts, axis=0
            )
            w1 = power * e ** (power - 1.0)
            M, G6, grad = w1[:, None] * M, w1 * G6, w1[:, None] * grad
        MV = np.add.reduceat(M[:, :, None] * gV[:, None, :], star.starts, axis=0)
        H = MV + MV.transpose(0, 2, 1)
        H += np.add.reduceat(G6, star.starts)[:, None, None] * np.eye(3)
        if extra is not None:
            H += extra
        g = np.add.reduceat(grad, star.starts, axis=0)
    # A vertex of an inverted cell has no finite energy without regularisation: it stays put.
    bad = ~(np.isfinite(g).all(axis=1) & np.isfinite(H).all(axis=(1, 2)))
    g[bad], H[bad] = 0.0, np.eye(3)
    d = np.zeros_like(g)
    # Sylvester's criterion; most local Hessians are positive definite: a plain solve.
    m2 = H[:, 0, 0] * H[:, 1, 1] - H[:, 0, 1] ** 2
    pd = (H[:, 0, 0] > 0) & (m2 > 0) & (np.linalg.det(H) > 0)
    d[pd] = -np.linalg.solve(H[pd], g[pd][:, :, None])[:, :, 0]
    if not pd.all():
        # Clamp the spectrum: a descent direction even where the energy is not convex.
        lam, Q = np.linalg.eigh(H[~pd])
        lam = np.maximum(np.abs(lam), 1e-6 * np.abs(lam).max(axis=1, keepdims=True) + 1e-300)
        d[~pd] = -np.einsum("kij,kj,klj,kl->ki", Q, 1.0 / lam, Q, g[~pd])
    return d, g


@dataclass(frozen=True)
class _Setting:
    """What every sweep of one optimisation shares."""

    vol_floor: float  # a cell is valid when 6V exceeds this
    eps: float | None  # Escobar's epsilon (untangling), or None (smoothing)
    slide: np.ndarray  # (n,) bool, free boundary vertices that slide on the target
    project: Projector | None
    power: float = 1.0  # the energy is the sum of (1/mu)^power


def _sweep(points: np.ndarray, star: _Star, normals, cfg: _Setting) -> np.ndarray:
    """Move the vertices of one independent set in place; returns which (k,) bool moved."""
    t = _terms(points, star)
    k = len(star.vertices)
    delta = np.zeros(k)
    if cfg.eps is not None:
        v = np.minimum.reduceat(t.alpha, star.starts)
        delta = np.where(v < cfg.eps, np.sqrt(cfg.eps * np.maximum(cfg.eps - v, 0.0)), 0.0)
    d, g = _newton_direction(t, star, delta, cfg.power)
    # A step never spans more than about one incident edge.
    reach = np.sqrt(np.add.reduceat(t.K, star.starts) / np.bincount(star.owner) / 6.0)
    norm = np.linalg.norm(d, axis=1)
    d *= np.minimum(1.0, reach / np.maximum(norm, 1e-300))[:, None]
    sl = cfg.slide[star.vertices]
    if sl.any():
        nv = normals[star.vertices[sl]]
        d[sl] -= np.einsum("ki,ki->k", d[sl], nv)[:, None] * nv
    f0, q0, v0 = _local(t, None, star.owner, delta, k, cfg.power)
    tangled = v0 <= cfg.vol_floor
    # Vertices whose best predicted gain is negligible are at their local optimum.
    pending = -np.einsum("ki,ki->k", g, d) > TOL.optimize_rtol * f0
    x0 = points[star.vertices]
    moved = np.zeros(k, dtype=bool)
    slot = np.zeros(k, dtype=np.int64)
    # A projector may also veto where sliding vertices go (KeepsCover: the target's coverage).
    admits = getattr(cfg.project, "admits", None)
    # The sliding vertices' images at every step length, in one projector call: the calls
    # are small (a colour's sliding vertices) and cost mostly per call, so projecting the
    # shorter steps of vertices that take the first in vain is cheaper than a call per step
    # (wedge: smoothing 3.2 -> 2.2 s). Points are projected independently: the same images.
    sliding = np.flatnonzero(pending & sl)
    if len(sliding):
        base, moves = x0[sliding], _STEPS[:, None, None] * d[sliding]
        ids = np.tile(star.vertices[sliding], len(_STEPS))
        images = project_points(cfg.project, (base + moves).reshape(-1, 3), ids)
        images = images.reshape(moves.shape) - base
        column = np.zeros(k, dtype=np.int64)
        column[sliding] = np.arange(len(sliding))
    for j, step in enumerate(_STEPS):
        idx = np.flatnonzero(pending)
        if not len(idx):
            break
        rows = pending[star.owner]
        y = step * d[idx]
        slid = sl[idx]
        if slid.any():
            y[slid] = images[j, column[idx[slid]]]
        slot[idx] = np.arange(len(idx))
        sub = slot[star.owner[rows]]
        sub_t = t if len(idx) == k else t.take(rows)
        f, q, v = _local(sub_t, y[sub], sub, delta[idx], len(idx), cfg.power)
        ok = (f < f0[idx]) & (tangled[idx] | ((v > cfg.vol_floor) & (q >= q0[idx])))
        if admits is not None:
            ask = np.flatnonzero(ok & slid)
            ok[ask] = admits(star.vertices[idx[ask]], x0[idx[ask]] + y[ask], points)
        points[star.vertices[idx[ok]]] = x0[idx[ok]] + y[ok]
        pending[idx[ok]] = False
        moved[idx[ok]] = True
    return moved


def _local(
    t: _Terms, y: np.ndarray | None, owner: np.ndarray, delta: np.ndarray, k: int, power=1.0
):
    """Per vertex: energy, minimum mean ratio and minimum ``6V`` of its cells at offsets ``y``
    (``None``: at the current positions)."""
    V6, L = (t.alpha, t.K) if y is None else (t.volume6(y), t.length2(y))
    e = _energy(V6, L, delta[owner])[0]
    if delta.any():
        with np.errstate(invalid="ignore"):
            q = np.where(V6 > 0, 12.0 * np.cbrt(0.5 * V6) ** 2 / L, -1.0)
    else:
        q = np.where(V6 > 0, 1.0 / e, -1.0)  # unregularised, the energy is 1/mu
    f = e if power == 1.0 else e**power
    starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    energy = np.bincount(owner, f, minlength=k)
    return energy, np.minimum.reduceat(q, starts), np.minimum.reduceat(V6, starts)


def _optimise(mesh, free, iterations, project, untangling: bool, power=1.0) -> TetMesh:
    tets = mesh.tets
    free = _free_mask(mesh, free)
    facets = mesh.boundary_facets() if project is not None else np.zeros((0, 3), dtype=np.int64)
    on_boundary = np.zeros(mesh.n_points, dtype=bool)
    on_boundary[facets.ravel()] = True
    scale = np.abs(mesh.signed_volumes).mean() * 6.0 if mesh.n_tets else 0.0
    cfg = _Setting(
        vol_floor=TOL.inverted * scale,
        eps=TOL.untangle_epsilon * scale if untangling else None,
        slide=free & on_boundary,
        project=project,
        power=power,
    )
    # The facets round the sliding vertices give them the normals all facets would.
    facets = facets[cfg.slide[facets].any(axis=1)]
    points = mesh.points.copy()
    stars = _stars_cached(mesh, free)
    # Only vertices whose cells changed since their last visit are worth another try; the
    # untangling starts from the vertices of the inverted cells and their neighbours.
    active, reach = free.copy(), free
    if untangling:
        inverted = 6.0 * signed_volumes(points, tets) <= cfg.vol_floor
        active &= cell_rings(tets, inverted, 2, len(free))
        reach = free & cell_rings(tets, inverted, _UNTANGLE_RINGS, len(free))
    invalid, since = None, 0
    for it in range(iterations):
        normals = vertex_normals(points, facets) if len(facets) else None
        n_moved = 0
        for star in stars:
            sub = star.subset(active[star.vertices])
            if not len(sub.vertices):
                continue
            active[sub.vertices] = False
            moved = _sweep(points, sub, normals, cfg)
            active[sub.others[moved[sub.owner]].ravel()] = True
            active[sub.vertices[moved]] = True
            active &= reach
            n_moved += int(moved.sum())
        log.debug("sweep %d moved %d vertices", it + 1, n_moved)
        if untangling:
            inverted = 6.0 * signed_volumes(points, tets) <= cfg.vol_floor
            left = int(np.count_nonzero(inverted))
            if not left:
                break
            reach = free & cell_rings(tets, inverted, _UNTANGLE_RINGS, len(free))
            active &= reach
            # Cells the free vertices cannot repair stay inverted while the energy spreads
            # to ever more vertices (frame 7: 3 -> 2 cells in 50 sweeps, 2.6 s, moving up to
            # 4,000 vertices); the caller frees more vertices then.
            invalid, since = left, 0 if invalid is None or left < invalid else since + 1
            if since >= _UNTANGLE_PATIENCE:
                break
        if not active.any():
            break
    return mesh.with_points(points)


def _free_mask(mesh: TetMesh, free) -> np.ndarray:
    if free is None:
        mask = np.ones(mesh.n_points, dtype=bool)
        mask[mesh.boundary_vertices()] = False
        return mask
    mask = np.asarray(free, dtype=bool)
    if mask.shape != (mesh.n_points,):
        raise ValueError(f"free has shape {mask.shape}, expected ({mesh.n_points},)")
    return mask


def _summary(mesh: TetMesh) -> str:
    q = mesh.quality()
    return f"min {q.min():.4f}, mean {q.mean():.4f}, {int((q <= 0).sum())} invalid"


def smooth_quality(
    mesh: TetMesh,
    free: np.ndarray | None = None,
    iterations: int = 5,
    project: Projector | None = None,
    power: float = 1.0,
) -> TetMesh:
    """Raise the mean-ratio quality of the cells by moving the free vertices.

    Parameters
    ----------
    mesh : a mesh whose cells are all positively oriented (see :func:`untangle` otherwise).
    free : (n,) bool, the vertices that may move; default: every vertex not on the boundary.
    iterations : sweeps over all free vertices (fewer if a sweep moves nothing).
    project : optional ``(q, 3) -> (q, 3)`` map onto the target surface. Free boundary vertices
        then move in their tangent plane and are projected back, so they slide on the surface;
        without it, free boundary vertices move like interior ones.
    power : each vertex lowers the sum over its cells of ``(1/mu)^power``; a large power
        (8, say) weighs its worst cell most, which raises the minimum rather than the mean.

    Returns
    -------
    The mesh at the new vertex positions. No cell is inverted by the optimisation and the
    minimum quality of every moved vertex's cells (hence the global minimum) never decreases.
    """
    result = _optimise(mesh, free, iterations, project, untangling=False, power=power)
    if log.isEnabledFor(logging.INFO):
        log.info("smooth_quality: %s -> %s", _summary(mesh), _summary(result))
    return result


def untangle(
    mesh: TetMesh,
    free: np.ndarray | None = None,
    iterations: int = 50,
    project: Projector | None = None,
) -> TetMesh:
    """Remove inverted cells by moving the free vertices.

    Minimises the regularised mean-ratio energy of Escobar et al., which is finite for inverted
    cells and pushes them back to positive volume. Stops as soon as no cell is inverted. Arguments
    as in :func:`smooth_quality`. The result may still hold inverted cells if the free vertices
    cannot repair them (check ``mesh.quality() <= 0``); the caller decides whether that is fatal.
    """
    result = _optimise(mesh, free, iterations, project, untangling=True)
    if log.isEnabledFor(logging.INFO):
        log.info("untangle: %s -> %s", _summary(mesh), _summary(result))
    return result


def relax_on_surface(
    points: np.ndarray,
    faces: np.ndarray,
    project: Projector,
    iterations: int = 10,
    fixed: np.ndarray | None = None,
    step: float = 0.5,
) -> np.ndarray:
    """Tangential Laplacian relaxation of a triangle surface, keeping it on a target surface.

    Each pass moves every vertex ``step`` of the way towards the centroid of its neighbours,
    in its tangent plane, then projects it onto the target. Vertices of triangles that would
    fold (turn their normal against the mean normal of their vertices) are put back, so the
    relaxation never folds the surface; triangles folded on input may unfold.

    Parameters
    ----------
    points : (n, 3) float64 vertex positions (not modified).
    faces : (k, 3) int64 triangles.
    project : ``(q, 3) -> (q, 3)`` map onto the target surface.
    iterations : number of passes.
    fixed : (n,) bool, optional, vertices that must not move (rim curves, landmarks).
    step : relaxation factor in (0, 1].

    Returns
    -------
    (n, 3) float64, the relaxed positions.
    """
    x = np.array(points, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(x)
    movable = np.zeros(n, dtype=bool)
    movable[faces.ravel()] = True
    if fixed is not None:
        movable &= ~np.asarray(fixed, dtype=bool)
    # Only the triangles within a ring of the moving vertices: their normals and every moving
    # vertex's neighbours are as on the whole surface (a rim band's passes: a third of the
    # cost), and no other triangle can fold.
    near = np.zeros(n, dtype=bool)
    near[faces[movable[faces].any(axis=1)].ravel()] = True
    faces = faces[near[faces].any(axis=1)]
    e = unique_rows(np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1))
    ij = (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])
    A = sp.csr_matrix(sp.coo_matrix((np.ones(2 * len(e)), ij), shape=(n, n)))
    deg = np.asarray(A.sum(axis=1)).ravel()
    for _ in range(iterations):
        normals = vertex_normals(x, faces)
        centroid = (A @ x) / np.maximum(deg, 1)[:, None]
        d = step * (centroid - x)
        d -= np.einsum("ij,ij->i", d, normals)[:, None] * normals
        cand = x.copy()
        cand[movable] = project_points(project, x[movable] + d[movable], np.flatnonzero(movable))
        # A triangle folds when its normal turns against the mean normal of its vertices.
        up = normals[faces].sum(axis=1)
        good = np.einsum("ij,ij->i", face_cross(x, faces), up) > 0
        # Each round puts back at least one moved vertex, so this ends (at worst at x).
        while True:
            folded = good & (np.einsum("ij,ij->i", face_cross(cand, faces), up) <= 0)
            if not folded.any():
                break
            back = faces[folded].ravel()
            cand[back] = x[back]
        x = cand
    return x
