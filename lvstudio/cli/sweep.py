"""``lvstudio sweep HEART --faces RANGES --set sigma=0.05,0.1,0.2 --set p=0,2 [-o DIR]``.

Fits one heart at every point of the Cartesian grid of the ``--set`` values (a key with one
value is a fixed override) in parallel -- local worker processes (``--workers N``) or a
dask.distributed scheduler (``--scheduler tcp://HOST:8786``, see ``lvstudio batch --help``) --
and prints the points ranked by ``--rank-by``:

  hausdorff  (default) valid first (no inverted cell), then the larger of the two relative
             Hausdorff distances, then the higher minimum quality
  fit-max    valid first, then the largest boundary fit error / L, then -min quality
  fit-mean   valid first, then the mean boundary fit error / L, then -min quality
  quality    valid first, then the higher minimum quality, then the Hausdorff distance
  volume     valid first, then |volume error|, then the Hausdorff distance

Failed points come last. With ``-o DIR`` the table is also written as ``DIR/sweep.csv`` and
``DIR/sweep.json`` and every point's mesh is kept in ``DIR/points/`` (with ``--scheduler``,
give a DIR the workers share); ``--write-best P.toml`` writes the best point's parameters as a
preset (``--preset P.toml`` reuses it).
"""

from __future__ import annotations

import argparse
import sys
import tempfile

from lvstudio.engine.params import resolve

from .batch import add_common, preload_for, settings_from


def add_parser(subparsers) -> None:
    from lvstudio.workers.sweep import CRITERIA, DEFAULT_CRITERION

    p = subparsers.add_parser(
        "sweep",
        help="fit one heart over a grid of parameter values in parallel and rank the results",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", metavar="HEART", help="whole-heart surface file")
    p.add_argument(
        "-o",
        "--output-dir",
        metavar="DIR",
        help="write sweep.csv, sweep.json and the points' meshes here",
    )
    p.add_argument(
        "--rank-by",
        default=DEFAULT_CRITERION,
        choices=list(CRITERIA),
        help="ranking criterion (default %(default)s; see above)",
    )
    p.add_argument(
        "--write-best",
        metavar="PRESET.toml",
        help="write the best point's parameters as a TOML preset",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=1,
        metavar="K",
        help="extra attempts for a point that crashed (default %(default)s)",
    )
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from lvstudio.workers.batch import Progress
    from lvstudio.workers.executors import make_executor
    from lvstudio.workers.sweep import grid_points, parse_grid, run_sweep, write_best, write_tables

    axes, fixed = parse_grid(args.set)
    if args.template:
        fixed["template"] = args.template
    base = resolve(args.preset, fixed)
    settings = settings_from(args, base)
    n = len(grid_points(axes))
    with (
        tempfile.TemporaryDirectory(prefix="lvstudio-sweep-") as scratch,
        make_executor(args.workers, args.scheduler, args.timeout, preload_for(args)) as executor,
    ):
        print(f"{n} points on {executor.describe()}", file=sys.stderr)
        bar = Progress(n, "sweep", False if args.no_progress else None)
        try:
            result = run_sweep(
                args.input,
                axes,
                base,
                settings,
                executor,
                args.output_dir or scratch,
                criterion=args.rank_by,
                retries=args.retries,
                on_row=bar,
            )
        finally:
            bar.close()
    print(result.table())
    print(f"ranked by {args.rank_by}")
    if args.output_dir:
        csv_path, json_path = write_tables(result, args.output_dir)
        print(f"tables: {csv_path}, {json_path}")
    if args.write_best:
        write_best(result, args.write_best, source=args.input)
        print(f"best parameters: {args.write_best}")
    return 0 if result.best is not None else 1
