"""Conforming local refinement of the Kuhn background by newest-vertex bisection.

Every cell keeps its vertices in *Maubach order* ``(x0, x1, x2, x3)`` and a tag ``k = 3 -
depth mod 3``. Bisection cuts the edge ``x0 xk`` at its midpoint ``z`` (Maubach 1995;
Traxler 1997) into ``(x0, .., x_{k-1}, z, x_{k+1}, ..)`` and ``(x1, .., xk, z, x_{k+1}, ..)``.
Started from the Kuhn cubes with their vertices along the Kuhn path (``BoxGrid``'s cells), the
first bisection cuts the cube diagonal, the second a face diagonal, the third a cube edge:
three bisections give Kuhn cells of half the size, so every cell of every refinement is
similar to one of three shapes and the mesh quality never degrades. Marked cells are bisected,
then every cell with a hanging node on one of its edges is bisected, until none is left
(refinement to conformity; the Kuhn start makes it terminate, the mesh stays conforming).

Point location keeps the background's O(1) character: :meth:`BoxGrid.locate` finds the coarse
Kuhn cell and the barycentric coordinates in it, and a descent through the bisection tree
updates them without any geometry: the cut of a cell is the plane ``lam_0 = lam_k``, and the
children's coordinates are ``lam`` with ``(lam_0, lam_k)`` replaced by ``(lam_0 - lam_k,
2 lam_k)`` (first child) or ``(2 lam_0, lam_k - lam_0)`` reordered (second).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._arrays import frozen
from .distance import SurfaceDistance
from .edgemap import edge_map
from .errors import ParameterError
from .grid import _CORNERS, BoxGrid
from .gvf import solve_gvf
from .gvf_error import ErrorEstimate, gvf_error
from .surface import Surface
from .tetmesh import _EDGES, TetMesh, signed_volumes

log = logging.getLogger(__name__)

#: Edge keys ``lo * _KEY + hi``: vertex counts stay far below this.
_KEY = np.int64(1) << np.int64(31)
#: ``_SECOND[k]``: the second child's vertex order, as positions in the parent with ``x0``
#: replaced by ``z``: ``(x1, .., xk, z, x_{k+1}, ..)``.
_SECOND = np.array([[0, 1, 2, 3], [1, 0, 2, 3], [1, 2, 0, 3], [1, 2, 3, 0]])


def _edge_keys(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.minimum(a, b) * _KEY + np.maximum(a, b)


def _cell_edge_keys(cells: np.ndarray) -> np.ndarray:
    """(m, 6) int64: the keys of the six edges of ``cells (m, 4)``."""
    e = cells[:, _EDGES]
    return _edge_keys(e[..., 0], e[..., 1])


def _lookup(keys: np.ndarray, values: np.ndarray, query: np.ndarray):
    """``values`` at the positions of ``query`` in the sorted ``keys``, and whether found."""
    if not len(keys):
        return np.zeros(len(query), dtype=np.int64), np.zeros(len(query), dtype=bool)
    pos = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
    found = keys[pos] == query
    return np.where(found, values[pos], 0), found


@dataclass(frozen=True, eq=False)
class AdaptiveBackground:
    """A Kuhn background grid refined locally by bisection, with the grid's interface.

    Attributes
    ----------
    grid : the coarse :class:`BoxGrid` (its ``origin``, ``h``, ``shape`` describe the box).
    points : (n, 3) float64, vertices: the grid's, then the midpoints made by bisection.
    nodes : (N, 4) int64, every cell ever made, vertices in Maubach order; cells
        ``0 .. grid.n_tets - 1`` are the grid's, numbered as in ``BoxGrid.locate``.
    depth : (N,) int64, bisections from the coarse cell.
    children : (N, 2) int64, the two children of a bisected cell, ``-1`` for a leaf.
    leaves : (m,) int64, the current cells, ascending: ``mesh.tets[i]`` is cell ``leaves[i]``.
    faces : (n,) uint8, bit ``2 d + s`` set for a vertex on the box face ``d``-low (``s = 0``)
        or ``d``-high (``s = 1``).
    """

    grid: BoxGrid
    points: np.ndarray
    nodes: np.ndarray
    depth: np.ndarray
    children: np.ndarray
    leaves: np.ndarray
    faces: np.ndarray

    @classmethod
    def of(cls, grid: BoxGrid) -> AdaptiveBackground:
        """The unrefined background of ``grid``."""
        cubes = np.stack(
            np.meshgrid(*[np.arange(s) for s in grid.shape], indexing="ij"), axis=-1
        ).reshape(-1, 1, 1, 3)
        nodes = grid._vertex_index(cubes + _CORNERS[None]).reshape(-1, 4)
        ijk = np.stack(
            np.meshgrid(*[np.arange(s) for s in grid.point_shape], indexing="ij"), axis=-1
        ).reshape(-1, 3)
        bits = (ijk == 0) * (1 << 2 * np.arange(3)) + (ijk == np.array(grid.shape)) * (
            2 << 2 * np.arange(3)
        )
        m = len(nodes)
        return cls(
            grid,
            grid.mesh.points,
            frozen(nodes),
            frozen(np.zeros(m, dtype=np.int64)),
            frozen(np.full((m, 2), -1, dtype=np.int64)),
            frozen(np.arange(m, dtype=np.int64)),
            frozen(bits.sum(axis=1).astype(np.uint8)),
        )

    # -- the BoxGrid interface ------------------------------------------------------------

    @property
    def origin(self) -> np.ndarray:
        return self.grid.origin

    @property
    def h(self) -> float:
        """The coarse grid's cube edge (the finest cells are ``h / 2^(depth / 3)``)."""
        return self.grid.h

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.grid.shape

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_tets(self) -> int:
        return len(self.leaves)

    @cached_property
    def mesh(self) -> TetMesh:
        """The current cells as a :class:`TetMesh`, positively oriented."""
        tets = self.nodes[self.leaves].copy()
        neg = signed_volumes(self.points, tets) < 0
        tets[neg] = tets[neg][:, [0, 2, 1, 3]]
        return TetMesh(self.points, tets)

    @cached_property
    def is_boundary_point(self) -> np.ndarray:
        """(n_points,) bool: vertices on the outer faces of the box."""
        return self.faces != 0

    @cached_property
    def leaf_index(self) -> np.ndarray:
        """(N,) int64: the position of each cell in ``mesh.tets``, ``-1`` if bisected."""
        out = np.full(len(self.nodes), -1, dtype=np.int64)
        out[self.leaves] = np.arange(len(self.leaves))
        return out

    @property
    def leaf_depth(self) -> np.ndarray:
        """(m,) int64: bisections of each current cell from its coarse cell."""
        return self.depth[self.leaves]

    def locate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The containing cell of each point (points outside the box are clamped onto it).

        Returns
        -------
        cells : (q,) int64, indices into ``mesh.tets``.
        vertices : (q, 4) int64, the cell's vertices, in the order of ``bary``.
        bary : (q, 4) float64, barycentric coordinates (non-negative, summing to 1).
        """
        cell, _, lam = self.grid.locate(x)
        lam = lam.copy()
        rows = np.arange(len(cell))
        live = rows[self.children[cell, 0] >= 0]
        while len(live):
            c = cell[live]
            k = 3 - self.depth[c] % 3
            l0 = lam[live, 0]
            lk = lam[live, k]
            first = l0 >= lk
            new = lam[live]
            f, s = np.flatnonzero(first), np.flatnonzero(~first)
            new[f, 0] = l0[f] - lk[f]
            new[f, k[f]] = 2.0 * lk[f]
            new[s, k[s]] = lk[s] - l0[s]
            new[s, 0] = 2.0 * l0[s]
            new[s] = np.take_along_axis(new[s], _SECOND[k[s]], axis=1)
            lam[live] = new
            cell[live] = self.children[c, np.where(first, 0, 1)]
            live = live[self.children[cell[live], 0] >= 0]
        return self.leaf_index[cell], self.nodes[cell], lam

    def interpolate(self, values: np.ndarray, x: np.ndarray) -> np.ndarray:
        """P1 interpolation of vertex ``values (n_points[, c])`` at points ``x (q, 3)``."""
        _, verts, bary = self.locate(x)
        return np.einsum("qi,qi...->q...", bary, np.asarray(values)[verts])

    # -- refinement -----------------------------------------------------------------------

    def refine(
        self, marked: np.ndarray, times: int = 1, max_depth: int | None = None
    ) -> AdaptiveBackground:
        """Bisect the marked cells ``times`` times, closing after each pass: the refined,
        conforming background.

        Parameters
        ----------
        marked : (m,) bool mask or indices of cells of ``mesh``.
        times : bisections of each marked cell (and then of its descendants); 3 halves its
            size, the Kuhn shape coming back.
        max_depth : no marked cell (or descendant) is bisected past this depth; closure may
            still cut neighbours one or two bisections deeper.

        Returns
        -------
        A new background; this one is unchanged. Vertices keep their indices (new ones are
        appended), cells are renumbered (``leaves``).
        """
        marked = np.asarray(marked)
        if marked.dtype == bool and marked.shape != (self.n_tets,):
            raise ParameterError(f"marked has shape {marked.shape}, the mesh {self.n_tets} cells")
        cells = np.unique(self.leaves[np.flatnonzero(marked) if marked.dtype == bool else marked])
        limit = np.iinfo(np.int64).max if max_depth is None else max_depth
        bg = self
        for _ in range(times):
            cells = cells[bg.depth[cells] < limit]
            if not len(cells):
                break
            bg = bg._bisect(cells)
            kids = bg.children[cells].ravel()
            cells = kids[bg.leaf_index[kids] >= 0]  # closure may have cut some already
        return bg

    def _bisect(self, todo: np.ndarray) -> AdaptiveBackground:
        """Bisect the cells ``todo`` (ids of leaves), then close."""
        nodes, depth, children = self.nodes, self.depth, self.children
        points, faces = [self.points], [self.faces]
        n = len(self.points)
        # Every edge ever bisected (sorted keys) and the vertex at its midpoint.
        mid_key, mid_vertex = self._midpoints
        leaves = self.leaves
        leaf_keys = _cell_edge_keys(nodes[leaves])
        while len(todo):
            par = nodes[todo]
            k = 3 - depth[todo] % 3
            a, b = par[:, 0], par[np.arange(len(todo)), k]
            key = _edge_keys(a, b)
            z, known = _lookup(mid_key, mid_vertex, key)
            new_keys, first, inv = np.unique(key[~known], return_index=True, return_inverse=True)
            idx = np.flatnonzero(~known)
            z[idx] = n + inv
            ea, eb = a[idx[first]], b[idx[first]]
            allp, allf = np.concatenate(points), np.concatenate(faces)
            points, faces = [allp, 0.5 * (allp[ea] + allp[eb])], [allf, allf[ea] & allf[eb]]
            order = np.argsort(np.concatenate([mid_key, new_keys]), kind="stable")
            mid_key = np.concatenate([mid_key, new_keys])[order]
            mid_vertex = np.concatenate([mid_vertex, n + np.arange(len(new_keys))])[order]
            n += len(new_keys)
            c1 = par.copy()
            c1[np.arange(len(todo)), k] = z
            c2 = par.copy()
            c2[:, 0] = z
            c2 = np.take_along_axis(c2, _SECOND[k], axis=1)
            kids = np.stack([c1, c2], axis=1).reshape(-1, 4)  # children of todo[i]: 2i, 2i+1
            ids = len(nodes) + np.arange(len(kids))
            nodes = np.concatenate([nodes, kids])
            depth = np.concatenate([depth, np.repeat(depth[todo] + 1, 2)])
            children = np.concatenate([children, np.full((len(kids), 2), -1, dtype=np.int64)])
            children[todo] = ids.reshape(-1, 2)
            keep = np.ones(len(leaves), dtype=bool)
            keep[np.searchsorted(leaves, todo)] = False
            # Closure: a cell with a midpoint on one of its edges has a hanging node. Cells
            # kept from before can only have one on an edge cut in this round.
            kid_keys = _cell_edge_keys(kids)
            old = _lookup(new_keys, new_keys, leaf_keys[keep].ravel())[1]
            new = _lookup(mid_key, mid_vertex, kid_keys.ravel())[1]
            leaves = np.concatenate([leaves[keep], ids])
            leaf_keys = np.concatenate([leaf_keys[keep], kid_keys])
            hanging = np.concatenate([old.reshape(-1, 6), new.reshape(-1, 6)]).any(axis=1)
            todo = leaves[hanging]
        return AdaptiveBackground(
            self.grid,
            frozen(np.concatenate(points)),
            frozen(nodes),
            frozen(depth),
            frozen(children),
            frozen(leaves),
            frozen(np.concatenate(faces)),
        )

    @cached_property
    def _midpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Sorted keys of every bisected edge and the vertex at its midpoint."""
        cut = np.flatnonzero(self.children[:, 0] >= 0)
        k = 3 - self.depth[cut] % 3
        a, b = self.nodes[cut, 0], self.nodes[cut, k]
        z = self.nodes[self.children[cut, 0], k]  # the first child has z in place of xk
        key, first = np.unique(_edge_keys(a, b), return_index=True)
        return key, z[first]


