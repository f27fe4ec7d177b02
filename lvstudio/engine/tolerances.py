"""Every numerical tolerance of the engine, in one place.

Lengths are relative to a characteristic length of the geometry at hand (its bounding-box
diagonal unless a docstring says otherwise), so the same tolerances serve a unit ellipsoid and a
heart in millimetres. Change a tolerance here, never inline.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    #: Two points closer than this (relative to the diagonal) are the same point.
    merge: float = 1e-10
    #: A triangle whose area is below this times the squared diagonal is degenerate.
    degenerate_area: float = 1e-14
    #: A tetrahedron whose signed volume is below this times the mean cell volume is inverted
    #: (or degenerate): ``det J <= inverted * mean |det J|``.
    inverted: float = 1e-12
    #: Relative residual at which iterative linear solves stop.
    solver_rtol: float = 1e-8
    #: Hard cap on iterative solver iterations (a solve that needs more is reported).
    solver_maxiter: int = 500
    #: Below this many unknowns a sparse direct solve beats multigrid-preconditioned CG here
    #: (``benchmarks/solvers.py``: the crossover is 0.7k-1.3k for the scalar Laplacian).
    direct_solver_max_unknowns: int = 1000
    #: Newton iterations of the Eikonal stop when the update's max-norm falls below this
    #: times the domain's diagonal.
    newton_tol: float = 1e-8
    #: Barycentric coordinates down to minus this still count as inside a cell.
    barycentric: float = 1e-9
    #: Pseudo-time stepping of the GVF stops when a step changes U by less than this, relative
    #: (L2 over the nodes); the distance to the steady state is larger by ~1/(dt lambda_min).
    gvf_step_rtol: float = 1e-7
    #: Untangling regularises cell volumes below this fraction of the mean cell volume
    #: (Escobar's epsilon): smaller repairs more slowly, larger leaves cells barely valid.
    untangle_epsilon: float = 1e-2
    #: Mesh optimisation leaves a vertex where a Newton step would lower its energy (the sum of
    #: ``1/mu`` over its cells) by less than this fraction.
    optimize_rtol: float = 1e-4
    #: A flip (:mod:`~lvstudio.engine.flips`) is taken only if it raises the minimum quality of
    #: the cells it replaces by more than this.
    flip_gain: float = 1e-6
    #: A flip changes the boundary only where the old and new facets are within this angle
    #: (degrees) of coplanar.
    flip_crease: float = 10.0


TOL = Tolerances()
