"""A posteriori error estimate of the GVF by duality (thesis sec. 2.4.2, eq. 2.48-2.58).

**Primal.** Each component of the GVF solves ``-alpha lap u + c u = g`` in the box, ``u = 0`` on
its boundary, with ``c = |grad f|^2`` and ``g = c grad f`` (eq. 2.48). The thesis writes the
estimate for its pseudo-time problem; we solve the steady problem ``(alpha K + M_c) U = b``
directly (:func:`~lvstudio.engine.gvf.solve_gvf`), which is that problem's limit ``t -> inf``:
the time derivative, the time-jump terms of eq. 2.55 and the ``k_l`` terms of eq. 2.57 vanish
and what remains is the spatial dual-weighted residual below.

**Goal and dual.** A goal is a linear functional ``J(e) = (psi, e)`` of the error
``e = u - U_h``, given by a density ``psi`` (:func:`goal_density`). The operator is
self-adjoint, so the dual ``phi`` solves the same equation with ``psi`` as its load (eq. 2.49
at steady state), one scalar problem per component, and ``J(e) = rho(U_h)(phi)``, the weak
residual of ``U_h`` tested with ``phi``. Galerkin orthogonality removes the P1 interpolant
``pi phi``::

    J(e) = sum_K (R, phi - pi phi)_K - sum_F alpha ([d_n U_h], phi - pi phi)_F
    R = g - c U_h   (lap U_h = 0 inside P1 cells),  [d_n U_h] the jump of the normal derivative

(eq. 2.55 with the facet terms kept). ``phi`` must be richer than P1 or the estimate is zero:
``dual="p2"`` solves it with quadratic elements on the same mesh (the thesis's choice,
vertices + edge midpoints), ``dual="recovered"`` solves it in P1 (the primal's matrix) and adds
the quadratic edge bubbles implied by the recovered vertex gradients, ``beta_e = -(G_b - G_a) .
(x_b - x_a) / 8`` (exact for quadratic ``phi``): cheaper, less accurate.

**Indicators.** ``eta_K = ||R||_K ||phi - pi phi||_K + 1/2 sum_{F in K} alpha ||[d_n U_h]||_F
||phi - pi phi||_F`` (eq. 2.56 by Cauchy-Schwarz, cell by cell); ``sum eta_K`` bounds the signed
estimate. The thesis drops the facet terms as "of less importance". For P1 they are not: ``R``
is small wherever ``c`` is (everywhere but near the target) while the gradient jumps are not,
so without them the estimate misses the diffusion error; they are kept by default
(``jumps=True``) and ``jumps=False`` reproduces the thesis.

**Data.** ``c`` and ``g`` are given at the points of a degree-5 quadrature rule, either exactly
(a manufactured problem, an analytic edge map) or from the P1 edge map as the GVF solver uses
it (the cellwise ``|grad f_h|^2``). The estimate is of the error against the continuous problem
with that data. ``rho(U_h)(pi phi)`` (``data_term``) is what Galerkin orthogonality leaves over:
rounding and solver tolerance for consistent data, the data error otherwise.

**Use.** :class:`GVFProblem` holds one mesh's problem (one assembly, one solver for the primal
and the recovered dual); :func:`gvf_error` does it all for a GVF and its edge map. Measured
(``tests/test_gvf_error.py``, ``lvstudio validate gvf-error``): on a manufactured problem the
P2 dual's effectivity index is 1.00-1.02 from 4^3 cubes on and the estimate falls as ``h^2``;
the recovered dual's is 0.4-0.7 (rising with refinement); on the thesis's sphere case the full
estimate's effectivity is 0.97-1.01 on uniform and adaptive meshes.
"""

from __future__ import annotations

import itertools
import weakref
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .errors import ParameterError
from .fem import P1Basis, assemble, assemble_vector, condense, expand, gradient_p0, gradient_p1
from .fem import stiffness as p1_stiffness
from .locate import cell_neighbours
from .solvers import SPDSolver
from .tetmesh import _EDGES, TetMesh, unique_rows


