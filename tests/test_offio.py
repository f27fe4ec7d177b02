"""The strict OFF reader and the OFF writer (lvstudio.engine.offio)."""

from __future__ import annotations

import contextlib
import os
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components

from lvstudio.engine.errors import InputError, OffFormatError, ParameterError
from lvstudio.engine.offio import (
    _header,
    _slow,
    _Tokens,
    fan_triangulate,
    parse_off,
    read_off,
    write_off,
)
from lvstudio.engine.surface import Surface

CT = Path(__file__).resolve().parents[1] / "assets" / "samples" / "wholeheart_ct.off"

# A tetrahedron: the baseline every accepted layout must reproduce.
POINTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
TETRA = b"OFF\n4 4 6\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"


def _off(tmp_path: Path, data: bytes, name: str = "m.off") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _both_paths(data: bytes) -> tuple[Surface, tuple]:
    """The public result and the slow path's, which must agree."""
    tok = _Tokens.of(data)
    return parse_off(data), _slow(tok, _header(tok, data, "<bytes>"), "<bytes>")


def _assert_tetra(surface: Surface) -> None:
    np.testing.assert_array_equal(surface.points, POINTS)
    np.testing.assert_array_equal(surface.faces, FACES)
    np.testing.assert_array_equal(surface.face_source, np.arange(4))
    assert surface.labels is None


# --- accepted layouts ----------------------------------------------------------------------

V = b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
F = b"3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
ACCEPTED = {
    "plain": TETRA,
    "comments": b"# made by hand\nOFF # magic\n# counts next\n4 4 6 # v f e\n"
    + b"0 0 0 # origin\n1 0 0\n\n# blank line above\n0 1 0\n0 0 1\n"
    + F.replace(b"3 1 2 3\n", b"3 1 2 3 # last\n# trailing comment\n"),
    "counts on the magic line": b"OFF 4 4 6\n" + V + F,
    "all on one line": b"OFF 4 4 0 "
    + V.replace(b"\n", b" ")
    + b"3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3",
    "coordinates split over lines": b"OFF\n4\n4\n6\n0 0\n0 1\n0 0 0 1 0\n0\n0 1\n" + F,
    "crlf, tabs, no final newline": (b"OFF\r\n4\t4 6\r\n" + V + F).replace(b"\n", b"\r\n")[:-2],
    "signs and exponents": b"OFF\n+4 4 0\n0.0 -0 0e0\n1. 0 .0\n0 1E0 0\n0 0 10e-1\n" + F,
    "COFF rgb": b"COFF\n4 4 0\n" + V.replace(b"\n", b" 255 0 0\n") + F,
    "COFF rgba floats": b"COFF\n4 4 0\n" + V.replace(b"\n", b" 1 0 0 0.5\n") + F,
    "COFF mixed rgb and rgba": b"COFF 4 4 0 0 0 0 1 1 1\n1 0 0 1 1 1 1\n"
    + b"0 1 0 1 1 1\n0 0 1 1 1 1 1\n"
    + F,
    "NOFF": b"NOFF\n4 4 0\n" + V.replace(b"\n", b" 0 0 1\n") + F,
    "STOFF": b"STOFF\n4 4 0\n" + V.replace(b"\n", b" 0.5 0.5\n") + F,
    "CNOFF": b"CNOFF\n4 4 0\n" + V.replace(b"\n", b" 0 0 1 255 255 255\n") + F,
    "STCNOFF rgba": b"STCNOFF\n4 4 0\n" + V.replace(b"\n", b" 0 0 1 1 1 1 1 0 1\n") + F,
    "face colours rgb ints": b"OFF\n4 4 0\n" + V + F.replace(b"\n", b" 255 0 0\n"),
    "face colours rgba floats": b"OFF\n4 4 0\n" + V + F.replace(b"\n", b" 0.1 0.2 0.3 1.0\n"),
    "face colours on some faces": b"OFF\n4 4 0\n" + V + F.replace(b"3 0 1 3\n", b"3 0 1 3 1 2 3\n"),
    "huge edge count": b"OFF\n4 4 123456789012345678901234567890\n" + V + F,
    "utf-8 comment": "OFF # coeur, \u00e9chelle 1 mm\n".encode() + b"4 4 0\n" + V + F,
}


