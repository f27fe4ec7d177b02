"""VTK PolyData files: XML ``.vtp`` (read and write) and legacy ``.vtk`` POLYDATA (read).

meshio reads neither (its VTK readers take unstructured grids only), so these are small own
readers. They return :class:`PolyData`: the polygons of the file in file order, not yet
triangulated, with the cell data of the polygons; vertices, lines and triangle strips are
counted in ``ignored`` and dropped.

XML ``.vtp``: one ``Piece``; ``DataArray`` formats ``ascii``, ``binary`` (base64, inline) and
``appended`` (``raw`` or ``base64``); ``header_type`` UInt32 or UInt64; either byte order;
uncompressed, ``vtkZLibDataCompressor`` or ``vtkLZMADataCompressor``.

Legacy ``.vtk``: ``ASCII`` or ``BINARY`` (big-endian), cell arrays in the version 2-4 layout
(``n i_1 .. i_n`` per cell) or the 5.1 layout (``OFFSETS`` + ``CONNECTIVITY``); ``CELL_DATA``
``SCALARS`` and ``FIELD`` arrays are kept, every other attribute is read past.

Every problem with the file is an :class:`~lvstudio.engine.errors.InputError` naming it.
"""

from __future__ import annotations

import base64
import binascii
import lzma
import re
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .offio import read_input

#: VTK's cell order: cell data runs over verts, then lines, then polys, then strips.
_CELL_KINDS = ("verts", "lines", "polys", "strips")
#: The names the messages use for them (meshio's cell type names).
_CELL_NAMES = {"verts": "vertex", "lines": "line", "polys": "polygon", "strips": "triangle_strip"}
_XML_TYPES = {
    "Int8": "i1", "UInt8": "u1", "Int16": "i2", "UInt16": "u2", "Int32": "i4", "UInt32": "u4",
    "Int64": "i8", "UInt64": "u8", "Float32": "f4", "Float64": "f8",
}  # fmt: skip
_LEGACY_TYPES = {
    "unsigned_char": "u1", "char": "i1", "unsigned_short": "u2", "short": "i2",
    "unsigned_int": "u4", "int": "i4", "unsigned_long": "u8", "long": "i8", "float": "f4",
    "double": "f8", "vtktypeint64": "i8", "vtktypeuint64": "u8", "vtkidtype": "i8",
}  # fmt: skip
_DECOMPRESS = {"vtkZLibDataCompressor": zlib.decompress, "vtkLZMADataCompressor": lzma.decompress}
_READ_ERRORS = (ET.ParseError, ValueError, KeyError, IndexError, TypeError, AttributeError,
                zlib.error, lzma.LZMAError, binascii.Error)  # fmt: skip


@dataclass(frozen=True)
class PolyData:
    """The polygons of a surface file, in file order, before triangulation.

    Attributes
    ----------
    points : (n, 3) float64
    counts : (m,) int64
        Number of vertices of each polygon.
    connectivity : (counts.sum(),) int64
        Point indices of the polygons, one polygon after the other.
    cell_data : dict of str to (m,) or (m, c) arrays
        Per-polygon arrays (the file's arrays restricted to its polygons).
    ignored : dict of str to int
        Number of cells of each other kind (verts, lines, strips, ...) that were dropped.
    """

    points: np.ndarray
    counts: np.ndarray
    connectivity: np.ndarray
    cell_data: dict[str, np.ndarray] = field(default_factory=dict)
    ignored: dict[str, int] = field(default_factory=dict)


def read_vtp(path: str | Path) -> PolyData:
    """Read a VTK XML PolyData file."""
    return _guard(_parse_vtp, read_input(path), path)


def read_legacy_polydata(path: str | Path) -> PolyData:
    """Read a legacy VTK file whose dataset is ``POLYDATA``."""
    return _guard(_parse_legacy, read_input(path), path)


