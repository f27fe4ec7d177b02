"""Unicorn's ElasticSmoother, ported to numpy/scipy.

The mesh is an elastic body whose rest shape is, cell by cell, an equilateral tetrahedron
(thesis section 2.3, eq. 2.5-2.14; the discretisation of section 2.4.3, eq. 2.59-2.84). This
module follows the code of Unicorn-HPC (``njansson/unicorn-hpc``; read at
``src/ElasticSmoother.cpp`` @2d6f76f, ``src/unicorn/ElasticSmoother.h`` @065c5a9,
``src/forms/Elasticity3D.form``, ``src/forms/ElasticityStress3D.form``,
``src/TimeDependentPDE.cpp``, ``src/MeshQuality.cpp``, ``src/EquiAffineMap.cpp``) where the
thesis and the code differ.

State
-----
Velocity ``U`` (P1, ``(n, 3)``), positions ``X`` (P1) and per cell a symmetric tensor ``B``
(P0, ``(m, 3, 3)``). ``B`` is the inverse left Cauchy-Green tensor of the map from the ideal
cell to the current cell, so ``e = (I - B) / 2`` is the Euler-Almansi strain. Initially
(``initial_B``) ``B = s^2 C^T C`` with ``C`` the inverse of the Jacobian of the map from the
unit-edge equilateral tetrahedron onto the cell (``EquiAffineMap``) and ``s = h0 / sqrt(3)``.
In terms of the P1 basis gradients this is ``B = h0^2 / 6 * sum_i grad phi_i grad phi_i^T``:
``B = I`` exactly for an equilateral cell of edge ``h0 / sqrt(3)``.

Forms (``Elasticity3D.form``, ported term by term)
---------------------------------------------------
With ``w = 1 / mu_K^p`` per cell (``mu_K`` the mean ratio of the current cell), Lamé constants
``lam, mu`` from ``E, nu`` and damping ``beta_E = beta * E``::

    S       = w E(e),    E(e) = 2 mu e + lam tr(e) I,    e = (I - B) / 2
    f(u)    = -(w S : grad v) - (w^2 beta_E eps(u) : grad v) + (ff, v)
    dfdu(u) = -(k w E(eps(u)) : grad v) - (w^2 beta_E eps(u) : grad v)
    F(u)    = -(u, v) + (u0, v) + k f(u)              (dG(0): backward Euler on u)
    J       = -(., v) + k dfdu(.)

The weight enters the stress and the damping squared (``w S = w^2 E(e)``) but the stress's
linearisation only once (``k w E(eps(u))``); that is what Unicorn assembles and what is ported.
One deliberate difference: Unicorn's source term is ``-(ff, v)`` with ``ff = 0``; here the
external force (the GVF sampled at the vertices) pushes the mesh along itself, ``+(ff, v)``.

Newton (``TimeDependentPDE::step``) solves ``J U = J UP - F(UP)``, i.e., multiplied by -1::

    (M + k^2 K(w lam, w mu) + k K(0, w^2 beta_E / 2)) U
        = M U0 + k (ff, v) - k (w^2 E(e) - k w E(eps(UP))) : grad v

an SPD system (``fem.elasticity`` gives ``K(lam, mu)``). Before each iteration
(``prepareiteration``) the geometry and ``B`` follow the iterate ``UP``::

    X = X0 + k UP,    B = B0 - k (B' grad UP + grad UP^T B')

with ``B'`` and the mesh on which ``grad UP`` is taken those of the previous iterate (``B0``
and ``X0`` in the first iteration: ``computeB`` runs before ``deform_x``); the forms are then
assembled on ``X`` with ``B``. A step ends after ``newton_iterations`` (Unicorn: 2) or as soon
as the relative increment ``|U - UP| / |U|`` falls below ``newton_tol`` (Unicorn's "ODE discrete
tolerance" 2.0, so in practice one iteration per step). The step's positions and ``B`` are
those of the last iteration, computed from the last iterate *before* its solve: the positions
lag the velocity by one iterate, exactly as in Unicorn (the first step does not move the mesh).

Time step (``ElasticSmoother::smooth`` and ``ElasticityPDE::update``): ``k = h_min mu_min / 2``
at the start (``h_min`` the shortest longest-edge), then after every step
``k = hh_min mu_min / (8 (|U|_inf + hh_min))`` with ``hh_min = min |K|^(1/3)``. These mix
length units: like Unicorn's, the pseudo-time scale suits meshes of size about one.

Boundary: stock Unicorn pins every boundary vertex (``U = 0``) and only smooths the interior;
that is the default of ``fixed``. For fitting, pass ``fixed`` (e.g. all ``False``) and a
``force``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import fem
from .errors import FitError, ParameterError
from .solvers import SPDSolver, rigid_body_modes
from .tetmesh import TetMesh, cell_diameters, mean_ratio, signed_volumes
from .tolerances import TOL

log = logging.getLogger(__name__)

Force = Callable[[np.ndarray], np.ndarray]

#: Unicorn stops after at least this many steps (``ElasticityPDE::min_steps``); here it guards
#: the volume-change stop, which would otherwise fire at once when the boundary is pinned.
MIN_STEPS = 4
#: With ``no_inversion``, a step is halved at most this many times before the fit fails.
MAX_HALVINGS = 30


@dataclass(frozen=True, eq=False)
class SmootherStep:
    """The state after one smoother step.

    Attributes
    ----------
    step : 1-based step number.
    k : the time step the step was taken with (after any halving).
    points : (n, 3) float64, vertex positions after the step.
    velocity : (n, 3) float64, the velocity ``U`` solved for in the step.
    volume : mesh volume after the step (sum of the cells' oriented volumes).
    min_quality, mean_quality : of the mean ratio, negative for cells whose orientation flipped.
    inverted : number of cells whose orientation flipped since the start (Unicorn's
        "inverted cell").
    newton_residuals : ``|F(UP)|_inf`` over the free unknowns at each Newton iteration.
    halvings : how often ``k`` was halved to keep the step from inverting a cell.
    """

    step: int
    k: float
    points: np.ndarray
    velocity: np.ndarray
    volume: float
    min_quality: float
    mean_quality: float
    inverted: int
    newton_residuals: tuple[float, ...]
    halvings: int = 0


def lame(E: float, nu: float) -> tuple[float, float]:
    """Lamé constants ``(lam, mu)`` of Young's modulus ``E`` and Poisson's ratio ``nu``."""
    return E * nu / ((1 + nu) * (1 - 2 * nu)), E / (2 * (1 + nu))


def volume_equivalent_h0(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m,) float64: the ``h0`` for which ``det B = 1``, i.e. ``sqrt(3)`` times the edge of the
    equilateral tetrahedron with the cell's volume, ``sqrt(3) (6 sqrt(2) |K|)^(1/3)``."""
    vol = np.abs(signed_volumes(points, tets))
    return np.sqrt(3.0) * np.cbrt(6.0 * np.sqrt(2.0) * vol)


def initial_tensor(basis: fem.P1Basis, h0) -> np.ndarray:
    """(m, 3, 3) float64: Unicorn's ``initial_B``, ``(h0 / sqrt 3)^2 C^T C``.

    ``C^T C = G^T (I + 1 1^T) / 2 G`` for ``G`` the gradients of barycentric coordinates 1..3
    (the unit-edge reference cell's edge Gram matrix is ``(I + 1 1^T) / 2``), which is
    ``sum_i grad phi_i grad phi_i^T / 2`` over all four vertices. ``h0`` is a length per cell
    ``(m,)`` or a scalar.
    """
    h0 = np.broadcast_to(np.asarray(h0, dtype=np.float64), basis.volumes.shape)
    g = basis.grads
    return (h0**2 / 6.0)[:, None, None] * np.einsum("kia,kib->kab", g, g)


def tensor_rate(basis: fem.P1Basis, B: np.ndarray, U: np.ndarray) -> np.ndarray:
    """(m, 3, 3): ``dB/dt = -(B grad U + grad U^T B)`` per cell (``ElasticityStress3D.form``).

    ``U`` is P1 ``(n, 3)``; ``grad U[a, b] = dU_a / dx_b`` is taken on ``basis``'s mesh.
    """
    G = fem.gradient_p0(basis, U)
    BG = B @ G
    return -(BG + np.transpose(BG, (0, 2, 1)))


def hooke(e: np.ndarray, lam, mu) -> np.ndarray:
    """(m, 3, 3): ``E(e) = 2 mu e + lam tr(e) I`` for cell tensors ``e (m, 3, 3)``."""
    tr = np.trace(e, axis1=1, axis2=2)
    return 2.0 * np.asarray(mu)[..., None, None] * e + (np.asarray(lam) * tr)[
        :, None, None
    ] * np.eye(3)


def tensor_load(basis: fem.P1Basis, T: np.ndarray) -> np.ndarray:
    """(n, 3): ``b_{i,a} = int T : grad(phi_i e_a) = sum_K |K| sum_b T_K[a, b] d_b phi_i``."""
    local = np.einsum("k,kab,kib->kia", basis.volumes, T, basis.grads)
    return fem.assemble_vector(basis.mesh.tets, local, basis.n)


def unsigned_quality(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(m,) float64: mean ratio of ``|det J|`` (Unicorn's ``MeshQuality::cellQuality``)."""
    return np.abs(mean_ratio(points, tets))


@dataclass(frozen=True, eq=False)
class _State:
    basis: fem.P1Basis  # of the mesh at the current positions
    tensor: np.ndarray  # (m, 3, 3) B
    velocity: np.ndarray  # (n, 3) U

    @property
    def points(self) -> np.ndarray:
        return self.basis.mesh.points


class ElasticSmoother:
    """Unicorn's ElasticSmoother on a :class:`TetMesh` (see the module docstring).

    Parameters
    ----------
    mesh : the mesh; its points are the initial positions (never modified).
    p : quality weight exponent, ``w = 1 / mu_K^p``. The thesis uses 0 and 2; Unicorn's
        ``Quality::eval`` uses 3.
    E, nu : Young's modulus and Poisson's ratio (Unicorn and the thesis: 1 and 0).
    beta : damping as a multiple of ``E`` (Unicorn: 1).
    h0 : target size per cell ``(m,)`` or scalar, in the mesh's length unit. Default: the
        volume-equivalent size (:func:`volume_equivalent_h0`), for which ``det B = 1`` in every
        cell so the initial stress only measures shape. Unicorn's demos pass each cell's
        longest edge (:func:`~lvstudio.engine.tetmesh.cell_diameters`), which makes an
        equilateral cell ``B = I / 3``: a uniform tension that shrinks the mesh when the
        boundary is free.
    fixed : (n,) bool, vertices held at ``U = 0``. Default: the boundary vertices (Unicorn).
    force : ``force(points (n, 3)) -> (n, 3)``, the external force at the current positions
        (P1, entering as ``(ff, v)``). Default: none.
    no_inversion : halve ``k`` and retry a step that would flip a cell (up to
        :data:`MAX_HALVINGS` times, then :class:`FitError`). Off by default, as in Unicorn.
    B0 : (m, 3, 3), initial ``B`` overriding ``h0`` (tests, warm starts).
    newton_iterations, newton_tol : Unicorn's "ODE maximum iterations" (2) and "ODE discrete
        tolerance" (2.0) on the relative increment.
    solver : ``"jacobi"`` (Jacobi-preconditioned CG), or a ``method`` of :class:`SPDSolver`.
        The velocity system is mass-dominated (``k`` is small), so CG with the diagonal
        converges in tens of iterations; smoothed aggregation finds no useful coarse grid for
        it and its dense coarse solve is far slower (measured per step at 3.8k vertices: 0.2 s
        with ``"jacobi"``, 2.0 s with ``"amg"``, 2.1 s with ``"direct"``).
    """

    def __init__(
        self,
        mesh: TetMesh,
        *,
        p: float = 2.0,
        E: float = 1.0,
        nu: float = 0.0,
        beta: float = 1.0,
        h0=None,
        fixed: np.ndarray | None = None,
        force: Force | None = None,
        no_inversion: bool = False,
        B0: np.ndarray | None = None,
        newton_iterations: int = 2,
        newton_tol: float = 2.0,
        solver: str = "jacobi",
    ):
        if not E > 0:
            raise ParameterError(f"E = {E}, expected > 0")
        if not -1.0 < nu < 0.5:
            raise ParameterError(f"nu = {nu}, expected -1 < nu < 0.5")
        if not beta >= 0:
            raise ParameterError(f"beta = {beta}, expected >= 0")
        if not p >= 0:
            raise ParameterError(f"p = {p}, expected >= 0")
        if newton_iterations < 1:
            raise ParameterError(f"newton_iterations = {newton_iterations}, expected >= 1")
        self.mesh0 = mesh
        self.tets = mesh.tets
        self.p = float(p)
        self.lam, self.mu = lame(E, nu)
        self.beta = beta * E
        self.force = force
        self.no_inversion = no_inversion
        self.newton_iterations = int(newton_iterations)
        self.newton_tol = float(newton_tol)
        self.solver = solver
        n, m = mesh.n_points, mesh.n_tets

        if fixed is None:
            fixed = np.zeros(n, dtype=bool)
            fixed[mesh.boundary_vertices()] = True
        fixed = np.asarray(fixed, dtype=bool)
        if fixed.shape != (n,):
            raise ParameterError(f"fixed has shape {fixed.shape}, but the mesh has {n} points")
        self.fixed = fixed
        self._fixed_dofs = (3 * np.flatnonzero(fixed)[:, None] + np.arange(3)).ravel()

        vol0 = mesh.signed_volumes
        self._orientation = np.where(vol0 < 0, -1.0, 1.0)
        basis = fem.P1Basis.of(mesh)
        if B0 is None:
            if h0 is None:
                h0 = volume_equivalent_h0(mesh.points, mesh.tets)
            h0 = np.asarray(h0, dtype=np.float64)
            if h0.shape not in ((), (m,)) or not np.all(h0 > 0):
                raise ParameterError(f"h0 must be positive, a scalar or one per cell ({m})")
            B0 = initial_tensor(basis, h0)
        B0 = np.asarray(B0, dtype=np.float64)
        if B0.shape != (m, 3, 3):
            raise ParameterError(f"B0 has shape {B0.shape}, expected ({m}, 3, 3)")

        self._state = _State(basis, B0.copy(), np.zeros((n, 3)))
        q = self._quality(mesh.points)
        #: The time step of the next step (Unicorn's rule; may be set).
        self.k = 0.5 * float(cell_diameters(mesh.points, mesh.tets).min()) * float(q.min())
        #: Steps taken so far.
        self.steps = 0

    # -- state -----------------------------------------------------------------------------
    @property
    def points(self) -> np.ndarray:
        """(n, 3) float64: the current positions."""
        return self._state.points.copy()

    @property
    def tensor(self) -> np.ndarray:
        """(m, 3, 3) float64: the current ``B``."""
        return self._state.tensor.copy()

    @property
    def velocity(self) -> np.ndarray:
        """(n, 3) float64: the last velocity."""
        return self._state.velocity.copy()

    def current_mesh(self) -> TetMesh:
        """The mesh at the current positions."""
        return self._state.basis.mesh

    # -- one step --------------------------------------------------------------------------
    def step(self) -> SmootherStep:
        """Take one time step (Newton on backward Euler) and prepare the next ``k``."""
        k, halvings = self.k, 0
        state, residuals = self._advance(k)
        inverted = self._inverted(state.points)
        while inverted and self.no_inversion:
            if halvings == MAX_HALVINGS:
                raise FitError(
                    f"elastic smoother step {self.steps + 1}: every step down to k = {k:.3g} "
                    f"inverts {inverted} cells"
                )
            log.info("step %d: k = %.3g inverts %d cells, halving", self.steps + 1, k, inverted)
            k, halvings = 0.5 * k, halvings + 1
            state, residuals = self._advance(k)
            inverted = self._inverted(state.points)
        self._state = state
        self.steps += 1
        if inverted:
            log.warning("elastic smoother step %d: %d inverted cells", self.steps, inverted)

        X, U = state.points, state.velocity
        q = mean_ratio(X, self.tets) * self._orientation
        vol = signed_volumes(X, self.tets) * self._orientation
        hh_min = float(np.cbrt(np.abs(vol)).min())
        self.k = 0.125 * hh_min * float(np.abs(q).min()) / (float(np.abs(U).max()) + hh_min)
        return SmootherStep(
            step=self.steps,
            k=k,
            points=X.copy(),
            velocity=U.copy(),
            volume=float(vol.sum()),
            min_quality=float(q.min()),
            mean_quality=float(q.mean()),
            inverted=inverted,
            newton_residuals=tuple(residuals),
            halvings=halvings,
        )

    def run(
        self, max_steps: int = 100, volume_tol: float | None = None, min_steps: int = MIN_STEPS
    ) -> Iterator[SmootherStep]:
        """Step until ``max_steps`` steps, or until the relative volume change of a step falls
        below ``volume_tol`` (the thesis's criterion; only after ``min_steps`` steps).

        A generator: each step is yielded as it is taken.
        """
        volume = float((self.current_mesh().signed_volumes * self._orientation).sum())
        for _ in range(max_steps):
            s = self.step()
            yield s
            change = abs(s.volume - volume) / abs(volume)
            if volume_tol is not None and s.step > min_steps and change < volume_tol:
                return
            volume = s.volume

    # -- internals -------------------------------------------------------------------------
    def _quality(self, X: np.ndarray) -> np.ndarray:
        q = unsigned_quality(X, self.tets)
        if not np.all(q > 0):
            bad = int(np.flatnonzero(~(q > 0))[0])
            raise FitError(f"elastic smoother: cell {bad} {self.tets[bad].tolist()} is degenerate")
        return q

    def _inverted(self, X: np.ndarray) -> int:
        vol = signed_volumes(X, self.tets) * self._orientation
        scale = np.abs(vol).mean()
        return int(np.count_nonzero(vol <= TOL.inverted * scale))

    def _advance(self, k: float) -> tuple[_State, list[float]]:
        """One step of length ``k`` from the current state: Unicorn's ``step()``."""
        X0, B0, U0 = self._state.points, self._state.tensor, self._state.velocity
        UP = U0
        basis_prev, B_prev = self._state.basis, B0
        residuals: list[float] = []
        for _ in range(self.newton_iterations):
            # prepareiteration: computeX, computeB (on the previous iterate's mesh), deform_x.
            X = X0 + k * UP
            B = B0 + k * tensor_rate(basis_prev, B_prev, UP)
            basis = fem.P1Basis.of(self.mesh0.with_points(X))
            U, res = self._newton_update(basis, B, U0, UP, k)
            residuals.append(res)
            norm = np.linalg.norm(U)
            incr = np.linalg.norm(U - UP) / norm if norm > 0 else 0.0
            UP, basis_prev, B_prev = U, basis, B
            if incr < self.newton_tol:
                break
        return _State(basis, B, U), residuals

    def _newton_update(self, basis, B, U0, UP, k) -> tuple[np.ndarray, float]:
        """Solve ``J U = J UP - F(UP)`` on the mesh of ``basis`` with ``B``; also return
        ``|F(UP)|_inf`` over the free unknowns."""
        w = self._quality(basis.mesh.points) ** -self.p
        n = basis.n
        M = fem.mass(basis)
        A = sp.kron(M, sp.eye(3), format="csr") + fem.elasticity(
            basis, lam=k * k * w * self.lam, mu=k * k * w * self.mu + k * w * w * self.beta / 2
        )
        e = 0.5 * (np.eye(3) - B)
        G = fem.gradient_p0(basis, UP)
        eps = 0.5 * (G + np.transpose(G, (0, 2, 1)))
        T = hooke(e, w * w * self.lam, w * w * self.mu) - k * hooke(eps, w * self.lam, w * self.mu)
        rhs = M @ U0 - k * tensor_load(basis, T)
        if self.force is not None:
            rhs = rhs + k * fem.load_p1(basis, self._sample_force(basis.mesh.points))
        rhs = rhs.ravel()
        A_II, b_I, free = fem.condense(A, rhs, self._fixed_dofs, np.zeros(len(self._fixed_dofs)))
        residual = A_II @ UP.ravel()[free] - b_I
        res = float(np.abs(residual).max()) if len(free) else 0.0
        x = self._solve(A_II, b_I, free, basis.mesh.points, UP.ravel()[free])
        U = fem.expand(x, free, self._fixed_dofs, np.zeros(len(self._fixed_dofs)))
        return U.reshape(n, 3), res

    def _sample_force(self, X: np.ndarray) -> np.ndarray:
        f = np.asarray(self.force(X), dtype=np.float64)
        if f.shape != X.shape:
            raise ParameterError(f"force(points) returned shape {f.shape}, expected {X.shape}")
        bad = np.flatnonzero(~np.isfinite(f).all(axis=1))
        if len(bad):
            raise ParameterError(
                f"force(points) is not finite at vertex {bad[0]}, {X[bad[0]].tolist()}: "
                f"{f[bad[0]].tolist()}"
            )
        return f

    def _solve(self, A, b, free, X, x0) -> np.ndarray:
        if len(free) == 0:
            return np.zeros(0)
        if self.solver != "jacobi":
            solver = SPDSolver(A, self.solver, near_nullspace=rigid_body_modes(X)[free])
            return solver.solve(b, x0=x0)
        x, info = spla.cg(
            A,
            b,
            x0=x0,
            rtol=TOL.solver_rtol,
            maxiter=TOL.solver_maxiter,
            M=sp.diags(1.0 / A.diagonal()),
        )
        if info != 0:
            res = np.linalg.norm(b - A @ x) / np.linalg.norm(b)
            log.warning("elastic smoother: CG stopped at relative residual %.2e", res)
        return x
