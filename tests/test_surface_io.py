"""read_surface / write_surface over every supported format (lvstudio.engine.surface_io, vtp)."""

from __future__ import annotations

import logging
from pathlib import Path

import meshio
import numpy as np
import pytest
import trimesh

from lvstudio.engine.errors import InputError, OffFormatError
from lvstudio.engine.surface import Surface
from lvstudio.engine.surface_io import (
    LABEL_ARRAY,
    TAG_ARRAY,
    read_surface,
    write_surface,
)
from lvstudio.engine.vtp import write_vtp

DATA = Path(__file__).parent / "data" / "io"
FORMATS = (".off", ".vtp", ".vtk", ".vtu", ".ply", ".stl", ".obj")
# Coordinates survive exactly except where the format stores less (float32, 8 decimals).
EXACT = {".off", ".vtp", ".vtk", ".vtu"}
WITH_CELL_DATA = {".vtp", ".vtk", ".vtu", ".ply"}


@pytest.fixture
def tagged() -> Surface:
    """A closed icosphere with labels and face tags, vertices numbered as trimesh made them."""
    ico = trimesh.creation.icosphere(subdivisions=1, radius=12.5)
    points = np.asarray(ico.vertices) + np.array([101.25, -3.0, 0.5])
    faces = np.asarray(ico.faces)
    z = points[faces].mean(axis=1)[:, 2]
    labels = np.arange(len(faces)) % 3 + 1
    tags = np.where(z > 10.0, 1, 0) + np.where(z < -10.0, 2, 0)
    return Surface(points, faces, labels=labels, face_tags=tags)


def _closed(faces: np.ndarray) -> bool:
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return bool(np.all(np.unique(edges, axis=0, return_counts=True)[1] == 2))


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", FORMATS)
def test_write_then_read_round_trips(tmp_path, tagged, suffix, caplog):
    path = tmp_path / f"lv{suffix}"
    with caplog.at_level(logging.WARNING, logger="lvstudio.engine.surface_io"):
        write_surface(path, tagged, comments=["wall = 0, caps 1 and 2"])
    back = read_surface(path)
    assert back.path == str(path)
    assert (back.n_faces, back.n_points) == (tagged.n_faces, tagged.n_points)
    if suffix == ".stl":  # corners merged by first use: compare the geometry of each triangle
        np.testing.assert_allclose(back.triangles, tagged.triangles, rtol=1e-7)
        assert _closed(back.faces)
    else:
        np.testing.assert_array_equal(back.faces, tagged.faces)
        if suffix in EXACT:
            assert back.points.tobytes() == tagged.points.tobytes()
        else:
            np.testing.assert_allclose(back.points, tagged.points, rtol=1e-7, atol=1e-7)
    np.testing.assert_array_equal(back.face_source, np.arange(tagged.n_faces))
    if suffix in WITH_CELL_DATA:
        np.testing.assert_array_equal(back.labels, tagged.labels)
        np.testing.assert_array_equal(back.face_tags, tagged.face_tags)
        assert not caplog.records
    else:
        assert back.labels is None
        assert back.face_tags is None
        assert "cannot store cell data" in caplog.text


def test_vtp_keeps_comments_and_is_atomic(tmp_path, tagged):
    path = tmp_path / "lv.vtp"
    write_surface(path, tagged, comments=["capped LV -- tags: wall 0, caps 1, 2"])
    text = path.read_text()
    assert "<!-- capped LV - - tags: wall 0, caps 1, 2 -->" in text
    assert [p.name for p in tmp_path.iterdir()] == ["lv.vtp"]  # no temporary file left


def test_writing_never_overwrites_the_input(tmp_path, tagged):
    path = tmp_path / "in.vtp"
    write_surface(path, tagged)
    before = path.read_bytes()
    with pytest.raises(InputError, match="refusing to overwrite"):
        write_surface(path, read_surface(path))
    assert path.read_bytes() == before


def test_stl_corners_are_merged_into_shared_vertices(tmp_path, tagged):
    path = tmp_path / "s.stl"
    trimesh.Trimesh(tagged.points, tagged.faces, process=False).export(path)
    back = read_surface(path)
    assert back.n_points == tagged.n_points
    assert _closed(back.faces)
    # Numbered by first use: the first triangle's corners are vertices 0, 1, 2.
    np.testing.assert_array_equal(back.faces[0], [0, 1, 2])


def test_ascii_ply_face_properties_become_labels_and_tags(tmp_path):
    path = tmp_path / "props.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
        "property double z\nelement face 2\nproperty list uchar int vertex_indices\n"
        "property int RegionId\nproperty int face_tag\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1 7 0\n3 0 1 3 9 2\n"
    )
    surface = read_surface(path)
    np.testing.assert_array_equal(surface.faces, [[0, 2, 1], [0, 1, 3]])
    np.testing.assert_array_equal(surface.labels, [7, 9])
    np.testing.assert_array_equal(surface.face_tags, [0, 2])


