"""Time the background fields on a real LV: exact distance against trimesh, then the FEM Eikonal
and the GVF (steady and the thesis's pseudo-time stepping) on the same background grid.

    python benchmarks/distance.py [--off FILE] [--faces 13036-19553] [--skip-fields]

Distance rows: our :class:`SurfaceDistance` against ``trimesh.proximity.closest_point`` on the
same points in the same run (build time included in ours), the largest difference between the
two distances, and at the 20 points where they differ most, each one's error against the
all-triangles minimum. Ours is libigl's bounding-box tree plus our closest-point routine; libigl
runs a query of 10k points or more on every core, so the CPU times below count all of them.
Field rows: the Eikonal's error against the exact distance, the GVF's setup and solve times,
and how far pseudo-time stepping lands from the steady solve. BLAS threads fight over the 2
cores here: run with ``OMP_NUM_THREADS=1`` for stable field times. Times are CPU seconds
(``time.process_time``) of this process, so that other jobs on the machine do not count.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import trimesh
from trimesh.proximity import closest_point  # noqa: TID251 - the reference we time against

from lvstudio.engine.distance import SurfaceDistance, closest_point_on_triangles
from lvstudio.engine.edgemap import edge_map
from lvstudio.engine.eikonal import solve_eikonal
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.gvf import solve_gvf
from lvstudio.engine.surface import Surface

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "wholeheart_ct.off"


def load_part(path: Path, first: int, last: int) -> Surface:
    """The faces ``first..last`` (inclusive) of an OFF file, vertices renumbered."""
    mesh = trimesh.load(path, process=False)
    faces = np.asarray(mesh.faces)[first : last + 1]
    used, inverse = np.unique(faces, return_inverse=True)
    return Surface(np.asarray(mesh.vertices)[used], inverse.reshape(-1, 3), path=str(path))


def brute_force(surface: Surface, x: np.ndarray) -> np.ndarray:
    """(q,) the minimum over every triangle of the exact point-triangle distance."""
    tri = surface.triangles
    out = np.zeros(len(x))
    for i, p in enumerate(x):
        out[i] = np.sqrt(
            closest_point_on_triangles(np.broadcast_to(p, (len(tri), 3)), tri)[1].min()
        )
    return out


def clock(fn):
    """``(fn(), CPU seconds)``: process time, so that other jobs on the machine do not count."""
    t = time.process_time()
    out = fn()
    return out, time.process_time() - t


def distance_rows(surface: Surface, cases: dict[str, np.ndarray]) -> list[tuple]:
    ref = trimesh.Trimesh(surface.points, surface.faces, process=False)
    dist, build = clock(lambda: SurfaceDistance(surface))
    rows = []
    for name, x in cases.items():
        ours, t_ours = clock(lambda x=x: dist.query(x))
        (_, d_ref, _), t_ref = clock(lambda x=x: closest_point(ref, x))
        diff = ours.distance - d_ref
        # Where the two disagree most, the all-triangles minimum says who is right.
        worst = np.argsort(-np.abs(diff), kind="stable")[:20]
        truth = brute_force(surface, x[worst])
        errs = (np.abs(ours.distance[worst] - truth).max(), np.abs(d_ref[worst] - truth).max())
        speed = t_ref / (t_ours + build)
        rows.append((name, len(x), t_ours + build, t_ref, speed, np.abs(diff).max(), *errs))
    return rows


def field_rows(grid: BoxGrid, g: np.ndarray, surface: Surface, L: float) -> list[tuple]:
    mesh = grid.mesh
    sigma = 0.1 * L
    rows = []
    eik, t = clock(lambda: solve_eikonal(mesh, surface, beta=grid.h))
    err = eik.g - g
    rows.append(
        (
            "FEM Eikonal (beta = h)",
            f"{t:.2f} s, {eik.newton_iterations} Newton steps",
            f"max |g - exact| {np.abs(err).max():.3g}, rms {np.sqrt(np.mean(err**2)):.3g}"
            f" ({np.abs(err).max() / sigma:.2f} sigma)",
        )
    )
    f = edge_map(g, sigma)
    steady = solve_gvf(mesh, f, 0.2, fixed_boundary=grid.is_boundary_point)  # warm the caches
    steady, t_steady = clock(lambda: solve_gvf(mesh, f, 0.2, fixed_boundary=grid.is_boundary_point))
    s = steady.stats
    rows.append(
        (
            "GVF steady (alpha 0.2)",
            f"{t_steady:.3f} s (wall: setup {s.setup_seconds:.3f} s + 3 solves "
            f"{s.solve_seconds:.3f} s)",
            f"CG iterations {s.iterations}",
        )
    )
    for dt in (None, 0.05 * L**2):  # the edge's time scale; the pipeline's default 0.05 L^2
        stepped, t = clock(
            lambda dt=dt: solve_gvf(
                mesh, f, 0.2, fixed_boundary=grid.is_boundary_point, method="pseudo-time", dt=dt
            )
        )
        s = stepped.stats
        rel = np.linalg.norm(stepped.U - steady.U) / np.linalg.norm(steady.U)
        rows.append(
            (
                f"GVF pseudo-time, dt {s.dt:.3g}",
                f"{t:.2f} s, {s.steps} steps ({t / t_steady:.0f}x the steady solve)",
                f"|U - U_steady| / |U_steady| = {rel:.2e}",
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--off", type=Path, default=DATA)
    parser.add_argument("--faces", default="13036-19553", help="inclusive face range")
    parser.add_argument("--skip-fields", action="store_true")
    args = parser.parse_args()
    first, last = (int(v) for v in args.faces.split("-"))
    surface = load_part(args.off, first, last)
    L = (6 * abs(surface.signed_volume) / np.pi) ** (1 / 3)  # volume-equivalent diameter
    sigma = 0.1 * L
    rng = np.random.default_rng(0)
    lo, hi = surface.bounds
    pad = 0.1 * (hi - lo)
    centroids = surface.triangles.mean(axis=1)
    near = centroids[rng.integers(0, surface.n_faces, 27000)]
    near += rng.normal(scale=0.5 * sigma, size=near.shape)
    grid = BoxGrid.around(lo, hi, 0.5 * sigma, margin=0.15 * L)
    fine = BoxGrid.around(lo, hi, 0.4 * sigma, margin=0.15 * L)
    cases = {
        "27k in the bounding box": rng.uniform(lo - pad, hi + pad, (27000, 3)),
        "27k near the surface": near,
        f"background grid {grid.shape}, h = sigma/2": grid.mesh.points,
        f"background grid {fine.shape}, h = 0.4 sigma": fine.mesh.points,
    }
    print(f"{args.off.name} faces {args.faces}: {surface.n_faces} triangles, L = {L:.4g}")
    print(
        f"{'case':56s} {'points':>7s} {'ours s':>7s} {'trimesh s':>9s} {'speed-up':>8s} "
        f"{'max |diff|':>10s}  error of ours / trimesh at the 20 worst"
    )
    for name, n, ours, ref, speed, diff, e_ours, e_ref in distance_rows(surface, cases):
        print(
            f"{name:56s} {n:7d} {ours:7.3f} {ref:9.2f} {speed:7.0f}x {diff:10.2e}"
            f"  {e_ours:.1e} / {e_ref:.1e}"
        )
    if args.skip_fields:
        return
    g = SurfaceDistance(surface).query(grid.mesh.points).distance
    print(
        f"\nfields on the background grid {grid.shape} ({grid.n_points} nodes, h = {grid.h:.3g}"
        f" = sigma / 2, sigma = 0.1 L)"
    )
    for name, cost, quality in field_rows(grid, g, surface, L):
        print(f"{name:28s} {cost:52s} {quality}")


if __name__ == "__main__":
    main()