def legacy_dataset(path: str | Path) -> str | None:
    """The ``DATASET`` type of a legacy ``.vtk`` file (e.g. ``"POLYDATA"``), None if not found."""
    with open(path, "rb") as f:
        head = f.read(4096)
    for line in head.split(b"\n", 8)[:8]:
        words = line.split()
        if len(words) == 2 and words[0].upper() == b"DATASET":
            return words[1].decode("ascii", "replace").upper()
    return None


def write_vtp(
    path: str | Path,
    points: np.ndarray,
    faces: np.ndarray,
    cell_data: dict[str, np.ndarray] | None = None,
    comments: tuple[str, ...] | list[str] = (),
) -> None:
    """Write triangles as VTK XML PolyData (inline base64, UInt64 headers, uncompressed).

    Not atomic by itself: callers write to an :func:`~lvstudio.engine.atomic.atomic_path`.

    Parameters
    ----------
    points : (n, 3) float64
    faces : (k, 3) int
    cell_data : name -> (k,) array per face (written with its own dtype)
    comments : written as XML comments at the top of the file.
    """
    faces = np.asarray(faces, dtype=np.int64)
    root = ET.Element(
        "VTKFile", type="PolyData", version="1.0", byte_order="LittleEndian", header_type="UInt64"
    )
    for text in comments:
        # "--" may not occur inside an XML comment.
        root.append(ET.Comment(" " + text.replace("--", "- -") + " "))
    piece = ET.SubElement(
        ET.SubElement(root, "PolyData"),
        "Piece",
        NumberOfPoints=str(len(points)),
        NumberOfVerts="0",
        NumberOfLines="0",
        NumberOfStrips="0",
        NumberOfPolys=str(len(faces)),
    )
    _data_array(ET.SubElement(piece, "Points"), np.asarray(points, dtype=np.float64), None, 3)
    polys = ET.SubElement(piece, "Polys")
    _data_array(polys, faces.ravel(), "connectivity")
    _data_array(polys, 3 * np.arange(1, len(faces) + 1, dtype=np.int64), "offsets")
    if cell_data:
        cells = ET.SubElement(piece, "CellData")
        for name, values in cell_data.items():
            _data_array(cells, np.asarray(values), name)
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def _data_array(parent: ET.Element, values: np.ndarray, name: str | None, ncomp: int = 1):
    kind = {v: k for k, v in _XML_TYPES.items()}[values.dtype.newbyteorder("<").str[1:]]
    attrs = {"type": kind, "NumberOfComponents": str(ncomp), "format": "binary"}
    if name is not None:
        attrs["Name"] = name
    body = np.ascontiguousarray(values, dtype=values.dtype.newbyteorder("<")).tobytes()
    element = ET.SubElement(parent, "DataArray", attrs)
    element.text = base64.b64encode(np.uint64(len(body)).tobytes() + body).decode("ascii")


def _guard(parse, data: bytes, path) -> PolyData:
    try:
        return parse(data, path)
    except InputError:
        raise
    except _READ_ERRORS as err:
        raise InputError(f"{path}: not a readable VTK PolyData file ({err})") from None


# --- XML ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Encoding:
    """How the binary DataArrays of one XML file are laid out."""

    order: str  # "<" or ">"
    header: np.dtype  # UInt32 or UInt64, in ``order``
    decompress: object  # bytes -> bytes, or None when uncompressed
    appended: bytes  # the AppendedData section after its "_" marker
    appended_base64: bool


