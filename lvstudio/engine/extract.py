"""Extraction of a sub-surface by file-face ranges or labels (thesis Algorithm 3, generalised).

Algorithm 3 walks the cells, keeps those whose index is in 619..1717, gives every vertex a new
index the first time a kept cell uses it and keeps the maps between old and new indices.
:func:`extract_faces` does the same with array operations, for any set of ranges or labels, and
for files whose polygons were split into several triangles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .ranges import format_ranges, parse_ranges
from .surface import Surface


@dataclass(frozen=True, eq=False)
class Extraction:
    """An extracted surface and the maps back to the one it came from.

    Attributes
    ----------
    surface : the extracted :class:`Surface`; its ``face_source`` is renumbered compactly (its
        own faces, as it would be written), ``labels`` and ``face_tags`` are carried over,
        ``path`` is the original's.
    vertex_map : (n_new,) int64, original vertex index of each new vertex (vertices numbered in
        order of first use by the kept faces, as in Algorithm 3).
    face_map : (k_new,) int64, original triangle index of each new triangle (file order).
    source_faces : (s,) int64, the selected file faces (sorted, 0-based).
    selection : the selection as given, e.g. ``"faces 619-1717"`` or ``"labels 1,2"``.
    """

    surface: Surface
    vertex_map: np.ndarray
    face_map: np.ndarray
    source_faces: np.ndarray
    selection: str

    @property
    def ranges(self) -> str:
        """The selected file faces as canonical 0-based range text."""
        return format_ranges(self.source_faces)


def _where(surface: Surface) -> str:
    return f"{surface.path}: " if surface.path else ""


def _source_selection(surface: Surface, faces, one_based: bool) -> tuple[np.ndarray, str]:
    n = surface.n_source_faces
    base = 1 if one_based else 0
    if isinstance(faces, str):
        try:
            return parse_ranges(faces, n, one_based), f"faces {faces.strip()}"
        except InputError as err:
            raise InputError(f"{_where(surface)}{err}") from None
    idx = np.asarray(faces)
    if idx.size == 0:
        raise InputError(f"{_where(surface)}the face selection is empty")
    if not np.issubdtype(idx.dtype, np.integer):
        raise InputError(f"{_where(surface)}face indices must be integers, got {idx.dtype}")
    idx = idx.astype(np.int64).ravel()
    bad = (idx < base) | (idx >= n + base)
    if bad.any():
        raise InputError(
            f"{_where(surface)}face index {int(idx[bad][0])} is out of range; "
            f"the file has {n} faces (valid {base}..{n - 1 + base})"
        )
    return np.unique(idx - base), f"faces {format_ranges(idx - base, one_based)}"


def _label_selection(surface: Surface, labels: Sequence[int]) -> tuple[np.ndarray, str]:
    where = _where(surface)
    if surface.labels is None:
        raise InputError(f"{where}the file has no face labels; select faces by index ranges")
    wanted = np.unique(np.asarray(labels, dtype=np.int64))
    present = np.unique(surface.labels)
    missing = np.setdiff1d(wanted, present)
    if wanted.size == 0 or missing.size:
        raise InputError(
            f"{where}no faces carry label(s) {missing.tolist() or '(none given)'}; "
            f"the file's labels are {present.tolist()}"
        )
    src = surface.face_source[np.isin(surface.labels, wanted)]
    return np.unique(src), "labels " + ",".join(str(v) for v in wanted.tolist())


def extract_faces(
    surface: Surface,
    faces: str | Sequence[int] | np.ndarray | None = None,
    labels: Sequence[int] | None = None,
    one_based: bool = False,
) -> Extraction:
    """Keep the selected file faces of ``surface`` and renumber their vertices compactly.

    Parameters
    ----------
    surface : the whole surface, as read.
    faces : file-face ranges (``"619-1717"``, see :func:`~lvstudio.engine.ranges.parse_ranges`)
        or an integer array of file-face indices. A polygon split into several triangles is
        selected as a whole.
    labels : label values to keep (needs ``surface.labels``). Give ``faces`` or ``labels``.
    one_based : ``faces`` counts from 1.

    Raises
    ------
    InputError
        If neither or both selections are given, a range is invalid for this file, or the file
        has no labels (or not the ones asked for).
    """
    if (faces is None) == (labels is None):
        raise InputError(
            f"{_where(surface)}give either face ranges or labels to select (exactly one of them)"
        )
    if faces is not None:
        source, text = _source_selection(surface, faces, one_based)
    else:
        source, text = _label_selection(surface, labels)
    chosen = np.zeros(surface.n_source_faces, dtype=bool)
    chosen[source] = True
    face_map = np.flatnonzero(chosen[surface.face_source])
    kept = surface.faces[face_map]
    used, first = np.unique(kept.ravel(), return_index=True)
    vertex_map = used[np.argsort(first, kind="stable")]
    renumber = np.zeros(surface.n_points, dtype=np.int64)
    renumber[vertex_map] = np.arange(len(vertex_map))
    _, new_source = np.unique(surface.face_source[face_map], return_inverse=True)

    def carry(values):
        return None if values is None else values[face_map]

    sub = Surface(
        points=surface.points[vertex_map],
        faces=renumber[kept],
        face_source=new_source.ravel(),
        labels=carry(surface.labels),
        face_tags=carry(surface.face_tags),
        path=surface.path,
    )
    return Extraction(sub, vertex_map, face_map, source, text)
