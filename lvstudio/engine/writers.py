"""Volume-mesh output: one tagged tetrahedral mesh in the formats flow solvers read.

:func:`write_volume_mesh` picks the format from the extension and writes through meshio; every
file of one call (the mesh, its side files and ``markers.json``) is staged next to its
destination and renamed into place only when all of them are complete, so a failure leaves
nothing partial behind.

How the facet tags travel (``tag`` = 0 wall, 1 mitral, 2 aortic, k further caps)::

    format       facets                                    cells (tets)
    .vtu         triangle block, cell data ``tag`` = tag   cell data ``tag`` = -1
                 (+ ``dim`` = 2)                           (+ ``dim`` = 3)
    .xdmf/.h5    ``<stem>_facets.xdmf/.h5``: triangles,    ``<stem>.xdmf/.h5``: tets only, so
                 cell data ``tag`` = tag (dolfinx meshtags) that dolfin(x) can read the mesh
    .msh         physical group ``tag + 1`` named after    physical group ``cell_id`` "cavity"
                 the marker, one entity per tag            (volume entity 1)
    .xml         ``<stem>_facet_region.xml``: DOLFIN       tets written with sorted vertices
                 MeshFunction(size_t) as a value           (UFC ordering), cell data in
                 collection, value ``tag + 1``             ``<stem>_cell_<name>.xml``
    .mesh        triangle ``medit:ref`` = ``tag + 1``      ``medit:ref`` = ``cell_id``
    .inp         R3D3 elements in an element set named     C3D4 elements in the set "cavity"
                 after the marker

Gmsh, DOLFIN and Medit get ``tag + 1`` because 0 means "unmarked" there (Gmsh physical 0 is
invalid for most tools, ``MeshFunction("size_t", mesh, 2, 0)`` is DOLFIN's usual unmarked
facet function, Medit ref 0 is "no ref").
``cell_id`` is 100 (the smallest multiple of 100 above every facet id). ``markers.json``, written
next to the mesh, records all of these mappings; its content depends only on the markers and
tags, so writing several formats into one folder leaves it consistent.

Point data (``fit_error (n,)`` -- NaN on interior vertices by convention, the distance to the
target being undefined there -- and ``displacement (n, 3)``) is kept by .vtu, .xdmf and .msh;
cell data (``quality (m,)``) by .vtu, .xdmf, .msh 4.1 and, if scalar, .xml. On the triangle
blocks of .vtu and .msh cell data is NaN. Medit and Abaqus keep no data. Orientation (positive tets,
outward facets) is kept by every format except DOLFIN XML, whose UFC ordering sorts vertices.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import re
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import meshio
import numpy as np

from .atomic import atomic_path
from .errors import InputError
from .tetmesh import TetMesh

log = logging.getLogger(__name__)

FORMATS = {
    ".vtu": "vtu",
    ".xdmf": "xdmf",
    ".msh": "gmsh",
    ".xml": "dolfin-xml",
    ".mesh": "medit",
    ".inp": "abaqus",
}
GMSH_VERSIONS = ("4.1", "2.2")
DEFAULT_NAMES = {0: "wall", 1: "mitral", 2: "aortic"}
CELL_NAME = "cavity"
MARKERS_FILE = "markers.json"


@dataclass(frozen=True, eq=False)
class TaggedMesh:
    """A tet mesh with tagged boundary facets and data, validated once for all writers.

    Attributes
    ----------
    points : (n, 3) float64, in the input file's units.
    tets : (m, 4) int64, positively oriented.
    facets : (b, 3) int64, boundary triangles, outward.
    tags : (b,) int64, facet tag of each triangle, >= 0.
    names : {tag: name} for every tag in ``tags`` and in the markers, sorted by tag.
    point_data : {name: (n, ...) array}.
    cell_data : {name: (m, ...) array}.
    """

    points: np.ndarray
    tets: np.ndarray
    facets: np.ndarray
    tags: np.ndarray
    names: dict[int, str]
    point_data: dict[str, np.ndarray]
    cell_data: dict[str, np.ndarray]

    @classmethod
    def build(
        cls,
        mesh: TetMesh,
        facets: np.ndarray,
        facet_tags: np.ndarray,
        markers: dict[int, str] | None,
        point_data: dict[str, np.ndarray] | None = None,
        cell_data: dict[str, np.ndarray] | None = None,
    ) -> TaggedMesh:
        facets = np.asarray(facets, dtype=np.int64).reshape(-1, 3)
        tags = np.asarray(facet_tags, dtype=np.int64)
        if tags.shape != (len(facets),):
            raise ValueError(f"len(facets) = {len(facets)}, but facet_tags has shape {tags.shape}")
        if facets.size and (facets.min() < 0 or facets.max() >= mesh.n_points):
            raise ValueError(f"facets index outside the {mesh.n_points} points")
        if tags.size and tags.min() < 0:
            raise ValueError(f"facet tags must be >= 0, got {int(tags.min())}")
        names = _names(markers, tags)
        pdata = _checked(point_data, mesh.n_points, "points", "point_data")
        cdata = _checked(cell_data, mesh.n_tets, "tets", "cell_data")
        return cls(mesh.points, mesh.tets, facets, tags, names, pdata, cdata)

    @property
    def ids(self) -> np.ndarray:
        """(b,) int64: the solver-format id ``tag + 1`` of every facet."""
        return self.tags + 1

    @property
    def cell_id(self) -> int:
        """The id of the volume: the smallest multiple of 100 above every facet id."""
        return 100 * ((max(self.names) + 1) // 100 + 1)


def _names(markers: dict[int, str] | None, tags: np.ndarray) -> dict[int, str]:
    names = {int(k): str(v) for k, v in (markers or {}).items()}
    for k in np.unique(tags).tolist():
        names.setdefault(k, DEFAULT_NAMES.get(k, f"cap{k}"))
    if not names:
        names = {0: DEFAULT_NAMES[0]}
    values = list(names.values())
    if len(set(values)) != len(values) or CELL_NAME in values:
        raise InputError(f"marker names must be unique and differ from {CELL_NAME!r}: {names}")
    return dict(sorted(names.items()))


def _checked(data, n: int, what: str, label: str) -> dict[str, np.ndarray]:
    out = {}
    for name, values in (data or {}).items():
        a = np.asarray(values)
        if len(a) != n:
            raise ValueError(f"len({what}) = {n}, but len({label}[{name!r}]) = {len(a)}")
        out[str(name)] = a
    return out


def write_volume_mesh(
    path: str | Path,
    mesh: TetMesh,
    facets: np.ndarray,
    facet_tags: np.ndarray,
    markers: dict[int, str] | None,
    point_data: dict[str, np.ndarray] | None = None,
    cell_data: dict[str, np.ndarray] | None = None,
    *,
    forbid: tuple[str | Path, ...] = (),
    gmsh_version: str | None = None,
) -> list[Path]:
    """Write a tagged volume mesh in the format given by ``path``'s extension.

    Parameters
    ----------
    path : destination; its extension (one of :data:`FORMATS`) chooses the format.
    mesh : the fitted mesh, ``points (n, 3)`` in the input file's units.
    facets : (b, 3) int, boundary triangles (faces of ``mesh.tets``, outward).
    facet_tags : (b,) int, 0 wall, 1 mitral cap, 2 aortic cap, k further caps.
    markers : {tag: name}; missing names default to wall / mitral / aortic / cap<k>.
    point_data : {name: (n, ...) array}, e.g. ``fit_error`` (NaN on interior vertices) and
        ``displacement (n, 3)``.
    cell_data : {name: (m, ...) array}, e.g. ``quality``.
    forbid : inputs that must not be overwritten by any of the files written.
    gmsh_version : "4.1" (default) or "2.2", for ``.msh`` only.

    Returns
    -------
    Every file written: the mesh, its side files and ``markers.json``.

    Raises
    ------
    InputError : unknown extension, an output that is an input, an unwritable folder, a
        ``gmsh_version`` that is unknown or given for another format.
    """
    path = Path(path)
    fmt = format_of(path)
    if gmsh_version is not None and (fmt != "gmsh" or gmsh_version not in GMSH_VERSIONS):
        raise InputError(
            f"{path}: gmsh_version={gmsh_version!r} needs a .msh file and one of {GMSH_VERSIONS}"
        )
    data = TaggedMesh.build(mesh, facets, facet_tags, markers, point_data, cell_data)
    try:
        with _Staging(forbid) as stage:
            _WRITERS[fmt](stage, path, data, gmsh_version or GMSH_VERSIONS[0])
            tmp = stage(path.parent / MARKERS_FILE)
            tmp.write_text(json.dumps(markers_document(data), indent=2) + "\n", encoding="utf-8")
    except OSError as e:
        raise InputError(f"{path}: cannot write: {e}") from e
    log.info("wrote %s", ", ".join(str(p) for p in stage.written))
    return stage.written


def format_of(path: str | Path) -> str:
    """The meshio format name for ``path``'s extension, or :class:`InputError`."""
    fmt = FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise InputError(
            f"{path}: unknown mesh extension {Path(path).suffix!r}; supported: "
            + ", ".join(FORMATS)
        )
    return fmt


