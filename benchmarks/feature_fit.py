"""Issue 8's benchmark: LV Studio's fit of real and synthetic LVs next to TetGen meshing the
same capped target surface at about the same vertex count, in the same run.

    python benchmarks/feature_fit.py [--all-frames] [--only TEXT] [--no-warm] [--repeat N]
                                     [--threads 1|default] [--tol 0.05] [--json PATH] [--keep DIR]

Targets: the CT sample (``assets/samples/wholeheart_ct.off``, LV faces 13036-19553), the
phantom's end-diastolic and end-systolic frames (``heart_t00.off``, ``heart_t12.off``; all 34
with ``--all-frames``) and the hard variants (``assets/phantom/hard_*.off``); the LV face range
of a phantom file is read from its header comment (the line naming the "LV endocardium").

Per target, two whole processes are timed from start to exit, best of ``--repeat`` each; after
LV Studio's first run and TetGen's tuning, the two tools' runs alternate, so that both sample
the same stretches of a machine whose speed drifts:

- LV Studio: ``python -m lvstudio fit FILE --faces R -o OUT.vtu -q --allow-invalid`` with
  default parameters (the 27.6k-class template is chosen from the target's shape);
  ``--allow-invalid`` only makes it write a mesh with inverted cells too, so that every fit
  is measured and every run writes its mesh;
- TetGen: ``python benchmarks/peers.py tetgen capped.vtu --switches ...`` on the capped target
  surface (``lvstudio.api.load_target(FILE, faces=R).surface``, written before timing), the
  volume bound tuned until its vertex count is within ``--tol`` of LV Studio's.

Afterwards every mesh is measured with LV Studio's functions: mean-ratio quality (min, mean),
min dihedral, inverted cells, the boundary vertices' largest distance to the target, both
one-sided Hausdorff distances (:func:`lvstudio.engine.pipeline.hausdorff`), all relative to the
target's equivalent diameter D (= L), and the volume error against the capped target's. The
floors of issue 8 are checked for every LV Studio row (the boundary floor on the report's
``fit.max_rel``, as the issue states it).

The warm-started row: ``lvstudio series`` on copies of frames t00 and t01; its report's
``frames[1].time_s`` (frame 1's in-process time, following frame 0's fit; best of
``--repeat`` series runs) against TetGen's whole process on t01 (issue 8: within 1x); frame
1's mesh is read from the series' HDF5 file (the same in every run).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

import peers

from lvstudio.api import load_target
from lvstudio.engine.distance import SurfaceDistance
from lvstudio.engine.pipeline import hausdorff
from lvstudio.engine.target import Target
from lvstudio.engine.templates import resolve_template
from lvstudio.engine.tetmesh import TetMesh, boundary_facets

ASSETS = peers.ROOT / "assets"
CT = (ASSETS / "samples" / "wholeheart_ct.off", "13036-19553")
FLOORS = {
    "inv=0": lambda r, t: r["inverted"] == 0,
    "q>=0.2": lambda r, t: r["min_quality"] >= 0.2,
    "mean>=0.7": lambda r, t: r["mean_quality"] >= 0.7,
    "dih>=5": lambda r, t: r["min_dihedral_deg"] >= 5.0,
    "bnd<=0.1%D": lambda r, t: r["report_fit_max_rel"] <= 1e-3,
    "t2m<=1%D": lambda r, t: r["hausdorff_t2m_rel"] <= 1e-2,
    "vol<=0.5%": lambda r, t: abs(r["volume_rel_error"]) <= 5e-3,
    "q>TetGen": lambda r, t: r["min_quality"] > t["min_quality"],
    "dih>TetGen": lambda r, t: r["min_dihedral_deg"] > t["min_dihedral_deg"],
    "t<=3xTetGen": lambda r, t: r["seconds"] <= 3 * t["seconds"],
}
#: The warm-started row's name.
WARM = "t01 warm-started"
#: The warm-started frame's floors: issue 8's quality and fit floors, time within 1x TetGen's.
WARM_FLOORS = {k: f for k, f in FLOORS.items() if k != "t<=3xTetGen"} | {
    "t<=1xTetGen": lambda r, t: r["seconds"] <= t["seconds"],
}


@dataclass(frozen=True)
class Case:
    """One target: a surface file and the face ranges of its LV."""

    name: str
    path: Path
    faces: str


def lv_faces(path: Path) -> str:
    """The LV endocardium's face range from a phantom file's header comment."""
    with path.open(encoding="utf-8") as fh:
        for line in fh:
            if not line.startswith(("#", "OFF")):
                break
            if "LV endocardium" in line and (m := re.search(r"faces (\d+)-(\d+)", line)):
                return f"{m.group(1)}-{m.group(2)}"
    raise SystemExit(f"{path}: no 'LV endocardium' face range in the header comment")


def cases(all_frames: bool) -> list[Case]:
    """The CT sample, the phantom's ED and ES frames (or all of them) and the hard variants."""
    phantom = ASSETS / "phantom"
    if all_frames:
        frames = sorted(phantom.glob("heart_t*.off"))
    else:
        frames = [phantom / "heart_t00.off", phantom / "heart_t12.off"]
    out = [Case("CT sample", *CT)]
    out += [Case(p.stem, p, lv_faces(p)) for p in frames]
    out += [Case(p.stem, p, lv_faces(p)) for p in sorted(phantom.glob("hard_*.off"))]
    return out


