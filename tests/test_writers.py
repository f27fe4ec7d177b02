"""Volume-mesh writers: every format round-trips points, tets and facet tags through meshio.

``write_read`` (after meshio's ``tests/helpers.py``) writes a tagged cube in one format, reads it
back with meshio's reader and decodes the facet tags through the ids ``markers.json`` records,
so a wrong mapping in markers.json fails the round trip too.
"""

from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import meshio
import numpy as np
import pytest

from lvstudio.engine import writers
from lvstudio.engine.errors import InputError
from lvstudio.engine.grid import BoxGrid
from lvstudio.engine.writers import (
    abaqus_set_names,
    facet_owners,
    write_report,
    write_volume_mesh,
)

MARKERS = {0: "wall", 1: "mitral", 2: "aortic"}


@dataclass
class Tagged:
    mesh: object
    facets: np.ndarray
    tags: np.ndarray
    point_data: dict
    cell_data: dict


def tagged_cube(n: int = 2) -> Tagged:
    """A unit cube of Kuhn tets; facets tagged 1 on x = 0, 2 on x = 1, 3 on z = 1, else 0."""
    mesh = BoxGrid(np.zeros(3), 1.0 / n, (n, n, n)).mesh
    facets = mesh.boundary_facets()
    c = mesh.points[facets].mean(axis=1)
    tags = np.zeros(len(facets), dtype=np.int64)
    tags[c[:, 0] < 1e-9] = 1
    tags[c[:, 0] > 1 - 1e-9] = 2
    tags[c[:, 2] > 1 - 1e-9] = 3
    on_boundary = np.isin(np.arange(mesh.n_points), facets)
    fit = np.where(on_boundary, np.linspace(0.0, 0.1, mesh.n_points), np.nan)
    point_data = {"fit_error": fit, "displacement": 0.1 * mesh.points**2}
    return Tagged(mesh, facets, tags, point_data, {"quality": mesh.quality()})


@pytest.fixture
def cube() -> Tagged:
    return tagged_cube()


@dataclass
class Readback:
    points: np.ndarray
    tets: np.ndarray
    facets: np.ndarray
    tags: np.ndarray  # decoded back to LV Studio's facet tags
    point_data: dict
    cell_data: dict  # per tet
    markers: dict


def _decode(values: np.ndarray, mapping: dict[str, int]) -> np.ndarray:
    inverse = {v: int(k) for k, v in mapping.items()}
    return np.array([inverse[int(v)] for v in values], dtype=np.int64)


def _blocks(mesh: meshio.Mesh, kind: str) -> list[int]:
    return [i for i, c in enumerate(mesh.cells) if c.type == kind]


def _triangles(mesh: meshio.Mesh, key: str, mapping: dict) -> tuple[np.ndarray, np.ndarray]:
    idx = _blocks(mesh, "triangle")
    facets = np.concatenate([mesh.cells[i].data for i in idx])
    values = np.concatenate([mesh.cell_data[key][i] for i in idx])
    return facets, _decode(values, mapping)


def _tet_data(mesh: meshio.Mesh, names) -> dict:
    (i,) = _blocks(mesh, "tetra")
    return {k: mesh.cell_data[k][i] for k in names if k in mesh.cell_data}


