"""The ``lvstudio`` command line: one module per subcommand.

Each subcommand module defines ``add_parser(subparsers)``, which registers its parser and sets
``func`` to its handler ``run(args) -> int``. Exit status: 0 success, 1 bad input or a fit that
cannot be made valid (one-line message, traceback only with ``--debug``), 2 bad usage.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from lvstudio import __version__
from lvstudio.engine.errors import LVStudioError

#: Subcommand modules, in the order ``--help`` lists them.
SUBCOMMANDS = ["info", "extract", "fit", "series", "validate", "gui", "batch", "sweep"]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or of subcommand ``only``: each module imports what its
    command needs, and a command should not pay for the others' (about 0.3 s)."""
    parser = argparse.ArgumentParser(
        prog="lvstudio",
        description="Tagged tetrahedral left-ventricle meshes from whole-heart surface models.",
    )
    parser.add_argument("--version", action="version", version=f"lvstudio {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS if only is None else [only]:
        importlib.import_module(f"lvstudio.cli.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # The command is the first word that is not an option (the top-level ones take no value).
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except LVStudioError as err:
        if args.debug:
            raise
        print(f"lvstudio {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"lvstudio {args.command}: interrupted", file=sys.stderr)
        return 130