# --- hand-written fixtures (no VTK needed) -------------------------------------------------


def _check_fixture(surface: Surface, caplog) -> None:
    np.testing.assert_array_equal(surface.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4]])
    np.testing.assert_array_equal(surface.face_source, [0, 0, 1])
    np.testing.assert_array_equal(surface.points[4], [0.5, 0.5, 1.0])
    np.testing.assert_array_equal(surface.labels, [7, 7, 9])  # the polygons' share of the cells
    assert "ignored 1 vertex cells" in caplog.text
    assert "ignored 1 line cells" in caplog.text


def test_ascii_vtp_fixture(caplog):
    with caplog.at_level(logging.WARNING):
        surface = read_surface(DATA / "polys_lines.vtp")
    _check_fixture(surface, caplog)
    assert surface.face_tags is None


def test_legacy_vtk_fixture(caplog):
    with caplog.at_level(logging.WARNING):
        surface = read_surface(DATA / "polys_42.vtk")
    _check_fixture(surface, caplog)
    np.testing.assert_array_equal(surface.face_tags, [0, 0, 2])


# --- files written by VTK itself -----------------------------------------------------------

# Cells of every kind, to check that cell data is sliced to the polygons.
_VERTS = [1, 9]
_LINES = [2, 0, 9, 3, 1, 5, 8]
_POLYS = [3, 0, 1, 4, 4, 1, 2, 5, 4, 5, 2, 3, 6, 7, 8, 6, 0, 4, 3, 5, 6, 7]
_STRIPS = [4, 6, 7, 8, 9]


def _vtk_polydata():
    pv = pytest.importorskip("pyvista")
    rng = np.random.default_rng(3)
    points = rng.normal(size=(10, 3))
    poly = pv.PolyData(points, verts=_VERTS, lines=_LINES, faces=_POLYS, strips=_STRIPS)
    n_cells = poly.n_cells
    poly.cell_data["RegionId"] = np.arange(n_cells, dtype=np.int32) * 10 - 7
    poly.cell_data["weight"] = rng.normal(size=n_cells)
    poly.cell_data["normals"] = rng.normal(size=(n_cells, 3))
    poly.point_data["temperature"] = rng.normal(size=10)
    return poly


def _expected_polys():
    flat, counts, conn = list(_POLYS), [], []
    while flat:
        n = flat.pop(0)
        counts.append(n)
        conn += flat[:n]
        del flat[:n]
    return np.array(counts), np.array(conn)


def _check_vtk_written(surface: Surface, poly) -> None:
    from lvstudio.engine.offio import fan_triangulate

    counts, conn = _expected_polys()
    faces, source = fan_triangulate(counts, conn)
    np.testing.assert_array_equal(surface.faces, faces)
    np.testing.assert_array_equal(surface.face_source, source)
    np.testing.assert_allclose(surface.points, poly.points, rtol=1e-6)  # VTK stores float32
    first = 1 + 2  # one vertex cell, two lines come before the polygons
    np.testing.assert_array_equal(surface.labels, (first + source) * 10 - 7)


def _vtk_write(writer, poly, path: Path, *setters: str) -> None:
    writer.SetInputData(poly)
    writer.SetFileName(str(path))
    for setter in setters:
        getattr(writer, setter)()
    assert writer.Write() == 1


_XML_MODES = [
    ("Ascii", "None", 32, False, "Little"),
    *[("Binary", c, h, False, "Little") for c in ("None", "ZLib", "LZMA") for h in (32, 64)],
    *[("Appended", c, h, e, "Little") for c in ("None", "ZLib") for h in (32, 64) for e in (0, 1)],
    ("Appended", "LZMA", 64, True, "Little"),
    ("Binary", "ZLib", 64, False, "Big"),
    ("Appended", "None", 32, False, "Big"),
]


