"""``lvstudio fit HEART --faces RANGES -o OUT``: one frame to a tagged LV volume mesh.

Reads the surface, extracts the LV, caps its orifices, places the template, computes the
background fields, deforms, snaps, smooths, tags and writes ``OUT`` (format by extension:
.vtu .xdmf .msh .xml .mesh .inp) with ``markers.json``, a JSON report (``OUT`` with .json) and a
plot of volume, quality and fit error against step (.png). Nothing is written if the fit fails
or leaves inverted cells (unless ``--allow-invalid``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lvstudio.engine.writers import FORMATS, GMSH_VERSIONS

from ._common import add_param_args, add_selection_args, params_from_args, progress_bar


def add_parser(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="fit a template to one frame's LV and write the tagged volume mesh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", type=Path, help="whole-heart surface (.off, .vtp, .vtk, .stl, ...)")
    add_selection_args(p)
    add_param_args(p)
    p.add_argument(
        "-o", "--output", type=Path, required=True, help=f"the mesh to write ({', '.join(FORMATS)})"
    )
    p.add_argument("--msh-version", choices=GMSH_VERSIONS, help="Gmsh file version (.msh)")
    p.add_argument(
        "--allow-invalid", action="store_true", help="write the mesh even if it has inverted cells"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lvstudio.api import fit_file

    params = params_from_args(args)
    faces = args.faces
    with progress_bar(not args.quiet, desc=args.input.name) as on_event:
        report = fit_file(
            args.input,
            args.output,
            faces=faces,
            labels=args.labels,
            params=params,
            allow_invalid=args.allow_invalid,
            on_event=on_event,
            gmsh_version=args.msh_version,
            one_based=args.one_based,
        )
    if not args.quiet:
        print(format_summary(report))
    return 0


def format_summary(report: dict) -> str:
    """The report's key figures, one per line."""
    v, f, q, m = report["volume"], report["fit"], report["quality"], report["mesh"]
    lines = [
        f"mesh: {m['n_points']} vertices, {m['n_tets']} tetrahedra, {m['n_facets']} facets",
        f"volume: {v['mesh']:.6g} (target {v['target']:.6g}, error {100 * v['rel_error']:+.3f} %)",
        f"fit: boundary to target mean {f['mean']:.3g}, max {f['max']:.3g} "
        f"({100 * f['max_rel']:.3g} % of L = {f['length_scale']:.4g})",
        f"Hausdorff: mesh->target {f['hausdorff_mesh_to_target']:.3g} "
        f"({100 * f['hausdorff_mesh_to_target_rel']:.3g} %), target->mesh "
        f"{f['hausdorff_target_to_mesh']:.3g} ({100 * f['hausdorff_target_to_mesh_rel']:.3g} %)",
        f"quality: min {q['min']:.3f}, mean {q['mean']:.3f}, 1st percentile {q['p1']:.3f}, "
        f"min dihedral {q['min_dihedral_deg']:.1f} deg, inverted {q['inverted']}",
        f"flow: {report['flow']['steps']} steps ({report['flow']['stopped_because']})",
        "time: " + ", ".join(f"{k} {t:.2f} s" for k, t in report["stages_s"].items()),
    ]
    if report.get("outputs"):
        lines.append("wrote: " + ", ".join(report["outputs"]))
    return "\n".join(lines)
