"""The thesis's FEM Eikonal (section 2.4.1, Algorithm 1): P1, artificial viscosity, Newton.

The distance ``g`` solves ``|grad g| = 1`` with ``g = 0`` on the target. Squared and viscous,
the weak form is (eq. 2.24)::

    (beta grad g, grad v) + (|grad g|^2, v) = (1, v)        for all v,

with ``beta ~ h`` per cell. **Sign.** Integrating ``(-beta lap g, v)`` by parts gives the
``+(beta grad g, grad v)`` of eq. 2.24, so the weak form is ``-beta lap g + |grad g|^2 = 1``
(eq. 2.22 prints ``+beta lap g``, the other sign). This sign is the one whose vanishing-viscosity
limit is the distance: the distance has concave kinks (ridges, where characteristics from
different parts of the surface meet) and there ``-beta lap g > 0`` rounds them off. The other
sign converges to the negative of the distance (``g -> -g`` maps one equation onto the other).

**The embedded target.** The target surface lies inside the background box (thesis ch. 5/6),
not on its boundary, and P1 cannot carry the V-shaped kink of the unsigned distance across it.
So the Dirichlet set is the band of nodes within one incident cell diameter of the surface —
every vertex of every cell the surface cuts — and they get their *exact* distance (not 0): that
separates inside from outside, makes the data consistent to round-off instead of O(h), and
leaves the PDE to propagate the distance into the rest of the box. The box's outer boundary is
natural (do-nothing): there ``beta dg/dn = 0``, an O(beta) boundary layer.

**Newton** (eq. 2.27-2.30): the Jacobian ``(beta grad dg, grad v) + 2 (grad g . grad dg, v)`` is
non-symmetric (an advection-diffusion operator); GMRES with a non-symmetric multigrid
preconditioner solves it, a sparse LU below :attr:`Tolerances.direct_solver_max_unknowns`
unknowns. The start is the heat method's distance (Crane, Weischedel & Wardetzky 2013: two SPD
solves, a heat step from the band and a Poisson fit to its normalised gradient), a smooth
approximate distance from which Newton converges quadratically in ~5 steps; each step is damped
by backtracking on the residual if the full step does not reduce it.

It is the thesis option, not the default: :class:`~lvstudio.engine.distance.SurfaceDistance` is
exact, while this is O(beta log(1/beta)) off — worst at the centres of ridges, where the
viscosity rounds the distance's peaks (on a sphere in a box of 4 radii: max error 0.69, 0.45,
0.35 and rms 0.21, 0.08, 0.06 at h = 1/8, 1/16, 1/32 of the box; on a 38k-node LV background,
0.7 sigma at worst) — and ~4x slower (2.1 s against 0.49 s there).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .distance import SurfaceDistance
from .errors import InputError
from .fem import P1Basis, assemble, condense, expand, gradient_p0, load_p0, mass, stiffness
from .solvers import SPDSolver
from .surface import Surface
from .tetmesh import TetMesh, cell_diameters
from .tolerances import TOL

log = logging.getLogger(__name__)

#: Default artificial viscosity, ``beta = VISCOSITY * h`` per cell, ``h`` the edge of the
#: regular tetrahedron of the cell's volume (``2^(1/6) h_grid`` on the background grid): the
#: smallest multiple for which the 1-D Galerkin advection-diffusion stencil of the Jacobian,
#: velocity ``2 grad g``, stays monotone (cell Peclet number ``|2 grad g| h / (2 beta) <= 1``).
VISCOSITY = 1.0


@dataclass(frozen=True, eq=False)
class EikonalResult:
    """The viscous Eikonal solution.

    Attributes
    ----------
    g : (n,) float64, the approximate distance at the mesh vertices, in length units.
    newton_iterations : Newton steps taken.
    residuals : relative residual norm ``||F(g)|| / ||(1, v)||`` at the start and after each
        Newton step.
    beta : (m,) float64, the viscosity used per cell, in length units.
    converged : whether the Newton update fell below the tolerance.
    """

    g: np.ndarray
    newton_iterations: int
    residuals: list[float]
    beta: np.ndarray
    converged: bool


def surface_band(mesh: TetMesh, target: Surface | SurfaceDistance) -> tuple[np.ndarray, np.ndarray]:
    """The Dirichlet data of an embedded target: nodes within one incident cell of it.

    Returns ``nodes (b,) int64`` — every node whose distance to the surface is at most the
    largest diameter of the cells around it, a superset of the vertices of the cells the surface
    cuts — and ``values (b,) float64``, their exact distances.
    """
    dist = target if isinstance(target, SurfaceDistance) else SurfaceDistance(target)
    # reach[i]: the largest diameter of the cells around node i.
    node = mesh.tets.ravel()
    order = np.argsort(node, kind="stable")
    owners, first = np.unique(node[order], return_index=True)
    diam = np.repeat(cell_diameters(mesh.points, mesh.tets), 4)[order]
    reach = np.zeros(mesh.n_points)
    reach[owners] = np.maximum.reduceat(diam, first)
    r = dist.query(mesh.points)
    nodes = np.flatnonzero(r.distance <= reach)
    if len(nodes) == 0:
        raise InputError(
            f"the target (bounds {dist.surface.bounds.tolist()}) lies outside the background "
            "mesh: no node is within one cell of it"
        )
    return nodes, r.distance[nodes]


def solve_eikonal(
    mesh: TetMesh,
    zero_set: Surface | SurfaceDistance | np.ndarray | tuple[np.ndarray, np.ndarray],
    beta: float | np.ndarray | None = None,
    tol: float = TOL.newton_tol,
    max_newton: int = 30,
) -> EikonalResult:
    """Solve ``-beta lap g + |grad g|^2 = 1`` (weak form eq. 2.24) by Newton's method.

    Parameters
    ----------
    mesh : any tetrahedral mesh (the background grid's ``mesh``, or a refined one).
    zero_set : where ``g`` is prescribed: a target surface (or its :class:`SurfaceDistance`),
        which prescribes its exact distance on the band of :func:`surface_band`; node indices
        or an ``(n,)`` bool mask, where ``g = 0``; or a tuple ``(nodes, values)``.
    beta : artificial viscosity in length units: a scalar, ``(m,)`` per cell, or ``None`` for
        ``VISCOSITY * h`` per cell.
    tol : stop when the Newton update's max-norm is below ``tol`` times the mesh diagonal.
    max_newton : Newton step limit; the result reports ``converged=False`` if it is reached.
    """
    basis = P1Basis.of(mesh)
    n, m = mesh.n_points, mesh.n_tets
    nodes, values = _dirichlet(mesh, zero_set)
    if beta is None:
        beta = VISCOSITY * _cell_sizes(basis)
    beta = np.broadcast_to(np.asarray(beta, dtype=np.float64), (m,)).copy()
    if np.any(beta <= 0):
        raise InputError(f"the Eikonal viscosity beta must be positive, got min {beta.min()}")
    K = stiffness(basis, beta)
    one = load_p0(basis, np.ones(m))
    free = np.setdiff1d(np.arange(n), nodes)
    if len(free) == 0:
        return EikonalResult(expand(np.zeros(0), free, nodes, values), 0, [], beta, True)
    g = _heat_start(basis, nodes, values, free)
    scale = np.linalg.norm(one[free])
    diag = float(np.linalg.norm(np.ptp(mesh.points, axis=0)))

    def residual(u):
        grad = gradient_p0(basis, u)
        return (K @ u + load_p0(basis, np.einsum("kd,kd->k", grad, grad)) - one)[free]

    F = residual(g)
    residuals = [float(np.linalg.norm(F) / scale)]
    converged = False
    it = 0
    jac = _JacobianSolver()
    for it in range(1, max_newton + 1):
        step = jac.solve(_jacobian(basis, K, g)[free][:, free], -F)
        lam, norm0 = 1.0, np.linalg.norm(F)
        while True:  # backtrack until the residual falls (Armijo on ||F||)
            trial = g.copy()
            trial[free] += lam * step
            F_trial = residual(trial)
            if np.linalg.norm(F_trial) <= (1 - 1e-4 * lam) * norm0 or lam < 1 / 64:
                break
            lam /= 2
        g, F = trial, F_trial
        residuals.append(float(np.linalg.norm(F) / scale))
        log.debug("Eikonal Newton %d: damping %.3g, residual %.3e", it, lam, residuals[-1])
        if lam * np.abs(step).max() < tol * diag:
            converged = True
            break
    if not converged:
        log.warning("Eikonal Newton stopped after %d steps at residual %.2e", it, residuals[-1])
    return EikonalResult(g, it, residuals, beta, converged)


def _cell_sizes(basis: P1Basis) -> np.ndarray:
    """(m,) float64: the edge of the regular tetrahedron of each cell's volume."""
    return np.cbrt(6.0 * np.sqrt(2.0) * basis.volumes)


def _dirichlet(mesh: TetMesh, zero_set) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(zero_set, Surface | SurfaceDistance):
        return surface_band(mesh, zero_set)
    if isinstance(zero_set, tuple):
        nodes, values = zero_set
    else:
        nodes, values = zero_set, None
    nodes = np.asarray(nodes)
    if nodes.dtype == bool:
        nodes = np.flatnonzero(nodes)
    nodes = nodes.astype(np.int64)
    values = np.zeros(len(nodes)) if values is None else np.asarray(values, dtype=np.float64)
    if len(nodes) == 0:
        raise InputError("the Eikonal needs at least one node where g is prescribed; got none")
    return nodes, values


def _heat_start(basis: P1Basis, nodes, values, free) -> np.ndarray:
    """The heat method's distance: heat ``u`` from the band for a time ``t = (2 h)^2``, then
    the ``g`` whose gradient best fits ``-grad u / |grad u|`` (both SPD solves)."""
    h = float(np.mean(_cell_sizes(basis)))
    K1 = stiffness(basis)
    A = mass(basis) + (2 * h) ** 2 * K1
    A_II, b_I, _ = condense(A, np.zeros(basis.n), nodes, np.ones(len(nodes)))
    u = expand(SPDSolver(A_II, rtol=1e-12).solve(b_I), free, nodes, np.ones(len(nodes)))
    grad = gradient_p0(basis, u)
    norm = np.linalg.norm(grad, axis=1, keepdims=True)
    X = -np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)
    # b_i = (X, grad phi_i): the weak divergence of X.
    b = np.bincount(
        basis.mesh.tets.ravel(),
        (np.einsum("kd,kid->ki", X, basis.grads) * basis.volumes[:, None]).ravel(),
        minlength=basis.n,
    )
    K_II, b_I, _ = condense(K1, b, nodes, values)
    return expand(SPDSolver(K_II).solve(b_I), free, nodes, values)