@pytest.mark.parametrize(("mode", "compressor", "header", "encode", "order"), _XML_MODES)
def test_vtp_written_by_vtk(tmp_path, mode, compressor, header, encode, order, caplog):
    vtk = pytest.importorskip("vtk")
    poly = _vtk_polydata()
    path = tmp_path / "vtk.vtp"
    writer = vtk.vtkXMLPolyDataWriter()
    writer.SetEncodeAppendedData(bool(encode))
    _vtk_write(
        writer,
        poly,
        path,
        f"SetDataModeTo{mode}",
        f"SetCompressorTypeTo{compressor}",
        f"SetHeaderTypeToUInt{header}",
        f"SetByteOrderTo{order}Endian",
    )
    with caplog.at_level(logging.WARNING):
        surface = read_surface(path)
    _check_vtk_written(surface, poly)
    assert "ignored 1 triangle_strip cells" in caplog.text


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
@pytest.mark.parametrize("version", [42, 51])
def test_legacy_polydata_written_by_vtk(tmp_path, binary, version):
    vtk = pytest.importorskip("vtk")
    poly = _vtk_polydata()
    path = tmp_path / "vtk.vtk"
    writer = vtk.vtkPolyDataWriter()
    writer.SetFileVersion(version)
    _vtk_write(writer, poly, path, "SetFileTypeToBinary" if binary else "SetFileTypeToASCII")
    _check_vtk_written(read_surface(path), poly)


def test_our_vtp_reads_back_in_vtk(tmp_path, tagged):
    pv = pytest.importorskip("pyvista")
    path = tmp_path / "lv.vtp"
    write_surface(path, tagged)
    poly = pv.read(path)
    np.testing.assert_array_equal(poly.points, tagged.points)
    np.testing.assert_array_equal(poly.regular_faces, tagged.faces)
    np.testing.assert_array_equal(poly.cell_data[LABEL_ARRAY], tagged.labels)
    np.testing.assert_array_equal(poly.cell_data[TAG_ARRAY], tagged.face_tags)


# --- meshio's formats with mixed cells -----------------------------------------------------


