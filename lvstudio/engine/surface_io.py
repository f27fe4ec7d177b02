"""Read and write triangle surfaces in every format LV Studio accepts, behind one registry.

========  ===============================  ==================================================
suffix    read with                        written with
========  ===============================  ==================================================
``.off``  :func:`.offio.read_off`          :func:`.offio.write_off` (no cell data)
``.vtp``  :func:`.vtp.read_vtp`            :func:`.vtp.write_vtp` (labels and tags kept)
``.vtk``  meshio (``UNSTRUCTURED_GRID``),  meshio, legacy ``UNSTRUCTURED_GRID`` (kept)
          :func:`.vtp.read_legacy_polydata`
          (``POLYDATA``)
``.vtu``  meshio                           meshio (kept)
``.ply``  trimesh                          trimesh, float32 coordinates (kept)
``.stl``  trimesh, corners merged          trimesh, float32 (dropped, with a warning)
``.obj``  trimesh                          trimesh, 8 decimals (dropped, with a warning)
========  ===============================  ==================================================

Face order and vertex numbering are the file's, so face-index ranges keep referring to the
file, except where noted: STL stores three corners per triangle, which are merged when they
are exactly equal (in order of first appearance); trimesh triangulates PLY/OBJ polygons itself
and may reorder them, which is logged, and ``face_source`` then counts trimesh's triangles.
For the VTK formats, polygons are fan-triangulated here and ``face_source`` indexes the file's
polygonal cells; other cells (vertices, lines, strips, volume cells) are dropped with a warning.

Cell data. An integer array named :data:`TAG_ARRAY` becomes ``Surface.face_tags``. The
labels (``Surface.labels``) are, in this order of preference:

1. the array named by ``label_array=`` (an :class:`InputError` if missing or not integer);
2. the first array, by name (case-insensitive), in :data:`LABEL_NAMES`;
3. the only remaining cell array with an integer dtype and one component;
4. none.

"Integer" means an integer dtype, or reals that are all whole numbers (VTK writers often store
ids as floats); values must fit int32. Writers store labels as :data:`LABEL_ARRAY`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import meshio
import numpy as np

from .atomic import atomic_path
from .errors import InputError, LVStudioError
from .offio import fan_triangulate, read_input, read_off, write_off
from .surface import Surface
from .vtp import PolyData, legacy_dataset, read_legacy_polydata, read_vtp, write_vtp

log = logging.getLogger(__name__)

#: Cell array written for ``Surface.labels``.
LABEL_ARRAY = "label"
#: Cell array read into, and written from, ``Surface.face_tags``.
TAG_ARRAY = "face_tag"
#: Cell arrays taken as part labels, in order of preference (case-insensitive).
LABEL_NAMES = ("label", "labels", "ModelFaceID", "RegionId", "CellEntityIds", "part")
#: meshio cell types that are surface polygons.
_MESHIO_POLYGONS = ("triangle", "quad", "polygon")


def read_surface(
    path: str | Path, fmt: str | None = None, *, label_array: str | None = None
) -> Surface:
    """Read a triangle surface, choosing the reader by ``fmt`` or the file's suffix.

    Parameters
    ----------
    path : the file.
    fmt : a suffix such as ``"vtp"`` or ``".vtp"``, overriding the file's own.
    label_array : the cell array to read as labels (see the module docstring for the rules
        that apply without it).

    Returns
    -------
    Surface
        ``points (n, 3) float64``, ``faces (k, 3) int64``, ``face_source (k,) int64``,
        ``labels``/``face_tags`` ``(k,) int32`` or None, ``path``.

    Raises
    ------
    InputError
        Unknown format, missing or unreadable file, a file the reader rejects (the reader's
        message is kept), or a file without triangles or polygons.
    """
    suffix = _suffix(path, fmt, _READERS)
    if suffix == ".off":
        if label_array is not None:
            raise InputError(f"{path}: OFF has no cell arrays (label_array={label_array!r})")
        return read_off(path)
    read_input(path)  # a missing or unreadable file is reported as such, by name
    try:
        poly = _READERS[suffix](path)
    except LVStudioError:
        raise
    except Exception as err:  # the boundary to third-party readers: keep their message
        raise InputError(f"{path}: cannot read as {suffix}: {type(err).__name__}: {err}") from err
    return surface_from_polydata(poly, path, label_array=label_array)


def write_surface(path: str | Path, surface: Surface, comments: Sequence[str] = ()) -> None:
    """Write ``surface`` atomically in the format its suffix names.

    ``labels`` and ``face_tags`` are written as the cell arrays :data:`LABEL_ARRAY` and
    :data:`TAG_ARRAY` where the format has cell data; ``comments`` go to OFF and VTP files.
    """
    suffix = _suffix(path, None, _WRITERS)
    cell_data = {LABEL_ARRAY: surface.labels, TAG_ARRAY: surface.face_tags}
    cell_data = {k: v for k, v in cell_data.items() if v is not None}
    if cell_data and suffix in (".off", ".stl", ".obj"):
        log.warning("%s: %s cannot store cell data; %s not written", path, suffix, list(cell_data))
    if suffix == ".off":
        write_off(path, surface, comments)
        return
    forbid = (surface.path,) if surface.path else ()
    with atomic_path(path, forbid=forbid) as tmp:
        _WRITERS[suffix](tmp, surface, cell_data, comments)


def surface_from_polydata(
    poly: PolyData, path: str | Path, *, label_array: str | None = None
) -> Surface:
    """Triangulate polygons read from ``path`` and pick their face tags and labels."""
    for kind, n in poly.ignored.items():
        log.warning("%s: ignored %d %s cells (only triangles and polygons are read)", path, n, kind)
    if not len(poly.counts):
        raise InputError(f"{path}: the file has no triangles or polygons")
    if (poly.counts < 3).any():
        k = int(np.flatnonzero(poly.counts < 3)[0])
        raise InputError(f"{path}: polygon {k} has {poly.counts[k]} vertices; expected >= 3")
    n = len(poly.points)
    if poly.points.shape != (n, 3) or not np.isfinite(poly.points).all():
        raise InputError(f"{path}: expected finite 3-D points, got shape {poly.points.shape}")
    if len(poly.connectivity) != poly.counts.sum():
        raise InputError(f"{path}: the polygons' sizes do not add up to their connectivity")
    bad = (poly.connectivity < 0) | (poly.connectivity >= n)
    if bad.any():
        i = int(poly.connectivity[np.flatnonzero(bad)[0]])
        raise InputError(f"{path}: a polygon refers to point {i}, but the file has {n} points")
    faces, source = fan_triangulate(poly.counts, poly.connectivity)
    cell_data = dict(poly.cell_data)
    tags = cell_data.pop(TAG_ARRAY, None)
    if tags is not None:
        tags = _as_int32(tags, path, TAG_ARRAY)
    labels = _labels(cell_data, path, label_array)
    return Surface(
        poly.points,
        faces,
        face_source=source,
        labels=None if labels is None else labels[source],
        face_tags=None if tags is None else tags[source],
        path=str(path),
    )


def _suffix(path, fmt: str | None, registry: dict) -> str:
    suffix = ("." + fmt.lower().lstrip(".")) if fmt else Path(path).suffix.lower()
    if suffix not in registry:
        supported = ", ".join(registry)
        raise InputError(f"{path}: unknown surface format {suffix!r}; supported: {supported}")
    return suffix


def _labels(cell_data: dict[str, np.ndarray], path, label_array: str | None) -> np.ndarray | None:
    """(m,) int32 part labels chosen from the per-polygon arrays, or None."""
    if label_array is not None:
        if label_array not in cell_data:
            names = ", ".join(cell_data) or "none"
            raise InputError(f"{path}: no cell array {label_array!r} (cell arrays: {names})")
        return _as_int32(cell_data[label_array], path, label_array)
    by_name = {name.lower(): name for name in cell_data}
    for wanted in LABEL_NAMES:
        name = by_name.get(wanted.lower())
        if name is not None and _integral(cell_data[name]):
            return _as_int32(cell_data[name], path, name)
    ints = [k for k, v in cell_data.items() if v.ndim == 1 and np.issubdtype(v.dtype, np.integer)]
    if len(ints) == 1:
        return _as_int32(cell_data[ints[0]], path, ints[0])
    if ints:
        log.info("%s: several integer cell arrays %s; pass label_array= to pick one", path, ints)
    return None


def _integral(values: np.ndarray) -> bool:
    if values.ndim != 1:
        return False
    if np.issubdtype(values.dtype, np.integer):
        return True
    return bool(
        np.issubdtype(values.dtype, np.floating)
        and np.isfinite(values).all()
        and (values == np.round(values)).all()
    )


def _as_int32(values: np.ndarray, path, name: str) -> np.ndarray:
    info = np.iinfo(np.int32)
    fits = not len(values) or info.min <= values.min() <= values.max() <= info.max
    if not (_integral(values) and fits):
        raise InputError(f"{path}: cell array {name!r} does not hold int32 integers (one per cell)")
    return values.astype(np.int32)


# --- readers: each returns the file's polygons --------------------------------------------


def _read_stl(path) -> PolyData:
    import trimesh  # only here: importing it costs 0.4 s that OFF/VTK users need not pay

    mesh = trimesh.load(path, process=False, force="mesh")
    # STL repeats each corner per triangle: merge exact duplicates, numbered by first use.
    unique, first, inverse = np.unique(
        np.asarray(mesh.vertices, dtype=np.float64), axis=0, return_index=True, return_inverse=True
    )
    order = np.argsort(first, kind="stable")
    rank = np.zeros(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    faces = rank[inverse.reshape(-1)][np.asarray(mesh.faces, dtype=np.int64)]
    return _triangles(unique[order], faces)


def _read_ply(path) -> PolyData:
    import trimesh

    mesh = trimesh.load(path, process=False, force="mesh")
    raw = mesh.metadata.get("_ply_raw", {}).get("face", {})
    cell_data = {}
    if raw.get("length") == len(mesh.faces):  # all triangles: trimesh kept the file's order
        for name in raw.get("properties", {}):
            if name not in ("vertex_indices", "vertex_index"):
                cell_data[name] = np.asarray(raw["data"][name]).reshape(len(mesh.faces), -1)
        cell_data = {k: v[:, 0] if v.shape[1] == 1 else v for k, v in cell_data.items()}
    elif raw:
        log.warning(
            "%s: trimesh triangulated and reordered the file's %d polygons; face indices "
            "refer to its %d triangles and face properties are not read",
            path,
            raw.get("length"),
            len(mesh.faces),
        )
    return _triangles(mesh.vertices, mesh.faces, cell_data)


def _read_obj(path) -> PolyData:
    import trimesh

    mesh = trimesh.load(path, process=False, force="mesh", group_material=False)
    lines = read_input(path).splitlines()
    n_points = sum(line.startswith(b"v ") for line in lines)
    n_faces = sum(line.startswith(b"f ") for line in lines)
    if (n_points, n_faces) != (len(mesh.vertices), len(mesh.faces)):
        log.warning(
            "%s: trimesh turned the file's %d vertices and %d faces into %d and %d; vertex and "
            "face indices refer to trimesh's numbering",
            path,
            n_points,
            n_faces,
            len(mesh.vertices),
            len(mesh.faces),
        )
    return _triangles(mesh.vertices, mesh.faces)


def _read_meshio(path, read: Callable) -> PolyData:
    # The format's own reader: meshio.read() calls sys.exit(1) on a file it cannot read.
    mesh = read(str(path))
    keep = [k for k, block in enumerate(mesh.cells) if block.type in _MESHIO_POLYGONS]
    ignored: dict[str, int] = {}
    for block in mesh.cells:
        if block.type not in _MESHIO_POLYGONS:
            ignored[block.type] = ignored.get(block.type, 0) + len(block.data)
    blocks = [mesh.cells[k].data for k in keep]
    counts = np.concatenate([np.full(len(b), b.shape[1]) for b in blocks] or [np.zeros(0)])
    conn = np.concatenate([b.ravel() for b in blocks] or [np.zeros(0)])
    cell_data = {
        name: np.concatenate([np.asarray(arrays[k]) for k in keep])
        for name, arrays in mesh.cell_data.items()
        if keep
    }
    return PolyData(
        np.asarray(mesh.points, dtype=np.float64)[:, :3],
        counts.astype(np.int64),
        conn.astype(np.int64),
        cell_data,
        ignored,
    )


def _read_vtk(path) -> PolyData:
    if legacy_dataset(path) == "POLYDATA":
        return read_legacy_polydata(path)
    return _read_meshio(path, meshio.vtk.read)


def _triangles(points, faces, cell_data=None) -> PolyData:
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return PolyData(
        np.asarray(points, dtype=np.float64),
        np.full(len(faces), 3, dtype=np.int64),
        faces.ravel(),
        cell_data or {},
    )


_READERS: dict[str, Callable[[Path], PolyData] | None] = {
    ".off": None,  # read_off returns a Surface directly
    ".vtp": read_vtp,
    ".vtk": _read_vtk,
    ".vtu": lambda path: _read_meshio(path, meshio.vtu.read),
    ".stl": _read_stl,
    ".ply": _read_ply,
    ".obj": _read_obj,
}


# --- writers: each writes the temporary file of write_surface -----------------------------


def _write_vtp(tmp: Path, surface: Surface, cell_data, comments) -> None:
    write_vtp(tmp, surface.points, surface.faces, cell_data, tuple(comments))


def _write_meshio(module):
    def write(tmp: Path, surface: Surface, cell_data, comments) -> None:
        mesh = meshio.Mesh(
            surface.points,
            [("triangle", surface.faces)],
            cell_data={k: [v] for k, v in cell_data.items()},
        )
        module.write(str(tmp), mesh)

    return write


def _write_trimesh(file_type: str):
    def write(tmp: Path, surface: Surface, cell_data, comments) -> None:
        import trimesh

        mesh = trimesh.Trimesh(surface.points, surface.faces, process=False)
        if file_type == "ply":
            mesh.face_attributes.update(cell_data)
        mesh.export(tmp, file_type=file_type)

    return write


_WRITERS = {
    ".off": None,  # write_off is atomic by itself
    ".vtp": _write_vtp,
    ".vtk": _write_meshio(meshio.vtk),
    ".vtu": _write_meshio(meshio.vtu),
    ".stl": _write_trimesh("stl"),
    ".ply": _write_trimesh("ply"),
    ".obj": _write_trimesh("obj"),
}
