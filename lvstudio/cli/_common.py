"""Options and helpers the fitting subcommands share."""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager

from lvstudio.engine.events import Event
from lvstudio.engine.params import FitParams, parse_set, resolve


def add_selection_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """``--faces RANGES | --labels L1,L2`` and ``--one-based``."""
    which = p.add_mutually_exclusive_group(required=required)
    which.add_argument(
        "--faces",
        metavar="RANGES",
        help="the LV's faces, e.g. 13036-19553 or 0-3071,11616-11687 (0-based, inclusive)",
    )
    which.add_argument("--labels", type=label_list, metavar="L1,L2", help="LV label values")
    p.add_argument("--one-based", action="store_true", help="face ranges count from 1")


def label_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 1,2, got {text!r}") from None


def add_param_args(p: argparse.ArgumentParser) -> None:
    """``--preset``, ``--set key=value`` (repeatable) and ``--template``."""
    p.add_argument("--preset", metavar="P", help="parameter preset: a TOML file or a shipped name")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter (repeatable), e.g. --set sigma=0.05 --set flow.p=0",
    )
    p.add_argument(
        "--template",
        metavar="T",
        help="template: auto (default: the ball or spheroid closest to the target's shape), "
        "auto-3.8k, auto-200k, 27.6k (the ball), prolate2-27.6k, ... or a tet mesh file",
    )


def params_from_args(args: argparse.Namespace) -> FitParams:
    """Defaults -> preset -> ``--set`` overrides -> ``--template``."""
    overrides = parse_set(args.set)
    if getattr(args, "template", None):
        overrides["template"] = args.template
    return resolve(args.preset, overrides)


@contextmanager
def progress_bar(enabled: bool, desc: str = ""):
    """A tqdm bar on stderr driven by the pipeline's events; yields the event callback."""
    if not enabled:
        yield lambda ev: None
        return
    from tqdm import tqdm

    bar = tqdm(
        total=100,
        desc=desc,
        unit="%",
        file=sys.stderr,
        leave=False,
        bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}<{remaining} {postfix}",
    )

    def on_event(ev: Event) -> None:
        bar.n = round(100 * ev.progress)
        bar.set_postfix_str(ev.message[:60], refresh=False)
        bar.refresh()

    try:
        yield on_event
    finally:
        bar.close()