def _quadrature() -> tuple[np.ndarray, np.ndarray]:
    """The symmetric 14-point degree-5 rule on a tetrahedron (positive weights): barycentric
    points ``(14, 4)`` and weights ``(14,)`` summing to 1 (multiply by the volume). Orbits
    ``(a, a, a, 1 - 3a)`` x2 and ``(b, b, 1/2 - b, 1/2 - b)``; the values solve the moment
    equations to rounding (``tests/test_gvf_error.py`` checks every monomial of degree <= 5)."""
    orbits31 = (
        (0.3108859192633007, 0.11268792571801473),
        (0.09273525031089101, 0.07349304311636155),
    )
    b, wb = 0.04550370412565095, 0.04254602077708244
    pts, wts = [], []
    for a, w in orbits31:
        for i in range(4):
            lam = np.full(4, a)
            lam[i] = 1.0 - 3.0 * a
            pts.append(lam)
            wts.append(w)
    for i, j in itertools.combinations(range(4), 2):
        lam = np.full(4, 0.5 - b)
        lam[[i, j]] = b
        pts.append(lam)
        wts.append(wb)
    return np.array(pts), np.array(wts)


QUAD_POINTS, QUAD_WEIGHTS = _quadrature()


def _p2_tables() -> tuple[np.ndarray, np.ndarray]:
    """P2 shape functions at the quadrature points ``(q, 10)`` and the stiffness tensor
    ``T[(a, b), (i, j)] = int_ref d_a phi_i d_b phi_j`` over the unit-volume reference,
    ``(16, 100)``. Nodes 0..3 are the vertices (``lam_a (2 lam_a - 1)``), 4..9 the edge midpoints in
    ``_EDGES`` order (``4 lam_a lam_b``); ``d_a`` differentiates in barycentric ``lam_a``, so
    ``grad phi_i = sum_a d_a phi_i grad lam_a``."""
    lam = QUAD_POINTS
    vals = np.zeros((len(lam), 10))
    d = np.zeros((len(lam), 10, 4))
    for a in range(4):
        vals[:, a] = lam[:, a] * (2.0 * lam[:, a] - 1.0)
        d[:, a, a] = 4.0 * lam[:, a] - 1.0
    for e, (a, b) in enumerate(_EDGES):
        vals[:, 4 + e] = 4.0 * lam[:, a] * lam[:, b]
        d[:, 4 + e, a] = 4.0 * lam[:, b]
        d[:, 4 + e, b] = 4.0 * lam[:, a]
    return vals, np.einsum("q,qia,qjb->abij", QUAD_WEIGHTS, d, d).reshape(16, 100)


_P2_VALUES, _P2_STIFFNESS = _p2_tables()
_P2_OUTER = np.einsum("qi,qj->qij", _P2_VALUES, _P2_VALUES).reshape(len(QUAD_WEIGHTS), 100)
_BUBBLES = _P2_VALUES[:, 4:]  # (q, 6) the edge bubbles 4 lam_a lam_b
#: Local edges of the face opposite each vertex.
_FACE_EDGES = np.array([[e for e, ab in enumerate(_EDGES) if i not in ab] for i in range(4)])
#: int_F b_e b_e' / |F| for the three edge bubbles of a triangle (8/45 alone, 4/45 in pairs).
_FACE_BUBBLE_MASS = (np.ones((3, 3)) + np.eye(3)) * 4.0 / 45.0


def quadrature_points(mesh: TetMesh) -> np.ndarray:
    """(m, q, 3) float64: the quadrature points of every cell."""
    return np.einsum("qa,kad->kqd", QUAD_POINTS, mesh.points[mesh.tets])


