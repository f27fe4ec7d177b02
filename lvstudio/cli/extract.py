"""``lvstudio extract FILE (--faces RANGES | --labels L1,L2) [--cap] -o OUT``.

Extracts the selected file faces (thesis Algorithm 3: vertices renumbered compactly), reports
the topology of the result, optionally caps its open boundary loops (wall tag 0, cap k tag k,
largest loop first), writes the surface (format by OUT's suffix; face tags as the cell array
``face_tag`` where the format has cell data) and a JSON report (default: OUT with suffix
``.json``) holding the input's path and SHA-256, the selection, the reports before and after
capping, the caps and the LV Studio version.
"""

from __future__ import annotations

import argparse
import hashlib
import os
from pathlib import Path

import numpy as np

import lvstudio
from lvstudio.engine.atomic import atomic_path, write_json
from lvstudio.engine.capping import cap_holes
from lvstudio.engine.errors import InputError
from lvstudio.engine.extract import extract_faces
from lvstudio.engine.ranges import format_ranges
from lvstudio.engine.surface import WALL
from lvstudio.engine.surface_io import read_surface, write_surface
from lvstudio.engine.topology import surface_report


def _labels(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"labels must be comma-separated integers, got {text!r}"
        ) from None
    return values


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "extract",
        help="extract faces by range or label, optionally cap the holes, write surface + report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", help="input surface file (.off, .vtp, .vtk, .vtu, .stl, .ply, .obj)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--faces", metavar="RANGES", help="file face ranges, e.g. 619-1717 or 0-5,9")
    which.add_argument("--labels", type=_labels, metavar="L1,L2", help="label values to keep")
    p.add_argument("--one-based", action="store_true", help="RANGES count faces from 1")
    p.add_argument("--cap", action="store_true", help="close the open boundary loops with caps")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="surface file to write")
    p.add_argument("--report", metavar="R.json", help="JSON report (default: OUT.json)")
    p.set_defaults(func=run)


def sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _same(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


def _format_caps(caps) -> list[str]:
    lines = [f"caps: {len(caps)}"]
    for c in caps:
        lines.append(
            f"  {c.tag} {c.name}: loop {len(c.loop)} vertices, perimeter {c.perimeter:.6g}, "
            f"+{c.n_new_vertices} vertices, +{c.n_new_faces} faces, area {c.area:.6g}, "
            f"min angle {c.min_angle:.1f} deg, min quality {c.min_quality:.3f} ({c.method})"
        )
    return lines


def _tag_comments(tags: np.ndarray, names: dict[int, str]) -> list[str]:
    """One line per tag with the output's face ranges (OFF keeps no cell data)."""
    return [
        f"tag {t} {names.get(t, '')}: faces {format_ranges(np.flatnonzero(tags == t))} (0-based)"
        for t in np.unique(tags).tolist()
    ]


def run(args) -> int:
    source, out = Path(args.file), Path(args.output)
    report_path = Path(args.report) if args.report else out.with_suffix(".json")
    for target in (out, report_path):
        if _same(target, source):
            raise InputError(f"{target}: refusing to overwrite the input file")
    if _same(out, report_path):
        raise InputError(f"{out}: the surface and the report cannot be the same file")

    surface = read_surface(source)
    ext = extract_faces(surface, faces=args.faces, labels=args.labels, one_based=args.one_based)
    # Component ranges in the input's numbering: that is what the user selects by.
    before = surface_report(ext.surface.replace(face_source=surface.face_source[ext.face_map]))
    lines = [
        f"{source}: {ext.selection} -> {ext.surface.n_faces} faces, "
        f"{ext.surface.n_points} vertices (file faces {ext.ranges}, 0-based)",
        f"--- extracted surface (face ranges of {source})",
        before.format(),
    ]
    result, after, caps, names = ext.surface, None, (), {WALL: "wall"}
    if args.cap:
        capped = cap_holes(ext.surface)
        result, caps = capped.surface, capped.caps
        names |= {c.tag: c.name for c in caps}
        after = surface_report(result)
        if caps:
            lines += [f"--- capped surface (face ranges of {out})", *_format_caps(caps)]
            lines.append(after.format())
        else:
            lines.append("caps: 0 (no open boundary loop; the surface is closed already)")
    if result.face_tags is None:
        result = result.replace(face_tags=np.full(result.n_faces, WALL))

    comments = [
        f"extracted by lvstudio {lvstudio.__version__} from {source} ({ext.selection})",
        f"source file faces {ext.ranges} (0-based)",
        *_tag_comments(result.face_tags, names),
    ]
    with atomic_path(out, forbid=(source,)) as tmp:
        write_surface(tmp, result, comments)
    write_json(
        report_path,
        {
            "lvstudio_version": lvstudio.__version__,
            "input": {"path": str(source), "sha256": sha256(source)},
            "selection": {
                "text": ext.selection,
                "one_based": args.one_based,
                "source_faces": ext.ranges,
                "n_source_faces": len(ext.source_faces),
            },
            "output": str(out),
            "markers": {str(k): v for k, v in names.items()},
            "report_before": before.to_dict(),
            "report_after": after.to_dict() if after is not None else None,
            "caps": [c.to_dict() for c in caps],
        },
        forbid=(source, out),
    )
    lines.append(f"wrote {out} and {report_path}")
    print("\n".join(lines))
    return 0
