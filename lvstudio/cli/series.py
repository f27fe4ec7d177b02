"""``lvstudio series FRAMES... --faces RANGES -o OUT.xdmf``: a whole cycle, one connectivity.

FRAMES are files or glob patterns (quoted, e.g. ``'heart_t*.off'``), sorted naturally (t10
after t9). Frame 0 is fitted from the template; each later frame follows the previous frame's
fit by surface correspondence (``--from-first``: frame 0's). Writes ``OUT.xdmf``/``OUT.h5``
(topology once; per frame the geometry, the displacement from frame 0 and the mesh velocity),
``OUT.json`` (per-frame figures, the volume curve and the ejection fraction) and
``OUT_volume.png``. Every frame must have frame 0's faces.
"""

from __future__ import annotations

import argparse
import glob
from dataclasses import replace
from pathlib import Path

from lvstudio.engine.errors import InputError

from ._common import add_param_args, add_selection_args, params_from_args, progress_bar


def add_parser(sub) -> None:
    p = sub.add_parser(
        "series",
        help="fit every frame of a cardiac cycle with one connectivity",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("frames", nargs="+", help="frame files or glob patterns")
    add_selection_args(p)
    add_param_args(p)
    p.add_argument("-o", "--output", type=Path, required=True, help="the .xdmf series")
    p.add_argument(
        "--from-first",
        action="store_true",
        help="every frame follows frame 0's fit instead of the previous frame's",
    )
    p.add_argument(
        "--allow-invalid", action="store_true", help="keep going past frames with inverted cells"
    )
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="fit the frames after the first in N processes (implies --from-first)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or table")
    p.set_defaults(func=run)


def expand(patterns: list[str]) -> list[str]:
    """Glob patterns expanded (a pattern that matches nothing is an error naming it)."""
    out: list[str] = []
    for pat in patterns:
        if any(c in pat for c in "*?["):
            hits = glob.glob(pat)
            if not hits:
                raise InputError(f"{pat}: no file matches")
            out += hits
        else:
            out.append(pat)
    return out


def run(args: argparse.Namespace) -> int:
    from lvstudio.series import fit_series

    frames = expand(args.frames)
    params = params_from_args(args)
    with progress_bar(not args.quiet, desc="series") as bar:
        n = len(frames)

        def on_event(k, ev):
            bar(replace(ev, progress=(k + ev.progress) / n, message=f"frame {k}: {ev.message}"))

        if args.workers > 1:
            from lvstudio.series import fit_series_parallel

            res = fit_series_parallel(
                frames,
                args.faces,
                labels=args.labels,
                output=args.output,
                params=params,
                workers=args.workers,
                allow_invalid=args.allow_invalid,
            )
            if not args.quiet:
                print(format_table(res.report))
            return 0
        res = fit_series(
            frames,
            args.faces,
            labels=args.labels,
            output=args.output,
            params=params,
            from_first=args.from_first,
            on_event=on_event,
            allow_invalid=args.allow_invalid,
        )
    if not args.quiet:
        print(format_table(res.report))
    return 0


def format_table(report: dict) -> str:
    rows = [" frame    volume   target   err(%)  min q  mean q  inv  fit max(L)  time(s)"]
    for f in report["frames"]:
        rows.append(
            f"{f['frame']:6d} {f['volume']:9.4g} {f['target_volume']:8.4g} "
            f"{100 * f['volume_rel_error']:+8.3f} {f['min_quality']:6.3f} "
            f"{f['mean_quality']:6.3f} {f['inverted']:4d} {f['fit_max_rel']:10.2e} "
            f"{f['time_s']:8.2f}"
        )
    rows.append(
        f"ejection fraction {100 * report['ejection_fraction']:.2f} % "
        f"(targets: {100 * report['ejection_fraction_target']:.2f} %), "
        f"ED frame {report['end_diastole_frame']}, ES frame {report['end_systole_frame']}"
    )
    return "\n".join(rows)
