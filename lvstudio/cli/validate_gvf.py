"""``lvstudio validate gvf-error``: the GVF's a posteriori error estimate (thesis sec. 2.4.2).

The thesis's illustration in 3D: the edge map of the sphere of radius 0.3 centred in the cube
``[-1, 1]^3``, ``f = exp(-(0.3 - r)^2 / (2 sigma^2)) / (sigma sqrt(2 pi))`` with ``sigma =
0.5``, and the GVF with ``alpha = 0.2``. The thesis prints the exponent unsquared,
``-(0.3 - r) / (2 sigma^2)``: that ``f`` grows monotonically with ``r`` and has no ridge on the
circle, so it is no edge map (a typo for the square); we take the squared, distance-based form,
the one ``edge_map`` computes from the distance ``|r - 0.3|``. ``--sigma`` changes the width
(the fit's default is 0.1 of the target's size: a sharper, more local field). 2D (the thesis's
square) is not implemented: the background is 3D.

The GVF is computed as the fit computes it: P1 on a Kuhn grid, from the edge map at the
vertices (cellwise ``|grad f_h|^2``). Its error is measured against the GVF of the *exact* edge
map, by the dual-weighted residual with the exact data: the estimate's DWR part (``phi - pi
phi``, cell residuals and facet jumps) plus the data term ``rho(U_h)(pi phi)`` (what the
vertex sampling of ``f`` costs) make the full estimate. The goal is the normal component of the
error near the sphere, ``J(e) = (f n / int f, e)`` (``--goal band``), or over the whole cube
(``--goal mean``, ``psi = n / |Omega|``); the plain ``psi = 1`` per component is zero by
symmetry here. The reference value of ``J`` is the Richardson extrapolation (``h^2``) of the
two finest uniform levels, so the true errors and effectivity indices of coarser levels and of
the adaptive meshes are known; the finest uniform level's is the extrapolation's own. The
observed order of ``J`` is printed with it: far from 2 (small ``--sigma``: the uniform levels
are pre-asymptotic), ``--reference corrected`` takes the finest adaptive level's ``J`` plus
its estimate instead (then the effectivities test the estimate's consistency across levels,
not its truth).

Uniform levels have ``4 * 2^l`` cubes per side. The adaptive meshes start from ``8^3`` cubes
and refine by newest-vertex bisection the cells carrying the largest indicators (bulk
fraction ``--fraction``, or the thesis's fixed ``--cell-tol``), until ``--budget`` vertices.
``-o DIR`` writes ``gvf_error.json`` (per level: vertices, cells, estimate, data term, bound,
true error, effectivity) and ``gvf_error.png`` (estimate and true error against vertices, log-
log, uniform and adaptive; a slice of the last adaptive mesh coloured by refinement depth).
"""

from __future__ import annotations

import argparse
import time
from itertools import pairwise
from pathlib import Path

import numpy as np

from lvstudio.engine.adapt import AdaptiveBackground, adaptive_gvf
from lvstudio.engine.atomic import write_json
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.fem import P1Basis
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.gvf_error import GOALS, GVFProblem, ProblemData, goal_density
from lvstudio.engine.plots import _figure, _save
from lvstudio.engine.tetmesh import _EDGES

#: The thesis's case: sphere radius, edge-map width, GVF weight.
RADIUS, SIGMA, ALPHA = 0.3, 0.5, 0.2


def normal(x: np.ndarray) -> np.ndarray:
    """(q, 3) the sphere's outward normal direction ``x / |x|`` (0 at the centre)."""
    r = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, r, out=np.zeros_like(x), where=r > 0)