@dataclass(frozen=True, eq=False)
class ProblemData:
    """Coefficient and load of ``-alpha lap u + c u = g`` at the quadrature points.

    Attributes
    ----------
    c : (m, q) float64, the reaction coefficient (1/length^2 for the normalised edge map).
    g : (m, q, k) float64, the load of each of the ``k`` components.
    """

    c: np.ndarray
    g: np.ndarray

    @classmethod
    def from_edge_map(cls, basis: P1Basis, f: np.ndarray) -> ProblemData:
        """The GVF's data as :func:`~lvstudio.engine.gvf.solve_gvf` uses it: ``grad f_h``
        cellwise (P0) from the P1 edge map ``f (n,)``, ``c = |grad f_h|^2``, ``g = c grad f_h``."""
        G = gradient_p0(basis, np.asarray(f, dtype=np.float64))
        w = np.einsum("kd,kd->k", G, G)
        q = len(QUAD_WEIGHTS)
        c = np.broadcast_to(w[:, None], (len(w), q))
        return cls(c, np.broadcast_to((w[:, None] * G)[:, None, :], (len(w), q, 3)))

    @classmethod
    def from_function(cls, mesh: TetMesh, fn) -> ProblemData:
        """Data from ``fn(x (N, 3)) -> (c (N,), g (N, k))``, evaluated at the quadrature points
        (an analytic edge map, a manufactured solution)."""
        x = quadrature_points(mesh)
        c, g = fn(x.reshape(-1, 3))
        shape = x.shape[:2]
        c = np.asarray(c, dtype=np.float64).reshape(shape)
        return cls(c, np.asarray(g, dtype=np.float64).reshape(*shape, -1))


def _weights(basis: P1Basis) -> np.ndarray:
    """(m, q) float64: quadrature weights times cell volumes."""
    return basis.volumes[:, None] * QUAD_WEIGHTS


def _check_alpha(alpha: float) -> None:
    if not np.isfinite(alpha) or alpha <= 0:
        raise ParameterError(f"the GVF weight alpha must be positive, got {alpha}")


def _fixed_indices(mesh: TetMesh, fixed) -> np.ndarray:
    if fixed is None:
        return mesh.boundary_vertices()
    fixed = np.asarray(fixed)
    return np.flatnonzero(fixed) if fixed.dtype == bool else fixed.astype(np.int64)


_P1_OUTER = np.einsum("qi,qj->qij", QUAD_POINTS, QUAD_POINTS).reshape(len(QUAD_WEIGHTS), 16)


@dataclass(frozen=True, eq=False)
class P2Space:
    """Continuous P2 on a tet mesh: vertices, then one node per edge midpoint.

    Attributes
    ----------
    basis : the mesh's P1 basis (gradients, volumes).
    edges : (e, 2) int64, sorted unique edges; node ``n + i`` is the midpoint of edge ``i``.
    dofs : (m, 10) int64, every cell's nodes: its vertices, then its edges in ``_EDGES`` order.
    """

    basis: P1Basis
    edges: np.ndarray
    dofs: np.ndarray

    @classmethod
    def of(cls, mesh: TetMesh, basis: P1Basis | None = None) -> P2Space:
        local = mesh.tets[:, _EDGES]
        pairs = np.stack([local.min(axis=2).ravel(), local.max(axis=2).ravel()], axis=1)
        edges, inverse = unique_rows(pairs, return_inverse=True)
        dofs = np.concatenate([mesh.tets, mesh.n_points + inverse.reshape(-1, 6)], axis=1)
        dofs.setflags(write=False)  # read-only: the assembly caches its sparsity pattern
        return cls(basis or P1Basis.of(mesh), edges, dofs)

    @property
    def n_dofs(self) -> int:
        return self.basis.n + len(self.edges)

    def operator(self, alpha: float, c: np.ndarray) -> sp.csr_matrix:
        """``alpha (grad phi_j, grad phi_i) + (c phi_j, phi_i)`` for ``c (m, q)`` at the
        quadrature points; exact for P0 ``c`` (the stiffness exactly, the mass to degree 5)."""
        G = self.basis.grads
        GG = G @ G.transpose(0, 2, 1)  # (m, 4, 4) grad lam_a . grad lam_b
        vol = self.basis.volumes[:, None]
        local = (GG.reshape(-1, 16) * (alpha * vol)) @ _P2_STIFFNESS
        local += (_weights(self.basis) * c) @ _P2_OUTER
        return assemble(self.dofs, local.reshape(-1, 10, 10), self.n_dofs)

    def load(self, values: np.ndarray) -> np.ndarray:
        """``(v, phi_i)`` for ``values (m, q, k)`` at the quadrature points: ``(n_dofs, k)``."""
        local = np.matmul(_P2_VALUES.T, _weights(self.basis)[:, :, None] * values)
        return assemble_vector(self.dofs, local, self.n_dofs)

    def from_p1(self, u: np.ndarray) -> np.ndarray:
        """P2 coefficients of the P1 field ``u (n[, k])``: vertex values, then edge means."""
        return np.concatenate([u, 0.5 * (u[self.edges[:, 0]] + u[self.edges[:, 1]])])

    def fixed_dofs(self, fixed_vertices: np.ndarray) -> np.ndarray:
        """(n_dofs,) bool: the fixed vertices and the midpoints of boundary-facet edges whose
        ends are both fixed (an interior edge between two boundary vertices stays free)."""
        mask = np.zeros(self.n_dofs, dtype=bool)
        mask[fixed_vertices] = True
        facets = self.basis.mesh.boundary_facets()
        fe = facets[:, [[0, 1], [1, 2], [0, 2]]].reshape(-1, 2)
        fe = unique_rows(np.sort(fe, axis=1))
        fe = fe[mask[fe[:, 0]] & mask[fe[:, 1]]]
        key = self.edges[:, 0] * self.basis.n + self.edges[:, 1]
        where = np.searchsorted(key, fe[:, 0] * self.basis.n + fe[:, 1])
        mask[self.basis.n + where] = True
        return mask