def read_dolfin_facets(path: Path, mapping: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse ``<stem>.xml`` and ``<stem>_facet_region.xml`` by hand; rebuild the facets from
    DOLFIN's (cell_index, local_entity) pairs. Returns the cells, facets and decoded tags."""
    root = ET.parse(path).getroot()
    cells = np.array([[int(c.get(f"v{i}")) for i in range(4)] for c in root.iter("tetrahedron")])
    region = ET.parse(writers.facet_region_path(path)).getroot()
    (mf,) = list(region)
    assert (mf.tag, mf.attrib) == ("mesh_function", {})  # DOLFIN's value-collection form
    (mvc,) = list(mf)
    assert mvc.tag == "mesh_value_collection"
    assert (mvc.get("type"), mvc.get("dim")) == ("uint", "2")
    values = list(mvc)
    assert int(mvc.get("size")) == len(values)
    triples = np.array(
        [[int(v.get(a)) for a in ("cell_index", "local_entity", "value")] for v in values]
    )
    keep = np.ones((len(triples), 4), dtype=bool)
    keep[np.arange(len(triples)), triples[:, 1]] = False  # facet opposite local vertex i
    facets = cells[triples[:, 0]][keep].reshape(-1, 3)
    return cells, facets, _decode(triples[:, 2], mapping)


def write_read(folder: Path, name: str, cube: Tagged, gmsh_version: str | None = None):
    """Write ``cube`` to ``folder / name`` and read it back with meshio."""
    path = folder / name
    written = write_volume_mesh(
        path,
        cube.mesh,
        cube.facets,
        cube.tags,
        MARKERS,
        cube.point_data,
        cube.cell_data,
        gmsh_version=gmsh_version,
    )
    doc = json.loads((folder / "markers.json").read_text())
    ids = doc["format_ids"]
    fmt = writers.format_of(path)
    data_names = list(cube.cell_data)
    if fmt == "xdmf":
        vol = meshio.read(path)
        fac = meshio.read(writers.facets_xdmf_path(path))
        facets, tags = _triangles(fac, "tag", ids["xdmf"]["facets"])
        np.testing.assert_array_equal(fac.points, vol.points)
        out = Readback(
            vol.points,
            vol.cells[0].data,
            facets,
            tags,
            vol.point_data,
            _tet_data(vol, data_names),
            doc,
        )
    elif fmt == "dolfin-xml":
        # meshio's DOLFIN reader also opens every <stem>_*.xml and cannot parse DOLFIN's
        # value-collection files, so it reads the mesh file from a folder of its own.
        alone = folder / "alone"
        alone.mkdir()
        mesh = meshio.read(shutil.copy(path, alone))
        cells, facets, tags = read_dolfin_facets(path, ids["dolfin-xml"]["facets"])
        np.testing.assert_array_equal(cells, mesh.cells[0].data)
        quality = ET.parse(writers.dolfin_cell_data_path(path, "quality")).getroot()[0]
        assert quality.attrib == {"type": "double", "dim": "3", "size": str(cube.mesh.n_tets)}
        q = np.array([float(e.get("value")) for e in quality])
        out = Readback(mesh.points, cells, facets, tags, {}, {"quality": q}, doc)
    else:
        mesh = meshio.read(path)
        (i,) = _blocks(mesh, "tetra")
        if fmt == "abaqus":
            sets = ids["abaqus"]["element_sets"]
            idx = _blocks(mesh, "triangle")
            facets = np.concatenate([mesh.cells[j].data for j in idx])
            tags = np.full(len(facets), -1)
            for tag, set_name in sets.items():
                tags[mesh.cell_sets[set_name][idx[0]]] = int(tag)
            np.testing.assert_array_equal(mesh.cell_sets["cavity"][i], np.arange(cube.mesh.n_tets))
        else:
            key = {"vtu": "tag", "gmsh": "gmsh:physical", "medit": "medit:ref"}[fmt]
            facets, tags = _triangles(mesh, key, ids[fmt]["facets"])
            cells = ids[fmt]["cells"]
            np.testing.assert_array_equal(mesh.cell_data[key][i], cells)
        data = {k: v for k, v in mesh.point_data.items() if not k.startswith(("gmsh:", "medit:"))}
        out = Readback(
            mesh.points, mesh.cells[i].data, facets, tags, data, _tet_data(mesh, data_names), doc
        )
    assert path in written
    assert folder / "markers.json" in written
    assert all(p.exists() for p in written)
    return out


CASES = [
    ("lv.vtu", None),
    ("lv.xdmf", None),
    ("lv.msh", None),
    ("lv.msh", "2.2"),
    ("lv.xml", None),
    ("lv.mesh", None),
    ("lv.inp", None),
]
CASE_IDS = ["vtu", "xdmf", "msh41", "msh22", "dolfin", "medit", "abaqus"]

# Which data each format keeps (the module docstring's table).
KEEPS_POINT_DATA = {"vtu", "xdmf", "msh41", "msh22"}
KEEPS_CELL_DATA = {"vtu", "xdmf", "msh41", "dolfin"}


def _rows(facets: np.ndarray, tags: np.ndarray) -> np.ndarray:
    """The (facet, tag) rows in lexicographic order: compares the sets exactly."""
    rows = np.column_stack([facets, tags])
    return rows[np.lexsort(rows.T[::-1])]


@pytest.mark.parametrize(("name", "version"), CASES, ids=CASE_IDS)
def test_round_trip_recovers_points_tets_and_tags(tmp_path, cube, name, version):
    back = write_read(tmp_path, name, cube, version)
    np.testing.assert_array_equal(back.points, cube.mesh.points)
    if name.endswith(".xml"):
        # UFC ordering: DOLFIN cells with ascending vertices; facets compared unoriented.
        np.testing.assert_array_equal(back.tets, np.sort(cube.mesh.tets, axis=1))
        expected = _rows(np.sort(cube.facets, axis=1), cube.tags)
        np.testing.assert_array_equal(_rows(np.sort(back.facets, axis=1), back.tags), expected)
    else:
        np.testing.assert_array_equal(back.tets, cube.mesh.tets)  # orientation kept
        np.testing.assert_array_equal(_rows(back.facets, back.tags), _rows(cube.facets, cube.tags))
    assert back.markers["facet_tags"] == {"0": "wall", "1": "mitral", "2": "aortic", "3": "cap3"}


@pytest.mark.parametrize(("name", "version"), CASES, ids=CASE_IDS)
def test_round_trip_keeps_the_documented_data(tmp_path, cube, name, version):
    back = write_read(tmp_path, name, cube, version)
    case = CASE_IDS[CASES.index((name, version))]
    if case in KEEPS_POINT_DATA:
        assert set(back.point_data) == set(cube.point_data)
        for k, v in cube.point_data.items():
            np.testing.assert_array_equal(back.point_data[k], v)  # NaN on interior vertices
    else:
        assert not back.point_data
    if case in KEEPS_CELL_DATA:
        np.testing.assert_array_equal(back.cell_data["quality"], cube.cell_data["quality"])
    else:
        assert not back.cell_data


def test_markers_json_is_the_same_for_every_format(tmp_path, cube):
    docs = set()
    for i, (name, version) in enumerate(CASES):
        folder = tmp_path / str(i)
        folder.mkdir()
        write_read(folder, name, cube, version)
        docs.add((folder / "markers.json").read_text())
    assert len(docs) == 1
    doc = json.loads(docs.pop())
    assert doc["cell_tag"] == {"name": "cavity", "id": 100}
    # Solver formats shift by one so that 0 stays "unmarked"; the VTU keeps the raw tags.
    assert doc["format_ids"]["gmsh"]["facets"] == {"0": 1, "1": 2, "2": 3, "3": 4}
    assert doc["format_ids"]["vtu"]["facets"] == {"0": 0, "1": 1, "2": 2, "3": 3}
    assert doc["format_ids"]["gmsh"]["physical_names"]["cavity"] == [100, 3]


def test_vtu_marks_tets_with_tag_minus_one_and_dim(tmp_path, cube):
    write_volume_mesh(tmp_path / "lv.vtu", cube.mesh, cube.facets, cube.tags, MARKERS)
    mesh = meshio.read(tmp_path / "lv.vtu")
    assert [c.type for c in mesh.cells] == ["tetra", "triangle"]
    assert set(mesh.cell_data["tag"][0]) == {-1}
    assert (set(mesh.cell_data["dim"][0]), set(mesh.cell_data["dim"][1])) == ({3}, {2})


def test_gmsh_itself_reads_the_named_physical_groups(tmp_path, cube):
    import gmsh  # a test dependency: gmsh itself must read what FEniCS users feed it

    counts = {k: int(np.sum(cube.tags == k)) for k in range(4)}
    for version in ("4.1", "2.2"):
        path = tmp_path / f"lv{version}.msh"
        write_volume_mesh(path, cube.mesh, cube.facets, cube.tags, MARKERS, gmsh_version=version)
        gmsh.initialize(["-v", "0"])
        try:
            gmsh.open(str(path))
            groups = {}
            for dim, tag in gmsh.model.getPhysicalGroups():
                entities = gmsh.model.getEntitiesForPhysicalGroup(dim, tag)
                n = sum(len(gmsh.model.mesh.getElements(dim, e)[1][0]) for e in entities)
                groups[(dim, tag)] = (gmsh.model.getPhysicalName(dim, tag), n)
        finally:
            gmsh.finalize()
        expected = {
            (2, k + 1): (name, counts[k])
            for k, name in enumerate(["wall", "mitral", "aortic", "cap3"])
        }
        expected[(3, 100)] = ("cavity", cube.mesh.n_tets)
        assert groups == expected, version


def test_gmsh_41_entities_bound_the_volume(tmp_path, cube):
    path = tmp_path / "lv.msh"
    write_volume_mesh(path, cube.mesh, cube.facets, cube.tags, MARKERS)
    text = path.read_text()
    lines = text[text.index("$Entities") : text.index("$EndEntities")].splitlines()[1:]
    assert lines[0] == "0 0 4 1"
    surface_1 = np.array(lines[1].split(), dtype=float)
    np.testing.assert_array_equal(surface_1[1:7], [0, 0, 0, 1, 1, 1])  # wall: bounding box
    volume = lines[-1].split()
    assert volume[7:] == ["1", "100", "4", "1", "2", "3", "4"]


def test_dolfin_local_entity_is_the_facet_opposite_that_vertex(cube):
    tets = np.sort(cube.mesh.tets, axis=1)
    rng = np.random.default_rng(0)
    facets = rng.permuted(cube.facets, axis=1)  # any vertex order
    cells, local = facet_owners(tets, facets)
    opposite = tets[cells, local]
    assert not np.any(facets == opposite[:, None])
    rest = np.sort(tets[cells][np.arange(4) != local[:, None]].reshape(-1, 3), axis=1)
    np.testing.assert_array_equal(rest, np.sort(facets, axis=1))


def test_facet_that_is_not_a_face_is_refused(cube):
    bad = cube.facets.copy()
    bad[5] = [0, 1, cube.mesh.n_points - 1]
    with pytest.raises(ValueError, match=r"facets\[5\] = \[0, 1, 26\] is not a face"):
        facet_owners(cube.mesh.tets, bad)


def test_unknown_extension_lists_the_supported_ones(tmp_path, cube):
    with pytest.raises(InputError, match=r"lv\.stl.*\.vtu, \.xdmf, \.msh, \.xml, \.mesh, \.inp"):
        write_volume_mesh(tmp_path / "lv.stl", cube.mesh, cube.facets, cube.tags, MARKERS)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("name", "version"), [("lv.vtu", "2.2"), ("lv.msh", "3.0")], ids=["not-msh", "unknown"]
)
def test_bad_gmsh_version_is_an_input_error(tmp_path, cube, name, version):
    with pytest.raises(InputError, match=rf"gmsh_version='{version}'"):
        write_volume_mesh(
            tmp_path / name, cube.mesh, cube.facets, cube.tags, MARKERS, gmsh_version=version
        )