class SphereStudy:
    """The sphere's edge map of width ``sigma`` and one level's solve and estimate.

    Called as ``adaptive_gvf``'s step: ``(mesh, f, direction, fixed, estimate) -> (U, est)``,
    the fit's GVF on ``mesh`` and its estimate against the exact edge map's GVF.
    """

    def __init__(self, sigma: float, goal: str, dual: str, jumps: bool):
        self.sigma, self.goal, self.dual, self.jumps = sigma, goal, dual, jumps

    def edge_map(self, x: np.ndarray) -> np.ndarray:
        """(q,) the thesis's (unnormalised) edge map at points ``x (q, 3)``."""
        s = self.sigma
        r = np.linalg.norm(x, axis=1)
        return np.exp(-((r - RADIUS) ** 2) / (2 * s**2)) / (s * np.sqrt(2 * np.pi))

    def data(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``c = |grad f|^2`` and ``g = c grad f`` of the exact edge map at ``x (q, 3)``."""
        r = np.linalg.norm(x, axis=1)
        grad = (-(r - RADIUS) / self.sigma**2 * self.edge_map(x))[:, None] * normal(x)
        c = np.einsum("qd,qd->q", grad, grad)
        return c, c[:, None] * grad

    def fields(self, x: np.ndarray):
        """Distance, edge map and normal at ``x``: ``adaptive_gvf``'s ``fields``."""
        return np.abs(np.linalg.norm(x, axis=1) - RADIUS), self.edge_map(x), normal(x)

    def __call__(self, mesh, f, direction, fixed, estimate=True):
        data = ProblemData.from_edge_map(P1Basis.of(mesh), f)
        U = GVFProblem.of(mesh, ALPHA, data, fixed).solve()
        exact = GVFProblem.of(mesh, ALPHA, ProblemData.from_function(mesh, self.data), fixed)
        psi = goal_density(mesh, self.edge_map if self.goal == "band" else None, normal, 3)
        return U, exact.estimate(U, exact.dual(psi, self.dual), psi, self.jumps)


def _grid(n: int) -> BoxGrid:
    return BoxGrid(-np.ones(3), 2.0 / n, (n, n, n))


def uniform_levels(levels: int, study: SphereStudy) -> list[dict]:
    """Rows of the uniform levels ``4 * 2^l`` cubes per side, ``l < levels``."""
    rows = []
    for level in range(levels):
        t0 = time.perf_counter()
        grid = _grid(4 * 2**level)
        mesh = grid.mesh
        _, est = study(mesh, study.edge_map(mesh.points), None, grid.is_boundary_point)
        rows.append(est.row() | {"level": level, "seconds": time.perf_counter() - t0})
    return rows


def adaptive_levels(study: SphereStudy, args) -> tuple[list[dict], AdaptiveBackground]:
    """Rows of the adaptive levels from ``8^3`` cubes, and the last background."""
    bg, _, report = adaptive_gvf(
        AdaptiveBackground.of(_grid(8)),
        study.fields,
        study,
        fraction=args.fraction,
        cell_tol=args.cell_tol,
        bisections=args.bisections,
        budget=args.budget,
        max_depth=3 * 6,
    )
    return report.levels, bg


def add_errors(rows: list[dict], reference: float) -> None:
    """Add the full estimate, the true error against ``reference`` and the effectivity."""
    for r in rows:
        r["full"] = r["estimate"] + r["data_term"]
        r["true_error"] = reference - r["goal"]
        r["effectivity"] = r["full"] / r["true_error"] if r["true_error"] else None


def rates(rows: list[dict], key: str) -> list[float | None]:
    """Observed orders in ``h`` of ``|key|`` between successive uniform levels (h halves)."""
    v = [abs(r[key]) for r in rows]
    return [None] + [float(np.log2(a / b)) if a > 0 and b > 0 else None for a, b in pairwise(v)]


def add_gvf_error_args(p: argparse.ArgumentParser) -> None:
    """The options of ``validate gvf-error``."""
    p.add_argument("-o", "--output", type=Path, help="folder for gvf_error.json and .png")
    p.add_argument(
        "--levels",
        type=int,
        default=4,
        help="uniform levels, 4 * 2^l cubes per side (default 4: up to 32^3, 35,937 vertices)",
    )
    p.add_argument(
        "--budget", type=int, default=50_000, help="adaptive: at most this many vertices"
    )
    p.add_argument("--sigma", type=float, default=SIGMA, help="edge-map width (the thesis's 0.5)")
    p.add_argument("--goal", choices=GOALS, default="band", help="goal functional (band)")
    p.add_argument("--dual", choices=("p2", "recovered"), default="p2", help="enriched dual (p2)")
    p.add_argument("--no-jumps", action="store_true", help="drop the facet terms (thesis)")
    p.add_argument("--fraction", type=float, default=0.5, help="bulk-marking fraction (0.5)")
    p.add_argument(
        "--cell-tol",
        type=float,
        help="mark cells whose indicator exceeds this instead (the thesis: 0.001)",
    )
    p.add_argument(
        "--bisections", type=int, default=3, help="bisections per marked cell and level (3)"
    )
    p.add_argument(
        "--reference",
        choices=("richardson", "corrected"),
        default="richardson",
        help="J(u) from Richardson extrapolation of the uniform levels (default), or the "
        "finest adaptive level's J corrected by its own estimate (when the uniform levels "
        "are not yet in the h^2 regime, e.g. small --sigma)",
    )
    p.set_defaults(func=run_gvf_error)


def run_gvf_error(args: argparse.Namespace) -> int:
    """Run the study, print its table, write the report and the plot into ``-o DIR``."""
    if args.levels < 2:
        raise ParameterError(f"--levels {args.levels}: at least 2 are needed (Richardson)")
    if not args.sigma > 0:
        raise ParameterError(f"--sigma {args.sigma}: the edge-map width must be positive")
    study = SphereStudy(args.sigma, args.goal, args.dual, not args.no_jumps)
    uniform = uniform_levels(args.levels, study)
    adaptive, bg = adaptive_levels(study, args)
    reference, how = reference_goal(uniform, adaptive, args.reference)
    add_errors(uniform, reference)
    add_errors(adaptive, reference)
    for r, rate in zip(uniform, rates(uniform, "full"), strict=True):
        r["rate"] = rate
    print(f"J(u) ~ {reference:.6e} ({how})")
    print(format_table(uniform, adaptive))
    if args.output is not None:
        args.output.mkdir(parents=True, exist_ok=True)
        report = {
            "case": {"radius": RADIUS, "sigma": args.sigma, "alpha": ALPHA, "domain": [-1, 1]},
            "options": {
                k: getattr(args, k)
                for k in ("goal", "dual", "fraction", "cell_tol", "bisections", "budget")
            }
            | {"jumps": not args.no_jumps},
            "reference_goal": {"value": reference, "how": how},
            "uniform": uniform,
            "adaptive": adaptive,
        }
        write_json(args.output / "gvf_error.json", report)
        _save(figure(uniform, adaptive, bg), args.output / "gvf_error.png", ())
        print(f"wrote: {args.output / 'gvf_error.json'}, {args.output / 'gvf_error.png'}")
    return 0


def reference_goal(uniform: list[dict], adaptive: list[dict], how: str) -> tuple[float, str]:
    """``J(u)``: the ``h^2`` Richardson extrapolation of the two finest uniform levels, or the
    finest adaptive level's goal corrected by its full estimate; and how it was obtained."""
    if how == "corrected":
        last = adaptive[-1]
        return last["goal"] + last["estimate"] + last["data_term"], (
            f"the {last['n_vertices']}-vertex adaptive level's J + its estimate"
        )
    a, b = uniform[-2]["goal"], uniform[-1]["goal"]
    text = "Richardson of the two finest uniform levels"
    if len(uniform) >= 3:
        order = np.log2(abs((uniform[-3]["goal"] - a) / (a - b)))
        text += f", J converging at order {order:.2f}"
        if abs(order - 2.0) > _PRE_ASYMPTOTIC:
            text += ": not yet h^2, the reference is unreliable; try --reference corrected"
    return b + (b - a) / 3.0, text


#: Observed orders further than this from 2 make the Richardson reference suspect.
_PRE_ASYMPTOTIC = 0.3


def format_table(uniform: list[dict], adaptive: list[dict]) -> str:
    head = (
        f"{'mesh':9} {'vertices':>9} {'cells':>9} {'estimate':>10} {'data':>10} {'full':>10} "
        f"{'bound':>9} {'true':>10} {'eff':>6} {'rate':>5} {'s':>5}"
    )
    lines = [head]
    for name, rows in (("uniform", uniform), ("adaptive", adaptive)):
        for r in rows:
            eff = "" if r["effectivity"] is None else f"{r['effectivity']:6.3f}"
            rate = "" if r.get("rate") is None else f"{r['rate']:5.2f}"
            lines.append(
                f"{name:9} {r['n_vertices']:9d} {r['n_cells']:9d} {r['estimate']:10.3e} "
                f"{r['data_term']:10.3e} {r['full']:10.3e} {r['bound']:9.2e} "
                f"{r['true_error']:10.3e} {eff:>6} {rate:>5} {r['seconds']:5.1f}"
            )
    return "\n".join(lines)


def figure(uniform: list[dict], adaptive: list[dict], bg: AdaptiveBackground):
    """Estimate and true error against vertices (log-log), and a slice of the last adaptive
    mesh at ``z ~ 0`` coloured by refinement depth."""
    from matplotlib.collections import PolyCollection

    fig = _figure((1300, 560), 100)
    ax, sl = fig.subplots(1, 2, width_ratios=(1.1, 1))
    for rows, style, name in ((uniform, "o", "uniform"), (adaptive, "s", "adaptive")):
        n = [r["n_vertices"] for r in rows]
        ax.loglog(n, [abs(r["full"]) for r in rows], style + "-", label=f"{name}: |estimate|")
        ax.loglog(n, [abs(r["true_error"]) for r in rows], style + ":", label=f"{name}: |true|")
    n0, e0 = uniform[0]["n_vertices"], abs(uniform[0]["full"])
    ns = np.array([n0, uniform[-1]["n_vertices"]], dtype=float)
    ax.loglog(ns, e0 * (ns / n0) ** (-2.0 / 3.0), "k--", lw=1, label="h^2 ~ n^(-2/3)")
    ax.set_xlabel("background vertices")
    ax.set_ylabel("|error in J|")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    polys, depth = slice_polygons(bg, 0.01)
    coll = PolyCollection(polys, array=depth, cmap="viridis", edgecolors="k", linewidths=0.2)
    sl.add_collection(coll)
    t = np.linspace(0, 2 * np.pi, 200)
    sl.plot(RADIUS * np.cos(t), RADIUS * np.sin(t), "r-", lw=1)
    sl.set_xlim(-1, 1)
    sl.set_ylim(-1, 1)
    sl.set_aspect("equal")
    sl.set_title(f"adaptive mesh, slice z = 0.01 ({bg.n_points} vertices)")
    fig.colorbar(coll, ax=sl, label="bisections from the 8^3 grid")
    return fig


def slice_polygons(bg: AdaptiveBackground, z0: float) -> tuple[np.ndarray, np.ndarray]:
    """The cells cut by the plane ``z = z0``: quads ``(k, 4, 2)`` (triangles repeat a corner)
    in ``(x, y)`` and each cell's depth ``(k,)``."""
    mesh = bg.mesh
    x = mesh.points[mesh.tets]  # (m, 4, 3)
    s = x[:, :, 2] - z0
    cut = (s.min(axis=1) < 0) & (s.max(axis=1) > 0)
    x, s = x[cut], s[cut]
    sa, sb = s[:, _EDGES[:, 0]], s[:, _EDGES[:, 1]]
    cross = sa * sb < 0
    t = np.divide(sa, sa - sb, out=np.zeros_like(sa), where=cross)
    p = x[:, _EDGES[:, 0], :2] + t[..., None] * (x[:, _EDGES[:, 1], :2] - x[:, _EDGES[:, 0], :2])
    centre = (p * cross[..., None]).sum(axis=1) / cross.sum(axis=1, keepdims=True)
    angle = np.where(cross, np.arctan2(*(p - centre[:, None]).transpose(2, 0, 1)[::-1]), np.inf)
    order = np.argsort(angle, axis=1, kind="stable")[:, :4]
    quad = np.take_along_axis(p, order[..., None], axis=1)
    tri = cross.sum(axis=1) == 3
    quad[tri, 3] = quad[tri, 2]
    return quad, bg.leaf_depth[cut]
