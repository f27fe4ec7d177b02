"""Carrying boundary motion into the interior: the quality-weighted extension.

Given the displacement of a mesh's boundary vertices, the interior displacement ``d`` minimises
``sum_K w_K |K| |grad d|^2`` (harmonic) or the linear-elastic energy with stiffness ``w_K``, with
``w_K = 1 / Q_K^p`` the reciprocal of the cell's mean-ratio quality to the power ``p``: bad cells
are stiff, so they move rigidly instead of degenerating further (the thesis's eq. 4.2, used as
the interior model instead of its full elastic PDE). ``p = 0`` is the plain harmonic extension.

Large motions are done in increments with the weights re-evaluated on the moved mesh after each
increment (a quasi-static continuation), which keeps cells from folding where a single solve
would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fem
from .fem import P1Basis
from .solvers import SPDSolver, rigid_body_modes
from .tetmesh import TetMesh, all_valid, mean_ratio

#: Relative residual of the extension solves: displacements to 1e-6 of their size are far
#: below any tolerance on the mesh, and each decade costs ~3 CG iterations.
_RTOL = 1e-6
#: Quality floor in the weights: an inverted or degenerate cell gets the weight of a cell of
#: this quality instead of an infinite one, so the system stays well posed.
_Q_FLOOR = 1e-3


def quality_weights(points: np.ndarray, tets: np.ndarray, p: float) -> np.ndarray:
    """(m,) float64: ``1 / max(Q, floor)^p`` for the cells at ``points``."""
    if p == 0:
        return np.ones(len(tets))
    q = np.maximum(mean_ratio(points, tets), _Q_FLOOR)
    return q**-p


@dataclass
class Extension:
    """Solver for interior displacements given boundary displacements.

    Parameters
    ----------
    tets : (m, 4) int64, the connectivity (fixed).
    fixed : (nf,) int64, the vertices whose displacement is prescribed (the boundary).
    p : the quality-weight exponent.
    model : ``"harmonic"`` (one scalar matrix for the three components) or ``"elastic"``
        (linear elasticity with Poisson ratio 0.3, stiffness weighted like the harmonic case).

    The multigrid hierarchy is built on the first solve and reused for later ones, which see a
    nearby matrix (the mesh and weights change a little per step).
    """

    tets: np.ndarray
    fixed: np.ndarray
    p: float = 2.0
    model: str = "harmonic"

    def __post_init__(self):
        self._solver: SPDSolver | None = None
        self._fresh: int | None = None  # CG iterations right after the last setup
        self._last: np.ndarray | None = None

    def solve(self, points: np.ndarray, d_fixed: np.ndarray, reuse: bool = True) -> np.ndarray:
        """Displacement ``(n, 3)`` of every vertex of the mesh at ``points (n, 3)`` whose fixed
        vertices move by ``d_fixed (nf, 3)``; the interior minimises the weighted energy."""
        mesh = TetMesh(points, self.tets)
        basis = P1Basis.of(mesh)
        w = quality_weights(points, self.tets, self.p)
        if self.model == "harmonic":
            A = fem.stiffness(basis, w)
            A_II, b_I, free = fem.condense(A, np.zeros((mesh.n_points, 3)), self.fixed, d_fixed)
            solver = self._solver_for(A_II, reuse, None)
            x0 = None if self._last is None or not reuse else self._last
            d_I = solver.solve(b_I, x0=x0)
            self._last = d_I
            return fem.expand(d_I, free, self.fixed, d_fixed)
        if self.model == "elastic":
            nu = 0.3
            lam = w * nu / ((1 + nu) * (1 - 2 * nu))
            mu = w / (2 * (1 + nu))
            A = fem.elasticity(basis, lam, mu)
            dofs = (3 * self.fixed[:, None] + np.arange(3)).ravel()
            A_II, b_I, free = fem.condense(A, np.zeros(3 * mesh.n_points), dofs, d_fixed.ravel())
            B = rigid_body_modes(points)[free]
            solver = self._solver_for(A_II, reuse, B)
            d_I = solver.solve(b_I)
            return fem.expand(d_I, free, dofs, d_fixed.ravel()).reshape(-1, 3)
        raise ValueError(f"model = {self.model!r}, expected 'harmonic' or 'elastic'")

    def _solver_for(self, A, reuse: bool, near_nullspace) -> SPDSolver:
        # Reuse the hierarchy while it still preconditions well; once the weights have moved
        # far enough that CG needs twice the iterations of a fresh setup, set up again.
        stale = self._solver is None or not reuse or self._iterations() > 2 * self._fresh + 4
        if stale:
            self._solver = SPDSolver(A, near_nullspace=near_nullspace, rtol=_RTOL)
            self._fresh = None
        else:
            self._solver = self._solver.with_matrix(A)
        return self._solver

    def _iterations(self) -> int:
        its = self._solver.stats.iterations if self._solver is not None else []
        n = max(its) if its else 0
        if self._fresh is None:
            self._fresh = n
        return n


def extend_in_increments(
    points0: np.ndarray,
    tets: np.ndarray,
    fixed: np.ndarray,
    target_fixed: np.ndarray,
    *,
    increments: int = 1,
    p: float = 2.0,
    model: str = "harmonic",
    max_subdivisions: int = 4,
    after_fold: str = "split",
) -> tuple[np.ndarray, dict]:
    """Move the fixed vertices from ``points0[fixed]`` to ``target_fixed (nf, 3)`` in
    ``increments`` equal steps, re-weighting the interior extension after each.

    An increment that would invert a cell is split in two (up to ``max_subdivisions`` times).
    If even the smallest increment folds, the boundary's own motion folds cells there and the
    result will have inverted cells, which the caller checks (and untangles). The rest of the
    motion then goes on in increments split as before (``after_fold="split"``), or in one
    step (``"rest"``): much faster, as every later increment folds more cells and each one is
    stiffer for CG, but a rougher path, whose tangle can be harder to undo.

    Returns
    -------
    points : (n, 3) float64, the moved mesh.
    info : ``{"increments": taken, "split": how many increments were split, "folded": whether
        even the smallest increment folded}``.
    """
    if after_fold not in ("rest", "split"):
        raise ValueError(f"after_fold = {after_fold!r}, expected 'rest' or 'split'")
    ext = Extension(tets, fixed, p=p, model=model)
    x = points0.copy()
    start = points0[fixed]
    total = target_fixed - start
    done, split = 0.0, 0
    step = 1.0 / max(increments, 1)
    taken, folded = 0, False
    subdivisions = max_subdivisions
    while done < 1.0 - 1e-12:
        h0 = h = min(step, 1.0 - done)
        # A fresh multigrid setup per increment: the weights change too much between
        # increments for the last one's hierarchy to precondition well (measured: 10 ->
        # 22 -> 62 CG iterations when reused, against ~10 with a 0.15 s setup).
        d = ext.solve(x, start + (done + h) * total - x[fixed], reuse=False)
        for _ in range(subdivisions + 1):
            # With the weights of x fixed the extension is linear in the boundary motion, so
            # half the increment is half the displacement: a split needs no second solve.
            trial = x + (h / h0) * d
            valid = all_valid(trial, tets)
            if valid or h <= step / 2**subdivisions:
                break
            h *= 0.5
            split += 1
        x = trial
        done += h
        if not valid and not folded:
            folded = True
            if after_fold == "rest":
                # Crawling on at the smallest step folded more cells at every step, each one
                # stiffer for CG (20-degree wedge: 12 more steps, 11 -> 117 CG iterations).
                step, subdivisions = 1.0 - done, 0
        # Exactly on the path (the end exactly at the target), not up to round-off.
        x[fixed] = target_fixed if done >= 1.0 - 1e-12 else start + done * total
        taken += 1
    return x, {"increments": taken, "split": split, "folded": folded}
