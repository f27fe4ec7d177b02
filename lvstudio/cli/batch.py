"""``lvstudio batch INPUTS... (--faces R | --labels L) -o OUTDIR [--workers N | --scheduler A]``.

Fits many frames or patients in parallel. Each input is fitted on its own (same face
selection, parameters and template for all) and written as ``OUTDIR/<name>.<format>`` (plus
its report, ``markers.json`` and a record ``<name>.batch.json``) as soon as it is done, so a
crash or Ctrl-C loses only the frames in flight. A frame that fails is retried once (a crash
or a killed worker; not a user error such as a bad face range), then reported while the
others carry on. ``--resume`` skips frames whose output exists and whose record holds the same
input SHA-256 and job key (parameters, template, faces, format, LV Studio version). The final
table lists every frame (status, attempts, time, inverted cells, minimum quality, largest fit
error, volume error) and is also written as ``OUTDIR/summary.json``. Exit status 0 if every
frame succeeded, 1 otherwise.

Where the frames run:

- by default in local worker processes, ``--workers N`` at a time (default: the number of
  cores), one process per frame with one BLAS thread each;
- with ``--scheduler tcp://HOST:8786`` on a dask.distributed cluster (``pip install
  'lvstudio[cluster]'``; LV Studio installed on the workers, which must see INPUTS and OUTDIR
  at the same paths, e.g. on a shared file system). Start the cluster with ``dask scheduler``
  and ``dask worker tcp://HOST:8786 --nthreads 1``, or from dask-jobqueue, e.g.
  ``SLURMCluster(cores=1, processes=1, ...).scale(jobs=32)`` and pass its
  ``scheduler_address``; PBS, SGE and LSF work the same way.
"""

from __future__ import annotations

import argparse
import sys

from lvstudio.engine.errors import InputError
from lvstudio.engine.writers import FORMATS

from ._common import add_param_args, add_selection_args, params_from_args

#: ``--format`` choices: the mesh writers' extensions.
FORMAT_CHOICES = [ext.lstrip(".") for ext in FORMATS]


def add_common(p: argparse.ArgumentParser) -> None:
    """Options batch and sweep share: selection, parameters, where to run."""
    add_selection_args(p)
    add_param_args(p)
    p.add_argument(
        "--allow-invalid",
        action="store_true",
        help="write meshes with inverted cells instead of failing the frame",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="local worker processes at once (default: the number of cores)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDR",
        help="run on the dask.distributed scheduler at ADDR (tcp://host:8786)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help="stop and fail a frame that runs longer than S seconds (local only)",
    )
    p.add_argument(
        "--fit-function",
        default="lvstudio.api:fit_file",
        metavar="MODULE:FUNC",
        help="the per-frame fit, with lvstudio.api.fit_file's signature (default %(default)s)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "batch",
        help="fit many frames or patients in parallel (local processes or dask.distributed)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="whole-heart surface files")
    p.add_argument("-o", "--output-dir", required=True, metavar="OUTDIR", help="output folder")
    p.add_argument(
        "--format", default="vtu", choices=FORMAT_CHOICES, help="mesh format (default %(default)s)"
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="skip frames whose output is current (same input hash and parameters)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=1,
        metavar="K",
        help="extra attempts for a frame that crashed (default %(default)s)",
    )
    add_common(p)
    p.set_defaults(func=run)


def preload_for(args) -> tuple[str, ...]:
    """What spare local workers import ahead: the job module and the fit function's module."""
    return ("lvstudio.workers.jobs", args.fit_function.partition(":")[0])


def settings_from(args, params=None):
    """What every frame shares; ``params`` default to defaults -> preset -> --set -> --template."""
    from lvstudio.workers.batch import FitSettings

    if args.one_based:
        raise InputError("--one-based: batch and sweep take 0-based face ranges")
    return FitSettings(
        params=params or params_from_args(args),
        faces=args.faces,
        labels=args.labels,
        allow_invalid=args.allow_invalid,
        fit=args.fit_function,
    )


def run(args) -> int:
    from lvstudio.workers.batch import failed, format_summary, plan_batch, run_batch
    from lvstudio.workers.executors import make_executor

    settings = settings_from(args)
    frames = plan_batch(args.inputs, args.output_dir, args.format)
    with make_executor(args.workers, args.scheduler, args.timeout, preload_for(args)) as executor:
        print(f"{len(frames)} frames on {executor.describe()}", file=sys.stderr)
        rows, path = run_batch(
            frames,
            args.output_dir,
            settings,
            executor,
            resume=args.resume,
            retries=args.retries,
            progress=False if args.no_progress else None,
        )
    print(format_summary(rows))
    print(f"summary: {path}")
    return 1 if failed(rows) else 0
