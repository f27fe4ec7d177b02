"""Plain-text and CSV tables of result rows (dicts), for batch summaries and sweeps."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

from lvstudio.engine.atomic import write_text

#: A column: (header, row key, format spec for numbers).
Column = tuple[str, str, str]


def cell(value, spec: str = "") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, bool) or not isinstance(value, int | float):
        return str(value)
    return format(value, spec)


def format_table(rows: Sequence[dict], columns: Sequence[Column]) -> str:
    """Rows as aligned text: numbers right-aligned, text left-aligned."""
    body = [[cell(r.get(key), spec) for _, key, spec in columns] for r in rows]
    heads = [h for h, _, _ in columns]
    widths = [max([len(h)] + [len(b[i]) for b in body]) for i, h in enumerate(heads)]
    numeric = [
        all(isinstance(r.get(key), int | float) or r.get(key) is None for r in rows)
        for _, key, _ in columns
    ]

    def line(values):
        return "  ".join(
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(values, widths, numeric, strict=True)
        ).rstrip()

    return "\n".join([line(heads), line(["-" * w for w in widths])] + [line(b) for b in body])


def write_csv(path: str | Path, rows: Sequence[dict], keys: Sequence[str]) -> None:
    """``rows`` restricted to ``keys`` as CSV (full precision), written atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        w.writerow(["" if r.get(k) is None else r.get(k) for k in keys])
    write_text(path, buf.getvalue())