def _parse_vtp(data: bytes, path) -> PolyData:
    xml, appended, appended_base64 = _split_appended(data)
    root = ET.fromstring(xml)
    if root.tag != "VTKFile" or root.get("type") != "PolyData":
        raise InputError(
            f"{path}: expected a VTKFile of type PolyData, found <{root.tag}> of type "
            f"{root.get('type')!r}"
        )
    order = ">" if root.get("byte_order") == "BigEndian" else "<"
    header = {"UInt32": "u4", "UInt64": "u8"}.get(root.get("header_type", "UInt32"))
    compressor = root.get("compressor")
    if header is None or (compressor and compressor not in _DECOMPRESS):
        raise InputError(
            f"{path}: unsupported header_type={root.get('header_type')!r} or "
            f"compressor={compressor!r} (supported: UInt32/UInt64; zlib, LZMA or none)"
        )
    enc = _Encoding(
        order,
        np.dtype(header).newbyteorder(order),
        _DECOMPRESS.get(compressor),
        appended,
        appended_base64,
    )
    pieces = root.findall("PolyData/Piece")
    if len(pieces) != 1:
        raise InputError(f"{path}: expected one <Piece> in <PolyData>, found {len(pieces)}")
    piece = pieces[0]
    n_cells = {k: int(piece.get(f"NumberOf{k.capitalize()}", 0)) for k in _CELL_KINDS}
    n_points = int(piece.get("NumberOfPoints", 0))
    points_array = piece.find("Points/DataArray")
    points = np.zeros((0, 3))
    if points_array is not None:
        points = _xml_array(points_array, enc).astype(np.float64).reshape(n_points, 3)
    counts, conn = np.zeros(0, np.int64), np.zeros(0, np.int64)
    polys = piece.find("Polys")
    if polys is not None and n_cells["polys"]:
        arrays = {a.get("Name"): a for a in polys.findall("DataArray")}
        conn = _xml_array(arrays["connectivity"], enc).astype(np.int64)
        offsets = _xml_array(arrays["offsets"], enc).astype(np.int64)
        counts = np.diff(offsets, prepend=0)
    cell_data = {}
    for array in piece.findall("CellData/DataArray"):
        if array.get("type") in _XML_TYPES:
            n_comp = int(array.get("NumberOfComponents", 1))
            cell_data[array.get("Name")] = _xml_array(array, enc).reshape(-1, n_comp)
    return _polys_only(points, counts, conn, cell_data, n_cells)


def _split_appended(data: bytes) -> tuple[bytes, bytes, bool]:
    """Cut the AppendedData section (raw bytes are not XML) out of the document."""
    start = data.find(b"<AppendedData")
    if start < 0:
        return data, b"", False
    tag_end = data.index(b">", start)
    marker = data.index(b"_", tag_end)
    stop = data.rindex(b"</AppendedData>")
    base64_encoded = re.search(rb'encoding\s*=\s*"base64"', data[start:tag_end]) is not None
    return (
        data[:start] + data[stop + len(b"</AppendedData>") :],
        data[marker + 1 : stop],
        base64_encoded,
    )


def _xml_array(element: ET.Element, enc: _Encoding) -> np.ndarray:
    """The values of one DataArray, flat, native byte order."""
    dtype = np.dtype(_XML_TYPES[element.get("type")]).newbyteorder(enc.order)
    fmt = element.get("format", "ascii")
    if fmt == "ascii":
        return np.array((element.text or "").split(), dtype=dtype.newbyteorder("="))
    if fmt == "binary":
        raw = _b64decode((element.text or "").encode("ascii"))
    elif fmt == "appended":
        raw = enc.appended[int(element.get("offset", 0)) :]
        if enc.appended_base64:
            raw = _b64decode(raw)
    else:
        raise ValueError(f"unknown DataArray format {fmt!r}")
    return _block(raw, dtype, enc).astype(dtype.newbyteorder("="))


def _b64decode(text: bytes) -> bytes:
    """Decode base64 that may be several streams one after the other (VTK encodes a header
    and its data separately, each with its own padding)."""
    text = re.sub(rb"\s+", b"", text)
    return b"".join(base64.b64decode(s, validate=True) for s in re.findall(rb"[^=]+=*", text))


def _block(raw: bytes, dtype: np.dtype, enc: _Encoding) -> np.ndarray:
    """One binary array: header then data (several compressed blocks when compressed)."""
    size = enc.header.itemsize
    if enc.decompress is None:
        n = int(np.frombuffer(raw, enc.header, count=1)[0])
        body = raw[size : size + n]
        if len(body) != n:
            raise ValueError(f"a binary DataArray is truncated: {len(body)} of {n} bytes")
    else:
        n_blocks = int(np.frombuffer(raw, enc.header, count=1)[0])
        sizes = np.frombuffer(raw, enc.header, count=3 + n_blocks)[3:].astype(np.int64)
        ends = (3 + n_blocks) * size + np.cumsum(sizes)
        body = b"".join(enc.decompress(raw[e - s : e]) for s, e in zip(sizes, ends, strict=True))
    return np.frombuffer(body[: len(body) - len(body) % dtype.itemsize], dtype)