@pytest.mark.parametrize("suffix", [".vtu", ".vtk"])
def test_mixed_unstructured_cells(tmp_path, suffix, caplog):
    points = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1.0]])
    cells = [("triangle", [[0, 1, 4]]), ("line", [[0, 4], [1, 4]]), ("quad", [[0, 1, 2, 3]])]
    region = [np.array([5]), np.array([6, 7]), np.array([8])]
    path = tmp_path / f"mixed{suffix}"
    meshio.write(path, meshio.Mesh(points, cells, cell_data={"RegionId": region}))
    with caplog.at_level(logging.WARNING):
        surface = read_surface(path)
    np.testing.assert_array_equal(surface.faces, [[0, 1, 4], [0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(surface.face_source, [0, 1, 1])
    np.testing.assert_array_equal(surface.labels, [5, 8, 8])
    assert "ignored 2 line cells" in caplog.text


def test_volume_only_file_has_no_triangles(tmp_path):
    path = tmp_path / "tets.vtu"
    points = np.eye(4, 3)
    meshio.write(path, meshio.Mesh(points, [("tetra", [[0, 1, 2, 3]])]))
    with pytest.raises(InputError, match=r"tets\.vtu: the file has no triangles or polygons"):
        read_surface(path)


def test_a_file_with_only_lines_has_no_triangles(tmp_path):
    path = tmp_path / "lines.vtp"
    path.write_text(
        (DATA / "polys_lines.vtp")
        .read_text()
        .replace('NumberOfPolys="2"', 'NumberOfPolys="0"')
        .replace('<DataArray type="Float64" Name="area" format="ascii">0 0 1 0.5', "<X>")
        .split("<Polys>")[0]
        + "</Piece></PolyData></VTKFile>"
    )
    with pytest.raises(InputError, match="no triangles or polygons"):
        read_surface(path)


# --- labels --------------------------------------------------------------------------------


def _vtp_with(tmp_path, cell_data: dict) -> Path:
    path = tmp_path / "labels.vtp"
    write_vtp(path, np.eye(3), [[0, 1, 2], [0, 2, 1]], cell_data)
    return path


LABEL_CASES = {
    "named label wins": ({"zzz": [1, 2], "RegionId": [3, 4]}, None, [3, 4]),
    "case-insensitive name": ({"regionid": [3, 4], "other": [1, 1]}, None, [3, 4]),
    "preference order": ({"RegionId": [3, 4], "ModelFaceID": [5, 6]}, None, [5, 6]),
    "integral floats by name": ({"ModelFaceID": [5.0, -6.0]}, None, [5, -6]),
    "non-integral name skipped": ({"label": [0.5, 1.0], "part_no": [1, 2]}, None, [1, 2]),
    "the only integer array": ({"area": [0.5, 0.25], "part_no": [1, 2]}, None, [1, 2]),
    "several integer arrays": ({"a": [1, 2], "b": [3, 4]}, None, None),
    "float arrays only": ({"area": [0.5, 0.25]}, None, None),
    "explicit choice": ({"a": [1, 2], "b": [3, 4]}, "b", [3, 4]),
    "explicit float array": ({"a": [1.0, 2.0]}, "a", [1, 2]),
}


@pytest.mark.parametrize(("cell_data", "name", "expected"), LABEL_CASES.values(), ids=LABEL_CASES)
def test_label_rules(tmp_path, cell_data, name, expected):
    arrays = {k: np.array(v) for k, v in cell_data.items()}
    surface = read_surface(_vtp_with(tmp_path, arrays), label_array=name)
    if expected is None:
        assert surface.labels is None
    else:
        np.testing.assert_array_equal(surface.labels, expected)
        assert surface.labels.dtype == np.int32


@pytest.mark.parametrize(
    ("cell_data", "name", "message"),
    [
        ({"a": [1, 2]}, "nope", r"no cell array 'nope' \(cell arrays: a\)"),
        ({"a": [1.5, 2]}, "a", "'a' does not hold int32"),
        ({"label": np.array([1, 2**40])}, None, "'label' does not hold int32"),
    ],
)
def test_bad_label_arrays(tmp_path, cell_data, name, message):
    arrays = {k: np.array(v) for k, v in cell_data.items()}
    with pytest.raises(InputError, match=message):
        read_surface(_vtp_with(tmp_path, arrays), label_array=name)


def test_label_array_on_off_is_an_error(tmp_path, tagged):
    path = tmp_path / "s.off"
    write_surface(path, tagged.replace(labels=None, face_tags=None))
    with pytest.raises(InputError, match="OFF has no cell arrays"):
        read_surface(path, label_array="RegionId")


# --- errors --------------------------------------------------------------------------------


def test_unknown_format_lists_the_supported_ones(tmp_path, tagged):
    path = tmp_path / "s.xyz"
    path.write_text("1 2 3\n")
    expected = r"s\.xyz: unknown surface format '\.xyz'; supported: .*\.vtp"
    with pytest.raises(InputError, match=expected):
        read_surface(path)
    with pytest.raises(InputError, match="unknown surface format"):
        write_surface(path, tagged)


def test_fmt_overrides_the_suffix(tmp_path, tagged):
    path = tmp_path / "surface.txt"
    write_surface(tmp_path / "s.off", tagged)
    path.write_bytes((tmp_path / "s.off").read_bytes())
    np.testing.assert_array_equal(read_surface(path, fmt="off").faces, tagged.faces)
    np.testing.assert_array_equal(read_surface(path, fmt=".OFF").faces, tagged.faces)


@pytest.mark.parametrize("suffix", FORMATS)
def test_missing_file_is_an_input_error_naming_it(tmp_path, suffix):
    path = tmp_path / f"missing{suffix}"
    with pytest.raises(InputError, match=f"missing\\{suffix}: no such file") as info:
        read_surface(path)
    assert type(info.value) is InputError


GARBAGE = bytes(np.random.default_rng(11).integers(0, 256, 4000, dtype=np.uint8))
BROKEN = {
    ".off": GARBAGE,
    ".vtp": GARBAGE,
    ".vtk": GARBAGE,
    ".vtu": GARBAGE,
    ".ply": GARBAGE,
    ".stl": GARBAGE[:40],
    ".obj": GARBAGE,
    "truncated .vtp": None,
    "bad xml .vtp": b"<?xml version='1.0'?><VTKFile type='PolyData'><PolyData>",
    "wrong type .vtp": b"<VTKFile type='UnstructuredGrid'><UnstructuredGrid/></VTKFile>",
    "bad index .vtp": None,
    "legacy garbage .vtk": b"# vtk DataFile Version 4.2\nt\nASCII\nDATASET POLYDATA\nPOINTS 2 x\n",
    "legacy huge claim .vtk": b"# vtk DataFile Version 4.2\nt\nASCII\nDATASET POLYDATA\n"
    b"POINTS 3 float\n0 0 0 1 0 0 0 1 0\nPOLYGONS 1000000000 1000000001\n3 0 1 2\n",
    "not ply .ply": b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0\n",
}


@pytest.mark.parametrize("case", BROKEN)
def test_unreadable_content_is_an_input_error_naming_the_file(tmp_path, case, tagged):
    suffix = "." + case.rsplit(".", 1)[1]
    path = tmp_path / f"broken{suffix}"
    data = BROKEN[case]
    if case == "truncated .vtp":
        write_surface(path, tagged)
        data = path.read_bytes()
        cut = data.index(b'format="binary">') + 60
        data = data[:cut] + data[cut + 30 :]
    elif case == "bad index .vtp":
        write_vtp(path, np.eye(3), [[0, 1, 7]])
        data = path.read_bytes()
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        read_surface(path)
    assert str(path) in str(info.value)
    if suffix == ".off":
        assert isinstance(info.value, OffFormatError)
