"""Linear solvers for the symmetric positive definite systems of the engine.

Multigrid-preconditioned conjugate gradients (pyamg smoothed aggregation) is the default: in 3D
its cost grows like ``n^1.1``, where a sparse LU's grows like ``n^2`` or worse. A direct solve is
used only below :attr:`Tolerances.direct_solver_max_unknowns` unknowns, where it was measured to
be faster (``benchmarks/solvers.py``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .tolerances import TOL

log = logging.getLogger(__name__)


@dataclass
class SolveStats:
    """What the solves of one :class:`SPDSolver` cost."""

    method: str
    n: int
    iterations: list[int] = field(default_factory=list)
    unconverged: int = 0


class SPDSolver:
    """Solve ``A x = b`` for a sparse SPD ``A (n, n)``, set up once for many right-hand sides.

    Parameters
    ----------
    A : the matrix.
    method : ``"auto"``, ``"amg"`` (pyamg SA-preconditioned CG) or ``"direct"`` (SuperLU).
    rtol : relative residual at which CG stops.
    near_nullspace : (n, k) float64, optional
        Near-nullspace vectors for the multigrid setup (rigid body modes for elasticity).
    """

    def __init__(
        self,
        A: sp.spmatrix,
        method: str = "auto",
        rtol: float = TOL.solver_rtol,
        near_nullspace: np.ndarray | None = None,
    ):
        self.A = A.tocsr()
        n = self.A.shape[0]
        if method == "auto":
            method = "direct" if n <= TOL.direct_solver_max_unknowns else "amg"
        if method not in ("amg", "direct"):
            raise ValueError(f"method = {method!r}, expected 'auto', 'amg' or 'direct'")
        self.rtol = rtol
        self.stats = SolveStats(method, n)
        if method == "direct":
            self._lu = spla.splu(self.A.tocsc())
        else:
            B = near_nullspace if near_nullspace is not None else np.ones((n, 1))
            # The finest prolongator is smoothed with local Jacobi weighting instead of
            # pyamg's default spectral-radius estimate, which starts from a random vector:
            # same CG iterations, faster setup, and the same result on every run. Coarser
            # levels keep their tentative prolongators: smoothing them took 25-40 ms of a
            # 60 ms setup (scipy sums the duplicates of a block matrix's abs() in a Python
            # loop) and saved almost no iterations (the snap of a 23k-vertex frame: 206 with
            # it, 213 without). The coarsest level is solved by a sparse LU, so coarsening
            # stops where a direct solve is cheap.
            ml = pyamg.smoothed_aggregation_solver(
                self.A,
                B=B,
                max_coarse=TOL.direct_solver_max_unknowns,
                coarse_solver="splu",
                smooth=[("jacobi", {"weighting": "local"}), None],
            )
            _scalar_levels_as_csr(ml)
            self._M = ml.aspreconditioner(cycle="V")

    def with_matrix(self, A: sp.spmatrix) -> SPDSolver:
        """A solver for a nearby matrix ``A`` that reuses this one's preconditioner.

        Cheap: no multigrid setup. Meant for a sequence of slowly changing matrices (the
        quality weights of successive deformation steps); CG still converges to ``rtol`` for
        ``A`` itself, only more slowly if ``A`` has moved far.
        """
        if self.stats.method == "direct":
            return SPDSolver(A, "direct", self.rtol)
        other = object.__new__(SPDSolver)
        other.A = A.tocsr()
        other.rtol = self.rtol
        other.stats = SolveStats("amg", other.A.shape[0])
        other._M = self._M
        return other

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Solve for ``b (n,)`` or several right-hand sides ``b (n, c)`` (columns)."""
        b = np.asarray(b, dtype=np.float64)
        if self.stats.method == "direct":
            return self._lu.solve(b)
        if b.ndim == 1:
            return self._cg(b, None if x0 is None else x0)
        x = np.zeros_like(b)
        for c in range(b.shape[1]):
            x[:, c] = self._cg(b[:, c], None if x0 is None else x0[:, c])
        return x

    def _cg(self, b: np.ndarray, x0: np.ndarray | None) -> np.ndarray:
        if not np.any(b):
            return np.zeros_like(b)
        count = [0]

        def tick(_):
            count[0] += 1

        x, info = spla.cg(
            self.A, b, x0=x0, rtol=self.rtol, maxiter=TOL.solver_maxiter, M=self._M, callback=tick
        )
        self.stats.iterations.append(count[0])
        if info != 0:
            self.stats.unconverged += 1
            res = np.linalg.norm(b - self.A @ x) / np.linalg.norm(b)
            log.warning("CG stopped after %d iterations at relative residual %.2e", count[0], res)
        return x


def _scalar_levels_as_csr(ml: pyamg.MultilevelSolver) -> None:
    """Store the hierarchy's 1x1-block BSR matrices as CSR, in place.

    pyamg's coarse operators and transfers come out as BSR even for a scalar problem, and its
    Gauss-Seidel kernel for BSR is ~15x slower per nonzero than the CSR one: converting them
    takes a third off each CG solve (same iterates up to round-off).
    """
    for level in ml.levels:
        for name in ("A", "P", "R"):
            M = getattr(level, name, None)
            if M is not None and M.format == "bsr" and M.blocksize == (1, 1):
                setattr(level, name, M.tocsr())


def solve_spd(A: sp.spmatrix, b: np.ndarray, method: str = "auto", **kw) -> np.ndarray:
    """One-shot :class:`SPDSolver` solve of ``A x = b``."""
    return SPDSolver(A, method, **kw).solve(b)


def rigid_body_modes(points: np.ndarray) -> np.ndarray:
    """(3n, 6) float64: the translations and rotations of ``points (n, 3)``, interleaved
    ``3 * vertex + component``, for the multigrid setup of elasticity."""
    n = len(points)
    c = points - points.mean(axis=0)
    B = np.zeros((n, 3, 6))
    for a in range(3):
        B[:, a, a] = 1.0
    x, y, z = c.T
    B[:, 0, 3], B[:, 1, 3] = -y, x
    B[:, 1, 4], B[:, 2, 4] = -z, y
    B[:, 0, 5], B[:, 2, 5] = z, -x
    return B.reshape(3 * n, 6)
