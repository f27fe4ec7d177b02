"""``lvstudio validate CASE``: the thesis's validation cases, with their numbers printed.

``ellipsoid``: the thesis's chapter 4 case -- the unit ball (the 3.8k or 27.6k template, or any
tet mesh) deformed into the ellipsoid with semi-axes 0.7, 0.8, 0.6 (volume 1.4074), left where
it is (no placement), with the method's default parameters or ``--mode thesis`` (the thesis's
Algorithm 2 as written). Prints every step and the final figures, and writes the mesh, a JSON
report and a PNG of volume, minimum quality and fit error against step (figures 4.3, 4.6, 4.7)
into ``-o DIR``.

``gvf-error``: the a posteriori error estimate of the GVF (thesis section 2.4.2) under uniform
and adaptive refinement of the background.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import add_param_args, params_from_args, progress_bar


def add_parser(sub) -> None:
    p = sub.add_parser(
        "validate",
        help="run the thesis's validation cases and print their figures",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cases = p.add_subparsers(dest="case", metavar="CASE", required=True)
    e = cases.add_parser("ellipsoid", help="unit ball -> ellipsoid (0.7, 0.8, 0.6)")
    add_param_args(e)
    e.add_argument("--p", type=float, help="interior stiffness weight exponent 1/Q^p (0 or 2)")
    e.add_argument("--mode", choices=("default", "thesis"), help="method (default: default)")
    e.add_argument(
        "--level",
        type=int,
        default=5,
        help="target triangulation: 20*4^LEVEL faces (default 5: 20,480; its own error is ~1e-4 L)",
    )
    e.add_argument("-o", "--output", type=Path, help="folder for the mesh, report and plot")
    e.add_argument("-q", "--quiet", action="store_true", help="final figures only")
    e.set_defaults(func=run_ellipsoid)
    try:
        from .validate_gvf import add_gvf_error_args, run_gvf_error
    except ImportError:  # the error-estimate case is optional in a partial install
        return
    g = cases.add_parser("gvf-error", help="a posteriori GVF error estimate and adaptivity")
    add_gvf_error_args(g)
    g.set_defaults(func=run_gvf_error)


def run_ellipsoid(args: argparse.Namespace) -> int:
    import numpy as np

    from lvstudio.api import fit, write_fit
    from lvstudio.engine.validation import VOLUME, distance_to_ellipsoid, ellipsoid_target

    if args.p is not None:
        args.set.append(f"flow.p={args.p}")
    if args.mode is not None:
        args.set.append(f"mode={args.mode}")
    if args.preset is None:
        args.set.insert(0, "placement.method=none")
    params = params_from_args(args)
    target = ellipsoid_target(args.level)
    rows: list[str] = []

    with progress_bar(not args.quiet, desc=f"ellipsoid {params.template}") as bar:

        def on_event(ev):
            bar(ev)
            if ev.stage == "flow" and not args.quiet:
                s = ev.scalars
                err = 100 * (s["volume"] - VOLUME) / VOLUME
                rows.append(
                    f"{ev.step:5d} {s['volume']:10.5f} {err:+9.3f}"
                    f" {s['min_quality']:8.4f} {s['mean_quality']:8.4f}"
                    f" {s['fit_mean']:10.3e} {s['fit_max']:10.3e}"
                )

        result = fit(target, params=params, on_event=on_event, allow_invalid=True)
    if rows:
        print(" step     volume   err(%)    min q   mean q   fit mean    fit max")
        print("\n".join(rows))
    rep = result.report
    bverts = np.unique(result.facets)
    analytic = distance_to_ellipsoid(result.mesh.points[bverts])
    L = rep["fit"]["length_scale"]
    rep["analytic"] = {
        "volume": VOLUME,
        "volume_rel_error": (rep["volume"]["mesh"] - VOLUME) / VOLUME,
        "boundary_max_distance": float(analytic.max()),
        "boundary_max_distance_rel": float(analytic.max() / L),
        "boundary_mean_distance": float(analytic.mean()),
    }
    print(format_validation(rep))
    if args.output is not None:
        args.output.mkdir(parents=True, exist_ok=True)
        written = write_fit(result, args.output / "ellipsoid.vtu")
        print("wrote: " + ", ".join(str(p) for p in written))
    return 0 if result.n_inverted == 0 else 1


def format_validation(rep: dict) -> str:
    a, q, f, v = rep["analytic"], rep["quality"], rep["fit"], rep["volume"]
    times = ", ".join(f"{k} {t:.2f}" for k, t in rep["stages_s"].items())
    return "\n".join(
        [
            f"mode {rep['parameters']['mode']}, template {rep['parameters']['template']}, "
            f"p = {rep['parameters']['flow.p']:g}: {rep['mesh']['n_points']} vertices, "
            f"{rep['mesh']['n_tets']} tetrahedra",
            f"steps: {rep['flow']['steps']} ({rep['flow']['stopped_because']})",
            f"volume: {v['mesh']:.5f} vs 1.4074 (error {100 * a['volume_rel_error']:+.3f} %; "
            f"vs the triangulated target {100 * v['rel_error']:+.3f} %)",
            f"boundary to the ellipsoid: mean {a['boundary_mean_distance']:.2e}, "
            f"max {a['boundary_max_distance']:.2e} ({a['boundary_max_distance_rel']:.2e} L)",
            f"Hausdorff: mesh->target {100 * f['hausdorff_mesh_to_target_rel']:.3f} % L, "
            f"target->mesh {100 * f['hausdorff_target_to_mesh_rel']:.3f} % L",
            f"quality: min {q['min']:.4f}, mean {q['mean']:.4f}, inverted {q['inverted']}, "
            f"min dihedral {q['min_dihedral_deg']:.2f} deg",
            f"wall time (s): {times}",
        ]
    )