@pytest.mark.parametrize("target", ["lv.vtu", "lv.h5"], ids=["mesh", "side-file"])
def test_an_input_is_never_overwritten(tmp_path, cube, target):
    name = "lv.vtu" if target == "lv.vtu" else "lv.xdmf"
    source = tmp_path / target
    source.write_bytes(b"input")
    with pytest.raises(InputError, match="refusing to overwrite the input"):
        write_volume_mesh(
            tmp_path / name, cube.mesh, cube.facets, cube.tags, MARKERS, forbid=(source,)
        )
    assert source.read_bytes() == b"input"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target]


def test_missing_folder_is_an_input_error(tmp_path, cube):
    with pytest.raises(InputError, match="does not exist"):
        write_volume_mesh(tmp_path / "nope" / "lv.vtu", cube.mesh, cube.facets, cube.tags, None)


def test_os_error_while_writing_is_an_input_error(tmp_path, cube, monkeypatch):
    def full(*_args, **_kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(writers.meshio, "write", full)
    with pytest.raises(InputError, match=r"lv\.vtu: cannot write: .*No space left"):
        write_volume_mesh(tmp_path / "lv.vtu", cube.mesh, cube.facets, cube.tags, None)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("name", "attr", "fail_at"),
    [
        ("lv.xdmf", "meshio.write", 2),  # lv.xdmf + lv.h5 staged, lv_facets.xdmf fails
        ("lv.xml", "facet_owners", 1),  # the mesh staged, the facet markers fail
        ("lv.msh", "_gmsh_data", 1),  # the mesh staged, its data sections fail
    ],
    ids=["xdmf", "dolfin", "gmsh"],
)
def test_a_failure_midway_leaves_nothing_partial(tmp_path, cube, monkeypatch, name, attr, fail_at):
    old = tmp_path / name
    old.write_text("previous result")
    owner = writers.meshio if attr.startswith("meshio.") else writers
    attr = attr.rpartition(".")[2]
    real = getattr(owner, attr)
    calls = []

    def flaky(*args, **kw):
        calls.append(args)
        if len(calls) == fail_at:
            raise RuntimeError("disk pulled out")
        return real(*args, **kw)

    monkeypatch.setattr(owner, attr, flaky)
    with pytest.raises(RuntimeError, match="disk pulled out"):
        write_volume_mesh(
            old, cube.mesh, cube.facets, cube.tags, MARKERS, cube.point_data, cube.cell_data
        )
    assert len(calls) == fail_at
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temp or side files
    assert old.read_text() == "previous result"