# --- legacy -------------------------------------------------------------------------------


class _Cursor:
    """Reads a legacy VTK file line by line, with ASCII or big-endian binary value blocks."""

    def __init__(self, data: bytes, path):
        self.data, self.path, self.pos, self.binary = data, path, 0, False

    def raw_line(self) -> bytes | None:
        if self.pos >= len(self.data):
            return None
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        line, self.pos = self.data[self.pos : end], end + 1
        return line

    def words(self) -> list[str] | None:
        """The next non-blank line split into words, None at the end of the file."""
        while (line := self.raw_line()) is not None:
            if words := line.split():
                return [w.decode("ascii") for w in words]
        return None

    def peek(self) -> list[str]:
        pos = self.pos
        words = self.words() or [""]
        self.pos = pos
        return words

    def values(self, n: int, vtk_type: str) -> np.ndarray:
        if vtk_type.lower() not in _LEGACY_TYPES:
            raise InputError(f"{self.path}: unsupported data type {vtk_type!r}")
        dtype = np.dtype(_LEGACY_TYPES[vtk_type.lower()])
        if self.binary:
            stop = self.pos + n * dtype.itemsize
            if stop > len(self.data):
                raise InputError(f"{self.path}: the file ends inside a block of {n} values")
            values = np.frombuffer(self.data, dtype.newbyteorder(">"), n, self.pos)
            self.pos = stop
            return values.astype(dtype)
        words: list[str] = []
        while len(words) < n:
            line = self.words()
            if line is None:
                raise InputError(f"{self.path}: the file ends inside a block of {n} values")
            words += line
        if len(words) > n:
            raise InputError(f"{self.path}: a block of {n} values holds {len(words)}")
        return np.array(words, dtype=np.float64 if dtype.kind == "f" else np.int64)


_LEGACY_CELLS = {
    "VERTICES": "verts",
    "LINES": "lines",
    "POLYGONS": "polys",
    "TRIANGLE_STRIPS": "strips",
}
# Attributes read past: number of values per point/cell, from the keyword line's words.
_SKIPPED = {
    "VECTORS": lambda w: (3, w[2]),
    "NORMALS": lambda w: (3, w[2]),
    "TENSORS": lambda w: (9, w[2]),
    "TENSORS6": lambda w: (6, w[2]),
    "TEXTURE_COORDINATES": lambda w: (int(w[2]), w[3]),
}


