"""``lvstudio gui [FILE...]``: the desktop application.

Files given on the command line open as one series (natural order: ``heart_t2`` before
``heart_t10``). ``--faces`` (or ``--labels``) selects the LV, ``--preset``/``--set``/``--template``
set the parameters as for ``lvstudio fit``, ``--run`` starts the fit at once. ``--screenshot PNG``
saves the window when ``--screenshot-at`` is reached (``open``, ``flow:N`` or ``done``) and quits:
that is how the README's picture is made (without a screen: ``xvfb-run -a lvstudio gui ...``).
"""

from __future__ import annotations

import argparse

from lvstudio.engine.errors import InputError

from ._common import add_param_args, add_selection_args, params_from_args


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "gui",
        help="open the desktop application (load, select the LV, tune, watch, export)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("files", nargs="*", help="surface files; several open as one series")
    add_selection_args(p, required=False)
    add_param_args(p)
    p.add_argument("--run", action="store_true", help="start the fit once the files are open")
    p.add_argument("--screenshot", metavar="PNG", help="save the window as PNG, then quit")
    p.add_argument(
        "--screenshot-at",
        default="open",
        metavar="WHEN",
        help="when to take the screenshot: open (default), flow:N (after N flow steps) or done",
    )
    p.add_argument("--size", metavar="WxH", help="window size in pixels, e.g. 1600x1000")
    p.set_defaults(func=run)


def _size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit():
        raise InputError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 1600x1000")
    return int(w), int(h)


def run(args) -> int:
    size = _size(args.size)
    given = args.preset or args.set or args.template
    params = params_from_args(args) if given else None
    from lvstudio.gui.app import main

    return main(
        files=args.files,
        faces=args.faces,
        labels=args.labels,
        one_based=args.one_based,
        params=params,
        run=args.run,
        screenshot=args.screenshot,
        screenshot_at=args.screenshot_at,
        size=size,
    )