def surface_figures(mesh: TetMesh, target: Target, dist: SurfaceDistance) -> dict:
    """Fit to the target, relative to its ``L`` (= D): boundary vertices' largest distance,
    both Hausdorff distances; volume error against the capped target's."""
    facets = boundary_facets(mesh.tets)
    L = target.length_scale
    m2t, t2m = hausdorff(mesh, facets, target, dist)
    bnd = dist.query(mesh.points[np.unique(facets)]).distance.max()
    return {
        "boundary_max_rel": float(bnd / L),
        "hausdorff_m2t_rel": m2t / L,
        "hausdorff_t2m_rel": t2m / L,
        "volume_rel_error": (mesh.volume - target.volume) / target.volume,
    }


def measure(mesh: TetMesh, seconds: float, setting: str, target, dist) -> dict:
    """Every figure of one mesh (LV Studio's functions)."""
    return {
        "seconds": seconds,
        "setting": setting,
        **peers.mesh_figures(mesh),
        **surface_figures(mesh, target, dist),
    }


def lvstudio_row(out: Path, seconds: float, target, dist) -> dict:
    """The figures of the mesh ``lvstudio fit`` wrote to ``out`` in ``seconds``."""
    report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    template = resolve_template(report["parameters"]["template"], target.moments)
    row = measure(peers.read_tets(out), seconds, f"template {template}", target, dist)
    row["report_fit_max_rel"] = report["fit"]["max_rel"]
    row["stages_s"] = report["stages_s"]
    return row


def tetgen_row(surface: Path, target_n: int, work: Path, env, args, target, dist) -> dict:
    """TetGen on the capped target surface, volume bound tuned to ``target_n`` vertices."""
    out = work / f"tetgen-{surface.stem}.vtu"
    n_surface = target.surface.n_points
    run, switches = peers.tetgen_tuned(surface, n_surface, target.volume, target_n, out, env, args)
    return measure(peers.read_tets(out), run.seconds, f"-{switches}", target, dist)


def prepared(path: Path, faces: str, work: Path) -> tuple[Target, SurfaceDistance, Path]:
    """The capped target, its distance and its surface written for TetGen (all untimed)."""
    target = load_target(path, faces=faces)
    surface = work / f"capped-{path.stem}.vtu"
    peers.write_surface_vtu(target.surface.points, target.surface.faces, surface)
    return target, SurfaceDistance(target.surface), surface


def case_rows(case: Case, work: Path, env, args) -> dict:
    """LV Studio and TetGen on one target, and LV Studio's floors: one ``lvstudio fit``, TetGen
    tuned to its vertex count, then the two tools' further runs in turn."""
    target, dist, surface = prepared(case.path, case.faces, work)
    out = work / f"lvstudio-{case.path.stem}.vtu"
    lv_cmd = [sys.executable, "-m", "lvstudio", "fit", str(case.path), "--faces", case.faces]
    lv_cmd += ["-o", str(out), "-q", "--allow-invalid"]
    lv_first = peers.run_timed(lv_cmd, env)
    tg_out = work / f"tetgen-{surface.stem}.vtu"
    n_lv, n_surface = peers.read_tets(out).n_points, target.surface.n_points
    tg_cmd, tg_first, switches = peers.tetgen_tuning(
        surface, n_surface, target.volume, n_lv, tg_out, env, args
    )
    lv_run, tg_run = peers.best_of_interleaved(
        args.repeat, [lv_cmd, tg_cmd], env, [lv_first, tg_first]
    )
    lv = lvstudio_row(out, lv_run.seconds, target, dist)
    tg = measure(peers.read_tets(tg_out), tg_run.seconds, f"-{switches}", target, dist)
    return {"LV Studio": lv, "TetGen": tg, "floors": floors(FLOORS, lv, tg)}