def _parse_legacy(data: bytes, path) -> PolyData:
    cur = _Cursor(data, path)
    if not (cur.raw_line() or b"").startswith(b"# vtk DataFile"):
        raise InputError(f"{path}: not a legacy VTK file (no '# vtk DataFile' first line)")
    cur.raw_line()  # title
    mode, dataset = cur.words() or [""], cur.words() or [""]
    cur.binary = mode[0].upper() == "BINARY"
    if dataset[:2] != ["DATASET", "POLYDATA"]:
        raise InputError(f"{path}: expected 'DATASET POLYDATA', found {' '.join(dataset)!r}")
    points = np.zeros((0, 3))
    cells: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    cell_data: dict[str, np.ndarray] = {}
    section, n_values = None, 0
    while (w := cur.words()) is not None:
        key = w[0].upper()
        if key == "POINTS":
            points = cur.values(3 * int(w[1]), w[2]).reshape(-1, 3)
        elif key in _LEGACY_CELLS:
            cells[_LEGACY_CELLS[key]] = _legacy_cells(cur, int(w[1]), int(w[2]))
        elif key in ("POINT_DATA", "CELL_DATA"):
            section, n_values = key, int(w[1])
        elif key == "SCALARS":
            n_comp = int(w[3]) if len(w) > 3 else 1
            if cur.peek()[0].upper() == "LOOKUP_TABLE":
                cur.words()
            values = cur.values(n_comp * n_values, w[2])
            if section == "CELL_DATA":
                cell_data[w[1]] = values.reshape(n_values, n_comp)
        elif key == "FIELD":
            for _ in range(int(w[2])):
                while (a := cur.words() or ["<end of file>"])[0].upper() == "METADATA":
                    _skip_metadata(cur)
                values = cur.values(int(a[1]) * int(a[2]), a[3])
                if section == "CELL_DATA":
                    cell_data[a[0]] = values.reshape(int(a[2]), int(a[1]))
        elif key in ("COLOR_SCALARS", "LOOKUP_TABLE"):
            n = int(w[2]) * n_values if key == "COLOR_SCALARS" else 4 * int(w[2])
            cur.values(n, "unsigned_char" if cur.binary else "float")
        elif key in _SKIPPED:
            per_value, vtk_type = _SKIPPED[key](w)
            cur.values(per_value * n_values, vtk_type)
        elif key == "METADATA":
            _skip_metadata(cur)
        else:
            raise InputError(f"{path}: unexpected keyword {w[0]!r} in a legacy VTK POLYDATA file")
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    n_cells = {k: len(cells.get(k, none)[0]) for k in _CELL_KINDS}
    counts, conn = cells.get("polys", none)
    return _polys_only(points, counts, conn, cell_data, n_cells)


def _legacy_cells(cur: _Cursor, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """(counts, connectivity) of one cell section (``a b`` are the numbers on its line)."""
    if cur.peek()[0].upper() == "OFFSETS":  # 5.1: a = cells + 1 offsets, b = connectivity
        offsets = cur.values(a, cur.words()[1]).astype(np.int64)
        conn = cur.values(b, cur.words()[1]).astype(np.int64)
        return np.diff(offsets), conn
    if a > b:
        raise InputError(f"{cur.path}: a cell section declares {a} cells in only {b} numbers")
    flat = cur.values(b, "int").astype(np.int64)  # older: "n i_1 .. i_n" per cell, b numbers
    if b == 4 * a and np.all(flat[::4] == 3):
        return np.full(a, 3, dtype=np.int64), flat.reshape(a, 4)[:, 1:].ravel()
    heads = np.zeros(a, dtype=np.int64)
    pos = 0
    for c in range(a):  # each count says where the next cell starts: inherently sequential
        heads[c] = pos
        pos += int(flat[pos]) + 1
    if pos != b:
        raise InputError(
            f"{cur.path}: a cell section declares {b} numbers but its cells hold {pos}"
        )
    keep = np.ones(b, dtype=bool)
    keep[heads] = False
    return flat[heads], flat[keep]


def _skip_metadata(cur: _Cursor) -> None:
    """Skip a 5.1 METADATA block, which ends at a blank line."""
    while (line := cur.raw_line()) is not None and line.strip():
        pass


def _polys_only(points, counts, conn, cell_data, n_cells: dict[str, int]) -> PolyData:
    """Restrict cell data (over verts, lines, polys, strips in VTK's order) to the polygons."""
    first = n_cells["verts"] + n_cells["lines"]
    total = sum(n_cells.values())
    if len(counts) != n_cells["polys"]:
        raise ValueError(f"{n_cells['polys']} polygons declared, {len(counts)} read")
    polys = {}
    for name, values in cell_data.items():
        if len(values) != total:
            raise ValueError(f"cell array {name!r} has {len(values)} values for {total} cells")
        values = values[first : first + len(counts)]
        polys[name] = values[:, 0] if values.shape[1] == 1 else values
    ignored = {_CELL_NAMES[k]: n for k, n in n_cells.items() if k != "polys" and n}
    return PolyData(np.asarray(points, dtype=np.float64), counts, conn, polys, ignored)