class _Staging:
    """Temporary files for a group of outputs, renamed into place together on success.

    The files are renamed in the reverse order of staging, so the main file (staged first)
    appears last, after its side files. On an exception every temporary file is removed.
    """

    def __init__(self, forbid: tuple[str | Path, ...]):
        self._forbid = tuple(forbid)
        self._stack = ExitStack()
        self.written: list[Path] = []

    def __enter__(self) -> _Staging:
        self._stack.__enter__()
        return self

    def __exit__(self, *exc) -> bool:
        return self._stack.__exit__(*exc)

    def __call__(self, final: Path) -> Path:
        """A temporary path that becomes ``final`` when the group succeeds."""
        tmp = self._stack.enter_context(atomic_path(final, forbid=self._forbid))
        self.written.append(Path(final))
        return tmp

    def scratch(self, path: Path) -> Path:
        """``path``, a file a library creates on its own, removed when the group ends."""
        self._stack.callback(path.unlink, missing_ok=True)
        return path


@contextlib.contextmanager
def _meshio_messages() -> Iterator[None]:
    """Route meshio's console warnings (printed with rich to stderr) to logging."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            yield
    finally:
        text = " ".join(buf.getvalue().split())
        if text:
            log.info("meshio: %s", text)


def _meshio_write(path: Path, mesh: meshio.Mesh, fmt: str, **kw) -> None:
    with _meshio_messages():
        meshio.write(path, mesh, file_format=fmt, **kw)


def _padded(d: TaggedMesh) -> dict[str, list[np.ndarray]]:
    """Cell data over [tets, triangles] blocks: float64, NaN on the triangles."""
    b = len(d.facets)
    return {
        k: [v.astype(np.float64), np.full((b, *v.shape[1:]), np.nan)]
        for k, v in d.cell_data.items()
    }


def _write_vtu(stage: _Staging, path: Path, d: TaggedMesh, _version: str) -> None:
    m, b = len(d.tets), len(d.facets)
    cell_data = {
        "tag": [np.full(m, -1, dtype=np.int64), d.tags],
        "dim": [np.full(m, 3, dtype=np.int64), np.full(b, 2, dtype=np.int64)],
        **_padded(d),
    }
    cells = [("tetra", d.tets), ("triangle", d.facets)]
    mesh = meshio.Mesh(d.points, cells, point_data=d.point_data, cell_data=cell_data)
    _meshio_write(stage(path), mesh, "vtu")


def facets_xdmf_path(path: str | Path) -> Path:
    """``<stem>_facets.xdmf``: the tagged triangles that go with ``<stem>.xdmf``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_facets.xdmf")


