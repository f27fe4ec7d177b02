"""Thesis mode: the thesis's Algorithm 2 run as written, so that its behaviour can be shown.

Per iteration, everything lives on the current (moving) template mesh:

1. ``g``, the distance of the mesh's vertices to the target (exact, or the FEM Eikonal solved on
   the template mesh with ``distance.method = "eikonal"``), and the edge map ``f`` (eq. 2.2;
   the thesis's unnormalised ``f`` when ``edge.normalise`` is false);
2. *one* backward-Euler pseudo-time step of the GVF (eq. 2.39) from the previous iteration's
   ``U``, with ``U = 0`` on the template's boundary (eq. 2.31; :class:`PseudoTimeGVF`);
3. one step of Unicorn's ElasticSmoother (:class:`~.elastic_smoother.ElasticSmoother`) driven
   by ``U`` with every vertex free ("the vertices at the boundary of the mesh (sphere) are
   allowed to move", chapter 4; stock Unicorn pins them), ``E = 1``, ``nu = 0``, weight
   ``1 / Q^p`` (``flow.p``) and each cell's rest size its longest edge, as Unicorn's own
   callers set ``h0`` (``MeshQuality::myDiameter``);
4. stop when the relative volume change of the step falls below ``flow.volume_tol``, or at
   ``flow.max_steps``.

Then ``smooth.iterations`` passes of the thesis's "local averaging" (:func:`local_averaging`).
No snap: the thesis has none. Ignored here: ``gvf.h``, ``gvf.margin``, ``gvf.method``,
``gvf.max_time_steps``, ``flow.interior``, ``flow.step``, ``flow.move_tol``,
``flow.stagnation``, ``flow.coarse`` and ``snap.*``.

What it shows (the ellipsoid case of chapter 4, measured): ``U`` is zero on the boundary by
construction, so the boundary is moved only by the elastic stress and by the force at
interior vertices next to it; and after ``N`` iterations the GVF has advanced ``N dt`` in
pseudo-time (0.0001 per iteration in the thesis), a small fraction of its time to steady state,
so ``|U|`` stays small and the mesh moves essentially under the smoother's own stress. The
volume-change stop fires when that stress has relaxed, far from the target. Measured on the
3.8k ball (preset ``thesis``): p = 2 stops after 181 iterations at volume 1.82 (the
ellipsoid's: 1.41), mean fit 0.07, no cell inverted -- a shrunk ball, since a rest size of the
longest edge is a uniform tension; a force 50 times weaker changes the iterates by 3e-5 of
their motion. With the smoother's default rest size (volume-equivalent) the ball grows
instead (volume 4.86); with the GVF at its steady state every iteration (normalised f,
sigma = 0.1 L, dt = 1000 L^2) it stops at volume 2.48, no cell inverted either.

Events: ``placement``; at the first iteration ``distance`` (``g (n,)``), ``edge_map``
(``f (n,)``) and ``gvf`` (``U (n, 3)``), all at the *template's* vertices (``meta["mesh"] =
"fine"``; there is no background grid); one ``flow`` event per iteration (``points``,
``quality``, ``U``; scalars as in the default mode plus ``volume_change``, ``inverted``,
``force_max``, ``force_boundary_max``, ``interior_move``); ``smooth``; ``done``. The result's
report carries a ``thesis`` section (see :func:`thesis_events`). A mesh that inverts is
reported, never raised: :func:`~.pipeline.check_valid` decides later.
"""

from __future__ import annotations

import logging
from collections.abc import Generator

import numpy as np
import scipy.sparse as sp

from . import templates
from .distance import SurfaceDistance
from .edgemap import edge_map
from .eikonal import _cell_sizes, solve_eikonal
from .elastic_smoother import MIN_STEPS, ElasticSmoother, unsigned_quality
from .errors import FitError, InputError, ParameterError
from .events import Event
from .fem import P1Basis, condense, expand, mass
from .flow import BoundaryTopology, FlowOutcome, FlowStep
from .gvf import _system
from .params import FitParams
from .pipeline import FitResult, _Clock, _finish, _stage_row, _step_row, done_event
from .placement import apply_map, mesh_moments, placing_map
from .solvers import SPDSolver
from .target import Target
from .tetmesh import TetMesh, cell_diameters, mean_ratio

