"""One frame's fit, as a generator of events: target + template + parameters -> tagged mesh.

``fit_events(target, params)`` yields an :class:`~lvstudio.engine.events.Event` after every
stage and every deformation step and returns a :class:`FitResult`. What each stage's event
carries (``arrays``; ``n_bg`` background vertices, ``n``/``m`` vertices/cells of the mesh named
by ``meta["mesh"]``):

============  ==========================================================================
placement     ``points (n, 3)``, ``tets (m, 4)``, ``facets (b, 3)`` of the placed template
              (and ``coarse_*`` of the coarse companion that the flow moves, if any)
background    none; ``meta``: ``origin``, ``h``, ``shape`` of the background grid
distance      ``g (n_bg,)``, the distance to the target at the background vertices
edge_map      ``f (n_bg,)``
gvf           ``U (n_bg, 3)``
flow          ``points (n, 3)``, ``quality (m,)``; ``scalars``: volume, min/mean quality,
              fit mean/max, tau, max move (one event per step)
snap          ``points``, ``quality`` of the fine mesh, boundary on the target
smooth        ``points``, ``quality`` after quality optimisation, and ``tets``, ``facets``
              (the flips change the cells)
done          ``points``, ``quality``, ``fit_error (n,)``, ``facet_tags (b,)``
============  ==========================================================================

Default mode: the GVF is computed once on a fixed background grid around the target and the
placed template; the template (its coarse companion when it has one) flows under it with the
quality-weighted extension; the motion is carried to the fine template, whose boundary is
snapped onto the target and whose interior is re-solved from the undeformed template in
increments; quality optimisation finishes. Thesis mode runs the thesis's Algorithm 2 as
written (see :mod:`lvstudio.engine.thesis`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np

from . import templates
from .boundary_map import map_boundary, template_sphere
from .coverage import KeepsCover, probes
from .distance import SurfaceDistance
from .edgemap import edge_map
from .eikonal import solve_eikonal
from .errors import FitError, ParameterError
from .events import Event
from .extension import extend_in_increments
from .flips import flip_poor_cells
from .flow import BoundaryTopology, gvf_flow
from .grid import BoxGrid
from .gvf import solve_gvf
from .optimize import Leashed, relax_on_surface, smooth_quality, untangle
from .params import FitParams
from .placement import apply_map, mesh_moments, placing_map
from .sphere_map import untangle_on_sphere
from .surface_fit import fit_boundary
from .target import Target
from .tetmesh import TetMesh, all_valid, cell_rings, dihedral_angles, mean_ratio

log = logging.getLogger(__name__)

#: Boundary vertices of cells below this quality may slide on the target while optimising.
_SLIDE_BELOW = 0.35
#: A sliding boundary vertex stays within this many mean boundary edges of where it was.
_LEASH = 0.5
#: Rounds of widening the sliding boundary around cells the optimisation left inverted.
_WIDEN_ROUNDS = 3
#: The last optimisation pass works on the vertices of cells below this quality ...
_WORST_BELOW = 0.3
#: ... with the energy sum (1/mu)^p at this power (the worst cell of each vertex weighs most),
_WORST_POWER = 8.0
#: ... for at most this many rounds, and stops when a round raises the minimum by less.
_WORST_ROUNDS = 4
_WORST_GAIN = 1e-3
#: The snap's increments are halved at most this many times before a fold is taken as the
#: boundary's own: each halving costs a solve, and the untangling mends such folds. On the
#: 160-degree cap 4 halvings took 11 increments (snap 6.3-6.7 s, min quality 0.230), 2 took
#: 3 (3.3-3.5 s, 0.242; the untangling 1.5 s longer).
_SNAP_SUBDIVISIONS = 2
#: Rounds of flipping the cells below this quality and optimising their vertices again.
_FLIP_BELOW = 0.25
_FLIP_ROUNDS = 2
#: In that pass the boundary vertices of cells below this quality slide, pinned ones too.
_RELEASE_BELOW = 0.2
#: A smoothing pass may widen a probe's gap up to this many mean boundary edges where it is
#: smaller (:class:`~lvstudio.engine.coverage.KeepsCover`; about 1 % of D at 27.6k). Measured
#: on the 160-degree cap at 27.6k (largest gap, min quality): no limit 0.96 % of D, 0.223;
#: 0.4 0.91 %, 0.227; 0.32 0.79 %, 0.226; but at 3.8k 0.32 left the phantom's worst cell at
#: 0.108 and its rotated copy's at 0.150 (0.159 and 0.177 at 0.4 and without a limit).
_COVER_SLACK = 0.4


@dataclass
class FitResult:
    """A fitted mesh and everything known about how it was made.

    Attributes
    ----------
    mesh : the fitted mesh (file units).
    facets : (b, 3) int64, outward boundary facets.
    facet_tags : (b,) int32, the target tag each facet lies on (0 wall, k cap k).
    markers : tag -> name.
    fit_error : (n,) float64, distance of each boundary vertex to the target, NaN inside.
    quality : (m,) float64, signed mean ratio per cell.
    report : JSON-ready figures (see :func:`fit_report`).
    history : per-step rows (step, volume, min/mean quality, fit mean/max, ...).
    """

    mesh: TetMesh
    facets: np.ndarray
    facet_tags: np.ndarray
    markers: dict[int, str]
    fit_error: np.ndarray
    quality: np.ndarray
    report: dict
    history: list[dict] = field(default_factory=list)

    @property
    def n_inverted(self) -> int:
        return int((self.quality <= 0).sum())


class _Clock:
    """Per-stage wall times."""

    def __init__(self):
        self.times: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> float:
        now = time.perf_counter()
        self.times[stage] = self.times.get(stage, 0.0) + now - self._t
        self._t = now
        return self.times[stage]


def fit_events(
    target: Target, params: FitParams, template: TetMesh | None = None
) -> Generator[Event, None, FitResult]:
    """Fit a template to ``target``; yields events, returns a :class:`FitResult`.

    ``template`` overrides ``params.template`` (a mesh already in memory, e.g. a previous
    frame's fit for a warm start; it is used as given, without placement).
    """
    if params.mode == "thesis":
        from .thesis import thesis_events

        return (yield from thesis_events(target, params, template))
    return (yield from _default_events(target, params, template))


def _default_events(target: Target, params: FitParams, given: TetMesh | None):
    clock = _Clock()
    L = target.length_scale
    sigma = params.edge.sigma * L
    dist = SurfaceDistance(target.surface)

    # -- placement ------------------------------------------------------------------------
    if given is None:
        name = templates.resolve_template(params.template, target.moments)
        fine_ref = templates.load_template(name)
        coarse_name = templates.coarse_companion(name) if params.flow.coarse else None
        coarse_ref = templates.load_template(coarse_name) if coarse_name else None
        moments = templates.stored_moments(name) or mesh_moments(fine_ref)
        A, b = placing_map(moments, target.moments, params.placement.method, params.placement.scale)
        fine = fine_ref.with_points(apply_map(fine_ref.points, A, b))
        coarse = (
            None
            if coarse_ref is None
            else coarse_ref.with_points(apply_map(coarse_ref.points, A, b))
        )
    else:
        fine, coarse = given, None
    moving = coarse if coarse is not None else fine
    arrays = {"points": fine.points, "tets": fine.tets, "facets": fine.boundary_facets()}
    if coarse is not None:
        arrays |= {
            "coarse_points": coarse.points,
            "coarse_tets": coarse.tets,
            "coarse_facets": coarse.boundary_facets(),
        }
    clock.lap("placement")
    yield Event(
        "placement",
        f"template {name if given is None else 'given'}: {fine.n_points} vertices, "
        f"{fine.n_tets} cells"
        + (f"; flowing its {coarse.n_points}-vertex companion" if coarse is not None else ""),
        progress=0.05,
        arrays=arrays,
        meta={"mesh": "fine", "coarse": coarse is not None},
    )

    # -- background fields ----------------------------------------------------------------
    lo = np.minimum(target.surface.points.min(axis=0), moving.points.min(axis=0))
    hi = np.maximum(target.surface.points.max(axis=0), moving.points.max(axis=0))
    if params.gvf.adaptive:
        grid, U, bg_info = yield from _adaptive_fields(
            target, dist, lo, hi, sigma, L, params, clock
        )
    else:
        grid, U, bg_info = yield from _uniform_fields(target, dist, lo, hi, sigma, L, params, clock)

    # -- flow -----------------------------------------------------------------------------
    def force(x: np.ndarray) -> np.ndarray:
        return grid.interpolate(U, x)

    def fit_of(x: np.ndarray) -> np.ndarray:
        return dist.query(x).distance

    level = "coarse" if coarse is not None else "fine"
    flow = gvf_flow(moving, force, params.flow, sigma, fit_of)
    history: list[dict] = []
    while True:
        try:
            st = next(flow)
        except StopIteration as stop:
            outcome = stop.value
            break
        history.append(row := _step_row(st))
        yield Event(
            "flow",
            f"flow step {st.step}: fit {st.fit_mean / L:.2e} L, min quality {st.quality.min():.3f}",
            progress=0.25 + 0.45 * min(st.step / max(params.flow.max_steps, 1), 1.0),
            step=st.step,
            arrays={"points": st.points, "quality": st.quality},
            scalars={k: v for k, v in row.items() if k != "stage"},
            meta={"mesh": level},
        )
    clock.lap("flow")
    log.info("flow stopped after %d steps: %s", outcome.steps, outcome.reason)

    # -- carry the motion to the fine mesh, snap, relax -------------------------------------
    if coarse is not None:
        P = templates.prolongation(name, coarse_name)
        flowed = fine.points + P @ (outcome.points - coarse.points)
    else:
        flowed = outcome.points
    bnd = BoundaryTopology.of(fine)
    # Each attempt can leave a tangle that no vertex move undoes; the next is slower or
    # covers less. First the interior's quick path past a fold, then its careful one, then
    # the plain map without coverage pulls.
    attempts = [(params.snap.cover, "rest"), (params.snap.cover, "split")]
    if params.snap.cover:
        attempts.append((0, "split"))
    mapped = {}
    while attempts:
        cover, after_fold = attempts.pop(0)
        if cover not in mapped:
            xb, facet_tags, bmap = _boundary_positions(
                fine, bnd, flowed, target, dist, params, cover
            )
            offset = 0.0
            if params.snap.enabled and params.snap.volume_match:
                xb, offset = bnd.match_volume(xb, target.volume)
            mapped[cover] = xb, facet_tags, bmap, offset
        xb, facet_tags, bmap, offset = mapped[cover]
        # The interior is solved once more from the undeformed template with the final
        # boundary displacement: the quality the flow lost along the way need not stay.
        points, ext_info = extend_snap(fine, bnd.vertices, xb, params, after_fold)
        mesh = fine.with_points(points)
        q = mean_ratio(mesh.points, mesh.tets)
        history.append(_stage_row("snap", len(history) + 1, mesh, q, bnd, fit_of))
        clock.lap("snap")
        yield Event(
            "snap",
            f"snapped: min quality {q.min():.3f}, {int((q <= 0).sum())} inverted",
            0.8,
            arrays={"points": mesh.points, "quality": q},
            meta={"mesh": "fine", "volume_offset": offset, "cover": cover, **ext_info},
        )
        slide = None if bmap is None else bmap.sliding(bnd.vertices, mesh.n_points, offset)
        flips = None
        if params.smooth.flips and given is None:
            # A given mesh is kept as it is (a previous frame's cells, say).
            if facet_tags is None:
                facet_tags = tag_facets(mesh, mesh.boundary_facets(), target, dist)
            flips = Flips(facet_tags)
        mesh = optimise(mesh, params, slide, probes(target.surface), flips).compacted()
        facet_tags = facet_tags if flips is None else flips.tags
        if not ext_info["folded"]:
            # Without a fold both paths are the same.
            attempts = [a for a in attempts if a[0] != cover]
        if (mesh.quality() > 0).all() or not attempts:
            break
        again = (
            "extending the interior again in split increments"
            if attempts[0][0] == cover
            else "mapping again without the coverage pulls"
        )
        yield Event("snap", f"inverted cells after the snap; {again}", 0.8, level="warning")
    extra = {
        "snap": {
            "volume_offset": offset,
            "volume_offset_rel": offset / L,
            "cover": cover,
            **ext_info,
        },
        "flips": [] if flips is None else flips.taken,
        "background": bg_info,
    }
    return (
        yield from finish_events(
            mesh, target, dist, params, clock, outcome, history, extra, facet_tags, optimised=True
        )
    )


def _boundary_positions(fine, bnd, flowed, target, dist, params, cover):
    """Where the boundary vertices of the (flowed) template go on the target:
    ``(xb (nb, 3), facet tags or None, boundary map or None)``."""
    xb = flowed[bnd.vertices]
    if not params.snap.enabled:
        return xb, None, None
    if params.snap.method == "sphere":
        u, _ = untangle_on_sphere(template_sphere(fine.points[bnd.vertices]), bnd.local)
        bmap = map_boundary(
            target,
            bnd,
            u,
            xb,
            equalise=params.snap.equalise,
            relax=params.snap.relax,
            dist=dist,
            cover=cover,
        )
        log.info("boundary map: %s", bmap.info)
        return bmap.points, bmap.facet_tags, bmap
    if cover:
        xb, info = fit_boundary(
            xb,
            bnd.local,
            bnd.umbrella,
            target.surface,
            dist,
            iterations=cover,
            smoothness=params.snap.smoothness,
        )
        log.info("two-way fit: coverage %s", info.coverage)
    xb = dist.query(xb).closest
    if params.snap.relax:
        xb = relax_on_surface(
            xb, bnd.local, lambda p: dist.query(p).closest, iterations=params.snap.relax
        )
    return xb, None, None


def optimise(mesh: TetMesh, params: FitParams, slide=None, probe=None, flip=None) -> TetMesh:
    """Untangle (if needed) and smooth the interior; with ``slide = (mask, projector)`` the
    boundary vertices of poor cells may slide on their own region of the target too (the
    rest stay where the boundary map put them, which is what covers the target). With the
    target's ``probe (p, 3)`` (:func:`~lvstudio.engine.coverage.probes`) the smoothing's
    slides keep them covered; untangling may uncover them, validity comes first. With
    ``flip(mesh) -> mesh`` (a :class:`Flips`), a valid result has its poorest cells flipped
    and their vertices optimised again, for :data:`_FLIP_ROUNDS` rounds."""
    bnd_v = mesh.boundary_vertices()
    free = np.ones(mesh.n_points, dtype=bool)
    free[bnd_v] = False
    interior = free.copy()
    project = None
    q = mean_ratio(mesh.points, mesh.tets)
    if slide is not None:
        free |= slide[0] & cell_rings(mesh.tets, q < _SLIDE_BELOW, 1, mesh.n_points)
        bnd = BoundaryTopology.of(mesh)
        h = bnd.mean_edge(mesh.points[bnd.vertices])
        project = Leashed(slide[1], mesh.points.copy(), _LEASH * h)

    def keeping_cover(project, mesh):
        # Made afresh for each pass: its probes' limits are the gaps when the pass begins.
        # Only sliding vertices are guarded, and h is the mean edge of a sliding boundary.
        if slide is None or probe is None:
            return project
        return KeepsCover(project, mesh.points, mesh.boundary_facets(), probe, _COVER_SLACK * h)

    last_widen = _WIDEN_ROUNDS if slide is not None else 0
    for widen in range(1 + last_widen):
        bad = q <= 0
        if widen:
            if not bad.any():
                break
            # A cell folded onto a boundary facet whose vertices may not move (rim vertices,
            # or ones that keep the target covered) stays folded: as a last resort every
            # boundary vertex of its two-ring neighbourhood slides on the target, pinned
            # ones and rim vertices (along their rim) included.
            free |= cell_rings(mesh.tets, bad, 3, mesh.n_points)
        if bad.any():
            mesh = untangle(mesh, free, project=project)
            if widen < last_widen and not all_valid(mesh.points, mesh.tets):
                # Smoothing takes valid cells; the next round frees more vertices first.
                q = mean_ratio(mesh.points, mesh.tets)
                continue
        if params.smooth.iterations:
            mesh = smooth_quality(
                mesh, free, params.smooth.iterations, project=keeping_cover(project, mesh)
            )
        q = mean_ratio(mesh.points, mesh.tets)
    if not (params.smooth.iterations and (q > 0).all()):
        return mesh
    mesh = _polish(mesh, q, free, interior, slide, keeping_cover, params.smooth.iterations)
    for _ in range(_FLIP_ROUNDS if flip is not None else 0):
        flipped = flip(mesh)
        if flipped is mesh:
            break
        mesh, q = flipped, mean_ratio(flipped.points, flipped.tets)
        # A contraction leaves the vertex it merged away in no cell: it no longer moves.
        free = free & mesh.used()
        mesh = _polish(mesh, q, free, interior, slide, keeping_cover, params.smooth.iterations)
    return mesh


class Flips:
    """The flip pass of a fit (:func:`~lvstudio.engine.flips.flip_poor_cells` on the cells
    below :data:`_FLIP_BELOW`), keeping the boundary facets' ``tags`` up to date."""

    def __init__(self, tags: np.ndarray):
        self.tags = tags
        self.taken: list[dict] = []

    def __call__(self, mesh: TetMesh) -> TetMesh:
        out, self.tags, info = flip_poor_cells(mesh, self.tags, _FLIP_BELOW)
        self.taken.append(info.to_dict())
        return out


def _polish(mesh, q, free, interior, slide, keeping_cover, iterations: int) -> TetMesh:
    """The last pass of :func:`optimise`: :func:`_raise_minimum` with the boundary vertices
    of the very worst cells released as well."""
    if slide is not None:
        # The boundary vertices of the very worst cells slide too, pinned ones included:
        # where a crease of the target is finer than the template (the phantom's aortic
        # lip at 3.8k), the worst cells have only pinned vertices to move.
        poorest = cell_rings(mesh.tets, q < _RELEASE_BELOW, 1, mesh.n_points)
        free = free | (poorest & ~interior)
    # Off the leash: on the 160-degree cap the worst cell's released vertices had to go
    # farther (min quality 0.196 leashed, 0.207 not).
    unleashed = None if slide is None else slide[1]
    return _raise_minimum(mesh, q, free, lambda m: keeping_cover(unleashed, m), iterations)


def _raise_minimum(mesh: TetMesh, q: np.ndarray, free: np.ndarray, project_for, iterations: int):
    """Optimise the vertices of the worst cells for their worst cell, round by round, until
    the minimum quality stops rising; ``project_for(mesh)`` is each round's projector. The
    sum of ``1/mu`` that :func:`smooth_quality` lowers settles where a vertex's one poor cell
    is outweighed by its many good ones."""
    for _ in range(_WORST_ROUNDS):
        near = cell_rings(mesh.tets, q < _WORST_BELOW, 1, mesh.n_points)
        if not (near & free).any():
            break
        mesh = smooth_quality(
            mesh, near & free, iterations, project=project_for(mesh), power=_WORST_POWER
        )
        before, q = q.min(), mean_ratio(mesh.points, mesh.tets)
        if q.min() < before + _WORST_GAIN:
            break
    return mesh


def finish_events(
    mesh,
    target,
    dist,
    params,
    clock,
    outcome,
    history,
    extra=None,
    facet_tags=None,
    slide=None,
    optimised=False,
):
    """The common end of every fit: :func:`optimise` (unless ``optimised``), tag the facets
    (by the boundary map's regions if given, else by the nearest target face), measure;
    yields the ``smooth`` and ``done`` events and returns the :class:`FitResult`."""
    if not optimised:
        mesh = optimise(mesh, params, slide, probes(target.surface))
    bnd = BoundaryTopology.of(mesh)
    q = mean_ratio(mesh.points, mesh.tets)
    history.append(
        _stage_row("smooth", len(history) + 1, mesh, q, bnd, lambda x: dist.query(x).distance)
    )
    clock.lap("smooth")
    yield Event(
        "smooth",
        f"optimised: min quality {q.min():.3f}, mean {q.mean():.3f}",
        0.9,
        arrays={
            "points": mesh.points,
            "quality": q,
            "tets": mesh.tets,
            "facets": mesh.boundary_facets(),
        },
        meta={"mesh": "fine"},
    )
    result = _finish(mesh, q, target, dist, params, clock, outcome, history, facet_tags)
    result.report |= extra or {}
    yield done_event(result, "done")
    return result


def done_event(result: FitResult, what: str) -> Event:
    """The ``done`` event of a finished fit (``what`` opens its message)."""
    rep = result.report
    return Event(
        "done",
        f"{what}: {rep['quality']['inverted']} inverted, fit max {rep['fit']['max_rel']:.2e} L",
        1.0,
        arrays={
            "points": result.mesh.points,
            "quality": result.quality,
            "fit_error": result.fit_error,
            "facet_tags": result.facet_tags,
        },
        scalars=_summary_scalars(rep),
        meta={"mesh": "fine"},
    )


def _uniform_fields(target, dist, lo, hi, sigma, L, params, clock):
    """Distance, edge map and GVF on a uniform Kuhn grid (yields their events)."""
    grid = BoxGrid.around(lo, hi, params.gvf.h * sigma, margin=params.gvf.margin * L)
    bg = grid.mesh
    clock.lap("background")
    yield Event(
        "background",
        f"background grid {grid.shape[0]}x{grid.shape[1]}x{grid.shape[2]} cubes, "
        f"{grid.n_points} vertices",
        progress=0.08,
        meta={"origin": grid.origin.tolist(), "h": grid.h, "shape": list(grid.shape)},
    )
    if params.distance.method == "exact":
        g = dist.query(bg.points).distance
    else:
        g = solve_eikonal(bg, target.surface, beta=params.distance.eikonal_beta * grid.h).g
    clock.lap("distance")
    yield Event("distance", f"distance ({params.distance.method})", 0.15, arrays={"g": g})
    f = edge_map(g, sigma, normalise=params.edge.normalise)
    clock.lap("edge_map")
    yield Event("edge_map", f"edge map, sigma = {sigma:.4g}", 0.17, arrays={"f": f})
    gvf = solve_gvf(
        bg,
        f,
        params.gvf.alpha,
        fixed_boundary=grid.is_boundary_point,
        method=params.gvf.method,
        dt=params.gvf.dt * L**2,
        max_steps=params.gvf.max_time_steps,
    )
    clock.lap("gvf")
    yield Event("gvf", f"GVF ({params.gvf.method})", 0.25, arrays={"U": gvf.U})
    return grid, gvf.U, {"adaptive": False, "n_points": grid.n_points}


def _adaptive_fields(target, dist, lo, hi, sigma, L, params, clock):
    """The same fields on a background refined where the GVF's error estimate is large
    (:func:`lvstudio.engine.adapt.adaptive_background`); yields the same events, the
    background event carrying the refined mesh (``bg_points``, ``bg_tets``)."""
    from .adapt import adaptive_background

    if params.distance.method != "exact" or params.gvf.method != "steady":
        raise ParameterError(
            "gvf.adaptive = true needs distance.method = exact and gvf.method = steady"
        )
    grid, U, rep = adaptive_background(
        dist,
        lo,
        hi,
        params.gvf.h_coarse * sigma,
        sigma,
        params.gvf.alpha,
        margin=params.gvf.margin * L,
        h_min=params.gvf.h * sigma,
        budget=params.gvf.budget,
        normalise=params.edge.normalise,
    )
    clock.lap("background")
    info = {"adaptive": True, "n_points": grid.n_points, **rep.as_dict()}
    yield Event(
        "background",
        f"adaptive background: {grid.n_points} vertices after {len(rep.levels)} levels "
        f"({rep.stopped})",
        progress=0.2,
        arrays={"bg_points": grid.mesh.points, "bg_tets": grid.mesh.tets},
        meta={
            "origin": grid.origin.tolist(),
            "h": grid.h,
            "shape": list(grid.shape),
            "adaptive": True,
        },
    )
    yield Event("distance", "distance (exact)", 0.21, arrays={"g": rep.g})
    yield Event("edge_map", f"edge map, sigma = {sigma:.4g}", 0.22, arrays={"f": rep.f})
    yield Event("gvf", "GVF (steady, adaptive background)", 0.25, arrays={"U": U})
    return grid, U, info


def extend_snap(
    mesh: TetMesh,
    vertices: np.ndarray,
    xb: np.ndarray,
    params: FitParams,
    after_fold: str = "split",
) -> tuple[np.ndarray, dict]:
    """``(points (n, 3), info)``: ``mesh`` with its boundary ``vertices`` moved to ``xb (nb, 3)``
    and its interior carried along by the extension the parameters choose (in increments;
    ``after_fold`` as in :func:`~lvstudio.engine.extension.extend_in_increments`)."""
    model = "elastic" if params.flow.interior == "elastic" else "harmonic"
    return extend_in_increments(
        mesh.points,
        mesh.tets,
        vertices,
        xb,
        increments=params.snap.increments,
        p=params.flow.p,
        model=model,
        max_subdivisions=_SNAP_SUBDIVISIONS,
        after_fold=after_fold,
    )


def _stage_row(stage, step, mesh, q, bnd, fit_of) -> dict:
    """A history row for a stage that is not a flow step (snap, smooth)."""
    d = fit_of(mesh.points[bnd.vertices])
    return {
        "stage": stage,
        "step": step,
        "volume": mesh.volume,
        "min_quality": float(q.min()),
        "mean_quality": float(q.mean()),
        "fit_mean": float(d.mean()),
        "fit_max": float(d.max()),
        "tau": float("nan"),
        "max_move": float("nan"),
    }


def _step_row(st) -> dict:
    return {
        "stage": "flow",
        "step": st.step,
        "volume": st.volume,
        "min_quality": float(st.quality.min()),
        "mean_quality": float(st.quality.mean()),
        "fit_mean": st.fit_mean,
        "fit_max": st.fit_max,
        "tau": st.tau,
        "max_move": st.max_move,
    }


def tag_facets(mesh: TetMesh, facets: np.ndarray, target: Target, dist: SurfaceDistance):
    """(b,) int32: the tag of the target face nearest to each facet's centroid."""
    centroids = mesh.points[facets].mean(axis=1)
    face = dist.query(centroids).face
    return target.surface.face_tags[face].astype(np.int32)


def _finish(mesh, q, target, dist, params, clock, outcome, history, tags=None) -> FitResult:
    facets = mesh.boundary_facets()
    bverts = np.unique(facets)
    d_b = dist.query(mesh.points[bverts]).distance
    fit_error = np.full(mesh.n_points, np.nan)
    fit_error[bverts] = d_b
    if tags is None:
        tags = tag_facets(mesh, facets, target, dist)
    report = fit_report(mesh, q, facets, d_b, target, dist, params, clock, outcome)
    return FitResult(mesh, facets, tags, dict(target.markers), fit_error, q, report, history)


def hausdorff(mesh: TetMesh, facets: np.ndarray, target: Target, dist: SurfaceDistance):
    """Both one-sided Hausdorff distances between the mesh boundary and the target surface,
    sampled at vertices and triangle centroids (``(mesh_to_target, target_to_mesh)``)."""
    from .surface import Surface

    bsurf = Surface(mesh.points, facets)
    pts = np.concatenate([mesh.points[np.unique(facets)], bsurf.triangles.mean(axis=1)])
    m2t = float(dist.query(pts).distance.max())
    t2m = float(SurfaceDistance(bsurf).query(probes(target.surface)).distance.max())
    return m2t, t2m


def fit_report(mesh, q, facets, d_b, target, dist, params, clock, outcome) -> dict:
    """The JSON-ready figures of a fit (lengths in file units and relative to ``L``)."""
    from lvstudio import __version__

    L = target.length_scale
    m2t, t2m = hausdorff(mesh, facets, target, dist)
    vol = mesh.volume
    dih = np.degrees(dihedral_angles(mesh.points, mesh.tets).min())
    return {
        "version": __version__,
        "parameters": params.flat(),
        "target": target.describe(),
        "mesh": {"n_points": mesh.n_points, "n_tets": mesh.n_tets, "n_facets": len(facets)},
        "stages_s": dict(clock.times),
        "flow": {"steps": outcome.steps, "stopped_because": outcome.reason},
        "volume": {
            "mesh": vol,
            "target": target.volume,
            "rel_error": (vol - target.volume) / target.volume,
        },
        "fit": {
            "mean": float(d_b.mean()),
            "max": float(d_b.max()),
            "mean_rel": float(d_b.mean() / L),
            "max_rel": float(d_b.max() / L),
            "hausdorff_mesh_to_target": m2t,
            "hausdorff_target_to_mesh": t2m,
            "hausdorff_mesh_to_target_rel": m2t / L,
            "hausdorff_target_to_mesh_rel": t2m / L,
            "length_scale": L,
        },
        "quality": {
            "min": float(q.min()),
            "mean": float(q.mean()),
            "p1": float(np.percentile(q, 1)),
            "min_dihedral_deg": float(dih),
            "inverted": int((q <= 0).sum()),
        },
    }


def _summary_scalars(report: dict) -> dict:
    return {
        "volume": report["volume"]["mesh"],
        "target_volume": report["volume"]["target"],
        "min_quality": report["quality"]["min"],
        "mean_quality": report["quality"]["mean"],
        "fit_mean": report["fit"]["mean"],
        "fit_max": report["fit"]["max"],
        "inverted": float(report["quality"]["inverted"]),
    }


def check_valid(result: FitResult, allow_invalid: bool = False) -> None:
    """Raise :class:`FitError` if the mesh has inverted cells (unless allowed), naming where."""
    bad = np.flatnonzero(result.quality <= 0)
    if len(bad) == 0 or allow_invalid:
        return
    c = result.mesh.points[result.mesh.tets[bad]].mean(axis=1)
    L = result.report["fit"]["length_scale"]
    where = ", ".join(f"({x:.4g}, {y:.4g}, {z:.4g})" for x, y, z in c[:3])
    raise FitError(
        f"the fitted mesh has {len(bad)} inverted cells (first at {where}; L = {L:.4g}); "
        "no output written. Try other parameters or --allow-invalid to write it anyway"
    )