def _write_xdmf(stage: _Staging, path: Path, d: TaggedMesh, _version: str) -> None:
    cells = {k: [v] for k, v in d.cell_data.items()}
    volume = meshio.Mesh(d.points, [("tetra", d.tets)], point_data=d.point_data, cell_data=cells)
    _meshio_xdmf(stage, path, volume)
    facets = meshio.Mesh(d.points, [("triangle", d.facets)], cell_data={"tag": [d.tags]})
    _meshio_xdmf(stage, facets_xdmf_path(path), facets)


def _meshio_xdmf(stage: _Staging, final: Path, mesh: meshio.Mesh) -> None:
    """meshio's XDMF writer names its HDF5 file after the (temporary) XML file; move that
    file to the staged ``.h5`` and point the XML at the final name."""
    tmp = stage(final)
    tmp_h5 = stage(final.with_suffix(".h5"))
    own_h5 = stage.scratch(tmp.with_suffix(".h5"))
    _meshio_write(tmp, mesh, "xdmf", data_format="HDF")
    os.replace(own_h5, tmp_h5)
    xml = tmp.read_text(encoding="utf-8")
    xml = xml.replace(f">{own_h5.name}:/", f">{final.with_suffix('.h5').name}:/")
    tmp.write_text(xml, encoding="utf-8")