def mark(eta: np.ndarray, *, tol: float | None = None, fraction: float | None = None) -> np.ndarray:
    """(m,) bool: the cells to refine, by a fixed tolerance or by bulk (Dörfler) marking.

    ``tol``: every cell with ``eta > tol`` (the thesis's rule, with 0.001). ``fraction``
    (``theta`` in (0, 1]): the fewest cells, largest indicators first, whose indicators sum to
    at least ``theta sum eta`` (ties broken by cell index). Give exactly one.
    """
    eta = np.asarray(eta, dtype=np.float64)
    if (tol is None) == (fraction is None):
        raise ParameterError("give exactly one of tol (fixed tolerance) and fraction (bulk)")
    if tol is not None:
        return eta > tol
    if not 0.0 < fraction <= 1.0:
        raise ParameterError(f"the bulk-marking fraction must lie in (0, 1], got {fraction}")
    order = np.argsort(-eta, kind="stable")
    cum = np.cumsum(eta[order])
    count = int(np.searchsorted(cum, fraction * cum[-1] * (1 - 1e-12))) + 1 if len(eta) else 0
    out = np.zeros(len(eta), dtype=bool)
    out[order[:count]] = True
    return out


@dataclass
class AdaptiveReport:
    """How an adaptive background was built.

    Attributes
    ----------
    levels : one JSON-ready row per level: the estimate's figures (:meth:`ErrorEstimate.row`),
        ``max_depth``, ``marked`` and the level's wall time ``seconds``.
    stopped : why the refinement stopped.
    g, f : (n,) float64, the distance and the edge map at the final background's vertices.
    direction : (n, 3) float64, the goal's direction there (the target's normal).
    """

    levels: list[dict]
    stopped: str
    g: np.ndarray
    f: np.ndarray
    direction: np.ndarray

    def as_dict(self) -> dict:
        """JSON-ready: the levels and the stopping reason."""
        return {"levels": self.levels, "stopped": self.stopped}


