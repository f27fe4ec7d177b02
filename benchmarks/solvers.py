"""Where does a sparse direct solve stop beating multigrid-preconditioned CG?

Times :class:`lvstudio.engine.solvers.SPDSolver` with ``method="direct"`` (SuperLU) and
``method="amg"`` (pyamg smoothed aggregation + CG, ``rtol = TOL.solver_rtol``) on the scalar P1
Laplacian with zero Dirichlet data, on Kuhn grids of the unit cube and on the template balls,
setup plus one solve (and setup plus three solves: the GVF solves three components with one
matrix). The crossover sets ``TOL.direct_solver_max_unknowns``.

Usage: ``OPENBLAS_NUM_THREADS=1 python benchmarks/solvers.py [--repeat 3]`` (one BLAS thread:
threads fighting other processes on a shared machine make the timings meaningless).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lvstudio.engine.fem import P1Basis, condense, load_p1, stiffness
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.solvers import SPDSolver
from lvstudio.engine.templates import load_template
from lvstudio.engine.tolerances import TOL


def laplacian(mesh, boundary):
    basis = P1Basis.of(mesh)
    A = stiffness(basis)
    b = load_p1(basis, np.ones((mesh.n_points, 3)))
    A_II, b_I, _ = condense(A, b, boundary, np.zeros((len(boundary), 3)))
    return A_II, b_I


def timed(A, b, method, repeat):
    """Best-of-``repeat`` seconds of setup + 1 solve and setup + 3 solves."""
    one, three = [], []
    for _ in range(repeat):
        t = time.perf_counter()
        s = SPDSolver(A, method)
        s.solve(b[:, 0])
        one.append(time.perf_counter() - t)
        s.solve(b[:, 1:])
        three.append(time.perf_counter() - t)
    return min(one), min(three)


def problems():
    for n in (6, 8, 10, 12, 14, 16, 20, 24, 28):
        g = BoxGrid(np.zeros(3), 1.0 / n, (n, n, n))
        yield f"Kuhn {n}^3", g.mesh, np.flatnonzero(g.is_boundary_point)
    for name in ("ball-3.8k", "ball-27.6k"):
        m = load_template(name)
        yield name, m, m.boundary_vertices()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"TOL.direct_solver_max_unknowns = {TOL.direct_solver_max_unknowns}")
    head = f"{'mesh':<12} {'unknowns':>9} {'direct 1':>9} {'amg 1':>9} {'direct 3':>9} {'amg 3':>9}"
    print(head + "   (seconds: setup + 1 or 3 solves, best of repeats)")
    for label, mesh, boundary in problems():
        A, b = laplacian(mesh, boundary)
        d1, d3 = timed(A, b, "direct", args.repeat)
        a1, a3 = timed(A, b, "amg", args.repeat)
        win = "direct" if d3 < a3 else "amg"
        print(f"{label:<12} {A.shape[0]:>9} {d1:>9.4f} {a1:>9.4f} {d3:>9.4f} {a3:>9.4f}   {win}")


if __name__ == "__main__":
    main()
