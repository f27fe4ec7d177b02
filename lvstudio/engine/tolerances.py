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
    #: Below this many unknowns a sparse direct solve beats multigrid-preconditioned CG here.
    direct_solver_max_unknowns: int = 4000
    #: Newton iterations of the Eikonal stop when the update's max-norm falls below this
    #: times the domain's diagonal.
    newton_tol: float = 1e-8
    #: Barycentric coordinates down to minus this still count as inside a cell.
    barycentric: float = 1e-9


TOL = Tolerances()