def _at_quad(tets: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(m, q, k) values of the P1 field ``u (n, k)`` at the quadrature points."""
    return np.matmul(QUAD_POINTS, u[tets])


def _integrate(wq: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(m,) cellwise ``int a . b`` of ``a, b (m, q, k)`` with the weights ``wq (m, q)``."""
    return ((a * b).sum(axis=2) * wq).sum(axis=1)


def goal_density(mesh: TetMesh, weight=None, direction=None, k: int = 1) -> np.ndarray:
    """The density ``psi (m, q, k)`` of the goal ``J(v) = (psi, v)``, at the quadrature points.

    Parameters
    ----------
    weight : the goal's non-negative weight, normalised here to unit integral: ``None`` (the
        constant ``1 / |Omega|``, the thesis's ``psi = 1``: ``J`` is the mean error), P1 vertex
        values ``(n,)`` (the normalised edge map localises the goal at the target), or a
        function ``x (N, 3) -> (N,)``. A function gives the same goal on every mesh; vertex
        values give the goal of their interpolant, which moves with the mesh by ``O(h^2)``
        (compare errors across meshes only with a function).
    direction : ``None`` weighs each of the ``k`` components alike; unit vectors (P1 ``(n,
        3)`` or a function ``x -> (N, 3)``) make ``J`` the error along them (the target's
        normal ``grad g``: the component of the force that moves the template). For a target
        symmetric under ``x -> -x`` (a centred sphere on the point-symmetric Kuhn grid) every
        component's plain mean error is zero by symmetry, so the GVF goals use the normal.
    """
    wq = _weights(_basis(mesh))
    w = np.ones(wq.shape) if weight is None else _field_at_quad(mesh, weight)[..., 0]
    total = float((wq * w).sum())
    if not total > 0:
        raise ParameterError(f"the goal's weight must have a positive integral, got {total}")
    d = np.ones((1, 1, k)) if direction is None else _field_at_quad(mesh, direction)
    return (w / total)[..., None] * d


def _field_at_quad(mesh: TetMesh, field) -> np.ndarray:
    """(m, q, c) values at the quadrature points of P1 vertex values or of a function."""
    if callable(field):
        x = quadrature_points(mesh)
        v = np.asarray(field(x.reshape(-1, 3)), dtype=np.float64)
        return v.reshape(*x.shape[:2], -1)
    v = np.asarray(field, dtype=np.float64)
    return _at_quad(mesh.tets, v.reshape(mesh.n_points, -1))


_BASES: weakref.WeakKeyDictionary[TetMesh, P1Basis] = weakref.WeakKeyDictionary()


def _basis(mesh: TetMesh) -> P1Basis:
    """The P1 basis of ``mesh``, computed once per mesh object."""
    basis = _BASES.get(mesh)
    if basis is None:
        basis = _BASES[mesh] = P1Basis.of(mesh)
    return basis


@dataclass(frozen=True, eq=False)
class Dual:
    """An enriched dual solution: P2 coefficients ``phi (n_dofs, k)`` on ``space``."""

    space: P2Space
    phi: np.ndarray
    method: str


@dataclass(frozen=True, eq=False)
class ErrorEstimate:
    """The dual-weighted residual estimate of ``J(u - U_h)``.

    Attributes
    ----------
    estimate : the signed estimate, ``element + jump`` (eq. 2.55 with facet terms).
    element, jump : its cell-residual and facet-jump parts (``jump`` is 0 without jumps).
    bound : ``sum eta_K``, which bounds ``|estimate|``.
    eta : (m,) float64, the cell indicators.
    data_term : ``rho(U_h)(pi phi)``: ~0 for consistent data; ``estimate + data_term`` is the
        full error representation ``rho(U_h)(phi)``.
    goal : ``J(U_h)``.
    n_vertices, n_cells : the mesh's size.
    """

    estimate: float
    element: float
    jump: float
    bound: float
    eta: np.ndarray
    data_term: float
    goal: float
    n_vertices: int
    n_cells: int

    def row(self) -> dict:
        """The JSON-ready figures (everything but ``eta``)."""
        keys = ("estimate", "element", "jump", "bound", "data_term", "goal")
        return {k: float(getattr(self, k)) for k in keys} | {
            "n_vertices": self.n_vertices,
            "n_cells": self.n_cells,
        }


@dataclass(frozen=True, eq=False)
class GVFProblem:
    """``-alpha lap u + c u = g`` on a mesh, ``u = 0`` on the ``fixed`` vertices: its P1
    solution, its duals and the error estimate, sharing one assembly and one solver.

    Attributes
    ----------
    mesh : the mesh.
    alpha : the diffusion weight (> 0).
    data : ``c`` and ``g`` at the quadrature points.
    fixed : (nf,) int64, the Dirichlet vertices.
    """

    mesh: TetMesh
    alpha: float
    data: ProblemData
    fixed: np.ndarray

    @classmethod
    def of(cls, mesh: TetMesh, alpha: float, data: ProblemData, fixed=None) -> GVFProblem:
        """``fixed``: a vertex mask or indices; default the mesh's boundary."""
        _check_alpha(alpha)
        return cls(mesh, float(alpha), data, _fixed_indices(mesh, fixed))

    @cached_property
    def basis(self) -> P1Basis:
        return _basis(self.mesh)

    @cached_property
    def _wq(self) -> np.ndarray:
        return _weights(self.basis)

    @cached_property
    def operator(self) -> sp.csr_matrix:
        """P1 ``alpha K + M_c``, the mass by quadrature."""
        local = (self._wq * self.data.c) @ _P1_OUTER
        M = assemble(self.mesh.tets, local.reshape(-1, 4, 4), self.basis.n)
        return self.alpha * p1_stiffness(self.basis) + M

    def _load(self, values: np.ndarray) -> np.ndarray:
        """P1 load ``(v, lam_i)`` of ``values (m, q, k)``: ``(n, k)``."""
        local = np.matmul(QUAD_POINTS.T, self._wq[:, :, None] * values)  # (m, 4, k)
        return assemble_vector(self.mesh.tets, local, self.basis.n)

    @cached_property
    def _solver(self) -> tuple[SPDSolver, np.ndarray]:
        zero = np.zeros((len(self.fixed), 1))
        A_II, _, free = condense(self.operator, np.zeros((self.basis.n, 1)), self.fixed, zero)
        return SPDSolver(A_II), free

    def _solve_p1(self, b: np.ndarray) -> np.ndarray:
        solver, free = self._solver
        zero = np.zeros((len(self.fixed), b.shape[1]))
        return expand(solver.solve(b[free]), free, self.fixed, zero)

    def solve(self) -> np.ndarray:
        """The P1 solution ``(n, k)``. With :meth:`ProblemData.from_edge_map` data it is
        :func:`~lvstudio.engine.gvf.solve_gvf`'s field."""
        return self._solve_p1(self._load(self.data.g))

    @cached_property
    def space(self) -> P2Space:
        return P2Space.of(self.mesh, self.basis)

    def dual(self, psi: np.ndarray, method: str = "p2") -> Dual:
        """The dual ``-alpha lap phi + c phi = psi``, ``phi = 0`` on ``fixed`` (eq. 2.49,
        steady), for the goal density ``psi (m, q, k)`` (:func:`goal_density`).

        ``method``: ``"p2"`` (quadratic elements) or ``"recovered"`` (P1, the primal's
        solver, plus the edge bubbles of the recovered gradients).
        """
        space = self.space
        psi = np.asarray(psi, dtype=np.float64)
        if method == "p2":
            fixed = np.flatnonzero(space.fixed_dofs(self.fixed))
            zero = np.zeros((len(fixed), psi.shape[2]))
            A = space.operator(self.alpha, self.data.c)
            A_II, b_I, free = condense(A, space.load(psi), fixed, zero)
            return Dual(space, expand(SPDSolver(A_II).solve(b_I), free, fixed, zero), method)
        if method != "recovered":
            raise ParameterError(f"dual = {method!r}, expected 'p2' or 'recovered'")
        phi1 = self._solve_p1(self._load(psi))
        a, b = space.edges[:, 0], space.edges[:, 1]
        d = self.mesh.points[b] - self.mesh.points[a]
        grads = [gradient_p1(self.basis, phi1[:, c]) for c in range(phi1.shape[1])]
        beta = np.stack([-np.einsum("ed,ed->e", G[b] - G[a], d) / 8.0 for G in grads], axis=1)
        beta[space.fixed_dofs(self.fixed)[self.basis.n :]] = 0.0
        return Dual(space, np.concatenate([phi1, 0.5 * (phi1[a] + phi1[b]) + beta]), method)

    def estimate(
        self, U: np.ndarray, dual: Dual, psi: np.ndarray, jumps: bool = True
    ) -> ErrorEstimate:
        """Estimate ``J(u - U_h)`` for ``U (n, k)`` and the cell indicators (module notes).

        ``dual`` from :meth:`dual` with the same ``psi (m, q, k)``; ``jumps`` keeps the facet
        terms (default) or drops them as the thesis does.
        """
        mesh, space = self.mesh, dual.space
        U = np.asarray(U, dtype=np.float64).reshape(mesh.n_points, -1)
        phi = dual.phi
        ends = mesh.tets[:, _EDGES]  # (m, 6, 2)
        beta = phi[space.dofs[:, 4:]] - 0.5 * (phi[ends[..., 0]] + phi[ends[..., 1]])
        z = np.matmul(_BUBBLES, beta)  # (m, q, k): phi - pi phi at the quadrature points
        uq = _at_quad(mesh.tets, U)
        R = self.data.g - self.data.c[:, :, None] * uq
        element = _integrate(self._wq, R, z)
        eta = np.sqrt(_integrate(self._wq, R, R) * _integrate(self._wq, z, z))
        jump_total = 0.0
        if jumps:
            jump_sum, eta_faces, cells = _jump_terms(self.basis, self.alpha, U, beta)
            jump_total = float(jump_sum)
            eta = eta + 0.5 * np.bincount(cells.ravel(), np.repeat(eta_faces, 2), len(eta))
        # What Galerkin orthogonality leaves over: rho(U_h)(pi phi).
        r = self._load(self.data.g) - self.operator @ U
        r[self.fixed] = 0.0
        data_term = float((r * phi[: mesh.n_points]).sum())
        return ErrorEstimate(
            float(element.sum()) + jump_total,
            float(element.sum()),
            jump_total,
            float(eta.sum()),
            eta,
            data_term,
            float(_integrate(self._wq, psi, uq).sum()),
            mesh.n_points,
            mesh.n_tets,
        )


def goal_value(mesh: TetMesh, psi: np.ndarray, u: np.ndarray) -> float:
    """``J(u) = (psi, u)`` for ``psi (m, q, k)`` and the P1 field ``u (n, k)``."""
    uq = _at_quad(mesh.tets, np.asarray(u, dtype=np.float64).reshape(mesh.n_points, -1))
    return float(_integrate(_weights(_basis(mesh)), psi, uq).sum())


def _jump_terms(basis: P1Basis, alpha: float, U: np.ndarray, beta: np.ndarray):
    """The facet terms: ``-sum_F alpha ([d_n U], phi - pi phi)_F``, each interior facet's
    ``alpha ||[d_n U]||_F ||phi - pi phi||_F`` and its two cells ``(F, 2)``."""
    tets = basis.mesh.tets
    nb = cell_neighbours(tets)
    k, i = np.nonzero(nb > np.arange(len(tets))[:, None])  # each interior facet once
    other = nb[k, i]
    gl = basis.grads[k, i]  # inward normal of facet i of cell k, times area / (3 |K|)
    gn = np.linalg.norm(gl, axis=1)
    area = 3.0 * basis.volumes[k] * gn
    grad = gradient_p0(basis, U)  # (m, k, 3)
    jump = -np.einsum("fcd,fd->fc", grad[k] - grad[other], gl / gn[:, None])  # (F, k)
    bf = beta[k[:, None], _FACE_EDGES[i]]  # (F, 3, k): the facet's three edge bubbles
    signed = -alpha * float((jump * bf.sum(axis=1) * (area / 3.0)[:, None]).sum())
    z2 = area * np.einsum("fic,ij,fjc->f", bf, _FACE_BUBBLE_MASS, bf, optimize=True)
    eta_f = alpha * np.linalg.norm(jump, axis=1) * np.sqrt(area * z2)
    return signed, eta_f, np.stack([k, other], axis=1)


GOALS = ("band", "mean")


def gvf_error(
    mesh: TetMesh,
    f: np.ndarray,
    U: np.ndarray | None,
    alpha: float,
    *,
    goal: str = "band",
    direction=None,
    fixed=None,
    dual: str = "p2",
    jumps: bool = True,
) -> tuple[np.ndarray, ErrorEstimate]:
    """The error estimate of the GVF for the P1 edge map ``f (n,)``.

    Parameters
    ----------
    U : (n, 3) the GVF to estimate (from :func:`~lvstudio.engine.gvf.solve_gvf`), or None to
        solve for it here, sharing the assembly and the solver with the dual.
    goal : ``"band"`` weighs by the edge map (normalised to unit integral: the error near the
        target), ``"mean"`` by ``1/|Omega|`` (the thesis's ``psi = 1``).
    direction : the target's unit normal (``grad g``, ``(n, 3)``): the goal is then the error
        of the normal component (see :func:`goal_density`).
    fixed : the GVF's Dirichlet vertices (default the boundary).
    dual, jumps : see :meth:`GVFProblem.dual` and :meth:`GVFProblem.estimate`.

    Returns
    -------
    ``(U, estimate)``.
    """
    if goal not in GOALS:
        raise ParameterError(f"goal = {goal!r}, expected one of {GOALS}")
    problem = GVFProblem.of(mesh, alpha, ProblemData.from_edge_map(_basis(mesh), f), fixed)
    U = problem.solve() if U is None else U
    psi = goal_density(mesh, f if goal == "band" else None, direction, k=3)
    return U, problem.estimate(U, problem.dual(psi, dual), psi, jumps)