@pytest.mark.parametrize("data", ACCEPTED.values(), ids=ACCEPTED.keys())
def test_accepted_layouts_give_the_same_surface_on_both_paths(data):
    surface, (points, faces, source) = _both_paths(data)
    _assert_tetra(surface)
    np.testing.assert_array_equal(points, POINTS)
    np.testing.assert_array_equal(faces, FACES)
    np.testing.assert_array_equal(source, np.arange(4))


def test_read_off_names_the_file(tmp_path):
    path = _off(tmp_path, TETRA)
    surface = read_off(path)
    _assert_tetra(surface)
    assert surface.path == str(path)


def test_polygons_are_fan_triangulated_with_their_file_face():
    data = (
        b"OFF\n7 4 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 1.5 0\n2 0 0\n2 1 0\n"
        b"4 0 1 2 3\n3 0 1 3 255 0 0\n5 0 1 5 6 2 1 1 1 1\n6 0 1 2 4 3 0 0.5 0.5 0.5\n"
    )
    surface, (_, faces, source) = _both_paths(data)
    expected = [[0, 1, 2], [0, 2, 3], [0, 1, 3], [0, 1, 5], [0, 5, 6], [0, 6, 2]]
    expected += [[0, 1, 2], [0, 2, 4], [0, 4, 3], [0, 3, 0]]
    np.testing.assert_array_equal(surface.faces, expected)
    np.testing.assert_array_equal(surface.face_source, [0, 0, 1, 2, 2, 2, 3, 3, 3, 3])
    np.testing.assert_array_equal(faces, expected)
    np.testing.assert_array_equal(source, surface.face_source)
    assert surface.n_source_faces == 4


def test_fan_triangulate_keeps_each_polygons_area():
    # Regular n-gons in the plane: the fan must tile each one exactly.
    counts = np.array([3, 4, 5, 8])
    angles = np.concatenate([2 * np.pi * np.arange(n) / n for n in counts])
    points = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    faces, source = fan_triangulate(counts, np.arange(counts.sum()))
    assert len(faces) == (counts - 2).sum()
    areas = Surface(points, faces).face_areas
    per_polygon = np.bincount(source, weights=areas)
    np.testing.assert_allclose(per_polygon, 0.5 * counts * np.sin(2 * np.pi / counts))


# --- refused input -------------------------------------------------------------------------

