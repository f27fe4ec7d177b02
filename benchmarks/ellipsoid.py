"""The thesis's validation case (unit ball -> ellipsoid 0.7, 0.8, 0.6; volume 1.4074) next to
gmsh and TetGen meshing the same ellipsoid at about the same vertex count, in the same run.

    python benchmarks/ellipsoid.py [--sizes 3.8k,27.6k,200k] [--repeat N] [--quick]
                                   [--threads 1|default] [--tol 0.05] [--json PATH]

For each LV Studio template size, four whole processes are timed from start to exit (start-up,
reading and writing included), best of ``--repeat``:

- LV Studio: ``python -m lvstudio validate ellipsoid --template T -q -o DIR``;
- gmsh, default 3D algorithm (Delaunay) and HXT: the OCC unit sphere dilated to the semi-axes,
  uniform mesh size tuned until the vertex count is within ``--tol`` of LV Studio's;
- TetGen: a geodesic (frequency-k icosahedral) sphere scaled to the semi-axes, with about as
  many vertices as LV Studio's template has on its boundary, tetrahedralised with quality and
  volume switches (printed), the volume bound tuned the same way.

Each writes its mesh as ``.vtu``. Afterwards, outside the timed processes, every mesh is read
and measured with LV Studio's functions: mean-ratio quality (min, mean), min dihedral, inverted
cells, the boundary vertices' largest distance to the *analytic* ellipsoid relative to
``L = (6 V / pi)^(1/3) = 1.3902`` and the volume error against 1.4074. Prints one markdown
table (and writes it as JSON with ``--json``), LV Studio's time over each gmsh algorithm's,
and every tool's cost growth exponent ``log(t_200k / t_27.6k) / log(n_200k / n_27.6k)``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

import peers

from lvstudio.engine.templates import load_template
from lvstudio.engine.tetmesh import boundary_facets
from lvstudio.engine.validation import (
    SEMI_AXES,
    VOLUME,
    distance_to_ellipsoid,
    icosphere,
)

SIZES = ("3.8k", "27.6k", "200k")
L = (6 * VOLUME / math.pi) ** (1 / 3)
TOOLS = ("LV Studio", "gmsh Delaunay", "gmsh HXT", "TetGen")


def geodesic_sphere(freq: int) -> tuple[np.ndarray, np.ndarray]:
    """The unit icosahedron's faces each cut into ``freq^2`` triangles, projected on the unit
    sphere: ``(points (10 freq^2 + 2, 3) float64, faces (20 freq^2, 3) int64)``, outward.

    A lattice point is identified by its integer weights on the icosahedron's 12 vertices, so
    the points shared by neighbouring faces merge exactly.
    """
    v, f = icosphere(0)
    i, j = (a.ravel() for a in np.meshgrid(np.arange(freq + 1), np.arange(freq + 1), indexing="ij"))
    keep = i + j <= freq
    i, j = i[keep], j[keep]
    local = np.full((freq + 1, freq + 1), -1)
    local[i, j] = np.arange(len(i))
    weights = np.zeros((len(f), len(i), 12), dtype=np.int64)
    rows, cols = np.arange(len(f))[:, None], np.arange(len(i))[None, :]
    for corner, w in enumerate((freq - i - j, i, j)):
        weights[rows, cols, f[:, corner][:, None]] = w
    keys, inverse = np.unique(weights.reshape(-1, 12), axis=0, return_inverse=True)
    points = keys @ v / freq
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    iu, ju = i[i + j < freq], j[i + j < freq]
    idn, jdn = i[i + j < freq - 1], j[i + j < freq - 1]
    # "Up" triangles (i, j), (i+1, j), (i, j+1) and "down" ones keep the face's orientation.
    tri = np.concatenate(
        [
            np.stack([local[iu, ju], local[iu + 1, ju], local[iu, ju + 1]], axis=1),
            np.stack([local[idn + 1, jdn], local[idn + 1, jdn + 1], local[idn, jdn + 1]], axis=1),
        ]
    )
    faces = inverse.ravel().reshape(len(f), len(i))[np.arange(len(f))[:, None, None], tri[None]]
    return points, faces.reshape(-1, 3)


def warm_templates(sizes: list[str]) -> dict[str, dict]:
    """Load every template once in this process, before any timing: the 200k one is built on
    first use and cached in ``~/.cache/lvstudio`` (tens of seconds), which no timed process
    should pay for. Returns size -> vertex and boundary-vertex counts."""
    out = {}
    for size in sizes:
        mesh = load_template(size)
        out[size] = {"n_points": mesh.n_points, "n_boundary": len(mesh.boundary_vertices())}
    return out


def lvstudio_row(size: str, work: Path, env, repeat: int) -> dict:
    """LV Studio's validate command as a timed process; its mesh measured afterwards."""
    out = work / f"lvstudio-{size}"
    cmd = [sys.executable, "-m", "lvstudio", "validate", "ellipsoid", "--template", size]
    cmd += ["-q", "-o", str(out)]
    # Exit code 1 means "inverted cells left": the mesh is written and measured all the same.
    run = peers.best_of(repeat, cmd, env, ok=(0, 1))
    report = json.loads((out / "ellipsoid.json").read_text(encoding="utf-8"))
    setting = f"template {report['parameters']['template']}"
    row = measure(out / "ellipsoid.vtu", run.seconds, setting)
    row["report"] = {k: report[k] for k in ("stages_s", "flow", "analytic", "quality")}
    return row