def test_missing_marker_names_default_and_duplicates_are_refused(tmp_path, cube):
    write_volume_mesh(tmp_path / "lv.mesh", cube.mesh, cube.facets, cube.tags, {1: "inflow"})
    doc = json.loads((tmp_path / "markers.json").read_text())
    assert doc["facet_tags"] == {"0": "wall", "1": "inflow", "2": "aortic", "3": "cap3"}
    with pytest.raises(InputError, match="unique"):
        write_volume_mesh(tmp_path / "lv.mesh", cube.mesh, cube.facets, cube.tags, {1: "wall"})
    with pytest.raises(InputError, match="cavity"):
        write_volume_mesh(tmp_path / "lv.mesh", cube.mesh, cube.facets, cube.tags, {3: "cavity"})


def test_many_caps_move_the_volume_id_above_every_facet_id(tmp_path, cube):
    tags = cube.tags.copy()
    tags[0] = 120
    write_volume_mesh(tmp_path / "lv.msh", cube.mesh, cube.facets, tags, MARKERS)
    doc = json.loads((tmp_path / "markers.json").read_text())
    assert doc["cell_tag"]["id"] == 200
    assert doc["format_ids"]["gmsh"]["facets"]["120"] == 121


def test_abaqus_set_names_are_valid_and_distinct():
    names = abaqus_set_names({0: "left wall", 1: "3rd cap", 2: "left-wall"})
    assert all(n[0].isalpha() and n.replace("_", "").isalnum() for n in names.values())
    assert len(set(names.values())) == 3


