"""Make the template meshes shipped in ``assets/templates/``: the unit ball and prolate spheroids.

For each shape of :data:`lvstudio.engine.templates.SHAPES` (semi-axes ``(k, 1, 1) / k^(1/3)``):

- ``<shape>-3.8k``: a gmsh mesh of the OCC unit sphere, dilated to the spheroid (Delaunay, with
  gmsh's and Netgen's optimisers), boundary vertices put on the analytic spheroid, our quality
  optimiser with the boundary sliding on it, then refined once with
  :func:`lvstudio.engine.templates.refine_spheroid` and renumbered by reverse Cuthill–McKee.
  Refining a coarser gmsh mesh gave clearly better cells than meshing at the final size
  (``--compare`` prints the table).
- ``ball-27.6k``: ``ball-3.8k`` refined once more, *nested* in it: its numbering is
  :func:`lvstudio.engine.refine.refine_uniform`'s and its ``edge_parents`` are stored with it.
  This replaced the refinement of a separate coarse gmsh ball, with better cells
  (``--compare``).
- ``<spheroid>-27.6k`` (:data:`lvstudio.engine.templates.GRADED`): graded, made the same way
  from a gmsh mesh whose size is :data:`POLE_REFINEMENT` times finer near the surface round
  both poles (:func:`pole_graded`), refined twice; not nested in the uniform
  ``<spheroid>-3.8k``, and stored without ``edge_parents``. A graded 3.8k companion would be
  nested, but its fits of the phantom left facets turned against the target next to the
  aortic rim, which the uniform one does not.

Saved with :func:`lvstudio.engine.templates.save_template`. gmsh is a benchmark-only dependency:
only this script imports it. The output is deterministic (one thread, fixed seeds).

Usage::

    python scripts/make_templates.py            # writes assets/templates/*.npz
    python scripts/make_templates.py ball       # only some shapes
    python scripts/make_templates.py --compare  # the mesher options behind the choice
    python scripts/make_templates.py --stretch  # placement stretch: ball vs spheroids
    python scripts/make_templates.py --facts    # the shipped meshes again, with their facts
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
    GRADED,
    SHAPES,
    TEMPLATE_FILES,
    clear_cache,
    load_template,
    refine_spheroid,
    save_template,
    semi_axes,
    spheroid_projector,
)
from lvstudio.engine.tetmesh import TetMesh  # noqa: E402

#: shape -> (gmsh mesh size of the coarse mesh, gmsh 2D algorithm); chosen among h = 0.205 to
#: 0.225 and algorithms 5 (Delaunay) / 6 (Frontal-Delaunay) for the best minimum quality of the
#: 3.8k template with ~3.8k-4k vertices (gmsh's counts jump with h; algorithm 6 fails on the
#: k = 3 surface). The graded meshes of that class that the spheroids' 27.6k templates refine
#: have 4.5k-5k.
RECIPES = {
    "ball": (0.213, 5),
    "prolate1.5": (0.213, 5),
    "prolate2": (0.213, 6),
    "prolate2.5": (0.213, 5),
    "prolate3": (0.213, 5),
}
#: Optimisation sweeps for the shipped templates (the optimiser stops earlier once converged).
ITERATIONS = 20
#: The prolate 27.6k templates are graded: near their surface, in a cap round each end of the
#: long axis (where the placement puts the base and the apex), the gmsh size is this many times
#: finer. Fitted one by one on the uniform 27.6k spheroids, 22 of the phantom's 34 frames met
#: every floor; the others missed where a feature is finer than the boundary's edges (2.5 % of
#: L): the ridge between the aortic and mitral rims (about 2 % of L in radius) and pointed
#: apices. With this grading 31 do, and every frame's largest gap is below 0.9 % of L; the
#: misses are poor cells at that ridge, 3 % of L from the aortic rim. (Other caps, 1.4 and
#: 1.45 times finer, tried with a graded 3.8k companion: 30-33 of the 34.)
POLE_REFINEMENT = 1.3
#: The caps: fully refined within this distance of each pole along the long axis, then back
#: to the uniform size over :data:`POLE_RAMP` (template units, the length scale L is 2), so
#: that the orifices, placed at the base pole, and the apex lie well inside.
POLE_DEPTH = 0.8
POLE_RAMP = 0.4
#: ... and within this depth below the surface, which is what the fit resolves (a graded
#: volume would add cells that only the flow solver sees).
SKIN = 0.25


def _smoothstep(t: float) -> float:
    t = min(max(t, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def pole_graded(axes, h):
    """gmsh's size callback for the ellipsoid ``axes (3,)`` (long axis along x): ``h``, made
    :data:`POLE_REFINEMENT` times finer in the skin of the caps round both poles."""
    a = np.asarray(axes, dtype=np.float64)

    def size(dim, tag, x, y, z, lc):
        cap = _smoothstep((abs(x) - (a[0] - POLE_DEPTH - POLE_RAMP)) / POLE_RAMP)
        r = np.sqrt(((np.array([x, y, z]) / a) ** 2).sum())  # 1 on the surface
        skin = _smoothstep(1.0 - (1.0 - r) * a[1] / SKIN)
        return h * (1.0 - (1.0 - 1.0 / POLE_REFINEMENT) * cap * skin)

    return size


def gmsh_spheroid(
    axes, h, algorithm=6, algorithm3d=1, optimize=True, netgen=True, graded=False
) -> TetMesh:
    """A gmsh tetrahedral mesh of the centred ellipsoid ``axes (3,)`` with size ``h`` (uniform,
    or :func:`pole_graded` if ``graded``), its boundary vertices on the analytic ellipsoid."""
    import gmsh

    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add("spheroid")
        tag = gmsh.model.occ.addSphere(0.0, 0.0, 0.0, 1.0)
        if not np.all(np.asarray(axes) == 1.0):
            gmsh.model.occ.dilate([(3, tag)], 0.0, 0.0, 0.0, *axes)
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
        if graded:
            # The lower bound a shade under the finest size, so that gmsh never clips it; and
            # no sizes spread from the boundary curves: the sphere's seam runs through both
            # poles, and from it the poles' size spread over the whole surface.
            gmsh.option.setNumber("Mesh.MeshSizeMin", h / POLE_REFINEMENT * 0.999)
            gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
            gmsh.model.mesh.setSizeCallback(pole_graded(axes, h))
        gmsh.model.mesh.generate(3)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        _, conn = gmsh.model.mesh.getElementsByType(4)
    finally:
        gmsh.finalize()
    if not len(conn):
        raise RuntimeError(f"gmsh made no tetrahedra for axes {axes}, h={h}, 2D algo {algorithm}")
    index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(len(tags))
    tets = index[conn.astype(np.int64).reshape(-1, 4)]
    used, tets = np.unique(tets, return_inverse=True)
    points = xyz.reshape(-1, 3)[used]
    tets = tets.reshape(-1, 4)
    neg = TetMesh(points, tets).signed_volumes < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    mesh = TetMesh(points, tets)
    b = mesh.boundary_vertices()
    points[b] = spheroid_projector(axes)(points[b])
    return mesh.with_points(points)


def optimised(mesh: TetMesh, axes) -> TetMesh:
    """Our optimiser on a gmsh mesh, boundary sliding on the ellipsoid."""
    free = np.ones(mesh.n_points, dtype=bool)
    return smooth_quality(mesh, free, iterations=ITERATIONS, project=spheroid_projector(axes))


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


def make_coarse(shape: str, graded: bool = False) -> TetMesh:
    """The 3.8k-class template of ``shape``, or (``graded``) the graded mesh of that class
    that the graded 27.6k template refines."""
    h, algorithm = RECIPES[shape]
    axes = semi_axes(shape)
    mesh = optimised(gmsh_spheroid(axes, h, algorithm, graded=graded), axes)
    return renumbered(refine_spheroid(mesh, axes, iterations=ITERATIONS).mesh)


def make_fine(shape: str, coarse: TetMesh):
    """The 27.6k-class template of ``shape``: the refinement of a 3.8k-class ``coarse``."""
    return refine_spheroid(coarse, semi_axes(shape), iterations=ITERATIONS)


def stats(mesh: TetMesh, axes=(1.0, 1.0, 1.0)) -> str:
    q = mesh.quality()
    p = mesh.points[mesh.boundary_vertices()] / np.asarray(axes)
    r = np.sqrt(np.einsum("ij,ij->i", p, p))
    return (
        f"{mesh.n_points:>7} {mesh.n_tets:>8} {q.min():>7.4f} {q.mean():>7.4f} "
        f"{mesh.min_dihedral_degrees():>7.2f} {mesh.volume:>9.5f} {np.abs(r - 1).max():>8.1e}"
    )


HEADER = (
    f"{'vertices':>7} {'cells':>8} {'min mu':>7} {'mean mu':>7} {'min dih':>7} "
    f"{'volume':>9} {'|r-1|':>8}"
)


def compare() -> None:
    """Print the mesher options tried for the ball, at the 3.8k and 27.6k sizes, and the
    27.6k ball before (refined from its own coarse gmsh ball) and after (nested) the change."""
    ball = (1.0, 1.0, 1.0)
    variants = [
        ("gmsh Delaunay + Optimize", {"algorithm3d": 1, "netgen": False}),
        ("gmsh HXT + Optimize", {"algorithm3d": 10, "netgen": False}),
        ("gmsh Delaunay + Optimize + Netgen", {"algorithm3d": 1, "netgen": True}),
    ]
    print(f"{'variant':<52} {HEADER}")
    for size, h in (("3.8k", 0.0998), ("27.6k", 0.0487)):
        for label, kw in variants:
            t = time.perf_counter()
            m = gmsh_spheroid(ball, h, **kw)
            label_t = f"{size} {label} ({time.perf_counter() - t:.1f} s)"
            print(f"{label_t:<52} {stats(m)}")
            if kw["netgen"]:
                print(f"{size + ' ... + ours (sliding boundary)':<52} {stats(optimised(m, ball))}")
    coarse = make_coarse("ball")
    print(f"{'3.8k refine(gmsh h=0.213) (shipped)':<52} {stats(coarse)}")
    old = refine_ball(optimised(gmsh_spheroid(ball, 0.0985, 6), ball), iterations=ITERATIONS)
    print(f"{'27.6k refine(gmsh h=0.0985) (before)':<52} {stats(old)}")
    nested = make_fine("ball", coarse).mesh
    print(f"{'27.6k refine(ball-3.8k) (shipped, nested)':<52} {stats(nested)}")
    old200 = refine_ball(old)
    print(f"{'200k refine(27.6k before) (before)':<52} {stats(old200)}")
    print(f"{'200k refine(27.6k nested) (now)':<52} {stats(load_template('ball-200k'))}")


def stretch() -> None:
    """Mean and minimum quality of each 27.6k template placed by an affine map on spheroids of
    aspect ratio r (what the inertia placement does before the fit moves any vertex)."""
    names = [f"{s}-27.6k" for s in SHAPES]
    print(f"{'aspect':>6} " + " ".join(f"{n:>22}" for n in names))
    for r in (1.0, 1.1, 1.2, 1.25, 1.3, 1.4, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75, 3.0, 3.5):
        cells = []
        for name in names:
            m = load_template(name)
            scale = semi_axes("ball") * np.array([r, 1.0, 1.0]) / np.cbrt(r)
            q = m.with_points(m.points * scale / semi_axes(name.rsplit("-", 1)[0])).quality()
            cells.append(f"{q.mean():.4f} / {q.min():.4f}")
        print(f"{r:>6.2f} " + " ".join(f"{c:>22}" for c in cells))


def refresh_facts(shapes, out: Path) -> None:
    """Save the templates of ``shapes`` in ``out`` again, their meshes (and ``edge_parents``)
    as they are, with the :func:`lvstudio.engine.templates.template_facts` of this version."""
    for shape in shapes:
        coarse = None
        for size in ("3.8k", "27.6k"):
            path = out / TEMPLATE_FILES[f"{shape}-{size}"]
            with np.load(path) as data:
                mesh = TetMesh(data["points"], data["tets"])
                edge_parents = data["edge_parents"] if "edge_parents" in data.files else None
            companion = coarse if shape in GRADED and size == "27.6k" else None
            save_template(mesh, path, edge_parents=edge_parents, companion=companion)
            print(f"{path.name}: {path.stat().st_size} bytes", flush=True)
            coarse = mesh


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shapes", nargs="*", help=f"some of {', '.join(SHAPES)} (default: all)")
    parser.add_argument("--compare", action="store_true", help="print the options, write nothing")
    parser.add_argument("--stretch", action="store_true", help="print placement stretch losses")
    parser.add_argument(
        "--facts", action="store_true", help="save the templates in --out again with their facts"
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    unknown = sorted(set(args.shapes) - set(SHAPES))
    if unknown:
        parser.error(f"unknown shape(s) {', '.join(unknown)} (known: {', '.join(SHAPES)})")
    if args.compare:
        compare()
        return
    if args.stretch:
        stretch()
        return
    if args.facts:
        refresh_facts(args.shapes or SHAPES, args.out)
        return
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"{'template':<17} {HEADER} {'bytes':>9} {'load ms':>8} {'make s':>7}")
    for shape in args.shapes or SHAPES:
        t = time.perf_counter()
        coarse = make_coarse(shape)
        made = [(coarse, None, time.perf_counter() - t)]
        t = time.perf_counter()
        if shape in GRADED:  # refined from a graded mesh, not from the shipped 3.8k one
            fine, edge_parents = make_fine(shape, make_coarse(shape, graded=True)).mesh, None
        else:
            ref = make_fine(shape, coarse)
            fine, edge_parents = ref.mesh, ref.edge_parents
        made.append((fine, edge_parents, time.perf_counter() - t))
        for (mesh, edge_parents, seconds), size in zip(made, ("3.8k", "27.6k"), strict=True):
            name = f"{shape}-{size}"
            path = args.out / TEMPLATE_FILES[name]
            companion = coarse if shape in GRADED and size == "27.6k" else None
            save_template(mesh, path, edge_parents=edge_parents, companion=companion)
            t = time.perf_counter()
            # Timed as the built-in template (assets/templates), else as a user's file.
            clear_cache()
            load_template(name if path.parent == DEFAULT_OUT else path)
            ms = 1e3 * (time.perf_counter() - t)
            print(
                f"{name:<17} {stats(mesh, semi_axes(shape))} {path.stat().st_size:>9} "
                f"{ms:>8.1f} {seconds:>7.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
