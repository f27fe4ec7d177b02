"""Make the template unit balls shipped in ``assets/templates/``.

Each template is a gmsh mesh of the OCC unit sphere (Delaunay, with gmsh's and Netgen's
optimisers), refined once with :func:`lvstudio.engine.refine.refine_ball` (boundary midpoints
pushed onto the sphere, then our quality optimiser with the boundary sliding on it), renumbered
by reverse Cuthill–McKee, and saved with :func:`lvstudio.engine.templates.save_template`.
Refining a coarser gmsh ball gave clearly better cells than meshing at the final size
(``--compare`` prints the table). gmsh is a benchmark-only dependency: only this script
imports it. The output is deterministic (one thread, fixed seeds).

Usage::

    python scripts/make_templates.py            # writes assets/templates/*.npz
    python scripts/make_templates.py --compare  # the mesher options behind the choice
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "assets" / "templates"
sys.path.insert(0, str(ROOT))

from lvstudio.engine.optimize import smooth_quality  # noqa: E402
from lvstudio.engine.refine import refine_ball  # noqa: E402
from lvstudio.engine.templates import (  # noqa: E402
    TEMPLATE_FILES,
    clear_cache,
    load_template,
    save_template,
)
from lvstudio.engine.tetmesh import TetMesh  # noqa: E402

#: name -> (gmsh mesh size of the coarse ball, gmsh 2D algorithm); sizes chosen so that the
#: refined balls land on the thesis's 3,827 and 27,593 vertices (gmsh's counts jump with h).
RECIPES = {"ball-3.8k": (0.213, 5), "ball-27.6k": (0.0985, 6)}


def gmsh_ball(h, algorithm=6, algorithm3d=1, optimize=True, netgen=True) -> TetMesh:
    """A gmsh tetrahedral mesh of the unit ball with uniform size ``h``."""
    import gmsh

    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add("ball")
        gmsh.model.occ.addSphere(0.0, 0.0, 0.0, 1.0)
        gmsh.model.occ.synchronize()
        for key, value in [
            ("Mesh.MeshSizeMin", h),
            ("Mesh.MeshSizeMax", h),
            ("Mesh.MeshSizeFromCurvature", 0),
            ("Mesh.Algorithm", algorithm),
            ("Mesh.Algorithm3D", algorithm3d),
            ("Mesh.Optimize", int(optimize)),
            ("Mesh.OptimizeNetgen", int(netgen)),
            ("Mesh.RandomSeed", 1),
        ]:
            gmsh.option.setNumber(key, value)
        gmsh.model.mesh.generate(3)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        _, conn = gmsh.model.mesh.getElementsByType(4)
    finally:
        gmsh.finalize()
    index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(len(tags))
    tets = index[conn.astype(np.int64).reshape(-1, 4)]
    used, tets = np.unique(tets, return_inverse=True)
    points = xyz.reshape(-1, 3)[used]
    tets = tets.reshape(-1, 4)
    neg = TetMesh(points, tets).signed_volumes < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    return _on_sphere(TetMesh(points, tets))


def _on_sphere(mesh: TetMesh) -> TetMesh:
    points = mesh.points.copy()
    b = mesh.boundary_vertices()
    points[b] /= np.linalg.norm(points[b], axis=1, keepdims=True)
    return mesh.with_points(points)


def _onto_sphere(p: np.ndarray) -> np.ndarray:
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def optimised(mesh: TetMesh) -> TetMesh:
    """Our optimiser on a gmsh ball, boundary sliding on the sphere."""
    free = np.ones(mesh.n_points, dtype=bool)
    return smooth_quality(mesh, free, iterations=20, project=_onto_sphere)


def renumbered(mesh: TetMesh) -> TetMesh:
    """Vertices in reverse Cuthill–McKee order, cells sorted: local, compressible indices."""
    t = mesh.tets
    rows, cols = np.repeat(t, 4, axis=1).ravel(), np.tile(t, (1, 4)).ravel()
    A = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(mesh.n_points,) * 2).tocsr()
    perm = reverse_cuthill_mckee(A, symmetric_mode=True)
    new = np.zeros(mesh.n_points, dtype=np.int64)
    new[perm] = np.arange(mesh.n_points)
    tets = new[t]
    # Rotate each cell (an even permutation) so that its smallest index comes first.
    first = np.argmin(tets, axis=1)
    rot = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
    tets = np.take_along_axis(tets, rot[first], axis=1)
    tets = tets[np.lexsort(tets.T[::-1])]
    return TetMesh(mesh.points[perm], tets)


def make(name: str) -> TetMesh:
    h, algorithm = RECIPES[name]
    coarse = optimised(gmsh_ball(h, algorithm))
    return renumbered(refine_ball(coarse, iterations=20))


def stats(mesh: TetMesh) -> str:
    q = mesh.quality()
    r = np.linalg.norm(mesh.points[mesh.boundary_vertices()], axis=1)
    return (
        f"{mesh.n_points:>7} {mesh.n_tets:>8} {q.min():>7.4f} {q.mean():>7.4f} "
        f"{mesh.min_dihedral_degrees():>7.2f} {mesh.volume:>9.5f} {np.abs(r - 1).max():>8.1e}"
    )


HEADER = (
    f"{'vertices':>7} {'cells':>8} {'min mu':>7} {'mean mu':>7} {'min dih':>7} "
    f"{'volume':>9} {'|r-1|':>8}"
)


def compare() -> None:
    """Print the mesher options tried, at the 3.8k and 27.6k sizes."""
    variants = [
        ("gmsh Delaunay + Optimize", {"algorithm3d": 1, "netgen": False}),
        ("gmsh HXT + Optimize", {"algorithm3d": 10, "netgen": False}),
        ("gmsh Delaunay + Optimize + Netgen", {"algorithm3d": 1, "netgen": True}),
    ]
    print(f"{'variant':<52} {HEADER}")
    for size, h in (("3.8k", 0.0998), ("27.6k", 0.0487)):
        for label, kw in variants:
            t = time.perf_counter()
            m = gmsh_ball(h, **kw)
            label_t = f"{size} {label} ({time.perf_counter() - t:.1f} s)"
            print(f"{label_t:<52} {stats(m)}")
            if kw["netgen"]:
                print(f"{size + ' ... + ours (sliding boundary)':<52} {stats(optimised(m))}")
        name = f"ball-{size}"
        print(f"{size + ' refine_ball(coarse gmsh) (shipped)':<52} {stats(make(name))}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compare", action="store_true", help="print the options, write nothing")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    if args.compare:
        compare()
        return
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"{'template':<12} {HEADER} {'bytes':>9} {'load ms':>8}")
    for name in RECIPES:
        mesh = make(name)
        path = args.out / TEMPLATE_FILES[name]
        save_template(mesh, path)
        t = time.perf_counter()
        # Timed as the built-in template (assets/templates), else as a user's file.
        clear_cache()
        load_template(name if path.parent == DEFAULT_OUT else path)
        ms = 1e3 * (time.perf_counter() - t)
        print(f"{name:<12} {stats(mesh)} {path.stat().st_size:>9} {ms:>8.1f}")


if __name__ == "__main__":
    main()