def test_inconsistent_data_lengths_name_the_array(tmp_path, cube):
    with pytest.raises(ValueError, match=r"len\(points\) = 27, but len\(point_data\['fit'\]\) = 3"):
        write_volume_mesh(
            tmp_path / "lv.vtu", cube.mesh, cube.facets, cube.tags, None, {"fit": np.zeros(3)}
        )
    with pytest.raises(ValueError, match=r"len\(facets\) = 48, but facet_tags"):
        write_volume_mesh(tmp_path / "lv.vtu", cube.mesh, cube.facets, cube.tags[:-1], None)


def test_report_is_strict_json_with_nan_as_null(tmp_path):
    report = {
        "volume": np.float64(1.25),
        "steps": np.int64(12),
        "quality": np.array([0.5, np.nan]),
        "fit": {"max": float("inf"), "ok": np.bool_(True)},
        "path": Path("a/b.off"),
        "range": (1, 2),
    }
    path = write_report(tmp_path / "report.json", report)

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    back = json.loads(path.read_text(), parse_constant=no_constants)
    assert back == {
        "volume": 1.25,
        "steps": 12,
        "quality": [0.5, None],
        "fit": {"max": None, "ok": True},
        "path": "a/b.off",
        "range": [1, 2],
    }
    with pytest.raises(TypeError, match=r"report\['bad'\] = .*object"):
        write_report(tmp_path / "bad.json", {"bad": object()})
    assert not (tmp_path / "bad.json").exists()