#: The budget counts as spent at this fraction of it (refinements are trimmed to fit it).
_BUDGET_FULL = 0.9
#: Bulk marking stops when the cells above the depth limit carry less than this fraction of
#: the indicators' sum: the error left sits in cells it may not refine.
_REFINABLE = 0.1


def adaptive_gvf(
    bg: AdaptiveBackground,
    fields: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
    step: Callable[..., tuple[np.ndarray, ErrorEstimate]],
    *,
    fraction: float | None = 0.5,
    cell_tol: float | None = None,
    bisections: int = 3,
    tol: float = 0.0,
    budget: int = 200_000,
    max_depth: int = 9,
    max_levels: int = 20,
    estimate_last: bool = True,
) -> tuple[AdaptiveBackground, np.ndarray, AdaptiveReport]:
    """Solve, estimate, mark, refine, repeat: the GVF on an adaptively refined background.

    Parameters
    ----------
    bg : the starting background (:meth:`AdaptiveBackground.of` a coarse grid).
    fields : ``x (q, 3) -> (g (q,), f (q,), direction (q, 3))``: the distance, the edge map
        and the goal's direction at points; called on each level's new vertices only.
    step : ``(mesh, f, direction, fixed, estimate) -> (U, ErrorEstimate | None)``: solve the
        GVF on a level and, if ``estimate``, estimate its error (e.g. :func:`gvf_error` with
        ``U=None`` and its goal and dual chosen).
    fraction, cell_tol : bulk marking of this fraction of the estimate, or every cell whose
        indicator exceeds ``cell_tol`` (the thesis's rule; it takes precedence).
    bisections : bisections of each marked cell per level (3 halves its size: few levels).
    tol : stop when ``|estimate| <= tol |J(U_h)|`` (relative to the goal's value).
    budget : the largest background, in vertices: each refinement is trimmed to the cells
        with the largest indicators that fit in it (predicted from the last refinement's
        vertices per marked cell), and the loop stops at 90 % of it.
    max_depth : cells this many bisections deep are not marked (3 bisections halve ``h``).
    max_levels : at most this many refinements.
    estimate_last : also estimate the error of a level known to be the last one (budget or
        ``max_levels`` reached), for the report; off, that level is only solved.

    Returns
    -------
    The final background, its GVF ``U (n, 3)`` and the report.
    """
    g, f, direction = fields(bg.points)
    levels: list[dict] = []
    level = 0
    growth = float(bisections)  # new vertices per marked cell, updated as it is measured
    while True:
        t0 = time.perf_counter()
        row = {"level": level, "n_vertices": bg.n_points, "n_cells": bg.n_tets}
        row["max_depth"] = int(bg.leaf_depth.max())
        levels.append(row)
        stopped = _stop_before(bg.n_points, budget, level, max_levels)
        U, est = step(bg.mesh, f, direction, bg.is_boundary_point, not stopped or estimate_last)
        if est is not None:
            row |= est.row()
            stopped = stopped or _stop_after(est, tol)
        if not stopped:
            # Cells at the depth limit leave the pool, so that bulk marking picks refinable
            # cells; it stops once those carry a small part of the indicators.
            eta = np.where(bg.leaf_depth < max_depth, est.eta, 0.0)
            if cell_tol is not None:
                marked = mark(eta, tol=cell_tol)
            elif eta.sum() < _REFINABLE * est.bound:
                marked = np.zeros(len(eta), dtype=bool)
            else:
                marked = mark(eta, fraction=fraction) & (eta > 0)
            marked = _within_budget(marked, eta, (budget - bg.n_points) / growth)
            row["marked"] = int(marked.sum())
            if not marked.any():
                stopped = f"the cells left to refine are {max_depth} bisections deep"
        row["seconds"] = time.perf_counter() - t0
        log.info("adaptive level %d: %s", level, row)
        if stopped:
            return bg, U, AdaptiveReport(levels, stopped, g, f, direction)
        n_old = bg.n_points
        bg = bg.refine(marked, bisections, max_depth)
        growth = (bg.n_points - n_old) / marked.sum()
        g_new, f_new, d_new = fields(bg.points[n_old:])
        g, f = np.concatenate([g, g_new]), np.concatenate([f, f_new])
        direction = np.concatenate([direction, d_new])
        level += 1