def _write_gmsh(stage: _Staging, path: Path, d: TaggedMesh, version: str) -> None:
    """Gmsh MSH 4.1 or 2.2, ASCII (what OpenFOAM's gmshToFoam and dolfinx's gmshio read).

    Physical groups: surface ``tag + 1`` (one entity per tag, named after the marker) and
    volume ``cell_id`` "cavity" (entity 1). meshio is given every node on the volume entity
    (one node block in index order: its 4.1 reader keeps the points in file order but the
    node data in tag order), and lists only entities that own nodes, so the 4.1 ``$Entities``
    section is written here. Its data sections are written here too: meshio 5.3.5 formats
    ASCII data with ``repr``, which numpy 2 turns into ``np.float64(...)``. Cell data is left
    out of 2.2 files because meshio's 2.2 reader cannot read ``$ElementData`` in a file with
    several element blocks.
    """
    tags = [k for k in d.names if (d.tags == k).any()]
    blocks = [d.tets] + [d.facets[d.tags == k] for k in tags]
    cells = [("tetra", d.tets)] + [("triangle", f) for f in blocks[1:]]
    physical = [d.cell_id] + [k + 1 for k in tags]
    geometrical = [1] + [k + 1 for k in tags]
    cell_data = {
        "gmsh:physical": _constant_blocks(blocks, physical),
        "gmsh:geometrical": _constant_blocks(blocks, geometrical),
    }
    field_data = {d.names[k]: np.array([k + 1, 2]) for k in tags}
    field_data[CELL_NAME] = np.array([d.cell_id, 3])
    on_volume = np.tile(np.array([3, 1]), (len(d.points), 1))
    mesh = meshio.Mesh(
        d.points,
        cells,
        point_data={"gmsh:dim_tags": on_volume},
        cell_data=cell_data,
        field_data=field_data,
    )
    tmp = stage(path)
    _meshio_write(tmp, mesh, {"4.1": "gmsh", "2.2": "gmsh22"}[version], binary=False)
    text = tmp.read_text(encoding="utf-8")
    if version == "4.1":
        start, end = text.index("$Entities\n"), text.index("$EndEntities\n")
        text = text[:start] + _gmsh_entities(d, blocks, physical) + text[end:]
    sections = [_gmsh_data("NodeData", name, v) for name, v in d.point_data.items()]
    if version == "4.1":
        # Elements are numbered from 1 in block order: the tets, then the triangles.
        n_tri = sum(len(c) for c in blocks[1:])
        for name, v in d.cell_data.items():
            pad = np.full((n_tri, *v.shape[1:]), np.nan)
            sections.append(_gmsh_data("ElementData", name, np.concatenate([v, pad])))
    tmp.write_text(text + "".join(sections), encoding="utf-8")


def _constant_blocks(blocks: list[np.ndarray], values: list[int]) -> list[np.ndarray]:
    return [np.full(len(c), v, dtype=np.int64) for c, v in zip(blocks, values, strict=True)]


def _gmsh_entities(d: TaggedMesh, blocks: list[np.ndarray], physical: list[int]) -> str:
    """The MSH 4.1 ``$Entities`` section: the surfaces ``tag + 1`` and the volume 1 bounded
    by them, each with its bounding box and physical group."""
    surfaces = physical[1:]

    def box(nodes: np.ndarray) -> str:
        x = d.points[np.unique(nodes)]
        return " ".join(f"{v:.17g}" for v in (*x.min(axis=0), *x.max(axis=0)))

    lines = [f"$Entities\n0 0 {len(surfaces)} 1\n"]
    lines += [f"{s} {box(f)} 1 {s} 0\n" for s, f in zip(surfaces, blocks[1:], strict=True)]
    bounds = " ".join(str(s) for s in surfaces)
    lines.append(f"1 {box(d.tets)} 1 {physical[0]} {len(surfaces)} {bounds}\n")
    return "".join(lines)