def warm_rows(work: Path, env, args) -> dict:
    """``lvstudio series`` on frames t00, t01: frame 1's time against TetGen on t01."""
    frames = [ASSETS / "phantom" / f"heart_t{k:02d}.off" for k in (0, 1)]
    faces = lv_faces(frames[0])
    folder = work / "series"
    folder.mkdir(exist_ok=True)
    copies = [Path(shutil.copy2(f, folder / f.name)) for f in frames]
    out = folder / "series.xdmf"
    cmd = [sys.executable, "-m", "lvstudio", "series", *map(str, copies), "--faces", faces]
    cmd += ["-o", str(out), "-q", "--allow-invalid"]
    # Each run rewrites the report: frame 1's time is read after every one, best of them.
    runs = []
    for _ in range(args.repeat):
        run = peers.run_timed(cmd, env)
        report = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
        runs.append((run.seconds, report["frames"][1]))
    seconds, frame = min(runs, key=lambda r: r[1]["time_s"])
    with h5py.File(out.with_suffix(".h5"), "r") as h5:
        mesh = TetMesh(h5["frames/1/points"][()], h5["mesh/tets"][()])
    target, dist, surface = prepared(copies[1], faces, work)
    setting = f"frame 1 of a {seconds:.2f} s series process"
    lv = measure(mesh, frame["time_s"], setting, target, dist)
    lv["report_fit_max_rel"] = frame["fit_max_rel"]
    tg = tetgen_row(surface, mesh.n_points, work, env, args, target, dist)
    return {"LV Studio": lv, "TetGen": tg, "floors": floors(WARM_FLOORS, lv, tg)}


def floors(which: dict, lv: dict, tg: dict) -> dict[str, bool]:
    """Which of ``which`` the LV Studio row meets (against the TetGen row where compared)."""
    return {name: bool(test(lv, tg)) for name, test in which.items()}


COLUMNS = [
    *peers.MESH_COLUMNS,
    ("bnd max (%D)", "boundary_max_rel", ".3f", 100),
    ("H t->m (%D)", "hausdorff_t2m_rel", ".3f", 100),
    ("H m->t (%D)", "hausdorff_m2t_rel", ".3f", 100),
    ("volume err (%)", "volume_rel_error", "+.3f", 100),
    ("setting", "setting", "", None),
]


def floor_row(case: str, met: dict[str, bool], names: list[str]) -> list[str]:
    """One row of the floors table: ok / NO per floor, "-" where it does not apply."""
    marks = ["-" if k not in met else "ok" if met[k] else "NO" for k in names]
    return [case, *marks, f"{sum(met.values())}/{len(met)}"]


def format_tables(results: dict[str, dict]) -> str:
    """The side-by-side table and the floors table."""
    rows = [([c, t], r[t]) for c, r in results.items() for t in ("LV Studio", "TetGen")]
    names = list(dict.fromkeys(k for r in results.values() for k in r["floors"]))
    met = [floor_row(c, r["floors"], names) for c, r in results.items()]
    return "\n\n".join(
        [
            peers.results_table(["case", "tool"], COLUMNS, rows),
            "LV Studio against issue 8's floors:",
            peers.markdown_table(["case", *names, "met"], met),
        ]
    )


def run_jobs(jobs) -> tuple[dict, dict]:
    """Run ``(name, job)`` pairs: ``(results, failed)``, name -> rows and name -> why a
    process failed (the other cases are measured all the same)."""
    results, failed = {}, {}
    for name, job in jobs:
        try:
            results[name] = job()
        except RuntimeError as err:
            text = str(err).strip().splitlines()
            failed[name] = f"{text[0]} ... {text[-1]}"
        print(f"{name} done", file=sys.stderr)
    return results, failed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--all-frames", action="store_true", help="all 34 phantom frames")
    peers.add_common_args(p)
    p.add_argument("--only", metavar="TEXT", help="only the cases whose name contains TEXT")
    p.add_argument("--no-warm", action="store_true", help="skip the warm-started series row")
    args = p.parse_args(argv)
    chosen = [c for c in cases(args.all_frames) if args.only is None or args.only in c.name]
    warm = not args.no_warm and (args.only is None or args.only in WARM)
    if not chosen and not warm:
        names = ", ".join([c.name for c in cases(args.all_frames)] + [WARM])
        p.error(f"--only {args.only!r} matches none of the cases: {names}")
    start_load = peers.load_average()
    env = peers.process_env(args.threads)
    peers.warm_imports(env)
    with tempfile.TemporaryDirectory(prefix="lvstudio-bench-") as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        jobs = [(c.name, lambda c=c: case_rows(c, work, env, args)) for c in chosen]
        if warm:
            jobs.append((WARM, lambda: warm_rows(work, env, args)))
        results, failed = run_jobs(jobs)
    title = f"LV Studio fit vs TetGen on the capped target; whole processes, best of {args.repeat}"
    tables = format_tables(results) if results else "No case was measured."
    lines = [title, peers.run_header(args.threads, start_load), "", tables]
    lines += [f"FAILED {name}: {err}" for name, err in failed.items()]
    peers.emit(lines, results | {"failed": failed}, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