def _jacobian(basis: P1Basis, K: sp.csr_matrix, g: np.ndarray) -> sp.csr_matrix:
    """``K + C`` with ``C_ij = 2 (grad g . grad phi_j, phi_i)`` (P0 ``grad g``, exact)."""
    grad = gradient_p0(basis, g)
    adv = np.einsum("kd,kjd->kj", grad, basis.grads) * (basis.volumes / 2.0)[:, None]
    local = np.repeat(adv[:, None, :], 4, axis=1)  # (phi_i integrates to |K|/4 for every i)
    return K + assemble(basis.mesh.tets, local, basis.n)


class _JacobianSolver:
    """GMRES preconditioned by a non-symmetric smoothed-aggregation multigrid (pyamg), set up
    on the first Jacobian and reused for the later, nearby ones; a sparse LU for small systems.
    Measured on a 33k-unknown Jacobian: multigrid 0.24 s setup + 0.08 s per solve, ILU 0.9 s +
    0.1 s, SuperLU 5.6 s."""

    def __init__(self):
        self._M = None

    def solve(self, A: sp.csr_matrix, b: np.ndarray) -> np.ndarray:
        if A.shape[0] <= TOL.direct_solver_max_unknowns:
            return spla.splu(A.tocsc()).solve(b)
        if self._M is None:
            # "local" weighting: pyamg's default estimates a spectral radius from a random
            # vector, which makes the preconditioner (and the last digits) vary run to run.
            ml = pyamg.smoothed_aggregation_solver(
                A,
                symmetry="nonsymmetric",
                smooth=("jacobi", {"weighting": "local"}),
                max_coarse=500,
            )
            self._M = ml.aspreconditioner()
        x, info = spla.gmres(
            A, b, M=self._M, rtol=TOL.solver_rtol, restart=50, maxiter=TOL.solver_maxiter
        )
        if info != 0:
            log.warning("GMRES did not converge (info %d) on the Eikonal Jacobian", info)
        return x