def _gmsh_data(section: str, name: str, values: np.ndarray) -> str:
    """One ``$NodeData``/``$ElementData`` section (time step 0) for entities 1..len(values)."""
    values = values.reshape(len(values), -1).astype(np.float64)
    c = values.shape[1]
    if c not in (1, 3, 9):
        log.info("Gmsh data need 1, 3 or 9 components; skipping %r with %d", name, c)
        return ""
    rows = np.column_stack([np.arange(1, len(values) + 1), values])
    head = f'${section}\n1\n"{name}"\n1\n0.0\n3\n0\n{c}\n{len(values)}\n'
    return head + _lines("%d" + " %.17g" * c, rows) + f"$End{section}\n"


def facet_region_path(path: str | Path) -> Path:
    """``<stem>_facet_region.xml``: the DOLFIN facet markers that go with ``<stem>.xml``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_facet_region.xml")


def dolfin_cell_data_path(path: str | Path, name: str) -> Path:
    """``<stem>_cell_<name>.xml``: a DOLFIN cell MeshFunction that goes with ``<stem>.xml``."""
    path = Path(path)
    return path.with_name(f"{path.stem}_cell_{name}.xml")


def _write_dolfin(stage: _Staging, path: Path, d: TaggedMesh, _version: str) -> None:
    """DOLFIN XML: the mesh through meshio, markers as DOLFIN's own MeshFunction files.

    DOLFIN numbers facets at run time, so the markers are ``(cell_index, local_entity, value)``
    triples; DOLFIN sorts each cell's vertices (UFC ordering) and local facet i is the one
    opposite local vertex i, so the cells are written sorted and ``local_entity`` is computed in
    that order. Read with ``MeshFunction("size_t", mesh, "<stem>_facet_region.xml")``.
    """
    tets = np.sort(d.tets, axis=1)
    _meshio_write(stage(path), meshio.Mesh(d.points, [("tetra", tets)]), "dolfin-xml")
    cell, local = facet_owners(tets, d.facets)
    rows = np.column_stack([cell, local, d.ids])
    mvc = (
        f'    <mesh_value_collection name="facet_region" type="uint" dim="2" size="{len(rows)}">\n'
        + _lines('      <value cell_index="%d" local_entity="%d" value="%d" />', rows)
        + "    </mesh_value_collection>\n"
    )
    # DOLFIN reads a <mesh_function> without attributes as a value collection.
    _write_dolfin_xml(stage(facet_region_path(path)), "", mvc)
    for name, v in d.cell_data.items():
        if v.ndim != 1:
            log.info("DOLFIN XML keeps scalar cell data only; skipping %r %s", name, v.shape)
            continue
        rows = np.column_stack([np.arange(len(v)), v.astype(np.float64)])
        body = _lines('    <entity index="%d" value="%.17g" />', rows)
        attrs = f' type="double" dim="3" size="{len(v)}"'
        _write_dolfin_xml(stage(dolfin_cell_data_path(path, name)), attrs, body)


def _lines(fmt: str, rows: np.ndarray) -> str:
    buf = io.StringIO()
    np.savetxt(buf, rows, fmt=fmt)
    return buf.getvalue()


def _write_dolfin_xml(path: Path, attrs: str, body: str) -> None:
    """A DOLFIN XML file holding one ``<mesh_function{attrs}>`` around ``body``."""
    text = (
        '<?xml version="1.0"?>\n<dolfin xmlns:dolfin="http://fenicsproject.org">\n'
        f"  <mesh_function{attrs}>\n{body}  </mesh_function>\n</dolfin>\n"
    )
    path.write_text(text, encoding="utf-8")


def facet_owners(tets: np.ndarray, facets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cell of each facet and the local index of the cell vertex opposite it.

    Parameters
    ----------
    tets : (m, 4) int64.
    facets : (b, 3) int64, each a face of some cell (any vertex order).

    Returns
    -------
    cells : (b,) int64, a cell that has the facet as a face.
    local : (b,) int64 in 0..3, the position in ``tets[cells]`` of the vertex not in the facet.
    """
    m = len(tets)
    opposite = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    faces = tets[:, opposite].reshape(-1, 3)  # face 4c + i is opposite vertex i of cell c
    keys = np.sort(np.concatenate([faces, facets]), axis=1)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    face_id, facet_id = inverse[: 4 * m], inverse[4 * m :]
    order = np.argsort(face_id, kind="stable")
    pos = np.minimum(np.searchsorted(face_id[order], facet_id), 4 * m - 1)
    found = face_id[order[pos]] == facet_id
    if not found.all():
        bad = int(np.flatnonzero(~found)[0])
        raise ValueError(f"facets[{bad}] = {facets[bad].tolist()} is not a face of any tet")
    owner = order[pos]
    return owner // 4, owner % 4