log = logging.getLogger(__name__)

#: How the thesis mode sets the smoother's rest size per cell (recorded in the report).
H0_RULE = "longest edge of each cell (Unicorn's callers: MeshQuality::myDiameter)"


class PseudoTimeGVF:
    """The GVF one backward-Euler pseudo-time step at a time (eq. 2.39), on a moving mesh.

    ``step(mesh, f, U_old)`` solves, per component,
    ``(M + dt (alpha K + M_w)) U = M U_old + dt b`` on ``mesh`` as it is now, with ``U = 0`` at
    the ``fixed`` vertices (the matrices are :func:`~.gvf._system`'s). The mesh may move
    between steps (same connectivity); the multigrid hierarchy of the first step is reused as
    a preconditioner for the later, nearby matrices.

    Parameters
    ----------
    alpha : GVF weight, > 0 (units as in :mod:`~.gvf`).
    dt : pseudo-time step, > 0, length^2.
    fixed : (nf,) int64, the vertices where ``U = 0`` (the template's boundary).
    """

    def __init__(self, alpha: float, dt: float, fixed: np.ndarray):
        if not np.isfinite(alpha) or alpha <= 0:
            raise ParameterError(f"the GVF weight alpha must be positive, got {alpha}")
        if not np.isfinite(dt) or dt <= 0:
            raise ParameterError(f"the GVF pseudo-time step dt must be positive, got {dt}")
        self.alpha, self.dt = float(alpha), float(dt)
        self.fixed = np.asarray(fixed, dtype=np.int64)
        self._solver: SPDSolver | None = None

    def step(self, mesh: TetMesh, f: np.ndarray, U_old: np.ndarray) -> np.ndarray:
        """(n, 3) float64: ``U`` after one step from ``U_old (n, 3)``, for ``f (n,)``."""
        basis = P1Basis.of(mesh)
        A, b, _ = _system(basis, f, self.alpha, "p0")
        M = mass(basis)
        zero = np.zeros((len(self.fixed), 3))
        W_II, r_I, free = condense(M + self.dt * A, M @ U_old + self.dt * b, self.fixed, zero)
        if self._solver is None:
            self._solver = SPDSolver(W_II)
        else:
            self._solver = self._solver.with_matrix(W_II)
        return expand(self._solver.solve(r_I, x0=U_old[free]), free, self.fixed, zero)


def local_averaging(mesh: TetMesh, passes: int, free: np.ndarray | None = None) -> TetMesh:
    """The thesis's Laplacian smoothing ("local averaging", figure 4.4).

    Each pass moves every free vertex to the centroid of its edge neighbours, all at once
    (Jacobi). Nothing keeps a cell from inverting: this is the plain smoother of the thesis.

    Parameters
    ----------
    mesh : the mesh.
    passes : number of passes (the thesis: 5), >= 0.
    free : (n,) bool, the vertices that move; default: every vertex off the boundary.
    """
    if passes < 0:
        raise ParameterError(f"local averaging passes = {passes}, expected >= 0")
    n = mesh.n_points
    if free is None:
        free = np.ones(n, dtype=bool)
        free[mesh.boundary_vertices()] = False
    free = np.asarray(free, dtype=bool)
    e = mesh.edges
    adj = sp.csr_matrix(
        (np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)
    )
    deg = np.maximum(np.asarray(adj.sum(axis=1)).ravel(), 1.0)
    x = mesh.points.copy()
    for _ in range(passes):
        x[free] = ((adj @ x) / deg[:, None])[free]
    return mesh.with_points(x)


def _place(params: FitParams, target: Target, given: TetMesh | None) -> TetMesh:
    if given is not None:
        return given
    ref = templates.load_template(params.template)
    moments = templates.stored_moments(params.template) or mesh_moments(ref)
    A, b = placing_map(moments, target.moments, params.placement.method, params.placement.scale)
    return ref.with_points(apply_map(ref.points, A, b))


def _usable(mesh: TetMesh) -> str:
    """Why the P1 forms cannot be assembled on ``mesh`` (non-finite or degenerate), or ``""``."""
    if not np.isfinite(mesh.points).all():
        return "the mesh blew up (non-finite vertex positions)"
    q = unsigned_quality(mesh.points, mesh.tets)
    if not np.all(q > 0):
        return f"{int((~(q > 0)).sum())} cells degenerated (zero volume)"
    return ""


