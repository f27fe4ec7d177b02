"""The peer meshers of the benchmarks (gmsh, TetGen), each run as a process of its own, and the
driver-side helpers that time those processes and measure their meshes.

Peer side -- a command line, so that a peer is timed as a whole process (interpreter start-up,
imports, reading, meshing and writing the ``.vtu`` with meshio), just as ``lvstudio`` is::

    python benchmarks/peers.py gmsh --algo delaunay|hxt --size H [--semi-axes A,B,C] -o OUT.vtu
    python benchmarks/peers.py tetgen SURFACE.vtu --switches pq1.2/10a0.001 -o OUT.vtu

``gmsh`` meshes the OCC unit sphere dilated to the semi-axes with mesh size ``H`` (gmsh's
default 3D algorithm, Delaunay, or HXT); ``tetgen`` tetrahedralises a closed triangle surface
(read with meshio) with the given TetGen switches. Both print one JSON line,
``{"n_points": ..., "n_tets": ...}``. gmsh and tetgen are imported only here, and only in the
peer process: they are benchmark-only dependencies (pyproject's ``bench`` extra).

Driver side (:mod:`benchmarks.ellipsoid`, :mod:`benchmarks.feature_fit`): :func:`run_timed`
times a command from start to exit, :func:`tune` adjusts a peer's size parameter until its
vertex count is within a tolerance of a target, :func:`read_tets` and :func:`mesh_figures`
read any tool's mesh and compute the same figures with LV Studio's own functions.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]
GMSH_ALGORITHMS = {"delaunay": 1, "hxt": 10}
#: TetGen: PLC, radius-edge ratio <= 1.2 and dihedral >= 10 deg; "Q" (quiet) and the volume
#: bound "a<vol>" are appended.
TETGEN_QUALITY = "pq1.2/10"
#: Thread settings a benchmark can run every process with: one thread in each numerical
#: library (the variables LV Studio's one-thread workers set), or the machine's defaults.
THREADS = ("1", "default")


# --- peer side ------------------------------------------------------------------------------


def gmsh_ellipsoid(algo: str, size: float, semi_axes: tuple[float, float, float], out: Path):
    """Mesh the unit sphere dilated to ``semi_axes`` with gmsh at uniform mesh size ``size``;
    write ``out`` (.vtu) and return ``(n_points, n_tets)``."""
    import gmsh
    import meshio
    import numpy as np

    gmsh.initialize(interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        # gmsh's own default is one thread; "0" lets it use the OpenMP default instead.
        threads = 1 if os.environ.get("OMP_NUM_THREADS") == "1" else 0
        gmsh.option.setNumber("General.NumThreads", threads)
        gmsh.model.add("ellipsoid")
        ball = gmsh.model.occ.addSphere(0, 0, 0, 1)
        gmsh.model.occ.dilate([(3, ball)], 0, 0, 0, *semi_axes)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMin", size)
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.Algorithm3D", GMSH_ALGORITHMS[algo])
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        _, nodes = gmsh.model.mesh.getElementsByType(4)
    finally:
        gmsh.finalize()
    index = np.zeros(int(tags.max()) + 1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(len(tags))
    tets = index[nodes.astype(np.int64)].reshape(-1, 4)
    points = coords.reshape(-1, 3)
    meshio.write(out, meshio.Mesh(points, [("tetra", tets)]))
    return len(points), len(tets)


def tetgen_surface(surface: Path, switches: str, out: Path):
    """Tetrahedralise the closed triangle surface in ``surface`` with TetGen ``switches``;
    write ``out`` (.vtu) and return ``(n_points, n_tets)``."""
    import meshio
    import numpy as np
    import tetgen

    src = meshio.read(surface)
    faces = np.concatenate([c.data for c in src.cells if c.type == "triangle"])
    points, tets, *_ = tetgen.TetGen(src.points, faces).tetrahedralize(switches=switches)
    meshio.write(out, meshio.Mesh(points, [("tetra", tets)]))
    return len(points), len(tets)


def peer_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="tool", required=True)
    g = sub.add_parser("gmsh", help="mesh the dilated OCC sphere")
    g.add_argument("--algo", choices=GMSH_ALGORITHMS, default="delaunay")
    g.add_argument("--size", type=float, required=True, help="uniform mesh size")
    g.add_argument("--semi-axes", default="0.7,0.8,0.6", help="a,b,c (default 0.7,0.8,0.6)")
    g.add_argument("-o", "--output", type=Path, required=True)
    t = sub.add_parser("tetgen", help="tetrahedralise a closed triangle surface")
    t.add_argument("surface", type=Path, help="closed triangle surface (any meshio format)")
    t.add_argument("--switches", required=True, help="TetGen switches, e.g. pq1.2/10a0.001")
    t.add_argument("-o", "--output", type=Path, required=True)
    sub.add_parser("warm", help="import the peers and exit (fills the disk cache)")
    args = p.parse_args(argv)
    if args.tool == "warm":
        import gmsh  # noqa: F401
        import meshio  # noqa: F401
        import tetgen  # noqa: F401

        return 0
    if args.tool == "gmsh":
        axes = tuple(float(v) for v in args.semi_axes.split(","))
        n, m = gmsh_ellipsoid(args.algo, args.size, axes, args.output)
    else:
        n, m = tetgen_surface(args.surface, args.switches, args.output)
    print(json.dumps({"n_points": n, "n_tets": m}))
    return 0


# --- driver side ----------------------------------------------------------------------------


@dataclass
class Run:
    """One timed process: its wall time (s, start to exit), stdout and exit code."""

    seconds: float
    stdout: str
    returncode: int

    def json_line(self) -> dict:
        """The last stdout line as JSON (what a peer prints)."""
        return json.loads(self.stdout.strip().splitlines()[-1])


def process_env(threads: str) -> dict[str, str]:
    """The environment every timed process runs with (see :data:`THREADS`)."""
    # Imported here, not at the top: the timed peer processes run this file too.
    from lvstudio.workers.process import THREAD_VARS

    return os.environ | (dict.fromkeys(THREAD_VARS, "1") if threads == "1" else {})


def run_timed(cmd: list[str], env: dict[str, str], ok=(0,)) -> Run:
    """Run ``cmd`` from the repository root and time it from start to exit (wall clock).

    Raises ``RuntimeError`` with the command's stderr if its exit code is not in ``ok``.
    """
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - t0
    if proc.returncode not in ok:
        raise RuntimeError(
            f"{' '.join(map(str, cmd))} exited with {proc.returncode}:\n{proc.stderr[-3000:]}"
        )
    return Run(seconds, proc.stdout, proc.returncode)


def best_of(repeat: int, cmd: list[str], env: dict[str, str], first: Run | None = None, ok=(0,)):
    """The fastest of ``repeat`` runs of ``cmd`` (``first``, if given, counts as one)."""
    return best_of_interleaved(repeat, [cmd], env, [first], ok)[0]


def best_of_interleaved(
    repeat: int, cmds: list[list[str]], env: dict[str, str], firsts: list[Run | None], ok=(0,)
):
    """The fastest of ``repeat`` runs of each of ``cmds`` (``firsts[i]``, if given, counts as
    one of ``cmds[i]``'s), run in turn, one of each per round: so every tool's runs sample the
    same stretches of a machine whose speed drifts by tens of percent within minutes."""
    runs = [[] if first is None else [first] for first in firsts]
    while any(len(r) < repeat for r in runs):
        for cmd, r in zip(cmds, runs, strict=True):
            if len(r) < repeat:
                r.append(run_timed(cmd, env, ok))
    return [min(r, key=lambda run: run.seconds) for r in runs]


def peer_cmd(*args: str) -> list[str]:
    """The command line of a peer process."""
    return [sys.executable, str(HERE), *map(str, args)]


def tune(make_cmd, param: float, target_n: int, slope: float, env, tol: float, max_runs: int = 6):
    """Adjust a peer's size parameter until its vertex count is within ``tol`` of ``target_n``.

    ``make_cmd(param)`` is the peer's command line; ``slope`` the first guess of
    ``d log n / d log param`` (-3 for a mesh size, about -1 for a volume bound), refined by
    secant steps on ``log n``. Every run is a whole timed process; the accepted one is returned
    as ``(param, run, n_points)`` so it counts as a measurement.
    """
    history: list[tuple[float, int]] = []
    for _ in range(max_runs):
        run = run_timed(make_cmd(param), env)
        n = run.json_line()["n_points"]
        history.append((param, n))
        if abs(n - target_n) <= tol * target_n:
            return param, run, n
        if len(history) >= 2:
            (p0, n0), (p1, n1) = history[-2:]
            if n0 != n1 and p0 != p1:
                slope = math.log(n1 / n0) / math.log(p1 / p0)
        param *= math.exp(math.log(target_n / n) / slope)
    tried = ", ".join(f"{p:.4g} -> {n}" for p, n in history)
    raise RuntimeError(f"no parameter within {tol:.0%} of {target_n} vertices: {tried}")


def read_tets(path: str | os.PathLike):
    """The tetrahedra of a mesh file as a :class:`~lvstudio.engine.tetmesh.TetMesh`: unused
    vertices dropped and, if most cells are negatively oriented (a writer's convention, not an
    inversion), every cell reoriented."""
    import meshio
    import numpy as np

    from lvstudio.engine.tetmesh import TetMesh, signed_volumes

    m = meshio.read(path)
    tets = np.concatenate([c.data for c in m.cells if c.type == "tetra"]).astype(np.int64)
    used, inverse = np.unique(tets, return_inverse=True)
    points, tets = np.asarray(m.points[used], dtype=np.float64), inverse.reshape(-1, 4)
    if (signed_volumes(points, tets) < 0).sum() > len(tets) / 2:
        tets = tets[:, [0, 2, 1, 3]]
    return TetMesh(points, tets)


def mesh_figures(mesh) -> dict:
    """Size and quality of ``mesh`` with LV Studio's functions: vertex, cell and boundary-vertex
    counts, min/mean mean-ratio, min dihedral (degrees), inverted or degenerate cells, volume."""
    import numpy as np

    from lvstudio.engine.tetmesh import dihedral_angles, mean_ratio

    q = mean_ratio(mesh.points, mesh.tets)
    return {
        "n_points": mesh.n_points,
        "n_tets": mesh.n_tets,
        "n_boundary": len(mesh.boundary_vertices()),
        "min_quality": float(q.min()),
        "mean_quality": float(q.mean()),
        "min_dihedral_deg": float(np.degrees(dihedral_angles(mesh.points, mesh.tets).min())),
        "inverted": int((q <= 0).sum()),
        "volume": mesh.volume,
    }


def write_surface_vtu(points, faces, path: Path) -> Path:
    """A closed triangle surface as ``.vtu`` (float64, exact), the input TetGen's process
    reads."""
    import meshio

    meshio.write(path, meshio.Mesh(points, [("triangle", faces)]))
    return path


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as text."""
    return ", ".join(f"{v:.2f}" for v in os.getloadavg())


def run_header(threads: str, load_at_start: str) -> str:
    """The run's conditions: the machine is shared with other jobs, so the load average at the
    start and at the end goes above every table."""
    blas = "one thread per numerical library" if threads == "1" else "default threads"
    return (
        f"{os.cpu_count()} cores shared with other jobs; load average at start {load_at_start},"
        f" at end {load_average()}; every process run with {blas}"
    )


def warm_imports(env: dict[str, str]) -> None:
    """One untimed process per tool that only imports it, so that no timed process pays for
    reading the libraries from a cold disk cache."""
    run_timed([sys.executable, "-c", "import lvstudio.api, lvstudio.cli.validate"], env)
    run_timed(peer_cmd("warm"), env)


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """A markdown table with right-aligned columns padded to their widest cell."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    sep = "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|"
    return "\n".join([line(headers), sep, *(line(r) for r in rows)])


#: Columns of a results table: header, record key, format spec, scale (None: text as it is).
Column = tuple[str, str, str, float | None]
MESH_COLUMNS: list[Column] = [
    ("time (s)", "seconds", ".2f", 1),
    ("vertices", "n_points", "d", 1),
    ("cells", "n_tets", "d", 1),
    ("min q", "min_quality", ".4f", 1),
    ("mean q", "mean_quality", ".4f", 1),
    ("min dihedral", "min_dihedral_deg", ".2f", 1),
    ("inverted", "inverted", "d", 1),
]


def results_table(labels: list[str], columns: list[Column], rows) -> str:
    """A markdown table of ``rows``, each ``(label cells, record)``: the label columns, then
    one column per ``columns`` entry formatted from the record."""

    def cell(record: dict, key: str, spec: str, scale: float | None) -> str:
        value = record[key]
        return str(value) if scale is None else format(value if scale == 1 else value * scale, spec)

    body = [[*lab, *(cell(rec, *c[1:]) for c in columns)] for lab, rec in rows]
    return markdown_table([*labels, *(c[0] for c in columns)], body)


def add_common_args(p: argparse.ArgumentParser) -> None:
    """The options both benchmarks share."""
    p.add_argument("--repeat", type=int, default=1, help="best of N runs per tool (default 1)")
    p.add_argument(
        "--threads",
        choices=THREADS,
        default="1",
        help="BLAS/OpenMP/libigl threads of every process: 1 (default) or the machine's default",
    )
    p.add_argument("--tol", type=float, default=0.05, help="vertex-count tolerance of the peers")
    p.add_argument(
        "--tetgen-quality",
        default=TETGEN_QUALITY,
        help=f"TetGen switches before the volume bound (default {TETGEN_QUALITY})",
    )
    p.add_argument("--json", type=Path, help="write the results as JSON")
    p.add_argument("--keep", type=Path, help="keep every mesh in this folder")


def tetgen_tuning(
    surface: Path, n_surface: int, volume: float, target_n: int, out: Path, env, args
):
    """TetGen on ``surface`` (``n_surface`` vertices enclosing ``volume``) with the volume bound
    tuned to ``target_n`` vertices: ``(command line, its accepted run, switches)``."""

    def switches(a: float) -> str:
        return f"{args.tetgen_quality}Qa{a:.4g}"

    def cmd(a: float) -> list[str]:
        return peer_cmd("tetgen", surface, "--switches", switches(a), "-o", out)

    # About one vertex per bound's volume inside; the surface's vertices are there already.
    interior = max(target_n - n_surface, target_n // 10)
    a, first, _ = tune(cmd, volume / interior, target_n, -0.8, env, args.tol)
    return cmd(a), first, switches(a)


def tetgen_tuned(surface: Path, n_surface: int, volume: float, target_n: int, out: Path, env, args):
    """:func:`tetgen_tuning`, then the best of ``args.repeat`` runs: ``(run, switches)``."""
    cmd, first, switches = tetgen_tuning(surface, n_surface, volume, target_n, out, env, args)
    return best_of(args.repeat, cmd, env, first), switches


def emit(lines: list[str], results: dict, json_path: Path | None) -> None:
    """Print ``lines`` and, if ``json_path`` is given, write the first two (the title and the
    run's conditions) with every figure of ``results`` there as JSON."""
    print("\n".join(lines))
    if json_path is not None:
        doc = {"header": lines[:2], "results": results}
        json_path.write_text(json.dumps(doc, indent=2), encoding="utf-8")


if __name__ == "__main__":
    sys.exit(peer_main())