def _write_medit(stage: _Staging, path: Path, d: TaggedMesh, _version: str) -> None:
    cells = [("tetra", d.tets), ("triangle", d.facets)]
    refs = [np.full(len(d.tets), d.cell_id, dtype=np.int64), d.ids]
    _meshio_write(stage(path), meshio.Mesh(d.points, cells, cell_data={"medit:ref": refs}), "medit")


def abaqus_set_names(names: dict[int, str]) -> dict[int, str]:
    """Abaqus element-set names for the markers (letters, digits, ``_``; starting with a
    letter)."""
    out = {}
    for k, name in names.items():
        s = re.sub(r"\W", "_", name, flags=re.ASCII)
        out[k] = s if s[:1].isalpha() else f"S_{s}"
    if len(set(out.values())) != len(out) or CELL_NAME in out.values():
        out = {k: f"{s}_{k}" for k, s in out.items()}
    return out


def _write_abaqus(stage: _Staging, path: Path, d: TaggedMesh, _version: str) -> None:
    none = np.zeros(0, dtype=np.int64)
    sets = {CELL_NAME: [np.arange(len(d.tets)), none]}
    for k, name in abaqus_set_names(d.names).items():
        sets[name] = [none, np.flatnonzero(d.tags == k)]
    cells = [("tetra", d.tets), ("triangle", d.facets)]
    _meshio_write(stage(path), meshio.Mesh(d.points, cells, cell_sets=sets), "abaqus")


_WRITERS: dict[str, Callable[[_Staging, Path, TaggedMesh, str], None]] = {
    "vtu": _write_vtu,
    "xdmf": _write_xdmf,
    "gmsh": _write_gmsh,
    "dolfin-xml": _write_dolfin,
    "medit": _write_medit,
    "abaqus": _write_abaqus,
}


def markers_document(d: TaggedMesh) -> dict:
    """The content of ``markers.json``: marker names and every format's ids for them."""
    raw = {str(k): k for k in d.names}
    ids = {str(k): k + 1 for k in d.names}
    physical = {name: [k + 1, 2] for k, name in d.names.items()}
    physical[CELL_NAME] = [d.cell_id, 3]
    return {
        "facet_tags": {str(k): name for k, name in d.names.items()},
        "cell_tag": {"name": CELL_NAME, "id": d.cell_id},
        "format_ids": {
            "vtu": {"cell_data": "tag", "facets": raw, "cells": -1, "dim_cell_data": "dim"},
            "xdmf": {"facet_file": "<stem>_facets.xdmf", "cell_data": "tag", "facets": raw},
            "gmsh": {
                "cell_data": "gmsh:physical",
                "facets": ids,
                "cells": d.cell_id,
                "physical_names": physical,
            },
            "dolfin-xml": {
                "facet_file": "<stem>_facet_region.xml",
                "facets": ids,
                "cell_data_files": "<stem>_cell_<name>.xml",
                "local_entity": "facet opposite local vertex i, cell vertices sorted ascending",
            },
            "medit": {"cell_data": "medit:ref", "facets": ids, "cells": d.cell_id},
            "abaqus": {
                "element_sets": {str(k): s for k, s in abaqus_set_names(d.names).items()},
                "cells": CELL_NAME,
            },
        },
    }


def jsonable(obj, where: str = "report"):
    """``obj`` with numpy scalars/arrays, paths and tuples made JSON types; NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist(), where)
    if isinstance(obj, list | tuple):
        return [jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.generic):
        return jsonable(obj.item(), where)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{where} = {obj!r} ({type(obj).__name__}) cannot be written as JSON")


def write_report(path: str | Path, report: dict, *, forbid: tuple[str | Path, ...] = ()) -> Path:
    """Write ``report`` as indented JSON, atomically; NaN and infinities become ``null``."""
    text = json.dumps(jsonable(report), indent=2, allow_nan=False) + "\n"
    try:
        with atomic_path(path, forbid=forbid) as tmp:
            tmp.write_text(text, encoding="utf-8")
    except OSError as e:
        raise InputError(f"{path}: cannot write: {e}") from e
    return Path(path)