def thesis_events(
    target: Target, params: FitParams, template: TetMesh | None = None
) -> Generator[Event, None, FitResult]:
    """Algorithm 2 of the thesis on ``target`` (see the module notes); yields events, returns a
    :class:`~.pipeline.FitResult`.

    ``template`` overrides ``params.template`` (used as given, without placement). The report
    is the default mode's (:func:`~.pipeline.fit_report`) plus ``report["thesis"]``:
    ``gvf_dt`` and ``gvf_pseudo_time`` (length^2), ``force_max`` / ``force_boundary_max``
    (largest ``|U|`` over the run, everywhere / on the boundary; units of ``grad f``),
    ``smoother`` (p, E, nu, h0 rule, first and last ``k``), ``volume_stop_min_steps``,
    ``inverted_max`` and ``first_inverted_step`` during the iterations, ``displacement``
    (mean / max vertex displacement from the placed template, boundary and interior, in file
    units), ``laplacian`` (passes, min quality and inverted cells before / after) and ``valid``.
    """
    clock = _Clock()
    L = target.length_scale
    sigma = params.edge.sigma * L
    dt = params.gvf.dt * L**2
    dist = SurfaceDistance(target.surface)

    mesh0 = _place(params, target, template)
    bnd = BoundaryTopology.of(mesh0)
    clock.lap("placement")
    yield Event(
        "placement",
        f"thesis mode, template {params.template}: {mesh0.n_points} vertices, {mesh0.n_tets} cells",
        progress=0.05,
        arrays={"points": mesh0.points, "tets": mesh0.tets, "facets": bnd.facets},
        meta={"mesh": "fine", "coarse": False},
    )

    gvf = PseudoTimeGVF(params.gvf.alpha, dt, bnd.vertices)
    U = np.zeros((mesh0.n_points, 3))
    smoother = ElasticSmoother(
        mesh0,
        p=params.flow.p,
        E=1.0,
        nu=0.0,
        h0=cell_diameters(mesh0.points, mesh0.tets),
        fixed=np.zeros(mesh0.n_points, dtype=bool),
        force=lambda _x: U,
    )
    k_first = smoother.k
    points = mesh0.points
    volume = float(np.abs(mesh0.signed_volumes).sum())
    history: list[dict] = []
    steps, reason = 0, "step limit"
    force_max = force_bnd_max = 0.0
    inverted_max, first_inverted = 0, None
    interior = np.ones(mesh0.n_points, dtype=bool)
    interior[bnd.vertices] = False

    for it in range(1, params.flow.max_steps + 1):
        current = mesh0.with_points(points)
        why = _usable(current)
        if why:
            reason = why
            break
        if params.distance.method == "exact":
            g = dist.query(points).distance
        else:
            try:
                g = solve_eikonal(
                    current,
                    dist,
                    beta=params.distance.eikonal_beta * _cell_sizes(P1Basis.of(current)),
                ).g
            except InputError as err:
                reason = f"the Eikonal cannot be solved on the moved mesh: {err}"
                break
        clock.lap("distance")
        f = edge_map(g, sigma, normalise=params.edge.normalise)
        clock.lap("edge_map")
        U = gvf.step(current, f, U)
        clock.lap("gvf")
        if it == 1:
            meta = {"mesh": "fine"}
            yield Event(
                "distance",
                f"distance ({params.distance.method}) at the template's vertices",
                0.07,
                arrays={"g": g},
                meta=meta,
            )
            yield Event(
                "edge_map", f"edge map, sigma = {sigma:.4g}", 0.08, arrays={"f": f}, meta=meta
            )
            yield Event(
                "gvf",
                f"GVF: one pseudo-time step of {dt:.3g}, U = 0 on the boundary",
                0.09,
                arrays={"U": U},
                meta=meta,
            )
        u_norm = np.linalg.norm(U, axis=1)
        force_max = max(force_max, float(u_norm.max()))
        force_bnd_max = max(force_bnd_max, float(u_norm[bnd.vertices].max()))
        try:
            s = smoother.step()
        except FitError as err:
            reason = f"the elastic smoother failed: {err}"
            break
        if not np.isfinite(s.points).all():
            reason = "the mesh blew up (non-finite vertex positions)"
            break
        move = np.linalg.norm(s.points - points, axis=1)
        h = bnd.mean_edge(points[bnd.vertices])
        points = s.points
        steps = it
        change = abs(s.volume - volume) / abs(volume) if volume else float("inf")
        volume = s.volume
        if s.inverted and first_inverted is None:
            first_inverted = it
        inverted_max = max(inverted_max, s.inverted)
        d_b = dist.query(points[bnd.vertices]).distance
        q = mean_ratio(points, mesh0.tets)
        st = FlowStep(
            it,
            points,
            q,
            volume,
            tau=s.k,
            max_move=float(move[bnd.vertices].max()) / h,
            retries=s.halvings,
            fit_mean=float(d_b.mean()),
            fit_max=float(d_b.max()),
        )
        row = _step_row(st) | {
            "volume_change": change,
            "inverted": float(s.inverted),
            "force_max": float(u_norm.max()),
            "force_boundary_max": float(u_norm[bnd.vertices].max()),
            "interior_move": float(move[interior].max()) / h if interior.any() else 0.0,
        }
        history.append(row)
        clock.lap("flow")
        yield Event(
            "flow",
            f"thesis step {it}: volume {volume:.4g}, fit {st.fit_mean / L:.2e} L, "
            f"min quality {q.min():.3f}, {s.inverted} inverted",
            progress=0.1 + 0.75 * min(it / max(params.flow.max_steps, 1), 1.0),
            step=it,
            arrays={"points": points, "quality": q, "U": U},
            scalars=row,
            meta={"mesh": "fine"},
            level="warning" if s.inverted else "info",
        )
        if it > MIN_STEPS and change < params.flow.volume_tol:
            reason = "relative volume change below volume_tol"
            break
    clock.lap("flow")
    log.info("thesis mode stopped after %d steps: %s", steps, reason)

    flowed = mesh0.with_points(points)
    q_before = mean_ratio(flowed.points, flowed.tets)
    mesh = local_averaging(flowed, params.smooth.iterations)
    q = mean_ratio(mesh.points, mesh.tets)
    history.append(
        _stage_row("smooth", len(history) + 1, mesh, q, bnd, lambda x: dist.query(x).distance)
    )
    clock.lap("smooth")
    yield Event(
        "smooth",
        f"local averaging, {params.smooth.iterations} passes: min quality {q.min():.3f}, "
        f"{int((q <= 0).sum())} inverted",
        0.9,
        arrays={"points": mesh.points, "quality": q},
        meta={"mesh": "fine"},
    )

    outcome = FlowOutcome(points, steps, reason, history)
    result = _finish(mesh, q, target, dist, params, clock, outcome, history)
    moved = np.linalg.norm(mesh.points - mesh0.points, axis=1)
    result.report["thesis"] = {
        "gvf_dt": dt,
        "gvf_pseudo_time": steps * dt,
        "force_max": force_max,
        "force_boundary_max": force_bnd_max,
        "smoother": {
            "p": params.flow.p,
            "E": 1.0,
            "nu": 0.0,
            "h0": H0_RULE,
            "fixed_vertices": 0,
            "k_first": k_first,
            "k_last": history[-1]["tau"] if history else k_first,
        },
        "volume_stop_min_steps": MIN_STEPS,
        "inverted_max": inverted_max,
        "first_inverted_step": first_inverted,
        "displacement": {
            "boundary_mean": float(moved[bnd.vertices].mean()),
            "boundary_max": float(moved[bnd.vertices].max()),
            "interior_mean": float(moved[interior].mean()) if interior.any() else 0.0,
            "interior_max": float(moved[interior].max()) if interior.any() else 0.0,
        },
        "laplacian": {
            "passes": params.smooth.iterations,
            "min_quality_before": float(q_before.min()),
            "min_quality_after": float(q.min()),
            "inverted_before": int((q_before <= 0).sum()),
            "inverted_after": int((q <= 0).sum()),
        },
        "valid": bool((q > 0).all()),
    }
    if not result.report["thesis"]["valid"]:
        log.warning("thesis mode: %d inverted cells in the result", result.n_inverted)
    yield done_event(result, f"thesis mode done after {steps} steps ({reason})")
    return result
