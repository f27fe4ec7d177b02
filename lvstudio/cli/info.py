"""``lvstudio info FILE``: what a surface file holds, and where its parts are.

Prints counts, bounds, labels (value -> file faces), face-connected components with the file
face ranges they occupy (how to find the LV range of a whole-heart model: its closed parts are
components with contiguous ranges), boundary loops, manifoldness and orientation, and the
header comments of an OFF file. ``--json`` prints the same as one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lvstudio.engine.ranges import format_ranges
from lvstudio.engine.surface import Surface
from lvstudio.engine.surface_io import read_surface
from lvstudio.engine.topology import surface_report

#: OFF header comment lines read at most (they precede the data).
_MAX_HEADER_LINES = 200


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help="describe a surface file: counts, labels, components and their face ranges",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", help="surface file (.off, .vtp, .vtk, .vtu, .stl, .ply, .obj)")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON")
    p.set_defaults(func=run)


def off_header_comments(path: str | Path) -> list[str]:
    """The ``#`` comment lines at the top of an OFF file (before its counts), without ``#``."""
    lines = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for i, line in enumerate(fh):
            text = line.strip()
            if i > _MAX_HEADER_LINES or (text and not text.startswith("#") and i > 0):
                break
            if text.startswith("#"):
                lines.append(text[1:].strip())
    return lines


def label_summary(surface: Surface) -> list[dict]:
    """Per label value: the number of file faces carrying it and their index ranges."""
    if surface.labels is None:
        return []
    out = []
    for value in np.unique(surface.labels).tolist():
        source = np.unique(surface.face_source[surface.labels == value])
        ranges = format_ranges(source)
        out.append(
            {
                "value": value,
                "n_faces": len(source),
                "ranges": ranges,
                "contiguous": "," not in ranges,
            }
        )
    return out


def describe(path: str) -> dict:
    """Everything ``info`` reports about ``path``, JSON-ready."""
    surface = read_surface(path)
    comments = off_header_comments(path) if Path(path).suffix.lower() == ".off" else []
    return {
        "file": str(path),
        "header_comments": comments,
        "labels": label_summary(surface),
        "report": surface_report(surface),
    }


def format_labels(labels: list[dict]) -> list[str]:
    if not labels:
        return ["labels: none"]
    lines = [f"labels: {len(labels)} values"]
    for lab in labels:
        where = lab["ranges"] if lab["ranges"].count(",") < 3 else "non-contiguous"
        lines.append(f"  {lab['value']}: {lab['n_faces']} faces, file faces {where}")
    return lines


def run(args) -> int:
    info = describe(args.file)
    report = info.pop("report")
    if args.json:
        print(json.dumps(info | {"report": report.to_dict()}, indent=2))
        return 0
    lines = [f"file: {info['file']}"]
    if info["header_comments"]:
        lines.append("header comments:")
        lines += [f"  # {c}" for c in info["header_comments"]]
    lines.append(report.format(max_items=50))
    lines += format_labels(info["labels"])
    print("\n".join(lines))
    return 0