def gmsh_row(algo: str, target_n: int, work: Path, env, repeat: int, tol: float) -> dict:
    """gmsh (``algo``) on the dilated sphere, mesh size tuned to ``target_n`` vertices."""
    out = work / f"gmsh-{algo}-{target_n}.vtu"

    def cmd(h):
        return peers.peer_cmd("gmsh", "--algo", algo, "--size", f"{h:.6g}", "-o", out)

    h0 = (0.9 * VOLUME / target_n) ** (1 / 3)  # ~0.65 h^3 of volume per vertex, plus surface
    h, first, _ = peers.tune(cmd, h0, target_n, -3.0, env, tol)
    run = peers.best_of(repeat, cmd(h), env, first)
    return measure(out, run.seconds, f"mesh size {h:.4g}")


def tetgen_row(n_boundary: int, target_n: int, work: Path, env, args) -> dict:
    """TetGen on a geodesic ellipsoid with about ``n_boundary`` vertices, volume bound tuned to
    ``target_n`` vertices."""
    freq = max(1, round(math.sqrt((n_boundary - 2) / 10)))
    points, faces = geodesic_sphere(freq)
    surface = peers.write_surface_vtu(points * SEMI_AXES, faces, work / f"surface-{freq}.vtu")
    out = work / f"tetgen-{target_n}.vtu"
    run, switches = peers.tetgen_tuned(surface, len(points), VOLUME, target_n, out, env, args)
    return measure(out, run.seconds, f"-{switches}, surface {len(points)} vertices")


def measure(path: Path, seconds: float, setting: str) -> dict:
    """The figures of one mesh file, computed with LV Studio's functions."""
    mesh = peers.read_tets(path)
    row = peers.mesh_figures(mesh)
    bv = np.unique(boundary_facets(mesh.tets))
    row["boundary_max_rel"] = float(distance_to_ellipsoid(mesh.points[bv]).max() / L)
    row["volume_rel_error"] = (row["volume"] - VOLUME) / VOLUME
    return {"seconds": seconds, "setting": setting, **row}


def size_rows(size: str, counts: dict, work: Path, args, env) -> dict[str, dict]:
    """The four tools' rows for one template size."""
    rows = {"LV Studio": lvstudio_row(size, work, env, args.repeat)}
    n = rows["LV Studio"]["n_points"]
    for algo, name in (("delaunay", "gmsh Delaunay"), ("hxt", "gmsh HXT")):
        rows[name] = gmsh_row(algo, n, work, env, args.repeat, args.tol)
    nb = counts["n_boundary"]
    rows["TetGen"] = tetgen_row(nb, n, work, env, args)
    return rows


COLUMNS = [
    *peers.MESH_COLUMNS[:3],
    ("boundary v.", "n_boundary", "d", 1),
    *peers.MESH_COLUMNS[3:],
    ("bnd max dist (L)", "boundary_max_rel", ".2e", 1),
    ("volume err (%)", "volume_rel_error", "+.3f", 100),
    ("setting", "setting", "", None),
]


def format_table(results: dict[str, dict[str, dict]]) -> str:
    rows = [([s, t], r) for s, by_tool in results.items() for t, r in by_tool.items()]
    return peers.results_table(["size", "tool"], COLUMNS, rows)


def ratios(results: dict[str, dict[str, dict]]) -> list[str]:
    """LV Studio's time over each gmsh algorithm's, per size."""
    lines = []
    for size, r in results.items():
        t = r["LV Studio"]["seconds"]
        parts = [f"{t / r[g]['seconds']:.1f}x {g}" for g in ("gmsh Delaunay", "gmsh HXT")]
        lines.append(f"{size}: LV Studio's time = " + ", ".join(parts) + " (issue 3: <= 3x)")
    return lines


def growth(results: dict[str, dict[str, dict]], lo="27.6k", hi="200k") -> list[str]:
    """Every tool's cost growth exponent from ``lo`` to ``hi`` (both must have been run)."""
    if lo not in results or hi not in results:
        return []
    lines = []
    for tool in TOOLS:
        a, b = results[lo][tool], results[hi][tool]
        k = math.log(b["seconds"] / a["seconds"]) / math.log(b["n_points"] / a["n_points"])
        lines.append(f"cost growth {lo} -> {hi}, {tool}: t ~ n^{k:.2f}")
    lines[0] += " (issue 3: <= n^1.3)"
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", default=",".join(SIZES), help="template sizes (default: all three)")
    p.add_argument("--quick", action="store_true", help="3.8k only")
    peers.add_common_args(p)
    args = p.parse_args(argv)
    sizes = ["3.8k"] if args.quick else args.sizes.split(",")
    if unknown := set(sizes) - set(SIZES):
        p.error(f"unknown sizes {sorted(unknown)}: choose from {', '.join(SIZES)}")
    start_load = peers.load_average()
    env = peers.process_env(args.threads)
    counts = warm_templates(sizes)
    peers.warm_imports(env)
    loaded = ", ".join(f"{s} {c['n_points']} vertices" for s, c in counts.items())
    print(
        f"templates loaded once before timing (the 200k one cached in ~/.cache/lvstudio): {loaded}"
    )
    with tempfile.TemporaryDirectory(prefix="lvstudio-bench-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        results = {}
        for size in sizes:
            results[size] = size_rows(size, counts[size], work, args, env)
            print(f"{size} done", file=sys.stderr)
    header = peers.run_header(args.threads, start_load)
    title = (
        f"unit ball -> ellipsoid {SEMI_AXES}, volume {VOLUME:.4f}, L = {L:.4f}; "
        f"whole processes, wall clock, best of {args.repeat}"
    )
    lines = [title, header, "", format_table(results), "", *ratios(results), *growth(results)]
    peers.emit(lines, results, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
