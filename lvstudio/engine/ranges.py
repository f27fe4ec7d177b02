"""Face-index range selections such as ``619-1717`` or ``0-3071,11616-11687``.

A selection is a comma-separated list of pieces; a piece is one index (``5``) or an inclusive
range ``first-last``. Whitespace around numbers and commas is ignored. Indices refer to the
faces of a file, 0-based unless ``one_based`` is set; :func:`parse_ranges` always returns
0-based indices and :func:`format_ranges` is its inverse.
"""

from __future__ import annotations

import re

import numpy as np

from .errors import InputError

_PIECE = re.compile(r"^(-?\d+)(?:\s*-\s*(-?\d+))?$")


def _parse_piece(piece: str, n_faces: int, base: int) -> tuple[int, int]:
    """Inclusive 0-based ``(first, last)`` of one piece, validated against ``n_faces``."""
    m = _PIECE.match(piece)
    if m is None:
        raise InputError(
            f"face selection piece {piece!r} is not an index or a range 'first-last' of integers"
        )
    first = int(m.group(1))
    last = first if m.group(2) is None else int(m.group(2))
    valid = f"valid indices are {base}..{n_faces - 1 + base}" if n_faces else "it has none"
    for value in (first, last):
        if value < 0:
            raise InputError(f"face selection piece {piece!r}: negative index {value}")
        if not base <= value < n_faces + base:
            raise InputError(
                f"face selection piece {piece!r}: index {value} is out of range; "
                f"the file has {n_faces} faces ({valid})"
            )
    if last < first:
        raise InputError(
            f"face selection piece {piece!r} is reversed: write it as '{last}-{first}'"
        )
    return first - base, last - base


def parse_ranges(text: str, n_faces: int, one_based: bool = False) -> np.ndarray:
    """Parse a face selection into sorted unique 0-based face indices.

    Parameters
    ----------
    text : e.g. ``"619-1717"``, ``"0-3071, 11616-11687"`` or ``"5,7,9-12"``.
    n_faces : number of faces in the file the indices refer to.
    one_based : the text counts faces from 1 (valid indices 1..n_faces).

    Returns
    -------
    (s,) int64, sorted, 0-based.

    Raises
    ------
    InputError
        For empty text or pieces, non-integers, negative or reversed ranges, indices outside
        the file, and pieces that overlap or repeat each other (both are named).
    """
    base = 1 if one_based else 0
    if not text.strip():
        raise InputError("the face selection is empty; give indices such as '619-1717'")
    pieces = [p.strip() for p in text.split(",")]
    if any(not p for p in pieces):
        raise InputError(f"face selection {text!r} has an empty piece (check the commas)")
    bounds = np.array([_parse_piece(p, n_faces, base) for p in pieces], dtype=np.int64)
    order = np.argsort(bounds[:, 0], kind="stable")
    starts, ends = bounds[order, 0], bounds[order, 1]
    clash = np.flatnonzero(starts[1:] <= np.maximum.accumulate(ends)[:-1])
    if clash.size:
        j = int(order[clash[0] + 1])
        # The earlier piece it overlaps: the first (in sorted order) whose end reaches it.
        earlier = order[: clash[0] + 1]
        i = int(earlier[np.flatnonzero(bounds[earlier, 1] >= bounds[j, 0])[0]])
        i, j = sorted((i, j))
        raise InputError(
            f"face selection pieces {pieces[i]!r} and {pieces[j]!r} overlap; "
            "each face may be selected once"
        )
    lengths = ends - starts + 1
    # Concatenated aranges without a Python loop: start of each run, then unit steps.
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return offsets + np.arange(int(lengths.sum()), dtype=np.int64)


def format_ranges(indices, one_based: bool = False) -> str:
    """The compact selection text of ``indices`` (any order, duplicates ignored).

    ``format_ranges([0, 1, 2, 3, 7])`` is ``"0-3,7"``; ``parse_ranges`` of the result gives the
    sorted unique indices back. An empty selection gives ``""``.
    """
    idx = np.unique(np.asarray(indices, dtype=np.int64).ravel())
    if idx.size == 0:
        return ""
    idx = idx + (1 if one_based else 0)
    breaks = np.flatnonzero(np.diff(idx) != 1)
    firsts = idx[np.concatenate([[0], breaks + 1])]
    lasts = idx[np.concatenate([breaks, [idx.size - 1]])]
    return ",".join(
        str(a) if a == b else f"{a}-{b}"
        for a, b in zip(firsts.tolist(), lasts.tolist(), strict=True)
    )