def _within_budget(marked: np.ndarray, eta: np.ndarray, room: float) -> np.ndarray:
    """``marked`` trimmed to the ``room`` cells with the largest indicators."""
    room = max(int(room), 1)
    if marked.sum() <= room:
        return marked
    keep = np.flatnonzero(marked)[np.argsort(-eta[marked], kind="stable")[:room]]
    out = np.zeros(len(marked), dtype=bool)
    out[keep] = True
    return out


def _stop_before(n: int, budget: int, level: int, max_levels: int) -> str:
    if n >= _BUDGET_FULL * budget:
        return f"{n} vertices: the budget of {budget} is spent"
    if level >= max_levels:
        return f"{max_levels} refinements"
    return ""


def _stop_after(est: ErrorEstimate, tol: float) -> str:
    if abs(est.estimate) <= tol * abs(est.goal):
        return f"|estimate| {abs(est.estimate):.3g} <= tol |J| = {tol * abs(est.goal):.3g}"
    return ""


def adaptive_background(
    target: Surface | SurfaceDistance,
    lo: np.ndarray,
    hi: np.ndarray,
    h_coarse: float,
    sigma: float,
    alpha: float,
    *,
    goal: str = "band",
    budget: int = 60_000,
    tol: float = 0.0,
    h_min: float | None = None,
    margin: float = 0.0,
    fraction: float = 0.7,
    bisections: int = 3,
    max_levels: int = 2,
    estimate_last: bool = False,
    dual: str = "recovered",
    normalise: bool = True,
) -> tuple[AdaptiveBackground, np.ndarray, AdaptiveReport]:
    """The fit's background built adaptively: coarse Kuhn grid, then distance, edge map, GVF,
    error estimate and refinement, repeated (:func:`adaptive_gvf`).

    Parameters
    ----------
    target : the target surface (or its :class:`SurfaceDistance`, to reuse its search tree).
    lo, hi : (3,) the box to cover (target and placed template), grown by ``margin``.
    h_coarse : the coarse grid's cube edge, in length units (e.g. ``2 sigma``).
    sigma : the edge map's width, in length units.
    alpha : the GVF weight.
    goal : ``"band"`` (the normal component of the error near the target) or ``"mean"``.
    budget, tol, fraction, bisections, max_levels, estimate_last : see
        :func:`adaptive_gvf`.
    h_min : no cell is refined below this cube edge (default ``h_coarse / 4``).
    dual : ``"recovered"`` (cheap, the default here) or ``"p2"``.
    normalise : the edge map's normalisation (:func:`~lvstudio.engine.edgemap.edge_map`).

    Returns
    -------
    ``(background, U (n, 3), report)``; ``report.g`` and ``report.f`` are the distance and
    the edge map on the background.
    """
    dist = target if isinstance(target, SurfaceDistance) else SurfaceDistance(target)
    grid = BoxGrid.around(lo, hi, h_coarse, margin=margin)
    h_min = h_coarse / 4.0 if h_min is None else h_min
    max_depth = max(int(np.ceil(3.0 * np.log2(h_coarse / h_min) - 1e-9)), 0)

    def fields(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        near = dist.query(x)
        d = x - near.closest
        unit = np.divide(d, near.distance[:, None], out=np.zeros_like(d), where=d != 0)
        return near.distance, edge_map(near.distance, sigma, normalise=normalise), unit

    def step(mesh, f, direction, fixed, estimate):
        if not estimate:
            return solve_gvf(mesh, f, alpha, fixed_boundary=fixed).U, None
        kw = {"goal": goal, "direction": direction, "fixed": fixed, "dual": dual}
        return gvf_error(mesh, f, None, alpha, **kw)

    return adaptive_gvf(
        AdaptiveBackground.of(grid),
        fields,
        step,
        fraction=fraction,
        bisections=bisections,
        tol=tol,
        budget=budget,
        max_depth=max_depth,
        max_levels=max_levels,
        estimate_last=estimate_last,
    )