FOUR = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n"  # header and vertices of one triangle
MALFORMED = {
    # class: (data, line, keyword of the message)
    "bad magic": (b"OF\n3 1 0\n", 1, "magic word"),
    "lower-case magic": (b"off\n3 1 0\n", 1, "magic word"),
    "magic glued to counts": (b"OFF3 1 0\n", 1, "magic word"),
    "png": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", 1, "magic word"),
    "4OFF": (b"4OFF\n3 1 0\n", 1, "3-D"),
    "nOFF": (b"nOFF\n3\n3 1 0\n", 1, "3-D"),
    "binary OFF": (b"OFF BINARY\n\x00\x00\x00\x03\xff\xfe", 1, "binary OFF"),
    "empty file": (b"", None, "empty"),
    "blank file": (b"\n \n\t\n", None, "empty"),
    "only comments": (b"# OFF\n# 3 1 0\n", None, "only comments"),
    "missing counts": (b"OFF\n3 1", None, "inside the header"),
    "negative vertex count": (b"OFF\n-3 1 0\n", 2, ">= 0"),
    "non-integer vertex count": (b"OFF\n3.0 1 0\n", 2, "number of vertices"),
    "non-integer face count": (b"OFF\n3 one 0\n", 2, "number of faces"),
    "non-integer edge count": (b"OFF\n3 1 0.5\n", 2, "number of edges"),
    "negative edge count": (b"OFF\n3 1 -1\n", 2, ">= 0"),
    "no faces": (b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", 2, "0 faces"),
    "too few vertices": (b"OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n", None, "file ends"),
    "too few faces": (FOUR.replace(b"3 1 0", b"3 2 0") + b"3 0 1 2\n", None, "file ends"),
    "no faces at all": (FOUR, None, "file ends"),
    "extra face": (FOUR + b"3 0 1 2\n3 0 2 1\n", 7, "end of the file"),
    "extra vertex": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n0.5 0 1\n3 0 1 2\n", 6, "vertex count"),
    "extra integer vertex": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n", 6, "at least"),
    "trailing text": (FOUR + b"3 0 1 2\nthe end\n", 7, "end of the file"),
    "non-numeric coordinate": (b"OFF\n3 1 0\n0 0 0\n1 zero 0\n0 1 0\n3 0 1 2\n", 4, "number"),
    "comma decimal": (b"OFF\n3 1 0\n0 0 0\n1,5 0 0\n0 1 0\n3 0 1 2\n", 4, "number"),
    "underscore digits": (b"OFF\n3 1 0\n0 0 0\n1_0 0 0\n0 1 0\n3 0 1 2\n", 4, "number"),
    "nan coordinate": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 nan 0\n3 0 1 2\n", 5, "finite"),
    "inf coordinate": (b"OFF\n3 1 0\n-inf 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", 3, "finite"),
    "overflowing coordinate": (b"OFF\n3 1 0\n0 0 0\n1e999 0 0\n0 1 0\n3 0 1 2\n", 4, "finite"),
    "face with 2 vertices": (FOUR + b"2 0 1\n", 6, "at least 3"),
    "face with 0 vertices": (FOUR + b"0\n", 6, "at least 3"),
    "face count beyond its line": (FOUR + b"4 0 1 2\n", 6, "only 3"),
    "face indices split over lines": (FOUR + b"3 0 1\n2\n", 6, "only 2"),
    "one colour value": (FOUR + b"3 0 1 2 7\n", 6, "colour"),
    "five colour values": (FOUR + b"3 0 1 2 1 1 1 1 1\n", 6, "colour"),
    "non-numeric face colour": (FOUR + b"3 0 1 2 red green blue\n", 6, "colour value"),
    "index too large": (FOUR + b"3 0 1 3\n", 6, "out of range"),
    "negative index": (FOUR + b"3 0 -1 2\n", 6, "out of range"),
    "non-integer index": (FOUR + b"3 0 1.0 2\n", 6, "integer"),
    "non-integer face count in a face": (FOUR + b"3.0 0 1 2\n", 6, "vertex count"),
    "COFF vertex without colour": (b"COFF\n3 1 0\n0 0 0\n1 0 0 1 1 1\n0 1 0 1 1 1\n", 3, "COFF"),
    "COFF vertex with 2 colours": (b"COFF\n3 1 0\n0 0 0 1 1\n", 3, "3 or 4"),
    "NOFF normal split off": (b"NOFF\n3 1 0\n0 0 0\n0 0 1\n", 3, "NOFF"),
    "NUL byte": (b"OFF\n3 1 0\n0 0 0\n1 0\x000\n0 1 0\n3 0 1 2\n", 4, "NUL"),
    "undecodable bytes": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 \xff\xfe\n3 0 1 2\n", 5, "UTF-8"),
    "latin-1 comment": (b"OFF # \xe9chelle\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", 1, "UTF-8"),
    "binary garbage after the header": (
        b"OFF\n3 1 0\n" + bytes(np.random.default_rng(0).integers(1, 256, 64, dtype=np.uint8)),
        3,
        "not UTF-8",
    ),
    "unicode digits": ("OFF\n3 1 0\n0 0 0\n\uff11 0 0\n0 1 0\n3 0 1 2\n".encode(), 4, "number"),
    "counts beyond int64": (b"OFF\n99999999999999999999 1 0\n0 0 0\n", None, "file ends"),
}


@pytest.mark.parametrize(("data", "line", "keyword"), MALFORMED.values(), ids=MALFORMED.keys())
def test_malformed_input_raises_off_format_error_naming_file_and_line(
    tmp_path, data, line, keyword
):
    path = _off(tmp_path, data)
    with pytest.raises(OffFormatError) as info:
        read_off(path)
    err = info.value
    assert type(err) is OffFormatError
    assert err.line == line, err
    assert keyword.lower() in err.message.lower(), err
    assert str(err).startswith(str(path) + (f", line {line}:" if line else ":"))


def test_messages_say_what_was_expected_and_found(tmp_path):
    path = _off(tmp_path, FOUR + b"3 0 1 7\n")
    with pytest.raises(OffFormatError, match=r"vertex index 7 of face 0 .* expected 0\.\.2"):
        read_off(path)
    path = _off(tmp_path, b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 x\n3 0 1 2\n")
    with pytest.raises(
        OffFormatError, match=r"line 5: expected a number for z of vertex 2, found 'x'"
    ):
        read_off(path)
    path = _off(tmp_path, b"OFF\n5 1 0\n0 0 0\n1 0 0\n")
    with pytest.raises(OffFormatError, match=r"ends \(line 4\) after 2 of the 5 vertices .*line 2"):
        read_off(path)


def test_missing_file_and_folder_are_input_errors(tmp_path):
    with pytest.raises(InputError, match=r"nope\.off: no such file") as info:
        read_off(tmp_path / "nope.off")
    assert type(info.value) is InputError
    with pytest.raises(InputError, match="is a folder"):
        read_off(tmp_path)


@pytest.mark.parametrize(
    "claim", [b"1000000000 1 0", b"3 1000000000 0", b"1000000000 1000000000 0"]
)
def test_a_huge_header_claim_fails_fast_without_allocating(tmp_path, claim):
    path = _off(tmp_path, b"OFF\n" + claim + b"\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    tracemalloc.start()
    try:
        with pytest.raises(OffFormatError, match="file ends") as info:
            read_off(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert info.value.line is None
    assert peak < 50e6


def test_a_huge_polygon_claim_fails_without_allocating(tmp_path):
    path = _off(tmp_path, FOUR + b"1000000000 0 1 2\n")
    tracemalloc.start()
    try:
        with pytest.raises(OffFormatError, match="declares 1000000000 vertices"):
            read_off(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50e6


@pytest.mark.parametrize("data", [TETRA, FOUR + b"3 0 1 9\n"], ids=["valid", "malformed"])
def test_reading_leaves_the_file_untouched(tmp_path, data):
    path = _off(tmp_path, data)
    os.utime(path, ns=(1_000_000_000_000_000_000, 1_000_000_000_000_000_000))
    before = path.stat()
    with contextlib.suppress(OffFormatError):
        read_off(path)
    after = path.stat()
    assert path.read_bytes() == data
    assert (after.st_mtime_ns, after.st_size) == (before.st_mtime_ns, before.st_size)


# --- random corruption ---------------------------------------------------------------------

SMALL = (
    b"COFF # corrupt me\n5 3 0\n0 0 0 1 0 0\n1 0 0 0 1 0\n1 1 0 0 0 1\n0 1 0 1 1 1 1\n"
    b"0.5 0.5 1 0 0 0\n4 0 1 2 3\n3 0 1 4 255 0 0\n3 1 2 4\n"
)
PLAIN = b"OFF\n5 3 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 0.5 1\n4 0 1 2 3\n3 0 1 4\n3 1 2 4\n"
_edit = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(1, 255)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.binary(min_size=1, max_size=4)),
    st.tuples(st.just("delete"), st.integers(0, 10**6), st.integers(1, 8)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("duplicate line"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("insert token"), st.integers(0, 10**6), st.sampled_from(
        [b" ", b"\n", b"#", b"-", b".", b"e", b"9", b"nan", b"3", b"\x00", b"\xc3"])),
)  # fmt: skip


def _apply(data: bytes, edit) -> bytes:
    kind, where, arg = edit
    i = where % (len(data) + 1)
    if kind == "flip":
        return data[:i] + bytes([(data[i] ^ arg) if i < len(data) else arg]) + data[i + 1 :]
    if kind in ("insert", "insert token"):
        return data[:i] + arg + data[i:]
    if kind == "delete":
        return data[:i] + data[i + arg :]
    if kind == "truncate":
        return data[:i]
    lines = data.split(b"\n")
    k = where % len(lines)
    return b"\n".join([*lines[: k + 1], lines[k], *lines[k + 1 :]])


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from([SMALL, PLAIN]), st.lists(_edit, min_size=1, max_size=4))
def test_corrupted_files_give_a_surface_or_an_off_format_error(data, edits):
    for edit in edits:
        data = _apply(data, edit)
    try:
        surface = parse_off(data)
    except OffFormatError as err:
        error = err
    else:
        error = None
    if error is not None:
        assert error.path == "<bytes>"
        assert error.line is None or 1 <= error.line <= data.count(b"\n") + 1
        return
    # Whatever the fast path accepted, the reference (slow) path reads the same way.
    tok = _Tokens.of(data)
    points, faces, source = _slow(tok, _header(tok, data, "<bytes>"), "<bytes>")
    np.testing.assert_array_equal(surface.points, points)
    np.testing.assert_array_equal(surface.faces, faces)
    np.testing.assert_array_equal(surface.face_source, source)
    assert np.isfinite(surface.points).all()
    assert 0 <= surface.faces.min() <= surface.faces.max() < surface.n_points


# --- writing -------------------------------------------------------------------------------


def _awkward_surface(n: int = 200) -> Surface:
    rng = np.random.default_rng(7)
    points = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-300, 300, size=(n, 3))
    points[0] = [-0.0, 1 / 3, 2**-1074]  # signed zero, a repeating binary fraction, a subnormal
    points[1] = [np.nextafter(1.0, 2.0), -1e308, 0.1]
    faces = np.array([rng.permutation(n)[:3] for _ in range(2 * n)])
    return Surface(points, faces)


def test_write_then_read_round_trips_at_full_precision(tmp_path):
    surface = _awkward_surface()
    path = tmp_path / "rt.off"
    write_off(path, surface, ["part 1: faces 0-199", "part 2: faces 200-399"])
    back = read_off(path)
    assert back.points.tobytes() == surface.points.tobytes()  # bit for bit, -0.0 included
    np.testing.assert_array_equal(back.faces, surface.faces)
    lines = path.read_text().splitlines()
    assert lines[:4] == ["OFF", "# part 1: faces 0-199", "# part 2: faces 200-399", "200 400 0"]


def test_write_with_fewer_digits(tmp_path):
    surface = _awkward_surface()
    path = tmp_path / "small.off"
    write_off(path, surface, precision=6)
    back = read_off(path)
    expected = np.vectorize(lambda x: float(f"{x:.6g}"))(surface.points)
    np.testing.assert_array_equal(back.points, expected)
    np.testing.assert_allclose(back.points, surface.points, rtol=5e-6)
    with pytest.raises(ParameterError, match="precision"):
        write_off(path, surface, precision=0)


def test_multiline_comments_become_comment_lines(tmp_path):
    path = tmp_path / "c.off"
    write_off(path, Surface(POINTS, FACES), ["first\nsecond", ""])
    assert path.read_text().splitlines()[:4] == ["OFF", "# first", "# second", "#"]
    _assert_tetra(read_off(path))


def test_writing_never_overwrites_the_input(tmp_path):
    path = _off(tmp_path, TETRA)
    with pytest.raises(InputError, match="refusing to overwrite"):
        write_off(path, read_off(path))
    assert path.read_bytes() == TETRA


# --- the real CT model ---------------------------------------------------------------------


def test_the_ct_model_reads_with_its_header_counts_and_seven_closed_parts():
    header = re.search(rb"^(\d+) (\d+) (\d+)$", CT.read_bytes(), re.MULTILINE)
    n_points, n_faces = int(header[1]), int(header[2])
    surface = read_off(CT)
    assert (surface.n_points, surface.n_faces) == (n_points, n_faces) == (22827, 45626)
    assert surface.labels is None
    assert surface.face_tags is None
    np.testing.assert_array_equal(surface.face_source, np.arange(n_faces))
    # Seven parts: connected components of the face-vertex graph, one contiguous range each.
    f = surface.faces
    incidence = sp.coo_matrix(
        (np.ones(f.size), (np.repeat(np.arange(len(f)), 3), f.ravel())), shape=(len(f), n_points)
    ).tocsr()
    n_parts, part = connected_components(incidence @ incidence.T, directed=False)
    assert n_parts == 7
    assert np.all(np.diff(part) >= 0)  # contiguous face ranges
    np.testing.assert_array_equal(np.bincount(part), [6518] * 7)
    # Each part is closed: every edge is shared by exactly two of its triangles.
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2)
