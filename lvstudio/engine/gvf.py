"""Gradient vector flow on the background domain (thesis eq. 2.1, 2.31-2.40).

``U`` solves ``alpha lap U - |grad f|^2 (U - grad f) = 0`` in the domain with ``U = 0`` on its
outer boundary: near the target, where ``|grad f|`` is large, ``U ~ grad f`` (pointing at the
target); far from it ``U`` diffuses that field smoothly outwards. In P1 weak form, per component,

    (alpha K + M_w) U = b,    M_w = (|grad f|^2 phi_j, phi_i),    b_i = (|grad f|^2 grad f, phi_i),

one SPD matrix shared by the three components: one multigrid setup, three CG solves
(``method="steady"``, the default). ``method="pseudo-time"`` is the thesis's route to the same
field: backward Euler in pseudo-time (eq. 2.39), ``(M + dt (alpha K + M_w)) U_k = M U_{k-1} +
dt b`` from ``U_0 = 0``, until a step changes ``U`` by less than ``tol``. Both reach the same
field (to 1e-6 relative); the time stepping takes many solves for it, since the far field relaxes
on the diffusion time ``L^2 / alpha`` while the steps are sized for the edge (``dt ~ 1 /
max |grad f|^2`` by default). Measured on a 38k-node LV background (``benchmarks/distance.py``):
steady 0.39 s (0.24 s setup, 3 x 10 CG iterations); pseudo-time 113 steps, 5.9 s.

``grad f`` is the cellwise (P0) gradient of the P1 edge map by default — then ``|grad f|^2`` is
P0 and ``M_w``, ``b`` are integrated exactly — or, with ``gradient="recovered"``, the recovered
vertex gradient (the lumped projection of the P0 one) with vertex quadrature (lumped ``M_w``).

**Units and scale-freeness.** With the normalised edge map (peak 1, dimensionless;
:func:`~lvstudio.engine.edgemap.edge_map`), ``lap U`` and ``|grad f|^2 U`` both carry
1/length^2, so **alpha is dimensionless** and ``U`` has the units of ``grad f``, 1/length.
Scaling the whole problem by ``s`` — coordinates, ``sigma`` and hence ``g`` — leaves ``f`` as a
function of the scaled point unchanged and gives ``U_s(s x) = U(x) / s`` with the same alpha:
the same alpha (e.g. 0.2) works for a unit ellipsoid and for a heart in millimetres, and
``L * U`` (``L`` the target's length scale) is the dimensionless force. With the thesis's
unnormalised f, alpha acts as ``2 pi sigma^2 alpha`` of the normalised problem (see
:mod:`~lvstudio.engine.edgemap`) and carries units of 1/length^2. The pseudo-time step ``dt``
has units of length^2 in both cases.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import ParameterError
from .fem import P1Basis, condense, expand, gradient_p0, gradient_p1, load_p0, mass, stiffness
from .solvers import SPDSolver
from .tetmesh import TetMesh
from .tolerances import TOL

log = logging.getLogger(__name__)


@dataclass
class GVFStats:
    """What a GVF solve cost.

    Attributes
    ----------
    method : ``"steady"`` or ``"pseudo-time"``.
    unknowns : free nodes per component.
    setup_seconds : assembly and solver setup (multigrid hierarchy or LU), wall time.
    solve_seconds : the three solves (steady) or all the time steps (pseudo-time), wall time.
    steps : 1 for the steady solve, the number of time steps otherwise.
    dt : the pseudo-time step used (length^2), or None.
    change : the last step's relative change (pseudo-time), 0 for the steady solve.
    converged : the change fell below ``tol`` (always True for the steady solve).
    iterations : CG iterations of every solve, in order.
    """

    method: str
    unknowns: int
    setup_seconds: float = 0.0
    solve_seconds: float = 0.0
    steps: int = 1
    dt: float | None = None
    change: float = 0.0
    converged: bool = True
    iterations: list[int] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class GVFResult:
    """The gradient vector flow.

    Attributes
    ----------
    U : (n, 3) float64, the P1 force field at the mesh vertices (units of ``grad f``). Sample
        it anywhere with :meth:`BoxGrid.interpolate` on the background grid.
    stats : what the solve cost.
    """

    U: np.ndarray
    stats: GVFStats


def solve_gvf(
    mesh: TetMesh,
    f: np.ndarray,
    alpha: float,
    *,
    fixed_boundary: np.ndarray | None = None,
    method: str = "steady",
    dt: float | None = None,
    max_steps: int = 10000,
    tol: float = TOL.gvf_step_rtol,
    gradient: str = "p0",
) -> GVFResult:
    """Solve the GVF equation (eq. 2.1) for the edge map ``f``.

    Parameters
    ----------
    mesh : any tetrahedral mesh (the background grid's ``mesh``, or a refined one).
    f : (n,) float64, the edge map at the vertices (:func:`~lvstudio.engine.edgemap.edge_map`).
    alpha : smoothing weight, > 0 (dimensionless for a normalised ``f``, see the module notes).
    fixed_boundary : (n,) bool mask or node indices where ``U = 0``; default: every vertex on
        the mesh's boundary (for a :class:`BoxGrid`, ``grid.is_boundary_point``).
    method : ``"steady"`` (one SPD solve) or ``"pseudo-time"`` (the thesis's backward Euler).
    dt : pseudo-time step in length^2; default ``1 / max |grad f|^2``, the edge's time scale.
    max_steps : pseudo-time step limit (``stats.converged`` is False if it is reached).
    tol : pseudo-time stops when ``||U_k - U_{k-1}|| < tol ||U_k||``.
    gradient : ``"p0"`` (cellwise gradient, exact integration) or ``"recovered"``.
    """
    if not np.isfinite(alpha) or alpha <= 0:
        raise ParameterError(f"the GVF weight alpha must be positive, got {alpha}")
    if method not in ("steady", "pseudo-time"):
        raise ParameterError(f"GVF method = {method!r}, expected 'steady' or 'pseudo-time'")
    if gradient not in ("p0", "recovered"):
        raise ParameterError(f"GVF gradient = {gradient!r}, expected 'p0' or 'recovered'")
    f = np.asarray(f, dtype=np.float64)
    if f.shape != (mesh.n_points,):
        raise ParameterError(f"len(f) = {f.shape}, but the mesh has {mesh.n_points} vertices")
    t0 = time.perf_counter()
    basis = P1Basis.of(mesh)
    if fixed_boundary is None:
        fixed = mesh.boundary_vertices()
    else:
        fixed = np.asarray(fixed_boundary)
        fixed = np.flatnonzero(fixed) if fixed.dtype == bool else fixed.astype(np.int64)
    A, b, w_max = _system(basis, f, alpha, gradient)
    zero = np.zeros((len(fixed), 3))
    if method == "steady":
        A_II, b_I, free = condense(A, b, fixed, zero)
        solver = SPDSolver(A_II)
        stats = GVFStats(method, len(free), setup_seconds=time.perf_counter() - t0)
        t1 = time.perf_counter()
        U = expand(solver.solve(b_I), free, fixed, zero)
        stats.solve_seconds = time.perf_counter() - t1
        stats.iterations = list(solver.stats.iterations)
        return GVFResult(U, stats)
    if dt is None:
        dt = 1.0 / w_max if w_max > 0 else 1.0
    if not np.isfinite(dt) or dt <= 0:
        raise ParameterError(f"the GVF pseudo-time step dt must be positive, got {dt}")
    M = mass(basis)
    B_II, b_I, free = condense(M + dt * A, dt * b, fixed, zero)
    M_II = M.tocsr()[free][:, free]
    solver = SPDSolver(B_II)
    stats = GVFStats(method, len(free), setup_seconds=time.perf_counter() - t0, dt=float(dt))
    t1 = time.perf_counter()
    u = np.zeros_like(b_I)
    stats.converged = False
    step = 0
    while step < max_steps:
        step += 1
        new = solver.solve(M_II @ u + b_I, x0=u)
        norm = np.linalg.norm(new)
        stats.change = float(np.linalg.norm(new - u) / norm) if norm > 0 else 0.0
        u = new
        if stats.change < tol:
            stats.converged = True
            break
    stats.steps = step
    stats.solve_seconds = time.perf_counter() - t1
    stats.iterations = list(solver.stats.iterations)
    if not stats.converged:
        log.warning("GVF pseudo-time stopped after %d steps at change %.2e", step, stats.change)
    return GVFResult(expand(u, free, fixed, zero), stats)


def _system(basis: P1Basis, f: np.ndarray, alpha: float, gradient: str):
    """``alpha K + M_w``, the load ``b (n, 3)`` and ``max |grad f|^2``."""
    K = stiffness(basis)
    if gradient == "p0":
        G = gradient_p0(basis, f)  # (m, 3)
        w = np.einsum("kd,kd->k", G, G)
        return alpha * K + mass(basis, w), load_p0(basis, w[:, None] * G), float(w.max())
    G = gradient_p1(basis, f)  # (n, 3)
    w = np.einsum("nd,nd->n", G, G)
    mw = mass(basis, lumped=True) * w
    return alpha * K + sp.diags(mw), mw[:, None] * G, float(w.max())
